//! Bellini's steady-state Kalman filter in 16/32-bit fixed point (eqs. 11, 13, 19), batched over axes.
//!
//! # Number format
//!
//! The paper represents θ, ω and a = ε + ă as 16-bit integers θ* = θ/Sθ,
//! ω* = ω/Sω, a* = a/Sa (eq. 12) and keeps the state in "double precision"
//! (32 bits) with those 16 bits on top. Here:
//!
//! - `theta_q32: i32` = θ*·2^16 = θ·2^32/2π, a **wrapping** angle: the upper
//!   16 bits are the paper's θ*, which wraps the turn by itself (eq. 14);
//! - `omega_q16: i32` = ω*·2^16 (LSB = Sω/2^16 rad/s), saturating;
//! - `eps_q16: i32` = ε*·2^16 (LSB = Sa/2^16 rad/s²), saturating;
//! - ă is converted once per step (inside the fused pass, exactly as `as`) into the same
//!   format as ε, saturating, NaN → 0;
//! - the prediction error e* = θ_meas* − θ̃* is 16-bit (the wrapping 32-bit
//!   difference rounded to its upper 16 bits, saturated to i16);
//! - the gains are g* = m·2^-s with a 16-bit mantissa m (eq. 20, see
//!   [`crate::design::FixedGain`]).
//!
//! Prediction (eq. 13) is shifts only: θ̃ = θ̂ + (ω̂ >> kω) + (a >> (1+ka+kω)),
//! ω̃ = ω̂ + (a >> ka), ε̃ = ε̂ with a = ε̂ + ă. Correction (eq. 19) adds
//! round((m·e)·2^(16−s)) to each state.
//!
//! # Why it cannot overflow
//!
//! - θ arithmetic is wrapping by definition (it is an angle modulo a turn).
//! - a = ε̂ + ă, ω̃ = ω̂ + (a >> ka), ω̂ = ω̃ + Δω, ε̂ = ε̃ + Δε are saturating
//!   i32 additions; any saturation sets `axis_status::SATURATED` for the axis.
//! - e ∈ [−2^15, 2^15 − 1] and 0 < m < 2^15, so |m·e| < 2^30.
//! - For s ≤ 16 the correction is (m·e) << (16 − s), wrapping for θ and
//!   saturating (checked by shifting back) for ω and ε. For s > 16 it is
//!   (m·e + 2^(s−17)) >> (s − 16); with s ≤ 40 the rounding constant is at
//!   most 2^23, so the sum stays below 2^31.
//!
//! The debug build checks every non-wrapping operation, so the tests
//! (including the proptest at ±ωmax, ±amax) exercise this argument.
//!
//! # One pass
//!
//! A step is one loop over the axes' arrays — unwrap, residue, θ_meas, ă,
//! eq. 13, 16-bit error, eq. 19, status. The 64-bit count total is kept as
//! the last i32 count and its signed wraps (total = wraps·2^32 + last), so
//! the loop has 32-bit lanes only. It is compiled for AVX-512, AVX2 and the
//! baseline and chosen at run time ([`super::simd`]); the baseline variant
//! runs the same arithmetic in three passes, which SSE2 runs faster. Every
//! variant gives the same bits (`tests/golden.rs`).
//!
//! The wide variants take a fast path per block of 16 axes: the same
//! arithmetic with wrapping additions and one sign test per lane for every
//! place that could saturate (ă beyond i32, a = ε̂ + ă, ω̃, the corrections
//! through |e|, ω̂, ε̂). Where no lane of a block could saturate, wrapping and
//! saturating arithmetic are the same bits and the status is 0, so the block
//! is committed; otherwise its state is left untouched and the exact pass
//! runs on it. The saturating forms (the sign tests, the selects) are what
//! made the exact loop ~1.1 ns per axis; the fast path skips them. A pass
//! over fewer axes than one block (a LinuxCNC machine's few axes per
//! encoder) runs the baseline variant whatever the dispatch: faster there,
//! and less code to bring into a cold cache.
//!
//! # Measurement
//!
//! Counts are unwrapped with wrapping i32 differences into a 64-bit total (for
//! the multi-turn position) and a residue modulo counts-per-rev. The measured
//! angle is θ_meas = floor(residue·2^32/cpr), computed exactly: by a shift
//! when cpr is a power of two, otherwise by a 128-bit multiply with a
//! reciprocal M = ⌈2^(32+k)/cpr⌉, 2^k ≥ cpr² (exact because the rounding
//! error r·(M − 2^(32+k)/cpr)/2^k < cpr/2^k ≤ 1/cpr is below the distance of
//! r·2^32/cpr to the next integer). Nothing is accumulated in floating point.

#![forbid(unsafe_code)]

mod fast;
mod maths;
mod pass;

use self::fast::fused_fast;
use self::maths::GapStep;
use self::pass::{FastConstants, MeasureLane, MeasureStep, Pass, Slices, fused};
use super::bank::{Bank, Batch, Kernel, Output, SslkfFamily};
use super::fixed::{FRACTION_SCALE, Measure, TWO_POW_32, advance_residue, lane_count_step};
use super::gap::GapGain;
use super::simd::{Dispatch, f32_to_i32_sat, halves_to_f64, multiversioned, record};
use super::{AxisEstimate, AxisState, BatchEstimator};
use crate::design::SslkfDesign;
use crate::estimate::axis_status;
use core::f64::consts::TAU;

