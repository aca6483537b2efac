//! `recorder`: the optional ninth process of a run (`record` in the run config). A subscriber
//! only: it takes every body state, step info, leg command, neighbour message, transition
//! and weights message of the chosen episodes off the bus with its receive time and appends
//! it to `bus.log` in the run directory (format: [`shared::bus_log`]); `recording.json` says
//! what it wrote. It wakes once per body state and drains all its subscribers, which hold
//! [`bus::RECORDER_STEPS`] steps of messages: nobody waits for it.

use anyhow::{Context, Result};
use bus::{Bus, Channel, MAX_BLOCK, Payload, RunControl, drain};
use clap::Parser;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use recorder::selection::{Continuity, RecordingSummary, Selection};
use shared::RunConfig;
use shared::bus_log::{LogWriter, Message, Record, Weights};
use shared::clock::Monotonic;
use shared::latency::LatencyStats;
use shared::messages::{
    BodyState, LegCommand, NeighbourMessage, PolicyWeights, Process, StepInfo, Transition,
};
use shared::process_args::ProcessArgs;
use shared::run_dir;
use shared::topics::{OnTopic, Topic};
use std::time::{Duration, Instant};

/// After the stop, how long the recorder waits for the others to go (their last messages
/// are in once their publishers are gone).
const FINISH_LIMIT: Duration = Duration::from_secs(60);

#[derive(Parser)]
#[command(
    name = "recorder",
    version,
    about = "Flight recorder of one hexapod run: writes the bus's messages to RUN_DIR/bus.log"
)]
struct Cli {
    /// The config's `record` says which episodes are written; `--run-dir` receives `bus.log`
    /// and `recording.json`.
    #[command(flatten)]
    process: ProcessArgs,
}

type Rx<T> = Subscriber<ipc::Service, T, ()>;

/// A deep subscriber of one recorded topic, its samples as the log's messages.
trait Recorded {
    /// Hands `keep` every sample the subscriber holds; whether there was any.
    fn take(&self, keep: &mut dyn FnMut(Message) -> Result<()>) -> Result<bool>;
    /// Publishers still on the topic.
    fn publishers(&self) -> usize;
}

struct Deep<T: Payload> {
    channel: Channel<T>,
    rx: Rx<T>,
    message: fn(&T) -> Message,
}

impl<T: Payload> Recorded for Deep<T> {
    fn take(&self, keep: &mut dyn FnMut(Message) -> Result<()>) -> Result<bool> {
        let mut any = false;
        while let Some(sample) = self.rx.receive()? {
            any = true;
            keep((self.message)(&sample))?;
        }
        Ok(any)
    }

    fn publishers(&self) -> usize {
        self.channel.pubsub.dynamic_config().number_of_publishers()
    }
}

fn deep<T: OnTopic>(bus: &Bus, message: fn(&T) -> Message) -> Result<Box<dyn Recorded>> {
    let channel = bus.open::<T>()?;
    Ok(Box::new(Deep {
        rx: channel.deep_subscriber()?,
        channel,
        message,
    }))
}

/// A deep subscriber for every topic of the table that the recorder reads and the log holds,
/// in the table's order.
fn recorded(bus: &Bus) -> Result<Vec<Box<dyn Recorded>>> {
    let mut out = Vec::new();
    for topic in Topic::ALL
        .into_iter()
        .filter(|t| t.consumed_by(Process::Recorder))
    {
        out.push(match topic {
            Topic::BodyState => deep::<BodyState>(bus, |s| Message::State(*s))?,
            Topic::StepInfo => deep::<StepInfo>(bus, |s| Message::Info(*s))?,
            Topic::LegCommand => deep::<LegCommand>(bus, |s| Message::Command(*s))?,
            Topic::Neighbour => deep::<NeighbourMessage>(bus, |s| Message::Neighbour(*s))?,
            Topic::Transition => deep::<Transition>(bus, |s| Message::Transition(*s))?,
            Topic::Weights => deep::<PolicyWeights>(bus, |s| Message::Weights(Weights::of(s)))?,
            // Read for the run's start and stop, not logged.
            Topic::Control | Topic::Ready => continue,
        });
    }
    Ok(out)
}

/// The recorder's ports: a deep subscriber per recorded topic, and what wakes it.
struct Ports {
    recorded: Vec<Box<dyn Recorded>>,
    state_listener: Listener<ipc::Service>,
    control: RunControl,
}

impl Ports {
    fn open(bus: &Bus) -> Result<Ports> {
        Ok(Ports {
            recorded: recorded(bus)?,
            state_listener: bus.body_state()?.listener()?,
            control: RunControl::open(bus, Process::Recorder)?,
        })
    }

