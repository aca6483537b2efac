//! What the servos do not measure, estimated from what they do: which feet stand (the femur
//! and tibia servos' loads), the torso's height, roll and pitch (a plane through the standing feet, by
//! forward kinematics of the URDF model, on flat ground), and its travel and heading (leg
//! odometry: the standing feet move backwards under a torso that moves forwards, and turn
//! the other way under a torso that turns; the heading drifts with the feet's slip, as
//! odometry does, so it is the heading since the episode began). A robot that carries an IMU
//! (`controller.imu`, `hardware.imu_id`) gives its roll, pitch and heading instead: the ground
//! plane is then the one across the IMU's up through the standing feet, and [`ImuError`] is
//! what such an IMU gets wrong. Nothing here allocates.
//!
//! `servo-bus` runs it on the robot's servo readings; a controller that acts on what the robot
//! measures (`controller.observe = "robot"`) runs the same code on the simulated servos'
//! angles and loads, so that it trains on the estimate's own errors.

use crate::{Pose, RobotModel, Rotation, Vector};
use shared::{JOINTS_PER_LEG, LEG_COUNT, NUM_JOINTS};

/// The estimate of one step.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Estimate {
    /// Height of the torso frame above the ground plane, m.
    pub height: f32,
    pub roll: f32,
    pub pitch: f32,
    pub contact: [bool; LEG_COUNT],
    /// Normal force on each standing foot, N: the femur's load over its lever.
    pub foot_force: [f32; LEG_COUNT],
    /// Travel since the episode began, m (x, y; z is the height).
    pub position: [f32; 3],
    /// Torso velocity in its own heading frame, m/s.
    pub velocity: [f32; 3],
    /// Heading since the episode began, rad (leg odometry).
    pub yaw: f32,
    /// Roll, pitch and yaw rates, rad/s.
    pub angular_velocity: [f32; 3],
    /// `[x, y, z, w]` of roll, pitch and yaw.
    pub quaternion: [f32; 4],
}

/// The estimator: the legs' kinematics and the last step's feet.
pub struct Estimator {
    /// Each leg's three joints: origin in the parent link and axis.
    joints: [(Pose, Vector); NUM_JOINTS],
    /// Each foot's tip in its tibia's frame.
    tips: [Vector; LEG_COUNT],
    stall_torque: f32,
    contact_load: f32,
    dt: f32,
    last: Option<([Vector; LEG_COUNT], [bool; LEG_COUNT], f32, f32)>,
    position: [f32; 2],
    yaw: f32,
    /// The IMU's heading at the episode's first read (its heading is since it powered on).
    imu_yaw0: Option<f32>,
}

impl Estimator {
    /// For `model`, servos of `stall_torque` N·m, a foot standing when its femur's and tibia's
    /// loads add up to more than `contact_load` (shares of the maximum torque), one estimate
    /// every `dt` s.
    pub fn new(model: &RobotModel, stall_torque: f32, contact_load: f32, dt: f32) -> Estimator {
        let feet = model.feet();
        Estimator {
            joints: std::array::from_fn(|j| (model.joints[j].origin, model.joints[j].axis)),
            tips: std::array::from_fn(|l| feet[l].1),
            stall_torque,
            contact_load,
            dt,
            last: None,
            position: [0.0; 2],
            yaw: 0.0,
            imu_yaw0: None,
        }
    }

    /// A new episode: travel and heading from zero.
    pub fn reset(&mut self) {
        self.last = None;
        self.position = [0.0; 2];
        self.yaw = 0.0;
        self.imu_yaw0 = None;
    }