/// An item as it is (the baseline entry: not multiversioned).
macro_rules! plain {
    ($($item:tt)*) => { $($item)* };
}

/// Defines the pass entry point `$name`, generic over the measurement
/// form, wrapped in `$wrap` ([`multiversioned`] or [`plain`]), that runs
/// `$pass` on the bank's arrays. The nine state arrays are separate `&mut`
/// parameters (see [`Slices`]), listed here once for both entries.
macro_rules! fused_entry {
    ($wrap:ident, $name:ident, $pass:expr) => {
        $wrap! {
            #[allow(clippy::too_many_arguments)]
            fn $name<M: MeasureStep>(
                p: Pass<'_, M>,
                counts: &[i32],
                expected_accel: &[f32],
                // The nine arrays of `Slices`.
                theta: &mut [i32], omega: &mut [i32], eps: &mut [i32], accel: &mut [i32],
                meas: &mut [i32], last: &mut [i32], wraps: &mut [i32],
                residue: &mut [u32], status: &mut [u32],
            ) {
                let l = Slices { theta, omega, eps, accel, meas, last, wraps, residue, status };
                $pass(p, counts, expected_accel, l)
            }
        }
    };
}

fused_entry!(multiversioned, fused_widest, fused_fast);
fused_entry!(plain, fused_baseline, fused::<M, true>);

pub use self::maths::SslkfShifts;
pub(crate) use self::maths::{correct, predict};
/// Most periods predicted through a gap: the limit of the step protocol every bank shares.
pub use super::bank::MAX_GAP_PERIODS;
pub use super::fixed::QState;

/// The dispatch variant for a pass over `axes` axes: the baseline's
/// below one block of the fast path ([`fast::FAST_BLOCK`]). The widest
/// variants' gain is their vectors and their fast path, which a few axes do
/// not fill (their exact pass then runs its scalar remainder, with the
/// saturating selects): for 6 axes in two banks of 3
/// (`examples/linuxcnc/step-time-rt.hal`'s), the baseline's step and write
/// made a whole `ee_processor_step` 14 % faster, 494 against 572 TSC clocks
/// (median, warm, pinned, three alternations; ~5 % with L2 evicted). The
/// variants give the same bits.
#[inline]
fn small_bank(dispatch: Dispatch, axes: usize) -> Dispatch {
    if axes < fast::FAST_BLOCK {
        Dispatch::Baseline
    } else {
        dispatch
    }
}

/// The coefficients of a fixed-point SSLKF bank: a design, its constants in
/// the forms the passes take, and its measurement.
#[derive(Debug, Clone)]
pub struct Sslkf {
    /// The gains, the scaling (Sθ, Sω, Sa) and the axis.
    pub(crate) design: SslkfDesign,
    /// The design's shifts and gain mantissas, as the passes take them.
    pub(crate) shifts: SslkfShifts,
    /// Count → θ_q32, exactly.
    pub(crate) measure: Measure,
    /// The gain of the measurement after lost frames.
    pub(crate) gap: GapGain,
    /// ă → ε format: 2^16/Sa (f32: ă is an f32 input and the product only needs 24 bits).
    pub(crate) accel_to_q16: f32,
    /// The fast path's form of the shifts.
    fast: FastConstants,
    lane: MeasureLane,
}

/// The fixed-point SSLKF for a bank of identical axes.
pub type SslkfBank = Bank<Sslkf>;

impl Sslkf {
    /// The coefficients of a finished design.
    pub fn new(design: &SslkfDesign) -> Self {
        let cpr = design.axis.counts_per_rev.max(1);
        let shifts = SslkfShifts::new(design);
        let measure = Measure::new(cpr);
        Self {
            design: *design,
            shifts,
            measure,
            gap: GapGain::new(
                design.gains_fixed.g,
                design.axis.period_s,
                TAU / f64::from(cpr),
            ),
            accel_to_q16: (FRACTION_SCALE / design.scaling.s_a) as f32,
            fast: FastConstants::new(&shifts),
            lane: measure.lane(),
        }
    }

    /// The constants of a frame `periods` periods after the last one.
    pub(crate) fn gap_step(&self, periods: u32) -> GapStep {
        GapStep::new(&self.design, &self.shifts, &self.gap, periods)
    }

    /// The frame after lost ones (rare, not vectorised), axes
    /// `start..start + counts.len()`: the measurement, eq. 13 over `periods`
    /// periods ([`predict_periods`]) and eq. 19 with the gap gain
    /// ([`correct_gap`], [`super::gap`]).
    fn run_gap(&self, q: &mut QState, f: Batch<'_>) {
        let gap = self.gap_step(f.periods);
        for (j, (&c, &x)) in f.counts.iter().zip(f.expected_accel).enumerate() {
            let i = f.start + j;
            let accel_q16 = f32_to_i32_sat(x * self.accel_to_q16);
            q.accel[i] = accel_q16;
            let delta = lane_count_step(&mut q.last[i], &mut q.wraps[i], c);
            if let Some(cpr) = self.measure.cpr() {
                q.residue[i] = advance_residue(q.residue[i], delta, cpr);
            }
            let theta_meas = self.measure.angle(c, q.residue[i]);
            let prior = [q.theta[i], q.omega[i], q.eps[i], accel_q16, q.meas[i]];
            q.meas[i] = theta_meas;
            let (tp, wp, s0) = gap.predict(prior);
            let (t, w, e, s1) = gap.correct(prior, delta, theta_meas.wrapping_sub(tp), (tp, wp));
            q.theta[i] = t;
            q.omega[i] = w;
            q.eps[i] = e;
            q.status[i] = (s0 | s1) as u32 & axis_status::SATURATED;
        }
    }
}

