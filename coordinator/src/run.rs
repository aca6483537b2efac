//! `coordinator run`: the experiment loop. Waits until every process is ready, starts the run,
//! and for each body state computes the task reward, assigns it to the legs with their group
//! and phase, ends episodes, logs, answers the control client, and stops everyone at the end.

use crate::central::Central;
use crate::policy;
use crate::run_log::{RunLog, StepRecord};
use crate::task;
use anyhow::{Result, bail};
use iceoryx2::prelude::*;
use shared::bus::{Bus, Sender, Wake, drain, wait_until};
use shared::clock::monotonic_ns;
use shared::latency::LatencyStats;
use shared::messages::{
    BodyState, CONTROL_START, CONTROL_STOP, CTL_STOP, CTL_SWITCH, Control, CtlReply, NO_POLICY,
    PROCESS_LEG0, PROCESS_SIM, Stamp, StepInfo,
};
use shared::run_config::{ControllerKind, PolicyKind};
use shared::{JOINTS_PER_LEG, LEG_COUNT, Leg, RunConfig};
use std::path::Path;
use std::time::{Duration, Instant};

/// How long the processes have to open their ports at start-up.
const READY_TIMEOUT: Duration = Duration::from_secs(30);
/// With no body state for this long during the run, the simulator is gone.
const IDLE_LIMIT: Duration = Duration::from_secs(5);

/// What the control client can see.
struct Status {
    reply: CtlReply,
    latency: [LatencyStats; LEG_COUNT],
    stop_requested: bool,
    /// A DDPG run can switch policy; a scripted one cannot.
    switchable: bool,
    /// The policy to take up at the next episode boundary.
    pending: Option<PolicyKind>,
}

type CtlServer =
    iceoryx2::port::server::Server<ipc::Service, shared::messages::CtlRequest, (), CtlReply, ()>;

fn serve_ctl(server: &CtlServer, status: &mut Status, started: Instant, steps: u64) -> Result<()> {
    while let Some(request) = server.receive()? {
        let mut reply = status.reply;
        match request.kind {
            CTL_STOP => {
                status.stop_requested = true;
                tracing::info!("stop requested by the control client");
            }
            CTL_SWITCH => match PolicyKind::from_code(request.policy) {
                Some(p) if status.switchable => {
                    status.pending = Some(p);
                    tracing::info!(policy = %p, "policy switch requested for the next episode");
                }
                _ => reply.refused = 1,
            },
            _ => {}
        }
        reply.pending_policy = status.pending.map_or(NO_POLICY, PolicyKind::code);
        for leg in 0..LEG_COUNT {
            let s = status.latency[leg].summary();
            reply.latency_p50_us[leg] = s.p50_us as f32;
            reply.latency_p99_us[leg] = s.p99_us as f32;
        }
        reply.steps_per_second = steps as f32 / started.elapsed().as_secs_f32().max(1e-3);
        reply.stopping = u8::from(status.stop_requested);
        request.send_copy(reply)?;
    }
    Ok(())
}

