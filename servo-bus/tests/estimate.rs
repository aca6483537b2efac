//! The estimator against the simulator's truth: from joint angles, speeds and loads alone (what
//! the servos report), the torso's height, roll and pitch, which feet stand, and its travel.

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
