//! The one study engine: trained controllers evaluated again, greedily, under conditions. Each
//! evaluation is one `launch --eval RUN --eval-with CONDITION.toml` into its own directory
//! ([`Layout`], [`Evaluation`]); its measures ([`Measures`]) make one [`Row`] of the study's
//! files, or, where it failed or has not run, a row with its error and a line of the report
//! ([`unmeasured_section`]). Task performance against the command delay is drawn by
//! [`plot_delays`] from [`delay_points`].
//!
//! Two studies are built on it:
//! - [`latency`]: the `[study]` of an experiment file, stand-up controllers under command delays,
//!   the Wi-Fi distribution, the servo bus profiles and real time, run after each training into
//!   `<training>/study/<condition>/`;
//! - [`walking`]: a walking study file (`experiments/walking-study.toml`), the walks an
//!   experiment trained under delays, rough ground, faults and pushes, run as a resumable plan
//!   of its own into `<study>/<training>/<condition>/`.

pub mod latency;
pub mod walking;

use crate::controllers::controller_of;
use crate::error::Invalid;
use crate::plots::{Drawn, FONT, PlotError, draw_legend, plot_error, register_font};
use plotters::prelude::*;
use serde::{Deserialize, Serialize};
use shared::RunConfig;
use shared::latency_knobs::{Knobs, LatencyConfig};
use shared::run_config::{Overrides, PolicyKind};
use shared::run_dir::find_run;
use shared::scenario::{FaultConfig, PerturbationConfig, TerrainConfig};
use std::collections::BTreeMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

/// The name of the reference condition: no delay (and, in a walking study, flat ground, no
/// fault, no push).
pub const NONE: &str = "none";

/// One evaluation condition: the tables that replace the trained run's, and how it is stepped.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Condition {
    pub name: String,
    /// What it varies, for the tables and figures (`command-delay`, `terrain`, `limp`, a
    /// latency profile's name, …); its name where the file gives none.
    #[serde(default)]
    pub family: String,
    /// A command delay's `[latency.<scope>]` and its steps (the delay figure's points).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub scope: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub delay_steps: Option<u32>,
    /// Stepped in real time (`launch --eval-real-time`) rather than in lockstep.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub real_time: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub latency: Option<LatencyConfig>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub terrain: Option<TerrainConfig>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub faults: Option<BTreeMap<String, FaultConfig>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub perturbation: Option<PerturbationConfig>,
}

/// What a condition leaves of the trained run's world: the tables it does not name.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum World {
    /// They stay as trained (the latency study: only the latency changes).
    AsTrained,
    /// They are nominal: flat ground, no delay, no fault, no push (the walking study: each
    /// condition is measured in the same world but for itself, whatever the training's was).
    Nominal,
}

impl Condition {
    /// The reference: no delay, nothing replaced but what the world resets.
    pub fn none() -> Condition {
        Condition {
            name: NONE.into(),
            family: NONE.into(),
            scope: None,
            delay_steps: Some(0),
            real_time: false,
            latency: None,
            terrain: None,
            faults: None,
            perturbation: None,
        }
    }

    /// The tables `launch --eval-with` replaces for this condition in `world`.
    pub fn overrides(&self, world: World) -> Overrides {
        let named = Overrides {
            latency: self.latency.clone(),
            terrain: self.terrain.clone(),
            faults: self.faults.clone(),
            perturbation: self.perturbation.clone(),
            hardware: None,
        };
        match world {
            World::AsTrained => named,
            World::Nominal => named.nominal(),
        }
    }

    /// The file `launch --eval-with` takes for this condition in `world`.
    pub fn overrides_toml(&self, world: World) -> Result<String, toml::ser::Error> {
        toml::to_string(&self.overrides(world))
    }

    /// `config` under this condition in `world`, checked, as `launch --eval --eval-with` runs
    /// it (an evaluation has no faults at random).
    pub fn apply(
        &self,
        config: &RunConfig,
        world: World,
    ) -> Result<RunConfig, shared::ConfigError> {
        let mut c = config.clone();
        self.overrides(world).apply(&mut c);
        c.random_faults = None;
        c.validate()?;
        Ok(c)
    }

