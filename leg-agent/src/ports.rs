//! The bus side of a leg: the ports it opens (all from [`shared::bus`]), and the waits. The
//! event loop asks [`Inputs::next_event`] for the next thing to handle, and sends a step's
//! output with [`Ports::send`].

use crate::Latencies;
use crate::observation::NeighbourInbox;
use crate::task::{LegOutput, LegTask};
use anyhow::{Result, bail};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetGuard;
use shared::bus::{Bus, ControlInbox, Sender, Wake, await_start, drain, wait_until};
use shared::clock::monotonic_ns;
use shared::messages::{
    BodyState, LegCommand, NeighbourMessage, PolicyWeights, Process, Ready, StepInfo, Transition,
};
use shared::run_config::WaitStrategy;
use shared::{Leg, RunConfig};
use std::collections::VecDeque;
use std::time::{Duration, Instant};

/// With no message at all for this long, the rest of the system is gone.
const IDLE_LIMIT: Duration = Duration::from_secs(5);
/// How long a member waits for its leader's weights at a sync step.
const WEIGHTS_LIMIT: Duration = Duration::from_secs(10);

type Rx<T> = Subscriber<ipc::Service, T, ()>;

/// Every port of a leg.
pub struct Ports {
    leg: Leg,
    state_rx: Rx<BodyState>,
    state_listener: Listener<ipc::Service>,
    info_rx: Rx<StepInfo>,
    info_listener: Listener<ipc::Service>,
    control_listener: Listener<ipc::Service>,
    neighbour_rx: Rx<NeighbourMessage>,
    neighbour_tx: Sender<NeighbourMessage>,
    command_tx: Sender<LegCommand>,
    ready_tx: Sender<Ready>,
    transition_tx: Sender<Transition>,
    transition_rx: Rx<Transition>,
    weights_tx: Sender<PolicyWeights>,
    weights_rx: Rx<PolicyWeights>,
    weights_listener: Listener<ipc::Service>,
}

/// What a leg handles, in the order it must: a step's info after its state and before the
/// next state.
// One event is moved per input; boxing the state would allocate on the hot path.
#[allow(clippy::large_enum_variant)]
pub enum Event {
    Info(StepInfo),
    State(BodyState),
    /// The coordinator stopped the run, or SIGINT/SIGTERM arrived.
    Stop,
}

/// Received and not yet handled, and how to wait for more.
pub struct Inputs {
    control: ControlInbox,
    /// The run is over: what is queued is handled, then [`Event::Stop`].
    stopping: bool,
    infos: VecDeque<StepInfo>,
    state: Option<BodyState>,
    wait: WaitStrategy,
    spin: Duration,
    idle_since: Instant,
}

pub type Guard<'w, 'a> = WaitSetGuard<'w, 'a, ipc::Service>;

impl Ports {
    pub fn open(bus: &Bus, leg: Leg, config: &RunConfig) -> Result<(Ports, Inputs)> {
        let state = bus.body_state()?;
        let info = bus.step_info()?;
        let neighbour = bus.neighbour()?;
        let control = bus.control()?;
        let transition = bus.transition()?;
        let weights = bus.weights()?;
        let ports = Ports {
            leg,
            state_rx: state.subscriber()?,
            state_listener: state.listener()?,
            info_rx: info.subscriber()?,
            info_listener: info.listener()?,
            control_listener: control.listener()?,
            neighbour_rx: neighbour.subscriber()?,
            neighbour_tx: Sender::new(&neighbour)?,
            command_tx: Sender::new(&bus.leg_command()?)?,
            ready_tx: Sender::new(&bus.ready()?)?,
            transition_tx: Sender::new(&transition)?,
            transition_rx: transition.subscriber()?,
            weights_tx: Sender::new(&weights)?,
            weights_rx: weights.subscriber()?,
            weights_listener: weights.listener()?,
        };
        let inputs = Inputs {
            control: ControlInbox::new(&control)?,
            stopping: false,
            infos: VecDeque::with_capacity(4 * shared::bus::SUBSCRIBER_BUFFER),
            state: None,
            wait: config.wait_of(leg.name()),
            spin: Duration::from_micros(config.stepping.spin_us),
            idle_since: Instant::now(),
        };
        Ok((ports, inputs))
    }

