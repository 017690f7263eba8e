//! Frame processing: the part of the real-time loop that turns one received
//! sample frame into one estimate frame. Pure (no IPC, no clock, no
//! allocation after construction), so that it can be tested and fuzzed with
//! arbitrary bytes a client could send.
//!
//! Checks, in order: ABI version, axis count equal to the configuration,
//! slice length equal to the header, then the sequence number: a duplicate is
//! ignored, a gap of k frames is predicted through (k extra prediction steps,
//! flagged GAP), a backwards jump or the RESET flag re-initialises every
//! axis. Per axis: a non-finite or out-of-range ă is replaced (0 or clamped)
//! and flagged INVALID_INPUT; a count that moved further than ωmax allows in
//! the elapsed periods re-initialises that axis only (COUNT_JUMP).
#![forbid(unsafe_code)]

mod bank;
mod check;
mod reseed;

pub use bank::Retune;

use crate::counters::Counters;
use crate::filter::{AxisConfig, Dispatch, FilterSpec, SpecError};
use crate::ipc::abi::{AxisEstimate, AxisSample, SampleHeader, axis_status, frame_flags};
#[cfg(doc)]
use crate::{filter::BatchEstimator, ipc::abi::ABI_VERSION};
use bank::{Bank, BankAxes, NO_BANK, RETIRED};
use core::f64::consts::TAU;
use reseed::{FrameReinit, Reseed, Why};

/// Largest gap (in frames) that is predicted through; a longer one re-initialises.
pub const MAX_GAP_FRAMES: u64 = 1000;

/// A frame at most this far behind the last accepted one, from the same
/// source, arrived late (out of order): it is ignored. Further back is a
/// restart of the source's sequence: every axis is re-initialised.
pub const REORDER_WINDOW: u64 = 64;

use crate::config::AxisSetup;

/// Why a frame was rejected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejection {
    /// `abi_version` is not [`ABI_VERSION`].
    AbiVersion(u32),
    /// `axis_count` differs from the configuration.
    AxisCount(u32),
    /// The slice length differs from `axis_count`.
    SliceLength(usize),
}

/// What [`FrameProcessor::process`] did with a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    /// Estimates updated; publish them with these [`frame_flags`].
    Updated {
        /// Frame flags for the estimate header.
        flags: u32,
    },
    /// Same sequence as the last accepted frame: nothing to publish.
    Duplicate,
    /// Up to [`REORDER_WINDOW`] behind the last accepted frame: arrived late,
    /// ignored (it was already counted as lost when its successor came).
    Late,
    /// Frame refused; the held estimates may be published with `REJECTED`.
    Rejected(Rejection),
}

/// A frame that passed [`FrameProcessor::check`], to be given to
/// [`FrameProcessor::step`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[must_use]
pub struct Checked {
    flags: u32,
    periods: u32,
    /// Some axis is flagged REINIT.
    reinit: bool,
    /// Periods since the last accepted frame (what the position is predicted
    /// over to keep it continuous across a re-initialisation).
    elapsed: u64,
    /// Why every axis re-initialises (when the frame does).
    why: Why,
    /// How this frame's sample time stood against the period grid.
    timing: Option<SampleTiming>,
}

/// How a frame's `sample_time_ns` stood against the server's period: what
/// the TIME_MISMATCH warning says (a source at another period moves each
/// frame by its own period; a jittering one by the period, give or take its
/// lateness). Measured in [`FrameProcessor::check`], allocation-free.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SampleTiming {
    /// How far the sample time moved per sequence step since the last
    /// accepted frame, ns (0 when it went backwards).
    pub step_ns: u64,
    /// How far behind the earliest-seen phase of the period grid this frame's
    /// sample time lies, ns: `(sample_time − sequence·T) − min` of that since
    /// the source's last re-initialisation.
    pub lateness_ns: u64,
}

impl Checked {
    /// How the frame's sample time stood against the period grid (`None` for
    /// a frame that re-initialises: no previous frame to compare with).
    pub fn timing(&self) -> Option<SampleTiming> {
        self.timing
    }
}

/// Why [`FrameProcessor::new`] could not build an axis's filter bank.
#[derive(Debug, Clone, PartialEq)]
pub struct SetupError {
    /// The first axis of the bank that failed.
    pub axis: String,
    /// Why its filter could not be built.
    pub source: SpecError,
}

impl core::fmt::Display for SetupError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(f, "axis `{}`", self.axis)
    }
}

impl std::error::Error for SetupError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        Some(&self.source)
    }
}

/// Steps every axis of a frame through its filter bank.
///
/// Axes with the same filter spec and axis configuration share one bank, so
/// a uniform server runs one batched call per frame.
#[derive(Debug)]
pub struct FrameProcessor {
    banks: Vec<Bank>,
    /// Per wire axis: (index in `banks`, slot) of the bank serving it
    /// (`NO_BANK` for none), rebuilt whenever the banks change.
    owner: Vec<(usize, usize)>,
    /// Largest plausible |Δcount| per period, per axis (at most `u32::MAX`:
    /// no |Δcount| of wrapping i32 counts exceeds 2^31).
    max_step: Vec<u32>,
    /// The kernel variant of the per-axis checks.
    dispatch: Dispatch,
    accel_max: Vec<f32>,
    /// The last frame's counts (wire order): after a check, this frame's, which
    /// the banks step with.
    last_count: Vec<i32>,
    /// The frame's sanitised ă and edge ages, de-interleaved (wire order).
    accel: Vec<f32>,
    edge_age: Vec<u32>,
    /// Per-axis status bits of the current frame.
    status: Vec<u32>,
    estimates: Vec<AxisEstimate>,
    /// Sequence of the first accepted frame: what came before it was never
    /// seen (sent before the server first read), so no gap can count it.
    first_sequence: Option<u64>,
    last_sequence: Option<u64>,
    /// `sample_time_ns` of the last accepted frame.
    last_time_ns: u64,
    /// The earliest phase seen of the period grid, `sample_time − sequence·T`
    /// (wrapping), since the last re-initialisation ([`SampleTiming`]).
    grid_phase_ns: u64,
    /// The server's period, ns (what `sample_time_ns` is compared with).
    period_ns: u64,
    /// Per axis: what re-initialising or re-seeding it needs.
    reseed: Reseed,
    /// How many axes have `reseed.two_point` set.
    two_point_armed: usize,
    /// A different source (publisher) sends from now on: re-initialise at its first frame.
    new_source: bool,
    stale: bool,
    /// Per axis: re-initialise at the next frame (a `reset_axis` request).
    reset_pending: Vec<bool>,
    /// Per axis: its filter was replaced; the next frame flags it RETUNED.
    retuned_pending: Vec<bool>,
    /// Some axis is in `reset_pending` or `retuned_pending`.
    control_pending: bool,
    counters: Counters,
}

