//! The simulation: the robot model built into a rapier3d world on a ground plane, stepped with
//! the AX-12A actuator model, and read out as a [`SensorState`].
//!
//! # Impulse joints, not multibody
//! The 18 revolute joints are rapier *impulse* joints (constraints between free bodies), not a
//! reduced-coordinate multibody. Measured on this robot at dt 1 ms on one core, a multibody
//! step costs 172 µs against 23 µs for impulse joints with the default solver settings below,
//! and with those settings the impulse joints pass every accuracy test in `tests/physics.rs`
//! (a joint holds a static load within 1e-3 rad for 2 s, a link accelerates at τ/I within
//! 1 %, limits hold under stall torque). The performance table in docs/simulator.md has the figures of
//! each setting and what it costs in accuracy.
//!
//! Solver settings: 2 substeps × `pgs_iterations` Gauss-Seidel passes, no relaxation pass, no
//! CCD, each joint's limit rows in the solver only while the joint is near its limit, and a
//! firm ground (`contact_frequency`, 200 Hz: a standing foot rests 0.08 mm deep).
//!
//! # Torque actuation
//! rapier has no joint-torque setter. An exact joint torque τ is applied as an equal and
//! opposite pair of body torques about the joint axis in world frame: `+τ·a` on the child
//! and `−τ·a` on the parent, after clearing last step's torques.
//!
//! # Servo dynamics
//! Each joint's torque comes from the AX-12A model in `actuator` (torque-speed limit, gearbox
//! damping, position loop). While the motor is on its torque-speed line (driving at its limit),
//! that line is the joint's velocity motor in the solver (a force-based damping towards ±ω₀),
//! so it is evaluated at the end-of-step speed and the joint runs at its limit smoothly; an
//! explicit clamp on the last step's speed overshot the no-load speed by 18 % and chattered by
//! 1.2 rad/s with a two-step period. Otherwise the torque is explicit, at the last step's speed.
//! Each joint carries the rotor's reflected inertia (`armature`) on its child link, as a real
//! servo's turns with the joint: without it the tibia's own inertia (~2e-4 kg·m²) would give
//! the motor a time constant below the physics step. On the link it also resists the parent's
//! rotation about the joint axis (see docs/simulator.md, *Physics fidelity*, for what that costs and
//! why the joint-coordinate form was not kept).

//! # DoF lock and disabled joints
//! A locked joint becomes a fixed joint at the angle it has when locked (its child frame is
//! re-based to that angle and all six axes are locked), so the solver holds it rigid; a
//! disabled joint gets no torque at all (limp).
//!
//! # Rough ground, faults and pushes
//! With a `[terrain]` heightfield the ground is a rapier heightfield built once from
//! [`shared::scenario::HeightGrid`] (parry's heightfields lie in their x–z plane, so it is turned
//! a quarter about X for this Z-up world); without one it is the half-space, as before. A reset
//! then places the robot's lowest point just above the highest ground under it. A weak leg's
//! servos give less stall torque ([`Simulation::set_torque_scale`]); a removed leg's links
//! leave the world ([`Simulation::remove_leg`]) and come back at the next reset; a push is a
//! force on the torso held until changed ([`Simulation::set_push`]).

//! # Determinism
//! `reset` builds a fresh world, so an episode depends only on its initial state and the
//! commands: the same sequence gives bit-identical states (no parallelism, no wall clock).

use crate::actuator::{Drive, Servo};
use crate::model::{Collision, RobotModel, Shape};
use crate::pose;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rapier3d::glamx::EulerRot;
use rapier3d::math::{Matrix, Pose, Rotation, Vector};
use rapier3d::prelude::*;
use shared::clock::SimTime;
use shared::config::Contact;
use shared::scenario::HeightGrid;
use shared::{
    Actuation, InitialPose, JOINTS_PER_LEG, Joint, LEG_COUNT, Leg, NUM_JOINTS, SimConfig,
};

/// How a joint is driven.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum JointMode {
    /// Driven by its command through the servo model.
    #[default]
    Active,
    /// Held rigid at the angle it had when locked (the paper's "DoF lock").
    Locked,
    /// Limp: no torque at all.
    Disabled,
}

