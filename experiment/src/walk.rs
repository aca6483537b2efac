//! The report of a walking experiment (`experiments/walk.toml`): for every training its
//! greedy evaluation against the walking bar ([`WalkMeasures::shortfalls`]), its cost and
//! time, and when its training episodes first met the bar; Welch's t-test of the evaluation
//! speeds of the best decentralized policy against the centralized one; the figures (learning
//! curves against steps and wall clock, a footfall diagram and torso height and speed over
//! each evaluation). Writes `walk-results.json` (a row per training), `walk-welch.json`,
//! `walk-table.md` and the figures into the experiment directory.

use crate::manifest::{Manifest, ReportError, find_run};
use crate::plots::{DrawError, Drawn, FONT, PlotError, draw_legend, register_font};
use plotters::coord::Shift;
use plotters::prelude::*;
use serde::Serialize;
use shared::run_config::PolicyKind;
use shared::run_dir::{self, WalkMeasures};
use shared::{LEG_COUNT, Leg, RunConfig};
use std::path::Path;

fn io(path: &Path, e: impl std::fmt::Display) -> ReportError {
    ReportError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

fn plot_error(path: &Path) -> impl Fn(DrawError) -> PlotError + '_ {
    move |e| PlotError::new(path, e.0)
}

/// One training of a walking experiment, measured (a row of `walk-results.json`).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct WalkRow {
    pub training: String,
    pub policy: PolicyKind,
    pub seed: u64,
    /// The learner (`ddpg`, `td3`, `crossq`).
    pub algorithm: String,
    /// Control steps trained.
    pub steps: u64,
    pub wall_clock_s: f64,
    pub steps_per_second: f64,
    /// Of the greedy evaluation (all its episodes together).
    pub speed_m_s: f64,
    pub height_ok_fraction: f64,
    pub lateral_drift_fraction: f64,
    pub swing_fraction_min: f64,
    pub swing_fraction_max: f64,
    pub max_roll_deg: f64,
    pub max_pitch_deg: f64,
    pub cost_of_transport: f64,
    /// Evaluation episodes that ended in a fall.
    pub falls: u64,
    /// Training episodes that ended in a fall.
    pub training_falls: u64,
    pub meets_bar: bool,
    /// Where the evaluation misses the bar.
    pub shortfalls: Vec<String>,
    /// The first training episode (with its exploration noise) that met the bar: control steps
    /// and wall-clock seconds into the training.
    pub steps_to_bar: Option<u64>,
    pub time_to_bar_s: Option<f64>,
    /// With the base's `[training]` greedy evaluations (`stop_at_bar = true`): the snapshot
    /// whose greedy walk first met the bar, and the training's wall clock when its evaluation
    /// had said so (`summary.json`'s `steps_to_bar`, `time_to_bar_s`).
    pub greedy_steps_to_bar: Option<u64>,
    pub greedy_time_to_bar_s: Option<f64>,
    /// Mean evaluation speed of each evaluation episode (Welch's test takes one per training).
    pub eval_episode_speeds: Vec<f64>,
}

/// Every row of a run's `walk.csv`.
pub fn read_walk(run: &Path) -> Result<Vec<WalkMeasures>, ReportError> {
    let path = run.join(run_dir::WALK);
    let mut reader = csv::Reader::from_path(&path).map_err(|e| io(&path, e))?;
    reader
        .deserialize()
        .collect::<Result<Vec<WalkMeasures>, _>>()
        .map_err(|e| io(&path, e))
}

/// An evaluation episode's steps: time, torso height and forward velocity, foot contacts.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EvalSteps {
    pub time: Vec<f64>,
    pub height: Vec<f64>,
    pub forward_velocity: Vec<f64>,
    pub contact: [Vec<bool>; LEG_COUNT],
}

/// The last episode of a run's `steps.csv`.
pub fn read_eval_steps(run: &Path, control_dt: f64) -> Result<EvalSteps, ReportError> {
    let path = run.join(run_dir::STEPS);
    let rows = run_dir::StepRow::read_all(&path).map_err(|e| io(&path, e.message))?;
    let mut out = EvalSteps::default();
    for r in &rows {
        out.time.push(r.step as f64 * control_dt);
        out.height.push(f64::from(r.torso_height));
        out.forward_velocity.push(f64::from(r.forward_velocity));
        for (leg, &c) in r.contact.iter().enumerate() {
            out.contact[leg].push(c != 0);
        }
    }
    Ok(out)
}

