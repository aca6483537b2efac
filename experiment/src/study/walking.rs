//! The walking study (`experiments/walking-study.toml`): the controllers a walking experiment
//! trained (`from = "walk"`), evaluated again, greedily, under each condition of the file: a
//! command delay on one leg, a tripod or every leg; observation and neighbour delays; a slower
//! leg; the servo bus profiles; rough ground; a limp, locked or removed leg; pushes. Nothing is
//! trained again: each condition is one `launch --eval RUN --eval-with CONDITION.toml`.
//!
//! Measures of each (policy, seed, condition): the speed kept (the evaluation's speed over the
//! same controller's speed under `none`, flat ground and no delay), falls per minute, the
//! sideways drift, the share of steps with the torso up, the feet's swing shares. Per policy and
//! delay scope, the *breaking delay*: the command delay, interpolated between the delays run,
//! at which the speed kept falls below 50 %, with a 95 % confidence interval over seeds.
//! Written into the study directory: `study.json`, `study.csv`, `study.md` and the figures
//! `speed-kept-delay.png`, `heatmap.png` and `footfall-<condition>-<training>.png`.

use super::{
    Condition, DelayAxes, Layout, Measures, NONE, Row, Series, Trained, World, check_conditions,
    delay_points, delay_scopes, plot_delays, unmeasured_section, write_csv,
};
use crate::controllers::{best_against_centralized, controller_of};
use crate::error::SpecError;
use crate::plots::{Drawn, FONT, PlotError, plot_error, register_font};
use crate::report::{Manifest, find_run, training_finished};
use crate::stats::mean_ci95;
use crate::walk::{EvalSteps, footfall, read_eval_steps, read_walk};
use plotters::prelude::*;
use serde::{Deserialize, Serialize};
use shared::RunConfig;
use shared::run_config::PolicyKind;
use shared::run_dir;
use std::path::{Path, PathBuf};

/// What is left of the trained run's world under a condition of this study: nothing, each
/// condition is measured in the nominal world but for itself.
pub const WORLD: World = World::Nominal;

/// The study's plan in its directory: what it evaluates under which conditions.
pub const PLAN: &str = "plan.json";

#[derive(Clone, Copy, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
struct QuickFile {
    eval_episodes: u64,
}

#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
struct StudyFile {
    name: String,
    /// The experiment whose trained controllers are evaluated.
    from: String,
    /// The policies to evaluate (empty: all the experiment trained).
    #[serde(default)]
    policies: Vec<String>,
    eval_episodes: u64,
    quick: Option<QuickFile>,
    /// Command delays (control steps) put on each of `delay_scopes` in turn.
    #[serde(default)]
    delays: Vec<u32>,
    #[serde(default)]
    delay_scopes: Vec<String>,
    #[serde(default)]
    condition: Vec<Condition>,
}

/// A walking study, resolved.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WalkingStudy {
    pub name: String,
    pub from: String,
    pub quick: bool,
    pub policies: Vec<PolicyKind>,
    pub eval_episodes: u64,
    /// `none` first, then the command delays, then the file's conditions.
    pub conditions: Vec<Condition>,
}

/// Whether the TOML file at `path` is a walking study (it names the experiment it takes its
/// controllers `from`) rather than an experiment of trainings.
pub fn is_study_file(path: &Path) -> bool {
    std::fs::read_to_string(path)
        .ok()
        .and_then(|t| t.parse::<toml::Table>().ok())
        .is_some_and(|t| t.contains_key("from") && !t.contains_key("training"))
}

