//! DDPG (Lillicrap et al. 2016), and TD3 (Fujimoto et al. 2018) beside it, with burn 0.22 on
//! the flex CPU backend, single-threaded.
//!
//! Reading order: [`DdpgConfig`] (every hyperparameter, in `shared::ddpg_config`), [`replay`], [`noise`], [`networks`], then
//! [`Ddpg::update`] below, which is the whole algorithm (TD3 is three changes to it, each
//! marked). The control loop never touches burn: it runs [`PlainActor`], a plain-array copy of the
//! actor refreshed after each update.

pub mod networks;
pub mod noise;
pub mod replay;

pub use networks::{Actor, Critic, Norm, NormCritic, PlainActor, TwinNormCritic};
pub use shared::ddpg_config::{Algorithm, DdpgConfig, NoiseConfig};

use burn::module::{ModuleMapper, ModuleVisitor, Param};
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use noise::Noise;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use replay::{Batch, ReplayBuffer};
use std::path::Path;

/// A checkpoint that cannot be written or read, naming the file.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("checkpoint {path}: {message}")]
    Io { path: String, message: String },
    #[error("checkpoint {path} does not fit this agent: {message}")]
    Mismatch { path: String, message: String },
}

fn io(path: &Path, e: impl std::fmt::Display) -> CheckpointError {
    CheckpointError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// CrossQ's critics and their optimizer in a checkpoint (in place of DDPG's critic and the
/// targets).
const CROSSQ_CRITICS: &str = "crossq_critics.safetensors";
const CROSSQ_OPTIMIZER: &str = "crossq_critics_optimizer.bin";

/// Environment steps and updates of a learner, saved with its checkpoint.
#[derive(serde::Serialize, serde::Deserialize)]
struct Counters {
    steps: u64,
    updates: u64,
}

/// Losses of one update.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct UpdateStats {
    pub critic_loss: f32,
    pub actor_loss: f32,
}

/// The acting side of a DDPG controller, which every leg of a group runs: the actor's plain
/// copy, the exploration noise, and the warm-up of uniformly random actions.
pub struct Explorer {
    policy: PlainActor,
    noise: Noise,
    rng: ChaCha8Rng,
    warmup_left: usize,
}

impl Explorer {
    pub fn new(config: &DdpgConfig, policy: PlainActor, seed: u64) -> Explorer {
        Explorer {
            noise: Noise::new(config.noise, policy.act_dim(), seed ^ 0x006e_6f69_7365),
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x0061_6374),
            warmup_left: config.warmup_steps,
            policy,
        }
    }

    pub fn policy(&mut self) -> &mut PlainActor {
        &mut self.policy
    }

    /// No (more) warm-up: act with the policy from now on (a resumed run).
    pub fn skip_warmup(&mut self) {
        self.warmup_left = 0;
    }

    /// A new episode: restart the exploration noise.
    pub fn start_episode(&mut self) {
        self.noise.reset();
    }

    /// The action for `obs`: uniformly random during warm-up, else μ(obs) plus noise (when
    /// `explore`), clamped to [-1, 1]. Allocates nothing.
    pub fn act(&mut self, obs: &[f32], action: &mut [f32], explore: bool) {
        if explore && self.warmup_left > 0 {
            self.warmup_left -= 1;
            for a in action.iter_mut() {
                *a = self.rng.random_range(-1.0..=1.0);
            }
            return;
        }
        self.policy.forward(obs, action);
        if explore {
            self.noise.apply(action);
        }
        for a in action.iter_mut() {
            *a = a.clamp(-1.0, 1.0);
        }
    }
}

pub struct Ddpg {
    config: DdpgConfig,
    obs_dim: usize,
    act_dim: usize,
    /// The autodiff device of the online networks, and the plain one of targets and inputs.
    device: Device,
    plain: Device,
    actor: Actor,
    critic: Critic,
    actor_target: Actor,
    critic_target: Critic,
    actor_opt: ModuleOptimizer,
    critic_opt: ModuleOptimizer,
    /// TD3: the second critic, its target and its optimizer.
    twin: Option<Twin>,
    /// CrossQ: its two batch-renormalised critics (the DDPG critic and the targets are unused).
    crossq: Option<CrossQ>,
    explorer: Explorer,
    pub replay: ReplayBuffer,
    rng: ChaCha8Rng,
    batch: Batch,
    steps: u64,
    updates: u64,
    /// The actor's loss at its last update (TD3 skips it on most updates).
    last_actor_loss: f32,
    /// Started from another agent's networks: no random warm-up.
    skip_warmup: bool,
}

/// CrossQ's critics and their optimizer.
struct CrossQ {
    critics: TwinNormCritic,
    opt: ModuleOptimizer,
}

/// TD3's second critic.
struct Twin {
    critic: Critic,
    target: Critic,
    opt: ModuleOptimizer,
}

