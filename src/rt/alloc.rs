//! A counting global allocator: proves that the real-time thread does not
//! allocate after start-up. The binary installs it; the loop arms it for its
//! own thread once every port and buffer exists.
//!
//! iceoryx2 0.10 allocates inside some calls the loop must make: one small
//! reference-counted block per loaned sample, a snapshot when the publisher
//! list is read, small buffers per WaitSet wake-up. On an armed thread, inside
//! [`foreign`], such a block (up to [`POOL_BLOCK_MAX`] bytes) is served from
//! a static pool of fixed blocks in three size classes instead of the heap: no `malloc`, no lock, no
//! syscall, no page fault (the pool lies in `.bss`, locked and faulted in by
//! `mlockall`, touched once by [`prefault_pool`] otherwise). Claiming a block
//! is one `fetch_or` on a bitmap word, releasing it one `fetch_and`, from any
//! thread. What the pool cannot serve (a larger block, the pool exhausted)
//! goes to the heap and is counted in [`foreign_allocations`]; what it serves
//! is counted in [`pool_allocations`]. This crate's own code is never served
//! by the pool: its allocations count in [`armed_allocations`], which must
//! stay 0.
//!
//! ```ignore
//! #[global_allocator]
//! static GLOBAL: encoder_estimator::rt::alloc::CountingAllocator =
//!     encoder_estimator::rt::alloc::CountingAllocator;
//! ```

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::{Cell, UnsafeCell};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};

static ARMED_ALLOCATIONS: AtomicU64 = AtomicU64::new(0);
static FOREIGN_ALLOCATIONS: AtomicU64 = AtomicU64::new(0);
static POOL_ALLOCATIONS: AtomicU64 = AtomicU64::new(0);

/// Largest alignment a pool block satisfies.
pub const POOL_ALIGN: usize = 64;

/// Fixed blocks of `SIZE` bytes, `WORDS × 64` of them, with a bitmap of the
/// ones in use.
#[repr(C, align(64))]
struct Pool<const SIZE: usize, const BLOCKS: usize, const WORDS: usize> {
    blocks: [Block<SIZE>; BLOCKS],
    /// Bit `i % 64` of word `i / 64` set: block `i` is in use (the bits past
    /// `BLOCKS` are set from the start).
    used: [AtomicU64; WORDS],
    /// The word to look in first (the last one a block came from).
    hint: AtomicUsize,
}

#[repr(C, align(64))]
struct Block<const SIZE: usize>(UnsafeCell<[u8; SIZE]>);

// SAFETY: a block's bytes are reached only through the pointer handed out
// by `Pool::claim`, and the bitmap gives each block to one owner at a time
// (an atomic `fetch_or` claims it, `fetch_and` releases it); the pool itself
// touches a block's bytes only in `prefault`, on blocks it has claimed.
unsafe impl<const SIZE: usize, const BLOCKS: usize, const WORDS: usize> Sync
    for Pool<SIZE, BLOCKS, WORDS>
{
}

impl<const SIZE: usize, const BLOCKS: usize, const WORDS: usize> Pool<SIZE, BLOCKS, WORDS> {
    const fn new() -> Self {
        assert!(WORDS * 64 >= BLOCKS && (WORDS - 1) * 64 < BLOCKS);
        let mut used = [const { AtomicU64::new(0) }; WORDS];
        let spare = WORDS * 64 - BLOCKS;
        if spare > 0 {
            used[WORDS - 1] = AtomicU64::new(!0u64 << (64 - spare));
        }
        Self {
            blocks: [const { Block(UnsafeCell::new([0; SIZE])) }; BLOCKS],
            used,
            hint: AtomicUsize::new(0),
        }
    }

    /// A free block, marked used; `None` when every block is in use.
    fn claim(&self) -> Option<*mut u8> {
        let start = self.hint.load(Ordering::Relaxed);
        for k in 0..WORDS {
            let w = (start + k) % WORDS;
            let mut word = self.used[w].load(Ordering::Relaxed);
            while word != u64::MAX {
                let bit = (!word).trailing_zeros() as usize;
                let prev = self.used[w].fetch_or(1 << bit, Ordering::Acquire);
                if prev & (1 << bit) == 0 {
                    self.hint.store(w, Ordering::Relaxed);
                    return Some(self.blocks[w * 64 + bit].0.get().cast());
                }
                word = prev | (1 << bit);
            }
        }
        None
    }

    /// The block index of `ptr` if it points into this pool.
    fn index_of(&self, ptr: *mut u8) -> Option<usize> {
        let offset = (ptr as usize).wrapping_sub(self.blocks.as_ptr() as usize);
        (offset < BLOCKS * SIZE).then_some(offset / SIZE)
    }

    fn release(&self, index: usize) {
        self.used[index / 64].fetch_and(!(1 << (index % 64)), Ordering::Release);
    }