/// Everything the simulator measures after a step. Arrays of 18 are in joint order
/// (`shared::topology`); vectors are in the world frame (Z up) unless said otherwise.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SensorState {
    /// Physics steps since the last reset.
    pub step: u64,
    /// Simulated seconds since the last reset.
    pub time: SimTime,
    pub joint_angle: [f32; NUM_JOINTS],
    pub joint_velocity: [f32; NUM_JOINTS],
    /// Torque applied to each joint during the last step (motor plus gearbox damping), N·m.
    pub joint_torque: [f32; NUM_JOINTS],
    /// Whether each foot (the tibia's collision shape) touches the ground.
    pub foot_contact: [bool; LEG_COUNT],
    /// Normal force of the ground on each foot, N.
    pub foot_force: [f32; LEG_COUNT],
    pub torso_position: [f32; 3],
    /// Torso orientation as a quaternion `[x, y, z, w]`.
    pub torso_quaternion: [f32; 4],
    /// Roll, pitch, yaw (rad) of the torso (Z-Y-X Euler angles).
    pub torso_rpy: [f32; 3],
    pub torso_linear_velocity: [f32; 3],
    pub torso_angular_velocity: [f32; 3],
}

/// Beyond these the state is a numerical blow-up, not motion: the robot is 0.1 m tall, weighs
/// 2 kg and its servos turn at 6 rad/s.
const MAX_TORSO_DISTANCE: f32 = 1000.0; // m, horizontal
const TORSO_HEIGHT_RANGE: std::ops::RangeInclusive<f32> = -1.0..=10.0; // m
const MAX_TORSO_SPEED: f32 = 50.0; // m/s
const MAX_ANGULAR_SPEED: f32 = 500.0; // rad/s, torso and joints

impl SensorState {
    /// The first non-finite or runaway value of the state, named, if the physics blew up.
    pub fn blow_up(&self) -> Option<String> {
        let norm = |v: &[f32; 3]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
        let named: [(&str, &[f32]); 8] = [
            ("joint angle", &self.joint_angle),
            ("joint velocity", &self.joint_velocity),
            ("joint torque", &self.joint_torque),
            ("foot force", &self.foot_force),
            ("torso position", &self.torso_position),
            ("torso orientation", &self.torso_quaternion),
            ("torso linear velocity", &self.torso_linear_velocity),
            ("torso angular velocity", &self.torso_angular_velocity),
        ];
        for (name, values) in named {
            if let Some(i) = values.iter().position(|v| !v.is_finite()) {
                return Some(format!("{name}[{i}] is {}", values[i]));
            }
        }
        let [x, y, z] = self.torso_position;
        if x.hypot(y) > MAX_TORSO_DISTANCE || !TORSO_HEIGHT_RANGE.contains(&z) {
            return Some(format!("the torso is at ({x:.1}, {y:.1}, {z:.1}) m"));
        }
        let speed = norm(&self.torso_linear_velocity);
        if speed > MAX_TORSO_SPEED {
            return Some(format!("the torso moves at {speed:.1} m/s"));
        }
        let spin = norm(&self.torso_angular_velocity);
        let joint = self.joint_velocity.iter().fold(0f32, |m, v| m.max(v.abs()));
        if spin.max(joint) > MAX_ANGULAR_SPEED {
            return Some(format!(
                "angular speed {:.0} rad/s (torso {spin:.0}, fastest joint {joint:.0})",
                spin.max(joint)
            ));
        }
        None
    }
}

/// Distance from the ground of the lowest point when a pose is placed at reset, m.
const DROP_CLEARANCE: f32 = 1e-3;

/// Clearance of the lowest point when the torso is pinned (`fixed_torso`), m.
const TEST_STAND_CLEARANCE: f32 = 0.3;

/// Distance from a joint limit (rad) within which its constraint rows are solved, on top of
/// twice the distance the joint turns in one step.
const LIMIT_MARGIN: f32 = 0.05;

/// Collision groups: the robot's shapes touch the ground only, never each other.
const ROBOT: Group = Group::GROUP_1;
const GROUND: Group = Group::GROUP_2;

