//! `leg-agent --leg L1|L2|L3|R1|R2|R3`: the process of one leg. Each step it waits for the
//! coordinator's `StepInfo`, reads the body state and its neighbours' messages of the
//! previous step, runs its controller, and publishes its neighbour message and then its
//! `LegCommand` (in that order, so that the neighbours' messages of step k are out before the
//! simulator can publish step k+1).

mod controller;
mod learning;
mod observation;

use anyhow::{Context, Result, bail};
use clap::Parser;
use iceoryx2::prelude::*;
use observation::{NeighbourInbox, observe};
use shared::bus::{Bus, ControlInbox, Sender, Wake, await_start, drain, wait_until};
use shared::clock::monotonic_ns;
use shared::latency::LatencyStats;
use shared::messages::{
    BodyState, EPISODE_END, LegCommand, NeighbourMessage, PROCESS_LEG0, Ready, Stamp, StepInfo,
};
use shared::run_config::PolicyKind;
use shared::{Leg, RunConfig};
use std::path::PathBuf;
use std::time::{Duration, Instant};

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
    /// Instance name: the bus services live under `hexapod/<instance>/`.
    #[arg(long)]
    instance: String,
    /// Run configuration (TOML), as resolved by the launcher.
    #[arg(long)]
    config: PathBuf,
    /// Run directory to write `latency-<leg>.json` into.
    #[arg(long)]
    run_dir: Option<PathBuf>,
}

/// With no message at all for this long, the rest of the system is gone.
const IDLE_LIMIT: Duration = Duration::from_secs(5);

struct Latencies {
    /// Body state published → read by this leg.
    state_to_leg: LatencyStats,
    /// Step info published → read by this leg.
    info_to_leg: LatencyStats,
    /// Inputs read → command published.
    compute: LatencyStats,
}

fn main() -> Result<()> {
    shared::logging::init();
    let cli = Cli::parse();
    let config = RunConfig::load(&cli.config)?;
    let mut latencies = Latencies {
        state_to_leg: LatencyStats::new(),
        info_to_leg: LatencyStats::new(),
        compute: LatencyStats::new(),
    };
    let result = run(&cli, &config, &mut latencies);
    if let Some(dir) = &cli.run_dir {
        let report = serde_json::json!({
            "leg": cli.leg.name(),
            "state_publish_to_leg_receive": latencies.state_to_leg.summary(),
            "step_info_publish_to_leg_receive": latencies.info_to_leg.summary(),
            "leg_compute": latencies.compute.summary(),
        });
        let path = dir.join(format!("latency-{}.json", cli.leg));
        std::fs::write(&path, serde_json::to_string_pretty(&report)?)
            .with_context(|| format!("writing {}", path.display()))?;
    }
    result.with_context(|| format!("leg-agent {}", cli.leg))
}

