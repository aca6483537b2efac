//! The `[controller]` table: which controller the legs run, how a learned one is posed and
//! trained, and how the legs are grouped and phased at the start of a run (the coordinator
//! announces it from then on, in each `StepInfo`, for the next step). Scripted controllers: one
//! group when standing up, the two tripods half a cycle apart when walking. DDPG: the groups of
//! the configured policy (legs of a group share a controller), with the tripods' phases when
//! `phase_clock` is on, else no phase.

use crate::policy::{PolicyKind, phase_offsets};
use crate::{LEG_COUNT, Leg};
use serde::{Deserialize, Serialize};

/// Position actuation: an action of ±1 moves the target this far from the standing pose, rad.
pub const POSITION_RANGE: f32 = 1.2;

/// Which controller the legs run.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum ControllerKind {
    /// Servo targets ramped from the current pose to the standing pose, then held.
    #[default]
    ScriptedStand,
    /// An open-loop tripod gait: the two tripods swing in antiphase.
    ScriptedTripod,
    /// DDPG, with the legs grouped by `controller.policy`.
    Ddpg,
}

/// Where a leg group's leader runs its updates.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum LearnerMode {
    /// On a thread of its own at the lowest priority: acting never waits for updates (except
    /// at weight-sync steps, where members need exactly the weights of the steps before).
    /// The updates are the same as inline, in the same order: lockstep stays deterministic.
    #[default]
    Thread,
    /// In the leg's own thread, after each command.
    Inline,
}

/// Controller settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ControllerConfig {
    pub kind: ControllerKind,
    /// Stand: time to move from the initial to the standing pose, s.
    pub rise_time: f32,
    /// Tripod: duration of one gait cycle, s.
    pub gait_period: f32,
    /// Tripod: coxa swing amplitude, rad.
    pub stride: f32,
    /// Tripod: femur lift during swing, rad.
    pub lift: f32,
    /// DDPG: how the legs share controllers.
    pub policy: PolicyKind,
    /// DDPG: members take their leader's new weights every this many control steps.
    pub sync_every: u64,
    /// DDPG: save each group's networks every this many episodes (0: only at the end of the
    /// run), into `checkpoints/group-<g>/` of the run directory.
    pub checkpoint_every: u64,
    /// DDPG: evaluate the policy saved in this run directory instead of learning: the group
    /// leaders load `checkpoints/group-<g>/`, and the legs act without noise (set by
    /// `launch --eval RUN_DIR`).
    pub evaluate: Option<std::path::PathBuf>,
    /// DDPG: go on training from the checkpoints (networks, optimizers, replay buffer) of this
    /// run directory (set by `launch --resume`).
    pub resume: Option<std::path::PathBuf>,
    /// DDPG: where a leg group's leader runs its updates (`thread` or `inline`).
    pub learner: LearnerMode,
    /// DDPG: every hyperparameter.
    pub ddpg: crate::ddpg_config::DdpgConfig,
    /// DDPG: give each controller a phase clock, sin and cos of its gait phase
    /// `2π (t / gait_period + offset)` (features `phase.sin`, `phase.cos`), the two tripods
    /// half a cycle apart (`offset` 0 for {L1, R2, L3}, ½ for {R1, L2, R3}; the centralized
    /// controller gets the first tripod's).
    pub phase_clock: bool,
    /// DDPG, per-leg policies: the right legs see and act in mirrored coordinates (their coxa
    /// angle, coxa velocity, coxa action and the roll negated), so that one network shared by
    /// both sides means the same motion on either.
    pub mirror: bool,
    /// DDPG: the controllers see the torso's yaw (feature `yaw`, mirrored with the roll), the
    /// heading to hold being the initial one.
    pub heading: bool,
    /// DDPG, position actuation: an action of ±1 moves each joint's target this far from the
    /// standing pose, rad (coxa, femur, tibia): the action box.
    pub action_range: [f32; crate::JOINTS_PER_LEG],
    /// DDPG: first-order low-pass on the joint commands, `c ← a·c + (1 − a)·command` at each
    /// control step (0: none; each episode starts from its first command).
    pub action_filter: f32,
    /// DDPG: what the controllers act on: `sim`, the simulator's exact state, or `robot`, what
    /// the real robot measures (`servo-bus`): the joints in the servos' units with their loads,
    /// and foot contact, torso height, roll and pitch estimated from them by the same code
    /// (`robot::estimate`), and the yaw by leg odometry. The rewards and the episode ends stay
    /// the simulator's.
    pub observe: Observe,
    /// DDPG, `observe = "robot"`: the robot carries an IMU, and the controllers' roll, pitch
    /// and (with `heading`) heading are its readings, with an IMU's bias, noise and drift
    /// (`robot::estimate::ImuError`), not the feet's tilt and the odometry's turn. On the
    /// robot, `hardware.imu_id` says where it is.
    pub imu: bool,
}

/// What the controllers act on (`controller.observe`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Observe {
    /// The simulator's exact state.
    #[default]
    Sim,
    /// What the robot's servos measure and what `servo-bus` estimates from them.
    Robot,
}

impl Observe {
    /// Features a per-leg observation gains: the three joints' loads and the foot's contact.
    pub const ROBOT_LEG_FEATURES: usize = crate::JOINTS_PER_LEG + 1;
}

impl Default for ControllerConfig {
    fn default() -> Self {
        ControllerConfig {
            kind: ControllerKind::ScriptedStand,
            rise_time: 1.0,
            gait_period: 1.0,
            stride: 0.3,
            lift: 0.4,
            policy: PolicyKind::default(),
            sync_every: 10,
            checkpoint_every: 0,
            evaluate: None,
            resume: None,
            learner: LearnerMode::default(),
            ddpg: crate::ddpg_config::DdpgConfig::default(),
            phase_clock: false,
            mirror: false,
            heading: false,
            action_range: [POSITION_RANGE; crate::JOINTS_PER_LEG],
            action_filter: 0.0,
            observe: Observe::Sim,
            imu: false,
        }
    }
}

/// Group and phase offset (cycles) of every leg.
pub fn assignment(controller: &ControllerConfig) -> ([u8; LEG_COUNT], [f32; LEG_COUNT]) {
    match controller.kind {
        ControllerKind::Ddpg if controller.phase_clock => {
            (controller.policy.groups(), phase_offsets())
        }
        ControllerKind::Ddpg => (controller.policy.groups(), [0.0; LEG_COUNT]),
        ControllerKind::ScriptedStand => ([0; LEG_COUNT], [0.0; LEG_COUNT]),
        ControllerKind::ScriptedTripod => (Leg::ALL.map(|l| l.tripod() as u8), phase_offsets()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tripods_are_half_a_cycle_apart() {
        let tripod = ControllerConfig {
            kind: ControllerKind::ScriptedTripod,
            ..ControllerConfig::default()
        };
        let (group, phase) = assignment(&tripod);
        assert_eq!(group[Leg::L1.index()], group[Leg::R2.index()]);
        assert_ne!(group[Leg::L1.index()], group[Leg::R1.index()]);
        assert_eq!((phase[Leg::R1.index()] - phase[Leg::L1.index()]).abs(), 0.5);
        assert_eq!(assignment(&ControllerConfig::default()).0, [0; LEG_COUNT]);
        let ddpg = ControllerConfig {
            kind: ControllerKind::Ddpg,
            policy: PolicyKind::Tripod,
            ..ControllerConfig::default()
        };
        assert_eq!(assignment(&ddpg).0, Leg::ALL.map(|l| l.tripod() as u8));
    }
}
