//! A leg's DDPG controller, and how the legs of a group share one (no I/O in its steps: the
//! process's event loop carries transitions and weights between the legs, and calls
//! [`Learned::persist`] for what an episode's end writes).
//!
//! Sharing: the legs of a group act with the same actor weights and learn from their pooled
//! experience. The group's *leader* (its first leg in L1…R3 order) owns the [`Learner`]; every
//! other leg sends it each transition. After publishing its own command the leader stores the
//! group's transitions and runs its updates, so learning overlaps the physics step. Every
//! `sync_every` control steps the leader publishes its actor, and each member acts with exactly
//! that version from that step on: all legs of a group hold identical weights.
//!
//! A transition (features and action of step k−1, reward, features of step k) is complete when
//! the coordinator's `StepInfo{k}` brings the reward. Determinism in lockstep: a member handles
//! `StepInfo{k}` before `BodyState{k+1}`, and sends its command of step k+1 after it, so before
//! the simulator can publish `BodyState{k+2}`. When the leader learns at the state with
//! sequence number `s` every transition ending at a state numbered `s − 2` or earlier is in,
//! and it stores exactly those, sorted by (sequence, leg): the replay buffer's contents and the
//! updates do not depend on timing.

use crate::LegError;
use crate::observation::Observation;
use learning::{Explorer, PlainActor};
use learning::{Learner, LearnerThread};
use shared::latency::LatencySummary;
use shared::messages::{MAX_ACT, MAX_OBS, MAX_PARAMS, PolicyWeights, Stamp, StepInfo, Transition};
use shared::policy_io::{LowPass, Posing};
use shared::run_config::{LearnerMode, PolicyKind};
use shared::run_dir;
use shared::{JOINTS_PER_LEG, LEG_COUNT, Leg, RunConfig};
use std::path::{Path, PathBuf};

/// Which state a leg acts on: its episode, its step, and its place in the run (`seq`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct StateId {
    pub episode: u64,
    pub step: u64,
    pub seq: u64,
}

impl StateId {
    pub fn of(state: &shared::messages::BodyState) -> StateId {
        StateId {
            episode: state.episode,
            step: state.stamp.step,
            seq: state.seq,
        }
    }
}

/// What a learning leg acted with at a step, until the step's reward arrives.
#[derive(Clone, Copy, Debug)]
struct Acted {
    episode: u64,
    step: u64,
    seq: u64,
    features: [f32; MAX_OBS],
    action: [f32; MAX_ACT],
}

/// What the coordinator's word on a step gives a learning leg.
#[derive(Debug, Default)]
pub struct Told {
    /// A member's completed transition, for its leader.
    pub transition: Option<Transition>,
    /// A leader's episode ended: what it writes ([`Learned::persist`]).
    pub persist: Option<Persist>,
}

/// What a group's leader writes after an episode's end, in this order: the greedy
/// evaluation's snapshot of its actor, the networks handed on to the next policy's leaders,
/// its learning log, and its checkpoint when `controller.checkpoint_every` makes one due.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Persist {
    pub episode: u64,
    /// The greedy evaluation's number (its snapshot's steps, `[training]`), 0 for none.
    pub snapshot: u32,
    /// The next episode runs another policy: hand the networks on.
    pub hand_on: bool,
}

/// One leg's share of a DDPG policy.
pub struct Learned {
    leg: Leg,
    config: RunConfig,
    policy: PolicyKind,
    /// What the controller sees and what its actions mean.
    posing: Posing,
    /// `controller.action_filter` on the joint commands.
    filter: LowPass<JOINTS_PER_LEG>,
    group: u8,
    obs_dim: usize,
    act_dim: usize,
    explorer: Explorer,
    /// The group's learner, when this leg leads its group.
    learner: Option<Leader>,
    /// Transitions of the group not stored yet (the leader's; capacity reserved).
    pending: Vec<Transition>,
    /// The weights published (leader) or held (member).
    weights: Box<PolicyWeights>,
    /// The version the explorer acts with.
    applied: Option<u64>,
    /// The leader's snapshot of its learner's actor taken for this step (acted count), by the
    /// loop before the step that publishes it ([`Learned::take_snapshot`]).
    snapshot_at: Option<u64>,
    previous: Option<Acted>,
    /// The last episode ended here: a second end of it (the info of a late state of an
    /// episode the coordinator has already ended) ends nothing more.
    ended: Option<u64>,
    current: Option<Acted>,
    /// Control steps acted at which this policy took over (the weight-sync schedule).
    since_step: u64,
    /// Transitions of earlier episodes than this (an earlier policy's) are dropped.
    since_episode: u64,
    run_dir: Option<PathBuf>,
    evaluating: bool,
}

