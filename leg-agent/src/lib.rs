//! One leg of the hexapod as a library: its control step free of I/O ([`task::LegTask`]),
//! what it observes ([`observation`]), its scripted and learned controllers, and its one error
//! type ([`LegError`]). The `leg-agent` binary is the process around it, with the leg's bus
//! ports; `replay` drives the same task from a recorded bus log.

pub mod controller;
mod error;
pub mod learned;
pub mod observation;
pub mod task;

pub use error::LegError;
