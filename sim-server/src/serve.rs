//! `sim-server serve`: the physics on the bus. Publishes `BodyState` after every control step,
//! applies the six legs' `LegCommand`s, resets when the coordinator's `StepInfo` ends the
//! episode, and stops on the coordinator's `STOP` or on SIGINT/SIGTERM.
//!
//! Lockstep: from step k the simulator steps (or resets) only once it holds the six commands of
//! step k and `StepInfo{k}`. A slow step is waited for: every `stepping.slow_warning_s` the
//! simulator says what is missing; it fails only when no process of the run made progress for
//! `stepping.hang_timeout_s` (`shared::liveness`), naming what is missing and the evidence. Real-time: a wall-clock timer drives the steps and each leg's latest command is
//! applied, its age recorded.

use anyhow::{Context, Result, bail};
use iceoryx2::prelude::*;
use shared::bus::{Bus, ControlInbox, Sender, Wake, await_start, drain, wait_until};
use shared::clock::monotonic_ns;
use shared::latency::{LatencyStats, SimLatencyReport};
use shared::liveness::{Patience, Verdict};
use shared::messages::{BodyState, LegCommand, Process, Ready, Stamp, StepEnd, StepInfo};
use shared::run_config::{SteppingMode, WaitStrategy};
use shared::{LEG_COUNT, Leg, RunConfig};
use sim_server::command_path::CommandPath;
use sim_server::{RobotModel, SensorState, Simulation};
use std::path::Path;
use std::time::{Duration, Instant};

/// Latency measured by the simulator, written to `latency-sim.json`.
struct Latencies {
    /// Leg send → simulator receive, per leg.
    command: [LatencyStats; LEG_COUNT],
    /// State published → last command of the step received.
    round: LatencyStats,
    /// Commands applied that were older than `late_after_steps`, per leg.
    late: [u64; LEG_COUNT],
    /// Real time: how late the state of a control step was published against the wall clock.
    publish_lateness: LatencyStats,
    /// The physics of one control step (all its physics steps).
    physics: LatencyStats,
    /// Per episode: mean physics time of a control step, µs (where a long run's time goes).
    physics_by_episode: Vec<f32>,
    /// This episode's physics time so far, ns, and its control steps.
    episode_physics: (u64, u64),
}

impl Latencies {
    fn new(config: &RunConfig) -> Latencies {
        Latencies {
            command: std::array::from_fn(|_| LatencyStats::new()),
            round: LatencyStats::new(),
            late: [0; LEG_COUNT],
            publish_lateness: LatencyStats::new(),
            physics: LatencyStats::new(),
            physics_by_episode: Vec::with_capacity(config.episodes as usize),
            episode_physics: (0, 0),
        }
    }

    fn record_physics(&mut self, ns: u64) {
        self.physics.record(ns);
        self.episode_physics.0 += ns;
        self.episode_physics.1 += 1;
    }

    fn end_episode(&mut self) {
        let (ns, n) = std::mem::take(&mut self.episode_physics);
        if n > 0 {
            self.physics_by_episode.push(ns as f32 / n as f32 / 1e3);
        }
    }

    /// A command from `leg` arrived: its transport latency, ns.
    fn record_command(&mut self, c: &LegCommand, state: &mut BodyState) -> u64 {
        let leg = c.leg as usize;
        let latency = monotonic_ns().saturating_sub(c.stamp.sent_ns);
        self.command[leg].record(latency);
        state.command_latency_us[leg] = latency as f32 / 1000.0;
        latency
    }

    /// Each leg's command age at the start of step `step`, into the state and the late count.
    fn record_ages(&mut self, path: &CommandPath, step: u64, late_after: u64, s: &mut BodyState) {
        s.command_age_steps = path.ages(step);
        (s.command_drops, s.deadline_misses) = path.counters();
        for (late, &age) in self.late.iter_mut().zip(&s.command_age_steps) {
            if age != u32::MAX && u64::from(age) > late_after {
                *late += 1;
            }
        }
    }
}