/// Collects the float parameters of a module as data (shape and values), in visiting order.
struct Collect(Vec<TensorData>);
impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        self.0.push(param.val().into_data());
    }
}

/// `target ← tau · online + (1 − tau) · target`, parameter by parameter in visiting order.
/// The targets live on the plain (non-autodiff) device, so no graph ever grows on them.
struct SoftUpdate {
    online: std::vec::IntoIter<TensorData>,
    tau: f32,
}
impl ModuleMapper for SoftUpdate {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        let online = self
            .online
            .next()
            .expect("target and online networks have the same parameters");
        let tau = self.tau;
        param.map(|t| {
            let online = Tensor::<D>::from_data(online, &t.device());
            t.mul_scalar(1.0 - tau).add(online.mul_scalar(tau))
        })
    }
}

fn soft_update<M: Module>(target: M, online: &M, tau: f32) -> M {
    let mut collect = Collect(Vec::new());
    online.visit(&mut collect);
    target.map(&mut SoftUpdate {
        online: collect.0.into_iter(),
        tau,
    })
}

fn flatten(data: Vec<TensorData>) -> Vec<f32> {
    data.into_iter()
        .flat_map(|d| d.try_to_vec::<f32>().expect("f32 parameters"))
        .collect()
}

/// The gradient of every float parameter of `module`, flattened in visiting order.
fn gradient_of<M: Module>(module: &M, grads: &burn::tensor::Gradients) -> Vec<f32> {
    struct Grad<'a>(&'a burn::tensor::Gradients, Vec<f32>);
    impl ModuleVisitor for Grad<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let g = param
                .val()
                .grad(self.0)
                .expect("every parameter has a gradient");
            self.1
                .extend(g.into_data().try_to_vec::<f32>().expect("f32 gradient"));
        }
    }
    let mut g = Grad(grads, Vec::new());
    module.visit(&mut g);
    g.1
}

/// A two-hidden-layer MLP's flattened parameters (`l1.w, l1.b, l2.w, l2.b, out.w, out.b`,
/// weights `[input][output]` as burn stores them) moved to new inputs and outputs:
/// `inputs[i] = Some(j)` takes old input j's weights for new input i, `None` zero weights;
/// `outputs` likewise (a new output gets zero weights and bias). Hidden layers are kept.
pub fn embed_mlp(
    old: &[f32],
    old_in: usize,
    hidden: usize,
    old_out: usize,
    inputs: &[Option<usize>],
    outputs: &[Option<usize>],
) -> Vec<f32> {
    let l1 = old_in * hidden + hidden;
    let l2 = hidden * hidden + hidden;
    assert_eq!(old.len(), l1 + l2 + hidden * old_out + old_out);
    let mut new = Vec::with_capacity(inputs.len() * hidden + l2 + (hidden + 1) * outputs.len());
    for i in inputs {
        match i {
            Some(j) => new.extend_from_slice(&old[j * hidden..(j + 1) * hidden]),
            None => new.extend(std::iter::repeat_n(0.0, hidden)),
        }
    }
    new.extend_from_slice(&old[old_in * hidden..l1 + l2]);
    let out = &old[l1 + l2..];
    for h in 0..hidden {
        let row = &out[h * old_out..(h + 1) * old_out];
        new.extend(outputs.iter().map(|o| o.map_or(0.0, |k| row[k])));
    }
    let bias = &out[hidden * old_out..];
    new.extend(outputs.iter().map(|o| o.map_or(0.0, |k| bias[k])));
    new
}

/// One Adam step of `critic` regressing Q(s, a) on `target`; the new critic and the loss.
fn critic_step(
    critic: Critic,
    opt: &mut ModuleOptimizer,
    lr: f64,
    (obs, action, target): (Tensor<2>, Tensor<2>, Tensor<2>),
) -> (Critic, f32) {
    let loss = critic
        .forward(obs, action)
        .sub(target)
        .powf_scalar(2.0)
        .mean();
    let value = loss.clone().into_scalar::<f32>();
    let grads = GradientsParams::from_grads(loss.backward(), &critic);
    (opt.step(lr, critic, grads), value)
}

/// `module` with its float parameters replaced by `values` (flattened in visiting order);
/// `grad`: the parameters take part in autodiff (online networks, not targets).
fn replace_parameters<M: Module>(module: M, values: &[f32], grad: bool) -> M {
    struct Set<'a>(&'a [f32], usize, bool);
    impl ModuleMapper for Set<'_> {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let (values, start, grad) = (self.0, self.1, self.2);
            let t = param.val();
            let n = t.shape().num_elements();
            self.1 += n;
            let data = TensorData::new(values[start..start + n].to_vec(), t.shape());
            let device = t.device();
            param.map(|_| {
                let t = Tensor::from_data(data, &device);
                if grad { t.require_grad() } else { t }
            })
        }
    }
    module.map(&mut Set(values, 0, grad))
}

