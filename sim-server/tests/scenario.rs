//! Rough ground, faults and pushes in the simulator (`[terrain]`, `[faults.<leg>]`,
//! `[perturbation]`): each built on a `Simulation` or a `SimTask` directly (no IPC).

use shared::Step;
use shared::clock::Monotonic;
use shared::messages::{LegCommand, StepEnd, StepInfo};
use shared::scenario::{FaultConfig, FaultMode, HeightGrid, PerturbationConfig};
use shared::{Actuation, InitialPose, JOINTS_PER_LEG, Joint, Leg, RunConfig, SimConfig};
use sim_server::task::{SimInput, SimOutput, SimTask};
use sim_server::{JointMode, RobotModel, Simulation, pose};

fn standing(grid: Option<HeightGrid>) -> Simulation {
    let config = SimConfig {
        actuation: Actuation::Position,
        ..SimConfig::default()
    };
    let mut s = Simulation::new(config, RobotModel::phantomx().unwrap()).with_terrain(grid);
    s.reset(InitialPose::Standing, 0.0, 0);
    s.set_commands(&pose::joint_angles(InitialPose::Standing));
    s
}

fn run_for(s: &mut Simulation, seconds: f64) {
    for _ in 0..(seconds / s.config().dt).round() as usize {
        s.step();
    }
}

fn foot_link(s: &Simulation, leg: Leg) -> usize {
    s.model().joints[leg.index() * JOINTS_PER_LEG + 2].child
}

/// A field 2 m square of 5 cm cells at height 0 but for a plateau of `height` m around `(x, y)`.
fn plateau_at(x: f32, y: f32, height: f32) -> HeightGrid {
    let n = 41;
    let mut heights = vec![0.0; n * n];
    let grid = HeightGrid::from_heights(n, 0.05, heights.clone());
    let (cx, cy) = grid.cell_at(x, y).expect("on the field");
    for iy in cy.saturating_sub(2)..=(cy + 3).min(n - 1) {
        for ix in cx.saturating_sub(2)..=(cx + 3).min(n - 1) {
            heights[iy * n + ix] = height;
        }
    }
    HeightGrid::from_heights(n, 0.05, heights)
}

#[test]
fn a_foot_resting_on_a_raised_cell_stands_at_its_height() {
    // Where L1's foot stands on flat ground.
    let flat = standing(None);
    let foot = flat.link_pose(foot_link(&flat, Leg::L1)).translation;
    let mut s = standing(Some(plateau_at(foot.x, foot.y, 0.03)));
    run_for(&mut s, 2.0);
    let on_plateau = s.lowest_point_of_link(foot_link(&s, Leg::L1));
    assert!(
        (on_plateau - 0.03).abs() < 2e-3,
        "L1's foot rests at {on_plateau} m on a 3 cm cell"
    );
    let r3 = s.lowest_point_of_link(foot_link(&s, Leg::R3));
    assert!(r3.abs() < 2e-3, "R3's foot rests at {r3} m on flat cells");
    assert!(s.sensors().foot_contact.iter().all(|&c| c));
}

#[test]
fn a_robot_on_a_raised_field_stands_on_it_and_the_flat_field_matches_the_half_space() {
    let mut high = standing(Some(HeightGrid::from_heights(3, 2.0, vec![0.05; 9])));
    let mut flat = standing(None);
    run_for(&mut high, 2.0);
    run_for(&mut flat, 2.0);
    let (h, f) = (
        high.sensors().torso_position[2],
        flat.sensors().torso_position[2],
    );
    assert!(
        (h - 0.05 - f).abs() < 1e-3,
        "torso at {h} m on a 5 cm field, {f} m on flat ground"
    );
}

#[test]
fn a_reset_places_the_robot_above_the_highest_ground_under_it() {
    let s = standing(Some(HeightGrid::from_heights(3, 1.0, vec![0.08; 9])));
    let lowest = (0..s.model().links.len())
        .map(|l| s.lowest_point_of_link(l))
        .fold(f32::INFINITY, f32::min);
    assert!(
        (lowest - 0.08).abs() < 2e-3,
        "lowest point {lowest} m over 8 cm ground"
    );
}

