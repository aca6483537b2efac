//! `coordinator`: runs the experiment (`run`, started by `scripts/launch`) and is the control
//! client of a running instance (`ctl`).

mod central;
mod ctl;
mod run;
mod run_log;
mod step;
mod task;

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;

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
    Run {
        /// Instance name: the bus services live under `hexapod/<instance>/`.
        #[arg(long)]
        instance: String,
        /// Run configuration (TOML), as resolved by the launcher.
        #[arg(long)]
        config: PathBuf,
        /// Run directory to write the logs into.
        #[arg(long)]
        run_dir: PathBuf,
    },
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
    /// Switch the DDPG policy at the next episode boundary (all legs at once). A new group's
    /// controller starts from the one its leader's leg had, embedded by feature and action
    /// name; switches to or from `centralized` start afresh.
    Switch {
        /// single-leg, tripod, independent or centralized.
        policy: shared::run_config::PolicyKind,
    },
}

fn main() -> Result<()> {
    shared::logging::init();
    match Cli::parse().command {
        Command::Run {
            instance,
            config,
            run_dir,
        } => {
            let config = shared::RunConfig::load(&config)?;
            run::run(&instance, &config, &run_dir)
        }
        Command::Ctl { instance, action } => {
            let request = match action {
                CtlAction::Status { .. } => ctl::Request::Status,
                CtlAction::Stop => ctl::Request::Stop,
                CtlAction::Switch { policy } => ctl::Request::Switch(policy),
            };
            let reply = ctl::request(&instance, request)?;
            if let ctl::Request::Switch(policy) = request {
                anyhow::ensure!(
                    reply.refused == 0,
                    "instance `{instance}` refused the switch to {policy} (not a DDPG run)"
                );
                println!("switching to {policy} at the next episode boundary");
            }
            match action {
                CtlAction::Status { raw: true } => println!("{reply:?}"),
                _ => ctl::print(&reply)?,
            }
            Ok(())
        }
    }
}
