//! One bank for every filter: [`Bank<K>`](Bank) implements
//! [`BatchEstimator`] once (the axis range checks, which axes a frame
//! advances, `periods` ≥ 1, the gap limit, the short ă slice, the status
//! merged in the write pass, the dispatch variant), and each filter is a
//! [`Kernel`]: its coefficients (designed once, immutable), its
//! structure-of-arrays state (`lanes!`) and the arithmetic of one step and
//! one write, as quartiq's idsp keeps coefficients apart from state.
//! `dispatched!` writes a pass's signature once for its SIMD variants.
#![forbid(unsafe_code)]

use super::edge_offsets::AxisOffsets;
use super::lanes::Lanes;
use super::{AxisConfig, AxisEstimate, AxisState, BatchEstimator, Dispatch, or_status};
use crate::design::{DesignError, SslkfDesign};
use crate::params::SslkfParams;
use core::any::Any;
use core::ops::Range;

/// Most periods the SSLKF family predicts through a gap ([`Kernel::MAX_GAP`]);
/// beyond it the axes are re-initialised. The server's frame processor re-initialises earlier (after
/// `rt::frame::MAX_GAP_FRAMES` missing frames), so through the server this
/// guard is not reached; it protects direct users of a bank.
pub const MAX_GAP_PERIODS: u32 = 1024;

/// A pass compiled as every bank runs it: `fn name(dispatch, args…)` runs
/// the widest [`multiversioned!`](super::simd) variant of the `widest` body
/// for [`Dispatch::Widest`](super::Dispatch::Widest) and the `baseline` body
/// (the same body when only one is given) for `Dispatch::Baseline`. The
/// signature (with an optional visibility) is written once; both bodies see
/// the arguments by name.
macro_rules! dispatched {
    (
        $(#[$attr:meta])*
        $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?)
        widest { $($widest:tt)* }
        baseline { $($baseline:tt)* }
    ) => {
        $(#[$attr])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name(dispatch: $crate::filter::simd::Dispatch, $($arg: $ty),*) {
            $crate::filter::simd::multiversioned! {
                #[allow(clippy::too_many_arguments)]
                fn widest($($arg: $ty),*) { $($widest)* }
            }
            match dispatch {
                $crate::filter::simd::Dispatch::Widest => widest($($arg),*),
                $crate::filter::simd::Dispatch::Baseline => { $($baseline)* }
            }
        }
    };
    (
        $(#[$attr:meta])*
        $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) { $($body:tt)* }
    ) => {
        $crate::filter::bank::dispatched! {
            $(#[$attr])*
            $vis fn $name($($arg: $ty),*) widest { $($body)* } baseline { $($body)* }
        }
    };
}
pub(crate) use dispatched;

/// The counts of the axes a frame advances: the first `min(axes, counts.len())`.
#[inline]
pub(crate) fn active(axes: usize, counts: &[i32]) -> &[i32] {
    &counts[..axes.min(counts.len())]
}

/// The write protocol: `pass` stores the estimates of the
/// `min(out.len(), axes)` axes written, with the frame's `status` when it
/// covers all of them (one pass); a shorter `status` is OR-ed in after, as
/// far as it reaches.
#[inline]
pub(crate) fn write_pass(
    axes: usize,
    out: &mut [AxisEstimate],
    status: &[u32],
    pass: impl FnOnce(&mut [AxisEstimate], Option<&[u32]>),
) {
    let n = out.len().min(axes);
    let out = &mut out[..n];
    if status.len() >= n {
        pass(out, Some(&status[..n]));
    } else {
        pass(out, None);
        or_status(out, status);
    }
}

/// Zero ă for the axes beyond a short `expected_accel` slice.
const ZERO_ACCEL: [f32; 64] = [0.0; 64];

/// One `Kernel::run` call: axes `start..start + counts.len()` of a step.
#[derive(Debug, Clone, Copy)]
pub struct Batch<'a> {
    /// The first axis of the call.
    pub start: usize,
    /// The raw counts of the call's axes.
    pub counts: &'a [i32],
    /// ă of the call's axes, rad/s²: as long as `counts` for a kernel that
    /// reads it ([`Kernel::ACCEL`]; zeros where the caller gave none), else empty.
    pub expected_accel: &'a [f32],
    /// The edge ages of the call's axes as far as the caller gave them
    /// (shorter, or empty: the rest are `u32::MAX`, not known).
    pub edge_age_ns: &'a [u32],
    /// Periods since the last frame, 1 ..= [`Kernel::MAX_GAP`] + 1.
    pub periods: u32,
}