#[test]
fn a_limp_joint_falls_under_gravity_and_a_locked_one_does_not_move() {
    let config = SimConfig {
        fixed_torso: true,
        actuation: Actuation::Position,
        ..SimConfig::default()
    };
    let mut s = Simulation::new(config, RobotModel::phantomx().unwrap());
    let angles = pose::joint_angles(InitialPose::Standing);
    s.reset_to_angles(&angles);
    s.set_commands(&angles);
    let femur = Leg::L1.index() * JOINTS_PER_LEG + 1;
    let other = Leg::R1.index() * JOINTS_PER_LEG + 1;
    for (limp, locked) in Joint::of_leg(Leg::L1)
        .into_iter()
        .zip(Joint::of_leg(Leg::R1))
    {
        s.set_joint_mode(limp, JointMode::Disabled);
        s.set_joint_mode(locked, JointMode::Locked);
    }
    let before = s.sensors().joint_angle;
    run_for(&mut s, 0.5);
    let after = s.sensors().joint_angle;
    assert!(
        (after[femur] - before[femur]).abs() > 0.2,
        "the limp femur moved {} rad",
        after[femur] - before[femur]
    );
    assert!(
        (after[other] - before[other]).abs() < 1e-3,
        "the locked femur moved {} rad",
        after[other] - before[other]
    );
}

#[test]
fn a_weak_servo_cannot_hold_what_a_sound_one_holds() {
    let mut sound = standing(None);
    let mut weak = standing(None);
    for j in Joint::all() {
        weak.set_torque_scale(j, 0.05);
    }
    run_for(&mut sound, 2.0);
    run_for(&mut weak, 2.0);
    let (s, w) = (
        sound.sensors().torso_position[2],
        weak.sensors().torso_position[2],
    );
    assert!(
        w < 0.6 * s,
        "weak servos hold the torso at {w} m, sound ones {s} m"
    );
}

#[test]
fn a_removed_leg_leaves_the_world_and_comes_back_at_the_reset() {
    let mut s = standing(None);
    run_for(&mut s, 0.5);
    let (mass, _) = s.momentum();
    s.remove_leg(Leg::R2);
    let (left, _) = s.momentum();
    let leg_mass: f32 = (0..JOINTS_PER_LEG)
        .map(|j| {
            let link = s.model().joints[Leg::R2.index() * JOINTS_PER_LEG + j].child;
            s.model().links[link].mass
        })
        .sum();
    assert!(
        (mass - left - leg_mass).abs() < 1e-4,
        "{mass} - {left} vs {leg_mass}"
    );
    run_for(&mut s, 0.5);
    let r2 = Leg::R2.index() * JOINTS_PER_LEG;
    assert_eq!(s.sensors().joint_angle[r2..r2 + 3], [0.0; 3]);
    assert!(!s.sensors().foot_contact[Leg::R2.index()]);
    assert!(s.sensors().blow_up().is_none());
    s.reset(InitialPose::Standing, 0.0, 0);
    assert!(!s.leg_removed(Leg::R2));
    assert!((s.momentum().0 - mass).abs() < 1e-6);
}

#[test]
fn a_push_changes_the_robots_velocity_by_force_times_time_over_mass() {
    // No gravity, no ground contact: the push alone moves the robot.
    let config = SimConfig {
        gravity: 0.0,
        ..SimConfig::default()
    };
    let mut s = Simulation::new(config, RobotModel::phantomx().unwrap());
    s.reset(InitialPose::Standing, 0.0, 0);
    let (mass, p0) = s.momentum();
    s.set_push(5.0);
    run_for(&mut s, 0.1);
    s.set_push(0.0);
    run_for(&mut s, 0.05);
    let (_, p1) = s.momentum();
    let dv = (p1 - p0) / mass;
    let expected = 5.0 * 0.1 / mass;
    assert!(
        (dv.y - expected).abs() < 0.05 * expected,
        "Δv {dv:?}, F·t/m = {expected} m/s along +Y (the torso's left)"
    );
    assert!(dv.x.abs() < 0.05 * expected && dv.z.abs() < 0.05 * expected);
}

