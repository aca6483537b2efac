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
    /// The walk reward's tracking terms, of the speed error ‖v − c‖ (m/s) over
    /// `tracking_sigma` and of the yaw-rate error |ω − c_ω| (rad/s) over `yaw_sigma`, the
    /// latter weighted by `yaw_weight`: under `tracking_kernel = "linear"` each is
    /// max(0, 1 − error / sigma), under `"exp"` exp(−error² / sigma²).
    pub tracking_kernel: TrackingKernel,
    pub tracking_sigma: f32,
    pub yaw_sigma: f32,
    pub yaw_weight: f32,
}

/// The shape of a tracking term (`commands.tracking_kernel`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TrackingKernel {
    /// max(0, 1 − error / sigma): the same pull at every error up to sigma, as the walk's
    /// speed band has; a walk is found from standing.
    #[default]
    Linear,
    /// exp(−error² / sigma²), legged_gym's: flat near the command and near nothing far from it.
    Exp,
}

impl TrackingKernel {
    /// The term of `error` (≥ 0) at scale `sigma`, in [0, 1].
    pub fn of(self, error: f32, sigma: f32) -> f32 {
        match self {
            TrackingKernel::Linear => (1.0 - error / sigma).max(0.0),
            TrackingKernel::Exp => (-(error / sigma).powi(2)).exp(),
        }
    }
}

impl Default for CommandsConfig {
    fn default() -> Self {
        CommandsConfig {
            vx: [-0.1, 0.4],
            vy: [-0.15, 0.15],
            wz: [-1.0, 1.0],
            resample_s: 5.0,
            zero_share: 0.1,
            tracking_kernel: TrackingKernel::Linear,
            tracking_sigma: 0.3,
            yaw_sigma: 1.0,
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

/// The torso's velocity in its heading frame `[vx, vy, wz]`, smoothed over the states: an
/// exponential mean over about `span` states (for a live view: `ctl status`, `ctl drive`).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct MeasuredVelocity {
    pub velocity: Velocity,
    seen: bool,
}

impl MeasuredVelocity {
    /// States the mean spans (half a second at 50 Hz).
    pub const SPAN: f32 = 25.0;

    /// A state's world-frame linear velocity, yaw and yaw rate.
    pub fn observe(&mut self, linear: [f32; 3], yaw: f32, yaw_rate: f32) {
        let (sin, cos) = yaw.sin_cos();
        let now = [
            cos * linear[0] + sin * linear[1],
            -sin * linear[0] + cos * linear[1],
            yaw_rate,
        ];
        let a = if self.seen { 1.0 / Self::SPAN } else { 1.0 };
        self.seen = true;
        for (v, x) in self.velocity.iter_mut().zip(now) {
            *v += a * (x - *v);
        }
    }
}

/// A part of the evaluation schedule: a command held for `SEGMENT_S` seconds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Segment {
    pub name: &'static str,
    pub velocity: Velocity,
}

/// The evaluation schedule of a steered walk (`launch --eval` of a run with `[commands]`), the
/// same for every controller: a walk-in at 0.2 m/s for [`WALK_IN_S`], then each segment of
/// [`SCHEDULE`] for [`SEGMENT_S`], the first [`SETTLE_S`] of which is the change of command and
/// is not measured; the last 4 s are.
pub const SCHEDULE: [Segment; 12] = [
    Segment {
        name: "stand",
        velocity: [0.0, 0.0, 0.0],
    },
    Segment {
        name: "forward-0.1",
        velocity: [0.1, 0.0, 0.0],
    },
    Segment {
        name: "forward-0.2",
        velocity: [0.2, 0.0, 0.0],
    },
    Segment {
        name: WALKING_BAR_SEGMENT,
        velocity: [0.3, 0.0, 0.0],
    },
    Segment {
        name: "forward-0.4",
        velocity: [0.4, 0.0, 0.0],
    },
    Segment {
        name: "backward-0.1",
        velocity: [-0.1, 0.0, 0.0],
    },
    Segment {
        name: "left-0.1",
        velocity: [0.0, 0.1, 0.0],
    },
    Segment {
        name: "right-0.1",
        velocity: [0.0, -0.1, 0.0],
    },
    Segment {
        name: "turn-left-0.5",
        velocity: [0.0, 0.0, 0.5],
    },
    Segment {
        name: "turn-right-0.5",
        velocity: [0.0, 0.0, -0.5],
    },
    Segment {
        name: "turn-left-1.0",
        velocity: [0.0, 0.0, 1.0],
    },
    Segment {
        name: "turn-right-1.0",
        velocity: [0.0, 0.0, -1.0],
    },
];

/// The segment whose walk is held to the walking bar: forward at 0.3 m/s.
pub const WALKING_BAR_SEGMENT: &str = "forward-0.3";
/// The walk-in before the schedule (s) and its command.
pub const WALK_IN_S: f64 = 2.0;
pub const WALK_IN: Velocity = [0.2, 0.0, 0.0];
/// Seconds each segment holds its command, and the first of them that are not measured.
pub const SEGMENT_S: f64 = 5.0;
pub const SETTLE_S: f64 = 1.0;

/// Where control step `step` (period `dt` s) of an evaluation falls in the schedule.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Scheduled {
    /// The walk-in.
    WalkIn,
    /// Segment `index` of [`SCHEDULE`]; `measured`: past its settling time.
    Segment { index: usize, measured: bool },
    /// After the schedule's end (the walk-in's command is held, as in the last segment).
    Done,
}