/// A simulated hexapod. Build with [`Simulation::new`], start an episode with
/// [`Simulation::reset`], then [`Simulation::set_commands`] and [`Simulation::step`].
pub struct Simulation {
    config: SimConfig,
    model: RobotModel,
    /// Each joint's servo (a weak leg's give less torque).
    servos: [Servo; NUM_JOINTS],
    /// The heightfield and its heights, if the ground is not flat.
    terrain: Option<(SharedShape, HeightGrid)>,
    /// Legs whose links are gone until the next reset.
    removed: [bool; LEG_COUNT],
    /// The force on the torso, N (world frame).
    push: Vector,
    world: PhysicsWorld,
    bodies: Vec<RigidBodyHandle>,
    joints: Vec<ImpulseJointHandle>,
    feet: [ColliderHandle; LEG_COUNT],
    ground: ColliderHandle,
    /// Rotation of each joint frame in its parent link frame, and the axis in that frame.
    joint_frames: Vec<(Rotation, Vector)>,
    commands: [f32; NUM_JOINTS],
    modes: [JointMode; NUM_JOINTS],
    /// Whether each joint's limit constraint is in the solver (only near the limit).
    limit_active: [bool; NUM_JOINTS],
    /// Each joint's drive in the last step (its torque is read at the end-of-step speed).
    drives: [Drive; NUM_JOINTS],
    /// Each joint's motor in the solver: damping and target speed (zero damping: none).
    motors: [(f32, f32); NUM_JOINTS],
    sensors: SensorState,
    rejected_commands: u64,
}

impl Simulation {
    /// Builds the simulation and resets it to `standing`.
    pub fn new(config: SimConfig, model: RobotModel) -> Simulation {
        let servo = Servo::from(&config.servo);
        let joint_frames = model
            .joints
            .iter()
            .map(|j| (j.origin.rotation, j.axis))
            .collect();
        let mut sim = Simulation {
            config,
            model,
            servos: [servo; NUM_JOINTS],
            terrain: None,
            removed: [false; LEG_COUNT],
            push: Vector::ZERO,
            world: PhysicsWorld::default(),
            bodies: Vec::new(),
            joints: Vec::new(),
            feet: [ColliderHandle::invalid(); LEG_COUNT],
            ground: ColliderHandle::invalid(),
            joint_frames,
            commands: [0.0; NUM_JOINTS],
            modes: [JointMode::Active; NUM_JOINTS],
            limit_active: [true; NUM_JOINTS],
            drives: [Drive::default(); NUM_JOINTS],
            motors: [(0.0, 0.0); NUM_JOINTS],
            sensors: SensorState::default(),
            rejected_commands: 0,
        };
        sim.reset_to_angles(&pose::joint_angles(InitialPose::Standing));
        sim
    }

    /// The same simulation on the ground `grid` (None: flat), reset to `standing`.
    pub fn with_terrain(mut self, grid: Option<HeightGrid>) -> Simulation {
        self.set_terrain(grid);
        self.reset_to_angles(&pose::joint_angles(InitialPose::Standing));
        self
    }

    /// The ground from the next reset on: `grid` (None: flat).
    pub fn set_terrain(&mut self, grid: Option<HeightGrid>) {
        self.terrain = grid.map(|g| (heightfield(&g), g));
    }

    /// The ground's heights, if not flat.
    pub fn terrain(&self) -> Option<&HeightGrid> {
        self.terrain.as_ref().map(|(_, g)| g)
    }

    pub fn config(&self) -> &SimConfig {
        &self.config
    }

    pub fn model(&self) -> &RobotModel {
        &self.model
    }

    /// The latest sensor readings.
    pub fn sensors(&self) -> &SensorState {
        &self.sensors
    }

    /// How many non-finite commands were rejected (replaced by zero torque) since creation.
    pub fn rejected_commands(&self) -> u64 {
        self.rejected_commands
    }

    /// Starts an episode from `pose`, each joint angle moved by a uniform random offset in
    /// `[-perturbation, perturbation]` rad drawn from `seed` (and kept within the joint's limits).
    /// Commands are zeroed; joint modes are kept and re-applied at the new angles.
    pub fn reset(&mut self, pose: InitialPose, perturbation: f32, seed: u64) {
        let mut angles = pose::joint_angles(pose);
        if perturbation > 0.0 {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            for (q, j) in angles.iter_mut().zip(&self.model.joints) {
                *q = (*q + rng.random_range(-perturbation..=perturbation)).clamp(j.lower, j.upper);
            }
        }
        self.reset_to_angles(&angles);
    }

