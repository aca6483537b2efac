//! `dxl-emulator`: 18 AX-12A servos on a pseudo-terminal, moving the simulated PhantomX, with
//! faults to inject. It prints the terminal's path, links it at `--link`, and runs until
//! SIGINT or SIGTERM, then writes `--report`.

use anyhow::{Context, Result, bail};
use clap::Parser;
use dxl_emulator::{Emulator, Faults, Pty};
use shared::RunConfig;
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "dxl-emulator",
    version,
    about = "18 AX-12A servos (Dynamixel protocol 1.0) on a pseudo-terminal, moving the simulated PhantomX"
)]
struct Cli {
    /// A run config: its `[hardware]` (ids, offsets, signs, baud) and `[sim]` (the physics
    /// and servo model) are the emulated robot's (default: the defaults of both).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Make a symbolic link to the pseudo-terminal here (the config's `hardware.port`).
    #[arg(long)]
    link: Option<PathBuf>,
    /// A chain per leg, as `hardware.bus = "per-leg"` has it: six terminals, linked at
    /// `LINK-L1` … `LINK-R3`, each with its leg's three servos.
    #[arg(long, requires = "link")]
    per_leg: bool,
    /// The pose the robot starts in, torque off: lying or standing.
    #[arg(long, default_value = "lying")]
    pose: String,
    /// A servo id that never answers (repeatable).
    #[arg(long)]
    missing: Vec<u8>,
    /// Share of status packets sent with a corrupt checksum, 0..=1.
    #[arg(long, default_value_t = 0.0)]
    bad_checksum_rate: f64,
    /// `ID:US`: that servo answers US µs late (repeatable).
    #[arg(long, value_parser = pair::<u64>)]
    late: Vec<(u8, u64)>,
    /// `ID:S`: that servo stops answering S seconds after the start, and still obeys
    /// (repeatable).
    #[arg(long, value_parser = pair::<f64>)]
    silent: Vec<(u8, f64)>,
    /// `ID:S`: that servo overheats S seconds after the start (repeatable).
    #[arg(long, value_parser = pair::<f64>)]
    overheat: Vec<(u8, f64)>,
    /// `ID:S`: that servo is overloaded S seconds after the start (repeatable).
    #[arg(long, value_parser = pair::<f64>)]
    overload: Vec<(u8, f64)>,
    /// An IMU answers as this id on the (first) terminal: the simulated torso's roll, pitch
    /// and heading in servo_bus::imu's table, with an IMU's bias, noise and drift (the
    /// robot's `hardware.imu_id`; docs/hardware.md, An IMU).
    #[arg(long)]
    imu: Option<u8>,
    /// Serve at the normal priority: by default the serving threads ask for a real-time one
    /// (SCHED_FIFO), so that a busy machine does not make the servos late.
    #[arg(long)]
    no_realtime: bool,
    /// The torso height below which the simulated truth counts a fall (60 ms or more in a
    /// row), m: the report's `powered.falls` (default: the walk task's, 0.7 × 0.11 m).
    #[arg(long, default_value_t = dxl_emulator::DEFAULT_FALL_HEIGHT_M)]
    fall_height: f32,
    /// Seed of the corrupt checksums and of the IMU's errors.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Write a JSON report of every servo here when stopped.
    #[arg(long)]
    report: Option<PathBuf>,
}

fn pair<T: std::str::FromStr>(s: &str) -> Result<(u8, T), String> {
    let (id, v) = s
        .split_once(':')
        .ok_or_else(|| format!("`{s}`: give ID:VALUE"))?;
    let id = id.parse().map_err(|_| format!("`{id}`: not a servo id"))?;
    let v = v.parse().map_err(|_| format!("`{v}`: not a number"))?;
    Ok((id, v))
}

fn main() -> Result<()> {
    shared::logging::init();
    let cli = Cli::parse();
    servo_bus::fine_timers();
    let (emulator, config, model, pose) = emulator_of(&cli)?;
    // SIGINT and SIGTERM are taken by this thread alone (sigwait), blocked before any other
    // thread exists so that every thread inherits the mask.
    let signals = block_termination();
    let (ptys, links) = terminals(&cli)?;
    let emulator = std::sync::Arc::new(emulator);
    let physics = emulator.spawn_physics(config.sim.clone(), model, pose);
    let serial: Vec<_> = (ptys.into_iter())
        .map(|(pty, joints)| {
            let (emulator, seed) = (emulator.clone(), cli.seed);
            std::thread::spawn(move || {
                // The whole terminal moves to the thread: a closure that named only
                // `pty.master` would capture that field alone and drop the rest here, the
                // emulator's own end of the slave with it. The master then reads as hung up
                // (POLLHUP) whenever no servo bus has the port open, and a servo bus's first
                // instruction waited out the emulator's back-off for that state.
                let mut pty = pty;
                emulator.serve(&mut pty.master, seed, joints)
            })
        })
        .collect();
    wait_for(&signals);
    emulator
        .stop_flag()
        .store(true, std::sync::atomic::Ordering::Relaxed);
    let _ = physics.join();
    let served: Vec<_> = serial.into_iter().map(|t| t.join()).collect();
    if let Some(path) = &cli.report {
        let text = serde_json::to_string_pretty(&emulator.report())?;
        std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?;
    }
    for link in &links {
        let _ = std::fs::remove_file(link);
    }
    for result in served {
        match result {
            Ok(result) => result.context("serving the pseudo-terminal")?,
            Err(_) => bail!("a serial thread panicked"),
        }
    }
    Ok(())
}

