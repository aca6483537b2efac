//! `walk`: walk along +X, the initial heading; with `[commands]`, at the commanded velocity.

use super::{Task, tilt_degrees, tipped};
use crate::gait::WalkMeter;
use crate::gait::mechanical_power;
use crate::tracking::PeriodWindow;
use shared::messages::BodyState;
use shared::run_config::TaskConfig;
use shared::velocity::{CommandsConfig, Velocity};
use shared::{LEG_COUNT, RunConfig};

/// Walk along +X: the reward of [`walk_reward`] for the body, plus each leg's gait term
/// ([`gait_terms`]); a fall or a tilt past `max_tilt_deg` ends the episode, and an episode
/// is measured as a walk ([`WalkMeter`]).
#[derive(Clone, Debug)]
pub struct Walk {
    config: TaskConfig,
    control_dt: f32,
    /// One servo's stall torque times its no-load speed, W.
    servo_power: f32,
    /// The gait period of the gait terms, s.
    period: f32,
    /// `[commands]`: the body tracks the commanded velocity ([`tracking_reward`]), measured
    /// over the last gait period.
    commands: Option<(CommandsConfig, PeriodWindow)>,
}

impl Walk {
    pub fn new(config: &RunConfig) -> Walk {
        let servo = &config.sim.servo;
        Walk {
            config: config.task.clone(),
            control_dt: config.control_dt() as f32,
            servo_power: servo.stall_torque * servo.no_load_speed,
            period: config.controller.gait_period,
            commands: config.commands.clone().map(|c| {
                let period = f64::from(config.controller.gait_period);
                (c, PeriodWindow::new(config.control_dt(), period))
            }),
        }
    }
}

impl Task for Walk {
    fn reward(
        &mut self,
        previous: &BodyState,
        state: &BodyState,
        phase: &[f32; LEG_COUNT],
        velocity: &Velocity,
    ) -> [f32; LEG_COUNT] {
        let terms = WalkTerms::of(previous, state, self.control_dt, self.servo_power);
        let body = match &mut self.commands {
            Some((commands, window)) => {
                if previous.stamp.step == 0 {
                    window.clear();
                    window.push(previous);
                }
                window.push(state);
                let v = window.velocity(false).unwrap_or_default().map(|v| v as f32);
                tracking_reward(v, &terms, &self.config, velocity, commands)
            }
            None => walk_reward(&terms, &self.config),
        };
        gait_terms(&self.config, self.period, phase, state).map(|g| body + g)
    }

    fn terminated(&self, state: &BodyState) -> bool {
        tipped(self.config.max_tilt_deg, state) || fell(&self.config, state.torso_position[2])
    }

    fn meter(&self) -> Option<WalkMeter> {
        Some(WalkMeter::default())
    }
}

/// Whether a walking torso at `height` has fallen.
fn fell(c: &TaskConfig, height: f32) -> bool {
    c.fall_height > 0.0 && height < c.fall_height * c.goal_height
}

/// What the walk reward is made of, for one transition.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct WalkTerms {
    /// Torso speed along +X (the initial heading) and across it, m/s.
    pub forward: f32,
    pub lateral: f32,
    /// Torso height, m.
    pub height: f32,
    /// Cosine of the torso's tilt from the vertical.
    pub upright: f32,
    /// Σ|τ·ω| of the 18 joints over the power of 18 servos at stall torque and no-load speed.
    pub power: f32,
    /// Torso yaw rate, rad/s, and yaw (away from the initial heading, 0), rad.
    pub yaw_rate: f32,
    pub yaw: f32,
    /// Torso roll and pitch, rad.
    pub roll: f32,
    pub pitch: f32,
}

impl WalkTerms {
    /// The terms of the transition `previous` → `state`; `servo_power` is one servo's stall
    /// torque times its no-load speed, W.
    pub fn of(previous: &BodyState, state: &BodyState, control_dt: f32, servo_power: f32) -> Self {
        let dt = control_dt.max(1e-6);
        let power = mechanical_power(state);
        WalkTerms {
            forward: (state.torso_position[0] - previous.torso_position[0]) / dt,
            lateral: (state.torso_position[1] - previous.torso_position[1]) / dt,
            height: state.torso_position[2],
            upright: tilt_degrees(state).to_radians().cos(),
            power: power / (state.joint_torque.len() as f32 * servo_power).max(1e-6),
            yaw_rate: state.torso_angular_velocity[2],
            yaw: state.torso_rpy[2],
            roll: state.torso_rpy[0],
            pitch: state.torso_rpy[1],
        }
    }
}

