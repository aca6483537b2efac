//! How faithful the physics is at the joint, as three figures that `sim-server bench` reports
//! (`fidelity` in its JSON) and `tests/physics.rs` holds to their targets:
//!
//! - `velocity_chatter_rad_s`: how much the velocity of L1's femur oscillates from one physics
//!   step to the next while a servo step of 0.5 rad drives it at its speed limit (torso pinned,
//!   position mode, the middle 20–60 % of the step): the peak-to-peak of that oscillation (see
//!   `servo_step_chatter`). A smooth motor gives a smooth velocity; chatter is solver error.
//! - `armature_transient_error`: the femur's and tibia's velocities after the first physics step
//!   of a stall-torque tibia step from rest (torso pinned, coxa locked, no gravity), against the
//!   joint-space prediction `(M + dt·D) Δq̇ = τ dt` with the servo's rotor inertia on the joint
//!   coordinates ([`joint_space_inertia`]): the largest relative error of the two.
//! - `foot_penetration_mm`: the deepest foot below the ground when standing at rest.

use crate::{JointMode, RobotModel, Simulation, pose};
use rapier3d::math::{Matrix, Vector};
use serde::Serialize;
use shared::{Actuation, InitialPose, Joint, JointKind, Leg, NUM_JOINTS, SimConfig};

/// Size of the servo step of the chatter measurement, rad.
const SERVO_STEP: f32 = 0.5;

#[derive(Clone, Debug, Serialize)]
pub struct Fidelity {
    pub velocity_chatter_rad_s: f32,
    /// Highest joint speed during the servo step over the no-load speed (1.0 = at it).
    pub velocity_peak_over_no_load: f32,
    /// Mean femur speed in the measured part of the servo step, rad/s.
    pub velocity_plateau_rad_s: f32,
    pub armature_transient_error: f32,
    /// First-step velocities of the tibia step (tibia, femur), simulated and predicted, rad/s.
    pub armature_transient_simulated: [f32; 2],
    pub armature_transient_predicted: [f32; 2],
    pub foot_penetration_mm: f32,
    /// The torso lying on the ground (legs limp): how deep it sinks, mm.
    pub torso_penetration_mm: f32,
}

impl Fidelity {
    /// The targets `tests/physics.rs` holds the default physics to, and `sim-server bench
    /// --levers` reports for each setting: the servo at its speed limit runs smoothly (chatter
    /// ≤ 0.1 rad/s, peak ≤ 1.02 × no-load speed, plateau > 4.5 rad/s, at most 10 % below the
    /// load line) and feet and torso rest on the ground (≤ 0.3 mm deep). What misses, named.
    pub fn shortfalls(&self) -> Vec<String> {
        let mut missed = Vec::new();
        let mut check = |ok: bool, what: String| {
            if !ok {
                missed.push(what);
            }
        };
        check(
            self.velocity_chatter_rad_s <= 0.1,
            format!("chatter {:.3} rad/s (≤ 0.1)", self.velocity_chatter_rad_s),
        );
        check(
            self.velocity_peak_over_no_load <= 1.02,
            format!(
                "peak {:.3} × no-load speed (≤ 1.02)",
                self.velocity_peak_over_no_load
            ),
        );
        check(
            self.velocity_plateau_rad_s > 4.5,
            format!("plateau {:.2} rad/s (> 4.5)", self.velocity_plateau_rad_s),
        );
        check(
            self.foot_penetration_mm <= 0.3,
            format!("foot {:.3} mm deep (≤ 0.3)", self.foot_penetration_mm),
        );
        check(
            self.torso_penetration_mm <= 0.3,
            format!("torso {:.3} mm deep (≤ 0.3)", self.torso_penetration_mm),
        );
        missed
    }
}

pub fn measure(config: &SimConfig, model: &RobotModel) -> Fidelity {
    let (chatter, peak, plateau) = servo_step_chatter(config, model);
    let (simulated, predicted) = armature_transient(config, model);
    let error = simulated
        .iter()
        .zip(&predicted)
        .map(|(s, p)| ((s - p) / p).abs())
        .fold(0.0, f32::max);
    Fidelity {
        velocity_chatter_rad_s: chatter,
        velocity_peak_over_no_load: peak,
        velocity_plateau_rad_s: plateau,
        armature_transient_error: error,
        armature_transient_simulated: simulated,
        armature_transient_predicted: predicted,
        foot_penetration_mm: foot_penetration(config, model) * 1e3,
        torso_penetration_mm: torso_penetration(config, model) * 1e3,
    }
}

/// Chatter and mean velocity of L1's femur in the middle of a servo step, and the peak joint
/// speed over the no-load speed. Chatter is the peak-to-peak of the velocity's step-to-step
/// oscillation, `ω_k − (ω_{k−1} + ω_{k+1}) / 2`, halved: for a velocity alternating between a
/// and b it is |a − b|, for a smooth rise or plateau it is zero.
fn servo_step_chatter(config: &SimConfig, model: &RobotModel) -> (f32, f32, f32) {
    let mut s = Simulation::new(
        SimConfig {
            fixed_torso: true,
            actuation: Actuation::Position,
            ..config.clone()
        },
        model.clone(),
    );
    let mut targets = pose::joint_angles(InitialPose::Standing);
    s.reset_to_angles(&targets);
    let femur = Leg::L1.joint(JointKind::Femur);
    let start = targets[femur];
    targets[femur] += SERVO_STEP;
    s.set_commands(&targets);
    let mut window = Vec::new();
    let mut peak = 0f32;
    for _ in 0..400 {
        s.step();
        let st = s.sensors();
        let done = (st.joint_angle[femur] - start) / SERVO_STEP;
        peak = peak.max(st.joint_velocity.iter().fold(0f32, |m, w| m.max(w.abs())));
        if (0.2..=0.6).contains(&done) {
            window.push(st.joint_velocity[femur]);
        }
    }
    let no_load = config.servo.no_load_speed;
    if window.len() < 3 {
        return (f32::NAN, peak / no_load, f32::NAN);
    }
    let wiggle: Vec<f32> = window
        .windows(3)
        .map(|w| w[1] - (w[0] + w[2]) / 2.0)
        .collect();
    let (lo, hi) = wiggle
        .iter()
        .fold((f32::MAX, f32::MIN), |(lo, hi), &r| (lo.min(r), hi.max(r)));
    let mean = window.iter().sum::<f32>() / window.len() as f32;
    ((hi - lo) / 2.0, peak / no_load, mean)
}