    /// Touches every page of every free block once.
    fn prefault(&self) {
        let mut claimed = [0u64; WORDS];
        while let Some(block) = self.claim() {
            for page in (0..SIZE).step_by(4096) {
                // SAFETY: `claim` gave this block to us alone (its bit was
                // clear and we set it); `page < SIZE`, in bounds of the block.
                unsafe { std::ptr::write_volatile(block.add(page), 0) };
            }
            let i = self.index_of(block).unwrap_or(0);
            claimed[i / 64] |= 1 << (i % 64);
        }
        for (w, bits) in claimed.iter().enumerate() {
            self.used[w].fetch_and(!bits, Ordering::Release);
        }
    }
}

/// The size classes, smallest first: what iceoryx2 0.10 allocates on the
/// loop's thread (measured with `serve` and `source`, every wait mode): a
/// ~100-byte block per loaned sample and per WaitSet wake-up; at a
/// publisher's connection, blocks of 256 B–4 KiB and one of ~290 KiB.
const SMALL_BLOCK: usize = 256;
const MEDIUM_BLOCK: usize = 4096;
/// The largest block the pool serves, bytes.
pub const POOL_BLOCK_MAX: usize = 512 * 1024;
static SMALL: Pool<SMALL_BLOCK, 512, 8> = Pool::new(); // 128 KiB
static MEDIUM: Pool<MEDIUM_BLOCK, 32, 1> = Pool::new(); // 128 KiB
static LARGE: Pool<POOL_BLOCK_MAX, 4, 1> = Pool::new(); // 2 MiB

/// Whether an allocation on this thread may come from the pool.
#[inline]
fn pooled(layout: Layout) -> bool {
    layout.size() <= POOL_BLOCK_MAX
        && layout.align() <= POOL_ALIGN
        && ARMED.try_with(Cell::get).unwrap_or(false)
        && FOREIGN.try_with(Cell::get).unwrap_or(false)
}

/// A pool block for `layout` if this is an armed thread's foreign call and a
/// block of its class (or a larger one) is free; counted in [`pool_allocations`].
#[inline]
fn from_pool(layout: Layout) -> Option<*mut u8> {
    if !pooled(layout) {
        return None;
    }
    let size = layout.size();
    let block = (size <= SMALL_BLOCK)
        .then(|| SMALL.claim())
        .flatten()
        .or_else(|| (size <= MEDIUM_BLOCK).then(|| MEDIUM.claim()).flatten())
        .or_else(|| LARGE.claim())?;
    POOL_ALLOCATIONS.fetch_add(1, Ordering::Relaxed);
    Some(block)
}

/// Releases the pool block `ptr` points to; `None` if `ptr` is not the pool's.
#[inline]
fn pool_release(ptr: *mut u8) -> Option<()> {
    if let Some(i) = SMALL.index_of(ptr) {
        SMALL.release(i);
    } else if let Some(i) = MEDIUM.index_of(ptr) {
        MEDIUM.release(i);
    } else {
        LARGE.release(LARGE.index_of(ptr)?);
    }
    Some(())
}

/// The capacity of the pool block `ptr` points to, bytes, if it is one.
#[inline]
fn pool_capacity(ptr: *mut u8) -> Option<usize> {
    if SMALL.index_of(ptr).is_some() {
        Some(SMALL_BLOCK)
    } else if MEDIUM.index_of(ptr).is_some() {
        Some(MEDIUM_BLOCK)
    } else {
        LARGE.index_of(ptr).map(|_| POOL_BLOCK_MAX)
    }
}

/// Touches every free pool block once, so that no page of the pool faults
/// on the real-time path even without `mlockall`. Call before arming.
pub fn prefault_pool() {
    SMALL.prefault();
    MEDIUM.prefault();
    LARGE.prefault();
}

thread_local! {
    static ARMED: Cell<bool> = const { Cell::new(false) };
    static FOREIGN: Cell<bool> = const { Cell::new(false) };
}

