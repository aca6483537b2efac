//! The tasks: what a run asks of the robot, judged from body states alone (no I/O). One type
//! per task, each in its own file ([`StandUp`], [`Walk`]), implementing [`Task`]; the run
//! config's `task.kind` names the one [`for_run`] builds.

mod stand_up;
mod walk;

pub use stand_up::StandUp;
pub use walk::Walk;

use crate::gait::WalkMeter;
use shared::messages::BodyState;
use shared::run_config::TaskKind;
use shared::velocity::Velocity;
use shared::{LEG_COUNT, RunConfig};

/// A task: the reward of each transition, when an episode ends early, and what an episode
/// is measured by.
pub trait Task: Send {
    /// Every leg's reward for the transition `previous` → `state`; `phase` is every leg's
    /// gait phase offset (cycles), `velocity` the body velocity commanded at `previous`.
    fn reward(
        &mut self,
        previous: &BodyState,
        state: &BodyState,
        phase: &[f32; LEG_COUNT],
        velocity: &Velocity,
    ) -> [f32; LEG_COUNT];
    /// Whether the episode ends in `state`, a terminal state (no bootstrap from it).
    fn terminated(&self, state: &BodyState) -> bool;
    /// A fresh meter for an episode measured as a walk (`walk.csv`, the evaluation's
    /// measures); none for a task measured by its return and final height alone.
    fn meter(&self) -> Option<WalkMeter> {
        None
    }
}

/// The task of a run (`task.kind`, with the run's control step and servos).
pub fn for_run(config: &RunConfig) -> Box<dyn Task> {
    match config.task.kind {
        TaskKind::StandUp => Box::new(StandUp::new(&config.task)),
        TaskKind::Walk => Box::new(Walk::new(config)),
    }
}

/// Angle between the torso's up axis and the vertical, degrees.
pub fn tilt_degrees(state: &BodyState) -> f32 {
    let [x, y, _, _] = state.torso_quaternion;
    // z component of the rotated up axis: 1 - 2(x² + y²).
    (1.0 - 2.0 * (x * x + y * y))
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees()
}

/// Whether the torso in `state` tilts more than `max_tilt_deg` (0: never).
fn tipped(max_tilt_deg: f32, state: &BodyState) -> bool {
    max_tilt_deg > 0.0 && tilt_degrees(state) > max_tilt_deg
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared::run_config::TaskConfig;

    #[test]
    fn tilt_and_termination() {
        let mut s = BodyState {
            torso_quaternion: [0.0, 0.0, 0.0, 1.0],
            ..BodyState::default()
        };
        assert!(tilt_degrees(&s) < 1e-3);
        // 90° about X.
        let h = std::f32::consts::FRAC_1_SQRT_2;
        s.torso_quaternion = [h, 0.0, 0.0, h];
        assert!((tilt_degrees(&s) - 90.0).abs() < 1e-3);
        let c = TaskConfig {
            max_tilt_deg: 60.0,
            ..TaskConfig::default()
        };
        assert!(StandUp::new(&c).terminated(&s));
        assert!(!StandUp::new(&TaskConfig::default()).terminated(&s));
    }

    #[test]
    fn the_run_config_names_the_task() {
        let mut config = RunConfig::default();
        assert!(for_run(&config).meter().is_none(), "stand-up");
        config.task.kind = TaskKind::Walk;
        assert!(for_run(&config).meter().is_some(), "walk");
    }
}