impl FrameProcessor {
    /// Build the banks for `axes` (designs every filter; an error names the axis).
    pub fn new(axes: &[AxisSetup]) -> Result<Self, SetupError> {
        // Group axes by (filter, encoder): one bank each.
        let mut keys: Vec<(FilterSpec, AxisConfig)> = Vec::new();
        let mut members: Vec<Vec<usize>> = Vec::new();
        for (i, a) in axes.iter().enumerate() {
            let key = (a.filter.clone(), a.axis);
            match keys.iter().position(|k| *k == key) {
                Some(b) => members[b].push(i),
                None => {
                    keys.push(key);
                    members.push(vec![i]);
                }
            }
        }
        // Room for one retuned bank per axis on top of the grouping, so that
        // `apply_retune` never reallocates on the real-time thread.
        let mut banks = Vec::with_capacity(2 * axes.len() + 1);
        for ((spec, axis), list) in keys.iter().zip(members) {
            let filter = spec.build(axis, list.len()).map_err(|source| SetupError {
                axis: axes[list[0]].name.clone(),
                source,
            })?;
            banks.push(Bank::new(filter, list));
        }
        let max_step = axes
            .iter()
            .map(|a| {
                let per_period =
                    a.axis.omega_max * a.axis.period_s / TAU * f64::from(a.axis.counts_per_rev);
                // 1.5× ωmax plus two counts of quantisation: what a healthy encoder cannot exceed.
                ((1.5 * per_period).ceil().min(1e15) as u64 + 2).min(u64::from(u32::MAX)) as u32
            })
            .collect();
        let n = axes.len();
        let mut sut = Self {
            banks,
            owner: vec![NO_BANK; n],
            max_step,
            dispatch: Dispatch::from_env(),
            accel_max: axes.iter().map(|a| a.axis.accel_max as f32).collect(),
            last_count: vec![0; n],
            accel: vec![0.0; n],
            edge_age: vec![0; n],
            status: vec![0; n],
            estimates: vec![AxisEstimate::default(); n],
            first_sequence: None,
            last_sequence: None,
            last_time_ns: 0,
            grid_phase_ns: 0,
            period_ns: axes.first().map_or(0, |a| {
                (a.axis.period_s * 1e9).round().clamp(0.0, 1e18) as u64
            }),
            reseed: Reseed {
                rad_per_count: axes.iter().map(|a| a.axis.rad_per_count()).collect(),
                period_s: axes.iter().map(|a| a.axis.period_s).collect(),
                speed_max: axes.iter().map(|a| 1.5 * a.axis.omega_max).collect(),
                two_point: vec![false; n],
                two_point_age: vec![u32::MAX; n],
            },
            two_point_armed: 0,
            new_source: false,
            stale: false,
            reset_pending: vec![false; n],
            retuned_pending: vec![false; n],
            control_pending: false,
            counters: Counters::default(),
        };
        sut.index_owners();
        Ok(sut)
    }

    /// Number of axes.
    pub fn axes(&self) -> usize {
        self.estimates.len()
    }

    /// Number of filter banks (one batched call each per frame).
    pub fn banks(&self) -> usize {
        self.banks.len()
    }

    /// The edge offsets the filter of wire axis `axis` has learnt
    /// ([`BatchEstimator::edge_offsets`]); `None` for a filter that learns
    /// none. No allocation.
    pub fn edge_offsets(&self, axis: usize) -> Option<crate::filter::edge_offsets::AxisOffsets> {
        let &(b, slot) = self.owner.get(axis)?;
        self.banks.get(b)?.filter.edge_offsets(slot)
    }

    /// The estimates of the last frame (or the held ones).
    pub fn estimates(&self) -> &[AxisEstimate] {
        &self.estimates
    }

    /// The frame counts so far (`published`, `misses` and `report_errors`
    /// are the loop's and the reporter's: 0 here).
    pub fn counters(&self) -> &Counters {
        &self.counters
    }

    /// Sequence of the first accepted frame (`None` before any). Frames a
    /// source sent before it (before the server first read them; the
    /// subscriber buffer holds 4) are lost without a gap to show it: with a
    /// source that starts at sequence 1, `first_sequence - 1` of them.
    pub fn first_sequence(&self) -> Option<u64> {
        self.first_sequence
    }

    /// Sequence of the last accepted frame.
    pub fn last_sequence(&self) -> Option<u64> {
        self.last_sequence
    }

    /// Whether the input is currently stale.
    pub fn is_stale(&self) -> bool {
        self.stale
    }

    /// Process one received frame: [`check`](Self::check), [`step`](Self::step)
    /// and write the estimates into [`estimates`](Self::estimates). (The
    /// server does the three apart, writing straight into shared memory.)
    pub fn process(&mut self, header: &SampleHeader, samples: &[AxisSample]) -> Outcome {
        match self.check(header, samples) {
            Ok(checked) => {
                let outcome = self.step(checked);
                let mut out = core::mem::take(&mut self.estimates);
                self.write_estimates(&mut out);
                self.estimates = out;
                outcome
            }
            Err(outcome) => outcome,
        }
    }

