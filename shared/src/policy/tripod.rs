//! `tripod`: one controller per tripod ({L1, R2, L3} and {R1, L2, R3}).

use super::Policy;
use crate::{LEG_COUNT, Leg};

/// One controller per tripod, all three joints; each leg sees its own three joints and the
/// torso.
#[derive(Clone, Copy, Debug)]
pub struct Tripod;

impl Policy for Tripod {
    fn name(&self) -> &'static str {
        "tripod"
    }

    fn groups(&self) -> [u8; LEG_COUNT] {
        Leg::ALL.map(|l| l.tripod() as u8)
    }
}
