//! The physics of the PhantomX hexapod in rapier3d, as a library: the robot model from its
//! URDF, the AX-12A actuator model, the simulation step with its sensors, and named poses.
//! The `sim-server` binary serves it; tests and benchmarks use it directly.

pub mod actuator;
pub mod alloc_count;
pub mod bench;
pub mod command_path;
pub mod fidelity;
pub use robot::pose;
pub mod sim;
pub mod task;

/// The robot model lives in the `robot` crate (no physics engine), for the tools that only draw it.
pub use robot as model;
pub use robot::{ModelError, RobotModel};
pub use sim::{JointMode, SensorState, Simulation};
