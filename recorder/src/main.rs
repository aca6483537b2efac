//! `recorder`: the optional ninth process of a run (`record` in the run config). A subscriber
//! only: it takes every body state, step info, leg command, neighbour message, transition
//! and weights message of the chosen episodes off the bus with its receive time and appends
//! it to `bus.log` in the run directory (format: [`shared::bus_log`]); `recording.json` says
//! what it wrote. It wakes once per body state and drains all its subscribers, which hold
//! [`shared::bus::RECORDER_STEPS`] steps of messages: nobody waits for it.

use anyhow::{Context, Result};
use clap::Parser;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use recorder::selection::{Continuity, RecordingSummary, Selection};
use shared::RunConfig;
use shared::bus::{Bus, Channel, ControlInbox, MAX_BLOCK, Sender, await_start, drain};
use shared::bus_log::{LogWriter, Message, Record, Weights};
use shared::clock::monotonic_ns;
use shared::latency::LatencyStats;
use shared::messages::{
    BodyState, LegCommand, NeighbourMessage, PolicyWeights, Process, Ready, StepInfo, Transition,
};
use shared::process_args::ProcessArgs;
use shared::run_dir;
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

/// The recorder's ports: a deep subscriber per recorded topic, and what wakes it.
struct Ports {
    topics: [Box<dyn Fn() -> usize>; 6],
    state: Rx<BodyState>,
    info: Rx<StepInfo>,
    command: Rx<LegCommand>,
    neighbour: Rx<NeighbourMessage>,
    transition: Rx<Transition>,
    weights: Rx<PolicyWeights>,
    state_listener: Listener<ipc::Service>,
    control_listener: Listener<ipc::Service>,
    ready_tx: Sender<Ready>,
}

/// A closure counting the publishers of `topic` (the topic is kept alive by it).
fn publishers<T: shared::bus::Payload>(topic: Channel<T>) -> Box<dyn Fn() -> usize> {
    Box::new(move || topic.pubsub.dynamic_config().number_of_publishers())
}

impl Ports {
    fn open(bus: &Bus) -> Result<(Ports, ControlInbox)> {
        let state = bus.body_state()?;
        let info = bus.step_info()?;
        let command = bus.leg_command()?;
        let neighbour = bus.neighbour()?;
        let transition = bus.transition()?;
        let weights = bus.weights()?;
        let control = bus.control()?;
        let ports = Ports {
            state: state.deep_subscriber()?,
            info: info.deep_subscriber()?,
            command: command.deep_subscriber()?,
            neighbour: neighbour.deep_subscriber()?,
            transition: transition.deep_subscriber()?,
            weights: weights.deep_subscriber()?,
            state_listener: state.listener()?,
            control_listener: control.listener()?,
            ready_tx: Sender::new(&bus.ready()?)?,
            topics: [
                publishers(state),
                publishers(info),
                publishers(command),
                publishers(neighbour),
                publishers(transition),
                publishers(weights),
            ],
        };
        Ok((ports, ControlInbox::new(&control)?))
    }

    fn drain_listeners(&self) {
        drain(&self.state_listener);
        drain(&self.control_listener);
    }

    /// Whether every process that publishes what is recorded has gone.
    fn publishers_gone(&self) -> bool {
        self.topics.iter().all(|count| count() == 0)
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
            received_ns: monotonic_ns(),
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

    /// Everything the subscribers hold, topic by topic: states and infos first, as they were
    /// sent first.
    fn take_all(&mut self, ports: &Ports) -> Result<()> {
        let start = monotonic_ns();
        let mut any = false;
        macro_rules! take {
            ($rx:expr, $wrap:expr) => {
                while let Some(sample) = $rx.receive()? {
                    any = true;
                    self.keep($wrap(&*sample))?;
                }
            };
        }
        take!(ports.state, |s: &BodyState| Message::State(*s));
        take!(ports.info, |s: &StepInfo| Message::Info(*s));
        take!(ports.neighbour, |s: &NeighbourMessage| Message::Neighbour(
            *s
        ));
        take!(ports.command, |s: &LegCommand| Message::Command(*s));
        take!(ports.transition, |s: &Transition| Message::Transition(*s));
        take!(ports.weights, |s: &PolicyWeights| Message::Weights(
            Weights::of(s)
        ));
        if any {
            self.work.record(monotonic_ns().saturating_sub(start));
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
    Ok(!shared::bus::terminated(result))
}

fn main() -> Result<()> {
    shared::logging::init();
    let cli = Cli::parse();
    let config = RunConfig::load(&cli.process.config)?;
    run(&cli, &config).context("recorder")
}

fn run(cli: &Cli, config: &RunConfig) -> Result<()> {
    let bus = Bus::new(&cli.process.instance, "recorder")?;
    let (ports, mut control) = Ports::open(&bus)?;
    let waitset = WaitSetBuilder::new().create::<ipc::Service>()?;
    let _guards = [
        waitset.attach_notification(&ports.state_listener)?,
        waitset.attach_notification(&ports.control_listener)?,
    ];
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
    let ready = Ready {
        process: Process::Recorder.code(),
        pid: std::process::id(),
    };
    if !await_start(&waitset, &ports.ready_tx, ready, &mut control, || {
        ports.drain_listeners()
    })? {
        return recorder.finish(&cli.process.run_dir, true);
    }
    tracing::debug!(mode = %config.record, path = %path.display(), "recording");
    let mut interrupted = false;
    while !control.stopped()? {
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