fn set_parameters<M: Module>(module: M, values: &[f32]) -> M {
    replace_parameters(module, values, true)
}

fn set_plain_parameters<M: Module>(module: M, values: &[f32]) -> M {
    replace_parameters(module, values, false)
}

/// Makes this thread's float arithmetic flush subnormal results and inputs to zero (x86-64
/// FTZ and DAZ). Adam's second moment of a weight whose gradient stays zero (a dead ReLU unit)
/// decays by β₂ = 0.999 per update and spends some 16 000 updates in the subnormal range, where
/// every operation on it takes a slow microcode path: long trainings slowed down by a third
/// before this. Deterministic, and a no-op on other architectures.
pub fn flush_subnormals_to_zero() {
    #[cfg(target_arch = "x86_64")]
    {
        const FTZ: u32 = 1 << 15;
        const DAZ: u32 = 1 << 6;
        let mut csr = 0u32;
        // SAFETY: stmxcsr/ldmxcsr read and write this thread's SSE control register; setting
        // FTZ and DAZ changes only how subnormal floats are treated.
        unsafe {
            std::arch::asm!("stmxcsr [{}]", in(reg) &mut csr, options(nostack, preserves_flags));
            csr |= FTZ | DAZ;
            std::arch::asm!("ldmxcsr [{}]", in(reg) &csr, options(nostack, preserves_flags));
        }
    }
}

/// Adam as the config says (ε, β₁).
fn adam(config: &DdpgConfig) -> AdamConfig {
    AdamConfig::new()
        .with_epsilon(config.adam_epsilon)
        .with_beta_1(config.adam_beta1)
}

impl Ddpg {
    /// A new agent for `obs_dim` observations and `act_dim` actions in [-1, 1]. Sets the
    /// calling thread to flush subnormals to zero (see [`flush_subnormals_to_zero`]).
    pub fn new(config: DdpgConfig, obs_dim: usize, act_dim: usize, seed: u64) -> Ddpg {
        flush_subnormals_to_zero();
        let device = Device::flex().autodiff();
        device.seed(seed);
        let actor = Actor::new(obs_dim, act_dim, config.hidden, &device);
        let width = config.critic_width();
        let critic = Critic::new(obs_dim, act_dim, width, &device);
        let adam = adam(&config);
        let twin = (config.algorithm == Algorithm::Td3).then(|| {
            let critic = Critic::new(obs_dim, act_dim, width, &device);
            Twin {
                target: critic.valid(),
                critic,
                opt: adam.init(),
            }
        });
        let crossq = (config.algorithm == Algorithm::CrossQ).then(|| {
            let m = config.norm_momentum;
            CrossQ {
                critics: TwinNormCritic {
                    q1: NormCritic::new(obs_dim, act_dim, width, m, &device),
                    q2: NormCritic::new(obs_dim, act_dim, width, m, &device),
                },
                opt: adam.init(),
            }
        });
        Ddpg {
            twin,
            crossq,
            actor_target: actor.valid(),
            critic_target: critic.valid(),
            plain: Device::flex(),
            explorer: Explorer::new(&config, PlainActor::from_actor(&actor.valid()), seed),
            actor_opt: adam.init(),
            critic_opt: adam.init(),
            replay: ReplayBuffer::new(obs_dim, act_dim, config.buffer_capacity),
            rng: ChaCha8Rng::seed_from_u64(seed ^ 0x0072_6570_6c61_7900),
            batch: Batch::default(),
            steps: 0,
            updates: 0,
            last_actor_loss: 0.0,
            skip_warmup: false,
            actor,
            critic,
            device,
            obs_dim,
            act_dim,
            config,
        }
    }

    pub fn config(&self) -> &DdpgConfig {
        &self.config
    }

    pub fn dims(&self) -> (usize, usize) {
        (self.obs_dim, self.act_dim)
    }

    /// Environment steps observed and gradient updates made.
    pub fn counters(&self) -> (u64, u64) {
        (self.steps, self.updates)
    }

    /// The control loop's copy of the actor.
    pub fn policy(&mut self) -> &mut PlainActor {
        self.explorer.policy()
    }

    /// A new episode: restart the exploration noise.
    pub fn start_episode(&mut self) {
        self.explorer.start_episode();
    }

    /// The action for `obs` (see [`Explorer::act`]).
    pub fn act(&mut self, obs: &[f32], action: &mut [f32], explore: bool) {
        self.explorer.act(obs, action, explore);
    }

    /// Stores a transition and, once warm, runs `updates_per_step` updates.
    /// `terminal` means the episode ended in a terminal state; a time-out is not terminal.
    pub fn observe(
        &mut self,
        obs: &[f32],
        action: &[f32],
        reward: f32,
        next_obs: &[f32],
        terminal: bool,
    ) -> Option<UpdateStats> {
        self.store(obs, action, reward, next_obs, terminal);
        if !self.warm() {
            return None;
        }
        let mut stats = None;
        for _ in 0..self.config.updates_per_step {
            stats = Some(self.update());
        }
        stats
    }

