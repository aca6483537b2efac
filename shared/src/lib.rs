//! What every hexapod process agrees on: the legs and their neighbours, the configuration
//! of a run, the message types and the services of the bus.

pub mod bus;
pub mod config;
pub mod messages;
pub mod topology;

pub use config::{Actuation, ConfigError, Contact, InitialPose, ServoConfig, SimConfig};
pub use topology::{JOINTS_PER_LEG, JointKind, LEG_COUNT, Leg, NUM_JOINTS};