impl StudyFile {
    fn resolve(self, quick: bool) -> Result<WalkingStudy, (&'static str, String)> {
        let eval_episodes = match (quick, self.quick) {
            (false, _) => self.eval_episodes,
            (true, Some(q)) => q.eval_episodes,
            (true, None) => return Err(("quick", "no [quick] preset in this file".into())),
        };
        if eval_episodes == 0 {
            return Err(("eval_episodes", "must be at least 1".into()));
        }
        let policies = (self.policies.iter())
            .map(|p| {
                p.parse::<PolicyKind>()
                    .map_err(|e| ("policies", e.to_string()))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let mut conditions = vec![Condition::none()];
        conditions.extend(super::command_delays(&self.delay_scopes, &self.delays));
        for mut c in self.condition {
            if c.family.is_empty() {
                c.family = c.name.clone();
            }
            conditions.push(c);
        }
        check_conditions(&conditions, WORLD).map_err(|m| ("condition", m.0))?;
        Ok(WalkingStudy {
            name: self.name,
            from: self.from,
            quick,
            policies,
            eval_episodes,
            conditions,
        })
    }
}

impl WalkingStudy {
    /// Reads and checks a walking study file; with `quick`, its `[quick]` preset.
    pub fn load(path: &Path, quick: bool) -> Result<WalkingStudy, SpecError> {
        let p = path.display().to_string();
        let read = |message: String| SpecError::Read {
            path: p.clone(),
            message,
        };
        let text = std::fs::read_to_string(path).map_err(|e| read(e.to_string()))?;
        let file: StudyFile = toml::from_str(&text).map_err(|e| read(e.to_string()))?;
        file.resolve(quick)
            .map_err(|(entry, message)| SpecError::Invalid {
                path: p.clone(),
                entry: entry.into(),
                message,
            })
    }
}

/// The experiment directories `<from>-<time>` (`<from>-quick-<time>` with `quick`) in `out`,
/// oldest first.
pub fn experiment_dirs(out: &Path, from: &str, quick: bool) -> Vec<PathBuf> {
    let prefix = if quick {
        format!("{from}-quick-")
    } else {
        format!("{from}-")
    };
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(out)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| {
            let name = e.file_name().to_string_lossy().to_string();
            name.strip_prefix(&prefix)
                .is_some_and(|rest| rest.starts_with(|c: char| c.is_ascii_digit()))
        })
        .map(|e| e.path())
        .collect();
    dirs.sort();
    dirs
}

/// Every finished training of the experiment directories `dirs` of `policies` (all when
/// empty), the newest directory's where a name is in several; in the experiments' order.
pub fn find_trained(dirs: &[PathBuf], policies: &[PolicyKind]) -> Vec<Trained> {
    let mut found: Vec<Trained> = Vec::new();
    for dir in dirs {
        let Ok(text) = std::fs::read_to_string(dir.join("manifest.json")) else {
            continue;
        };
        let Ok(manifest) = serde_json::from_str::<Manifest>(&text) else {
            continue;
        };
        for t in &manifest.trainings {
            let tdir = dir.join(&t.name);
            let wanted = policies.is_empty() || policies.contains(&t.policy);
            let Some(run) = find_run(&tdir).filter(|_| wanted && training_finished(&tdir)) else {
                continue;
            };
            let trained = Trained {
                name: t.name.clone(),
                policy: t.policy,
                seed: t.seed,
                run: std::path::absolute(&run).unwrap_or(run),
            };
            match found.iter_mut().find(|f| f.name == t.name) {
                Some(f) => *f = trained,
                None => found.push(trained),
            }
        }
    }
    found
}

/// Where a study finds its trained controllers.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Sources {
    /// Every `<from>-<time>` experiment directory in this directory, as it is when the study
    /// runs (or continues: trainings finished since then join the study).
    Newest(PathBuf),
    /// These experiment directories.
    Dirs(Vec<PathBuf>),
}

/// The study directory's plan (`plan.json`).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Plan {
    pub study: WalkingStudy,
    pub sources: Sources,
    pub trained: Vec<Trained>,
}

impl Plan {
    /// The plan of `study`, with every finished training its sources hold.
    pub fn new(study: WalkingStudy, sources: Sources) -> Plan {
        let mut plan = Plan {
            study,
            sources,
            trained: Vec::new(),
        };
        plan.refresh();
        plan
    }

    /// The experiment directories of its sources whose `manifest.json` is there but cannot be
    /// read (their trainings cannot join the study), each with why.
    pub fn unreadable_sources(&self) -> Vec<String> {
        (self.source_dirs().iter())
            .filter_map(|dir| {
                let path = dir.join("manifest.json");
                let text = std::fs::read_to_string(&path).ok()?;
                let e = serde_json::from_str::<Manifest>(&text).err()?;
                Some(format!("{}: {e}", path.display()))
            })
            .collect()
    }

    fn source_dirs(&self) -> Vec<PathBuf> {
        match &self.sources {
            Sources::Newest(out) => experiment_dirs(out, &self.study.from, self.study.quick),
            Sources::Dirs(dirs) => dirs.clone(),
        }
    }

    /// Adds the trainings of its sources that finished since (those it has stay as they are);
    /// returns their names.
    pub fn refresh(&mut self) -> Vec<String> {
        let dirs = self.source_dirs();
        let mut added = Vec::new();
        for t in find_trained(&dirs, &self.study.policies) {
            if !self.trained.iter().any(|have| have.name == t.name) {
                added.push(t.name.clone());
                self.trained.push(t);
            }
        }
        added
    }
}

/// What the walking study measures of one evaluation, all its episodes together.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Walk {
    /// Distance over the episodes' full length (an episode that a fall ended walks no further).
    pub speed_m_s: f64,
    /// Distance over the seconds walked (until the falls).
    pub walked_speed_m_s: f64,
    /// `speed_m_s` over the same controller's under `none` (set by [`rows`]).
    pub speed_kept: f64,
    pub falls: u64,
    /// Falls per minute walked.
    pub falls_per_min: f64,
    pub lateral_drift_fraction: f64,
    pub height_ok_fraction: f64,
    pub swing_fraction_min: f64,
    pub swing_fraction_max: f64,
    pub seconds: f64,
}