/// The integer SSLKF state of both integer banks (`sslkf`, `sslkf:edges`):
/// reset, state, seed and write in a design's formats.
impl Kernel for Sslkf {
    type State = QState;
    const ACCEL: bool = true;

    fn new_state(&self, axes: usize) -> QState {
        let mut q = QState::new(axes);
        for i in 0..axes {
            q.reset(i, 0, &self.measure);
        }
        q
    }

    fn state(&self, q: &QState, axis: usize) -> AxisState {
        q.state(axis, &self.design.scaling)
    }

    /// The count total, θ̂ = θ_meas + offset, ω̂ and ε̂ (the acceleration less
    /// the ă in it) in this bank's fixed-point formats.
    fn seed(&self, q: &mut QState, axis: usize, state: &AxisState) {
        q.seed(axis, state, &self.measure, &self.design.scaling);
    }

    fn reset(&self, q: &mut QState, axis: usize, count: i32) {
        q.reset(axis, count, &self.measure);
    }

    /// One `run`; predicting through a gap uses this step's ă for
    /// every missing period.
    fn run(&self, q: &mut QState, dispatch: Dispatch, f: Batch<'_>) {
        if f.periods > 1 {
            return self.run_gap(q, f);
        }
        let (k, fast, scale) = (&self.shifts, &self.fast, self.accel_to_q16);
        let dispatch = small_bank(dispatch, f.counts.len());
        let mut all = q.slices();
        let l = all.range(f.start..f.start + f.counts.len());
        let (c, a) = (f.counts, f.expected_accel);
        macro_rules! call {
            ($entry:ident, $m:expr) => {
                $entry(
                    Pass {
                        k,
                        f: fast,
                        measure: $m,
                        accel_to_q16: scale,
                    },
                    c,
                    a,
                    l.theta,
                    l.omega,
                    l.eps,
                    l.accel,
                    l.meas,
                    l.last,
                    l.wraps,
                    l.residue,
                    l.status,
                )
            };
            ($m:expr) => {
                match dispatch {
                    Dispatch::Widest => call!(fused_widest, $m),
                    Dispatch::Baseline => call!(fused_baseline, $m),
                }
            };
        }
        match self.lane {
            MeasureLane::PowerOfTwo(m) => call!(m),
            MeasureLane::Small(m) => call!(m),
            MeasureLane::Wide(m) => call!(m),
        }
    }

    /// The bank's own status OR-ed with the frame's, in the same pass.
    fn write(&self, q: &QState, dispatch: Dispatch, out: Output<'_>) {
        let s = WriteScale::new(&self.design);
        // Without a frame status: the bank's own OR-ed with itself.
        let (e, f) = (out.estimates, out.status.unwrap_or(&q.status));
        match small_bank(dispatch, e.len()) {
            Dispatch::Widest => write_estimates_widest(s, e, q, f),
            Dispatch::Baseline => write_estimates(s, e, q, f),
        }
    }

    /// The lanes are in the design's scaling (Sθ, Sω, Sa) of the axis's count.
    fn same_format(&self, old: &Self) -> bool {
        (self.design.axis, self.design.scaling) == (old.design.axis, old.design.scaling)
    }
}

impl SslkfFamily for Sslkf {
    fn from_design(design: &SslkfDesign) -> Self {
        Self::new(design)
    }

    fn design(&self) -> &SslkfDesign {
        &self.design
    }
}

impl Bank<Sslkf> {
    /// Build `axes` filters of a finished design, all at count 0, running
    /// the process's default dispatch variant ([`Dispatch::from_env`]).
    pub fn new(design: &SslkfDesign, axes: usize) -> Self {
        Self::of(Sslkf::new(design), axes)
    }

    /// The shifts in use.
    pub fn shifts(&self) -> &SslkfShifts {
        &self.coefficients().shifts
    }

    /// Raw state of one axis: (θ̂·2^32/2π wrapping, ω̂*·2^16, ε̂*·2^16), or `None` out of range.
    pub fn raw_state(&self, axis: usize) -> Option<(i32, i32, i32)> {
        let q = self.lanes();
        Some((*q.theta.get(axis)?, *q.omega.get(axis)?, *q.eps.get(axis)?))
    }

    /// The unwrapped 64-bit count total of one axis, or `None` out of range.
    pub fn total_count(&self, axis: usize) -> Option<i64> {
        (axis < self.axes()).then(|| self.lanes().total(axis))
    }
}

/// The estimate of one SSLKF axis (the `write` arithmetic, shared by its variants).
#[derive(Debug, Clone, Copy)]
struct WriteScale {
    rad_per_count: f64,
    rad_per_q32: f64,
    s_omega: f64,
    s_a: f64,
}

impl WriteScale {
    fn new(design: &SslkfDesign) -> Self {
        Self {
            rad_per_count: TAU / f64::from(design.axis.counts_per_rev.max(1)),
            rad_per_q32: TAU / TWO_POW_32,
            s_omega: design.scaling.s_omega / FRACTION_SCALE,
            s_a: design.scaling.s_a / FRACTION_SCALE,
        }
    }
}