/// The speed term of the walk reward, for a forward speed `v` and the reference speed `v_ref`:
/// `v / v_ref`, or (`band`) 1 in [v_ref, 2 v_ref], falling linearly outside it.
pub fn speed_term(v: f32, v_ref: f32, band: bool) -> f32 {
    let x = v / v_ref;
    if !band || x < 1.0 {
        x
    } else if x <= 2.0 {
        1.0
    } else {
        3.0 - x
    }
}

/// Walk reward: the speed term ([`speed_term`]), less `lateral_weight` times the sideways
/// speed (in units of `reference_speed`), `yaw_weight` times the yaw rate, `heading_weight`
/// times the yaw away from the initial heading, `tilt_weight`
/// times roll² + pitch² and `energy_weight` times the power fraction, plus `height_weight`
/// times the height over the goal (at most 1) and `upright_weight` times the uprightness;
/// clipped at 0 (`clip_reward`); a fall (below `fall_height` of the goal) costs
/// `fall_penalty` more.
pub fn walk_reward(t: &WalkTerms, c: &TaskConfig) -> f32 {
    let going = speed_term(t.forward, c.reference_speed, c.speed_band)
        - c.lateral_weight * t.lateral.abs() / c.reference_speed
        - c.yaw_weight * t.yaw_rate.abs()
        - c.heading_weight * t.yaw.abs();
    with_body_terms(going, t, c)
}

/// The walk reward under velocity commands (`[commands]`): the torso's velocity `v` in its
/// heading frame (over the last gait period: `PeriodWindow`) against the commanded one, `kernel(‖(vx, vy) − (cx, cy)‖, tracking_sigma)` plus
/// `yaw_weight · kernel(|ω − cω|, yaw_sigma)` (`commands.tracking_kernel`: linear or exp), in
/// place of [`walk_reward`]'s speed, sideways,
/// yaw and heading terms; its body terms and fall as there.
pub fn tracking_reward(
    [vx, vy, wz]: [f32; 3],
    t: &WalkTerms,
    c: &TaskConfig,
    cmd: &Velocity,
    k: &CommandsConfig,
) -> f32 {
    let speed_error = (vx - cmd[0]).hypot(vy - cmd[1]);
    let yaw_error = (wz - cmd[2]).abs();
    let kernel = k.tracking_kernel;
    let tracking =
        kernel.of(speed_error, k.tracking_sigma) + k.yaw_weight * kernel.of(yaw_error, k.yaw_sigma);
    with_body_terms(tracking, t, c)
}

/// `r` less `tilt_weight` times roll² + pitch² and `energy_weight` times the power fraction,
/// plus `height_weight` times the height over the goal (at most 1) and `upright_weight` times
/// the uprightness; clipped at 0 (`clip_reward`); a fall costs `fall_penalty` more.
fn with_body_terms(r: f32, t: &WalkTerms, c: &TaskConfig) -> f32 {
    let fallen = fell(c, t.height);
    let r = r - c.tilt_weight * (t.roll * t.roll + t.pitch * t.pitch)
        + c.height_weight * (t.height / c.goal_height).clamp(0.0, 1.0)
        + c.upright_weight * t.upright
        - c.energy_weight * t.power;
    let r = if c.clip_reward { r.max(0.0) } else { r };
    r - if fallen { c.fall_penalty } else { 0.0 }
}

