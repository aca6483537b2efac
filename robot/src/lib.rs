//! The robot model: a URDF read with `urdf-rs` and checked into plain structs that the
//! physics (sim-server), the viewer and the animations build from, with its forward
//! kinematics and its named poses ([`pose`]). Everything the physics needs is validated here,
//! so a bad model fails with the file and the element named, before any body is created. No
//! physics engine and no bus: the tools that only draw the robot build this alone.

pub mod estimate;
pub mod pose;

use glamx::EulerRot;
/// rapier3d's own `math::{Pose, Rotation, Vector}` (f32).
pub use glamx::{Pose3 as Pose, Rot3 as Rotation, Vec3 as Vector};
use shared::topology::{JointKind, LEG_COUNT, Leg, NUM_JOINTS, joint_name};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// The PhantomX model shipped with the simulator (`robot/model/phantomx.urdf`).
pub const PHANTOMX_URDF: &str = include_str!("../model/phantomx.urdf");

/// A model that cannot be used, naming the file and the element at fault.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("cannot read robot model {path}: {source}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("robot model {path} is not valid URDF: {message}")]
    Parse { path: PathBuf, message: String },
    #[error(
        "robot model {path}: joint `{joint}` is missing (the hexapod needs L1..R3 × coxa/femur/tibia)"
    )]
    MissingJoint { path: PathBuf, joint: String },
    #[error("robot model {path}: link `{link}` is missing")]
    MissingLink { path: PathBuf, link: String },
    #[error("robot model {path}: {element}: {reason}")]
    Invalid {
        path: PathBuf,
        element: String,
        reason: String,
    },
}

/// A collision primitive in its link's frame.
#[derive(Clone, Debug, PartialEq)]
pub enum Shape {
    Box {
        half_extents: Vector,
    },
    Sphere {
        radius: f32,
    },
    /// Along the local Z axis; `half_length` is half the cylindrical part.
    Capsule {
        radius: f32,
        half_length: f32,
    },
    /// Along the local Z axis.
    Cylinder {
        radius: f32,
        half_length: f32,
    },
}

impl Shape {
    /// Volume in m³.
    pub fn volume(&self) -> f32 {
        use std::f32::consts::PI;
        match *self {
            Shape::Box { half_extents: h } => 8.0 * h.x * h.y * h.z,
            Shape::Sphere { radius: r } => 4.0 / 3.0 * PI * r * r * r,
            Shape::Capsule {
                radius: r,
                half_length: l,
            } => PI * r * r * 2.0 * l + 4.0 / 3.0 * PI * r * r * r,
            Shape::Cylinder {
                radius: r,
                half_length: l,
            } => PI * r * r * 2.0 * l,
        }
    }
}

/// One collision element of a link.
#[derive(Clone, Debug, PartialEq)]
pub struct Collision {
    pub name: Option<String>,
    pub origin: Pose,
    pub shape: Shape,
}

/// A rigid link: its inertia as the URDF states it, and its collision shapes.
#[derive(Clone, Debug, PartialEq)]
pub struct Link {
    pub name: String,
    pub mass: f32,
    /// Centre of mass in the link frame.
    pub com: Vector,
    /// Inertia tensor about the centre of mass, in the link frame: rows of a symmetric 3×3.
    pub inertia: [[f32; 3]; 3],
    pub collisions: Vec<Collision>,
}

/// A revolute joint between two links.
#[derive(Clone, Debug, PartialEq)]
pub struct Joint {
    pub name: String,
    pub parent: usize,
    pub child: usize,
    /// Pose of the joint frame (and of the child link at angle zero) in the parent link frame.
    pub origin: Pose,
    /// Unit rotation axis in the joint frame.
    pub axis: Vector,
    pub lower: f32,
    pub upper: f32,
    /// Effort limit (N·m) from the URDF.
    pub effort: f32,
    /// Velocity limit (rad/s) from the URDF.
    pub velocity: f32,
}

