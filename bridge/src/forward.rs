//! The iceoryx2 side: a deep subscriber per exported topic, whose messages go out in the order
//! they were sent, and a thread that publishes what the other parts sent (with the topic's
//! event), as if its own processes had.
//!
//! Order out: each wake-up takes what every subscriber holds, again and again until a pass
//! finds nothing, then sends it all sorted by send time. A message sent after another was
//! received (say `BodyState{k+1}` after a leg's `NeighbourMessage{k}`) was sent after it too,
//! so once a pass comes back empty, whatever preceded a collected message is collected with it,
//! and goes first. The receivers' lockstep determinism rests on this: a leg must hold its
//! neighbours' messages of step k when `BodyState{k+1}` arrives, wherever they were sent from.

use crate::link::{Incoming, Link};
use crate::wire::{MAX_ENCODED, Wire};
use anyhow::{Context, Result, anyhow, bail};
use bus::{self, Bus, Payload, Sender};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use shared::clock::Monotonic;
use shared::messages::{Control, ControlCommand};
use shared::placement::Part;
use shared::topics::Topic;
use std::sync::atomic::{AtomicBool, AtomicI64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::sync::{Arc, Mutex};
use std::time::Duration;

type Rx<T> = Subscriber<ipc::Service, T, ()>;
type PublisherId = iceoryx2::identifiers::UniquePublisherId;

/// How a forwarding step ended: what came was sent, or a signal asks the bridge to stop.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Forwarded {
    Ready,
    /// SIGINT or SIGTERM.
    Terminate,
}

/// What one wake-up collected: encoded messages and, per message, its send time and place.
/// `bytes` only grows (zeroed once): a message is encoded into it at `used`.
#[derive(Default)]
struct Batch {
    bytes: Vec<u8>,
    used: usize,
    entries: Vec<(Monotonic, usize, Topic, usize, usize)>,
}

impl Batch {
    fn push<T: Wire>(&mut self, m: &T) -> Result<()> {
        let start = self.used;
        if self.bytes.len() < start + MAX_ENCODED {
            self.bytes.resize(2 * (start + MAX_ENCODED), 0);
        }
        let n = m.encode(&mut self.bytes[start..])?;
        self.used = start + n;
        let order = self.entries.len();
        self.entries
            .push((m.sent(), order, T::TOPIC, start, start + n));
        Ok(())
    }

    fn clear(&mut self) {
        self.used = 0;
        self.entries.clear();
    }
}

/// A subscriber of an exported topic, and the count of local publishers on it.
struct Export<T: Payload> {
    rx: Rx<T>,
    channel: bus::Channel<T>,
}

impl<T: Wire> Export<T> {
    fn open(bus: &Bus) -> Result<Export<T>> {
        let channel = bus.open::<T>()?;
        Ok(Export {
            rx: channel.deep_subscriber()?,
            channel,
        })
    }

    /// Moves what arrived from local processes into `batch` (if any: a topic only watched
    /// is not forwarded); the number of messages seen.
    fn collect(
        &self,
        origin: Origin,
        mut batch: Option<&mut Batch>,
        mut seen: impl FnMut(&T),
    ) -> Result<usize> {
        let Origin { own, shift } = origin;
        let mut n = 0;
        while let Some(s) = self.rx.receive()? {
            n += 1;
            seen(&s);
            if let Some(batch) = batch.as_deref_mut()
                && !own.contains(&s.header().publisher_id())
            {
                let mut m = *s;
                m.shift(shift);
                batch.push::<T>(&m)?;
            }
        }
        Ok(n)
    }
}

/// Which samples go out and how their times move: those of local processes, not the bridge's
/// own publishers (`own`, which republish what came in), their send times `shift` ns onto the
/// coordinator host's clock.
#[derive(Clone, Copy)]
struct Origin<'a> {
    own: &'a [PublisherId],
    shift: i64,
}

/// An exported topic, whatever its payload.
trait Exported {
    fn topic(&self) -> Topic;
    /// Moves what arrived from local processes into `batch`; the number of messages seen.
    fn forward(&self, origin: Origin, batch: &mut Batch) -> Result<usize>;
    /// Local publishers on the topic (the bridge's own among them where it imports it).
    fn publishers(&self) -> usize;
}

impl<T: Wire> Exported for Export<T> {
    fn topic(&self) -> Topic {
        T::TOPIC
    }

    fn forward(&self, origin: Origin, batch: &mut Batch) -> Result<usize> {
        self.collect(origin, Some(batch), |_| {})
    }

    fn publishers(&self) -> usize {
        self.channel.pubsub.dynamic_config().number_of_publishers()
    }
}

