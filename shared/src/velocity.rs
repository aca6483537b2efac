//! Velocity commands (`[commands]`): the body velocity the coordinator asks the walk for, in the
//! torso's heading frame: forward `vx` and sideways `vy` (m/s, left positive), and the yaw rate
//! `wz` (rad/s, counter-clockwise positive). In training it is resampled within ranges every
//! `resample_s` seconds of an episode, a share of the draws being a zero command (stand still);
//! `coordinator ctl command` sets one while a run goes on. The command of step k+1 travels in
//! step k's `StepInfo::velocity`, as a leg's phase does, so that every controller holds the
//! command of a state before it acts on it, in lockstep as in real time.

use crate::ConfigError;
use crate::config::ensure;
use crate::latency_knobs::unit_draw;
use serde::{Deserialize, Serialize};

/// `[commands]`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CommandsConfig {
    /// Range of the forward speed, m/s.
    pub vx: [f32; 2],
    /// Range of the sideways speed, m/s (left positive).
    pub vy: [f32; 2],
    /// Range of the yaw rate, rad/s (counter-clockwise positive).
    pub wz: [f32; 2],
    /// Seconds of an episode between draws.
    pub resample_s: f64,
    /// Share of the draws that are a zero command (stand still), in [0, 1].
    pub zero_share: f64,
    /// The walk reward's tracking terms: `exp(−‖v − c‖² / tracking_sigma²)` for the speed
    /// (m/s) and `yaw_weight · exp(−(ω − c_ω)² / yaw_sigma²)` for the yaw rate (rad/s).
    pub tracking_sigma: f32,
    pub yaw_sigma: f32,
    pub yaw_weight: f32,
}

impl Default for CommandsConfig {
    fn default() -> Self {
        CommandsConfig {
            vx: [-0.1, 0.4],
            vy: [-0.15, 0.15],
            wz: [-1.0, 1.0],
            resample_s: 5.0,
            zero_share: 0.1,
            tracking_sigma: 0.1,
            yaw_sigma: 0.5,
            yaw_weight: 0.5,
        }
    }
}

/// A commanded body velocity: `[vx, vy, wz]` (m/s, m/s, rad/s).
pub type Velocity = [f32; 3];

/// Draws of the command schedule (a stream of [`unit_draw`] of their own).
const STREAM: u64 = 0x00_636d64; // "cmd"

impl CommandsConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        for (field, [lo, hi]) in [
            ("commands.vx", self.vx),
            ("commands.vy", self.vy),
            ("commands.wz", self.wz),
        ] {
            ensure(
                lo.is_finite() && hi.is_finite() && lo <= hi,
                field,
                format!("a range [low, high] of finite numbers, low ≤ high; got [{lo}, {hi}]"),
            )?;
        }
        ensure(
            self.resample_s.is_finite() && self.resample_s > 0.0,
            "commands.resample_s",
            format!("must be above 0; got {}", self.resample_s),
        )?;
        ensure(
            (0.0..=1.0).contains(&self.zero_share),
            "commands.zero_share",
            format!("a share in [0, 1]; got {}", self.zero_share),
        )?;
        for (field, v) in [
            ("commands.tracking_sigma", self.tracking_sigma),
            ("commands.yaw_sigma", self.yaw_sigma),
        ] {
            ensure(
                v.is_finite() && v > 0.0,
                field,
                format!("must be above 0; got {v}"),
            )?;
        }
        ensure(
            self.yaw_weight.is_finite() && self.yaw_weight >= 0.0,
            "commands.yaw_weight",
            format!("must be 0 or more; got {}", self.yaw_weight),
        )
    }

    /// The command of control step `step` of `episode` (control period `dt` s) in a run of
    /// `seed`: the same arguments, the same command, whatever the order of the calls.
    pub fn at(&self, seed: u64, episode: u64, step: u64, dt: f64) -> Velocity {
        let segment = (step as f64 * dt / self.resample_s).floor() as u64;
        let draw = |what: u64| unit_draw(seed, &[STREAM, episode, segment, what]) as f32;
        if f64::from(draw(0)) < self.zero_share {
            return [0.0; 3];
        }
        let within = |[lo, hi]: [f32; 2], u: f32| lo + (hi - lo) * u;
        [
            within(self.vx, draw(1)),
            within(self.vy, draw(2)),
            within(self.wz, draw(3)),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn commands_are_drawn_within_their_ranges_held_for_a_segment_and_seeded() {
        let c = CommandsConfig::default();
        let dt = 0.02;
        let (mut zeros, mut draws) = (0, 0);
        for episode in 0..50 {
            for segment in 0..4u64 {
                let first = segment * 250; // 5 s of 20 ms steps
                let v = c.at(1, episode, first, dt);
                assert_eq!(c.at(1, episode, first + 249, dt), v, "held for the segment");
                assert_eq!(c.at(1, episode, first, dt), v, "the same draw again");
                draws += 1;
                if v == [0.0; 3] {
                    zeros += 1;
                    continue;
                }
                assert!((-0.1..=0.4).contains(&v[0]), "{v:?}");
                assert!((-0.15..=0.15).contains(&v[1]), "{v:?}");
                assert!((-1.0..=1.0).contains(&v[2]), "{v:?}");
            }
        }
        let share = f64::from(zeros) / f64::from(draws);
        assert!(
            (0.03..0.2).contains(&share),
            "zero commands {share} of the draws"
        );
        assert_ne!(
            c.at(1, 0, 0, dt),
            c.at(2, 0, 0, dt),
            "another seed, another draw"
        );
        let still = CommandsConfig {
            zero_share: 1.0,
            ..c.clone()
        };
        assert_eq!(still.at(1, 3, 7, dt), [0.0; 3]);
    }

    #[test]
    fn bad_ranges_and_shares_are_refused_naming_the_key() {
        let bad = |c: CommandsConfig| c.validate().unwrap_err().to_string();
        let c = CommandsConfig::default();
        assert!(
            bad(CommandsConfig {
                vx: [0.4, -0.1],
                ..c.clone()
            })
            .contains("commands.vx")
        );
        assert!(
            bad(CommandsConfig {
                wz: [f32::NAN, 1.0],
                ..c.clone()
            })
            .contains("commands.wz")
        );
        assert!(
            bad(CommandsConfig {
                resample_s: 0.0,
                ..c.clone()
            })
            .contains("resample_s")
        );
        assert!(
            bad(CommandsConfig {
                zero_share: 1.5,
                ..c.clone()
            })
            .contains("zero_share")
        );
        c.validate().unwrap();
    }
}
