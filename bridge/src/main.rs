//! `bridge`: one host's end of a run split across hosts (`[placement]` in the run config). It
//! forwards the topics this host's processes publish and another host's read from the local
//! iceoryx2 bus to Zenoh, and the ones they read from Zenoh to the local bus, with the event
//! that wakes their readers: a process cannot tell a bridged message from a local one.
//!
//! The launcher starts it with `launch --part NAME`; it is not run by hand. It exits 0 once the
//! run is over and the other parts have gone, 1 when a part was lost (its link went down, its
//! processes died) or never joined, naming it.

mod clock;
mod ctl;
mod handover;
mod link;
mod wire;

use anyhow::{Context, Result, bail};
use clap::Parser;
use iceoryx2::prelude::*;
use link::{Link, PartEvent};
use shared::RunConfig;
use shared::placement::{self, Part};
use shared::process_args::ProcessArgs;

#[derive(Parser)]
#[command(
    name = "bridge",
    version,
    about = "Forward one instance's bus between this host and the other parts of a placed run \
             (started by `launch --part`)"
)]
struct Cli {
    /// The instance is the same on every host; the config has the `[placement]` and
    /// `[network]`; policy switches' hand-overs (`switches/`) written to this host's run
    /// directory are sent to the other parts, and theirs written here.
    #[command(flatten)]
    process: ProcessArgs,
    /// The part of the placement this host runs.
    #[arg(long)]
    part: String,
    /// Zenoh endpoint to listen on (the coordinator's part only), instead of `network.listen`.
    #[arg(long, value_name = "ENDPOINT")]
    listen: Option<String>,
    /// Zenoh endpoint to connect to (the other parts), instead of `network.connect`;
    /// repeatable.
    #[arg(long, value_name = "ENDPOINT")]
    connect: Vec<String>,
}

fn main() {
    shared::logging::init_with("warn,bridge=info");
    let cli = Cli::parse();
    match run(&cli) {
        Ok(()) => {}
        Err(e) => {
            eprintln!("bridge ({}): {e:#}", cli.part);
            std::process::exit(1);
        }
    }
}

fn run(cli: &Cli) -> Result<()> {
    let mut config = RunConfig::load(&cli.process.config)?;
    if let Some(listen) = &cli.listen {
        config.network.listen = listen.clone();
    }
    if !cli.connect.is_empty() {
        config.network.connect = cli.connect.clone();
    }
    if !config.is_placed() {
        bail!("the run config has no [placement]: there is nothing to bridge");
    }
    let part = placement::part(&config.placement, &cli.part, config.records())?;
    tracing::debug!(part = %part.name, exports = ?part.exports, imports = ?part.imports, "bridge");
    let mut link =
        Link::open(&cli.process.instance, &part, &config.network).context("opening the link")?;
    let ctl_done = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let (clock_offset, _clock) = if part.hub {
        let answering = clock::answer(link.session(), &cli.process.instance)?;
        (Default::default(), Some(answering))
    } else {
        let session = link.session().clone();
        (
            clock::follow(session, &cli.process.instance, ctl_done.clone())?,
            None,
        )
    };
    let mut forward =
        forward::Forwarder::open(&cli.process.instance, &part, &mut link, clock_offset)?;
    let _answering = if part.hub {
        Some(ctl::Answering::start(
            link.session(),
            &cli.process.instance,
        )?)
    } else {
        ctl::serve(
            link.session().clone(),
            &cli.process.instance,
            ctl_done.clone(),
        )?;
        None
    };
    let mut handovers =
        handover::Handovers::open(link.session(), &cli.process.instance, &cli.process.run_dir)?;
    link.announce()?;
    let listeners = forward.take_listeners();
    let waitset = WaitSetBuilder::new().create::<ipc::Service>()?;
    let _guards = listeners
        .iter()
        .map(|l| waitset.attach_notification(l))
        .collect::<Result<Vec<_>, _>>()?;
    let wait = forward::Wait {
        waitset: &waitset,
        listeners: &listeners,
    };
    let watched = watch(&part, &config, &link, &mut forward, &mut handovers, wait);
    ctl_done.store(true, std::sync::atomic::Ordering::Relaxed);
    watched
}

/// Forwards until the run is over, watching the other parts.
fn watch(
    part: &Part,
    config: &RunConfig,
    link: &Link,
    forward: &mut forward::Forwarder,
    handovers: &mut handover::Handovers,
    wait: forward::Wait,
) -> Result<()> {
    let join_timeout = std::time::Duration::from_secs_f64(config.network.join_timeout_s);
    let started = std::time::Instant::now();
    let mut parts = link::Parts::new(part);
    let mut stopped_at = None;
    loop {
        let wake = forward.step(wait, link)?;
        handovers.exchange()?;
        for event in link.part_events() {
            match event {
                PartEvent::Joined(name) => {
                    tracing::info!(part = %name, "joined");
                    parts.joined(&name);
                }
                PartEvent::Left(name) => {
                    if stopped_at.is_none() && !forward.stopped() {
                        bail!(
                            "lost part `{name}`: its bridge went away before the run ended \
                             (the link is down, or its processes stopped)"
                        );
                    }
                    parts.left(&name);
                }
            }
        }
        if let Some(missing) = parts.missing()
            && started.elapsed() > join_timeout
            && stopped_at.is_none()
        {
            bail!(
                "part `{missing}` did not join within {} s (network.join_timeout_s): is its \
                 launch running, and does it reach {}?",
                config.network.join_timeout_s,
                link.describe()
            );
        }
        if wake == forward::Forwarded::Terminate {
            return Ok(());
        }
        if forward.stopped() {
            let since = *stopped_at.get_or_insert_with(std::time::Instant::now);
            let others_gone = !part.hub || parts.all_left();
            if (forward.local_publishers_gone() && others_gone) || since.elapsed() > STOP_LINGER {
                return Ok(());
            }
        }
    }
}

/// How long the bridge goes on forwarding after the run's stop, for the last messages.
const STOP_LINGER: std::time::Duration = std::time::Duration::from_secs(2);

mod forward;
