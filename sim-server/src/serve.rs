//! `sim-server serve`: the shell around [`SimTask`] on the bus. It receives the six legs'
//! `LegCommand`s and the coordinator's `StepInfo`, hands each to the task (in real time, also
//! every physics step due on the wall clock), publishes the `BodyState` that follows, and stops
//! on the coordinator's `STOP` or on SIGINT/SIGTERM. Lockstep and real time are the same loop:
//! in real time a timer of the physics period wakes the WaitSet as well.
//!
//! Lockstep: a slow step is waited for: every `stepping.slow_warning_s` the simulator says what
//! is missing; it fails only when no process of the run made progress for
//! `stepping.hang_timeout_s` (`bus::liveness`), naming what is missing and the evidence.

use anyhow::{Context, Result, bail};
use bus::liveness::{Verdict, Watch};
use bus::{Bus, SimPorts, Wake, wait_until};
use iceoryx2::prelude::*;
use shared::RunConfig;
use shared::Step;
use shared::clock::Monotonic;
use shared::run_config::SteppingMode;
use sim_server::RobotModel;
use sim_server::task::{PhysicsTime, SimInput, SimOutput, SimTask};
use std::path::Path;
use std::time::Duration;

pub fn serve(instance: &str, config: &RunConfig, run_dir: &Path) -> Result<()> {
    let model = RobotModel::load(config.sim.model.as_deref())?;
    let task = SimTask::new(config, model)?;
    let bus = Bus::new(instance, "sim")?;
    let ports = SimPorts::open(&bus)?;
    let waitset = WaitSetBuilder::new().create::<ipc::Service>()?;
    let _attached = ports.attach(&waitset)?;
    if !ports.control.await_start(&waitset, || ports.drain())? {
        return Ok(());
    }
    let mut shell = Shell {
        config,
        instance,
        task,
        physics: PhysicsTime::new(config.episodes),
        over: false,
    };
    let result = shell.run(&ports, &waitset);
    let report = shell.task.latency_report(&shell.physics);
    shared::run_dir::write_process_latency(run_dir, "sim", &report)?;
    result
}

/// The simulator's loop: the task, and what the shell measures and knows of the run.
struct Shell<'a> {
    config: &'a RunConfig,
    instance: &'a str,
    task: SimTask,
    physics: PhysicsTime,
    /// The run's last episode is over.
    over: bool,
}

impl Shell<'_> {
    /// Starts the run, then hands the task what arrives until the run is over or stopped.
    fn run(&mut self, ports: &SimPorts, waitset: &WaitSet<ipc::Service>) -> Result<()> {
        let config = self.config;
        let real_time = config.stepping.mode == SteppingMode::RealTime;
        let dt = Duration::from_secs_f64(config.sim.dt);
        let _tick = real_time.then(|| waitset.attach_interval(dt)).transpose()?;
        if real_time {
            // The wall clock of the run starts at a tick of the timer, so that the ticks fall
            // on the physics steps' times and the lateness measured is the timer's jitter.
            first_tick(waitset, dt)?;
        }
        let out = self.task.start(Monotonic::now())?;
        self.publish(ports, out.publish)?;
        let (wait, spin) = (
            config.wait_of("sim"),
            Duration::from_micros(config.stepping.spin_us),
        );
        let mut patience = Watch::new(&config.stepping, self.instance, "sim-server");
        loop {
            let wake = wait_until(
                waitset,
                wait,
                spin,
                Duration::from_millis(100),
                || self.pump(ports),
                || ports.drain(),
            )?;
            if wake == Wake::Terminate || ports.control.stopped()? {
                return Ok(());
            }
            if self.over {
                // The run's last episode is over: no state of an episode that is not part of
                // the run (legs would act and learn on it, or not, as timing has it).
                let mut watch = Watch::new(&config.stepping, self.instance, "sim-server");
                return Ok(ports.await_stop(waitset, &mut watch)?);
            }
            if wake == Wake::Ready {
                patience = Watch::new(&config.stepping, self.instance, "sim-server");
            } else if !real_time {
                check(&mut patience, || self.task.missing())?;
            }
        }
    }

    /// Hands the task every message that has arrived and, in real time, every physics step due
    /// by now; publishes what follows. True when a state went out or the run is over.
    fn pump(&mut self, ports: &SimPorts) -> Result<bool> {
        let due_by = Monotonic::now();
        let mut went_on = false;
        let mut out = SimOutput::default();
        while !self.over {
            let input = if let Some(command) = ports.commands.receive()? {
                SimInput::Command(command)
            } else if let Some(info) = ports.infos.receive()? {
                SimInput::StepInfo(info)
            } else if self.task.physics_due(due_by) {
                SimInput::Tick
            } else {
                break;
            };
            let at = Monotonic::now();
            self.task.step(at, &input, &mut out)?;
            self.physics.record(&out, Monotonic::now().since(at));
            self.publish(ports, out.publish)?;
            self.over |= out.run_over;
            went_on |= out.publish || out.run_over;
        }
        Ok(went_on)
    }

    fn publish(&mut self, ports: &SimPorts, publish: bool) -> Result<()> {
        if publish {
            ports.state_tx.send(self.task.publish(Monotonic::now()))?;
        }
        Ok(())
    }
}

/// Real time: waits for the first tick of the physics timer.
fn first_tick(waitset: &WaitSet<ipc::Service>, dt: Duration) -> Result<()> {
    let mut ticked = false;
    while !ticked {
        waitset
            .wait_and_process_once_with_timeout(
                |_| {
                    ticked = true;
                    CallbackProgression::Continue
                },
                dt * 4,
            )
            .context("waiting for the first tick")?;
    }
    Ok(())
}

/// A lockstep wait's patience: a slow wait says who it waits for, a hung one ends the run.
fn check(watch: &mut Watch, waiting_for: impl FnOnce() -> String) -> Result<()> {
    match watch.check(waiting_for) {
        Verdict::Wait => Ok(()),
        Verdict::Slow(line) => {
            eprintln!("sim-server: lockstep {line}");
            Ok(())
        }
        Verdict::Hung(e) => bail!("lockstep hung: {e}"),
    }
}
