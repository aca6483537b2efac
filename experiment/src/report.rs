//! A training's or a whole experiment's results: the measures from the logs, the figures, and
//! the Markdown table with the paper's row beside ours.

use crate::analysis::{
    Episode, RunLogs, describe_locks, first_held, locked_joints, reward_mean_sd,
};
use crate::manifest::io;
pub use crate::manifest::{Manifest, ManifestTraining, ReportError, find_run};
use crate::plots::{self, Cells};
use serde::Serialize;
use shared::run_config::{PolicyKind, TaskKind};
use shared::run_dir::{self, Outcome};
use std::path::{Path, PathBuf};

/// One training's measures.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RunSummary {
    pub run_dir: PathBuf,
    pub episodes: usize,
    pub steps: usize,
    /// Mean and SD of the per-step reward over the training (Table I).
    pub mean_reward: f64,
    pub sd_reward: f64,
    /// First episode (1-based) that ends holding the goal height.
    pub first_held: Option<usize>,
    /// Final torso height error of the greedy evaluation (or of the last training episode
    /// when there is no evaluation), m.
    pub final_height_error: Option<f64>,
    /// Joints held by a saturated torque in that episode.
    pub locks: String,
    pub evaluated: bool,
    pub figures: Vec<PathBuf>,
}

/// Measures a run and draws its figures into it: Fig. 3 from its rewards, Fig. 4 from
/// `eval` (an evaluation run of it) or else from its own last episode.
pub fn report_run(run_dir: &Path, eval: Option<&Path>) -> Result<RunSummary, ReportError> {
    let logs = RunLogs::read(run_dir)?;
    let config = &logs.config;
    let (mean, sd) = reward_mean_sd(&logs.rewards);
    let cells = Cells::new(&logs.rewards);
    let range = heatmap_range(config.task.kind, &cells);
    let name = &config.name;
    let policy = config.controller.policy;
    let fig3 = run_dir.join("fig3-reward-heatmap.png");
    let fig3_svg = run_dir.join("fig3-reward-heatmap.svg");
    plots::heatmap(
        &cells,
        range,
        &format!(
            "{name}: reward per episode and timestep ({policy}, seed {})",
            config.seed
        ),
        &fig3,
        Some(&fig3_svg),
    )?;
    let episode_dir = eval.unwrap_or(run_dir);
    let episode_logs = RunLogs::read(episode_dir)?;
    let episode = Episode::read(episode_dir, config.control_dt())?;
    let stall = f64::from(config.sim.servo.stall_torque);
    let locks = describe_locks(&locked_joints(&episode, stall));
    let goal = f64::from(config.task.goal_height);
    let fig4 = run_dir.join("fig4-evaluation.png");
    let what = if eval.is_some() {
        "greedy evaluation"
    } else {
        "last training episode"
    };
    plots::torques_and_height(
        &episode,
        "L1",
        stall,
        goal,
        &locks,
        &format!("{name}: {what}, leg L1"),
        &fig4,
    )?;
    let mut figures = vec![fig3, fig3_svg, fig4];
    figures.extend(learning_figure(run_dir)?);
    Ok(RunSummary {
        run_dir: run_dir.to_path_buf(),
        episodes: logs.rewards.len(),
        steps: logs.rewards.iter().map(Vec::len).sum(),
        mean_reward: mean,
        sd_reward: sd,
        first_held: first_held(&logs.rewards),
        final_height_error: episode_logs.final_height.last().map(|h| (h - goal).abs()),
        locks,
        evaluated: eval.is_some(),
        figures,
    })
}

/// The reward heatmap's colour range: the stand-up reward's [-1, 0.5], or the walk's
/// observed range.
fn heatmap_range(task: TaskKind, cells: &Cells) -> (f64, f64) {
    match task {
        TaskKind::StandUp => (-1.0, 0.5),
        TaskKind::Walk => {
            let (lo, hi) = cells
                .values
                .iter()
                .filter(|v| v.is_finite())
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
                    (lo.min(v), hi.max(v))
                });
            if hi > lo {
                (lo, hi)
            } else {
                (lo - 1.0, lo + 1.0)
            }
        }
    }
}

