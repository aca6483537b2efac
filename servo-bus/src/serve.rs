//! `servo-bus serve`: the robot in `sim-server`'s place on the bus of a run. Before the run
//! starts it checks every servo, sets the return delay and the torque limit, and moves to the
//! first episode's pose at `hardware.pose_speed`. Then, every control period on the wall clock
//! (lockstep or real time alike: the robot does not wait), it reads the 18 servos and
//! publishes the `BodyState` that follows; the goals go out in one SYNC_WRITE as soon as all
//! six legs have answered it, or at the next period with each leg's newest command. At
//! an episode's end it moves to the next one's first pose. Whatever ends the run (its end, the
//! coordinator's stop, SIGINT/SIGTERM, an error, the dead-man) ends in torque off.

use crate::chain::ChainStats;
use crate::deadman::{DeadMan, Verdict};
use crate::estimate::{Estimate, Estimator};
use crate::servos::{Readings, ServoSet};
use anyhow::{Context, Result, bail};
use bus::liveness::Watch;
use bus::{Bus, SimPorts, Wake, wait_until};
use iceoryx2::prelude::*;
use shared::RunConfig;
use shared::clock::{Monotonic, SimTime};
use shared::latency::LatencyStats;
use shared::messages::{BodyState, StepEnd, estimated};
use shared::run_config::WaitStrategy;
use shared::{JOINTS_PER_LEG, LEG_COUNT, NUM_JOINTS};
use std::path::Path;
use std::time::Duration;

/// The report `servo-bus.json` in the run directory.
pub const REPORT: &str = "servo-bus.json";

/// What the servo bus measured of a run.
#[derive(Debug, Default, serde::Serialize)]
pub struct Report {
    /// One control step's bus time: the SYNC_WRITE of the goals and the 18 reads, µs.
    pub bus_us_per_step: shared::latency::LatencySummary,
    /// From a state's publication to the end of the SYNC_WRITE of the goals answering it
    /// (every leg's command for that state in), µs: the legs' part of the control delay.
    pub state_to_command_us: shared::latency::LatencySummary,
    pub steps: u64,
    /// Steps at which the dead-man held the servos.
    pub held_steps: u64,
    /// Per leg: steps whose state's command had not come when the goals went out.
    pub late_commands: [u64; LEG_COUNT],
    pub chains: Vec<(String, ChainStats)>,
    pub max_temperature_c: u8,
    pub min_voltage_v: f32,
    /// How the run ended.
    pub end: String,
}

pub fn serve(instance: &str, config: &RunConfig, run_dir: &Path) -> Result<()> {
    let h = config
        .hardware
        .as_ref()
        .context("servo-bus serves a run with a [hardware] table")?;
    let model = robot::RobotModel::load(config.sim.model.as_deref())?;
    let mut servos = ServoSet::open(h, &model)?;
    for s in servos.check()? {
        tracing::info!(
            "{}: model {} firmware {} at {:.1} V, {} °C",
            s.joint,
            s.model,
            s.firmware,
            s.voltage,
            s.temperature
        );
    }
    servos.prepare()?;
    // Checked and prepared: from here a missed state read stands in for a step or a few
    // (`hardware.missed_reads`) instead of stopping the robot at once.
    servos.start_stepping();
    let first = robot::pose::joint_angles(config.episode.initial_pose);
    servos.move_to(&first, h.pose_speed)?;
    let bus = Bus::new(instance, "sim")?;
    let ports = SimPorts::open(&bus)?;
    let waitset = WaitSetBuilder::new().create::<ipc::Service>()?;
    let _attached = ports.attach(&waitset)?;
    if !ports.control.await_start(&waitset, || ports.drain())? {
        servos.torque_off()?;
        return Ok(());
    }
    let dt = 1.0 / config.sim.control_hz;
    let estimator = Estimator::new(
        &model,
        config.sim.servo.stall_torque,
        h.contact_load,
        dt as f32,
    );
    let mut run = Run::new(config, estimator);
    let result = run.run(instance, &ports, &waitset, &mut servos);
    let off = servos.torque_off();
    run.report.end = match &result {
        Ok(()) => "the run ended: torque off".into(),
        Err(e) => format!("{e:#}: torque off"),
    };
    run.report.bus_us_per_step = run.bus_time.summary();
    run.report.state_to_command_us = run.state_to_command.summary();
    run.report.chains = servos.stats();
    let text = serde_json::to_string_pretty(&run.report)?;
    std::fs::write(run_dir.join(REPORT), text).context("writing servo-bus.json")?;
    tracing::info!("{}", run.report.end);
    result.and(off.map_err(Into::into))
}

