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
use shared::run_config::{PolicyKind, SteppingMode, WaitStrategy};
use shared::policy_io::{commands, dims, features};
use shared::{Actuation, JOINTS_PER_LEG, LEG_COUNT, Leg, RunConfig};
use std::time::Duration;

pub struct Learning {
    leg: Leg,
    policy: PolicyKind,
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
    /// Control steps acted in this run (the weight-sync schedule).
    acted: u64,
    /// The (episode, step) being handled.
    now: (u64, u64),
    /// Where the leader saves its group's checkpoints, and how often (episodes; 0: at the end).
    checkpoint_dir: Option<std::path::PathBuf>,
    checkpoint_every: u64,
    /// Evaluating a saved policy: no noise, no learning, no checkpoints.
    evaluating: bool,
}

impl Learning {
    pub fn new(
        bus: &Bus,
        leg: Leg,
        config: &RunConfig,
        run_dir: Option<&std::path::Path>,
    ) -> Result<Learning> {
        let policy = config.controller.policy;
        let (obs_dim, act_dim) = dims(policy);
        let ddpg = &config.controller.ddpg;
        let group = policy.groups()[leg.index()];
        let leader = leader_of(group, &policy.groups());
        // Every leg's exploration has its own seed; the learner has the group's.
        let leg_seed = config
            .seed
            .wrapping_mul(1_000_003)
            .wrapping_add(leg.index() as u64);
        let learner = (leader == leg).then(|| {
            Ddpg::new(
                ddpg.clone(),
                obs_dim,
                act_dim,
                config.seed.wrapping_add(1000 * u64::from(group)),
            )
        });
        let weights_topic = bus.weights()?;
        let weights_listener = weights_topic.listener()?;
        let waitset = WaitSetBuilder::new().create::<ipc::Service>()?;
        let transition_topic = bus.transition()?;
        let mut learning = Learning {
            leg,
            policy,
            actuation: config.sim.actuation,
            stall: config.sim.servo.stall_torque,
            goal_height: config.task.goal_height,
            lockstep: config.stepping.mode == SteppingMode::Lockstep,
            sync_every: config.controller.sync_every,
            updates_per_step: ddpg.updates_per_step,
            obs_dim,
            act_dim,
            explorer: Explorer::new(ddpg, Policy::zeros(obs_dim, ddpg.hidden, act_dim), leg_seed),
            learner,
            group,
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
                group,
                len: 0,
                values: [0.0; MAX_PARAMS],
            }),
            previous: None,
            acted: 0,
            now: (0, 0),
            checkpoint_dir: run_dir.map(|d| d.join("checkpoints").join(format!("group-{group}"))),
            checkpoint_every: config.controller.checkpoint_every,
            evaluating: config.controller.evaluate.is_some(),
        };
        if let Some(source) = &config.controller.resume {
            learning.explorer.skip_warmup();
            if let Some(learner) = &mut learning.learner {
                let dir = source.join("checkpoints").join(format!("group-{group}"));
                learner
                    .resume(&dir)
                    .with_context(|| format!("resuming group {group} from {}", dir.display()))?;
            }
        }
        if let (Some(source), Some(learner)) = (&config.controller.evaluate, &mut learning.learner)
        {
            let dir = source.join("checkpoints").join(format!("group-{group}"));
            learner
                .load(&dir)
                .with_context(|| format!("loading the policy of group {group} to evaluate"))?;
        }
        if let Some(learner) = &mut learning.learner {
            let n = learner.policy().num_parameters();
            if n > MAX_PARAMS {
                bail!("the actor has {n} parameters; the bus carries at most {MAX_PARAMS}");
            }
        }
        Ok(learning)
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
        let due = self.acted.is_multiple_of(self.sync_every);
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
        let mut take = |rx: &Subscriber<ipc::Service, PolicyWeights, ()>,
                        weights: &mut PolicyWeights|
         -> Result<bool> {
            while let Some(w) = rx.receive()? {
                if w.group == group && w.valid_from <= wanted && w.valid_from >= weights.valid_from
                {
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
                |_| drain(&self.weights_listener),
            )?;
            drop(guard);
            if let Some(e) = failed {
                return Err(e);
            }
            if wake != Wake::Ready {
                bail!("no weights from the leader of group {group} for step {wanted}");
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
        if let (Some(learner), Some(dir)) = (&self.learner, &self.checkpoint_dir) {
            learner.save(dir)?;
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
            if t.group == self.group && t.leg != self.leg.index() as u8 {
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
