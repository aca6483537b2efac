//! The tasks' rewards and termination, from body state alone (pure functions).

use shared::messages::BodyState;
use shared::run_config::{TaskConfig, TaskKind};

/// Stand-up reward in [-1, 0.5]: 0.5 at the goal height, falling linearly with the relative
/// height error to -1 at an error of the whole goal height (torso on the ground) or more.
pub fn stand_up_reward(height: f32, goal: f32) -> f32 {
    let error = ((height - goal).abs() / goal).min(1.0);
    0.5 - 1.5 * error
}

/// Walk reward: forward progress in units of `reference_speed · dt`, plus `height_weight`
/// times the torso's height as a fraction of the goal (at most 1).
pub fn walk_reward(progress: f32, height: f32, config: &TaskConfig, control_dt: f32) -> f32 {
    progress / (config.reference_speed * control_dt)
        + config.height_weight * (height / config.goal_height).clamp(0.0, 1.0)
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

/// The task's reward for the transition from `previous` to `state`.
pub fn reward(
    config: &TaskConfig,
    previous: &BodyState,
    state: &BodyState,
    control_dt: f32,
) -> f32 {
    let height = state.torso_position[2];
    match config.kind {
        TaskKind::StandUp => stand_up_reward(height, config.goal_height),
        TaskKind::Walk => walk_reward(
            state.torso_position[0] - previous.torso_position[0],
            height,
            config,
            control_dt,
        ),
    }
}

/// Whether the episode ends early in `state` (the torso tipped over).
pub fn terminated(config: &TaskConfig, state: &BodyState) -> bool {
    config.max_tilt_deg > 0.0 && tilt_degrees(state) > config.max_tilt_deg
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stand_up_reward_spans_minus_one_to_a_half() {
        assert_eq!(stand_up_reward(0.11, 0.11), 0.5);
        assert!((stand_up_reward(0.0, 0.11) + 1.0).abs() < 1e-6);
        assert!((stand_up_reward(0.055, 0.11) - (-0.25)).abs() < 1e-6);
        assert!((stand_up_reward(0.165, 0.11) - (-0.25)).abs() < 1e-6);
        assert_eq!(stand_up_reward(1.0, 0.11), -1.0);
    }

    #[test]
    fn walk_rewards_forward_progress_and_height() {
        let c = TaskConfig {
            kind: TaskKind::Walk,
            ..TaskConfig::default()
        };
        // 0.1 m/s for 20 ms at full height: 1 + 0.1.
        assert!((walk_reward(0.002, 0.11, &c, 0.02) - 1.1).abs() < 1e-5);
        assert!(walk_reward(-0.002, 0.0, &c, 0.02) < -0.99);
    }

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
        assert!(terminated(&c, &s));
        assert!(!terminated(&TaskConfig::default(), &s));
    }
}