fn fill_state(s: &SensorState, episode: u64, step: u64, out: &mut BodyState) {
    out.stamp = Stamp { step, sent_ns: 0 };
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

pub fn serve(instance: &str, config: &RunConfig, run_dir: &Path) -> Result<()> {
    let model = RobotModel::load(config.sim.model.as_deref())?;
    let mut sim = Simulation::new(config.sim.clone(), model);

    let bus = Bus::new(instance, "sim")?;
    let state_tx = Sender::new(&bus.body_state()?)?;
    let command_topic = bus.leg_command()?;
    let commands_rx = command_topic.subscriber()?;
    let commands_listener = command_topic.listener()?;
    let info_topic = bus.step_info()?;
    let step_info_rx = info_topic.subscriber()?;
    let info_listener = info_topic.listener()?;
    let control_topic = bus.control()?;
    let mut control = ControlInbox::new(&control_topic)?;
    let control_listener = control_topic.listener()?;
    let ready_tx = Sender::new(&bus.ready()?)?;

    let waitset = WaitSetBuilder::new().create::<ipc::Service>()?;
    let _commands_guard = waitset.attach_notification(&commands_listener)?;
    let _info_guard = waitset.attach_notification(&info_listener)?;
    let _control_guard = waitset.attach_notification(&control_listener)?;
    let drain_all = || {
        drain(&commands_listener);
        drain(&info_listener);
        drain(&control_listener);
    };

    let ready = Ready {
        process: Process::Sim.code(),
        pid: std::process::id(),
    };
    if !await_start(&waitset, &ready_tx, ready, &mut control, drain_all)? {
        return Ok(());
    }

    let mut latencies = Latencies::new(config);
    let mut path = CommandPath::new(config);
    let mut stepper = Stepper {
        config,
        sim: &mut sim,
        path: &mut path,
        latencies: &mut latencies,
        state: BodyState::default(),
        state_tx: &state_tx,
    };
    let rx = (&commands_rx, &step_info_rx);
    let run = match config.stepping.mode {
        SteppingMode::Lockstep => run_lockstep,
        SteppingMode::RealTime => run_real_time,
    };
    let result = run(
        &mut stepper,
        instance,
        rx,
        &waitset,
        drain_all,
        &mut control,
    );
    write_latencies(run_dir, &latencies, &path, sim.rejected_commands())?;
    result
}

/// The simulator's side of a step, common to both stepping modes.
struct Stepper<'a> {
    config: &'a RunConfig,
    sim: &'a mut Simulation,
    path: &'a mut CommandPath,
    latencies: &'a mut Latencies,
    state: BodyState,
    state_tx: &'a Sender<BodyState>,
}

impl Stepper<'_> {
    /// Starts episode `episode`: the robot in its initial pose, every servo holding it.
    fn reset(&mut self, episode: u64) {
        let c = self.config;
        self.sim.reset(
            c.episode.initial_pose,
            c.episode.perturbation,
            c.seed.wrapping_add(episode),
        );
        let held = match c.sim.actuation {
            shared::Actuation::Position => self.sim.sensors().joint_angle,
            shared::Actuation::Torque => [0.0; shared::NUM_JOINTS],
        };
        self.path.reset(&held);
        self.sim.set_commands(self.path.applied());
    }

    /// Physics step `now` of the episode, with the commands due by then (`now_ns`: the wall
    /// clock in real time, 0 in lockstep).
    fn physics_step(&mut self, now: u64, now_ns: u64) {
        if self.path.at_physics_step(now, now_ns) {
            self.sim.set_commands(self.path.applied());
        }
        self.sim.step();
    }

    /// Publishes the state of step `step` of `episode`; returns when it was sent.
    fn publish(&mut self, episode: u64, step: u64) -> Result<u64> {
        let late_after = self.config.stepping.late_after_steps;
        self.latencies
            .record_ages(self.path, step, late_after, &mut self.state);
        let (sim, state) = (&*self.sim, &mut self.state);
        if let Some(what) = sim.sensors().blow_up() {
            anyhow::bail!(
                "the physics blew up in episode {} at step {step}: {what} (check the sim, servo \
                 and controller settings of the run)",
                episode + 1
            );
        }
        fill_state(sim.sensors(), episode, step, state);
        let now = monotonic_ns();
        state.stamp.sent_ns = now;
        self.state_tx.send(*state)?;
        state.seq += 1;
        Ok(now)
    }
}