type Result<T> = std::result::Result<T, LegError>;

/// A leader's learner, inline or on its own thread (`controller.learner`): the same jobs in
/// the same order either way.
enum Leader {
    Inline(Box<Learner>),
    Thread(LearnerThread),
}

impl Leader {
    fn store(&mut self, t: &Transition) -> Result<()> {
        match self {
            Leader::Inline(l) => l.store_transition(t),
            Leader::Thread(w) => w.store(t)?,
        }
        Ok(())
    }

    fn learn(&mut self) -> Result<()> {
        match self {
            Leader::Inline(l) => l.learn(),
            Leader::Thread(w) => w.learn()?,
        }
        Ok(())
    }

    /// The actor's parameters after every update so far, into `out`; how many.
    fn actor(&mut self, out: &mut [f32]) -> Result<usize> {
        Ok(match self {
            Leader::Inline(l) => {
                let mut n = 0;
                for (slot, v) in out.iter_mut().zip(l.actor().parameters()) {
                    *slot = v;
                    n += 1;
                }
                n
            }
            Leader::Thread(w) => w.snapshot(out)?,
        })
    }

    fn snapshot(&mut self, checkpoints: &Path) -> Result<()> {
        match self {
            Leader::Inline(l) => Ok(l.snapshot(checkpoints)?),
            Leader::Thread(w) => Ok(w.write_snapshot(checkpoints)?),
        }
    }

    fn end_episode(&mut self, episode: u64, hand_on: Option<PathBuf>) -> Result<()> {
        match self {
            Leader::Inline(l) => {
                if let Some(dir) = hand_on {
                    l.hand_on(&dir)?;
                }
                Ok(l.end_episode(episode)?)
            }
            Leader::Thread(w) => {
                if let Some(dir) = hand_on {
                    w.hand_on(&dir)?;
                }
                Ok(w.end_episode(episode)?)
            }
        }
    }

    fn save(&mut self) -> Result<()> {
        match self {
            Leader::Inline(l) => Ok(l.save()?),
            Leader::Thread(w) => Ok(w.save()?),
        }
    }

    /// How long acting waited for the learner thread to catch up (none inline).
    fn waits(&self) -> Option<LatencySummary> {
        match self {
            Leader::Inline(_) => None,
            Leader::Thread(w) => Some(w.waits()),
        }
    }
}

impl Learned {
    /// The leg's controller under `policy` from `episode` and step count `acted` on. With
    /// `carry` (the switch directory and the policy before it), a new group's leader starts
    /// from the networks the old group of its own leg handed on.
    pub fn new(
        leg: Leg,
        config: &RunConfig,
        policy: PolicyKind,
        episode: u64,
        acted: u64,
        run_dir: Option<&Path>,
        carry: Option<(&Path, PolicyKind)>,
    ) -> Result<Learned> {
        let ddpg = &config.controller.ddpg;
        let posing = Posing::new(config, policy);
        let (obs_dim, act_dim) = posing.dims();
        let groups = policy.groups();
        let group = groups[leg.index()];
        let leg_seed = leg_seed(config, leg, episode);
        let mut explorer = Explorer::new(
            ddpg,
            PlainActor::zeros(obs_dim, ddpg.hidden, act_dim),
            leg_seed,
        );
        let carried = carry.filter(|(_, old)| old.legs_decide());
        let learner = if leader_of(group, &groups) == leg {
            Some(leader(leg, config, policy, episode, run_dir, carried)?)
        } else {
            None
        };
        if carried.is_some() || config.controller.resume.is_some() {
            explorer.skip_warmup();
        }
        Ok(Learned {
            leg,
            config: config.clone(),
            policy,
            posing,
            filter: LowPass::new(config.controller.action_filter),
            group,
            obs_dim,
            act_dim,
            explorer,
            learner,
            pending: Vec::with_capacity(64 * LEG_COUNT),
            weights: Box::new(PolicyWeights {
                stamp: Stamp::default(),
                valid_from: acted,
                group,
                len: 0,
                values: [0.0; MAX_PARAMS],
            }),
            applied: None,
            snapshot_at: None,
            previous: None,
            ended: None,
            current: None,
            since_step: acted,
            since_episode: episode,
            run_dir: run_dir.map(Path::to_path_buf),
            evaluating: config.controller.evaluate.is_some(),
        })
    }

