//! [`FrameProcessor::check`]: the checks of one frame, in wire order, in
//! named steps (the header, the sequence number against the last accepted
//! frame, the sample time against the period grid, one vectorised pass over
//! the axes, the control requests pending), and that pass itself.

use super::reseed::Why;
use super::{
    Checked, FrameProcessor, MAX_GAP_FRAMES, Outcome, REORDER_WINDOW, Rejection, SampleTiming,
};
use crate::filter::Dispatch;
use crate::filter::simd::multiversioned;
use crate::ipc::abi::{
    ABI_VERSION, AxisSample, SampleHeader, axis_status, frame_flags, sample_flags,
};

impl FrameProcessor {
    /// The checks of one frame, in wire order, and its inputs de-interleaved
    /// and sanitised: `Ok` when the frame is to be stepped, `Err` with the
    /// outcome when there is nothing to step (duplicate, late, rejected).
    pub fn check(
        &mut self,
        header: &SampleHeader,
        samples: &[AxisSample],
    ) -> Result<Checked, Outcome> {
        if let Some(r) = self.rejection(header, samples) {
            self.counters.rejected += 1;
            return Err(Outcome::Rejected(r));
        }
        let mut checked = self.sequence(header)?;
        self.accept(header);
        // `reinit` is, so far, whether every axis re-initialises.
        let jumps = self.check_lanes(samples, checked.periods, checked.reinit);
        checked.reinit |= jumps;
        if self.control_pending {
            checked.reinit |= self.take_control_requests(&mut checked.flags);
        }
        Ok(checked)
    }

    /// The header against the configuration: ABI version, axis count, slice length.
    #[inline]
    fn rejection(&self, header: &SampleHeader, samples: &[AxisSample]) -> Option<Rejection> {
        let n = self.axes();
        if header.abi_version != ABI_VERSION {
            Some(Rejection::AbiVersion(header.abi_version))
        } else if header.axis_count as usize != n {
            Some(Rejection::AxisCount(header.axis_count))
        } else if samples.len() != n {
            Some(Rejection::SliceLength(samples.len()))
        } else {
            None
        }
    }

    /// The frame's sequence number against the last accepted one: `Err` for
    /// a duplicate or a late frame, else the frame's flags, periods and
    /// timing, with `reinit` set when every axis re-initialises (the first
    /// frame, RESET, a new source, a sequence gone back, a gap beyond the limit).
    #[inline]
    fn sequence(&mut self, header: &SampleHeader) -> Result<Checked, Outcome> {
        let reset = header.flags & sample_flags::RESET != 0;
        let mut checked = Checked {
            flags: 0,
            periods: 1,
            reinit: true,
            elapsed: 1,
            why: Why::Rebase,
            timing: None,
        };
        match self.last_sequence {
            None => {}
            Some(last) if header.sequence == last && !reset && !self.new_source => {
                self.counters.duplicates += 1;
                return Err(Outcome::Duplicate);
            }
            Some(last)
                if header.sequence < last
                    && last - header.sequence <= REORDER_WINDOW
                    && !reset
                    && !self.new_source =>
            {
                self.counters.reordered += 1;
                return Err(Outcome::Late);
            }
            Some(last) => self.follow(header, last, reset, &mut checked),
        }
        if checked.reinit {
            checked.flags |= frame_flags::REINIT;
            checked.periods = 1;
            self.grid_phase_ns = header
                .sample_time_ns
                .wrapping_sub(header.sequence.wrapping_mul(self.period_ns));
        }
        Ok(checked)
    }

    /// A frame that is neither a duplicate nor late, after the last accepted
    /// one `last`: count the frames lost in a gap, and either restart (why
    /// every axis re-initialises) or predict through the gap (the periods to
    /// step, the sample time measured against them).
    #[inline]
    fn follow(&mut self, header: &SampleHeader, last: u64, reset: bool, checked: &mut Checked) {
        let mut missing = 0;
        if header.sequence > last {
            missing = header.sequence - last - 1;
            if missing > 0 {
                self.counters.lost = self.counters.lost.saturating_add(missing);
                checked.flags |= frame_flags::GAP;
            }
            if !self.new_source {
                checked.elapsed = header.sequence - last;
            }
        }
        let back = header.sequence < last;
        checked.reinit = reset || self.new_source || back || missing > MAX_GAP_FRAMES;
        if checked.reinit {
            self.counters.restarts += 1;
            // (`reset` is the only rebase here: there was a last frame.)
            checked.why = if reset {
                Why::Rebase
            } else if self.new_source || back {
                Why::Restart
            } else {
                Why::Gap
            };
        } else {
            checked.periods = missing as u32 + 1;
            checked.timing = Some(self.sample_timing(header, checked.periods, &mut checked.flags));
        }
    }

