//! `animate RUN_DIR [--episode N] [--out FILE.gif]`: draws an episode of a recorded run (its
//! `bus.log`) as an animated GIF, in real time (run through `scripts/animate`).

use anyhow::Result;
use clap::Parser;
use experiment::animation::{Options, animate};
use std::path::PathBuf;

#[derive(Parser)]
#[command(
    name = "animate",
    version,
    about = "Draw an episode of a recorded run (RUN_DIR/bus.log) as an animated GIF"
)]
struct Cli {
    /// A run directory whose run recorded its bus (`record` in its config).
    run_dir: PathBuf,
    /// The episode (default: the last one in the log).
    #[arg(long)]
    episode: Option<u64>,
    /// The GIF to write (default: RUN_DIR/episode-N.gif).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Image width and height, pixels.
    #[arg(long, default_value_t = 480)]
    width: u32,
    #[arg(long, default_value_t = 300)]
    height: u32,
    /// Draw every n-th control step (the GIF plays in real time whatever n).
    #[arg(long, default_value_t = 2)]
    every: usize,
    /// Camera azimuth and elevation, degrees (azimuth 0 looks from +X, the robot's front).
    #[arg(long, default_value_t = -125.0, allow_negative_numbers = true)]
    azimuth: f32,
    #[arg(long, default_value_t = 22.0)]
    elevation: f32,
    /// Draw only the first N control steps of the episode (default: all of it), from --from.
    #[arg(long, value_name = "N")]
    steps: Option<usize>,
    /// Start at this control step of the episode (default: its first), e.g. a steered walk's
    /// turn: its evaluation schedule's segment i begins at step 100 + 250 i.
    #[arg(long, value_name = "STEP", default_value_t = 0)]
    from: usize,
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    let options = Options {
        width: cli.width,
        height: cli.height,
        every: cli.every,
        azimuth: cli.azimuth,
        elevation: cli.elevation,
        steps: cli.steps,
        from: cli.from,
        ..Options::default()
    };
    let done = animate(&cli.run_dir, cli.episode, cli.out.as_deref(), &options)
        .map_err(|e| anyhow::anyhow!("{}: {e}", cli.run_dir.display()))?;
    println!(
        "{}: episode {}, {} frames",
        done.path.display(),
        done.episode,
        done.frames
    );
    Ok(())
}