/// A training's learning curve: (control steps, wall seconds, speed, return) per episode.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Curve {
    pub label: String,
    pub policy: PolicyKind,
    pub points: Vec<[f64; 4]>,
}

/// A training's row and curve, and why its evaluation's figures could not be drawn.
struct Measured {
    row: WalkRow,
    curve: Curve,
    figure_error: Option<String>,
}

/// The training's row and curve, when both its training and its evaluation finished.
fn measure(
    training: &str,
    policy: PolicyKind,
    seed: u64,
    dir: &Path,
) -> Result<Option<Measured>, ReportError> {
    let (Some(run), Some(eval)) = (find_run(dir), find_run(&dir.join("eval"))) else {
        return Ok(None);
    };
    let summary = run_dir::read_summary(&run).map_err(|e| io(&run, e))?;
    let eval_summary = run_dir::read_summary(&eval).map_err(|e| io(&eval, e))?;
    let config = RunConfig::load(&run.join(run_dir::CONFIG)).map_err(|e| io(&run, e))?;
    let Some(walked) = eval_summary.walk else {
        return Err(io(&eval, "no walk measures in summary.json: not a walk"));
    };
    let episodes = read_walk(&run)?;
    let eval_episodes = read_walk(&eval)?;
    let returns = crate::analysis::RunLogs::read(&run)?.returns;
    let (points, to_bar) = curve_points(&episodes, &returns);
    let shortfalls = walked.shortfalls();
    let row = WalkRow {
        training: training.into(),
        policy,
        seed,
        algorithm: serde_json::to_value(config.controller.ddpg.algorithm)
            .ok()
            .and_then(|v| v.as_str().map(String::from))
            .unwrap_or_default(),
        steps: summary.steps,
        wall_clock_s: summary.wall_seconds,
        steps_per_second: summary.steps_per_second,
        speed_m_s: walked.speed_m_s,
        height_ok_fraction: walked.height_ok_fraction,
        lateral_drift_fraction: walked.lateral_drift_fraction,
        swing_fraction_min: walked.swing_fraction_min,
        swing_fraction_max: walked.swing_fraction_max,
        max_roll_deg: walked.max_roll_deg,
        max_pitch_deg: walked.max_pitch_deg,
        cost_of_transport: walked.cost_of_transport,
        falls: eval_episodes.iter().filter(|m| m.fell).count() as u64,
        training_falls: episodes.iter().filter(|m| m.fell).count() as u64,
        meets_bar: shortfalls.is_empty(),
        shortfalls,
        steps_to_bar: to_bar.map(|(s, _)| s),
        time_to_bar_s: to_bar.map(|(_, t)| t),
        greedy_steps_to_bar: summary.steps_to_bar,
        greedy_time_to_bar_s: summary.time_to_bar_s,
        eval_episode_speeds: eval_episodes.iter().map(|m| m.speed_m_s).collect(),
    };
    // The row stands on its measures: a figure that cannot be drawn is reported apart.
    let (dt, figures) = (config.control_dt(), dir.parent().unwrap_or(dir));
    let drawn = eval_figures(training, &eval, dt, walked.speed_m_s, figures);
    Ok(Some(Measured {
        row,
        curve: Curve {
            label: training.into(),
            policy,
            points,
        },
        figure_error: drawn.err().map(|e| e.to_string()),
    }))
}

/// Per training episode: steps so far, wall clock, speed and return; and the steps and wall
/// clock at the end of the first episode that met the bar.
fn curve_points(episodes: &[WalkMeasures], returns: &[f64]) -> (Vec<[f64; 4]>, Option<(u64, f64)>) {
    let mut steps = 0;
    let mut to_bar = None;
    let mut points = Vec::new();
    for (m, r) in episodes.iter().zip(returns) {
        steps += m.steps;
        if to_bar.is_none() && m.shortfalls().is_empty() {
            to_bar = Some((steps, m.wall_s));
        }
        points.push([steps as f64, m.wall_s, m.speed_m_s, *r]);
    }
    (points, to_bar)
}