/// The hexapod: the torso link (index 0), the 18 leg links, and the 18 joints in the system's
/// joint order (see `shared::topology`).
#[derive(Clone, Debug)]
pub struct RobotModel {
    pub name: String,
    /// Where the model came from (a path, or `built-in`).
    pub source: String,
    pub links: Vec<Link>,
    pub joints: Vec<Joint>,
}

impl RobotModel {
    /// The PhantomX model built into the simulator.
    pub fn phantomx() -> Result<RobotModel, ModelError> {
        Self::from_urdf_str(PHANTOMX_URDF, Path::new("built-in phantomx.urdf"))
    }

    /// Loads a URDF file.
    pub fn from_urdf_file(path: &Path) -> Result<RobotModel, ModelError> {
        let text = std::fs::read_to_string(path).map_err(|source| ModelError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_urdf_str(&text, path)
    }

    /// The model at `path`, or the built-in one when `path` is `None`.
    pub fn load(path: Option<&Path>) -> Result<RobotModel, ModelError> {
        match path {
            Some(p) => Self::from_urdf_file(p),
            None => Self::phantomx(),
        }
    }

    /// Parses URDF text; `path` is only used in error messages.
    pub fn from_urdf_str(text: &str, path: &Path) -> Result<RobotModel, ModelError> {
        let robot = urdf_rs::read_from_string(text).map_err(|e| ModelError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        let invalid = |element: String, reason: String| ModelError::Invalid {
            path: path.to_path_buf(),
            element,
            reason,
        };

        let by_name: HashMap<&str, &urdf_rs::Joint> =
            robot.joints.iter().map(|j| (j.name.as_str(), j)).collect();
        let urdf_link = |name: &str| {
            robot
                .links
                .iter()
                .find(|l| l.name == name)
                .ok_or_else(|| ModelError::MissingLink {
                    path: path.to_path_buf(),
                    link: name.to_string(),
                })
        };

        // The torso is the parent of the L1 coxa joint; every leg must hang from it.
        let first = joint_name(Leg::L1, JointKind::Coxa);
        let root_name = by_name
            .get(first.as_str())
            .ok_or_else(|| ModelError::MissingJoint {
                path: path.to_path_buf(),
                joint: first.clone(),
            })?
            .parent
            .link
            .clone();

        let mut links = vec![convert_link(urdf_link(&root_name)?, &invalid)?];
        let mut joints = Vec::with_capacity(NUM_JOINTS);
        for leg in Leg::ALL {
            let mut parent_index = 0;
            let mut parent_name = root_name.clone();
            for kind in JointKind::ALL {
                let j = leg_joint(&by_name, leg, kind, &parent_name, path)?;
                let child = convert_link(urdf_link(&j.child.link)?, &invalid)?;
                links.push(child);
                let child_index = links.len() - 1;
                joints.push(convert_joint(j, parent_index, child_index, &invalid)?);
                parent_index = child_index;
                parent_name = j.child.link.clone();
            }
        }
        Ok(RobotModel {
            name: robot.name,
            source: path.display().to_string(),
            links,
            joints,
        })
    }

    /// Total mass in kg.
    pub fn total_mass(&self) -> f32 {
        self.links.iter().map(|l| l.mass).sum()
    }

    /// Pose of every link in the torso frame for the given 18 joint angles (forward kinematics).
    pub fn link_poses(&self, angles: &[f32; NUM_JOINTS]) -> Vec<Pose> {
        let mut poses = vec![Pose::IDENTITY; self.links.len()];
        for (j, &q) in self.joints.iter().zip(angles) {
            poses[j.child] = poses[j.parent]
                * j.origin
                * Pose::from_rotation(Rotation::from_axis_angle(j.axis, q));
        }
        poses
    }

    /// Pose of every link in the world for a torso at `position` with orientation `quaternion`
    /// (`[x, y, z, w]`) and the given joint angles: what a body state says of the robot.
    pub fn world_poses(
        &self,
        position: [f32; 3],
        quaternion: [f32; 4],
        angles: &[f32; NUM_JOINTS],
    ) -> Vec<Pose> {
        let torso = Pose::from_parts(
            Vector::from_array(position),
            Rotation::from_array(quaternion).normalize(),
        );
        self.link_poses(angles)
            .into_iter()
            .map(|p| torso * p)
            .collect()
    }

    /// Each leg's foot: its link (the leg's last) and the lowest point of that link's first
    /// collision shape along the shape's axis, in the link frame (the tip of the tibia).
    pub fn feet(&self) -> [(usize, Vector); LEG_COUNT] {
        std::array::from_fn(|leg| {
            let link = self.joints[leg * 3 + 2].child;
            let tip = match self.links[link].collisions.first() {
                Some(c) => {
                    let reach = match c.shape {
                        Shape::Capsule {
                            radius,
                            half_length,
                        } => radius + half_length,
                        Shape::Cylinder { half_length, .. } => half_length,
                        Shape::Sphere { radius } => radius,
                        Shape::Box { half_extents } => half_extents.z,
                    };
                    c.origin * Vector::new(0.0, 0.0, -reach)
                }
                None => Vector::ZERO,
            };
            (link, tip)
        })
    }

    /// The inertia about its centre of mass that each collision shape and the link's mass
    /// imply, for links with one collision shape at the centre of mass; `None` otherwise.
    /// `check-model` compares it with the URDF's figures.
    pub fn shape_inertia(link: &Link) -> Option<Vector> {
        let [c] = link.collisions.as_slice() else {
            return None;
        };
        if (c.origin.translation - link.com).length() > 1e-6
            || c.origin.rotation.angle_between(Rotation::IDENTITY) > 1e-6
        {
            return None;
        }
        let m = link.mass;
        Some(match c.shape {
            Shape::Box { half_extents: h } => {
                let (x, y, z) = (2.0 * h.x, 2.0 * h.y, 2.0 * h.z);
                Vector::new(
                    m * (y * y + z * z),
                    m * (x * x + z * z),
                    m * (x * x + y * y),
                ) / 12.0
            }
            Shape::Sphere { radius: r } => Vector::splat(0.4 * m * r * r),
            Shape::Cylinder {
                radius: r,
                half_length: l,
            } => {
                let len = 2.0 * l;
                let ixx = m * (3.0 * r * r + len * len) / 12.0;
                Vector::new(ixx, ixx, m * r * r / 2.0)
            }
            Shape::Capsule {
                radius: r,
                half_length: l,
            } => {
                use std::f32::consts::PI;
                let len = 2.0 * l;
                let v_cyl = PI * r * r * len;
                let v_caps = 4.0 / 3.0 * PI * r * r * r;
                let m_cyl = m * v_cyl / (v_cyl + v_caps);
                let m_caps = m - m_cyl;
                let d = l + 3.0 * r / 8.0;
                let ixx = m_cyl * (3.0 * r * r + len * len) / 12.0
                    + m_caps * (83.0 / 320.0 * r * r + d * d);
                Vector::new(ixx, ixx, m_cyl * r * r / 2.0 + m_caps * 0.4 * r * r)
            }
        })
    }
}

fn pose(p: &urdf_rs::Pose) -> Pose {
    let [x, y, z] = p.xyz.0.map(|v| v as f32);
    let [roll, pitch, yaw] = p.rpy.0.map(|v| v as f32);
    Pose::from_parts(
        Vector::new(x, y, z),
        Rotation::from_euler(EulerRot::ZYX, yaw, pitch, roll),
    )
}

fn finite_positive(v: f64) -> bool {
    v.is_finite() && v > 0.0
}

/// One collision shape of link `element`: primitives only.
fn convert_collision(
    c: &urdf_rs::Collision,
    element: &str,
    invalid: &impl Fn(String, String) -> ModelError,
) -> Result<Collision, ModelError> {
    let positive = |v: f64, what: &str| {
        if finite_positive(v) {
            Ok(v as f32)
        } else {
            Err(invalid(
                element.to_string(),
                format!("collision {what} must be positive, got {v}"),
            ))
        }
    };
    let shape = match &c.geometry {
        urdf_rs::Geometry::Box { size } => Shape::Box {
            half_extents: Vector::new(
                positive(size[0], "box size")? / 2.0,
                positive(size[1], "box size")? / 2.0,
                positive(size[2], "box size")? / 2.0,
            ),
        },
        urdf_rs::Geometry::Sphere { radius } => Shape::Sphere {
            radius: positive(*radius, "sphere radius")?,
        },
        urdf_rs::Geometry::Capsule { radius, length } => Shape::Capsule {
            radius: positive(*radius, "capsule radius")?,
            half_length: positive(*length, "capsule length")? / 2.0,
        },
        urdf_rs::Geometry::Cylinder { radius, length } => Shape::Cylinder {
            radius: positive(*radius, "cylinder radius")?,
            half_length: positive(*length, "cylinder length")? / 2.0,
        },
        urdf_rs::Geometry::Mesh { filename, .. } => {
            return Err(invalid(
                element.to_string(),
                format!(
                    "mesh collision `{filename}` is not supported: use boxes, spheres, capsules or cylinders"
                ),
            ));
        }
    };
    Ok(Collision {
        name: c.name.clone(),
        origin: pose(&c.origin),
        shape,
    })
}

fn convert_link(
    l: &urdf_rs::Link,
    invalid: &impl Fn(String, String) -> ModelError,
) -> Result<Link, ModelError> {
    let element = format!("link `{}`", l.name);
    let m = l.inertial.mass.value;
    if !finite_positive(m) {
        return Err(invalid(
            element,
            format!("inertial mass must be positive, got {m}"),
        ));
    }
    let i = &l.inertial.inertia;
    let inertia = [
        [i.ixx, i.ixy, i.ixz],
        [i.ixy, i.iyy, i.iyz],
        [i.ixz, i.iyz, i.izz],
    ];
    if !(finite_positive(i.ixx) && finite_positive(i.iyy) && finite_positive(i.izz))
        || inertia.iter().flatten().any(|v| !v.is_finite())
    {
        return Err(invalid(
            element,
            "inertia must be finite with positive ixx, iyy, izz".into(),
        ));
    }
    if i.ixx + i.iyy < i.izz || i.ixx + i.izz < i.iyy || i.iyy + i.izz < i.ixx {
        return Err(invalid(
            element,
            "inertia violates the triangle inequality (not a physical body)".into(),
        ));
    }
    let origin = pose(&l.inertial.origin);
    if origin.rotation.angle_between(Rotation::IDENTITY) > 1e-6 {
        return Err(invalid(
            element,
            "a rotated inertial frame is not supported: give the tensor in the link frame".into(),
        ));
    }
    let collisions = l
        .collision
        .iter()
        .map(|c| convert_collision(c, &element, invalid))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Link {
        name: l.name.clone(),
        mass: m as f32,
        com: origin.translation,
        inertia: inertia.map(|row| row.map(|v| v as f32)),
        collisions,
    })
}

fn convert_joint(
    j: &urdf_rs::Joint,
    parent: usize,
    child: usize,
    invalid: &impl Fn(String, String) -> ModelError,
) -> Result<Joint, ModelError> {
    let element = format!("joint `{}`", j.name);
    let [x, y, z] = j.axis.xyz.0.map(|v| v as f32);
    let axis = Vector::new(x, y, z);
    if !axis.is_finite() || axis.length() < 1e-6 {
        return Err(invalid(element, "axis must be a non-zero vector".into()));
    }
    let l = &j.limit;
    if !(l.lower.is_finite() && l.upper.is_finite() && l.lower < l.upper) {
        return Err(invalid(
            element,
            format!(
                "limit lower={} upper={} must be finite with lower < upper",
                l.lower, l.upper
            ),
        ));
    }
    if !finite_positive(l.effort) || !finite_positive(l.velocity) {
        return Err(invalid(
            element,
            format!(
                "limit effort={} velocity={} must be positive",
                l.effort, l.velocity
            ),
        ));
    }
    Ok(Joint {
        name: j.name.clone(),
        parent,
        child,
        origin: pose(&j.origin),
        axis: axis.normalize(),
        lower: l.lower as f32,
        upper: l.upper as f32,
        effort: l.effort as f32,
        velocity: l.velocity as f32,
    })
}

/// The URDF joint of `leg`'s `kind` joint: present, revolute, and hanging from `parent` (the
/// previous link of the leg).
fn leg_joint<'a>(
    by_name: &HashMap<&str, &'a urdf_rs::Joint>,
    leg: Leg,
    kind: JointKind,
    parent: &str,
    path: &Path,
) -> Result<&'a urdf_rs::Joint, ModelError> {
    let name = joint_name(leg, kind);
    let j = by_name
        .get(name.as_str())
        .copied()
        .ok_or_else(|| ModelError::MissingJoint {
            path: path.to_path_buf(),
            joint: name.clone(),
        })?;
    let invalid = |reason: String| ModelError::Invalid {
        path: path.to_path_buf(),
        element: format!("joint `{name}`"),
        reason,
    };
    if j.joint_type != urdf_rs::JointType::Revolute {
        return Err(invalid(format!("must be revolute, is {:?}", j.joint_type)));
    }
    if j.parent.link != parent {
        return Err(invalid(format!(
            "parent is `{}`, expected `{parent}` (the previous link of the leg)",
            j.parent.link
        )));
    }
    Ok(j)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phantomx_loads_with_consistent_inertias() {
        let m = RobotModel::phantomx().unwrap();
        assert_eq!(m.links.len(), 19);
        assert_eq!(m.joints.len(), NUM_JOINTS);
        let total = m.total_mass();
        assert!((2.0..2.5).contains(&total), "total mass {total}");
        assert!(
            (total - shared::ROBOT_MASS_KG).abs() < 1e-4,
            "shared::ROBOT_MASS_KG is {}, the model {total}",
            shared::ROBOT_MASS_KG
        );
        for link in &m.links {
            let from_shape = RobotModel::shape_inertia(link).expect("one centred shape per link");
            let urdf = Vector::new(link.inertia[0][0], link.inertia[1][1], link.inertia[2][2]);
            assert!(
                (from_shape - urdf).abs().max_element() <= 1e-3 * urdf.max_element(),
                "{}: {from_shape} vs {urdf}",
                link.name
            );
        }
    }

    #[test]
    fn forward_kinematics_places_the_feet() {
        let m = RobotModel::phantomx().unwrap();
        let poses = m.link_poses(&[0.0; NUM_JOINTS]);
        // L2 tibia link at zero: hip (0, 0.1034) + coxa 0.053 + femur 0.066 along +Y.
        let tibia = poses[m.joints[Leg::L2.joint(JointKind::Tibia)].child];
        assert!(
            (tibia.translation - Vector::new(0.0, 0.1034 + 0.053 + 0.066, 0.0)).length() < 1e-5,
            "{}",
            tibia.translation
        );
        // A positive femur angle lifts the knee.
        let mut q = [0.0; NUM_JOINTS];
        q[Leg::R3.joint(JointKind::Femur)] = 0.5;
        let poses = m.link_poses(&q);
        assert!(
            poses[m.joints[Leg::R3.joint(JointKind::Tibia)].child]
                .translation
                .z
                > 0.03
        );
    }
}
