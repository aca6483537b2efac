//! The bus side of a leg: the ports it opens (all from [`bus`]), and the waits. The
//! event loop asks [`Inputs::next_event`] for the next thing to handle, and sends a step's
//! output with [`Ports::send`].

use anyhow::{Result, anyhow, bail};
use bus::liveness::Peer;
use bus::{Bus, Receiver, RunControl, Sender, Wake, drain, wait_until};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetGuard;
use leg_agent::observation::NeighbourInbox;
use leg_agent::task::{LegOutput, LegTask};
use shared::clock::Monotonic;
use shared::latency::LatencyStats;
use shared::messages::{
    BodyState, LegCommand, NeighbourMessage, PolicyWeights, Process, StepInfo, Transition,
};
use shared::run_config::{SteppingConfig, SteppingMode, WaitStrategy};
use shared::{Leg, RunConfig};
use std::collections::VecDeque;
use std::time::{Duration, Instant};

/// Latency as this leg sees it, written to `latency-<leg>.json`.
#[derive(Default)]
pub struct Latencies {
    /// Body state published → read by this leg.
    pub state_to_leg: LatencyStats,
    /// Step info published → read by this leg.
    pub info_to_leg: LatencyStats,
    /// State read → command published.
    pub compute: LatencyStats,
}

/// With no message at all for this long, a leg looks whether the simulator still runs
/// (`bus::liveness::Peer`): a slow step is waited for, a dead simulator is not.
const IDLE_LIMIT: Duration = Duration::from_secs(5);

type Rx<T> = Subscriber<ipc::Service, T, ()>;

/// Every port of a leg.
pub struct Ports {
    states: Receiver<BodyState>,
    infos: Receiver<StepInfo>,
    control: RunControl,
    neighbour_rx: Rx<NeighbourMessage>,
    neighbour_tx: Sender<NeighbourMessage>,
    command_tx: Sender<LegCommand>,
    transition_tx: Sender<Transition>,
    transition_rx: Rx<Transition>,
    weights_tx: Sender<PolicyWeights>,
    weights_rx: Rx<PolicyWeights>,
    weights_listener: Listener<ipc::Service>,
    /// Who a member waits for at a sync step, and how patiently (`bus::liveness`).
    instance: String,
    stepping: SteppingConfig,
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

/// Which queued input a leg handles next.
///
/// A step's info comes after its state: the coordinator computes it from the same state, and
/// may be quicker than this leg. In lockstep a state also comes only after the info of the state
/// acted on before it. The simulator publishes `BodyState{k+1}` once it holds `StepInfo{k}`,
/// but iceoryx2 hands a sample to its subscribers one after another: a coordinator preempted in
/// the middle of publishing `StepInfo{k}` can leave it with the simulator and not yet with this
/// leg, which then sees `BodyState{k+1}` first. Acting on it before handling `StepInfo{k}` would
/// lose the transition into k, and with it the determinism of the run (found by replaying a
/// recorded run that had diverged: `replay leg`).
#[derive(Clone, Copy, Debug, Default)]
pub struct Order {
    lockstep: bool,
    /// (episode, step) of the last state acted on, and of the last step info handled.
    acted: Option<(u64, u64)>,
    informed: Option<(u64, u64)>,
}

/// What [`Order::next`] says to do.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Next {
    Info,
    State,
    Wait,
}

impl Order {
    pub fn new(lockstep: bool) -> Order {
        Order {
            lockstep,
            ..Order::default()
        }
    }

    /// Given the (episode, step) of the first queued info and of the pending state.
    pub fn next(&self, info: Option<(u64, u64)>, state: Option<(u64, u64)>) -> Next {
        match (info, state) {
            (Some(i), Some(s)) if i >= s => {}
            // In lockstep an info waits for its state to be acted on: the simulator, preempted
            // while publishing `BodyState{k}`, can leave it with the coordinator first.
            (Some(i), _) if self.lockstep && self.acted.is_none_or(|a| i > a) => {}
            (Some(_), _) => return Next::Info,
            _ => {}
        }
        match state {
            Some(_) if self.lockstep && self.acted.is_some() && self.informed < self.acted => {
                Next::Wait
            }
            Some(_) => Next::State,
            None => Next::Wait,
        }
    }