/// The exported topics' subscribers, and control's, which is always read: the stop tells the
/// bridge the run is over (forwarded when exported).
struct Exports {
    topics: Vec<Box<dyn Exported>>,
    control: Export<Control>,
    export_control: bool,
}

impl Exports {
    fn open(bus: &Bus, part: &Part) -> Result<Exports> {
        let topics = (part.exports.iter())
            .filter(|&&t| t != Topic::Control)
            .map(|&t| {
                shared::with_payload!(t, T => Ok(Box::new(Export::<T>::open(bus)?) as Box<dyn Exported>))
            })
            .collect::<Result<_>>()?;
        Ok(Exports {
            topics,
            control: Export::open(bus)?,
            export_control: part.exports.contains(&Topic::Control),
        })
    }
}

/// What the bridge waits on: a waitset with the listeners attached to it (drained after each
/// wake-up).
#[derive(Clone, Copy)]
pub struct Wait<'a> {
    pub waitset: &'a WaitSet<ipc::Service>,
    pub listeners: &'a [Listener<ipc::Service>],
}

/// The bridge's two halves on the local bus.
pub struct Forwarder {
    _bus: Bus,
    exports: Exports,
    /// Listeners of the exported topics that have an event, and of control.
    listeners: Vec<Listener<ipc::Service>>,
    own: Vec<PublisherId>,
    /// Imported topics, each with one publisher of the bridge's.
    imported: Vec<Topic>,
    batch: Batch,
    stopped: bool,
    done: Arc<AtomicBool>,
    inbound: Option<std::thread::JoinHandle<()>>,
    inbound_error: Arc<Mutex<Option<String>>>,
    /// The coordinator host's clock minus this host's, ns (0 on that host).
    clock_offset: Arc<AtomicI64>,
}

impl Forwarder {
    /// Opens the exported topics' subscribers and starts the thread that publishes imports.
    /// `clock_offset`: the coordinator host's clock minus this host's (see `crate::clock`).
    pub fn open(
        instance: &str,
        part: &Part,
        link: &mut Link,
        clock_offset: Arc<AtomicI64>,
    ) -> Result<Forwarder> {
        let bus = Bus::new(instance, "bridge-out")?;
        let control = bus.control()?;
        let exports = Exports::open(&bus, part)?;
        let mut listeners = vec![control.listener()?];
        for &t in part.exports.iter().filter(|&&t| t != Topic::Control) {
            listeners.extend(bus.listener_of(t)?);
        }
        let inbox = link.take_inbox().context("the inbox is taken")?;
        let done = Arc::new(AtomicBool::new(false));
        let inbound_error = Arc::new(Mutex::new(None));
        let (ids_tx, ids_rx) = std::sync::mpsc::channel();
        let inbound = {
            let (instance, imports) = (instance.to_string(), part.imports.clone());
            let (done, error) = (Arc::clone(&done), Arc::clone(&inbound_error));
            let offset = Arc::clone(&clock_offset);
            std::thread::Builder::new()
                .name("inbound".into())
                .spawn(move || {
                    inbound(&instance, &imports, inbox, ids_tx, &done, &error, &offset)
                })?
        };
        let own = ids_rx
            .recv()
            .map_err(|_| anyhow!("the inbound thread ended at start-up"))?
            .map_err(|e| anyhow!("opening the imported topics: {e}"))?;
        Ok(Forwarder {
            _bus: bus,
            exports,
            listeners,
            own,
            imported: part.imports.clone(),
            batch: Batch::default(),
            stopped: false,
            done,
            inbound: Some(inbound),
            inbound_error,
            clock_offset,
        })
    }

    /// Whether the run's stop has been seen (from the local coordinator or a bridged one).
    pub fn stopped(&self) -> bool {
        self.stopped
    }

    /// Whether every local process has closed its ports on the exported topics (readiness
    /// aside: the barrier is long over).
    pub fn local_publishers_gone(&self) -> bool {
        (self.exports.topics.iter())
            .filter(|x| x.topic() != Topic::Ready)
            .all(|x| x.publishers() <= usize::from(self.imported.contains(&x.topic())))
    }

    /// The listeners to wait on (the exported topics' events and control's), for the caller's
    /// waitset.
    pub fn take_listeners(&mut self) -> Vec<Listener<ipc::Service>> {
        std::mem::take(&mut self.listeners)
    }

    /// Waits (at most [`bus::MAX_BLOCK`]), then sends what came, in order.
    pub fn step(&mut self, wait: Wait, link: &Link) -> Result<Forwarded> {
        let Wait { waitset, listeners } = wait;
        if let Some(e) = self.inbound_error.lock().expect("not poisoned").take() {
            bail!("publishing what the other parts sent: {e}");
        }
        let result = waitset.wait_and_process_once_with_timeout(
            |_| CallbackProgression::Continue,
            bus::MAX_BLOCK,
        )?;
        for l in listeners {
            bus::drain(l);
        }
        if bus::terminated(result) {
            return Ok(Forwarded::Terminate);
        }
        while self.collect()? > 0 {}
        self.send(link)?;
        Ok(Forwarded::Ready)
    }