impl Batch<'_> {
    /// The edge age of the call's axis `i` (`u32::MAX` where none was given).
    #[inline]
    pub fn edge_age(&self, i: usize) -> u32 {
        self.edge_age_ns.get(i).copied().unwrap_or(u32::MAX)
    }
}

/// One `Kernel::write`: where the estimates go, and the frame's status.
#[derive(Debug)]
pub struct Output<'a> {
    /// The records of the first `estimates.len()` (≤ axes) axes.
    pub estimates: &'a mut [AxisEstimate],
    /// The frame's status of each, as long as `estimates`, to OR into the
    /// kernel's own; `None`: the kernel's own only.
    pub status: Option<&'a [u32]>,
}

/// What one filter brings to the step protocol of [`Bank`]: its
/// coefficients (`self`, immutable, from its design), the per-axis state it
/// keeps (structure-of-arrays) and the arithmetic of one step and one write.
/// The bank does everything else: the axis range checks, the slice
/// clamping, `periods` ≥ 1, the gap limit, the short ă slice, the status
/// merge and the dispatch variant.
pub trait Kernel: Clone + core::fmt::Debug + Send + 'static {
    /// Every axis's state.
    type State: Lanes + Clone + core::fmt::Debug + Send;

    /// Whether [`run`](Self::run) reads ă (then a short ă slice is padded
    /// with zeros for it; else [`Batch::expected_accel`] is empty).
    const ACCEL: bool;

    /// Most lost periods a frame is predicted through; after more the
    /// frame re-initialises its axes at their counts. [`MAX_GAP_PERIODS`]
    /// for the observers whose gap step needs it (the SSLKF family);
    /// `u32::MAX` for a filter that steps through any gap itself.
    const MAX_GAP: u32 = MAX_GAP_PERIODS;

    /// The state of `axes` axes, each at count 0, at rest.
    fn new_state(&self, axes: usize) -> Self::State;

    /// [`BatchEstimator::state`] of axis `axis` (< `axes`).
    fn state(&self, state: &Self::State, axis: usize) -> AxisState;

    /// [`BatchEstimator::seed_state`] of axis `axis` (< `axes`).
    fn seed(&self, state: &mut Self::State, axis: usize, seed: &AxisState);

    /// [`BatchEstimator::reset_axis`] of axis `axis` (< `axes`): by default
    /// [`seed`](Self::seed) at rest at that count.
    fn reset(&self, state: &mut Self::State, axis: usize, count: i32) {
        self.seed(state, axis, &AxisState::at_rest(i64::from(count)));
    }

    /// Advance the frame's axes (all in range) by `frame.periods` periods.
    fn run(&self, state: &mut Self::State, dispatch: Dispatch, frame: Batch<'_>);

    /// Store the estimates of `out`'s axes, with the frame's status (when
    /// given) OR-ed into each.
    fn write(&self, state: &Self::State, dispatch: Dispatch, out: Output<'_>);

    /// Whether a state kept under `old`'s coefficients means the same under
    /// these (the same number formats and units): then a retune from `old`
    /// keeps each axis's whole state ([`BatchEstimator::adopt_states`]).
    fn same_format(&self, old: &Self) -> bool;

    /// [`BatchEstimator::edge_offsets`] of axis `axis` (< `axes`): none but
    /// for the edge filters.
    fn edge_offsets(&self, _state: &Self::State, _axis: usize) -> Option<AxisOffsets> {
        None
    }
}

/// A bank of identical filters, one per axis: a [`Kernel`]'s coefficients,
/// its state, the dispatch variant it runs, and the step protocol of
/// [`BatchEstimator`], written once for every filter.
#[derive(Debug, Clone)]
pub struct Bank<K: Kernel> {
    kernel: K,
    state: K::State,
    dispatch: Dispatch,
}

impl<K: Kernel> Bank<K> {
    /// `axes` axes of `kernel` at count 0, at rest, running the process's
    /// default dispatch variant ([`Dispatch::from_env`]).
    pub fn of(kernel: K, axes: usize) -> Self {
        Self {
            state: kernel.new_state(axes),
            kernel,
            dispatch: Dispatch::from_env(),
        }
    }

    /// The coefficients in use.
    pub fn coefficients(&self) -> &K {
        &self.kernel
    }

    /// Every axis's state, as the kernel keeps it.
    pub(crate) fn lanes(&self) -> &K::State {
        &self.state
    }
}

impl<K: Kernel> BatchEstimator for Bank<K> {
    fn axes(&self) -> usize {
        self.state.axes()
    }

    fn reset_axis(&mut self, axis: usize, count: i32) {
        if axis < self.axes() {
            self.kernel.reset(&mut self.state, axis, count);
        }
    }

    fn state(&self, axis: usize) -> Option<AxisState> {
        (axis < self.axes()).then(|| self.kernel.state(&self.state, axis))
    }

    fn edge_offsets(&self, axis: usize) -> Option<AxisOffsets> {
        if axis < self.axes() {
            self.kernel.edge_offsets(&self.state, axis)
        } else {
            None
        }
    }

    fn seed_state(&mut self, axis: usize, state: &AxisState) {
        if axis < self.axes() {
            self.kernel.seed(&mut self.state, axis, state);
        }
    }

    /// Advance `min(axes, counts.len())` axes; missing ă entries count as 0,
    /// missing edge ages as not known. `periods = 0` is taken as 1; more than
    /// [`Kernel::MAX_GAP`] + 1 re-initialises the axes at these counts.
    fn step(&mut self, counts: &[i32], expected_accel: &[f32], edge_age_ns: &[u32], periods: u32) {
        let periods = periods.max(1);
        let (kernel, state, dispatch) = (&self.kernel, &mut self.state, self.dispatch);
        let counts = active(state.axes(), counts);
        if periods - 1 > K::MAX_GAP {
            for (i, &c) in counts.iter().enumerate() {
                kernel.reset(state, i, c);
            }
            return;
        }
        let mut run = |start: usize, counts: &[i32], expected_accel: &[f32]| {
            let ages = &edge_age_ns[start.min(edge_age_ns.len())..];
            let end = counts.len().min(ages.len());
            let frame = Batch {
                start,
                counts,
                expected_accel,
                edge_age_ns: &ages[..end],
                periods,
            };
            kernel.run(state, dispatch, frame);
        };
        if !K::ACCEL {
            return run(0, counts, &[]);
        }
        let (n, m) = (counts.len(), counts.len().min(expected_accel.len()));
        run(0, &counts[..m], &expected_accel[..m]);
        let mut start = m;
        while start < n {
            let end = n.min(start + ZERO_ACCEL.len());
            run(start, &counts[start..end], &ZERO_ACCEL[..end - start]);
            start = end;
        }
    }

    /// The frame's status in the same pass where it covers every axis written.
    fn write(&self, out: &mut [AxisEstimate], status: &[u32]) {
        write_pass(self.axes(), out, status, |estimates, status| {
            let out = Output { estimates, status };
            self.kernel.write(&self.state, self.dispatch, out)
        });
    }

    fn set_dispatch(&mut self, dispatch: Dispatch) {
        self.dispatch = dispatch;
    }

    fn as_any(&self) -> &dyn Any {
        self
    }

    /// Only from a bank of the same kernel type whose coefficients keep the
    /// state in the same format ([`Kernel::same_format`]): checked once, then
    /// each lane is copied as one block.
    fn adopt_states(&mut self, from: &dyn BatchEstimator, src: Range<usize>, dest: usize) -> usize {
        let Some(old) = from.as_any().downcast_ref::<Self>() else {
            return 0;
        };
        if !self.kernel.same_format(&old.kernel) {
            return 0;
        }
        let len = src
            .len()
            .min(self.axes().saturating_sub(dest))
            .min(old.axes().saturating_sub(src.start));
        if len > 0 {
            self.state.copy_axes(dest, &old.state, src.start, len);
        }
        len
    }
}

/// A kernel of the SSLKF family (`sslkf`, `sslkf-f64` and their `:edges`
/// forms): its coefficients from a finished design.
pub trait SslkfFamily: Kernel {
    /// The coefficients of `design` (its own gains, in this kernel's form).
    fn from_design(design: &SslkfDesign) -> Self;

    /// The design in use.
    fn design(&self) -> &SslkfDesign;
}

impl<K: SslkfFamily> Bank<K> {
    /// Design the gains for `(p, axis)` and build `axes` filters, all at count 0.
    pub fn from_params(
        p: &SslkfParams,
        axis: &AxisConfig,
        axes: usize,
    ) -> Result<Self, DesignError> {
        Ok(Self::of(K::from_design(&SslkfDesign::new(p, axis)?), axes))
    }

    /// The design in use.
    pub fn design(&self) -> &SslkfDesign {
        self.coefficients().design()
    }
}

/// What the banks' unit tests share.
#[cfg(test)]
pub(crate) mod testing {
    use super::super::{AxisConfig, AxisEstimate, AxisState, BatchEstimator, Dispatch};
    use super::{Batch, Kernel};
    use crate::params::SslkfParams;
    use core::f64::consts::TAU;
    use proptest::prelude::*;

    /// Wang & Wan's drive: 10 000 counts/rev sampled every 100 µs.
    pub(crate) const W_AND_W: AxisConfig = AxisConfig {
        counts_per_rev: 10_000,
        period_s: 100e-6,
        omega_max: 3000.0 * TAU / 60.0,
        accel_max: 50_000.0,
    };

    /// A random SSLKF design at the limits of its range (p0, w, φ, the
    /// encoder, the period, ωmax up to 2^14.9 ωmin, amax) and a smooth speed
    /// profile on it: (axis, parameters, [wa, amax, t_r]), to the speed `wa`
    /// (±ωmax) at up to `amax` in `t_r`. What the SSLKF banks' overflow
    /// proptests draw.
    pub(crate) fn limits_case() -> impl Strategy<Value = (AxisConfig, SslkfParams, [f64; 3])> {
        let design = (100.0f64..5000.0, 100.0f64..5000.0, 20.0f64..70.0);
        let drive = (
            100u32..(1 << 20),
            50e-6f64..1e-3,
            3.0f64..14.9,
            5.0f64..2000.0,
        );
        let profile = (-1.0f64..1.0, 0.3f64..0.95);
        (design, drive, profile).prop_map(|((p0, w, phi_deg), drive, (speed, accel))| {
            let (counts_per_rev, period_s, speed_log2, accel_periods) = drive;
            let omega_max = TAU / 65536.0 / period_s * speed_log2.exp2();
            let accel_max = omega_max / (period_s * accel_periods);
            let axis = AxisConfig {
                counts_per_rev,
                period_s,
                omega_max,
                accel_max,
            };
            let params = SslkfParams {
                p0,
                w,
                phi_deg,
                riccati: None,
            };
            let (wa, amax) = (speed * omega_max, accel * accel_max);
            let t_r = (wa.abs() * core::f64::consts::PI / (2.0 * amax)).max(period_s);
            (axis, params, [wa, amax, t_r])
        })
    }

    /// The suite's generator as a closure: deterministic test inputs.
    pub(crate) fn rng(seed: u64) -> impl FnMut() -> u64 {
        crate::test_rng::TestRng::new(seed).into_fn()
    }

    /// Axis 0 reset at `counts[0]`, then stepped one period per further
    /// count: the estimate after each step.
    pub(crate) fn run(sut: &mut dyn BatchEstimator, counts: &[i32]) -> Vec<AxisEstimate> {
        sut.reset_axis(0, counts[0]);
        counts[1..]
            .iter()
            .map(|&c| {
                sut.step(&[c], &[0.0], &[], 1);
                let mut out = [AxisEstimate::default()];
                sut.write(&mut out, &[]);
                out[0]
            })
            .collect()
    }

    /// [`Kernel::run`] honours [`Batch::start`]: a frame split in three
    /// calls (`start` 0, 2, 5; both dispatch variants) advances the axes as the
    /// whole frame does, over a few steps of `periods` from seeded states,
    /// and a call leaves the axes outside it as they were.
    pub(crate) fn assert_run_honours_start<K: Kernel>(kernel: &K, periods: u32) {
        const AXES: usize = 7;
        let mut whole = kernel.new_state(AXES);
        for i in 0..AXES {
            let seed = AxisState {
                total: 10 * i as i64 - 20,
                offset: 1e-4 * i as f64,
                velocity: 3.0 * i as f64 - 7.0,
                acceleration: 50.0 - 20.0 * i as f64,
                expected_accel: 0.0,
            };
            kernel.seed(&mut whole, i, &seed);
        }
        let mut parts = whole.clone();
        let accel = [25.0f32; AXES];
        let ages: [u32; AXES] = core::array::from_fn(|i| match i % 3 {
            0 => u32::MAX,
            1 => 20_000 * i as u32,
            _ => 0,
        });
        for k in 1..=4 {
            let counts: [i32; AXES] = core::array::from_fn(|i| 10 * i as i32 - 20 + k * i as i32);
            let frame = |r: core::ops::Range<usize>| Batch {
                start: r.start,
                counts: &counts[r.clone()],
                expected_accel: if K::ACCEL { &accel[r.clone()] } else { &[] },
                edge_age_ns: &ages[r],
                periods,
            };
            kernel.run(&mut whole, Dispatch::Baseline, frame(0..AXES));
            let before = parts.clone();
            kernel.run(&mut parts, Dispatch::Widest, frame(2..5));
            for i in (0..2).chain(5..AXES) {
                let (got, want) = (kernel.state(&parts, i), kernel.state(&before, i));
                assert_eq!(got, want, "axis {i} outside the call, step {k}");
            }
            kernel.run(&mut parts, Dispatch::Baseline, frame(0..2));
            kernel.run(&mut parts, Dispatch::Baseline, frame(5..AXES));
            for i in 0..AXES {
                let (got, want) = (kernel.state(&parts, i), kernel.state(&whole, i));
                assert_eq!(got, want, "axis {i}, step {k}");
            }
        }
    }

    /// `write` with a status is `write` without one, then the status set, for a status of
    /// every axis and for one that covers only the first `short` axes.
    pub(crate) fn assert_status_in_write(sut: &dyn BatchEstimator, status: &[u32], short: usize) {
        let axes = sut.axes();
        let mut plain = vec![AxisEstimate::default(); axes];
        sut.write(&mut plain, &[]);
        let mut with = vec![AxisEstimate::default(); axes];
        for len in [axes, short] {
            sut.write(&mut with, &status[..len]);
            for i in 0..axes {
                let s = if i < len { status[i] } else { 0 };
                let want = AxisEstimate {
                    status: plain[i].status | s,
                    ..plain[i]
                };
                assert_eq!(with[i], want, "{len} statuses, axis {i}");
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::{AxisConfig, AxisEstimate, AxisState, FilterSpec};
    use super::{MAX_GAP_PERIODS, SslkfFamily, testing::assert_run_honours_start};
    use crate::design::SslkfDesign;
    use crate::filter::{sdkf, sslkf, sslkf_edges, sslkf_f64};
    use crate::params::{SdkfParams, SslkfParams};

    #[test]
    fn adopt_states_takes_a_run_within_both_banks_only_works() {
        let axis = AxisConfig::PAPER_DRIVE;
        let build = |spec: &str, n| FilterSpec::parse(spec).unwrap().build(&axis, n).unwrap();
        let mut old = build("sslkf", 6);
        // Axis a turns at a + 1 counts per period: six different states.
        for k in 1..=400 {
            let counts: Vec<i32> = (1..=6).map(|r| r * k).collect();
            old.step(&counts, &[0.0; 6], &[], 1);
        }
        let mut sut = build("sslkf", 4);
        let fresh = sut.state(0);
        // Slots 2 and 3 are all the room there is: two adopted, from 3 and 4.
        assert_eq!(sut.adopt_states(old.as_ref(), 3..8, 2), 2);
        assert_eq!(sut.state(2), old.state(3));
        assert_eq!(sut.state(3), old.state(4));
        assert_eq!((sut.state(0), sut.state(1)), (fresh, fresh));
        // Only old's last axis is left from 5 on; none from beyond it.
        assert_eq!(sut.adopt_states(old.as_ref(), 5..8, 0), 1);
        assert_eq!(sut.state(0), old.state(5));
        assert_eq!(sut.adopt_states(old.as_ref(), 6..7, 0), 0);
        assert_eq!(sut.adopt_states(old.as_ref(), 0..1, 4), 0);
        // Another kind: none, and nothing changes.
        let mut other = build("pll:bw=1000", 4);
        let before: Vec<_> = (0..4).map(|a| other.state(a)).collect();
        assert_eq!(other.adopt_states(old.as_ref(), 0..4, 0), 0);
        assert_eq!((0..4).map(|a| other.state(a)).collect::<Vec<_>>(), before);
    }

    #[test]
    fn the_sslkf_family_and_sdkf_honour_the_frame_start_works() {
        // (The baselines' and mt-method's kernels are checked in their modules.)
        let axis = AxisConfig::PAPER_DRIVE;
        let design = SslkfDesign::new(&SslkfParams::default(), &axis).unwrap();
        for periods in [1, 3, MAX_GAP_PERIODS + 1] {
            assert_run_honours_start(&sslkf::Sslkf::from_design(&design), periods);
            assert_run_honours_start(&sslkf_f64::SslkfF64::from_design(&design), periods);
            assert_run_honours_start(&sslkf_edges::SslkfEdges::from_design(&design), periods);
            let f64_edges = sslkf_edges::SslkfEdgesF64::from_design(&design);
            assert_run_honours_start(&f64_edges, periods);
            assert_run_honours_start(&sdkf::Sdkf::new(&SdkfParams::default(), &axis), periods);
        }
    }

    #[test]
    fn every_bank_takes_any_axis_and_slice_length_works() {
        // The protocol: no panic for an axis out of range (state None), a
        // slice of any length, any `periods` (0 and past the gap limit).
        for spec in FilterSpec::parse_list(FilterSpec::DEFAULT_SET).unwrap() {
            let mut sut = spec.build(&AxisConfig::PAPER_DRIVE, 3).unwrap();
            for axis in [3, 4, usize::MAX] {
                sut.reset_axis(axis, 7);
                sut.seed_state(axis, &AxisState::at_rest(7));
                assert_eq!(sut.state(axis), None, "{}", spec.text);
            }
            for periods in [0, 1, 2, 5000, u32::MAX] {
                for n in [0, 2, 3, 5, 100] {
                    let counts = vec![5i32; n];
                    sut.step(&counts, &vec![0.0; n.min(1)], &[], periods);
                    sut.step(&counts, &[], &vec![0; n], periods);
                    let mut out = vec![AxisEstimate::default(); n];
                    sut.write(&mut out, &[]);
                    sut.write(&mut out, &vec![1; n / 2]);
                }
            }
            assert!(sut.state(2).is_some(), "{}", spec.text);
        }
    }

    #[test]
    fn adopt_state_takes_the_whole_state_only_in_its_own_format_works() {
        let axis = AxisConfig::PAPER_DRIVE;
        // Another ωmax: another SSLKF scaling (Sω, Sa), the same f64 units.
        let faster = AxisConfig {
            omega_max: 2.0 * axis.omega_max,
            ..axis
        };
        let build = |spec: &str, axis: &AxisConfig, n| {
            FilterSpec::parse(spec).unwrap().build(axis, n).unwrap()
        };
        let same = |from: &'static str| (from, from, axis, true);
        let cases = [
            same("sslkf"),
            same("sslkf:edges"),
            same("sslkf-f64:edges"),
            same("sdkf"),
            same("m-method"),
            same("mt-method"),
            ("sslkf", "sslkf:p0=600,w=600,phi=30", axis, true),
            ("sslkf", "sslkf", faster, false),
            ("sslkf:edges", "sslkf:edges", faster, false),
            ("sslkf-f64", "sslkf-f64:p0=600,w=600", faster, true),
            ("sdkf", "sdkf:q=const,lambda=2", axis, true),
            // ms → periods: another unit u of the lanes (T = 150 µs).
            ("sdkf", "sdkf:time=periods", axis, false),
            ("iir:tau=2", "iir:tau=5", axis, true),
            ("pll:bw=1000", "pll:bw=300", axis, true),
            ("mt-method", "mt-method:timeout_ms=5", axis, true),
            // Another kind: never, whatever the numbers.
            ("m-method", "iir:tau=2", axis, false),
            ("sslkf", "sslkf-f64", axis, false),
            ("sslkf", "sslkf:edges", axis, false),
            ("sdkf", "pll:bw=1000", axis, false),
        ];
        // Axis `a` at frame `k`: its count and edge age, accelerating from
        // under a count per period (frames without an edge too).
        let sample = |k: usize, a: usize| {
            let (k, a) = (k as f64, a as f64 + 1.0);
            let x = a * k / 5.0 + k * k / 20_000.0 + 17.0 * a;
            let v = a / 5.0 + k / 10_000.0;
            let age_ns = (x - x.floor()) / v * axis.period_s * 1e9;
            (x.floor() as i32, age_ns as u32)
        };
        let frame = |k: usize| -> (Vec<i32>, Vec<u32>) { (0..3).map(|a| sample(k, a)).unzip() };
        for (from, to, to_axis, adopts) in cases {
            let what = format!("{from} → {to}");
            let mut old = build(from, &axis, 3);
            for (a, &c) in frame(0).0.iter().enumerate() {
                old.reset_axis(a, c);
            }
            for k in 1..400 {
                let (counts, ages) = frame(k);
                old.step(&counts, &[10.0; 3], &ages, 1);
            }
            let mut new = build(to, &to_axis, 2);
            let fresh = new.state(1);
            // Out of range on either side: refused, no panic.
            assert_eq!(new.adopt_states(old.as_ref(), 0..1, 2), 0, "{what}");
            assert_eq!(new.adopt_states(old.as_ref(), 3..4, 0), 0, "{what}");
            let adopted = new.adopt_states(old.as_ref(), 2..3, 1);
            assert_eq!(adopted == 1, adopts, "{what}");
            if !adopts {
                assert_eq!(new.state(1), fresh, "{what}: a refusal changes nothing");
                continue;
            }
            // The exact state, in the same format, and only that axis.
            assert_eq!(new.state(1), old.state(2), "{what}");
            assert_ne!(new.state(0), old.state(2), "{what}");
            if from != to {
                continue;
            }
            // The same coefficients go on as if nothing happened: every lane
            // came along (a lane left behind, an SDKF's P or an edge time,
            // would change the next estimates).
            for k in 400..600 {
                let (counts, ages) = frame(k);
                old.step(&counts, &[10.0; 3], &ages, 1);
                new.step(&[0, counts[2]], &[0.0, 10.0], &[0, ages[2]], 1);
                let (mut a, mut b) = ([AxisEstimate::default(); 3], [AxisEstimate::default(); 2]);
                old.write(&mut a, &[]);
                new.write(&mut b, &[]);
                assert_eq!(
                    (b[1].position, b[1].velocity, b[1].acceleration, b[1].status),
                    (a[2].position, a[2].velocity, a[2].acceleration, a[2].status),
                    "{what}: frame {k}"
                );
            }
        }
    }
}
