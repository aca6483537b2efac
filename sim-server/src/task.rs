//! The simulator's side of the run without I/O: its [`Step`] takes one message (a leg's
//! command, the coordinator's step info) or one tick of the wall clock, at the time the shell
//! received it, and says what follows from it (physics run, a state to publish, the run over).
//! `sim-server serve` is the shell around it: it receives, calls `step`, and publishes; the
//! tests drive it with constructed messages.
//!
//! Lockstep: from step k the simulator steps (or resets) only once it holds the six commands of
//! step k and `StepInfo{k}`; the message that completes the set runs the physics. Real time: each
//! [`SimInput::Tick`] is one physics step on the wall clock; every command acts from the first
//! physics step after it arrives (plus its injected delay), and a state is due at the end of each
//! control period.

use crate::command_path::{Arrival, CommandPath};
use crate::sim::JointMode;
use crate::{RobotModel, SensorState, Simulation};
use shared::clock::Monotonic;
use shared::latency::{LatencyStats, LatencySummary, SimLatencyReport};
use shared::messages::{BodyState, LegCommand, Stamp, StepEnd, StepInfo, UnknownCode};
use shared::run_config::SteppingMode;
use shared::scenario::{Fault, FaultMode};
use shared::{ConfigError, LEG_COUNT, Leg, RunConfig, Step};

/// What the simulator is told (the step's `at` is when it was received, or for a tick when it
/// fell due).
#[derive(Clone, Copy, Debug)]
pub enum SimInput {
    /// A leg's command.
    Command(LegCommand),
    /// The coordinator's word on a step.
    StepInfo(StepInfo),
    /// Real time: the next physics step is due.
    Tick,
}

/// What followed from an input.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct SimOutput {
    /// Physics steps run.
    pub physics_steps: u64,
    /// A new state is ready: [`SimTask::publish`] stamps and hands it out.
    pub publish: bool,
    /// The episode ended (the state to publish, if any, is the next episode's first).
    pub episode_over: bool,
    /// The run's last episode is over: no state follows.
    pub run_over: bool,
}

/// Why the simulator cannot go on.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    #[error(
        "the physics blew up in episode {episode} at step {step}: {what} (check the sim, servo \
         and controller settings of the run)"
    )]
    BlowUp {
        episode: u64,
        step: u64,
        what: String,
    },
    #[error(transparent)]
    BadMessage(#[from] UnknownCode),
}

/// Lockstep: what the simulator needs before it leaves step k of an episode, the six legs'
/// commands and the coordinator's word on the step.
#[derive(Clone, Debug)]
struct Gather {
    episode: u64,
    step: u64,
    have: [Option<Arrival>; LEG_COUNT],
    end: Option<StepEnd>,
}

impl Gather {
    fn new(episode: u64, step: u64) -> Gather {
        Gather {
            episode,
            step,
            have: [None; LEG_COUNT],
            end: None,
        }
    }

    fn complete(&self) -> bool {
        self.end.is_some() && self.have.iter().all(Option::is_some)
    }
}

/// Real time: physics steps since the start and since the episode began, and the wall clock
/// the run keeps to.
#[derive(Clone, Debug)]
struct Clock {
    /// Physics steps run since the start.
    done: u64,
    /// Physics step of the episode that is next.
    now: u64,
    /// The coordinator has ended the episode (acted on at the end of the control period).
    ended: bool,
    /// When the first state went out.
    start: Monotonic,
    dt_ns: u64,
}

// A new `Gather` every step: boxing it would allocate on the hot path.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug)]
enum Mode {
    Lockstep(Gather),
    RealTime(Clock),
}

/// Latency measured by the simulator (the physics time is the shell's: the task reads no clock).
struct Latencies {
    /// Leg send → simulator receive, per leg.
    command: [LatencyStats; LEG_COUNT],
    /// State published → last command of the step received.
    round: LatencyStats,
    /// States published with a leg's command older than `late_after_steps`, per leg.
    late: [u64; LEG_COUNT],
    /// Real time: how late the state of a control period went out against the wall clock.
    publish_lateness: LatencyStats,
}

/// The simulator's step on one input.
impl Step for SimTask {
    type Input<'a> = SimInput;
    type Output = SimOutput;
    type Error = SimError;