    pub fn handled_info(&mut self, key: (u64, u64)) {
        self.informed = self.informed.max(Some(key));
    }

    pub fn acted_on(&mut self, key: (u64, u64)) {
        self.acted = Some(key);
    }

    /// In lockstep, whether the first queued info (`info`) waits for a state not acted on yet:
    /// the simulator has published that state (the coordinator had it) and is still
    /// delivering it to this leg.
    pub fn awaits_state(&self, info: Option<(u64, u64)>, state: Option<(u64, u64)>) -> bool {
        let waiting = info.is_some_and(|i| self.acted.is_none_or(|a| i > a));
        self.lockstep && state.is_none() && waiting
    }
}

/// After the run's stop, how long a leg waits at most for the state of the last step info it
/// holds (see [`Inputs::next_event`]).
const STOP_GRACE: Duration = Duration::from_secs(10);

/// Received and not yet handled, and how to wait for more.
pub struct Inputs {
    /// The run is over: what is queued is handled, then [`Event::Stop`].
    stopping: bool,
    /// When the stop was seen.
    stopped_at: Option<Instant>,
    infos: VecDeque<StepInfo>,
    state: Option<BodyState>,
    order: Order,
    wait: WaitStrategy,
    spin: Duration,
    idle_since: Instant,
    sim: Peer,
}

pub type Guard<'w, 'a> = WaitSetGuard<'w, 'a, ipc::Service>;

impl Ports {
    pub fn open(bus: &Bus, leg: Leg, config: &RunConfig) -> Result<(Ports, Inputs)> {
        let state = bus.body_state()?;
        let info = bus.step_info()?;
        let neighbour = bus.neighbour()?;
        let transition = bus.transition()?;
        let weights = bus.weights()?;
        let ports = Ports {
            states: Receiver::new(&state)?,
            infos: Receiver::new(&info)?,
            control: RunControl::open(bus, Process::Leg(leg))?,
            neighbour_rx: neighbour.subscriber()?,
            neighbour_tx: Sender::new(&neighbour)?,
            command_tx: Sender::new(&bus.leg_command()?)?,
            transition_tx: Sender::new(&transition)?,
            transition_rx: transition.subscriber()?,
            weights_tx: Sender::new(&weights)?,
            weights_rx: weights.subscriber()?,
            weights_listener: weights.listener()?,
            instance: bus.instance().to_string(),
            stepping: config.stepping.clone(),
        };
        let inputs = Inputs {
            stopping: false,
            stopped_at: None,
            infos: VecDeque::with_capacity(4 * bus::SUBSCRIBER_BUFFER),
            state: None,
            order: Order::new(config.stepping.mode == SteppingMode::Lockstep),
            wait: config.wait_of(leg.name()),
            spin: Duration::from_micros(config.stepping.spin_us),
            idle_since: Instant::now(),
            sim: Peer::new(bus.instance(), "sim-server", &config.stepping),
        };
        Ok((ports, inputs))
    }