impl Measures for Walk {
    fn measure(run: &Path) -> Result<Walk, String> {
        let walk = (run_dir::read_summary(run).map_err(|e| e.to_string())?.walk)
            .ok_or("its summary has no walk")?;
        let episodes = read_walk(run).map_err(|e| e.to_string())?;
        let config = RunConfig::load(&run.join(run_dir::CONFIG)).map_err(|e| e.to_string())?;
        let full = episodes.len() as f64 * config.episode_steps as f64 / config.sim.control_hz;
        let falls = episodes.iter().filter(|m| m.fell).count() as u64;
        Ok(Walk {
            speed_m_s: walk.distance_m / full.max(1e-9),
            walked_speed_m_s: walk.speed_m_s,
            speed_kept: f64::NAN,
            falls,
            falls_per_min: falls as f64 / (walk.seconds / 60.0).max(1e-9),
            lateral_drift_fraction: walk.lateral_drift_fraction,
            height_ok_fraction: walk.height_ok_fraction,
            swing_fraction_min: walk.swing_fraction_min,
            swing_fraction_max: walk.swing_fraction_max,
            seconds: walk.seconds,
        })
    }

    fn unmeasured() -> Walk {
        Walk {
            speed_m_s: f64::NAN,
            walked_speed_m_s: f64::NAN,
            speed_kept: f64::NAN,
            falls: 0,
            falls_per_min: f64::NAN,
            lateral_drift_fraction: f64::NAN,
            height_ok_fraction: f64::NAN,
            swing_fraction_min: f64::NAN,
            swing_fraction_max: f64::NAN,
            seconds: f64::NAN,
        }
    }
}

/// A row of the walking study (of `study.json` and `study.csv`).
pub type WalkRow = Row<Walk>;

/// Every evaluation of the study in `dir`: a row each, with its error where it failed or has
/// not run; the speed kept is of the same controller's speed under `none`.
pub fn rows(dir: &Path, plan: &Plan) -> Vec<WalkRow> {
    let layout = Layout::walking(dir);
    let mut rows: Vec<WalkRow> = super::rows(&layout, &plan.trained, &plan.study.conditions, WORLD);
    let reference: Vec<(String, f64)> = (rows.iter())
        .filter(|r| r.key.condition == NONE && r.measured())
        .map(|r| (r.key.training.clone(), r.measures.speed_m_s))
        .collect();
    for r in &mut rows {
        let none = reference.iter().find(|(t, _)| *t == r.key.training);
        let kept = (none.filter(|(_, s)| s.abs() > 1e-9)).map(|(_, s)| r.measures.speed_m_s / s);
        r.measures.speed_kept = kept.unwrap_or(f64::NAN);
    }
    rows
}

/// The delay at which `points` (delay, speed kept), sorted by delay, first fall below `bar`,
/// interpolated linearly; None if they never do.
pub fn breaking_delay(points: &[(f64, f64)], bar: f64) -> Option<f64> {
    let first = points.first()?;
    if first.1 < bar {
        return Some(first.0);
    }
    points.windows(2).find_map(|w| {
        let ((d0, k0), (d1, k1)) = (w[0], w[1]);
        (k1 < bar).then(|| d0 + (d1 - d0) * (k0 - bar) / (k0 - k1))
    })
}

/// The breaking delay of one policy on one delay scope, over its seeds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BreakingDelay {
    pub policy: PolicyKind,
    pub controller: String,
    pub scope: String,
    /// Mean over seeds, control steps; a seed whose speed never fell below 50 % counts as the
    /// largest delay run (then the mean is a lower bound, and `censored_seeds` says how many).
    pub breaking_delay_steps: f64,
    pub ci95: f64,
    pub per_seed: Vec<Option<f64>>,
    pub censored_seeds: usize,
    pub max_delay_steps: u32,
}

/// Every controller's breaking delay on every delay scope of `study`.
pub fn breaking_delays(rows: &[WalkRow], study: &WalkingStudy) -> Vec<BreakingDelay> {
    let (scopes, max_delay) = delay_scopes(&study.conditions);
    let mut out = Vec::new();
    for (policy, controller) in controllers_of(rows) {
        let trainings = trainings_of(rows, &controller);
        for scope in &scopes {
            let per_seed: Vec<Option<f64>> = (trainings.iter())
                .map(|t| breaking_delay(&delay_points(rows, t, scope, |m| m.speed_kept), 0.5))
                .collect();
            let values: Vec<f64> = (per_seed.iter())
                .map(|d| d.unwrap_or(f64::from(max_delay)))
                .collect();
            let (mean, ci) = mean_ci95(&values);
            out.push(BreakingDelay {
                policy,
                controller: controller.clone(),
                scope: scope.to_string(),
                breaking_delay_steps: mean,
                ci95: ci,
                censored_seeds: per_seed.iter().filter(|d| d.is_none()).count(),
                per_seed,
                max_delay_steps: max_delay,
            });
        }
    }
    out
}

/// The trainings of `controller` in `rows`, by seed.
fn trainings_of<'a>(rows: &'a [WalkRow], controller: &str) -> Vec<&'a str> {
    let mut of: Vec<(u64, &str)> = (rows.iter())
        .filter(|r| r.key.controller == controller)
        .map(|r| (r.key.seed, r.key.training.as_str()))
        .collect();
    of.sort_unstable();
    of.dedup();
    of.into_iter().map(|(_, t)| t).collect()
}

