//! A fixed-capacity replay buffer of transitions, allocated once in full: pushing overwrites
//! the oldest transition when full, and nothing is allocated afterwards.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

pub struct ReplayBuffer {
    obs_dim: usize,
    act_dim: usize,
    capacity: usize,
    len: usize,
    head: usize,
    obs: Vec<f32>,
    action: Vec<f32>,
    reward: Vec<f32>,
    next_obs: Vec<f32>,
    /// 1 where the episode ended with a terminal state (no bootstrapping), 0 otherwise
    /// (including time-outs, which do bootstrap).
    terminal: Vec<f32>,
}

/// A sampled batch, laid out row-major for the networks; reused between updates.
#[derive(Default)]
pub struct Batch {
    pub size: usize,
    pub obs: Vec<f32>,
    pub action: Vec<f32>,
    pub reward: Vec<f32>,
    pub next_obs: Vec<f32>,
    pub terminal: Vec<f32>,
}

impl ReplayBuffer {
    pub fn new(obs_dim: usize, act_dim: usize, capacity: usize) -> ReplayBuffer {
        ReplayBuffer {
            obs_dim,
            act_dim,
            capacity,
            len: 0,
            head: 0,
            obs: vec![0.0; capacity * obs_dim],
            action: vec![0.0; capacity * act_dim],
            reward: vec![0.0; capacity],
            next_obs: vec![0.0; capacity * obs_dim],
            terminal: vec![0.0; capacity],
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn capacity(&self) -> usize {
        self.capacity
    }

    pub fn dims(&self) -> (usize, usize) {
        (self.obs_dim, self.act_dim)
    }

    pub fn push(
        &mut self,
        obs: &[f32],
        action: &[f32],
        reward: f32,
        next_obs: &[f32],
        terminal: bool,
    ) {
        debug_assert_eq!(obs.len(), self.obs_dim);
        debug_assert_eq!(action.len(), self.act_dim);
        let i = self.head;
        self.obs[i * self.obs_dim..(i + 1) * self.obs_dim].copy_from_slice(obs);
        self.action[i * self.act_dim..(i + 1) * self.act_dim].copy_from_slice(action);
        self.reward[i] = reward;
        self.next_obs[i * self.obs_dim..(i + 1) * self.obs_dim].copy_from_slice(next_obs);
        self.terminal[i] = f32::from(u8::from(terminal));
        self.head = (self.head + 1) % self.capacity;
        self.len = (self.len + 1).min(self.capacity);
    }

    /// Fills `batch` with `size` transitions drawn uniformly with replacement.
    pub fn sample(&self, rng: &mut ChaCha8Rng, size: usize, batch: &mut Batch) {
        assert!(!self.is_empty(), "sampling an empty replay buffer");
        batch.size = size;
        for v in [
            &mut batch.obs,
            &mut batch.action,
            &mut batch.reward,
            &mut batch.next_obs,
            &mut batch.terminal,
        ] {
            v.clear();
        }
        for _ in 0..size {
            let i = rng.random_range(0..self.len);
            batch
                .obs
                .extend_from_slice(&self.obs[i * self.obs_dim..(i + 1) * self.obs_dim]);
            batch
                .action
                .extend_from_slice(&self.action[i * self.act_dim..(i + 1) * self.act_dim]);
            batch.reward.push(self.reward[i]);
            batch
                .next_obs
                .extend_from_slice(&self.next_obs[i * self.obs_dim..(i + 1) * self.obs_dim]);
            batch.terminal.push(self.terminal[i]);
        }
    }

    /// The stored transitions in insertion order, oldest first (for checkpoints).
    pub fn iter(&self) -> impl Iterator<Item = (&[f32], &[f32], f32, &[f32], bool)> {
        let start = if self.len < self.capacity {
            0
        } else {
            self.head
        };
        (0..self.len).map(move |k| {
            let i = (start + k) % self.capacity;
            (
                &self.obs[i * self.obs_dim..(i + 1) * self.obs_dim],
                &self.action[i * self.act_dim..(i + 1) * self.act_dim],
                self.reward[i],
                &self.next_obs[i * self.obs_dim..(i + 1) * self.obs_dim],
                self.terminal[i] != 0.0,
            )
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn overwrites_the_oldest_when_full_and_samples_what_it_holds() {
        let mut b = ReplayBuffer::new(2, 1, 3);
        for k in 0..5 {
            let v = k as f32;
            b.push(&[v, v], &[v], v, &[v + 1.0, v + 1.0], k == 4);
        }
        assert_eq!(b.len(), 3);
        let rewards: Vec<f32> = b.iter().map(|t| t.2).collect();
        assert_eq!(rewards, vec![2.0, 3.0, 4.0]);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let mut batch = Batch::default();
        b.sample(&mut rng, 16, &mut batch);
        assert_eq!(batch.obs.len(), 32);
        for (k, r) in batch.reward.iter().enumerate() {
            assert!((2.0..=4.0).contains(r));
            assert_eq!(batch.obs[2 * k], *r);
            assert_eq!(batch.terminal[k], if *r == 4.0 { 1.0 } else { 0.0 });
        }
    }
}