    /// Each foot in the torso frame, and each femur joint's position.
    pub fn feet(&self, angles: &[f32; NUM_JOINTS]) -> ([Vector; LEG_COUNT], [Vector; LEG_COUNT]) {
        let mut hips = [Vector::ZERO; LEG_COUNT];
        let feet = std::array::from_fn(|leg| {
            let mut pose = Pose::IDENTITY;
            for k in 0..JOINTS_PER_LEG {
                let j = leg * JOINTS_PER_LEG + k;
                let (origin, axis) = self.joints[j];
                pose =
                    pose * origin * Pose::from_rotation(Rotation::from_axis_angle(axis, angles[j]));
                if k == 1 {
                    hips[leg] = pose * Vector::ZERO;
                }
            }
            pose * self.tips[leg]
        });
        (feet, hips)
    }

    /// The estimate from one read of the servos: their angles (rad) and loads (signed shares
    /// of the stall torque), with the travel since the episode began.
    pub fn update(&mut self, angle: &[f32; NUM_JOINTS], load: &[f32; NUM_JOINTS]) -> Estimate {
        self.update_with(angle, load, None)
    }

    /// [`Estimator::update`] on a robot with an IMU: its roll, pitch and heading (rad, the
    /// heading since it powered on) replace the feet's tilt and the odometry's turn.
    pub fn update_with(
        &mut self,
        angle: &[f32; NUM_JOINTS],
        load: &[f32; NUM_JOINTS],
        imu: Option<[f32; 3]>,
    ) -> Estimate {
        let (feet, mut e) = self.standing_with(angle, load, imu.map(|[r, p, _]| [r, p]));
        let mut turn = 0.0;
        if let Some((before, was, roll, pitch)) = self.last {
            let planted: [bool; LEG_COUNT] = std::array::from_fn(|l| was[l] && e.contact[l]);
            let (shift, turned) = planted_motion(&before, &feet, &planted);
            if let Some(shift) = shift {
                let v = -shift / self.dt;
                e.velocity = [v.x, v.y, 0.0];
            }
            // The planted feet turn one way in the torso's frame as the torso turns the other.
            turn = -turned.unwrap_or(0.0);
            if let (Some([_, _, yaw]), Some(yaw0)) = (imu, self.imu_yaw0) {
                turn = wrap(wrap(yaw - yaw0) - self.yaw);
            }
            e.angular_velocity = [
                (e.roll - roll) / self.dt,
                (e.pitch - pitch) / self.dt,
                turn / self.dt,
            ];
        }
        // Travel in the frame of the episode's first heading.
        if let Some([_, _, yaw]) = imu {
            self.imu_yaw0.get_or_insert(yaw);
        }
        let (sin, cos) = (self.yaw + 0.5 * turn).sin_cos();
        self.position[0] += (cos * e.velocity[0] - sin * e.velocity[1]) * self.dt;
        self.position[1] += (sin * e.velocity[0] + cos * e.velocity[1]) * self.dt;
        self.yaw = wrap(self.yaw + turn);
        e.yaw = self.yaw;
        let q = Rotation::from_euler(glamx::EulerRot::ZYX, e.yaw, e.pitch, e.roll);
        e.quaternion = [q.x, q.y, q.z, q.w];
        e.position = [self.position[0], self.position[1], e.height];
        self.last = Some((feet, e.contact, e.roll, e.pitch));
        e
    }

    /// What one read gives by itself (no travel, no rates): which feet stand, their forces,
    /// and the torso's height, roll and pitch over them; with the feet in the torso frame.
    pub fn standing(
        &self,
        angle: &[f32; NUM_JOINTS],
        load: &[f32; NUM_JOINTS],
    ) -> ([Vector; LEG_COUNT], Estimate) {
        self.standing_with(angle, load, None)
    }