/// The controllers of `rows` with their policy, in `PolicyKind::ALL` order, then by name.
fn controllers_of(rows: &[WalkRow]) -> Vec<(PolicyKind, String)> {
    let mut out: Vec<(PolicyKind, String)> = Vec::new();
    for r in rows {
        if !out.iter().any(|(_, c)| *c == r.key.controller) {
            out.push((r.key.policy, r.key.controller.clone()));
        }
    }
    let rank = |p: PolicyKind| PolicyKind::ALL.iter().position(|&q| q == p);
    out.sort_by(|a, b| rank(a.0).cmp(&rank(b.0)).then(a.1.cmp(&b.1)));
    out
}

/// `study.json`.
#[derive(Clone, Debug, Serialize)]
pub struct StudyReport {
    pub name: String,
    pub eval_episodes: u64,
    pub conditions: Vec<Condition>,
    pub trained: Vec<Trained>,
    /// One per (policy, seed, condition).
    pub rows: Vec<WalkRow>,
    /// Per policy and delay scope; `breaking_delay_steps` of the scope `all` is the headline.
    pub breaking_delay: Vec<BreakingDelay>,
    /// Per trained controller: the mean speed kept over the conditions it can feel.
    pub robustness: Vec<Robustness>,
    /// The most robust decentralized controller against the centralized one, over seeds.
    pub robustness_welch: Option<crate::stats::Welch>,
    /// The evaluations' wall clock, from `wall-clock.txt`.
    pub wall_clock: Vec<String>,
}

/// One trained controller's robustness score: its mean speed kept over every condition of the
/// study that it can feel (`felt`), the flat ground without delay (`none`) aside.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Robustness {
    pub policy: PolicyKind,
    pub controller: String,
    pub seed: u64,
    pub training: String,
    pub robustness_score: f64,
    /// How many conditions it is the mean of.
    pub conditions: usize,
}

/// Every trained controller's robustness score.
pub fn robustness(rows: &[WalkRow]) -> Vec<Robustness> {
    let mut out: Vec<Robustness> = Vec::new();
    for r in rows
        .iter()
        .filter(|r| r.key.felt && r.key.condition != "none")
    {
        match out.iter_mut().find(|o| o.training == r.key.training) {
            Some(o) => {
                o.robustness_score += r.measures.speed_kept;
                o.conditions += 1;
            }
            None => out.push(Robustness {
                policy: r.key.policy,
                controller: r.key.controller.clone(),
                seed: r.key.seed,
                training: r.key.training.clone(),
                robustness_score: r.measures.speed_kept,
                conditions: 1,
            }),
        }
    }
    for o in &mut out {
        o.robustness_score /= o.conditions.max(1) as f64;
    }
    out
}

/// Welch's test of the robustness scores of the most robust decentralized controller (by its
/// mean over seeds) against the centralized one's (None: either is missing, or has one seed).
pub fn robustness_welch(scores: &[Robustness]) -> Option<crate::stats::Welch> {
    let samples: Vec<(PolicyKind, &str, f64)> = (scores.iter())
        .map(|s| (s.policy, s.controller.as_str(), s.robustness_score))
        .collect();
    best_against_centralized(&samples)
}

/// The table: per condition, each policy's mean speed kept ± CI and falls per minute.
pub fn table(rows: &[WalkRow], study: &WalkingStudy, breaking: &[BreakingDelay]) -> String {
    let controllers = controllers_of(rows);
    let names: Vec<&str> = controllers.iter().map(|(_, c)| c.as_str()).collect();
    let mut t = format!(
        "Speed kept (mean ± 95 % CI over seeds) and falls per minute walked (mean); n/a: a \
         condition the policy cannot feel (observation delays and rate dividers act in the legs' \
         own controllers, neighbour knobs only on controllers that hear their neighbours).\n\n\
         | condition | {} |\n|---|{}\n",
        names.join(" | "),
        "---|".repeat(names.len())
    );
    for c in &study.conditions {
        let cells: Vec<String> = names
            .iter()
            .map(|&controller| {
                let of: Vec<&WalkRow> = (rows.iter())
                    .filter(|r| r.key.controller == controller && r.key.condition == c.name)
                    .collect();
                if of.is_empty() {
                    return "–".into();
                }
                if of.iter().all(|r| !r.key.felt) {
                    return "n/a (not felt)".into();
                }
                let kept: Vec<f64> = of.iter().map(|r| r.measures.speed_kept).collect();
                let falls: Vec<f64> = of.iter().map(|r| r.measures.falls_per_min).collect();
                let falls = crate::stats::mean(&falls);
                let (m, ci) = mean_ci95(&kept);
                format!("{:.0} ± {:.0} % · {falls:.1}/min", 100.0 * m, 100.0 * ci)
            })
            .collect();
        t.push_str(&format!("| {} | {} |\n", c.name, cells.join(" | ")));
    }
    t.push_str("\nBreaking delay (speed kept below 50 %), control steps of 20 ms, mean ± 95 % CI over seeds:\n\n| controller | scope | breaking delay | seeds that never broke |\n|---|---|---|---|\n");
    for b in breaking {
        let bound = if b.censored_seeds > 0 { "≥ " } else { "" };
        t.push_str(&format!(
            "| {} | {} | {bound}{:.2} ± {:.2} | {} of {} (counted as {}) |\n",
            b.controller,
            b.scope,
            b.breaking_delay_steps,
            b.ci95,
            b.censored_seeds,
            b.per_seed.len(),
            b.max_delay_steps
        ));
    }
    t
}

