//! `sim-server bench`: the cost of one physics step of the robot, in two scenarios that
//! bracket what training sees.

use crate::{RobotModel, Simulation, pose};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use shared::{Actuation, InitialPose, NUM_JOINTS, SimConfig};
use std::time::Instant;

/// What a benchmark run measures.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Scenario {
    /// Standing, every joint held at the standing pose by the servo's PD loop at the physics rate.
    StandingPd,
    /// From standing, uniform random torques up to the stall torque, new ones every control period.
    RandomTorque,
}

impl Scenario {
    pub const ALL: [Scenario; 2] = [Scenario::StandingPd, Scenario::RandomTorque];
}

/// The figures of one scenario.
#[derive(Clone, Debug, Serialize)]
pub struct ScenarioResult {
    pub scenario: Scenario,
    /// Median over repetitions of the mean time per physics step, µs.
    pub us_per_step_median: f64,
    /// The same per millisecond of simulated time (a 2 ms step counts for two): what compares
    /// across time steps, and with another engine at 1 ms.
    pub us_per_sim_ms: f64,
    /// Heap allocations per physics step in the last repetition (`None` where they are not
    /// counted: outside the `sim-server` binary).
    pub allocations_per_step: Option<f64>,
    pub us_per_step_min: f64,
    pub us_per_step_max: f64,
    /// Physics steps per second at the median.
    pub steps_per_second: f64,
    /// Torso height at the end of the last repetition, m (a sanity check: standing stays up).
    pub final_torso_height: f32,
}

/// A whole benchmark report.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub dt: f64,
    pub solver_iterations: usize,
    pub pgs_iterations: usize,
    pub stabilization_iterations: usize,
    pub contact: shared::Contact,
    pub steps_per_repetition: usize,
    pub repetitions: usize,
    pub results: Vec<ScenarioResult>,
    /// How faithful the physics is at the joint (see `fidelity`).
    pub fidelity: crate::fidelity::Fidelity,
}

/// Runs every scenario `repetitions` times for `steps` physics steps each.
pub fn run(
    config: &SimConfig,
    model: &RobotModel,
    steps: usize,
    repetitions: usize,
    seed: u64,
) -> Report {
    let results = Scenario::ALL
        .into_iter()
        .map(|scenario| run_scenario(config, model, scenario, steps, repetitions, seed))
        .collect();
    Report {
        dt: config.dt,
        solver_iterations: config.solver_iterations,
        pgs_iterations: config.pgs_iterations,
        stabilization_iterations: config.stabilization_iterations,
        contact: config.contact,
        steps_per_repetition: steps,
        repetitions,
        results,
        fidelity: crate::fidelity::measure(config, model),
    }
}

fn run_scenario(
    config: &SimConfig,
    model: &RobotModel,
    scenario: Scenario,
    steps: usize,
    repetitions: usize,
    seed: u64,
) -> ScenarioResult {
    let mut config = config.clone();
    config.actuation = match scenario {
        Scenario::StandingPd => Actuation::Position,
        Scenario::RandomTorque => Actuation::Torque,
    };
    let stall = config.servo.stall_torque;
    let substeps = config.substeps();
    let dt = config.dt;
    let mut sim = Simulation::new(config, model.clone());
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut times = Vec::with_capacity(repetitions);
    let standing = pose::joint_angles(InitialPose::Standing);
    let mut allocations = None;
    for _ in 0..repetitions {
        let before = crate::alloc_count::allocations();
        sim.reset(InitialPose::Standing, 0.0, seed);
        if scenario == Scenario::StandingPd {
            sim.set_commands(&standing);
        }
        let mut commands = [0.0f32; NUM_JOINTS];
        let start = Instant::now();
        for k in 0..steps {
            if scenario == Scenario::RandomTorque && k % substeps == 0 {
                for c in &mut commands {
                    *c = rng.random_range(-stall..=stall);
                }
                sim.set_commands(&commands);
            }
            sim.step();
        }
        times.push(start.elapsed().as_secs_f64() * 1e6 / steps as f64);
        // The counter's own probe allocation is one of them.
        allocations = before
            .zip(crate::alloc_count::allocations())
            .map(|(b, a)| a.saturating_sub(b + 1) as f64 / steps as f64);
    }
    times.sort_by(f64::total_cmp);
    let median = times[times.len() / 2];
    ScenarioResult {
        scenario,
        us_per_step_median: median,
        us_per_sim_ms: median / (dt * 1e3),
        allocations_per_step: allocations,
        us_per_step_min: times[0],
        us_per_step_max: times[times.len() - 1],
        steps_per_second: 1e6 / median,
        final_torso_height: sim.sensors().torso_position[2],
    }
}