    fn tensor(&self, values: &[f32], cols: usize) -> Tensor<2> {
        Tensor::from_data(
            TensorData::new(values.to_vec(), [values.len() / cols, cols]),
            &self.device,
        )
    }

    fn plain_tensor(&self, values: &[f32], cols: usize) -> Tensor<2> {
        Tensor::from_data(
            TensorData::new(values.to_vec(), [values.len() / cols, cols]),
            &self.plain,
        )
    }

    /// One update from a uniformly sampled batch: the critic (both, under TD3) always; the
    /// actor and the targets every update (DDPG) or every `policy_delay` updates (TD3).
    pub fn update(&mut self) -> UpdateStats {
        self.replay
            .sample(&mut self.rng, self.config.batch_size, &mut self.batch);
        if self.crossq.is_some() {
            return self.update_crossq();
        }
        let target = self.critic_targets_of_batch();
        let obs = self.tensor(&self.batch.obs, self.obs_dim);
        let action = self.tensor(&self.batch.action, self.act_dim);

        // Critic: regress Q(s, a) on the target (TD3: both critics, on the same target).
        let critic_lr = self.config.critic_lr;
        let critic_loss_value;
        (self.critic, critic_loss_value) = critic_step(
            self.critic.clone(),
            &mut self.critic_opt,
            critic_lr,
            (obs.clone(), action.clone(), target.clone()),
        );
        if let Some(twin) = &mut self.twin {
            (twin.critic, _) = critic_step(
                twin.critic.clone(),
                &mut twin.opt,
                critic_lr,
                (obs.clone(), action, target),
            );
        }
        self.updates += 1;
        // TD3 (change 3 of 3): the actor and the targets move every `policy_delay` updates.
        let delay = match self.config.algorithm {
            Algorithm::Ddpg => 1,
            Algorithm::Td3 | Algorithm::CrossQ => self.config.policy_delay as u64,
        };
        if !self.updates.is_multiple_of(delay) {
            return UpdateStats {
                critic_loss: critic_loss_value,
                actor_loss: self.last_actor_loss,
            };
        }

        // Actor: ascend Q(s, μ(s)) (the first critic's, under TD3). Only the actor's gradients
        // are kept, so the critic is not moved by this loss.
        let actor_loss = self
            .critic
            .forward(obs.clone(), self.actor.forward(obs))
            .mean()
            .neg();
        let actor_loss_value = actor_loss.clone().into_scalar::<f32>();
        let grads = GradientsParams::from_grads(actor_loss.backward(), &self.actor);
        self.actor = self
            .actor_opt
            .step(self.config.actor_lr, self.actor.clone(), grads);

        // Targets trail the online networks.
        let tau = self.config.tau;
        self.actor_target = soft_update(self.actor_target.clone(), &self.actor, tau);
        self.critic_target = soft_update(self.critic_target.clone(), &self.critic, tau);
        if let Some(twin) = &mut self.twin {
            twin.target = soft_update(twin.target.clone(), &twin.critic, tau);
        }

        *self.explorer.policy() = PlainActor::from_actor(&self.actor.valid());
        self.last_actor_loss = actor_loss_value;
        UpdateStats {
            critic_loss: critic_loss_value,
            actor_loss: actor_loss_value,
        }
    }

    /// CrossQ's update on the sampled batch: both critics regress Q(s, a) on
    /// r + γ (1 − terminal) min Q(s', μ(s')), where (s, a) and (s', μ(s')) pass the critics as
    /// one batch (training mode: the same batch statistics normalise both), the next values
    /// held constant; no target networks. Every `policy_delay` updates the actor ascends the
    /// smaller critic in evaluation mode (running statistics).
    fn update_crossq(&mut self) -> UpdateStats {
        let b = self.batch.size;
        let obs = self.tensor(&self.batch.obs, self.obs_dim);
        let action = self.tensor(&self.batch.action, self.act_dim);
        let next_obs = self.tensor(&self.batch.next_obs, self.obs_dim);
        let reward = self.tensor(&self.batch.reward, 1);
        let not_terminal = self.tensor(&self.batch.terminal, 1).neg().add_scalar(1.0);
        let next_action = self.crossq_next_action(b);
        let crossq = self.crossq.as_mut().expect("a CrossQ agent");
        let renorm = self.updates >= self.config.renorm_warmup;
        let norm = Norm::Train { renorm };
        let all_obs = Tensor::cat(vec![obs.clone(), next_obs], 0);
        let all_action = Tensor::cat(vec![action, next_action], 0);
        let critics = crossq.critics.clone();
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
            .add(not_terminal.mul(next_q).mul_scalar(self.config.gamma))
            .detach();
        let loss = q1
            .narrow(0, 0, b)
            .sub(target.clone())
            .powf_scalar(2.0)
            .mean()
            .add(q2.narrow(0, 0, b).sub(target).powf_scalar(2.0).mean());
        let critic_loss = 0.5 * loss.clone().into_scalar::<f32>();
        let grads = GradientsParams::from_grads(loss.backward(), &critics);
        crossq.critics = crossq.opt.step(self.config.critic_lr, critics, grads);
        self.updates += 1;
        if !self.updates.is_multiple_of(self.config.policy_delay as u64) {
            return UpdateStats {
                critic_loss,
                actor_loss: self.last_actor_loss,
            };
        }
        let actor_loss = self.crossq_actor_step(obs);
        UpdateStats {
            critic_loss,
            actor_loss,
        }
    }