/// The robustness scores per seed and the Welch test, as a section of `study.md`.
fn robustness_table(scores: &[Robustness], welch: Option<&crate::stats::Welch>) -> String {
    let mut t = String::from(
        "\nRobustness score (mean speed kept over the conditions each controller can feel):\n\n\
         | controller | seed | score | conditions |\n|---|---|---|---|\n",
    );
    for s in scores {
        t.push_str(&format!(
            "| {} | {} | {:.0} % | {} |\n",
            s.controller,
            s.seed,
            100.0 * s.robustness_score,
            s.conditions
        ));
    }
    match welch {
        Some(w) => t.push_str(&format!(
            "\nWelch's test, {} against {}: {:.0} % against {:.0} %, t = {:.2}, df = {:.1}, p = {:.3}\n",
            w.a,
            w.b,
            100.0 * w.mean_a,
            100.0 * w.mean_b,
            w.t,
            w.df,
            w.p
        )),
        None => t.push_str(
            "\nWelch's test: needs a decentralized and the centralized controller, two seeds each\n",
        ),
    }
    t
}

/// One row per (policy, seed, condition) of `results.json`: what the study measured and the
/// controller's robustness score.
#[derive(Debug, Serialize)]
struct ResultRow<'a> {
    policy: PolicyKind,
    controller: &'a str,
    seed: u64,
    condition: &'a str,
    speed_kept: f64,
    falls_per_min: f64,
    speed_m_s: f64,
    felt: bool,
    robustness_score: Option<f64>,
    /// Why the row has no measures (null where it has them).
    error: Option<&'a str>,
}

fn result_rows<'a>(rows: &'a [WalkRow], scores: &[Robustness]) -> Vec<ResultRow<'a>> {
    (rows.iter())
        .map(|r| ResultRow {
            policy: r.key.policy,
            controller: &r.key.controller,
            seed: r.key.seed,
            condition: &r.key.condition,
            speed_kept: r.measures.speed_kept,
            falls_per_min: r.measures.falls_per_min,
            speed_m_s: r.measures.speed_m_s,
            felt: r.key.felt,
            robustness_score: (scores.iter())
                .find(|s| s.training == r.key.training)
                .map(|s| s.robustness_score),
            error: r.error.as_deref(),
        })
        .collect()
}

/// Writes the study's report into `dir`; returns the table.
pub fn report(dir: &Path) -> Result<String, crate::report::ReportError> {
    let io = |p: &Path, e: &dyn std::fmt::Display| crate::report::ReportError::Io {
        path: p.display().to_string(),
        message: e.to_string(),
    };
    let plan_path = dir.join(PLAN);
    let text = std::fs::read_to_string(&plan_path).map_err(|e| io(&plan_path, &e))?;
    let plan: Plan = serde_json::from_str(&text).map_err(|e| io(&plan_path, &e))?;
    let all = rows(dir, &plan);
    let rows: Vec<WalkRow> = all.iter().filter(|r| r.measured()).cloned().collect();
    let breaking = breaking_delays(&rows, &plan.study);
    let scores = robustness(&rows);
    let welch = robustness_welch(&scores);
    let wall_clock = std::fs::read_to_string(dir.join("wall-clock.txt"))
        .map(|t| t.lines().map(str::to_string).collect())
        .unwrap_or_default();
    let out = StudyReport {
        name: plan.study.name.clone(),
        eval_episodes: plan.study.eval_episodes,
        conditions: plan.study.conditions.clone(),
        trained: plan.trained.clone(),
        rows: all.clone(),
        breaking_delay: breaking.clone(),
        robustness: scores.clone(),
        robustness_welch: welch.clone(),
        wall_clock,
    };
    let json = dir.join("study.json");
    let text = serde_json::to_string_pretty(&out).map_err(|e| io(&json, &e))?;
    std::fs::write(&json, text).map_err(|e| io(&json, &e))?;
    write_csv(&dir.join("study.csv"), &all).map_err(|e| io(&dir.join("study.csv"), &e))?;
    let mut table = table(&rows, &plan.study, &breaking);
    table.push_str(&robustness_table(&scores, welch.as_ref()));
    table.push_str(&unmeasured_section(&all));
    std::fs::write(dir.join("study.md"), &table).map_err(|e| io(&dir.join("study.md"), &e))?;
    let results = dir.join("results.json");
    let text =
        serde_json::to_string_pretty(&result_rows(&all, &scores)).map_err(|e| io(&results, &e))?;
    std::fs::write(&results, text).map_err(|e| io(&results, &e))?;
    if !rows.is_empty() {
        plot_delay(&rows, &plan.study, &dir.join("speed-kept-delay.png"))?;
        heatmap(&rows, &plan.study, &dir.join("heatmap.png"))?;
        footfalls(dir, &plan)?;
    }
    Ok(table)
}

