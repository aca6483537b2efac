//! `centralized`: the baseline the decentralized policies are measured against.

use super::{Decider, Policy};
use crate::LEG_COUNT;

/// One controller for all 18 joints with the whole body state, run by the coordinator; the
/// legs relay its commands, so the processes are the same as for the decentralized policies
/// and only who decides differs.
#[derive(Clone, Copy, Debug)]
pub struct Centralized;

impl Policy for Centralized {
    fn name(&self) -> &'static str {
        "centralized"
    }

    fn groups(&self) -> [u8; LEG_COUNT] {
        [0; LEG_COUNT]
    }

    fn decider(&self) -> Decider {
        Decider::Coordinator
    }
}