/// Joint-space inertia matrix of the joints `joints` (all on one leg, in chain order) at the
/// simulation's current pose, torso pinned: `M_ij = Σ_b m_b v_ib·v_jb + a_iᵀ I_b a_j` over the
/// links b moved by both joints, with `v_ib = a_i × (c_b − p_i)`, plus the servo's rotor inertia
/// `armature` on the diagonal (it turns with the joint's own coordinate only).
pub fn joint_space_inertia(s: &Simulation, joints: &[Joint], armature: f32) -> Vec<Vec<f32>> {
    let model = s.model();
    let axes: Vec<(Vector, Vector)> = joints.iter().map(|&j| s.joint_axis(j)).collect();
    let joints: Vec<usize> = joints.iter().map(|j| j.index()).collect();
    // The links each joint moves: its child and the rest of the leg beyond it.
    let moved = |j: usize| -> Vec<usize> {
        let last = j - j % 3 + 2;
        (j..=last).map(|k| model.joints[k].child).collect()
    };
    let n = joints.len();
    let mut m = vec![vec![0.0; n]; n];
    for (a, &ja) in joints.iter().enumerate() {
        for (b, &jb) in joints.iter().enumerate() {
            let (pa, aa) = axes[a];
            let (pb, ab) = axes[b];
            let common: Vec<usize> = moved(ja)
                .into_iter()
                .filter(|l| moved(jb).contains(l))
                .collect();
            for link in common {
                let l = &model.links[link];
                let pose = s.link_pose(link);
                let c = pose * l.com;
                let r = Matrix::from_quat(pose.rotation);
                let inertia = r * Matrix::from_cols_array_2d(&l.inertia) * r.transpose();
                m[a][b] += l.mass * aa.cross(c - pa).dot(ab.cross(c - pb)) + aa.dot(inertia * ab);
            }
        }
        m[a][a] += armature;
    }
    m
}

/// Tibia and femur velocities after one physics step of a stall-torque tibia command from rest,
/// simulated and predicted.
fn armature_transient(config: &SimConfig, model: &RobotModel) -> ([f32; 2], [f32; 2]) {
    let mut s = Simulation::new(
        SimConfig {
            fixed_torso: true,
            actuation: Actuation::Torque,
            gravity: 0.0,
            ..config.clone()
        },
        model.clone(),
    );
    let angles = pose::joint_angles(InitialPose::Standing);
    s.reset_to_angles(&angles);
    let [coxa, femur, tibia] = Joint::of_leg(Leg::L1);
    s.set_joint_mode(coxa, JointMode::Locked);
    let servo = &config.servo;
    let m = joint_space_inertia(&s, &[femur, tibia], servo.armature);
    let mut commands = [0.0; NUM_JOINTS];
    commands[tibia.index()] = servo.stall_torque;
    s.set_commands(&commands);
    s.step();
    let simulated = [
        s.sensors().joint_velocity[tibia.index()],
        s.sensors().joint_velocity[femur.index()],
    ];
    // (M + dt·D) Δq̇ = τ dt with the gearbox damping D implicit: 2×2 solve.
    let dt = config.dt as f32;
    let (a, b, c, d) = (
        m[0][0] + dt * servo.damping,
        m[0][1],
        m[1][0],
        m[1][1] + dt * servo.damping,
    );
    let det = a * d - b * c;
    let tau = servo.stall_torque * dt;
    let femur_v = -b * tau / det;
    let tibia_v = a * tau / det;
    (simulated, [tibia_v, femur_v])
}

/// Deepest foot below the ground after standing still for 2 s, m.
fn foot_penetration(config: &SimConfig, model: &RobotModel) -> f32 {
    let mut s = Simulation::new(
        SimConfig {
            actuation: Actuation::Position,
            ..config.clone()
        },
        model.clone(),
    );
    s.reset(InitialPose::Standing, 0.0, 1);
    s.set_commands(&pose::joint_angles(InitialPose::Standing));
    for _ in 0..2000 {
        s.step();
    }
    Leg::ALL
        .iter()
        .map(|leg| -s.lowest_point_of_link(s.model().joints[leg.joint(JointKind::Tibia)].child))
        .fold(f32::MIN, f32::max)
}

/// How far the torso sinks into the ground lying with limp legs, m.
fn torso_penetration(config: &SimConfig, model: &RobotModel) -> f32 {
    let mut s = Simulation::new(config.clone(), model.clone());
    s.reset(InitialPose::Lying, 0.0, 1);
    for j in Joint::all() {
        s.set_joint_mode(j, JointMode::Disabled);
    }
    for _ in 0..2000 {
        s.step();
    }
    -s.lowest_point_of_link(0)
}
