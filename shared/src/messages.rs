//! The payloads on the bus: fixed-size `#[repr(C)]` structs (arrays, no pointers) that
//! iceoryx2 moves between processes without copying. Every message carries the control step
//! it belongs to and the monotonic time it was sent, so latency is measured from the messages.
//!
//! Codes on the wire are `u8` fields (an out-of-range enum in shared memory would be undefined
//! behaviour); each has an enum here with `code()` and `TryFrom<u8>`, and an unknown code is an
//! [`UnknownCode`] error naming the message and field.

use crate::clock::{Monotonic, SimTime};
use crate::topology::{JOINTS_PER_LEG, LEG_COUNT, Leg, NUM_JOINTS};
#[cfg(feature = "bus")]
use iceoryx2::prelude::ZeroCopySend;
use serde::{Deserialize, Serialize};

/// A code on the wire that names nothing.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{field}: unknown code {code}")]
pub struct UnknownCode {
    /// The message and field, e.g. `StepInfo::end`.
    pub field: &'static str,
    pub code: u8,
}

/// An enum carried as a `u8` code in `field`, its variants numbered from `first`.
macro_rules! wire_code {
    ($(#[$m:meta])* $name:ident in $field:literal from $first:literal { $($(#[$vm:meta])* $variant:ident),+ $(,)? }) => {
        $(#[$m])*
        #[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
        #[repr(u8)]
        pub enum $name { $($(#[$vm])* $variant),+ }

        impl $name {
            pub const ALL: &'static [$name] = &[$($name::$variant),+];

            pub fn code(self) -> u8 {
                $first + self as u8
            }
        }

        impl TryFrom<u8> for $name {
            type Error = UnknownCode;
            fn try_from(code: u8) -> Result<$name, UnknownCode> {
                code.checked_sub($first)
                    .and_then(|i| $name::ALL.get(usize::from(i)).copied())
                    .ok_or(UnknownCode { field: $field, code })
            }
        }
    };
}

/// Values a leg sends its neighbours each step (its own choice of what to say).
pub const NEIGHBOUR_MESSAGE_LEN: usize = 4;

/// Who sent a message, when, for which control step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "bus", derive(ZeroCopySend), type_name("hexapod::Stamp"))]
#[repr(C)]
pub struct Stamp {
    /// Control step the message belongs to.
    pub step: u64,
    /// When the sender sent the message (zero until it does).
    #[serde(rename = "sent_ns")]
    pub sent: Monotonic,
}

impl Stamp {
    /// The stamp of control step `step`, not sent yet (the sender's loop stamps the time).
    pub const fn unsent(step: u64) -> Stamp {
        Stamp {
            step,
            sent: Monotonic::ZERO,
        }
    }
}

/// The simulator's state after a control step: what legs and coordinator observe.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "bus", derive(ZeroCopySend), type_name("hexapod::BodyState"))]
#[repr(C)]
pub struct BodyState {
    pub stamp: Stamp,
    /// States the simulator has published since it started, this one excluded: the run's
    /// clock across episodes (the learners order transitions by it).
    pub seq: u64,
    /// Episode number since the simulator started.
    pub episode: u64,
    /// Simulated seconds since the episode's reset.
    pub sim_time: SimTime,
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
    /// Per leg: how many control steps old the applied command is (`u32::MAX`: none yet in
    /// this episode; 0 in lockstep without a command delay).
    pub command_age_steps: [u32; LEG_COUNT],
    /// Per leg, since the simulator started: commands lost (`command_drop`) and control steps
    /// that ended before the command answering them had acted.
    pub command_drops: [u32; LEG_COUNT],
    pub deadline_misses: [u32; LEG_COUNT],
    /// Which values are estimated rather than measured ([`estimated`] bits; 0: all measured,
    /// as in the simulator, which knows every value).
    pub estimated: u32,
}

/// Bits of [`BodyState::estimated`]. On the robot (`servo-bus`) the joint angles, speeds and
/// loads come from the servos; everything of the torso and the feet is estimated from them.
pub mod estimated {
    /// `joint_torque`: the servos' present load (a share of their maximum torque, from the
    /// motor's drive), not a torque sensor.
    pub const JOINT_TORQUE: u32 = 1 << 0;
    /// `foot_contact`, `foot_force`: from the femur and tibia servos' loads.
    pub const FOOT_CONTACT: u32 = 1 << 1;
    /// `torso_position[2]`, roll and pitch: from the stance feet's forward kinematics, on
    /// flat ground.
    pub const TORSO_HEIGHT_TILT: u32 = 1 << 2;
    /// `torso_position[0..2]`, `torso_linear_velocity`: leg odometry of the stance feet.
    pub const TORSO_TRAVEL: u32 = 1 << 3;
    /// `torso_angular_velocity`: differences of the estimated roll, pitch and yaw.
    pub const TORSO_ANGULAR_VELOCITY: u32 = 1 << 4;
    /// Yaw: the heading since the episode began, by leg odometry (the stance feet's turn
    /// under the torso); it drifts with the feet's slip. Without an IMU there is no other.
    pub const YAW_ODOMETRY: u32 = 1 << 5;
    /// Roll, pitch and yaw: an IMU's (`hardware.imu_id`): its tilt replaces the stance feet's
    /// and its heading since the episode began the odometry's (`YAW_ODOMETRY` is then clear).
    pub const IMU: u32 = 1 << 6;
    /// Everything `servo-bus` estimates.
    pub const ROBOT: u32 = JOINT_TORQUE
        | FOOT_CONTACT
        | TORSO_HEIGHT_TILT
        | TORSO_TRAVEL
        | TORSO_ANGULAR_VELOCITY
        | YAW_ODOMETRY;
    /// The names of the bits set in `bits`.
    pub fn names(bits: u32) -> Vec<&'static str> {
        [
            (JOINT_TORQUE, "joint torque (servo load)"),
            (FOOT_CONTACT, "foot contact (leg loads)"),
            (
                TORSO_HEIGHT_TILT,
                "torso height, roll, pitch (stance kinematics)",
            ),
            (TORSO_TRAVEL, "torso travel and velocity (leg odometry)"),
            (
                TORSO_ANGULAR_VELOCITY,
                "torso angular velocity (tilt differences)",
            ),
            (YAW_ODOMETRY, "yaw (leg odometry)"),
            (IMU, "roll, pitch, yaw (IMU)"),
        ]
        .into_iter()
        .filter(|(bit, _)| bits & bit != 0)
        .map(|(_, name)| name)
        .collect()
    }
}

/// One leg's joint commands for a control step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(
    feature = "bus",
    derive(ZeroCopySend),
    type_name("hexapod::LegCommand")
)]
#[repr(C)]
pub struct LegCommand {
    pub stamp: Stamp,
    pub episode: u64,
    /// Index of the sending leg in `Leg::ALL`.
    pub leg: u8,
    /// Coxa, femur, tibia: torques (N·m) or target angles (rad) by the actuation mode.
    pub command: [f32; JOINTS_PER_LEG],
}

/// What a leg tells its neighbours after acting in a step.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(
    feature = "bus",
    derive(ZeroCopySend),
    type_name("hexapod::NeighbourMessage")
)]
#[repr(C)]
pub struct NeighbourMessage {
    pub stamp: Stamp,
    pub episode: u64,
    pub leg: u8,
    pub values: [f32; NEIGHBOUR_MESSAGE_LEN],
}