/// `footfall-<training>.png` and `eval-<training>.png` of the evaluation `eval`'s last
/// episode, into `dir`; `speed`: the mean over all its episodes.
fn eval_figures(
    training: &str,
    eval: &Path,
    dt: f64,
    speed: f64,
    dir: &Path,
) -> Result<(), ReportError> {
    let steps = read_eval_steps(eval, dt)?;
    footfall(
        &steps,
        &format!("{training}: footfalls, the last greedy evaluation episode (black: foot down)"),
        &dir.join(format!("footfall-{training}.png")),
    )?;
    height_and_speed(
        &steps,
        &format!("{training}: the last greedy evaluation episode (all episodes: {speed:.3} m/s)"),
        &dir.join(format!("eval-{training}.png")),
    )?;
    Ok(())
}

/// The Markdown table of the rows.
pub fn table(rows: &[WalkRow], missing: &[(String, String)]) -> String {
    let mut t = String::from(
        "| training | policy | learner | seed | steps | wall clock | steps/s | speed (m/s) | torso up | lateral drift | swing | max tilt | falls (eval / training) | cost of transport | first training episode at the bar | bar |\n\
         |---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let bar = if r.meets_bar {
            "met".to_string()
        } else {
            format!("missed: {}", r.shortfalls.join(", "))
        };
        let to_bar = match (r.steps_to_bar, r.time_to_bar_s) {
            (Some(s), Some(w)) => format!("{s} steps, {:.0} s", w),
            _ => "never".into(),
        };
        t += &format!(
            "| {} | {} | {} | {} | {} | {:.0} s | {:.0} | {:.3} | {:.0} % | {:.0} % | {:.0}–{:.0} % | {:.0}° | {} / {} | {:.2} | {} | {} |\n",
            r.training,
            r.policy,
            r.algorithm,
            r.seed,
            r.steps,
            r.wall_clock_s,
            r.steps_per_second,
            r.speed_m_s,
            100.0 * r.height_ok_fraction,
            100.0 * r.lateral_drift_fraction,
            100.0 * r.swing_fraction_min,
            100.0 * r.swing_fraction_max,
            r.max_roll_deg.max(r.max_pitch_deg),
            r.falls,
            r.training_falls,
            r.cost_of_transport,
            to_bar,
            bar
        );
    }
    for (name, why) in missing {
        t += &format!("| {name} | | | | | | | | | | | | | | | {why} |\n");
    }
    t
}

/// Every training of the experiment in `dir`: the rows and curves of those measured, the
/// others with why, and the figures that could not be drawn.
#[derive(Default)]
struct Measures {
    rows: Vec<WalkRow>,
    curves: Vec<Curve>,
    missing: Vec<(String, String)>,
    figure_errors: Vec<String>,
}

fn measure_all(dir: &Path, manifest: &Manifest) -> Measures {
    let mut all = Measures::default();
    let Measures {
        rows,
        curves,
        missing,
        figure_errors,
    } = &mut all;
    for t in &manifest.trainings {
        // A training that did not finish, or whose logs cannot be read, is a line of the table
        // and of `walk-welch.json`'s `missing` with why, not the end of the report.
        match measure(&t.name, t.policy, t.seed, &dir.join(&t.name)) {
            Ok(Some(Measured {
                row,
                curve,
                figure_error,
            })) => {
                rows.push(row);
                curves.push(curve);
                if let Some(e) = figure_error {
                    figure_errors.push(format!("{}: {e}", t.name));
                }
            }
            Ok(None) => missing.push((t.name.clone(), "not finished".to_string())),
            Err(e) => missing.push((t.name.clone(), format!("not measured: {e}"))),
        }
    }
    all
}