    /// [`Estimator::standing`] with an IMU's roll and pitch (rad): the ground is the plane
    /// across its up through the standing feet, and the tilt is the IMU's.
    pub fn standing_with(
        &self,
        angle: &[f32; NUM_JOINTS],
        load: &[f32; NUM_JOINTS],
        tilt: Option<[f32; 2]>,
    ) -> ([Vector; LEG_COUNT], Estimate) {
        let (feet, femurs) = self.feet(angle);
        let mut e = Estimate::default();
        for leg in 0..LEG_COUNT {
            let (femur, tibia) = (
                load[leg * JOINTS_PER_LEG + 1],
                load[leg * JOINTS_PER_LEG + 2],
            );
            e.contact[leg] = femur.abs() + tibia.abs() > self.contact_load;
            let load = femur.abs();
            if e.contact[leg] {
                let d = feet[leg] - femurs[leg];
                let lever = d.x.hypot(d.y).max(0.02);
                e.foot_force[leg] = load * self.stall_torque / lever;
            }
        }
        // The world's up in the torso frame, for a torso at this roll and pitch.
        let up = tilt.map(|[roll, pitch]| {
            let (sr, cr) = roll.sin_cos();
            let (sp, cp) = pitch.sin_cos();
            Vector::new(-sp, cp * sr, cp * cr)
        });
        let (mut normal, mut d) = plane(&feet, &e.contact, up);
        // A loaded foot well above that plane is a swinging one (its servos carry its own
        // swing, not the body): off the ground, and out of the plane, if three others stand.
        let above = |l: usize, n: Vector, d: f32| e.contact[l] && n.dot(feet[l]) - d > LIFTED;
        let lifted: [bool; LEG_COUNT] = std::array::from_fn(|l| above(l, normal, d));
        let standing = (0..LEG_COUNT)
            .filter(|&l| e.contact[l] && !lifted[l])
            .count();
        if lifted.contains(&true) && standing >= 3 {
            for leg in (0..LEG_COUNT).filter(|&l| lifted[l]) {
                e.contact[leg] = false;
                e.foot_force[leg] = 0.0;
            }
            (normal, d) = plane(&feet, &e.contact, up);
        }
        e.height = -d;
        e.pitch = (-normal.x).clamp(-1.0, 1.0).asin();
        e.roll = normal.y.atan2(normal.z);
        if let Some([roll, pitch]) = tilt {
            (e.roll, e.pitch) = (roll, pitch);
        }
        let q = Rotation::from_euler(glamx::EulerRot::ZYX, 0.0, e.pitch, e.roll);
        e.quaternion = [q.x, q.y, q.z, q.w];
        e.position = [0.0, 0.0, e.height];
        (feet, e)
    }
}

/// A loaded foot this far above the ground plane of the others is taken to be in the air, m.
const LIFTED: f32 = 0.012;

/// The ground plane through the standing feet (or the three lowest): its upward normal `n`
/// (`up` if an IMU gives it, else the feet's least-squares plane's) and `d` of `n·x = d` in
/// the torso frame. The torso's origin is at 0 in its own frame, so it is −d above the plane.
fn plane(
    feet: &[Vector; LEG_COUNT],
    contact: &[bool; LEG_COUNT],
    up: Option<Vector>,
) -> (Vector, f32) {
    let normal = up.unwrap_or_else(|| ground_normal(feet, contact));
    let standing = stance(feet, contact);
    let n = standing.iter().flatten().count().max(1) as f32;
    let d = standing
        .iter()
        .flatten()
        .map(|&l| normal.dot(feet[l]))
        .sum::<f32>()
        / n;
    (normal, d)
}

/// How the planted feet moved in the torso's frame between two reads: their mean shift, and
/// their turn about the vertical (rad, counter-clockwise), the rotation that best carries the
/// ones before onto the ones now (two or more planted feet for a turn).
fn planted_motion(
    before: &[Vector; LEG_COUNT],
    now: &[Vector; LEG_COUNT],
    planted: &[bool; LEG_COUNT],
) -> (Option<Vector>, Option<f32>) {
    let legs = || (0..LEG_COUNT).filter(|&l| planted[l]);
    let n = legs().count();
    if n == 0 {
        return (None, None);
    }
    let mean = |p: &[Vector; LEG_COUNT]| legs().map(|l| p[l]).sum::<Vector>() / n as f32;
    let (c0, c1) = (mean(before), mean(now));
    if n < 2 {
        return (Some(c1 - c0), None);
    }
    let (mut cross, mut dot) = (0.0, 0.0);
    for l in legs() {
        let (a, b) = (before[l] - c0, now[l] - c1);
        cross += a.x * b.y - a.y * b.x;
        dot += a.x * b.x + a.y * b.y;
    }
    (Some(c1 - c0), Some(cross.atan2(dot)))
}

