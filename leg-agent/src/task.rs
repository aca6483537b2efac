//! A leg's control step (its [`Step`]), free of I/O and of clocks, so that it can be driven
//! from recorded messages in a test. The process (`main.rs`) is an event loop around it that
//! receives, waits, sends, and does what the step asks of the disk and of the learner: before a
//! policy switch it prepares the new controller from the old one's hand-on ([`Await::Switch`],
//! [`LegTask::prepare`]); at a weight-sync step a leader takes its learner's actor, caught up
//! ([`Await::Snapshot`], [`LegTask::take_snapshot`]) and a member waits for it
//! ([`Await::Weights`]); after an episode's end a leader writes what is due
//! ([`LegOutput::persist`], [`LegTask::persist`]).
//!
//! Per step k a leg sees two inputs, in this order: the body state `BodyState{k}`, on which it
//! acts at once, and the coordinator's `StepInfo{k}` (reward of the transition into k, whether
//! the episode ends at k, and the group, phase and policy for step k+1), which completes its
//! transition. Under the centralized policy the coordinator decides and the leg relays its
//! commands from `StepInfo{k}`.

use crate::LegError;
use crate::controller::{self, Controller};
pub use crate::learned::Persist;
use crate::learned::{Learned, StateId, Told};
use crate::observation::{NeighbourInbox, Observation, observe};
use shared::clock::Monotonic;
use shared::controller_config::assignment;
use shared::delay_line::DelayLine;
use shared::latency::StepHistogram;
use shared::latency_knobs::{Delay, LegKnobs, Stream, draw};
use shared::messages::MAX_ACT;
use shared::messages::{
    BodyState, LegCommand, NEIGHBOUR_MESSAGE_LEN, NeighbourMessage, PolicyWeights, Stamp, StepEnd,
    StepInfo, Transition,
};
use shared::run_config::{ControllerKind, PolicyKind, SteppingMode};
use shared::run_dir::Switch;
use shared::velocity::Velocity;
use shared::{JOINTS_PER_LEG, Leg, RunConfig, Step};
use std::path::{Path, PathBuf};

/// One input of a leg's step.
pub enum LegInput<'a> {
    /// The state of step k and the neighbours' messages received so far.
    State {
        state: &'a BodyState,
        inbox: &'a NeighbourInbox,
    },
    /// The coordinator's word on step k.
    Info(&'a StepInfo),
}

/// What a step gives the bus (the shell stamps the send times).
#[derive(Debug, Default)]
pub struct LegOutput {
    pub command: Option<LegCommand>,
    pub message: Option<NeighbourMessage>,
    /// A member's transition, for its group's leader.
    pub transition: Option<Transition>,
    /// A leader published new weights: send [`LegTask::weights`].
    pub weights: bool,
    /// A leader's episode ended: what it writes now ([`LegTask::persist`]), before it learns
    /// again.
    pub persist: Option<Persist>,
    /// The state could not be acted on yet: what the loop provides before it steps the same
    /// state again.
    pub awaits: Option<Await>,
}

impl LegOutput {
    pub fn clear(&mut self) {
        *self = LegOutput::default();
    }
}

/// What a step on a state waits for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Await {
    /// A member must hold its group's weights of this version before it can act: offer them
    /// ([`LegTask::offer_weights`]) and step the same state again.
    Weights {
        group: u8,
        /// The group's leader, who sends them.
        leader: Leg,
        version: u64,
    },
    /// A leader at a weight-sync step must first take its learner's actor, caught up
    /// ([`LegTask::take_snapshot`]: updates may run, the learning log may be written), then
    /// step the same state again.
    Snapshot,
    /// This state begins an episode under another policy: the leg needs that policy's
    /// controller, which the loop prepares ([`LegTask::prepare`], reading what the old
    /// policy's leaders handed on) and offers ([`LegTask::offer_switch`]) before stepping the
    /// same state again.
    Switch(Switch),
}

type Result<T> = std::result::Result<T, LegError>;

