//! The six legs, their three joints, and who neighbours whom.
//!
//! Joint `i` of the robot is joint `i % 3` (coxa, femur, tibia) of leg `i / 3`, legs in the
//! order L1 L2 L3 R1 R2 R3. Every array of 18 joint values in the system uses this order.

use std::fmt;
use std::str::FromStr;

/// Number of legs.
pub const LEG_COUNT: usize = 6;
/// Joints per leg: coxa, femur, tibia.
pub const JOINTS_PER_LEG: usize = 3;
/// Joints of the robot.
pub const NUM_JOINTS: usize = LEG_COUNT * JOINTS_PER_LEG;

/// A leg: L1 L2 L3 on the left from front to rear, R1 R2 R3 on the right.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u8)]
pub enum Leg {
    L1 = 0,
    L2 = 1,
    L3 = 2,
    R1 = 3,
    R2 = 4,
    R3 = 5,
}

impl Leg {
    /// All legs in joint-array order.
    pub const ALL: [Leg; LEG_COUNT] = [Leg::L1, Leg::L2, Leg::L3, Leg::R1, Leg::R2, Leg::R3];

    /// Position of this leg in [`Leg::ALL`].
    pub const fn index(self) -> usize {
        self as usize
    }

    /// The leg at `index` in [`Leg::ALL`].
    pub fn from_index(index: usize) -> Option<Leg> {
        Leg::ALL.get(index).copied()
    }

    /// Name as used in URDF joint names and on the command line (`"L1"`).
    pub const fn name(self) -> &'static str {
        match self {
            Leg::L1 => "L1",
            Leg::L2 => "L2",
            Leg::L3 => "L3",
            Leg::R1 => "R1",
            Leg::R2 => "R2",
            Leg::R3 => "R3",
        }
    }

    /// True for L1 L2 L3.
    pub const fn is_left(self) -> bool {
        (self as u8) < 3
    }

    /// 0 front, 1 middle, 2 rear.
    pub const fn row(self) -> usize {
        (self as usize) % 3
    }

    /// The leg on the other side in the same row.
    pub fn opposite(self) -> Leg {
        Leg::ALL[(self.index() + 3) % LEG_COUNT]
    }

    /// The neighbours of this leg: front and rear on the same side, and the leg opposite.
    /// Missing ones (no leg in front of L1) are left out.
    pub fn neighbours(self) -> impl Iterator<Item = Leg> {
        let side = if self.is_left() { 0 } else { 3 };
        let row = self.row();
        let front = row.checked_sub(1).map(|r| Leg::ALL[side + r]);
        let rear = (row < 2).then(|| Leg::ALL[side + row + 1]);
        front.into_iter().chain(rear).chain(Some(self.opposite()))
    }

    /// The tripod this leg belongs to: 0 for {L1, R2, L3}, 1 for {R1, L2, R3}.
    pub const fn tripod(self) -> usize {
        match self {
            Leg::L1 | Leg::R2 | Leg::L3 => 0,
            Leg::R1 | Leg::L2 | Leg::R3 => 1,
        }
    }

    /// Index into an 18-joint array of this leg's joint `kind`.
    pub const fn joint(self, kind: JointKind) -> usize {
        self.index() * JOINTS_PER_LEG + kind as usize
    }
}

impl fmt::Display for Leg {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Error for a leg name that is none of L1 L2 L3 R1 R2 R3.
#[derive(Debug, thiserror::Error)]
#[error("unknown leg {0:?}: expected one of L1 L2 L3 R1 R2 R3")]
pub struct UnknownLeg(pub String);

impl FromStr for Leg {
    type Err = UnknownLeg;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Leg::ALL
            .into_iter()
            .find(|leg| leg.name().eq_ignore_ascii_case(s))
            .ok_or_else(|| UnknownLeg(s.to_string()))
    }
}

/// The three joints of a leg, from the body outward.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum JointKind {
    Coxa = 0,
    Femur = 1,
    Tibia = 2,
}

impl JointKind {
    /// All joint kinds, from the body outward.
    pub const ALL: [JointKind; JOINTS_PER_LEG] =
        [JointKind::Coxa, JointKind::Femur, JointKind::Tibia];

    /// Position within a leg's three joints.
    pub const fn index(self) -> usize {
        self as usize
    }

