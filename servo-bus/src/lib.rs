//! The real PhantomX on the bus of a run: `servo-bus serve` takes `sim-server`'s place when the
//! run config has `[hardware] kind = "dynamixel"`, drives the 18 AX-12A servos over Dynamixel
//! protocol 1.0 and publishes the `BodyState` the six leg processes and the coordinator
//! already consume, so that they run unchanged. The `dxl-emulator` crate answers as those 18
//! servos on a pseudo-terminal, their motion from the simulator's physics, so that all of it
//! is tested without a robot; this crate builds without the physics. See docs/hardware.md.
#![cfg_attr(test, allow(clippy::too_many_lines))]

pub mod ax12;
pub mod bench;
pub mod chain;
pub mod deadman;
pub mod estimate;
pub mod imu;
pub mod protocol;
pub mod serve;
pub mod servos;
pub mod signals;

/// Sleeps of this process end within a µs of their time rather than Linux's default 50 µs
/// timer slack: the bus's transactions are a few hundred µs each.
pub fn fine_timers() {
    // SAFETY: prctl(PR_SET_TIMERSLACK) sets this thread's slack (inherited by later threads).
    unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1000u64) };
}
