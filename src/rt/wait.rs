//! How a real-time loop waits for the next frame — shared by the server and
//! by the bench's raw forwarder (the floor), so that both wait the same way.
//!
//! - `Spin`: busy-poll.
//! - `Event`: block on the publisher's event (a WaitSet), at most one period
//!   at a time.
//! - `Hybrid`: learn the frame phase from `sample_time_ns`,
//!   sleep with an absolute timer until a margin before the next expected
//!   frame, then poll; it sleeps every period, so the kernel's RT throttling
//!   never stalls it. With no source to follow (no frame yet, or none for
//!   [`IDLE_PERIODS`]) it blocks on the event, as `Event` does.

use crate::clock;
use std::sync::atomic::{AtomicBool, Ordering};

/// How the real-time loop waits for the next sample frame (`--wait`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[cfg_attr(feature = "cli", derive(clap::ValueEnum))]
pub enum WaitStrategy {
    /// Busy-poll the subscriber: lowest latency, burns the core.
    Spin,
    /// Block on the samples-ready event (WaitSet): cheapest, one wake-up per frame (~30 µs on a VM).
    Event,
    /// Learn the frame phase, sleep until a margin before the next frame, then poll.
    Hybrid,
}

impl WaitStrategy {
    /// The name used on the command line and in summaries.
    pub fn name(self) -> &'static str {
        match self {
            Self::Spin => "spin",
            Self::Event => "event",
            Self::Hybrid => "hybrid",
        }
    }
}

/// Periods without a frame after which `Hybrid` stops polling for the next
/// one and blocks on the event until a frame comes (the phase it would poll
/// at is then a guess: polling half of every period for it burnt half a core,
/// at SCHED_FIFO, on a server whose source had gone).
pub const IDLE_PERIODS: u64 = 8;

/// Lower-envelope tracker of the source's frame phase (hybrid mode).
///
/// Sources stamp `sample_time_ns` when they latch the counts; their own
/// wake-up jitter only ever makes a frame *late*, so the earliest observed
/// phase is the schedule. Early frames move the phase at once; late ones
/// move it by at most 0.5 µs per frame (drift between the two clocks'
/// periods), and a jump of more than half a period resynchronises.
#[derive(Debug, Clone, Copy)]
pub struct PhaseTracker {
    period_ns: u64,
    expected: Option<u64>,
}

impl PhaseTracker {
    /// A tracker for frames every `period_ns`, phase unknown.
    pub fn new(period_ns: u64) -> Self {
        Self {
            period_ns: period_ns.max(1),
            expected: None,
        }
    }

    /// Take the sample time of a received frame.
    pub fn observe(&mut self, sample_time_ns: u64) {
        let p = self.period_ns;
        self.expected = Some(match self.expected {
            None => sample_time_ns,
            Some(mut e) => {
                // Advance the prediction to the period nearest this sample.
                if e + p / 2 < sample_time_ns {
                    e += (sample_time_ns - e - p / 2).div_ceil(p) * p;
                }
                let diff = sample_time_ns as i64 - e as i64;
                if diff.unsigned_abs() > p / 2 || diff < 0 {
                    sample_time_ns
                } else {
                    e + (diff as u64).min(500)
                }
            }
        });
    }

    /// Whether no frame was seen yet, or none for [`IDLE_PERIODS`] before `now`.
    pub fn idle(&self, now: u64) -> bool {
        self.expected
            .is_none_or(|e| now.saturating_sub(e) > IDLE_PERIODS * self.period_ns)
    }

    /// The next expected sample time after `now`, once a frame was seen.
    pub fn next_after(&self, now: u64) -> Option<u64> {
        let mut e = self.expected? + self.period_ns;
        if e < now {
            e += ((now - e) / self.period_ns + 1) * self.period_ns;
        }
        Some(e)
    }
}

/// The waiting half of a loop: strategy, period, hybrid margin and phase.
#[derive(Debug, Clone, Copy)]
pub struct Waiter {
    strategy: WaitStrategy,
    period_ns: u64,
    margin_ns: u64,
    phase: PhaseTracker,
}

impl Waiter {
    /// A waiter for frames every `period_ns`; `margin_ns` is the hybrid wake-up margin.
    pub fn new(strategy: WaitStrategy, period_ns: u64, margin_ns: u64) -> Self {
        Self {
            strategy,
            period_ns,
            margin_ns,
            phase: PhaseTracker::new(period_ns),
        }
    }

    /// Tell the hybrid phase tracker about a frame's sample time.
    #[inline]
    pub fn observe(&mut self, sample_time_ns: u64) {
        self.phase.observe(sample_time_ns);
    }

    /// Wait for the next frame: `take` polls the subscriber, `block(ns)` blocks
    /// on the event for at most `ns` (`event`; `hybrid` with no source). Returns `None` when
    /// `until_ns` (the loop's next other duty) passes, when a hybrid wait
    /// gives up on a missing frame, or when `stop` is set. No allocation.
    #[inline]
    pub fn wait<S>(
        &mut self,
        mut take: impl FnMut() -> Option<S>,
        mut block: impl FnMut(u64),
        until_ns: u64,
        stop: &AtomicBool,
    ) -> Option<S> {
        match self.strategy {
            WaitStrategy::Spin => spin_until(&mut take, until_ns, stop),
            WaitStrategy::Event => {
                let now = clock::monotonic_ns();
                block(self.period_ns.min(until_ns.saturating_sub(now)).max(1));
                take()
            }
            WaitStrategy::Hybrid => {
                if let Some(s) = take() {
                    return Some(s);
                }
                let now = clock::monotonic_ns();
                let Some(next) = self.phase.next_after(now).filter(|_| !self.phase.idle(now))
                else {
                    block(self.period_ns.min(until_ns.saturating_sub(now)).max(1));
                    return take();
                };
                let wake = next.saturating_sub(self.margin_ns).min(until_ns);
                if wake > now + 2_000 {
                    clock::sleep_until_ns(wake);
                }
                // Poll until the frame arrives or half a period past the margin.
                let give_up = clock::monotonic_ns().max(wake) + self.margin_ns + self.period_ns / 2;
                spin_until(&mut take, give_up.min(until_ns), stop)
            }
        }
    }
}

