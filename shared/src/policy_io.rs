//! What each policy's controller sees and what its actions mean: the features it is given,
//! in a fixed order with a name each, and the joint commands an action in [-1, 1] stands for.
//! Legs (decentralized policies) and the coordinator (centralized) share these definitions,
//! and a policy switch uses the names to carry weights from one policy's network to another's.

pub use crate::controller_config::POSITION_RANGE;
use crate::messages::{BodyState, NEIGHBOUR_MESSAGE_LEN};
pub use crate::policy::{CENTRAL_OBS, MAX_NEIGHBOURS};
use crate::policy::{Decider, Policy, PolicyKind};
use crate::run_config::RunConfig;
use crate::{Actuation, JOINTS_PER_LEG, JointKind, LEG_COUNT, Leg, NUM_JOINTS};

/// Servo targets of the standing pose (coxa, femur, tibia), around which position actions
/// move the joints.
pub const STANDING: [f32; JOINTS_PER_LEG] = [0.0, 0.3, -0.2];
/// Velocities are observed in units of the servo's no-load speed, rad/s.
pub const SPEED_SCALE: f32 = 6.2;
/// Torque on a held joint (single-leg's coxa, torque actuation): a soft PD at the control rate.
const HOLD_KP: f32 = 1.0;
const HOLD_KD: f32 = 0.05;

/// What one leg may see at a step: its own joints, the torso values it is allowed, its
/// neighbours' messages of the previous step, and its group and phase.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Observation {
    /// Simulated seconds since the episode began.
    pub time: f32,
    pub joint_angle: [f32; JOINTS_PER_LEG],
    pub joint_velocity: [f32; JOINTS_PER_LEG],
    /// Each joint's torque, N·m (on the robot: its servo's load times the stall torque).
    pub joint_torque: [f32; JOINTS_PER_LEG],
    pub torso_height: f32,
    pub roll: f32,
    pub pitch: f32,
    /// The torso's yaw, rad: the heading away from the initial one (0).
    pub yaw: f32,
    pub foot_contact: bool,
    /// Messages of the neighbours from the previous step, in `Leg::neighbours` order; zero
    /// when a neighbour has not spoken yet in this episode.
    pub neighbours: [[f32; NEIGHBOUR_MESSAGE_LEN]; MAX_NEIGHBOURS],
    /// Controller group and gait phase offset (cycles) of this leg, as the coordinator last
    /// announced them.
    pub group: u8,
    pub phase: f32,
    /// The body velocity commanded at this step (`[commands]`), as the coordinator announced it.
    pub velocity: crate::velocity::Velocity,
}

/// Size of the centralized observation with the robot's senses (18 loads, 6 contacts), the
/// yaw, a phase clock and a velocity command.
pub const MAX_CENTRAL_OBS: usize = CENTRAL_OBS + NUM_JOINTS + LEG_COUNT + 3 + 3;

/// How a policy's controller is posed: the features it sees, in order and by name, and what
/// its actions in [-1, 1] mean. Built from the run config ([`Posing::new`]); the paper's
/// stand-up uses [`Posing::plain`]: no phase clock, no mirroring, ±[`POSITION_RANGE`].
#[derive(Clone, Copy, Debug)]
pub struct Posing {
    pub policy: &'static dyn Policy,
    pub goal_height: f32,
    /// Gait period of the phase clock, s (`None`: no clock features).
    pub clock: Option<f32>,
    /// Right legs see and act mirrored (per-leg policies only).
    pub mirror: bool,
    /// The controllers see the torso's yaw (feature `yaw`).
    pub heading: bool,
    /// The controllers see the commanded body velocity (`[commands]`: features `command.vx`,
    /// `command.vy`, `command.wz`).
    pub commands: bool,
    /// The controllers act on the robot's senses (`controller.observe = "robot"`): they also
    /// see their joints' loads and their feet's contact, and the state they are given is the
    /// one the robot measures (`robot::estimate::Senses`).
    pub robot: bool,
    /// Position actuation: an action of ±1 moves each joint's target this far, rad.
    pub range: [f32; JOINTS_PER_LEG],
    pub actuation: Actuation,
    /// Stall torque, N·m (torque actuation: an action of ±1 is ± this).
    pub stall: f32,
}