    /// Starts an episode with the given joint angles, at rest, the lowest point of the robot
    /// just above the ground.
    pub fn reset_to_angles(&mut self, angles: &[f32; NUM_JOINTS]) {
        let link_poses = self.model.link_poses(angles);
        let lowest = lowest_point_of(&self.model, &link_poses);
        // A pinned torso is a test stand: held high enough that no leg reaches the ground.
        let clearance = if self.config.fixed_torso {
            TEST_STAND_CLEARANCE
        } else {
            DROP_CLEARANCE
        };
        let ground_top = self.ground_under(&link_poses);
        let lift = Pose::from_translation(Vector::new(0.0, 0.0, ground_top + clearance - lowest));
        let (mut world, ground) = new_world(&self.config, self.terrain.as_ref().map(|t| &t.0));
        let inertia = link_inertias(&self.model, self.config.servo.armature);

        // The foot is the (first) collision shape of each leg's last link.
        let foot_links: [usize; LEG_COUNT] =
            std::array::from_fn(|leg| self.model.joints[leg * 3 + 2].child);
        let mut bodies = Vec::with_capacity(self.model.links.len());
        for (i, (link, pose)) in self.model.links.iter().zip(&link_poses).enumerate() {
            let builder = if i == 0 && self.config.fixed_torso {
                RigidBodyBuilder::fixed()
            } else {
                RigidBodyBuilder::dynamic()
            };
            let mass = MassProperties::with_inertia_matrix(link.com, link.mass, inertia[i]);
            let body = world.bodies.insert(
                builder
                    .pose(lift * *pose)
                    .additional_mass_properties(mass)
                    .can_sleep(false),
            );
            // Only the torso and the last link of each leg (the foot) touch the ground, unless
            // configured otherwise: the inner leg links cannot reach it in any pose the tasks use.
            let touches = match self.config.contact {
                Contact::AllLinks => true,
                Contact::TorsoAndFeet => i == 0 || foot_links.contains(&i),
            };
            for c in link.collisions.iter().filter(|_| touches) {
                insert_robot_collider(&mut world, collider_of(c), body, self.config.friction);
            }
            bodies.push(body);
        }
        let joints = insert_joints(&mut world, &self.model, &bodies);

        let feet = foot_links.map(|link| world.bodies[bodies[link]].colliders()[0]);

        self.world = world;
        self.bodies = bodies;
        self.joints = joints;
        self.feet = feet;
        self.ground = ground;
        self.removed = [false; LEG_COUNT];
        self.push = Vector::ZERO;
        self.commands = [0.0; NUM_JOINTS];
        self.limit_active = [true; NUM_JOINTS];
        self.motors = [(0.0, 0.0); NUM_JOINTS];
        self.sensors = SensorState::default();
        // Collision detection without time passing, so that contacts are known at step 0.
        self.world.integration_parameters.dt = 0.0;
        self.world.step();
        self.world.integration_parameters.dt = self.config.dt as f32;
        self.read_sensors(SimTime::ZERO);
        let modes = self.modes;
        for (i, mode) in modes.into_iter().enumerate() {
            self.apply_mode(i, mode);
        }
    }

    /// Sets the command of every joint: torques (N·m) in `torque` actuation, target angles
    /// (rad) in `position` actuation. Non-finite values are rejected: counted, logged, and
    /// replaced by zero torque (in position mode, by holding the current angle).
    pub fn set_commands(&mut self, commands: &[f32; NUM_JOINTS]) {
        for (i, &c) in commands.iter().enumerate() {
            self.commands[i] = if c.is_finite() {
                c
            } else {
                self.rejected_commands += 1;
                if self.rejected_commands.is_power_of_two() {
                    tracing::warn!(joint = %self.model.joints[i].name, value = c, total = self.rejected_commands, "non-finite joint command rejected");
                }
                match self.config.actuation {
                    Actuation::Torque => 0.0,
                    Actuation::Position => self.sensors.joint_angle[i],
                }
            };
        }
    }

    /// The current command of every joint.
    pub fn commands(&self) -> &[f32; NUM_JOINTS] {
        &self.commands
    }

    /// Sets how `joint` is driven. Locking holds the joint at its current angle.
    pub fn set_joint_mode(&mut self, joint: Joint, mode: JointMode) {
        self.modes[joint.index()] = mode;
        self.apply_mode(joint.index(), mode);
    }

    pub fn joint_mode(&self, joint: Joint) -> JointMode {
        self.modes[joint.index()]
    }

    fn apply_mode(&mut self, joint: usize, mode: JointMode) {
        let align = Rotation::from_rotation_arc(Vector::X, self.model.joints[joint].axis);
        let q = self.sensors.joint_angle[joint];
        let Some(j) = self.world.impulse_joints.get_mut(self.joints[joint], true) else {
            return;
        };
        match mode {
            // Re-base the child frame so that the current angle is the joint's zero, then lock
            // all six axes: the solver holds it as a fixed joint.
            JointMode::Locked => {
                j.data.locked_axes = JointAxesMask::LOCKED_FIXED_AXES;
                j.data
                    .set_local_frame2(Pose::from_rotation(align * Rotation::from_rotation_x(-q)));
            }
            JointMode::Active | JointMode::Disabled => {
                j.data.locked_axes = JointAxesMask::LOCKED_REVOLUTE_AXES;
                j.data.set_local_frame2(Pose::from_rotation(align));
            }
        }
    }

