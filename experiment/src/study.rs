//! The latency study of an experiment (`[study]`): every trained controller evaluated again
//! under each condition (delays on one leg, a tripod, all legs; the Wi-Fi distribution; the
//! servo bus profiles; real time). Reads each evaluation's logs and writes `study.csv`,
//! `study.md`, `study.json` and the figures `study-delay.png` (task performance against the
//! delay, per scope) and `study-conditions.png` (every condition, per training). An evaluation
//! that failed or has not run is a row with its error, and a line of `study.md`
//! ([`unmeasured_section`], which the walking study shares).

use crate::latency_report::RunLatency;
use crate::plots::{Drawn, FONT, draw_legend, plot_error, register_font};
use crate::report::{Manifest, find_run};
use crate::spec::{LatencyCondition, Study};
use anyhow::{Context, Result};
use plotters::prelude::*;
use serde::Serialize;
use shared::run_dir::EpisodeRow;
use std::path::Path;

/// One evaluation of the study.
#[derive(Clone, Debug, Serialize)]
pub struct LatencyRow {
    pub training: String,
    pub policy: String,
    pub seed: u64,
    pub condition: String,
    pub scope: String,
    pub delay_steps: Option<u32>,
    pub real_time: bool,
    /// Mean reward per step over the evaluation's episodes.
    pub reward_per_step: f64,
    pub final_height_m: f64,
    /// Mean over the legs of the mean command age, steps; and all legs' deadline misses.
    pub command_age_steps_mean: f64,
    pub deadline_misses: u64,
    /// Why this evaluation has no measures (then they are NaN): it failed, or has not run.
    pub error: Option<String>,
}

/// A row of a study: one trained controller's evaluation under one condition.
pub trait Evaluation {
    fn training(&self) -> &str;
    fn condition(&self) -> &str;
    /// Why it has no measures; None when it has them.
    fn error(&self) -> Option<&str>;
}

impl Evaluation for LatencyRow {
    fn training(&self) -> &str {
        &self.training
    }
    fn condition(&self) -> &str {
        &self.condition
    }
    fn error(&self) -> Option<&str> {
        self.error.as_deref()
    }
}

/// The rows without measures, as a section of a study's report (empty when every evaluation
/// has them).
pub fn unmeasured_section<R: Evaluation>(rows: &[R]) -> String {
    let missing: Vec<String> = (rows.iter())
        .filter_map(|r| {
            let line = |e| format!("- {} under {}: {e}\n", r.training(), r.condition());
            r.error().map(line)
        })
        .collect();
    if missing.is_empty() {
        return String::new();
    }
    format!(
        "\n## Evaluations without measures ({} of {})\n\n{}",
        missing.len(),
        rows.len(),
        missing.concat()
    )
}

fn measure(run: &Path) -> Result<(f64, f64, f64, u64)> {
    let rows = EpisodeRow::read_all(&run.join(shared::run_dir::EPISODES))?;
    let n = rows.len().max(1) as f64;
    let per_step = rows
        .iter()
        .map(|r| f64::from(r.mean_return) / (r.steps as f64).max(1.0))
        .sum::<f64>()
        / n;
    let height = rows
        .iter()
        .map(|r| f64::from(r.final_torso_height))
        .sum::<f64>()
        / n;
    let latency = RunLatency::read(run)?;
    let legs = latency.legs.len().max(1) as f64;
    let age = latency
        .legs
        .values()
        .map(|f| f.command_age_steps_mean)
        .sum::<f64>()
        / legs;
    let misses = latency.legs.values().map(|f| f.deadline_misses).sum();
    Ok((per_step, height, age, misses))
}

/// The measures of `training`'s evaluation under `condition` in `dir`, or why there are none.
fn evaluation(dir: &Path, training: &str, condition: &str) -> Result<(f64, f64, f64, u64), String> {
    let eval = dir.join(training).join("study").join(condition);
    if !eval.is_dir() {
        return Err("not run (`experiment <experiment dir>` runs what is left)".into());
    }
    let run = find_run(&eval).ok_or_else(|| {
        format!(
            "no run in {}: the evaluation failed before it began",
            eval.display()
        )
    })?;
    measure(&run).map_err(|e| format!("{}: {e:#}", run.display()))
}

/// Every evaluation of the study: a row each, with its error where it failed or has not run.
pub fn rows(dir: &Path, manifest: &Manifest, study: &Study) -> Vec<LatencyRow> {
    let mut rows = Vec::new();
    for t in &manifest.trainings {
        for c in &study.conditions {
            let measured = evaluation(dir, &t.name, &c.name);
            let nan = (f64::NAN, f64::NAN, f64::NAN, 0);
            let (reward_per_step, final_height_m, age, misses) = *measured.as_ref().unwrap_or(&nan);
            rows.push(LatencyRow {
                training: t.name.clone(),
                policy: t.policy.to_string(),
                seed: t.seed,
                condition: c.name.clone(),
                scope: c.scope.clone(),
                delay_steps: c.delay_steps,
                real_time: c.real_time,
                reward_per_step,
                final_height_m,
                command_age_steps_mean: age,
                deadline_misses: misses,
                error: measured.err(),
            });
        }
    }
    rows
}

