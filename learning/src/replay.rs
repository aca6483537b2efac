//! A fixed-capacity replay buffer of transitions, allocated once in full: pushing overwrites
//! the oldest transition when full, and nothing is allocated afterwards.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
/// A replay buffer file that cannot be loaded.
#[derive(Debug, thiserror::Error)]
pub enum ReplayFileError {
    #[error("{0}")]
    Io(#[from] std::io::Error),
    #[error("not a replay buffer file")]
    NotReplay,
    #[error("not a replay buffer file: truncated or padded")]
    Length,
    #[error(
        "buffer of {} × (obs {}, act {}), expected {} × (obs {}, act {})",
        found[0], found[1], found[2], expected[0], expected[1], expected[2]
    )]
    Shape {
        /// Capacity, observation and action dimensions.
        found: [usize; 3],
        expected: [usize; 3],
    },
}

/// One transition, borrowed: what a learner stores, whether it came over the bus (a leg's
/// `shared::messages::Transition`) or from the centralized controller's own step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TransitionRef<'a> {
    pub obs: &'a [f32],
    pub action: &'a [f32],
    pub reward: f32,
    pub next_obs: &'a [f32],
    /// The episode ended in a terminal state (no bootstrap); a time-out is not terminal.
    pub terminal: bool,
}

impl<'a> From<&'a shared::messages::Transition> for TransitionRef<'a> {
    fn from(t: &'a shared::messages::Transition) -> Self {
        let (o, a) = (usize::from(t.obs_dim), usize::from(t.act_dim));
        TransitionRef {
            obs: &t.obs[..o],
            action: &t.action[..a],
            reward: t.reward,
            next_obs: &t.next_obs[..o],
            terminal: t.terminal != 0,
        }
    }
}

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
#[derive(Clone, Debug, Default)]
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

    /// Stores `t`, overwriting the oldest transition when full. Allocates nothing.
    pub fn push(&mut self, t: TransitionRef<'_>) {
        debug_assert_eq!(t.obs.len(), self.obs_dim);
        debug_assert_eq!(t.action.len(), self.act_dim);
        let i = self.head;
        self.obs[i * self.obs_dim..(i + 1) * self.obs_dim].copy_from_slice(t.obs);
        self.action[i * self.act_dim..(i + 1) * self.act_dim].copy_from_slice(t.action);
        self.reward[i] = t.reward;
        self.next_obs[i * self.obs_dim..(i + 1) * self.obs_dim].copy_from_slice(t.next_obs);
        self.terminal[i] = f32::from(u8::from(t.terminal));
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
    pub fn iter(&self) -> impl Iterator<Item = TransitionRef<'_>> {
        let start = if self.len < self.capacity {
            0
        } else {
            self.head
        };
        (0..self.len).map(move |k| {
            let i = (start + k) % self.capacity;
            TransitionRef {
                obs: &self.obs[i * self.obs_dim..(i + 1) * self.obs_dim],
                action: &self.action[i * self.act_dim..(i + 1) * self.act_dim],
                reward: self.reward[i],
                next_obs: &self.next_obs[i * self.obs_dim..(i + 1) * self.obs_dim],
                terminal: self.terminal[i] != 0.0,
            }
        })
    }
}

const MAGIC: &[u8; 8] = b"HXREPLAY";

impl ReplayBuffer {
    /// Writes the buffer (dimensions, fill and every slot) to `path`, little-endian.
    pub fn save(&self, path: &std::path::Path) -> std::io::Result<()> {
        use std::io::Write;
        let mut out = std::io::BufWriter::new(std::fs::File::create(path)?);
        out.write_all(MAGIC)?;
        for v in [
            self.obs_dim,
            self.act_dim,
            self.capacity,
            self.len,
            self.head,
        ] {
            out.write_all(&(v as u64).to_le_bytes())?;
        }
        // Only the rows filled so far (rows fill from 0; once full, all of them): a checkpoint
        // after two episodes of a 10 M buffer is a few MB, not 720.
        for (data, width) in self.columns() {
            for v in &data[..self.len * width] {
                out.write_all(&v.to_le_bytes())?;
            }
        }
        out.flush()
    }

    /// Each column of the buffer with its width in floats per row.
    fn columns(&self) -> [(&Vec<f32>, usize); 5] {
        [
            (&self.obs, self.obs_dim),
            (&self.action, self.act_dim),
            (&self.reward, 1),
            (&self.next_obs, self.obs_dim),
            (&self.terminal, 1),
        ]
    }