#[inline]
fn spin_until<S>(
    take: &mut impl FnMut() -> Option<S>,
    until_ns: u64,
    stop: &AtomicBool,
) -> Option<S> {
    let mut spins = 0u32;
    loop {
        if let Some(s) = take() {
            return Some(s);
        }
        spins = spins.wrapping_add(1);
        if spins % 64 == 0 && (stop.load(Ordering::Relaxed) || clock::monotonic_ns() >= until_ns) {
            return None;
        }
        core::hint::spin_loop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const P: u64 = 150_000;

    #[test]
    fn phase_tracker_follows_the_earliest_frames() {
        let mut sut = PhaseTracker::new(P);
        assert_eq!(sut.next_after(0), None);
        sut.observe(1_000_000);
        // Late frames (source jitter) move the phase by at most 0.5 µs.
        sut.observe(1_000_000 + P + 20_000);
        assert_eq!(
            sut.next_after(1_000_000 + P + 20_000),
            Some(1_000_000 + 2 * P + 500)
        );
        // An early frame moves it at once.
        sut.observe(1_000_000 + 2 * P - 1_000);
        assert_eq!(
            sut.next_after(1_000_000 + 2 * P),
            Some(1_000_000 + 3 * P - 1_000)
        );
    }

    #[test]
    fn phase_tracker_resynchronises_after_a_jump() {
        let mut sut = PhaseTracker::new(P);
        sut.observe(1_000_000);
        sut.observe(1_000_000 + 10 * P + P / 2 + 7);
        assert_eq!(sut.next_after(0), Some(1_000_000 + 11 * P + P / 2 + 7));
    }

    #[test]
    fn phase_tracker_skips_missed_periods() {
        let mut sut = PhaseTracker::new(P);
        sut.observe(1_000_000);
        assert_eq!(
            sut.next_after(1_000_000 + 5 * P + 1),
            Some(1_000_000 + 6 * P)
        );
    }

    #[test]
    fn wait_returns_a_queued_frame_in_every_mode() {
        let stop = AtomicBool::new(false);
        for strategy in [
            WaitStrategy::Spin,
            WaitStrategy::Event,
            WaitStrategy::Hybrid,
        ] {
            let mut sut = Waiter::new(strategy, P, 30_000);
            let mut queue = vec![7u32];
            let got = sut.wait(
                || queue.pop(),
                |_| {},
                clock::monotonic_ns() + 10 * P,
                &stop,
            );
            assert_eq!(got, Some(7), "{strategy:?}");
        }
    }

    /// One wait of `sut` for a frame that does not come, until `periods`
    /// periods from now: (polls, blocks), each block at most a period.
    fn one_empty_wait(sut: &mut Waiter, periods: u64) -> (u32, u32) {
        let stop = AtomicBool::new(false);
        let (mut polls, mut blocks) = (0u32, 0u32);
        let got: Option<u32> = sut.wait(
            || {
                polls += 1;
                None
            },
            |ns| {
                blocks += 1;
                assert!((1..=P).contains(&ns), "{ns}");
            },
            clock::monotonic_ns() + periods * P,
            &stop,
        );
        assert_eq!(got, None);
        (polls, blocks)
    }

    #[test]
    fn hybrid_blocks_on_the_event_without_a_source_and_polls_with_one_works() {
        let mut sut = Waiter::new(WaitStrategy::Hybrid, P, 30_000);
        // No frame yet: one bounded block, no polling.
        let (polls, blocks) = one_empty_wait(&mut sut, 10);
        assert_eq!(blocks, 1);
        assert!(polls <= 2, "{polls} polls");
        // A source silent for more than IDLE_PERIODS: the same.
        sut.observe(clock::monotonic_ns().saturating_sub((IDLE_PERIODS + 2) * P));
        let (polls, blocks) = one_empty_wait(&mut sut, 10);
        assert_eq!(blocks, 1);
        assert!(polls <= 2, "{polls} polls");
        // A frame just now: no block; it polls until `until`. (A period of
        // 1 000 P: only a stall of 8 000 P = 1.2 s could make it look idle.)
        let mut sut = Waiter::new(WaitStrategy::Hybrid, 1_000 * P, 30_000);
        sut.observe(clock::monotonic_ns());
        let (polls, blocks) = one_empty_wait(&mut sut, 3);
        assert_eq!(blocks, 0);
        assert!(polls > 2, "{polls} polls");
    }

    #[test]
    fn wait_gives_up_at_until_or_stop() {
        let stop = AtomicBool::new(false);
        for strategy in [WaitStrategy::Spin, WaitStrategy::Hybrid] {
            let mut sut = Waiter::new(strategy, P, 30_000);
            let until = clock::monotonic_ns() + 2 * P;
            assert_eq!(sut.wait(|| None::<u32>, |_| {}, until, &stop), None);
            if strategy == WaitStrategy::Spin {
                assert!(clock::monotonic_ns() >= until);
            }
        }
        stop.store(true, Ordering::Relaxed);
        let mut sut = Waiter::new(WaitStrategy::Spin, P, 30_000);
        assert_eq!(sut.wait(|| None::<u32>, |_| {}, u64::MAX, &stop), None);
    }
}
