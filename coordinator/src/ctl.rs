//! `coordinator ctl --instance NAME status|stop`: asks a running coordinator for its state, or
//! to finish gracefully after the current step.

use anyhow::{Context, Result, bail};
use bus::Bus;
use shared::messages::{CtlKind, CtlReply, CtlRequest};
use shared::run_config::PolicyKind;
use shared::{LEG_COUNT, Leg};
use std::time::{Duration, Instant};

/// What the control client asks.
#[derive(Clone, Copy, Debug)]
pub enum Request {
    Status,
    Stop,
    Switch(PolicyKind),
    /// A body velocity `[vx, vy, wz]` from the next step on, held for a lease (ms: the
    /// coordinator stops the walk if the command is not sent again within it) or, with 0,
    /// until replaced.
    Command(shared::velocity::Velocity, u32),
}

/// One request to a running instance, its answer.
pub fn request(instance: &str, request: Request) -> Result<CtlReply> {
    Client::connect(instance)?.ask(request)
}

/// A control client of a running instance, for many requests (`ctl drive`, `ctl top`).
pub struct Client {
    instance: String,
    client: iceoryx2::port::client::Client<
        iceoryx2::service::ipc::Service,
        CtlRequest,
        (),
        CtlReply,
        (),
    >,
    // The node the client lives on: dropped after it.
    _bus: Bus,
}

impl Client {
    pub fn connect(instance: &str) -> Result<Client> {
        if !bus::instance::is_running(instance)? {
            bail!("no running instance `{instance}`");
        }
        let bus = Bus::new(instance, &format!("ctl-{}", std::process::id()))?;
        let service = bus.ctl(false).with_context(|| {
            format!(
                "no running instance `{instance}` (its coordinator serves hexapod/{instance}/ctl)"
            )
        })?;
        let client = service.client_builder().create()?;
        Ok(Client {
            instance: instance.to_string(),
            client,
            _bus: bus,
        })
    }

    /// Sends `request` and waits (at most 2 s) for the answer.
    pub fn ask(&self, request: Request) -> Result<CtlReply> {
        let instance = &self.instance;
        let (kind, policy, velocity, lease_ms) = match request {
            Request::Status => (CtlKind::Status, 0, [0.0; 3], 0),
            Request::Stop => (CtlKind::Stop, 0, [0.0; 3], 0),
            Request::Switch(p) => (CtlKind::Switch, p.code(), [0.0; 3], 0),
            Request::Command(v, lease) => (CtlKind::Command, 0, v, lease),
        };
        let pending = self.client.send_copy(CtlRequest {
            kind: kind.code(),
            policy,
            velocity,
            lease_ms,
        })?;
        let start = Instant::now();
        loop {
            if let Some(reply) = pending.receive()? {
                return Ok(*reply);
            }
            if start.elapsed() > Duration::from_secs(2) {
                bail!("instance `{instance}` did not answer within 2 s");
            }
            std::thread::sleep(Duration::from_millis(2));
        }
    }
}

pub fn print(reply: &CtlReply) -> Result<()> {
    println!(
        "episode {}/{}  step {}  {:.0} steps/s{}",
        reply.episode + 1,
        reply.episodes,
        reply.step,
        reply.steps_per_second,
        if reply.stopping != 0 {
            "  (stopping)"
        } else {
            ""
        }
    );
    if let Some(p) = PolicyKind::decode(reply.policy, "CtlReply::policy")? {
        let pending = match PolicyKind::decode(reply.pending_policy, "CtlReply::pending_policy")? {
            Some(next) => format!("  (switching to {next})"),
            None => String::new(),
        };
        println!("policy {p}{pending}");
    }
    let [vx, vy, wz] = reply.velocity;
    println!("velocity commanded  vx {vx:+.3} m/s  vy {vy:+.3} m/s  wz {wz:+.3} rad/s");
    let [vx, vy, wz] = reply.measured;
    println!("velocity measured   vx {vx:+.3} m/s  vy {vy:+.3} m/s  wz {wz:+.3} rad/s");
    println!("leg   return   last reward   command latency p50/p99 (µs)");
    for leg in Leg::ALL {
        let i = leg.index();
        debug_assert!(i < LEG_COUNT);
        println!(
            "{leg}  {:>8.3}  {:>11.3}   {:>7.1} / {:.1}",
            reply.episode_return[i],
            reply.last_reward[i],
            reply.latency_p50_us[i],
            reply.latency_p99_us[i]
        );
    }
    Ok(())
}