/// `learning.png` from the run's `learning-<g>.csv` files, if it has any.
fn learning_figure(run: &Path) -> Result<Option<PathBuf>, ReportError> {
    let mut series = Vec::new();
    for group in 0..shared::LEG_COUNT as u8 {
        let path = run_dir::learning_csv(run, group);
        if !path.is_file() {
            continue;
        }
        let mut reader = csv::Reader::from_path(&path).map_err(|e| io(&path, e))?;
        let mut s = plots::LearningSeries {
            label: format!("group {group}"),
            critic_loss: Vec::new(),
            mean_q: Vec::new(),
        };
        for row in reader.deserialize::<run_dir::LearningRow>() {
            let row = row.map_err(|e| io(&path, e))?;
            s.critic_loss.push((row.update as f64, row.critic_loss));
            s.mean_q.push((row.update as f64, row.mean_q));
        }
        series.push(s);
    }
    if series.iter().all(|s| s.critic_loss.is_empty()) {
        return Ok(None);
    }
    let png = run.join("learning.png");
    plots::learning_diagnostics(
        &series,
        "learning diagnostics (means over 200 updates)",
        &png,
    )?;
    Ok(Some(png))
}

fn cell(v: Option<f64>, digits: usize) -> String {
    v.map_or("–".into(), |v| format!("{v:.digits$}"))
}

/// The Markdown table: ours beside the paper's, and what the paper lacks.
/// Why a training has no measures.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum Missing {
    #[error("not run")]
    NotRun,
    #[error("did not finish")]
    DidNotFinish,
    /// `interrupted after 412 episodes`.
    #[error("{outcome} after {episodes} episodes")]
    Ended { outcome: Outcome, episodes: u64 },
}

/// A training's row: its measures, or why it has none.
pub type Row = (ManifestTraining, Result<RunSummary, Missing>);

pub fn table(rows: &[Row]) -> String {
    let mut out = String::from(
        "| training | policy | seed | mean reward | SD | paper mean | paper SD | first held (episode) | final height error (mm) | DoF lock |\n\
         |---|---|---|---|---|---|---|---|---|---|\n",
    );
    for (t, s) in rows {
        let paper = t.paper();
        let (mean, sd, held, err, locks) = match s {
            Ok(s) => (
                cell(Some(s.mean_reward), 3),
                cell(Some(s.sd_reward), 3),
                s.first_held.map_or("never".into(), |e| e.to_string()),
                cell(s.final_height_error.map(|e| e * 1e3), 1),
                s.locks.clone(),
            ),
            Err(why) => (
                why.to_string(),
                "–".into(),
                "–".into(),
                "–".into(),
                "–".into(),
            ),
        };
        out.push_str(&format!(
            "| {} | {} | {} | {mean} | {sd} | {} | {} | {held} | {err} | {locks} |\n",
            t.name,
            t.policy,
            t.seed,
            cell(paper.map(|p| p.mean), 3),
            cell(paper.map(|p| p.sd), 4),
        ));
    }
    out
}

/// Whether the run under `dir` (a launch's `--runs-dir`) finished.
pub fn run_finished(dir: &Path) -> bool {
    find_run(dir)
        .and_then(|r| run_dir::read_summary(&r).ok())
        .is_some_and(|s| s.outcome == Outcome::Finished)
}

/// Whether the training in `dir` (an experiment's `<training>/`) has a finished run and a
/// finished evaluation.
pub fn training_finished(dir: &Path) -> bool {
    run_finished(dir) && run_finished(&dir.join("eval"))
}

/// The latency study of the experiment in `dir` (its `[study]`) reported into `dir`, if it has
/// one; returns its table.
pub fn latency_study(dir: &Path) -> anyhow::Result<Option<String>> {
    let Some(manifest) = Manifest::read(dir) else {
        return Ok(None);
    };
    let manifest = manifest?;
    let Some(study) = &manifest.study else {
        return Ok(None);
    };
    crate::study::latency::report(dir, &manifest.trained(dir), study).map(Some)
}