/// A leg's command, with its send time and transport latency, ns.
type Arrived = ([f32; shared::JOINTS_PER_LEG], (u64, u64));

/// What the simulator needs before it leaves step k of an episode: the six legs' commands and
/// the coordinator's word on the step.
struct Gather {
    episode: u64,
    step: u64,
    /// Each leg's command once it is in.
    have: [Option<Arrived>; LEG_COUNT],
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

    /// Takes what has arrived; true once everything is in.
    fn collect(&mut self, (commands_rx, info_rx): Rx, s: &mut Stepper) -> Result<bool> {
        while let Some(c) = commands_rx.receive()? {
            if (c.episode, c.stamp.step) != (self.episode, self.step) || c.leg as usize >= LEG_COUNT
            {
                continue; // a straggler of an earlier step
            }
            let latency = s.latencies.record_command(&c, &mut s.state);
            self.have[c.leg as usize] = Some((c.command, (c.stamp.sent_ns, latency)));
        }
        while let Some(info) = info_rx.receive()? {
            if (info.episode, info.stamp.step) == (self.episode, self.step) {
                self.end = Some(StepEnd::try_from(info.end)?);
            }
        }
        Ok(self.end.is_some() && self.have.iter().all(Option::is_some))
    }

    /// The step goes on: its commands set off to the servos (from its first physics step).
    fn send_commands(&self, path: &mut CommandPath, substeps: u64) {
        let ids = (self.episode, self.step);
        for (leg, have) in self.have.iter().enumerate() {
            if let Some((command, sent)) = have {
                path.offer(leg, ids, self.step * substeps, command, *sent);
            }
        }
    }

    /// Who has not sent what the step needs.
    fn missing(&self) -> String {
        let mut missing: Vec<String> = Leg::ALL
            .iter()
            .zip(self.have)
            .filter(|(_, h)| h.is_none())
            .map(|(l, _)| format!("leg-agent {l} (command)"))
            .collect();
        if self.end.is_none() {
            missing.push("coordinator (step info)".into());
        }
        missing.join(", ")
    }
}

type Subscriber<T> = iceoryx2::port::subscriber::Subscriber<ipc::Service, T, ()>;
type Rx<'a> = (&'a Subscriber<LegCommand>, &'a Subscriber<StepInfo>);

/// Lockstep: waits for the six commands and the step info of step k, then steps (or resets).
fn run_lockstep(
    s: &mut Stepper,
    instance: &str,
    rx: Rx,
    waitset: &WaitSet<ipc::Service>,
    mut drain_all: impl FnMut(),
    control: &mut ControlInbox,
) -> Result<()> {
    let config = s.config;
    let spin = Duration::from_micros(config.stepping.spin_us);
    let wait = config.wait_of("sim");
    let substeps = config.sim.substeps() as u64;
    let mut gather = Gather::new(config.first_episode, 0);
    s.reset(gather.episode);
    let mut published_ns = s.publish(gather.episode, 0)?;
    loop {
        let mut patience = SlowWait::new(config, instance);
        loop {
            let wake = wait_until(
                waitset,
                wait,
                spin,
                Duration::from_millis(100),
                || {
                    gather
                        .collect(rx, s)
                        .context("receiving the step's commands and info")
                },
                &mut drain_all,
            )?;
            if wake == Wake::Terminate || control.stopped()? {
                return Ok(());
            }
            if wake == Wake::Ready {
                break;
            }
            patience.check(|| {
                format!(
                    "{} for episode {} step {}",
                    gather.missing(),
                    gather.episode,
                    gather.step
                )
            })?;
        }
        s.latencies
            .round
            .record(monotonic_ns().saturating_sub(published_ns));
        let (mut episode, mut step) = (gather.episode, gather.step);
        if gather.end.is_some_and(StepEnd::ends_episode) {
            episode += 1;
            step = 0;
            s.latencies.end_episode();
            if episode >= config.episodes {
                // The run's last episode is over: no state of an episode that is not part of
                // the run (legs would act and learn on it, or not, as timing has it).
                return await_stop(config, instance, waitset, drain_all, control);
            }
            s.reset(episode);
        } else {
            advance(s, &gather, step, substeps);
            step += 1;
        }
        gather = Gather::new(episode, step);
        published_ns = s.publish(episode, step)?;
    }
}

