//! `leg-agent --leg L1|L2|L3|R1|R2|R3`: the process of one leg, an event loop around its
//! [`LegTask`](task::LegTask). It acts on each `BodyState` as soon as it arrives, with its
//! neighbours' messages of the previous step, publishing its neighbour message and then its
//! `LegCommand` (in that order, so that the neighbours' messages of step k are out before the
//! simulator can publish step k+1); the coordinator's `StepInfo` of the same step, computed in
//! parallel, completes the leg's transition. A group leader learns after its command.

use anyhow::{Context, Result};
use bus::Bus;
use clap::Parser;
use iceoryx2::prelude::*;
mod ports;

use leg_agent::observation::NeighbourInbox;
use leg_agent::task::{Await, LegInput, LegOutput, LegTask};
use ports::{Event, Latencies, Ports};
use shared::Step;
use shared::clock::Monotonic;
use shared::latency::LegReport;
use shared::process_args::ProcessArgs;
use shared::run_config::SteppingMode;
use shared::run_dir::{self, PolicyHash};
use shared::{Leg, RunConfig};
use std::path::Path;

#[derive(Parser)]
#[command(
    name = "leg-agent",
    version,
    about = "Controller process of one hexapod leg"
)]
struct Cli {
    /// The leg this process controls: L1 L2 L3 (left, front to rear) or R1 R2 R3.
    #[arg(long)]
    leg: Leg,
    /// `--run-dir` receives `latency-<leg>.json` and `policy-<leg>.json`.
    #[command(flatten)]
    process: ProcessArgs,
}

fn main() -> Result<()> {
    shared::logging::init();
    let cli = Cli::parse();
    let config = RunConfig::load(&cli.process.config)?;
    let mut latencies = Latencies::default();
    let leg = cli.leg;
    let mut task = LegTask::new(leg, &config, Some(&cli.process.run_dir))
        .with_context(|| format!("leg-agent {leg}"))?;
    let knobs = config.latency.leg(leg);
    let mut inbox = NeighbourInbox::new(leg, &knobs, config.seed, config.control_dt());
    let result = run(&cli, &config, &mut task, &mut inbox, &mut latencies);
    let report = LegReport {
        leg: leg.name().to_string(),
        state_publish_to_leg_receive: latencies.state_to_leg.summary(),
        step_info_publish_to_leg_receive: latencies.info_to_leg.summary(),
        leg_compute: latencies.compute.summary(),
        learner_wait: task.learner_waits().unwrap_or_default(),
        observation_age_steps: task.counts.observation_age_steps.summary(),
        neighbour_drops: inbox.dropped(),
        decisions: task.counts.decisions,
        steps: task.counts.steps,
    };
    run_dir::write_process_latency(&cli.process.run_dir, leg.name(), &report)?;
    result.with_context(|| format!("leg-agent {leg}"))
}

/// The leg's step on a state received at `at`, first preparing a switch's new controller,
/// taking a leader's snapshot of its learner, or waiting for its group's weights where a sync
/// step needs them; false when the run stopped during that wait.
fn act(
    task: &mut LegTask,
    ports: &Ports,
    waitset: &WaitSet<ipc::Service>,
    at: Monotonic,
    input: &LegInput,
    out: &mut LegOutput,
) -> Result<bool> {
    loop {
        task.step(at, input, out)?;
        match out.awaits {
            None => return Ok(true),
            Some(Await::Switch(switch)) => {
                let brain = task.prepare(&switch)?;
                task.offer_switch(&switch, brain);
            }
            Some(Await::Snapshot) => task.take_snapshot()?,
            Some(Await::Weights {
                group,
                leader,
                version,
            }) => {
                if !ports.await_weights(waitset, group, leader, version, task)? {
                    return Ok(false);
                }
            }
        }
    }
}

fn run(
    cli: &Cli,
    config: &RunConfig,
    task: &mut LegTask,
    inbox: &mut NeighbourInbox,
    latencies: &mut Latencies,
) -> Result<()> {
    let leg = cli.leg;
    let bus = Bus::new(&cli.process.instance, &format!("leg-{leg}"))?;
    let (ports, mut inputs) = Ports::open(&bus, leg, config)?;
    let waitset = WaitSetBuilder::new().create::<ipc::Service>()?;
    let _guards = ports.attach(&waitset)?;
    if !ports.await_start(&waitset, &mut inputs)? {
        return Ok(());
    }
    let lockstep = config.stepping.mode == SteppingMode::Lockstep;
    let mut out = LegOutput::default();
    // Held for its attachment: what wakes the leg (it changes when a switch starts or ends a
    // relay).
    let mut _step_guard = None;
    let mut relayed = None;
    loop {
        let relaying = task.relays();
        if relayed != Some(relaying) {
            drop(_step_guard.take());
            _step_guard = Some(ports.attach_step(&waitset, relaying)?);
            relayed = Some(relaying);
        }
        match inputs.next_event(&ports, &waitset, latencies)? {
            Event::Info(info) => {
                task.step(Monotonic::now(), &LegInput::Info(&info), &mut out)?;
                ports.send(&out, task)?;
                if let Some(persist) = &out.persist {
                    task.persist(persist)?;
                }
            }
            Event::State(state) => {
                let start = Monotonic::now();
                ports.read_neighbours(inbox)?;
                if !lockstep {
                    ports.take_weights(task)?;
                }
                let input = LegInput::State {
                    state: &state,
                    inbox,
                };
                if !act(task, &ports, &waitset, start, &input, &mut out)? {
                    break;
                }
                ports.send(&out, task)?;
                if out.command.is_some() {
                    latencies.compute.record(Monotonic::now().since(start));
                }
                // Learning comes after the command, overlapping the physics step.
                ports.take_transitions(task)?;
                task.learn(state.seq)?;
            }
            Event::Stop => break,
        }
    }
    task.finish()?;
    write_policy_hash(&cli.process.run_dir, leg, task)?;
    Ok(())
}

/// The weights this leg acts with, so that a run shows that the legs of a group agree.
fn write_policy_hash(dir: &Path, leg: Leg, task: &mut LegTask) -> Result<()> {
    let Some((leader, parameters)) = task.acting_weights() else {
        return Ok(());
    };
    let hash = parameters.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, v| {
        (h ^ u64::from(v.to_bits())).wrapping_mul(0x0100_0000_01b3)
    });
    let report = PolicyHash {
        leg: leg.name().to_string(),
        leader,
        parameters: parameters.len(),
        fnv1a: format!("{hash:016x}"),
    };
    let path = run_dir::policy_hash(dir, leg.name());
    std::fs::write(&path, serde_json::to_string_pretty(&report)?)
        .with_context(|| format!("writing {}", path.display()))
}