/// Everything of an experiment directory: each training's measures and figures, the learning
/// curves per policy and of all policies, `table.md` and `results.json`. Returns the table.
pub fn report_experiment(dir: &Path) -> Result<String, ReportError> {
    let manifest_path = dir.join("manifest.json");
    let text = std::fs::read_to_string(&manifest_path).map_err(|e| io(&manifest_path, e))?;
    let manifest: Manifest = serde_json::from_str(&text).map_err(|e| io(&manifest_path, e))?;
    let (rows, curves) = report_trainings(dir, &manifest)?;
    draw_curves(&manifest.name, &curves, dir)?;
    let mut table = table(&rows);
    let configs: Vec<_> = (manifest.trainings.iter())
        .filter_map(|t| shared::RunConfig::load(&dir.join(&t.name).join(run_dir::CONFIG)).ok())
        .collect();
    let walking = configs.iter().any(|c| c.task.kind == TaskKind::Walk);
    // A steered walk is held to the steering bar over the evaluation schedule: its walk over
    // the schedule (turns, sideways, standing) is not one the walking bar speaks of.
    let steered = configs.iter().any(|c| c.commands.is_some());
    if steered {
        table = crate::steer::report(dir, &manifest)?;
    } else if walking {
        table = crate::walk::report(dir, &manifest)?;
    }
    let path = dir.join("table.md");
    std::fs::write(&path, &table).map_err(|e| io(&path, e))?;
    write_results(dir, &rows)?;
    Ok(table)
}

/// The returns per episode of each seed, per policy.
type Curves = Vec<(PolicyKind, Vec<Vec<f64>>)>;

/// Every training of the manifest measured (with its figures), and its returns.
fn report_trainings(dir: &Path, manifest: &Manifest) -> Result<(Vec<Row>, Curves), ReportError> {
    let mut rows = Vec::new();
    let mut curves: Vec<(PolicyKind, Vec<Vec<f64>>)> = Vec::new();
    for t in &manifest.trainings {
        let training_dir = dir.join(&t.name);
        let found = find_run(&training_dir).map(|run| (run_dir::read_summary(&run).ok(), run));
        let summary = match found {
            None => Err(Missing::NotRun),
            Some((None, _)) => Err(Missing::DidNotFinish),
            Some((Some(s), _)) if s.outcome != Outcome::Finished => Err(Missing::Ended {
                outcome: s.outcome,
                episodes: s.episodes,
            }),
            Some((Some(_), run)) => {
                let eval = find_run(&training_dir.join("eval"));
                let s = report_run(&run, eval.as_deref())?;
                let returns = RunLogs::read(&run)?.returns;
                match curves.iter_mut().find(|(p, _)| *p == t.policy) {
                    Some((_, seeds)) => seeds.push(returns),
                    None => curves.push((t.policy, vec![returns])),
                }
                Ok(s)
            }
        };
        rows.push((t.clone(), summary));
    }
    Ok((rows, curves))
}

/// `curves-<policy>.png` per policy and `curves-policies.png` of them all.
fn draw_curves(name: &str, curves: &Curves, dir: &Path) -> Result<(), ReportError> {
    let episodes = curves
        .iter()
        .flat_map(|(_, s)| s.iter().map(Vec::len))
        .max()
        .unwrap_or(1);
    let window = (episodes / 50).max(1);
    for (policy, seeds) in curves {
        plots::learning_curves(
            &[(policy.to_string(), seeds.clone())],
            window,
            &format!(
                "{}: {policy}, mean return per episode ± 1 SD across seeds",
                name
            ),
            &dir.join(format!("curves-{policy}.png")),
        )?;
    }
    if !curves.is_empty() {
        let labelled: Vec<(String, Vec<Vec<f64>>)> = curves
            .iter()
            .map(|(p, s)| (p.to_string(), s.clone()))
            .collect();
        plots::learning_curves(
            &labelled,
            window,
            &format!("{}: all policies, mean return per episode ± 1 SD", name),
            &dir.join("curves-policies.png"),
        )?;
    }
    Ok(())
}

/// `results.json`: every training with its result or why it has none.
fn write_results(dir: &Path, rows: &[Row]) -> Result<(), ReportError> {
    let results: Vec<serde_json::Value> = rows
        .iter()
        .map(|(t, s)| match s {
            Ok(s) => serde_json::json!({ "training": t, "result": s }),
            Err(why) => serde_json::json!({ "training": t, "missing": why.to_string() }),
        })
        .collect();
    let path = dir.join("results.json");
    std::fs::write(
        &path,
        serde_json::to_string_pretty(&results).map_err(|e| io(&path, e))?,
    )
    .map_err(|e| io(&path, e))
}
