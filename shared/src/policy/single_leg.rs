//! `single-leg`: the paper's stand-up policy (its Fig. 2, left).

use super::Policy;
use crate::{JointKind, LEG_COUNT};

/// One controller for all six legs, acting on femur and tibia with the coxa held; it sees
/// its own femur and tibia angle and velocity, torso height, roll and pitch.
#[derive(Clone, Copy, Debug)]
pub struct SingleLeg;

impl Policy for SingleLeg {
    fn name(&self) -> &'static str {
        "single-leg"
    }

    fn groups(&self) -> [u8; LEG_COUNT] {
        [0; LEG_COUNT]
    }

    fn joints(&self) -> &'static [JointKind] {
        &[JointKind::Femur, JointKind::Tibia]
    }
}
