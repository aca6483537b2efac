//! The latency study of an experiment (`[study]`): every trained stand-up controller evaluated
//! again, after its training, under each condition: a command delay on one leg, a tripod or all
//! legs; the Wi-Fi distribution; the servo bus profiles; real time. Only the latency changes:
//! the other tables stay as trained ([`World::AsTrained`]). Each evaluation goes into
//! `<training>/study/<condition>/` ([`Layout::latency`]). The report writes `study.csv`,
//! `study.md`, `study.json` and the figures `study-delay.png` (task performance against the
//! delay, per scope) and `study-conditions.png` (every condition, per training).

use super::{
    Condition, DelayAxes, Layout, Measures, Row, Series, Trained, World, check_conditions,
    command_delays, delay_points, delay_scopes, plot_delays, unmeasured_section, write_csv,
};
use crate::error::Invalid;
use crate::latency_report::RunLatency;
use crate::plots::{Drawn, FONT, draw_legend, plot_error, register_font};
use anyhow::Result;
use plotters::prelude::*;
use serde::{Deserialize, Serialize};
use shared::latency_knobs::{BusProfile, Knobs, LatencyConfig, RandomDelay};
use shared::run_dir::EpisodeRow;
use std::path::Path;

/// What is left of the trained run's world under a condition of this study.
pub const WORLD: World = World::AsTrained;

/// `[study]` of an experiment file.
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct LatencyStudyFile {
    #[serde(default = "one")]
    eval_episodes: u64,
    /// Command delays, control steps, applied to each scope in turn (0: one condition, `none`).
    #[serde(default)]
    delays: Vec<u32>,
    /// `[latency.<scope>]` sections the delays go to: a leg, `tripod-a`, `all`, …
    #[serde(default)]
    scopes: Vec<String>,
    /// Named conditions on every leg: `wifi` (the Wi-Fi delay distribution), `one-bus`,
    /// `bus-per-leg` (the servo bus profiles).
    #[serde(default)]
    profiles: Vec<String>,
    /// Conditions (by name) also evaluated in real time, as `rt-<name>`.
    #[serde(default)]
    real_time: Vec<String>,
}

fn one() -> u64 {
    1
}

/// A latency study, resolved.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LatencyStudy {
    pub eval_episodes: u64,
    /// `none` (the nominal latency) first, then the command delays, the profiles, and the
    /// real-time ones.
    #[serde(deserialize_with = "written_conditions")]
    pub conditions: Vec<Condition>,
}

/// A condition as an experiment's manifest holds it: as it is now, or as manifests written
/// before the studies shared one condition type held it (so that those experiments still
/// continue and report).
#[derive(Deserialize)]
#[serde(untagged)]
enum Written {
    Now(Condition),
    Before {
        name: String,
        scope: String,
        delay_steps: Option<u32>,
        profile: Option<String>,
        real_time: bool,
        latency: LatencyConfig,
    },
}

fn written_conditions<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Vec<Condition>, D::Error> {
    let written: Vec<Written> = Vec::deserialize(d)?;
    let condition = |w| match w {
        Written::Now(c) => c,
        Written::Before {
            name,
            scope,
            delay_steps,
            profile,
            real_time,
            latency,
        } => {
            let delayed = delay_steps.is_some_and(|d| d > 0);
            let family = match (profile, delayed) {
                (Some(p), _) => p,
                (None, true) => "command-delay".into(),
                (None, false) => super::NONE.into(),
            };
            Condition {
                name,
                family,
                scope: delayed.then_some(scope),
                delay_steps,
                real_time,
                latency: Some(latency),
                ..Condition::none()
            }
        }
    };
    Ok(written.into_iter().map(condition).collect())
}

/// The knobs of a named profile on every leg.
fn profile_latency(profile: &str) -> Result<LatencyConfig, Invalid> {
    let bus = |bus| LatencyConfig {
        bus,
        ..LatencyConfig::default()
    };
    match profile {
        "wifi" => {
            let mut l = LatencyConfig::default();
            let knobs = Knobs {
                command_delay_random: Some(RandomDelay::Wifi),
                ..Knobs::default()
            };
            l.sections.insert("all".into(), knobs);
            Ok(l)
        }
        "one-bus" => Ok(bus(BusProfile::OneBus)),
        "bus-per-leg" => Ok(bus(BusProfile::BusPerLeg)),
        other => Err(Invalid(format!(
            "unknown profile `{other}` (wifi, one-bus or bus-per-leg)"
        ))),
    }
}

