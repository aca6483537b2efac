//! Physics behaviour of the simulated PhantomX: actuation, sensors, poses, determinism and
//! model errors. Each test builds a `Simulation` directly (no IPC).

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::math::Vector;
use shared::{Actuation, InitialPose, Joint, JointKind, Leg, NUM_JOINTS, SimConfig};
use sim_server::{JointMode, ModelError, RobotModel, Simulation, pose};
use std::path::Path;

/// The physics every test here holds to its targets: the default, or a lever of its cost under
/// study (`sim-server bench --levers`) named by the environment: `SIM_TEST_DT_MS`,
/// `SIM_TEST_SUBSTEPS`, `SIM_TEST_PGS`, e.g. `SIM_TEST_SUBSTEPS=1 SIM_TEST_PGS=4 cargo test
/// --release -p sim-server --test physics`.
fn physics() -> SimConfig {
    fn var<T: std::str::FromStr>(name: &str) -> Option<T> {
        let v = std::env::var(name).ok()?;
        Some(
            v.parse()
                .unwrap_or_else(|_| panic!("{name}={v:?} is not a number")),
        )
    }
    let mut c = SimConfig::default();
    if let Some(ms) = var::<f64>("SIM_TEST_DT_MS") {
        c.dt = ms * 1e-3;
    }
    if let Some(n) = var("SIM_TEST_SUBSTEPS") {
        c.solver_iterations = n;
    }
    if let Some(n) = var("SIM_TEST_PGS") {
        c.pgs_iterations = n;
    }
    c
}

fn sim(config: SimConfig) -> Simulation {
    Simulation::new(config, RobotModel::phantomx().expect("built-in model"))
}

/// Torso pinned in space and the other two joints of `leg` locked: joint `kind` of that leg
/// then drives a single rigid link (or rigid sub-chain) about its axis.
fn pendulum(config: SimConfig, leg: Leg, kind: JointKind, angle: f32) -> (Simulation, Joint) {
    let mut s = sim(SimConfig {
        fixed_torso: true,
        ..config
    });
    let mut angles = pose::joint_angles(InitialPose::Standing);
    let joint = Joint::new(leg, kind);
    angles[joint.index()] = angle;
    for other in JointKind::ALL.into_iter().filter(|k| *k != kind) {
        s.set_joint_mode(Joint::new(leg, other), JointMode::Locked);
    }
    s.reset_to_angles(&angles);
    (s, joint)
}

/// The links driven by `joint` (its child and everything beyond it on the leg).
fn distal_links(s: &Simulation, joint: Joint) -> Vec<usize> {
    let joint = joint.index();
    let last = joint - joint % 3 + 2;
    (joint..=last).map(|j| s.model().joints[j].child).collect()
}

/// Moment of inertia of the links beyond `joint` about its axis (rigid, as locked), plus the
/// servo armature that turns with it.
fn inertia_about_axis(s: &Simulation, joint: Joint) -> f32 {
    let (origin, axis) = s.joint_axis(joint);
    let mut total = s.config().servo.armature;
    for link in distal_links(s, joint) {
        let l = &s.model().links[link];
        let pose = s.link_pose(link);
        let a_local = pose.rotation.inverse() * axis;
        let i = rapier3d::math::Matrix::from_cols_array_2d(&l.inertia);
        let r = pose * l.com - origin;
        let r_perp = r - axis * r.dot(axis);
        total += a_local.dot(i * a_local) + l.mass * r_perp.length_squared();
        // The armature of a locked joint beyond this one turns with it about its own axis.
        let i = joint.index();
        for j in (i + 1)..=(i - i % 3 + 2) {
            if s.model().joints[j].child == link {
                let (_, a_j) = s.joint_axis(Joint::from_index(j).unwrap());
                total += s.config().servo.armature * a_j.dot(axis).powi(2);
            }
        }
    }
    total
}

/// Gravity torque about `joint`'s axis of the links beyond it.
fn gravity_torque(s: &Simulation, joint: Joint) -> f32 {
    let (origin, axis) = s.joint_axis(joint);
    distal_links(s, joint)
        .into_iter()
        .map(|link| {
            let l = &s.model().links[link];
            let force = Vector::new(0.0, 0.0, -l.mass * s.config().gravity);
            (s.link_pose(link) * l.com - origin).cross(force).dot(axis)
        })
        .sum()
}

