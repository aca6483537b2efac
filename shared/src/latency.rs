//! Latency statistics of one measured hop: a preallocated histogram (nothing allocated per
//! sample) summarised as count, p50, p90, p99 and max in microseconds; a histogram of ages in
//! whole control steps; and the typed per-leg reports every run writes into `latency.json`.

use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// Recorded latencies in nanoseconds, from 100 ns to 10 s at 3 significant digits.
pub struct LatencyStats {
    histogram: Histogram<u64>,
}

/// The summary of a [`LatencyStats`], as written to a run's `latency.json`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LatencySummary {
    pub count: u64,
    pub p50_us: f64,
    pub p90_us: f64,
    pub p99_us: f64,
    pub max_us: f64,
}

impl Default for LatencyStats {
    fn default() -> Self {
        Self::new()
    }
}

impl LatencyStats {
    pub fn new() -> LatencyStats {
        LatencyStats {
            histogram: Histogram::new_with_bounds(100, 10_000_000_000, 3)
                .expect("valid histogram bounds"),
        }
    }

    /// Records one latency, ns (values out of range are clamped).
    pub fn record(&mut self, ns: u64) {
        self.histogram.saturating_record(ns.max(100));
    }

    pub fn summary(&self) -> LatencySummary {
        let h = &self.histogram;
        let us = |v: u64| v as f64 / 1000.0;
        if h.is_empty() {
            return LatencySummary::default();
        }
        LatencySummary {
            count: h.len(),
            p50_us: us(h.value_at_quantile(0.5)),
            p90_us: us(h.value_at_quantile(0.9)),
            p99_us: us(h.value_at_quantile(0.99)),
            max_us: us(h.max()),
        }
    }

    /// Adds every sample of `other`.
    pub fn merge(&mut self, other: &LatencyStats) {
        // Both have the same bounds (`new`), so the add cannot fail.
        let _ = self.histogram.add(&other.histogram);
    }

    pub fn reset(&mut self) {
        self.histogram.reset();
    }
}

/// Ages in whole control steps: counts for 0..=[`StepHistogram::MAX`] steps, the last bucket
/// also holding anything older.
#[derive(Clone, Debug, PartialEq)]
pub struct StepHistogram {
    counts: [u64; StepHistogram::MAX as usize + 1],
}

/// The summary of a [`StepHistogram`].
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct StepSummary {
    pub count: u64,
    pub p50: u64,
    pub p90: u64,
    pub p99: u64,
    pub max: u64,
    pub mean: f64,
    /// Counts for 0, 1, 2, … steps, up to the largest age seen.
    pub counts: Vec<u64>,
}

impl Default for StepHistogram {
    fn default() -> Self {
        Self::new()
    }
}

impl StepHistogram {
    pub const MAX: u64 = 127;

    pub fn new() -> StepHistogram {
        StepHistogram {
            counts: [0; StepHistogram::MAX as usize + 1],
        }
    }

    pub fn record(&mut self, steps: u64) {
        self.counts[steps.min(Self::MAX) as usize] += 1;
    }

    pub fn summary(&self) -> StepSummary {
        let count: u64 = self.counts.iter().sum();
        if count == 0 {
            return StepSummary::default();
        }
        let quantile = |q: f64| {
            let rank = ((q * count as f64).ceil() as u64).max(1);
            let mut seen = 0;
            for (steps, &n) in self.counts.iter().enumerate() {
                seen += n;
                if seen >= rank {
                    return steps as u64;
                }
            }
            Self::MAX
        };
        let max = self.counts.iter().rposition(|&n| n > 0).unwrap_or(0);
        let total: u64 = self
            .counts
            .iter()
            .enumerate()
            .map(|(s, &n)| s as u64 * n)
            .sum();
        StepSummary {
            count,
            p50: quantile(0.5),
            p90: quantile(0.9),
            p99: quantile(0.99),
            max: max as u64,
            mean: total as f64 / count as f64,
            counts: self.counts[..=max].to_vec(),
        }
    }
}