impl LatencyStudyFile {
    pub(crate) fn resolve(&self) -> Result<LatencyStudy, Invalid> {
        if self.eval_episodes == 0 {
            return Err("eval_episodes must be at least 1".into());
        }
        // `none` replaces the trained latency with the nominal one, as every condition here
        // replaces it with its own.
        let mut conditions = vec![Condition {
            latency: Some(LatencyConfig::default()),
            ..Condition::none()
        }];
        conditions.extend(command_delays(&self.scopes, &self.delays));
        for profile in &self.profiles {
            conditions.push(Condition {
                name: profile.clone(),
                family: profile.clone(),
                delay_steps: None,
                latency: Some(profile_latency(profile)?),
                ..Condition::none()
            });
        }
        for name in &self.real_time {
            let c = (conditions.iter())
                .find(|c| &c.name == name)
                .ok_or_else(|| format!("real_time: no condition `{name}`"))?;
            let rt = Condition {
                name: format!("rt-{name}"),
                real_time: true,
                ..c.clone()
            };
            conditions.push(rt);
        }
        check_conditions(&conditions, WORLD).map_err(|e| format!("condition {}", e.0))?;
        Ok(LatencyStudy {
            eval_episodes: self.eval_episodes,
            conditions,
        })
    }
}

/// What the latency study measures of one evaluation.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct StandUp {
    /// Mean reward per step over the evaluation's episodes.
    pub reward_per_step: f64,
    pub final_height_m: f64,
    /// Mean over the legs of the mean command age, steps; and all legs' deadline misses.
    pub command_age_steps_mean: f64,
    pub deadline_misses: u64,
}

impl Measures for StandUp {
    fn measure(run: &Path) -> Result<StandUp, String> {
        let episodes = shared::run_dir::EPISODES;
        let rows = EpisodeRow::read_all(&run.join(episodes)).map_err(|e| format!("{e:#}"))?;
        let n = rows.len().max(1) as f64;
        let mean = |f: &dyn Fn(&EpisodeRow) -> f64| rows.iter().map(f).sum::<f64>() / n;
        let latency = RunLatency::read(run).map_err(|e| format!("{e:#}"))?;
        let legs = latency.legs.len().max(1) as f64;
        Ok(StandUp {
            reward_per_step: mean(&|r| f64::from(r.mean_return) / (r.steps as f64).max(1.0)),
            final_height_m: mean(&|r| f64::from(r.final_torso_height)),
            command_age_steps_mean: (latency.legs.values())
                .map(|f| f.command_age_steps_mean)
                .sum::<f64>()
                / legs,
            deadline_misses: latency.legs.values().map(|f| f.deadline_misses).sum(),
        })
    }

    fn unmeasured() -> StandUp {
        StandUp {
            reward_per_step: f64::NAN,
            final_height_m: f64::NAN,
            command_age_steps_mean: f64::NAN,
            deadline_misses: 0,
        }
    }
}

/// A row of the latency study.
pub type LatencyRow = Row<StandUp>;

/// Every evaluation of the study of the experiment in `dir`, which trained `trained`: a row
/// each, with its error where it failed or has not run.
pub fn rows(dir: &Path, trained: &[Trained], study: &LatencyStudy) -> Vec<LatencyRow> {
    super::rows(&Layout::latency(dir), trained, &study.conditions, WORLD)
}

/// The study's table: a row per condition, a column per training.
pub fn table(rows: &[LatencyRow], study: &LatencyStudy) -> String {
    let mut trainings: Vec<&str> = rows.iter().map(|r| r.key.training.as_str()).collect();
    trainings.dedup();
    let mut t = format!("| condition | {} |\n|---|", trainings.join(" | "));
    t.push_str(&"---|".repeat(trainings.len()));
    t.push('\n');
    for c in &study.conditions {
        let cells: Vec<String> = trainings
            .iter()
            .map(|tr| {
                rows.iter()
                    .find(|r| r.key.training == *tr && r.key.condition == c.name && r.measured())
                    .map_or("–".into(), |r| {
                        format!(
                            "{:.3} ({:.3} m)",
                            r.measures.reward_per_step, r.measures.final_height_m
                        )
                    })
            })
            .collect();
        t.push_str(&format!("| {} | {} |\n", c.name, cells.join(" | ")));
    }
    t
}

/// Writes the files of `study` into the experiment directory `dir`, which trained `trained`;
/// returns its table.
pub fn report(dir: &Path, trained: &[Trained], study: &LatencyStudy) -> Result<String> {
    let rows = rows(dir, trained, study);
    write_csv(&dir.join("study.csv"), &rows)?;
    std::fs::write(dir.join("study.json"), serde_json::to_string_pretty(&rows)?)?;
    let table = table(&rows, study) + &unmeasured_section(&rows);
    std::fs::write(dir.join("study.md"), &table)?;
    // The figures are of the measured rows.
    let measured: Vec<LatencyRow> = rows.into_iter().filter(|r| r.measured()).collect();
    if !measured.is_empty() {
        plot_delay(&measured, study, &dir.join("study-delay.png"))?;
        plot_conditions(
            &measured,
            &study.conditions,
            &dir.join("study-conditions.png"),
        )?;
    }
    Ok(table)
}

