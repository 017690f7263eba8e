//! SIGINT/SIGTERM → a flag the loops poll. iceoryx2's own handling is
//! disabled on every node and WaitSet of the server and the bench's children
//! ([`qos::create_server_node`](crate::ipc::qos::create_server_node)), so that
//! spin and hybrid loops (which never block in iceoryx2) stop the same way as
//! event loops. Client nodes keep iceoryx2's handling (their waits end with
//! `ClientError::Interrupted`).

use std::sync::atomic::{AtomicBool, Ordering};

static TERMINATE: AtomicBool = AtomicBool::new(false);

extern "C" fn on_signal(_sig: libc::c_int) {
    // Async-signal-safe: a relaxed atomic store.
    TERMINATE.store(true, Ordering::Relaxed);
}

/// Install the handler for SIGINT and SIGTERM (idempotent) and return the flag.
pub fn install_termination_handler() -> &'static AtomicBool {
    for sig in [libc::SIGINT, libc::SIGTERM] {
        // SAFETY: `sa` is zero-initialised (a valid empty sigaction), its handler is an
        // `extern "C" fn(c_int)` that only performs an atomic store, which is
        // async-signal-safe; no SA_SIGINFO, so the one-argument form is correct.
        unsafe {
            let mut sa: libc::sigaction = core::mem::zeroed();
            sa.sa_sigaction = on_signal as extern "C" fn(libc::c_int) as libc::sighandler_t;
            libc::sigemptyset(&mut sa.sa_mask);
            sa.sa_flags = libc::SA_RESTART;
            libc::sigaction(sig, &sa, core::ptr::null_mut());
        }
    }
    &TERMINATE
}

static RELOAD: AtomicBool = AtomicBool::new(false);

extern "C" fn on_hup(_sig: libc::c_int) {
    // Async-signal-safe: a relaxed atomic store.
    RELOAD.store(true, Ordering::Relaxed);
}

/// Install the SIGHUP handler (idempotent) and return its flag: set by each
/// SIGHUP, cleared by whoever acts on it (the control thread reloads the
/// configuration file).
pub fn install_reload_handler() -> &'static AtomicBool {
    // SAFETY: as in `install_termination_handler`: a zeroed sigaction whose handler
    // only performs an atomic store (async-signal-safe).
    unsafe {
        let mut sa: libc::sigaction = core::mem::zeroed();
        sa.sa_sigaction = on_hup as extern "C" fn(libc::c_int) as libc::sighandler_t;
        libc::sigemptyset(&mut sa.sa_mask);
        sa.sa_flags = libc::SA_RESTART;
        libc::sigaction(libc::SIGHUP, &sa, core::ptr::null_mut());
    }
    &RELOAD
}

/// Whether SIGINT or SIGTERM arrived.
pub fn termination_requested() -> bool {
    TERMINATE.load(Ordering::Relaxed)
}