    /// CrossQ: μ(s') of the current actor on the batch's next observations (smoothed with
    /// target noise if configured), as data: no graph through the actor.
    fn crossq_next_action(&mut self, b: usize) -> Tensor<2> {
        let plain_next = self.plain_tensor(&self.batch.next_obs, self.obs_dim);
        let mut next_action = self.actor.valid().forward(plain_next);
        if self.config.target_noise > 0.0 {
            next_action = self.smoothed(next_action, b);
        }
        Tensor::<2>::from_data(next_action.into_data(), &self.device)
    }

    /// CrossQ's actor step: ascend the smaller critic (evaluation mode) at `obs`; the loss.
    fn crossq_actor_step(&mut self, obs: Tensor<2>) -> f32 {
        let critics = &self.crossq.as_ref().expect("a CrossQ agent").critics;
        let pi = self.actor.forward(obs.clone());
        let actor_loss = critics
            .q1
            .forward(obs.clone(), pi.clone(), Norm::Eval)
            .min_pair(critics.q2.forward(obs, pi, Norm::Eval))
            .mean()
            .neg();
        let actor_loss_value = actor_loss.clone().into_scalar::<f32>();
        let grads = GradientsParams::from_grads(actor_loss.backward(), &self.actor);
        self.actor = self
            .actor_opt
            .step(self.config.actor_lr, self.actor.clone(), grads);
        *self.explorer.policy() = PlainActor::from_actor(&self.actor.valid());
        self.last_actor_loss = actor_loss_value;
        actor_loss_value
    }

    /// CrossQ: the critics' values Q₁(s, a), Q₂(s, a) in `norm` mode (checking the
    /// normalisation on a constructed batch; a training-mode call moves the running
    /// statistics as an update would).
    pub fn crossq_values(
        &self,
        obs: &[f32],
        action: &[f32],
        norm: Norm,
    ) -> Option<(Vec<f32>, Vec<f32>)> {
        let c = &self.crossq.as_ref()?.critics;
        let (s, a) = (
            self.tensor(obs, self.obs_dim),
            self.tensor(action, self.act_dim),
        );
        let values = |t: Tensor<2>| t.into_data().try_to_vec::<f32>().expect("f32 values");
        Some((
            values(c.q1.forward(s.clone(), a.clone(), norm)),
            values(c.q2.forward(s, a, norm)),
        ))
    }

    /// Target policy smoothing (TD3, CrossQ): `rows` next actions (plain device) plus Gaussian
    /// noise of `target_noise`, clipped at `target_noise_clip`, within [-1, 1].
    fn smoothed(&mut self, action: Tensor<2>, rows: usize) -> Tensor<2> {
        let (sigma, clip) = (self.config.target_noise, self.config.target_noise_clip);
        let normal = rand_distr::Normal::new(0.0f32, sigma).expect("a valid sigma");
        let noise: Vec<f32> = (0..rows * self.act_dim)
            .map(|_| rand_distr::Distribution::sample(&normal, &mut self.rng).clamp(-clip, clip))
            .collect();
        action
            .add(self.plain_tensor(&noise, self.act_dim))
            .clamp(-1.0, 1.0)
    }

    /// The critics' regression targets for the sampled batch:
    /// r + γ (1 − terminal) Q'(s', μ'(s')), where TD3 takes the smaller of its two target
    /// critics and adds clipped noise to μ'(s'). The targets run on the plain device (no
    /// graph); a time-out is not terminal and bootstraps.
    fn critic_targets_of_batch(&mut self) -> Tensor<2> {
        let b = &self.batch;
        let reward = self.tensor(&b.reward, 1);
        let not_terminal = self.tensor(&b.terminal, 1).neg().add_scalar(1.0);
        let next_obs = self.plain_tensor(&b.next_obs, self.obs_dim);
        let mut next_action = self.actor_target.forward(next_obs.clone());
        if self.twin.is_some() && self.config.target_noise > 0.0 {
            // TD3 (change 1 of 3): target policy smoothing.
            next_action = self.smoothed(next_action, b.size);
        }
        let mut next_q = self
            .critic_target
            .forward(next_obs.clone(), next_action.clone());
        if let Some(twin) = &self.twin {
            // TD3 (change 2 of 3): the smaller of the twin target critics.
            next_q = next_q.min_pair(twin.target.forward(next_obs, next_action));
        }
        let next_q = Tensor::<2>::from_data(next_q.into_data(), &self.device);
        reward
            .add(not_terminal.mul(next_q).mul_scalar(self.config.gamma))
            .detach()
    }

