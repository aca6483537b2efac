//! What every hexapod process agrees on: the legs and their neighbours, the configuration
//! of a run, the message types, the services of the bus, clocks and latency statistics.

pub mod bus;
pub mod clock;
pub mod config;
pub mod ddpg;
pub mod latency;
pub mod logging;
pub mod messages;
pub mod policy_io;
pub mod provenance;
pub mod run_config;
pub mod topology;

pub use config::{Actuation, ConfigError, Contact, InitialPose, ServoConfig, SimConfig};
pub use run_config::RunConfig;
pub use topology::{JOINTS_PER_LEG, JointKind, LEG_COUNT, Leg, NUM_JOINTS};
