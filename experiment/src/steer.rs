//! The report of a steering experiment (`experiments/walk-steer.toml`, a base with
//! `[commands]`): for every training its evaluation on the evaluation schedule
//! (`shared::velocity::SCHEDULE`), against the steering bar ([`Tracking::shortfalls`]): mean
//! `error_vel_xy` and `error_vel_yaw`, the torso's displacement standing still, falls, and the
//! walking bar at 0.3 m/s; each segment's error per training; and a plot of commanded against
//! measured velocity over the schedule per training. Writes `steer-results.json` (a row per
//! training), `steer-segments.csv`, `steer-table.md` and `steer-<training>.png`.

use crate::manifest::{Manifest, ReportError, find_run};
use crate::plots::{DrawError, Drawn, FONT, PlotError, register_font};
use plotters::coord::Shift;
use plotters::prelude::*;
use serde::Serialize;
use shared::run_config::PolicyKind;
use shared::run_dir::{self, Tracking, TrackingRow};
use std::path::Path;

fn io(path: &Path, e: impl std::fmt::Display) -> ReportError {
    ReportError::Io {
        path: path.display().to_string(),
        message: e.to_string(),
    }
}

/// One training of a steering experiment, measured (a row of `steer-results.json`).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SteerRow {
    pub training: String,
    pub policy: PolicyKind,
    pub seed: u64,
    /// Control steps trained and the training's wall clock.
    pub steps: u64,
    pub wall_clock_s: f64,
    /// The evaluation's tracking (`summary.json`'s `tracking`).
    pub tracking: Tracking,
    pub meets_bar: bool,
    pub shortfalls: Vec<String>,
}

/// The training's row, when both its training and its evaluation finished.
fn measure(
    training: &str,
    policy: PolicyKind,
    seed: u64,
    dir: &Path,
) -> Result<Option<(SteerRow, Vec<TrackingRow>)>, ReportError> {
    let (Some(run), Some(eval)) = (find_run(dir), find_run(&dir.join("eval"))) else {
        return Ok(None);
    };
    let summary = run_dir::read_summary(&run).map_err(|e| io(&run, e))?;
    let eval_summary = run_dir::read_summary(&eval).map_err(|e| io(&eval, e))?;
    let Some(tracking) = eval_summary.tracking else {
        return Err(io(
            &eval,
            "no tracking in summary.json: not an evaluation of a steered walk",
        ));
    };
    let path = eval.join(run_dir::TRACKING);
    let rows = csv::Reader::from_path(&path)
        .and_then(|mut r| r.deserialize().collect::<Result<Vec<TrackingRow>, _>>())
        .map_err(|e| io(&path, e))?;
    let shortfalls = tracking.shortfalls();
    Ok(Some((
        SteerRow {
            training: training.into(),
            policy,
            seed,
            steps: summary.steps,
            wall_clock_s: summary.wall_seconds,
            meets_bar: shortfalls.is_empty(),
            shortfalls,
            tracking,
        },
        rows,
    )))
}

/// The Markdown tables: a row per training, then each segment's errors per training.
pub fn table(rows: &[SteerRow], missing: &[(String, String)]) -> String {
    let mut t = summary_table(rows, missing);
    if !rows.is_empty() {
        t += &segment_table(rows);
    }
    t
}

/// A row per training against the steering bar, and a line per training not measured.
fn summary_table(rows: &[SteerRow], missing: &[(String, String)]) -> String {
    let mut t = String::from(
        "| training | policy | seed | steps | wall clock | error_vel_xy (m/s) | error_vel_yaw (rad/s) | standing still | segments | walking bar at 0.3 m/s | steering bar |\n\
         |---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let x = &r.tracking;
        let walk = match &x.walk {
            Some(w) if w.shortfalls().is_empty() => format!("met ({:.3} m/s)", w.speed_m_s),
            Some(w) => format!("missed: {}", w.shortfalls().join(", ")),
            None => "not reached".into(),
        };
        let bar = match r.meets_bar {
            true => "met".to_string(),
            false => format!("missed: {}", r.shortfalls.join(", ")),
        };
        t += &format!(
            "| {} | {} | {} | {} | {:.0} s | {:.3} | {:.3} | {:.1} cm | {}/{}{} | {} | {} |\n",
            r.training,
            r.policy,
            r.seed,
            r.steps,
            r.wall_clock_s,
            x.error_vel_xy,
            x.error_vel_yaw,
            100.0 * x.still_m,
            x.segments_reached,
            x.segments.len(),
            if x.fell { ", fell" } else { "" },
            walk,
            bar
        );
    }
    for (name, why) in missing {
        t += &format!("| {name} | | | | | | | | | | {why} |\n");
    }
    t
}