/// The walking report of an experiment directory; returns its table.
pub fn report(dir: &Path, manifest: &Manifest) -> Result<String, ReportError> {
    let Measures {
        rows,
        curves,
        missing,
        figure_errors,
    } = measure_all(dir, manifest);
    // The best decentralized controller (highest mean evaluation speed) against the centralized
    // one of its recipe, seeds of a controller grouped by its name (`tripod-2`: `tripod`).
    let controllers: Vec<String> = (rows.iter())
        .map(|r| crate::controllers::controller_of(&r.training))
        .collect();
    let samples: Vec<(PolicyKind, &str, f64)> = (rows.iter().zip(&controllers))
        .map(|(r, c)| (r.policy, c.as_str(), r.speed_m_s))
        .collect();
    let test = crate::controllers::best_against_centralized(&samples);
    let mut table = table(&rows, &missing);
    if let Some(w) = &test {
        table += &format!(
            "\nWelch's t-test on evaluation speed, {} ({:.3} ± {:.3} m/s) against {} ({:.3} ± {:.3} m/s): t = {:.2}, df = {:.1}, p = {:.3} (two-sided).\n",
            w.a, w.mean_a, w.sd_a, w.b, w.mean_b, w.sd_b, w.t, w.df, w.p
        );
    }
    if !curves.is_empty() {
        learning_curves(
            &curves,
            &format!(
                "{}: training episodes (with exploration noise), per training",
                manifest.name
            ),
            &dir.join("walk-curves.png"),
        )?;
    }
    if !figure_errors.is_empty() {
        table += &format!("\nFigures not drawn:\n\n- {}\n", figure_errors.join("\n- "));
    }
    let path = dir.join("walk-table.md");
    std::fs::write(&path, &table).map_err(|e| io(&path, e))?;
    let write = |name: &str, json: serde_json::Value| -> Result<(), ReportError> {
        let path = dir.join(name);
        let text = serde_json::to_string_pretty(&json).map_err(|e| io(&path, e))?;
        std::fs::write(&path, text).map_err(|e| io(&path, e))
    };
    write("walk-results.json", serde_json::json!(rows))?;
    let mut welch = serde_json::json!({ "test": test, "missing": missing });
    if !figure_errors.is_empty() {
        welch["figures_not_drawn"] = serde_json::json!(figure_errors);
    }
    write("walk-welch.json", welch)?;
    Ok(table)
}

const POLICY_COLOURS: [RGBColor; 4] = [
    RGBColor(0x1f, 0x77, 0xb4),
    RGBColor(0xd6, 0x27, 0x28),
    RGBColor(0x2c, 0xa0, 0x2c),
    RGBColor(0x94, 0x67, 0xbd),
];

fn policy_colour(p: PolicyKind) -> RGBColor {
    POLICY_COLOURS[usize::from(p.code()) % POLICY_COLOURS.len()]
}

/// Speed and return per training episode against control steps and against wall clock.
pub fn learning_curves(curves: &[Curve], title: &str, png: &Path) -> Result<(), PlotError> {
    register_font();
    let root = BitMapBackend::new(png, (1200, 800)).into_drawing_area();
    draw_learning(&root, curves, title).map_err(plot_error(png))
}

fn draw_learning<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    curves: &[Curve],
    title: &str,
) -> Drawn {
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    root.fill(&WHITE).map_err(e)?;
    let root = root.titled(title, (FONT, 22)).map_err(e)?;
    let panels = root.split_evenly((2, 2));
    let panel = |x, y, x_desc, y_desc| Panel {
        x,
        y,
        x_desc,
        y_desc,
    };
    let specs = [
        panel(0, 2, "control steps", "speed (m/s), moving average of 5"),
        panel(1, 2, "wall clock (s)", "speed (m/s), moving average of 5"),
        panel(0, 3, "control steps", "return, moving average of 5"),
        panel(1, 3, "wall clock (s)", "return, moving average of 5"),
    ];
    for (panel, spec) in panels.iter().zip(specs) {
        draw_learning_panel(panel, curves, spec)?;
    }
    root.present().map_err(e)?;
    Ok(())
}

/// A panel of the learning curves: column `x` of every curve's points against column `y`.
struct Panel {
    x: usize,
    y: usize,
    x_desc: &'static str,
    y_desc: &'static str,
}

