//! A leg's DDPG controller, and how the legs of a group share one.
//!
//! Sharing: the legs of a group (the coordinator's `StepInfo::group`) act with the same actor
//! weights and learn from their pooled experience. The group's *leader* (its first leg in
//! L1…R3 order) owns the learner: every leg sends each transition to it on the `transition`
//! service; after publishing its own command the leader stores the group's transitions and
//! runs its updates, so learning overlaps the physics step. Every `sync_every` control steps
//! the leader publishes its actor on `weights`, and each member waits for exactly that version
//! before acting: all legs of a group hold identical weights from that step on.
//!
//! Determinism in lockstep: a transition ending at step k is published before the leg's command
//! of step k, hence before the simulator can step. So when the leader learns during step k+1
//! every transition of steps ≤ k is in, and it takes exactly those, sorted by (episode, step,
//! leg): the replay buffer's contents and the updates do not depend on timing.

use crate::observation::Observation;
use anyhow::{Context, Result, bail};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use shared::bus::{Bus, Sender, Wake, drain, wait_until};
use shared::clock::monotonic_ns;
use shared::ddpg::{Ddpg, Explorer, Policy};
use shared::messages::{
    MAX_ACT, MAX_OBS, MAX_PARAMS, NEIGHBOUR_MESSAGE_LEN, PolicyWeights, Stamp, StepInfo, Transition,
};
use shared::policy_io::{action_names, commands, dims, feature_names, features, name_map};
use shared::run_config::{PolicyKind, SteppingMode, WaitStrategy};
use shared::{Actuation, JOINTS_PER_LEG, LEG_COUNT, Leg, RunConfig};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

pub struct Learning {
    leg: Leg,
    policy: PolicyKind,
    config: RunConfig,
    actuation: Actuation,
    stall: f32,
    goal_height: f32,
    lockstep: bool,
    sync_every: u64,
    updates_per_step: usize,
    obs_dim: usize,
    act_dim: usize,
    explorer: Explorer,
    /// The group's learner, when this leg leads its group.
    learner: Option<Ddpg>,
    group: u8,
    transition_tx: Sender<Transition>,
    transition_rx: Subscriber<ipc::Service, Transition, ()>,
    weights_tx: Sender<PolicyWeights>,
    weights_rx: Subscriber<ipc::Service, PolicyWeights, ()>,
    weights_listener: Listener<ipc::Service>,
    waitset: WaitSet<ipc::Service>,
    /// Transitions received and not yet stored, kept sorted when learning (capacity reserved).
    pending: Vec<Transition>,
    weights: Box<PolicyWeights>,
    /// The previous step's features and action, while an episode runs.
    previous: Option<([f32; MAX_OBS], [f32; MAX_ACT])>,
    /// Control steps acted in this run (the weight-sync schedule; it goes on across switches,
    /// so that weights of an earlier grouping are never taken for the current one).
    acted: u64,
    /// The step count at which the current policy took over.
    policy_since_step: u64,
    /// The first episode of the current policy: older transitions are dropped.
    policy_since_episode: u64,
    /// The (episode, step) being handled.
    now: (u64, u64),
    /// Where the leader saves its group's checkpoints, and how often (episodes; 0: at the end).
    run_dir: Option<PathBuf>,
    checkpoint_every: u64,
    /// Evaluating a saved policy: no noise, no learning, no checkpoints.
    evaluating: bool,
}

/// Where the leaders of the policy in force until `episode` leave their networks for the
/// next policy: `<run>/switches/episode-<episode>/group-<g>/` (with a `complete` marker).
pub fn switch_dir(run_dir: &Path, episode: u64) -> PathBuf {
    run_dir.join("switches").join(format!("episode-{episode}"))
}

