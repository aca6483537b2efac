//! What every hexapod process agrees on: the legs and their neighbours, the configuration
//! of a run, the message types and wire codes, the bus's topics, the run directory's
//! layout, clocks and latency statistics. No learning library: the physics server and the
//! experiment runner build this crate without burn (learning is the `learning` crate).
#![cfg_attr(test, allow(clippy::too_many_lines))]

pub mod bus_log;
pub mod clock;
pub mod config;
pub mod controller_config;
pub mod ddpg_config;
pub mod delay_line;
pub mod hardware;
pub mod latency;
pub mod latency_knobs;
pub mod logging;
pub mod messages;
pub mod placement;
pub mod policy;
pub mod policy_io;
pub mod process_args;
pub mod provenance;
pub mod run_config;
pub mod run_dir;
pub mod scenario;
pub mod step;
pub mod topics;
pub mod topology;
pub mod velocity;
pub mod wait;

pub use config::{Actuation, ConfigError, Contact, InitialPose, ServoConfig, SimConfig};
pub use run_config::RunConfig;
pub use step::Step;
pub use topology::{JOINTS_PER_LEG, Joint, JointKind, LEG_COUNT, Leg, NUM_JOINTS};

/// The robot's mass, kg: the sum of `robot/model/phantomx.urdf`'s links (checked by the
/// model's tests). The walk's cost of transport divides by this weight.
pub const ROBOT_MASS_KG: f32 = 2.3008;
