//! `sim-server serve`: the physics on the bus. Publishes `BodyState` after every control step,
//! applies the six legs' `LegCommand`s, resets when the coordinator's `StepInfo` ends the
//! episode, and stops on the coordinator's `STOP` or on SIGINT/SIGTERM.
//!
//! Lockstep: from step k the simulator steps (or resets) only once it holds the six commands of
//! step k and `StepInfo{k}`; whatever is missing past `stepping.timeout_ms` is named in the
//! error. Real-time: a wall-clock timer drives the steps and each leg's latest command is
//! applied, its age recorded.

use anyhow::{Context, Result, bail};
use iceoryx2::prelude::*;
use shared::bus::{Bus, ControlInbox, Sender, Wake, await_start, drain, wait_until};
use shared::clock::monotonic_ns;
use shared::latency::{LatencyStats, LatencySummary};
use shared::messages::{BodyState, LegCommand, Process, Ready, Stamp, StepEnd, StepInfo};
use shared::run_config::SteppingMode;
use shared::{JOINTS_PER_LEG, LEG_COUNT, Leg, RunConfig};
use sim_server::{RobotModel, SensorState, Simulation};
use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};

/// Latency measured by the simulator, written to `latency-sim.json`.
struct Latencies {
    /// Leg send → simulator receive, per leg.
    command: [LatencyStats; LEG_COUNT],
    /// State published → last command of the step received.
    round: LatencyStats,
    /// Real-time: commands applied that were older than `late_after_steps`, per leg.
    late: [u64; LEG_COUNT],
    /// Real-time: age of each leg's command when a step applies it (send → apply).
    age_at_apply: [LatencyStats; LEG_COUNT],
    /// The physics of one control step (all its physics steps).
    physics: LatencyStats,
    /// Per episode: mean physics time of a control step, µs (where a long run's time goes).
    physics_by_episode: Vec<f32>,
    /// This episode's physics time so far, ns, and its control steps.
    episode_physics: (u64, u64),
}

impl Latencies {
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

pub fn serve(instance: &str, config: &RunConfig, run_dir: Option<&Path>) -> Result<()> {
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

    let mut latencies = Latencies {
        command: std::array::from_fn(|_| LatencyStats::new()),
        round: LatencyStats::new(),
        late: [0; LEG_COUNT],
        age_at_apply: std::array::from_fn(|_| LatencyStats::new()),
        physics: LatencyStats::new(),
        physics_by_episode: Vec::with_capacity(config.episodes as usize),
        episode_physics: (0, 0),
    };
    let result = match config.stepping.mode {
        SteppingMode::Lockstep => run_lockstep(
            config,
            &mut sim,
            &state_tx,
            (&commands_rx, &step_info_rx),
            &waitset,
            drain_all,
            &mut control,
            &mut latencies,
        ),
        SteppingMode::RealTime => run_real_time(
            config,
            &mut sim,
            &state_tx,
            &commands_rx,
            &waitset,
            [&commands_listener, &info_listener, &control_listener],
            &step_info_rx,
            &mut control,
            &mut latencies,
        ),
    };
    if let Some(dir) = run_dir {
        write_latencies(dir, &latencies, sim.rejected_commands())?;
    }
    result
}

fn reset_for(sim: &mut Simulation, config: &RunConfig, episode: u64) {
    sim.reset(
        config.episode.initial_pose,
        config.episode.perturbation,
        config.seed.wrapping_add(episode),
    );
}

fn publish(
    sim: &Simulation,
    state: &mut BodyState,
    episode: u64,
    step: u64,
    tx: &Sender<BodyState>,
) -> Result<u64> {
    if let Some(what) = sim.sensors().blow_up() {
        anyhow::bail!(
            "the physics blew up in episode {} at step {step}: {what} (check the sim, servo and \
             controller settings of the run)",
            episode + 1
        );
    }
    fill_state(sim.sensors(), episode, step, state);
    let now = monotonic_ns();
    state.stamp.sent_ns = now;
    tx.send(*state)?;
    state.seq += 1;
    Ok(now)
}

/// What the simulator needs before it leaves step k of an episode: the six legs' commands and
/// the coordinator's word on the step.
struct Gather {
    episode: u64,
    step: u64,
    have: [bool; LEG_COUNT],
    commands: [f32; shared::NUM_JOINTS],
    end: Option<StepEnd>,
}

impl Gather {
    fn new(episode: u64, step: u64, commands: [f32; shared::NUM_JOINTS]) -> Gather {
        Gather {
            episode,
            step,
            have: [false; LEG_COUNT],
            commands,
            end: None,
        }
    }

