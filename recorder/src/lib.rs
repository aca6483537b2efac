//! The flight recorder's logic: which messages it keeps ([`selection`]). The `recorder` binary
//! is its I/O; `replay` (its own crate, which links the learner) re-drives a leg from the log.

pub mod selection;
