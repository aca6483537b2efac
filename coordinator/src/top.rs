//! `coordinator ctl --instance NAME top`: a live view of a running instance, refreshed like
//! `dora top` or copper's monitor. Per process: CPU % and resident memory from `/proc`, and
//! from the coordinator's status over its last one-second window: rate, latency p50/p99/max,
//! late steps, drops and deadline misses. `--once --json` prints one snapshot for scripts.

use crate::ctl::{self, Request};
use anyhow::{Result, bail};
use bus::instance::{clock_ticks_per_second, holders, process_usage};
use serde::Serialize;
use shared::messages::CtlReply;
use shared::{LEG_COUNT, Leg};
use std::time::{Duration, Instant};

/// Latency of a process's hop, µs.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct Latency {
    pub p50_us: f32,
    pub p99_us: f32,
    pub max_us: f32,
}

impl Latency {
    fn of([p50_us, p99_us, max_us]: [f32; 3]) -> Latency {
        Latency {
            p50_us,
            p99_us,
            max_us,
        }
    }
}

/// One process in a snapshot.
#[derive(Clone, Debug, Serialize)]
pub struct ProcessRow {
    pub name: String,
    pub pid: u32,
    pub cpu_percent: f64,
    pub rss_mib: f64,
    /// Steps (sim, coordinator) or decisions (legs) per second.
    pub rate_hz: f32,
    /// What it measures: sim, state published → coordinator receive; a leg, its command send
    /// → sim receive; the coordinator, its step (state in → step info out).
    pub latency: Latency,
    /// Legs: states published with its command older than `stepping.late_after_steps`.
    pub late: u64,
    /// Legs: commands lost (`command_drop`).
    pub drops: u64,
    /// Legs: control steps that ended before its command for them had acted.
    pub deadline_misses: u64,
}

/// One view of the instance.
#[derive(Clone, Debug, Serialize)]
pub struct Snapshot {
    pub instance: String,
    pub episode: u64,
    pub episodes: u64,
    pub step: u64,
    pub steps_per_second: f32,
    /// Length of the coordinator's window the rates and latencies come from, s.
    pub window_s: f32,
    pub processes: Vec<ProcessRow>,
}

/// CPU ticks of every recorded process at one instant.
struct Sample {
    at: Instant,
    ticks: Vec<Option<(u64, u64)>>,
}

fn sample(pids: &[(String, u32)]) -> Sample {
    Sample {
        at: Instant::now(),
        ticks: pids.iter().map(|(_, pid)| process_usage(*pid)).collect(),
    }
}

fn row(name: &str, pid: u32, reply: &CtlReply) -> ProcessRow {
    let mut r = ProcessRow {
        name: name.to_string(),
        pid,
        cpu_percent: 0.0,
        rss_mib: 0.0,
        rate_hz: reply.window_steps_per_second,
        latency: Latency::default(),
        late: 0,
        drops: 0,
        deadline_misses: 0,
    };
    let leg = Leg::ALL
        .iter()
        .find(|l| name == format!("leg-agent {l}"))
        .map(|l| l.index());
    match (name, leg) {
        (_, Some(i)) => {
            debug_assert!(i < LEG_COUNT);
            r.rate_hz = reply.leg_rate_hz[i];
            r.latency = Latency::of([
                reply.latency_p50_us[i],
                reply.latency_p99_us[i],
                reply.latency_max_us[i],
            ]);
            (r.late, r.drops, r.deadline_misses) = (
                reply.late_steps[i],
                reply.command_drops[i],
                reply.deadline_misses[i],
            );
        }
        ("sim-server", _) => r.latency = Latency::of(reply.state_latency_us),
        ("coordinator", _) => r.latency = Latency::of(reply.coordinator_step_us),
        _ => {}
    }
    r
}

/// One snapshot, CPU % measured over `over`.
pub fn snapshot(instance: &str, over: Duration) -> Result<Snapshot> {
    let pids: Vec<(String, u32)> = holders(instance)?
        .into_iter()
        .filter(|(name, _)| name != "launch")
        .collect();
    if pids.is_empty() {
        bail!("no running instance `{instance}`");
    }
    let before = sample(&pids);
    std::thread::sleep(over);
    let reply = ctl::request(instance, Request::Status)?;
    let after = sample(&pids);
    let wall = after.at.duration_since(before.at).as_secs_f64().max(1e-3);
    let hz = clock_ticks_per_second() as f64;
    let processes = pids
        .iter()
        .enumerate()
        .map(|(i, (name, pid))| {
            let mut r = row(name, *pid, &reply);
            if let (Some((t0, _)), Some((t1, rss))) = (before.ticks[i], after.ticks[i]) {
                r.cpu_percent = (t1.saturating_sub(t0)) as f64 / hz / wall * 100.0;
                r.rss_mib = rss as f64 / (1024.0 * 1024.0);
            }
            r
        })
        .collect();
    Ok(Snapshot {
        instance: instance.to_string(),
        episode: reply.episode,
        episodes: reply.episodes,
        step: reply.step,
        steps_per_second: reply.steps_per_second,
        window_s: reply.window_s,
        processes,
    })
}

/// The snapshot as a table.
pub fn render(s: &Snapshot) -> String {
    let mut out = format!(
        "instance {}  episode {}/{}  step {}  {:.0} steps/s  (window {:.1} s)\n",
        s.instance,
        s.episode + 1,
        s.episodes,
        s.step,
        s.steps_per_second,
        s.window_s
    );
    out.push_str(
        "process         pid    CPU %   RSS MiB   rate Hz   p50 µs   p99 µs   max µs   late  \
         drops  misses\n",
    );
    for p in &s.processes {
        out.push_str(&format!(
            "{:<14} {:>6} {:>7.1} {:>9.1} {:>9.1} {:>8.0} {:>8.0} {:>8.0} {:>6} {:>6} {:>7}\n",
            p.name,
            p.pid,
            p.cpu_percent,
            p.rss_mib,
            p.rate_hz,
            p.latency.p50_us,
            p.latency.p99_us,
            p.latency.max_us,
            p.late,
            p.drops,
            p.deadline_misses
        ));
    }
    out
}

/// `ctl top`: refreshes every `interval` until the instance ends or Ctrl-C; `once` prints one
/// snapshot (as JSON with `json`).
pub fn top(instance: &str, interval: Duration, once: bool, json: bool) -> Result<()> {
    if once {
        let s = snapshot(instance, interval)?;
        if json {
            println!("{}", serde_json::to_string_pretty(&s)?);
        } else {
            print!("{}", render(&s));
        }
        return Ok(());
    }
    loop {
        let s = match snapshot(instance, interval) {
            Ok(s) => s,
            Err(e) if !bus::instance::is_running(instance)? => {
                println!("instance `{instance}` has ended");
                tracing::debug!("last snapshot: {e:#}");
                return Ok(());
            }
            Err(e) => return Err(e),
        };
        if json {
            println!("{}", serde_json::to_string(&s)?);
        } else {
            // Clear the screen and go home, as top does.
            print!("\x1b[2J\x1b[H{}", render(&s));
        }
    }
}