/// Each segment's measured velocity and errors, a column per training.
fn segment_table(rows: &[SteerRow]) -> String {
    let mut t = String::from(
        "\nPer segment, the measured velocity (vx, vy m/s; wz rad/s) and the error (xy / yaw):\n\n| segment | command |",
    );
    for r in rows {
        t += &format!(" {} |", r.training);
    }
    t += "\n|---|---|";
    t += &"---|".repeat(rows.len());
    t += "\n";
    for (i, s) in rows[0].tracking.segments.iter().enumerate() {
        t += &format!(
            "| {} | {:+.2}, {:+.2}, {:+.2} |",
            s.name, s.command_vx, s.command_vy, s.command_wz
        );
        for r in rows {
            match r.tracking.segments.get(i) {
                Some(m) if m.steps > 0 => {
                    t += &format!(
                        " {:+.2}, {:+.2}, {:+.2} ({:.3} / {:.3}) |",
                        m.vx, m.vy, m.wz, m.error_vel_xy, m.error_vel_yaw
                    );
                }
                _ => t += " not reached |",
            }
        }
        t += "\n";
    }
    t
}

/// The steering report of an experiment directory; returns its tables.
pub fn report(dir: &Path, manifest: &Manifest) -> Result<String, ReportError> {
    let mut rows = Vec::new();
    let mut missing = Vec::new();
    let mut not_drawn = Vec::new();
    for t in &manifest.trainings {
        match measure(&t.name, t.policy, t.seed, &dir.join(&t.name)) {
            Ok(Some((row, series))) => {
                let png = dir.join(format!("steer-{}.png", t.name));
                let title = format!(
                    "{}: commanded (grey) and measured (blue) velocity over the evaluation schedule",
                    t.name
                );
                if let Err(e) = commanded_and_measured(&series, &title, &png) {
                    not_drawn.push(format!("{}: {e}", t.name));
                }
                rows.push(row);
            }
            Ok(None) => missing.push((t.name.clone(), "not finished".to_string())),
            Err(e) => missing.push((t.name.clone(), format!("not measured: {e}"))),
        }
    }
    let mut table = table(&rows, &missing);
    if !not_drawn.is_empty() {
        table += &format!("\nFigures not drawn:\n\n- {}\n", not_drawn.join("\n- "));
    }
    let path = dir.join("steer-table.md");
    std::fs::write(&path, &table).map_err(|e| io(&path, e))?;
    let path = dir.join("steer-results.json");
    let json = serde_json::json!({ "trainings": rows, "missing": missing });
    let text = serde_json::to_string_pretty(&json).map_err(|e| io(&path, e))?;
    std::fs::write(&path, text).map_err(|e| io(&path, e))?;
    let path = dir.join("steer-segments.csv");
    let mut w = csv::Writer::from_path(&path).map_err(|e| io(&path, e))?;
    for r in &rows {
        for s in &r.tracking.segments {
            let key = SegmentKey {
                training: &r.training,
                policy: r.policy,
                seed: r.seed,
            };
            w.serialize((key, s)).map_err(|e| io(&path, e))?;
        }
    }
    w.flush().map_err(|e| io(&path, e))?;
    Ok(table)
}

/// The training a line of `steer-segments.csv` is of (the segment's columns follow).
#[derive(Serialize)]
struct SegmentKey<'a> {
    training: &'a str,
    policy: PolicyKind,
    seed: u64,
}

/// `png`: vx, vy and wz over the evaluation's first episode, commanded and measured.
pub fn commanded_and_measured(
    rows: &[TrackingRow],
    title: &str,
    png: &Path,
) -> Result<(), PlotError> {
    register_font();
    let root = BitMapBackend::new(png, (1000, 720)).into_drawing_area();
    draw(&root, rows, title).map_err(|e: DrawError| PlotError::new(png, e.0))
}

