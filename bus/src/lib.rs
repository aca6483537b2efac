//! The hexapod's iceoryx2 bus. Processes open their ports through [`Bus`], never by spelling a
//! name. What each topic is (name, payload, limits, who publishes and who reads) is one table,
//! `shared::topics::Topic::spec`, which also gives [`Bus`] its accessor per topic
//! (`bus.body_state()`, …). [`instance`] keeps one run's services apart from another's and
//! removes what a dead run left; [`liveness`] tells the processes of a run that one of them
//! died or hangs.
#![cfg_attr(test, allow(clippy::too_many_lines))]
//!
//! The "spare" subscribers of each topic are the recorder's (`record`) and the bridge's (a run
//! split across hosts, `[placement]`), which open them with a deeper buffer
//! ([`Channel::deep_subscriber`]: [`RECORDER_STEPS`] steps of messages) so that they can fall
//! behind by that much without losing anything; the others keep their own small buffers. On a
//! host without the simulator (or the coordinator) the bridge publishes its messages, received
//! from the other host, in its place, with their events.
//!
//! Pub-sub wakes nobody: a topic that a process waits on has an event service beside it
//! (`<topic>/ready`), and every process blocks in one WaitSet on its listeners. History 0 means
//! a sample sent before a subscriber connects is lost, so start-up goes through a readiness
//! barrier: every process opens all its ports, then publishes [`Ready`] every 20 ms until the
//! coordinator, having heard from all, sends [`Control`] `START`. Whatever the start order, no
//! message of an episode is sent before every port that should receive it exists.

pub mod instance;
pub mod liveness;

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::event::PortFactory as EventFactory;
use iceoryx2::service::port_factory::publish_subscribe::PortFactory as PubSubFactory;
use iceoryx2::service::port_factory::request_response::PortFactory as RequestResponseFactory;
use iceoryx2::waitset::WaitSetRunResult;
use shared::messages::{
    BodyState, Control, ControlCommand, CtlReply, CtlRequest, LegCommand, Process, Ready, StepInfo,
};
use shared::topics::{OnTopic, Topic};
use shared::topology::LEG_COUNT;
use shared::wait::WaitStrategy;
use std::time::{Duration, Instant};

/// Failure to open a service or a port, with the service named.
#[derive(Debug, thiserror::Error)]
#[error("bus service `{service}`: {message}")]
pub struct BusError {
    pub service: String,
    pub message: String,
}

fn instance_err(instance: &str, e: instance::InstanceError) -> BusError {
    BusError {
        service: format!("hexapod/{instance}"),
        message: e.to_string(),
    }
}

pub(crate) fn err(service: &str, e: impl std::fmt::Debug) -> BusError {
    BusError {
        service: service.to_string(),
        message: format!("{e:?}"),
    }
}

/// Subscribers (and listeners) per topic: 6 legs, the coordinator or simulator, the recorder,
/// and the bridge of a run split across hosts.
pub const MAX_SUBSCRIBERS: usize = LEG_COUNT + 3;
pub use shared::topics::{Payload, RECORDER_STEPS, SUBSCRIBER_BUFFER};

// `bus.body_state()` and the rest: one accessor per row of the topic table.
shared::topic_accessors!();

/// The ipc node of one process of one instance.
pub struct Bus {
    instance: String,
    node: Node<ipc::Service>,
}

/// A topic's services: the pub-sub service and, where someone waits on it, the event service
/// that announces samples. Ports are made from it.
pub struct Channel<T: Payload> {
    pub pubsub: PubSubFactory<ipc::Service, T, ()>,
    pub event: Option<EventFactory<ipc::Service>>,
    name: String,
    /// Samples a subscriber keeps, and the recorder's subscriber.
    buffer: usize,
    recorder_buffer: usize,
}

