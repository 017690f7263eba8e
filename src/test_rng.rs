//! The project's one pseudo-random generator (xorshift64\*): unit tests,
//! integration tests and the golden runs draw their inputs from it, and the
//! encoder simulation its edge jitter and lost counts
//! ([`crate::encoder::EdgeTracker::with_errors`]), so a sequence means the
//! same thing everywhere. Fast and deterministic, not statistically strong:
//! for tests and simulation only.

/// xorshift64\* (Vigna 2016): 64 bits of state, a period of 2⁶⁴ − 1.
#[doc(hidden)]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TestRng(u64);

impl TestRng {
    /// A generator started at `seed` (0, the one state it cannot leave,
    /// is taken as 1).
    #[must_use]
    pub const fn new(seed: u64) -> Self {
        Self(if seed == 0 { 1 } else { seed })
    }

    /// The next 64 bits.
    #[allow(clippy::should_implement_trait)]
    pub fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    /// True with probability `p_per_1024`/1024.
    pub fn chance(&mut self, p_per_1024: u32) -> bool {
        (self.next() >> 54) < u64::from(p_per_1024)
    }

    /// Uniform-enough in `0..n` (0 when `n` is 0).
    pub fn below(&mut self, n: u64) -> u64 {
        if n == 0 { 0 } else { self.next() % n }
    }

    /// The generator as a closure, for code that takes `FnMut() -> u64`.
    pub fn into_fn(mut self) -> impl FnMut() -> u64 {
        move || self.next()
    }
}
