//! `coordinator`: runs episodes, assigns rewards and groups legs.
//!
//! It talks to the simulator and the legs over the iceoryx2 bus, which this version does not
//! have yet: it refuses to start, saying so.

use anyhow::{Result, bail};
use clap::Parser;

#[derive(Parser)]
#[command(
    name = "coordinator",
    version,
    about = "Episodes, rewards and leg grouping of a hexapod run"
)]
struct Cli {}

fn main() -> Result<()> {
    let _ = Cli::parse();
    bail!(
        "coordinator: the message bus is not part of this version, so the coordinator cannot run yet"
    )
}