/// Speed kept against the command delay: a panel per scope, a line per controller (mean over
/// seeds) in a band of its 95 % confidence interval.
fn plot_delay(rows: &[WalkRow], study: &WalkingStudy, png: &Path) -> Result<(), PlotError> {
    let (scopes, max_delay) = delay_scopes(&study.conditions);
    let axes = DelayAxes {
        scopes,
        max_delay,
        x_desc: "delay, control steps of 20 ms",
        y_desc: "speed kept (of the same controller's, no delay)",
        y: 0.0..1.4,
        bar: Some(0.5),
    };
    let series = |scope: &str| {
        (controllers_of(rows).into_iter())
            .map(|(_, controller)| Series {
                points: delay_band(rows, &controller, scope),
                label: controller,
            })
            .collect()
    };
    plot_delays(png, &axes, series)
}

/// (delay, mean speed kept, CI half-width) of `controller` on `scope`, over its seeds.
fn delay_band(rows: &[WalkRow], controller: &str, scope: &str) -> Vec<(f64, f64, f64)> {
    let per_seed: Vec<Vec<(f64, f64)>> = (trainings_of(rows, controller).into_iter())
        .map(|t| delay_points(rows, t, scope, |m| m.speed_kept))
        .collect();
    let mut delays: Vec<f64> = per_seed.iter().flatten().map(|p| p.0).collect();
    delays.sort_by(f64::total_cmp);
    delays.dedup();
    (delays.into_iter())
        .map(|d| {
            let kept: Vec<f64> = (per_seed.iter().flatten())
                .filter(|p| p.0 == d)
                .map(|p| p.1)
                .collect();
            let (m, ci) = mean_ci95(&kept);
            (d, m, ci)
        })
        .collect()
}

/// A cell per (condition, policy), coloured by the mean speed kept over seeds.
fn heatmap(rows: &[WalkRow], study: &WalkingStudy, png: &Path) -> Result<(), PlotError> {
    register_font();
    let controllers = controllers_of(rows);
    let policies: Vec<&str> = controllers.iter().map(|(_, c)| c.as_str()).collect();
    let names: Vec<&str> = study.conditions.iter().map(|c| c.name.as_str()).collect();
    let height = 120 + 24 * names.len() as u32;
    let root =
        BitMapBackend::new(png, (260 + 170 * policies.len() as u32, height)).into_drawing_area();
    let draw = || -> Drawn {
        let e = |e: DrawingAreaErrorKind<_>| format!("{e:?}");
        root.fill(&WHITE).map_err(e)?;
        let mut chart = ChartBuilder::on(&root)
            .caption("speed kept, mean over seeds", (FONT, 20))
            .margin(12)
            .x_label_area_size(30)
            .y_label_area_size(160)
            .build_cartesian_2d(0.0..policies.len() as f64, 0.0..names.len() as f64)
            .map_err(e)?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_labels(policies.len() * 2 + 1)
            .y_labels(names.len() * 2 + 1)
            .x_label_formatter(&|x| label_at(*x, &policies))
            .y_label_formatter(&|y| label_at(names.len() as f64 - *y, &names))
            .label_style((FONT, 13))
            .draw()
            .map_err(e)?;
        for (pi, &controller) in policies.iter().enumerate() {
            for (ci, name) in names.iter().enumerate() {
                let kept: Vec<f64> = (rows.iter())
                    .filter(|r| {
                        r.key.controller == controller && r.key.condition == *name && r.key.felt
                    })
                    .map(|r| r.measures.speed_kept)
                    .collect();
                let (m, _) = mean_ci95(&kept);
                let y = (names.len() - 1 - ci) as f64;
                let colour = kept_colour(m);
                let (x0, x1) = (pi as f64 + 0.02, pi as f64 + 0.98);
                chart
                    .draw_series([Rectangle::new(
                        [(x0, y + 0.04), (x1, y + 0.96)],
                        colour.filled(),
                    )])
                    .map_err(e)?;
                let text = if m.is_finite() {
                    format!("{:.0} %", 100.0 * m)
                } else {
                    "n/a".into()
                };
                chart
                    .draw_series([Text::new(text, (pi as f64 + 0.42, y + 0.7), (FONT, 13))])
                    .map_err(e)?;
            }
        }
        root.present().map_err(e)?;
        Ok(())
    };
    draw().map_err(plot_error(png))
}

/// The label of the cell that `x` (an axis position) falls in, at cell centres only.
fn label_at(x: f64, labels: &[&str]) -> String {
    let i = x.floor();
    if (x - i - 0.5).abs() > 0.26 || i < 0.0 {
        return String::new();
    }
    labels
        .get(i as usize)
        .map_or(String::new(), |l| l.to_string())
}

/// Red (0) through yellow (0.5) to green (1 and more); grey for no value.
fn kept_colour(k: f64) -> RGBColor {
    if !k.is_finite() {
        return RGBColor(200, 200, 200);
    }
    let k = k.clamp(0.0, 1.0);
    let (r, g) = if k < 0.5 {
        (230.0, 80.0 + 300.0 * k)
    } else {
        (230.0 - 360.0 * (k - 0.5), 230.0)
    };
    RGBColor(r as u8, g as u8, 90)
}