impl Learning {
    pub fn new(
        bus: &Bus,
        leg: Leg,
        config: &RunConfig,
        run_dir: Option<&Path>,
    ) -> Result<Learning> {
        let policy = config.controller.policy;
        let ddpg = &config.controller.ddpg;
        let weights_topic = bus.weights()?;
        let weights_listener = weights_topic.listener()?;
        let waitset = WaitSetBuilder::new().create::<ipc::Service>()?;
        let transition_topic = bus.transition()?;
        let (obs_dim, act_dim) = dims(policy);
        let mut learning = Learning {
            leg,
            policy,
            config: config.clone(),
            actuation: config.sim.actuation,
            stall: config.sim.servo.stall_torque,
            goal_height: config.task.goal_height,
            lockstep: config.stepping.mode == SteppingMode::Lockstep,
            sync_every: config.controller.sync_every,
            updates_per_step: ddpg.updates_per_step,
            obs_dim,
            act_dim,
            explorer: Explorer::new(ddpg, Policy::zeros(obs_dim, ddpg.hidden, act_dim), 0),
            learner: None,
            group: 0,
            transition_tx: Sender::new(&transition_topic)?,
            transition_rx: transition_topic.subscriber()?,
            weights_tx: Sender::new(&weights_topic)?,
            weights_rx: weights_topic.subscriber()?,
            weights_listener,
            waitset,
            pending: Vec::with_capacity(64 * LEG_COUNT),
            weights: Box::new(PolicyWeights {
                stamp: Stamp::default(),
                valid_from: 0,
                group: 0,
                len: 0,
                values: [0.0; MAX_PARAMS],
            }),
            previous: None,
            acted: 0,
            policy_since_step: 0,
            policy_since_episode: config.first_episode,
            now: (0, 0),
            run_dir: run_dir.map(Path::to_path_buf),
            checkpoint_every: config.controller.checkpoint_every,
            evaluating: config.controller.evaluate.is_some(),
        };
        learning.configure(policy, config.first_episode, None)?;
        if let Some(source) = &config.controller.resume {
            learning.explorer.skip_warmup();
            let group = learning.group;
            if let Some(learner) = &mut learning.learner {
                let dir = source.join("checkpoints").join(format!("group-{group}"));
                learner
                    .resume(&dir)
                    .with_context(|| format!("resuming group {group} from {}", dir.display()))?;
            }
        }
        if let Some(source) = config.controller.evaluate.clone() {
            let group = learning.group;
            if let Some(learner) = &mut learning.learner {
                let dir = source.join("checkpoints").join(format!("group-{group}"));
                learner
                    .load(&dir)
                    .with_context(|| format!("loading the policy of group {group} to evaluate"))?;
            }
        }
        Ok(learning)
    }

    /// The policy the leg acts under.
    pub fn policy(&self) -> PolicyKind {
        self.policy
    }

    /// Takes up `policy` from `episode` on. With `carry` (the switch directory and the policy
    /// before it), a new group's leader starts from the networks that the old group of its own
    /// leg handed on, embedded by feature and action name (see `Ddpg::embed_from`); switches
    /// to or from `centralized` start afresh.
    pub fn configure(
        &mut self,
        policy: PolicyKind,
        episode: u64,
        carry: Option<(&Path, PolicyKind)>,
    ) -> Result<()> {
        let config = &self.config;
        let ddpg = &config.controller.ddpg;
        let (obs_dim, act_dim) = dims(policy);
        let groups = policy.groups();
        let group = groups[self.leg.index()];
        let leader = leader_of(group, &groups);
        // Every leg's exploration has its own seed; the learner has the group's (and a switch's
        // fresh networks their own, from the episode it starts at).
        let salt = episode
            .wrapping_sub(config.first_episode)
            .wrapping_mul(7919);
        let leg_seed = config
            .seed
            .wrapping_mul(1_000_003)
            .wrapping_add(self.leg.index() as u64)
            .wrapping_add(salt);
        self.explorer = Explorer::new(ddpg, Policy::zeros(obs_dim, ddpg.hidden, act_dim), leg_seed);
        self.learner = None;
        if policy != PolicyKind::Centralized && leader == self.leg {
            let seed = config
                .seed
                .wrapping_add(1000 * u64::from(group))
                .wrapping_add(salt);
            let mut learner = Ddpg::new(ddpg.clone(), obs_dim, act_dim, seed);
            let n = learner.policy().num_parameters();
            if n > MAX_PARAMS {
                bail!("the actor has {n} parameters; the bus carries at most {MAX_PARAMS}");
            }
            if let Some((dir, old_policy)) = carry
                && old_policy != PolicyKind::Centralized
            {
                let old_group = old_policy.groups()[self.leg.index()];
                let from = dir.join(format!("group-{old_group}"));
                await_file(&from.join("complete"), Duration::from_secs(10))?;
                let (o, a) = dims(old_policy);
                let mut old = Ddpg::new(ddpg.clone(), o, a, 0);
                old.load_networks(&from)
                    .with_context(|| format!("taking over the networks in {}", from.display()))?;
                let inputs = name_map(&feature_names(old_policy), &feature_names(policy));
                let actions = name_map(&action_names(old_policy), &action_names(policy));
                learner.embed_from(&old, &inputs, &actions);
            }
            self.learner = Some(learner);
        }
        if carry.is_some_and(|(_, old)| old != PolicyKind::Centralized)
            && policy != PolicyKind::Centralized
        {
            self.explorer.skip_warmup();
        }
        self.policy = policy;
        self.obs_dim = obs_dim;
        self.act_dim = act_dim;
        self.group = group;
        self.pending.clear();
        self.previous = None;
        self.weights.len = 0;
        self.weights.valid_from = self.acted;
        self.policy_since_step = self.acted;
        self.policy_since_episode = episode;
        Ok(())
    }

