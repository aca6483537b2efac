//! The acting side of a learned controller, which every leg of a group runs: the actor's
//! plain copy, the exploration noise, and the warm-up of uniformly random actions.

use crate::networks::PlainActor;
use crate::noise::Noise;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use shared::ddpg_config::DdpgConfig;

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
