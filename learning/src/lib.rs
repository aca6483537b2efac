//! Learning for the hexapod's controllers: the [`Agent`] with one of three algorithms, each
//! in a file of its own ([`ddpg`], [`td3`], [`crossq`]), and the [`Learner`] that a leg group's
//! leader and the coordinator's centralized controller both run. Only the processes that
//! learn (leg-agent, coordinator) build this crate and burn with it.
//!
//! | file | what it holds |
//! |---|---|
//! | `agent.rs` | the agent: acting, storing, the updates' dispatch to its algorithm, a policy switch's embedding |
//! | `update.rs` | what the algorithms' updates share: the actor and its optimizer (`Core`), a critic's step, what an update did |
//! | `ddpg.rs`, `td3.rs`, `crossq.rs` | each algorithm's critics and its `update`, top to bottom |
//! | `networks.rs` | the actor and critics in burn, CrossQ's batch renormalisation, the plain-array actor of the control loop |
//! | `explorer.rs`, `noise.rs` | acting: warm-up, exploration noise |
//! | `replay.rs` | the replay buffer and [`TransitionRef`], the one shape of a transition from a leg to it |
//! | `checkpoint.rs` | the networks and the training state on disk; a checkpoint folder written whole, checksummed, verified |
//! | `params.rs` | a module's parameters flat: targets, gradients, transplants |
//! | `learner.rs`, `worker.rs` | the learner around an agent, and the same on a thread of its own |
#![cfg_attr(test, allow(clippy::too_many_lines))]

pub mod agent;
pub mod checkpoint;
pub mod crossq;
pub mod ddpg;
pub mod explorer;
pub mod learner;
pub mod networks;
pub mod noise;
mod params;
pub mod replay;
pub mod td3;
mod update;
pub mod worker;

pub use agent::{Agent, UpdateStats, flush_subnormals_to_zero};
pub use checkpoint::CheckpointError;
pub use explorer::Explorer;
pub use learner::{Learner, LearnerError};
pub use networks::PlainActor;
pub use replay::TransitionRef;
pub use shared::ddpg_config::{Algorithm, DdpgConfig, NoiseConfig};
pub use worker::{LearnerThread, WorkerError};

#[cfg(test)]
mod tests;