    fn step(
        &mut self,
        at: Monotonic,
        input: &SimInput,
        out: &mut SimOutput,
    ) -> Result<(), SimError> {
        *out = match *input {
            SimInput::Command(command) => {
                self.command(&command, at);
                self.advance_lockstep(at)?
            }
            SimInput::StepInfo(info) => {
                self.step_info(&info)?;
                self.advance_lockstep(at)?
            }
            SimInput::Tick => self.tick(at)?,
        };
        Ok(())
    }
}

/// The simulator of one run: physics, command path, episode bookkeeping and the state it
/// publishes next.
pub struct SimTask {
    config: RunConfig,
    sim: Simulation,
    path: CommandPath,
    latencies: Latencies,
    state: BodyState,
    episode: u64,
    step: u64,
    substeps: u64,
    mode: Mode,
    /// When the last state went out.
    published: Monotonic,
    /// Each leg's fault (`[faults.<leg>]`).
    faults: [Option<Fault>; LEG_COUNT],
    /// The coordinator said the episode under way is the run's last (`StepInfo::run_over`).
    run_ends: bool,
}

impl SimTask {
    /// The simulator of the run `config` (its `[terrain]` and `[faults]` refused if bad).
    pub fn new(config: &RunConfig, model: RobotModel) -> Result<SimTask, ConfigError> {
        config.terrain.validate()?;
        let faults = config.faults()?;
        let mut sim = Simulation::new(config.sim.clone(), model);
        if let Some(grid) = config.terrain.grid() {
            sim = sim.with_terrain(Some(grid));
        }
        let episode = config.first_episode;
        let mode = match config.stepping.mode {
            SteppingMode::Lockstep => Mode::Lockstep(Gather::new(episode, 0)),
            SteppingMode::RealTime => Mode::RealTime(Clock {
                done: 0,
                now: 0,
                ended: false,
                start: Monotonic::ZERO,
                dt_ns: (config.sim.dt * 1e9).round() as u64,
            }),
        };
        Ok(SimTask {
            config: config.clone(),
            sim,
            path: CommandPath::new(config),
            latencies: Latencies {
                command: std::array::from_fn(|_| LatencyStats::new()),
                round: LatencyStats::new(),
                late: [0; LEG_COUNT],
                publish_lateness: LatencyStats::new(),
            },
            state: BodyState::default(),
            episode,
            step: 0,
            substeps: config.sim.substeps() as u64,
            mode,
            published: Monotonic::ZERO,
            faults,
            run_ends: false,
        })
    }

    /// Starts the run at `at` (real time: the wall clock's origin): the first episode's
    /// initial state is ready to publish.
    pub fn start(&mut self, at: Monotonic) -> Result<SimOutput, SimError> {
        if let Mode::RealTime(clock) = &mut self.mode {
            clock.start = at;
        }
        self.reset();
        self.prepare_state()?;
        Ok(SimOutput {
            publish: true,
            ..SimOutput::default()
        })
    }

    /// Real time: whether a physics step is due at `at` (false in lockstep).
    pub fn physics_due(&self, at: Monotonic) -> bool {
        match &self.mode {
            Mode::RealTime(c) => at.since(c.start) / c.dt_ns > c.done,
            Mode::Lockstep(_) => false,
        }
    }

    /// The state to publish, stamped as sent at `sent`; the task counts it as published.
    pub fn publish(&mut self, sent: Monotonic) -> BodyState {
        self.state.stamp.sent = sent;
        let out = self.state;
        self.state.seq += 1;
        self.published = sent;
        if let Mode::RealTime(c) = &self.mode
            && c.done > 0
        {
            let scheduled = c.start.plus_ns(c.done * c.dt_ns);
            self.latencies
                .publish_lateness
                .record(sent.since(scheduled));
        }
        out
    }

    /// The state published last (or about to be).
    pub fn state(&self) -> &BodyState {
        &self.state
    }

    pub fn sensors(&self) -> &SensorState {
        self.sim.sensors()
    }

    /// Lockstep: who has not sent what the current step needs.
    pub fn missing(&self) -> String {
        let Mode::Lockstep(g) = &self.mode else {
            return String::new();
        };
        let mut missing: Vec<String> = Leg::ALL
            .iter()
            .zip(g.have)
            .filter(|(_, h)| h.is_none())
            .map(|(l, _)| format!("leg-agent {l} (command)"))
            .collect();
        if g.end.is_none() {
            missing.push("coordinator (step info)".into());
        }
        format!(
            "{} for episode {} step {}",
            missing.join(", "),
            g.episode,
            g.step
        )
    }