impl Posing {
    /// The posing of `policy` in a run of `config` (`controller.phase_clock`, `mirror`,
    /// `action_range`; the task's goal height; the actuation).
    pub fn new(config: &RunConfig, policy: PolicyKind) -> Posing {
        Posing::of(config, policy.policy())
    }

    /// [`Posing::new`] for any [`Policy`].
    pub fn of(config: &RunConfig, policy: &'static dyn Policy) -> Posing {
        let c = &config.controller;
        Posing {
            policy,
            goal_height: config.task.goal_height,
            clock: c.phase_clock.then_some(c.gait_period),
            mirror: c.mirror && policy.decider() == Decider::Legs,
            heading: c.heading,
            commands: config.commands.is_some(),
            robot: c.observe == crate::controller_config::Observe::Robot,
            range: c.action_range,
            actuation: config.sim.actuation,
            stall: config.sim.servo.stall_torque,
        }
    }

    /// The posing of `policy` under the default config: the paper's features and range.
    pub fn plain(policy: PolicyKind) -> Posing {
        Posing::new(&RunConfig::default(), policy)
    }

    /// Size of the observation and of the action.
    pub fn dims(&self) -> (usize, usize) {
        let clock = if self.clock.is_some() { 2 } else { 0 }
            + usize::from(self.heading)
            + if self.commands { 3 } else { 0 };
        let (obs, act) = self.policy.dims(self.robot);
        (obs + clock, act)
    }

    /// -1 for a right leg under mirroring, else 1: the sign of its coxa and roll.
    pub fn side(&self, leg: Leg) -> f32 {
        if self.mirror && !leg.is_left() {
            -1.0
        } else {
            1.0
        }
    }

    /// The clock features at `time` s for a leg `offset` cycles ahead, if there is a clock.
    fn clock_features(&self, time: f32, offset: f32) -> Option<[f32; 2]> {
        self.clock.map(|period| {
            let angle = std::f32::consts::TAU * (time / period + offset).rem_euclid(1.0);
            let (s, c) = angle.sin_cos();
            [s, c]
        })
    }