/// One control period with the commands held (the simulator's task runs its physics steps one
/// at a time, for the command delays).
fn control_step(s: &mut Simulation) {
    for _ in 0..s.config().substeps() {
        s.step();
    }
}

fn run_for(s: &mut Simulation, seconds: f64) {
    let steps = (seconds / s.config().dt).round() as usize;
    for _ in 0..steps {
        s.step();
    }
}

fn torso_height(s: &Simulation) -> f32 {
    s.sensors().torso_position[2]
}

/// Angle between the torso's up axis and the world's, degrees.
fn tilt_degrees(s: &Simulation) -> f32 {
    let [x, y, z, w] = s.sensors().torso_quaternion;
    let up = rapier3d::math::Rotation::from_xyzw(x, y, z, w) * Vector::Z;
    up.z.clamp(-1.0, 1.0).acos().to_degrees()
}

#[test]
fn gravity_compensation_torque_holds_a_static_load() {
    // The femur with the tibia locked straight out: the whole outer leg hangs on one joint.
    let (mut s, femur) = pendulum(physics(), Leg::L2, JointKind::Femur, 0.0);
    let load = gravity_torque(&s, femur);
    assert!(
        load.abs() > 0.02,
        "the test needs a real load, got {load} N·m"
    );

    let mut commands = [0.0; NUM_JOINTS];
    commands[femur.index()] = -load;
    s.set_commands(&commands);
    let start = s.sensors().joint_angle[femur.index()];
    let mut worst = 0.0f32;
    for _ in 0..2000 {
        s.step();
        worst = worst.max((s.sensors().joint_angle[femur.index()] - start).abs());
    }
    assert!(
        worst < 1e-3,
        "joint moved {worst} rad under its gravity-compensation torque"
    );

    // Without the torque the same joint swings down: the load is real.
    s.set_commands(&[0.0; NUM_JOINTS]);
    run_for(&mut s, 0.5);
    assert!((s.sensors().joint_angle[femur.index()] - start).abs() > 0.05);
}

#[test]
fn free_link_accelerates_at_torque_over_inertia() {
    let mut config = SimConfig {
        gravity: 0.0,
        ..physics()
    };
    config.servo.damping = 0.0;
    // The coxa turns the whole (locked) leg against the pinned torso, the femur the outer leg.
    // The tibia hangs on two locked joints of light links, whose compliance under iterative
    // constraint solving shows as a few per cent: it is held to 5 % (see docs/simulator.md).
    for (leg, kind, tolerance) in [
        (Leg::R1, JointKind::Coxa, 0.01),
        (Leg::L2, JointKind::Femur, 0.01),
        (Leg::L3, JointKind::Tibia, 0.05),
    ] {
        let (mut s, joint) = pendulum(config.clone(), leg, kind, 0.0);
        let inertia = inertia_about_axis(&s, joint);
        let tau = 0.1;
        let mut commands = [0.0; NUM_JOINTS];
        commands[joint.index()] = tau;
        s.set_commands(&commands);
        let t = 0.02;
        run_for(&mut s, t);
        let alpha = s.sensors().joint_velocity[joint.index()] / t as f32;
        let expected = tau / inertia;
        assert!(
            (alpha - expected).abs() < tolerance * expected,
            "{leg} {kind:?}: α = {alpha} rad/s², τ/I = {expected}"
        );
    }
}

#[test]
fn pd_at_physics_rate_keeps_the_robot_standing() {
    let mut s = sim(SimConfig {
        actuation: Actuation::Position,
        ..physics()
    });
    s.reset(InitialPose::Standing, 0.0, 0);
    s.set_commands(&pose::joint_angles(InitialPose::Standing));
    run_for(&mut s, 5.0);
    let goal = Simulation::standing_height(s.model());
    let h = torso_height(&s);
    assert!(
        (h - goal).abs() < 0.1 * goal,
        "torso at {h} m, standing height {goal} m"
    );
    assert!(tilt_degrees(&s) < 5.0, "tilt {}°", tilt_degrees(&s));
    assert!(
        s.sensors().foot_contact.iter().all(|&c| c),
        "feet {:?}",
        s.sensors().foot_contact
    );
    let weight = s.model().total_mass() * s.config().gravity;
    let support: f32 = s.sensors().foot_force.iter().sum();
    assert!(
        (support - weight).abs() < 0.05 * weight,
        "feet carry {support} N of {weight} N"
    );
}