    /// Takes what has arrived; true once everything is in.
    fn collect(
        &mut self,
        commands_rx: &Subscriber<LegCommand>,
        info_rx: &Subscriber<StepInfo>,
        latencies: &mut Latencies,
        state: &mut BodyState,
    ) -> Result<bool> {
        while let Some(c) = commands_rx.receive()? {
            if (c.episode, c.stamp.step) != (self.episode, self.step) || c.leg as usize >= LEG_COUNT
            {
                continue; // a straggler of an earlier step
            }
            let leg = c.leg as usize;
            let latency = monotonic_ns().saturating_sub(c.stamp.sent_ns);
            latencies.command[leg].record(latency);
            state.command_latency_us[leg] = latency as f32 / 1000.0;
            self.commands[leg * JOINTS_PER_LEG..(leg + 1) * JOINTS_PER_LEG]
                .copy_from_slice(&c.command);
            self.have[leg] = true;
        }
        while let Some(info) = info_rx.receive()? {
            if (info.episode, info.stamp.step) == (self.episode, self.step) {
                self.end = Some(StepEnd::try_from(info.end)?);
            }
        }
        Ok(self.end.is_some() && self.have.iter().all(|&h| h))
    }

    /// Who has not sent what the step needs.
    fn missing(&self) -> String {
        let mut missing: Vec<String> = Leg::ALL
            .iter()
            .zip(self.have)
            .filter(|(_, h)| !h)
            .map(|(l, _)| format!("leg-agent {l} (command)"))
            .collect();
        if self.end.is_none() {
            missing.push("coordinator (step info)".into());
        }
        missing.join(", ")
    }
}

type Subscriber<T> = iceoryx2::port::subscriber::Subscriber<ipc::Service, T, ()>;

#[allow(clippy::too_many_arguments)]
fn run_lockstep(
    config: &RunConfig,
    sim: &mut Simulation,
    state_tx: &Sender<BodyState>,
    (commands_rx, info_rx): (&Subscriber<LegCommand>, &Subscriber<StepInfo>),
    waitset: &WaitSet<ipc::Service>,
    mut drain_all: impl FnMut(),
    control: &mut ControlInbox,
    latencies: &mut Latencies,
) -> Result<()> {
    let timeout = Duration::from_millis(config.stepping.timeout_ms);
    let spin = Duration::from_micros(config.stepping.spin_us);
    let mut state = BodyState::default();
    let mut gather = Gather::new(config.first_episode, 0, [0.0; shared::NUM_JOINTS]);
    reset_for(sim, config, gather.episode);
    let mut published_ns = publish(sim, &mut state, gather.episode, 0, state_tx)?;
    loop {
        let deadline = Instant::now() + timeout;
        loop {
            let mut failed = None;
            let wake = wait_until(
                waitset,
                config.stepping.wait,
                spin,
                Duration::from_millis(100),
                || {
                    gather
                        .collect(commands_rx, info_rx, latencies, &mut state)
                        .unwrap_or_else(|e| {
                            failed = Some(e);
                            true
                        })
                },
                &mut drain_all,
            )?;
            if let Some(e) = failed {
                return Err(e.context("receiving the step's commands and info"));
            }
            if wake == Wake::Terminate || control.stopped()? {
                return Ok(());
            }
            if wake == Wake::Ready {
                break;
            }
            if Instant::now() > deadline {
                bail!(
                    "lockstep: nothing for episode {} step {} from {} within {} ms",
                    gather.episode,
                    gather.step,
                    gather.missing(),
                    config.stepping.timeout_ms
                );
            }
        }
        latencies
            .round
            .record(monotonic_ns().saturating_sub(published_ns));
        let (mut episode, mut step) = (gather.episode, gather.step);
        if gather.end.is_some_and(StepEnd::ends_episode) {
            episode += 1;
            step = 0;
            latencies.end_episode();
            reset_for(sim, config, episode);
        } else {
            sim.set_commands(&gather.commands);
            let start = monotonic_ns();
            sim.control_step();
            latencies.record_physics(monotonic_ns().saturating_sub(start));
            step += 1;
        }
        gather = Gather::new(episode, step, gather.commands);
        published_ns = publish(sim, &mut state, episode, step, state_tx)?;
    }
}

/// Real time: each leg's latest command, when it was sent and for which step.
#[derive(Default)]
struct Latest {
    commands: [f32; shared::NUM_JOINTS],
    step: [u64; LEG_COUNT],
    sent_ns: [u64; LEG_COUNT],
}

impl Latest {
    fn take(&mut self, c: &LegCommand, latencies: &mut Latencies, state: &mut BodyState) {
        let leg = c.leg as usize;
        let latency = monotonic_ns().saturating_sub(c.stamp.sent_ns);
        latencies.command[leg].record(latency);
        state.command_latency_us[leg] = latency as f32 / 1000.0;
        self.commands[leg * JOINTS_PER_LEG..(leg + 1) * JOINTS_PER_LEG].copy_from_slice(&c.command);
        self.step[leg] = c.stamp.step;
        self.sent_ns[leg] = c.stamp.sent_ns;
    }