    /// Whether a controller of `policy` can feel this condition at all. Observation delays
    /// and rate dividers act in the legs' own controllers, which the centralized policy does not
    /// have (its legs relay the coordinator's commands); neighbour delays and drops act only on
    /// controllers that hear their neighbours (`independent`). Command delays, the bus, the
    /// ground, faults and pushes reach every policy.
    pub fn felt_by(&self, policy: PolicyKind) -> bool {
        let Some(latency) = &self.latency else {
            return true;
        };
        let knobs = latency.sections.values();
        let in_legs = knobs.clone().any(|k| {
            k.observation_delay_steps.is_some()
                || k.observation_delay_ms.is_some()
                || k.observation_delay_random.is_some()
                || k.rate_divider.is_some_and(|n| n > 1)
        });
        let heard = knobs.clone().any(|k| {
            k.neighbour_delay_steps.is_some()
                || k.neighbour_delay_ms.is_some()
                || k.neighbour_delay_random.is_some()
                || k.neighbour_drop.is_some_and(|p| p > 0.0)
        });
        let p = policy.policy();
        (!in_legs || p.decider() == shared::policy::Decider::Legs)
            && (!heard || p.hears_neighbours())
    }
}

/// The nominal world's file for `launch --eval-with` (the `none` condition of a walking study):
/// flat ground, no delay, no fault, no push.
pub fn nominal_toml() -> Result<String, toml::ser::Error> {
    Condition::none().overrides_toml(World::Nominal)
}

/// A fixed command delay of each of `delays` above 0 on the legs of each of `scopes`, scope by
/// scope: conditions `<scope>-d<steps>` of the family `command-delay`.
pub fn command_delays<'a>(
    scopes: &'a [String],
    delays: &'a [u32],
) -> impl Iterator<Item = Condition> + 'a {
    scopes.iter().flat_map(move |scope| {
        delays.iter().filter(|&&d| d > 0).map(move |&steps| {
            let mut latency = LatencyConfig::default();
            let knobs = Knobs {
                command_delay_steps: Some(steps),
                ..Knobs::default()
            };
            latency.sections.insert(scope.clone(), knobs);
            Condition {
                name: format!("{scope}-d{steps}"),
                family: "command-delay".into(),
                scope: Some(scope.clone()),
                delay_steps: Some(steps),
                latency: Some(latency),
                ..Condition::none()
            }
        })
    })
}

/// Names unique and usable as directories; each condition valid in `world` on a default config.
pub fn check_conditions(conditions: &[Condition], world: World) -> Result<(), Invalid> {
    let mut names = std::collections::HashSet::new();
    let probe = RunConfig {
        episode_steps: u64::MAX,
        ..RunConfig::default()
    };
    for c in conditions {
        let ok = |ch: char| ch.is_ascii_alphanumeric() || ch == '-' || ch == '_';
        if c.name.is_empty() || !c.name.chars().all(ok) {
            return Err(format!("`{}`: a name of letters, digits, - and _", c.name).into());
        }
        if !names.insert(c.name.as_str()) {
            return Err(format!("`{}`: a second condition of that name", c.name).into());
        }
        c.apply(&probe, world)
            .map_err(|e| format!("`{}`: {e}", c.name))?;
    }
    Ok(())
}

/// A trained controller a study evaluates.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Trained {
    pub name: String,
    pub policy: PolicyKind,
    pub seed: u64,
    /// Its training's run directory (with `checkpoints/`).
    pub run: PathBuf,
}

/// Where a study's evaluations go: `<root>/<training>/<within>/<condition>/`, beside the
/// condition's file (`<condition>.toml`) and the evaluation's log (`<condition>.log`).
#[derive(Clone, Debug)]
pub struct Layout {
    root: PathBuf,
    within: &'static str,
    /// How a user gets the evaluations that have not run.
    rerun: &'static str,
}

impl Layout {
    /// The latency study of the experiment in `dir`: `<training>/study/<condition>/`.
    pub fn latency(dir: &Path) -> Layout {
        Layout {
            root: dir.to_path_buf(),
            within: "study",
            rerun: "`experiment <experiment dir>` runs what is left",
        }
    }