    /// Step every bank by the checked frame's periods (re-initialising the
    /// axes flagged REINIT first).
    pub fn step(&mut self, checked: Checked) -> Outcome {
        let Checked {
            flags,
            periods,
            reinit,
            elapsed,
            why,
            timing: _,
        } = checked;
        // Why every axis re-initialises, when the frame does; else per axis.
        let frame_why = (flags & frame_flags::REINIT != 0).then_some(why);
        // Rare: some axis re-initialises, or re-seeds after a restart.
        let prepare = reinit || self.two_point_armed > 0;
        let frame = FrameReinit {
            elapsed,
            periods,
            frame_why,
            counts: &self.last_count,
            status: &self.status,
            edge_age: &self.edge_age,
        };
        for bank in &mut self.banks {
            match bank.axes {
                // Axes start..end in order: the bank works on the frame's own arrays.
                BankAxes::Range(start, end) => {
                    if prepare {
                        for (slot, axis) in (start..end).enumerate() {
                            self.reseed.prepare(&mut *bank.filter, slot, axis, &frame);
                        }
                    }
                    bank.filter.step(
                        &self.last_count[start..end],
                        &self.accel[start..end],
                        &self.edge_age[start..end],
                        periods,
                    );
                }
                // Scattered axes: gather, then step.
                BankAxes::List(ref axes) => {
                    for (slot, &axis) in axes.iter().enumerate() {
                        if axis & RETIRED != 0 {
                            // Served elsewhere now: held at its last count.
                            bank.accel[slot] = 0.0;
                            bank.edge_age[slot] = u32::MAX;
                            continue;
                        }
                        if prepare {
                            self.reseed.prepare(&mut *bank.filter, slot, axis, &frame);
                        }
                        bank.counts[slot] = self.last_count[axis];
                        bank.accel[slot] = self.accel[axis];
                        bank.edge_age[slot] = self.edge_age[axis];
                    }
                    bank.filter
                        .step(&bank.counts, &bank.accel, &bank.edge_age, periods);
                }
            }
        }
        if prepare {
            self.two_point_armed = self.reseed.two_point.iter().filter(|&&b| b).count();
        }
        Outcome::Updated { flags }
    }

    /// Write every axis's current estimate, with the status bits of the last
    /// frame (and STALE while stale), into `out` (one element per axis, wire
    /// order): the frame's answer, or the held estimates.
    pub fn write_estimates(&mut self, out: &mut [AxisEstimate]) {
        for bank in &mut self.banks {
            match bank.axes {
                BankAxes::Range(start, end) => {
                    let Some(out) = out.get_mut(start..end) else {
                        continue;
                    };
                    bank.filter.write(out, &self.status[start..end]);
                }
                // Scattered axes: write, then scatter.
                BankAxes::List(ref axes) => {
                    bank.filter.write(&mut bank.out, &[]);
                    for (slot, &axis) in axes.iter().enumerate() {
                        if let Some(o) = out.get_mut(axis) {
                            let mut e = bank.out[slot];
                            e.status |= self.status[axis];
                            *o = e;
                        }
                    }
                }
            }
        }
    }

    /// Count a frame of a publisher that is not the followed one (rejected).
    pub fn count_foreign(&mut self) {
        self.counters.foreign_frames += 1;
    }

    /// Re-initialise `axis` at its next count (a `reset_axis` request). No allocation.
    pub fn request_reset(&mut self, axis: usize) {
        if let Some(r) = self.reset_pending.get_mut(axis) {
            *r = true;
            self.control_pending = true;
        }
    }

    /// Rebuild `owner` from the banks (one pass over their slots).
    fn index_owners(&mut self) {
        self.owner.fill(NO_BANK);
        for (b, bank) in self.banks.iter().enumerate() {
            let mut own = |slot: usize, axis: usize| {
                if let Some(o) = self.owner.get_mut(axis) {
                    *o = (b, slot);
                }
            };
            match &bank.axes {
                BankAxes::Range(start, end) => {
                    (*start..*end).enumerate().for_each(|(s, a)| own(s, a))
                }
                // A RETIRED slot's index is out of range of `owner`.
                BankAxes::List(l) => l.iter().enumerate().for_each(|(s, &a)| own(s, a)),
            }
        }
    }

    /// Swap in a prepared filter change, between frames, bumplessly, and
    /// flag the axes RETUNED at the next frame. Where the old filter of an
    /// axis is the same kind in the same number format, the new coefficients
    /// take its whole state ([`BatchEstimator::adopt_states`]: covariances,
    /// edge times, every lane; a retune to the same spec changes nothing
    /// else); otherwise the new filter starts from the old one's exact state
    /// (count total, position, speed, acceleration; [`BatchEstimator::state`])
    /// in its own number format.
    /// The other axes' filters are not touched. Each axis is served by
    /// exactly one bank: the old banks stop serving the retuned axes (a bank
    /// left with none is removed). No allocation and no free: removed banks
    /// go into `r`. A change of no axis, or for an axis this processor does
    /// not have, is not applied ([`Retune::applied`] stays false).
    pub fn apply_retune(&mut self, r: &mut Retune) {
        let Some(mut bank) = r.bank.take() else {
            return;
        };
        let fits = r.axes.last().is_some_and(|&a| a < self.last_count.len());
        if !fits || r.replaced.capacity() < self.banks.len() + 1 {
            // Not prepared for this processor (no axis, an axis it does not
            // have, or `Retune::new` given fewer axes than it has): not applied.
            r.bank = Some(bank);
            return;
        }
        // Runs of axes that are consecutive slots of one old bank move in one
        // call each (a range bank retuned whole: one run).
        let mut slot = 0;
        while let Some(&axis) = r.axes.get(slot) {
            let &(b, at) = self.owner.get(axis).unwrap_or(&NO_BANK);
            let Some(old) = self.banks.get(b).map(|k| k.filter.as_ref()) else {
                if let Some(&c) = self.last_count.get(axis) {
                    bank.filter.reset_axis(slot, c);
                }
                slot += 1;
                continue;
            };
            let run = r.axes[slot..]
                .iter()
                .zip(at..)
                .take_while(|&(&a, s)| self.owner.get(a) == Some(&(b, s)))
                .count();
            // What is not adopted (another kind or format) starts from the
            // old filter's exact state, and the rest of the run is offered again.
            let mut i = 0;
            while i < run {
                i += bank.filter.adopt_states(old, at + i..at + run, slot + i);
                if i < run {
                    if let Some(state) = old.state(at + i) {
                        bank.filter.seed_state(slot + i, &state);
                    }
                    i += 1;
                }
            }
            slot += run;
        }
        for &axis in &r.axes {
            if let Some(p) = self.retuned_pending.get_mut(axis) {
                *p = true;
            }
        }
        self.control_pending = true;
        for b in &mut self.banks {
            b.retire(&r.axes);
        }
        let mut i = 0;
        while i < self.banks.len() {
            if self.banks[i].is_empty() && r.replaced.len() < r.replaced.capacity() {
                r.replaced.push(self.banks.swap_remove(i));
            } else {
                i += 1;
            }
        }
        // Non-empty banks serve disjoint axes: fewer than the capacity.
        self.banks.push(bank);
        self.index_owners();
    }