/// The study's table: a row per condition, a column per training.
pub fn table(rows: &[LatencyRow], study: &Study) -> String {
    let mut trainings: Vec<&str> = rows.iter().map(|r| r.training.as_str()).collect();
    trainings.dedup();
    let mut t = format!("| condition | {} |\n|---|", trainings.join(" | "));
    t.push_str(&"---|".repeat(trainings.len()));
    t.push('\n');
    for c in &study.conditions {
        let cells: Vec<String> = trainings
            .iter()
            .map(|tr| {
                rows.iter()
                    .find(|r| r.training == *tr && r.condition == c.name && r.error.is_none())
                    .map_or("–".into(), |r| {
                        format!("{:.3} ({:.3} m)", r.reward_per_step, r.final_height_m)
                    })
            })
            .collect();
        t.push_str(&format!("| {} | {} |\n", c.name, cells.join(" | ")));
    }
    t
}

/// Writes the study's files into `dir` if its manifest has a study; returns its table.
pub fn report_if_any(dir: &Path) -> Result<Option<String>> {
    let path = dir.join("manifest.json");
    let Ok(text) = std::fs::read_to_string(&path) else {
        return Ok(None);
    };
    let manifest: Manifest =
        serde_json::from_str(&text).with_context(|| path.display().to_string())?;
    let Some(study) = &manifest.study else {
        return Ok(None);
    };
    let rows = rows(dir, &manifest, study);
    let mut csv = csv::Writer::from_path(dir.join("study.csv"))?;
    for r in &rows {
        csv.serialize(r)?;
    }
    csv.flush()?;
    std::fs::write(dir.join("study.json"), serde_json::to_string_pretty(&rows)?)?;
    let table = table(&rows, study) + &unmeasured_section(&rows);
    std::fs::write(dir.join("study.md"), &table)?;
    // The figures are of the measured rows.
    let measured: Vec<LatencyRow> = rows.into_iter().filter(|r| r.error.is_none()).collect();
    if !measured.is_empty() {
        plot_delays(&measured, &study.conditions, &dir.join("study-delay.png"))?;
        plot_conditions(
            &measured,
            &study.conditions,
            &dir.join("study-conditions.png"),
        )?;
    }
    Ok(Some(table))
}

/// The range of `values`, never empty.
fn span(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    if hi > lo {
        (lo, hi)
    } else {
        (lo - 1.0, lo + 1.0)
    }
}

/// Task performance against the command delay: a panel per scope, a line per training.
fn plot_delays(rows: &[LatencyRow], conditions: &[LatencyCondition], png: &Path) -> Result<()> {
    register_font();
    let lockstep = |r: &&LatencyRow| !r.real_time && r.delay_steps.is_some();
    let mut scopes: Vec<&str> = conditions
        .iter()
        .filter(|c| c.delay_steps.is_some_and(|d| d > 0))
        .map(|c| c.scope.as_str())
        .collect();
    scopes.dedup();
    let mut trainings: Vec<&str> = rows.iter().map(|r| r.training.as_str()).collect();
    trainings.dedup();
    let max_delay = f64::from(rows.iter().filter_map(|r| r.delay_steps).max().unwrap_or(1));
    let (lo, hi) = span(rows.iter().filter(lockstep).map(|r| r.reward_per_step));
    let pad = 0.05 * (hi - lo);
    let root = BitMapBackend::new(png, (1500, 520)).into_drawing_area();
    let draw = || -> Drawn {
        let e = |e: DrawingAreaErrorKind<_>| format!("{e:?}");
        root.fill(&WHITE).map_err(e)?;
        for (panel, scope) in root
            .split_evenly((1, scopes.len().max(1)))
            .iter()
            .zip(&scopes)
        {
            let mut chart = ChartBuilder::on(panel)
                .caption(format!("command delay on {scope}"), (FONT, 18))
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(60)
                .build_cartesian_2d(-0.2..max_delay + 0.2, lo - pad..hi + pad)
                .map_err(e)?;
            chart
                .configure_mesh()
                .x_desc("delay, control steps of 20 ms (lockstep)")
                .y_desc("mean reward per step")
                .label_style((FONT, 13))
                .draw()
                .map_err(e)?;
            for (ti, training) in trainings.iter().enumerate() {
                let points = delay_points(rows, training, scope);
                let colour = Palette99::pick(ti).to_rgba();
                chart
                    .draw_series(LineSeries::new(points.clone(), colour.stroke_width(2)))
                    .map_err(e)?
                    .label(*training)
                    .legend(move |(x, y)| {
                        PathElement::new([(x, y), (x + 20, y)], colour.stroke_width(3))
                    });
                chart
                    .draw_series(points.iter().map(|&p| Circle::new(p, 4, colour.filled())))
                    .map_err(e)?;
            }
            draw_legend(&mut chart, SeriesLabelPosition::LowerLeft)?;
        }
        root.present().map_err(e)?;
        Ok(())
    };
    draw().map_err(plot_error(png))?;
    Ok(())
}