/// The iceoryx2 configuration of the running launch of `instance`.
fn iceoryx2_config(instance: &str) -> Result<iceoryx2::config::Config, BusError> {
    let dir = instance::runtime_dir().map_err(|e| instance_err(instance, e))?;
    let token = instance::token(&dir, instance).map_err(|e| instance_err(instance, e))?;
    let mut config = iceoryx2::config::Config::default();
    let root = iceoryx2::prelude::Path::new(dir.as_os_str().as_encoded_bytes())
        .map_err(|e| err(instance, e))?;
    config.global.set_root_path(&root);
    config.global.prefix =
        FileName::new(instance::prefix(&token).as_bytes()).map_err(|e| err(instance, e))?;
    Ok(config)
}

/// Checks an instance name: letters, digits, `-` and `_`.
pub fn validate_instance(instance: &str) -> Result<(), BusError> {
    if instance.is_empty()
        || instance.len() > 64
        || !instance
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
    {
        return Err(err(
            instance,
            "instance names are 1 to 64 letters, digits, '-' and '_'",
        ));
    }
    Ok(())
}

impl Bus {
    /// Creates this process's node for `instance`, whose launch must hold it
    /// ([`crate::instance::InstanceLock`]): its files go to the user's private runtime
    /// directory, named with that launch's token.
    pub fn new(instance: &str, process: &str) -> Result<Bus, BusError> {
        validate_instance(instance)?;
        // iceoryx2's own log goes to stderr; keep it to errors unless IOX2_LOG_LEVEL says otherwise.
        set_log_level_from_env_or(LogLevel::Error);
        let config = iceoryx2_config(instance)?;
        let name = NodeName::new(&format!("{instance}-{process}")).map_err(|e| err(process, e))?;
        let node = NodeBuilder::new()
            .name(&name)
            .config(&config)
            .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
            .create::<ipc::Service>()
            .map_err(|e| err(process, e))?;
        // iceoryx2 creates its global management segment writable by every user.
        let prefix = config.global.prefix.to_string();
        if let Ok(entries) = std::fs::read_dir(instance::SHM_DIR) {
            for e in entries.flatten() {
                let file = e.file_name().to_string_lossy().into_owned();
                if file.starts_with(&prefix) && file.ends_with(".global_mgmt") {
                    instance::make_private(&e.path()).map_err(|e| instance_err(instance, e))?;
                }
            }
        }
        Ok(Bus {
            instance: instance.to_string(),
            node,
        })
    }

    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }

    pub fn instance(&self) -> &str {
        &self.instance
    }

    /// Full service name of `topic` in this instance.
    pub fn service_name(&self, topic: &str) -> String {
        format!("hexapod/{}/{topic}", self.instance)
    }

    /// The services of `T`'s topic, as `shared::topics::Topic::spec` says.
    pub fn open<T: OnTopic>(&self) -> Result<Channel<T>, BusError> {
        let spec = T::TOPIC.spec();
        let name = self.service_name(spec.name);
        let service_name = ServiceName::new(&name).map_err(|e| err(&name, e))?;
        let pubsub = self
            .node
            .service_builder(&service_name)
            .publish_subscribe::<T>()
            .max_publishers(spec.max_publishers)
            .max_subscribers(MAX_SUBSCRIBERS)
            .history_size(0)
            .subscriber_max_buffer_size(spec.buffer.max(spec.deep_buffer))
            .open_or_create()
            .map_err(|e| err(&name, e))?;
        let event = self.event_service(T::TOPIC)?;
        Ok(Channel {
            pubsub,
            event,
            name,
            buffer: spec.buffer,
            recorder_buffer: spec.deep_buffer,
        })
    }

    /// The event service beside `topic`, where its readers wait on it.
    fn event_service(&self, topic: Topic) -> Result<Option<EventFactory<ipc::Service>>, BusError> {
        let spec = topic.spec();
        if !spec.waited_on {
            return Ok(None);
        }
        let name = format!("{}/ready", self.service_name(spec.name));
        let service = ServiceName::new(&name).map_err(|e| err(&name, e))?;
        let event = self
            .node
            .service_builder(&service)
            .event()
            .max_notifiers(spec.max_publishers)
            .max_listeners(MAX_SUBSCRIBERS)
            // Only event id 0 is sent. A listener's drain swaps one counter per possible id:
            // with the default 256 ids that was ~5 % of the CPU of a run.
            .event_id_max_value(0)
            .open_or_create()
            .map_err(|e| err(&name, e))?;
        Ok(Some(event))
    }

    /// A listener that wakes on `topic`'s samples, for a topic its readers wait on (whatever
    /// its payload: the bridge waits on the topics it forwards).
    pub fn listener_of(&self, topic: Topic) -> Result<Option<Listener<ipc::Service>>, BusError> {
        let name = self.service_name(topic.name());
        self.event_service(topic)?
            .map(|e| e.listener_builder().create().map_err(|e| err(&name, e)))
            .transpose()
    }

    /// The control client's service. `create` for the coordinator, open only for a client, so
    /// that asking an instance that is not running says so.
    pub fn ctl(
        &self,
        create: bool,
    ) -> Result<RequestResponseFactory<ipc::Service, CtlRequest, (), CtlReply, ()>, BusError> {
        let name = self.service_name("ctl");
        let service_name = ServiceName::new(&name).map_err(|e| err(&name, e))?;
        let builder = self
            .node
            .service_builder(&service_name)
            .request_response::<CtlRequest, CtlReply>();
        if create {
            builder
                .max_clients(4)
                .open_or_create()
                .map_err(|e| err(&name, e))
        } else {
            builder.open().map_err(|e| err(&name, e))
        }
    }
}