/// A lockstep task on `config`, its first episode started.
fn task(config: &RunConfig) -> SimTask {
    let mut t = SimTask::new(config, RobotModel::phantomx().unwrap()).unwrap();
    t.start(Monotonic::ZERO).unwrap();
    t
}

/// One lockstep control step of `t`, every leg holding the standing pose (position actuation).
fn step(t: &mut SimTask, episode: u64, step: u64) {
    let angles = pose::joint_angles(InitialPose::Standing);
    let mut out = SimOutput::default();
    for leg in Leg::ALL {
        let first = leg.index() * JOINTS_PER_LEG;
        let mut command = LegCommand {
            leg: leg.index() as u8,
            episode,
            command: std::array::from_fn(|j| angles[first + j]),
            ..LegCommand::default()
        };
        command.stamp.step = step;
        t.step(Monotonic::ZERO, &SimInput::Command(command), &mut out)
            .unwrap();
    }
    let mut info = StepInfo {
        episode,
        end: StepEnd::Running.code(),
        ..StepInfo::default()
    };
    info.stamp.step = step;
    t.step(Monotonic::ZERO, &SimInput::StepInfo(info), &mut out)
        .unwrap();
}

#[test]
fn a_task_starts_a_fault_at_its_step_and_pushes_on_schedule() {
    let mut config = RunConfig {
        episode_steps: 100,
        ..RunConfig::default()
    };
    config.sim.actuation = Actuation::Position;
    config.episode.initial_pose = InitialPose::Standing;
    config.faults.insert(
        "L2".into(),
        FaultConfig {
            mode: FaultMode::Removed,
            torque_scale: None,
            at_step: 3,
        },
    );
    let mut t = task(&config);
    let l2 = Leg::L2.index();
    for k in 0..3 {
        step(&mut t, 0, k);
        assert!(t.sensors().foot_contact[l2], "L2 stands at step {k}");
    }
    step(&mut t, 0, 3);
    assert!(!t.sensors().foot_contact[l2], "L2 gone after step 3");
    let femur = l2 * JOINTS_PER_LEG + 1;
    assert_eq!(t.sensors().joint_angle[femur], 0.0);

    config.faults.clear();
    config.perturbation = PerturbationConfig {
        push_n: 20.0,
        push_every_s: 0.2,
        push_duration_s: 0.1,
    };
    config.sim.gravity = 0.0;
    config.sim.actuation = Actuation::Position;
    let mut pushed = task(&config);
    for k in 0..15 {
        step(&mut pushed, 0, k);
    }
    // 0.3 s: one push of 0.1 s (pushes start at 0.2 s).
    let v = pushed.sensors().torso_linear_velocity;
    let mass = shared::ROBOT_MASS_KG;
    let expected = 20.0 * 0.1 / mass;
    let speed = v[0].hypot(v[1]);
    assert!(
        (speed - expected).abs() < 0.1 * expected,
        "sideways speed {speed} m/s after one push, F·t/m = {expected}"
    );
}

#[test]
fn a_robot_standing_with_one_limp_leg_holds_its_height_on_the_other_five() {
    let mut s = standing(None);
    run_for(&mut s, 0.5);
    let sound = s.sensors().torso_position[2];
    for j in Joint::of_leg(Leg::L2) {
        s.set_joint_mode(j, JointMode::Disabled);
    }
    run_for(&mut s, 1.0);
    let limp = s.sensors().torso_position[2];
    assert!(
        (limp - sound).abs() < 2e-3,
        "the torso stands at {limp} m with L2 limp, {sound} m with all six"
    );
}
