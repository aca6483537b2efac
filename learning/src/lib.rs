//! Learning for the hexapod's controllers: DDPG ([`ddpg`]) and the [`Learner`] that a leg
//! group's leader and the coordinator's centralized controller both run. Only the processes
//! that learn (leg-agent, coordinator) build this crate and burn with it.
#![cfg_attr(test, allow(clippy::too_many_lines))]

pub mod ddpg;
pub mod learner;
pub mod worker;

pub use learner::{Learner, LearnerError};
pub use worker::{LearnerThread, WorkerError};