/// What the simulator measured of one leg's commands (`latency.json`: `sim.legs.<leg>`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LegCommandReport {
    /// Commands that reached the simulator.
    pub received: u64,
    /// Lost on the way (`command_drop`).
    pub dropped: u64,
    /// Overtaken in flight by a newer command of the same leg, never applied.
    pub superseded: u64,
    /// Commands that acted on the servos.
    pub applied: u64,
    /// Applied commands that differed from the one before (a leg under a rate divider of n
    /// changes its command at most every n steps).
    pub changed: u64,
    /// Control steps that ended before the command answering them had acted.
    pub deadline_misses: u64,
    /// Age when applied, in control steps (step applied − step answered).
    pub command_age_steps: StepSummary,
    /// Age when applied: lockstep, simulated time since the answered state; real time, wall
    /// clock since the leg sent it.
    pub command_age: LatencySummary,
    /// |dᵢ − dᵢ₋₁| of the leg → simulator transport latency.
    pub command_jitter: LatencySummary,
    /// New commands applied per simulated second.
    pub applied_rate_hz: f64,
}

/// What a leg measured of itself (`latency.json`: `<leg>`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LegReport {
    pub leg: String,
    /// Body state published → read by this leg.
    pub state_publish_to_leg_receive: LatencySummary,
    /// Step info published → read by this leg.
    pub step_info_publish_to_leg_receive: LatencySummary,
    /// State read → command published.
    pub leg_compute: LatencySummary,
    /// A leader with `controller.learner = "thread"`: how long acting waited for its learner
    /// to be caught up (the snapshot at each weight-sync step, hand-ons, the checkpoint).
    pub learner_wait: LatencySummary,
    /// How many steps old the state it acted on was (`observation_delay`).
    pub observation_age_steps: StepSummary,
    /// Neighbour messages lost on the way to it (`neighbour_drop`).
    pub neighbour_drops: u64,
    /// Steps it decided on (the others repeat a command under `rate_divider`).
    pub decisions: u64,
    /// Steps it answered.
    pub steps: u64,
}

/// What the simulator writes (`latency.json`: `sim`).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SimLatencyReport {
    /// Per leg: command send → simulator receive.
    pub leg_send_to_sim_receive: BTreeMap<String, LatencySummary>,
    /// State published → last command of the step received (lockstep).
    pub round_state_published_to_last_command: LatencySummary,
    /// Per leg: states published with its command older than `stepping.late_after_steps`.
    pub late_commands: BTreeMap<String, u64>,
    /// Per leg: what became of its commands.
    pub legs: BTreeMap<String, LegCommandReport>,
    /// Real time: how late each control period's state went out against the wall clock.
    pub real_time_publish_lateness: LatencySummary,
    pub rejected_commands: u64,
    /// The physics of one control step (lockstep).
    pub physics_per_control_step: LatencySummary,
    pub physics_us_per_control_step_by_episode: Vec<f32>,
}

/// A run's `latency.json`: the simulator's report and each leg's.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct RunLatencyReport {
    pub sim: SimLatencyReport,
    /// `L1` … `R3`.
    #[serde(flatten)]
    pub legs: BTreeMap<String, LegReport>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_of_known_samples() {
        let mut s = LatencyStats::new();
        for i in 1..=100u64 {
            s.record(i * 1000);
        }
        let m = s.summary();
        assert_eq!(m.count, 100);
        assert!((m.p50_us - 50.0).abs() < 0.1, "{m:?}");
        assert!((m.p99_us - 99.0).abs() < 0.1, "{m:?}");
        assert!((m.max_us - 100.0).abs() < 0.1, "{m:?}");
        assert_eq!(LatencyStats::new().summary().count, 0);
    }

    #[test]
    fn step_histogram_percentiles() {
        let mut h = StepHistogram::new();
        for steps in [0, 0, 0, 0, 0, 1, 1, 1, 2, 9] {
            h.record(steps);
        }
        h.record(1000);
        let s = h.summary();
        assert_eq!(
            (s.count, s.p50, s.p90, s.max),
            (11, 1, 9, StepHistogram::MAX)
        );
        assert_eq!(&s.counts[..4], &[5, 3, 1, 0]);
        assert_eq!(StepHistogram::new().summary().count, 0);
    }
}