/// The system allocator, counting allocations made on armed threads, and
/// serving iceoryx2's on the armed threads from the pool (see the module doc).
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
        if let Some(block) = from_pool(layout) {
            return block;
        }
        note();
        // SAFETY: forwarded contract of `GlobalAlloc::alloc`.
        unsafe { System.alloc(layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if let Some(block) = from_pool(layout) {
            // SAFETY: the block is ours and at least `layout.size()` bytes.
            unsafe { std::ptr::write_bytes(block, 0, layout.size()) };
            return block;
        }
        note();
        // SAFETY: forwarded contract of `GlobalAlloc::alloc_zeroed`.
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        if pool_release(ptr).is_some() {
            return;
        }
        // SAFETY: forwarded contract of `GlobalAlloc::dealloc` (the pointer
        // is not the pool's, so `System` allocated it).
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let Some(capacity) = pool_capacity(ptr) else {
            note();
            // SAFETY: forwarded contract of `GlobalAlloc::realloc` (`System`
            // allocated `ptr`).
            return unsafe { System.realloc(ptr, layout, new_size) };
        };
        if new_size <= capacity {
            return ptr; // the block already holds `new_size` bytes
        }
        // SAFETY: the caller guarantees `new_size` forms a valid layout with
        // `layout.align()` (the contract of `realloc`).
        let new_layout = unsafe { Layout::from_size_align_unchecked(new_size, layout.align()) };
        // SAFETY: `new_layout` has a non-zero size (it exceeds a block's).
        let new = unsafe { self.alloc(new_layout) };
        if !new.is_null() {
            // SAFETY: both blocks are valid for `layout.size()` bytes (the old
            // one's size; the new one is larger) and do not overlap.
            unsafe { std::ptr::copy_nonoverlapping(ptr, new, layout.size()) };
            // SAFETY: `ptr` was allocated by this allocator with `layout`.
            unsafe { self.dealloc(ptr, layout) };
        }
        new
    }
}

/// Start (true) or stop (false) counting allocations of the calling thread.
pub fn arm_current_thread(armed: bool) {
    ARMED.with(|a| a.set(armed));
}

/// Whether the calling thread is armed (for a caller that arms around a call
/// and must restore what it found, as the C library's publish and receive do).
pub fn is_armed() -> bool {
    ARMED.try_with(Cell::get).unwrap_or(false)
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

/// Heap allocations made inside [`foreign`] calls on armed threads (what
/// the pool could not serve).
pub fn foreign_allocations() -> u64 {
    FOREIGN_ALLOCATIONS.load(Ordering::Relaxed)
}

/// Allocations inside [`foreign`] calls on armed threads served by the pool.
pub fn pool_allocations() -> u64 {
    POOL_ALLOCATIONS.load(Ordering::Relaxed)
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pool_gives_distinct_blocks_until_exhausted_then_none() {
        let sut: Pool<64, 70, 2> = Pool::new();
        let mut got: Vec<usize> = (0..70).map(|_| sut.claim().unwrap() as usize).collect();
        assert!(sut.claim().is_none(), "70 blocks, the 71st claim must fail");
        got.sort_unstable();
        got.dedup();
        assert_eq!(got.len(), 70, "every block handed out once");
        let base = sut.blocks.as_ptr() as usize;
        for (i, p) in got.iter().enumerate() {
            assert_eq!(*p, base + i * 64, "block {i} lies at its slot");
            assert_eq!(p % 64, 0, "aligned to 64");
        }
    }

    #[test]
    fn released_block_is_claimed_again_and_foreign_pointers_are_not_ours() {
        let sut: Pool<128, 64, 1> = Pool::new();
        let blocks: Vec<_> = (0..64).map(|_| sut.claim().unwrap()).collect();
        let i = sut.index_of(blocks[17]).unwrap();
        assert_eq!(i, 17);
        sut.release(i);
        assert_eq!(sut.claim(), Some(blocks[17]));
        let outside = Box::into_raw(Box::new(0u8));
        assert_eq!(sut.index_of(outside), None);
        // SAFETY: `outside` came from Box::into_raw just above.
        drop(unsafe { Box::from_raw(outside) });
        assert_eq!(
            sut.index_of(blocks[63].wrapping_add(128)),
            None,
            "one past the end"
        );
        assert_eq!(sut.index_of(blocks[63].wrapping_add(127)), Some(63));
    }

    #[test]
    fn prefault_leaves_every_block_free() {
        let sut: Pool<8192, 3, 1> = Pool::new();
        let held = sut.claim().unwrap();
        sut.prefault();
        let free: Vec<_> = (0..2).map(|_| sut.claim().unwrap()).collect();
        assert!(sut.claim().is_none());
        assert!(!free.contains(&held));
    }

    #[test]
    fn two_threads_never_get_the_same_block() {
        static SUT: Pool<64, 256, 4> = Pool::new();
        let take = |tag: u8| {
            (0..10_000)
                .map(|_| {
                    let p = SUT.claim().unwrap();
                    let i = SUT.index_of(p).unwrap();
                    // Hold it with our tag in it; a block given to both
                    // threads at once would show the other's tag.
                    // SAFETY: the block is ours until released.
                    unsafe { std::ptr::write_volatile(p, tag) };
                    for _ in 0..8 {
                        std::hint::spin_loop();
                    }
                    // SAFETY: as above.
                    let back = unsafe { std::ptr::read_volatile(p) };
                    SUT.release(i);
                    u64::from(back == tag)
                })
                .sum::<u64>()
        };
        let a = std::thread::spawn(move || take(1));
        let b = std::thread::spawn(move || take(2));
        assert_eq!(a.join().unwrap() + b.join().unwrap(), 20_000);
    }
}
