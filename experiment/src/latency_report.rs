//! Latency per leg of a run, from its `latency.json`: the figures flattened per leg (what
//! `scripts/latency-report --json` prints), a Markdown table, and PNG histograms of the command
//! age and the per-hop latency percentiles.

use crate::plots::{DrawError, Drawn, FONT, PlotError, draw_legend, plot_error, register_font};
use plotters::coord::Shift;
use plotters::prelude::*;
use serde::Serialize;
use shared::latency::{LatencySummary, RunLatencyReport, StepSummary};
use shared::{LEG_COUNT, Leg};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use thiserror::Error;

#[derive(Debug, Error)]
pub enum LatencyReportError {
    #[error("{path}: {message}")]
    Read { path: String, message: String },
    #[error(transparent)]
    Plot(#[from] PlotError),
}

/// One leg's figures, flat (µs unless the name says otherwise).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct LegFigures {
    pub command_age_steps_p50: u64,
    pub command_age_steps_p90: u64,
    pub command_age_steps_p99: u64,
    pub command_age_steps_max: u64,
    pub command_age_steps_mean: f64,
    /// Lockstep: simulated ms since the answered state; real time: wall ms since sent.
    pub command_age_ms_p50: f64,
    pub command_age_ms_p99: f64,
    pub command_latency_us_p50: f64,
    pub command_latency_us_p90: f64,
    pub command_latency_us_p99: f64,
    pub command_latency_us_max: f64,
    pub command_jitter_us_p50: f64,
    pub command_jitter_us_p99: f64,
    pub state_to_leg_us_p50: f64,
    pub state_to_leg_us_p99: f64,
    pub compute_us_p50: f64,
    pub compute_us_p99: f64,
    pub observation_age_steps_p50: u64,
    pub deadline_misses: u64,
    pub command_drops: u64,
    pub commands_superseded: u64,
    pub neighbour_drops: u64,
    pub applied_rate_hz: f64,
    pub decisions: u64,
    pub steps: u64,
}

/// A run's latency, per leg.
#[derive(Clone, Debug, Serialize)]
pub struct RunLatency {
    pub run: PathBuf,
    pub legs: BTreeMap<String, LegFigures>,
    /// Real time: lateness of the state publications against the wall clock, µs.
    pub publish_lateness_us_p50: f64,
    pub publish_lateness_us_p99: f64,
    /// Each leg's command-age histogram (counts for 0, 1, 2, … steps).
    #[serde(skip)]
    pub age_counts: BTreeMap<String, Vec<u64>>,
}

fn ms(s: &LatencySummary) -> (f64, f64) {
    (s.p50_us / 1000.0, s.p99_us / 1000.0)
}

fn figures(report: &RunLatencyReport, leg: Leg) -> LegFigures {
    let name = leg.name();
    let sim = report.sim.legs.get(name).cloned().unwrap_or_default();
    let own = report.legs.get(name).cloned().unwrap_or_default();
    let transport = report
        .sim
        .leg_send_to_sim_receive
        .get(name)
        .copied()
        .unwrap_or_default();
    let age: &StepSummary = &sim.command_age_steps;
    let (age_ms_p50, age_ms_p99) = ms(&sim.command_age);
    LegFigures {
        command_age_steps_p50: age.p50,
        command_age_steps_p90: age.p90,
        command_age_steps_p99: age.p99,
        command_age_steps_max: age.max,
        command_age_steps_mean: age.mean,
        command_age_ms_p50: age_ms_p50,
        command_age_ms_p99: age_ms_p99,
        command_latency_us_p50: transport.p50_us,
        command_latency_us_p90: transport.p90_us,
        command_latency_us_p99: transport.p99_us,
        command_latency_us_max: transport.max_us,
        command_jitter_us_p50: sim.command_jitter.p50_us,
        command_jitter_us_p99: sim.command_jitter.p99_us,
        state_to_leg_us_p50: own.state_publish_to_leg_receive.p50_us,
        state_to_leg_us_p99: own.state_publish_to_leg_receive.p99_us,
        compute_us_p50: own.leg_compute.p50_us,
        compute_us_p99: own.leg_compute.p99_us,
        observation_age_steps_p50: own.observation_age_steps.p50,
        deadline_misses: sim.deadline_misses,
        command_drops: sim.dropped,
        commands_superseded: sim.superseded,
        neighbour_drops: own.neighbour_drops,
        applied_rate_hz: sim.applied_rate_hz,
        decisions: own.decisions,
        steps: own.steps,
    }
}

