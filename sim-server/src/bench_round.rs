//! `sim-server bench-round`: the 1 → 6 → 1 message round of a control step, measured between
//! real processes: this process publishes a `BodyState`, six peer processes (this binary again,
//! `bench-round-peer`) each answer with a `LegCommand`, and the round ends when all six are in.
//! Run over iceoryx2 with each wait strategy and, as the baseline, over Unix domain sockets.

use anyhow::{Context, Result, bail};
use bus::{Bus, Sender, Wake, drain, wait_until};
use iceoryx2::prelude::*;
use serde::Serialize;
use shared::latency::{LatencyStats, LatencySummary};
use shared::messages::{BodyState, LegCommand, Stamp};
use shared::run_config::WaitStrategy;
use shared::{LEG_COUNT, Leg};
use std::io::{Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

/// Step number that tells the peers to exit.
const STOP: u64 = u64::MAX;
/// A peer that hears nothing for this long exits.
const PEER_IDLE: Duration = Duration::from_secs(5);

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Transport {
    Iceoryx2,
    UnixSocket,
}

#[derive(Clone, Debug, Serialize)]
pub struct RoundResult {
    pub transport: Transport,
    /// Wait strategy on both sides (the Unix-socket baseline always blocks in `read`).
    /// `spin_us` is the spin budget of `spin-then-block` (0 otherwise).
    pub wait: WaitStrategy,
    pub spin_us: u64,
    #[serde(flatten)]
    pub round: LatencySummary,
}

fn strategy_name(s: WaitStrategy) -> &'static str {
    match s {
        WaitStrategy::Block => "block",
        WaitStrategy::SpinThenBlock => "spin-then-block",
        WaitStrategy::Yield => "yield",
    }
}

fn spawn_peers(args: &[String]) -> Result<Vec<Child>> {
    let exe = std::env::current_exe()?;
    Leg::ALL
        .iter()
        .map(|leg| {
            Command::new(&exe)
                .arg("bench-round-peer")
                .args(["--leg", leg.name()])
                .args(args)
                .spawn()
                .context("starting a bench peer")
        })
        .collect()
}

