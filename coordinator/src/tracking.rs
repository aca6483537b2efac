//! How a steered walk tracks the evaluation schedule (`shared::velocity::SCHEDULE`), measured
//! from its body states alone (no I/O): the evaluation of a run with `[commands]`.
//!
//! - The measured velocity at a step is the torso's over the last gait period (its
//!   displacement over a whole cycle, so that the sway within a cycle is not an error), in the
//!   frame of the mean heading over that period; the yaw rate is the (unwrapped) turn over the
//!   period.
//! - Per segment, over its measured part (after `SETTLE_S`): the mean velocity, the mean
//!   ‖(c_x, c_y) − (v_x, v_y)‖ (`error_vel_xy`) and |c_ω − ω| (`error_vel_yaw`), and the
//!   torso's displacement.
//! - The `forward-0.3` segment's states also go through a [`WalkMeter`], for the walking bar.

use crate::gait::WalkMeter;
use shared::messages::BodyState;
use shared::run_dir::{SegmentTracking, Tracking, TrackingRow};
use shared::velocity::{SCHEDULE, Scheduled, WALKING_BAR_SEGMENT};
use std::collections::VecDeque;

/// A torso pose: x, y (m) and the unwrapped yaw (rad).
type Pose = [f64; 3];

/// The torso's last poses over a gait period, for its velocity over that period: the
/// displacement over a whole cycle, so that the sway within a cycle does not count (the
/// steering evaluation's measure, and the reward of `commands` it is trained on).
#[derive(Clone, Debug)]
pub struct PeriodWindow {
    dt: f64,
    /// Steps of a gait period.
    window: usize,
    /// The last `window + 1` poses, oldest first (allocated once).
    poses: VecDeque<Pose>,
    /// The unwrapped yaw, and the last wrapped one it was unwrapped from.
    yaw: f64,
    last_wrapped: Option<f32>,
}

impl PeriodWindow {
    /// A window of gait period `period` s at control period `dt` s.
    pub fn new(dt: f64, period: f64) -> PeriodWindow {
        let window = ((period / dt).round() as usize).max(1);
        PeriodWindow {
            dt,
            window,
            poses: VecDeque::with_capacity(window + 1),
            yaw: 0.0,
            last_wrapped: None,
        }
    }

    /// Starts again (a new episode).
    pub fn clear(&mut self) {
        self.poses.clear();
        self.last_wrapped = None;
    }

    /// The next state's pose: x, y and the unwrapped yaw.
    pub fn push(&mut self, state: &BodyState) -> Pose {
        let wrapped = state.torso_rpy[2];
        self.yaw = match self.last_wrapped {
            Some(last) => {
                let turn = f64::from(wrapped - last);
                self.yaw + (turn + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                    - std::f64::consts::PI
            }
            None => f64::from(wrapped),
        };
        self.last_wrapped = Some(wrapped);
        let [x, y, _] = state.torso_position.map(f64::from);
        if self.poses.len() > self.window {
            self.poses.pop_front();
        }
        self.poses.push_back([x, y, self.yaw]);
        [x, y, self.yaw]
    }

    /// The velocity `[vx, vy, wz]` over the window, in the mean heading over it; with
    /// `full`, None before a whole period has passed, else over the poses there are (None
    /// before two).
    pub fn velocity(&self, full: bool) -> Option<[f64; 3]> {
        let span = self.poses.len().checked_sub(1)?;
        if span == 0 || (full && span < self.window) {
            return None;
        }
        let (a, b) = (self.poses.front()?, self.poses.back()?);
        let t = span as f64 * self.dt;
        let (vx, vy) = ((b[0] - a[0]) / t, (b[1] - a[1]) / t);
        // The heading: the mean over the window, which a sway within the cycle leaves be.
        let heading = self.poses.iter().map(|p| p[2]).sum::<f64>() / self.poses.len() as f64;
        let (sin, cos) = heading.sin_cos();
        Some([cos * vx + sin * vy, -sin * vx + cos * vy, (b[2] - a[2]) / t])
    }
}

/// Sums over one segment's measured steps.
#[derive(Clone, Copy, Debug, Default)]
struct Sums {
    steps: u64,
    velocity: [f64; 3],
    error_xy: f64,
    error_yaw: f64,
    first: Option<Pose>,
    last: Pose,
}

/// Accumulates [`Tracking`] over an evaluation episode's states.
#[derive(Clone, Debug)]
pub struct TrackingMeter {
    dt: f64,
    window: PeriodWindow,
    segments: [Sums; SCHEDULE.len()],
    walk: WalkMeter,
    bar_segment: usize,
    goal_height: f32,
}

impl TrackingMeter {
    /// A meter for control period `dt` (s) and gait period `period` (s).
    pub fn new(dt: f64, period: f64, goal_height: f32) -> TrackingMeter {
        TrackingMeter {
            dt,
            window: PeriodWindow::new(dt, period),
            segments: [Sums::default(); SCHEDULE.len()],
            walk: WalkMeter::default(),
            bar_segment: SCHEDULE
                .iter()
                .position(|s| s.name == WALKING_BAR_SEGMENT)
                .expect("the schedule holds the walking bar's segment"),
            goal_height,
        }
    }