    /// Records how old each command is when step `step` applies it.
    fn record_age(&self, step: u64, late_after: u64, l: &mut Latencies, state: &mut BodyState) {
        let now = monotonic_ns();
        for (sent, stats) in self.sent_ns.iter().zip(&mut l.age_at_apply) {
            if *sent > 0 {
                stats.record(now.saturating_sub(*sent));
            }
        }
        for ((sent_at, age), late) in self
            .step
            .iter()
            .zip(&mut state.command_age_steps)
            .zip(&mut l.late)
        {
            *age = step.saturating_sub(*sent_at) as u32;
            if u64::from(*age) > late_after {
                *late += 1;
            }
        }
    }
}

#[allow(clippy::too_many_arguments)]
fn run_real_time(
    config: &RunConfig,
    sim: &mut Simulation,
    state_tx: &Sender<BodyState>,
    commands_rx: &Subscriber<LegCommand>,
    waitset: &WaitSet<ipc::Service>,
    listeners: [&iceoryx2::port::listener::Listener<ipc::Service>; 3],
    step_info_rx: &Subscriber<StepInfo>,
    control: &mut ControlInbox,
    latencies: &mut Latencies,
) -> Result<()> {
    let period = Duration::from_secs_f64(config.control_dt());
    let timer = waitset.attach_interval(period)?;
    let mut state = BodyState::default();
    let mut latest = Latest::default();
    let (mut episode, mut step) = (config.first_episode, 0u64);
    reset_for(sim, config, episode);
    publish(sim, &mut state, episode, step, state_tx)?;
    loop {
        let mut tick = false;
        let result = waitset
            .wait_and_process_once_with_timeout(
                |id| {
                    tick |= id.has_event_from(&timer);
                    listeners.iter().for_each(|l| drain(l));
                    CallbackProgression::Continue
                },
                period * 4,
            )
            .context("waiting for the step timer")?;
        if matches!(
            result,
            iceoryx2::waitset::WaitSetRunResult::TerminationRequest
                | iceoryx2::waitset::WaitSetRunResult::Interrupt
        ) || control.stopped()?
        {
            return Ok(());
        }
        while let Some(c) = commands_rx.receive()? {
            if c.episode == episode && (c.leg as usize) < LEG_COUNT {
                latest.take(&c, latencies, &mut state);
            }
        }
        if !tick {
            continue;
        }
        let mut done = false;
        while let Some(info) = step_info_rx.receive()? {
            done |= info.episode == episode && StepEnd::try_from(info.end)?.ends_episode();
        }
        if done {
            (episode, step) = (episode + 1, 0);
            latest = Latest::default();
            reset_for(sim, config, episode);
        } else {
            latest.record_age(
                step,
                config.stepping.late_after_steps,
                latencies,
                &mut state,
            );
            sim.set_commands(&latest.commands);
            sim.control_step();
            step += 1;
        }
        publish(sim, &mut state, episode, step, state_tx)?;
    }
}

fn write_latencies(dir: &Path, l: &Latencies, rejected: u64) -> Result<()> {
    let command: BTreeMap<&str, LatencySummary> = Leg::ALL
        .iter()
        .map(|leg| (leg.name(), l.command[leg.index()].summary()))
        .collect();
    let late: BTreeMap<&str, u64> = Leg::ALL
        .iter()
        .map(|leg| (leg.name(), l.late[leg.index()]))
        .collect();
    let age: BTreeMap<&str, LatencySummary> = Leg::ALL
        .iter()
        .map(|leg| (leg.name(), l.age_at_apply[leg.index()].summary()))
        .collect();
    let report = serde_json::json!({
        "leg_send_to_sim_receive": command,
        "round_state_published_to_last_command": l.round.summary(),
        "late_commands": late,
        "real_time_command_age_at_apply": age,
        "rejected_commands": rejected,
        "physics_per_control_step": l.physics.summary(),
        "physics_us_per_control_step_by_episode": l.physics_by_episode,
    });
    Ok(shared::run_dir::write_process_latency(dir, "sim", &report)?)
}
