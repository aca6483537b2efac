//! The estimator against the simulator's truth: from joint angles, speeds and loads alone (what
//! the servos report), the torso's height, roll and pitch, which feet stand, and its travel.
// Test code may be longer than the 60 lines of the workspace's limit (docs/development.md).
#![allow(clippy::too_many_lines)]

use servo_bus::estimate::Estimator;
use servo_bus::servos::Readings;
use shared::{Actuation, InitialPose, NUM_JOINTS, SimConfig};
use sim_server::{RobotModel, Simulation};

fn readings(sim: &Simulation) -> Readings {
    let s = sim.sensors();
    let stall = sim.config().servo.stall_torque;
    Readings {
        angle: s.joint_angle,
        speed: s.joint_velocity,
        load: s.joint_torque.map(|t| t / stall),
        voltage: [12.0; NUM_JOINTS],
        temperature: [35; NUM_JOINTS],
        imu: None,
    }
}

fn settle(sim: &mut Simulation, targets: &[f32; NUM_JOINTS], steps: usize) {
    sim.set_commands(targets);
    for _ in 0..steps {
        sim.step();
    }
}

fn simulation() -> Simulation {
    let config = SimConfig {
        actuation: Actuation::Position,
        ..SimConfig::default()
    };
    let mut sim = Simulation::new(config, RobotModel::phantomx().unwrap());
    sim.reset(InitialPose::Standing, 0.0, 0);
    sim
}

#[test]
fn height_tilt_and_stance_match_the_simulated_truth() {
    let mut sim = simulation();
    let model = sim.model().clone();
    let mut estimator = Estimator::new(&model, 1.5, 0.07, 0.02);
    let standing = sim_server::pose::joint_angles(InitialPose::Standing);
    settle(&mut sim, &standing, 1000);
    let e = {
        let r = readings(&sim);
        estimator.update(&r.angle, &r.load)
    };
    let truth = sim.sensors().clone();
    assert_eq!(
        e.contact,
        [true; 6],
        "standing on six feet: loads {:?}",
        readings(&sim).load
    );
    assert!(
        (e.height - truth.torso_position[2]).abs() < 0.006,
        "height {} vs {}",
        e.height,
        truth.torso_position[2]
    );
    assert!(e.roll.abs() < 0.02 && e.pitch.abs() < 0.02, "{e:?}");
    let weight: f32 = e.foot_force.iter().sum();
    assert!((5.0..60.0).contains(&weight), "the feet carry {weight} N");

    // The left legs straighter than the right: the torso rolls.
    let mut tilted = standing;
    for femur in tilted[..9].iter_mut().skip(1).step_by(3) {
        *femur -= 0.4;
    }
    settle(&mut sim, &tilted, 1500);
    let e = {
        let r = readings(&sim);
        estimator.update(&r.angle, &r.load)
    };
    let truth = sim.sensors().clone();
    assert!(
        truth.torso_rpy[0].abs() > 0.05,
        "the pose tilts the torso: {:?}",
        truth.torso_rpy
    );
    assert!(
        (e.roll - truth.torso_rpy[0]).abs() < 0.03,
        "roll {} vs {}",
        e.roll,
        truth.torso_rpy[0]
    );
    assert!(
        (e.pitch - truth.torso_rpy[1]).abs() < 0.03,
        "pitch {} vs {:?}",
        e.pitch,
        truth.torso_rpy
    );
    assert!(
        (e.height - truth.torso_position[2]).abs() < 0.008,
        "height {} vs {}",
        e.height,
        truth.torso_position[2]
    );
}

#[test]
fn a_lifted_foot_is_seen_as_off_the_ground() {
    let mut sim = simulation();
    let model = sim.model().clone();
    let mut estimator = Estimator::new(&model, 1.5, 0.07, 0.02);
    let mut pose = sim_server::pose::joint_angles(InitialPose::Standing);
    settle(&mut sim, &pose, 800);
    pose[4] += 0.6; // L2's femur up: its foot leaves the ground
    settle(&mut sim, &pose, 800);
    assert!(!sim.sensors().foot_contact[1], "L2's foot is lifted");
    let e = {
        let r = readings(&sim);
        estimator.update(&r.angle, &r.load)
    };
    assert_eq!(
        e.contact,
        sim.sensors().foot_contact,
        "loads {:?}",
        readings(&sim).load
    );
}

#[test]
fn leg_odometry_follows_the_torso_over_planted_feet() {
    let mut sim = simulation();
    let model = sim.model().clone();
    let standing = sim_server::pose::joint_angles(InitialPose::Standing);
    settle(&mut sim, &standing, 800);
    // Every coxa turned by 0.25 rad over 1 s, the left side against the right: the planted
    // feet sweep one way under the torso, which moves the other (whichever way that is).
    let mut estimator = Estimator::new(&model, 1.5, 0.07, 0.02);
    let start = sim.sensors().torso_position;
    let mut e = {
        let r = readings(&sim);
        estimator.update(&r.angle, &r.load)
    };
    for step in 1..=50 {
        let mut pose = standing;
        for leg in 0..6 {
            let side = if leg < 3 { 1.0 } else { -1.0 };
            pose[leg * 3] = side * 0.25 * step as f32 / 50.0;
        }
        settle(&mut sim, &pose, 20);
        e = {
            let r = readings(&sim);
            estimator.update(&r.angle, &r.load)
        };
    }
    let truth = sim.sensors().torso_position;
    let moved = [truth[0] - start[0], truth[1] - start[1]];
    let distance = moved[0].hypot(moved[1]);
    assert!(distance > 0.01, "the torso moved {moved:?}");
    let error = (e.position[0] - moved[0]).hypot(e.position[1] - moved[1]);
    eprintln!("odometry {:?} m, truth {moved:?} m", &e.position[..2]);
    assert!(
        error < 0.3 * distance,
        "odometry {:?} for a true travel of {moved:?}",
        &e.position[..2]
    );
}

