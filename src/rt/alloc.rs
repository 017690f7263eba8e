//! A counting global allocator: proves that the real-time thread does not
//! allocate after start-up. The binary installs it; the loop arms it for its
//! own thread once every port and buffer exists.
//!
//! ```ignore
//! #[global_allocator]
//! static GLOBAL: encoder_estimator::rt::alloc::CountingAllocator =
//!     encoder_estimator::rt::alloc::CountingAllocator;
//! ```

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

static ARMED_ALLOCATIONS: AtomicU64 = AtomicU64::new(0);
static FOREIGN_ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

thread_local! {
    static ARMED: Cell<bool> = const { Cell::new(false) };
    static FOREIGN: Cell<bool> = const { Cell::new(false) };
}

/// The system allocator, counting allocations made on armed threads.
#[derive(Debug, Clone, Copy, Default)]
pub struct CountingAllocator;

#[inline]
fn note() {
    // `try_with`: during thread teardown the TLS slot may be gone; then do not count.
    if ARMED.try_with(Cell::get).unwrap_or(false) {
        if FOREIGN.try_with(Cell::get).unwrap_or(false) {
            FOREIGN_ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        } else {
            ARMED_ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
        }
    }
}

// SAFETY: every method forwards to `System` with the caller's arguments
// unchanged, so `System`'s guarantees hold; the counting touches only a
// const-initialised thread-local `Cell<bool>` (no allocation, no destructor)
// and an atomic.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note();
        // SAFETY: forwarded contract of `GlobalAlloc::alloc`.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note();
        // SAFETY: forwarded contract of `GlobalAlloc::alloc_zeroed`.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: forwarded contract of `GlobalAlloc::dealloc`.
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note();
        // SAFETY: forwarded contract of `GlobalAlloc::realloc`.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

/// Start (true) or stop (false) counting allocations of the calling thread.
pub fn arm_current_thread(armed: bool) {
    ARMED.with(|a| a.set(armed));
}

/// Run `f` (a call into a dependency) with its allocations counted apart, in
/// [`foreign_allocations`]. iceoryx2 0.10 allocates one small reference-counted
/// block per loaned sample and some on connection changes; this separates them
/// from this crate's own code, which must not allocate at all.
#[inline]
pub fn foreign<R>(f: impl FnOnce() -> R) -> R {
    let _ = FOREIGN.try_with(|c| c.set(true));
    let r = f();
    let _ = FOREIGN.try_with(|c| c.set(false));
    r
}

/// Allocations made inside [`foreign`] calls on armed threads.
pub fn foreign_allocations() -> u64 {
    FOREIGN_ALLOCATIONS.load(Ordering::Relaxed)
}

/// Allocations counted on armed threads so far (outside [`foreign`] calls).
pub fn armed_allocations() -> u64 {
    ARMED_ALLOCATIONS.load(Ordering::Relaxed)
}

/// Whether [`CountingAllocator`] is the global allocator of this process
/// (probes with one armed allocation).
pub fn counting_installed() -> bool {
    let before = armed_allocations();
    arm_current_thread(true);
    let b = std::hint::black_box(Box::new(0u64));
    arm_current_thread(false);
    drop(b);
    let after = armed_allocations();
    ARMED_ALLOCATIONS.fetch_sub(after - before, Ordering::Relaxed);
    after > before
}