/// The emulated robot the command line and its config describe, checked (no thread yet):
/// its servos with their faults and IMU, its config and model, and the pose it starts in.
fn emulator_of(cli: &Cli) -> Result<(Emulator, RunConfig, robot::RobotModel, shared::InitialPose)> {
    if !(0.0..=1.0).contains(&cli.bad_checksum_rate) {
        bail!("--bad-checksum-rate must be in 0..=1");
    }
    let pose = match cli.pose.as_str() {
        "lying" => shared::InitialPose::Lying,
        "standing" => shared::InitialPose::Standing,
        other => bail!("--pose {other}: use lying or standing"),
    };
    let config = match &cli.config {
        Some(path) => RunConfig::load(path)?,
        None => RunConfig::default(),
    };
    let hardware = config.hardware.clone().unwrap_or_default();
    let model = robot::RobotModel::load(config.sim.model.as_deref())?;
    if let Some(id) = cli.imu
        && let Some(j) = hardware.ids.iter().position(|&s| s == id)
    {
        bail!("--imu {id}: that id is joint {j}'s servo's (hardware.ids)");
    }
    let faults = Faults {
        missing: cli.missing.clone(),
        bad_checksum_rate: cli.bad_checksum_rate,
        late: cli.late.clone(),
        silent: cli.silent.clone(),
        overheat: cli.overheat.clone(),
        overload: cli.overload.clone(),
    };
    if !(cli.fall_height.is_finite() && (0.0..1.0).contains(&cli.fall_height)) {
        bail!(
            "--fall-height {}: give a height in metres, in 0..1",
            cli.fall_height
        );
    }
    let mut emulator = Emulator::new(&hardware, faults, &model)
        .realtime(!cli.no_realtime)
        .fall_height(cli.fall_height);
    if let Some(id) = cli.imu {
        emulator = emulator.with_imu(id, cli.seed);
    }
    Ok((emulator, config, model, pose))
}

/// One terminal for the chain of 18, or one per leg (`--per-leg`: links `LINK-L1` …), each
/// with the joints it serves; and the links made.
#[allow(clippy::type_complexity)]
fn terminals(cli: &Cli) -> Result<(Vec<(Pty, std::ops::Range<usize>)>, Vec<PathBuf>)> {
    let chains: Vec<(String, std::ops::Range<usize>)> = if cli.per_leg {
        (shared::Leg::ALL.iter())
            .map(|l| (format!("-{l}"), l.index() * 3..l.index() * 3 + 3))
            .collect()
    } else {
        vec![(String::new(), 0..shared::NUM_JOINTS)]
    };
    let mut links = Vec::new();
    let mut ptys = Vec::new();
    for (suffix, joints) in chains {
        let pty = Pty::open().context("opening a pseudo-terminal")?;
        if let Some(link) = &cli.link {
            let link = PathBuf::from(format!("{}{suffix}", link.display()));
            let _ = std::fs::remove_file(&link);
            std::os::unix::fs::symlink(&pty.path, &link)
                .with_context(|| format!("linking {}", link.display()))?;
            links.push(link);
        }
        println!(
            "dxl-emulator: {} AX-12A servos on {}",
            joints.len(),
            pty.path.display()
        );
        ptys.push((pty, joints));
    }
    Ok((ptys, links))
}

fn block_termination() -> libc::sigset_t {
    // SAFETY: a signal set we own, and the calling thread's mask.
    unsafe {
        let mut set: libc::sigset_t = std::mem::zeroed();
        libc::sigemptyset(&mut set);
        libc::sigaddset(&mut set, libc::SIGINT);
        libc::sigaddset(&mut set, libc::SIGTERM);
        libc::pthread_sigmask(libc::SIG_BLOCK, &set, std::ptr::null_mut());
        set
    }
}

fn wait_for(set: &libc::sigset_t) {
    let mut signal = 0;
    // SAFETY: sigwait on a set of blocked signals, into a local.
    unsafe { libc::sigwait(set, &mut signal) };
    eprintln!("dxl-emulator: stopping (signal {signal})");
}