    /// One physics step of `dt`: actuator torques from the commands, then rapier.
    pub fn step(&mut self) {
        let dt = self.config.dt;
        for &b in &self.bodies {
            if let Some(body) = self.world.bodies.get_mut(b) {
                body.reset_torques(false);
            }
        }
        for i in 0..NUM_JOINTS {
            if self.removed[i / JOINTS_PER_LEG] {
                continue;
            }
            let q = self.sensors.joint_angle[i];
            let omega = self.sensors.joint_velocity[i];
            let drive = match self.modes[i] {
                JointMode::Locked | JointMode::Disabled => Drive::default(),
                JointMode::Active => {
                    let command = match self.config.actuation {
                        Actuation::Torque => self.commands[i],
                        Actuation::Position => {
                            self.servos[i].position_command(self.commands[i], q, omega)
                        }
                    };
                    self.servos[i].drive(command, omega)
                }
            };
            // On the motor's torque-speed line the drive goes to the solver, evaluated at the
            // end-of-step speed; otherwise it is a torque at the last step's speed.
            let on_line = drive.damping > self.servos[i].damping;
            self.set_joint_motor(i, if on_line { drive } else { Drive::default() });
            let explicit = if on_line { 0.0 } else { drive.torque(omega) };
            self.drives[i] = if on_line {
                drive
            } else {
                Drive {
                    explicit,
                    ..Drive::default()
                }
            };
            if explicit != 0.0 {
                let j = &self.model.joints[i];
                let (parent, child) = (self.bodies[j.parent], self.bodies[j.child]);
                let (frame, axis) = self.joint_frames[i];
                let axis_world = *self.world.bodies[parent].rotation() * (frame * axis);
                self.world.bodies[child].add_torque(axis_world * explicit, false);
                self.world.bodies[parent].add_torque(-axis_world * explicit, false);
            }
        }
        self.update_limit_rows();
        self.world.step();
        self.sensors.step += 1;
        self.read_sensors(self.sensors.time.plus_secs(dt));
        for i in 0..NUM_JOINTS {
            self.sensors.joint_torque[i] = match self.modes[i] {
                _ if self.removed[i / JOINTS_PER_LEG] => 0.0,
                JointMode::Active => self.drives[i].torque(self.sensors.joint_velocity[i]),
                JointMode::Locked | JointMode::Disabled => 0.0,
            };
        }
    }

    /// The joint's velocity motor: `drive`'s damping towards its target speed, solved with the
    /// constraints (none when its damping is zero). It is touched only when it changes, which
    /// keeps the solver's joint assembly from one step to the next.
    fn set_joint_motor(&mut self, joint: usize, drive: Drive) {
        let motor = (drive.damping, drive.target_velocity);
        if motor == self.motors[joint] {
            return;
        }
        self.motors[joint] = motor;
        let Some(j) = self.world.impulse_joints.get_mut(self.joints[joint], false) else {
            return;
        };
        if drive.damping > 0.0 {
            j.data
                .set_motor(
                    JointAxis::AngX,
                    0.0,
                    drive.target_velocity,
                    0.0,
                    drive.damping,
                )
                .set_motor_model(JointAxis::AngX, MotorModel::ForceBased)
                .set_motor_max_force(JointAxis::AngX, Real::MAX);
        } else {
            j.data.motor_axes.set(JointAxesMask::ANG_X, false);
        }
    }

    /// Keeps a joint's limit constraint in the solver only while the joint is within reach of
    /// its limit this step: the rows of a limit far away cost solver time and do nothing.
    fn update_limit_rows(&mut self) {
        let dt = self.config.dt as f32;
        for i in 0..NUM_JOINTS {
            if self.removed[i / JOINTS_PER_LEG] {
                continue;
            }
            let j = &self.model.joints[i];
            let q = self.sensors.joint_angle[i];
            let reach = LIMIT_MARGIN + 2.0 * self.sensors.joint_velocity[i].abs() * dt;
            let near = q < j.lower + reach || q > j.upper - reach;
            if near != self.limit_active[i] {
                self.limit_active[i] = near;
                if let Some(joint) = self.world.impulse_joints.get_mut(self.joints[i], false) {
                    joint.data.limit_axes.set(JointAxesMask::ANG_X, near);
                }
            }
        }
    }