impl RunLatency {
    /// Reads `run/latency.json`.
    pub fn read(run: &Path) -> Result<RunLatency, LatencyReportError> {
        let path = run.join("latency.json");
        let read = |message: String| LatencyReportError::Read {
            path: path.display().to_string(),
            message,
        };
        let text = std::fs::read_to_string(&path).map_err(|e| read(e.to_string()))?;
        let report: RunLatencyReport =
            serde_json::from_str(&text).map_err(|e| read(e.to_string()))?;
        if report.sim.legs.is_empty() {
            return Err(read(
                "no per-leg command figures (`sim.legs`): a run of an older revision?".into(),
            ));
        }
        let lateness = report.sim.real_time_publish_lateness;
        Ok(RunLatency {
            run: run.to_path_buf(),
            legs: Leg::ALL
                .iter()
                .map(|&l| (l.name().to_string(), figures(&report, l)))
                .collect(),
            publish_lateness_us_p50: lateness.p50_us,
            publish_lateness_us_p99: lateness.p99_us,
            age_counts: report
                .sim
                .legs
                .iter()
                .map(|(l, r)| (l.clone(), r.command_age_steps.counts.clone()))
                .collect(),
        })
    }

    /// The per-leg table, Markdown.
    pub fn table(&self) -> String {
        let mut t = String::from(
            "| leg | command age p50/p99/max (steps) | age p50 (ms) | leg → sim p50/p99/max (µs) \
             | jitter p50 (µs) | state → leg p50 (µs) | compute p50 (µs) | deadline misses | \
             drops | neighbour drops | rate (Hz) |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
        );
        for (leg, f) in &self.legs {
            t.push_str(&format!(
                "| {leg} | {}/{}/{} | {:.1} | {:.0}/{:.0}/{:.0} | {:.0} | {:.0} | {:.0} | {} | {} \
                 | {} | {:.1} |\n",
                f.command_age_steps_p50,
                f.command_age_steps_p99,
                f.command_age_steps_max,
                f.command_age_ms_p50,
                f.command_latency_us_p50,
                f.command_latency_us_p99,
                f.command_latency_us_max,
                f.command_jitter_us_p50,
                f.state_to_leg_us_p50,
                f.compute_us_p50,
                f.deadline_misses,
                f.command_drops,
                f.neighbour_drops,
                f.applied_rate_hz
            ));
        }
        t
    }

    /// `latency-age.png` (each leg's command-age histogram) and `latency-hops.png` (p50, p99
    /// and max of each hop per leg) in `dir`.
    pub fn plot(&self, dir: &Path) -> Result<(), PlotError> {
        register_font();
        let age = dir.join("latency-age.png");
        let root = BitMapBackend::new(&age, (1200, 700)).into_drawing_area();
        let draw = || -> Drawn {
            root.fill(&WHITE).map_err(|e| e.to_string())?;
            let panels = root.split_evenly((2, 3));
            for (panel, leg) in panels.iter().zip(Leg::ALL) {
                let counts = self.age_counts.get(leg.name()).cloned().unwrap_or_default();
                age_panel(panel, leg.name(), &counts)?;
            }
            root.present().map_err(|e| DrawError(e.to_string()))
        };
        draw().map_err(plot_error(&age))?;
        let hops = dir.join("latency-hops.png");
        let root = BitMapBackend::new(&hops, (1200, 500)).into_drawing_area();
        let draw = || -> Drawn {
            root.fill(&WHITE).map_err(|e| e.to_string())?;
            hops_panel(&root, &self.legs)?;
            root.present().map_err(|e| DrawError(e.to_string()))
        };
        draw().map_err(plot_error(&hops))
    }
}

fn age_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    leg: &str,
    counts: &[u64],
) -> Drawn {
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    let total: u64 = counts.iter().sum::<u64>().max(1);
    let bins = counts.len().max(2) as u32;
    let mut chart = ChartBuilder::on(area)
        .caption(format!("{leg}: command age at apply"), (FONT, 16))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(50)
        .build_cartesian_2d((0u32..bins).into_segmented(), 0.0..1.05f64)
        .map_err(e)?;
    chart
        .configure_mesh()
        .x_desc("steps")
        .y_desc("share of commands")
        .label_style((FONT, 12))
        .draw()
        .map_err(e)?;
    chart
        .draw_series(
            Histogram::vertical(&chart)
                .style(BLUE.mix(0.6).filled())
                .margin(2)
                .data(
                    counts
                        .iter()
                        .enumerate()
                        .map(|(s, &n)| (s as u32, n as f64 / total as f64)),
                ),
        )
        .map_err(e)?;
    Ok(())
}

/// A leg's (p50, p99) of one hop, µs.
type Hop = fn(&LegFigures) -> (f64, f64);

/// The hops of the per-leg latency panel.
const HOPS: [(&str, Hop); 4] = [
    ("state → leg", |f| {
        (f.state_to_leg_us_p50, f.state_to_leg_us_p99)
    }),
    ("leg compute", |f| (f.compute_us_p50, f.compute_us_p99)),
    ("leg → sim", |f| {
        (f.command_latency_us_p50, f.command_latency_us_p99)
    }),
    ("jitter", |f| {
        (f.command_jitter_us_p50, f.command_jitter_us_p99)
    }),
];

