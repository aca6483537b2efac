//! What the servos do not measure, estimated from what they do: which feet stand (the femur
//! and tibia servos' loads), the torso's height, roll and pitch (a plane through the standing feet, by
//! forward kinematics of the URDF model, on flat ground), and its travel (leg odometry: the
//! standing feet move backwards under a torso that moves forwards). Yaw is not observed
//! without an IMU. Nothing here allocates.

use crate::servos::Readings;
use robot::{Pose, RobotModel, Rotation, Vector};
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
    /// Roll and pitch rates, rad/s (yaw rate 0: unobserved).
    pub angular_velocity: [f32; 3],
    /// `[x, y, z, w]` of roll and pitch (yaw 0).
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
        }
    }

    /// A new episode: travel from zero.
    pub fn reset(&mut self) {
        self.last = None;
        self.position = [0.0; 2];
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

    /// The estimate from one read of the servos.
    pub fn update(&mut self, r: &Readings) -> Estimate {
        let (feet, femurs) = self.feet(&r.angle);
        let mut e = Estimate::default();
        for leg in 0..LEG_COUNT {
            let (femur, tibia) = (
                r.load[leg * JOINTS_PER_LEG + 1],
                r.load[leg * JOINTS_PER_LEG + 2],
            );
            e.contact[leg] = femur.abs() + tibia.abs() > self.contact_load;
            let load = femur.abs();
            if e.contact[leg] {
                let d = feet[leg] - femurs[leg];
                let lever = d.x.hypot(d.y).max(0.02);
                e.foot_force[leg] = load * self.stall_torque / lever;
            }
        }
        let normal = ground_normal(&feet, &e.contact);
        // The plane through the standing feet: n·x = d, with n pointing up; the torso's origin
        // is at 0 in its own frame, so it is −d above the plane.
        let standing = stance(&feet, &e.contact);
        let d = standing
            .iter()
            .flatten()
            .map(|&l| normal.dot(feet[l]))
            .sum::<f32>()
            / standing.iter().flatten().count().max(1) as f32;
        e.height = -d;
        e.pitch = (-normal.x).clamp(-1.0, 1.0).asin();
        e.roll = normal.y.atan2(normal.z);
        let q = Rotation::from_euler(glamx::EulerRot::ZYX, 0.0, e.pitch, e.roll);
        e.quaternion = [q.x, q.y, q.z, q.w];
        if let Some((before, was, roll, pitch)) = self.last {
            let mut sum = Vector::ZERO;
            let mut n = 0;
            for leg in (0..LEG_COUNT).filter(|&l| was[l] && e.contact[l]) {
                sum += feet[leg] - before[leg];
                n += 1;
            }
            if n > 0 {
                let v = -sum / (n as f32 * self.dt);
                e.velocity = [v.x, v.y, 0.0];
            }
            e.angular_velocity = [(e.roll - roll) / self.dt, (e.pitch - pitch) / self.dt, 0.0];
        }
        self.position[0] += e.velocity[0] * self.dt;
        self.position[1] += e.velocity[1] * self.dt;
        e.position = [self.position[0], self.position[1], e.height];
        self.last = Some((feet, e.contact, e.roll, e.pitch));
        e
    }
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
