//! The agent a [`Learner`](crate::Learner) trains: what DDPG, TD3 and CrossQ share (the
//! actor and its optimizer, the control loop's copy of it with the exploration, the replay
//! buffer and the batches drawn from it) and one algorithm's critics, each in a file of its own:
//! [`ddpg`](crate::ddpg), [`td3`](crate::td3), [`crossq`](crate::crossq). burn 0.22 on the flex
//! CPU backend, single-threaded.
//!
//! Reading order: `DdpgConfig` (every hyperparameter, in `shared::ddpg_config`),
//! [`replay`](crate::replay), [`noise`](crate::noise), [`networks`](crate::networks), this file,
//! then one algorithm's `update`. The control loop never touches burn: it runs [`PlainActor`],
//! a plain-array copy of the actor refreshed after each actor update.

use crate::crossq::CrossQ;
use crate::ddpg::Ddpg;
use crate::explorer::Explorer;
use crate::networks::{Actor, Critic, PlainActor};
use crate::params::{adam, embed_mlp, parameters_of, set_parameters};
use crate::replay::{Batch, ReplayBuffer, TransitionRef};
use crate::td3::Td3;
use crate::update::{Core, Embedded};
use burn::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use shared::ddpg_config::{Algorithm, DdpgConfig};

/// Losses of one update.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct UpdateStats {
    pub critic_loss: f32,
    pub actor_loss: f32,
}

/// A learning agent: the shared parts and one algorithm's critics.
pub struct Agent {
    pub(crate) core: Core,
    pub(crate) critics: Critics,
    pub(crate) explorer: Explorer,
    pub replay: ReplayBuffer,
    batch: Batch,
    pub(crate) steps: u64,
    pub(crate) updates: u64,
    /// The actor's loss at its last update (TD3 and CrossQ skip it on most updates).
    last_actor_loss: f32,
    /// Started from another agent's networks: no random warm-up.
    skip_warmup: bool,
}

/// The algorithm: its critics, their targets and optimizers.
pub(crate) enum Critics {
    Ddpg(Ddpg),
    Td3(Td3),
    CrossQ(CrossQ),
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

impl Agent {
    /// A new agent for `obs_dim` observations and `act_dim` actions in [-1, 1], learning with
    /// `config.algorithm`. Sets the calling thread to flush subnormals to zero (see
    /// [`flush_subnormals_to_zero`]).
    ///
    /// burn initialises a module's parameters lazily, at their first use, from the device's
    /// seeded stream: the networks' initial weights depend on the order of those first uses,
    /// not of the constructors. Each algorithm's `new` says its order (DDPG: the actor, then
    /// the critic; TD3: the second critic, the actor, the first critic; CrossQ: the actor here,
    /// its critics at their first update).
    pub fn new(config: DdpgConfig, obs_dim: usize, act_dim: usize, seed: u64) -> Agent {
        flush_subnormals_to_zero();
        let device = Device::flex().autodiff();
        device.seed(seed);
        let actor = Actor::new(obs_dim, act_dim, config.hidden, &device);
        let (o, a) = (obs_dim, act_dim);
        let critics = match config.algorithm {
            Algorithm::Ddpg => Critics::Ddpg(Ddpg::new(&config, o, a, &actor, &device)),
            Algorithm::Td3 => Critics::Td3(Td3::new(&config, o, a, &actor, &device)),
            Algorithm::CrossQ => Critics::CrossQ(CrossQ::new(&config, o, a, &device)),
        };
        Agent {
            explorer: Explorer::new(&config, PlainActor::from_actor(&actor.valid()), seed),
            replay: ReplayBuffer::new(obs_dim, act_dim, config.buffer_capacity),
            batch: Batch::default(),
            steps: 0,
            updates: 0,
            last_actor_loss: 0.0,
            skip_warmup: false,
            critics,
            core: Core {
                actor_opt: adam(&config).init(),
                rng: ChaCha8Rng::seed_from_u64(seed ^ 0x0072_6570_6c61_7900),
                plain: Device::flex(),
                actor,
                device,
                obs_dim,
                act_dim,
                config,
            },
        }
    }

    pub fn config(&self) -> &DdpgConfig {
        &self.core.config
    }