    fn read_sensors(&mut self, time: SimTime) {
        let s = &mut self.sensors;
        s.time = time;
        for (i, j) in self.model.joints.iter().enumerate() {
            if self.removed[i / JOINTS_PER_LEG] {
                (s.joint_angle[i], s.joint_velocity[i]) = (0.0, 0.0);
                continue;
            }
            let parent = &self.world.bodies[self.bodies[j.parent]];
            let child = &self.world.bodies[self.bodies[j.child]];
            let (frame, axis) = self.joint_frames[i];
            let joint_rot = *parent.rotation() * frame;
            let rel = joint_rot.inverse() * *child.rotation();
            let rel = if rel.w < 0.0 { -rel } else { rel };
            s.joint_angle[i] = 2.0 * Vector::new(rel.x, rel.y, rel.z).dot(axis).atan2(rel.w);
            s.joint_velocity[i] = (child.angvel() - parent.angvel()).dot(joint_rot * axis);
        }
        let inv_dt = if self.config.dt > 0.0 {
            1.0 / self.config.dt as f32
        } else {
            0.0
        };
        for (leg, &foot) in self.feet.iter().enumerate() {
            if self.removed[leg] {
                (s.foot_contact[leg], s.foot_force[leg]) = (false, 0.0);
                continue;
            }
            let pair = self.world.narrow_phase.contact_pair(self.ground, foot);
            s.foot_contact[leg] = pair.is_some_and(|p| p.has_any_active_contact());
            s.foot_force[leg] = pair.map_or(0.0, |p| p.total_impulse_magnitude() * inv_dt);
        }
        let torso = &self.world.bodies[self.bodies[0]];
        let r = *torso.rotation();
        let (yaw, pitch, roll) = r.to_euler(EulerRot::ZYX);
        s.torso_position = torso.translation().to_array();
        s.torso_quaternion = r.to_array();
        s.torso_rpy = [roll, pitch, yaw];
        s.torso_linear_velocity = torso.linvel().to_array();
        s.torso_angular_velocity = torso.angvel().to_array();
    }

    /// Torso height of the `standing` pose at rest on flat ground, m: the goal of stand-up.
    pub fn standing_height(model: &RobotModel) -> f32 {
        -lowest_point_of(
            model,
            &model.link_poses(&pose::joint_angles(InitialPose::Standing)),
        )
    }

    /// World pose of link `link` (index into the model's links).
    pub fn link_pose(&self, link: usize) -> Pose {
        *self.world.bodies[self.bodies[link]].position()
    }

    /// Lowest Z of the collision shapes of link `link` (negative: below the ground), m.
    pub fn lowest_point_of_link(&self, link: usize) -> f32 {
        let pose = self.link_pose(link);
        self.model.links[link]
            .collisions
            .iter()
            .map(|c| lowest_point(&(pose * c.origin), &c.shape))
            .fold(f32::INFINITY, f32::min)
    }

    /// World position and unit axis of `joint`.
    pub fn joint_axis(&self, joint: Joint) -> (Vector, Vector) {
        let joint = joint.index();
        let j = &self.model.joints[joint];
        let parent = self.link_pose(j.parent);
        let (frame, axis) = self.joint_frames[joint];
        (
            (parent * j.origin).translation,
            parent.rotation * (frame * axis),
        )
    }

    /// Total kinetic energy of the robot, J (a cheap check that a state is at rest).
    pub fn kinetic_energy(&self) -> f32 {
        self.bodies
            .iter()
            .filter_map(|&b| self.world.bodies.get(b))
            .map(|b| b.kinetic_energy())
            .sum()
    }

    /// The robot's mass and linear momentum (what is left of it), kg and kg·m/s.
    pub fn momentum(&self) -> (f32, Vector) {
        (self.bodies.iter())
            .filter_map(|&b| self.world.bodies.get(b))
            .fold((0.0, Vector::ZERO), |(m, p), b| {
                (m + b.mass(), p + b.linvel() * b.mass())
            })
    }

    /// Makes `joint`'s servo give `scale` of its stall torque (1: the configured servo).
    pub fn set_torque_scale(&mut self, joint: Joint, scale: f32) {
        let mut servo = Servo::from(&self.config.servo);
        servo.stall_torque *= scale;
        self.servos[joint.index()] = servo;
    }

