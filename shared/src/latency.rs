//! Latency statistics of one measured hop: a preallocated histogram (nothing allocated per
//! sample) summarised as count, p50, p99 and max in microseconds.

use hdrhistogram::Histogram;
use serde::Serialize;

/// Recorded latencies in nanoseconds, from 100 ns to 10 s at 3 significant digits.
pub struct LatencyStats {
    histogram: Histogram<u64>,
}

/// The summary of a [`LatencyStats`], as written to a run's `latency.json`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct LatencySummary {
    pub count: u64,
    pub p50_us: f64,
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
            p99_us: us(h.value_at_quantile(0.99)),
            max_us: us(h.max()),
        }
    }

    pub fn reset(&mut self) {
        self.histogram.reset();
    }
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
}