/// The footfall diagram of each controller's first seed under each condition that makes a leg
/// limp (`footfall-<condition>-<training>.png`), beside its own under `none`.
fn footfalls(dir: &Path, plan: &Plan) -> Result<(), PlotError> {
    let limp: Vec<&Condition> = (plan.study.conditions.iter())
        .filter(|c| c.name == NONE || c.family == "limp")
        .collect();
    let mut controllers: Vec<String> = plan
        .trained
        .iter()
        .map(|t| controller_of(&t.name))
        .collect();
    controllers.dedup();
    for controller in controllers {
        let of = |t: &&Trained| controller_of(&t.name) == controller;
        let Some(t) = plan.trained.iter().filter(of).min_by_key(|t| t.seed) else {
            continue;
        };
        let dt =
            RunConfig::load(&t.run.join(run_dir::CONFIG)).map_or(0.02, |c| 1.0 / c.sim.control_hz);
        for c in &limp {
            let Some(run) = find_run(&Layout::walking(dir).eval_dir(&t.name, &c.name)) else {
                continue;
            };
            let Ok(steps): Result<EvalSteps, _> = read_eval_steps(&run, dt) else {
                continue;
            };
            let title = format!("{} under {}: feet on the ground (black)", t.name, c.name);
            let png = dir.join(format!("footfall-{}-{}.png", c.name, t.name));
            footfall(&steps, &title, &png)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared::latency_knobs::LatencyConfig;
    use shared::scenario::TerrainConfig;

    const FILE: &str = r#"
name = "ws"
from = "walk"
eval_episodes = 3
delays = [0, 1, 2]
delay_scopes = ["L1", "all"]
[quick]
eval_episodes = 1
[[condition]]
name = "limp-L1"
family = "limp"
faults = { L1 = { mode = "limp" } }
[[condition]]
name = "rough-2cm"
terrain = { kind = "heightfield", amplitude_m = 0.02 }
"#;

    fn load(text: &str, quick: bool) -> Result<WalkingStudy, String> {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("s.toml");
        std::fs::write(&path, text).unwrap();
        assert!(is_study_file(&path));
        WalkingStudy::load(&path, quick).map_err(|e| e.to_string())
    }

    /// An evaluation that failed, or has not run, is a row with its error and a line of the
    /// report, not a gap.
    #[test]
    fn an_evaluation_without_measures_is_a_row_with_its_error() {
        let dir = tempfile::tempdir().unwrap();
        let plan = Plan {
            study: load(FILE, false).unwrap(),
            sources: Sources::Dirs(Vec::new()),
            trained: vec![Trained {
                name: "tripod-1".into(),
                policy: PolicyKind::Tripod,
                seed: 1,
                run: dir.path().join("trained"),
            }],
        };
        // `all-d2` began (its directory exists) and left no run; the others never began.
        std::fs::create_dir_all(Layout::walking(dir.path()).eval_dir("tripod-1", "all-d2"))
            .unwrap();
        let rows = rows(dir.path(), &plan);
        assert_eq!(rows.len(), plan.study.conditions.len());
        assert!(
            rows.iter()
                .all(|r| !r.measured() && r.measures.speed_m_s.is_nan())
        );
        let failed = rows.iter().find(|r| r.key.condition == "all-d2").unwrap();
        let error = failed.error.as_deref().unwrap();
        assert!(error.contains("failed before it began") && error.contains("all-d2.log"));
        assert!(rows[0].error.as_deref().unwrap().starts_with("not run"));
        let section = unmeasured_section(&rows);
        assert!(section.contains("(7 of 7)") && section.contains("tripod-1 under all-d2: no run"));
        assert_eq!(unmeasured_section::<Walk>(&[]), "");
    }

    #[test]
    fn a_study_file_resolves_into_none_the_delays_and_its_conditions() {
        let s = load(FILE, false).unwrap();
        let names: Vec<&str> = s.conditions.iter().map(|c| c.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "none",
                "L1-d1",
                "L1-d2",
                "all-d1",
                "all-d2",
                "limp-L1",
                "rough-2cm"
            ]
        );
        assert_eq!(s.eval_episodes, 3);
        assert_eq!(load(FILE, true).unwrap().eval_episodes, 1);
        assert_eq!(s.conditions[6].family, "rough-2cm");
        let toml = s.conditions[5].overrides_toml(WORLD).unwrap();
        assert!(
            toml.contains("[faults.L1]") && toml.contains("mode = \"limp\""),
            "{toml}"
        );
        // The tables the condition does not name are nominal, not the trained run's.
        #[derive(serde::Deserialize)]
        struct Read {
            latency: LatencyConfig,
            terrain: TerrainConfig,
        }
        let read: Read = toml::from_str(&toml).unwrap();
        assert_eq!(read.latency, LatencyConfig::default(), "{toml}");
        assert_eq!(read.terrain, TerrainConfig::default(), "{toml}");
        let trained = RunConfig {
            latency: s.conditions[1].latency.clone().unwrap(),
            ..RunConfig::default()
        };
        let limp = s.conditions[5].apply(&trained, WORLD).unwrap();
        assert_eq!(limp.latency, LatencyConfig::default());
        let applied = s.conditions[1].apply(&RunConfig::default(), WORLD).unwrap();
        let l1 = applied.latency.leg(shared::Leg::L1);
        assert_eq!(l1.command_delay, shared::latency_knobs::Delay::Steps(1));
    }

    #[test]
    fn bad_conditions_are_refused_with_their_name() {
        for (extra, wanted) in [
            (
                "[[condition]]\nname = \"x\"\nfaults = { L7 = { mode = \"limp\" } }\n",
                "faults.L7",
            ),
            (
                "[[condition]]\nname = \"x\"\nfaults = { L1 = { mode = \"wobbly\" } }\n",
                "wobbly",
            ),
            (
                "[[condition]]\nname = \"x\"\nterrain = { kind = \"heightfield\", amplitude_m = -0.01 }\n",
                "terrain.amplitude_m",
            ),
            ("[[condition]]\nname = \"none\"\n", "second condition"),
        ] {
            let err = load(&format!("{FILE}{extra}"), false).unwrap_err();
            assert!(err.contains(wanted), "{err}");
        }
    }

    #[test]
    fn a_condition_is_felt_only_by_the_policies_it_can_reach() {
        let s = load(
            &format!(
                "{FILE}[[condition]]\nname = \"obs\"\nlatency = {{ all = {{ observation_delay_steps = 2 }} }}\n\
                 [[condition]]\nname = \"nbr\"\nlatency = {{ all = {{ neighbour_drop = 0.5 }} }}\n"
            ),
            false,
        )
        .unwrap();
        let felt = |name: &str, p: PolicyKind| {
            s.conditions
                .iter()
                .find(|c| c.name == name)
                .unwrap()
                .felt_by(p)
        };
        assert!(felt("obs", PolicyKind::Tripod) && !felt("obs", PolicyKind::Centralized));
        assert!(felt("nbr", PolicyKind::Independent) && !felt("nbr", PolicyKind::Tripod));
        for p in PolicyKind::ALL {
            assert!(felt("L1-d2", p) && felt("limp-L1", p) && felt("rough-2cm", p));
        }
    }

    #[test]
    fn the_breaking_delay_is_interpolated_and_none_when_the_speed_holds() {
        let points = [(0.0, 1.0), (1.0, 0.9), (2.0, 0.7), (4.0, 0.3)];
        let d = breaking_delay(&points, 0.5).unwrap();
        assert!((d - 3.0).abs() < 1e-9, "{d}");
        assert_eq!(breaking_delay(&[(0.0, 1.0), (4.0, 0.6)], 0.5), None);
        assert_eq!(breaking_delay(&[(0.0, 0.4)], 0.5), Some(0.0));
    }

    fn row(policy: PolicyKind, seed: u64, condition: &str, kept: f64, felt: bool) -> WalkRow {
        WalkRow {
            key: super::super::Key {
                policy,
                controller: policy.to_string(),
                seed,
                training: format!("{policy}-{seed}"),
                condition: condition.into(),
                family: "latency".into(),
                scope: None,
                delay_steps: None,
                real_time: false,
                felt,
            },
            measures: Walk {
                speed_m_s: 0.3 * kept,
                walked_speed_m_s: 0.3 * kept,
                speed_kept: kept,
                falls: 0,
                falls_per_min: 0.0,
                lateral_drift_fraction: 0.0,
                height_ok_fraction: 1.0,
                swing_fraction_min: 0.3,
                swing_fraction_max: 0.4,
                seconds: 60.0,
            },
            error: None,
        }
    }

    #[test]
    fn the_robustness_score_is_the_mean_kept_over_the_felt_conditions() {
        let (t, c) = (PolicyKind::Tripod, PolicyKind::Centralized);
        let mut rows = Vec::new();
        for seed in 1..=3 {
            rows.push(row(t, seed, "none", 1.0, true));
            rows.push(row(t, seed, "all-d2", 0.8 + 0.01 * seed as f64, true));
            rows.push(row(t, seed, "rough-2cm", 0.6, true));
            rows.push(row(c, seed, "none", 1.0, true));
            rows.push(row(c, seed, "all-d2", 0.4 + 0.01 * seed as f64, true));
            rows.push(row(c, seed, "obs-d2", 1.0, false)); // not felt: not counted
        }
        let scores = robustness(&rows);
        assert_eq!(scores.len(), 6);
        let tripod1 = scores.iter().find(|s| s.training == "tripod-1").unwrap();
        assert!((tripod1.robustness_score - 0.705).abs() < 1e-12);
        assert_eq!(tripod1.conditions, 2);
        let central2 = scores
            .iter()
            .find(|s| s.training == "centralized-2")
            .unwrap();
        assert!((central2.robustness_score - 0.42).abs() < 1e-12);
        let w = robustness_welch(&scores).unwrap();
        assert_eq!((w.a.as_str(), w.b.as_str()), ("tripod", "centralized"));
        assert!(w.mean_a > w.mean_b && w.p < 0.001, "{w:?}");
    }
}