/// (delay, reward per step) of `training`'s lockstep conditions on `scope`, from no delay on.
fn delay_points(rows: &[LatencyRow], training: &str, scope: &str) -> Vec<(f64, f64)> {
    rows.iter()
        .filter(|r| !r.real_time && r.delay_steps.is_some())
        .filter(|r| r.training == training)
        .filter(|r| r.scope == scope || r.condition == "none")
        .map(|r| (f64::from(r.delay_steps.unwrap_or(0)), r.reward_per_step))
        .collect()
}

/// Every condition (bars), per training.
fn plot_conditions(rows: &[LatencyRow], conditions: &[LatencyCondition], png: &Path) -> Result<()> {
    register_font();
    let mut trainings: Vec<&str> = rows.iter().map(|r| r.training.as_str()).collect();
    trainings.dedup();
    let names: Vec<&str> = conditions.iter().map(|c| c.name.as_str()).collect();
    let (lo, hi) = rows.iter().fold((0.0f64, 0.0f64), |(lo, hi), r| {
        (lo.min(r.reward_per_step), hi.max(r.reward_per_step))
    });
    let width = trainings.len() + 1;
    let slots = (names.len() * width) as f64;
    let root = BitMapBackend::new(png, (1400, 600)).into_drawing_area();
    let draw = || -> Drawn {
        let e = |e: DrawingAreaErrorKind<_>| format!("{e:?}");
        root.fill(&WHITE).map_err(e)?;
        let mut chart = ChartBuilder::on(&root)
            .caption("stand-up under each latency condition", (FONT, 20))
            .margin(12)
            .x_label_area_size(60)
            .y_label_area_size(70)
            .build_cartesian_2d(0.0..slots, lo - 0.05..hi + 0.05)
            .map_err(e)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(names.len() * 2)
            .x_label_formatter(&|x| {
                names
                    .get((*x / width as f64) as usize)
                    .map_or(String::new(), |n| n.to_string())
            })
            .y_desc("mean reward per step")
            .label_style((FONT, 12))
            .draw()
            .map_err(e)?;
        for (ti, training) in trainings.iter().enumerate() {
            let colour = Palette99::pick(ti).to_rgba();
            let bars = names.iter().enumerate().filter_map(|(ci, name)| {
                let r = rows
                    .iter()
                    .find(|r| r.training == *training && r.condition == *name)?;
                let x = (ci * width + ti) as f64 + 0.5;
                Some(Rectangle::new(
                    [(x, 0.0), (x + 0.9, r.reward_per_step)],
                    colour.filled(),
                ))
            });
            chart
                .draw_series(bars)
                .map_err(e)?
                .label(*training)
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 5), (x + 12, y + 5)], colour.filled())
                });
        }
        draw_legend(&mut chart, SeriesLabelPosition::UpperRight)?;
        root.present().map_err(e)?;
        Ok(())
    };
    draw().map_err(plot_error(png))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::manifest::ManifestTraining;
    use shared::run_config::PolicyKind;

    fn condition(name: &str, delay_steps: Option<u32>) -> LatencyCondition {
        LatencyCondition {
            name: name.into(),
            scope: "all".into(),
            delay_steps,
            profile: None,
            real_time: false,
            latency: shared::latency_knobs::LatencyConfig::default(),
        }
    }

    /// An evaluation that failed, or has not run, is a row with its error and a line of
    /// `study.md`, not a gap.
    #[test]
    fn an_evaluation_without_measures_is_a_row_with_its_error() {
        let dir = tempfile::tempdir().unwrap();
        let study = Study {
            eval_episodes: 1,
            conditions: vec![condition("none", Some(0)), condition("all-d2", Some(2))],
        };
        let manifest = Manifest {
            name: "latency".into(),
            quick: true,
            trainings: vec![ManifestTraining {
                name: "tripod-1".into(),
                policy: PolicyKind::Tripod,
                seed: 1,
                paper: None,
                from: None,
            }],
            eval_episodes: 1,
            eval_nominal: false,
            study: Some(study.clone()),
        };
        // `all-d2` began (its directory exists) and left no run; `none` never began.
        std::fs::create_dir_all(dir.path().join("tripod-1/study/all-d2")).unwrap();
        let rows = rows(dir.path(), &manifest, &study);
        assert_eq!(rows.len(), 2);
        assert!(rows.iter().all(|r| r.reward_per_step.is_nan()));
        assert!(rows[0].error.as_deref().unwrap().starts_with("not run"));
        assert!(
            rows[1]
                .error
                .as_deref()
                .unwrap()
                .contains("failed before it began")
        );
        let section = unmeasured_section(&rows);
        assert!(section.contains("(2 of 2)") && section.contains("tripod-1 under all-d2: no run"));
        assert!(table(&rows, &study).contains("| all-d2 | – |"));
    }
}
