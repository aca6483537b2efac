//! Reading a run directory's logs and the measures the report gives: the paper's mean and SD
//! of the per-step reward, when the goal height is first held, the evaluation's height error,
//! and whether a joint is locked by a saturated torque (the paper's "DoF lock").

use std::path::{Path, PathBuf};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum LogError {
    #[error("{path}: {message}")]
    Read { path: String, message: String },
}

fn read_error(path: &Path, e: impl std::fmt::Display) -> LogError {
    LogError::Read {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// What a run directory's coordinator logged.
pub struct RunLogs {
    pub dir: PathBuf,
    pub config: shared::RunConfig,
    /// Per episode: the reward of each step (mean over the legs), from `rewards.csv`.
    pub rewards: Vec<Vec<f64>>,
    /// Mean return per episode, from `episodes.csv`.
    pub returns: Vec<f64>,
    /// Final torso height per episode, m.
    pub final_height: Vec<f64>,
}

impl RunLogs {
    pub fn read(dir: &Path) -> Result<RunLogs, LogError> {
        let config_path = dir.join("config.toml");
        let config =
            shared::RunConfig::load(&config_path).map_err(|e| read_error(&config_path, e))?;
        let rewards_path = dir.join(shared::run_dir::REWARDS);
        let rewards = shared::run_dir::RewardsRow::read_all(&rewards_path)
            .map_err(|e| read_error(&rewards_path, e.message))?
            .into_iter()
            .map(|r| r.reward.into_iter().map(f64::from).collect())
            .collect();
        let episodes_path = dir.join(shared::run_dir::EPISODES);
        let episodes = shared::run_dir::EpisodeRow::read_all(&episodes_path)
            .map_err(|e| read_error(&episodes_path, e.message))?;
        let column = |f: fn(&shared::run_dir::EpisodeRow) -> f32| {
            episodes.iter().map(|r| f64::from(f(r))).collect()
        };
        Ok(RunLogs {
            dir: dir.to_path_buf(),
            returns: column(|r| r.mean_return),
            final_height: column(|r| r.final_torso_height),
            rewards,
            config,
        })
    }
}

/// Mean and standard deviation ([`crate::stats`]) of every step reward of a training: the
/// paper's Table I measure.
pub fn reward_mean_sd(rewards: &[Vec<f64>]) -> (f64, f64) {
    let all: Vec<f64> = rewards.iter().flatten().copied().collect();
    crate::stats::mean_sd(&all)
}

/// The stand-up reward at a height error of 10 % of the goal height.
pub const HELD_REWARD: f64 = 0.35;
/// The goal counts as held when the last fifth of an episode stays within 10 % of it.
pub const HELD_TAIL: f64 = 0.2;

/// The first episode (1-based) whose last fifth of steps all have a reward of at least
/// `HELD_REWARD`: the torso is within 10 % of the goal height and stays there.
pub fn first_held(rewards: &[Vec<f64>]) -> Option<usize> {
    rewards
        .iter()
        .position(|steps| {
            let tail = ((steps.len() as f64 * HELD_TAIL).ceil() as usize).max(1);
            steps.len() >= tail
                && steps[steps.len() - tail..]
                    .iter()
                    .all(|&r| r >= HELD_REWARD)
        })
        .map(|i| i + 1)
}

/// One evaluation episode, per step (`steps.csv` of an evaluation run).
pub struct Episode {
    pub time: Vec<f64>,
    pub torso_height: Vec<f64>,
    /// Joint name (`L1_femur`) and its torque per step, N·m.
    pub torques: Vec<(String, Vec<f64>)>,
}

impl Episode {
    pub fn read(dir: &Path, control_dt: f64) -> Result<Episode, LogError> {
        let path = dir.join(shared::run_dir::STEPS);
        let rows =
            shared::run_dir::StepRow::read_all(&path).map_err(|e| read_error(&path, e.message))?;
        let torques = (shared::topology::joint_names().enumerate())
            .map(|(j, name)| (name, rows.iter().map(|r| f64::from(r.torque[j])).collect()))
            .collect();
        Ok(Episode {
            time: rows.iter().map(|r| r.step as f64 * control_dt).collect(),
            torso_height: rows.iter().map(|r| f64::from(r.torso_height)).collect(),
            torques,
        })
    }

    pub fn torque(&self, joint: &str) -> Option<&[f64]> {
        self.torques
            .iter()
            .find(|(j, _)| j == joint)
            .map(|(_, v)| v.as_slice())
    }
}

/// A joint counts as locked when its torque is within 5 % of the stall torque ...
pub const LOCK_TORQUE_FRACTION: f64 = 0.95;
/// ... for at least this share of the episode's second half.
pub const LOCK_SHARE: f64 = 0.8;

/// The joints whose torque stays saturated through the second half of the episode, with the
/// share of those steps: the paper's learned "DoF lock".
pub fn locked_joints(episode: &Episode, stall_torque: f64) -> Vec<(String, f64)> {
    episode
        .torques
        .iter()
        .filter_map(|(joint, torque)| {
            let half = &torque[torque.len() / 2..];
            if half.is_empty() {
                return None;
            }
            let saturated = half
                .iter()
                .filter(|t| t.abs() >= LOCK_TORQUE_FRACTION * stall_torque)
                .count() as f64
                / half.len() as f64;
            (saturated >= LOCK_SHARE).then(|| (joint.clone(), saturated))
        })
        .collect()
}

/// Locked joints in a few words: `femur ×6`, `L1_tibia`, or `none`.
pub fn describe_locks(locks: &[(String, f64)]) -> String {
    if locks.is_empty() {
        return "none".into();
    }
    let mut kinds: Vec<(String, usize)> = Vec::new();
    for (joint, _) in locks {
        let kind = joint.split('_').nth(1).unwrap_or(joint).to_string();
        match kinds.iter_mut().find(|(k, _)| *k == kind) {
            Some((_, n)) => *n += 1,
            None => kinds.push((kind, 1)),
        }
    }
    kinds
        .iter()
        .map(|(k, n)| format!("{k} ×{n}"))
        .collect::<Vec<_>>()
        .join(", ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_and_sd_are_over_every_step() {
        let (m, sd) = reward_mean_sd(&[vec![0.5, -0.5], vec![0.5, -0.5, 0.5, -0.5]]);
        // Six steps of ±0.5: the sample SD is √(6 · 0.25 / 5).
        assert!((m - 0.0).abs() < 1e-12 && (sd - 0.3f64.sqrt()).abs() < 1e-12);
    }

    #[test]
    fn held_needs_the_last_fifth_at_the_goal() {
        let low = vec![-1.0; 10];
        let mut late = vec![-1.0; 10];
        late[8..].fill(0.4);
        let mut dip = late.clone();
        dip[9] = 0.3;
        assert_eq!(first_held(&[low.clone(), dip, late]), Some(3));
        assert_eq!(first_held(&[low]), None);
    }

    #[test]
    fn a_saturated_joint_is_a_lock() {
        let e = Episode {
            time: vec![0.0; 10],
            torso_height: vec![0.1; 10],
            torques: vec![
                (
                    "L1_femur".into(),
                    vec![0.0, 0.0, 0.0, 0.0, 0.0, 1.5, -1.5, 1.48, 1.5, 1.5],
                ),
                (
                    "L1_tibia".into(),
                    vec![1.5, 1.5, 1.5, 1.5, 1.5, 1.5, 0.2, 0.0, 1.5, 1.5],
                ),
            ],
        };
        let locks = locked_joints(&e, 1.5);
        assert_eq!(locks.len(), 1);
        assert_eq!(locks[0].0, "L1_femur");
        assert_eq!(describe_locks(&locks), "femur ×1");
    }
}
