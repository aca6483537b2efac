//! `plot DIR`: redraws the figures of a finished run directory (Fig. 3 heatmap, Fig. 4
//! torques and height) or of a whole experiment directory (plus learning curves and table).

use anyhow::{Result, bail};
use clap::Parser;
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "plot",
    version,
    about = "Redraw the figures of a finished run or experiment directory"
)]
struct Cli {
    /// A run directory (with episodes.csv) or an experiment directory (with manifest.json).
    dir: PathBuf,
    /// For a run directory: the evaluation run to draw Fig. 4 from (default: the run's own
    /// last episode).
    #[arg(long)]
    eval: Option<PathBuf>,
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    if cli.dir.join("manifest.json").is_file() {
        let table = experiment::report::report_experiment(&cli.dir)?;
        println!("{table}");
        println!("figures and table.md written in {}", cli.dir.display());
    } else if cli.dir.join("episodes.csv").is_file() {
        let s = experiment::report::report_run(&cli.dir, cli.eval.as_deref())?;
        println!(
            "{} episodes, {} steps: mean reward {:.3}, SD {:.3}, first held {}, final height error {}, DoF lock {}",
            s.episodes,
            s.steps,
            s.mean_reward,
            s.sd_reward,
            s.first_held
                .map_or("never".into(), |e| format!("at episode {e}")),
            s.final_height_error
                .map_or("–".into(), |e| format!("{:.1} mm", e * 1e3)),
            s.locks
        );
        for f in &s.figures {
            println!("{}", f.display());
        }
    } else {
        bail!(
            "{} is neither a run directory (episodes.csv) nor an experiment directory (manifest.json)",
            cli.dir.display()
        );
    }
    Ok(())
}