impl<T: Payload> Channel<T> {
    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn publisher(&self) -> Result<Publisher<ipc::Service, T, ()>, BusError> {
        self.pubsub
            .publisher_builder()
            .create()
            .map_err(|e| err(&self.name, e))
    }

    pub fn subscriber(&self) -> Result<Subscriber<ipc::Service, T, ()>, BusError> {
        self.pubsub
            .subscriber_builder()
            .buffer_size(self.buffer)
            .create()
            .map_err(|e| err(&self.name, e))
    }

    /// A subscriber that holds [`RECORDER_STEPS`] steps of samples, for the processes that must
    /// not lose one when they fall behind: the recorder and the bridge.
    pub fn deep_subscriber(&self) -> Result<Subscriber<ipc::Service, T, ()>, BusError> {
        self.pubsub
            .subscriber_builder()
            .buffer_size(self.recorder_buffer)
            .create()
            .map_err(|e| err(&self.name, e))
    }

    fn event(&self) -> Result<&EventFactory<ipc::Service>, BusError> {
        self.event
            .as_ref()
            .ok_or_else(|| err(&self.name, "this topic has no event service"))
    }

    pub fn notifier(&self) -> Result<Notifier<ipc::Service>, BusError> {
        self.event()?
            .notifier_builder()
            .create()
            .map_err(|e| err(&self.name, e))
    }

    pub fn listener(&self) -> Result<Listener<ipc::Service>, BusError> {
        self.event()?
            .listener_builder()
            .create()
            .map_err(|e| err(&self.name, e))
    }
}

/// A publisher and the notifier that wakes the topic's listeners: one `send` does both.
pub struct Sender<T: Payload> {
    publisher: Publisher<ipc::Service, T, ()>,
    notifier: Option<Notifier<ipc::Service>>,
    name: String,
}

impl<T: Payload> Sender<T> {
    pub fn new(topic: &Channel<T>) -> Result<Sender<T>, BusError> {
        Ok(Sender {
            publisher: topic.publisher()?,
            notifier: if topic.event.is_some() {
                Some(topic.notifier()?)
            } else {
                None
            },
            name: topic.name.clone(),
        })
    }

    /// The publisher's id, which its samples carry in their header.
    pub fn publisher_id(&self) -> iceoryx2::identifiers::UniquePublisherId {
        self.publisher.id()
    }

    /// Publishes `value` (copied into shared memory) and wakes the listeners.
    pub fn send(&self, value: T) -> Result<(), BusError> {
        self.publisher
            .send_copy(value)
            .map_err(|e| err(&self.name, e))?;
        if let Some(n) = &self.notifier {
            n.notify().map_err(|e| err(&self.name, e))?;
        }
        Ok(())
    }
}

