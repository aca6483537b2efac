//! `independent`: a controller of its own for every leg, hearing its neighbours.

use super::Policy;
use crate::{LEG_COUNT, Leg};

/// One controller per leg; each sees its own joints, the torso and its neighbours' messages
/// of the previous step.
#[derive(Clone, Copy, Debug)]
pub struct Independent;

impl Policy for Independent {
    fn name(&self) -> &'static str {
        "independent"
    }

    fn groups(&self) -> [u8; LEG_COUNT] {
        Leg::ALL.map(|l| l.index() as u8)
    }

    fn hears_neighbours(&self) -> bool {
        true
    }
}
