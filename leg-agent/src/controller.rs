//! Leg controllers behind one trait, so that a learning controller drops in beside the
//! scripted ones. A controller turns an observation into the leg's three joint commands
//! (torques or servo targets, by the run's actuation) and a message for its neighbours.

use crate::observation::Observation;
use shared::messages::NEIGHBOUR_MESSAGE_LEN;
use shared::run_config::{ControllerConfig, ControllerKind};
use shared::{Actuation, JOINTS_PER_LEG, Leg};

pub trait Controller {
    /// A new episode begins.
    fn reset(&mut self);
    /// The commands for this step, and what to tell the neighbours.
    fn act(
        &mut self,
        obs: &Observation,
        command: &mut [f32; JOINTS_PER_LEG],
        message: &mut [f32; NEIGHBOUR_MESSAGE_LEN],
    );
}

/// Gains of the leg-side PD loop used when the simulator takes torques (at the control rate:
/// much softer than the servo's own loop at the physics rate).
const TORQUE_KP: f32 = 2.0;
const TORQUE_KD: f32 = 0.1;

/// The standing angles of one leg (coxa, femur, tibia), as the simulator's `standing` pose.
pub use shared::policy_io::STANDING;

/// Builds the configured controller for `leg`.
/// The configured scripted controller for `leg` (`None` for a learning controller).
pub fn build(
    config: &ControllerConfig,
    actuation: Actuation,
    leg: Leg,
) -> Option<Box<dyn Controller>> {
    match config.kind {
        ControllerKind::ScriptedStand => {
            Some(Box::new(ScriptedStand::new(config.rise_time, actuation)))
        }
        ControllerKind::ScriptedTripod => {
            Some(Box::new(ScriptedTripod::new(config, actuation, leg)))
        }
        ControllerKind::Ddpg => None,
    }
}

/// Turns a joint target into the command the actuation expects.
fn command_for(actuation: Actuation, target: f32, angle: f32, velocity: f32) -> f32 {
    match actuation {
        Actuation::Position => target,
        Actuation::Torque => TORQUE_KP * (target - angle) - TORQUE_KD * velocity,
    }
}

/// Ramps the servo targets from the pose the episode starts in to the standing pose over
/// `rise_time`, with a smooth (cosine) profile, then holds it.
pub struct ScriptedStand {
    rise_time: f32,
    actuation: Actuation,
    start: Option<[f32; 3]>,
}

impl ScriptedStand {
    pub fn new(rise_time: f32, actuation: Actuation) -> ScriptedStand {
        ScriptedStand {
            rise_time,
            actuation,
            start: None,
        }
    }

    /// The target of each joint at time `t` from `start`.
    pub fn targets(&self, start: [f32; 3], t: f32) -> [f32; 3] {
        let s = (t / self.rise_time).clamp(0.0, 1.0);
        let blend = 0.5 - 0.5 * (std::f32::consts::PI * s).cos();
        std::array::from_fn(|i| start[i] + (STANDING[i] - start[i]) * blend)
    }
}

impl Controller for ScriptedStand {
    fn reset(&mut self) {
        self.start = None;
    }

    fn act(
        &mut self,
        obs: &Observation,
        command: &mut [f32; 3],
        message: &mut [f32; NEIGHBOUR_MESSAGE_LEN],
    ) {
        let start = *self.start.get_or_insert(obs.joint_angle);
        let target = self.targets(start, obs.time);
        for i in 0..3 {
            command[i] = command_for(
                self.actuation,
                target[i],
                obs.joint_angle[i],
                obs.joint_velocity[i],
            );
        }
        // Tell the neighbours how far the rise is and whether the foot is down.
        *message = [
            (obs.time / self.rise_time).min(1.0),
            f32::from(u8::from(obs.foot_contact)),
            0.0,
            0.0,
        ];
    }
}

/// An open-loop tripod gait: the coxa sweeps the foot back during stance and forward during
/// swing, the femur lifts the leg during swing. The coordinator's phase offset puts the two
/// tripods half a cycle apart.
pub struct ScriptedTripod {
    period: f32,
    stride: f32,
    lift: f32,
    actuation: Actuation,
    /// +1 on the left, -1 on the right: a positive coxa angle turns a left leg backwards.
    side: f32,
}

impl ScriptedTripod {
    pub fn new(config: &ControllerConfig, actuation: Actuation, leg: Leg) -> ScriptedTripod {
        ScriptedTripod {
            period: config.gait_period,
            stride: config.stride,
            lift: config.lift,
            actuation,
            side: if leg.is_left() { 1.0 } else { -1.0 },
        }
    }

    /// Targets at gait phase `s` in [0, 1): swing in [0, 0.5), stance in [0.5, 1).
    pub fn targets(&self, s: f32) -> [f32; 3] {
        let angle = 2.0 * std::f32::consts::PI * s;
        let coxa = STANDING[0] + self.side * self.stride * angle.cos();
        let femur = STANDING[1]
            + if s < 0.5 {
                self.lift * angle.sin()
            } else {
                0.0
            };
        [coxa, femur, STANDING[2]]
    }
}

impl Controller for ScriptedTripod {
    fn reset(&mut self) {}

    fn act(
        &mut self,
        obs: &Observation,
        command: &mut [f32; 3],
        message: &mut [f32; NEIGHBOUR_MESSAGE_LEN],
    ) {
        let s = (obs.time / self.period + obs.phase).rem_euclid(1.0);
        let target = self.targets(s);
        for i in 0..3 {
            command[i] = command_for(
                self.actuation,
                target[i],
                obs.joint_angle[i],
                obs.joint_velocity[i],
            );
        }
        *message = [s, f32::from(u8::from(s < 0.5)), 0.0, 0.0];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stand_ramps_from_start_to_standing_and_holds() {
        let c = ScriptedStand::new(1.0, Actuation::Position);
        let start = [0.0, 0.3, 1.0];
        assert_eq!(c.targets(start, 0.0), start);
        let mid = c.targets(start, 0.5);
        assert!((mid[2] - 0.4).abs() < 1e-6, "{mid:?}");
        for t in [1.0, 5.0] {
            let end = c.targets(start, t);
            assert!(
                end.iter().zip(STANDING).all(|(a, b)| (a - b).abs() < 1e-6),
                "{end:?} at t = {t}"
            );
        }
    }

    #[test]
    fn tripod_swings_forward_lifted_and_pushes_back_on_the_ground() {
        let config = ControllerConfig::default();
        let left = ScriptedTripod::new(&config, Actuation::Position, Leg::L1);
        let right = ScriptedTripod::new(&config, Actuation::Position, Leg::R1);
        // Stance (s from 0.5 to 1): the left coxa angle rises (foot moves back), femur down.
        assert!(left.targets(0.9)[0] > left.targets(0.6)[0]);
        assert_eq!(left.targets(0.7)[1], STANDING[1]);
        // Swing: lifted.
        assert!(left.targets(0.25)[1] > STANDING[1] + 0.3);
        // The right side mirrors the coxa.
        assert_eq!(right.targets(0.3)[0], -left.targets(0.3)[0]);
    }

    #[test]
    fn torque_actuation_turns_targets_into_pd_torques() {
        assert!(command_for(Actuation::Torque, 0.5, 0.0, 0.0) > 0.0);
        assert_eq!(command_for(Actuation::Position, 0.5, 0.0, 0.0), 0.5);
    }
}