fn hops_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    legs: &BTreeMap<String, LegFigures>,
) -> Drawn {
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    let hops = HOPS;
    let top = legs
        .values()
        .flat_map(|f| hops.iter().map(move |(_, h)| h(f).1))
        .fold(1.0, f64::max);
    let slots = (LEG_COUNT * (hops.len() + 1)) as f64;
    let mut chart = ChartBuilder::on(area)
        .caption("per-leg latency: bars p50, whiskers p99", (FONT, 18))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(70)
        .build_cartesian_2d(0.0..slots, (1.0..top * 2.0).log_scale())
        .map_err(e)?;
    let names: Vec<&String> = legs.keys().collect();
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(LEG_COUNT * 2)
        .x_label_formatter(&|x| {
            let slot = (*x / (hops.len() + 1) as f64) as usize;
            names.get(slot).map_or(String::new(), |n| n.to_string())
        })
        .y_desc("µs")
        .label_style((FONT, 13))
        .draw()
        .map_err(e)?;
    for (h, (label, hop)) in hops.iter().enumerate() {
        let colour = Palette99::pick(h).to_rgba();
        let bars = legs.values().enumerate().map(|(i, f)| {
            let x = (i * (hops.len() + 1) + h) as f64 + 0.5;
            Rectangle::new([(x, 1.0), (x + 0.9, hop(f).0.max(1.0))], colour.filled())
        });
        chart
            .draw_series(bars)
            .map_err(e)?
            .label(*label)
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 12, y + 5)], colour.filled()));
        let whiskers = legs.values().enumerate().map(|(i, f)| {
            let x = (i * (hops.len() + 1) + h) as f64 + 0.95;
            let (p50, p99) = hop(f);
            PathElement::new(
                [(x, p50.max(1.0)), (x, p99.max(1.0))],
                BLACK.stroke_width(2),
            )
        });
        chart.draw_series(whiskers).map_err(e)?;
    }
    draw_legend(&mut chart, SeriesLabelPosition::UpperLeft)
}

/// Every run directory (holding a `latency.json`) at or under `dir`, up to four levels down.
pub fn runs_under(dir: &Path) -> Vec<PathBuf> {
    fn walk(dir: &Path, depth: usize, out: &mut Vec<PathBuf>) {
        if dir.join("latency.json").is_file() {
            out.push(dir.to_path_buf());
            return;
        }
        if depth == 0 {
            return;
        }
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        let mut dirs: Vec<PathBuf> = entries
            .flatten()
            .map(|e| e.path())
            .filter(|p| p.is_dir())
            .collect();
        dirs.sort();
        for d in dirs {
            walk(&d, depth - 1, out);
        }
    }
    let mut out = Vec::new();
    walk(dir, 4, &mut out);
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared::latency::{LegCommandReport, StepHistogram};

    #[test]
    fn a_run_report_flattens_each_legs_figures_and_draws_them() {
        let dir = tempfile::tempdir().unwrap();
        let mut report = RunLatencyReport::default();
        for leg in Leg::ALL {
            let mut h = StepHistogram::new();
            for _ in 0..10 {
                h.record(if leg == Leg::L2 { 3 } else { 0 });
            }
            let r = LegCommandReport {
                applied: 10,
                deadline_misses: if leg == Leg::L2 { 10 } else { 0 },
                command_age_steps: h.summary(),
                ..LegCommandReport::default()
            };
            report.sim.legs.insert(leg.name().to_string(), r);
        }
        std::fs::write(
            dir.path().join("latency.json"),
            serde_json::to_string(&report).unwrap(),
        )
        .unwrap();
        let run = RunLatency::read(dir.path()).unwrap();
        assert_eq!(run.legs["L2"].command_age_steps_p50, 3);
        assert_eq!(run.legs["L1"].command_age_steps_p50, 0);
        assert_eq!(run.legs["L2"].deadline_misses, 10);
        assert!(run.table().contains("| L2 | 3/3/3 |"), "{}", run.table());
        run.plot(dir.path()).unwrap();
        for png in ["latency-age.png", "latency-hops.png"] {
            let bytes = std::fs::read(dir.path().join(png)).unwrap();
            assert!(bytes.starts_with(b"\x89PNG") && bytes.len() > 5000, "{png}");
        }
        assert_eq!(runs_under(dir.path()), vec![dir.path().to_path_buf()]);
        std::fs::write(dir.path().join("latency.json"), "{}").unwrap();
        let err = RunLatency::read(dir.path()).unwrap_err().to_string();
        assert!(err.contains("sim.legs"), "{err}");
    }
}