    /// Takes `leg`'s links (coxa, femur, tibia) and their joints out of the world until the
    /// next reset. Its joints then read 0, its foot never touches.
    pub fn remove_leg(&mut self, leg: Leg) {
        let at = leg.index();
        if std::mem::replace(&mut self.removed[at], true) {
            return;
        }
        for joint in at * JOINTS_PER_LEG..(at + 1) * JOINTS_PER_LEG {
            let link = self.model.joints[joint].child;
            self.world.remove_body(self.bodies[link]);
        }
        self.read_sensors(self.sensors.time);
    }

    /// Whether `leg`'s links are gone.
    pub fn leg_removed(&self, leg: Leg) -> bool {
        self.removed[leg.index()]
    }

    /// Holds a force of `left_n` N on the torso's centre of mass, horizontal and across the
    /// torso's heading (positive: to its left), until changed or the next reset.
    pub fn set_push(&mut self, left_n: f32) {
        let torso = &mut self.world.bodies[self.bodies[0]];
        let side = *torso.rotation() * Vector::Y;
        let across = Vector::new(side.x, side.y, 0.0).normalize_or_zero();
        let force = across * left_n;
        if force == self.push {
            return;
        }
        torso.reset_forces(true);
        torso.add_force(force, true);
        self.push = force;
    }

    /// The highest ground under the robot's links at `link_poses` (torso frame at the origin),
    /// m; 0 on flat ground.
    fn ground_under(&self, link_poses: &[Pose]) -> f32 {
        let Some((_, grid)) = &self.terrain else {
            return 0.0;
        };
        // Every link's origin, and a margin for the shapes around it.
        const MARGIN: f32 = 0.06;
        let (lo, hi) = link_poses.iter().fold(
            ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]),
            |(lo, hi), p| {
                let t = p.translation;
                (
                    [lo[0].min(t.x), lo[1].min(t.y)],
                    [hi[0].max(t.x), hi[1].max(t.y)],
                )
            },
        );
        grid.highest_in(
            [lo[0] - MARGIN, lo[1] - MARGIN],
            [hi[0] + MARGIN, hi[1] + MARGIN],
        )
    }
}

/// The rapier heightfield of `grid`, in parry's x–z convention: local x is world X, local z is
/// world −Y, and heights are along local y (world Z, once the collider is turned a quarter
/// about X). Row `i` of parry's array is at world `y = −z_at(i)`, so it takes grid row
/// `n − 1 − i`.
fn heightfield(grid: &HeightGrid) -> SharedShape {
    use rapier3d::parry::shape::HeightFieldFlags;
    use rapier3d::parry::utils::Array2;
    let n = grid.n;
    let mut data = Vec::with_capacity(n * n);
    // Column-major: column j (world x index) holds rows i = 0..n.
    for ix in 0..n {
        for i in 0..n {
            data.push(grid.height(ix, n - 1 - i));
        }
    }
    let size = grid.size();
    SharedShape::heightfield_with_flags(
        Array2::new(n, n, data),
        Vector::new(size, 1.0, size),
        HeightFieldFlags::FIX_INTERNAL_EDGES,
    )
}

/// An empty world with the solver settings of `config` and the ground: `terrain`'s heightfield
/// or, without one, the half-space below z = 0.
fn new_world(config: &SimConfig, terrain: Option<&SharedShape>) -> (PhysicsWorld, ColliderHandle) {
    let mut world = PhysicsWorld {
        gravity: Vector::new(0.0, 0.0, -config.gravity),
        ..PhysicsWorld::default()
    };
    let params = &mut world.integration_parameters;
    params.dt = config.dt as f32;
    params.num_solver_iterations = config.solver_iterations;
    params.num_internal_pgs_iterations = config.pgs_iterations;
    params.num_internal_stabilization_iterations = config.stabilization_iterations;
    // Nothing on this robot moves fast enough to tunnel through the ground in 1 ms
    // (a foot would need > 10 m/s): no continuous collision detection.
    params.max_ccd_substeps = 0;
    // The ground is the only fixed body the robot touches.
    params.static_contact_softness =
        SpringCoefficients::new(config.contact_frequency, config.contact_damping_ratio);
    let shape = match terrain {
        Some(field) => {
            ColliderBuilder::new(field.clone()).rotation(Vector::X * std::f32::consts::FRAC_PI_2)
        }
        None => ColliderBuilder::new(SharedShape::halfspace(Vector::Z)),
    };
    let ground = world
        .colliders
        .insert(
            shape
                .friction(config.friction)
                .collision_groups(InteractionGroups::new(
                    GROUND,
                    ROBOT,
                    InteractionTestMode::And,
                )),
        );
    (world, ground)
}

