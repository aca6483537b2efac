//! The payloads on the bus: fixed-size `#[repr(C)]` structs (arrays, no pointers) that
//! iceoryx2 moves between processes without copying. Every message carries the control step
//! it belongs to and the monotonic time it was sent, so latency is measured from the messages.

use crate::topology::{JOINTS_PER_LEG, LEG_COUNT, NUM_JOINTS};
use iceoryx2::prelude::ZeroCopySend;

/// Values a leg sends its neighbours each step (its own choice of what to say).
pub const NEIGHBOUR_MESSAGE_LEN: usize = 4;

/// Who sent a message, when, for which control step.
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("hexapod::Stamp")]
#[repr(C)]
pub struct Stamp {
    /// Control step the message belongs to.
    pub step: u64,
    /// Sender's `CLOCK_MONOTONIC` when the message was sent, ns.
    pub sent_ns: u64,
}

/// The simulator's state after a control step: what legs and coordinator observe.
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("hexapod::BodyState")]
#[repr(C)]
pub struct BodyState {
    pub stamp: Stamp,
    /// Episode number since the simulator started.
    pub episode: u64,
    /// Simulated seconds since the episode's reset.
    pub sim_time: f64,
    pub joint_angle: [f32; NUM_JOINTS],
    pub joint_velocity: [f32; NUM_JOINTS],
    pub joint_torque: [f32; NUM_JOINTS],
    /// 1 where the foot touches the ground.
    pub foot_contact: [u8; LEG_COUNT],
    pub foot_force: [f32; LEG_COUNT],
    pub torso_position: [f32; 3],
    /// `[x, y, z, w]`.
    pub torso_quaternion: [f32; 4],
    /// Roll, pitch, yaw, rad.
    pub torso_rpy: [f32; 3],
    pub torso_linear_velocity: [f32; 3],
    pub torso_angular_velocity: [f32; 3],
    /// Per leg: send → simulator receive time of the command applied in the last step, µs.
    pub command_latency_us: [f32; LEG_COUNT],
    /// Per leg: how many control steps old the applied command was (0 in lockstep).
    pub command_age_steps: [u32; LEG_COUNT],
}

/// `LegCommand::flags`: the leg has seen the end of the episode and sends no command for it.
pub const EPISODE_END: u8 = 1;

/// One leg's joint commands for a control step.
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("hexapod::LegCommand")]
#[repr(C)]
pub struct LegCommand {
    pub stamp: Stamp,
    pub episode: u64,
    /// Index of the sending leg in `Leg::ALL`.
    pub leg: u8,
    /// [`EPISODE_END`] or 0.
    pub flags: u8,
    /// Coxa, femur, tibia: torques (N·m) or target angles (rad) by the actuation mode.
    pub command: [f32; JOINTS_PER_LEG],
}

/// What a leg tells its neighbours after acting in a step.
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("hexapod::NeighbourMessage")]
#[repr(C)]
pub struct NeighbourMessage {
    pub stamp: Stamp,
    pub episode: u64,
    pub leg: u8,
    pub values: [f32; NEIGHBOUR_MESSAGE_LEN],
}

/// The coordinator's word for a step: rewards of the transition that ended at it, and what
/// each leg is to do.
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("hexapod::StepInfo")]
#[repr(C)]
pub struct StepInfo {
    pub stamp: Stamp,
    pub episode: u64,
    /// Reward of each leg for the transition into this step.
    pub reward: [f32; LEG_COUNT],
    /// 1 when the episode ends with this step.
    pub done: u8,
    /// 1 when it ends in a terminal state (the torso tipped over), not by running out of time.
    pub terminal: u8,
    /// Controller group of each leg (legs of a group share a controller).
    pub group: [u8; LEG_COUNT],
    /// Phase offset of each leg's group, in cycles.
    pub phase: [f32; LEG_COUNT],
    /// The policy in force in this episode (`PolicyKind::code`).
    pub policy: u8,
    /// On the last step of an episode: the policy of the next episode (a switch when it
    /// differs from `policy`).
    pub next_policy: u8,
    /// Centralized policy: the coordinator's joint commands of each leg, which the legs relay.
    pub command: [[f32; JOINTS_PER_LEG]; LEG_COUNT],
}

/// The processes of one instance, as they announce themselves at start-up.
pub const PROCESS_SIM: u8 = 0;
/// Legs announce themselves as `PROCESS_LEG0 + leg index`.
pub const PROCESS_LEG0: u8 = 1;
pub const PROCESS_COORDINATOR: u8 = 7;
/// Processes that must be ready before the coordinator starts the first episode.
pub const PROCESSES: usize = 8;

