//! DDPG (Lillicrap et al. 2016): one critic Q(s, a) regressed on r + γ Q′(s′, μ′(s′)), the
//! actor ascending Q(s, μ(s)), and target networks μ′, Q′ trailing the online ones by τ. The
//! actor, its optimizer and the batch come from `update::Core`.

use crate::networks::{Actor, Critic};
use crate::params::{adam, set_parameters, set_plain_parameters, soft_update};
use crate::replay::Batch;
use crate::update::{Core, Embedded, Step, critic_step};
use burn::optim::ModuleOptimizer;
use burn::prelude::*;
use shared::ddpg_config::DdpgConfig;

/// DDPG's critic, its target, and the target actor.
pub struct Ddpg {
    pub(crate) critic: Critic,
    pub(crate) critic_target: Critic,
    pub(crate) actor_target: Actor,
    pub(crate) critic_opt: ModuleOptimizer,
}

impl Ddpg {
    /// A fresh critic; the targets start as copies of the online networks. burn initialises
    /// parameters at their first use, from the device's seeded stream: taking the targets
    /// draws the actor's, then the critic's (see [`Agent::new`](crate::Agent::new)).
    pub(crate) fn new(
        config: &DdpgConfig,
        obs_dim: usize,
        act_dim: usize,
        actor: &Actor,
        device: &Device,
    ) -> Ddpg {
        let critic = Critic::new(obs_dim, act_dim, config.critic_width(), device);
        let actor_target = actor.valid();
        let critic_target = critic.valid();
        Ddpg {
            critic_target,
            actor_target,
            critic_opt: adam(config).init(),
            critic,
        }
    }

    /// One update: the critic on the TD target, then the actor, then both targets.
    pub(crate) fn update(&mut self, core: &mut Core, batch: &Batch) -> Step {
        let target = self.td_target(core, batch);
        let obs = core.tensor(&batch.obs, core.obs_dim);
        let action = core.tensor(&batch.action, core.act_dim);

        // Critic: regress Q(s, a) on the target.
        let critic_loss;
        (self.critic, critic_loss) = critic_step(
            self.critic.clone(),
            &mut self.critic_opt,
            core.config.critic_lr,
            obs.clone(),
            action,
            target,
        );

        // Actor: ascend Q(s, μ(s)); only the actor's gradients are kept.
        let loss = self
            .critic
            .forward(obs.clone(), core.actor.forward(obs))
            .mean()
            .neg();
        let actor_loss = core.actor_step(loss);

        // Targets trail the online networks.
        let tau = core.config.tau;
        self.actor_target = soft_update(self.actor_target.clone(), &core.actor, tau);
        self.critic_target = soft_update(self.critic_target.clone(), &self.critic, tau);
        Step {
            critic_loss,
            actor_loss: Some(actor_loss),
        }
    }

    /// r + γ (1 − terminal) Q′(s′, μ′(s′)) of `batch`, on the plain device (no graph).
    pub(crate) fn td_target(&self, core: &Core, batch: &Batch) -> Tensor<2> {
        let next_obs = core.plain_tensor(&batch.next_obs, core.obs_dim);
        let next_action = self.actor_target.forward(next_obs.clone());
        let next_q = self.critic_target.forward(next_obs, next_action);
        core.td_target(batch, next_q)
    }

    /// Takes another agent's networks, moved to this one's inputs and actions.
    pub(crate) fn embed(&mut self, moved: &Embedded) {
        self.actor_target = moved.actor_target(self.actor_target.clone());
        if let Some((online, target)) = moved.critic(0) {
            self.critic = set_parameters(self.critic.clone(), online);
            self.critic_target = set_plain_parameters(self.critic_target.clone(), target);
        }
    }
}
