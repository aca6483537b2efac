//! `leg-agent --leg L1|L2|L3|R1|R2|R3`: the controller process of one leg.
//!
//! The process talks to the simulator over the iceoryx2 bus, which this version does not have
//! yet: it validates its arguments and refuses to start, saying so.

use anyhow::{Result, bail};
use clap::Parser;
use shared::Leg;

#[derive(Parser)]
#[command(
    name = "leg-agent",
    version,
    about = "Controller process of one hexapod leg"
)]
struct Cli {
    /// The leg this process controls: L1 L2 L3 (left, front to rear) or R1 R2 R3.
    #[arg(long)]
    leg: Leg,
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    let neighbours: Vec<String> = cli.leg.neighbours().map(|l| l.to_string()).collect();
    bail!(
        "leg-agent {} (neighbours {}): the message bus is not part of this version, so a leg process cannot run yet",
        cli.leg,
        neighbours.join(", ")
    )
}
