//! CrossQ (Bhatt et al. 2024): twin critics with batch renormalisation and no target networks.
//! (s, a) and (s′, μ(s′)) pass the critics as one batch in training mode, so that the same batch
//! statistics normalise both; the next values are held constant. Every `policy_delay` updates
//! the actor ascends the smaller critic in evaluation mode (running statistics). The actor, its
//! optimizer and the batch come from `update::Core`.

use crate::networks::{Norm, NormCritic, TwinNormCritic};
use crate::params::adam;
use crate::replay::Batch;
use crate::update::{Core, Step};
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use shared::ddpg_config::DdpgConfig;

/// CrossQ's two batch-renormalised critics and their optimizer.
pub struct CrossQ {
    pub(crate) critics: TwinNormCritic,
    pub(crate) opt: ModuleOptimizer,
}

impl CrossQ {
    /// Two fresh critics, initialised one after the other from the device's seeded stream.
    pub(crate) fn new(
        config: &DdpgConfig,
        obs_dim: usize,
        act_dim: usize,
        device: &Device,
    ) -> CrossQ {
        let (width, m) = (config.critic_width(), config.norm_momentum);
        CrossQ {
            critics: TwinNormCritic {
                q1: NormCritic::new(obs_dim, act_dim, width, m, device),
                q2: NormCritic::new(obs_dim, act_dim, width, m, device),
            },
            opt: adam(config).init(),
        }
    }

    /// One update, `done` updates having come before: both critics regress Q(s, a) on
    /// r + γ (1 − terminal) min Q(s′, μ(s′)); every `policy_delay`-th update also the actor.
    /// Plain batch normalisation for the first `renorm_warmup` updates, renormalised after.
    pub(crate) fn update(&mut self, core: &mut Core, batch: &Batch, done: u64) -> Step {
        let b = batch.size;
        let obs = core.tensor(&batch.obs, core.obs_dim);
        let action = core.tensor(&batch.action, core.act_dim);
        let next_obs = core.tensor(&batch.next_obs, core.obs_dim);
        let reward = core.tensor(&batch.reward, 1);
        let not_terminal = core.tensor(&batch.terminal, 1).neg().add_scalar(1.0);
        let next_action = next_action(core, batch);

        // Critics: (s, a) and (s′, μ(s′)) in one batch, normalised alike.
        let norm = Norm::Train {
            renorm: done >= core.config.renorm_warmup,
        };
        let all_obs = Tensor::cat(vec![obs.clone(), next_obs], 0);
        let all_action = Tensor::cat(vec![action, next_action], 0);
        let critics = self.critics.clone();
        let q1 = critics
            .q1
            .forward(all_obs.clone(), all_action.clone(), norm);
        let q2 = critics.q2.forward(all_obs, all_action, norm);
        let next_q = q1
            .clone()
            .narrow(0, b, b)
            .min_pair(q2.clone().narrow(0, b, b))
            .detach();
        let target = reward
            .add(not_terminal.mul(next_q).mul_scalar(core.config.gamma))
            .detach();
        let loss = q1
            .narrow(0, 0, b)
            .sub(target.clone())
            .powf_scalar(2.0)
            .mean()
            .add(q2.narrow(0, 0, b).sub(target).powf_scalar(2.0).mean());
        let critic_loss = 0.5 * loss.clone().into_scalar::<f32>();
        let grads = GradientsParams::from_grads(loss.backward(), &critics);
        self.critics = self.opt.step(core.config.critic_lr, critics, grads);
        if !(done + 1).is_multiple_of(core.config.policy_delay as u64) {
            return Step {
                critic_loss,
                actor_loss: None,
            };
        }

        // Actor: ascend the smaller critic, in evaluation mode, at s.
        let pi = core.actor.forward(obs.clone());
        let loss = self
            .critics
            .q1
            .forward(obs.clone(), pi.clone(), Norm::Eval)
            .min_pair(self.critics.q2.forward(obs, pi, Norm::Eval))
            .mean()
            .neg();
        Step {
            critic_loss,
            actor_loss: Some(core.actor_step(loss)),
        }
    }

    /// Q₁(s, a) and Q₂(s, a) in `norm` mode (a training-mode call moves the running
    /// statistics as an update would). For checking them on a constructed batch.
    #[cfg(test)]
    pub(crate) fn values(
        &self,
        core: &Core,
        obs: &[f32],
        action: &[f32],
        norm: Norm,
    ) -> [Vec<f32>; 2] {
        let s = core.tensor(obs, core.obs_dim);
        let a = core.tensor(action, core.act_dim);
        let values = |t: Tensor<2>| t.into_data().try_to_vec::<f32>().expect("f32 values");
        [
            values(self.critics.q1.forward(s.clone(), a.clone(), norm)),
            values(self.critics.q2.forward(s, a, norm)),
        ]
    }
}

/// μ(s′) of the current actor on the batch's next observations (smoothed with target noise if
/// configured), as data: no graph through the actor.
fn next_action(core: &mut Core, batch: &Batch) -> Tensor<2> {
    let plain_next = core.plain_tensor(&batch.next_obs, core.obs_dim);
    let mut next_action = core.actor.valid().forward(plain_next);
    if core.config.target_noise > 0.0 {
        next_action = core.smoothed(next_action, batch.size);
    }
    Tensor::<2>::from_data(next_action.into_data(), &core.device)
}