/// An angle in (−π, π].
fn wrap(a: f32) -> f32 {
    let tau = std::f32::consts::TAU;
    a - tau * ((a + std::f32::consts::PI) / tau).floor()
}

/// The legs the ground plane goes through: the standing ones if three or more stand, else the
/// three lowest feet (along the torso's down).
fn stance(feet: &[Vector; LEG_COUNT], contact: &[bool; LEG_COUNT]) -> [Option<usize>; LEG_COUNT] {
    let mut out = [None; LEG_COUNT];
    if contact.iter().filter(|c| **c).count() >= 3 {
        for (leg, slot) in out.iter_mut().enumerate() {
            *slot = contact[leg].then_some(leg);
        }
        return out;
    }
    let mut order: [usize; LEG_COUNT] = std::array::from_fn(|l| l);
    order.sort_by(|&a, &b| feet[a].z.total_cmp(&feet[b].z));
    for (slot, &leg) in out.iter_mut().zip(&order[..3]) {
        *slot = Some(leg);
    }
    out
}

/// The up direction of the ground in the torso frame: the normal of the least-squares plane
/// `z = a x + b y + c` through the stance feet.
fn ground_normal(feet: &[Vector; LEG_COUNT], contact: &[bool; LEG_COUNT]) -> Vector {
    let legs = stance(feet, contact);
    let (mut m, mut rhs) = (glamx::Mat3::ZERO, glamx::Vec3::ZERO);
    for &leg in legs.iter().flatten() {
        let p = feet[leg];
        let row = glamx::Vec3::new(p.x, p.y, 1.0);
        m += glamx::Mat3::from_cols(row * row.x, row * row.y, row * row.z);
        rhs += row * p.z;
    }
    if m.determinant().abs() < 1e-9 {
        return Vector::Z;
    }
    let [a, b, _] = (m.inverse() * rhs).to_array();
    Vector::new(-a, -b, 1.0).normalize()
}

/// What an IMU gets wrong, as a 9-axis fusion IMU of the BNO055's class has it in its mode
/// without the magnetometer (the heading is since it powered on): its roll and pitch off by a
/// bias of up to [`ImuError::TILT_BIAS_RAD`] and a white noise of σ [`ImuError::NOISE_RAD`],
/// its heading drifting at up to [`ImuError::YAW_DRIFT_RAD_S`]. Biases and drift are drawn
/// anew for every episode (a robot powered on again, or warmed up), the noise for every read;
/// both from `seed`, the episode and the read's index alone, so that every process that
/// reads the same state reads the same values.
#[derive(Clone, Copy, Debug)]
pub struct ImuError {
    seed: u64,
}

impl ImuError {
    /// Largest bias of roll and pitch, rad (1°).
    pub const TILT_BIAS_RAD: f32 = 1.0 * std::f32::consts::PI / 180.0;
    /// Noise of each angle, rad (σ 0.3°).
    pub const NOISE_RAD: f32 = 0.3 * std::f32::consts::PI / 180.0;
    /// Largest drift of the heading, rad/s (0.1°/s: 6° a minute).
    pub const YAW_DRIFT_RAD_S: f32 = 0.1 * std::f32::consts::PI / 180.0;

    pub fn new(seed: u64) -> ImuError {
        ImuError { seed }
    }