/// Writes `out.len()` estimates from the state's arrays (all that long).
#[inline(always)]
fn write_estimates(s: WriteScale, out: &mut [AxisEstimate], q: &QState, frame_status: &[u32]) {
    let n = out.len();
    let (theta, meas, last, wraps) = (&q.theta[..n], &q.meas[..n], &q.last[..n], &q.wraps[..n]);
    let (omega, eps, accel) = (&q.omega[..n], &q.eps[..n], &q.accel[..n]);
    let (status, frame_status) = (&q.status[..n], &frame_status[..n]);
    for i in 0..n {
        let offset = theta[i].wrapping_sub(meas[i]);
        // The total wraps·2^32 + last as f64 (`as`, correctly rounded);
        // eps + accel is exact in f64 (|·| < 2^32).
        let total = halves_to_f64(wraps[i].wrapping_add(last[i] >> 31), last[i] as u32);
        let position = total * s.rad_per_count + f64::from(offset) * s.rad_per_q32;
        let velocity = (f64::from(omega[i]) * s.s_omega) as f32;
        let acceleration = ((f64::from(eps[i]) + f64::from(accel[i])) * s.s_a) as f32;
        out[i] = record(
            position,
            velocity,
            acceleration,
            status[i] | frame_status[i],
        );
    }
}

multiversioned! {
    fn write_estimates_widest(s: WriteScale, out: &mut [AxisEstimate], q: &QState, frame_status: &[u32]) {
        write_estimates(s, out, q, frame_status)
    }
}

#[cfg(test)]
mod tests {
    use super::maths::*;
    use super::pass::*;
    use super::*;
    use crate::filter::bank::testing::limits_case;
    use crate::filter::sslkf_f64::SslkfF64Bank;
    use crate::params::{AxisConfig, SslkfParams};
    use proptest::prelude::*;

    fn paper_bank(axes: usize) -> SslkfBank {
        SslkfBank::from_params(&SslkfParams::default(), &AxisConfig::PAPER_DRIVE, axes).unwrap()
    }

    fn estimate<B: BatchEstimator>(b: &B) -> AxisEstimate {
        let mut out = [AxisEstimate::default()];
        b.write(&mut out, &[]);
        out[0]
    }

    #[test]
    fn measure_general_is_exact_works() {
        for cpr in [
            3u32,
            100,
            3600,
            10_000,
            8191,
            1_000_003,
            (1 << 20) - 1,
            u32::MAX,
        ] {
            let m = Measure::new(cpr);
            let step = (cpr / 997).max(1);
            let mut r = 0u32;
            while r < cpr {
                let want = ((u128::from(r) << 32) / u128::from(cpr)) as u32 as i32;
                assert_eq!(m.angle(0, r), want, "cpr {cpr} r {r}");
                let Some(next) = r.checked_add(step) else {
                    break;
                };
                r = next;
            }
            assert_eq!(
                m.angle(0, cpr - 1),
                ((u128::from(cpr - 1) << 32) / u128::from(cpr)) as u32 as i32
            );
        }
    }

    #[test]
    fn small_cpr_lane_matches_general_measure_works() {
        for cpr in [
            3u32,
            100,
            3600,
            10_000,
            40_000,
            46_337,
            SmallCprLane::MAX_CPR,
        ] {
            let general = Measure::new(cpr);
            let MeasureLane::Small(lane) = general.lane() else {
                panic!("cpr {cpr} is not in the small form");
            };
            // Every residue: the angle.
            for r in 0..cpr {
                let mut res = 0u32;
                // delta = r from residue 0 lands on r.
                let got = lane.step(0, r as i32, &mut res);
                assert_eq!(res, r, "cpr {cpr}");
                assert_eq!(got, general.angle(0, r), "cpr {cpr} r {r}");
            }
            // Residue steps: small and huge differences, from the edges.
            for r in [0, 1, cpr / 2, cpr - 1] {
                for d in [
                    0,
                    1,
                    -1,
                    cpr as i32 - 1,
                    cpr as i32,
                    -(cpr as i32),
                    1 - cpr as i32,
                    2 * cpr as i32 + 7,
                    i32::MAX,
                    i32::MIN,
                    i32::MIN + 1,
                    i32::MAX - 1,
                    123_456_789,
                    -987_654_321,
                ] {
                    let mut res = r;
                    lane.step(0, d, &mut res);
                    assert_eq!(res, advance_residue(r, d, cpr), "cpr {cpr} r {r} d {d}");
                }
            }
        }
        assert!(matches!(Measure::new(46_341).lane(), MeasureLane::Wide(_)));
        assert!(matches!(
            Measure::new(1 << 13).lane(),
            MeasureLane::PowerOfTwo(_)
        ));
    }