/// What a process that waits on a topic holds: the subscriber and, where the topic has an
/// event service, the listener that wakes it. Attach it to the process's one WaitSet; drain it
/// after a wake-up (the notifications only say "look at the subscriber").
pub struct Receiver<T: Payload> {
    subscriber: Subscriber<ipc::Service, T, ()>,
    listener: Option<Listener<ipc::Service>>,
    name: String,
}

impl<T: Payload> Receiver<T> {
    pub fn new(topic: &Channel<T>) -> Result<Receiver<T>, BusError> {
        Ok(Receiver {
            subscriber: topic.subscriber()?,
            listener: match topic.event {
                Some(_) => Some(topic.listener()?),
                None => None,
            },
            name: topic.name.clone(),
        })
    }

    /// The oldest sample not yet received, copied out of shared memory.
    pub fn receive(&self) -> Result<Option<T>, BusError> {
        let sample = self.subscriber.receive().map_err(|e| err(&self.name, e))?;
        Ok(sample.map(|s| *s))
    }

    /// Wakes `waitset` when a sample arrives (nothing for a topic without events).
    pub fn attach<'w, 'a>(
        &'a self,
        waitset: &'w WaitSet<ipc::Service>,
    ) -> Result<Option<iceoryx2::waitset::WaitSetGuard<'w, 'a, ipc::Service>>, BusError> {
        self.listener
            .as_ref()
            .map(|l| waitset.attach_notification(l))
            .transpose()
            .map_err(|e| err(&self.name, e))
    }

    /// Empties the listener's pending notifications.
    pub fn drain(&self) {
        if let Some(l) = &self.listener {
            drain(l);
        }
    }
}

/// The longest a wait blocks before it drains and looks again (see `wait_until`).
pub const MAX_BLOCK: Duration = Duration::from_millis(5);

/// What ended a wait.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Wake {
    /// The condition holds (or a listener fired: check again).
    Ready,
    /// Nothing happened within the timeout.
    Timeout,
    /// SIGINT or SIGTERM arrived.
    Terminate,
}

/// Waits until `ready()` is true, by the configured strategy, for at most `timeout`:
/// - `Block`: block in `waitset` at once;
/// - `SpinThenBlock`: poll `ready()` for up to `spin`, yielding the CPU between polls, then block;
/// - `Yield`: poll and yield for the whole wait, looking at `waitset` (for SIGINT/SIGTERM) every
///   millisecond; the fastest, and it keeps a core busy while waiting.
///
/// Polling yields rather than busy-spins: with eight processes on two cores a busy spinner
/// holds the core the process it waits for needs. `drain` empties every listener attached to
/// `waitset`; it runs when the waitset fires and before each block. An error of `ready` (a
/// receive that failed) ends the wait with that error.
pub fn wait_until<E: From<BusError>>(
    waitset: &WaitSet<ipc::Service>,
    strategy: WaitStrategy,
    spin: Duration,
    timeout: Duration,
    mut ready: impl FnMut() -> Result<bool, E>,
    mut drain: impl FnMut(),
) -> Result<Wake, E> {
    if ready()? {
        return Ok(Wake::Ready);
    }
    let start = Instant::now();
    let deadline = start + timeout;
    let poll_for = |budget: Duration, ready: &mut dyn FnMut() -> Result<bool, E>| {
        let until = Instant::now() + budget;
        while Instant::now() < until {
            if ready()? {
                return Ok(true);
            }
            std::thread::yield_now();
        }
        Ok::<_, E>(false)
    };
    if strategy == WaitStrategy::SpinThenBlock && poll_for(spin.min(timeout), &mut ready)? {
        return Ok(Wake::Ready);
    }
    // A wake-up can be stale (a notification for a sample already read): wait again until the
    // condition holds or the timeout has really passed.
    loop {
        // Drain the listeners before blocking, and never block longer than `MAX_BLOCK`. An
        // iceoryx2 0.10 listener whose drain races a notification can be left marked
        // "notified" with an empty socket; from then on its notifiers send nothing and it does
        // not wake again. Draining resets it; but the race can happen in this very drain, with
        // the notification of another sender's sample (a sample `ready` does not want), and
        // then the one we wait for wakes nobody. Blocking at most `MAX_BLOCK` at a time turns
        // such a lost wake-up into one short poll.
        drain();
        if ready()? {
            return Ok(Wake::Ready);
        }
        let remaining = deadline.saturating_duration_since(Instant::now());
        if strategy == WaitStrategy::Yield
            && poll_for(remaining.min(Duration::from_millis(1)), &mut ready)?
        {
            return Ok(Wake::Ready);
        }
        let block_for = if strategy == WaitStrategy::Yield {
            Duration::ZERO
        } else {
            remaining.min(MAX_BLOCK)
        };
        let result = waitset
            .wait_and_process_once_with_timeout(
                |_| {
                    drain();
                    CallbackProgression::Continue
                },
                block_for,
            )
            .map_err(|e| err("waitset", e))?;
        if terminated(result) {
            return Ok(Wake::Terminate);
        }
        if ready()? {
            return Ok(Wake::Ready);
        }
        if Instant::now() >= deadline {
            return Ok(Wake::Timeout);
        }
    }
}