/// How far the robot's senses were from the simulated truth over 3 s of the scripted tripod
/// gait: the height's mean and worst error (m), the tilt's and the heading's mean error (rad),
/// and the share of feet whose contact agrees.
struct SensesError {
    height: f64,
    worst_height: f32,
    tilt: f64,
    heading: f64,
    contact: f64,
}

fn senses_while_walking(mut senses: robot::estimate::Senses, sim: &mut Simulation) -> SensesError {
    let standing = sim_server::pose::joint_angles(InitialPose::Standing);
    settle(sim, &standing, 500);
    let (mut height, mut tilt, mut contact, mut n) = (0.0f64, 0.0f64, 0usize, 0usize);
    let (mut heading, mut yaw0) = (0.0f64, 0.0);
    let mut worst = 0.0f32;
    for step in 0..200 {
        let t = step as f32 * 0.02;
        let mut pose = standing;
        for leg in shared::Leg::ALL {
            // The scripted tripod gait (gait period 1 s, stride 0.3, lift 0.4).
            let offset = if matches!(leg, shared::Leg::L1 | shared::Leg::R2 | shared::Leg::L3) {
                0.0
            } else {
                0.5
            };
            let s = (t + offset).rem_euclid(1.0);
            let a = std::f32::consts::TAU * s;
            let side = if leg.is_left() { 1.0 } else { -1.0 };
            let j = leg.index() * 3;
            pose[j] = side * 0.3 * a.cos();
            pose[j + 1] = 0.3 + if s < 0.5 { 0.4 * a.sin() } else { 0.0 };
            pose[j + 2] = -0.2;
        }
        settle(sim, &pose, 20);
        let truth = sim.sensors().clone();
        let mut state = shared::messages::BodyState {
            stamp: shared::messages::Stamp::unsent(step as u64),
            joint_angle: truth.joint_angle,
            joint_velocity: truth.joint_velocity,
            joint_torque: truth.joint_torque,
            // What an IMU would measure (the odometry's senses do not look).
            torso_rpy: truth.torso_rpy,
            ..Default::default()
        };
        senses.measure(&mut state);
        if step == 0 {
            yaw0 = truth.torso_rpy[2]; // the heading is since the first read
        }
        if step < 50 {
            continue; // the gait's first second: from the stand into the walk
        }
        let dh = (state.torso_position[2] - truth.torso_position[2]).abs();
        worst = worst.max(dh);
        height += f64::from(dh);
        tilt += f64::from(
            (state.torso_rpy[0] - truth.torso_rpy[0])
                .abs()
                .max((state.torso_rpy[1] - truth.torso_rpy[1]).abs()),
        );
        heading += f64::from((state.torso_rpy[2] - (truth.torso_rpy[2] - yaw0)).abs());
        contact += (0..6)
            .filter(|&l| (state.foot_contact[l] != 0) == truth.foot_contact[l])
            .count();
        n += 1;
    }
    let e = SensesError {
        height: height / n as f64,
        worst_height: worst,
        tilt: tilt / n as f64,
        heading: heading / n as f64,
        contact: contact as f64 / (6 * n) as f64,
    };
    eprintln!(
        "while walking: height off by {:.1} mm on average ({:.1} mm at worst), tilt by {:.2}°, \
         contact agrees {:.0} %, heading off by {:.2}°",
        e.height * 1e3,
        e.worst_height * 1e3,
        e.tilt.to_degrees(),
        e.contact * 100.0,
        e.heading.to_degrees()
    );
    e
}

/// While a tripod gait walks, the robot's senses (`robot::estimate::Senses`, what a controller
/// with `controller.observe = "robot"` acts on) follow the simulated truth: the torso's height
/// and tilt within a centimetre and a few degrees on average, which feet stand, and the
/// heading since the start, by leg odometry, within a few degrees.
#[test]
fn while_walking_the_robots_senses_follow_the_truth() {
    let mut sim = simulation();
    let (model, stall) = (sim.model().clone(), sim.config().servo.stall_torque);
    let senses = robot::estimate::Senses::new(&model, stall, 0.07, 0.02);
    let e = senses_while_walking(senses, &mut sim);
    assert!(
        e.heading < 5f64.to_radians(),
        "heading off by {} rad on average",
        e.heading
    );
    assert!(e.height < 0.01, "height off by {} m on average", e.height);
    assert!(
        e.tilt < 4f64.to_radians(),
        "tilt off by {} rad on average",
        e.tilt
    );
    assert!(e.contact > 0.8, "contact agrees {}", e.contact);
}

/// With an IMU (`controller.imu`), the tilt and the heading are the IMU's: within its bias of
/// 1° and its drift, and the height over its up as close as the feet's own plane gives it.
#[test]
fn while_walking_with_an_imu_the_tilt_and_heading_are_the_imus() {
    let mut sim = simulation();
    let (model, stall) = (sim.model().clone(), sim.config().servo.stall_torque);
    let senses = robot::estimate::Senses::new(&model, stall, 0.07, 0.02).with_imu(7);
    let e = senses_while_walking(senses, &mut sim);
    let imu = robot::estimate::ImuError::TILT_BIAS_RAD + 3.0 * robot::estimate::ImuError::NOISE_RAD;
    assert!(
        e.tilt < f64::from(imu),
        "tilt off by {} rad on average",
        e.tilt
    );
    assert!(
        e.heading < 1f64.to_radians(),
        "heading off by {} rad on average",
        e.heading
    );
    assert!(e.height < 0.01, "height off by {} m on average", e.height);
    assert!(e.contact > 0.8, "contact agrees {}", e.contact);
}
