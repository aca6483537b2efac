//! `stand-up`: the paper's task.

use super::{Task, tipped};
use shared::LEG_COUNT;
use shared::messages::BodyState;
use shared::run_config::TaskConfig;
use shared::velocity::Velocity;

/// Bring the torso from the ground to the goal height and hold it there; the episode ends
/// early only if the torso tilts past `max_tilt_deg`.
#[derive(Clone, Copy, Debug)]
pub struct StandUp {
    goal_height: f32,
    max_tilt_deg: f32,
}

impl StandUp {
    pub fn new(config: &TaskConfig) -> StandUp {
        StandUp {
            goal_height: config.goal_height,
            max_tilt_deg: config.max_tilt_deg,
        }
    }
}

impl Task for StandUp {
    fn reward(
        &mut self,
        _: &BodyState,
        state: &BodyState,
        _: &[f32; LEG_COUNT],
        _: &Velocity,
    ) -> [f32; LEG_COUNT] {
        [stand_up_reward(state.torso_position[2], self.goal_height); LEG_COUNT]
    }

    fn terminated(&self, state: &BodyState) -> bool {
        tipped(self.max_tilt_deg, state)
    }
}

/// Stand-up reward in [-1, 0.5]: 0.5 at the goal height, falling linearly with the relative
/// height error to -1 at an error of the whole goal height (torso on the ground) or more.
pub fn stand_up_reward(height: f32, goal: f32) -> f32 {
    let error = ((height - goal).abs() / goal).min(1.0);
    0.5 - 1.5 * error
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
    fn every_leg_gets_the_body_reward_and_a_fall_does_not_end_it() {
        let mut task = StandUp::new(&TaskConfig::default());
        let lying = BodyState {
            torso_position: [0.0, 0.0, 0.04],
            torso_quaternion: [0.0, 0.0, 0.0, 1.0],
            ..BodyState::default()
        };
        let r = task.reward(&lying, &lying, &[0.0; LEG_COUNT], &[0.0; 3]);
        assert_eq!(r, [stand_up_reward(0.04, 0.11); LEG_COUNT]);
        assert!(!task.terminated(&lying), "no fall in stand-up");
        assert!(task.meter().is_none());
    }
}