#[test]
fn zero_torque_lets_the_robot_sink_to_the_ground() {
    let mut s = sim(physics());
    s.reset(InitialPose::Standing, 0.0, 0);
    let start = torso_height(&s);
    run_for(&mut s, 3.0);
    let h = torso_height(&s);
    assert!(
        h < 0.4 * start,
        "torso still at {h} m (started at {start} m)"
    );
    assert!(h > 0.0, "torso went through the ground: {h} m");
}

#[test]
fn random_stall_torques_for_ten_seconds_stay_finite() {
    let mut s = sim(physics());
    s.reset(InitialPose::Standing, 0.0, 0);
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let stall = s.config().servo.stall_torque;
    for _ in 0..500 {
        let commands: [f32; NUM_JOINTS] =
            std::array::from_fn(|_| if rng.random_bool(0.5) { stall } else { -stall });
        s.set_commands(&commands);
        control_step(&mut s);
        let x = s.sensors();
        let values = x
            .joint_angle
            .iter()
            .chain(&x.joint_velocity)
            .chain(&x.joint_torque)
            .chain(&x.foot_force)
            .chain(&x.torso_position)
            .chain(&x.torso_quaternion)
            .chain(&x.torso_linear_velocity)
            .chain(&x.torso_angular_velocity);
        for v in values {
            assert!(
                v.is_finite(),
                "non-finite sensor value at t = {}",
                x.time.secs()
            );
        }
        assert!(
            x.torso_position.iter().all(|v| v.abs() < 10.0),
            "robot flew away: {:?}",
            x.torso_position
        );
        for (q, j) in x.joint_angle.iter().zip(&s.model().joints) {
            assert!(
                *q > j.lower - 0.1 && *q < j.upper + 0.1,
                "{} at {q} beyond its limits",
                j.name
            );
        }
    }
    assert!((s.sensors().time.secs() - 10.0).abs() < 1e-6);
}

#[test]
fn no_torque_at_no_load_speed() {
    let mut config = SimConfig {
        gravity: 0.0,
        ..physics()
    };
    config.servo.damping = 0.0;
    let no_load = config.servo.no_load_speed;
    let stall = config.servo.stall_torque;
    let (mut s, coxa) = pendulum(config, Leg::L3, JointKind::Coxa, -1.2);
    let mut commands = [0.0; NUM_JOINTS];
    commands[coxa.index()] = stall;
    s.set_commands(&commands);
    run_for(&mut s, 0.1);
    let omega = s.sensors().joint_velocity[coxa.index()];
    let tau = s.sensors().joint_torque[coxa.index()];
    assert!(
        (omega - no_load).abs() < 0.02 * no_load,
        "ω = {omega}, no-load speed {no_load}"
    );
    assert!(tau.abs() < 0.02 * stall, "still {tau} N·m at no-load speed");
}

#[test]
fn dof_lock_holds_under_load_and_releases() {
    // A locked tibia sticking out sideways carries its own weight and ignores its command.
    let (mut s, tibia) = pendulum(physics(), Leg::R2, JointKind::Tibia, 1.0);
    s.set_joint_mode(tibia, JointMode::Locked);
    let mut commands = [0.0; NUM_JOINTS];
    commands[tibia.index()] = 1.5;
    s.set_commands(&commands);
    let start = s.sensors().joint_angle[tibia.index()];
    run_for(&mut s, 2.0);
    let moved = (s.sensors().joint_angle[tibia.index()] - start).abs();
    assert!(moved < 1e-3, "locked joint moved {moved} rad");
    assert_eq!(s.sensors().joint_torque[tibia.index()], 0.0);
    // Unlocked while running, the commanded torque moves it.
    s.set_joint_mode(tibia, JointMode::Active);
    run_for(&mut s, 0.05);
    assert!(s.sensors().joint_angle[tibia.index()] > start + 0.05);

    // The whole robot with every joint locked stands as a statue on its feet.
    let mut s = sim(physics());
    for j in Joint::all() {
        s.set_joint_mode(j, JointMode::Locked);
    }
    s.reset(InitialPose::Standing, 0.0, 0);
    let start = s.sensors().joint_angle;
    run_for(&mut s, 2.0);
    for (j, (a, b)) in start.iter().zip(&s.sensors().joint_angle).enumerate() {
        assert!(
            (a - b).abs() < 1e-3,
            "locked joint {j} moved from {a} to {b}"
        );
    }
}