    proptest! {
        #[test]
        fn small_cpr_lane_residue_matches_rem_euclid_works(
            cpr in 3u32..=SmallCprLane::MAX_CPR,
            r_frac in 0.0f64..1.0,
            d in any::<i32>(),
        ) {
            prop_assume!(!cpr.is_power_of_two());
            let MeasureLane::Small(lane) = Measure::new(cpr).lane() else {
                panic!("small form");
            };
            let r = ((f64::from(cpr) * r_frac) as u32).min(cpr - 1);
            let mut res = r;
            let got = lane.step(0, d, &mut res);
            let want = (i64::from(r) + i64::from(d)).rem_euclid(i64::from(cpr)) as u32;
            prop_assert_eq!(res, want);
            prop_assert_eq!(got as u32, ((u128::from(want) << 32) / u128::from(cpr)) as u32);
        }

        /// The baseline and the widest variant give the same bits on random
        /// inputs (the golden run checks the same on structured ones).
        #[test]
        fn dispatch_variants_agree_works(
            seed in any::<u64>(),
            cpr in prop_oneof![Just(8192u32), Just(10_000), Just(3600), Just(100_000), 100u32..(1 << 20)],
            axes in 1usize..300,
            periods in prop_oneof![Just(1u32), 1u32..5],
            wild_one_in in prop_oneof![Just(1u64), Just(40), Just(u64::MAX)],
        ) {
            let axis = AxisConfig { counts_per_rev: cpr, ..AxisConfig::PAPER_DRIVE };
            let design = SslkfDesign::new(&SslkfParams::default(), &axis);
            // A counts-per-rev whose scaling is refused is not a case of this property.
            prop_assume!(design.is_ok());
            let design = design.unwrap();
            let mut wide = SslkfBank::new(&design, axes);
            wide.set_dispatch(Dispatch::Widest);
            let mut base = wide.clone();
            base.set_dispatch(Dispatch::Baseline);
            let mut next = crate::test_rng::TestRng::new(seed | 1).into_fn();
            let mut counts = vec![0i32; axes];
            let mut accel = vec![0f32; axes];
            let (mut o1, mut o2) = (vec![AxisEstimate::default(); axes], vec![AxisEstimate::default(); axes]);
            for _ in 0..50 {
                for (c, a) in counts.iter_mut().zip(&mut accel) {
                    let r = next();
                    // Every input wild (any count jump, any f32 bits for ă), one
                    // in 40, or none: the widest variant's fast path runs on
                    // the tame blocks and falls back on the others.
                    let wild = (r >> 8) % wild_one_in == 0;
                    *c = c.wrapping_add(if wild && r % 17 == 0 { r as i32 } else { (r % 201) as i32 - 100 });
                    *a = if wild {
                        f32::from_bits((r >> 32) as u32)
                    } else {
                        ((r >> 32) % 100_001) as f32 - 50_000.0
                    };
                }
                wide.step(&counts, &accel, &[], periods);
                base.step(&counts, &accel, &[], periods);
                wide.write(&mut o1, &[]);
                base.write(&mut o2, &[]);
                for i in 0..axes {
                    prop_assert_eq!(wide.raw_state(i), base.raw_state(i));
                    prop_assert_eq!(o1[i].position.to_bits(), o2[i].position.to_bits());
                    prop_assert_eq!(o1[i].velocity.to_bits(), o2[i].velocity.to_bits());
                    prop_assert_eq!(o1[i].acceleration.to_bits(), o2[i].acceleration.to_bits());
                    prop_assert_eq!(o1[i].status, o2[i].status);
                }
            }
        }
    }

    #[test]
    fn write_with_a_status_is_write_then_or_works() {
        let axes = 37;
        let mut sut = paper_bank(axes);
        let counts: Vec<i32> = (0..axes as i32).map(|i| i * 13 - 200).collect();
        // Axes started at a speed beyond ω's range, accelerating: they saturate.
        let wild = AxisState {
            velocity: 1e30,
            ..AxisState::default()
        };
        for i in (0..axes).step_by(5) {
            sut.seed_state(i, &wild);
        }
        let accel: Vec<f32> = (0..axes)
            .map(|i| if i % 5 == 0 { 1e30 } else { 10.0 })
            .collect();
        sut.step(&counts, &accel, &[], 1);
        let frame: Vec<u32> = (0..axes as u32)
            .map(|i| i.wrapping_mul(0x9e37_79b9) & 0x3f0)
            .collect();
        for len in [axes, axes - 5] {
            let mut want = vec![AxisEstimate::default(); axes];
            sut.write(&mut want, &[]);
            for (e, &s) in want.iter_mut().zip(&frame[..len]) {
                e.status |= s;
            }
            let mut got = vec![AxisEstimate::default(); axes];
            sut.write(&mut got, &frame[..len]);
            assert!(want.iter().any(|e| e.status & axis_status::SATURATED != 0));
            for (g, w) in got.iter().zip(&want) {
                assert_eq!(g.position.to_bits(), w.position.to_bits());
                assert_eq!(g.velocity.to_bits(), w.velocity.to_bits());
                assert_eq!(g.acceleration.to_bits(), w.acceleration.to_bits());
                assert_eq!((g.status, g.reserved), (w.status, 0));
            }
        }
    }

