//! SIGINT and SIGTERM as a flag, through iceoryx2's signal handler (the one its WaitSets
//! consult), so that a move between poses, which waits on no WaitSet, stops on them too.

use iceoryx2_bb_posix::signal::SignalHandler;
use std::sync::atomic::{AtomicBool, Ordering};

static TERMINATED: AtomicBool = AtomicBool::new(false);

/// Catches SIGINT and SIGTERM from now on (call first thing).
pub fn install() {
    let _ = SignalHandler::last_signal();
}

/// Whether SIGINT or SIGTERM has come (once it has, it stays true).
pub fn terminated() -> bool {
    if SignalHandler::termination_requested() {
        TERMINATED.store(true, Ordering::Relaxed);
    }
    TERMINATED.load(Ordering::Relaxed)
}
