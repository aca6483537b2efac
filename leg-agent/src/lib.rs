//! One leg of the hexapod as a library: its control step free of I/O ([`task::LegTask`]),
//! what it observes ([`observation`]), its scripted and learned controllers, and its bus ports
//! ([`ports`]). The `leg-agent` binary is the process around it; `replay` drives the same task
//! from a recorded bus log.

pub mod controller;
pub mod learned;
pub mod observation;
pub mod ports;
pub mod task;

use shared::latency::LatencyStats;

/// Latency as this leg sees it, written to `latency-<leg>.json`.
#[derive(Default)]
pub struct Latencies {
    /// Body state published → read by this leg.
    pub state_to_leg: LatencyStats,
    /// Step info published → read by this leg.
    pub info_to_leg: LatencyStats,
    /// State read → command published.
    pub compute: LatencyStats,
}
