//! TD3 (Fujimoto et al. 2018): DDPG with three changes, each marked below: twin critics whose
//! smaller target value is the TD target, target policy smoothing, and the actor and the
//! targets updated every `policy_delay` critic updates. The actor, its optimizer and the batch
//! come from `update::Core`.

use crate::networks::{Actor, Critic};
use crate::params::{adam, set_parameters, set_plain_parameters, soft_update};
use crate::replay::Batch;
use crate::update::{Core, Embedded, Step, critic_step};
use burn::optim::ModuleOptimizer;
use burn::prelude::*;
use shared::ddpg_config::DdpgConfig;

/// TD3's twin critics with their targets and optimizers, and the target actor.
pub struct Td3 {
    pub(crate) q1: Critic,
    pub(crate) q1_target: Critic,
    pub(crate) q1_opt: ModuleOptimizer,
    pub(crate) q2: Critic,
    pub(crate) q2_target: Critic,
    pub(crate) q2_opt: ModuleOptimizer,
    pub(crate) actor_target: Actor,
}

impl Td3 {
    /// Two fresh critics; the targets start as copies of the online networks. burn initialises
    /// parameters at their first use, from the device's seeded stream: taking the targets
    /// draws the second critic's, then the actor's, then the first critic's (the order of the
    /// first implementation, kept so that a seed trains as it did; see
    /// [`Agent::new`](crate::Agent::new)).
    pub(crate) fn new(
        config: &DdpgConfig,
        obs_dim: usize,
        act_dim: usize,
        actor: &Actor,
        device: &Device,
    ) -> Td3 {
        let width = config.critic_width();
        let q1 = Critic::new(obs_dim, act_dim, width, device);
        let q2 = Critic::new(obs_dim, act_dim, width, device);
        let q2_target = q2.valid();
        let actor_target = actor.valid();
        let q1_target = q1.valid();
        Td3 {
            q1_target,
            q2_target,
            q1_opt: adam(config).init(),
            q2_opt: adam(config).init(),
            actor_target,
            q1,
            q2,
        }
    }

    /// One update, `done` updates having come before: both critics on the same TD target;
    /// every `policy_delay`-th update also the actor and the targets.
    pub(crate) fn update(&mut self, core: &mut Core, batch: &Batch, done: u64) -> Step {
        let target = self.td_target(core, batch);
        let obs = core.tensor(&batch.obs, core.obs_dim);
        let action = core.tensor(&batch.action, core.act_dim);

        // Critics: regress both Q(s, a) on the one target.
        let lr = core.config.critic_lr;
        let critic_loss;
        (self.q1, critic_loss) = critic_step(
            self.q1.clone(),
            &mut self.q1_opt,
            lr,
            obs.clone(),
            action.clone(),
            target.clone(),
        );
        (self.q2, _) = critic_step(
            self.q2.clone(),
            &mut self.q2_opt,
            lr,
            obs.clone(),
            action,
            target,
        );

        // Change 3 of 3: the actor and the targets move every `policy_delay` updates.
        if !(done + 1).is_multiple_of(core.config.policy_delay as u64) {
            return Step {
                critic_loss,
                actor_loss: None,
            };
        }

        // Actor: ascend the first critic's Q(s, μ(s)); only the actor's gradients are kept.
        let loss = self
            .q1
            .forward(obs.clone(), core.actor.forward(obs))
            .mean()
            .neg();
        let actor_loss = core.actor_step(loss);

        // Targets trail the online networks.
        let tau = core.config.tau;
        self.actor_target = soft_update(self.actor_target.clone(), &core.actor, tau);
        self.q1_target = soft_update(self.q1_target.clone(), &self.q1, tau);
        self.q2_target = soft_update(self.q2_target.clone(), &self.q2, tau);
        Step {
            critic_loss,
            actor_loss: Some(actor_loss),
        }
    }

    /// r + γ (1 − terminal) min(Q′₁, Q′₂)(s′, μ′(s′) + clipped noise) of `batch`, on the plain
    /// device (no graph).
    pub(crate) fn td_target(&self, core: &mut Core, batch: &Batch) -> Tensor<2> {
        let next_obs = core.plain_tensor(&batch.next_obs, core.obs_dim);
        let mut next_action = self.actor_target.forward(next_obs.clone());
        if core.config.target_noise > 0.0 {
            // Change 1 of 3: target policy smoothing.
            next_action = core.smoothed(next_action, batch.size);
        }
        // Change 2 of 3: the smaller of the twin target critics.
        let next_q = self
            .q1_target
            .forward(next_obs.clone(), next_action.clone())
            .min_pair(self.q2_target.forward(next_obs, next_action));
        core.td_target(batch, next_q)
    }

    /// Takes another agent's networks, moved to this one's inputs and actions (a single
    /// critic's for both twins when the other had one).
    pub(crate) fn embed(&mut self, moved: &Embedded) {
        self.actor_target = moved.actor_target(self.actor_target.clone());
        let twins = [
            (&mut self.q1, &mut self.q1_target, moved.critic(0)),
            (&mut self.q2, &mut self.q2_target, moved.critic(1)),
        ];
        for (q, q_target, from) in twins {
            if let Some((online, target)) = from {
                *q = set_parameters(q.clone(), online);
                *q_target = set_plain_parameters(q_target.clone(), target);
            }
        }
    }
}
