//! How a process waits for its next message: the one setting the bus, the latency knobs and
//! the run configuration all name.

use serde::{Deserialize, Serialize};

/// How a process waits for its next message.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum WaitStrategy {
    /// Block in the WaitSet until notified (no CPU while waiting).
    #[default]
    Block,
    /// Poll for up to `spin_us` µs, yielding the CPU between polls, then block.
    SpinThenBlock,
    /// Poll and yield for the whole wait (fastest; keeps a core busy while waiting).
    Yield,
}