    /// Attaches the control listener to `main` and the weights' to `weights`.
    pub fn attach<'w, 'a>(
        &'a self,
        main: &'w WaitSet<ipc::Service>,
        weights: &'w WaitSet<ipc::Service>,
    ) -> Result<[Guard<'w, 'a>; 2]> {
        Ok([
            main.attach_notification(&self.control_listener)?,
            weights.attach_notification(&self.weights_listener)?,
        ])
    }

    /// What wakes the leg each step: the body state it acts on, or, when it relays the
    /// centralized controller's commands, the step info that brings them. One wake-up a step
    /// either way: `StepInfo{k}` is in before `BodyState{k+1}` (the simulator waits for it), and
    /// `BodyState{k}` before `StepInfo{k}` (the coordinator computes it from that state).
    pub fn attach_step<'w, 'a>(
        &'a self,
        main: &'w WaitSet<ipc::Service>,
        relaying: bool,
    ) -> Result<Guard<'w, 'a>> {
        let listener = if relaying {
            &self.info_listener
        } else {
            &self.state_listener
        };
        Ok(main.attach_notification(listener)?)
    }

    fn drain_main(&self) {
        drain(&self.state_listener);
        drain(&self.info_listener);
        drain(&self.control_listener);
    }

    /// The readiness barrier: `false` when the run was stopped before it started.
    pub fn await_start(
        &self,
        waitset: &WaitSet<ipc::Service>,
        inputs: &mut Inputs,
    ) -> Result<bool> {
        let ready = Ready {
            process: Process::Leg(self.leg).code(),
            pid: std::process::id(),
        };
        let started = await_start(waitset, &self.ready_tx, ready, &mut inputs.control, || {
            self.drain_main()
        })?;
        inputs.idle_since = Instant::now();
        Ok(started)
    }

    /// Sends what a step gave: the neighbour message before the command.
    pub fn send(&self, out: &LegOutput, task: &LegTask) -> Result<()> {
        if let Some(mut m) = out.message {
            m.stamp.sent_ns = monotonic_ns();
            self.neighbour_tx.send(m)?;
        }
        if let Some(mut c) = out.command {
            c.stamp.sent_ns = monotonic_ns();
            self.command_tx.send(c)?;
        }
        if let Some(mut t) = out.transition {
            t.stamp.sent_ns = monotonic_ns();
            self.transition_tx.send(t)?;
        }
        if out.weights
            && let Some(w) = task.weights()
        {
            self.weights_tx.send(*w)?;
        }
        Ok(())
    }

    pub fn read_neighbours(&self, inbox: &mut NeighbourInbox) -> Result<()> {
        while let Some(m) = self.neighbour_rx.receive()? {
            inbox.offer(&m);
        }
        Ok(())
    }

    /// A leader takes its members' transitions; everyone takes the weights that arrived.
    pub fn take_transitions(&self, task: &mut LegTask) -> Result<()> {
        while let Some(t) = self.transition_rx.receive()? {
            task.offer_transition(&t);
        }
        Ok(())
    }