/// Whether a wait ended because SIGINT or SIGTERM asked the process to stop. A wait that a
/// signal only interrupted (`Interrupt`: the SIGCONT that continues a stopped process, …) is
/// not: iceoryx2 reports a real request (SIGINT included) at the start of the next wait.
pub fn terminated(result: WaitSetRunResult) -> bool {
    result == WaitSetRunResult::TerminationRequest
}

/// The ports of the process in the simulator's place (`sim-server`, or `servo-bus` on the
/// robot): the body state it publishes, the legs' commands and the coordinator's step info it
/// takes, and its side of the run's start and stop.
pub struct SimPorts {
    pub state_tx: Sender<BodyState>,
    pub commands: Receiver<LegCommand>,
    pub infos: Receiver<StepInfo>,
    pub control: RunControl,
}

/// What keeps a process's listeners attached to its WaitSet.
pub type Attached<'w, 'a> = [Option<iceoryx2::waitset::WaitSetGuard<'w, 'a, ipc::Service>>; 3];

impl SimPorts {
    pub fn open(bus: &Bus) -> Result<SimPorts, BusError> {
        Ok(SimPorts {
            state_tx: Sender::new(&bus.body_state()?)?,
            commands: Receiver::new(&bus.leg_command()?)?,
            infos: Receiver::new(&bus.step_info()?)?,
            control: RunControl::open(bus, Process::Sim)?,
        })
    }

    /// Wakes `waitset` on a command, a step info or a control command.
    pub fn attach<'w, 'a>(
        &'a self,
        waitset: &'w WaitSet<ipc::Service>,
    ) -> Result<Attached<'w, 'a>, BusError> {
        Ok([
            self.commands.attach(waitset)?,
            self.infos.attach(waitset)?,
            self.control.attach(waitset)?,
        ])
    }

    /// Empties every listener's pending notifications.
    pub fn drain(&self) {
        self.commands.drain();
        self.infos.drain();
        self.control.drain();
    }

    /// After the last episode: waits for the coordinator's stop or a signal. `watch` judges
    /// the wait; a wait it finds hung ends with its error, naming who was waited for.
    pub fn await_stop(
        &self,
        waitset: &WaitSet<ipc::Service>,
        watch: &mut liveness::Watch,
    ) -> Result<(), StopError> {
        loop {
            let wake = wait_until(
                waitset,
                WaitStrategy::Block,
                Duration::ZERO,
                Duration::from_millis(100),
                || Ok::<_, BusError>(false),
                || self.drain(),
            )?;
            if wake == Wake::Terminate || self.control.stopped()? {
                return Ok(());
            }
            let waiting_for = || "the coordinator to stop the run after its last episode".into();
            match watch.check(waiting_for) {
                liveness::Verdict::Wait => {}
                liveness::Verdict::Slow(line) => tracing::warn!("{line}"),
                liveness::Verdict::Hung(why) => return Err(StopError::Hung(why)),
            }
        }
    }
}