/// Each link's inertia with the servos' rotors. The rotor inertia, reflected through the
/// gearbox, turns with the joint: it adds `armature · a aᵀ` to the child link's inertia (a: the
/// joint axis in the child frame). On the link it also resists the parent's rotation about that
/// axis, which a rotor on the joint coordinate would not (see docs/simulator.md, *Physics fidelity*).
fn link_inertias(model: &RobotModel, armature: f32) -> Vec<Matrix> {
    let mut inertia: Vec<Matrix> = model
        .links
        .iter()
        .map(|l| Matrix::from_cols_array_2d(&l.inertia))
        .collect();
    for j in &model.joints {
        let a = j.axis;
        inertia[j.child] += Matrix::from_cols(a * a.x, a * a.y, a * a.z) * armature;
    }
    inertia
}

/// The collider of a URDF collision shape, at its origin in the link frame.
fn collider_of(c: &Collision) -> ColliderBuilder {
    match c.shape {
        Shape::Box { half_extents: h } => {
            ColliderBuilder::new(SharedShape::cuboid(h.x, h.y, h.z)).position(c.origin)
        }
        Shape::Sphere { radius } => {
            ColliderBuilder::new(SharedShape::ball(radius)).position(c.origin)
        }
        Shape::Capsule {
            radius,
            half_length,
        } => ColliderBuilder::new(SharedShape::capsule_z(half_length, radius)).position(c.origin),
        Shape::Cylinder {
            radius,
            half_length,
        } => {
            // rapier's cylinders are along Y; URDF's along Z.
            let to_z = Pose::from_rotation(Rotation::from_rotation_x(std::f32::consts::FRAC_PI_2));
            ColliderBuilder::new(SharedShape::cylinder(half_length, radius))
                .position(c.origin * to_z)
        }
    }
}

/// The model's revolute joints between `bodies`, with their limits.
fn insert_joints(
    world: &mut PhysicsWorld,
    model: &RobotModel,
    bodies: &[RigidBodyHandle],
) -> Vec<ImpulseJointHandle> {
    let mut joints = Vec::with_capacity(NUM_JOINTS);
    for j in &model.joints {
        let align = Rotation::from_rotation_arc(Vector::X, j.axis);
        let joint = RevoluteJointBuilder::new(Vector::X)
            .contacts_enabled(false)
            .limits([j.lower, j.upper])
            .build();
        let mut generic: GenericJoint = joint.into();
        generic
            .set_local_frame1(j.origin * Pose::from_rotation(align))
            .set_local_frame2(Pose::from_rotation(align));
        joints.push(
            world
                .impulse_joints
                .insert(bodies[j.parent], bodies[j.child], generic, true),
        );
    }
    joints
}

fn insert_robot_collider(
    world: &mut PhysicsWorld,
    builder: ColliderBuilder,
    body: RigidBodyHandle,
    friction: f32,
) {
    // Mass and inertia come from the URDF's <inertial>, so the shapes carry none.
    let collider =
        builder
            .density(0.0)
            .friction(friction)
            .collision_groups(InteractionGroups::new(
                ROBOT,
                GROUND,
                InteractionTestMode::And,
            ));
    world
        .colliders
        .insert_with_parent(collider, body, &mut world.bodies);
}

/// Lowest Z of all collision shapes of `model` with its links at `link_poses` (torso frame).
fn lowest_point_of(model: &RobotModel, link_poses: &[Pose]) -> f32 {
    model
        .links
        .iter()
        .zip(link_poses)
        .flat_map(|(link, pose)| {
            link.collisions
                .iter()
                .map(move |c| lowest_point(&(*pose * c.origin), &c.shape))
        })
        .fold(f32::INFINITY, f32::min)
}

/// Lowest Z of `shape` placed at `pose`.
fn lowest_point(pose: &Pose, shape: &Shape) -> f32 {
    let centre = pose.translation.z;
    let r = pose.rotation;
    match *shape {
        Shape::Box { half_extents: h } => {
            let extent: f32 = [Vector::X * h.x, Vector::Y * h.y, Vector::Z * h.z]
                .iter()
                .map(|v| (r * *v).z.abs())
                .sum();
            centre - extent
        }
        Shape::Sphere { radius } => centre - radius,
        Shape::Capsule {
            radius,
            half_length,
        }
        | Shape::Cylinder {
            radius,
            half_length,
        } => centre - (r * Vector::Z * half_length).z.abs() - radius,
    }
}