    /// Name as used in URDF joint names (`"femur"`).
    pub const fn name(self) -> &'static str {
        match self {
            JointKind::Coxa => "coxa",
            JointKind::Femur => "femur",
            JointKind::Tibia => "tibia",
        }
    }
}

/// One of the robot's 18 joints: a leg's coxa, femur or tibia. The simulator's API names joints
/// by it; joint arrays are indexed by [`Joint::index`] (`leg · 3 + kind`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Joint {
    pub leg: Leg,
    pub kind: JointKind,
}

impl Joint {
    pub const fn new(leg: Leg, kind: JointKind) -> Joint {
        Joint { leg, kind }
    }

    /// Its index in an 18-joint array.
    pub const fn index(self) -> usize {
        self.leg.joint(self.kind)
    }

    /// The joint at `index` of an 18-joint array.
    pub fn from_index(index: usize) -> Option<Joint> {
        let leg = Leg::from_index(index / JOINTS_PER_LEG)?;
        let kind = JointKind::ALL[index % JOINTS_PER_LEG];
        Some(Joint { leg, kind })
    }

    /// All 18, in joint-array order.
    pub fn all() -> impl Iterator<Item = Joint> {
        Leg::ALL.into_iter().flat_map(|leg| {
            JointKind::ALL
                .into_iter()
                .map(move |kind| Joint { leg, kind })
        })
    }

    /// The leg's three, from the body outward.
    pub fn of_leg(leg: Leg) -> [Joint; JOINTS_PER_LEG] {
        JointKind::ALL.map(|kind| Joint { leg, kind })
    }
}

impl fmt::Display for Joint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}_{}", self.leg.name(), self.kind.name())
    }
}

/// URDF name of a joint: `"{leg}_{kind}"`, e.g. `"L1_femur"`.
pub fn joint_name(leg: Leg, kind: JointKind) -> String {
    format!("{}_{}", leg.name(), kind.name())
}

/// URDF names of all 18 joints in joint-array order.
pub fn joint_names() -> impl Iterator<Item = String> {
    Leg::ALL
        .into_iter()
        .flat_map(|leg| JointKind::ALL.into_iter().map(move |k| joint_name(leg, k)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn neighbours_are_adjacent_and_symmetric() {
        let n: Vec<Leg> = Leg::L1.neighbours().collect();
        assert_eq!(n, vec![Leg::L2, Leg::R1]);
        let n: Vec<Leg> = Leg::R2.neighbours().collect();
        assert_eq!(n, vec![Leg::R1, Leg::R3, Leg::L2]);
        for a in Leg::ALL {
            for b in a.neighbours() {
                assert!(b.neighbours().any(|c| c == a), "{a} -> {b} not symmetric");
            }
        }
    }

    #[test]
    fn tripods_alternate() {
        let t0: Vec<Leg> = Leg::ALL.into_iter().filter(|l| l.tripod() == 0).collect();
        assert_eq!(t0, vec![Leg::L1, Leg::L3, Leg::R2]);
        for leg in Leg::ALL {
            for n in leg.neighbours() {
                assert_ne!(leg.tripod(), n.tripod(), "{leg} and {n} share a tripod");
            }
        }
    }

    #[test]
    fn joint_order_and_names() {
        assert_eq!(Leg::R1.joint(JointKind::Tibia), 11);
        let names: Vec<String> = joint_names().collect();
        assert_eq!(names.len(), NUM_JOINTS);
        assert_eq!(names[11], "R1_tibia");
        assert_eq!("r3".parse::<Leg>().unwrap(), Leg::R3);
        assert!("L4".parse::<Leg>().is_err());
        let all: Vec<Joint> = Joint::all().collect();
        assert_eq!(all.len(), NUM_JOINTS);
        for (i, j) in all.iter().enumerate() {
            assert_eq!(j.index(), i);
            assert_eq!(Joint::from_index(i), Some(*j));
            assert_eq!(j.to_string(), names[i]);
        }
        assert_eq!(Joint::from_index(NUM_JOINTS), None);
        assert_eq!(
            Joint::of_leg(Leg::R1)[2],
            Joint::new(Leg::R1, JointKind::Tibia)
        );
    }
}
