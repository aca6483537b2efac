//! `to-rrd RUN_DIR [--episode N] [--out FILE]`: converts one episode of a run's bus log into a
//! rerun recording (default `RUN_DIR/episode-N.rrd`, N the last recorded episode), which
//! `scripts/view` opens in the rerun viewer.

use anyhow::Result;
use clap::Parser;
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "to-rrd",
    version,
    about = "Convert an episode of a run's bus log (RUN_DIR/bus.log) into a rerun .rrd recording"
)]
struct Cli {
    /// A run directory whose run recorded its bus (`record` in its config).
    run_dir: PathBuf,
    /// The episode to convert (default: the last one in the log).
    #[arg(long)]
    episode: Option<u64>,
    /// Where to write the recording (default: RUN_DIR/episode-N.rrd).
    #[arg(long)]
    out: Option<PathBuf>,
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    let written = viewer::write_rrd(&cli.run_dir, cli.episode, cli.out.as_deref())
        .map_err(|e| anyhow::anyhow!("{}: {e}", cli.run_dir.display()))?;
    // Read back with rerun's decoder: what the viewer will see.
    let rows = viewer::rows_per_entity(&written.path)
        .map_err(|e| anyhow::anyhow!("{}: {e}", written.path.display()))?;
    println!(
        "{}: episode {}, {} steps, {} entities",
        written.path.display(),
        written.episode,
        written.frames,
        rows.len()
    );
    Ok(())
}