    pub fn policy(&self) -> PolicyKind {
        self.policy
    }

    pub fn is_leader(&self) -> bool {
        self.learner.is_some()
    }

    /// The weights this leg acts with (for the group sync check).
    pub fn parameters(&mut self) -> Vec<f32> {
        self.explorer.policy().parameters().collect()
    }

    /// The weights a leader published last.
    pub fn weights(&self) -> &PolicyWeights {
        &self.weights
    }

    fn sync_due(&self, acted: u64) -> bool {
        (acted - self.since_step).is_multiple_of(self.config.controller.sync_every)
    }

    /// A member in lockstep at a sync step: the weight version it must hold before acting.
    pub fn awaits_weights(&self, acted: u64, lockstep: bool) -> Option<(u8, u64)> {
        let held = self.weights.len > 0 && self.weights.valid_from == acted;
        (!self.is_leader() && lockstep && self.sync_due(acted) && !held)
            .then_some((self.group, acted))
    }

    /// A leader at a sync step: its learner's actor, once caught up, must be taken
    /// ([`Learned::take_snapshot`]) before it can publish it and act with it.
    pub fn awaits_snapshot(&self, acted: u64) -> bool {
        self.learner.is_some() && self.sync_due(acted) && self.snapshot_at != Some(acted)
    }

    /// The leader's snapshot for step `acted`: its learner caught up on every job queued so far
    /// (which may run updates and write the learning log: the loop's work, not a step's), its
    /// actor's parameters into the weights to publish.
    pub fn take_snapshot(&mut self, acted: u64) -> Result<()> {
        let Some(learner) = &mut self.learner else {
            return Ok(());
        };
        let w = &mut *self.weights;
        w.len = learner.actor(&mut w.values)? as u32;
        w.valid_from = acted;
        w.group = self.group;
        // Stamped with the clock when it is sent (`ports.rs`): the step reads no clock.
        w.stamp = Stamp::unsent(acted);
        self.snapshot_at = Some(acted);
        Ok(())
    }

    /// A member keeps the newest weights of its group valid by step `acted`.
    pub fn offer_weights(&mut self, w: &PolicyWeights, acted: u64) {
        if !self.is_leader()
            && w.group == self.group
            && w.valid_from <= acted
            && w.valid_from >= self.weights.valid_from
        {
            *self.weights = *w;
        }
    }

    /// A leader takes a member's transition into its pool.
    pub fn offer_transition(&mut self, t: &Transition) {
        if self.is_leader()
            && !self.evaluating
            && t.group == self.group
            && t.leg != self.leg.index() as u8
            && t.episode >= self.since_episode
            && usize::from(t.obs_dim) == self.obs_dim
        {
            self.pending.push(*t);
        }
    }

    /// At a sync step the leader publishes the snapshot of its actor taken before the step
    /// (returns true: send [`Learned::weights`]) and acts with it; a member acts with the
    /// newest version it holds.
    fn sync(&mut self, acted: u64) -> Result<bool> {
        let mut publish = false;
        let due = self.sync_due(acted);
        if self.learner.is_some() {
            if !due {
                return Ok(false);
            }
            if self.snapshot_at != Some(acted) {
                return Err(LegError::Weights(format!(
                    "the leader's snapshot for step {acted} was not taken before its step"
                )));
            }
            publish = true;
            self.applied = None;
        }
        let w = &self.weights;
        if w.len > 0 && self.applied != Some(w.valid_from) {
            self.explorer
                .policy()
                .set_parameters(&w.values[..w.len as usize])
                .map_err(|e| LegError::Weights(e.to_string()))?;
            self.applied = Some(w.valid_from);
        }
        Ok(publish)
    }

