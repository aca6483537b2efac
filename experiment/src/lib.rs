//! Experiments: sets of trainings described in one file (`experiments/*.toml`), the paper's
//! Table I measures computed from the run logs, and the figures (Fig. 3 heatmaps, Fig. 4
//! torques and height, learning curves), and animations of recorded episodes.

pub mod analysis;
pub mod animation;
pub mod controllers;
pub mod error;
pub mod latency_report;
pub mod manifest;
pub mod plots;
pub mod report;
pub mod spec;
pub mod stats;
pub mod steer;
pub mod study;
pub mod walk;
