//! `latency-report RUN_DIR|EXPERIMENT_DIR [--json]`: latency per leg of a run, or of every run
//! under an experiment directory: a Markdown table (`latency-report.md`) and PNG histograms
//! (`latency-age.png`, `latency-hops.png`) in each run directory; with `--json`, the per-leg
//! figures on stdout; and for an experiment with a `[study]`, its table and plots.

use anyhow::{Result, bail};
use clap::Parser;
use experiment::latency_report::{RunLatency, runs_under};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "latency-report",
    version,
    about = "Latency per leg of a run or of every run of an experiment: tables, PNG histograms, JSON"
)]
struct Cli {
    /// A run directory (with latency.json), or a directory holding runs (an experiment).
    dir: PathBuf,
    /// Print the per-leg figures as JSON (one object for a run; `{"runs": [...]}` for more)
    /// instead of the tables.
    #[arg(long)]
    json: bool,
    /// Do not draw the PNG figures.
    #[arg(long)]
    no_plots: bool,
}

fn main() {
    let cli = Cli::parse();
    if let Err(e) = run(&cli) {
        eprintln!("latency-report: {e:#}");
        std::process::exit(2);
    }
}

fn run(cli: &Cli) -> Result<()> {
    if !cli.dir.is_dir() {
        bail!("{} is not a directory", cli.dir.display());
    }
    let runs = runs_under(&cli.dir);
    if runs.is_empty() {
        bail!(
            "no run directory (with a latency.json) in {}",
            cli.dir.display()
        );
    }
    let mut reports = Vec::new();
    for run in &runs {
        // One run: its error is the answer. Many: a run that cannot be read is named and
        // skipped (an older revision's, one still running).
        let report = match RunLatency::read(run) {
            Ok(r) => r,
            Err(e) if runs.len() > 1 => {
                eprintln!("latency-report: skipping {e}");
                continue;
            }
            Err(e) => return Err(e.into()),
        };
        std::fs::write(run.join("latency-report.md"), report.table())?;
        if !cli.no_plots {
            report.plot(run)?;
        }
        reports.push(report);
    }
    if reports.is_empty() {
        bail!(
            "no run under {} has per-leg latency figures",
            cli.dir.display()
        );
    }
    let study = experiment::report::latency_study(&cli.dir)?;
    if cli.json {
        let text = match reports.as_slice() {
            [one] => serde_json::to_string_pretty(one)?,
            _ => serde_json::to_string_pretty(&serde_json::json!({ "runs": reports }))?,
        };
        println!("{text}");
        return Ok(());
    }
    for r in &reports {
        println!("## {}\n\n{}", r.run.display(), r.table());
    }
    if let Some(table) = study {
        println!("## study\n\n{table}");
    }
    Ok(())
}