#[test]
fn disabled_joint_gives_no_torque() {
    let (mut s, tibia) = pendulum(physics(), Leg::L1, JointKind::Tibia, 1.0);
    s.set_joint_mode(tibia, JointMode::Disabled);
    let mut commands = [0.0; NUM_JOINTS];
    commands[tibia.index()] = 1.5;
    s.set_commands(&commands);
    let start = s.sensors().joint_angle[tibia.index()];
    for _ in 0..300 {
        s.step();
        assert_eq!(s.sensors().joint_torque[tibia.index()], 0.0);
    }
    // Limp, it swings down under gravity despite the +1.5 N·m command.
    assert!(
        s.sensors().joint_angle[tibia.index()] < start - 0.3,
        "{}",
        s.sensors().joint_angle[tibia.index()]
    );
}

#[test]
fn non_finite_commands_become_zero_torque() {
    let mut s = sim(physics());
    let mut commands = [0.0; NUM_JOINTS];
    commands[3] = f32::NAN;
    commands[7] = f32::INFINITY;
    commands[8] = f32::NEG_INFINITY;
    s.set_commands(&commands);
    assert_eq!(s.rejected_commands(), 3);
    assert!(s.commands().iter().all(|c| *c == 0.0));
    control_step(&mut s);
    assert!(s.sensors().joint_torque.iter().all(|t| t.is_finite()));
}

#[test]
fn lying_pose_rests_on_the_torso() {
    let mut s = sim(physics());
    s.reset(InitialPose::Lying, 0.0, 0);
    run_for(&mut s, 0.5);
    let h = torso_height(&s);
    assert!(h < 0.04, "torso at {h} m when lying");
    assert!(tilt_degrees(&s) < 5.0);
}

#[test]
fn same_commands_give_bit_identical_states() {
    fn episode(s: &mut Simulation, seed: u64) -> Vec<bits::State> {
        s.reset(InitialPose::Lying, 0.1, seed);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut states = Vec::new();
        for _ in 0..100 {
            let commands: [f32; NUM_JOINTS] = std::array::from_fn(|_| rng.random_range(-1.5..=1.5));
            s.set_commands(&commands);
            control_step(s);
            states.push(bits::State::from(s.sensors()));
        }
        states
    }
    let mut a = sim(physics());
    let mut b = sim(physics());
    let first = episode(&mut a, 42);
    assert_eq!(first, episode(&mut b, 42), "two simulations diverged");
    assert_eq!(
        first,
        episode(&mut a, 42),
        "a reset simulation diverged from a fresh one"
    );
    assert_ne!(first, episode(&mut a, 43), "the seed must matter");
}

/// Bit patterns of a sensor state, so that equality is exact (and NaN equals itself).
mod bits {
    #[derive(Debug, PartialEq, Eq)]
    pub struct State(Vec<u32>);
    impl From<&sim_server::SensorState> for State {
        fn from(s: &sim_server::SensorState) -> Self {
            let v = s
                .joint_angle
                .iter()
                .chain(&s.joint_velocity)
                .chain(&s.joint_torque)
                .chain(&s.foot_force)
                .chain(&s.torso_position)
                .chain(&s.torso_quaternion)
                .chain(&s.torso_linear_velocity)
                .chain(&s.torso_angular_velocity)
                .map(|x| x.to_bits())
                .collect();
            State(v)
        }
    }
}

