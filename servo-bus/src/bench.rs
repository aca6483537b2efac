//! `servo-bus bench`: how long the bus takes on this machine, which no test asserts. It starts
//! `dxl-emulator` (beside this binary) for one bus of 18 and for a chain per leg, times the
//! control step (the SYNC_WRITE of the goals and a read of every servo) at each return delay,
//! and sets each against the latency study's bus model (`one-bus`, `bus-per-leg`). Given the
//! directory of a run on the emulated robot, it adds that run's state-to-command latency (from
//! its `servo-bus.json`). The report is one JSON document.

use crate::servos::ServoSet;
use anyhow::{Context, Result, bail};
use shared::hardware::{BusLayout, HardwareConfig};
use shared::latency::{LatencyStats, LatencySummary};
use shared::latency_knobs::BusProfile;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The report `servo-bus bench` writes.
#[derive(Debug, serde::Serialize)]
pub struct BenchReport {
    pub machine: Machine,
    pub steps: usize,
    pub layouts: Vec<LayoutTiming>,
    /// From each state's publication to the SYNC_WRITE answering it, in the given run, µs.
    pub state_to_command_us: Option<LatencySummary>,
    pub state_to_command_run: Option<PathBuf>,
}

/// What the figures came from.
#[derive(Debug, serde::Serialize)]
pub struct Machine {
    pub host: String,
    pub cpus: usize,
    pub cpu_model: String,
}

/// One layout at one return delay: the control step measured and modelled.
#[derive(Debug, serde::Serialize)]
pub struct LayoutTiming {
    /// `one-bus` or `bus-per-leg` (a chain per leg, read at once).
    pub layout: &'static str,
    pub return_delay_us: u32,
    pub step_us: LatencySummary,
    /// The latency study's model of the same step (its last leg's command delay), µs.
    pub modelled_us: f64,
    /// Measured p50 over modelled.
    pub p50_over_model: f64,
}

/// Runs the bench: `steps` control steps per layout and return delay.
pub fn bench(steps: usize, run: Option<&Path>) -> Result<BenchReport> {
    if steps == 0 {
        bail!("--steps must be at least 1");
    }
    let mut layouts = Vec::new();
    for per_leg in [false, true] {
        let dir = std::env::temp_dir().join(format!("servo-bus-bench-{}", std::process::id()));
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let emulator = Emulator::start(&dir, per_leg)?;
        for return_delay_us in [500, 0] {
            layouts.push(time_layout(&emulator, per_leg, return_delay_us, steps)?);
            let last = layouts.last().expect("pushed");
            eprintln!(
                "servo-bus bench: {} at {} µs return delay: p50 {:.0} µs a step, modelled {:.0}",
                last.layout, last.return_delay_us, last.step_us.p50_us, last.modelled_us
            );
        }
        drop(emulator);
        let _ = std::fs::remove_dir_all(&dir);
    }
    let state_to_command_us = match run {
        Some(dir) => Some(state_to_command(dir)?),
        None => None,
    };
    Ok(BenchReport {
        machine: machine(),
        steps,
        layouts,
        state_to_command_us,
        state_to_command_run: run.map(Path::to_path_buf),
    })
}

fn time_layout(
    emulator: &Emulator,
    per_leg: bool,
    return_delay_us: u32,
    steps: usize,
) -> Result<LayoutTiming> {
    // A generous reply timeout: a late reply is measured as late, not retried (which would
    // count its timeout and the retry as bus time).
    let mut h = HardwareConfig {
        port: emulator.link.display().to_string(),
        return_delay_us,
        reply_timeout_ms: 20.0,
        pose_speed: 3.0,
        ..HardwareConfig::default()
    };
    if per_leg {
        h.bus = BusLayout::PerLeg;
        h.leg_ports = (shared::Leg::ALL.iter())
            .map(|l| format!("{}-{l}", emulator.link.display()))
            .collect();
    }
    let model = robot::RobotModel::phantomx()?;
    let mut servos = ServoSet::open(&h, &model)?;
    servos.prepare()?;
    let goals = servos.read()?.angle;
    let mut stats = LatencyStats::new();
    for _ in 0..steps {
        let start = Instant::now();
        servos.write_goals(&goals)?;
        servos.read()?;
        stats.record(start.elapsed().as_nanos() as u64);
        // A control period leaves the bus idle for the rest of its 20 ms: so does the bench.
        std::thread::sleep(Duration::from_millis(5));
    }
    let (layout, profile, leg) = if per_leg {
        ("bus-per-leg", BusProfile::BusPerLeg, 0)
    } else {
        ("one-bus", BusProfile::OneBus, shared::LEG_COUNT - 1)
    };
    let modelled_us = f64::from(profile.command_delay_ms(return_delay_us as f32, 8)[leg]) * 1e3;
    let step_us = stats.summary();
    Ok(LayoutTiming {
        layout,
        return_delay_us,
        p50_over_model: step_us.p50_us / modelled_us,
        step_us,
        modelled_us,
    })
}

/// The `state_to_command_us` of a run's `servo-bus.json`.
fn state_to_command(run: &Path) -> Result<LatencySummary> {
    let path = run.join(crate::serve::REPORT);
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("{}: not a run on the robot?", path.display()))?;
    let report: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("reading {}", path.display()))?;
    serde_json::from_value(report["state_to_command_us"].clone())
        .with_context(|| format!("{}: no state_to_command_us", path.display()))
}

fn machine() -> Machine {
    let cpu_model = std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find_map(|l| l.strip_prefix("model name")?.split_once(':'))
                .map(|(_, m)| m.trim().to_string())
        })
        .unwrap_or_default();
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_string())
        .unwrap_or_default();
    Machine {
        host,
        cpus: std::thread::available_parallelism().map_or(1, usize::from),
        cpu_model,
    }
}

/// A `dxl-emulator` of the bench's own, stopped when dropped.
struct Emulator {
    child: Child,
    link: PathBuf,
}

impl Emulator {
    fn start(dir: &Path, per_leg: bool) -> Result<Emulator> {
        let exe = std::env::current_exe()?;
        let program = exe.with_file_name("dxl-emulator");
        let link = dir.join("dxl");
        let mut command = Command::new(&program);
        command.arg("--link").arg(&link).stdout(Stdio::null());
        if per_leg {
            command.arg("--per-leg");
        }
        let child = command
            .spawn()
            .with_context(|| format!("starting {}", program.display()))?;
        let emulator = Emulator { child, link };
        let ready = if per_leg {
            dir.join("dxl-R3")
        } else {
            emulator.link.clone()
        };
        let start = Instant::now();
        while !ready.exists() {
            if start.elapsed() > Duration::from_secs(10) {
                bail!("dxl-emulator made no pseudo-terminal within 10 s");
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        Ok(emulator)
    }
}

impl Drop for Emulator {
    fn drop(&mut self) {
        // SAFETY: signalling our own child.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        let _ = self.child.wait();
    }
}