    /// The critics' regression targets for `batch`, as [`Ddpg::update`] computes them (for
    /// checking them on a constructed batch).
    pub fn critic_targets(&mut self, batch: &Batch) -> Vec<f32> {
        self.batch = batch.clone();
        let t = self.critic_targets_of_batch();
        t.into_data().try_to_vec::<f32>().expect("f32 targets")
    }

    /// Q'₁(s, a) and, under TD3, Q'₂(s, a) of the target critics.
    pub fn target_critic_values(
        &self,
        obs: &[f32],
        action: &[f32],
    ) -> (Vec<f32>, Option<Vec<f32>>) {
        let (s, a) = (
            self.plain_tensor(obs, self.obs_dim),
            self.plain_tensor(action, self.act_dim),
        );
        let values = |t: Tensor<2>| t.into_data().try_to_vec::<f32>().expect("f32 values");
        let q1 = values(self.critic_target.forward(s.clone(), a.clone()));
        let q2 = self.twin.as_ref().map(|t| values(t.target.forward(s, a)));
        (q1, q2)
    }

    /// The target actor's action μ'(s) (no smoothing noise).
    pub fn target_actions(&self, obs: &[f32]) -> Vec<f32> {
        let s = self.plain_tensor(obs, self.obs_dim);
        let a = self.actor_target.forward(s);
        a.into_data().try_to_vec::<f32>().expect("f32 actions")
    }

    /// The critic's loss on a batch (regressed on the batch's rewards) and its gradient with
    /// respect to every critic parameter, flattened in visiting order (for the gradient check).
    pub fn critic_loss_and_gradient(&self, batch: &Batch) -> (f32, Vec<f32>) {
        let obs = self.tensor(&batch.obs, self.obs_dim);
        let action = self.tensor(&batch.action, self.act_dim);
        let target = self.tensor(&batch.reward, 1);
        let loss = self
            .critic
            .forward(obs, action)
            .sub(target)
            .powf_scalar(2.0)
            .mean();
        let value = loss.clone().into_scalar::<f32>();
        (value, gradient_of(&self.critic, &loss.backward()))
    }

    /// The actor's loss −Q(s, μ(s)) on a batch and its gradient with respect to every actor
    /// parameter, flattened in visiting order (for the gradient check).
    pub fn actor_loss_and_gradient(&self, batch: &Batch) -> (f32, Vec<f32>) {
        let obs = self.tensor(&batch.obs, self.obs_dim);
        let loss = self
            .critic
            .forward(obs.clone(), self.actor.forward(obs))
            .mean()
            .neg();
        let value = loss.clone().into_scalar::<f32>();
        (value, gradient_of(&self.actor, &loss.backward()))
    }

    /// The critic's parameters, flattened in visiting order.
    pub fn critic_parameters(&self) -> Vec<f32> {
        let mut c = Collect(Vec::new());
        self.critic.visit(&mut c);
        flatten(c.0)
    }

    /// The actor's parameters, flattened in visiting order.
    pub fn actor_parameters(&self) -> Vec<f32> {
        let mut c = Collect(Vec::new());
        self.actor.visit(&mut c);
        flatten(c.0)
    }

    /// Replaces the actor's parameters (flattened in visiting order).
    pub fn set_actor_parameters(&mut self, values: &[f32]) {
        self.actor = set_parameters(self.actor.clone(), values);
        *self.explorer.policy() = PlainActor::from_actor(&self.actor.valid());
    }

    /// Replaces the critic's parameters (flattened in visiting order).
    pub fn set_critic_parameters(&mut self, values: &[f32]) {
        self.critic = set_parameters(self.critic.clone(), values);
    }

    /// Stores a transition without updating (a leader pooling its group's experience).
    pub fn store(
        &mut self,
        obs: &[f32],
        action: &[f32],
        reward: f32,
        next_obs: &[f32],
        terminal: bool,
    ) {
        self.replay.push(obs, action, reward, next_obs, terminal);
        self.steps += 1;
    }

    /// Whether updates may begin: the warm-up transitions are in and a batch is available.
    /// (Counted in transitions stored, so a warm-up longer than the buffer still ends.)
    pub fn warm(&self) -> bool {
        let warmup = if self.skip_warmup {
            0
        } else {
            self.config.warmup_steps
        };
        self.steps as usize >= warmup.max(self.config.batch_size)
    }