    /// The name of every feature, in order (`femur.q`, `L1.tibia.v`, `height`, `phase.sin`,
    /// `n0.2` for value 2 of the first neighbour's message, …).
    pub fn feature_names(&self) -> Vec<String> {
        let policy = self.policy;
        let torso = ["height", "roll", "pitch"].map(String::from);
        let robot = self.robot;
        let joints = |legs: &[Option<Leg>], kinds: &[JointKind]| -> Vec<String> {
            let prefix = |l: &Option<Leg>| l.map(|l| format!("{l}.")).unwrap_or_default();
            let of = |what: &'static str| {
                legs.iter().flat_map(move |l| {
                    kinds
                        .iter()
                        .map(move |k| format!("{}{}.{what}", prefix(l), k.name()))
                })
            };
            let loads = of("load").filter(|_| robot);
            of("q").chain(of("v")).chain(loads).collect()
        };
        let mut names = match policy.decider() {
            Decider::Coordinator => {
                // All angles, then all velocities (then all loads), leg-major like `BodyState`.
                let legs: Vec<_> = Leg::ALL.into_iter().map(Some).collect();
                joints(&legs, &JointKind::ALL)
            }
            Decider::Legs => joints(&[None], policy.joints()),
        };
        names.extend(torso);
        if robot {
            match policy.decider() {
                Decider::Coordinator => {
                    names.extend(Leg::ALL.map(|l| format!("{l}.contact")));
                }
                Decider::Legs => names.push("contact".into()),
            }
        }
        if self.heading {
            names.push("yaw".into());
        }
        if self.clock.is_some() {
            names.extend(["phase.sin", "phase.cos"].map(String::from));
        }
        if self.commands {
            names.extend(["command.vx", "command.vy", "command.wz"].map(String::from));
        }
        if policy.hears_neighbours() {
            for n in 0..MAX_NEIGHBOURS {
                names.extend((0..NEIGHBOUR_MESSAGE_LEN).map(|i| format!("n{n}.{i}")));
            }
        }
        names
    }

    /// The name of every action (`femur`, `L2.coxa`, …).
    pub fn action_names(&self) -> Vec<String> {
        match self.policy.decider() {
            Decider::Coordinator => Leg::ALL
                .into_iter()
                .flat_map(|l| JointKind::ALL.map(|k| format!("{l}.{}", k.name())))
                .collect(),
            Decider::Legs => self
                .policy
                .joints()
                .iter()
                .map(|k| k.name().to_string())
                .collect(),
        }
    }

    /// The features `leg` sees (a per-leg policy), into `out` (its first `dims().0` values).
    pub fn features(&self, leg: Leg, obs: &Observation, out: &mut [f32]) -> usize {
        let mut n = 0;
        let mut put = |v: f32| {
            out[n] = v;
            n += 1;
        };
        let side = self.side(leg);
        let sign = |k: &JointKind| if *k == JointKind::Coxa { side } else { 1.0 };
        let kinds = self.policy.joints();
        kinds
            .iter()
            .for_each(|k| put(sign(k) * obs.joint_angle[k.index()]));
        kinds
            .iter()
            .for_each(|k| put(sign(k) * obs.joint_velocity[k.index()] / SPEED_SCALE));
        if self.robot {
            kinds
                .iter()
                .for_each(|k| put(sign(k) * obs.joint_torque[k.index()] / self.stall));
        }
        put(obs.torso_height / self.goal_height);
        put(side * obs.roll);
        put(obs.pitch);
        if self.robot {
            put(f32::from(u8::from(obs.foot_contact)));
        }
        if self.heading {
            put(side * obs.yaw);
        }
        if let Some(clock) = self.clock_features(obs.time, obs.phase) {
            clock.into_iter().for_each(&mut put);
        }
        if self.commands {
            // Mirrored like the roll: a right leg sees a left turn and step as the left sees
            // a right one.
            let [vx, vy, wz] = obs.velocity;
            [vx, side * vy, side * wz].into_iter().for_each(&mut put);
        }
        if self.policy.hears_neighbours() {
            obs.neighbours.iter().flatten().for_each(|&v| put(v));
        }
        n
    }

    /// The centralized policy's features: the whole body state (and the first tripod's
    /// clock, and `velocity`, the command of this state), into `out` (`dims().0` values).
    pub fn central_features(
        &self,
        state: &BodyState,
        velocity: &crate::velocity::Velocity,
        out: &mut [f32],
    ) -> usize {
        out[..NUM_JOINTS].copy_from_slice(&state.joint_angle);
        for (o, v) in out[NUM_JOINTS..2 * NUM_JOINTS]
            .iter_mut()
            .zip(&state.joint_velocity)
        {
            *o = v / SPEED_SCALE;
        }
        let mut n = 2 * NUM_JOINTS;
        if self.robot {
            for (o, t) in out[n..n + NUM_JOINTS].iter_mut().zip(&state.joint_torque) {
                *o = t / self.stall;
            }
            n += NUM_JOINTS;
        }
        out[n] = state.torso_position[2] / self.goal_height;
        out[n + 1] = state.torso_rpy[0];
        out[n + 2] = state.torso_rpy[1];
        n += 3;
        if self.robot {
            for (o, c) in out[n..n + LEG_COUNT].iter_mut().zip(&state.foot_contact) {
                *o = f32::from(*c);
            }
            n += LEG_COUNT;
        }
        if self.heading {
            out[n] = state.torso_rpy[2];
            n += 1;
        }
        if let Some(clock) = self.clock_features(state.sim_time.secs() as f32, 0.0) {
            out[n..n + 2].copy_from_slice(&clock);
            n += 2;
        }
        if self.commands {
            out[n..n + 3].copy_from_slice(velocity);
            n += 3;
        }
        n
    }

    /// The command of one joint for an action in [-1, 1], or for a held joint (`None`).
    fn joint_command(
        &self,
        kind: JointKind,
        action: Option<f32>,
        angle: f32,
        velocity: f32,
    ) -> f32 {
        let j = kind.index();
        match (self.actuation, action) {
            (Actuation::Torque, Some(a)) => a * self.stall,
            (Actuation::Position, Some(a)) => STANDING[j] + a * self.range[j],
            (Actuation::Torque, None) => HOLD_KP * (STANDING[j] - angle) - HOLD_KD * velocity,
            (Actuation::Position, None) => STANDING[j],
        }
    }

    /// `leg`'s joint commands for a per-leg policy's action (mirrored back on the right).
    pub fn commands(
        &self,
        leg: Leg,
        obs: &Observation,
        action: &[f32],
        out: &mut [f32; JOINTS_PER_LEG],
    ) {
        let kinds = self.policy.joints();
        let side = self.side(leg);
        for kind in JointKind::ALL {
            let sign = if kind == JointKind::Coxa { side } else { 1.0 };
            let a = kinds
                .iter()
                .position(|&k| k == kind)
                .map(|i| sign * action[i]);
            let j = kind.index();
            out[j] = self.joint_command(kind, a, obs.joint_angle[j], obs.joint_velocity[j]);
        }
    }

    /// Every leg's joint commands for a centralized action (18 values, leg-major).
    pub fn central_commands(
        &self,
        state: &BodyState,
        action: &[f32],
        out: &mut [[f32; JOINTS_PER_LEG]; LEG_COUNT],
    ) {
        for (leg, commands) in out.iter_mut().enumerate() {
            for kind in JointKind::ALL {
                let j = leg * JOINTS_PER_LEG + kind.index();
                commands[kind.index()] = self.joint_command(
                    kind,
                    Some(action[j]),
                    state.joint_angle[j],
                    state.joint_velocity[j],
                );
            }
        }
    }
}