    /// The simulator's part of `latency.json`, with the physics time the shell measured.
    pub fn latency_report(&self, physics: &PhysicsTime) -> SimLatencyReport {
        let l = &self.latencies;
        let per_leg = |f: &dyn Fn(usize) -> u64| {
            Leg::ALL
                .iter()
                .map(|leg| (leg.name().to_string(), f(leg.index())))
                .collect()
        };
        SimLatencyReport {
            leg_send_to_sim_receive: Leg::ALL
                .iter()
                .map(|leg| (leg.name().to_string(), l.command[leg.index()].summary()))
                .collect(),
            round_state_published_to_last_command: l.round.summary(),
            late_commands: per_leg(&|i| l.late[i]),
            legs: (self.path.report().into_iter())
                .map(|(leg, r)| (leg.name().to_string(), r))
                .collect(),
            real_time_publish_lateness: l.publish_lateness.summary(),
            rejected_commands: self.sim.rejected_commands(),
            physics_per_control_step: physics.summary(),
            physics_us_per_control_step_by_episode: physics.by_episode.clone(),
        }
    }

    /// Starts the current episode: the robot in its initial pose, every servo holding it.
    fn reset(&mut self) {
        let c = &self.config;
        if c.terrain.per_episode {
            self.sim
                .set_terrain(c.terrain.grid_of_episode(self.episode));
        }
        self.sim.reset(
            c.episode.initial_pose,
            c.episode.perturbation,
            c.seed.wrapping_add(self.episode),
        );
        let held = match c.sim.actuation {
            shared::Actuation::Position => self.sim.sensors().joint_angle,
            shared::Actuation::Torque => [0.0; shared::NUM_JOINTS],
        };
        self.path.reset(&held);
        self.sim.set_commands(self.path.applied());
        if let Some(random) = &c.random_faults {
            // Every leg sound again, then this episode's draw.
            for j in shared::Joint::all() {
                self.sim.set_joint_mode(j, JointMode::Active);
                self.sim.set_torque_scale(j, 1.0);
            }
            self.faults = random.of_episode(c.seed, self.episode);
        }
        self.start_faults(0);
    }

    /// The faults that start at control step `step` of the episode; at step 0 (just after a
    /// reset) the legs whose fault starts later are sound again.
    fn start_faults(&mut self, step: u64) {
        for (leg, fault) in Leg::ALL.into_iter().zip(&self.faults) {
            let Some(f) = fault else { continue };
            let joints = shared::Joint::of_leg(leg);
            if step == 0 && f.at_step > 0 {
                for j in joints {
                    self.sim.set_joint_mode(j, JointMode::Active);
                    self.sim.set_torque_scale(j, 1.0);
                }
            }
            if f.at_step != step {
                continue;
            }
            for j in joints {
                match f.mode {
                    FaultMode::Limp => self.sim.set_joint_mode(j, JointMode::Disabled),
                    FaultMode::Locked => self.sim.set_joint_mode(j, JointMode::Locked),
                    FaultMode::Weak => self.sim.set_torque_scale(j, f.torque_scale),
                    FaultMode::Removed => {}
                }
            }
            if f.mode == FaultMode::Removed {
                self.sim.remove_leg(leg);
            }
        }
    }

    /// A leg's command arrived at `at`.
    fn command(&mut self, c: &LegCommand, at: Monotonic) {
        let leg = c.leg as usize;
        let wanted = match &self.mode {
            Mode::Lockstep(g) => (c.episode, c.stamp.step) == (g.episode, g.step),
            Mode::RealTime(_) => c.episode == self.episode,
        };
        if !wanted || leg >= LEG_COUNT {
            return; // a straggler of an earlier step, or no leg of this robot
        }
        let latency_ns = at.since(c.stamp.sent);
        self.latencies.command[leg].record(latency_ns);
        self.state.command_latency_us[leg] = latency_ns as f32 / 1000.0;
        let arrival = Arrival {
            episode: c.episode,
            step: c.stamp.step,
            command: c.command,
            sent: c.stamp.sent,
            latency_ns,
        };
        match &mut self.mode {
            Mode::Lockstep(g) => g.have[leg] = Some(arrival),
            Mode::RealTime(clock) => self.path.offer(leg, &arrival, clock.now),
        }
    }