    /// Starts this agent from `old`'s networks (same hidden size) under new inputs and actions:
    /// `inputs[i] = Some(j)` gives new input i the weights of old input j, `None` gives it zero
    /// weights; the same for `actions` (a new action gets zero weights and bias, so it starts
    /// at 0, the held pose). An agent started this way acts exactly as `old` on the actions they
    /// share, and needs no random warm-up: it updates once a batch of new experience is in.
    pub fn embed_from(&mut self, old: &Ddpg, inputs: &[Option<usize>], actions: &[Option<usize>]) {
        let hidden = self.config.hidden;
        let width = self.config.critic_width();
        assert_eq!(
            (old.config.hidden, old.config.critic_width()),
            (hidden, width),
            "embedding needs equal hidden sizes"
        );
        assert_eq!(inputs.len(), self.obs_dim);
        assert_eq!(actions.len(), self.act_dim);
        let critic_inputs: Vec<Option<usize>> = inputs
            .iter()
            .copied()
            .chain(actions.iter().map(|a| a.map(|a| a + old.obs_dim)))
            .collect();
        let actor = |p: &[f32]| embed_mlp(p, old.obs_dim, hidden, old.act_dim, inputs, actions);
        let critic = |p: &[f32]| {
            embed_mlp(
                p,
                old.obs_dim + old.act_dim,
                width,
                1,
                &critic_inputs,
                &[Some(0)],
            )
        };
        if self.crossq.is_some() {
            // CrossQ's critics are not plain MLPs: they start afresh; the actor carries over.
            self.set_actor_parameters(&actor(&old.actor_parameters()));
            self.skip_warmup = true;
            self.explorer.skip_warmup();
            return;
        }
        self.set_actor_parameters(&actor(&old.actor_parameters()));
        self.set_critic_parameters(&critic(&old.critic_parameters()));
        let flat = |m: &dyn Fn(&mut Collect)| {
            let mut c = Collect(Vec::new());
            m(&mut c);
            flatten(c.0)
        };
        let actor_target = actor(&flat(&|c| old.actor_target.visit(c)));
        let critic_target = critic(&flat(&|c| old.critic_target.visit(c)));
        self.actor_target = set_plain_parameters(self.actor_target.clone(), &actor_target);
        self.critic_target = set_plain_parameters(self.critic_target.clone(), &critic_target);
        if let Some(twin) = &mut self.twin {
            // From the old twin if it had one, else from its only critic.
            let (online, target) = match &old.twin {
                Some(t) => (flat(&|c| t.critic.visit(c)), flat(&|c| t.target.visit(c))),
                None => (
                    old.critic_parameters(),
                    flat(&|c| old.critic_target.visit(c)),
                ),
            };
            twin.critic = set_parameters(twin.critic.clone(), &critic(&online));
            twin.target = set_plain_parameters(twin.target.clone(), &critic(&target));
        }
        self.skip_warmup = true;
        self.explorer.skip_warmup();
    }

    /// Writes `actor.safetensors`, `critic.safetensors` (and their targets; TD3 also
    /// `critic2.safetensors` and its target; CrossQ instead of the critic and the targets
    /// `crossq_critics.safetensors`) and the optimizers' states into `dir`.
    pub fn save(&self, dir: &Path) -> Result<(), CheckpointError> {
        self.write(dir, true)
    }

    /// The four networks of [`Ddpg::save`] only (what a policy switch hands on).
    pub fn save_networks(&self, dir: &Path) -> Result<(), CheckpointError> {
        self.write(dir, false)
    }

    fn write(&self, dir: &Path, with_state: bool) -> Result<(), CheckpointError> {
        fn save_into<M: Module + ModuleSnapshot>(
            module: &M,
            path: &Path,
        ) -> Result<(), CheckpointError> {
            // A checkpoint replaces the previous one of the run.
            let mut store = SafetensorsStore::from_file(path).overwrite(true);
            module
                .valid()
                .save_into(&mut store)
                .map_err(|e| io(path, e))
        }
        std::fs::create_dir_all(dir).map_err(|e| io(dir, e))?;
        save_into(&self.actor, &dir.join("actor.safetensors"))?;
        if let Some(crossq) = &self.crossq {
            save_into(&crossq.critics, &dir.join(CROSSQ_CRITICS))?;
        } else {
            save_into(&self.critic, &dir.join("critic.safetensors"))?;
            save_into(&self.actor_target, &dir.join("actor_target.safetensors"))?;
            save_into(&self.critic_target, &dir.join("critic_target.safetensors"))?;
        }
        if let Some(twin) = &self.twin {
            save_into(&twin.critic, &dir.join("critic2.safetensors"))?;
            save_into(&twin.target, &dir.join("critic2_target.safetensors"))?;
        }
        if !with_state {
            return Ok(());
        }
        let replay = dir.join("replay.bin");
        self.replay.save(&replay).map_err(|e| io(&replay, e))?;
        let counters = dir.join("counters.json");
        let json = serde_json::to_string(&Counters {
            steps: self.steps,
            updates: self.updates,
        })
        .expect("counters serialize");
        std::fs::write(&counters, json).map_err(|e| io(&counters, e))?;
        let twin_opt = self
            .twin
            .as_ref()
            .map(|t| ("critic2_optimizer.bin", &t.opt));
        let critic_opt = match &self.crossq {
            Some(c) => (CROSSQ_OPTIMIZER, &c.opt),
            None => ("critic_optimizer.bin", &self.critic_opt),
        };
        for (name, opt) in [("actor_optimizer.bin", &self.actor_opt), critic_opt]
            .into_iter()
            .chain(twin_opt)
        {
            let path = dir.join(name);
            opt.save(&path).map_err(|e| io(&path, format!("{e:?}")))?;
        }
        Ok(())
    }