/// "My ports are open": the start-up readiness barrier.
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("hexapod::Ready")]
#[repr(C)]
pub struct Ready {
    pub process: u8,
    pub pid: u32,
}

/// `Control::command`: start the first episode.
pub const CONTROL_START: u8 = 1;
/// `Control::command`: the run is over, stop.
pub const CONTROL_STOP: u8 = 2;

/// The coordinator's commands to all processes.
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("hexapod::Control")]
#[repr(C)]
pub struct Control {
    pub stamp: Stamp,
    pub command: u8,
}

/// `CtlRequest::kind`: report the state.
pub const CTL_STATUS: u8 = 0;
/// `CtlRequest::kind`: finish gracefully after the current step.
pub const CTL_STOP: u8 = 1;
/// `CtlRequest::kind`: switch to `CtlRequest::policy` at the next episode boundary.
pub const CTL_SWITCH: u8 = 2;
/// `CtlReply::pending_policy` when no switch is pending.
pub const NO_POLICY: u8 = u8::MAX;

/// A request of the control client (`coordinator ctl`).
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("hexapod::CtlRequest")]
#[repr(C)]
pub struct CtlRequest {
    pub kind: u8,
    /// `CTL_SWITCH`: the policy to switch to (`PolicyKind::code`).
    pub policy: u8,
}

/// The coordinator's answer to the control client.
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("hexapod::CtlReply")]
#[repr(C)]
pub struct CtlReply {
    pub episode: u64,
    pub episodes: u64,
    pub step: u64,
    /// Sum of per-step rewards so far in this episode, per leg.
    pub episode_return: [f32; LEG_COUNT],
    /// Reward of the last step, per leg.
    pub last_reward: [f32; LEG_COUNT],
    /// Per leg: p50 and p99 of command send → simulator receive, µs.
    pub latency_p50_us: [f32; LEG_COUNT],
    pub latency_p99_us: [f32; LEG_COUNT],
    /// Control steps per second of wall-clock time since the start.
    pub steps_per_second: f32,
    /// 1 once a stop was requested.
    pub stopping: u8,
    /// The policy in force (`PolicyKind::code`; `NO_POLICY` in a scripted run).
    pub policy: u8,
    /// A switch waiting for the episode boundary, or `NO_POLICY`.
    pub pending_policy: u8,
    /// `CTL_SWITCH` refused (not a DDPG run, unknown policy): 1.
    pub refused: u8,
}

/// Largest observation a learning leg sends in a transition.
pub const MAX_OBS: usize = 32;
/// Largest action of a leg.
pub const MAX_ACT: usize = 3;
/// Largest actor a group leader sends to its members (obs 32, hidden 64, act 3 fits).
pub const MAX_PARAMS: usize = 8192;

/// One leg's experience of a step, sent to its group's leader, who learns from the pooled
/// transitions of the group.
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[type_name("hexapod::Transition")]
#[repr(C)]
pub struct Transition {
    /// The step the transition ends at (its reward came with that step).
    pub stamp: Stamp,
    pub episode: u64,
    pub leg: u8,
    pub group: u8,
    pub terminal: u8,
    pub obs_dim: u8,
    pub act_dim: u8,
    pub reward: f32,
    pub obs: [f32; MAX_OBS],
    pub action: [f32; MAX_ACT],
    pub next_obs: [f32; MAX_OBS],
}

impl Default for Transition {
    fn default() -> Self {
        Transition {
            stamp: Stamp::default(),
            episode: 0,
            leg: 0,
            group: 0,
            terminal: 0,
            obs_dim: 0,
            act_dim: 0,
            reward: 0.0,
            obs: [0.0; MAX_OBS],
            action: [0.0; MAX_ACT],
            next_obs: [0.0; MAX_OBS],
        }
    }
}

/// A group leader's actor weights, valid from control step `valid_from` of the run on.
#[derive(Clone, Copy, Debug, ZeroCopySend)]
#[type_name("hexapod::PolicyWeights")]
#[repr(C)]
pub struct PolicyWeights {
    pub stamp: Stamp,
    /// Run-wide control step count from which members act with these weights.
    pub valid_from: u64,
    pub group: u8,
    pub len: u32,
    pub values: [f32; MAX_PARAMS],
}