/// How a wait for the run's stop failed.
#[derive(Debug, thiserror::Error)]
pub enum StopError {
    #[error(transparent)]
    Bus(#[from] BusError),
    #[error("after the last episode, hung: {0}")]
    Hung(String),
}

/// A process's side of the run's start and stop: the readiness barrier it announces itself on,
/// and the coordinator's `control` topic with the listener that wakes it there. Every process
/// but the coordinator holds one; it reads `&self` only, so the loop that waits can hold the
/// WaitSet's guard on its listener while it asks whether the run has stopped.
pub struct RunControl {
    rx: Receiver<Control>,
    /// The furthest command received so far (`Stop` comes after `Start`).
    latest: std::cell::Cell<Option<ControlCommand>>,
    ready_tx: Sender<Ready>,
    ready: Ready,
}

impl RunControl {
    pub fn open(bus: &Bus, process: Process) -> Result<RunControl, BusError> {
        Ok(RunControl {
            rx: Receiver::new(&bus.control()?)?,
            latest: std::cell::Cell::new(None),
            ready_tx: Sender::new(&bus.ready()?)?,
            ready: Ready {
                process: process.code(),
                pid: std::process::id(),
            },
        })
    }

    /// Wakes `waitset` when the coordinator sends a command.
    pub fn attach<'w, 'a>(
        &'a self,
        waitset: &'w WaitSet<ipc::Service>,
    ) -> Result<Option<iceoryx2::waitset::WaitSetGuard<'w, 'a, ipc::Service>>, BusError> {
        self.rx.attach(waitset)
    }

    /// Empties the control listener's pending notifications.
    pub fn drain(&self) {
        self.rx.drain();
    }

    /// The furthest command received so far.
    pub fn poll(&self) -> Result<Option<ControlCommand>, BusError> {
        while let Some(c) = self.rx.receive()? {
            let command = ControlCommand::try_from(c.command).map_err(|e| err(&self.rx.name, e))?;
            self.latest.set(self.latest.get().max(Some(command)));
        }
        Ok(self.latest.get())
    }

    /// Whether the coordinator has stopped the run.
    pub fn stopped(&self) -> Result<bool, BusError> {
        Ok(self.poll()? == Some(ControlCommand::Stop))
    }

