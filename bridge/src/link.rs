//! The Zenoh side: one session per host, a publisher per exported topic, a subscriber per
//! imported one, and a liveliness token per part that tells the others it is there.
//!
//! Keys: `hexapod/<instance>/bus/<topic>` for messages, `hexapod/<instance>/part/<part>` for
//! the tokens. The coordinator's part runs a Zenoh router listening on `network.listen`; the
//! other parts are clients of it (`network.connect`), so every message between two parts
//! crosses one TCP connection in the order it was sent, and nothing else listens on a port.
//! Multicast scouting and gossip are off: the endpoints are explicit.
//!
//! Order: the subscribers are declared before the token, and a part's messages follow its
//! token on the same connection, so a part that sees another's token (or its readiness) has
//! its subscriptions.

use anyhow::{Context, Result, anyhow};
use shared::placement::{NetworkConfig, Part};
use shared::topics::Topic;
use std::collections::BTreeSet;
use std::sync::mpsc::{Receiver, SyncSender, TryRecvError};
use zenoh::Wait;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::CongestionControl;
use zenoh::sample::{Locality, Sample, SampleKind};

/// Imported samples queued between Zenoh's receiving task and the bridge's publishing thread;
/// when full, Zenoh waits (nothing is dropped).
const INBOX: usize = 4096;

/// A message from another part: its topic and the sample.
pub type Incoming = (Topic, Sample);

pub enum PartEvent {
    Joined(String),
    Left(String),
}

pub struct Link {
    session: zenoh::Session,
    prefix: String,
    part: String,
    endpoints: String,
    publishers: Vec<(Topic, Publisher<'static>)>,
    _subscribers: Vec<Subscriber<()>>,
    inbox: Option<Receiver<Incoming>>,
    parts: Receiver<Sample>,
    _parts_subscriber: Subscriber<()>,
    token: Option<LivelinessToken>,
}

fn zenoh_err(what: &str) -> impl FnOnce(zenoh::Error) -> anyhow::Error + '_ {
    move |e| anyhow!("{what}: {e}")
}

/// The Zenoh configuration of `part`'s session.
fn config(part: &Part, network: &NetworkConfig) -> Result<zenoh::Config> {
    let mut c = zenoh::Config::default();
    let mut set = |key: &str, value: String| {
        c.insert_json5(key, &value)
            .map_err(|e| anyhow!("Zenoh setting {key} = {value}: {e}"))
    };
    let quoted = |v: &[String]| serde_json_list(v);
    if part.hub {
        set("mode", "\"router\"".into())?;
        set(
            "listen/endpoints",
            quoted(std::slice::from_ref(&network.listen)),
        )?;
    } else {
        if network.connect.is_empty() {
            return Err(anyhow!(
                "part `{}` needs the coordinator's address: network.connect in the run config, \
                 or launch --connect tcp/HOST:7447",
                part.name
            ));
        }
        set("mode", "\"client\"".into())?;
        set("connect/endpoints", quoted(&network.connect))?;
        let timeout_ms = (network.join_timeout_s * 1000.0) as u64;
        set("connect/timeout_ms", timeout_ms.to_string())?;
        set("connect/exit_on_failure", "true".into())?;
    }
    set("scouting/multicast/enabled", "false".into())?;
    set("scouting/gossip/enabled", "false".into())?;
    set("transport/link/tx/lease", network.lease_ms.to_string())?;
    set("transport/link/tx/keep_alive", "4".into())?;
    Ok(c)
}

fn serde_json_list(values: &[String]) -> String {
    let quoted: Vec<String> = values.iter().map(|v| format!("{v:?}")).collect();
    format!("[{}]", quoted.join(", "))
}