    /// Acts on the observation of the state `id`. Returns whether the leader published new
    /// weights.
    pub fn act(
        &mut self,
        obs: &Observation,
        id: StateId,
        acted: u64,
        command: &mut [f32; JOINTS_PER_LEG],
        repeat: Option<[f32; MAX_ACT]>,
    ) -> Result<([f32; MAX_ACT], bool)> {
        let published = self.sync(acted)?;
        let mut x = [0.0f32; MAX_OBS];
        self.posing.features(self.leg, obs, &mut x);
        let action = match repeat {
            // Under a rate divider between decisions: the last action and command again.
            Some(action) => action,
            None => self.decide(obs, &x, command),
        };
        // In real time a step's reward may never come: the step before it then has no
        // transition, and this one follows the last step acted on.
        if let Some(unrewarded) = self.current.take() {
            self.previous = Some(unrewarded);
        }
        let StateId { episode, step, seq } = id;
        self.current = Some(Acted {
            episode,
            step,
            seq,
            features: x,
            action,
        });
        Ok((action, published))
    }

    /// The actor's action for the features `x` (explore while learning, greedy when
    /// evaluating), and its joint commands.
    fn decide(
        &mut self,
        obs: &Observation,
        x: &[f32; MAX_OBS],
        command: &mut [f32; JOINTS_PER_LEG],
    ) -> [f32; MAX_ACT] {
        let mut action = [0.0f32; MAX_ACT];
        self.explorer.act(
            &x[..self.obs_dim],
            &mut action[..self.act_dim],
            !self.evaluating,
        );
        self.posing
            .commands(self.leg, obs, &action[..self.act_dim], command);
        self.filter.apply(command);
        action
    }

    /// The coordinator's word on a step: completes the transition that ended there (returned
    /// for a member to send to its leader; a leader keeps it) and ends the episode when it says
    /// so (a leader then has something to write).
    pub fn on_step_info(&mut self, info: &StepInfo, end: shared::messages::StepEnd) -> Told {
        let mut told = Told::default();
        let current = self
            .current
            .take()
            .filter(|c| c.episode == info.episode && c.step == info.stamp.step);
        if let (Some(cur), Some(prev)) = (current, self.previous) {
            let t = Transition {
                stamp: Stamp::unsent(cur.step), // stamped when sent (`ports.rs`)
                seq: cur.seq,
                episode: cur.episode,
                leg: self.leg.index() as u8,
                group: self.group,
                terminal: u8::from(end.is_terminal()),
                obs_dim: self.obs_dim as u8,
                act_dim: self.act_dim as u8,
                reward: info.reward[self.leg.index()],
                obs: prev.features,
                action: prev.action,
                next_obs: cur.features,
            };
            if self.is_leader() {
                if !self.evaluating {
                    self.pending.push(t);
                }
            } else {
                told.transition = Some(t);
            }
        }
        self.previous = current;
        if end.ends_episode() && self.ended != Some(info.episode) {
            self.ended = Some(info.episode);
            told.persist = self.end_episode(info);
        }
        told
    }

    /// The episode of `info` ended: a new one starts from scratch; a leader has to write.
    fn end_episode(&mut self, info: &StepInfo) -> Option<Persist> {
        self.previous = None;
        self.current = None;
        self.explorer.start_episode();
        self.filter.reset();
        self.learner.as_ref()?;
        let writes = self.run_dir.is_some() && !self.evaluating;
        Some(Persist {
            episode: info.episode,
            snapshot: if writes { info.snapshot } else { 0 },
            // Before a switch the networks are handed on to the next policy's leaders.
            hand_on: writes && info.next_policy != info.policy,
        })
    }

