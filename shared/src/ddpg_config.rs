//! Every DDPG (and TD3) hyperparameter, with its default, in one struct (saved with each run).

use crate::config::{ConfigError, ensure};
use crate::messages::MAX_PARAMS;
use crate::policy::PolicyKind;
use serde::{Deserialize, Serialize};

/// Exploration noise added to the actor's action while training.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", tag = "kind")]
pub enum NoiseConfig {
    /// Independent Gaussian noise, standard deviation `sigma` (in units of the action range).
    Gaussian { sigma: f32 },
    /// Ornstein-Uhlenbeck noise: `dx = theta (0 - x) dt + sigma sqrt(dt) N(0, 1)`, `dt` = 1.
    OrnsteinUhlenbeck { theta: f32, sigma: f32 },
}

/// The actor-critic algorithm of the learners.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Algorithm {
    /// DDPG (Lillicrap et al. 2016): the paper's.
    #[default]
    Ddpg,
    /// TD3 (Fujimoto et al. 2018): twin critics whose minimum is the target, the actor and the
    /// targets updated every `policy_delay` critic updates, and clipped noise on the target
    /// action (`target_noise`, `target_noise_clip`).
    Td3,
    /// CrossQ (Bhatt et al. 2024) on TD3's deterministic actor: two critics with batch
    /// renormalisation (`critic_hidden` wide) trained on (s, a) and (s', μ(s')) in one batch,
    /// no target networks, the actor every `policy_delay` updates on the smaller critic; use
    /// with `adam_beta1 = 0.5`.
    #[serde(rename = "crossq")]
    CrossQ,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DdpgConfig {
    /// `ddpg` or `td3`.
    pub algorithm: Algorithm,
    /// Width of the two hidden layers of actor and critic.
    pub hidden: usize,
    pub actor_lr: f64,
    pub critic_lr: f64,
    /// Adam's epsilon (burn's default is 1e-5; PyTorch's and the DDPG paper's 1e-8).
    pub adam_epsilon: f32,
    /// Discount factor.
    pub gamma: f32,
    /// Soft-update rate of the target networks: `target ← tau · online + (1 − tau) · target`.
    pub tau: f32,
    /// Transitions per gradient update.
    pub batch_size: usize,
    /// Capacity of the replay buffer (allocated once, in full).
    pub buffer_capacity: usize,
    /// Transitions with uniformly random actions before the actor acts and updates begin.
    pub warmup_steps: usize,
    /// Gradient updates per environment step once warm.
    pub updates_per_step: usize,
    pub noise: NoiseConfig,
    /// TD3: critic updates per actor (and target) update.
    pub policy_delay: usize,
    /// TD3: standard deviation of the Gaussian noise on the target action, and its clip
    /// (in units of the action range).
    pub target_noise: f32,
    pub target_noise_clip: f32,
    /// Width of the critics' hidden layers (0: `hidden`). The actor's width stays `hidden`,
    /// since it travels on the bus.
    pub critic_hidden: usize,
    /// Adam's β₁ for every network (CrossQ's recipe: 0.5).
    pub adam_beta1: f32,
    /// CrossQ: updates with plain batch normalisation before renormalisation starts.
    pub renorm_warmup: u64,
    /// CrossQ: weight of a batch's statistics in the running ones.
    pub norm_momentum: f64,
}

impl Default for DdpgConfig {
    fn default() -> Self {
        DdpgConfig {
            hidden: 64,
            actor_lr: 1e-3,
            critic_lr: 1e-3,
            adam_epsilon: 1e-8,
            gamma: 0.99,
            tau: 0.005,
            batch_size: 64,
            buffer_capacity: 100_000,
            warmup_steps: 1000,
            updates_per_step: 1,
            noise: NoiseConfig::Gaussian { sigma: 0.1 },
            algorithm: Algorithm::Ddpg,
            policy_delay: 2,
            target_noise: 0.2,
            target_noise_clip: 0.5,
            critic_hidden: 0,
            adam_beta1: 0.9,
            renorm_warmup: 10_000,
            norm_momentum: 0.01,
        }
    }
}

impl DdpgConfig {
    /// The critics' hidden width.
    pub fn critic_width(&self) -> usize {
        match self.critic_hidden {
            0 => self.hidden,
            w => w,
        }
    }

