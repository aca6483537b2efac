//! The coordinator's part of the run directory, every file a serde row of `shared::run_dir`
//! written with the csv crate: `episodes.csv` (an [`EpisodeRow`] per episode, appended and
//! flushed as each ends), `steps.csv` (a [`StepRow`] per step of the last finished episode),
//! `rewards.csv` (a [`RewardsRow`] per episode), `switches.csv` (a [`run_dir::Switch`] per
//! switch) and, walking, `walk.csv` (a [`WalkMeasures`] per episode).

use anyhow::{Context, Result};
use shared::LEG_COUNT;
use shared::run_dir::{self, EpisodeRow, RewardsRow, StepRow, TrackingRow, WalkMeasures};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

pub struct RunLog {
    dir: PathBuf,
    episodes: csv::Writer<File>,
    /// Every step's reward (mean over the legs), a row per episode: Fig. 3's heatmap.
    rewards: csv::Writer<File>,
    /// The current episode's steps (capacity preallocated for a whole episode).
    steps: Vec<StepRow>,
    /// `walk.csv`, in a walk.
    walk: Option<csv::Writer<File>>,
    /// A steered walk's evaluation: the episode's rows of `tracking.csv` (capacity
    /// preallocated), appended to it at the episode's end.
    tracking: Vec<TrackingRow>,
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
        let file = open(run_dir::REWARDS)?
            .into_inner()
            .map_err(|e| e.into_error())?;
        let mut rewards = csv::WriterBuilder::new()
            .has_headers(false)
            .flexible(true)
            .from_writer(file);
        if !append {
            rewards.write_record(RewardsRow::header(episode_steps))?;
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
            tracking: Vec::new(),
        })
    }

    pub fn record_step(&mut self, record: StepRow) {
        self.steps.push(record);
    }

    /// A steered walk's evaluation: the step's row of `tracking.csv`.
    pub fn record_tracking(&mut self, row: TrackingRow) {
        if self.tracking.capacity() == 0 {
            self.tracking.reserve(self.steps.capacity());
        }
        self.tracking.push(row);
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
        let reward = (self.steps.iter())
            .map(|r| r.reward.iter().sum::<f32>() / LEG_COUNT as f32)
            .collect();
        self.rewards.serialize(RewardsRow { episode, reward })?;
        self.rewards.flush()?;
        self.write_steps()?;
        self.steps.clear();
        self.write_tracking()
    }

    /// Appends the episode's tracking rows to `tracking.csv` (its header first when new).
    fn write_tracking(&mut self) -> Result<()> {
        if self.tracking.is_empty() {
            return Ok(());
        }
        let path = self.dir.join(run_dir::TRACKING);
        let header = !path.is_file();
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        let mut w = csv::WriterBuilder::new()
            .has_headers(header)
            .from_writer(file);
        for row in &self.tracking {
            w.serialize(row)?;
        }
        w.flush()?;
        self.tracking.clear();
        Ok(())
    }

    fn write_steps(&self) -> Result<()> {
        Ok(StepRow::write_all(
            &self.dir.join(run_dir::STEPS),
            &self.steps,
        )?)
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