    /// The sample time must have moved by the same number of periods as the
    /// sequence (to within half of one): the sequence is what the filters
    /// step by; a disagreement is flagged TIME_MISMATCH into `flags` and
    /// counted. Returns what the warning will say which it is from: the step
    /// per period, and the lateness behind the earliest grid phase.
    #[inline]
    fn sample_timing(
        &mut self,
        header: &SampleHeader,
        periods: u32,
        flags: &mut u32,
    ) -> SampleTiming {
        let expected = u64::from(periods).saturating_mul(self.period_ns);
        let moved = header.sample_time_ns.wrapping_sub(self.last_time_ns) as i64;
        if moved < 0 || (moved as u64).abs_diff(expected) > self.period_ns / 2 {
            *flags |= frame_flags::TIME_MISMATCH;
            self.counters.time_mismatch += 1;
        }
        let phase = header
            .sample_time_ns
            .wrapping_sub(header.sequence.wrapping_mul(self.period_ns));
        let behind = phase.wrapping_sub(self.grid_phase_ns) as i64;
        if behind < 0 {
            self.grid_phase_ns = phase;
        }
        SampleTiming {
            step_ns: if moved < 0 {
                0
            } else {
                moved as u64 / u64::from(periods)
            },
            lateness_ns: behind.max(0) as u64,
        }
    }

    /// The frame is accepted: it is the last one now, and the input not stale.
    #[inline]
    fn accept(&mut self, header: &SampleHeader) {
        self.new_source = false;
        self.first_sequence.get_or_insert(header.sequence);
        self.last_sequence = Some(header.sequence);
        self.last_time_ns = header.sample_time_ns;
        self.stale = false;
        self.counters.frames += 1;
    }

    /// Per axis, in wire order: de-interleave, sanitise ă, flag; one
    /// vectorised pass over the frame ([`CheckLanes`]), its invalid ă and
    /// count jumps counted. Returns whether some axis jumped.
    #[inline]
    fn check_lanes(&mut self, samples: &[AxisSample], periods: u32, reinit_all: bool) -> bool {
        let gap_bit = if periods > 1 { axis_status::GAP } else { 0 };
        let reinit_bit = if reinit_all { axis_status::REINIT } else { 0 };
        let lanes = CheckLanes {
            samples,
            accel_max: &self.accel_max,
            max_step: &self.max_step,
            accel: &mut self.accel,
            edge_age: &mut self.edge_age,
            status: &mut self.status,
            last: &mut self.last_count,
        };
        let (invalid, jumps) = lanes.run(self.dispatch, gap_bit | reinit_bit, reinit_all, periods);
        let (invalid, jumps) = (u64::from(invalid), u64::from(jumps));
        self.counters.invalid_inputs += invalid;
        self.counters.count_jumps += jumps;
        jumps > 0
    }

    /// Rare: a control request reset or retuned some axes since the last
    /// frame: flag them (REINIT, RETUNED; RETUNED into the frame's `flags`
    /// too). Returns whether some axis re-initialises.
    #[inline]
    fn take_control_requests(&mut self, flags: &mut u32) -> bool {
        let mut reinit = false;
        for ((status, reset), retuned) in self
            .status
            .iter_mut()
            .zip(&mut self.reset_pending)
            .zip(&mut self.retuned_pending)
        {
            if core::mem::take(reset) {
                *status |= axis_status::REINIT;
                reinit = true;
            }
            if core::mem::take(retuned) {
                *status |= axis_status::RETUNED;
                *flags |= frame_flags::RETUNED;
            }
        }
        self.control_pending = false;
        reinit
    }
}

/// The per-axis arrays of [`FrameProcessor::check`]'s pass over a frame.
pub(super) struct CheckLanes<'a> {
    pub(super) samples: &'a [AxisSample],
    pub(super) accel_max: &'a [f32],
    pub(super) max_step: &'a [u32],
    pub(super) accel: &'a mut [f32],
    pub(super) edge_age: &'a mut [u32],
    pub(super) status: &'a mut [u32],
    pub(super) last: &'a mut [i32],
}