pub fn run(instance: &str, config: &RunConfig, run_dir: &Path) -> Result<()> {
    let bus = Bus::new(instance, "coordinator")?;
    let state_topic = bus.body_state()?;
    let state_rx = state_topic.subscriber()?;
    let state_listener = state_topic.listener()?;
    let info_tx = Sender::new(&bus.step_info()?)?;
    let control_tx = Sender::new(&bus.control()?)?;
    let ready_rx = bus.ready()?.subscriber()?;
    let ctl_server: CtlServer = bus.ctl(true)?.server_builder().create()?;
    let waitset = WaitSetBuilder::new().create::<ipc::Service>()?;
    let _state_guard = waitset.attach_notification(&state_listener)?;
    let drain_state = || drain(&state_listener);

    let mut log = RunLog::create(
        run_dir,
        config.episode_steps as usize,
        config.first_episode > 0,
    )?;
    let mut status = Status {
        reply: CtlReply {
            episodes: config.episodes,
            ..CtlReply::default()
        },
        latency: std::array::from_fn(|_| LatencyStats::new()),
        stop_requested: false,
        switchable: config.controller.kind == ControllerKind::Ddpg,
        pending: None,
    };
    let stop = |control_tx: &Sender<Control>| {
        control_tx.send(Control {
            stamp: Stamp {
                step: 0,
                sent_ns: monotonic_ns(),
            },
            command: CONTROL_STOP,
        })
    };

    // Readiness barrier: the simulator and the six legs.
    let started = Instant::now();
    let mut ready = [false; LEG_COUNT + 1];
    loop {
        while let Some(r) = ready_rx.receive()? {
            match r.process {
                PROCESS_SIM => ready[0] = true,
                p if (PROCESS_LEG0..PROCESS_LEG0 + LEG_COUNT as u8).contains(&p) => {
                    ready[1 + (p - PROCESS_LEG0) as usize] = true
                }
                _ => {}
            }
        }
        if ready.iter().all(|&r| r) {
            break;
        }
        serve_ctl(&ctl_server, &mut status, started, 0)?;
        if status.stop_requested {
            stop(&control_tx)?;
            return Ok(());
        }
        if started.elapsed() > READY_TIMEOUT {
            let missing: Vec<&str> = std::iter::once("sim-server")
                .chain(Leg::ALL.iter().map(|l| l.name()))
                .zip(ready)
                .filter(|(_, r)| !r)
                .map(|(n, _)| n)
                .collect();
            bail!(
                "not ready after {} s: {}",
                READY_TIMEOUT.as_secs(),
                missing.join(", ")
            );
        }
        let wake = waitset.wait_and_process_once_with_timeout(
            |_| CallbackProgression::Continue,
            Duration::from_millis(20),
        )?;
        if matches!(
            wake,
            iceoryx2::waitset::WaitSetRunResult::TerminationRequest
                | iceoryx2::waitset::WaitSetRunResult::Interrupt
        ) {
            stop(&control_tx)?;
            return Ok(());
        }
    }
    println!(
        "all 8 processes ready after {:.0} ms; running {} episodes of {} steps",
        started.elapsed().as_secs_f64() * 1e3,
        config.episodes,
        config.episode_steps
    );
    control_tx.send(Control {
        stamp: Stamp {
            step: 0,
            sent_ns: monotonic_ns(),
        },
        command: CONTROL_START,
    })?;

    let run_start = Instant::now();
    let (mut group, phase) = policy::assignment(&config.controller);
    let mut policy = config.controller.policy;
    let learned = config.controller.kind == ControllerKind::Ddpg;
    let mut central = (learned && policy == PolicyKind::Centralized)
        .then(|| Central::new(config, run_dir, config.first_episode))
        .transpose()?;
    let mut commands = [[0.0f32; JOINTS_PER_LEG]; LEG_COUNT];
    let mut switches = Vec::new();
    status.reply.policy = if learned { policy.code() } else { NO_POLICY };
    let control_dt = config.control_dt() as f32;
    let mut current: Option<BodyState> = None;
    let mut previous = BodyState::default();
    let mut handled: Option<(u64, u64)> = None;
    let mut episode = u64::MAX;
    let mut returns = [0.0f32; LEG_COUNT];
    let mut episodes_done = config.first_episode;
    let mut total_steps = 0u64;
    let mut return_sum = 0.0f64;
    let mut last_final_height = 0.0f32;
    let mut idle_since = Instant::now();
    let spin = Duration::from_micros(config.stepping.spin_us);
    let outcome = loop {
        let mut failed = None;
        let wake = wait_until(
            &waitset,
            config.stepping.wait,
            spin,
            Duration::from_millis(100),
            || {
                loop {
                    match state_rx.receive() {
                        Ok(Some(s)) => current = Some(*s),
                        Ok(None) => break,
                        Err(e) => {
                            failed = Some(e);
                            return true;
                        }
                    }
                }
                current.is_some_and(|s| Some((s.episode, s.stamp.step)) != handled)
            },
            drain_state,
        )?;
        if let Some(e) = failed {
            bail!("receiving body state: {e:?}");
        }
        serve_ctl(&ctl_server, &mut status, run_start, total_steps)?;
        match wake {
            Wake::Terminate => break "interrupted",
            Wake::Timeout => {
                if idle_since.elapsed() > IDLE_LIMIT {
                    stop(&control_tx)?;
                    bail!(
                        "no body state from sim-server for {} s",
                        IDLE_LIMIT.as_secs()
                    );
                }
                continue;
            }
            Wake::Ready => {}
        }
        idle_since = Instant::now();
        let Some(state) = current else { continue };
        handled = Some((state.episode, state.stamp.step));
        for leg in 0..LEG_COUNT {
            if state.command_latency_us[leg] > 0.0 {
                status.latency[leg].record((state.command_latency_us[leg] * 1000.0) as u64);
            }
        }
        if state.episode != episode {
            episode = state.episode;
            returns = [0.0; LEG_COUNT];
            previous = state;
        }
        let step = state.stamp.step;
        let reward = if step == 0 {
            [0.0; LEG_COUNT]
        } else {
            [task::reward(&config.task, &previous, &state, control_dt); LEG_COUNT]
        };
        if step > 0 {
            for (r, x) in returns.iter_mut().zip(reward) {
                *r += x;
            }
            log.record_step(StepRecord::new(step, reward, &state));
            total_steps += 1;
        }
        let terminal = task::terminated(&config.task, &state);
        let done = step >= config.episode_steps || terminal || status.stop_requested;
        let next_policy = match status.pending {
            Some(p) if done && !status.stop_requested => p,
            _ => policy,
        };
        if let Some(c) = &mut central {
            c.step(&state, reward[0], done, terminal, &mut commands);
        }
        info_tx.send(StepInfo {
            stamp: Stamp {
                step,
                sent_ns: monotonic_ns(),
            },
            episode,
            reward,
            done: u8::from(done),
            terminal: u8::from(terminal),
            group,
            phase,
            policy: policy.code(),
            next_policy: next_policy.code(),
            command: commands,
        })?;
        if let Some(c) = &mut central {
            c.learn();
        }
        status.reply.episode = episode;
        status.reply.step = step;
        status.reply.last_reward = reward;
        status.reply.episode_return = returns;
        previous = state;
        if done {
            last_final_height = state.torso_position[2];
            log.end_episode(episode, &returns, last_final_height)?;
            if let Some(c) = &mut central {
                c.end_episode(episode)?;
            }
            status.pending = None;
            if next_policy != policy {
                // The switch: every leg sees the new policy in the next episode's first step.
                println!(
                    "policy {policy} -> {next_policy} from episode {} (0-based, as in episodes.csv)",
                    episode + 1
                );
                log.record_switch(episode + 1, policy, next_policy)?;
                switches.push(serde_json::json!({
                    "episode": episode + 1, "from": policy.name(), "to": next_policy.name(),
                }));
                if next_policy == PolicyKind::Centralized {
                    let mut fresh = config.clone();
                    fresh.controller.resume = None;
                    fresh.controller.evaluate = None;
                    central = Some(Central::new(&fresh, run_dir, episode + 1)?);
                } else {
                    central = None;
                }
                policy = next_policy;
                group = policy.groups();
                status.reply.policy = policy.code();
            }
            episodes_done += 1;
            let mean = returns.iter().sum::<f32>() / LEG_COUNT as f32;
            return_sum += f64::from(mean);
            let every = config.progress_every.max(1);
            if episodes_done.is_multiple_of(every) || episodes_done == config.episodes {
                println!(
                    "episode {episodes_done}/{}  return {mean:.2}  final torso height {:.3} m  {:.0} steps/s",
                    config.episodes,
                    last_final_height,
                    total_steps as f64 / run_start.elapsed().as_secs_f64().max(1e-3)
                );
            }
            if episodes_done >= config.episodes || status.stop_requested {
                break if status.stop_requested {
                    "stopped"
                } else {
                    "finished"
                };
            }
        }
    };
    stop(&control_tx)?;
    if let Some(c) = &central {
        c.save()?;
    }
    let wall = run_start.elapsed().as_secs_f64();
    log.write_summary(&serde_json::json!({
        "outcome": outcome,
        "episodes": episodes_done,
        "steps": total_steps,
        "wall_seconds": wall,
        "steps_per_second": total_steps as f64 / wall.max(1e-9),
        "first_episode": config.first_episode,
        "mean_return": if episodes_done > config.first_episode { return_sum / (episodes_done - config.first_episode) as f64 } else { 0.0 },
        "last_final_torso_height": last_final_height,
        "policy": learned.then(|| policy.name()),
        "switches": switches,
    }))?;
    Ok(())
}