    /// Loads what [`Ddpg::save`] wrote. Shapes that do not fit this agent are refused.
    pub fn load(&mut self, dir: &Path) -> Result<(), CheckpointError> {
        self.read(dir, true)
    }

    /// Loads what [`Ddpg::save_networks`] wrote.
    pub fn load_networks(&mut self, dir: &Path) -> Result<(), CheckpointError> {
        self.read(dir, false)
    }

    fn read(&mut self, dir: &Path, with_state: bool) -> Result<(), CheckpointError> {
        load_into(&mut self.actor, &dir.join("actor.safetensors"))?;
        if let Some(crossq) = &mut self.crossq {
            load_into(&mut crossq.critics, &dir.join(CROSSQ_CRITICS))?;
        } else {
            load_into(&mut self.critic, &dir.join("critic.safetensors"))?;
            load_into(
                &mut self.actor_target,
                &dir.join("actor_target.safetensors"),
            )?;
            load_into(
                &mut self.critic_target,
                &dir.join("critic_target.safetensors"),
            )?;
        }
        if let Some(twin) = &mut self.twin {
            load_into(&mut twin.critic, &dir.join("critic2.safetensors"))?;
            load_into(&mut twin.target, &dir.join("critic2_target.safetensors"))?;
        }
        *self.explorer.policy() = PlainActor::from_actor(&self.actor.valid());
        if with_state {
            self.read_optimizers(dir)?;
        }
        Ok(())
    }

    /// The optimizers' states of a checkpoint in `dir`.
    fn read_optimizers(&mut self, dir: &Path) -> Result<(), CheckpointError> {
        let adam = adam(&self.config);
        let actor_opt = dir.join("actor_optimizer.bin");
        self.actor_opt = adam
            .init()
            .load(&actor_opt)
            .map_err(|e| io(&actor_opt, format!("{e:?}")))?;
        let load_opt = |name: &str| {
            let path = dir.join(name);
            adam.init()
                .load(&path)
                .map_err(|e| io(&path, format!("{e:?}")))
        };
        match &mut self.crossq {
            Some(c) => c.opt = load_opt(CROSSQ_OPTIMIZER)?,
            None => self.critic_opt = load_opt("critic_optimizer.bin")?,
        }
        if let Some(twin) = &mut self.twin {
            let path = dir.join("critic2_optimizer.bin");
            twin.opt = adam
                .init()
                .load(&path)
                .map_err(|e| io(&path, format!("{e:?}")))?;
        }
        Ok(())
    }
}

/// Loads a module's tensors from the safetensors file `path`; every tensor must fit.
fn load_into<M: Module + ModuleSnapshot>(
    module: &mut M,
    path: &Path,
) -> Result<(), CheckpointError> {
    if !path.is_file() {
        return Err(io(path, "missing"));
    }
    let mut store = SafetensorsStore::from_file(path);
    let result = module
        .load_from(&mut store)
        .map_err(|e| CheckpointError::Mismatch {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
    if !result.errors.is_empty() || !result.missing.is_empty() {
        return Err(CheckpointError::Mismatch {
            path: path.display().to_string(),
            message: format!("{result:?}"),
        });
    }
    Ok(())
}

impl Ddpg {
    /// [`Ddpg::load`] plus the replay buffer and the step and update counters: training goes on
    /// where the checkpoint left it.
    pub fn resume(&mut self, dir: &Path) -> Result<(), CheckpointError> {
        self.load(dir)?;
        let replay = dir.join("replay.bin");
        self.replay
            .load(&replay)
            .map_err(|message| CheckpointError::Mismatch {
                path: replay.display().to_string(),
                message: message.to_string(),
            })?;
        let counters = dir.join("counters.json");
        let text = std::fs::read_to_string(&counters).map_err(|e| io(&counters, e))?;
        let c: Counters = serde_json::from_str(&text).map_err(|e| io(&counters, e))?;
        self.steps = c.steps;
        self.updates = c.updates;
        Ok(())
    }
}

#[cfg(test)]
mod tests;
