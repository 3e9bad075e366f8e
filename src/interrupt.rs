//! Cooperative interruption: one process-wide flag that long work polls
//! (generation checks it before every demo), so that Ctrl-C or SIGTERM ends
//! a run through its normal error path, which removes what it had
//! half-written. The binary's signal handler sets it; a library user may
//! set it from its own handler.

use std::sync::atomic::{AtomicBool, Ordering};

static REQUESTED: AtomicBool = AtomicBool::new(false);

/// Asks running work to stop at its next check.
pub fn request() {
    REQUESTED.store(true, Ordering::SeqCst);
}

/// True once [`request`] was called (and not [`clear`]ed).
pub fn requested() -> bool {
    REQUESTED.load(Ordering::SeqCst)
}

/// Clears the request (before starting new work in the same process).
pub fn clear() {
    REQUESTED.store(false, Ordering::SeqCst);
}