/// A panel of the plot: its axis and the commanded and measured value of a row.
type Panel = (&'static str, fn(&TrackingRow) -> (f32, f32));

fn draw<DB: DrawingBackend>(
    root: &DrawingArea<DB, Shift>,
    rows: &[TrackingRow],
    title: &str,
) -> Drawn {
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    let first = rows.first().map_or(0, |r| r.episode);
    let rows: Vec<&TrackingRow> = rows.iter().filter(|r| r.episode == first).collect();
    root.fill(&WHITE).map_err(e)?;
    let root = root.titled(title, (FONT, 18)).map_err(e)?;
    let t_max = rows.last().map_or(1.0, |r| r.t_s).max(0.1);
    let panels: [Panel; 3] = [
        ("forward vx (m/s)", |r| (r.command_vx, r.vx)),
        ("sideways vy (m/s)", |r| (r.command_vy, r.vy)),
        ("yaw rate wz (rad/s)", |r| (r.command_wz, r.wz)),
    ];
    for (area, (desc, of)) in root.split_evenly((3, 1)).iter().zip(panels) {
        let (lo, hi) = rows.iter().fold((-0.1f64, 0.1f64), |(lo, hi), r| {
            let (c, m) = of(r);
            let (c, m) = (f64::from(c), f64::from(m));
            (lo.min(c).min(m), hi.max(c).max(m))
        });
        let pad = 0.05 * (hi - lo);
        let mut chart = ChartBuilder::on(area)
            .margin(8)
            .x_label_area_size(30)
            .y_label_area_size(56)
            .build_cartesian_2d(0.0..t_max, lo - pad..hi + pad)
            .map_err(e)?;
        chart
            .configure_mesh()
            .x_desc("time (s)")
            .y_desc(desc)
            .label_style((FONT, 13))
            .draw()
            .map_err(e)?;
        let line = |f: &dyn Fn(&TrackingRow) -> f32| -> Vec<(f64, f64)> {
            rows.iter().map(|r| (r.t_s, f64::from(f(r)))).collect()
        };
        chart
            .draw_series(LineSeries::new(
                line(&|r| of(r).0),
                BLACK.mix(0.5).stroke_width(2),
            ))
            .map_err(e)?;
        chart
            .draw_series(LineSeries::new(line(&|r| of(r).1), BLUE.stroke_width(2)))
            .map_err(e)?;
    }
    root.present().map_err(e)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::manifest::ManifestTraining;
    use shared::run_dir::{SegmentTracking, Summary};

    fn write_run(dir: &Path, summary: &Summary) {
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(dir.join(run_dir::EPISODES), "").unwrap();
        run_dir::write_json(dir, run_dir::SUMMARY, summary).unwrap();
    }

    /// tripod-1, trained and evaluated: its summaries and the evaluation's `tracking.csv`.
    fn write_measured_training(dir: &Path) {
        let tracking = Tracking {
            error_vel_xy: 0.04,
            error_vel_yaw: 0.2,
            still_m: 0.01,
            segments_reached: 1,
            segments: vec![SegmentTracking {
                name: "stand".into(),
                steps: 200,
                vx: 0.01,
                error_vel_xy: 0.04,
                error_vel_yaw: 0.2,
                ..SegmentTracking::default()
            }],
            ..Tracking::default()
        };
        let summary = Summary {
            steps: 1000,
            wall_seconds: 12.0,
            tracking: Some(tracking),
            ..serde_json::from_value(serde_json::json!({
                "outcome": "finished", "episodes": 1, "steps": 0, "wall_seconds": 0.0,
                "steps_per_second": 0.0, "first_episode": 0, "mean_return": 0.0,
                "last_final_torso_height": 0.0, "policy": null, "switches": []
            }))
            .unwrap()
        };
        let run = dir.join("tripod-1/tripod-1-20260101-000000");
        write_run(&run, &summary);
        let eval = dir.join("tripod-1/eval/tripod-1-eval-20260101-000100");
        write_run(&eval, &summary);
        let mut w = csv::Writer::from_path(eval.join(run_dir::TRACKING)).unwrap();
        for step in 0..100u64 {
            w.serialize(TrackingRow {
                step,
                t_s: step as f64 * 0.02,
                command_vx: 0.2,
                vx: 0.18,
                ..TrackingRow::default()
            })
            .unwrap();
        }
        w.flush().unwrap();
    }

    /// A measured training is a row against the steering bar with its segments and a plot; a
    /// training not finished is a line with why.
    #[test]
    fn the_steering_report_holds_each_training_against_the_bar_and_plots_its_tracking() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path();
        write_measured_training(dir);
        let training = |name: &str, seed| ManifestTraining {
            name: name.into(),
            policy: PolicyKind::Tripod,
            seed,
            paper: None,
            from: None,
        };
        let manifest = Manifest {
            name: "walk-steer".into(),
            quick: true,
            trainings: vec![training("tripod-1", 1), training("tripod-2", 2)],
            eval_episodes: 1,
            eval_nominal: false,
            study: None,
        };
        let table = report(dir, &manifest).unwrap();
        assert!(
            table
                .contains("| tripod-1 | tripod | 1 | 1000 | 12 s | 0.040 | 0.200 | 1.0 cm | 1/1 |"),
            "{table}"
        );
        assert!(
            table.contains("missed: error_vel_yaw 0.200 rad/s > 0.15"),
            "{table}"
        );
        assert!(
            table.contains("| tripod-2 |") && table.contains("not finished"),
            "{table}"
        );
        assert!(
            table.contains("| stand | +0.00, +0.00, +0.00 | +0.01, +0.00, +0.00 (0.040 / 0.200) |"),
            "{table}"
        );
        assert!(dir.join("steer-tripod-1.png").is_file());
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("steer-results.json")).unwrap())
                .unwrap();
        assert_eq!(json["trainings"][0]["tracking"]["error_vel_xy"], 0.04);
        assert_eq!(json["missing"][0][0], "tripod-2");
        let segments = std::fs::read_to_string(dir.join("steer-segments.csv")).unwrap();
        assert!(
            segments.starts_with("training,policy,seed,name,"),
            "{segments}"
        );
    }
}