    /// The walking study in `dir`: `<training>/<condition>/`.
    pub fn walking(dir: &Path) -> Layout {
        Layout {
            root: dir.to_path_buf(),
            within: "",
            rerun: "`experiment <study dir>` runs what is left",
        }
    }

    /// The directory of `training`'s evaluations, their condition files and logs.
    pub fn of(&self, training: &str) -> PathBuf {
        self.root.join(training).join(self.within)
    }

    /// Where the evaluation of `training` under `condition` goes.
    pub fn eval_dir(&self, training: &str, condition: &str) -> PathBuf {
        self.of(training).join(condition)
    }

    /// The evaluation of `trained` under `condition` in `world`, ready to run: what an
    /// interrupted one left is removed and the condition's file written.
    pub fn prepare(
        &self,
        trained: &Trained,
        condition: &Condition,
        world: World,
    ) -> std::io::Result<Evaluation> {
        let out = self.eval_dir(&trained.name, &condition.name);
        if out.exists() {
            std::fs::remove_dir_all(&out)?;
        }
        std::fs::create_dir_all(&out)?;
        let dir = self.of(&trained.name);
        let overrides = dir.join(format!("{}.toml", condition.name));
        let toml = condition
            .overrides_toml(world)
            .map_err(std::io::Error::other)?;
        std::fs::write(&overrides, toml)?;
        Ok(Evaluation {
            run: trained.run.clone(),
            out,
            overrides,
            log: dir.join(format!("{}.log", condition.name)),
            real_time: condition.real_time,
        })
    }
}

/// One evaluation to run: `launch --eval <run> --eval-with <overrides> --runs-dir <out>`
/// (with `--eval-real-time` where `real_time`), its output into `log`.
#[derive(Clone, Debug)]
pub struct Evaluation {
    pub run: PathBuf,
    pub out: PathBuf,
    pub overrides: PathBuf,
    pub log: PathBuf,
    pub real_time: bool,
}

/// A bus instance name for a training or an evaluation: letters, digits, `-` and `_` of `raw`,
/// the rest as `-`.
pub fn instance_name(raw: &str) -> String {
    let kept = |ch: char| ch.is_ascii_alphanumeric() || ch == '-' || ch == '_';
    (raw.chars())
        .map(|ch| if kept(ch) { ch } else { '-' })
        .collect()
}

/// What a study measures of one evaluation's run.
pub trait Measures: Sized {
    /// The measures of the evaluation whose run directory is `run`, or why there are none.
    fn measure(run: &Path) -> Result<Self, String>;
    /// No measures: NaN (and 0 for counts).
    fn unmeasured() -> Self;
}

/// What every row of a study says of its evaluation, before its measures.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Key {
    pub policy: PolicyKind,
    /// The training's name without its seed (`tripod-2`: `tripod`; `tripod-rand-2`:
    /// `tripod-rand`): what a report groups seeds by.
    pub controller: String,
    pub seed: u64,
    pub training: String,
    pub condition: String,
    pub family: String,
    pub scope: Option<String>,
    pub delay_steps: Option<u32>,
    pub real_time: bool,
    /// Whether the policy can feel the condition ([`Condition::felt_by`]); where it cannot, the
    /// evaluation still ran (and should match `none`) but the tables say n/a.
    pub felt: bool,
}

/// One evaluation of a study: a trained controller under a condition, its measures, and why it
/// has none (then they are NaN): it failed, or has not run. Its row stays in the study's files
/// and the report lists it; the tables, scores and figures are of the measured rows.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Row<M> {
    #[serde(flatten)]
    pub key: Key,
    #[serde(flatten)]
    pub measures: M,
    pub error: Option<String>,
}

impl<M> Row<M> {
    pub fn measured(&self) -> bool {
        self.error.is_none()
    }
}