    /// A member at a sync step: waits (bounded) until it holds version `version` of `group`.
    pub fn await_weights(
        &self,
        waitset: &WaitSet<ipc::Service>,
        group: u8,
        version: u64,
        task: &mut LegTask,
    ) -> Result<()> {
        let mut failed = None;
        let mut newest = None;
        let mut held = false;
        let wake = wait_until(
            waitset,
            WaitStrategy::Block,
            Duration::ZERO,
            WEIGHTS_LIMIT,
            || loop {
                match self.weights_rx.receive() {
                    Ok(Some(w)) if w.group == group => {
                        newest = newest.max(Some(w.valid_from));
                        held |= w.valid_from == version;
                        task.offer_weights(&w);
                    }
                    Ok(Some(_)) => {}
                    Ok(None) => return held,
                    Err(e) => {
                        failed = Some(e);
                        return true;
                    }
                }
            },
            || drain(&self.weights_listener),
        )?;
        if let Some(e) = failed {
            bail!("receiving weights: {e:?}");
        }
        if wake != Wake::Ready {
            let seen = newest.map_or("none".into(), |v: u64| v.to_string());
            bail!(
                "no weights from the leader of group {group} for step {version} within {} s \
                 (newest seen in this wait: {seen})",
                WEIGHTS_LIMIT.as_secs()
            );
        }
        Ok(())
    }

    /// In real time a member takes the newest weights without waiting.
    pub fn take_weights(&self, task: &mut LegTask) -> Result<()> {
        while let Some(w) = self.weights_rx.receive()? {
            task.offer_weights(&w);
        }
        Ok(())
    }
}

impl Inputs {
    /// Receives step infos, then the newest state; after a state, the infos once more: a
    /// step's info is published before the next state, so whatever state has arrived, the
    /// infos before it are in the queue by now.
    fn poll(&mut self, ports: &Ports, latencies: &mut Latencies) -> Result<bool> {
        let mut take_infos = |infos: &mut VecDeque<StepInfo>| -> Result<()> {
            while let Some(s) = ports.info_rx.receive()? {
                latencies
                    .info_to_leg
                    .record(monotonic_ns().saturating_sub(s.stamp.sent_ns));
                infos.push_back(*s);
            }
            Ok(())
        };
        take_infos(&mut self.infos)?;
        let mut fresh = false;
        while let Some(s) = ports.state_rx.receive()? {
            latencies
                .state_to_leg
                .record(monotonic_ns().saturating_sub(s.stamp.sent_ns));
            // In real time states can pile up behind a slow leg: act on the freshest.
            self.state = Some(*s);
            fresh = true;
        }
        if fresh {
            take_infos(&mut self.infos)?;
        }
        Ok(!self.infos.is_empty() || self.state.is_some())
    }

    /// The next event: queued inputs first (infos before the state), else a wait.
    pub fn next_event(
        &mut self,
        ports: &Ports,
        waitset: &WaitSet<ipc::Service>,
        latencies: &mut Latencies,
    ) -> Result<Event> {
        loop {
            // A step's info comes after its state: the coordinator computes it from the same
            // state, and may be quicker than this leg.
            let state_key = self.state.map(|s| (s.episode, s.stamp.step));
            match (self.infos.front(), state_key) {
                (Some(i), Some(key)) if (i.episode, i.stamp.step) >= key => {}
                (Some(_), _) => return Ok(Event::Info(self.infos.pop_front().expect("front"))),
                _ => {}
            }
            if let Some(state) = self.state.take() {
                return Ok(Event::State(state));
            }
            if self.stopping {
                return Ok(Event::Stop);
            }
            let mut failed = None;
            let wake = wait_until(
                waitset,
                self.wait,
                self.spin,
                Duration::from_millis(100),
                || {
                    self.poll(ports, latencies).unwrap_or_else(|e| {
                        failed = Some(e);
                        true
                    })
                },
                || ports.drain_main(),
            )?;
            if let Some(e) = failed {
                return Err(e);
            }
            if wake == Wake::Terminate || self.control.stopped()? {
                // The last episode's final step info may still be queued: handle it first.
                self.stopping = true;
                self.poll(ports, latencies)?;
                continue;
            }
            match wake {
                Wake::Timeout if self.idle_since.elapsed() > IDLE_LIMIT => {
                    bail!("nothing from the simulator for {} s", IDLE_LIMIT.as_secs())
                }
                Wake::Timeout => {}
                _ => self.idle_since = Instant::now(),
            }
        }
    }
}