/// Who decides a leg's commands.
pub enum Brain {
    Scripted(Box<dyn Controller>),
    Learned(Box<Learned>),
    /// A policy the coordinator decides (centralized): its commands are relayed.
    Relay(PolicyKind),
}

/// A leg's step on one input (the time it was received is not needed).
impl Step for LegTask {
    type Input<'a> = LegInput<'a>;
    type Output = LegOutput;
    type Error = LegError;

    fn step(&mut self, _at: Monotonic, input: &LegInput, out: &mut LegOutput) -> Result<()> {
        out.clear();
        match *input {
            LegInput::State { state, inbox } => self.on_state(state, inbox, out),
            LegInput::Info(info) => self.on_info(info, out),
        }
    }
}

pub struct LegTask {
    leg: Leg,
    config: RunConfig,
    brain: Brain,
    lockstep: bool,
    run_dir: Option<PathBuf>,
    /// The episode being acted in.
    episode: Option<u64>,
    /// This leg's group and phase for the next step, as the coordinator last said.
    group: u8,
    phase: f32,
    /// The body velocity commanded at the next step, as the coordinator last said.
    velocity: Velocity,
    /// The policy of the next episode, as the coordinator last said (DDPG runs).
    next_policy: Option<PolicyKind>,
    /// States acted on in this run (the weight-sync schedule; it goes on across switches).
    acted: u64,
    /// Relay: the step acted on and whether its foot was down.
    relayed: Option<(u64, u64, bool)>,
    /// This leg's latency knobs, and what they made of its steps.
    knobs: LegKnobs,
    delayed: DelayedStates,
    /// Under a rate divider: the command, message and action repeated until the next decision.
    held: Option<Held>,
    /// `controller.observe = "robot"`: the state as the robot measures it.
    senses: Option<robot::estimate::Senses>,
    pub counts: LegCounts,
}

/// What a leg counts of its own steps (for its `latency.json` report).
#[derive(Clone, Debug, Default)]
pub struct LegCounts {
    pub observation_age_steps: StepHistogram,
    pub decisions: u64,
    pub steps: u64,
}

#[derive(Clone, Copy, Debug)]
struct Held {
    episode: u64,
    command: [f32; JOINTS_PER_LEG],
    message: [f32; NEIGHBOUR_MESSAGE_LEN],
    action: [f32; MAX_ACT],
}

/// The body states on their way to a leg under an observation delay: at step k it sees the
/// newest state due by k (the state of step j is due at j + d).
struct DelayedStates {
    line: DelayLine<BodyState>,
    seen: Option<BodyState>,
}

impl DelayedStates {
    fn new(knobs: &LegKnobs, control_dt: f64) -> DelayedStates {
        let capacity = knobs.observation_delay.max_steps(control_dt) as usize + 2;
        DelayedStates {
            line: DelayLine::new(capacity),
            seen: None,
        }
    }

    /// The state the leg sees when `state` arrives, `delay` steps being its own delay.
    fn see(&mut self, state: &BodyState, delay: u64) -> &BodyState {
        let step = state.stamp.step;
        if step == 0 {
            // A new episode: nothing of the last one is seen.
            self.line.clear();
            self.seen = None;
        }
        self.line.push(step, step + delay, *state);
        if let Some(due) = self.line.take_due(step) {
            self.seen = Some(due.value);
        }
        // Before the first delayed state is due, the episode's first state is seen.
        self.seen.get_or_insert(*state)
    }
}

fn brain_for(
    leg: Leg,
    config: &RunConfig,
    policy: PolicyKind,
    episode: u64,
    acted: u64,
    run_dir: Option<&Path>,
    carry: Option<(&Path, PolicyKind)>,
) -> Result<Brain> {
    if !policy.legs_decide() {
        return Ok(Brain::Relay(policy));
    }
    let learned = Learned::new(leg, config, policy, episode, acted, run_dir, carry)?;
    Ok(Brain::Learned(Box::new(learned)))
}

