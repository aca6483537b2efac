//! `coordinator`: runs the experiment (`run`, started by `scripts/launch`) and is the control
//! client of a running instance (`ctl`).

mod central;
mod ctl;
mod drive;
mod gait;
mod run;
mod run_log;
mod step;
mod task;
mod top;
mod tracking;

use anyhow::Result;
use clap::{Parser, Subcommand};
use shared::process_args::ProcessArgs;

#[derive(Parser)]
#[command(
    name = "coordinator",
    version,
    about = "Episodes, rewards and leg grouping of a hexapod run"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the experiment of a configuration on an instance's bus (started by `scripts/launch`).
    Run(ProcessArgs),
    /// Ask a running instance for its state, or to stop gracefully.
    Ctl {
        /// Instance name given to `scripts/launch --instance`.
        #[arg(long)]
        instance: String,
        #[command(subcommand)]
        action: CtlAction,
    },
}

#[derive(Subcommand)]
enum CtlAction {
    /// Print episode, step, rewards and per-leg latency.
    Status {
        /// Print the raw reply as JSON-like debug output instead of a table.
        #[arg(long)]
        raw: bool,
    },
    /// Finish the current episode now, write the logs and stop all processes.
    Stop,
    /// A live view of the instance's processes: CPU %, memory, rate, latency p50/p99/max over
    /// the coordinator's last one-second window, late steps, drops and deadline misses.
    Top {
        /// Print one snapshot and exit.
        #[arg(long)]
        once: bool,
        /// JSON instead of a table (with --once: one document with a `processes` list; else
        /// one line per refresh).
        #[arg(long)]
        json: bool,
        /// Refresh period, and the span CPU % is measured over, ms.
        #[arg(long, default_value_t = 1000, value_parser = clap::value_parser!(u64).range(50..=60_000))]
        interval_ms: u64,
    },
    /// Switch the DDPG policy at the next episode boundary (all legs at once). A new group's
    /// controller starts from the one its leader's leg had, embedded by feature and action
    /// name; switches to or from `centralized` start afresh.
    Switch {
        /// single-leg, tripod, independent or centralized.
        policy: shared::run_config::PolicyKind,
    },
    /// Command a body velocity from the next step on, in the torso's heading frame, in place
    /// of the `[commands]` schedule (every controller sees it in its step info).
    Command {
        /// Forward speed, m/s.
        #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
        vx: f32,
        /// Sideways speed, m/s (left positive).
        #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
        vy: f32,
        /// Yaw rate, rad/s (counter-clockwise positive).
        #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
        wz: f32,
    },
    /// Drive the walk from the keyboard: W/S or up/down change the forward speed, A/D or
    /// left/right the yaw rate, Q/E the sideways speed, space stops, X or Esc quits (stopping
    /// the walk). Shows the commanded and the measured velocity live. The command is sent
    /// again every refresh with a lease: if this client dies, the walk stops when it runs out.
    /// Without a terminal the keys are read from standard input, one character each.
    Drive(drive::DriveOptions),
}

fn main() -> Result<()> {
    shared::logging::init();
    match Cli::parse().command {
        Command::Run(process) => {
            let config = shared::RunConfig::load(&process.config)?;
            run::run(&process.instance, &config, &process.run_dir)
        }
        Command::Ctl {
            instance,
            action:
                CtlAction::Top {
                    once,
                    json,
                    interval_ms,
                },
        } => top::top(
            &instance,
            std::time::Duration::from_millis(interval_ms),
            once,
            json,
        ),
        Command::Ctl {
            instance,
            action: CtlAction::Drive(options),
        } => drive::drive(&instance, &options),
        Command::Ctl { instance, action } => ask(&instance, action),
    }
}

/// `ctl status|stop|switch|command`: one request, its answer printed.
fn ask(instance: &str, action: CtlAction) -> Result<()> {
    let request = match action {
        CtlAction::Status { .. } | CtlAction::Top { .. } => ctl::Request::Status,
        CtlAction::Stop => ctl::Request::Stop,
        CtlAction::Switch { policy } => ctl::Request::Switch(policy),
        CtlAction::Command { vx, vy, wz } => ctl::Request::Command([vx, vy, wz], 0),
        CtlAction::Drive(_) => unreachable!("ctl drive is not one request"),
    };
    let reply = ctl::request(instance, request)?;
    if let ctl::Request::Switch(policy) = request {
        anyhow::ensure!(
            reply.refused == 0,
            "instance `{instance}` refused the switch to {policy} (not a DDPG run)"
        );
        println!("switching to {policy} at the next episode boundary");
    }
    if let ctl::Request::Command([vx, vy, wz], _) = request {
        anyhow::ensure!(
            reply.refused == 0,
            "instance `{instance}` refused the command (not finite numbers)"
        );
        println!("commanding vx {vx} m/s, vy {vy} m/s, wz {wz} rad/s from the next step");
    }
    match action {
        CtlAction::Status { raw: true } => println!("{reply:?}"),
        _ => ctl::print(&reply)?,
    }
    Ok(())
}