/// Task performance against the command delay: a panel per scope, a line per training.
fn plot_delay(rows: &[LatencyRow], study: &LatencyStudy, png: &Path) -> Result<()> {
    let (scopes, max_delay) = delay_scopes(&study.conditions);
    let lockstep = rows
        .iter()
        .filter(|r| !r.key.real_time && r.key.delay_steps.is_some());
    let (lo, hi) = span(lockstep.map(|r| r.measures.reward_per_step));
    let pad = 0.05 * (hi - lo);
    let mut trainings: Vec<&str> = rows.iter().map(|r| r.key.training.as_str()).collect();
    trainings.dedup();
    let axes = DelayAxes {
        scopes,
        max_delay,
        x_desc: "delay, control steps of 20 ms (lockstep)",
        y_desc: "mean reward per step",
        y: lo - pad..hi + pad,
        bar: None,
    };
    let series = |scope: &str| {
        (trainings.iter())
            .map(|t| Series {
                label: t.to_string(),
                points: (delay_points(rows, t, scope, |m| m.reward_per_step).into_iter())
                    .map(|(d, v)| (d, v, 0.0))
                    .collect(),
            })
            .collect()
    };
    plot_delays(png, &axes, series)?;
    Ok(())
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

/// Every condition (bars), per training.
fn plot_conditions(rows: &[LatencyRow], conditions: &[Condition], png: &Path) -> Result<()> {
    register_font();
    let mut trainings: Vec<&str> = rows.iter().map(|r| r.key.training.as_str()).collect();
    trainings.dedup();
    let names: Vec<&str> = conditions.iter().map(|c| c.name.as_str()).collect();
    let (lo, hi) = span(rows.iter().map(|r| r.measures.reward_per_step).chain([0.0]));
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
                    .find(|r| r.key.training == *training && r.key.condition == *name)?;
                let x = (ci * width + ti) as f64 + 0.5;
                Some(Rectangle::new(
                    [(x, 0.0), (x + 0.9, r.measures.reward_per_step)],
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
    use crate::manifest::{Manifest, ManifestTraining};
    use shared::run_config::PolicyKind;

    fn study(text: &str) -> Result<LatencyStudy, Invalid> {
        toml::from_str::<LatencyStudyFile>(text).unwrap().resolve()
    }

    /// An evaluation that failed, or has not run, is a row with its error and a line of
    /// `study.md`, not a gap; `none` replaces the trained latency with the nominal one, and the
    /// other tables stay as trained.
    #[test]
    fn an_evaluation_without_measures_is_a_row_with_its_error() {
        let dir = tempfile::tempdir().unwrap();
        let study = study("delays = [0, 2]\nscopes = [\"all\"]\n").unwrap();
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
        let rows = rows(dir.path(), &manifest.trained(dir.path()), &study);
        assert_eq!(rows.len(), 2);
        assert!(rows.iter().all(|r| r.measures.reward_per_step.is_nan()));
        assert!(rows[0].error.as_deref().unwrap().starts_with("not run"));
        let began = rows[1].error.as_deref().unwrap();
        assert!(began.contains("failed before it began"), "{began}");
        let section = unmeasured_section(&rows);
        assert!(section.contains("(2 of 2)") && section.contains("tripod-1 under all-d2: no run"));
        assert!(table(&rows, &study).contains("| all-d2 | – |"));
        let none = study.conditions[0].overrides_toml(WORLD).unwrap();
        assert!(
            none.contains("[latency]") && !none.contains("terrain"),
            "{none}"
        );
    }

    /// A manifest written before the studies shared one condition type reads as the same study.
    #[test]
    fn a_study_of_an_earlier_manifest_reads_as_it_resolves_now() {
        let now = study(
            "delays = [0, 2]\nscopes = [\"L1\"]\nprofiles = [\"wifi\"]\nreal_time = [\"L1-d2\"]\n",
        )
        .unwrap();
        let before: Vec<serde_json::Value> = (now.conditions.iter())
            .map(|c| {
                let latency = serde_json::to_value(c.latency.clone().unwrap()).unwrap();
                serde_json::json!({
                    "name": c.name, "scope": c.scope.clone().unwrap_or("all".into()),
                    "delay_steps": c.delay_steps,
                    "profile": (c.family == "wifi").then_some("wifi"),
                    "real_time": c.real_time, "latency": latency,
                })
            })
            .collect();
        let text = serde_json::json!({"eval_episodes": 1, "conditions": before}).to_string();
        let read: LatencyStudy = serde_json::from_str(&text).unwrap();
        assert_eq!(read, now);
        let again: LatencyStudy =
            serde_json::from_str(&serde_json::to_string(&now).unwrap()).unwrap();
        assert_eq!(again, now);
    }

    #[test]
    fn profiles_and_real_time_are_conditions_of_their_own() {
        let s = study("profiles = [\"wifi\", \"one-bus\"]\nreal_time = [\"one-bus\"]\n").unwrap();
        let names: Vec<&str> = s.conditions.iter().map(|c| c.name.as_str()).collect();
        assert_eq!(names, ["none", "wifi", "one-bus", "rt-one-bus"]);
        assert!(s.conditions[3].real_time && s.conditions[3].family == "one-bus");
        let err = study("real_time = [\"can-bus\"]\n").unwrap_err().0;
        assert!(err.contains("no condition `can-bus`"), "{err}");
        let err = study("eval_episodes = 0\n").unwrap_err().0;
        assert!(err.contains("at least 1"), "{err}");
    }
}