/// A run on the robot: the episode, the step, the newest commands and what was measured.
struct Run<'a> {
    config: &'a RunConfig,
    estimator: Estimator,
    deadman: DeadMan,
    state: BodyState,
    episode: u64,
    step: u64,
    /// Each leg's newest command of this episode: its step and targets.
    newest: [Option<(u64, [f32; JOINTS_PER_LEG])>; LEG_COUNT],
    goals: [f32; NUM_JOINTS],
    /// The coordinator has ended the episode.
    ended: bool,
    /// The coordinator said the run ends with this episode (`StepInfo::run_over`).
    stopped: bool,
    held: bool,
    /// The goals of the state published last have gone out.
    written: bool,
    /// How long their SYNC_WRITE took, ns.
    write_ns: u64,
    episode_start: Monotonic,
    /// When the state of `step` went out.
    published: Monotonic,
    bus_time: LatencyStats,
    state_to_command: LatencyStats,
    report: Report,
}

impl<'a> Run<'a> {
    fn new(config: &'a RunConfig, estimator: Estimator) -> Run<'a> {
        let h = config.hardware.as_ref().expect("checked by serve");
        Run {
            config,
            estimator,
            deadman: DeadMan::new(h.command_timeout_ms),
            state: BodyState::default(),
            episode: config.first_episode,
            step: 0,
            newest: [None; LEG_COUNT],
            goals: robot::pose::joint_angles(config.episode.initial_pose),
            ended: false,
            stopped: false,
            held: false,
            written: false,
            write_ns: 0,
            episode_start: Monotonic::ZERO,
            published: Monotonic::ZERO,
            bus_time: LatencyStats::new(),
            state_to_command: LatencyStats::new(),
            report: Report {
                min_voltage_v: f32::INFINITY,
                ..Report::default()
            },
        }
    }

    fn run(
        &mut self,
        instance: &str,
        ports: &SimPorts,
        waitset: &WaitSet<ipc::Service>,
        servos: &mut ServoSet,
    ) -> Result<()> {
        let period = Duration::from_secs_f64(1.0 / self.config.sim.control_hz);
        let period_ns = period.as_nanos() as u64;
        self.begin_episode(ports, servos)?;
        let mut next = Monotonic::now().plus_ns(period_ns);
        loop {
            let wake = wait_until(
                waitset,
                WaitStrategy::Block,
                Duration::ZERO,
                Duration::from_nanos(next.since(Monotonic::now())),
                || {
                    self.pump(ports)?;
                    Ok::<_, anyhow::Error>(Monotonic::now() >= next || self.answered())
                },
                || ports.drain(),
            )?;
            if wake == Wake::Terminate
                || crate::signals::terminated()
                || self.stopped
                || ports.control.stopped()?
            {
                return Ok(());
            }
            if Monotonic::now() < next {
                // Every leg has answered the state: its commands go out now.
                if self.answered() && !self.ended {
                    self.write(servos)?;
                }
                continue;
            }
            next = next.plus_ns(period_ns);
            if self.step >= self.config.episode_steps && !self.ended {
                // The state of step `episode_steps` is the episode's last (the coordinator
                // ends it at time-up): the robot holds its goals and publishes nothing past it
                // while that word is on its way, so that the coordinator, which takes the
                // newest state, never misses the last one, and a late word never makes the
                // episode a step longer.
                continue;
            }
            if self.ended {
                self.episode += 1;
                if self.episode >= self.config.episodes {
                    servos.torque_off()?;
                    // After the last episode: the coordinator's stop or a signal, with the
                    // process waited for named if it hangs (as sim-server's own wait does).
                    let stepping = &self.config.stepping;
                    let mut watch = Watch::new(stepping, instance, "servo-bus");
                    return Ok(ports.await_stop(waitset, &mut watch)?);
                }
                let h = self.config.hardware.as_ref().expect("checked");
                let pose = robot::pose::joint_angles(self.config.episode.initial_pose);
                servos.move_to(&pose, h.pose_speed)?;
                self.begin_episode(ports, servos)?;
                next = Monotonic::now().plus_ns(period_ns);
                continue;
            }
            self.control_step(ports, servos)?;
        }
    }

    /// Every leg has sent its command for the state published last, which has not gone out.
    fn answered(&self) -> bool {
        !self.written
            && self
                .newest
                .iter()
                .all(|n| n.is_some_and(|(s, _)| s >= self.step))
    }

    /// The episode's first state, after the move to its pose.
    fn begin_episode(&mut self, ports: &SimPorts, servos: &mut ServoSet) -> Result<()> {
        self.step = 0;
        self.ended = false;
        self.written = false;
        self.newest = [None; LEG_COUNT];
        self.goals = robot::pose::joint_angles(self.config.episode.initial_pose);
        self.estimator.reset();
        let now = Monotonic::now();
        self.episode_start = now;
        self.deadman.start(now);
        let readings = *servos.read()?;
        self.publish(ports, &readings)
    }

    /// Takes every message that has come.
    fn pump(&mut self, ports: &SimPorts) -> Result<()> {
        while let Some(c) = ports.commands.receive()? {
            let leg = usize::from(c.leg);
            if c.episode != self.episode || leg >= LEG_COUNT {
                continue;
            }
            let now = Monotonic::now();
            if self.newest[leg].is_none_or(|(s, _)| c.stamp.step >= s) {
                self.newest[leg] = Some((c.stamp.step, c.command));
            }
            self.deadman.command(leg, c.stamp.step, now);
            self.state.command_latency_us[leg] = now.since(c.stamp.sent) as f32 / 1e3;
        }
        while let Some(info) = ports.infos.receive()? {
            if info.episode != self.episode {
                continue;
            }
            let end = StepEnd::try_from(info.end)?;
            self.ended |= end.ends_episode();
            // The coordinator's word that no episode follows (a stop, the budget, the bar).
            self.stopped |= info.run_over != 0;
        }
        Ok(())
    }

    /// One control period: the dead-man's word, the goals out (if they have not gone out as
    /// soon as the last leg answered), the servos read, the state out.
    fn control_step(&mut self, ports: &SimPorts, servos: &mut ServoSet) -> Result<()> {
        let now = Monotonic::now();
        match self.deadman.check(now) {
            Verdict::TorqueOff => {
                servos.torque_off()?;
                bail!(
                    "dead-man: no complete set of commands for {:.0} ms (nothing new from {}): \
                     torque off",
                    self.deadman.quiet_ms(now),
                    self.deadman.silent().join(", ")
                );
            }
            Verdict::Hold => {
                if !self.held {
                    tracing::warn!(
                        "dead-man: no complete set of commands for {:.0} ms (nothing new from \
                         {}): holding the present position",
                        self.deadman.quiet_ms(now),
                        self.deadman.silent().join(", ")
                    );
                    servos.hold()?;
                }
                self.held = true;
                self.report.held_steps += 1;
            }
            Verdict::Follow => self.held = false,
        }
        if !self.written && !self.held {
            self.write(servos)?;
        }
        let start = Monotonic::now();
        let readings = *servos.read()?;
        let read_ns = Monotonic::now().since(start);
        self.bus_time.record(read_ns + self.write_ns);
        self.report.steps += 1;
        self.step += 1;
        self.written = false;
        self.write_ns = 0;
        self.publish(ports, &readings)
    }

    /// The newest command of each leg in one SYNC_WRITE.
    fn write(&mut self, servos: &mut ServoSet) -> Result<()> {
        for (leg, newest) in self.newest.iter().enumerate() {
            match newest {
                Some((step, targets)) => {
                    let at = leg * JOINTS_PER_LEG;
                    self.goals[at..at + JOINTS_PER_LEG].copy_from_slice(targets);
                    self.report.late_commands[leg] += u64::from(*step < self.step);
                    self.state.command_age_steps[leg] = (self.step - (*step).min(self.step)) as u32;
                }
                None => self.state.command_age_steps[leg] = u32::MAX,
            }
        }
        let answered = self.answered();
        let start = Monotonic::now();
        servos.write_goals(&self.goals)?;
        let end = Monotonic::now();
        self.write_ns = end.since(start);
        if answered {
            (self.state_to_command).record(end.since(self.published));
        }
        self.written = true;
        Ok(())
    }

    fn publish(&mut self, ports: &SimPorts, r: &Readings) -> Result<()> {
        let e = self.estimator.update_with(&r.angle, &r.load, r.imu);
        self.fill(r, &e);
        let now = Monotonic::now();
        self.state.stamp.sent = now;
        self.published = now;
        ports.state_tx.send(self.state)?;
        self.state.seq += 1;
        Ok(())
    }

    fn fill(&mut self, r: &Readings, e: &Estimate) {
        let s = &mut self.state;
        s.stamp.step = self.step;
        s.episode = self.episode;
        // The robot's own clock since its episode began.
        s.sim_time = SimTime::from_secs(Monotonic::now().since(self.episode_start) as f64 / 1e9);
        s.joint_angle = r.angle;
        s.joint_velocity = r.speed;
        let stall = self.config.sim.servo.stall_torque;
        s.joint_torque = std::array::from_fn(|j| r.load[j] * stall);
        s.foot_contact = e.contact.map(u8::from);
        s.foot_force = e.foot_force;
        s.torso_position = e.position;
        s.torso_quaternion = e.quaternion;
        s.torso_rpy = [e.roll, e.pitch, e.yaw];
        s.torso_linear_velocity = e.velocity;
        s.torso_angular_velocity = e.angular_velocity;
        s.deadline_misses = std::array::from_fn(|l| self.report.late_commands[l] as u32);
        s.estimated = if r.imu.is_some() {
            estimated::ROBOT & !estimated::YAW_ODOMETRY | estimated::IMU
        } else {
            estimated::ROBOT
        };
        let rep = &mut self.report;
        rep.max_temperature_c = rep
            .max_temperature_c
            .max(*r.temperature.iter().max().unwrap_or(&0));
        rep.min_voltage_v = r.voltage.iter().fold(rep.min_voltage_v, |m, v| m.min(*v));
    }
}
