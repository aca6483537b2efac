//! `replay leg RUN_DIR --leg L2 [--episode N] [--json]`: re-drives one leg's task from the run's
//! bus log and checks that it gives the recorded commands bit for bit (see
//! [`recorder::replay`]). Exit status: 0 identical, 1 a difference (the first one is named),
//! 2 the run cannot be replayed (no log, real time, an episode missing).

use clap::{Parser, Subcommand};
use shared::Leg;
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "replay",
    version,
    about = "Re-drive a process of a recorded run from its bus log and check it reproduces the log"
)]
struct Cli {
    #[command(subcommand)]
    what: What,
}

#[derive(Subcommand)]
enum What {
    /// Re-drive one leg's task (the leg-agent's code) from RUN_DIR/bus.log and compare its
    /// commands, neighbour messages, transitions and published weights with the recorded ones.
    Leg {
        /// A run directory whose run recorded its bus (`record` in the config), in lockstep.
        run_dir: PathBuf,
        /// The leg: L1 L2 L3 R1 R2 R3.
        #[arg(long)]
        leg: Leg,
        /// Check through this episode only (default: every recorded episode). A learning leg
        /// is driven from the run's first episode, so the log must hold all before it.
        #[arg(long)]
        episode: Option<u64>,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
}

fn main() {
    shared::logging::init();
    let Cli {
        what:
            What::Leg {
                run_dir,
                leg,
                episode,
                json,
            },
    } = Cli::parse();
    let report = match recorder::replay::replay_leg(&run_dir, leg, episode) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("replay: {}: {e}", run_dir.display());
            std::process::exit(2);
        }
    };
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(&report).expect("a report serializes")
        );
    }
    if report.truncated_log {
        eprintln!("replay: the log ends in a truncated record (the recorder was killed)");
    }
    match &report.mismatch {
        Some(m) => {
            eprintln!("replay: {leg}: {m}");
            std::process::exit(1);
        }
        None if !json => println!(
            "{leg}: identical over {} steps of episodes {:?}: {} commands, {} neighbour \
             messages, {} transitions, {} weight versions",
            report.steps,
            report.episodes,
            report.commands,
            report.neighbour_messages,
            report.transitions,
            report.weights
        ),
        None => {}
    }
}
