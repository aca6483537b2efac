//! The one shape of a process's step.

use crate::clock::Monotonic;

/// A process's step: the simulator's (`sim_server::task::SimTask`), a leg's
/// (`leg_agent::task::LegTask`), the coordinator's. It takes one typed input, handed over at
/// `at` (the loop's clock when the input was received or, for a tick, when it fell due), and
/// writes its typed output into `out` (the loop's, reused, so that a step need not allocate).
///
/// A step does no I/O and reads no clock. What it needs of the disk or the bus it asks for in
/// its output, and the process's loop does that between steps (a leg's policy switch is
/// prepared before the step that uses it; a leader's checkpoint is written after the step that
/// made it due). So a test, or `replay`, drives a step from constructed or recorded messages,
/// and gets what the process would have got.
pub trait Step {
    type Input<'a>;
    type Output;
    type Error: std::error::Error + Send + Sync + 'static;

    /// One input, its output into `out` (overwritten).
    fn step(
        &mut self,
        at: Monotonic,
        input: &Self::Input<'_>,
        out: &mut Self::Output,
    ) -> Result<(), Self::Error>;
}