wire_code! {
    /// `StepInfo::end`: whether the episode goes on after a step, and if not, why.
    StepEnd in "StepInfo::end" from 0 {
        Running,
        /// The episode's last step: a time-out, which a learner bootstraps from.
        TimeUp,
        /// The torso tipped over: a terminal state.
        Terminal,
        /// The run was asked to stop.
        Stopped,
    }
}

impl StepEnd {
    pub fn ends_episode(self) -> bool {
        self != StepEnd::Running
    }

    pub fn is_terminal(self) -> bool {
        self == StepEnd::Terminal
    }
}

/// The coordinator's word on step k, computed from `BodyState{k}` while the legs act on it:
/// the reward of the transition into k, whether the episode ends at k, and what each leg is
/// to do at step k+1.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "bus", derive(ZeroCopySend), type_name("hexapod::StepInfo"))]
#[repr(C)]
pub struct StepInfo {
    pub stamp: Stamp,
    pub episode: u64,
    /// Reward of each leg for the transition into this step.
    pub reward: [f32; LEG_COUNT],
    /// [`StepEnd`] code: the simulator resets instead of stepping when it ends the episode.
    pub end: u8,
    /// Controller group of each leg at the next step (legs of a group share a controller).
    pub group: [u8; LEG_COUNT],
    /// Phase offset of each leg's group at the next step, in cycles.
    pub phase: [f32; LEG_COUNT],
    /// The policy in force in this episode (`PolicyKind::code`).
    pub policy: u8,
    /// On the last step of an episode: the policy of the next episode (a switch when it
    /// differs from `policy`).
    pub next_policy: u8,
    /// 1 on the run's last step (its episodes done, its budget spent, a stop asked for, the
    /// walking bar met): no episode follows, and the simulator publishes no further state.
    pub run_over: u8,
    /// Centralized policy: the coordinator's joint commands of each leg, which the legs relay.
    pub command: [[f32; JOINTS_PER_LEG]; LEG_COUNT],
    /// On an episode's last step, when a greedy evaluation is due (`[training]`): the run's
    /// control steps so far, and the leaders write their actors to `<run>/evals/steps-<S>/`
    /// (0: none).
    pub snapshot: u32,
    /// The body velocity commanded at the next step, `[vx, vy, wz]` (m/s, m/s, rad/s) in the
    /// torso's heading frame (`[commands]`, `coordinator ctl command`; zero without them).
    pub velocity: crate::velocity::Velocity,
}

