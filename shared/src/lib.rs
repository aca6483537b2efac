//! What every hexapod process agrees on: the legs and their neighbours, the configuration
//! of a run, and (in later modules) the message types and the learning code.

pub mod config;
pub mod topology;

pub use config::{Actuation, ConfigError, InitialPose, ServoConfig, SimConfig};
pub use topology::{JOINTS_PER_LEG, JointKind, LEG_COUNT, Leg, NUM_JOINTS};