impl CheckLanes<'_> {
    /// The pass, in the variant `dispatch` names: (invalid ă, count jumps).
    #[inline]
    pub(super) fn run(
        self,
        dispatch: Dispatch,
        base_status: u32,
        reinit_all: bool,
        periods: u32,
    ) -> (u32, u32) {
        // No count jump is looked for in a frame that re-initialises every axis.
        let periods = if reinit_all { 0 } else { periods };
        // The slices go to the pass one by one, not in this struct: only a
        // reference argument is `noalias` to LLVM, and with the struct the
        // AVX-512 variant grew 5 103 → 6 914 bytes of run-time overlap checks.
        let Self {
            samples: s,
            accel_max: m,
            max_step: j,
            accel: a,
            edge_age: e,
            status: st,
            last: l,
        } = self;
        match dispatch {
            Dispatch::Widest => check_widest(s, m, j, a, e, st, l, base_status, periods),
            Dispatch::Baseline => check_axes::<false>(s, m, j, a, e, st, l, base_status, periods),
        }
    }
}

/// One frame's pass over its axes (every slice `samples.len()` long or
/// longer): the counts into `last`, ă and edge ages de-interleaved; ă non-finite → 0 and
/// beyond ±amax → clamped, both flagged INVALID_INPUT; |Δcount| beyond
/// `max_step·periods` flagged COUNT_JUMP | REINIT (`periods = 0`: no jump
/// test). Returns (invalid ă, jumps). `ONE = true` is `periods = 1` with the
/// multiplication left out. 32-bit lanes only, selects instead of branches:
/// the loop vectorises.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
fn check_axes<const ONE: bool>(
    samples: &[AxisSample],
    accel_max: &[f32],
    max_step: &[u32],
    accel: &mut [f32],
    edge_age: &mut [u32],
    status: &mut [u32],
    last: &mut [i32],
    base_status: u32,
    periods: u32,
) -> (u32, u32) {
    let n = samples.len();
    let (accel_max, max_step, accel) = (&accel_max[..n], &max_step[..n], &mut accel[..n]);
    let (edge_age, status, last) = (&mut edge_age[..n], &mut status[..n], &mut last[..n]);
    let (mut invalid, mut jumps) = (0u32, 0u32);
    for i in 0..n {
        let s = samples[i];
        let (x, amax) = (s.expected_accel, accel_max[i]);
        let finite = x.is_finite();
        let bad = !finite || x.abs() > amax;
        // `x.clamp(-amax, amax)` for finite x, as selects.
        let clamped = if x < -amax {
            -amax
        } else if x > amax {
            amax
        } else {
            x
        };
        accel[i] = if finite { clamped } else { 0.0 };
        // |Δcount| ≤ 2^31 fits u32; so does the threshold (saturated).
        let step = s.count.wrapping_sub(last[i]).unsigned_abs();
        let limit = if ONE {
            max_step[i]
        } else {
            (u64::from(max_step[i]) * u64::from(periods)).min(u64::from(u32::MAX)) as u32
        };
        let jump = periods > 0 && step > limit;
        edge_age[i] = s.edge_age_ns;
        last[i] = s.count;
        status[i] = base_status
            | if bad { axis_status::INVALID_INPUT } else { 0 }
            | if jump {
                axis_status::COUNT_JUMP | axis_status::REINIT
            } else {
                0
            };
        invalid += u32::from(bad);
        jumps += u32::from(jump);
    }
    (invalid, jumps)
}

multiversioned! {
    /// [`check_axes`] in the widest variant, `periods = 1` (every frame but
    /// those after a loss) without the multiplication.
    #[allow(clippy::too_many_arguments)]
    fn check_widest(
        samples: &[AxisSample],
        accel_max: &[f32],
        max_step: &[u32],
        accel: &mut [f32],
        edge_age: &mut [u32],
        status: &mut [u32],
        last: &mut [i32],
        base_status: u32,
        periods: u32,
    ) -> (u32, u32) {
        let (s, m, j, a, e, st, l) = (samples, accel_max, max_step, accel, edge_age, status, last);
        if periods == 1 {
            check_axes::<true>(s, m, j, a, e, st, l, base_status, 1)
        } else {
            check_axes::<false>(s, m, j, a, e, st, l, base_status, periods)
        }
    }
}