    #[test]
    fn error16_matches_round_and_clamp_works() {
        let reference = |d: i32| ((d >> 16) + ((d >> 15) & 1)).min(0x7fff) as i16;
        let mut d = i32::MIN;
        loop {
            for x in [
                d,
                d.wrapping_add(1),
                d.wrapping_add(0x7fff),
                d.wrapping_add(0x8000),
            ] {
                assert_eq!(error16(x), reference(x), "{x:#x}");
            }
            let Some(next) = d.checked_add(0x3fff) else {
                break;
            };
            d = next;
        }
        for x in [
            i32::MAX,
            i32::MAX - 1,
            0x7fff_8000,
            0x7fff_7fff,
            0x7fff_7fff - 1,
            -1,
            0,
            0x8000,
            0x7fff,
        ] {
            assert_eq!(error16(x), reference(x), "{x:#x}");
        }
        assert_eq!(error16(i32::MAX), 0x7fff);
        assert_eq!(error16(0x8000), 1);
        assert_eq!(error16(-0x8000), 0);
        assert_eq!(error16(-0x8001), -1);
    }

    #[test]
    fn advance_residue_matches_rem_euclid_works() {
        for cpr in [1u32, 7, 3600, 10_000] {
            for r in [0, cpr / 2, cpr - 1] {
                for d in [0, 1, -1, 5000, -5000, i32::MAX, i32::MIN, 12345] {
                    let want = (i64::from(r) + i64::from(d)).rem_euclid(i64::from(cpr)) as u32;
                    assert_eq!(advance_residue(r, d, cpr), want);
                }
            }
        }
    }

    #[test]
    fn shifts_paper_constants_work() {
        let sut = paper_bank(1);
        let k = sut.shifts();
        assert_eq!((k.k1_shift, k.k2_shift, k.k3_shift), (5, 12, 6));
        assert_eq!(k.mantissa, [20710, 24780, 23444]);
        assert_eq!(k.left, [0, 2, 4]);
    }

    #[test]
    fn reset_axis_sets_position_works() {
        let mut sut = paper_bank(2);
        sut.reset_axis(1, 4096);
        let mut out = [AxisEstimate::default(); 2];
        sut.write(&mut out, &[]);
        assert!((out[1].position - core::f64::consts::PI).abs() < 1e-12);
        assert_eq!((out[1].velocity, out[1].acceleration), (0.0, 0.0));
        // Out of range: ignored, no panic.
        sut.reset_axis(7, 1);
    }

    #[test]
    fn step_with_short_slices_steps_the_axes_given_works() {
        let mut sut = paper_bank(4);
        // Two counts for four axes: axes 0 and 1 step, missing ă counts as 0.
        sut.step(&[100, 200], &[], &[], 1);
        let mut out = [AxisEstimate::default(); 4];
        sut.write(&mut out, &[]);
        assert!(
            out[0].velocity > 0.0 && out[1].velocity > out[0].velocity,
            "{out:?}"
        );
        assert_eq!((out[2].velocity, out[3].velocity), (0.0, 0.0));
        // No counts, too many ă, periods 0 (taken as 1): nothing moves, no panic.
        let before = out;
        sut.step(&[], &[1.0; 9], &[], 0);
        sut.write(&mut out, &[]);
        assert_eq!(out, before);
    }

    /// Runs the fixed and the f64 filter (same effective gains) on a count
    /// sequence; returns (true ω, fixed ω̂, f64 ω̂, fixed â, saturated) per sample.
    fn run(
        axis: &AxisConfig,
        params: &SslkfParams,
        n: usize,
        theta: impl Fn(f64) -> (f64, f64, f64),
        ff: f64,
    ) -> Vec<(f64, f64, f64, f64, bool)> {
        let design = SslkfDesign::new(params, axis).unwrap();
        let mut fixed = SslkfBank::new(&design, 1);
        let g = design.gains_fixed.g;
        let mut float = SslkfF64Bank::with_gains(&design, g, 1);
        let cpr = f64::from(axis.counts_per_rev);
        let count = |th: f64| (th * cpr / TAU).floor() as i64 as i32;
        let c0 = count(theta(0.0).0);
        fixed.reset_axis(0, c0);
        float.reset_axis(0, c0);
        let mut rows = Vec::with_capacity(n);
        for k in 1..=n {
            let (th, w, a) = theta(k as f64 * axis.period_s);
            let c = count(th);
            let acc = [(ff * a) as f32];
            fixed.step(&[c], &acc, &[], 1);
            float.step(&[c], &acc, &[], 1);
            let (ef, e64) = (estimate(&fixed), estimate(&float));
            assert!(ef.position.is_finite() && ef.velocity.is_finite());
            rows.push((
                w,
                f64::from(ef.velocity),
                f64::from(e64.velocity),
                f64::from(ef.acceleration),
                ef.status & axis_status::SATURATED != 0,
            ));
        }
        rows
    }

    fn rms(x: impl Iterator<Item = f64>) -> f64 {
        let (s, n) = x.fold((0.0, 0usize), |(s, n), v| (s + v * v, n + 1));
        (s / n as f64).sqrt()
    }

    /// max |fixed − f64| in units of Sω over a slice of rows.
    fn max_diff(rows: &[(f64, f64, f64, f64, bool)], s_omega: f64) -> f64 {
        rows.iter()
            .map(|r| (r.1 - r.2).abs() / s_omega)
            .fold(0.0, f64::max)
    }