impl LegTask {
    pub fn new(leg: Leg, config: &RunConfig, run_dir: Option<&Path>) -> Result<LegTask> {
        let brain = match controller::build(&config.controller, config.sim.actuation, leg) {
            Some(scripted) => Brain::Scripted(scripted),
            None => {
                let policy = config.controller.policy;
                brain_for(leg, config, policy, config.first_episode, 0, run_dir, None)?
            }
        };
        let (group, phase) = assignment(&config.controller);
        let learned = config.controller.kind == ControllerKind::Ddpg;
        Ok(LegTask {
            leg,
            config: config.clone(),
            brain,
            lockstep: config.stepping.mode == SteppingMode::Lockstep,
            run_dir: run_dir.map(Path::to_path_buf),
            episode: None,
            group: group[leg.index()],
            phase: phase[leg.index()],
            velocity: [0.0; 3],
            next_policy: learned.then_some(config.controller.policy),
            acted: 0,
            relayed: None,
            knobs: config.latency.leg(leg),
            delayed: DelayedStates::new(&config.latency.leg(leg), config.control_dt()),
            held: None,
            senses: robot::estimate::Senses::for_run(config)?,
            counts: LegCounts::default(),
        })
    }

    /// The policy the leg acts under (DDPG runs).
    pub fn policy(&self) -> Option<PolicyKind> {
        match &self.brain {
            Brain::Scripted(_) => None,
            Brain::Learned(l) => Some(l.policy()),
            Brain::Relay(policy) => Some(*policy),
        }
    }

    /// Whether the leg relays the coordinator's commands (a policy the coordinator decides).
    pub fn relays(&self) -> bool {
        matches!(self.brain, Brain::Relay(_))
    }

    /// The switch the first state of `episode` waits for: the coordinator named another
    /// policy for it.
    fn switch_at(&self, episode: u64) -> Option<Switch> {
        let (to, from) = (self.next_policy?, self.policy()?);
        (to != from).then_some(Switch { episode, from, to })
    }

    /// The controller of `switch`'s new policy, this leg's share of it: a new group's leader
    /// starts from the networks the old group of its leg handed on (read from the run's
    /// switch directory, waiting for them to be complete). The loop's I/O, between steps.
    pub fn prepare(&self, switch: &Switch) -> Result<Brain> {
        let run_dir = self.run_dir.as_deref();
        let dir = run_dir.map(|d| shared::run_dir::switch_dir(d, switch.episode));
        let carry = dir.as_deref().map(|d| (d, switch.from));
        brain_for(
            self.leg,
            &self.config,
            switch.to,
            switch.episode,
            self.acted,
            run_dir,
            carry,
        )
    }

    /// The controller [`LegTask::prepare`] made for `switch` takes over.
    pub fn offer_switch(&mut self, switch: &Switch, brain: Brain) {
        self.brain = brain;
        tracing::info!(
            leg = %self.leg,
            from = %switch.from,
            to = %switch.to,
            episode = switch.episode,
            "policy switched"
        );
    }

    fn begin_episode(&mut self, episode: u64) {
        if let Brain::Scripted(c) = &mut self.brain {
            c.reset();
        }
        self.episode = Some(episode);
    }

    /// What the step on `state` must wait for, if anything (the episode begun where nothing
    /// is).
    fn awaited(&mut self, state: &BodyState) -> Option<Await> {
        if self.episode != Some(state.episode) {
            if let Some(switch) = self.switch_at(state.episode) {
                return Some(Await::Switch(switch));
            }
            self.begin_episode(state.episode);
        }
        let Brain::Learned(l) = &self.brain else {
            return None;
        };
        if l.awaits_snapshot(self.acted) {
            return Some(Await::Snapshot);
        }
        let (group, version) = l.awaits_weights(self.acted, self.lockstep)?;
        Some(Await::Weights {
            group,
            leader: l.leader(),
            version,
        })
    }