    fn checkpoint_dir(&self) -> Option<PathBuf> {
        self.run_dir
            .as_ref()
            .map(|d| d.join("checkpoints").join(format!("group-{}", self.group)))
    }

    pub fn is_leader(&self) -> bool {
        self.learner.is_some()
    }

    /// The weights this leg acts with (for the group sync test and checkpoints).
    pub fn parameters(&mut self) -> Vec<f32> {
        self.explorer.policy().parameters().collect()
    }

    fn send_transition(
        &mut self,
        info: &StepInfo,
        next: &[f32; MAX_OBS],
        terminal: bool,
    ) -> Result<()> {
        let Some((obs, action)) = self.previous else {
            return Ok(());
        };
        let t = Transition {
            stamp: Stamp {
                step: info.stamp.step,
                sent_ns: monotonic_ns(),
            },
            episode: info.episode,
            leg: self.leg.index() as u8,
            group: self.group,
            terminal: u8::from(terminal),
            obs_dim: self.obs_dim as u8,
            act_dim: self.act_dim as u8,
            reward: info.reward[self.leg.index()],
            obs,
            action,
            next_obs: *next,
        };
        if self.is_leader() {
            self.pending.push(t);
        } else {
            self.transition_tx.send(t)?;
        }
        Ok(())
    }

    /// A leader publishes, and a member takes, the weights valid from this step.
    fn sync(&mut self) -> Result<()> {
        let due = (self.acted - self.policy_since_step).is_multiple_of(self.sync_every);
        if let Some(learner) = &mut self.learner {
            if !due {
                return Ok(());
            }
            let w = &mut *self.weights;
            w.len = 0;
            for (slot, v) in w.values.iter_mut().zip(learner.policy().parameters()) {
                *slot = v;
                w.len += 1;
            }
            w.valid_from = self.acted;
            w.group = self.group;
            w.stamp.sent_ns = monotonic_ns();
            self.weights_tx.send(*w)?;
            // The leader acts with what it published.
            let values = &w.values[..w.len as usize];
            self.explorer
                .policy()
                .set_parameters(values)
                .map_err(anyhow::Error::msg)?;
            return Ok(());
        }
        // Members: in lockstep, wait at a sync step for exactly that version; in real time,
        // take the newest that has arrived.
        let wanted = self.acted;
        let group = self.group;
        let mut found = false;
        let mut newest_seen = None;
        let mut take = |rx: &Subscriber<ipc::Service, PolicyWeights, ()>,
                        weights: &mut PolicyWeights|
         -> Result<bool> {
            while let Some(w) = rx.receive()? {
                if w.group != group {
                    continue;
                }
                newest_seen = newest_seen.max(Some(w.valid_from));
                if w.valid_from <= wanted && w.valid_from >= weights.valid_from {
                    *weights = *w;
                    found |= w.valid_from == wanted;
                }
            }
            Ok(found)
        };
        if due && self.lockstep {
            let guard = self.waitset.attach_notification(&self.weights_listener)?;
            let mut failed = None;
            let weights = &mut *self.weights;
            let rx = &self.weights_rx;
            let wake = wait_until(
                &self.waitset,
                WaitStrategy::Block,
                Duration::ZERO,
                Duration::from_secs(10),
                || {
                    take(rx, weights).unwrap_or_else(|e| {
                        failed = Some(e);
                        true
                    })
                },
                || drain(&self.weights_listener),
            )?;
            drop(guard);
            if let Some(e) = failed {
                return Err(e);
            }
            if wake != Wake::Ready {
                let seen = newest_seen.map_or("none".into(), |v: u64| v.to_string());
                bail!(
                    "no weights from the leader of group {group} for step {wanted} within 10 s \
                     (newest seen in this wait: {seen}; held: {})",
                    self.weights.valid_from
                );
            }
        } else {
            take(&self.weights_rx, &mut self.weights)?;
        }
        if self.weights.len > 0 {
            let values = &self.weights.values[..self.weights.len as usize];
            self.explorer
                .policy()
                .set_parameters(values)
                .map_err(anyhow::Error::msg)
                .context("weights from the leader")?;
        }
        Ok(())
    }