    /// What the IMU reads of a torso at the true roll, pitch and yaw `rpy` (rad), at read
    /// `index` of `episode`, `seconds` after the episode (or the IMU) began.
    pub fn read(&self, episode: u64, index: u64, seconds: f32, rpy: [f32; 3]) -> [f32; 3] {
        use rand::{Rng, SeedableRng};
        use rand_distr::{Distribution, StandardNormal};
        let mixed = self.seed ^ episode.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(mixed);
        let bias = Self::TILT_BIAS_RAD;
        let roll_bias = rng.random_range(-bias..=bias);
        let pitch_bias = rng.random_range(-bias..=bias);
        let drift = rng.random_range(-Self::YAW_DRIFT_RAD_S..=Self::YAW_DRIFT_RAD_S);
        // Each read's noise from its own place in the stream (16 words a read).
        rng.set_word_pos(16 * (u128::from(index) + 1));
        let mut noise = || {
            let n: f32 = StandardNormal.sample(&mut rng);
            Self::NOISE_RAD * n
        };
        [
            rpy[0] + roll_bias + noise(),
            rpy[1] + pitch_bias + noise(),
            wrap(rpy[2] + drift * seconds + noise()),
        ]
    }
}

/// An AX-12A position unit: its 0..=1023 span 300°, rad.
pub const RAD_PER_UNIT: f32 = 300.0 / 1024.0 * std::f32::consts::PI / 180.0;
/// An AX-12A speed unit: 0.111 rpm, rad/s.
pub const RAD_S_PER_SPEED_UNIT: f32 = 0.111 * std::f32::consts::TAU / 60.0;
/// An AX-12A load unit: 1/1023 of the maximum torque.
pub const LOAD_PER_UNIT: f32 = 1.0 / 1023.0;

/// The robot's senses in the simulator: a simulated body state turned into the one `servo-bus`
/// publishes on the robot. The joints as the servos report them (angle, speed and load in the
/// AX-12A's units), which feet stand and the torso's height, roll and pitch from this
/// estimator, and its heading by leg odometry since the episode began. The torso's travel and
/// velocities stay the simulator's: no controller sees them, and the rewards need them. A state
/// already measured on the robot (`BodyState::estimated`) is left as it is.
pub struct Senses {
    estimator: Estimator,
    stall_torque: f32,
    /// The robot carries an IMU (`controller.imu`): what it gets wrong.
    imu: Option<ImuError>,
    dt: f32,
    /// The state measured last (its episode, step and what it became), for the odometry's
    /// continuity and for a state seen twice.
    last: Option<(u64, u64, shared::messages::BodyState)>,
}

impl Senses {
    /// For `model`, servos of `stall_torque` N·m, a foot standing when its femur's and tibia's
    /// loads add up to more than `contact_load`, a state every `dt` s.
    pub fn new(model: &RobotModel, stall_torque: f32, contact_load: f32, dt: f32) -> Senses {
        Senses {
            estimator: Estimator::new(model, stall_torque, contact_load, dt),
            stall_torque,
            imu: None,
            dt,
            last: None,
        }
    }

    /// The robot carries an IMU whose errors are drawn from `seed`: roll, pitch and heading
    /// are its readings (the torso's true ones with [`ImuError`]'s), not the feet's.
    pub fn with_imu(mut self, seed: u64) -> Senses {
        self.imu = Some(ImuError::new(seed));
        self
    }

    /// The senses of a run whose controllers act on them (`controller.observe = "robot"`):
    /// its model, its servos' stall torque and `hardware.contact_load` (or its default).
    pub fn for_run(config: &shared::RunConfig) -> Result<Option<Senses>, crate::ModelError> {
        if config.controller.observe != shared::run_config::Observe::Robot {
            return Ok(None);
        }
        let model = RobotModel::load(config.sim.model.as_deref())?;
        let contact_load = (config.hardware.as_ref()).map_or(
            shared::hardware::HardwareConfig::default().contact_load,
            |h| h.contact_load,
        );
        let senses = Senses::new(
            &model,
            config.sim.servo.stall_torque,
            contact_load,
            config.control_dt() as f32,
        );
        Ok(Some(if config.controller.imu {
            senses.with_imu(config.seed)
        } else {
            senses
        }))
    }