/// The measures of the evaluation of `training` under `condition`, or why there are none.
pub fn evaluation<M: Measures>(
    layout: &Layout,
    training: &str,
    condition: &str,
) -> Result<M, String> {
    let eval = layout.eval_dir(training, condition);
    if !eval.is_dir() {
        return Err(format!("not run ({})", layout.rerun));
    }
    let log = layout.of(training).join(format!("{condition}.log"));
    let run = find_run(&eval).ok_or_else(|| {
        format!(
            "no run in {}: the evaluation failed before it began (see {})",
            eval.display(),
            log.display()
        )
    })?;
    M::measure(&run).map_err(|e| format!("{}: {e}", run.display()))
}

/// Why `condition` in `world` cannot run on `trained`'s configuration (a fault that starts
/// after its episodes end, say), or None when it can, or when that configuration is not there
/// to say.
pub fn inapplicable(trained: &Trained, condition: &Condition, world: World) -> Option<String> {
    if trained.run.as_os_str().is_empty() {
        return None;
    }
    let config = RunConfig::load(&trained.run.join(shared::run_dir::CONFIG)).ok()?;
    let refused = condition.apply(&config, world).err()?;
    Some(format!("does not apply to this training: {refused}"))
}

/// Every evaluation of `trained` under `conditions` (in `world`) in `layout`: a row each,
/// trained controller by trained controller, with its error where it does not apply, failed or
/// has not run.
pub fn rows<M: Measures>(
    layout: &Layout,
    trained: &[Trained],
    conditions: &[Condition],
    world: World,
) -> Vec<Row<M>> {
    let mut rows = Vec::new();
    for t in trained {
        for c in conditions {
            let measured = match inapplicable(t, c, world) {
                Some(why) => Err(why),
                None => evaluation::<M>(layout, &t.name, &c.name),
            };
            let (measures, error) = match measured {
                Ok(m) => (m, None),
                Err(e) => (M::unmeasured(), Some(e)),
            };
            let key = Key {
                policy: t.policy,
                controller: controller_of(&t.name),
                seed: t.seed,
                training: t.name.clone(),
                condition: c.name.clone(),
                family: c.family.clone(),
                scope: c.scope.clone(),
                delay_steps: c.delay_steps,
                real_time: c.real_time,
                felt: c.felt_by(t.policy),
            };
            rows.push(Row {
                key,
                measures,
                error,
            });
        }
    }
    rows
}

/// `study.csv`: a row's key, its measures, its error.
pub fn write_csv<M: Serialize>(path: &Path, rows: &[Row<M>]) -> Result<(), csv::Error> {
    #[derive(Serialize)]
    struct Error<'a> {
        error: Option<&'a str>,
    }
    let mut w = csv::Writer::from_path(path)?;
    for r in rows {
        w.serialize((
            &r.key,
            &r.measures,
            Error {
                error: r.error.as_deref(),
            },
        ))?;
    }
    w.flush()?;
    Ok(())
}

/// The rows without measures, as a section of a study's report (empty when every evaluation
/// has them).
pub fn unmeasured_section<M>(rows: &[Row<M>]) -> String {
    let missing: Vec<String> = (rows.iter())
        .filter_map(|r| {
            let line = |e| format!("- {} under {}: {e}\n", r.key.training, r.key.condition);
            r.error.as_deref().map(line)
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

/// The scopes of `conditions`' lockstep command delays (above 0), in order, and their largest
/// delay.
pub fn delay_scopes(conditions: &[Condition]) -> (Vec<&str>, u32) {
    let delayed =
        || (conditions.iter()).filter(|c| !c.real_time && c.delay_steps.is_some_and(|d| d > 0));
    let mut scopes: Vec<&str> = Vec::new();
    for scope in delayed().filter_map(|c| c.scope.as_deref()) {
        if !scopes.contains(&scope) {
            scopes.push(scope);
        }
    }
    let max_delay = delayed().filter_map(|c| c.delay_steps).max().unwrap_or(0);
    (scopes, max_delay)
}

/// (delay, `value`) of `training`'s lockstep command delays on `scope`, from `none` (delay 0)
/// on, sorted by delay.
pub fn delay_points<M>(
    rows: &[Row<M>],
    training: &str,
    scope: &str,
    value: impl Fn(&M) -> f64,
) -> Vec<(f64, f64)> {
    let mut points: Vec<(f64, f64)> = (rows.iter())
        .filter(|r| r.key.training == training && !r.key.real_time)
        .filter(|r| r.key.condition == NONE || r.key.scope.as_deref() == Some(scope))
        .filter_map(|r| Some((f64::from(r.key.delay_steps?), value(&r.measures))))
        .collect();
    points.sort_by(|a, b| a.0.total_cmp(&b.0));
    points
}

/// A line of the delay figure: (delay, value, half-width of its band; 0 draws none).
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64, f64)>,
}

/// The axes of the delay figure.
pub struct DelayAxes<'a> {
    pub scopes: Vec<&'a str>,
    pub max_delay: u32,
    pub x_desc: &'a str,
    pub y_desc: &'a str,
    pub y: Range<f64>,
    /// A horizontal line (the walking study's 50 % of the speed kept).
    pub bar: Option<f64>,
}