    /// One pass over every subscriber; the number of messages seen.
    fn collect(&mut self) -> Result<usize> {
        let shift = self.clock_offset.load(Ordering::Relaxed);
        let (e, batch) = (&self.exports, &mut self.batch);
        let origin = Origin {
            own: &self.own,
            shift,
        };
        let mut n = 0;
        for x in &e.topics {
            n += x.forward(origin, batch)?;
        }
        let mut stop = false;
        let forward = e.export_control.then_some(batch);
        n += e.control.collect(origin, forward, |c| {
            stop |= ControlCommand::try_from(c.command) == Ok(ControlCommand::Stop);
        })?;
        self.stopped |= stop;
        Ok(n)
    }

    fn send(&mut self, link: &Link) -> Result<()> {
        let batch = &mut self.batch;
        batch
            .entries
            .sort_unstable_by_key(|&(sent, order, ..)| (sent, order));
        for &(_, _, topic, a, b) in &batch.entries {
            link.put(topic, &batch.bytes[a..b])?;
        }
        batch.clear();
        Ok(())
    }
}

impl Drop for Forwarder {
    fn drop(&mut self) {
        self.done.store(true, Ordering::Relaxed);
        if let Some(t) = self.inbound.take() {
            let _ = t.join();
        }
    }
}

/// An imported topic, whatever its payload: a publisher and notifier of the bridge's.
trait Imported {
    /// Publishes a message from another part, its send time moved onto this host's clock
    /// (`shift` ns later).
    fn publish(&self, bytes: &[u8], shift: i64) -> Result<()>;
    fn publisher_id(&self) -> PublisherId;
}

impl<T: Wire> Imported for Sender<T> {
    fn publish(&self, bytes: &[u8], shift: i64) -> Result<()> {
        let mut m = T::decode(bytes)?;
        m.shift(shift);
        self.send(m)?;
        Ok(())
    }

    fn publisher_id(&self) -> PublisherId {
        Sender::publisher_id(self)
    }
}

/// The imported topics' senders, by [`Topic`] (none for a topic not imported).
struct Imports([Option<Box<dyn Imported>>; Topic::ALL.len()]);

fn open_imports(bus: &Bus, topics: &[Topic]) -> Result<(Imports, Vec<PublisherId>)> {
    let mut imports = Imports(std::array::from_fn(|_| None));
    for &t in topics {
        let sender: Box<dyn Imported> =
            shared::with_payload!(t, T => Box::new(Sender::new(&bus.open::<T>()?)?));
        imports.0[t as usize] = Some(sender);
    }
    let ids = imports
        .0
        .iter()
        .flatten()
        .map(|s| s.publisher_id())
        .collect();
    Ok((imports, ids))
}

impl Imports {
    fn publish(&self, topic: Topic, bytes: &[u8], shift: i64) -> Result<()> {
        self.0[topic as usize]
            .as_ref()
            .ok_or_else(|| anyhow!("{} arrived but is not imported", topic.name()))?
            .publish(bytes, shift)
    }
}

type IdsTx = std::sync::mpsc::Sender<Result<Vec<PublisherId>, String>>;

/// The inbound thread: publishes every imported sample on the local bus, in arrival order.
fn inbound(
    instance: &str,
    topics: &[Topic],
    inbox: Receiver<Incoming>,
    ids: IdsTx,
    done: &AtomicBool,
    error: &Mutex<Option<String>>,
    offset: &AtomicI64,
) {
    let bus = Bus::new(instance, "bridge-in").map_err(anyhow::Error::from);
    let imports = bus.and_then(|bus| Ok((open_imports(&bus, topics)?, bus)));
    let (imports, _bus) = match imports {
        Ok(((imports, own), bus)) => {
            let _ = ids.send(Ok(own));
            (imports, bus)
        }
        Err(e) => {
            let _ = ids.send(Err(format!("{e:#}")));
            return;
        }
    };
    while !done.load(Ordering::Relaxed) {
        match inbox.recv_timeout(Duration::from_millis(50)) {
            Ok((topic, sample)) => {
                let shift = -offset.load(Ordering::Relaxed);
                if let Err(e) = imports.publish(topic, &sample.payload().to_bytes(), shift) {
                    *error.lock().expect("not poisoned") = Some(format!("{e:#}"));
                    return;
                }
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => return,
        }
    }
}