#[test]
fn bad_models_are_refused_with_file_and_element() {
    let missing = RobotModel::from_urdf_file(Path::new("/nonexistent/robot.urdf")).unwrap_err();
    assert!(matches!(missing, ModelError::Read { .. }));
    assert!(
        missing.to_string().contains("/nonexistent/robot.urdf"),
        "{missing}"
    );

    let malformed =
        RobotModel::from_urdf_str("<robot name=\"x\"><link name=\"a\">", Path::new("bad.urdf"))
            .unwrap_err();
    assert!(matches!(malformed, ModelError::Parse { .. }), "{malformed}");
    assert!(malformed.to_string().contains("bad.urdf"));

    let text = sim_server::model::PHANTOMX_URDF.replace("name=\"R3_tibia\"", "name=\"R3_knee\"");
    let e = RobotModel::from_urdf_str(&text, Path::new("knee.urdf")).unwrap_err();
    assert!(
        matches!(&e, ModelError::MissingJoint { joint, .. } if joint == "R3_tibia"),
        "{e}"
    );

    let text = sim_server::model::PHANTOMX_URDF.replacen(
        "<mass value=\"0.0666\"/>",
        "<mass value=\"-1\"/>",
        1,
    );
    let e = RobotModel::from_urdf_str(&text, Path::new("mass.urdf"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("mass.urdf") && e.contains("L1_coxa_link") && e.contains("mass"),
        "{e}"
    );
}

#[test]
fn check_model_command_reports_and_fails_on_bad_files() {
    let exe = env!("CARGO_BIN_EXE_sim-server");
    let ok = std::process::Command::new(exe)
        .arg("check-model")
        .output()
        .unwrap();
    assert!(ok.status.success());
    let text = String::from_utf8_lossy(&ok.stdout);
    assert!(
        text.contains("total mass") && text.contains("R3_tibia"),
        "{text}"
    );

    let dir = std::env::temp_dir().join(format!("check-model-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let bad = dir.join("broken.urdf");
    std::fs::write(&bad, "<robot><link name=").unwrap();
    let out = std::process::Command::new(exe)
        .args(["check-model", "--model"])
        .arg(&bad)
        .output()
        .unwrap();
    std::fs::remove_dir_all(&dir).ok();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("broken.urdf"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn a_blown_up_state_is_named_and_a_sound_one_is_not() {
    let mut s = sim(physics());
    s.reset(InitialPose::Lying, 0.0, 1);
    for _ in 0..500 {
        s.step();
        assert_eq!(s.sensors().blow_up(), None);
    }
    let sound = s.sensors().clone();
    let mut nan = sound.clone();
    nan.joint_velocity[4] = f32::NAN;
    assert_eq!(
        nan.blow_up().as_deref(),
        Some("joint velocity[4] is NaN"),
        "a non-finite value"
    );
    let mut fallen = sound.clone();
    fallen.torso_position[2] = -438.8;
    assert!(fallen.blow_up().unwrap().contains("-438.8"));
    let mut flung = sound;
    flung.torso_linear_velocity = [80.0, 0.0, 0.0];
    assert!(flung.blow_up().unwrap().contains("80.0 m/s"));
}

#[test]
fn a_servo_at_its_speed_limit_runs_smoothly_and_feet_rest_on_the_ground() {
    // The targets are `Fidelity::shortfalls`' (which `sim-server bench --levers` reports for
    // other settings): chatter ≤ 0.1 rad/s, peak ≤ 1.02 × no-load speed, plateau > 4.5 rad/s
    // (at its limit the femur runs at most 10 % below the load line), feet and torso ≤ 0.3 mm
    // deep.
    let f = sim_server::fidelity::measure(&physics(), &RobotModel::phantomx().unwrap());
    let missed = f.shortfalls();
    assert!(missed.is_empty(), "{missed:?}");
    assert!(f.velocity_plateau_rad_s > 4.5 && f.velocity_chatter_rad_s <= 0.1);
}

#[test]
fn the_joint_space_prediction_matches_the_simulation_without_rotor_inertia() {
    // Without a rotor (armature 0) where the rotor sits does not matter, and without gearbox
    // damping neither does how damping is integrated: the first-step velocities of a tibia
    // torque step must follow M Δq̇ = τ dt from the model's inertias. With the rotor,
    // `armature_transient_error` reports how far the link-based rotor is from it.
    let mut config = physics();
    config.servo.armature = 0.0;
    config.servo.damping = 0.0;
    let f = sim_server::fidelity::measure(&config, &RobotModel::phantomx().unwrap());
    assert!(
        f.armature_transient_error < 0.05,
        "simulated {:?}, predicted {:?}",
        f.armature_transient_simulated,
        f.armature_transient_predicted
    );
    assert!(f.armature_transient_predicted[0] > 1.0 && f.armature_transient_predicted[1] < 0.0);
}