/// The processes of one instance, as they announce themselves at start-up (`Ready::process`)
/// and as a placement names them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Process {
    Sim,
    Leg(Leg),
    Coordinator,
    /// The optional ninth process, which writes the bus log (`record`).
    Recorder,
}

/// Processes of an instance without the recorder.
pub const PROCESSES: usize = 8;

impl Process {
    /// 0 the simulator, 1–6 the legs in `Leg::ALL` order, 7 the coordinator, 8 the recorder.
    pub fn code(self) -> u8 {
        match self {
            Process::Sim => 0,
            Process::Leg(leg) => 1 + leg.index() as u8,
            Process::Coordinator => 1 + LEG_COUNT as u8,
            Process::Recorder => 2 + LEG_COUNT as u8,
        }
    }

    /// Every process of an instance, the recorder when `records`.
    pub fn all(records: bool) -> Vec<Process> {
        let mut all = vec![Process::Sim];
        all.extend(Leg::ALL.iter().map(|&l| Process::Leg(l)));
        all.push(Process::Coordinator);
        if records {
            all.push(Process::Recorder);
        }
        all
    }

    /// Its name in `[placement]` and `part.json`: `sim`, `L1` … `R3`, `coordinator`, `recorder`.
    pub fn short_name(self) -> &'static str {
        match self {
            Process::Sim => "sim",
            Process::Leg(leg) => leg.name(),
            Process::Coordinator => "coordinator",
            Process::Recorder => "recorder",
        }
    }

    /// The process of a [`Process::short_name`].
    pub fn from_short_name(name: &str) -> Option<Process> {
        Process::all(true)
            .into_iter()
            .find(|p| p.short_name() == name)
    }

    pub fn name(self) -> String {
        match self {
            Process::Sim => "sim-server".into(),
            Process::Leg(leg) => format!("leg-agent {leg}"),
            Process::Coordinator => "coordinator".into(),
            Process::Recorder => "recorder".into(),
        }
    }
}

impl TryFrom<u8> for Process {
    type Error = UnknownCode;
    fn try_from(code: u8) -> Result<Process, UnknownCode> {
        match code {
            0 => Ok(Process::Sim),
            7 => Ok(Process::Coordinator),
            8 => Ok(Process::Recorder),
            c => Leg::from_index(usize::from(c).wrapping_sub(1))
                .map(Process::Leg)
                .ok_or(UnknownCode {
                    field: "Ready::process",
                    code,
                }),
        }
    }
}

/// "My ports are open": the start-up readiness barrier.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "bus", derive(ZeroCopySend), type_name("hexapod::Ready"))]
#[repr(C)]
pub struct Ready {
    pub process: u8,
    pub pid: u32,
}

wire_code! {
    /// `Control::command`: what the coordinator tells every process.
    ControlCommand in "Control::command" from 1 {
        /// Start the first episode.
        Start,
        /// The run is over: stop.
        Stop,
    }
}

/// The coordinator's commands to all processes.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "bus", derive(ZeroCopySend), type_name("hexapod::Control"))]
#[repr(C)]
pub struct Control {
    pub stamp: Stamp,
    /// [`ControlCommand`] code.
    pub command: u8,
}

wire_code! {
    /// `CtlRequest::kind`: what the control client asks.
    CtlKind in "CtlRequest::kind" from 0 {
        /// Report the state.
        Status,
        /// End the current episode at the next step and stop.
        Stop,
        /// Switch to `CtlRequest::policy` at the next episode boundary.
        Switch,
        /// Command the body velocity `CtlRequest::velocity` from the next step on.
        Command,
    }
}

/// A request of the control client (`coordinator ctl`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(
    feature = "bus",
    derive(ZeroCopySend),
    type_name("hexapod::CtlRequest")
)]
#[repr(C)]
pub struct CtlRequest {
    /// [`CtlKind`] code.
    pub kind: u8,
    /// `CTL_SWITCH`: the policy to switch to (`PolicyKind::code`).
    pub policy: u8,
    /// `Command`: the body velocity `[vx, vy, wz]` (m/s, m/s, rad/s), see [`crate::velocity`].
    pub velocity: crate::velocity::Velocity,
    /// `Command`: how long the command holds without being sent again, ms, after which the
    /// coordinator commands a stop (a dead-man for teleop: `ctl drive`); 0: until replaced.
    pub lease_ms: u32,
}