    /// The state of every step of the episode, the first (step 0) included: where it falls in
    /// the schedule, what was commanded and the velocity measured (the row of `tracking.csv`).
    pub fn observe(&mut self, state: &BodyState) -> TrackingRow {
        let [x, y, yaw] = self.window.push(state);
        let step = state.stamp.step;
        let at = Scheduled::at(step, self.dt);
        let command = at.velocity();
        let velocity = self.window.velocity(true);
        let (segment, measured) = match at {
            Scheduled::Segment { index, measured } => (index as i32, measured),
            _ => (-1, false),
        };
        if measured && let Some(v) = velocity {
            let s = &mut self.segments[segment as usize];
            s.steps += 1;
            for (sum, v) in s.velocity.iter_mut().zip(v) {
                *sum += v;
            }
            let c = command.map(f64::from);
            s.error_xy += (c[0] - v[0]).hypot(c[1] - v[1]);
            s.error_yaw += (c[2] - v[2]).abs();
            s.first.get_or_insert([x, y, yaw]);
            s.last = [x, y, yaw];
            if segment as usize == self.bar_segment {
                self.walk.observe(state, self.goal_height, self.dt as f32);
            }
        }
        let v = velocity.unwrap_or_default().map(|v| v as f32);
        TrackingRow {
            episode: state.episode,
            step,
            t_s: step as f64 * self.dt,
            segment,
            measured,
            command_vx: command[0],
            command_vy: command[1],
            command_wz: command[2],
            vx: v[0],
            vy: v[1],
            wz: v[2],
            x_m: x as f32,
            y_m: y as f32,
            yaw_rad: yaw as f32,
        }
    }

    /// The episode's tracking; `fell`: it ended in a fall.
    pub fn finish(&self, episode: u64, fell: bool) -> Tracking {
        let segments: Vec<SegmentTracking> = SCHEDULE
            .iter()
            .zip(&self.segments)
            .map(|(segment, s)| {
                let n = s.steps.max(1) as f64;
                let moved = match s.first {
                    Some(f) => (s.last[0] - f[0]).hypot(s.last[1] - f[1]),
                    None => 0.0,
                };
                SegmentTracking {
                    name: segment.name.to_string(),
                    command_vx: segment.velocity[0],
                    command_vy: segment.velocity[1],
                    command_wz: segment.velocity[2],
                    steps: s.steps,
                    vx: s.velocity[0] / n,
                    vy: s.velocity[1] / n,
                    wz: s.velocity[2] / n,
                    error_vel_xy: s.error_xy / n,
                    error_vel_yaw: s.error_yaw / n,
                    displacement_m: moved,
                }
            })
            .collect();
        let walk = (self.segments[self.bar_segment].steps > 0).then(|| {
            let mut w = self.walk.finish(episode, false);
            // A fall in the segment is a fall of its walk; one later is not.
            w.fell = fell && self.reached() == self.bar_segment + 1;
            w
        });
        summarise(segments, fell, walk)
    }