    fn on_state(
        &mut self,
        state: &BodyState,
        inbox: &NeighbourInbox,
        out: &mut LegOutput,
    ) -> Result<()> {
        if let Some(awaited) = self.awaited(state) {
            out.awaits = Some(awaited);
            return Ok(());
        }
        let (episode, step) = (state.episode, state.stamp.step);
        let obs = self.observation(state, inbox);
        self.counts.steps += 1;
        let held = self.held_at(episode, step);
        let mut command = held.map_or([0.0; JOINTS_PER_LEG], |h| h.command);
        let mut message = held.map_or([0.0; NEIGHBOUR_MESSAGE_LEN], |h| h.message);
        let mut action = held.map_or([0.0; MAX_ACT], |h| h.action);
        if held.is_none() {
            self.counts.decisions += 1;
        }
        match &mut self.brain {
            Brain::Scripted(c) => {
                if held.is_none() {
                    c.act(&obs, &mut command, &mut message);
                }
            }
            Brain::Learned(l) => {
                let id = StateId::of(state);
                let repeat = held.map(|h| h.action);
                let published;
                (action, published) = l.act(&obs, id, self.acted, &mut command, repeat)?;
                message = [action[0], action[1], action[2], contact(obs.foot_contact)];
                out.weights = published;
            }
            Brain::Relay(_) => {
                self.relayed = Some((episode, step, obs.foot_contact));
                self.acted += 1;
                return Ok(());
            }
        }
        self.acted += 1;
        if self.knobs.rate_divider > 1 {
            self.held = Some(Held {
                episode,
                command,
                message,
                action,
            });
        }
        self.emit(episode, step, command, message, out);
        Ok(())
    }

    /// What the leg sees of `state` (through its observation delay) and of its neighbours.
    fn observation(&mut self, state: &BodyState, inbox: &NeighbourInbox) -> Observation {
        let delayed = self.see(state);
        let mut seen = *delayed.as_ref().unwrap_or(state);
        if let Some(senses) = &mut self.senses {
            senses.measure(&mut seen);
        }
        let now = (state.episode, state.stamp.step);
        observe(
            self.leg,
            &seen,
            now,
            self.group,
            self.phase,
            self.velocity,
            inbox,
        )
    }

    /// The decision to repeat at `step`: under a rate divider n the leg decides at steps 0, n,
    /// 2n, … of an episode and repeats its last decision in between.
    fn held_at(&self, episode: u64, step: u64) -> Option<Held> {
        self.held.filter(|h| {
            h.episode == episode && !step.is_multiple_of(u64::from(self.knobs.rate_divider))
        })
    }

    /// The older body state the leg acts on when `state` arrives under an observation delay
    /// (none: it acts on `state`).
    fn see(&mut self, state: &BodyState) -> Option<BodyState> {
        let delay = self.knobs.observation_delay;
        if delay == Delay::None {
            self.counts.observation_age_steps.record(0);
            return None;
        }
        let u = if delay.is_random() {
            let leg = self.leg.index();
            draw(
                self.config.seed,
                Stream::ObservationDelay,
                leg,
                0,
                state.episode,
                state.stamp.step,
            )
        } else {
            0.0
        };
        let d = u64::from(delay.steps(u, self.config.control_dt()));
        let step = state.stamp.step;
        let seen = *self.delayed.see(state, d);
        self.counts
            .observation_age_steps
            .record(step - seen.stamp.step);
        Some(seen)
    }

    fn emit(
        &self,
        episode: u64,
        step: u64,
        command: [f32; JOINTS_PER_LEG],
        values: [f32; NEIGHBOUR_MESSAGE_LEN],
        out: &mut LegOutput,
    ) {
        let stamp = Stamp::unsent(step);
        let leg = self.leg.index() as u8;
        out.message = Some(NeighbourMessage {
            stamp,
            episode,
            leg,
            values,
        });
        out.command = Some(LegCommand {
            stamp,
            episode,
            leg,
            command,
        });
    }

