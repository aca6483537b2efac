//! What an episode of walking achieved, measured from its body states alone (no I/O): the
//! evaluation of a walk (`--eval` of a walk run), and a row of `walk.csv` per episode.
//!
//! - distance and speed along the initial heading (the torso's yaw at the first state), and
//!   the lateral drift across it, as a fraction of the distance;
//! - the share of steps with the torso at or above [`HEIGHT_OK`] of the goal height;
//! - the largest |roll| and |pitch|, and whether the episode ended in a fall;
//! - each foot's swing fraction: the share of steps it is off the ground;
//! - the servos' mechanical energy Σ|τ·ω|·dt and the cost of transport,
//!   energy / (weight × distance).

use shared::messages::BodyState;
pub use shared::run_dir::WalkMeasures;
use shared::{LEG_COUNT, ROBOT_MASS_KG};

/// The torso counts as up at or above this fraction of the goal height.
pub const HEIGHT_OK: f32 = shared::run_dir::HEIGHT_OK;
const GRAVITY: f64 = 9.81;

/// Accumulates [`WalkMeasures`] over an episode's states.
#[derive(Clone, Debug, Default)]
pub struct WalkMeter {
    start: Option<([f32; 3], f32)>,
    last: [f32; 3],
    steps: u64,
    seconds: f64,
    height_ok: u64,
    max_roll: f32,
    max_pitch: f32,
    swing: [u64; LEG_COUNT],
    energy: f64,
}

impl WalkMeter {
    /// The state of every step of the episode, the first (step 0) included; `dt` is the
    /// control step, s.
    pub fn observe(&mut self, state: &BodyState, goal_height: f32, dt: f32) {
        let position = state.torso_position;
        self.last = position;
        if self.start.is_none() {
            self.start = Some((position, state.torso_rpy[2]));
            return;
        }
        self.steps += 1;
        self.seconds += f64::from(dt);
        if position[2] >= HEIGHT_OK * goal_height {
            self.height_ok += 1;
        }
        self.max_roll = self.max_roll.max(state.torso_rpy[0].abs());
        self.max_pitch = self.max_pitch.max(state.torso_rpy[1].abs());
        for (s, &c) in self.swing.iter_mut().zip(&state.foot_contact) {
            *s += u64::from(c == 0);
        }
        self.energy += f64::from(mechanical_power(state) * dt);
    }

    /// The episode's measures; `fell`: it ended in a terminal state.
    pub fn finish(&self, episode: u64, fell: bool) -> WalkMeasures {
        let (start, yaw) = self.start.unwrap_or_default();
        let (dx, dy) = (
            f64::from(self.last[0] - start[0]),
            f64::from(self.last[1] - start[1]),
        );
        let (s, c) = f64::from(yaw).sin_cos();
        let distance = dx * c + dy * s;
        let lateral = -dx * s + dy * c;
        let steps = self.steps.max(1) as f64;
        let swing = self.swing.map(|n| n as f64 / steps);
        let mut m = WalkMeasures {
            episode,
            steps: self.steps,
            seconds: self.seconds,
            distance_m: distance,
            speed_m_s: distance / self.seconds.max(1e-9),
            lateral_m: lateral,
            lateral_drift_fraction: lateral.abs() / distance.abs().max(1e-9),
            height_ok_fraction: self.height_ok as f64 / steps,
            max_roll_deg: f64::from(self.max_roll.to_degrees()),
            max_pitch_deg: f64::from(self.max_pitch.to_degrees()),
            fell,
            energy_j: self.energy,
            cost_of_transport: self.energy
                / (f64::from(ROBOT_MASS_KG) * GRAVITY * distance.abs().max(1e-9)),
            ..WalkMeasures::default()
        };
        m.set_swing_fraction(swing);
        m
    }
}