    /// Segments reached (with a measured step).
    fn reached(&self) -> usize {
        self.segments.iter().filter(|s| s.steps > 0).count()
    }
}

/// The means over the segments reached.
fn summarise(
    segments: Vec<SegmentTracking>,
    fell: bool,
    walk: Option<shared::run_dir::WalkMeasures>,
) -> Tracking {
    let reached: Vec<&SegmentTracking> = segments.iter().filter(|s| s.steps > 0).collect();
    let n = reached.len().max(1) as f64;
    let mean = |f: fn(&SegmentTracking) -> f64| reached.iter().map(|s| f(s)).sum::<f64>() / n;
    Tracking {
        error_vel_xy: mean(|s| s.error_vel_xy),
        error_vel_yaw: mean(|s| s.error_vel_yaw),
        still_m: segments
            .iter()
            .find(|s| s.command_vx == 0.0 && s.command_vy == 0.0 && s.command_wz == 0.0)
            .map_or(0.0, |s| s.displacement_m),
        fell,
        segments_reached: reached.len(),
        segments,
        walk,
    }
}

/// The tracking of several evaluation episodes as one: each segment's step-weighted means
/// (its largest displacement), any fall, the walks at 0.3 m/s combined.
pub fn combine(episodes: &[Tracking]) -> Option<Tracking> {
    let first = episodes.first()?;
    let segments = (0..first.segments.len())
        .map(|i| {
            let all: Vec<&SegmentTracking> = episodes.iter().map(|e| &e.segments[i]).collect();
            let steps: u64 = all.iter().map(|s| s.steps).sum();
            let n = steps.max(1) as f64;
            let weighted = |f: fn(&SegmentTracking) -> f64| {
                all.iter().map(|s| f(s) * s.steps as f64).sum::<f64>() / n
            };
            SegmentTracking {
                steps,
                vx: weighted(|s| s.vx),
                vy: weighted(|s| s.vy),
                wz: weighted(|s| s.wz),
                error_vel_xy: weighted(|s| s.error_vel_xy),
                error_vel_yaw: weighted(|s| s.error_vel_yaw),
                displacement_m: all.iter().map(|s| s.displacement_m).fold(0.0, f64::max),
                ..all[0].clone()
            }
        })
        .collect();
    let walks: Vec<_> = episodes.iter().filter_map(|e| e.walk).collect();
    let mut walk = crate::gait::combine(&walks);
    if let Some(w) = &mut walk {
        w.fell = walks.iter().any(|w| w.fell);
    }
    let fell = episodes.iter().any(|e| e.fell);
    let mut t = summarise(segments, fell, walk);
    t.segments_reached = episodes
        .iter()
        .map(|e| e.segments_reached)
        .min()
        .unwrap_or(0);
    Some(t)
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared::clock::SimTime;
    use shared::velocity::{SEGMENT_S, WALK_IN_S};

    const DT: f64 = 0.02;

    /// A robot that does exactly what the schedule says (an ideal tracker), at the goal height
    /// with alternating feet; or, with `lag`, one that ignores commands and walks forward at
    /// `lag` m/s.
    fn run(lag: Option<f64>, steps: u64) -> (TrackingMeter, Vec<TrackingRow>) {
        let mut meter = TrackingMeter::new(DT, 0.5, 0.11);
        let (mut x, mut y, mut yaw) = (0.0f64, 0.0f64, 0.0f64);
        let mut rows = Vec::new();
        for step in 0..steps {
            let mut s = BodyState::default();
            s.stamp.step = step;
            s.sim_time = SimTime::from_secs(step as f64 * DT);
            s.torso_position = [x as f32, y as f32, 0.11];
            s.torso_rpy = [
                0.0,
                0.0,
                ((yaw + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                    - std::f64::consts::PI) as f32,
            ];
            s.foot_contact = [u8::from(step % 25 < 12); 6];
            rows.push(meter.observe(&s));
            // The velocity acted on in the transition to the next state.
            let c = match lag {
                None => Scheduled::at(step + 1, DT).velocity().map(f64::from),
                Some(v) => [v, 0.0, 0.0],
            };
            x += (yaw.cos() * c[0] - yaw.sin() * c[1]) * DT;
            y += (yaw.sin() * c[0] + yaw.cos() * c[1]) * DT;
            yaw += c[2] * DT;
        }
        (meter, rows)
    }

    #[test]
    fn an_ideal_tracker_has_no_error_and_stands_still() {
        let (meter, rows) = run(None, Scheduled::steps(DT));
        let t = meter.finish(0, false);
        assert_eq!(t.segments_reached, SCHEDULE.len());
        assert!(!t.fell);
        assert!(t.error_vel_xy < 1e-4, "{t:?}");
        assert!(t.error_vel_yaw < 1e-4, "{t:?}");
        assert!(t.still_m < 1e-6, "{}", t.still_m);
        let left = &t.segments[10];
        assert_eq!(left.name, "turn-left-1.0");
        assert!(
            (left.wz - 1.0).abs() < 1e-4,
            "measured through the yaw's wrap: {left:?}"
        );
        let bar = t.walk.unwrap();
        assert!((bar.speed_m_s - 0.3).abs() < 1e-3, "{bar:?}");
        assert_eq!(rows.len() as u64, Scheduled::steps(DT));
        let measured = (SEGMENT_S - shared::velocity::SETTLE_S) / DT;
        assert_eq!(t.segments[0].steps, measured as u64);
        assert!(
            t.shortfalls().iter().all(|m| m.contains("at 0.3 m/s")),
            "{:?}",
            t.shortfalls()
        );
    }

    #[test]
    fn a_walk_that_ignores_its_commands_misses_by_the_difference() {
        let (meter, _) = run(Some(0.2), Scheduled::steps(DT));
        let t = meter.finish(0, false);
        let stand = &t.segments[0];
        assert!((stand.error_vel_xy - 0.2).abs() < 1e-3, "{stand:?}");
        assert!((stand.displacement_m - 0.2 * 4.0).abs() < 0.01, "{stand:?}");
        let fast = &t.segments[4];
        assert!((fast.error_vel_xy - 0.2).abs() < 1e-3, "{fast:?}");
        let turn = &t.segments[11];
        assert!((turn.error_vel_yaw - 1.0).abs() < 1e-3, "{turn:?}");
        let sideways = &t.segments[6];
        assert!(
            (sideways.error_vel_xy - 0.2f64.hypot(0.1)).abs() < 1e-3,
            "{sideways:?}"
        );
        let miss = t.shortfalls().join("; ");
        assert!(
            miss.contains("error_vel_xy") && miss.contains("standing still"),
            "{miss}"
        );
    }

    #[test]
    fn a_fall_leaves_the_later_segments_unreached() {
        let steps = ((WALK_IN_S + 2.5 * SEGMENT_S) / DT) as u64;
        let (meter, _) = run(None, steps);
        let t = meter.finish(0, true);
        assert_eq!(t.segments_reached, 3);
        assert!(t.fell);
        assert_eq!(t.segments[3].steps, 0);
        assert!(t.walk.is_none());
        assert!(t.shortfalls().iter().any(|m| m.starts_with("fell")));
        let both = combine(&[
            t.clone(),
            run(None, Scheduled::steps(DT)).0.finish(1, false),
        ])
        .unwrap();
        assert!(both.fell, "any fall");
        assert_eq!(both.segments_reached, 3);
        assert_eq!(both.segments[0].steps, 2 * t.segments[0].steps);
    }
}