    fn on_info(&mut self, info: &StepInfo, out: &mut LegOutput) -> Result<()> {
        let end = StepEnd::try_from(info.end)?;
        if self.next_policy.is_some() {
            self.next_policy = Some(PolicyKind::try_from(info.next_policy)?);
        }
        self.group = info.group[self.leg.index()];
        self.phase = info.phase[self.leg.index()];
        self.velocity = info.velocity;
        match &mut self.brain {
            Brain::Scripted(_) => {}
            Brain::Learned(l) => {
                let Told {
                    transition,
                    persist,
                } = l.on_step_info(info, end);
                out.transition = transition;
                out.persist = persist;
            }
            Brain::Relay(_) => {
                let acted = self.relayed.take();
                if let Some((episode, step, foot)) = acted
                    && (episode, step) == (info.episode, info.stamp.step)
                {
                    // The coordinator's controller decides; this leg relays its commands
                    // (zero at the episode's last step, which the simulator does not apply).
                    let c = info.command[self.leg.index()];
                    self.emit(episode, step, c, [c[0], c[1], c[2], contact(foot)], out);
                }
            }
        }
        Ok(())
    }

    /// A leader's snapshot for its weight-sync step ([`Await::Snapshot`]).
    pub fn take_snapshot(&mut self) -> Result<()> {
        match &mut self.brain {
            Brain::Learned(l) => l.take_snapshot(self.acted),
            _ => Ok(()),
        }
    }

    /// A member in lockstep keeps what its leader published (in real time it takes the newest).
    pub fn offer_weights(&mut self, w: &PolicyWeights) {
        if let Brain::Learned(l) = &mut self.brain {
            l.offer_weights(w, self.acted);
        }
    }

    /// A leader takes a member's transition into its group's pool.
    pub fn offer_transition(&mut self, t: &Transition) {
        if let Brain::Learned(l) = &mut self.brain {
            l.offer_transition(t);
        }
    }

    /// After the command of the state numbered `seq` is out: a leader learns.
    pub fn learn(&mut self, seq: u64) -> Result<()> {
        match &mut self.brain {
            Brain::Learned(l) => l.learn(seq, self.lockstep),
            _ => Ok(()),
        }
    }

    /// The weights a leader published last (see [`LegOutput::weights`]).
    pub fn weights(&self) -> Option<&PolicyWeights> {
        match &self.brain {
            Brain::Learned(l) => Some(l.weights()),
            _ => None,
        }
    }

    /// After a step that ended an episode ([`LegOutput::persist`]): a leader writes the
    /// greedy evaluation's snapshot and the switch's hand-on that are due, and its checkpoint
    /// when one is due. The loop's I/O, between steps.
    pub fn persist(&mut self, persist: &Persist) -> Result<()> {
        match &mut self.brain {
            Brain::Learned(l) => l.persist(persist),
            _ => Ok(()),
        }
    }

    /// The run is over: a leader writes its checkpoint.
    pub fn finish(&mut self) -> Result<()> {
        match &mut self.brain {
            Brain::Learned(l) => l.save(),
            _ => Ok(()),
        }
    }

    /// A leader with a learner thread: how long acting waited for it to catch up.
    pub fn learner_waits(&self) -> Option<shared::latency::LatencySummary> {
        match &self.brain {
            Brain::Learned(l) => l.learner_waits(),
            _ => None,
        }
    }

    /// Whether this leg leads its group, and the weights it acts with (DDPG runs).
    pub fn acting_weights(&mut self) -> Option<(bool, Vec<f32>)> {
        match &mut self.brain {
            Brain::Learned(l) => Some((l.is_leader(), l.parameters())),
            Brain::Relay(_) => Some((false, Vec::new())),
            Brain::Scripted(_) => None,
        }
    }
}

fn contact(down: bool) -> f32 {
    f32::from(u8::from(down))
}

#[cfg(test)]
mod tests {
    //! Legs driven by hand-made messages, as the bus would deliver them, with no IPC: the
    //! leader's weights and the members' transitions are passed between tasks by the test.
    use super::*;
    use shared::messages::MAX_PARAMS;
    use shared::run_config::LearnerMode;

    fn ddpg_config(policy: PolicyKind) -> RunConfig {
        let mut c = RunConfig::default();
        c.controller.kind = ControllerKind::Ddpg;
        c.controller.policy = policy;
        c.controller.learner = LearnerMode::Inline;
        c.controller.sync_every = 2;
        c.controller.ddpg.warmup_steps = 0;
        c.controller.ddpg.batch_size = 4;
        c
    }

