//! `servo-bus`: the real robot. `serve` takes sim-server's place in a run with `[hardware]`
//! (started by `scripts/launch`), `check` is the dry run, `calibrate` measures the offsets.

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use servo_bus::servos::ServoSet;
use shared::RunConfig;
use shared::hardware::HardwareConfig;
use shared::process_args::ProcessArgs;
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "servo-bus",
    version,
    about = "The PhantomX's 18 AX-12A servos over Dynamixel protocol 1.0, in sim-server's place"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Drive the robot on the iceoryx2 bus of an instance (started by `scripts/launch` for a
    /// run whose config has `[hardware]`).
    Serve(ProcessArgs),
    /// The dry run: ping every servo of the config's `[hardware]` and print its model,
    /// firmware, voltage, temperature and position. Torque stays off.
    Check(Target),
    /// Print the `offsets` that make the robot's present pose read as the reference pose:
    /// with torque off, put every joint at its reference by hand, then run this.
    Calibrate {
        #[command(flatten)]
        target: Target,
        /// The reference pose: `zero` (every joint at its URDF zero: legs straight out,
        /// level) or `standing`.
        #[arg(long, default_value = "zero")]
        pose: String,
    },
    /// Time the bus on this machine against `dxl-emulator` (started beside this binary): the
    /// control step on one bus of 18 and on a chain per leg, at return delays 500 and 0 µs,
    /// against the latency study's `one-bus` and `bus-per-leg` models; writes a JSON report.
    /// `scripts/bench-robot` runs it with a run on the emulated robot for `--run`.
    Bench {
        /// Control steps timed per layout and return delay.
        #[arg(long, default_value_t = 200)]
        steps: usize,
        /// A run's directory on the emulated robot: its state-to-command latency (from its
        /// `servo-bus.json`) goes in the report.
        #[arg(long, value_name = "RUN_DIR")]
        run: Option<PathBuf>,
        /// Where the report goes.
        #[arg(long, default_value = "target/robot-bench.json")]
        out: PathBuf,
    },
}

#[derive(clap::Args)]
struct Target {
    /// A run config with a `[hardware]` table (default: the table's defaults).
    #[arg(long)]
    config: Option<PathBuf>,
    /// The serial port, in place of the config's `hardware.port`.
    #[arg(long)]
    port: Option<String>,
    /// Print one JSON document instead of a table.
    #[arg(long)]
    json: bool,
}

impl Target {
    fn hardware(&self) -> Result<HardwareConfig> {
        let mut h = match &self.config {
            Some(path) => {
                let config = RunConfig::load(path)?;
                config.hardware.with_context(|| {
                    format!(
                        "{}: no [hardware] table (see docs/hardware.md)",
                        path.display()
                    )
                })?
            }
            None => HardwareConfig::default(),
        };
        if let Some(port) = &self.port {
            h.port = port.clone();
        }
        h.validate()?;
        Ok(h)
    }
}

fn main() -> Result<()> {
    shared::logging::init();
    servo_bus::signals::install();
    servo_bus::fine_timers();
    match Cli::parse().command {
        Command::Serve(process) => {
            let config = RunConfig::load(&process.config)?;
            servo_bus::serve::serve(&process.instance, &config, &process.run_dir)
        }
        Command::Check(target) => check(&target),
        Command::Calibrate { target, pose } => calibrate(&target, &pose),
        Command::Bench { steps, run, out } => {
            let report = servo_bus::bench::bench(steps, run.as_deref())?;
            let text = serde_json::to_string_pretty(&report)?;
            std::fs::write(&out, text + "\n")
                .with_context(|| format!("writing {}", out.display()))?;
            println!("servo-bus bench: report in {}", out.display());
            Ok(())
        }
    }
}

fn check(target: &Target) -> Result<()> {
    let h = target.hardware()?;
    let model = robot::RobotModel::phantomx()?;
    let mut servos = ServoSet::open(&h, &model)?;
    let infos = servos.check()?;
    if target.json {
        println!("{}", serde_json::to_string_pretty(&infos)?);
        return Ok(());
    }
    println!(
        "{:<24} {:>5} {:>8} {:>8} {:>6} {:>8}",
        "servo", "model", "firmware", "voltage", "°C", "position"
    );
    for s in &infos {
        println!(
            "{:<24} {:>5} {:>8} {:>7.1}V {:>6} {:>8}",
            s.joint, s.model, s.firmware, s.voltage, s.temperature, s.position
        );
    }
    println!("{} servos answered; torque was not enabled", infos.len());
    Ok(())
}

fn calibrate(target: &Target, pose: &str) -> Result<()> {
    let reference = match pose {
        "zero" => [0.0; shared::NUM_JOINTS],
        "standing" => robot::pose::joint_angles(shared::InitialPose::Standing),
        other => anyhow::bail!("--pose {other}: use zero or standing"),
    };
    let h = target.hardware()?;
    let model = robot::RobotModel::phantomx()?;
    let mut servos = ServoSet::open(&h, &model)?;
    servos.check()?;
    let offsets = servos.offsets_for(&reference)?;
    if target.json {
        println!("{}", serde_json::json!({ "offsets": offsets }));
        return Ok(());
    }
    let list: Vec<String> = offsets.iter().map(|o| format!("{o:.4}")).collect();
    println!("# the robot's pose read as `{pose}`: put this in the config's [hardware] table");
    println!("offsets = [{}]", list.join(", "));
    Ok(())
}