    /// Frames now come from a different source (publisher): its first frame
    /// re-initialises every axis, whatever its sequence number.
    pub fn source_changed(&mut self) {
        if self.last_sequence.is_some() {
            self.new_source = true;
        }
    }

    /// No input for the stale limit: flag every axis STALE (estimates held).
    /// Returns true the first time (a stale event).
    pub fn mark_stale(&mut self) -> bool {
        for e in &mut self.estimates {
            e.status |= axis_status::STALE;
        }
        for s in &mut self.status {
            *s |= axis_status::STALE;
        }
        if self.stale {
            false
        } else {
            self.stale = true;
            self.counters.stale_events += 1;
            true
        }
    }
}

#[cfg(test)]
mod tests {
    use super::check::CheckLanes;
    use proptest::prelude::*;

    proptest! {
        /// The vectorised per-axis pass, both variants and both forms of
        /// the jump limit, against the scalar formulation it replaced (i64
        /// differences, `clamp`, a saturating i64 limit).
        #[test]
        fn check_axes_matches_the_scalar_reference_works(
            seed in any::<u64>(),
            n in 0usize..70,
            periods in prop_oneof![Just(0u32), Just(1), 1u32..2000, Just(u32::MAX)],
            base in prop_oneof![Just(0u32), Just(axis_status::GAP | axis_status::REINIT)],
        ) {
            let mut next = crate::test_rng::TestRng::new(seed | 1).into_fn();
            let specials = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, -0.0, 1e-40, f32::MAX];
            let mut samples = vec![AxisSample::default(); n];
            let mut last = vec![0i32; n];
            let mut accel_max = vec![0f32; n];
            let mut max_step = vec![0u32; n];
            for i in 0..n {
                let r = next();
                last[i] = r as i32;
                samples[i].count = if r % 3 == 0 { (r >> 32) as i32 } else { last[i].wrapping_add((r >> 40) as i32 % 5000 - 2500) };
                samples[i].expected_accel = if r % 7 == 0 { specials[(r >> 8) as usize % 6] } else { ((r >> 16) % 200_001) as f32 - 100_000.0 };
                samples[i].edge_age_ns = (r >> 24) as u32;
                accel_max[i] = [1.0f32, 5e4, 3e38][(r >> 4) as usize % 3];
                max_step[i] = [0u32, 3, 1000, u32::MAX][(r >> 12) as usize % 4];
            }
            // The reference.
            let (mut inv, mut jmp) = (0u32, 0u32);
            let mut want = Vec::new();
            for i in 0..n {
                let (a, amax) = (samples[i].expected_accel, accel_max[i]);
                let bad = !a.is_finite() || a.abs() > amax;
                let acc = if a.is_finite() { a.clamp(-amax, amax) } else { 0.0 };
                let delta = i64::from(samples[i].count.wrapping_sub(last[i]));
                let jump = periods > 0 && delta.abs() > i64::from(max_step[i]).saturating_mul(i64::from(periods));
                let st = base
                    | if bad { axis_status::INVALID_INPUT } else { 0 }
                    | if jump { axis_status::COUNT_JUMP | axis_status::REINIT } else { 0 };
                inv += u32::from(bad);
                jmp += u32::from(jump);
                want.push((acc.to_bits(), samples[i].edge_age_ns, st, samples[i].count));
            }
            for dispatch in [Dispatch::Widest, Dispatch::Baseline] {
                let (mut accel, mut edge, mut status, mut l) =
                    (vec![0f32; n], vec![0u32; n], vec![0u32; n], last.clone());
                let lanes = CheckLanes {
                    samples: &samples,
                    accel_max: &accel_max,
                    max_step: &max_step,
                    accel: &mut accel,
                    edge_age: &mut edge,
                    status: &mut status,
                    last: &mut l,
                };
                // `periods = 0` stands for a frame that re-initialises every axis.
                let got_counts = lanes.run(dispatch, base, periods == 0, periods.max(1));
                prop_assert_eq!(got_counts, (inv, jmp));
                for i in 0..n {
                    prop_assert_eq!((accel[i].to_bits(), edge[i], status[i], l[i]), want[i]);
                }
            }
        }
    }
    use super::*;
    use crate::ipc::abi::{ABI_VERSION, axis_status as st, frame_flags as ff, sample_flags};

    const T: f64 = 150e-6;

    fn setup(n: usize, spec: &str) -> FrameProcessor {
        let axes = AxisSetup::uniform(
            n,
            AxisConfig::PAPER_DRIVE,
            &FilterSpec::parse(spec).unwrap(),
        );
        FrameProcessor::new(&axes).unwrap()
    }

    fn header(sequence: u64, axes: usize) -> SampleHeader {
        SampleHeader {
            sequence,
            sample_time_ns: sequence * 150_000,
            axis_count: axes as u32,
            flags: 0,
            abi_version: ABI_VERSION,
            reserved: 0,
        }
    }

    fn samples(counts: &[i32]) -> Vec<AxisSample> {
        counts
            .iter()
            .map(|&count| AxisSample {
                count,
                expected_accel: 0.0,
                ..Default::default()
            })
            .collect()
    }

    /// M-method speed of `delta` counts over `periods` periods, computed here independently.
    fn m_speed(delta: i32, periods: u32) -> f32 {
        (f64::from(delta) * core::f64::consts::TAU / (8192.0 * T * f64::from(periods))) as f32
    }

    fn assert_close(a: f32, b: f32) {
        assert!((a - b).abs() <= 1e-3 * b.abs().max(1.0), "{a} != {b}");
    }

    /// Issue 37: what the TIME_MISMATCH warning is worded from. A frame on the
    /// grid is 0 late and steps one period; a late one is as late as it is, and
    /// the next on-time one steps back by that; a gap steps per period; the
    /// first frame (and a restart) has none.
    #[test]
    fn check_measures_the_sample_time_step_and_lateness_works() {
        let mut sut = setup(1, "m-method");
        let at = |sequence: u64, time: u64| SampleHeader {
            sample_time_ns: time,
            ..header(sequence, 1)
        };
        let timing = |sut: &mut FrameProcessor, h: SampleHeader| {
            let c = sut.check(&h, &samples(&[0])).unwrap();
            let t = c.timing();
            sut.step(c);
            t
        };
        assert_eq!(timing(&mut sut, at(10, 1_000_000)), None);
        let on = |step_ns, lateness_ns| {
            Some(SampleTiming {
                step_ns,
                lateness_ns,
            })
        };
        assert_eq!(timing(&mut sut, at(11, 1_150_000)), on(150_000, 0));
        assert_eq!(timing(&mut sut, at(12, 1_340_000)), on(190_000, 40_000));
        assert_eq!(timing(&mut sut, at(13, 1_450_000)), on(110_000, 0));
        // Three frames lost: the step is per period.
        assert_eq!(timing(&mut sut, at(17, 2_050_000)), on(150_000, 0));
        // Earlier than the grid so far: it becomes the grid's phase.
        assert_eq!(timing(&mut sut, at(18, 2_190_000)), on(140_000, 0));
        assert_eq!(timing(&mut sut, at(19, 2_350_000)), on(160_000, 10_000));
        // Backwards: step 0 (and TIME_MISMATCH).
        let c = sut.check(&at(20, 2_000_000), &samples(&[0])).unwrap();
        assert_eq!(c.timing().map(|t| t.step_ns), Some(0));
        assert_ne!(c.flags & ff::TIME_MISMATCH, 0);
    }

    #[test]
    fn process_first_frame_reinitialises() {
        let mut sut = setup(2, "m-method");
        let out = sut.process(&header(7, 2), &samples(&[10, 20]));
        assert_eq!(out, Outcome::Updated { flags: ff::REINIT });
        assert!(sut.estimates().iter().all(|e| e.status & st::REINIT != 0));
        assert_eq!(sut.last_sequence(), Some(7));
    }

    #[test]
    fn first_sequence_is_the_first_accepted_frame_through_gaps_and_restarts_works() {
        let mut sut = setup(2, "m-method");
        assert_eq!(sut.first_sequence(), None);
        // A rejected frame is not accepted: it does not set it.
        let _ = sut.process(&header(3, 1), &samples(&[10]));
        assert_eq!(sut.first_sequence(), None);
        // A gap, a late frame, a jump beyond the gap limit (a restart).
        for (seq, count) in [(7, 10), (8, 11), (12, 15), (2, 15), (100_000, 15)] {
            let _ = sut.process(&header(seq, 2), &samples(&[count, count]));
            assert_eq!(sut.first_sequence(), Some(7), "after sequence {seq}");
        }
        let c = sut.counters();
        assert_eq!((c.reordered, c.restarts), (1, 1));
        assert_eq!(sut.last_sequence(), Some(100_000));
        // The gaps after 7 are counted; what came before 7 cannot be.
        assert_eq!(c.lost, 3 + (100_000 - 12 - 1));
    }

    #[test]
    fn process_steps_every_axis() {
        let mut sut = setup(2, "m-method");
        sut.process(&header(1, 2), &samples(&[0, 100]));
        let out = sut.process(&header(2, 2), &samples(&[3, 95]));
        assert_eq!(out, Outcome::Updated { flags: 0 });
        assert_close(sut.estimates()[0].velocity, m_speed(3, 1));
        assert_close(sut.estimates()[1].velocity, m_speed(-5, 1));
        assert_eq!(sut.estimates()[0].status, 0);
        assert_eq!(sut.counters().frames, 2);
    }

    #[test]
    fn process_wrong_axis_count_fails_and_keeps_state() {
        let mut sut = setup(2, "m-method");
        sut.process(&header(1, 2), &samples(&[0, 0]));
        sut.process(&header(2, 2), &samples(&[4, 4]));
        let before = sut.estimates().to_vec();
        let out = sut.process(&header(3, 3), &samples(&[9, 9, 9]));
        assert_eq!(out, Outcome::Rejected(Rejection::AxisCount(3)));
        assert_eq!(sut.estimates(), &before[..]);
        assert_eq!(sut.counters().rejected, 1);
        // The next good frame is processed normally.
        let out = sut.process(&header(3, 2), &samples(&[8, 8]));
        assert_eq!(out, Outcome::Updated { flags: 0 });
    }

    #[test]
    fn process_short_slice_fails() {
        let mut sut = setup(3, "m-method");
        let out = sut.process(&header(1, 3), &samples(&[1, 2]));
        assert_eq!(out, Outcome::Rejected(Rejection::SliceLength(2)));
        assert_eq!(sut.counters().rejected, 1);
        assert_eq!(sut.counters().frames, 0);
    }

    #[test]
    fn process_wrong_abi_version_fails() {
        let mut sut = setup(1, "m-method");
        let mut h = header(1, 1);
        h.abi_version = 0;
        assert_eq!(
            sut.process(&h, &samples(&[1])),
            Outcome::Rejected(Rejection::AbiVersion(0))
        );
    }

    #[test]
    fn process_duplicate_is_ignored() {
        let mut sut = setup(1, "m-method");
        sut.process(&header(1, 1), &samples(&[0]));
        sut.process(&header(2, 1), &samples(&[5]));
        let out = sut.process(&header(2, 1), &samples(&[500]));
        assert_eq!(out, Outcome::Duplicate);
        assert_eq!(sut.counters().duplicates, 1);
        assert_close(sut.estimates()[0].velocity, m_speed(5, 1));
    }

    #[test]
    fn process_gap_of_three_predicts_through_and_flags() {
        let mut sut = setup(1, "m-method");
        sut.process(&header(10, 1), &samples(&[0]));
        let out = sut.process(&header(14, 1), &samples(&[8]));
        assert_eq!(out, Outcome::Updated { flags: ff::GAP });
        assert_eq!(sut.counters().lost, 3);
        assert!(sut.estimates()[0].status & st::GAP != 0);
        // Eight counts over the four elapsed periods.
        assert_close(sut.estimates()[0].velocity, m_speed(8, 4));
    }

    #[test]
    fn process_backwards_sequence_reinitialises() {
        let mut sut = setup(1, "m-method");
        sut.process(&header(100, 1), &samples(&[0]));
        sut.process(&header(101, 1), &samples(&[5]));
        let out = sut.process(&header(1, 1), &samples(&[1000]));
        assert_eq!(out, Outcome::Updated { flags: ff::REINIT });
        assert_eq!(sut.counters().restarts, 1);
        // No time relation to the old frames: the last speed (5 counts a
        // period) is the prior, at the new count.
        assert_close(sut.estimates()[0].velocity, m_speed(5, 1));
        assert_eq!(sut.estimates()[0].position, 1000.0 * TAU / 8192.0);
        // The next frame: the two-point speed.
        sut.process(&header(2, 1), &samples(&[1003]));
        assert_close(sut.estimates()[0].velocity, m_speed(3, 1));
    }

    /// Every filter kind of `--filter` (at this module's T = 150 µs the
    /// default pll is stable).
    const KINDS: [&str; 9] = [
        "sslkf",
        "sslkf:edges",
        "sslkf-f64",
        "sslkf-f64:edges",
        "sdkf",
        "m-method",
        "mt-method",
        "iir",
        "pll",
    ];

    #[test]
    fn restart_reseeds_every_kind_with_the_two_point_speed_works() {
        // Independent: the speed of two frames 3 periods apart, 41 counts.
        for spec in KINDS {
            let mut sut = setup(1, spec);
            for k in 0..200u64 {
                sut.process(&header(k, 1), &samples(&[(k * 9) as i32]));
            }
            sut.source_changed();
            sut.process(&header(0, 1), &samples(&[50_000]));
            sut.process(&header(3, 1), &samples(&[50_041]));
            let e = sut.estimates()[0];
            let want = 41.0 * TAU / 8192.0 / (3.0 * 150e-6);
            assert!(
                (f64::from(e.velocity) - want).abs() < 1e-3 * want,
                "{spec}: {} vs {want}",
                e.velocity
            );
            let pos = 50_041.0 * TAU / 8192.0;
            assert!((e.position - pos).abs() < TAU / 8192.0, "{spec}");
        }
    }

    #[test]
    fn gap_beyond_the_limit_seeds_the_mean_speed_every_kind_works() {
        // 1500 frames lost at 7 counts a period: the mean speed over the gap,
        // counted by hand, is 7 counts a period.
        for spec in KINDS {
            let mut sut = setup(1, spec);
            for k in 0..500u64 {
                sut.process(&header(k, 1), &samples(&[(k * 7) as i32]));
            }
            let k = 499 + 1501;
            let out = sut.process(&header(k, 1), &samples(&[(k * 7) as i32]));
            assert_eq!(
                out,
                Outcome::Updated {
                    flags: ff::GAP | ff::REINIT
                },
                "{spec}"
            );
            let e = sut.estimates()[0];
            let want = f64::from(m_speed(7, 1));
            assert!(
                (f64::from(e.velocity) - want).abs() < 1e-3 * want,
                "{spec}: {} vs {want}",
                e.velocity
            );
            let pos = (k * 7) as f64 * TAU / 8192.0;
            assert!((e.position - pos).abs() < TAU / 8192.0, "{spec}");
        }
    }

    #[test]
    fn process_late_frame_is_ignored() {
        let mut sut = setup(1, "m-method");
        sut.process(&header(10, 1), &samples(&[0]));
        // 12 before 11: 12 is a gap of one, 11 arrives late and is ignored.
        assert_eq!(
            sut.process(&header(12, 1), &samples(&[4])),
            Outcome::Updated { flags: ff::GAP }
        );
        let before = sut.estimates().to_vec();
        assert_eq!(sut.process(&header(11, 1), &samples(&[2])), Outcome::Late);
        assert_eq!(sut.estimates(), &before[..]);
        assert_eq!(sut.counters().reordered, 1);
        assert_eq!(sut.counters().restarts, 0);
        assert_eq!(
            sut.process(&header(13, 1), &samples(&[6])),
            Outcome::Updated { flags: 0 }
        );
        assert_close(sut.estimates()[0].velocity, m_speed(2, 1));
    }

    #[test]
    fn process_after_source_changed_reinitialises() {
        let mut sut = setup(1, "m-method");
        sut.process(&header(10, 1), &samples(&[0]));
        sut.process(&header(11, 1), &samples(&[3]));
        sut.source_changed();
        // A new source whose sequence happens to continue: still a restart.
        let out = sut.process(&header(12, 1), &samples(&[500]));
        assert_eq!(out, Outcome::Updated { flags: ff::REINIT });
        assert_eq!(sut.counters().restarts, 1);
        // The last speed as the prior until the next frame's two-point speed.
        assert_close(sut.estimates()[0].velocity, m_speed(3, 1));
    }

    #[test]
    fn process_reset_flag_reinitialises() {
        let mut sut = setup(1, "m-method");
        sut.process(&header(1, 1), &samples(&[0]));
        sut.process(&header(2, 1), &samples(&[5]));
        let mut h = header(3, 1);
        h.flags = sample_flags::RESET;
        let out = sut.process(&h, &samples(&[9]));
        assert_eq!(out, Outcome::Updated { flags: ff::REINIT });
        assert_eq!(sut.estimates()[0].velocity, 0.0);
        assert_eq!(sut.counters().restarts, 1);
    }

    #[test]
    fn process_non_finite_accel_flags_that_axis_only() {
        let mut sut = setup(3, "m-method");
        sut.process(&header(1, 3), &samples(&[0, 0, 0]));
        let mut s = samples(&[2, 2, 2]);
        s[1].expected_accel = f32::NAN;
        s[2].expected_accel = 1e30;
        sut.process(&header(2, 3), &s);
        let e = sut.estimates();
        assert_eq!(e[0].status, 0);
        assert_eq!(e[1].status, st::INVALID_INPUT);
        assert_eq!(e[2].status, st::INVALID_INPUT);
        assert_eq!(sut.counters().invalid_inputs, 2);
        assert!(e.iter().all(|x| x.velocity.is_finite()));
    }

    #[test]
    fn process_count_jump_reinitialises_that_axis_only() {
        let mut sut = setup(2, "m-method");
        sut.process(&header(1, 2), &samples(&[0, 0]));
        // ωmax = 6000 r/min is 20.48 counts per 150 µs period at 8192 counts/rev.
        sut.process(&header(2, 2), &samples(&[10, 5000]));
        let e = sut.estimates();
        assert_eq!(e[0].status, 0);
        assert_close(e[0].velocity, m_speed(10, 1));
        assert_eq!(e[1].status, st::COUNT_JUMP | st::REINIT);
        assert_eq!(e[1].velocity, 0.0);
        assert_eq!(sut.counters().count_jumps, 1);
        // The re-initialised axis then continues from its new count.
        sut.process(&header(3, 2), &samples(&[20, 5004]));
        assert_close(sut.estimates()[1].velocity, m_speed(4, 1));
    }

    #[test]
    fn process_counter_wrap_is_not_a_jump() {
        let mut sut = setup(1, "m-method");
        sut.process(&header(1, 1), &samples(&[i32::MAX - 2]));
        sut.process(&header(2, 1), &samples(&[i32::MIN + 3]));
        assert_eq!(sut.estimates()[0].status, 0);
        assert_close(sut.estimates()[0].velocity, m_speed(6, 1));
    }

    #[test]
    fn mark_stale_flags_all_axes_once_per_outage() {
        let mut sut = setup(2, "m-method");
        sut.process(&header(1, 2), &samples(&[0, 0]));
        assert!(sut.mark_stale());
        assert!(!sut.mark_stale());
        assert!(sut.estimates().iter().all(|e| e.status & st::STALE != 0));
        assert_eq!(sut.counters().stale_events, 1);
        sut.process(&header(2, 2), &samples(&[1, 1]));
        assert!(!sut.is_stale());
        assert!(sut.estimates().iter().all(|e| e.status & st::STALE == 0));
    }

    #[test]
    fn new_groups_identical_axes_into_one_bank() {
        let mut axes = AxisSetup::uniform(
            4,
            AxisConfig::PAPER_DRIVE,
            &FilterSpec::parse("m-method").unwrap(),
        );
        axes[2].filter = FilterSpec::parse("iir:tau=2").unwrap();
        let sut = FrameProcessor::new(&axes).unwrap();
        assert_eq!(sut.banks(), 2);
        assert_eq!(sut.axes(), 4);
    }

    /// Frame `k` of 4 axes turning at 3, 5, 7 and 9 counts per period.
    fn turning(k: u64) -> Vec<AxisSample> {
        samples(&[3 * k as i32, 5 * k as i32, 7 * k as i32, 9 * k as i32])
    }

    #[test]
    fn apply_retune_touches_only_its_axis_works() {
        let mut sut = setup(4, "sslkf");
        let mut reference = setup(4, "sslkf");
        for k in 0..200 {
            sut.process(&header(k, 4), &turning(k));
            reference.process(&header(k, 4), &turning(k));
        }
        let spec = FilterSpec::parse("m-method").unwrap();
        let mut change = Retune::new(vec![2], 4, &spec, &AxisConfig::PAPER_DRIVE).unwrap();
        sut.apply_retune(&mut change);
        assert!(change.applied());
        assert_eq!(sut.banks(), 2);
        for k in 200..400 {
            let outcome = sut.process(&header(k, 4), &turning(k));
            reference.process(&header(k, 4), &turning(k));
            let retuned = outcome == Outcome::Updated { flags: ff::RETUNED };
            assert_eq!(retuned, k == 200, "frame {k}: {outcome:?}");
            for axis in [0, 1, 3] {
                let (a, b) = (sut.estimates()[axis], reference.estimates()[axis]);
                assert_eq!(a, b, "axis {axis} at frame {k}");
            }
            let st = sut.estimates()[2].status;
            assert_eq!(st & st::RETUNED != 0, k == 200, "frame {k}");
        }
        // Axis 2 now runs the M-method: 7 counts per period exactly.
        let omega = 7.0 * AxisConfig::PAPER_DRIVE.rad_per_count() / T;
        assert!((f64::from(sut.estimates()[2].velocity) - omega).abs() < 1e-3);
        // Retuning the same axis again replaces that bank instead of adding one.
        let mut again = Retune::new(vec![2], 4, &spec, &AxisConfig::PAPER_DRIVE).unwrap();
        sut.apply_retune(&mut again);
        assert_eq!(sut.banks(), 2);
        assert_eq!(again.replaced.len(), 1);
    }

    #[test]
    fn apply_retune_of_every_axis_replaces_every_bank_works() {
        let mut sut = setup(4, "sslkf");
        for k in 0..10 {
            sut.process(&header(k, 4), &turning(k));
        }
        let spec = FilterSpec::parse("m-method").unwrap();
        let mut change = Retune::new((0..4).collect(), 4, &spec, &AxisConfig::PAPER_DRIVE).unwrap();
        sut.apply_retune(&mut change);
        assert_eq!(sut.banks(), 1);
        assert_eq!(change.replaced.len(), 1);
        sut.process(&header(10, 4), &turning(10));
        sut.process(&header(11, 4), &turning(11));
        let per_count = AxisConfig::PAPER_DRIVE.rad_per_count() / T;
        for (axis, rate) in [3.0, 5.0, 7.0, 9.0].iter().enumerate() {
            let v = f64::from(sut.estimates()[axis].velocity);
            assert!((v - rate * per_count).abs() < 1e-3, "axis {axis}: {v}");
        }
    }

    /// 8 axes at 1..=8 counts per period, `frames` frames from frame `k`.
    fn run_rates(sut: &mut FrameProcessor, k: &mut u64, frames: u64) {
        for _ in 0..frames {
            let counts: Vec<i32> = (1..=8).map(|r| r * *k as i32).collect();
            sut.process(&header(*k, 8), &samples(&counts));
            *k += 1;
        }
    }

    fn retune(sut: &mut FrameProcessor, axes: &[usize], spec: &str) -> Retune {
        let spec = FilterSpec::parse(spec).unwrap();
        let mut change = Retune::new(axes.to_vec(), 8, &spec, &AxisConfig::PAPER_DRIVE).unwrap();
        sut.apply_retune(&mut change);
        change
    }

    /// Retunes that leave banks serving scattered slot lists (some slots
    /// retired), given unsorted and with an axis twice; after each, every
    /// axis's speed is its own rate, from the first frame on (a slot taken
    /// from the wrong axis, or a retired one, would start it at another's, or
    /// at a stale one). Returns the frame count.
    fn chain_of_retunes(sut: &mut FrameProcessor) -> u64 {
        let per_count = AxisConfig::PAPER_DRIVE.rad_per_count() / T;
        let mut k = 0;
        run_rates(sut, &mut k, 300);
        for (axes, spec) in [
            (&[5, 1, 5][..], "sdkf"),
            (&[3, 1, 6][..], "m-method"),
            (&[7, 0, 2, 4][..], "sslkf:p0=600,w=600,phi=30"),
            (&[6, 5][..], "sdkf"),
        ] {
            let change = retune(sut, axes, spec);
            let mut want = axes.to_vec();
            want.sort_unstable();
            want.dedup();
            assert_eq!(change.axes(), want, "{spec}");
            assert!(change.applied(), "{spec}");
            // Right after the swap (bumpless) and 300 frames on.
            for frames in [1, 300] {
                run_rates(sut, &mut k, frames);
                for (axis, e) in sut.estimates().iter().enumerate() {
                    let (v, rate) = (f64::from(e.velocity), (axis + 1) as f64 * per_count);
                    assert!(
                        (v - rate).abs() < 0.01 * rate,
                        "{spec}, {frames} frames on: axis {axis} {v}, not {rate}"
                    );
                }
            }
        }
        k
    }

    #[test]
    fn apply_retune_chains_over_scattered_axes_works() {
        let (mut sut, mut reference) = (setup(8, "sslkf"), setup(8, "sslkf"));
        let mut k = chain_of_retunes(&mut sut);
        assert_eq!(chain_of_retunes(&mut reference), k);
        // Every axis retuned to what it runs: no estimate changes, so every
        // slot lookup found the axis's own state.
        for (axes, spec) in [
            (&[0, 2, 4, 7][..], "sslkf:p0=600,w=600,phi=30"),
            (&[1, 3][..], "m-method"),
            (&[5, 6][..], "sdkf"),
        ] {
            assert!(retune(&mut sut, axes, spec).applied(), "{spec}");
        }
        let mut k2 = k;
        for _ in 0..100 {
            run_rates(&mut sut, &mut k, 1);
            run_rates(&mut reference, &mut k2, 1);
            for (a, b) in sut.estimates().iter().zip(reference.estimates()) {
                let masked = |e: &AxisEstimate| AxisEstimate {
                    status: e.status & !st::RETUNED,
                    ..*e
                };
                assert_eq!(masked(a), masked(b), "frame {k}");
            }
        }
        // No axis, or an axis the processor does not have: refused, nothing changes.
        let banks = sut.banks();
        assert!(!retune(&mut sut, &[2, 8], "m-method").applied());
        assert!(!retune(&mut sut, &[], "m-method").applied());
        assert_eq!(sut.banks(), banks);
    }

    #[test]
    fn request_reset_reinitialises_only_that_axis_works() {
        let mut sut = setup(4, "sslkf");
        for k in 0..100 {
            sut.process(&header(k, 4), &turning(k));
        }
        sut.request_reset(1);
        sut.request_reset(99); // out of range: ignored
        sut.process(&header(100, 4), &turning(100));
        let e = sut.estimates();
        assert_ne!(e[1].status & st::REINIT, 0);
        assert_eq!(e[1].velocity, 0.0);
        for axis in [0, 2, 3] {
            assert_eq!(e[axis].status & st::REINIT, 0, "axis {axis}");
            assert!(e[axis].velocity > 0.0, "axis {axis}");
        }
        sut.process(&header(101, 4), &turning(101));
        assert_eq!(sut.estimates()[1].status & st::REINIT, 0);
    }
}