/// For every input of `to`, the index of the same input in `from` (None: new input).
pub fn name_map(from: &[String], to: &[String]) -> Vec<Option<usize>> {
    to.iter()
        .map(|name| from.iter().position(|n| n == name))
        .collect()
}

/// A first-order low-pass on joint commands (`controller.action_filter`):
/// `c ← a·c + (1 − a)·command`; each episode starts from its first command.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LowPass<const N: usize> {
    a: f32,
    last: Option<[f32; N]>,
}

impl<const N: usize> LowPass<N> {
    pub fn new(a: f32) -> LowPass<N> {
        LowPass { a, last: None }
    }

    /// Filters `command` in place (no change at all when `a` is 0).
    pub fn apply(&mut self, command: &mut [f32; N]) {
        if self.a == 0.0 {
            return;
        }
        if let Some(last) = &self.last {
            for (c, l) in command.iter_mut().zip(last) {
                *c = self.a * l + (1.0 - self.a) * *c;
            }
        }
        self.last = Some(*command);
    }

    /// A new episode.
    pub fn reset(&mut self) {
        self.last = None;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn plain(p: PolicyKind) -> Posing {
        Posing::plain(p)
    }

    /// `policy` with the phase clock (1 s), mirroring and walk-learn's action box.
    fn walking(policy: PolicyKind) -> Posing {
        let mut c = RunConfig::default();
        c.controller.phase_clock = true;
        c.controller.mirror = true;
        c.controller.heading = true;
        c.controller.action_range = [0.4, 0.5, 0.5];
        c.sim.actuation = Actuation::Position;
        Posing::new(&c, policy)
    }

    /// With `[commands]`, every controller sees the commanded velocity by name, a right leg
    /// mirrored (its sideways speed and yaw rate the other way round).
    #[test]
    fn commanded_velocity_features_are_named_and_mirrored() {
        let mut c = RunConfig::default();
        c.controller.mirror = true;
        c.commands = Some(crate::velocity::CommandsConfig::default());
        for p in PolicyKind::ALL {
            let with = Posing::new(&c, p);
            let without = plain(p);
            assert_eq!(with.dims().0, without.dims().0 + 3, "{p}");
            let names = with.feature_names();
            assert_eq!(names.len(), with.dims().0, "{p}");
            let at = names.iter().position(|n| n == "command.vx").unwrap();
            assert_eq!(names[at + 1..at + 3], ["command.vy", "command.wz"], "{p}");
            if p == PolicyKind::Centralized {
                let mut x = [0.0; MAX_CENTRAL_OBS];
                let n = with.central_features(&BodyState::default(), &[0.2, 0.1, -0.5], &mut x);
                assert_eq!((n, &x[at..at + 3]), (with.dims().0, &[0.2, 0.1, -0.5][..]));
                continue;
            }
            let obs = Observation {
                velocity: [0.2, 0.1, -0.5],
                ..Observation::default()
            };
            let mut x = [0.0; crate::messages::MAX_OBS];
            assert_eq!(with.features(Leg::L1, &obs, &mut x), with.dims().0);
            assert_eq!(x[at..at + 3], [0.2, 0.1, -0.5], "{p}");
            with.features(Leg::R1, &obs, &mut x);
            assert_eq!(x[at..at + 3], [0.2, -0.1, 0.5], "{p}: mirrored");
        }
    }

    #[test]
    fn names_match_dims_and_features() {
        for p in PolicyKind::ALL {
            for posing in [plain(p), walking(p)] {
                let (o, a) = posing.dims();
                assert_eq!(posing.feature_names().len(), o, "{p}");
                assert_eq!(posing.action_names().len(), a, "{p}");
            }
        }
        let obs = Observation {
            joint_angle: [0.1, 0.2, 0.3],
            joint_velocity: [6.2, 0.0, -6.2],
            torso_height: 0.055,
            ..Observation::default()
        };
        let mut x = [0.0; 32];
        let single = plain(PolicyKind::SingleLeg);
        assert_eq!(single.features(Leg::L1, &obs, &mut x), 7);
        assert_eq!(&x[..7], &[0.2, 0.3, 0.0, -1.0, 0.5, 0.0, 0.0]);
        assert_eq!(
            single.feature_names()[..4],
            ["femur.q", "tibia.q", "femur.v", "tibia.v"]
        );
        let tripod = plain(PolicyKind::Tripod);
        assert_eq!(tripod.features(Leg::R1, &obs, &mut x), 9);
        assert_eq!(&x[..6], &[0.1, 0.2, 0.3, 1.0, 0.0, -1.0]);
        let central = plain(PolicyKind::Centralized);
        assert_eq!(central.feature_names()[19], "L1.femur.v");
        let mut state = BodyState::default();
        state.joint_velocity[1] = 3.1;
        let mut c = [0.0; MAX_CENTRAL_OBS];
        assert_eq!(
            central.central_features(&state, &[0.0; 3], &mut c),
            CENTRAL_OBS
        );
        assert_eq!(c[19], 0.5);
        state.torso_rpy[2] = 0.3;
        assert_eq!(
            walking(PolicyKind::Centralized).central_features(&state, &[0.0; 3], &mut c),
            CENTRAL_OBS + 3
        );
        assert_eq!(
            c[CENTRAL_OBS..CENTRAL_OBS + 3],
            [0.3, 0.0, 1.0],
            "yaw, then phase 0 at t = 0"
        );
    }

    /// `policy` with the phase clock and mirroring, acting on the robot's senses.
    fn on_the_robot(policy: PolicyKind) -> Posing {
        let mut c = RunConfig::default();
        c.controller.phase_clock = true;
        c.controller.mirror = true;
        c.controller.observe = crate::controller_config::Observe::Robot;
        c.sim.actuation = Actuation::Position;
        Posing::new(&c, policy)
    }

    #[test]
    fn on_the_robot_a_controller_sees_its_loads_and_contact_and_no_yaw() {
        for p in PolicyKind::ALL {
            let posing = on_the_robot(p);
            let names = posing.feature_names();
            assert_eq!(names.len(), posing.dims().0, "{p}");
            assert!(!names.iter().any(|n| n.contains("yaw")), "{p}: {names:?}");
            assert!(
                names.iter().any(|n| n.contains("contact")),
                "{p}: {names:?}"
            );
        }
        let tripod = on_the_robot(PolicyKind::Tripod);
        assert_eq!(
            tripod.feature_names(),
            [
                "coxa.q",
                "femur.q",
                "tibia.q",
                "coxa.v",
                "femur.v",
                "tibia.v",
                "coxa.load",
                "femur.load",
                "tibia.load",
                "height",
                "roll",
                "pitch",
                "contact",
                "phase.sin",
                "phase.cos"
            ]
        );
        let obs = Observation {
            joint_torque: [0.15, -0.3, 0.75],
            torso_height: 0.11,
            foot_contact: true,
            ..Observation::default()
        };
        let mut x = [0.0; 32];
        assert_eq!(tripod.features(Leg::R2, &obs, &mut x), 15);
        // Loads as shares of the 1.5 N·m stall torque, the right coxa's mirrored.
        assert_eq!(&x[6..9], &[-0.1, -0.2, 0.5]);
        assert_eq!(x[12], 1.0, "the foot stands");
        let central = on_the_robot(PolicyKind::Centralized);
        let mut state = BodyState::default();
        state.joint_torque[17] = 0.75;
        state.foot_contact[5] = 1;
        let mut c = [0.0; MAX_CENTRAL_OBS];
        assert_eq!(
            central.central_features(&state, &[0.0; 3], &mut c),
            central.dims().0
        );
        let names = central.feature_names();
        let at = |name: &str| names.iter().position(|n| n == name).unwrap();
        assert_eq!(c[at("R3.tibia.load")], 0.5);
        assert_eq!(c[at("R3.contact")], 1.0);
        assert_eq!(c[at("L1.contact")], 0.0);
    }

    #[test]
    fn the_two_tripods_clocks_are_half_a_cycle_apart() {
        let posing = walking(PolicyKind::Tripod);
        let names = posing.feature_names();
        let (s, c) = (
            names.iter().position(|n| n == "phase.sin").unwrap(),
            names.iter().position(|n| n == "phase.cos").unwrap(),
        );
        let offsets = crate::policy::phase_offsets();
        let mut a = [0.0; 32];
        let mut b = [0.0; 32];
        for t in [0.0f32, 0.13, 0.5, 0.77, 2.31] {
            let obs = |leg: Leg| Observation {
                time: t,
                phase: offsets[leg.index()],
                ..Observation::default()
            };
            posing.features(Leg::L1, &obs(Leg::L1), &mut a);
            posing.features(Leg::R1, &obs(Leg::R1), &mut b);
            assert!(
                (a[s] + b[s]).abs() < 1e-5 && (a[c] + b[c]).abs() < 1e-5,
                "t = {t}"
            );
            let expected = (std::f32::consts::TAU * t).sin_cos();
            assert!((a[s] - expected.0).abs() < 1e-4 && (a[c] - expected.1).abs() < 1e-4);
            // L1, R2, L3 share a phase.
            posing.features(Leg::R2, &obs(Leg::R2), &mut b);
            assert!((a[s] - b[s]).abs() < 1e-6 && (a[c] - b[c]).abs() < 1e-6);
        }
    }

    #[test]
    fn mirrored_legs_give_mirrored_commands_for_mirrored_inputs() {
        let posing = walking(PolicyKind::Tripod);
        let left = Observation {
            joint_angle: [0.2, 0.4, -0.1],
            joint_velocity: [1.0, -2.0, 0.5],
            torso_height: 0.1,
            roll: 0.05,
            pitch: -0.02,
            yaw: 0.1,
            ..Observation::default()
        };
        // The right leg in the mirror image of the left one's situation.
        let right = Observation {
            joint_angle: [-0.2, 0.4, -0.1],
            joint_velocity: [-1.0, -2.0, 0.5],
            roll: -0.05,
            yaw: -0.1,
            ..left
        };
        let (mut a, mut b) = ([0.0; 32], [0.0; 32]);
        let n = posing.features(Leg::L2, &left, &mut a);
        posing.features(Leg::R2, &right, &mut b);
        assert_eq!(a[..n], b[..n], "the same features on both sides");
        // The same action means the mirrored command.
        let action = [0.5, -0.25, 1.0];
        let (mut cl, mut cr) = ([0.0; 3], [0.0; 3]);
        posing.commands(Leg::L2, &left, &action, &mut cl);
        posing.commands(Leg::R2, &right, &action, &mut cr);
        assert_eq!(cl, [0.2, STANDING[1] - 0.125, STANDING[2] + 0.5]);
        assert_eq!(cr, [-cl[0], cl[1], cl[2]]);
        // Without mirroring, the right leg sees its own angles.
        plain(PolicyKind::Tripod).features(Leg::R2, &right, &mut b);
        assert_eq!(b[0], -0.2);
    }

    #[test]
    fn single_leg_features_embed_into_tripod_by_name() {
        let map = name_map(
            &plain(PolicyKind::SingleLeg).feature_names(),
            &plain(PolicyKind::Tripod).feature_names(),
        );
        assert_eq!(
            map,
            [
                None,
                Some(0),
                Some(1),
                None,
                Some(2),
                Some(3),
                Some(4),
                Some(5),
                Some(6)
            ]
        );
        let actions = name_map(
            &plain(PolicyKind::SingleLeg).action_names(),
            &plain(PolicyKind::Tripod).action_names(),
        );
        assert_eq!(actions, [None, Some(0), Some(1)]);
    }

    #[test]
    fn actions_map_to_torques_or_targets_and_single_leg_holds_its_coxa() {
        let obs = Observation::default();
        let mut c = [0.0; 3];
        let torque = |p| Posing {
            actuation: Actuation::Torque,
            stall: 1.5,
            ..plain(p)
        };
        let position = |p| Posing {
            actuation: Actuation::Position,
            ..plain(p)
        };
        torque(PolicyKind::SingleLeg).commands(Leg::L1, &obs, &[1.0, -0.5], &mut c);
        assert_eq!(c[1..], [1.5, -0.75]);
        assert!(
            c[0].abs() < 1e-6,
            "coxa at its standing angle needs no holding torque"
        );
        position(PolicyKind::Tripod).commands(Leg::L1, &obs, &[0.0, 1.0, -1.0], &mut c);
        assert_eq!(
            c,
            [
                STANDING[0],
                STANDING[1] + POSITION_RANGE,
                STANDING[2] - POSITION_RANGE
            ]
        );
        let mut all = [[0.0; 3]; LEG_COUNT];
        let mut action = [0.0; NUM_JOINTS];
        action[3 * 4 + 2] = 1.0; // R2 tibia
        position(PolicyKind::Centralized).central_commands(
            &BodyState::default(),
            &action,
            &mut all,
        );
        assert_eq!(
            all[4],
            [STANDING[0], STANDING[1], STANDING[2] + POSITION_RANGE]
        );
        assert_eq!(all[0], STANDING);
    }

    #[test]
    fn the_low_pass_starts_at_the_first_command_and_follows_the_others() {
        let mut f = LowPass::<2>::new(0.75);
        let mut c = [1.0, -1.0];
        f.apply(&mut c);
        assert_eq!(c, [1.0, -1.0]);
        let mut c = [0.0, 1.0];
        f.apply(&mut c);
        assert_eq!(c, [0.75, -0.5]);
        f.reset();
        let mut c = [0.0, 1.0];
        f.apply(&mut c);
        assert_eq!(c, [0.0, 1.0]);
    }
}