    fn state(episode: u64, step: u64, seq: u64) -> BodyState {
        let mut s = BodyState {
            stamp: Stamp::unsent(step),
            seq,
            episode,
            torso_position: [0.0, 0.0, 0.05 + 0.001 * step as f32],
            ..BodyState::default()
        };
        for (i, a) in s.joint_angle.iter_mut().enumerate() {
            *a = 0.01 * (i as f32 + step as f32);
        }
        s
    }

    fn info(episode: u64, step: u64, reward: f32, end: StepEnd, next: PolicyKind) -> StepInfo {
        StepInfo {
            stamp: Stamp::unsent(step),
            episode,
            reward: [reward; shared::LEG_COUNT],
            end: end.code(),
            policy: PolicyKind::SingleLeg.code(),
            next_policy: next.code(),
            ..StepInfo::default()
        }
    }

    /// Steps `task` on `state` as the process does (a switch's controller prepared first);
    /// given `weights`, it must wait for them, and takes them.
    fn act(task: &mut LegTask, state: &BodyState, weights: Option<&PolicyWeights>) -> LegOutput {
        let inbox = NeighbourInbox::new(task.leg, &task.knobs, 1, 0.02);
        let input = LegInput::State {
            state,
            inbox: &inbox,
        };
        let mut out = LegOutput::default();
        let at = Monotonic::ZERO;
        task.step(at, &input, &mut out).unwrap();
        if let Some(Await::Switch(switch)) = out.awaits {
            let brain = task.prepare(&switch).unwrap();
            task.offer_switch(&switch, brain);
            task.step(at, &input, &mut out).unwrap();
        }
        if out.awaits == Some(Await::Snapshot) {
            task.take_snapshot().unwrap();
            task.step(at, &input, &mut out).unwrap();
        }
        match (out.awaits, weights) {
            (Some(Await::Weights { version, .. }), Some(w)) => {
                assert_eq!(w.valid_from, version);
                task.offer_weights(w);
                task.step(at, &input, &mut out).unwrap();
                assert_eq!(out.awaits, None);
            }
            (Some(Await::Weights { .. }), None) => panic!("a member waits for weights"),
            (awaits, Some(_)) => panic!("the member took no weights: {awaits:?}"),
            (_, None) => {}
        }
        out
    }

    /// Tells `task` the coordinator's word on a step, and writes what that makes due, as the
    /// process does.
    fn tell(task: &mut LegTask, info: &StepInfo) -> LegOutput {
        let mut out = LegOutput::default();
        task.step(Monotonic::ZERO, &LegInput::Info(info), &mut out)
            .unwrap();
        if let Some(persist) = &out.persist {
            task.persist(persist).unwrap();
        }
        out
    }

    #[test]
    fn a_scripted_leg_commands_its_three_joints_and_tells_its_neighbours() {
        let mut task = LegTask::new(Leg::R2, &RunConfig::default(), None).unwrap();
        let out = act(&mut task, &state(0, 0, 0), None);
        let c = out.command.expect("a command");
        assert_eq!(
            (c.leg, c.episode, c.stamp.step),
            (Leg::R2.index() as u8, 0, 0)
        );
        assert_eq!(out.message.expect("a message").leg, Leg::R2.index() as u8);
        assert!(out.transition.is_none() && !out.weights);
    }

    fn with_latency(mut config: RunConfig, latency: &str) -> RunConfig {
        let text = format!("{}\n{latency}", config.to_toml());
        config = shared::config::parse_toml(&text, Path::new("t.toml")).unwrap();
        config.validate().unwrap();
        config
    }

