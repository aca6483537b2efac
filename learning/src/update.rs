//! What the three algorithms' updates share, below them and the [`Agent`](crate::Agent) that
//! dispatches to them: [`Core`] (the actor, its optimizer, the devices and the random stream
//! of batches and target noise), what one update did ([`Step`]), a critic's Adam step, and
//! another agent's networks moved for a policy switch ([`Embedded`]).

use crate::networks::{Actor, Critic};
use crate::params::set_plain_parameters;
use crate::replay::Batch;
use burn::optim::{GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use rand_chacha::ChaCha8Rng;
use shared::ddpg_config::DdpgConfig;

/// What every algorithm's update works with: the config, the devices, the actor and its
/// optimizer, and the random stream of the batches and the target noise.
pub(crate) struct Core {
    pub config: DdpgConfig,
    pub obs_dim: usize,
    pub act_dim: usize,
    /// The autodiff device of the online networks, and the plain one of targets and inputs.
    pub device: Device,
    pub plain: Device,
    pub actor: Actor,
    pub actor_opt: ModuleOptimizer,
    pub rng: ChaCha8Rng,
}

/// What one update did: the critics' loss, and the actor's when the actor moved.
pub(crate) struct Step {
    pub critic_loss: f32,
    pub actor_loss: Option<f32>,
}

impl Core {
    /// `values` as rows of `cols` on the autodiff device.
    pub fn tensor(&self, values: &[f32], cols: usize) -> Tensor<2> {
        Tensor::from_data(
            TensorData::new(values.to_vec(), [values.len() / cols, cols]),
            &self.device,
        )
    }

    /// `values` as rows of `cols` on the plain device (targets: no graph).
    pub fn plain_tensor(&self, values: &[f32], cols: usize) -> Tensor<2> {
        Tensor::from_data(
            TensorData::new(values.to_vec(), [values.len() / cols, cols]),
            &self.plain,
        )
    }

    /// One Adam step of the actor down `loss` (only the actor moves); the loss.
    pub fn actor_step(&mut self, loss: Tensor<1>) -> f32 {
        let value = loss.clone().into_scalar::<f32>();
        let grads = GradientsParams::from_grads(loss.backward(), &self.actor);
        self.actor = self
            .actor_opt
            .step(self.config.actor_lr, self.actor.clone(), grads);
        value
    }

    /// Target policy smoothing (TD3, CrossQ): `rows` next actions (plain device) plus Gaussian
    /// noise of `target_noise`, clipped at `target_noise_clip`, within [-1, 1].
    pub fn smoothed(&mut self, action: Tensor<2>, rows: usize) -> Tensor<2> {
        let (sigma, clip) = (self.config.target_noise, self.config.target_noise_clip);
        let normal = rand_distr::Normal::new(0.0f32, sigma).expect("a valid sigma");
        let noise: Vec<f32> = (0..rows * self.act_dim)
            .map(|_| rand_distr::Distribution::sample(&normal, &mut self.rng).clamp(-clip, clip))
            .collect();
        action
            .add(self.plain_tensor(&noise, self.act_dim))
            .clamp(-1.0, 1.0)
    }

    /// The regression target r + γ (1 − terminal) · `next_q` of `batch`, where `next_q` is
    /// Q(s′, ·) on the plain device: a time-out is not terminal and bootstraps.
    pub fn td_target(&self, batch: &Batch, next_q: Tensor<2>) -> Tensor<2> {
        let reward = self.tensor(&batch.reward, 1);
        let not_terminal = self.tensor(&batch.terminal, 1).neg().add_scalar(1.0);
        let next_q = Tensor::<2>::from_data(next_q.into_data(), &self.device);
        reward
            .add(not_terminal.mul(next_q).mul_scalar(self.config.gamma))
            .detach()
    }
}

/// The mean squared error of `critic`'s Q(obs, action) against `target`.
pub(crate) fn critic_loss(
    critic: &Critic,
    obs: Tensor<2>,
    action: Tensor<2>,
    target: Tensor<2>,
) -> Tensor<1> {
    critic
        .forward(obs, action)
        .sub(target)
        .powf_scalar(2.0)
        .mean()
}

/// One Adam step at `lr` of `critic` regressing Q(obs, action) on `target`; the new critic
/// and the loss.
pub(crate) fn critic_step(
    critic: Critic,
    opt: &mut ModuleOptimizer,
    lr: f64,
    obs: Tensor<2>,
    action: Tensor<2>,
    target: Tensor<2>,
) -> (Critic, f32) {
    let loss = critic_loss(&critic, obs, action, target);
    let value = loss.clone().into_scalar::<f32>();
    let grads = GradientsParams::from_grads(loss.backward(), &critic);
    (opt.step(lr, critic, grads), value)
}

/// Another agent's target actor and plain-MLP critics (online, target), moved to this one's
/// inputs and actions (see [`Agent::embed_from`]).
pub(crate) struct Embedded {
    pub actor_target: Vec<f32>,
    pub critics: Vec<(Vec<f32>, Vec<f32>)>,
}

impl Embedded {
    /// Critic `k`'s parameters (online, target): the second of a single critic is the first.
    pub fn critic(&self, k: usize) -> Option<&(Vec<f32>, Vec<f32>)> {
        self.critics.get(k).or(self.critics.first())
    }

    /// `target` with the moved target actor's parameters.
    pub fn actor_target(&self, target: Actor) -> Actor {
        set_plain_parameters(target, &self.actor_target)
    }
}
