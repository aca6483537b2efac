//! The control service (`coordinator ctl`, `coordinator top`) on every host of a placed run. The
//! coordinator serves `hexapod/<instance>/ctl` on its own host; another part's bridge serves
//! the same service on its host and passes each request on as a Zenoh query, which the
//! coordinator's bridge answers by asking the coordinator.

use anyhow::{Result, anyhow};
use bus::Bus;
use shared::messages::{CtlReply, CtlRequest};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};
use zenoh::Wait;
use zenoh::query::{Query, Queryable};

/// How long a request waits for the coordinator's answer (the client gives up after 2 s).
const ANSWER_WITHIN: Duration = Duration::from_millis(1500);

fn key(instance: &str) -> String {
    format!("hexapod/{instance}/ctl")
}

fn encode<T: serde::Serialize>(v: &T) -> Result<Vec<u8>> {
    postcard::to_allocvec(v).map_err(|e| anyhow!("ctl: {e}"))
}

fn decode<'a, T: serde::Deserialize<'a>>(bytes: &'a [u8]) -> Result<T> {
    postcard::from_bytes(bytes).map_err(|e| anyhow!("ctl: {e}"))
}

/// The coordinator's part: answers queries by asking the local coordinator.
pub struct Answering {
    _queryable: Queryable<()>,
    thread: Option<std::thread::JoinHandle<()>>,
    done: Arc<AtomicBool>,
}

impl Answering {
    pub fn start(session: &zenoh::Session, instance: &str) -> Result<Answering> {
        let (tx, rx) = std::sync::mpsc::channel();
        let queryable = session
            .declare_queryable(key(instance))
            .callback(move |q| {
                let _ = tx.send(q);
            })
            .wait()
            .map_err(|e| anyhow!("declaring {}: {e}", key(instance)))?;
        let done = Arc::new(AtomicBool::new(false));
        let thread = {
            let (instance, done) = (instance.to_string(), Arc::clone(&done));
            std::thread::Builder::new()
                .name("ctl".into())
                .spawn(move || answer(&instance, &rx, &done))?
        };
        Ok(Answering {
            _queryable: queryable,
            thread: Some(thread),
            done,
        })
    }
}

impl Drop for Answering {
    fn drop(&mut self) {
        self.done.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn answer(instance: &str, queries: &Receiver<Query>, done: &AtomicBool) {
    let Ok(bus) = Bus::new(instance, "bridge-ctl") else {
        return;
    };
    let mut client = None;
    while !done.load(Ordering::Relaxed) {
        let query = match queries.recv_timeout(Duration::from_millis(50)) {
            Ok(q) => q,
            Err(RecvTimeoutError::Timeout) => continue,
            Err(RecvTimeoutError::Disconnected) => return,
        };
        let reply = ask(&bus, &mut client, &query);
        let sent = match reply {
            Ok(bytes) => query.reply(query.key_expr().clone(), bytes).wait(),
            Err(e) => query.reply_err(format!("{e:#}")).wait(),
        };
        if let Err(e) = sent {
            tracing::warn!("answering a ctl query: {e}");
        }
    }
}

type Client = iceoryx2::port::client::Client<ipc::Service, CtlRequest, (), CtlReply, ()>;
use iceoryx2::prelude::ipc;

fn ask(bus: &Bus, client: &mut Option<Client>, query: &Query) -> Result<Vec<u8>> {
    let bytes = query
        .payload()
        .map(|p| p.to_bytes().into_owned())
        .ok_or_else(|| anyhow!("a ctl query without a request"))?;
    let request: CtlRequest = decode(&bytes)?;
    if client.is_none() {
        *client = Some(bus.ctl(false)?.client_builder().create()?);
    }
    let pending = client.as_ref().expect("opened").send_copy(request)?;
    let start = Instant::now();
    loop {
        if let Some(reply) = pending.receive()? {
            return encode(&*reply);
        }
        if start.elapsed() > ANSWER_WITHIN {
            return Err(anyhow!("the coordinator did not answer"));
        }
        std::thread::sleep(Duration::from_millis(2));
    }
}

/// Another part: serves the control service on this host, passing requests on.
pub fn serve(session: zenoh::Session, instance: &str, done: Arc<AtomicBool>) -> Result<()> {
    let key = key(instance);
    let instance = instance.to_string();
    let (opened_tx, opened) = std::sync::mpsc::channel();
    std::thread::Builder::new()
        .name("ctl".into())
        .spawn(move || {
            let server = Bus::new(&instance, "bridge-ctl")
                .map_err(anyhow::Error::from)
                .and_then(|bus| Ok((bus.ctl(true)?.server_builder().create()?, bus)));
            let server = match server {
                Ok((server, bus)) => {
                    let _ = opened_tx.send(Ok(()));
                    (server, bus)
                }
                Err(e) => {
                    let _ = opened_tx.send(Err(e));
                    return;
                }
            };
            serve_requests(&server.0, &session, &key, &done);
        })?;
    opened
        .recv()
        .map_err(|_| anyhow!("the ctl thread ended at start-up"))?
}

type Server = iceoryx2::port::server::Server<ipc::Service, CtlRequest, (), CtlReply, ()>;

fn serve_requests(server: &Server, session: &zenoh::Session, key: &str, done: &AtomicBool) {
    while !done.load(Ordering::Relaxed) {
        match server.receive() {
            Ok(Some(active)) => match pass_on(session, key, &active) {
                Ok(reply) => {
                    let _ = active.send_copy(reply);
                }
                // The client times out and says the instance did not answer.
                Err(e) => tracing::warn!("ctl request: {e:#}"),
            },
            Ok(None) => std::thread::sleep(Duration::from_millis(5)),
            Err(e) => {
                tracing::warn!("ctl server: {e:?}");
                return;
            }
        }
    }
}

fn pass_on(session: &zenoh::Session, key: &str, request: &CtlRequest) -> Result<CtlReply> {
    let replies = session
        .get(key)
        .payload(encode(request)?)
        .timeout(ANSWER_WITHIN)
        .wait()
        .map_err(|e| anyhow!("{key}: {e}"))?;
    let reply = replies
        .recv()
        .map_err(|_| anyhow!("{key}: no answer from the coordinator's part"))?;
    match reply.result() {
        Ok(sample) => decode(&sample.payload().to_bytes()),
        Err(e) => Err(anyhow!(
            "{key}: {}",
            e.payload().try_to_string().unwrap_or_default()
        )),
    }
}