    #[test]
    fn under_an_observation_delay_a_leg_acts_on_the_state_of_k_minus_d() {
        let late = with_latency(
            RunConfig::default(),
            "[latency.L3]\nobservation_delay_steps = 2\n",
        );
        let mut delayed = LegTask::new(Leg::L3, &late, None).unwrap();
        let mut seen = Vec::new();
        for episode in 0..2 {
            for step in 0..5 {
                let s = state(episode, step, step);
                seen.push(delayed.see(&s).map(|s| (s.episode, s.stamp.step)));
                let out = act(&mut delayed, &s, None);
                assert_eq!(out.command.unwrap().stamp.step, step, "it answers step k");
            }
        }
        // The first state until the delay has passed, then k − 2; a new episode starts over.
        let expected: Vec<_> = (0..2)
            .flat_map(|e| [0, 0, 0, 1, 2].map(|s| Some((e, s))))
            .collect();
        assert_eq!(seen, expected);
        let ages = delayed.counts.observation_age_steps.summary();
        assert_eq!((ages.count, ages.max), (20, 2));
        let mut on_time = LegTask::new(Leg::L3, &RunConfig::default(), None).unwrap();
        assert_eq!(
            on_time.see(&state(0, 3, 3)),
            None,
            "no delay: the state itself"
        );
    }

    #[test]
    fn a_rate_divider_of_n_changes_the_command_only_every_n_steps() {
        let config = with_latency(
            ddpg_config(PolicyKind::Independent),
            "[latency.R1]\nrate_divider = 3\n",
        );
        let mut task = LegTask::new(Leg::R1, &config, None).unwrap();
        let mut commands = Vec::new();
        for step in 0..9 {
            let out = act(&mut task, &state(0, step, step), None);
            commands.push(out.command.unwrap().command);
            tell(
                &mut task,
                &info(0, step, 0.1, StepEnd::Running, PolicyKind::Independent),
            );
        }
        for (step, c) in commands.iter().enumerate() {
            let decided = commands[step - step % 3];
            assert_eq!(*c, decided, "step {step} repeats step {}", step - step % 3);
        }
        assert_ne!(commands[0], commands[3]);
        assert_eq!((task.counts.decisions, task.counts.steps), (3, 9));
    }

    #[test]
    fn a_member_acts_with_exactly_its_leaders_weights_and_sends_rewarded_transitions() {
        let config = ddpg_config(PolicyKind::SingleLeg);
        let mut leader = LegTask::new(Leg::L1, &config, None).unwrap();
        let mut member = LegTask::new(Leg::L2, &config, None).unwrap();
        let mut published = Box::new(PolicyWeights {
            stamp: Stamp::default(),
            valid_from: 0,
            group: 0,
            len: 0,
            values: [0.0; MAX_PARAMS],
        });
        for step in 0..4 {
            let s = state(0, step, step);
            let lead = act(&mut leader, &s, None);
            // Weights go out at steps 0 and 2 (sync_every = 2), valid from that step.
            assert_eq!(lead.weights, step % 2 == 0, "step {step}");
            if lead.weights {
                *published = *leader.weights().unwrap();
                assert_eq!(published.valid_from, step);
            }
            // The member waits for the weights at the steps they go out, and only then.
            let out = act(&mut member, &s, lead.weights.then_some(&*published));
            assert!(out.command.is_some());
            let (_, lw) = leader.acting_weights().unwrap();
            let (is_leader, mw) = member.acting_weights().unwrap();
            assert!(!is_leader);
            assert_eq!(
                lw, mw,
                "step {step}: the group acts with one set of weights"
            );

            let out = tell(
                &mut member,
                &info(0, step, 0.25, StepEnd::Running, PolicyKind::SingleLeg),
            );
            match out.transition {
                None => assert_eq!(step, 0, "step 0 ends no transition"),
                Some(t) => {
                    assert_eq!((t.stamp.step, t.seq, t.reward), (step, step, 0.25));
                    assert_eq!(t.leg, Leg::L2.index() as u8);
                    assert_eq!(t.terminal, 0);
                    leader.offer_transition(&t);
                }
            }
            tell(
                &mut leader,
                &info(0, step, 0.25, StepEnd::Running, PolicyKind::SingleLeg),
            );
            leader.learn(step).unwrap();
        }
    }