fn run(cli: &Cli, config: &RunConfig, latencies: &mut Latencies) -> Result<()> {
    let leg = cli.leg;
    let bus = Bus::new(&cli.instance, &format!("leg-{leg}"))?;
    let mut scripted = controller::build(&config.controller, config.sim.actuation, leg);
    let mut learning = match scripted {
        Some(_) => None,
        None => Some(learning::Learning::new(
            &bus,
            leg,
            config,
            cli.run_dir.as_deref(),
        )?),
    };
    let state_rx = bus.body_state()?.subscriber()?;
    let info_topic = bus.step_info()?;
    let info_rx = info_topic.subscriber()?;
    let info_listener = info_topic.listener()?;
    let neighbour_topic = bus.neighbour()?;
    let neighbour_rx = neighbour_topic.subscriber()?;
    let neighbour_tx = Sender::new(&neighbour_topic)?;
    let command_tx = Sender::new(&bus.leg_command()?)?;
    let control_topic = bus.control()?;
    let mut control = ControlInbox::new(&control_topic)?;
    let control_listener = control_topic.listener()?;
    let ready_tx = Sender::new(&bus.ready()?)?;

    let waitset = WaitSetBuilder::new().create::<ipc::Service>()?;
    let _info_guard = waitset.attach_notification(&info_listener)?;
    let _control_guard = waitset.attach_notification(&control_listener)?;
    let drain_all = || {
        drain(&info_listener);
        drain(&control_listener);
    };
    let ready = Ready {
        process: PROCESS_LEG0 + leg.index() as u8,
        pid: std::process::id(),
    };
    if !await_start(&waitset, &ready_tx, ready, &mut control, drain_all)? {
        return Ok(());
    }

    let spin = Duration::from_micros(config.stepping.spin_us);
    let mut inbox = NeighbourInbox::new(leg);
    let mut state = BodyState::default();
    let mut info: Option<StepInfo> = None;
    let mut last_handled: Option<(u64, u64)> = None;
    let mut episode = 0u64;
    let mut command = [0.0f32; 3];
    let mut message = [0.0f32; shared::messages::NEIGHBOUR_MESSAGE_LEN];
    let mut idle_since = Instant::now();
    loop {
        // Wait for the step info of a step not handled yet, and the body state it belongs to.
        let mut receive = || -> Result<bool> {
            while let Some(s) = info_rx.receive()? {
                let now = monotonic_ns();
                latencies
                    .info_to_leg
                    .record(now.saturating_sub(s.stamp.sent_ns));
                info = Some(*s);
            }
            while let Some(s) = state_rx.receive()? {
                latencies
                    .state_to_leg
                    .record(monotonic_ns().saturating_sub(s.stamp.sent_ns));
                state = *s;
            }
            Ok(match info {
                Some(i) => {
                    // In real time the state may already be newer than the step info: act on the freshest.
                    Some((i.episode, i.stamp.step)) != last_handled
                        && state.episode == i.episode
                        && state.stamp.step >= i.stamp.step
                }
                None => false,
            })
        };
        let mut failed = None;
        let wake = wait_until(
            &waitset,
            config.stepping.wait,
            spin,
            Duration::from_millis(100),
            || {
                receive().unwrap_or_else(|e| {
                    failed = Some(e);
                    true
                })
            },
            drain_all,
        )?;
        if let Some(e) = failed {
            return Err(e);
        }
        if wake == Wake::Terminate || control.stopped()? {
            break;
        }
        if wake == Wake::Timeout {
            if idle_since.elapsed() > IDLE_LIMIT {
                bail!(
                    "no step from the coordinator for {} s",
                    IDLE_LIMIT.as_secs()
                );
            }
            continue;
        }
        idle_since = Instant::now();
        let Some(step_info) = info else { continue };
        let start = monotonic_ns();
        last_handled = Some((step_info.episode, step_info.stamp.step));
        if step_info.episode != episode {
            // A policy switch takes effect here, at the first step of an episode, for all legs.
            if let Some(l) = &mut learning
                && let Some(policy) = PolicyKind::from_code(step_info.policy)
                && policy != l.policy()
            {
                let old = l.policy();
                let dir = cli
                    .run_dir
                    .as_deref()
                    .map(|d| learning::switch_dir(d, step_info.episode));
                l.configure(policy, step_info.episode, dir.as_deref().map(|d| (d, old)))?;
                tracing::info!(%leg, from = %old, to = %policy, episode = step_info.episode, "policy switched");
            }
            episode = step_info.episode;
            if let Some(c) = &mut scripted {
                c.reset();
            }
            inbox.clear();
        }
        while let Some(m) = neighbour_rx.receive()? {
            inbox.offer(&m);
        }
        let stamp = |sent_ns| Stamp {
            step: step_info.stamp.step,
            sent_ns,
        };
        if step_info.done != 0 {
            if let Some(l) = &mut learning {
                l.end_episode(&observe(leg, &state, &step_info, &inbox), &step_info)?;
            }
            command_tx.send(LegCommand {
                stamp: stamp(monotonic_ns()),
                episode,
                leg: leg.index() as u8,
                flags: EPISODE_END,
                command: [0.0; 3],
            })?;
            if let Some(l) = &mut learning {
                l.learn()?;
            }
            continue;
        }
        let obs = observe(leg, &state, &step_info, &inbox);
        match (&mut scripted, &mut learning) {
            (Some(c), _) => c.act(&obs, &mut command, &mut message),
            (None, Some(l)) if l.policy() == PolicyKind::Centralized => {
                // The coordinator's controller decides; this leg relays its commands.
                command = step_info.command[leg.index()];
                message = [
                    command[0],
                    command[1],
                    command[2],
                    f32::from(u8::from(obs.foot_contact)),
                ];
            }
            (None, Some(l)) => l.act(&obs, &step_info, &mut command, &mut message)?,
            (None, None) => unreachable!("a leg has a scripted or a learning controller"),
        }
        neighbour_tx.send(NeighbourMessage {
            stamp: stamp(monotonic_ns()),
            episode,
            leg: leg.index() as u8,
            values: message,
        })?;
        let sent = monotonic_ns();
        command_tx.send(LegCommand {
            stamp: stamp(sent),
            episode,
            leg: leg.index() as u8,
            flags: 0,
            command,
        })?;
        latencies.compute.record(sent.saturating_sub(start));
        // Learning comes after the command, overlapping the physics step.
        if let Some(l) = &mut learning {
            l.learn()?;
        }
    }
    if let Some(l) = &mut learning {
        l.save_checkpoint()?;
    }
    // The weights this leg acts with, so that a run shows that the legs of a group agree.
    if let (Some(l), Some(dir)) = (&mut learning, &cli.run_dir) {
        let parameters = l.parameters();
        let hash = parameters.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, v| {
            (h ^ u64::from(v.to_bits())).wrapping_mul(0x0100_0000_01b3)
        });
        let report = serde_json::json!({
            "leg": leg.name(),
            "leader": l.is_leader(),
            "parameters": parameters.len(),
            "fnv1a": format!("{hash:016x}"),
        });
        std::fs::write(
            dir.join(format!("policy-{leg}.json")),
            serde_json::to_string_pretty(&report)?,
        )?;
    }
    Ok(())
}