/// One panel of the learning curves.
fn draw_learning_panel<DB: DrawingBackend>(
    panel: &DrawingArea<DB, Shift>,
    curves: &[Curve],
    spec: Panel,
) -> Drawn {
    let Panel {
        x,
        y,
        x_desc,
        y_desc,
    } = spec;
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    let series: Vec<(&Curve, Vec<(f64, f64)>)> = curves
        .iter()
        .map(|c| {
            let ys =
                crate::stats::moving_average(&c.points.iter().map(|p| p[y]).collect::<Vec<_>>(), 5);
            (c, c.points.iter().map(|p| p[x]).zip(ys).collect())
        })
        .collect();
    let (x_max, lo, hi) = series.iter().flat_map(|(_, s)| s.iter()).fold(
        (1.0f64, f64::INFINITY, f64::NEG_INFINITY),
        |(xm, lo, hi), &(px, py)| (xm.max(px), lo.min(py), hi.max(py)),
    );
    let (lo, hi) = if lo.is_finite() && hi > lo {
        (lo, hi)
    } else {
        (0.0, 1.0)
    };
    let mut chart = ChartBuilder::on(panel)
        .margin(10)
        .x_label_area_size(36)
        .y_label_area_size(56)
        .build_cartesian_2d(0.0..x_max, lo..hi + 0.05 * (hi - lo))
        .map_err(e)?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .x_label_formatter(&|x| format!("{x:.0}"))
        .label_style((FONT, 13))
        .draw()
        .map_err(e)?;
    for (curve, points) in series {
        let colour = policy_colour(curve.policy);
        chart
            .draw_series(LineSeries::new(points, colour.stroke_width(1)))
            .map_err(e)?
            .label(curve.label.clone())
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], colour.stroke_width(2)));
    }
    if y == 2 {
        let bar = run_dir::WALK_BAR_SPEED;
        chart
            .draw_series(LineSeries::new(
                [(0.0, bar), (x_max, bar)],
                BLACK.mix(0.5).stroke_width(1),
            ))
            .map_err(e)?;
    }
    draw_legend(&mut chart, SeriesLabelPosition::LowerRight)?;
    Ok(())
}

/// The footfall (gait) diagram of the first 4 s: per leg, a black bar while its foot is down.
pub fn footfall(steps: &EvalSteps, title: &str, png: &Path) -> Result<(), PlotError> {
    register_font();
    let root = BitMapBackend::new(png, (1000, 320)).into_drawing_area();
    draw_footfall(&root, steps, title).map_err(plot_error(png))
}

fn draw_footfall<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    steps: &EvalSteps,
    title: &str,
) -> Drawn {
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    root.fill(&WHITE).map_err(e)?;
    let shown = steps.time.iter().take_while(|&&t| t <= 4.0).count();
    let t_max = steps
        .time
        .get(shown.saturating_sub(1))
        .copied()
        .unwrap_or(1.0);
    let dt = if steps.time.len() > 1 {
        steps.time[1] - steps.time[0]
    } else {
        0.02
    };
    // Leg L1 on the top row (y = 5) down to R3 (y = 0), each row centred on its label.
    let mut chart = ChartBuilder::on(root)
        .caption(title, (FONT, 18))
        .margin(10)
        .x_label_area_size(34)
        .y_label_area_size(40)
        .build_cartesian_2d(0.0..t_max, -0.5..LEG_COUNT as f64 - 0.5)
        .map_err(e)?;
    chart
        .configure_mesh()
        .disable_y_mesh()
        .x_desc("time (s)")
        .y_labels(LEG_COUNT)
        .y_label_formatter(&|y| {
            let row = y.round();
            if (y - row).abs() > 1e-6 || !(0.0..LEG_COUNT as f64).contains(&row) {
                return String::new();
            }
            Leg::ALL[LEG_COUNT - 1 - row as usize].to_string()
        })
        .label_style((FONT, 13))
        .draw()
        .map_err(e)?;
    for (leg, contact) in steps.contact.iter().enumerate() {
        let row = (LEG_COUNT - 1 - leg) as f64;
        chart
            .draw_series(
                contact
                    .iter()
                    .zip(&steps.time)
                    .take(shown)
                    .filter(|(c, _)| **c)
                    .map(|(_, &t)| {
                        Rectangle::new([(t - dt, row - 0.35), (t, row + 0.35)], BLACK.filled())
                    }),
            )
            .map_err(e)?;
    }
    root.present().map_err(e)?;
    Ok(())
}

