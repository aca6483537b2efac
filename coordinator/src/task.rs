//! The tasks' rewards and termination, from body state alone (pure functions).

use shared::messages::BodyState;
use shared::run_config::{TaskConfig, TaskKind};

/// Stand-up reward in [-1, 0.5]: 0.5 at the goal height, falling linearly with the relative
/// height error to -1 at an error of the whole goal height (torso on the ground) or more.
pub fn stand_up_reward(height: f32, goal: f32) -> f32 {
    let error = ((height - goal).abs() / goal).min(1.0);
    0.5 - 1.5 * error
}

/// What the walk reward is made of, for one transition.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct WalkTerms {
    /// Torso speed along +X (the initial heading) and across it, m/s.
    pub forward: f32,
    pub lateral: f32,
    /// Torso height, m.
    pub height: f32,
    /// Cosine of the torso's tilt from the vertical.
    pub upright: f32,
    /// Σ|τ·ω| of the 18 joints over the power of 18 servos at stall torque and no-load speed.
    pub power: f32,
}

impl WalkTerms {
    /// The terms of the transition `previous` → `state`; `servo_power` is one servo's stall
    /// torque times its no-load speed, W.
    pub fn of(previous: &BodyState, state: &BodyState, control_dt: f32, servo_power: f32) -> Self {
        let dt = control_dt.max(1e-6);
        let power: f32 = state
            .joint_torque
            .iter()
            .zip(&state.joint_velocity)
            .map(|(t, w)| (t * w).abs())
            .sum();
        WalkTerms {
            forward: (state.torso_position[0] - previous.torso_position[0]) / dt,
            lateral: (state.torso_position[1] - previous.torso_position[1]) / dt,
            height: state.torso_position[2],
            upright: tilt_degrees(state).to_radians().cos(),
            power: power / (state.joint_torque.len() as f32 * servo_power).max(1e-6),
        }
    }
}

/// Walk reward: forward speed in units of `reference_speed`, less `lateral_weight` times the
/// sideways speed (same unit) and `energy_weight` times the power fraction, plus
/// `height_weight` times the height over the goal (at most 1) and `upright_weight` times the
/// uprightness; a fall (below `fall_height` of the goal) costs `fall_penalty` more.
pub fn walk_reward(t: &WalkTerms, c: &TaskConfig) -> f32 {
    let fallen = fell(c, t.height);
    t.forward / c.reference_speed - c.lateral_weight * t.lateral.abs() / c.reference_speed
        + c.height_weight * (t.height / c.goal_height).clamp(0.0, 1.0)
        + c.upright_weight * t.upright
        - c.energy_weight * t.power
        - if fallen { c.fall_penalty } else { 0.0 }
}

/// Whether a walking torso at `height` has fallen.
fn fell(c: &TaskConfig, height: f32) -> bool {
    c.kind == TaskKind::Walk && c.fall_height > 0.0 && height < c.fall_height * c.goal_height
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

/// The task's reward for the transition from `previous` to `state` (`servo_power`: one
/// servo's stall torque times its no-load speed, W).
pub fn reward(
    config: &TaskConfig,
    previous: &BodyState,
    state: &BodyState,
    control_dt: f32,
    servo_power: f32,
) -> f32 {
    match config.kind {
        TaskKind::StandUp => stand_up_reward(state.torso_position[2], config.goal_height),
        TaskKind::Walk => walk_reward(
            &WalkTerms::of(previous, state, control_dt, servo_power),
            config,
        ),
    }
}

/// Whether the episode ends early in `state`: the torso tipped over, or (walking) fell.
pub fn terminated(config: &TaskConfig, state: &BodyState) -> bool {
    (config.max_tilt_deg > 0.0 && tilt_degrees(state) > config.max_tilt_deg)
        || fell(config, state.torso_position[2])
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

    fn walk() -> TaskConfig {
        TaskConfig {
            kind: TaskKind::Walk,
            ..TaskConfig::default()
        }
    }

    /// A torso at `height` that moved `dx`, `dy` in one 20 ms step, rotated by `quat`, with
    /// every joint at `torque` N·m turning at `speed` rad/s.
    fn moved(dx: f32, dy: f32, height: f32, quat: [f32; 4], (torque, speed): (f32, f32)) -> f32 {
        let previous = BodyState {
            torso_position: [1.0, 2.0, height],
            ..BodyState::default()
        };
        let state = BodyState {
            torso_position: [1.0 + dx, 2.0 + dy, height],
            torso_quaternion: quat,
            joint_torque: [torque; 18],
            joint_velocity: [speed; 18],
            ..BodyState::default()
        };
        reward(&walk(), &previous, &state, 0.02, 1.5 * 6.2)
    }

    const UP: [f32; 4] = [0.0, 0.0, 0.0, 1.0];

    #[test]
    fn walk_reward_of_constructed_states() {
        let c = walk();
        // Standing still, upright at the goal height, no power: the height and upright terms.
        let still = moved(0.0, 0.0, 0.11, UP, (0.0, 0.0));
        assert!(
            (still - (c.height_weight + c.upright_weight)).abs() < 1e-5,
            "{still}"
        );
        // Forward at the reference speed (2 mm in 20 ms): one more.
        let forward = moved(0.002, 0.0, 0.11, UP, (0.0, 0.0));
        assert!((forward - still - 1.0).abs() < 1e-4, "{forward}");
        // Backward: one less; sideways: the lateral penalty.
        let backward = moved(-0.002, 0.0, 0.11, UP, (0.0, 0.0));
        assert!((still - backward - 1.0).abs() < 1e-4, "{backward}");
        let sideways = moved(0.0, 0.002, 0.11, UP, (0.0, 0.0));
        assert!(
            (still - sideways - c.lateral_weight).abs() < 1e-4,
            "{sideways}"
        );
        // Power: every servo at stall torque and no-load speed costs the whole energy weight.
        let working = moved(0.0, 0.0, 0.11, UP, (1.5, 6.2));
        assert!(
            (still - working - c.energy_weight).abs() < 1e-4,
            "{working}"
        );
        // Tilted 60° about X: half the upright term.
        let (s, co) = (30f32.to_radians().sin(), 30f32.to_radians().cos());
        let tilted = moved(0.0, 0.0, 0.11, [s, 0.0, 0.0, co], (0.0, 0.0));
        assert!(
            (still - tilted - 0.5 * c.upright_weight).abs() < 1e-4,
            "{tilted}"
        );
        // Fallen: torso below half the goal height: the fall penalty, and the episode ends.
        let fallen = moved(0.0, 0.0, 0.04, UP, (0.0, 0.0));
        let expected = c.height_weight * 0.04 / 0.11 + c.upright_weight - c.fall_penalty;
        assert!((fallen - expected).abs() < 1e-4, "{fallen}");
        let lying = BodyState {
            torso_position: [0.0, 0.0, 0.04],
            torso_quaternion: UP,
            ..BodyState::default()
        };
        assert!(terminated(&c, &lying));
        assert!(
            !terminated(&TaskConfig::default(), &lying),
            "no fall in stand-up"
        );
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
