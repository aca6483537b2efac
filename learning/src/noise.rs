//! Exploration noise, seeded from the run.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use shared::ddpg_config::NoiseConfig;

pub struct Noise {
    config: NoiseConfig,
    state: Vec<f32>,
    rng: ChaCha8Rng,
}

impl Noise {
    pub fn new(config: NoiseConfig, act_dim: usize, seed: u64) -> Noise {
        Noise {
            config,
            state: vec![0.0; act_dim],
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    /// Restarts the process (Ornstein-Uhlenbeck: back to 0) at an episode start.
    pub fn reset(&mut self) {
        self.state.fill(0.0);
    }

    /// Adds the next noise sample to `action`.
    pub fn apply(&mut self, action: &mut [f32]) {
        for (a, x) in action.iter_mut().zip(&mut self.state) {
            let n: f32 = StandardNormal.sample(&mut self.rng);
            match self.config {
                NoiseConfig::Gaussian { sigma } => *a += sigma * n,
                NoiseConfig::OrnsteinUhlenbeck { theta, sigma } => {
                    *x += -theta * *x + sigma * n;
                    *a += *x;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gaussian_has_its_sigma_and_ou_is_correlated() {
        let mut g = Noise::new(NoiseConfig::Gaussian { sigma: 0.5 }, 1, 3);
        let samples: Vec<f32> = (0..20000)
            .map(|_| {
                let mut a = [0.0];
                g.apply(&mut a);
                a[0]
            })
            .collect();
        let var = samples.iter().map(|x| x * x).sum::<f32>() / samples.len() as f32;
        assert!((var.sqrt() - 0.5).abs() < 0.02, "sd {}", var.sqrt());

        let mut ou = Noise::new(
            NoiseConfig::OrnsteinUhlenbeck {
                theta: 0.15,
                sigma: 0.2,
            },
            1,
            3,
        );
        let xs: Vec<f32> = (0..20000)
            .map(|_| {
                let mut a = [0.0];
                ou.apply(&mut a);
                a[0]
            })
            .collect();
        let lag1 =
            xs.windows(2).map(|w| w[0] * w[1]).sum::<f32>() / xs.iter().map(|x| x * x).sum::<f32>();
        assert!((lag1 - 0.85).abs() < 0.05, "lag-1 autocorrelation {lag1}");
    }
}