    pub fn dims(&self) -> (usize, usize) {
        (self.core.obs_dim, self.core.act_dim)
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
    pub fn observe(&mut self, t: TransitionRef<'_>) -> Option<UpdateStats> {
        self.store(t);
        if !self.warm() {
            return None;
        }
        let mut stats = None;
        for _ in 0..self.core.config.updates_per_step {
            stats = Some(self.update());
        }
        stats
    }

    /// Stores a transition without updating (a leader pooling its group's experience).
    pub fn store(&mut self, t: TransitionRef<'_>) {
        self.replay.push(t);
        self.steps += 1;
    }

    /// Whether updates may begin: the warm-up transitions are in and a batch is available.
    /// (Counted in transitions stored, so a warm-up longer than the buffer still ends.)
    pub fn warm(&self) -> bool {
        let config = &self.core.config;
        let warmup = if self.skip_warmup {
            0
        } else {
            config.warmup_steps
        };
        self.steps as usize >= warmup.max(config.batch_size)
    }

    /// One update of the algorithm from a uniformly sampled batch.
    pub fn update(&mut self) -> UpdateStats {
        let size = self.core.config.batch_size;
        self.replay
            .sample(&mut self.core.rng, size, &mut self.batch);
        let (core, batch, done) = (&mut self.core, &self.batch, self.updates);
        let step = match &mut self.critics {
            Critics::Ddpg(ddpg) => ddpg.update(core, batch),
            Critics::Td3(td3) => td3.update(core, batch, done),
            Critics::CrossQ(crossq) => crossq.update(core, batch, done),
        };
        self.updates += 1;
        if let Some(actor_loss) = step.actor_loss {
            self.refresh_policy();
            self.last_actor_loss = actor_loss;
        }
        UpdateStats {
            critic_loss: step.critic_loss,
            actor_loss: self.last_actor_loss,
        }
    }

    /// The control loop's copy after the actor changed.
    pub(crate) fn refresh_policy(&mut self) {
        *self.explorer.policy() = PlainActor::from_actor(&self.core.actor.valid());
    }

    /// The actor's parameters, flattened in visiting order.
    pub fn actor_parameters(&self) -> Vec<f32> {
        parameters_of(&self.core.actor)
    }

    /// Replaces the actor's parameters (flattened in visiting order).
    pub fn set_actor_parameters(&mut self, values: &[f32]) {
        self.core.actor = set_parameters(self.core.actor.clone(), values);
        self.refresh_policy();
    }

    /// Starts this agent from `old`'s networks (same hidden sizes) under new inputs and
    /// actions: `inputs[i] = Some(j)` gives new input i the weights of old input j, `None` gives
    /// it zero weights; the same for `actions` (a new action gets zero weights and bias, so it
    /// starts at 0, the held pose). The actor and, where both are plain MLPs (DDPG, TD3), the
    /// critics and targets carry over; CrossQ's critics start afresh. An agent started this way
    /// acts exactly as `old` on the actions they share, and needs no random warm-up: it updates
    /// once a batch of new experience is in.
    pub fn embed_from(&mut self, old: &Agent, inputs: &[Option<usize>], actions: &[Option<usize>]) {
        let (hidden, width) = (self.core.config.hidden, self.core.config.critic_width());
        assert_eq!(
            (old.core.config.hidden, old.core.config.critic_width()),
            (hidden, width),
            "embedding needs equal hidden sizes"
        );
        assert_eq!(inputs.len(), self.core.obs_dim);
        assert_eq!(actions.len(), self.core.act_dim);
        let (old_obs, old_act) = old.dims();
        let critic_inputs: Vec<Option<usize>> = inputs
            .iter()
            .copied()
            .chain(actions.iter().map(|a| a.map(|a| a + old_obs)))
            .collect();
        let actor = |p: &[f32]| embed_mlp(p, old_obs, hidden, old_act, inputs, actions);
        let critic =
            |p: &[f32]| embed_mlp(p, old_obs + old_act, width, 1, &critic_inputs, &[Some(0)]);
        self.set_actor_parameters(&actor(&old.actor_parameters()));
        let old_actor_target = old.critics.actor_target().unwrap_or(&old.core.actor);
        let moved = Embedded {
            actor_target: actor(&parameters_of(old_actor_target)),
            critics: old
                .critics
                .mlp_critics()
                .iter()
                .map(|(online, target)| {
                    (
                        critic(&parameters_of(*online)),
                        critic(&parameters_of(*target)),
                    )
                })
                .collect(),
        };
        match &mut self.critics {
            Critics::Ddpg(ddpg) => ddpg.embed(&moved),
            Critics::Td3(td3) => td3.embed(&moved),
            Critics::CrossQ(_) => {}
        }
        self.skip_warmup = true;
        self.explorer.skip_warmup();
    }
}

impl Critics {
    /// The target actor, where the algorithm has one.
    fn actor_target(&self) -> Option<&Actor> {
        match self {
            Critics::Ddpg(d) => Some(&d.actor_target),
            Critics::Td3(t) => Some(&t.actor_target),
            Critics::CrossQ(_) => None,
        }
    }

    /// The critics that are plain MLPs, each with its target.
    fn mlp_critics(&self) -> Vec<(&Critic, &Critic)> {
        match self {
            Critics::Ddpg(d) => vec![(&d.critic, &d.critic_target)],
            Critics::Td3(t) => vec![(&t.q1, &t.q1_target), (&t.q2, &t.q2_target)],
            Critics::CrossQ(_) => Vec::new(),
        }
    }
}