/// Torso height and forward speed over an evaluation.
pub fn height_and_speed(steps: &EvalSteps, title: &str, png: &Path) -> Result<(), PlotError> {
    register_font();
    let root = BitMapBackend::new(png, (1000, 480)).into_drawing_area();
    draw_height_and_speed(&root, steps, title).map_err(plot_error(png))
}

fn draw_height_and_speed<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    steps: &EvalSteps,
    title: &str,
) -> Drawn {
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    root.fill(&WHITE).map_err(e)?;
    let root = root.titled(title, (FONT, 18)).map_err(e)?;
    let (upper, lower) = root.split_vertically(220);
    let t_max = steps.time.last().copied().unwrap_or(1.0).max(0.1);
    let panels = [
        (&upper, "torso height (m)", steps.height.clone(), 0.0),
        (
            &lower,
            "forward speed (m/s), 0.5 s average",
            crate::stats::moving_average(&steps.forward_velocity, 25),
            run_dir::WALK_BAR_SPEED,
        ),
    ];
    for (area, desc, values, line) in panels {
        let (lo, hi) = values
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
                (lo.min(v), hi.max(v))
            });
        let (lo, hi) = if lo.is_finite() && hi > lo {
            (lo.min(0.0), hi.max(line))
        } else {
            (0.0, 1.0)
        };
        let mut chart = ChartBuilder::on(area)
            .margin(10)
            .x_label_area_size(34)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0..t_max, lo..hi + 0.05 * (hi - lo))
            .map_err(e)?;
        chart
            .configure_mesh()
            .x_desc("time (s)")
            .y_desc(desc)
            .label_style((FONT, 13))
            .draw()
            .map_err(e)?;
        chart
            .draw_series(LineSeries::new(
                steps.time.iter().copied().zip(values),
                BLUE.stroke_width(2),
            ))
            .map_err(e)?;
        if line > 0.0 {
            chart
                .draw_series(LineSeries::new(
                    [(0.0, line), (t_max, line)],
                    BLACK.mix(0.5).stroke_width(1),
                ))
                .map_err(e)?;
        }
    }
    root.present().map_err(e)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::manifest::ManifestTraining;

    /// A training that did not finish, and one whose logs cannot be read, are lines of the
    /// table with why; the report is written all the same.
    #[test]
    fn a_training_without_measures_is_a_line_of_the_report_not_its_end() {
        let dir = tempfile::tempdir().unwrap();
        let training = |name: &str, seed| ManifestTraining {
            name: name.into(),
            policy: PolicyKind::Tripod,
            seed,
            paper: None,
            from: None,
        };
        let manifest = Manifest {
            name: "walk".into(),
            quick: true,
            trainings: vec![training("tripod-1", 1), training("tripod-2", 2)],
            eval_episodes: 1,
            eval_nominal: false,
            study: None,
        };
        // tripod-1 left runs whose summaries cannot be read; tripod-2 never began.
        for run in ["tripod-1/run-1", "tripod-1/eval/run-1"] {
            let run = dir.path().join(run);
            std::fs::create_dir_all(&run).unwrap();
            std::fs::write(run.join(run_dir::EPISODES), "").unwrap();
            std::fs::write(run.join("summary.json"), "{ not json").unwrap();
        }
        let table = report(dir.path(), &manifest).unwrap();
        assert!(
            table.contains("| tripod-1 |") && table.contains("not measured"),
            "{table}"
        );
        assert!(
            table.contains("| tripod-2 |") && table.contains("not finished"),
            "{table}"
        );
        let welch = std::fs::read_to_string(dir.path().join("walk-welch.json")).unwrap();
        assert!(
            welch.contains("tripod-1") && welch.contains("tripod-2"),
            "{welch}"
        );
    }
}