/// Lockstep: control step `step` of physics, on the commands `gather` collected.
fn advance(s: &mut Stepper, gather: &Gather, step: u64, substeps: u64) {
    gather.send_commands(s.path, substeps);
    let start = monotonic_ns();
    for i in 0..substeps {
        s.physics_step(step * substeps + i, 0);
    }
    s.latencies
        .record_physics(monotonic_ns().saturating_sub(start));
    s.path.end_control_step(step);
}

/// A lockstep wait of the simulator: waited for while the run makes progress, said when slow,
/// an error once nothing made progress for `stepping.hang_timeout_s`.
struct SlowWait<'a> {
    instance: &'a str,
    patience: Patience,
}

impl SlowWait<'_> {
    fn new<'a>(config: &RunConfig, instance: &'a str) -> SlowWait<'a> {
        SlowWait {
            instance,
            patience: Patience::new(&config.stepping, Instant::now()),
        }
    }

    fn check(&mut self, waiting_for: impl FnOnce() -> String) -> Result<()> {
        let now = Instant::now();
        let mut sample = shared::liveness::sample;
        if !self.patience.watching() {
            let processes = shared::liveness::run_processes(self.instance, "sim-server");
            self.patience.watch(&processes, &mut sample);
        }
        match self.patience.check(now, waiting_for, &mut sample) {
            Verdict::Wait => Ok(()),
            Verdict::Slow(line) => {
                eprintln!("sim-server: lockstep {line}");
                Ok(())
            }
            Verdict::Hung(e) => bail!("lockstep hung: {e}"),
        }
    }
}

/// After the last episode: waits for the coordinator's stop (or SIGINT/SIGTERM).
fn await_stop(
    config: &RunConfig,
    instance: &str,
    waitset: &WaitSet<ipc::Service>,
    mut drain_all: impl FnMut(),
    control: &mut ControlInbox,
) -> Result<()> {
    let mut patience = SlowWait::new(config, instance);
    loop {
        let wake = wait_until(
            waitset,
            WaitStrategy::Block,
            Duration::ZERO,
            Duration::from_millis(100),
            || Ok::<_, anyhow::Error>(false),
            &mut drain_all,
        )?;
        if wake == Wake::Terminate || control.stopped()? {
            return Ok(());
        }
        patience.check(|| "the coordinator to stop the run after its last episode".into())?;
    }
}

/// Real time: the physics advances one physics step (`sim.dt`) at a time on the wall clock (a
/// timer of that period wakes the simulator); every command acts from the first physics step
/// after it arrives (plus its injected delay), and the state is published at each control
/// period.
fn run_real_time(
    s: &mut Stepper,
    instance: &str,
    (commands_rx, info_rx): Rx,
    waitset: &WaitSet<ipc::Service>,
    mut drain_all: impl FnMut(),
    control: &mut ControlInbox,
) -> Result<()> {
    let config = s.config;
    let dt = Duration::from_secs_f64(config.sim.dt);
    let tick = waitset.attach_interval(dt)?;
    let mut clock = Clock {
        episode: config.first_episode,
        step: 0,
        done: 0,
        now: 0,
        ended: false,
        start: 0,
        dt_ns: dt.as_nanos() as u64,
        substeps: config.sim.substeps() as u64,
    };
    s.reset(clock.episode);
    // The wall clock of the run starts at a tick of the timer, so that the ticks fall on the
    // physics steps' times and the lateness measured is the timer's jitter.
    let mut ticked = false;
    while !ticked {
        waitset
            .wait_and_process_once_with_timeout(
                |id| {
                    ticked |= id.has_event_from(&tick);
                    CallbackProgression::Continue
                },
                dt * 4,
            )
            .context("waiting for the first tick")?;
    }
    clock.start = monotonic_ns();
    s.publish(clock.episode, 0)?;
    loop {
        // Commands are taken as soon as they wake the simulator (their receive time is
        // honest), and act from the next physics step.
        clock.receive(s, commands_rx)?;
        let due = monotonic_ns().saturating_sub(clock.start) / clock.dt_ns;
        while clock.done < due {
            clock.receive(s, commands_rx)?;
            if !clock.physics_step(s, info_rx)? {
                return await_stop(config, instance, waitset, drain_all, control);
            }
        }
        let result = waitset
            .wait_and_process_once_with_timeout(
                |_| {
                    drain_all();
                    CallbackProgression::Continue
                },
                dt * 4,
            )
            .context("waiting for the next physics step")?;
        if shared::bus::terminated(result) || control.stopped()? {
            return Ok(());
        }
    }
}