impl Scheduled {
    pub fn at(step: u64, dt: f64) -> Scheduled {
        // Rounded to the step, so that a segment is a whole number of steps whatever dt.
        let steps = |s: f64| (s / dt).round() as u64;
        let Some(into) = step.checked_sub(steps(WALK_IN_S)) else {
            return Scheduled::WalkIn;
        };
        let (index, within) = (into / steps(SEGMENT_S), into % steps(SEGMENT_S));
        match index < SCHEDULE.len() as u64 {
            true => Scheduled::Segment {
                index: index as usize,
                measured: within >= steps(SETTLE_S),
            },
            false => Scheduled::Done,
        }
    }

    /// The command in force.
    pub fn velocity(self) -> Velocity {
        match self {
            Scheduled::WalkIn => WALK_IN,
            Scheduled::Segment { index, .. } => SCHEDULE[index].velocity,
            Scheduled::Done => SCHEDULE[SCHEDULE.len() - 1].velocity,
        }
    }

    /// Control steps of the whole schedule, the walk-in included.
    pub fn steps(dt: f64) -> u64 {
        ((WALK_IN_S + SEGMENT_S * SCHEDULE.len() as f64) / dt).round() as u64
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

    #[test]
    fn the_measured_velocity_is_in_the_heading_frame_and_smoothed() {
        let mut m = MeasuredVelocity::default();
        // Heading +Y, moving along +Y at 0.2 m/s: forward in the heading frame.
        let up = std::f32::consts::FRAC_PI_2;
        m.observe([0.0, 0.2, 0.0], up, 0.5);
        assert!((m.velocity[0] - 0.2).abs() < 1e-6 && m.velocity[1].abs() < 1e-6);
        assert_eq!(m.velocity[2], 0.5);
        for _ in 0..200 {
            m.observe([0.2, 0.0, 0.0], up, 0.0);
        }
        // Along +X under a heading of +Y is to the right.
        assert!((m.velocity[1] + 0.2).abs() < 1e-3, "{m:?}");
        let mut once = m;
        once.observe([0.0, 0.0, 0.0], up, 0.0);
        assert!(
            once.velocity[1] < -0.19,
            "one state moves the mean a little: {once:?}"
        );
    }

    #[test]
    fn the_evaluation_schedule_walks_in_then_holds_each_segment_measuring_after_it_settles() {
        let dt = 0.02;
        assert_eq!(Scheduled::at(0, dt), Scheduled::WalkIn);
        assert_eq!(Scheduled::at(99, dt).velocity(), WALK_IN);
        let stand = |measured| Scheduled::Segment { index: 0, measured };
        assert_eq!(Scheduled::at(100, dt), stand(false));
        assert_eq!(Scheduled::at(149, dt), stand(false));
        assert_eq!(Scheduled::at(150, dt), stand(true));
        assert_eq!(Scheduled::at(349, dt), stand(true));
        assert_eq!(Scheduled::at(350, dt).velocity(), [0.1, 0.0, 0.0]);
        let bar = SCHEDULE.iter().position(|s| s.name == WALKING_BAR_SEGMENT);
        assert_eq!(SCHEDULE[bar.unwrap()].velocity, [0.3, 0.0, 0.0]);
        assert_eq!(Scheduled::steps(dt), 3100);
        assert_eq!(
            Scheduled::at(3099, dt).velocity(),
            [0.0, 0.0, -1.0],
            "the last segment"
        );
        assert_eq!(Scheduled::at(3100, dt), Scheduled::Done);
    }
}