    fn step_info(&mut self, info: &StepInfo) -> Result<(), SimError> {
        // The run's last step: no next episode, whatever is left of `episodes`.
        self.run_ends |= info.episode == self.episode && info.run_over != 0;
        match &mut self.mode {
            Mode::Lockstep(g) => {
                if (info.episode, info.stamp.step) == (g.episode, g.step) {
                    g.end = Some(StepEnd::try_from(info.end)?);
                }
            }
            Mode::RealTime(clock) => {
                clock.ended |=
                    info.episode == self.episode && StepEnd::try_from(info.end)?.ends_episode();
            }
        }
        Ok(())
    }

    /// Lockstep: once the step's commands and info are in, steps the physics (or resets).
    fn advance_lockstep(&mut self, at: Monotonic) -> Result<SimOutput, SimError> {
        let Mode::Lockstep(gather) = &self.mode else {
            return Ok(SimOutput::default());
        };
        if !gather.complete() {
            return Ok(SimOutput::default());
        }
        let gather = gather.clone();
        (self.latencies.round).record(at.since(self.published));
        let mut out = SimOutput::default();
        if gather.end.is_some_and(StepEnd::ends_episode) {
            out.episode_over = true;
            if !self.next_episode() {
                out.run_over = true;
                return Ok(out);
            }
        } else {
            for (leg, have) in gather.have.iter().enumerate() {
                if let Some(arrival) = have {
                    (self.path).offer(leg, arrival, self.step * self.substeps);
                }
            }
            if self.step > 0 {
                self.start_faults(self.step);
            }
            for i in 0..self.substeps {
                self.physics_step(self.step * self.substeps + i, None);
            }
            out.physics_steps = self.substeps;
            self.path.end_control_step(self.step);
            self.step += 1;
        }
        self.mode = Mode::Lockstep(Gather::new(self.episode, self.step));
        self.prepare_state()?;
        out.publish = true;
        Ok(out)
    }

    /// Real time: one physics step; at the end of a control period, the state (or the next
    /// episode's first).
    fn tick(&mut self, at: Monotonic) -> Result<SimOutput, SimError> {
        let Mode::RealTime(clock) = &mut self.mode else {
            return Ok(SimOutput::default()); // lockstep keeps no clock
        };
        let now = clock.now;
        let period_starts = now.is_multiple_of(self.substeps);
        (clock.done, clock.now) = (clock.done + 1, clock.now + 1);
        let period_over = clock.now.is_multiple_of(self.substeps);
        let ended = period_over && std::mem::take(&mut clock.ended);
        if ended {
            clock.now = 0;
        }
        if period_starts && self.step > 0 {
            self.start_faults(self.step);
        }
        self.physics_step(now, Some(at));
        let mut out = SimOutput {
            physics_steps: 1,
            ..SimOutput::default()
        };
        if !period_over {
            return Ok(out);
        }
        self.path.end_control_step(self.step);
        if ended {
            out.episode_over = true;
            if !self.next_episode() {
                out.run_over = true;
                return Ok(out);
            }
        } else {
            self.step += 1;
        }
        self.prepare_state()?;
        out.publish = true;
        Ok(out)
    }

    /// The next episode, reset; false when the run's last episode is over.
    fn next_episode(&mut self) -> bool {
        self.episode += 1;
        self.step = 0;
        if self.episode >= self.config.episodes || self.run_ends {
            return false;
        }
        self.reset();
        true
    }

    /// Physics step `now` of the episode, with the commands due by then (`wall`: the wall
    /// clock in real time, none in lockstep).
    fn physics_step(&mut self, now: u64, wall: Option<Monotonic>) {
        if self.path.at_physics_step(now, wall) {
            self.sim.set_commands(self.path.applied());
        }
        let p = &self.config.perturbation;
        if p.active() {
            let time = now as f64 * self.config.sim.dt;
            self.sim
                .set_push(p.force_at(self.config.seed, self.episode, time));
        }
        self.sim.step();
    }