/// The measures of several episodes as one: sums where they add up (steps, time, distance,
/// energy), step-weighted means of the fractions, the extremes of the angles, any fall.
pub fn combine(episodes: &[WalkMeasures]) -> Option<WalkMeasures> {
    let first = episodes.first()?;
    let steps: u64 = episodes.iter().map(|m| m.steps).sum();
    let weight = |f: fn(&WalkMeasures) -> f64| {
        episodes.iter().map(|m| f(m) * m.steps as f64).sum::<f64>() / steps.max(1) as f64
    };
    let sum = |f: fn(&WalkMeasures) -> f64| episodes.iter().map(f).sum::<f64>();
    let max = |f: fn(&WalkMeasures) -> f64| episodes.iter().map(f).fold(0.0, f64::max);
    let (distance, seconds, energy) = (
        sum(|m| m.distance_m),
        sum(|m| m.seconds),
        sum(|m| m.energy_j),
    );
    let lateral = sum(|m| m.lateral_m.abs());
    let swing: [f64; LEG_COUNT] = std::array::from_fn(|leg| {
        episodes
            .iter()
            .map(|m| m.swing_fraction()[leg] * m.steps as f64)
            .sum::<f64>()
            / steps.max(1) as f64
    });
    let mut m = WalkMeasures {
        episode: first.episode,
        steps,
        seconds,
        distance_m: distance,
        speed_m_s: distance / seconds.max(1e-9),
        lateral_m: lateral,
        lateral_drift_fraction: lateral / distance.abs().max(1e-9),
        height_ok_fraction: weight(|m| m.height_ok_fraction),
        max_roll_deg: max(|m| m.max_roll_deg),
        max_pitch_deg: max(|m| m.max_pitch_deg),
        fell: episodes.iter().any(|m| m.fell),
        wall_s: max(|m| m.wall_s),
        energy_j: energy,
        cost_of_transport: energy / (f64::from(ROBOT_MASS_KG) * GRAVITY * distance.abs().max(1e-9)),
        ..WalkMeasures::default()
    };
    m.set_swing_fraction(swing);
    Some(m)
}

/// The servos' mechanical power Σ|τ·ω| over the 18 joints, W.
pub fn mechanical_power(state: &BodyState) -> f32 {
    state
        .joint_torque
        .iter()
        .zip(&state.joint_velocity)
        .map(|(t, w)| (t * w).abs())
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A state at (`x`, `y`, `z`) with yaw `yaw`, feet down where `contact` says.
    fn at(x: f32, y: f32, z: f32, yaw: f32, contact: [u8; LEG_COUNT]) -> BodyState {
        BodyState {
            torso_position: [x, y, z],
            torso_rpy: [0.0, 0.0, yaw],
            foot_contact: contact,
            ..BodyState::default()
        }
    }

    #[test]
    fn distance_is_along_the_initial_heading_and_drift_across_it() {
        // Heading 90° (+Y): 1 m along +Y and 0.1 m towards −X in 100 steps of 20 ms.
        let yaw = std::f32::consts::FRAC_PI_2;
        let mut m = WalkMeter::default();
        m.observe(&at(2.0, 3.0, 0.11, yaw, [1; 6]), 0.11, 0.02);
        for k in 1..=100 {
            let f = k as f32 / 100.0;
            // Legs L1, R2, L3 in the air every other step.
            let c = if k % 2 == 0 {
                [0, 1, 0, 1, 0, 1]
            } else {
                [1; 6]
            };
            let z = if k <= 10 { 0.05 } else { 0.11 };
            m.observe(&at(2.0 - 0.1 * f, 3.0 + f, z, yaw, c), 0.11, 0.02);
        }
        let w = m.finish(4, false);
        assert_eq!((w.episode, w.steps), (4, 100));
        assert!((w.seconds - 2.0).abs() < 1e-6);
        assert!((w.distance_m - 1.0).abs() < 1e-5, "{}", w.distance_m);
        assert!((w.speed_m_s - 0.5).abs() < 1e-5);
        assert!((w.lateral_m - 0.1).abs() < 1e-5, "{}", w.lateral_m);
        assert!((w.lateral_drift_fraction - 0.1).abs() < 1e-4);
        assert!((w.height_ok_fraction - 0.9).abs() < 1e-9);
        assert_eq!(w.swing_fraction(), [0.5, 0.0, 0.5, 0.0, 0.5, 0.0]);
        assert_eq!((w.swing_fraction_min, w.swing_fraction_max), (0.0, 0.5));
        let both = combine(&[w, w]).unwrap();
        assert_eq!(both.steps, 200);
        assert!(
            (both.speed_m_s - 0.5).abs() < 1e-5 && (both.lateral_drift_fraction - 0.1).abs() < 1e-4
        );
    }

    #[test]
    fn energy_and_cost_of_transport() {
        let mut m = WalkMeter::default();
        m.observe(&at(0.0, 0.0, 0.11, 0.0, [1; 6]), 0.11, 0.02);
        let mut s = at(0.5, 0.0, 0.11, 0.0, [1; 6]);
        s.joint_torque = [0.5; 18];
        s.joint_velocity = [-2.0; 18];
        s.torso_rpy[0] = -0.2;
        m.observe(&s, 0.11, 0.02);
        let w = m.finish(0, true);
        // 18 joints × 1 W × 20 ms.
        assert!((w.energy_j - 0.36).abs() < 1e-6);
        let cot = 0.36 / (f64::from(ROBOT_MASS_KG) * 9.81 * 0.5);
        assert!((w.cost_of_transport - cot).abs() < 1e-6);
        assert!((w.max_roll_deg - 0.2f64.to_degrees()).abs() < 1e-4 && w.fell);
    }
}