    #[test]
    fn an_episode_end_is_terminal_when_the_torso_tipped_and_no_transition_crosses_it() {
        let config = ddpg_config(PolicyKind::Independent);
        let mut leg = LegTask::new(Leg::R1, &config, None).unwrap();
        act(&mut leg, &state(0, 0, 0), None);
        tell(
            &mut leg,
            &info(0, 0, 0.0, StepEnd::Running, PolicyKind::Independent),
        );
        act(&mut leg, &state(0, 1, 1), None);
        // R1 leads its own group: it keeps its transitions instead of sending them.
        let out = tell(
            &mut leg,
            &info(0, 1, -1.0, StepEnd::Terminal, PolicyKind::Independent),
        );
        assert!(out.transition.is_none());
        // The first step of the next episode ends no transition either.
        act(&mut leg, &state(1, 0, 2), None);
        let out = tell(
            &mut leg,
            &info(1, 0, 0.0, StepEnd::Running, PolicyKind::Independent),
        );
        assert!(out.transition.is_none());
        assert_eq!(leg.policy(), Some(PolicyKind::Independent));
    }

    #[test]
    fn a_switch_announced_at_the_last_step_takes_effect_at_the_next_episode() {
        let run = tempfile::tempdir().unwrap();
        let mut config = ddpg_config(PolicyKind::SingleLeg);
        // No exploration noise: the actions are the actor's own.
        config.controller.ddpg.noise = shared::ddpg_config::NoiseConfig::Gaussian { sigma: 0.0 };
        let mut leg = LegTask::new(Leg::L1, &config, Some(run.path())).unwrap();
        act(&mut leg, &state(0, 0, 0), None);
        tell(
            &mut leg,
            &info(0, 0, 0.0, StepEnd::Running, PolicyKind::SingleLeg),
        );
        let before = act(&mut leg, &state(0, 1, 1), None)
            .command
            .unwrap()
            .command;
        assert_eq!(leg.policy(), Some(PolicyKind::SingleLeg));
        // The step that ends the episode writes nothing: it says what is due.
        let last = info(0, 1, 0.5, StepEnd::TimeUp, PolicyKind::Tripod);
        let mut out = LegOutput::default();
        leg.step(Monotonic::ZERO, &LegInput::Info(&last), &mut out)
            .unwrap();
        let handed = run.path().join("switches/episode-1/group-0");
        assert!(!handed.exists());
        let persist = out.persist.expect("a leader writes at an episode's end");
        assert_eq!(
            persist,
            Persist {
                episode: 0,
                snapshot: 0,
                hand_on: true
            }
        );
        leg.persist(&persist).unwrap();
        // The old leader handed its networks on for the next policy's leaders.
        assert!(handed.join("complete").is_file());
        assert_eq!(
            leg.policy(),
            Some(PolicyKind::SingleLeg),
            "not before the boundary"
        );
        // The next episode's first state, with the same joints and torso as the last one: the
        // step asks for the new policy's controller, which the loop prepares.
        let mut first = state(0, 1, 2);
        (first.episode, first.stamp.step) = (1, 0);
        let inbox = NeighbourInbox::new(Leg::L1, &leg.knobs, 1, 0.02);
        let input = LegInput::State {
            state: &first,
            inbox: &inbox,
        };
        leg.step(Monotonic::ZERO, &input, &mut out).unwrap();
        assert_eq!(
            out.awaits,
            Some(Await::Switch(Switch {
                episode: 1,
                from: PolicyKind::SingleLeg,
                to: PolicyKind::Tripod
            }))
        );
        assert!(out.command.is_none(), "no command before the switch");
        let after = act(&mut leg, &first, None).command.unwrap().command;
        assert_eq!(leg.policy(), Some(PolicyKind::Tripod));
        // The tripod controller starts from the single-leg one: femur and tibia act as before,
        // and the coxa, a new action, starts at zero (the standing pose's target).
        assert_eq!(after[1..], before[1..]);
        assert_eq!(after[0], shared::policy_io::STANDING[0]);
        assert!(run.path().join("learning-0.csv").is_file());
    }
}