/// Task performance against the command delay: a panel per scope (`series(scope)` its lines),
/// each line in the band of its half-widths.
pub fn plot_delays(
    png: &Path,
    axes: &DelayAxes,
    series: impl Fn(&str) -> Vec<Series>,
) -> Result<(), PlotError> {
    register_font();
    let max_delay = f64::from(axes.max_delay.max(1));
    let x = -0.2..max_delay + 0.2;
    let root = BitMapBackend::new(png, (1500, 520)).into_drawing_area();
    let draw = || -> Drawn {
        let e = |e: DrawingAreaErrorKind<_>| format!("{e:?}");
        root.fill(&WHITE).map_err(e)?;
        let panels = root.split_evenly((1, axes.scopes.len().max(1)));
        for (panel, scope) in panels.iter().zip(&axes.scopes) {
            let mut chart = ChartBuilder::on(panel)
                .caption(format!("command delay on {scope}"), (FONT, 18))
                .margin(12)
                .x_label_area_size(40)
                .y_label_area_size(60)
                .build_cartesian_2d(x.clone(), axes.y.clone())
                .map_err(e)?;
            chart
                .configure_mesh()
                .x_desc(axes.x_desc)
                .y_desc(axes.y_desc)
                .label_style((FONT, 13))
                .draw()
                .map_err(e)?;
            if let Some(bar) = axes.bar {
                let line = [(x.start, bar), (x.end, bar)];
                chart
                    .draw_series(LineSeries::new(line, BLACK.mix(0.4).stroke_width(1)))
                    .map_err(e)?;
            }
            for (i, s) in series(scope).into_iter().enumerate() {
                let colour = Palette99::pick(i).to_rgba();
                if s.points.iter().any(|p| p.2 > 0.0) {
                    let mut outline: Vec<(f64, f64)> =
                        s.points.iter().map(|&(d, m, c)| (d, m + c)).collect();
                    outline.extend(s.points.iter().rev().map(|&(d, m, c)| (d, m - c)));
                    chart
                        .draw_series([Polygon::new(outline, colour.mix(0.2).filled())])
                        .map_err(e)?;
                }
                let line: Vec<(f64, f64)> = s.points.iter().map(|&(d, m, _)| (d, m)).collect();
                chart
                    .draw_series(LineSeries::new(line.clone(), colour.stroke_width(2)))
                    .map_err(e)?
                    .label(s.label)
                    .legend(move |(x, y)| {
                        PathElement::new([(x, y), (x + 20, y)], colour.stroke_width(3))
                    });
                chart
                    .draw_series(line.iter().map(|&p| Circle::new(p, 4, colour.filled())))
                    .map_err(e)?;
            }
            draw_legend(&mut chart, SeriesLabelPosition::LowerLeft)?;
        }
        root.present().map_err(e)?;
        Ok(())
    };
    draw().map_err(plot_error(png))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Clone, Debug, PartialEq, Serialize)]
    struct Reward {
        reward: f64,
    }

    impl Measures for Reward {
        fn measure(run: &Path) -> Result<Reward, String> {
            let text =
                std::fs::read_to_string(run.join("reward.txt")).map_err(|e| e.to_string())?;
            let reward = text.trim().parse().map_err(|e| format!("{e}"))?;
            Ok(Reward { reward })
        }
        fn unmeasured() -> Reward {
            Reward { reward: f64::NAN }
        }
    }

    fn trained(name: &str, seed: u64) -> Trained {
        Trained {
            name: name.into(),
            policy: PolicyKind::Tripod,
            seed,
            run: PathBuf::from("unused"),
        }
    }

    /// A finished evaluation of `training` under `condition` whose reward is `reward`.
    fn evaluated(layout: &Layout, training: &str, condition: &str, reward: &str) {
        let run = layout.eval_dir(training, condition).join("run-1");
        std::fs::create_dir_all(&run).unwrap();
        std::fs::write(run.join("episodes.csv"), "").unwrap();
        std::fs::write(run.join("reward.txt"), reward).unwrap();
    }

    /// Every evaluation is a row: measured, failed before it began, failed in its measures, or
    /// not run; those without measures are listed with their error and written as NaN.
    #[test]
    fn every_evaluation_is_a_row_and_those_without_measures_say_why() {
        let dir = tempfile::tempdir().unwrap();
        let layout = Layout::latency(dir.path());
        let conditions: Vec<Condition> = std::iter::once(Condition::none())
            .chain(command_delays(&["all".into()], &[0, 1, 2]))
            .collect();
        let names: Vec<&str> = conditions.iter().map(|c| c.name.as_str()).collect();
        assert_eq!(names, ["none", "all-d1", "all-d2"]);
        check_conditions(&conditions, World::AsTrained).unwrap();
        evaluated(&layout, "tripod-1", "none", "0.5");
        evaluated(&layout, "tripod-1", "all-d2", "not a number");
        std::fs::create_dir_all(layout.eval_dir("tripod-2", "none")).unwrap();
        let rows: Vec<Row<Reward>> = rows(
            &layout,
            &[trained("tripod-1", 1), trained("tripod-2", 2)],
            &conditions,
            World::AsTrained,
        );
        assert_eq!(rows.len(), 6);
        assert_eq!(rows[0].measures.reward, 0.5);
        assert!(rows[0].measured() && rows[0].key.controller == "tripod");
        assert!(rows[1].error.as_deref().unwrap().starts_with("not run"));
        assert!(rows[2].error.as_deref().unwrap().contains("invalid float"));
        let began = rows[3].error.as_deref().unwrap();
        assert!(
            began.contains("failed before it began") && began.contains("none.log"),
            "{began}"
        );
        assert!(rows[1..].iter().all(|r| r.measures.reward.is_nan()));
        let section = unmeasured_section(&rows);
        assert!(section.contains("(5 of 6)") && section.contains("- tripod-2 under none: no run"));
        assert_eq!(unmeasured_section::<Reward>(&rows[..1]), "");

        let csv = dir.path().join("study.csv");
        write_csv(&csv, &rows).unwrap();
        let text = std::fs::read_to_string(&csv).unwrap();
        let mut lines = text.lines();
        assert_eq!(
            lines.next().unwrap(),
            "policy,controller,seed,training,condition,family,scope,delay_steps,real_time,felt,\
             reward,error"
        );
        assert_eq!(
            lines.next().unwrap(),
            "tripod,tripod,1,tripod-1,none,none,,0,false,true,0.5,"
        );
        assert_eq!(text.lines().count(), 7);
    }

    #[test]
    fn delay_points_run_from_none_along_one_scope_in_lockstep() {
        let dir = tempfile::tempdir().unwrap();
        let layout = Layout::walking(dir.path());
        let mut conditions: Vec<Condition> = std::iter::once(Condition::none())
            .chain(command_delays(&["L1".into(), "all".into()], &[2, 1]))
            .collect();
        let mut rt = conditions[4].clone();
        rt.name = "rt-all-d1".into();
        rt.real_time = true;
        conditions.push(rt);
        for (c, reward) in conditions
            .iter()
            .zip(["1", "0.9", "0.8", "0.7", "0.6", "0.1"])
        {
            evaluated(&layout, "tripod-1", &c.name, reward);
        }
        let rows: Vec<Row<Reward>> = rows(
            &layout,
            &[trained("tripod-1", 1)],
            &conditions,
            World::Nominal,
        );
        let points = delay_points(&rows, "tripod-1", "all", |m| m.reward);
        assert_eq!(points, [(0.0, 1.0), (1.0, 0.6), (2.0, 0.7)]);
        assert_eq!(delay_scopes(&conditions), (vec!["L1", "all"], 2));
        let png = dir.path().join("delay.png");
        let axes = DelayAxes {
            scopes: vec!["L1", "all"],
            max_delay: 2,
            x_desc: "delay",
            y_desc: "reward",
            y: 0.0..1.2,
            bar: Some(0.5),
        };
        let series = |scope: &str| {
            let points = delay_points(&rows, "tripod-1", scope, |m| m.reward);
            vec![Series {
                label: "tripod-1".into(),
                points: points.into_iter().map(|(d, v)| (d, v, 0.1)).collect(),
            }]
        };
        plot_delays(&png, &axes, series).unwrap();
        assert!(std::fs::metadata(&png).unwrap().len() > 1000);
    }

    #[test]
    fn a_condition_names_only_what_it_replaces_unless_the_world_is_nominal() {
        let limp = Condition {
            name: "limp-L1".into(),
            faults: Some(BTreeMap::from([(
                "L1".to_string(),
                toml::from_str::<FaultConfig>("mode = \"limp\"").unwrap(),
            )])),
            ..Condition::none()
        };
        let trained = RunConfig {
            latency: command_delays(&["all".into()], &[2])
                .next()
                .unwrap()
                .latency
                .unwrap(),
            ..RunConfig::default()
        };
        let as_trained = limp.apply(&trained, World::AsTrained).unwrap();
        assert_eq!(as_trained.latency, trained.latency);
        let nominal = limp.apply(&trained, World::Nominal).unwrap();
        assert_eq!(nominal.latency, LatencyConfig::default());
        assert!(nominal.faults.contains_key("L1"));
        let bad = Condition {
            name: "bad name".into(),
            ..Condition::none()
        };
        let err = check_conditions(&[bad], World::Nominal).unwrap_err().0;
        assert!(err.contains("letters, digits"), "{err}");
    }

    /// A condition its trained run's configuration refuses (a fault starting after the
    /// episode's end) is a row that says so, not an evaluation that fails.
    #[test]
    fn a_condition_that_cannot_run_on_a_training_says_why() {
        let dir = tempfile::tempdir().unwrap();
        let run = dir.path().join("trained");
        std::fs::create_dir_all(&run).unwrap();
        let config = RunConfig {
            episode_steps: 500,
            ..RunConfig::default()
        };
        std::fs::write(run.join("config.toml"), toml::to_string(&config).unwrap()).unwrap();
        let fault = |at_step| Condition {
            name: format!("limp-at-{at_step}"),
            faults: Some(BTreeMap::from([(
                "L1".to_string(),
                toml::from_str::<FaultConfig>(&format!("mode = \"limp\"\nat_step = {at_step}"))
                    .unwrap(),
            )])),
            ..Condition::none()
        };
        let t = Trained {
            run,
            ..trained("tripod-1", 1)
        };
        assert_eq!(inapplicable(&t, &fault(250), World::Nominal), None);
        let why = inapplicable(&t, &fault(500), World::Nominal).unwrap();
        assert!(
            why.contains("does not apply") && why.contains("at_step"),
            "{why}"
        );
        let layout = Layout::walking(dir.path());
        let rows: Vec<Row<Reward>> = rows(&layout, &[t], &[fault(500)], World::Nominal);
        assert_eq!(rows[0].error.as_deref(), Some(why.as_str()));
        // Without its configuration, or without a run at all, there is nothing to say (not
        // even from a `config.toml` in the working directory).
        assert_eq!(
            inapplicable(&trained("x", 1), &fault(500), World::Nominal),
            None
        );
        let no_run = Trained {
            run: PathBuf::new(),
            ..trained("x", 1)
        };
        assert_eq!(inapplicable(&no_run, &fault(500), World::Nominal), None);
    }
}
