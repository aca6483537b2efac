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
    let mut sim = Simulation::new(config, model.clone());
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut times = Vec::with_capacity(repetitions);
    let standing = pose::joint_angles(InitialPose::Standing);
    for _ in 0..repetitions {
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
    }
    times.sort_by(f64::total_cmp);
    let median = times[times.len() / 2];
    ScenarioResult {
        scenario,
        us_per_step_median: median,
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
            "scenario        µs/step (median)   min      max      steps/s   final torso z (m)\n",
        );
        for r in &self.results {
            let name = match r.scenario {
                Scenario::StandingPd => "standing-pd",
                Scenario::RandomTorque => "random-torque",
            };
            out.push_str(&format!(
                "{name:<15} {:>10.2}       {:>7.2}  {:>7.2}  {:>8.0}   {:.3}\n",
                r.us_per_step_median,
                r.us_per_step_min,
                r.us_per_step_max,
                r.steps_per_second,
                r.final_torso_height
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
