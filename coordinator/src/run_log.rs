//! The coordinator's part of the run directory: `episodes.csv` (an [`EpisodeRow`] per episode,
//! appended and flushed as each ends), `steps.csv` (every step of the last finished episode),
//! `rewards.csv`, `switches.csv` (a [`run_dir::Switch`] row per switch) and, walking, `walk.csv` (a [`WalkMeasures`] row per episode); file names
//! from `shared::run_dir`.

use anyhow::{Context, Result};
use shared::messages::BodyState;
use shared::run_dir::{self, EpisodeRow, WalkMeasures};
use shared::{LEG_COUNT, Leg, NUM_JOINTS};
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// One control step of an episode.
#[derive(Clone, Copy, Debug)]
pub struct StepRecord {
    pub step: u64,
    pub reward: [f32; LEG_COUNT],
    pub torso_height: f32,
    pub torque: [f32; NUM_JOINTS],
    /// The torso's position in the ground plane and its velocity along +X, m and m/s.
    pub torso_xy: [f32; 2],
    pub forward_velocity: f32,
    /// 1 where a foot touches the ground (L1…R3): the footfall diagram.
    pub contact: [u8; LEG_COUNT],
}

impl StepRecord {
    pub fn new(step: u64, reward: [f32; LEG_COUNT], state: &BodyState) -> StepRecord {
        StepRecord {
            step,
            reward,
            torso_height: state.torso_position[2],
            torque: state.joint_torque,
            torso_xy: [state.torso_position[0], state.torso_position[1]],
            forward_velocity: state.torso_linear_velocity[0],
            contact: state.foot_contact,
        }
    }
}

pub struct RunLog {
    dir: PathBuf,
    episodes: csv::Writer<File>,
    /// Every step's reward (mean over the legs), a row per episode: Fig. 3's heatmap.
    rewards: BufWriter<File>,
    /// The current episode's steps (capacity preallocated for a whole episode).
    steps: Vec<StepRecord>,
    /// `walk.csv`, in a walk.
    walk: Option<csv::Writer<File>>,
}

impl RunLog {
    /// Creates the logs in `dir`, or with `append` goes on with its `episodes.csv` (a resumed
    /// run); `walk`: also `walk.csv`.
    pub fn create(dir: &Path, episode_steps: usize, append: bool, walk: bool) -> Result<RunLog> {
        let open = |name: &str| -> Result<BufWriter<File>> {
            let path = dir.join(name);
            let file = std::fs::OpenOptions::new()
                .create(true)
                .append(append)
                .write(true)
                .truncate(!append)
                .open(&path)
                .with_context(|| format!("opening {}", path.display()))?;
            Ok(BufWriter::new(file))
        };
        let file = open(run_dir::EPISODES)?
            .into_inner()
            .map_err(|e| e.into_error())?;
        let mut episodes = csv::WriterBuilder::new()
            .has_headers(false)
            .from_writer(file);
        let mut rewards = open(run_dir::REWARDS)?;
        if !append {
            let steps: Vec<String> = (1..=episode_steps).map(|k| format!("r{k}")).collect();
            writeln!(rewards, "episode,{}", steps.join(","))?;
            rewards.flush()?;
            episodes.write_record(EpisodeRow::FIELDS)?;
        }
        episodes.flush()?;
        let walk = match walk {
            true => {
                let path = dir.join(run_dir::WALK);
                let header = !(append && path.is_file());
                let file = std::fs::OpenOptions::new()
                    .create(true)
                    .append(true)
                    .open(&path)
                    .with_context(|| format!("opening {}", path.display()))?;
                Some(
                    csv::WriterBuilder::new()
                        .has_headers(header)
                        .from_writer(file),
                )
            }
            false => None,
        };
        Ok(RunLog {
            dir: dir.to_path_buf(),
            episodes,
            rewards,
            steps: Vec::with_capacity(episode_steps + 1),
            walk,
        })
    }

    pub fn record_step(&mut self, record: StepRecord) {
        self.steps.push(record);
    }

    /// Writes the finished episode's row and its steps, and starts a new episode.
    pub fn end_episode(
        &mut self,
        episode: u64,
        returns: &[f32; LEG_COUNT],
        final_height: f32,
    ) -> Result<()> {
        let steps = self.steps.len() as u64;
        let row = EpisodeRow::new(episode, steps, *returns, final_height);
        self.episodes.serialize(row)?;
        self.episodes.flush()?;
        write!(self.rewards, "{episode}")?;
        for r in &self.steps {
            write!(
                self.rewards,
                ",{}",
                r.reward.iter().sum::<f32>() / LEG_COUNT as f32
            )?;
        }
        writeln!(self.rewards)?;
        self.rewards.flush()?;
        self.write_steps()?;
        self.steps.clear();
        Ok(())
    }

    fn write_steps(&self) -> Result<()> {
        let path = self.dir.join(run_dir::STEPS);
        let mut out = BufWriter::new(
            File::create(&path).with_context(|| format!("creating {}", path.display()))?,
        );
        let rewards: Vec<String> = Leg::ALL.iter().map(|l| format!("reward_{l}")).collect();
        let torques: Vec<String> = shared::topology::joint_names()
            .map(|n| format!("torque_{n}"))
            .collect();
        let contacts: Vec<String> = Leg::ALL.iter().map(|l| format!("contact_{l}")).collect();
        writeln!(
            out,
            "step,{},torso_height,{},torso_x,torso_y,forward_velocity,{}",
            rewards.join(","),
            torques.join(","),
            contacts.join(",")
        )?;
        for r in &self.steps {
            let rewards: Vec<String> = r.reward.iter().map(|v| v.to_string()).collect();
            let torques: Vec<String> = r.torque.iter().map(|v| v.to_string()).collect();
            let contacts: Vec<String> = r.contact.iter().map(|v| v.to_string()).collect();
            writeln!(
                out,
                "{},{},{},{},{},{},{},{}",
                r.step,
                rewards.join(","),
                r.torso_height,
                torques.join(","),
                r.torso_xy[0],
                r.torso_xy[1],
                r.forward_velocity,
                contacts.join(",")
            )?;
        }
        out.flush()?;
        Ok(())
    }

    /// A walk's episode: its row of `walk.csv`, flushed.
    pub fn record_walk(&mut self, measures: &WalkMeasures) -> Result<()> {
        if let Some(w) = &mut self.walk {
            w.serialize(measures)?;
            w.flush()?;
        }
        Ok(())
    }

    /// A policy switch taking effect at `episode`: a row of `switches.csv`.
    pub fn record_switch(
        &mut self,
        episode: u64,
        from: shared::run_config::PolicyKind,
        to: shared::run_config::PolicyKind,
    ) -> Result<()> {
        let path = self.dir.join(run_dir::SWITCHES);
        let new = !path.exists();
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        let mut w = csv::WriterBuilder::new().has_headers(new).from_writer(file);
        w.serialize(run_dir::Switch { episode, from, to })?;
        w.flush()?;
        Ok(())
    }
}