    /// The state of the current step, from the sensors and the command path.
    fn prepare_state(&mut self) -> Result<(), SimError> {
        let (episode, step) = (self.episode, self.step);
        let late_after = self.config.stepping.late_after_steps;
        let s = &mut self.state;
        s.command_age_steps = self.path.ages(step);
        (s.command_drops, s.deadline_misses) = self.path.counters();
        for (late, &age) in self.latencies.late.iter_mut().zip(&s.command_age_steps) {
            if age != u32::MAX && u64::from(age) > late_after {
                *late += 1;
            }
        }
        let sensors = self.sim.sensors();
        if let Some(what) = sensors.blow_up() {
            let episode = episode + 1;
            return Err(SimError::BlowUp {
                episode,
                step,
                what,
            });
        }
        fill_state(sensors, episode, step, s);
        Ok(())
    }
}

fn fill_state(s: &SensorState, episode: u64, step: u64, out: &mut BodyState) {
    out.stamp = Stamp::unsent(step);
    out.episode = episode;
    out.sim_time = s.time;
    out.joint_angle = s.joint_angle;
    out.joint_velocity = s.joint_velocity;
    out.joint_torque = s.joint_torque;
    out.foot_contact = s.foot_contact.map(u8::from);
    out.foot_force = s.foot_force;
    out.torso_position = s.torso_position;
    out.torso_quaternion = s.torso_quaternion;
    out.torso_rpy = s.torso_rpy;
    out.torso_linear_velocity = s.torso_linear_velocity;
    out.torso_angular_velocity = s.torso_angular_velocity;
}

/// The physics time of the control steps, measured by the shell around [`SimTask::step`].
pub struct PhysicsTime {
    per_step: LatencyStats,
    /// Per episode: mean physics time of a control step, µs (where a long run's time goes).
    by_episode: Vec<f32>,
    /// This control step's physics time so far, ns.
    pending: u64,
    /// This episode's physics time so far, ns, and its control steps.
    episode: (u64, u64),
}

impl PhysicsTime {
    pub fn new(episodes: u64) -> PhysicsTime {
        PhysicsTime {
            per_step: LatencyStats::new(),
            by_episode: Vec::with_capacity(episodes as usize),
            pending: 0,
            episode: (0, 0),
        }
    }

    /// An input that ran physics took `ns`, with this output.
    pub fn record(&mut self, out: &SimOutput, ns: u64) {
        if out.physics_steps > 0 {
            self.pending += ns;
        }
        if (out.publish || out.episode_over) && self.pending > 0 {
            let ns = std::mem::take(&mut self.pending);
            self.per_step.record(ns);
            self.episode.0 += ns;
            self.episode.1 += 1;
        }
        if out.episode_over {
            let (ns, n) = std::mem::take(&mut self.episode);
            if n > 0 {
                self.by_episode.push(ns as f32 / n as f32 / 1e3);
            }
        }
    }