fn reap(peers: &mut [Child]) {
    let start = Instant::now();
    for p in peers.iter_mut() {
        while p.try_wait().ok().flatten().is_none() {
            if start.elapsed() > Duration::from_secs(2) {
                let _ = p.kill();
                let _ = p.wait();
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }
}

/// Takes the commands that arrived; whether all six of `round` are in.
fn all_commands_in(
    rx: &iceoryx2::port::subscriber::Subscriber<ipc::Service, shared::messages::LegCommand, ()>,
    round: u64,
    have: &mut [bool; LEG_COUNT],
) -> bool {
    while let Ok(Some(c)) = rx.receive() {
        if c.stamp.step == round && (c.leg as usize) < LEG_COUNT {
            have[c.leg as usize] = true;
        }
    }
    have.iter().all(|&h| h)
}

/// Runs `rounds` (after `warmup`) rounds over iceoryx2 with `wait` on all sides.
pub fn iceoryx2_rounds(
    wait: WaitStrategy,
    spin_us: u64,
    rounds: u64,
    warmup: u64,
) -> Result<RoundResult> {
    let instance = format!("bench-round-{}-{}", std::process::id(), strategy_name(wait));
    let _held = bus::instance::InstanceLock::acquire(&instance, Duration::ZERO)?;
    let bus = Bus::new(&instance, "sim")?;
    let state_tx = Sender::new(&bus.body_state()?)?;
    let commands = bus.leg_command()?;
    let commands_rx = commands.subscriber()?;
    let listener = commands.listener()?;
    let waitset = WaitSetBuilder::new().create::<ipc::Service>()?;
    let _guard = waitset.attach_notification(&listener)?;
    let mut peers = spawn_peers(&[
        "--instance".into(),
        instance.clone(),
        "--wait".into(),
        strategy_name(wait).into(),
        "--spin-us".into(),
        spin_us.to_string(),
    ])?;
    let ends = RoundEnds {
        state_tx: &state_tx,
        commands_rx: &commands_rx,
        listener: &listener,
        waitset: &waitset,
    };
    let result = measure_rounds(&ends, wait, spin_us, rounds, warmup);
    reap(&mut peers);
    Ok(RoundResult {
        transport: Transport::Iceoryx2,
        wait,
        spin_us: if wait == WaitStrategy::SpinThenBlock {
            spin_us
        } else {
            0
        },
        round: result?.summary(),
    })
}

/// The simulator's end of the iceoryx2 round.
struct RoundEnds<'a> {
    state_tx: &'a Sender<BodyState>,
    commands_rx: &'a iceoryx2::port::subscriber::Subscriber<ipc::Service, LegCommand, ()>,
    listener: &'a iceoryx2::port::listener::Listener<ipc::Service>,
    waitset: &'a WaitSet<ipc::Service>,
}

/// Sends a state per round and waits for the six commands; the round trips after `warmup`.
fn measure_rounds(
    ends: &RoundEnds,
    wait: WaitStrategy,
    spin_us: u64,
    rounds: u64,
    warmup: u64,
) -> Result<LatencyStats> {
    let RoundEnds {
        state_tx,
        commands_rx,
        listener,
        waitset,
    } = *ends;
    // Until every peer's subscriber exists, resend round 0.
    let mut stats = LatencyStats::new();
    let spin = Duration::from_micros(spin_us);
    let mut state = BodyState::default();
    let mut round = 0u64;
    let start = Instant::now();
    while round < warmup + rounds {
        state.stamp = Stamp::unsent(round);
        let sent = Instant::now();
        state_tx.send(state)?;
        let mut have = [false; LEG_COUNT];
        let collect = || Ok::<_, anyhow::Error>(all_commands_in(commands_rx, round, &mut have));
        let limit = Duration::from_millis(20);
        let wake = wait_until(waitset, wait, spin, limit, collect, || drain(listener))?;
        match wake {
            Wake::Ready => {
                if round >= warmup {
                    stats.record(sent.elapsed().as_nanos() as u64);
                }
                round += 1;
            }
            Wake::Terminate => bail!("interrupted"),
            Wake::Timeout if round == 0 && start.elapsed() < Duration::from_secs(10) => {}
            Wake::Timeout => bail!("round {round}: a peer did not answer within 20 ms"),
        }
    }
    state.stamp.step = STOP;
    state_tx.send(state)?;
    Ok(stats)
}

/// A peer of the iceoryx2 round: answers every body state with a command.
pub fn iceoryx2_peer(instance: &str, leg: Leg, wait: WaitStrategy, spin_us: u64) -> Result<()> {
    let bus = Bus::new(instance, &format!("peer-{leg}"))?;
    let states = bus.body_state()?;
    let states_rx = states.subscriber()?;
    let listener = states.listener()?;
    let command_tx = Sender::new(&bus.leg_command()?)?;
    let waitset = WaitSetBuilder::new().create::<ipc::Service>()?;
    let _guard = waitset.attach_notification(&listener)?;
    let spin = Duration::from_micros(spin_us);
    let mut idle = Instant::now();
    loop {
        let mut latest = None;
        let mut poll = || {
            while let Ok(Some(s)) = states_rx.receive() {
                latest = Some(s.stamp.step);
            }
            Ok::<_, anyhow::Error>(latest.is_some())
        };
        match wait_until(
            &waitset,
            wait,
            spin,
            Duration::from_millis(100),
            &mut poll,
            || drain(&listener),
        )? {
            Wake::Terminate => return Ok(()),
            Wake::Timeout if idle.elapsed() > PEER_IDLE => return Ok(()),
            Wake::Timeout => continue,
            Wake::Ready => {}
        }
        idle = Instant::now();
        let Some(step) = latest else { continue };
        if step == STOP {
            return Ok(());
        }
        command_tx.send(LegCommand {
            stamp: Stamp::unsent(step),
            leg: leg.index() as u8,
            ..LegCommand::default()
        })?;
    }
}

/// The same round over Unix domain sockets, every side blocking in `read`.
pub fn socket_rounds(rounds: u64, warmup: u64) -> Result<RoundResult> {
    let path =
        std::env::temp_dir().join(format!("hexapod-bench-round-{}.sock", std::process::id()));
    let _ = std::fs::remove_file(&path);
    let listener =
        UnixListener::bind(&path).with_context(|| format!("binding {}", path.display()))?;
    let mut peers = spawn_peers(&["--socket".into(), path.display().to_string()])?;
    let result = (|| -> Result<LatencyStats> {
        let mut streams: Vec<UnixStream> = Vec::with_capacity(LEG_COUNT);
        for _ in 0..LEG_COUNT {
            let (s, _) = listener.accept()?;
            s.set_read_timeout(Some(Duration::from_secs(5)))?;
            streams.push(s);
        }
        let mut stats = LatencyStats::new();
        // A frame of a body state's size (its bytes are not read: only their count matters,
        // so a frame of zeros with the round in front stands for it, padding and all).
        let mut state = [0u8; size_of::<BodyState>()];
        let mut reply = [0u8; size_of::<LegCommand>()];
        for round in 0..warmup + rounds {
            state[..8].copy_from_slice(&round.to_le_bytes());
            let sent = Instant::now();
            for s in &mut streams {
                s.write_all(&state)?;
            }
            for s in &mut streams {
                s.read_exact(&mut reply)?;
            }
            if round >= warmup {
                stats.record(sent.elapsed().as_nanos() as u64);
            }
        }
        Ok(stats)
    })();
    drop(listener);
    let _ = std::fs::remove_file(&path);
    reap(&mut peers);
    Ok(RoundResult {
        transport: Transport::UnixSocket,
        wait: WaitStrategy::Block,
        spin_us: 0,
        round: result?.summary(),
    })
}

/// A peer of the socket round.
pub fn socket_peer(path: &std::path::Path) -> Result<()> {
    let mut stream =
        UnixStream::connect(path).with_context(|| format!("connecting to {}", path.display()))?;
    stream.set_read_timeout(Some(PEER_IDLE))?;
    let mut state = [0u8; size_of::<BodyState>()];
    // A leg command's worth of bytes (not its padding read as bytes).
    let reply = [0u8; size_of::<LegCommand>()];
    while stream.read_exact(&mut state).is_ok() {
        stream.write_all(&reply)?;
    }
    Ok(())
}

/// The report as a text table.
pub fn table(results: &[RoundResult], rounds: u64) -> String {
    let mut out = format!("1 → 6 → 1 round between 7 processes, {rounds} rounds each\n");
    out.push_str("transport      wait               p50 µs    p99 µs    max µs\n");
    for r in results {
        let transport = match r.transport {
            Transport::Iceoryx2 => "iceoryx2",
            Transport::UnixSocket => "unix socket",
        };
        let wait = if r.wait == WaitStrategy::SpinThenBlock {
            format!("{} ({} µs)", strategy_name(r.wait), r.spin_us)
        } else {
            strategy_name(r.wait).to_string()
        };
        out.push_str(&format!(
            "{transport:<14} {wait:<18} {:>8.1}  {:>8.1}  {:>8.1}\n",
            r.round.p50_us, r.round.p99_us, r.round.max_us
        ));
    }
    out
}