impl Link {
    /// Opens the session (a connecting part waits up to `network.join_timeout_s` for the
    /// coordinator's part) and declares this part's publishers and subscribers.
    pub fn open(instance: &str, part: &Part, network: &NetworkConfig) -> Result<Link> {
        let endpoints = if part.hub {
            format!("listening on {}", network.listen)
        } else {
            network.connect.join(", ")
        };
        let session = zenoh::open(config(part, network)?)
            .wait()
            .map_err(|e| anyhow!("Zenoh session ({endpoints}): {e}"))?;
        let prefix = format!("hexapod/{instance}");
        let mut publishers = Vec::new();
        for &topic in &part.exports {
            let key = format!("{prefix}/bus/{}", topic.name());
            let p = session
                .declare_publisher(key.clone())
                .congestion_control(CongestionControl::Block)
                .express(true)
                .wait()
                .map_err(zenoh_err(&key))?;
            publishers.push((topic, p));
        }
        let (tx, inbox) = std::sync::mpsc::sync_channel(INBOX);
        let subscribers = part
            .imports
            .iter()
            .map(|&topic| subscribe(&session, &prefix, topic, tx.clone()))
            .collect::<Result<Vec<_>>>()?;
        let (parts_tx, parts) = std::sync::mpsc::channel();
        let key = format!("{prefix}/part/*");
        let parts_subscriber = session
            .liveliness()
            .declare_subscriber(key.clone())
            .history(true)
            .callback(move |s| {
                let _ = parts_tx.send(s);
            })
            .wait()
            .map_err(zenoh_err(&key))?;
        Ok(Link {
            session,
            prefix,
            part: part.name.clone(),
            endpoints,
            publishers,
            _subscribers: subscribers,
            inbox: Some(inbox),
            parts,
            _parts_subscriber: parts_subscriber,
            token: None,
        })
    }

    /// Tells the other parts this one is here (after every port is open).
    pub fn announce(&mut self) -> Result<()> {
        let key = format!("{}/part/{}", self.prefix, self.part);
        self.token = Some(
            self.session
                .liveliness()
                .declare_token(key.clone())
                .wait()
                .map_err(zenoh_err(&key))?,
        );
        Ok(())
    }

    pub fn session(&self) -> &zenoh::Session {
        &self.session
    }

    /// Where this part listens or connects, for messages.
    pub fn describe(&self) -> &str {
        &self.endpoints
    }

    /// The imported samples, in the order they arrived (taken once, by the publishing thread).
    pub fn take_inbox(&mut self) -> Option<Receiver<Incoming>> {
        self.inbox.take()
    }

    /// Parts that appeared or went away since the last call (this one excluded).
    pub fn part_events(&self) -> Vec<PartEvent> {
        let mut events = Vec::new();
        loop {
            match self.parts.try_recv() {
                Ok(s) => {
                    let name = s.key_expr().as_str().rsplit('/').next().unwrap_or("");
                    if name == self.part {
                        continue;
                    }
                    events.push(match s.kind() {
                        SampleKind::Put => PartEvent::Joined(name.to_string()),
                        SampleKind::Delete => PartEvent::Left(name.to_string()),
                    });
                }
                Err(TryRecvError::Empty | TryRecvError::Disconnected) => return events,
            }
        }
    }

    /// Sends `bytes` on `topic`'s publisher.
    pub fn put(&self, topic: Topic, bytes: &[u8]) -> Result<()> {
        let (_, p) = self
            .publishers
            .iter()
            .find(|(t, _)| *t == topic)
            .with_context(|| format!("{} is not exported by this part", topic.name()))?;
        p.put(bytes).wait().map_err(zenoh_err(topic.name()))
    }
}

fn subscribe(
    session: &zenoh::Session,
    prefix: &str,
    topic: Topic,
    tx: SyncSender<Incoming>,
) -> Result<Subscriber<()>> {
    let key = format!("{prefix}/bus/{}", topic.name());
    session
        .declare_subscriber(key.clone())
        // What this session publishes itself is not imported back.
        .allowed_origin(Locality::Remote)
        .callback(move |s| {
            let _ = tx.send((topic, s));
        })
        .wait()
        .map_err(zenoh_err(&key))
}

/// Which of the other parts have joined and left.
pub struct Parts {
    expected: BTreeSet<String>,
    joined: BTreeSet<String>,
    left: BTreeSet<String>,
}

impl Parts {
    pub fn new(part: &Part) -> Parts {
        Parts {
            expected: part
                .parts
                .iter()
                .filter(|p| **p != part.name)
                .cloned()
                .collect(),
            joined: BTreeSet::new(),
            left: BTreeSet::new(),
        }
    }

    pub fn joined(&mut self, name: &str) {
        self.joined.insert(name.to_string());
    }

    pub fn left(&mut self, name: &str) {
        self.left.insert(name.to_string());
    }

    /// A part that has not joined yet.
    pub fn missing(&self) -> Option<&str> {
        self.expected
            .iter()
            .find(|p| !self.joined.contains(*p))
            .map(String::as_str)
    }

    pub fn all_left(&self) -> bool {
        self.expected.iter().all(|p| self.left.contains(p))
    }
}