    fn summary(&self) -> LatencySummary {
        self.per_step.summary()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared::JOINTS_PER_LEG;
    use shared::messages::StepEnd;

    fn config(mode: SteppingMode, episodes: u64) -> RunConfig {
        let mut c = RunConfig {
            episodes,
            ..RunConfig::default()
        };
        c.stepping.mode = mode;
        c
    }

    fn task(c: &RunConfig) -> SimTask {
        SimTask::new(c, RobotModel::load(None).unwrap()).unwrap()
    }

    fn command(leg: usize, episode: u64, step: u64, torque: f32) -> SimInput {
        SimInput::Command(LegCommand {
            stamp: Stamp {
                step,
                sent: Monotonic::from_ns(100),
            },
            episode,
            leg: leg as u8,
            command: [torque; JOINTS_PER_LEG],
        })
    }

    fn info(episode: u64, step: u64, end: StepEnd) -> SimInput {
        SimInput::StepInfo(StepInfo {
            stamp: Stamp::unsent(step),
            episode,
            end: end.code(),
            ..StepInfo::default()
        })
    }

    /// `t`'s step on `input`, received at `at_ns`.
    fn step_at(t: &mut SimTask, at_ns: u64, input: SimInput) -> SimOutput {
        let mut out = SimOutput::default();
        t.step(Monotonic::from_ns(at_ns), &input, &mut out).unwrap();
        out
    }

    /// Feeds the six commands and the info of a step; the output of the last.
    fn full_step(t: &mut SimTask, episode: u64, step: u64, end: StepEnd) -> SimOutput {
        for leg in 0..LEG_COUNT {
            let out = step_at(t, 1_100, command(leg, episode, step, 0.0));
            assert_eq!(
                out,
                SimOutput::default(),
                "leg {leg} alone completes nothing"
            );
        }
        step_at(t, 2_000, info(episode, step, end))
    }

    #[test]
    fn lockstep_steps_once_it_holds_the_six_commands_and_the_step_info() {
        let c = config(SteppingMode::Lockstep, 2);
        let mut t = task(&c);
        assert!(t.start(Monotonic::ZERO).unwrap().publish);
        let first = t.publish(Monotonic::from_ns(10));
        assert_eq!((first.episode, first.stamp.step, first.seq), (0, 0, 0));
        assert_eq!(first.stamp.sent, Monotonic::from_ns(10));
        // The info alone, then five legs: nothing moves; a straggler of another step neither.
        assert!(!step_at(&mut t, 2_000, info(0, 0, StepEnd::Running)).publish);
        for leg in 0..5 {
            assert!(!step_at(&mut t, 1_100, command(leg, 0, 0, 0.0)).publish);
        }
        assert!(!step_at(&mut t, 1_100, command(5, 0, 7, 0.0)).publish);
        assert!(
            t.missing().contains("leg-agent R3 (command)"),
            "{}",
            t.missing()
        );
        let out = step_at(&mut t, 1_100, command(5, 0, 0, 0.0));
        assert_eq!(out.physics_steps, c.sim.substeps() as u64);
        assert!(out.publish && !out.episode_over);
        let next = t.publish(Monotonic::from_ns(20));
        assert_eq!((next.episode, next.stamp.step, next.seq), (0, 1, 1));
        assert!((next.sim_time.secs() - c.control_dt()).abs() < 1e-9);
        assert_eq!(next.command_latency_us, [1.0; LEG_COUNT]);
    }

    #[test]
    fn an_ended_episode_resets_and_the_last_one_ends_the_run() {
        let c = config(SteppingMode::Lockstep, 2);
        let mut t = task(&c);
        t.start(Monotonic::ZERO).unwrap();
        let start = t.publish(Monotonic::ZERO);
        full_step(&mut t, 0, 0, StepEnd::Running);
        t.publish(Monotonic::ZERO);
        let out = full_step(&mut t, 0, 1, StepEnd::TimeUp);
        assert!(out.publish && out.episode_over && !out.run_over);
        assert_eq!(out.physics_steps, 0, "a reset runs no physics");
        let reset = t.publish(Monotonic::ZERO);
        assert_eq!(
            (reset.episode, reset.stamp.step, reset.sim_time.secs()),
            (1, 0, 0.0)
        );
        assert_eq!(
            reset.joint_angle, start.joint_angle,
            "the same initial pose"
        );
        let out = full_step(&mut t, 1, 0, StepEnd::Terminal);
        assert!(out.run_over && !out.publish);
    }

    /// The coordinator's word that the run is over (a budget spent, a stop asked for, the bar
    /// met) ends it with episodes left: no state of an episode outside the run goes out, for
    /// the legs to act and learn on or not as timing has it.
    #[test]
    fn the_coordinators_last_step_ends_the_run_with_episodes_left() {
        let c = config(SteppingMode::Lockstep, 5);
        let mut t = task(&c);
        t.start(Monotonic::ZERO).unwrap();
        t.publish(Monotonic::ZERO);
        for leg in 0..LEG_COUNT {
            step_at(&mut t, 1_100, command(leg, 0, 0, 0.0));
        }
        let SimInput::StepInfo(mut last) = info(0, 0, StepEnd::Stopped) else {
            unreachable!()
        };
        last.run_over = 1;
        let out = step_at(&mut t, 2_000, SimInput::StepInfo(last));
        assert!(out.episode_over && out.run_over && !out.publish);
    }

    /// `[random_faults]`: every episode draws its own faulty leg (share 1: always one), limp
    /// from its start, and every other leg is sound again: the last episode's leg recovers.
    #[test]
    fn random_faults_limp_a_drawn_leg_in_each_episode_and_only_that_one() {
        let mut c = config(SteppingMode::Lockstep, 40);
        c.random_faults = Some(shared::scenario::RandomFaults {
            share: 1.0,
            ..Default::default()
        });
        c.validate().unwrap();
        let mut t = task(&c);
        t.start(Monotonic::ZERO).unwrap();
        let mut legs = std::collections::BTreeSet::new();
        for episode in 0..c.episodes {
            let drawn = c
                .random_faults
                .as_ref()
                .unwrap()
                .of_episode(c.seed, episode);
            let faulty: Vec<usize> = (0..LEG_COUNT).filter(|&l| drawn[l].is_some()).collect();
            assert_eq!(faulty.len(), 1, "one leg in episode {episode}");
            legs.insert(faulty[0]);
            for j in shared::Joint::all() {
                let limp = j.leg.index() == faulty[0];
                let mode = t.sim.joint_mode(j);
                assert_eq!(
                    mode == JointMode::Disabled,
                    limp,
                    "joint {j} in episode {episode}: {mode:?}"
                );
            }
            t.publish(Monotonic::ZERO);
            full_step(&mut t, episode, 0, StepEnd::TimeUp);
        }
        assert!(legs.len() >= 4, "the draws reach most legs: {legs:?}");
    }

    #[test]
    fn the_same_messages_give_the_same_states() {
        let c = config(SteppingMode::Lockstep, 1);
        let run = || {
            let mut t = task(&c);
            t.start(Monotonic::ZERO).unwrap();
            let mut states = vec![t.publish(Monotonic::ZERO)];
            for step in 0..20 {
                for leg in 0..LEG_COUNT {
                    let torque = ((leg + step as usize) % 3) as f32 * 0.3 - 0.3;
                    step_at(&mut t, 1_100, command(leg, 0, step, torque));
                }
                assert!(step_at(&mut t, 2_000, info(0, step, StepEnd::Running)).publish);
                states.push(t.publish(Monotonic::ZERO));
            }
            states
        };
        let (a, b) = (run(), run());
        assert_eq!(a, b);
        assert_ne!(
            a[0].joint_angle, a[20].joint_angle,
            "the torques moved the legs"
        );
    }

    #[test]
    fn real_time_publishes_a_state_every_control_period_of_ticks() {
        let c = config(SteppingMode::RealTime, 2);
        let substeps = c.sim.substeps() as u64;
        let dt_ns = (c.sim.dt * 1e9).round() as u64;
        let mut t = task(&c);
        t.start(Monotonic::from_ns(1_000)).unwrap();
        t.publish(Monotonic::from_ns(1_000));
        assert!(!t.physics_due(Monotonic::from_ns(1_000 + dt_ns - 1)));
        assert!(t.physics_due(Monotonic::from_ns(1_000 + dt_ns)));
        let mut published = 0;
        for i in 1..=3 * substeps {
            let at_ns = 1_000 + i * dt_ns;
            assert!(t.physics_due(Monotonic::from_ns(at_ns)));
            let out = step_at(&mut t, at_ns, SimInput::Tick);
            assert_eq!(out.physics_steps, 1);
            assert_eq!(out.publish, i.is_multiple_of(substeps), "tick {i}");
            if out.publish {
                published += 1;
                let s = t.publish(Monotonic::from_ns(at_ns + 5));
                assert_eq!(s.stamp.step, published);
            }
            assert!(!t.physics_due(Monotonic::from_ns(at_ns)));
        }
        // An info ending the episode acts at the end of the control period.
        step_at(&mut t, 2_000, info(0, 3, StepEnd::TimeUp));
        let outs: Vec<SimOutput> = (1..=substeps)
            .map(|i| {
                let at_ns = 1_000 + (3 * substeps + i) * dt_ns;
                step_at(&mut t, at_ns, SimInput::Tick)
            })
            .collect();
        assert!(outs[..outs.len() - 1].iter().all(|o| !o.publish));
        let last = outs[outs.len() - 1];
        assert!(last.publish && last.episode_over);
        let s = t.publish(Monotonic::ZERO);
        assert_eq!((s.episode, s.stamp.step), (1, 0));
    }

    #[test]
    fn physics_time_is_counted_per_control_step_and_episode() {
        let mut p = PhysicsTime::new(1);
        let tick = |publish| SimOutput {
            physics_steps: 1,
            publish,
            ..SimOutput::default()
        };
        p.record(&tick(false), 400);
        p.record(&tick(true), 600);
        let over = SimOutput {
            episode_over: true,
            ..SimOutput::default()
        };
        p.record(&over, 0);
        assert_eq!(p.per_step.summary().count, 1);
        assert_eq!(p.by_episode, vec![1.0]);
    }
}
