//! `replay leg RUN_DIR --leg L2 [--episode N] [--json]`: re-drives one leg's task from the run's
//! bus log and checks that it gives the recorded commands bit for bit (see
//! [`replay`]). Exit status: 0 identical, 1 a difference (the first one is named),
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
    /// Print the recorded messages of an episode (or some of its steps), one per line, in the
    /// order the recorder received them, each after its receive time (ns).
    Dump {
        /// A run directory with a bus log.
        run_dir: PathBuf,
        /// The episode (weights, which carry none, are printed whatever it is).
        #[arg(long)]
        episode: u64,
        /// Only these steps: `K`, or `A..B` (B excluded).
        #[arg(long, value_parser = steps)]
        steps: Option<std::ops::Range<u64>>,
        /// Only these kinds, comma separated: state, info, command, neighbour, transition,
        /// weights.
        #[arg(long, value_delimiter = ',')]
        kind: Vec<String>,
    },
}

fn steps(text: &str) -> Result<std::ops::Range<u64>, String> {
    let number = |t: &str| t.parse::<u64>().map_err(|e| format!("`{t}`: {e}"));
    match text.split_once("..") {
        Some((a, b)) => Ok(number(a)?..number(b)?),
        None => number(text).map(|k| k..k + 1),
    }
}

fn main() {
    shared::logging::init();
    match Cli::parse().what {
        What::Leg {
            run_dir,
            leg,
            episode,
            json,
        } => replay_leg(run_dir, leg, episode, json),
        What::Dump {
            run_dir,
            episode,
            steps,
            kind,
        } => {
            if let Err(e) = dump(&run_dir, episode, steps, &kind) {
                eprintln!("replay: {}: {e}", run_dir.display());
                std::process::exit(2);
            }
        }
    }
}

fn dump(
    run_dir: &std::path::Path,
    episode: u64,
    steps: Option<std::ops::Range<u64>>,
    kinds: &[String],
) -> Result<(), String> {
    use shared::bus_log::{self, Kind};
    let wanted: Vec<Kind> = kinds
        .iter()
        .map(|k| {
            Kind::ALL
                .into_iter()
                .find(|c| format!("{c:?}").eq_ignore_ascii_case(k))
                .ok_or_else(|| format!("unknown kind `{k}`"))
        })
        .collect::<Result<_, _>>()?;
    let path = run_dir.join(shared::run_dir::BUS_LOG);
    let log = bus_log::read(&path).map_err(|e| e.to_string())?;
    for r in &log.records {
        let m = &r.message;
        let step = m.stamp().step;
        let in_episode = m.episode().is_none_or(|e| e == episode);
        let in_steps = steps.as_ref().is_none_or(|s| s.contains(&step));
        let of_kind = wanted.is_empty() || wanted.contains(&m.kind());
        if in_episode && in_steps && of_kind {
            println!("{} {m:?}", r.received.ns());
        }
    }
    Ok(())
}

fn replay_leg(run_dir: PathBuf, leg: Leg, episode: Option<u64>, json: bool) {
    let report = match replay::replay_leg(&run_dir, leg, episode) {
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
            "{leg}: identical over {} steps of {}: {} commands, {} neighbour messages, {} \
             transitions, {} weight versions",
            report.steps,
            episodes(&report.episodes),
            report.commands,
            report.neighbour_messages,
            report.transitions,
            report.weights
        ),
        None => {}
    }
}

/// `episode 3`, `episodes 0–59`, or the list when it has gaps.
fn episodes(e: &[u64]) -> String {
    match e {
        [one] => format!("episode {one}"),
        [first, .., last] if last - first + 1 == e.len() as u64 => {
            format!("episodes {first}–{last}")
        }
        _ => format!("episodes {e:?}"),
    }
}