/// The walk's per-leg gait terms in `state`: `gait_weight` for each leg whose foot is off the
/// ground in the first `swing_share` of its cycle (`period` s, the leg `phase` cycles ahead)
/// or on the ground in the rest; 0 for the others.
pub fn gait_terms(
    config: &TaskConfig,
    period: f32,
    phase: &[f32; LEG_COUNT],
    state: &BodyState,
) -> [f32; LEG_COUNT] {
    if config.gait_weight == 0.0 {
        return [0.0; LEG_COUNT];
    }
    let t = state.sim_time.secs() as f32 / period;
    std::array::from_fn(|leg| {
        let swing = (t + phase[leg]).rem_euclid(1.0) < config.swing_share;
        let lifted = state.foot_contact[leg] == 0;
        if swing == lifted {
            config.gait_weight
        } else {
            0.0
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared::clock::SimTime;
    use shared::run_config::TaskKind;

    /// The walk of `config` at 50 Hz, with AX-12A servos and a 1 s gait period.
    fn task(config: &TaskConfig) -> Walk {
        Walk {
            config: config.clone(),
            control_dt: 0.02,
            servo_power: 1.5 * 6.2,
            period: 1.0,
            commands: None,
        }
    }

    /// A walk task rewarding the tracking terms only: no body terms, no fall, no clipping.
    fn tracking_only() -> TaskConfig {
        TaskConfig {
            height_weight: 0.0,
            upright_weight: 0.0,
            tilt_weight: 0.0,
            energy_weight: 0.0,
            fall_height: 0.0,
            clip_reward: false,
            ..TaskConfig::default()
        }
    }

    /// The terms' velocity in the torso's heading frame.
    fn heading(t: &WalkTerms) -> [f32; 3] {
        let (sin, cos) = t.yaw.sin_cos();
        [
            cos * t.forward + sin * t.lateral,
            -sin * t.forward + cos * t.lateral,
            t.yaw_rate,
        ]
    }

    /// The linear kernel (the default): 1 − error / sigma, 0 beyond sigma.
    #[test]
    fn the_linear_tracking_reward_falls_evenly_to_zero_at_sigma() {
        let c = tracking_only();
        let t = WalkTerms::default();
        let linear = CommandsConfig::default();
        let r = |v: [f32; 3], cmd: &Velocity| tracking_reward(v, &t, &c, cmd, &linear);
        let slow = r([0.1, 0.0, 0.0], &[0.25, 0.0, 0.0]);
        assert!(
            (slow - (0.5 + 0.5)).abs() < 1e-6,
            "0.15 m/s short of 0.25: {slow}"
        );
        let sideways = r([0.0, 0.4, 0.0], &[0.0; 3]);
        assert!((sideways - 0.5).abs() < 1e-6, "beyond sigma: {sideways}");
        let spinning = r([0.0, 0.0, 0.5], &[0.0, 0.0, 1.0]);
        assert!((spinning - (1.0 + 0.25)).abs() < 1e-6, "{spinning}");
    }

    /// The commanded walk is rewarded on the torso's velocity over a gait period: a walk at
    /// the commanded mean speed that sways within its cycle gets full marks once a period has
    /// passed, where its instantaneous velocity misses by the sway.
    #[test]
    fn the_tracking_reward_looks_past_the_sway_within_a_gait_cycle() {
        let c = TaskConfig {
            gait_weight: 0.0,
            ..tracking_only()
        };
        let k = CommandsConfig::default();
        let mut walk = Walk {
            commands: Some((k.clone(), PeriodWindow::new(0.02, 0.5))),
            ..task(&c)
        };
        let at = |step: u64| {
            let t = step as f32 * 0.02;
            let mut s = BodyState::default();
            s.stamp.step = step;
            // 0.2 m/s forward, swaying ±2 cm sideways and ±0.1 rad in yaw with the 0.5 s cycle.
            let phase = std::f32::consts::TAU * t / 0.5;
            s.torso_position = [0.2 * t, 0.02 * phase.sin(), 0.1];
            s.torso_rpy = [0.0, 0.0, 0.1 * phase.sin()];
            s
        };
        let mut rewards = Vec::new();
        for step in 1..=100 {
            rewards.push(walk.reward(&at(step - 1), &at(step), &[0.0; 6], &[0.2, 0.0, 0.0])[0]);
        }
        let settled = &rewards[25..];
        assert!(
            settled.iter().all(|r| (r - 1.5).abs() < 0.02),
            "full marks over whole cycles: {settled:?}"
        );
        assert!(
            rewards[5] < 1.4,
            "less within the first cycle: {}",
            rewards[5]
        );
    }

    /// Under `[commands]` the reward is how closely the torso's velocity in its heading frame
    /// tracks the command: full marks for the commanded velocity, whatever the heading, and
    /// less the farther off.
    #[test]
    fn the_tracking_reward_of_known_motions() {
        let c = tracking_only();
        let k = CommandsConfig {
            tracking_kernel: shared::velocity::TrackingKernel::Exp,
            tracking_sigma: 0.1,
            yaw_sigma: 0.5,
            ..CommandsConfig::default()
        };
        let moving = |forward, lateral, yaw, yaw_rate| WalkTerms {
            forward,
            lateral,
            yaw,
            yaw_rate,
            height: 0.1,
            ..WalkTerms::default()
        };
        let r = |t: &WalkTerms, cmd: &Velocity| tracking_reward(heading(t), t, &c, cmd, &k);
        // Forward at 0.2 m/s as commanded: 1 + yaw_weight.
        assert!((r(&moving(0.2, 0.0, 0.0, 0.0), &[0.2, 0.0, 0.0]) - 1.5).abs() < 1e-6);
        // Heading +90°, moving along +Y of the world: forward in its own frame.
        let turned = moving(0.0, 0.2, std::f32::consts::FRAC_PI_2, 0.0);
        assert!((r(&turned, &[0.2, 0.0, 0.0]) - 1.5).abs() < 1e-5);
        // Standing still under a 0.2 m/s command: exp(−(0.2 / 0.1)²) for the speed.
        let still = r(&moving(0.0, 0.0, 0.0, 0.0), &[0.2, 0.0, 0.0]);
        assert!((still - ((-4.0f32).exp() + 0.5)).abs() < 1e-6, "{still}");
        // A turn at 0.5 rad/s against a command of 0: exp(−1) of the yaw term.
        let spun = r(&moving(0.0, 0.0, 0.0, 0.5), &[0.0; 3]);
        assert!(
            (spun - (1.0 + 0.5 * (-1.0f32).exp())).abs() < 1e-6,
            "{spun}"
        );
        // And a task without `[commands]` keeps the walk along +X.
        let t = moving(0.2, 0.0, 0.0, 0.0);
        assert_eq!(
            task(&c).reward(
                &BodyState::default(),
                &BodyState::default(),
                &[0.0; 6],
                &[0.2, 0.0, 0.0]
            ),
            task(&c).reward(
                &BodyState::default(),
                &BodyState::default(),
                &[0.0; 6],
                &[0.0; 3]
            )
        );
        assert_eq!(
            walk_reward(&t, &c),
            speed_term(0.2, c.reference_speed, c.speed_band)
        );
    }

    /// The body reward (every leg's, without a gait term) of `previous` → `state`.
    fn reward(config: &TaskConfig, previous: &BodyState, state: &BodyState) -> f32 {
        let r = task(config).reward(previous, state, &[0.0; LEG_COUNT], &[0.0; 3]);
        assert!(r.iter().all(|&x| x == r[0]));
        r[0]
    }

    fn terminated(config: &TaskConfig, state: &BodyState) -> bool {
        task(config).terminated(state)
    }

    fn walk() -> TaskConfig {
        TaskConfig {
            kind: TaskKind::Walk,
            ..TaskConfig::default()
        }
    }

    /// A torso at `height` that moved `dx`, `dy` in one 20 ms step, rotated by `quat`, with
    /// every joint at `torque` N·m turning at `speed` rad/s.
    fn moved(dx: f32, dy: f32, height: f32, quat: [f32; 4], (torque, speed): (f32, f32)) -> f32 {
        let previous = BodyState {
            torso_position: [1.0, 2.0, height],
            ..BodyState::default()
        };
        let state = BodyState {
            torso_position: [1.0 + dx, 2.0 + dy, height],
            torso_quaternion: quat,
            joint_torque: [torque; 18],
            joint_velocity: [speed; 18],
            ..BodyState::default()
        };
        reward(&walk(), &previous, &state)
    }

    const UP: [f32; 4] = [0.0, 0.0, 0.0, 1.0];

    #[test]
    fn walk_reward_of_constructed_states() {
        let c = walk();
        // Standing still, upright at the goal height, no power: the height and upright terms.
        let still = moved(0.0, 0.0, 0.11, UP, (0.0, 0.0));
        assert!(
            (still - (c.height_weight + c.upright_weight)).abs() < 1e-5,
            "{still}"
        );
        // Forward at the reference speed (2 mm in 20 ms): one more.
        let forward = moved(0.002, 0.0, 0.11, UP, (0.0, 0.0));
        assert!((forward - still - 1.0).abs() < 1e-4, "{forward}");
        // Backward: one less; sideways: the lateral penalty.
        let backward = moved(-0.002, 0.0, 0.11, UP, (0.0, 0.0));
        assert!((still - backward - 1.0).abs() < 1e-4, "{backward}");
        let sideways = moved(0.0, 0.002, 0.11, UP, (0.0, 0.0));
        assert!(
            (still - sideways - c.lateral_weight).abs() < 1e-4,
            "{sideways}"
        );
        // Power: every servo at stall torque and no-load speed costs the whole energy weight.
        let working = moved(0.0, 0.0, 0.11, UP, (1.5, 6.2));
        assert!(
            (still - working - c.energy_weight).abs() < 1e-4,
            "{working}"
        );
        // Tilted 60° about X: half the upright term.
        let (s, co) = (30f32.to_radians().sin(), 30f32.to_radians().cos());
        let tilted = moved(0.0, 0.0, 0.11, [s, 0.0, 0.0, co], (0.0, 0.0));
        assert!(
            (still - tilted - 0.5 * c.upright_weight).abs() < 1e-4,
            "{tilted}"
        );
        // Fallen: torso below half the goal height: the fall penalty, and the episode ends.
        let fallen = moved(0.0, 0.0, 0.04, UP, (0.0, 0.0));
        let expected = c.height_weight * 0.04 / 0.11 + c.upright_weight - c.fall_penalty;
        assert!((fallen - expected).abs() < 1e-4, "{fallen}");
        let lying = BodyState {
            torso_position: [0.0, 0.0, 0.04],
            torso_quaternion: UP,
            ..BodyState::default()
        };
        assert!(terminated(&c, &lying));
    }

    /// The band reward of walk-learn's kind: v = 0.25 m/s, yaw 0.1, tilt 10, clipped,
    /// 30° tilt and a torso below 60 % of the goal end the episode.
    fn band() -> TaskConfig {
        TaskConfig {
            kind: TaskKind::Walk,
            reference_speed: 0.25,
            speed_band: true,
            yaw_weight: 0.1,
            tilt_weight: 10.0,
            clip_reward: true,
            height_weight: 0.0,
            upright_weight: 0.0,
            energy_weight: 0.0,
            lateral_weight: 0.5,
            fall_height: 0.6,
            fall_penalty: 0.0,
            max_tilt_deg: 30.0,
            ..TaskConfig::default()
        }
    }

    /// The band reward of a torso moving at (`vx`, `vy`) m/s at `height`, with `roll` and
    /// `pitch` (rad) and yaw rate `yaw` (rad/s), and whether that state ends the episode.
    fn banded(vx: f32, vy: f32, height: f32, (roll, pitch): (f32, f32), yaw: f32) -> (f32, bool) {
        let dt = 0.02;
        let previous = BodyState {
            torso_position: [0.5, -0.2, height],
            ..BodyState::default()
        };
        // The quaternion of roll about X then pitch about Y (small angles compose exactly
        // enough for the tilt test: only one of them is non-zero in each case).
        let (sr, cr) = (0.5 * roll).sin_cos();
        let (sp, cp) = (0.5 * pitch).sin_cos();
        let state = BodyState {
            torso_position: [0.5 + vx * dt, -0.2 + vy * dt, height],
            torso_quaternion: [sr * cp, cr * sp, -sr * sp, cr * cp],
            torso_rpy: [roll, pitch, 0.0],
            torso_angular_velocity: [0.0, 0.0, yaw],
            ..BodyState::default()
        };
        let c = band();
        (reward(&c, &previous, &state), terminated(&c, &state))
    }

    #[test]
    fn band_walk_reward_and_termination_of_constructed_states() {
        let up = (0.0, 0.0);
        let close = |a: f32, b: f32| (a - b).abs() < 1e-3;
        // Still: nothing, and the episode goes on.
        assert_eq!(banded(0.0, 0.0, 0.11, up, 0.0), (0.0, false));
        // Forward below the band: the fraction of v; in the band: 1 throughout.
        assert!(close(banded(0.125, 0.0, 0.11, up, 0.0).0, 0.5));
        for v in [0.25, 0.4, 0.5] {
            assert!(close(banded(v, 0.0, 0.11, up, 0.0).0, 1.0), "{v} m/s");
        }
        // Too fast: falls off linearly, 0 at 3v and clipped beyond.
        assert!(close(banded(0.625, 0.0, 0.11, up, 0.0).0, 0.5));
        assert_eq!(banded(1.0, 0.0, 0.11, up, 0.0).0, 0.0);
        // Backward: clipped at 0, never negative.
        assert_eq!(banded(-0.3, 0.0, 0.11, up, 0.0).0, 0.0);
        // Sideways while in the band: 0.5 per v of sideways speed.
        assert!(close(banded(0.3, 0.125, 0.11, up, 0.0).0, 0.75));
        // Yawing at 2 rad/s: 0.2 less.
        assert!(close(banded(0.3, 0.0, 0.11, up, 2.0).0, 0.8));
        assert!(close(banded(0.3, 0.0, 0.11, up, -2.0).0, 0.8));
        // Off the initial heading by 0.2 rad: 0.5 × 0.2 less with a heading weight of 0.5.
        let c = TaskConfig {
            heading_weight: 0.5,
            ..band()
        };
        let turned = WalkTerms {
            forward: 0.3,
            height: 0.11,
            upright: 1.0,
            yaw: -0.2,
            ..WalkTerms::default()
        };
        assert!(close(walk_reward(&turned, &c), 0.9));
        // Tilted 10° in pitch: 10·(0.1745)² ≈ 0.305 less, going on; 35° in roll ends it.
        let (r, end) = banded(0.3, 0.0, 0.11, (0.0, 10f32.to_radians()), 0.0);
        assert!(
            close(r, 1.0 - 10.0 * 10f32.to_radians().powi(2)) && !end,
            "{r}"
        );
        let (r, end) = banded(0.3, 0.0, 0.11, (35f32.to_radians(), 0.0), 0.0);
        assert!(end && r == 0.0, "{r} {end}");
        // Trunk on the ground (below 60 % of the goal height): terminal.
        assert!(banded(0.3, 0.0, 0.05, up, 0.0).1);
        assert!(!banded(0.3, 0.0, 0.07, up, 0.0).1);
    }

    #[test]
    fn each_leg_earns_the_gait_term_when_its_foot_follows_its_phase() {
        let c = TaskConfig {
            gait_weight: 0.2,
            ..band()
        };
        let phase = shared::policy::phase_offsets();
        // 0.1 s into a 0.5 s cycle: the first tripod (offset 0) swings, the second stands.
        let mut state = BodyState {
            sim_time: SimTime::from_secs(0.1),
            foot_contact: [0, 1, 0, 1, 0, 1], // L1, L3, R2 lifted (L2, R1, R3 down)
            ..BodyState::default()
        };
        assert_eq!(gait_terms(&c, 0.5, &phase, &state), [0.2; LEG_COUNT]);
        // Every foot down: only the standing tripod earns it.
        state.foot_contact = [1; LEG_COUNT];
        assert_eq!(
            gait_terms(&c, 0.5, &phase, &state),
            [0.0, 0.2, 0.0, 0.2, 0.0, 0.2]
        );
        // Half a cycle later the roles swap.
        state.sim_time = SimTime::from_secs(0.35);
        assert_eq!(
            gait_terms(&c, 0.5, &phase, &state),
            [0.2, 0.0, 0.2, 0.0, 0.2, 0.0]
        );
        assert_eq!(
            gait_terms(&band(), 0.5, &phase, &state),
            [0.0; LEG_COUNT],
            "no gait term at a gait weight of 0"
        );
    }
}