    fn drain_listeners(&self) {
        drain(&self.state_listener);
        self.control.drain();
    }

    /// Whether every process that publishes what is recorded has gone.
    fn publishers_gone(&self) -> bool {
        self.recorded.iter().all(|r| r.publishers() == 0)
    }
}

/// The log being written and what is known about it.
struct Recorder {
    log: LogWriter,
    selection: Selection,
    continuity: Continuity,
    summary: RecordingSummary,
    work: LatencyStats,
}

impl Recorder {
    fn keep(&mut self, message: Message) -> Result<()> {
        self.continuity.see(&message);
        if !self.selection.keeps(&message) {
            return Ok(());
        }
        let kind = message.kind();
        let end_of_episode = matches!(&message, Message::Info(i) if i.end != 0);
        let record = Record {
            received: Monotonic::now(),
            message,
        };
        let bytes = self.log.write(&record)?;
        *self.summary.records.entry(kind).or_default() += 1;
        *self.summary.bytes_per_kind.entry(kind).or_default() += bytes;
        if end_of_episode {
            self.log.flush()?;
        }
        Ok(())
    }

    /// Everything the subscribers hold, topic by topic in the table's order (states and infos
    /// first, as they were sent first).
    fn take_all(&mut self, ports: &Ports) -> Result<()> {
        let start = Monotonic::now();
        let mut any = false;
        for port in &ports.recorded {
            any |= port.take(&mut |m| self.keep(m))?;
        }
        if any {
            self.work.record(Monotonic::now().since(start));
        }
        Ok(())
    }

    fn finish(mut self, run: &std::path::Path, interrupted: bool) -> Result<()> {
        self.log.flush()?;
        self.summary.bytes = self.log.bytes();
        self.summary.gaps = std::mem::take(&mut self.continuity.gaps);
        self.summary.work = self.work.summary();
        self.summary.interrupted = interrupted;
        self.summary.episodes = self.selection.episodes_kept();
        run_dir::write_json(run, run_dir::RECORDING, &self.summary)?;
        tracing::debug!(
            bytes = self.summary.bytes,
            episodes = self.summary.episodes,
            "bus log written"
        );
        Ok(())
    }
}

/// Blocks until a listener fires or [`MAX_BLOCK`] passes; false on SIGINT/SIGTERM.
fn wait(waitset: &WaitSet<ipc::Service>, ports: &Ports) -> Result<bool> {
    let result =
        waitset.wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, MAX_BLOCK)?;
    ports.drain_listeners();
    Ok(!bus::terminated(result))
}

fn main() -> Result<()> {
    shared::logging::init();
    let cli = Cli::parse();
    let config = RunConfig::load(&cli.process.config)?;
    run(&cli, &config).context("recorder")
}

fn run(cli: &Cli, config: &RunConfig) -> Result<()> {
    let bus = Bus::new(&cli.process.instance, "recorder")?;
    let ports = Ports::open(&bus)?;
    let waitset = WaitSetBuilder::new().create::<ipc::Service>()?;
    let _state = waitset.attach_notification(&ports.state_listener)?;
    let _control = ports.control.attach(&waitset)?;
    let path = cli.process.run_dir.join(run_dir::BUS_LOG);
    let mut recorder = Recorder {
        log: LogWriter::create(&path)?,
        selection: Selection::new(config.record, config.evaluating()),
        continuity: Continuity::default(),
        summary: RecordingSummary {
            mode: config.record.to_string(),
            ..RecordingSummary::default()
        },
        work: LatencyStats::new(),
    };
    if !ports
        .control
        .await_start(&waitset, || drain(&ports.state_listener))?
    {
        return recorder.finish(&cli.process.run_dir, true);
    }
    tracing::debug!(mode = %config.record, path = %path.display(), "recording");
    let mut interrupted = false;
    while !ports.control.stopped()? {
        if !wait(&waitset, &ports)? {
            interrupted = true;
            break;
        }
        recorder.take_all(&ports)?;
    }
    // The last step's commands can come after the stop: they are all in once every
    // publisher has gone (iceoryx2 keeps what a gone publisher delivered).
    let stopped = Instant::now();
    while !interrupted && !ports.publishers_gone() {
        recorder.take_all(&ports)?;
        if stopped.elapsed() > FINISH_LIMIT {
            tracing::warn!("the other processes did not end: closing the log");
            break;
        }
        interrupted = !wait(&waitset, &ports)?;
    }
    recorder.take_all(&ports)?;
    recorder.finish(&cli.process.run_dir, interrupted)
}