impl Report {
    /// The report as a text table.
    pub fn table(&self) -> String {
        let mut out = format!(
            "physics step, dt {} ms, {} solver substeps × {} PGS passes, {} stabilization passes, contacts {:?}, {} steps × {} repetitions\n",
            self.dt * 1e3,
            self.solver_iterations,
            self.pgs_iterations,
            self.stabilization_iterations,
            self.contact,
            self.steps_per_repetition,
            self.repetitions
        );
        out.push_str(
            "scenario        µs/step (median)   min      max      steps/s   final torso z (m)  allocs/step\n",
        );
        for r in &self.results {
            let name = match r.scenario {
                Scenario::StandingPd => "standing-pd",
                Scenario::RandomTorque => "random-torque",
            };
            out.push_str(&format!(
                "{name:<15} {:>10.2}       {:>7.2}  {:>7.2}  {:>8.0}   {:<17.3}  {}\n",
                r.us_per_step_median,
                r.us_per_step_min,
                r.us_per_step_max,
                r.steps_per_second,
                r.final_torso_height,
                r.allocations_per_step
                    .map_or("-".into(), |a| format!("{a:.2}"))
            ));
        }
        let f = &self.fidelity;
        out.push_str(&format!(
            "fidelity: velocity chatter {:.3} rad/s peak to peak at {:.2} rad/s (peak {:.0} % of no-load speed), \
             armature transient error {:.1} % (tibia, femur {:.2}, {:.2} rad/s; predicted {:.2}, {:.2}), \
             foot penetration {:.3} mm, torso penetration {:.3} mm\n",
            f.velocity_chatter_rad_s,
            f.velocity_plateau_rad_s,
            f.velocity_peak_over_no_load * 100.0,
            f.armature_transient_error * 100.0,
            f.armature_transient_simulated[0],
            f.armature_transient_simulated[1],
            f.armature_transient_predicted[0],
            f.armature_transient_predicted[1],
            f.foot_penetration_mm,
            f.torso_penetration_mm,
        ));
        out
    }
}

/// A setting of the physics whose cost `sim-server bench --levers` measures against the
/// default's, with what it does to the fidelity targets.
pub struct Lever {
    pub name: &'static str,
    pub apply: fn(&mut SimConfig),
}

/// The levers of the step's cost that a setting can move: the time step, the solver's substeps
/// and passes, the stabilization pass, and which links touch the ground. (CCD is off in every
/// setting: a foot would need > 10 m/s to pass through the ground in a step.)
pub const LEVERS: &[Lever] = &[
    Lever {
        name: "default: 1 ms, 2 substeps x 3 PGS",
        apply: |_| {},
    },
    Lever {
        name: "1 ms, 2 x 2 PGS",
        apply: |c| c.pgs_iterations = 2,
    },
    Lever {
        name: "1 ms, 1 x 3 PGS",
        apply: |c| c.solver_iterations = 1,
    },
    Lever {
        name: "1 ms, 1 x 4 PGS",
        apply: |c| (c.solver_iterations, c.pgs_iterations) = (1, 4),
    },
    Lever {
        name: "1 ms, 1 x 6 PGS",
        apply: |c| (c.solver_iterations, c.pgs_iterations) = (1, 6),
    },
    Lever {
        name: "2 ms, 2 x 3 PGS (1 ms substeps)",
        apply: |c| c.dt = 2e-3,
    },
    Lever {
        name: "2 ms, 4 x 3 PGS (0.5 ms substeps)",
        apply: |c| (c.dt, c.solver_iterations) = (2e-3, 4),
    },
    Lever {
        name: "1 ms, 2 x 3, stabilization pass",
        apply: |c| c.stabilization_iterations = 1,
    },
    Lever {
        name: "1 ms, 2 x 3, all links touch",
        apply: |c| c.contact = shared::Contact::AllLinks,
    },
];

/// One lever's figures.
#[derive(Clone, Debug, Serialize)]
pub struct LeverResult {
    pub lever: &'static str,
    pub report: Report,
    /// The fidelity targets it misses (see [`crate::fidelity::Fidelity::shortfalls`]), and a
    /// standing robot that did not stay up.
    pub shortfalls: Vec<String>,
}

/// Every lever of [`LEVERS`] applied to `base`, measured as [`run`] does.
pub fn levers(
    base: &SimConfig,
    model: &RobotModel,
    steps: usize,
    repetitions: usize,
    seed: u64,
) -> Vec<LeverResult> {
    let standing = crate::Simulation::standing_height(model);
    LEVERS
        .iter()
        .map(|lever| {
            let mut config = base.clone();
            (lever.apply)(&mut config);
            let report = run(&config, model, steps, repetitions, seed);
            let mut shortfalls = report.fidelity.shortfalls();
            let held = report
                .results
                .iter()
                .find(|r| r.scenario == Scenario::StandingPd)
                .map_or(0.0, |r| r.final_torso_height);
            if held < 0.9 * standing {
                shortfalls.push(format!(
                    "standing torso at {held:.3} m (≥ 90 % of {standing:.3})"
                ));
            }
            LeverResult {
                lever: lever.name,
                report,
                shortfalls,
            }
        })
        .collect()
}

/// The levers as a text table: µs per millisecond of simulated time in both scenarios, against
/// the default's, allocations per step, and the fidelity targets missed.
pub fn levers_table(results: &[LeverResult]) -> String {
    let us = |r: &LeverResult, s: Scenario| {
        r.report
            .results
            .iter()
            .find(|x| x.scenario == s)
            .map_or(f64::NAN, |x| x.us_per_sim_ms)
    };
    let base = results.first().map(|r| us(r, Scenario::StandingPd));
    let mut out = String::from(
        "lever                                  standing µs/ms  random µs/ms  vs default  allocs/step  fidelity\n",
    );
    for r in results {
        let (stand, random) = (us(r, Scenario::StandingPd), us(r, Scenario::RandomTorque));
        let allocs = r
            .report
            .results
            .iter()
            .filter_map(|x| x.allocations_per_step)
            .fold(None, |m: Option<f64>, a| Some(m.map_or(a, |m| m.max(a))));
        out.push_str(&format!(
            "{:<38} {:>14.2} {:>13.2} {:>10.2}  {:>11}  {}\n",
            r.lever,
            stand,
            random,
            base.map_or(f64::NAN, |b| stand / b),
            allocs.map_or("-".into(), |a| format!("{a:.2}")),
            if r.shortfalls.is_empty() {
                "all targets met".to_string()
            } else {
                r.shortfalls.join("; ")
            }
        ));
    }
    out
}