    /// Leader, after the step that ended an episode: writes what [`Persist`] says is due.
    pub fn persist(&mut self, persist: &Persist) -> Result<()> {
        let Some(learner) = &mut self.learner else {
            return Ok(());
        };
        let run = self.run_dir.as_deref();
        let hand_on = run
            .filter(|_| persist.hand_on)
            .map(|run| run_dir::switch_dir(run, persist.episode + 1));
        // A greedy evaluation is due (`[training]`): the actor as it is at this episode's end.
        if let Some(run) = run
            && persist.snapshot > 0
        {
            let dir = run_dir::snapshot_dir(run, u64::from(persist.snapshot)).join("checkpoints");
            learner.snapshot(&dir)?;
        }
        learner.end_episode(persist.episode, hand_on)
    }

    /// Leader, after its command at the state numbered `seq`: stores the group's transitions
    /// that are surely all in (see the module doc), then updates.
    pub fn learn(&mut self, seq: u64, lockstep: bool) -> Result<()> {
        let Some(learner) = &mut self.learner else {
            return Ok(());
        };
        if self.evaluating {
            return Ok(());
        }
        self.pending.sort_unstable_by_key(|t| (t.seq, t.leg));
        let ready = self
            .pending
            .partition_point(|t| !lockstep || t.seq + 2 <= seq);
        for t in self.pending.drain(..ready) {
            learner.store(&t)?;
        }
        learner.learn()
    }

    /// The leader of this leg's group.
    pub fn leader(&self) -> Leg {
        leader_of(self.group, &self.policy.groups())
    }

    /// Leader with a learner thread: how long acting waited for it to catch up.
    pub fn learner_waits(&self) -> Option<LatencySummary> {
        self.learner.as_ref().and_then(Leader::waits)
    }

    /// Leader: the checkpoint at the end of the run.
    pub fn save(&mut self) -> Result<()> {
        match &mut self.learner {
            Some(learner) => learner.save(),
            None => Ok(()),
        }
    }
}

/// The first leg (in L1…R3 order) of `group`.
pub fn leader_of(group: u8, groups: &[u8; LEG_COUNT]) -> Leg {
    Leg::ALL
        .into_iter()
        .find(|l| groups[l.index()] == group)
        .expect("a group has at least one leg")
}

/// The seed of `leg`'s exploration in a run of `config` from `episode` on (a switch at a
/// later episode draws anew).
fn leg_seed(config: &RunConfig, leg: Leg, episode: u64) -> u64 {
    let salt = episode
        .wrapping_sub(config.first_episode)
        .wrapping_mul(7919);
    config
        .seed
        .wrapping_mul(1_000_003)
        .wrapping_add(leg.index() as u64)
        .wrapping_add(salt)
}

/// The learner a group's leader runs (inline or on its thread): fresh or loaded, or, with
/// `carried` (a switch's directory and the policy before it), starting from the networks the
/// old group of `leg` handed on.
fn leader(
    leg: Leg,
    config: &RunConfig,
    policy: PolicyKind,
    episode: u64,
    run_dir: Option<&Path>,
    carried: Option<(&Path, PolicyKind)>,
) -> Result<Leader> {
    let group = policy.groups()[leg.index()];
    let new = |source| LegError::NewLearner { group, source };
    let mut learner = Learner::new(config, policy, group, run_dir, episode).map_err(new)?;
    let n = learner.actor().num_parameters();
    if n > MAX_PARAMS {
        return Err(LegError::TooManyParameters(n));
    }
    if let Some((dir, old)) = carried {
        learner
            .take_over(dir, old, old.groups()[leg.index()])
            .map_err(new)?;
    }
    Ok(match config.controller.learner {
        LearnerMode::Inline => Leader::Inline(Box::new(learner)),
        LearnerMode::Thread => Leader::Thread(LearnerThread::spawn(learner)),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn leaders_are_the_first_legs_of_their_groups() {
        assert_eq!(leader_of(0, &PolicyKind::SingleLeg.groups()), Leg::L1);
        assert_eq!(leader_of(1, &PolicyKind::Tripod.groups()), Leg::L2);
        assert_eq!(leader_of(4, &PolicyKind::Independent.groups()), Leg::R2);
    }
}