    /// Reads what [`ReplayBuffer::save`] wrote into this buffer, which must have the same
    /// dimensions and capacity.
    pub fn load(&mut self, path: &std::path::Path) -> Result<(), ReplayFileError> {
        let bytes = std::fs::read(path)?;
        let bad = || ReplayFileError::NotReplay;
        if bytes.len() < 48 || &bytes[..8] != MAGIC {
            return Err(bad());
        }
        let word = |i: usize| {
            u64::from_le_bytes(bytes[8 + 8 * i..16 + 8 * i].try_into().expect("8 bytes")) as usize
        };
        let (obs_dim, act_dim, capacity, len, head) = (word(0), word(1), word(2), word(3), word(4));
        if (obs_dim, act_dim, capacity) != (self.obs_dim, self.act_dim, self.capacity) {
            return Err(ReplayFileError::Shape {
                found: [capacity, obs_dim, act_dim],
                expected: [self.capacity, self.obs_dim, self.act_dim],
            });
        }
        let row = 2 * obs_dim + act_dim + 2;
        if len > capacity || head >= capacity.max(1) {
            return Err(bad());
        }
        // The filled rows; files of earlier versions hold every row of the capacity.
        let rows = match bytes.len() - 48 {
            n if n == 4 * len * row => len,
            n if n == 4 * capacity * row => capacity,
            _ => return Err(ReplayFileError::Length),
        };
        let mut values = bytes[48..]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes")));
        let (o, a) = (self.obs_dim, self.act_dim);
        for (data, width) in [
            (&mut self.obs, o),
            (&mut self.action, a),
            (&mut self.reward, 1),
            (&mut self.next_obs, o),
            (&mut self.terminal, 1),
        ] {
            data.fill(0.0);
            for v in &mut data[..rows * width] {
                *v = values.next().expect("length checked");
            }
        }
        self.len = len;
        self.head = head;
        Ok(())
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use rand::SeedableRng;

    /// A transition of slices (the learners' tests use it too).
    pub(crate) fn t<'a>(
        obs: &'a [f32],
        action: &'a [f32],
        reward: f32,
        next_obs: &'a [f32],
        terminal: bool,
    ) -> TransitionRef<'a> {
        TransitionRef {
            obs,
            action,
            reward,
            next_obs,
            terminal,
        }
    }

    #[test]
    fn overwrites_the_oldest_when_full_and_samples_what_it_holds() {
        let mut b = ReplayBuffer::new(2, 1, 3);
        for k in 0..5 {
            let v = k as f32;
            b.push(t(&[v, v], &[v], v, &[v + 1.0, v + 1.0], k == 4));
        }
        assert_eq!(b.len(), 3);
        let rewards: Vec<f32> = b.iter().map(|t| t.reward).collect();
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

        let path = std::env::temp_dir().join(format!("replay-{}.bin", std::process::id()));
        b.save(&path).unwrap();
        let mut c = ReplayBuffer::new(2, 1, 3);
        c.load(&path).unwrap();
        assert_eq!(c.iter().map(|t| t.reward).collect::<Vec<_>>(), rewards);
        c.push(t(&[9.0, 9.0], &[9.0], 9.0, &[9.0, 9.0], false));
        b.push(t(&[9.0, 9.0], &[9.0], 9.0, &[9.0, 9.0], false));
        assert_eq!(
            c.iter().map(|t| t.reward).collect::<Vec<_>>(),
            b.iter().map(|t| t.reward).collect::<Vec<_>>()
        );
        assert!(matches!(
            ReplayBuffer::new(3, 1, 3).load(&path),
            Err(ReplayFileError::Shape { .. })
        ));
        std::fs::write(&path, b"junk").unwrap();
        assert!(matches!(c.load(&path), Err(ReplayFileError::NotReplay)));

        // A partly filled buffer is stored at its filled size and reads back the same.
        let mut big = ReplayBuffer::new(2, 1, 1000);
        big.push(t(&[1.0, 2.0], &[3.0], 4.0, &[5.0, 6.0], true));
        big.push(t(&[7.0, 8.0], &[9.0], 10.0, &[11.0, 12.0], false));
        big.save(&path).unwrap();
        assert_eq!(std::fs::metadata(&path).unwrap().len(), 48 + 4 * 2 * 7);
        let mut back = ReplayBuffer::new(2, 1, 1000);
        back.load(&path).unwrap();
        assert_eq!(back.len(), 2);
        let rows = |b: &ReplayBuffer| {
            b.iter()
                .map(|t| (t.obs.to_vec(), t.reward))
                .collect::<Vec<_>>()
        };
        assert_eq!(rows(&back), rows(&big));
        // A truncated file is refused.
        let bytes = std::fs::read(&path).unwrap();
        std::fs::write(&path, &bytes[..bytes.len() - 4]).unwrap();
        assert!(matches!(back.load(&path), Err(ReplayFileError::Length)));
        std::fs::remove_file(&path).ok();
    }
}