    /// The waiting side of the readiness barrier: announces the process every 20 ms until the
    /// coordinator starts the run. `drain` empties the process's other listeners attached to
    /// `waitset` (this one's are drained here). Returns `false` when the run was stopped, or
    /// the process asked to terminate, before it started.
    pub fn await_start(
        &self,
        waitset: &WaitSet<ipc::Service>,
        mut drain: impl FnMut(),
    ) -> Result<bool, BusError> {
        loop {
            self.ready_tx.send(self.ready)?;
            let wake = wait_until(
                waitset,
                WaitStrategy::Block,
                Duration::ZERO,
                Duration::from_millis(20),
                || Ok::<_, BusError>(self.poll()?.is_some()),
                || {
                    self.drain();
                    drain();
                },
            )?;
            if wake == Wake::Terminate {
                return Ok(false);
            }
            match self.poll()? {
                Some(ControlCommand::Stop) => return Ok(false),
                Some(ControlCommand::Start) => return Ok(true),
                None => {}
            }
        }
    }
}

/// Drains a listener's pending notifications (they only say "look at the subscriber").
pub fn drain(listener: &Listener<ipc::Service>) {
    let _ = listener.try_wait(|_| {});
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::instance::InstanceLock;
    use shared::messages::Stamp;
    use std::os::unix::fs::PermissionsExt;

    /// A unique instance name, held for the test (its files go when the test ends).
    fn instance(test: &str) -> (String, InstanceLock) {
        let name = format!("test-{test}-{}", std::process::id());
        let lock = InstanceLock::acquire(&name, Duration::ZERO).unwrap();
        (name, lock)
    }

    #[test]
    fn body_state_published_arrives_with_its_step_and_wakes_the_waitset() {
        let (name, _held) = instance("arrives");
        let sim = Bus::new(&name, "sim").unwrap();
        let leg = Bus::new(&name, "leg").unwrap();
        let sender = Sender::new(&sim.body_state().unwrap()).unwrap();
        let topic = leg.body_state().unwrap();
        let subscriber = topic.subscriber().unwrap();
        let listener = topic.listener().unwrap();
        let waitset = WaitSetBuilder::new().create::<ipc::Service>().unwrap();
        let _guard = waitset.attach_notification(&listener).unwrap();

        let state = BodyState {
            stamp: Stamp {
                step: 42,
                sent: shared::clock::Monotonic::from_ns(7),
            },
            episode: 3,
            torso_position: [0.0, 0.0, 0.11],
            ..BodyState::default()
        };
        sender.send(state).unwrap();

        let mut received = None;
        let wake = wait_until(
            &waitset,
            WaitStrategy::Block,
            Duration::ZERO,
            Duration::from_secs(2),
            || {
                if received.is_none() {
                    received = subscriber.receive().unwrap().map(|s| *s);
                }
                Ok::<_, BusError>(received.is_some())
            },
            || drain(&listener),
        )
        .unwrap();
        assert_eq!(wake, Wake::Ready);
        assert_eq!(received, Some(state));
        assert!(subscriber.receive().unwrap().is_none());
    }

    #[test]
    fn ready_from_every_leg_reaches_the_coordinator() {
        let (name, _held) = instance("ready");
        let coordinator = Bus::new(&name, "coordinator").unwrap();
        let subscriber = coordinator.ready().unwrap().subscriber().unwrap();
        let legs: Vec<Bus> = (0..LEG_COUNT)
            .map(|i| Bus::new(&name, &format!("leg{i}")).unwrap())
            .collect();
        // The senders must outlive the receive: a publisher's samples go with it.
        let senders: Vec<Sender<Ready>> = legs
            .iter()
            .map(|leg| Sender::new(&leg.ready().unwrap()).unwrap())
            .collect();
        for (i, sender) in senders.iter().enumerate() {
            sender
                .send(Ready {
                    process: 1 + i as u8,
                    pid: 1,
                })
                .unwrap();
        }
        let mut seen = Vec::new();
        while let Some(s) = subscriber.receive().unwrap() {
            seen.push(s.process);
        }
        seen.sort();
        assert_eq!(seen, vec![1, 2, 3, 4, 5, 6]);
    }

    #[test]
    fn instances_do_not_see_each_other() {
        let (a, _held_a) = instance("a");
        let (b, _held_b) = instance("b");
        let a = Bus::new(&a, "sim").unwrap();
        let b = Bus::new(&b, "leg").unwrap();
        let sender = Sender::new(&a.step_info().unwrap()).unwrap();
        let subscriber = b.step_info().unwrap().subscriber().unwrap();
        sender.send(StepInfo::default()).unwrap();
        assert!(subscriber.receive().unwrap().is_none());
        assert_ne!(a.service_name("step-info"), b.service_name("step-info"));
    }

    #[test]
    fn bad_instance_names_are_refused() {
        let e = Bus::new("a/b", "sim").err().expect("refused").to_string();
        assert!(e.contains("a/b"), "{e}");
        assert!(Bus::new("", "sim").is_err());
    }

    #[test]
    fn a_bus_keeps_its_files_private_and_needs_a_held_instance() {
        let e = Bus::new("test-never-launched", "sim")
            .err()
            .expect("refused");
        assert!(e.to_string().contains("not running"), "{e}");
        let (name, _held) = instance("private");
        let _bus = Bus::new(&name, "sim").unwrap();
        let dir = crate::instance::runtime_dir().unwrap();
        let token = crate::instance::token(&dir, &name).unwrap();
        let files = crate::instance::files_of(&dir, &token);
        assert!(
            files
                .iter()
                .any(|f| f.starts_with(crate::instance::SHM_DIR))
        );
        // The runtime directory is 0700; what lies in /dev/shm must be private on its own.
        for f in files
            .iter()
            .filter(|f| f.starts_with(crate::instance::SHM_DIR))
        {
            let mode = std::fs::metadata(f).unwrap().permissions().mode() & 0o777;
            assert_eq!(mode & 0o077, 0, "{} has mode {mode:o}", f.display());
        }
    }
}