    /// Attaches the control and weights listeners to the leg's one WaitSet (what wakes it
    /// each step is attached by [`Ports::attach_step`]). Weights wake a leader or a member of
    /// another group too, once per sync step: a wait that does not want them looks and waits on.
    pub fn attach<'w, 'a>(
        &'a self,
        waitset: &'w WaitSet<ipc::Service>,
    ) -> Result<[Option<Guard<'w, 'a>>; 2]> {
        Ok([
            self.control.attach(waitset)?,
            Some(waitset.attach_notification(&self.weights_listener)?),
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
        let rx = if relaying {
            self.infos.attach(main)?
        } else {
            self.states.attach(main)?
        };
        rx.ok_or_else(|| anyhow!("the topic that wakes a leg has no event service"))
    }

    /// Empties every listener attached to the WaitSet (one left full would wake every wait).
    fn drain_all(&self) {
        self.states.drain();
        self.infos.drain();
        self.control.drain();
        drain(&self.weights_listener);
    }

    /// The readiness barrier: `false` when the run was stopped before it started.
    pub fn await_start(
        &self,
        waitset: &WaitSet<ipc::Service>,
        inputs: &mut Inputs,
    ) -> Result<bool> {
        let started = self.control.await_start(waitset, || self.drain_all())?;
        inputs.idle_since = Instant::now();
        Ok(started)
    }

    /// Sends what a step gave: the neighbour message before the command.
    pub fn send(&self, out: &LegOutput, task: &LegTask) -> Result<()> {
        if let Some(mut m) = out.message {
            m.stamp.sent = Monotonic::now();
            self.neighbour_tx.send(m)?;
        }
        if let Some(mut c) = out.command {
            c.stamp.sent = Monotonic::now();
            self.command_tx.send(c)?;
        }
        if let Some(mut t) = out.transition {
            t.stamp.sent = Monotonic::now();
            self.transition_tx.send(t)?;
        }
        if out.weights
            && let Some(w) = task.weights()
        {
            let mut w = *w;
            w.stamp.sent = Monotonic::now();
            self.weights_tx.send(w)?;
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

    /// A member at a sync step: waits until it holds version `version` of `group`, as long as
    /// its leader (`leader`) runs; a leader that cannot be seen gets twice
    /// `stepping.hang_timeout_s`. False when the run stopped meanwhile (on the robot a state
    /// can come after the run's last step: its leader, stopped, never sends its weights).
    pub fn await_weights(
        &self,
        waitset: &WaitSet<ipc::Service>,
        group: u8,
        leader: Leg,
        version: u64,
        task: &mut LegTask,
    ) -> Result<bool> {
        let mut newest = None;
        let mut held = false;
        let peer = Peer::new(
            &self.instance,
            &format!("leg-agent {leader}"),
            &self.stepping,
        );
        let start = Instant::now();
        loop {
            let wake = wait_until(
                waitset,
                WaitStrategy::Block,
                Duration::ZERO,
                Duration::from_secs(1),
                || {
                    while let Some(w) = self
                        .weights_rx
                        .receive()
                        .map_err(|e| anyhow!("receiving weights: {e:?}"))?
                    {
                        if w.group == group {
                            newest = newest.max(Some(w.valid_from));
                            held |= w.valid_from == version;
                            task.offer_weights(&w);
                        }
                    }
                    Ok::<_, anyhow::Error>(held)
                },
                || self.drain_all(),
            )?;
            if wake == Wake::Ready {
                return Ok(true);
            }
            if wake == Wake::Terminate || self.control.stopped()? {
                return Ok(false);
            }
            if let Some(why) = peer.gone(start.elapsed()) {
                let seen = newest.map_or("none".into(), |v: u64| v.to_string());
                bail!(
                    "no weights of group {group} for step {version}: {why} (newest seen in this \
                     wait: {seen})"
                );
            }
        }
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
            while let Some(s) = ports.infos.receive()? {
                latencies
                    .info_to_leg
                    .record(Monotonic::now().since(s.stamp.sent));
                infos.push_back(s);
            }
            Ok(())
        };
        take_infos(&mut self.infos)?;
        let mut fresh = false;
        while let Some(s) = ports.states.receive()? {
            latencies
                .state_to_leg
                .record(Monotonic::now().since(s.stamp.sent));
            // In real time states can pile up behind a slow leg: act on the freshest.
            self.state = Some(s);
            fresh = true;
        }
        if fresh {
            take_infos(&mut self.infos)?;
        }
        Ok(self.next() != Next::Wait)
    }

    fn next(&self) -> Next {
        let info = self.infos.front().map(|i| (i.episode, i.stamp.step));
        let state = self.state.map(|s| (s.episode, s.stamp.step));
        self.order.next(info, state)
    }

    /// After the stop, in lockstep: whether the state of the last step info this leg holds is
    /// still on its way. The coordinator stops the run right after its last state, which the
    /// simulator may not have delivered to every leg yet; acting on it first keeps a leader's
    /// last update, and with it the checkpoint, the same from run to run. Waited for while the
    /// simulator runs, at most [`STOP_GRACE`].
    fn last_state_due(&mut self, ports: &Ports, latencies: &mut Latencies) -> Result<bool> {
        let pending = |inputs: &Inputs| {
            let info = inputs.infos.front().map(|i| (i.episode, i.stamp.step));
            let state = inputs.state.map(|s| (s.episode, s.stamp.step));
            inputs.order.awaits_state(info, state)
        };
        if !pending(self) {
            return Ok(false);
        }
        let since = *self.stopped_at.get_or_insert_with(Instant::now);
        if since.elapsed() < STOP_GRACE && self.sim.gone(since.elapsed()).is_none() {
            return Ok(true);
        }
        // The simulator is gone (or slow past the grace): what it published is queued by now.
        self.poll(ports, latencies)?;
        Ok(self.next() != Next::Wait)
    }

    /// The next event: queued inputs first, in [`Order`], else a wait.
    pub fn next_event(
        &mut self,
        ports: &Ports,
        waitset: &WaitSet<ipc::Service>,
        latencies: &mut Latencies,
    ) -> Result<Event> {
        loop {
            match self.next() {
                Next::Info => {
                    let info = self.infos.pop_front().expect("front");
                    self.order.handled_info((info.episode, info.stamp.step));
                    return Ok(Event::Info(info));
                }
                Next::State => {
                    let state = self.state.take().expect("a state");
                    self.order.acted_on((state.episode, state.stamp.step));
                    return Ok(Event::State(state));
                }
                Next::Wait => {}
            }
            if self.stopping && !self.last_state_due(ports, latencies)? {
                return Ok(Event::Stop);
            }
            let wake = wait_until(
                waitset,
                self.wait,
                self.spin,
                Duration::from_millis(100),
                || self.poll(ports, latencies),
                || ports.drain_all(),
            )?;
            if wake == Wake::Terminate || ports.control.stopped()? {
                // The last episode's final step info may still be queued: handle it first.
                self.stopping = true;
                self.poll(ports, latencies)?;
                continue;
            }
            match wake {
                Wake::Timeout if self.idle_since.elapsed() > IDLE_LIMIT => {
                    if let Some(why) = self.sim.gone(self.idle_since.elapsed()) {
                        bail!("{why}");
                    }
                }
                Wake::Timeout => {}
                _ => self.idle_since = Instant::now(),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn in_lockstep_a_state_waits_for_the_info_of_the_state_before() {
        let mut o = Order::new(true);
        assert_eq!(o.next(None, Some((0, 0))), Next::State);
        o.acted_on((0, 0));
        // The info of step 0 comes after its state, even when it is received first.
        assert_eq!(o.next(Some((0, 0)), None), Next::Info);
        // State 1 delivered before info 0 reached this leg: wait for it.
        assert_eq!(o.next(None, Some((0, 1))), Next::Wait);
        assert_eq!(o.next(Some((0, 0)), Some((0, 1))), Next::Info);
        o.handled_info((0, 0));
        assert_eq!(o.next(None, Some((0, 1))), Next::State);
        o.acted_on((0, 1));
        // Its info may come first: the state still goes first.
        assert_eq!(o.next(Some((0, 2)), Some((0, 2))), Next::Wait);
        o.handled_info((0, 1));
        assert_eq!(o.next(Some((0, 2)), Some((0, 2))), Next::State);
        // Info 2 delivered before state 2 reached this leg: it waits for the state.
        assert_eq!(o.next(Some((0, 2)), None), Next::Wait);
        // A new episode's first state after the last one's final info.
        assert_eq!(o.next(None, Some((1, 0))), Next::State);
        assert_eq!(o.next(None, None), Next::Wait);
    }

    /// After the stop, a leg still acts on the state of the last info it holds (the run's
    /// last state, on its way from the simulator), and on nothing else.
    #[test]
    fn after_the_stop_only_the_state_of_a_held_info_is_awaited() {
        let mut o = Order::new(true);
        o.acted_on((0, 6));
        o.handled_info((0, 6));
        // The coordinator's info of step 7 came before the simulator delivered state 7.
        assert!(o.awaits_state(Some((0, 7)), None));
        assert!(
            !o.awaits_state(Some((0, 7)), Some((0, 7))),
            "the state is here"
        );
        assert!(!o.awaits_state(None, None), "nothing held: stop");
        o.acted_on((0, 7));
        assert!(
            !o.awaits_state(Some((0, 7)), None),
            "acted on: the info goes next"
        );
        assert!(
            !Order::new(false).awaits_state(Some((0, 7)), None),
            "real time waits for none"
        );
    }

    #[test]
    fn in_real_time_the_freshest_state_does_not_wait() {
        let mut o = Order::new(false);
        o.acted_on((0, 4));
        assert_eq!(o.next(None, Some((0, 6))), Next::State);
        assert_eq!(o.next(Some((0, 4)), Some((0, 6))), Next::Info);
    }
}
