//! The flight recorder's logic: which messages it keeps ([`selection`]), and the replay of a
//! leg from the log it writes ([`replay`]). The `recorder` and `replay` binaries are their I/O.

pub mod replay;
pub mod selection;