    /// Checks every field; `clock`: features the walk posing (phase clock, yaw) adds to every
    /// observation.
    pub fn validate(&self, prefix: &str, clock: usize) -> Result<(), ConfigError> {
        let f = |n: &str| format!("{prefix}{n}");
        // A leader sends its actor to its members in one `PolicyWeights` message.
        let largest = PolicyKind::ALL
            .into_iter()
            .filter(|&p| p.legs_decide())
            .map(|p| actor_parameters(p, self.hidden, clock))
            .max()
            .unwrap_or(0);
        ensure(
            self.hidden > 0 && largest <= MAX_PARAMS,
            &f("hidden"),
            format!(
                "must be in 1..={}: a leg's actor travels on the bus, at most {MAX_PARAMS} \
                 parameters for the largest per-leg policy (hidden {} has {largest})",
                max_hidden(clock),
                self.hidden
            ),
        )?;
        self.validate_optimizer(&f)?;
        self.validate_sizes(&f)?;
        self.validate_noise(&f)
    }

    /// Learning rates, discount, soft updates, Adam and batch renormalisation.
    fn validate_optimizer(&self, f: &dyn Fn(&str) -> String) -> Result<(), ConfigError> {
        for (name, v) in [("actor_lr", self.actor_lr), ("critic_lr", self.critic_lr)] {
            ensure(
                v.is_finite() && v > 0.0 && v <= 1.0,
                &f(name),
                format!("must be in (0, 1], got {v}"),
            )?;
        }
        let unit = |v: f32| v.is_finite() && v > 0.0 && v <= 1.0;
        ensure(
            self.gamma.is_finite() && (0.0..=1.0).contains(&self.gamma),
            &f("gamma"),
            "must be in [0, 1]",
        )?;
        ensure(unit(self.tau), &f("tau"), "must be in (0, 1]")?;
        ensure(
            self.adam_epsilon.is_finite() && self.adam_epsilon > 0.0,
            &f("adam_epsilon"),
            "must be positive",
        )?;
        ensure(
            self.adam_beta1.is_finite() && (0.0..1.0).contains(&self.adam_beta1),
            &f("adam_beta1"),
            "must be in [0, 1)",
        )?;
        let momentum = self.norm_momentum;
        ensure(
            momentum.is_finite() && momentum > 0.0 && momentum <= 1.0,
            &f("norm_momentum"),
            "must be in (0, 1]",
        )
    }

    /// Updates per step, batch, buffer, policy delay and critic width.
    fn validate_sizes(&self, f: &dyn Fn(&str) -> String) -> Result<(), ConfigError> {
        ensure(
            (1..=1000).contains(&self.updates_per_step),
            &f("updates_per_step"),
            "must be in 1..=1000",
        )?;
        ensure(
            self.batch_size > 0 && self.batch_size <= self.buffer_capacity,
            &f("batch_size"),
            "must be in 1..=buffer_capacity",
        )?;
        ensure(
            self.buffer_capacity <= 10_000_000,
            &f("buffer_capacity"),
            "must be at most 10 000 000",
        )?;
        ensure(
            (1..=100).contains(&self.policy_delay),
            &f("policy_delay"),
            "must be in 1..=100",
        )?;
        ensure(
            self.critic_hidden <= 4096,
            &f("critic_hidden"),
            "must be at most 4096 (0: hidden)",
        )
    }

    /// Exploration noise and TD3's target noise.
    fn validate_noise(&self, f: &dyn Fn(&str) -> String) -> Result<(), ConfigError> {
        for (name, v) in [
            ("target_noise", self.target_noise),
            ("target_noise_clip", self.target_noise_clip),
        ] {
            ensure(
                v.is_finite() && (0.0..=2.0).contains(&v),
                &f(name),
                format!("must be in [0, 2] (action units), got {v}"),
            )?;
        }
        let sigma_ok = |s: f32| s.is_finite() && s >= 0.0;
        match self.noise {
            NoiseConfig::Gaussian { sigma } => {
                ensure(sigma_ok(sigma), &f("noise.sigma"), "must be non-negative")
            }
            NoiseConfig::OrnsteinUhlenbeck { theta, sigma } => ensure(
                sigma_ok(sigma) && theta.is_finite() && theta > 0.0 && theta <= 1.0,
                &f("noise"),
                "theta must be in (0, 1] and sigma non-negative",
            ),
        }
    }
}

/// Parameters of a per-leg actor under `policy` (two hidden layers of `hidden`), with `clock`
/// extra features (phase clock, yaw).
fn actor_parameters(policy: PolicyKind, hidden: usize, clock: usize) -> usize {
    let (obs, act) = policy.policy().dims(false);
    let obs = obs + clock;
    obs * hidden + hidden + hidden * hidden + hidden + hidden * act + act
}

/// The widest hidden layers whose every per-leg actor (with `clock` extra features) fits
/// one `PolicyWeights` message.
pub fn max_hidden(clock: usize) -> usize {
    (1..=4096)
        .take_while(|&h| {
            PolicyKind::ALL
                .into_iter()
                .filter(|&p| p.legs_decide())
                .all(|p| actor_parameters(p, h, clock) <= MAX_PARAMS)
        })
        .last()
        .unwrap_or(0)
}