    fn check_fixed_vs_f64(rows: &[(f64, f64, f64, f64, bool)], s_omega: f64, bound: f64) {
        let tenth = rows.len() / 10;
        let first = max_diff(&rows[tenth..2 * tenth], s_omega);
        let last = max_diff(&rows[rows.len() - tenth..], s_omega);
        let all = max_diff(&rows[tenth..], s_omega);
        eprintln!("fixed vs f64: max {all:.3} Sω (2nd tenth {first:.3}, last tenth {last:.3})");
        assert!(all <= bound, "max diff {all} Sω > {bound}");
        assert!(
            last <= first.max(bound / 2.0) * 1.5,
            "error grows: {first} → {last}"
        );
        // The start from rest may saturate (a speed step); nothing after it may.
        assert!(rows[tenth..].iter().all(|r| !r.4), "saturated");
    }

    const SAMPLES: usize = 200_000;

    #[test]
    fn fixed_vs_f64_constant_speed_works() {
        let axis = AxisConfig::PAPER_DRIVE;
        let w = 2000.0 * TAU / 60.0 + 0.123;
        let rows = run(
            &axis,
            &SslkfParams::default(),
            SAMPLES,
            |t| (w * t, w, 0.0),
            0.0,
        );
        let s = FixedPointScaling_s_omega(&axis);
        check_fixed_vs_f64(&rows, s, 4.0);
    }

    #[test]
    fn fixed_vs_f64_acceleration_ramp_works() {
        let axis = AxisConfig::PAPER_DRIVE;
        // A slow constant-acceleration ramp from −590 to +590 rad/s over SAMPLES periods.
        let n = SAMPLES;
        let (w0, a) = (-590.0, 1180.0 / (n as f64 * axis.period_s));
        let rows = run(
            &axis,
            &SslkfParams::default(),
            n,
            |t| (w0 * t + a * t * t / 2.0, w0 + a * t, a),
            0.0,
        );
        let s = FixedPointScaling_s_omega(&axis);
        check_fixed_vs_f64(&rows, s, 4.0);
    }

    #[test]
    fn fixed_vs_f64_sine_works() {
        let axis = AxisConfig::PAPER_DRIVE;
        // 3000 r/min amplitude at 20 Hz: peak acceleration 39 478 rad/s² < amax.
        let (wa, f) = (3000.0 * TAU / 60.0, 20.0);
        let om = TAU * f;
        let rows = run(
            &axis,
            &SslkfParams::default(),
            SAMPLES,
            |t| {
                (
                    wa * (1.0 - (om * t).cos()) / om,
                    wa * (om * t).sin(),
                    wa * om * (om * t).cos(),
                )
            },
            0.5,
        );
        let s = FixedPointScaling_s_omega(&axis);
        check_fixed_vs_f64(&rows, s, 4.0);
    }

    #[allow(non_snake_case)]
    fn FixedPointScaling_s_omega(axis: &AxisConfig) -> f64 {
        crate::design::FixedPointScaling::new(axis).unwrap().s_omega
    }

    #[test]
    fn constant_acceleration_speed_error_goes_to_zero_works() {
        let axis = AxisConfig::PAPER_DRIVE;
        let a = 1000.0;
        let n = (600.0 / a / axis.period_s) as usize; // 0 → 600 rad/s
        let rows = run(
            &axis,
            &SslkfParams::default(),
            n,
            |t| (a * t * t / 2.0, a * t, a),
            0.0,
        );
        let quantum = TAU / (f64::from(axis.counts_per_rev) * axis.period_s);
        let tail = &rows[rows.len() / 2..];
        let mean_fixed = tail.iter().map(|r| r.1 - r.0).sum::<f64>() / tail.len() as f64;
        let mean_f64 = tail.iter().map(|r| r.2 - r.0).sum::<f64>() / tail.len() as f64;
        eprintln!(
            "ramp mean speed error: fixed {:.5} ({:.2e} q), f64 {:.5} ({:.2e} q)",
            mean_fixed,
            mean_fixed / quantum,
            mean_f64,
            mean_f64 / quantum
        );
        assert!(mean_fixed.abs() < 0.01 * quantum);
        assert!(mean_f64.abs() < 0.01 * quantum);
    }

    #[test]
    fn low_speed_noise_far_below_m_method_works() {
        let axis = AxisConfig::PAPER_DRIVE;
        let scaling = crate::design::FixedPointScaling::new(&axis).unwrap();
        let w = 1.1 * scaling.omega_min;
        let n = SAMPLES;
        let rows = run(
            &axis,
            &SslkfParams::default(),
            n,
            |t| (w * t + 0.3, w, 0.0),
            0.0,
        );
        let cpr = f64::from(axis.counts_per_rev);
        let t = axis.period_s;
        let count = |k: usize| ((w * k as f64 * t + 0.3) * cpr / TAU).floor();
        let m_err = rms((n / 10..n).map(|k| (count(k + 1) - count(k)) * TAU / (cpr * t) - w));
        let kf_err = rms(rows[n / 10..].iter().map(|r| r.1 - r.0));
        eprintln!(
            "at 1.1 ωmin: M-method RMS {m_err:.4} rad/s, SSLKF RMS {kf_err:.4} rad/s, factor {:.1}",
            m_err / kf_err
        );
        assert!(kf_err * 5.0 < m_err);
    }