/// Where a real-time run is: episode and control step, physics steps since the start and
/// since the episode began, and the wall clock it keeps to.
struct Clock {
    episode: u64,
    step: u64,
    done: u64,
    now: u64,
    ended: bool,
    /// When the first state went out, ns.
    start: u64,
    dt_ns: u64,
    substeps: u64,
}

impl Clock {
    fn receive(&self, s: &mut Stepper, commands_rx: &Subscriber<LegCommand>) -> Result<()> {
        while let Some(c) = commands_rx.receive()? {
            if c.episode == self.episode && (c.leg as usize) < LEG_COUNT {
                let latency = s.latencies.record_command(&c, &mut s.state);
                let ids = (self.episode, c.stamp.step);
                let sent = (c.stamp.sent_ns, latency);
                s.path
                    .offer(c.leg as usize, ids, self.now, &c.command, sent);
            }
        }
        Ok(())
    }

    /// One physics step; at the end of a control period, the state (or the next episode's
    /// first). False once the run's last episode is over.
    fn physics_step(&mut self, s: &mut Stepper, info_rx: &Subscriber<StepInfo>) -> Result<bool> {
        let physics_start = monotonic_ns();
        s.physics_step(self.now, physics_start);
        s.latencies.episode_physics.0 += monotonic_ns() - physics_start;
        (self.done, self.now) = (self.done + 1, self.now + 1);
        if !self.now.is_multiple_of(self.substeps) {
            return Ok(true);
        }
        s.path.end_control_step(self.step);
        while let Some(info) = info_rx.receive()? {
            self.ended |=
                info.episode == self.episode && StepEnd::try_from(info.end)?.ends_episode();
        }
        if self.ended {
            s.latencies.end_episode();
            (self.episode, self.step, self.now, self.ended) = (self.episode + 1, 0, 0, false);
            if self.episode >= s.config.episodes {
                return Ok(false);
            }
            s.reset(self.episode);
        } else {
            self.step += 1;
            s.latencies.episode_physics.1 += 1;
        }
        let scheduled = self.start + self.done * self.dt_ns;
        let sent = s.publish(self.episode, self.step)?;
        s.latencies
            .publish_lateness
            .record(sent.saturating_sub(scheduled));
        Ok(true)
    }
}

fn write_latencies(dir: &Path, l: &Latencies, path: &CommandPath, rejected: u64) -> Result<()> {
    let per_leg = |f: &dyn Fn(usize) -> u64| {
        Leg::ALL
            .iter()
            .map(|leg| (leg.name().to_string(), f(leg.index())))
            .collect()
    };
    let report = SimLatencyReport {
        leg_send_to_sim_receive: Leg::ALL
            .iter()
            .map(|leg| (leg.name().to_string(), l.command[leg.index()].summary()))
            .collect(),
        round_state_published_to_last_command: l.round.summary(),
        late_commands: per_leg(&|i| l.late[i]),
        legs: path
            .report()
            .into_iter()
            .map(|(leg, r)| (leg.name().to_string(), r))
            .collect(),
        real_time_publish_lateness: l.publish_lateness.summary(),
        rejected_commands: rejected,
        physics_per_control_step: l.physics.summary(),
        physics_us_per_control_step_by_episode: l.physics_by_episode.clone(),
    };
    Ok(shared::run_dir::write_process_latency(dir, "sim", &report)?)
}
