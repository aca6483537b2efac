//! What an experiment directory holds about its trainings (`manifest.json`), where a
//! training's run is in it, and the error of every report.

use crate::analysis::LogError;
use crate::plots::PlotError;
use crate::spec::PaperRow;
use crate::study::Trained;
use serde::{Deserialize, Serialize};
use shared::run_config::PolicyKind;
use std::path::Path;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum ReportError {
    #[error(transparent)]
    Log(#[from] LogError),
    #[error(transparent)]
    Plot(#[from] PlotError),
    #[error("{path}: {message}")]
    Io { path: String, message: String },
}

pub(crate) fn io(path: &Path, e: impl std::fmt::Display) -> ReportError {
    ReportError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// What an experiment directory holds about its trainings (`manifest.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub name: String,
    pub quick: bool,
    pub trainings: Vec<ManifestTraining>,
    /// Greedy evaluation episodes after each training.
    #[serde(default = "one")]
    pub eval_episodes: u64,
    /// Those evaluations are in the nominal world (`eval_nominal`).
    #[serde(default)]
    pub eval_nominal: bool,
    /// The latency study every trained controller is evaluated in (`[study]`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub study: Option<crate::study::latency::LatencyStudy>,
}

impl Manifest {
    /// The controllers the experiment in `dir` trained (those whose training left no run have
    /// an empty `run`).
    pub fn trained(&self, dir: &Path) -> Vec<Trained> {
        (self.trainings.iter())
            .map(|t| Trained {
                name: t.name.clone(),
                policy: t.policy,
                seed: t.seed,
                run: find_run(&dir.join(&t.name)).unwrap_or_default(),
            })
            .collect()
    }

    /// The manifest of the experiment directory `dir`, if it has one.
    pub fn read(dir: &Path) -> Option<Result<Manifest, ReportError>> {
        let path = dir.join("manifest.json");
        let text = std::fs::read_to_string(&path).ok()?;
        Some(serde_json::from_str(&text).map_err(|e| io(&path, e)))
    }
}

fn one() -> u64 {
    1
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ManifestTraining {
    pub name: String,
    pub policy: PolicyKind,
    pub seed: u64,
    pub paper: Option<(f64, f64)>,
    /// The earlier training it starts from (`from`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub from: Option<String>,
}

impl ManifestTraining {
    pub fn paper(&self) -> Option<PaperRow> {
        self.paper.map(|(mean, sd)| PaperRow { mean, sd })
    }
}

pub use shared::run_dir::find_run;