    #[test]
    fn non_power_of_two_cpr_does_not_drift_works() {
        for cpr in [10_000u32, 3600] {
            let axis = AxisConfig {
                counts_per_rev: cpr,
                ..AxisConfig::PAPER_DRIVE
            };
            let mut sut = SslkfBank::from_params(&SslkfParams::default(), &axis, 1).unwrap();
            let start: i64 = -123_456;
            sut.reset_axis(0, start as i32);
            // 10^9 counts forward in jumps of 1000 per period would take 10^6
            // steps; instead jump in large strides (the residue is exact for
            // any difference) and let the filter settle at the end.
            let mut c = start;
            let target = start + 1_000_000_000 + 3 * (1i64 << 32); // wraps the i32 counter 3 times
            let stride = 1i64 << 30;
            while c + stride < target {
                c += stride;
                sut.step(&[c as i32], &[0.0], &[], 1);
            }
            for _ in 0..5000 {
                sut.step(&[target as i32], &[0.0], &[], 1);
            }
            let est = estimate(&sut);
            assert_eq!(sut.total_count(0), Some(target));
            let want = target as f64 * TAU / f64::from(cpr);
            // The filter may rest anywhere inside the dead zone of the 16-bit
            // error, ±Sθ/2 around the measurement; the count part is exact.
            let s_theta = TAU / 65536.0;
            assert!(
                (est.position - want).abs() <= s_theta / 2.0 + 1e-9,
                "cpr {cpr}: {} vs {want}",
                est.position
            );
            // The measured angle equals the exact residue.
            let residue = target.rem_euclid(i64::from(cpr)) as u128;
            assert_eq!(
                sut.lanes().meas[0] as u32,
                ((residue << 32) / u128::from(cpr)) as u32
            );
            // At rest the 16-bit error leaves a small limit cycle (measured
            // ≈ 0.6 Sω for cpr 10 000); it stays below 2 Sω.
            let s_omega = sut.design().scaling.s_omega;
            eprintln!(
                "cpr {cpr}: at rest velocity {} rad/s = {:.2} Sω",
                est.velocity,
                f64::from(est.velocity) / s_omega
            );
            assert!(f64::from(est.velocity).abs() < 2.0 * s_omega);
        }
    }

    #[test]
    fn gap_predicts_then_updates_works() {
        let axis = AxisConfig::PAPER_DRIVE;
        let mut sut = paper_bank(1);
        let w = 300.0;
        let cpr = f64::from(axis.counts_per_rev);
        let count = |k: u64| (w * k as f64 * axis.period_s * cpr / TAU).floor() as i32;
        sut.reset_axis(0, 0);
        for k in 1..4000 {
            sut.step(&[count(k)], &[0.0], &[], 1);
        }
        // Skip 9 frames.
        sut.step(&[count(4009)], &[0.0], &[], 10);
        let est = estimate(&sut);
        assert!(
            (f64::from(est.velocity) - w).abs() < 1.0,
            "{}",
            est.velocity
        );
        // A gap beyond the cap re-initialises.
        sut.step(&[count(9000)], &[0.0], &[], MAX_GAP_PERIODS + 2);
        let est = estimate(&sut);
        assert_eq!(est.velocity, 0.0);
        assert!((est.position - f64::from(count(9000)) * TAU / cpr).abs() < 1e-9);
    }

    #[test]
    fn saturation_sets_status_works() {
        let mut sut = paper_bank(1);
        // A half-turn jump every period: far beyond ωmax.
        for k in 0..200 {
            sut.step(&[k * 4096], &[f32::INFINITY], &[], 1);
        }
        let est = estimate(&sut);
        assert_ne!(est.status & axis_status::SATURATED, 0);
        assert!(est.velocity.is_finite() && est.acceleration.is_finite());
        // NaN ă is taken as 0.
        sut.step(&[0], &[f32::NAN], &[], 1);
        assert!(estimate(&sut).acceleration.is_finite());
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 48, ..ProptestConfig::default() })]

        /// Random design, encoder and smooth profile to ±ωmax at up to amax:
        /// no panic (debug checks overflow), finite outputs, and a bounded
        /// difference to the f64 filter when nothing saturated.
        #[test]
        fn random_designs_at_limits_do_not_overflow_works(
            (axis, params, [wa, _, t_r]) in limits_case(),
            ff in 0.0f64..1.0,
        ) {
            let period = axis.period_s;
            // A design outside the representable range is refused (an error, not a
            // panic: `SslkfDesign::new` returned); it is not a case of this property.
            let design = SslkfDesign::new(&params, &axis);
            prop_assume!(design.is_ok());
            let design = design.unwrap();
            let hold = 3000usize;
            let n = ((t_r / period) as usize).min(20_000) + hold;
            let pi = core::f64::consts::PI;
            let profile = move |t: f64| {
                if t < t_r {
                    let x = pi * t / t_r;
                    (wa / 2.0 * (t - t_r / pi * x.sin()), wa / 2.0 * (1.0 - x.cos()), wa * pi / (2.0 * t_r) * x.sin())
                } else {
                    (wa / 2.0 * t_r + wa * (t - t_r), wa, 0.0)
                }
            };
            let rows = run(&axis, &params, n, profile, ff);
            let saturated = rows.iter().any(|r| r.4);
            prop_assert!(rows.iter().all(|r| r.1.is_finite() && r.3.is_finite()));
            if !saturated {
                let s = design.scaling.s_omega;
                let g2 = design.g_star[1];
                let bound = 16.0 + 8.0 * g2;
                let d = max_diff(&rows[rows.len() / 2..], s);
                prop_assert!(d <= bound, "diff {} Sω > {}", d, bound);
            }
        }
    }
}