/// The coordinator's answer to the control client.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "bus", derive(ZeroCopySend), type_name("hexapod::CtlReply"))]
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
    /// The last full window (about 1 s) of the figures below: its length, s, and its rate.
    pub window_s: f32,
    pub window_steps_per_second: f32,
    /// Per leg, in the window: the largest command send → simulator receive, µs (p50 and p99
    /// are `latency_p50_us`, `latency_p99_us`), and decisions per second (`rate_divider`).
    pub latency_max_us: [f32; LEG_COUNT],
    pub leg_rate_hz: [f32; LEG_COUNT],
    /// State published → coordinator receive, µs: p50, p99, max of the window.
    pub state_latency_us: [f32; 3],
    /// The coordinator's step (state received → step info sent), µs: p50, p99, max.
    pub coordinator_step_us: [f32; 3],
    /// Per leg, since the start: commands lost, deadlines missed, and states published with
    /// the leg's command older than `stepping.late_after_steps`.
    pub command_drops: [u64; LEG_COUNT],
    pub deadline_misses: [u64; LEG_COUNT],
    pub late_steps: [u64; LEG_COUNT],
    /// 1 once a stop was requested.
    pub stopping: u8,
    /// The policy in force (`PolicyKind::encode`: none in a scripted run).
    pub policy: u8,
    /// A switch waiting for the episode boundary (`PolicyKind::encode`).
    pub pending_policy: u8,
    /// `CTL_SWITCH` refused (not a DDPG run, unknown policy): 1.
    pub refused: u8,
    /// The body velocity commanded at the next step, `[vx, vy, wz]` (m/s, m/s, rad/s).
    pub velocity: crate::velocity::Velocity,
    /// The torso's velocity in its heading frame, smoothed over about half a second of
    /// states (`crate::velocity::MeasuredVelocity`).
    pub measured: crate::velocity::Velocity,
}

/// Largest observation a learning leg sends in a transition.
pub const MAX_OBS: usize = 32;
/// Largest action of a leg.
pub const MAX_ACT: usize = 3;
/// Largest actor a group leader sends to its members (obs 32, hidden 64, act 3 fits).
pub const MAX_PARAMS: usize = 8192;

/// One leg's experience of a step, sent to its group's leader, who learns from the pooled
/// transitions of the group.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(
    feature = "bus",
    derive(ZeroCopySend),
    type_name("hexapod::Transition")
)]
#[repr(C)]
pub struct Transition {
    /// The step the transition ends at (its reward came with that step).
    pub stamp: Stamp,
    /// `BodyState::seq` of that step.
    pub seq: u64,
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
            seq: 0,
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
#[derive(Clone, Copy, Debug)]
#[cfg_attr(
    feature = "bus",
    derive(ZeroCopySend),
    type_name("hexapod::PolicyWeights")
)]
#[repr(C)]
pub struct PolicyWeights {
    pub stamp: Stamp,
    /// Run-wide control step count from which members act with these weights.
    pub valid_from: u64,
    pub group: u8,
    pub len: u32,
    pub values: [f32; MAX_PARAMS],
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The step info's size is a wire and bus log fact: it changed with the velocity command
    /// (bus log format 4), and changes only with a format of its own.
    #[test]
    fn the_step_info_keeps_its_size() {
        assert_eq!(std::mem::size_of::<StepInfo>(), 176);
        assert_eq!(crate::bus_log::VERSION, 4);
    }

    #[test]
    fn codes_round_trip_and_unknown_ones_name_the_field() {
        for &end in StepEnd::ALL {
            assert_eq!(StepEnd::try_from(end.code()), Ok(end));
        }
        for &c in ControlCommand::ALL {
            assert_eq!(ControlCommand::try_from(c.code()), Ok(c));
        }
        assert_eq!(ControlCommand::Start.code(), 1);
        assert_eq!(
            ControlCommand::try_from(0).unwrap_err().field,
            "Control::command"
        );
        let e = StepEnd::try_from(9).unwrap_err().to_string();
        assert_eq!(e, "StepInfo::end: unknown code 9");
        for p in [
            Process::Sim,
            Process::Leg(Leg::R3),
            Process::Coordinator,
            Process::Recorder,
        ] {
            assert_eq!(Process::try_from(p.code()), Ok(p));
        }
        assert_eq!(Process::try_from(9).unwrap_err().field, "Ready::process");
        assert_eq!(CtlKind::try_from(2), Ok(CtlKind::Switch));
    }
}