    /// One control step: the transition that ended here, the weight sync, the action.
    pub fn act(
        &mut self,
        obs: &Observation,
        info: &StepInfo,
        command: &mut [f32; JOINTS_PER_LEG],
        message: &mut [f32; NEIGHBOUR_MESSAGE_LEN],
    ) -> Result<()> {
        self.now = (info.episode, info.stamp.step);
        let mut x = [0.0f32; MAX_OBS];
        features(self.policy, obs, self.goal_height, &mut x);
        self.send_transition(info, &x, false)?;
        self.sync()?;
        let mut action = [0.0f32; MAX_ACT];
        // Explore (warm-up, then noise) while learning; act greedily when evaluating.
        let explore = !self.evaluating;
        self.explorer
            .act(&x[..self.obs_dim], &mut action[..self.act_dim], explore);
        commands(
            self.policy,
            self.actuation,
            self.stall,
            obs,
            &action[..self.act_dim],
            command,
        );
        *message = [
            action[0],
            action[1],
            action[2],
            f32::from(u8::from(obs.foot_contact)),
        ];
        self.previous = Some((x, action));
        self.acted += 1;
        Ok(())
    }

    /// The episode ended at this step: its last transition, then a fresh start.
    pub fn end_episode(&mut self, obs: &Observation, info: &StepInfo) -> Result<()> {
        self.now = (info.episode, info.stamp.step);
        let mut x = [0.0f32; MAX_OBS];
        features(self.policy, obs, self.goal_height, &mut x);
        self.send_transition(info, &x, info.terminal != 0)?;
        self.previous = None;
        self.explorer.start_episode();
        if info.next_policy != info.policy
            && !self.evaluating
            && let (Some(learner), Some(run_dir)) = (&self.learner, &self.run_dir)
        {
            // A switch follows: hand this group's networks on to the next policy's leaders.
            let dir = switch_dir(run_dir, info.episode + 1).join(format!("group-{}", self.group));
            learner.save_networks(&dir)?;
            std::fs::write(dir.join("complete"), self.policy.name())?;
        }
        let every = self.checkpoint_every;
        if every > 0 && (info.episode + 1).is_multiple_of(every) {
            self.save_checkpoint()?;
        }
        Ok(())
    }

    /// Leader: writes the group's actor and critic (safetensors) and optimizer states.
    pub fn save_checkpoint(&mut self) -> Result<()> {
        if self.evaluating {
            return Ok(());
        }
        if let (Some(learner), Some(dir)) = (&self.learner, self.checkpoint_dir()) {
            learner.save(&dir)?;
            std::fs::write(dir.join("policy.txt"), self.policy.name())?;
            tracing::debug!(dir = %dir.display(), "checkpoint written");
        }
        Ok(())
    }

    /// Leader, after its command: store the group's transitions of earlier steps, update.
    pub fn learn(&mut self) -> Result<()> {
        let Some(learner) = &mut self.learner else {
            return Ok(());
        };
        if self.evaluating {
            // Nothing is learned; drop what the members send.
            while self.transition_rx.receive()?.is_some() {}
            self.pending.clear();
            return Ok(());
        }
        while let Some(t) = self.transition_rx.receive()? {
            if t.group == self.group
                && t.leg != self.leg.index() as u8
                && t.episode >= self.policy_since_episode
                && usize::from(t.obs_dim) == self.obs_dim
            {
                self.pending.push(*t);
            }
        }
        let (now, lockstep) = (self.now, self.lockstep);
        self.pending
            .sort_unstable_by_key(|t| (t.episode, t.stamp.step, t.leg));
        // In lockstep, exactly the transitions of earlier steps (all in by now); in real time, all.
        let ready = self
            .pending
            .partition_point(|t| !lockstep || (t.episode, t.stamp.step) < now);
        for t in self.pending.drain(..ready) {
            let (o, a) = (t.obs_dim as usize, t.act_dim as usize);
            learner.store(
                &t.obs[..o],
                &t.action[..a],
                t.reward,
                &t.next_obs[..o],
                t.terminal != 0,
            );
        }
        if learner.warm() {
            for _ in 0..self.updates_per_step {
                learner.update();
            }
        }
        Ok(())
    }
}

/// Waits (bounded) for a file another process writes: in lockstep it is there already; in
/// real time the leader of the old group may still be writing it.
fn await_file(path: &Path, limit: Duration) -> Result<()> {
    let start = Instant::now();
    while !path.exists() {
        if start.elapsed() > limit {
            bail!(
                "{} did not appear within {} s",
                path.display(),
                limit.as_secs()
            );
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    Ok(())
}

/// The first leg (in L1…R3 order) of `group`.
pub fn leader_of(group: u8, groups: &[u8; LEG_COUNT]) -> Leg {
    Leg::ALL
        .into_iter()
        .find(|l| groups[l.index()] == group)
        .expect("a group has at least one leg")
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