    /// `state` as the robot would have measured it (in place).
    pub fn measure(&mut self, state: &mut shared::messages::BodyState) {
        if state.estimated != 0 {
            return;
        }
        let (episode, step) = (state.episode, state.stamp.step);
        match self.last {
            Some((e, s, measured)) if (e, s) == (episode, step) => {
                *state = measured;
                return;
            }
            Some((e, _, _)) if e == episode && step > 0 => {}
            _ => self.estimator.reset(),
        }
        let quantise = |v: f32, unit: f32| (v / unit).round() * unit;
        let stall = self.stall_torque;
        for q in &mut state.joint_angle {
            *q = quantise(*q, RAD_PER_UNIT);
        }
        for v in &mut state.joint_velocity {
            *v = quantise(*v, RAD_S_PER_SPEED_UNIT);
        }
        let load =
            (state.joint_torque).map(|t| quantise((t / stall).clamp(-1.0, 1.0), LOAD_PER_UNIT));
        state.joint_torque = load.map(|l| l * stall);
        let imu = (self.imu).map(|i| i.read(episode, step, step as f32 * self.dt, state.torso_rpy));
        let e = self.estimator.update_with(&state.joint_angle, &load, imu);
        state.foot_contact = e.contact.map(u8::from);
        state.foot_force = e.foot_force;
        state.torso_position[2] = e.height;
        state.torso_rpy = [e.roll, e.pitch, e.yaw];
        state.torso_quaternion = e.quaternion;
        use shared::messages::estimated;
        let heading = if imu.is_some() {
            estimated::IMU
        } else {
            estimated::YAW_ODOMETRY
        };
        state.estimated = estimated::JOINT_TORQUE
            | estimated::FOOT_CONTACT
            | estimated::TORSO_HEIGHT_TILT
            | heading;
        self.last = Some((episode, step, *state));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared::messages::BodyState;

    #[test]
    fn the_robots_senses_are_the_servos_units_the_estimate_and_the_odometrys_heading() {
        let model = RobotModel::phantomx().unwrap();
        let mut senses = Senses::new(&model, 1.5, 0.07, 0.02);
        let mut state = BodyState {
            torso_position: [0.3, 0.1, 0.2],
            torso_rpy: [0.05, -0.02, 0.7],
            ..BodyState::default()
        };
        state.joint_angle[0] = 0.4 * RAD_PER_UNIT;
        state.joint_velocity[1] = 2.6 * RAD_S_PER_SPEED_UNIT;
        // Every femur and tibia loaded but L2's: five feet stand.
        for leg in 0..LEG_COUNT {
            if leg != 1 {
                state.joint_torque[leg * 3 + 1] = 0.3;
                state.joint_torque[leg * 3 + 2] = 0.1;
            }
        }
        let exact = state;
        senses.measure(&mut state);
        assert_eq!(state.joint_angle[0], 0.0, "below half a position unit");
        assert!((state.joint_velocity[1] - 3.0 * RAD_S_PER_SPEED_UNIT).abs() < 1e-6);
        assert!((state.joint_torque[1] - (0.2f32 * 1023.0).round() / 1023.0 * 1.5).abs() < 1e-6);
        assert_eq!(state.foot_contact, [1, 0, 1, 1, 1, 1]);
        assert_eq!(
            state.torso_rpy[2], 0.0,
            "the heading since the episode began"
        );
        let load = state.joint_torque.map(|t| t / 1.5);
        let (_, e) = senses.estimator.standing(&state.joint_angle, &load);
        assert_eq!(state.torso_position[2], e.height);
        assert_eq!(state.torso_position[..2], exact.torso_position[..2]);
        assert_ne!(state.estimated, 0);
        // A state the robot measured is left as it is; the same state seen again (an
        // observation delay) reads the same.
        let measured = state;
        senses.measure(&mut state);
        assert_eq!(state, measured);
        let mut again = exact;
        senses.measure(&mut again);
        assert_eq!(again, measured);
    }
}
