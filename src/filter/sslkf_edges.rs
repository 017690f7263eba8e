//! Bellini's SSLKF with edge timestamps (`sslkf:edges`, `sslkf-f64:edges`):
//! the measurement is the position of the last count edge, exact at that
//! edge's instant, instead of the count at the sample instant (±½ count).
//!
//! # Measurement
//!
//! A count `c` occupies [c·q, (c+1)·q) (q = 2π/cpr). The edge into `c` is at
//! c·q when the count rose, (c+1)·q when it fell; the filter keeps that
//! direction per axis. With the edge age τ (ns from the edge to the sample,
//! ABI v2 `edge_age_ns`), the prediction is taken back to the edge's instant,
//! θ̃(kT − τ) = θ̃ − ω̃·τ + ½·a·τ² (a = ε̂ + ă; the text writes −½·a·τ²:
//! going back in time the sign of the quadratic term is +), and the
//! innovation e = θ_edge − θ̃(kT − τ) corrects the state at kT (eq. 19).
//!
//! - **A new edge in this period** (the count moved, or the age is shorter
//!   than the previous age plus the elapsed periods): the equality above.
//! - **No new edge**: the axis is still inside its count, θ(kT) ∈ [c·q,
//!   (c+1)·q). A prediction inside is not corrected (pure prediction, eq.
//!   13); a prediction outside is corrected to the nearest boundary. This is
//!   what stops the estimate when the axis stops (the M/T method's bound).
//!   Running ahead of the motion (towards the next edge) is corrected with
//!   the gain for the time since the last edge; crossing back through the
//!   edge the axis came in by (the estimate reversed, e.g. after a stop)
//!   with the one-period gain. (With the gentle gain there the estimate rang
//!   at −2 rad/s for 80 ms after a 1000 rad/s² stop; with the one-period gain
//!   ahead of the motion the 0.1·ωmin noise rose from 2·10⁻⁵ to 0.23 rad/s.)
//!   At rest the estimate bounces between the two boundaries: a limit cycle
//!   of about ±0.07 rad/s on the paper's drive (`sslkf`'s own: ±0.04).
//! - **Age unknown** (`u32::MAX`): today's SSLKF measurement θ_meas = c·q at
//!   the sample instant, the paper's gains.
//!
//! # Gains: the same poles, placed for the time between edges
//!
//! With one edge every period or more (|ω| ≥ one count per period) the gain
//! is exactly the design's (Bellini eqs. 7–10, 20). At lower speed an edge
//! arrives every D > 1 periods; re-using the one-period gain on each edge
//! (or each period) is **unstable**: the spectral radius of the error
//! dynamics over an edge cycle exceeds 1 from about 12–15 periods between
//! edges (measured: 1.02 per period at 15, 1.05 at 20 with the paper's
//! p0 = w = 1000 rad/s, φ = 40°, T = 150 µs). So each correction uses the
//! gain that places the *same discrete-time poles raised to the power D*
//! (the same continuous poles −p0, −w·e^{±jφ} discretised at D·T), D = the
//! time between this edge and the previous one (for a correction to the
//! boundary: the time since the last edge) in whole periods, 1 ≤ D ≤
//! [`MAX_EDGE_PERIODS`]. The table of the 128 quantised gains is designed
//! once, at construction.
//!
//! The gain design does **not** account for the lower measurement noise:
//! pole placement never uses r, and the poles are the paper's, so that the
//! bandwidth and lag stay those of `sslkf`. An application that wants to
//! trade the lower noise for a smaller lag places faster poles
//! (`sslkf:edges:p0=3000,w=3000`).
//!
//! # Number format and why nothing overflows
//!
//! The state is the SSLKF's (see [`crate::filter::sslkf`]): θ̂·2^32/2π
//! wrapping i32, ω̂*·2^16 and ε̂*·2^16 saturating i32, ă in ε's format,
//! shift-only prediction (eq. 13). Differences:
//!
//! - τ is converted once per axis to periods in Q16, τ_q = round(τ·2^16/T),
//!   with τ ≤ 128·T, so 0 ≤ τ_q ≤ 2^23 (ages beyond 128 periods are clamped:
//!   |ω| is then below one count per 128 periods and the clamp moves the
//!   projection by less than a count).
//! - The projection ω̃τ − ½aτ² (θ_q32) is computed in i64 as
//!   u = ω̃ − ((a·τ_q) >> (17 + ka)), back = (u·τ_q) >> (16 + kω):
//!   |a·τ_q| < 2^31·2^23 = 2^54; |u| < 2^31 + 2^37 < 2^38; |u·τ_q| < 2^61;
//!   the result is truncated to i32, exact modulo 2^32 (θ wraps).
//! - The innovation keeps the 16 fractional bits below θ*: e_q = the
//!   wrapping 32-bit difference, i.e. e*·2^16 with |e*| < 2^15. The paper's
//!   16-bit e* would quantise the now exact measurement to Sθ (1/8 count at
//!   8192 counts/rev), which would be this filter's largest error.
//!   Corrections are (m·e_q + 2^(s−1)) >> s in i64: |m·e_q| < 2^15·2^31 =
//!   2^46, s ≤ 40; θ wraps, ω and ε saturate (flag SATURATED).
//! - Gap prediction and gain (`super::gap`), saturation flags, reset and
//!   the gap limit are the SSLKF's.
//!
//! The debug build checks every non-wrapping operation; the proptest below
//! runs random designs to ±ωmax, ±amax with random edge ages.

use super::bank::{Bank, Batch, Kernel, Output, SslkfFamily};
use super::edge_offsets::{AxisOffsets, OFFSET_BITS};
use super::fixed::{FRACTION_SCALE, lane_count_step, sat_add};
use super::gap::sat_i32;
use super::lanes::Lanes;
use super::simd::Dispatch;
use super::sslkf::{Sslkf, correct, predict};
use super::sslkf_f64::{self, SslkfF64};
use super::{AxisState, unwrap_step};
use crate::design::{DesignError, FixedGain, SslkfDesign};
use crate::estimate::axis_status;
use crate::params::{AxisConfig, SslkfParams};
use nalgebra::Complex;

/// Largest time between edges, in periods, that has its own gain; ages are clamped to it.
pub const MAX_EDGE_PERIODS: usize = 128;

/// Fractional bits of τ in periods.
const TAU_BITS: u32 = 16;

/// τ_q at its clamp ([`MAX_EDGE_PERIODS`] periods): an edge this old has no
/// exact time, and teaches its offset nothing.
const MAX_TAU_Q: i64 = (MAX_EDGE_PERIODS as i64) << TAU_BITS;

/// The gain vector g (f64) that places `poles` for period `period_s`
/// (Bellini eqs. 8 → 9 → 10 with the characteristic polynomial of any three poles).
fn gains_for_poles(poles: [Complex<f64>; 3], period_s: f64) -> [f64; 3] {
    let [z0, z1, z2] = poles;
    let c2 = -(z0 + z1 + z2).re;
    let c1 = (z0 * z1 + z0 * z2 + z1 * z2).re;
    let c0 = -(z0 * z1 * z2).re;
    crate::design::gains_of_polynomial([c2, c1, c0], period_s)
}

/// The f64 gain for an edge interval of `d` periods (index 1..=MAX): the design's poles to the power d.
/// Row 0 is unused (equal to row 1).
fn gain_table_f64(design: &SslkfDesign, base: [f64; 3]) -> Vec<[f64; 3]> {
    let poles = design.gains.poles;
    let t = design.axis.period_s;
    let mut rows = vec![base; MAX_EDGE_PERIODS + 1];
    for (d, row) in rows.iter_mut().enumerate().skip(2) {
        let p = poles.map(|z| z.powi(d as i32));
        *row = gains_for_poles(p, d as f64 * t);
    }
    rows
}

/// One quantised gain row: mantissas and shifts of g* = m·2^-s.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct GainRow {
    m: [i64; 3],
    s: [u32; 3],
    round: [i64; 3],
}

impl GainRow {
    fn new(g: [FixedGain; 3]) -> Self {
        let m = g.map(|x| i64::from(x.mantissa));
        let s = g.map(|x| x.shift);
        let round = s.map(|s| if s == 0 { 0 } else { 1i64 << (s - 1) });
        Self { m, s, round }
    }

    fn value(&self) -> [f64; 3] {
        [0, 1, 2].map(|i| self.m[i] as f64 / 2f64.powi(self.s[i] as i32))
    }
}

/// Timing of the edges: ns ↔ periods.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct EdgeClock {
    period_ns: u64,
    /// round(2^48 / T_ns).
    inv_period: u64,
}

/// What an axis's edge age says about this update.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Edge {
    /// Age unknown: the count measurement at the sample instant.
    Unknown,
    /// A new edge, `tau_q` periods (Q16) before the sample; gains for `d` periods.
    New { tau_q: i64, d: usize },
    /// No new edge; gains for `d` periods (the time since the last edge) if the prediction left the count.
    None { d: usize },
}

impl EdgeClock {
    fn new(period_s: f64) -> Self {
        let period_ns = ((period_s * 1e9).round() as u64).max(1);
        let inv_period = ((1u128 << 48) as f64 / period_ns as f64).round() as u64;
        Self {
            period_ns,
            inv_period,
        }
    }

    /// τ in periods, Q16, for `ns` clamped to MAX_EDGE_PERIODS periods: 0 ≤ τ_q ≤ 2^23.
    #[inline(always)]
    fn tau_q(&self, ns: u64) -> i64 {
        let ns = ns.min(MAX_EDGE_PERIODS as u64 * self.period_ns);
        // ns·inv < 2^7·T·2^48/T·(1 + 2^-40) < 2^56.
        (((ns * self.inv_period) >> 32) as i64).min(1 << 23)
    }

    /// `ns` in whole periods, rounded, 1..=MAX_EDGE_PERIODS.
    #[inline(always)]
    fn periods(&self, ns: u64) -> usize {
        let q = self.tau_q(ns);
        (((q + (1 << (TAU_BITS - 1))) >> TAU_BITS) as usize).clamp(1, MAX_EDGE_PERIODS)
    }

    /// Classify one axis's update and advance its edge bookkeeping: `since`
    /// (ns from the last edge to the previous sample, `u32::MAX` unknown) and
    /// `upper` (the last edge entered the count from above).
    #[inline(always)]
    fn classify(
        &self,
        age: u32,
        delta: i32,
        periods: u32,
        since: &mut u32,
        upper: &mut bool,
    ) -> Edge {
        if age == u32::MAX {
            *since = u32::MAX;
            return Edge::Unknown;
        }
        let elapsed = u64::from(periods) * self.period_ns;
        let known = *since != u32::MAX;
        let expected = u64::from(*since) + elapsed;
        let new_edge = delta != 0 || (known && u64::from(age) + self.period_ns / 2 < expected);
        let edge = if new_edge {
            *upper = match delta.signum() {
                1 => false,
                -1 => true,
                // Edges that cancel: the last one left the count the other way.
                _ => !*upper,
            };
            let interval = if known {
                expected.saturating_sub(u64::from(age))
            } else {
                self.period_ns
            };
            Edge::New {
                tau_q: self.tau_q(u64::from(age)),
                d: self.periods(interval),
            }
        } else {
            Edge::None {
                d: self.periods(u64::from(age)),
            }
        };
        *since = age;
        edge
    }
}

/// The state of both edge banks: the base filter's (`QState`, `F64State`)
/// and, per axis, the time from the last edge to the previous sample
/// (`u32::MAX` not known) and whether that edge entered the count from
/// above (`EdgeClock::classify`), and the encoder's learnt edge offsets
/// ([`super::edge_offsets`]).
#[derive(Debug, Clone)]
pub struct EdgeState<S> {
    core: S,
    since_edge_ns: Vec<u32>,
    upper: Vec<bool>,
    offsets: Vec<AxisOffsets>,
}

impl<S: Lanes> Lanes for EdgeState<S> {
    fn axes(&self) -> usize {
        self.core.axes()
    }

    fn copy_axes(&mut self, axis: usize, from: &Self, from_axis: usize, len: usize) {
        self.core.copy_axes(axis, &from.core, from_axis, len);
        let (to, from_range) = (axis..axis + len, from_axis..from_axis + len);
        self.since_edge_ns[to.clone()].copy_from_slice(&from.since_edge_ns[from_range.clone()]);
        self.upper[to.clone()].copy_from_slice(&from.upper[from_range.clone()]);
        self.offsets[to].copy_from_slice(&from.offsets[from_range]);
    }
}

impl<S> EdgeState<S> {
    fn new(core: S, axes: usize) -> Self {
        Self {
            core,
            since_edge_ns: vec![u32::MAX; axes],
            upper: vec![false; axes],
            offsets: vec![AxisOffsets::NEW; axes],
        }
    }

    /// A re-initialised axis: the last edge's time not known, its direction
    /// from the sign of the speed `velocity`, nothing learnt of its encoder.
    fn restart(&mut self, axis: usize, velocity: f64) {
        self.since_edge_ns[axis] = u32::MAX;
        self.upper[axis] = velocity < 0.0;
        self.offsets[axis] = AxisOffsets::NEW;
    }

    /// One axis's learnt edge offsets (`None` out of range).
    pub fn offsets(&self, axis: usize) -> Option<&AxisOffsets> {
        self.offsets.get(axis)
    }
}

/// What the edge filters assume of the encoder's edges (spec key `offsets`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum EdgeModel {
    /// Learn each axis's four edge offsets online (`offsets=learn`, the
    /// default; [`super::edge_offsets`]).
    #[default]
    Learn,
    /// The four edges of a line exactly a quarter line apart (`offsets=ideal`:
    /// the filter as it was before it learnt them).
    Ideal,
}

/// The two edge kernels, fixed point and f64: designed as the SSLKF is, and
/// told what to assume of the encoder's edges.
pub trait EdgeKernel: SslkfFamily {
    /// The same filter assuming `model` of the encoder's edges.
    fn with_model(self, model: EdgeModel) -> Self;
}

impl<S: 'static, K: EdgeKernel + Kernel<State = EdgeState<S>>> Bank<K> {
    /// Design the gains for `(p, axis)` and build `axes` filters assuming
    /// `model` of the encoder's edges, all at count 0.
    pub fn with_model(
        p: &SslkfParams,
        model: EdgeModel,
        axis: &AxisConfig,
        axes: usize,
    ) -> Result<Self, DesignError> {
        let kernel = K::from_design(&SslkfDesign::new(p, axis)?).with_model(model);
        Ok(Self::of(kernel, axes))
    }

    /// One axis's edge offsets as its state holds them, whether or not the
    /// model learns them (`None` out of range;
    /// [`BatchEstimator::edge_offsets`](super::BatchEstimator::edge_offsets)
    /// gives them only when it does).
    pub fn offsets(&self, axis: usize) -> Option<&AxisOffsets> {
        self.lanes().offsets(axis)
    }
}

/// The boundary of the last edge into count `c` and the way it was crossed:
/// `c` rising (+1), `c + 1` falling (−1, the count entered from above).
#[inline(always)]
fn edge_boundary(c: i32, upper: bool) -> (i32, i8) {
    if upper {
        (c.wrapping_add(1), -1)
    } else {
        (c, 1)
    }
}

/// The [`Kernel`] methods both edge kernels take from their base filter (a
/// `base` field of kind `$base`, the state's `core`): the state, the write,
/// the state's format, and reset and seed (the base's; the edge direction
/// from the sign of the speed, the last edge's time not known). Expands
/// inside the `impl Kernel`.
macro_rules! edge_base {
    ($base:ty) => {
        type State = EdgeState<<$base as Kernel>::State>;
        const ACCEL: bool = true;

        fn new_state(&self, axes: usize) -> Self::State {
            EdgeState::new(self.base.new_state(axes), axes)
        }

        fn state(&self, q: &Self::State, axis: usize) -> AxisState {
            self.base.state(&q.core, axis)
        }

        fn seed(&self, q: &mut Self::State, axis: usize, state: &AxisState) {
            self.base.seed(&mut q.core, axis, state);
            q.restart(axis, state.velocity);
        }

        fn reset(&self, q: &mut Self::State, axis: usize, count: i32) {
            self.base.reset(&mut q.core, axis, count);
            q.restart(axis, 0.0);
        }

        fn write(&self, q: &Self::State, dispatch: Dispatch, out: Output<'_>) {
            self.base.write(&q.core, dispatch, out);
        }

        fn same_format(&self, old: &Self) -> bool {
            self.base.same_format(&old.base) && self.model == old.model
        }
        fn edge_offsets(&self, q: &Self::State, axis: usize) -> Option<AxisOffsets> {
            (self.model == EdgeModel::Learn).then(|| q.offsets[axis])
        }
    };
}

/// The coefficients of the fixed-point SSLKF with edge timestamps.
#[derive(Debug, Clone)]
pub struct SslkfEdges {
    /// The SSLKF's; its θ_meas is the angle of the current count (c·q).
    base: Sslkf,
    gains: Vec<GainRow>,
    clock: EdgeClock,
    model: EdgeModel,
    /// Offsets (Q24 counts) → θ_q32: θ = (o·m) >> 28, m = round(2^36/cpr).
    offset_to_theta: i64,
}

/// The fixed-point SSLKF with edge timestamps for a bank of identical axes.
pub type SslkfEdgesBank = Bank<SslkfEdges>;

impl SslkfEdges {
    /// The coefficients of a design: the gain table for
    /// 1..=[`MAX_EDGE_PERIODS`] periods between edges. A row whose gain is
    /// not representable repeats the row before it.
    pub fn new(design: &SslkfDesign) -> Self {
        let table = gain_table_f64(design, design.gains.g);
        let mut gains = vec![GainRow::new(design.g_fixed); MAX_EDGE_PERIODS + 1];
        for d in 2..=MAX_EDGE_PERIODS {
            let gs = design.scaling.g_star(table[d]);
            let row = (|| {
                Ok::<_, DesignError>([
                    FixedGain::quantise(gs[0], 1)?,
                    FixedGain::quantise(gs[1], 2)?,
                    FixedGain::quantise(gs[2], 3)?,
                ])
            })();
            gains[d] = match row {
                Ok(g) => GainRow::new(g),
                Err(_) => gains[d - 1],
            };
        }
        let cpr = design.axis.counts_per_rev.max(1);
        Self {
            base: Sslkf::new(design),
            gains,
            clock: EdgeClock::new(design.axis.period_s),
            model: EdgeModel::Learn,
            offset_to_theta: ((1u64 << 36) as f64 / f64::from(cpr)).round() as i64,
        }
    }

    /// A learnt offset (Q24 counts, |o| ≤ 2^26) in θ_q32: |o·m| ≤ 2^26·2^36 = 2^62.
    #[inline(always)]
    fn theta_of(&self, offset: i32) -> i32 {
        ((i64::from(offset) * self.offset_to_theta) >> (36 - (32 - OFFSET_BITS))) as i32
    }
}

impl EdgeKernel for SslkfEdges {
    fn with_model(self, model: EdgeModel) -> Self {
        Self { model, ..self }
    }
}

impl SslkfFamily for SslkfEdges {
    fn from_design(design: &SslkfDesign) -> Self {
        Self::new(design)
    }

    fn design(&self) -> &SslkfDesign {
        &self.base.design
    }
}

impl Bank<SslkfEdges> {
    /// Build `axes` filters of a design (all at count 0) ([`SslkfEdges::new`]).
    pub fn new(design: &SslkfDesign, axes: usize) -> Result<Self, DesignError> {
        Ok(Self::of(SslkfEdges::new(design), axes))
    }

    /// The f64 gain that the quantised row for `d` periods between edges implements (1 ≤ d ≤ 128).
    pub fn gain_for_periods(&self, d: usize) -> [f64; 3] {
        let row = self.coefficients().gains[d.clamp(1, MAX_EDGE_PERIODS)].value();
        self.design().scaling.g_from_star(row)
    }
}

impl Kernel for SslkfEdges {
    edge_base!(Sslkf);

    /// The frame's axes: the edge measurement, eq. 13 and eq. 19 with the
    /// gain for the time between edges.
    fn run(&self, st: &mut Self::State, _dispatch: Dispatch, f: Batch<'_>) {
        let (n, r) = (f.counts.len(), f.start..f.start + f.counts.len());
        let (periods, gap) = (f.periods, f.periods - 1);
        let base = &self.base;
        let q = &mut st.core;
        let scale = base.accel_to_q16;
        for (a, &x) in q.accel[r.clone()].iter_mut().zip(f.expected_accel) {
            // `as` saturates and maps NaN to 0.
            *a = (x * scale) as i32;
        }
        let k = base.shifts;
        // After lost frames: eq. 13 over every period since the last frame
        // and the gap gain, as `sslkf`'s.
        let after_gap = base.gap_step(periods);
        let omega_shift = 16 + k.k1_shift;
        let accel_shift = 1 + TAU_BITS + k.k3_shift;
        // Every per-axis array cut to the frame's axes: the loop indexes them
        // without bounds checks.
        let (last, wraps) = (&mut q.last[r.clone()], &mut q.wraps[r.clone()]);
        let (residue, meas) = (&mut q.residue[r.clone()], &mut q.meas[r.clone()]);
        let (eps, accel) = (&mut q.eps[r.clone()], &mut q.accel[r.clone()]);
        let (theta, omega) = (&mut q.theta[r.clone()], &mut q.omega[r.clone()]);
        let status = &mut q.status[r.clone()];
        // The loop's constants in locals, not re-read through `self`.
        let (clock, measure, gains) = (self.clock, base.measure, &self.gains[..]);
        let since_edge_ns = &mut st.since_edge_ns[r.clone()];
        let upper = &mut st.upper[r.clone()];
        let offsets = &mut st.offsets[r];
        let learn = self.model == EdgeModel::Learn;
        let counts = &f.counts[..n];
        for (i, &c) in counts.iter().enumerate() {
            // Measurement: the count's interval [lo, hi).
            let delta = lane_count_step(&mut last[i], &mut wraps[i], c);
            residue[i] = measure.advance(residue[i], delta);
            let (lo, hi) = measure.angles(c, residue[i]);
            let prior = [theta[i], omega[i], eps[i], accel[i], meas[i]];
            meas[i] = lo;

            // Eq. 13 (over every period since the last frame after lost ones).
            let (theta_pred, omega_pred, a, s01) = if gap == 0 {
                predict::<false>(&k, theta[i], omega[i], eps[i], accel[i])
            } else {
                let (t, w, s) = after_gap.predict(prior);
                (t, w, sat_add(eps[i], accel[i]).0, s)
            };

            let age = f.edge_age(i);
            let edge = clock.classify(age, delta, periods, &mut since_edge_ns[i], &mut upper[i]);
            let off = &mut offsets[i];
            off.elapse(periods);
            // e*·2^16 (wrapping difference) and the gain row.
            let (e, d) = match edge {
                Edge::Unknown => (lo.wrapping_sub(theta_pred), 1),
                Edge::New { tau_q, d } => {
                    let (b, dir) = edge_boundary(c, upper[i]);
                    if learn && tau_q < MAX_TAU_Q {
                        off.edge(b, dir, tau_q);
                    }
                    let u = i64::from(omega_pred) - ((i64::from(a) * tau_q) >> accel_shift);
                    let back = ((u * tau_q) >> omega_shift) as i32;
                    let edge = if upper[i] { hi } else { lo };
                    let edge = edge.wrapping_add(self.theta_of(off.offset(b)));
                    (edge.wrapping_sub(theta_pred.wrapping_sub(back)), d)
                }
                Edge::None { d } => {
                    // The count's interval on this encoder: its edges' places.
                    let lo = lo.wrapping_add(self.theta_of(off.offset(c)));
                    let hi = hi.wrapping_add(self.theta_of(off.offset(c.wrapping_add(1))));
                    let below = theta_pred.wrapping_sub(lo);
                    let width = hi.wrapping_sub(lo) as u32;
                    // Ahead of the motion (towards the next edge): the gain for the
                    // time since the last edge. Back through the edge the axis came
                    // in by (the estimate reversed, e.g. after a stop): one period's.
                    let upper = upper[i];
                    if below < 0 {
                        (below.wrapping_neg(), if upper { d } else { 1 })
                    } else if below as u32 > width {
                        (
                            (width as i32).wrapping_sub(below),
                            if upper { 1 } else { d },
                        )
                    } else {
                        (0, d)
                    }
                }
            };
            if gap > 0 {
                // Unwrapped by the measured count change (`sslkf::GapStep`).
                let (t, w, x, s2) = after_gap.correct(prior, delta, e, (theta_pred, omega_pred));
                theta[i] = t;
                omega[i] = w;
                eps[i] = x;
                status[i] = (s01 | s2) as u32 & axis_status::SATURATED;
                continue;
            }
            // Eq. 19 with the 32-bit error: round(m·e·2^-s).
            let g = &gains[d];
            let e = i64::from(e);
            let corr = |j: usize| (g.m[j] * e + g.round[j]) >> g.s[j];
            let d_theta = corr(0) as i32;
            let (d_omega, s2) = sat_i32(corr(1));
            let (d_eps, s3) = sat_i32(corr(2));
            let s45;
            (theta[i], omega[i], eps[i], s45) =
                correct(theta_pred, omega_pred, eps[i], [d_theta, d_omega, d_eps]);
            let sat = (s01 | s2 | s3 | s45) as u32;
            status[i] = sat & axis_status::SATURATED;
        }
    }
}

/// The coefficients of the same filter in f64 (the reference for the
/// fixed-point bank): θ̂ in rad (unwrapped), ω̂, ε̂; the same edge
/// bookkeeping (shared code), the same gain schedule in f64.
#[derive(Debug, Clone)]
pub struct SslkfEdgesF64 {
    base: SslkfF64,
    gains: Vec<[f64; 3]>,
    clock: EdgeClock,
    model: EdgeModel,
}

/// The f64 SSLKF with edge timestamps for a bank of identical axes.
pub type SslkfEdgesF64Bank = Bank<SslkfEdgesF64>;

impl SslkfEdgesF64 {
    /// The coefficients of `design` with the gain table `gains` (rows
    /// 0..=[`MAX_EDGE_PERIODS`]).
    fn with_gain_table(design: &SslkfDesign, gains: Vec<[f64; 3]>) -> Self {
        Self {
            base: SslkfF64::new(design, gains[1]),
            gains,
            clock: EdgeClock::new(design.axis.period_s),
            model: EdgeModel::Learn,
        }
    }
}

impl EdgeKernel for SslkfEdgesF64 {
    fn with_model(self, model: EdgeModel) -> Self {
        Self { model, ..self }
    }
}

/// The exact f64 gains of the design.
impl SslkfFamily for SslkfEdgesF64 {
    fn from_design(design: &SslkfDesign) -> Self {
        Self::with_gain_table(design, gain_table_f64(design, design.gains.g))
    }

    fn design(&self) -> &SslkfDesign {
        &self.base.design
    }
}

impl Bank<SslkfEdgesF64> {
    /// The f64 filter with the gains the fixed-point bank's quantised table
    /// implements (isolates the fixed-point arithmetic error).
    pub fn matching(fixed: &SslkfEdgesBank, axes: usize) -> Self {
        let gains = (0..=MAX_EDGE_PERIODS)
            .map(|d| fixed.gain_for_periods(d))
            .collect();
        let kernel = SslkfEdgesF64::with_gain_table(fixed.design(), gains);
        Self::of(kernel.with_model(fixed.coefficients().model), axes)
    }
}

impl Kernel for SslkfEdgesF64 {
    edge_base!(SslkfF64);

    /// The frame's axes, as the fixed-point one's.
    fn run(&self, st: &mut Self::State, _dispatch: Dispatch, f: Batch<'_>) {
        let (periods, gap) = (f.periods, f.periods - 1);
        let t = self.base.units.period_s;
        let q = self.base.units.rad_per_count;
        let g_gap = self.base.gap.gain(periods);
        let learn = self.model == EdgeModel::Learn;
        let core = &mut st.core;
        for (j, (&c, &x)) in f.counts.iter().zip(f.expected_accel).enumerate() {
            let i = f.start + j;
            let a_in = f64::from(x);
            let a_in = if a_in.is_finite() { a_in } else { 0.0 };
            core.accel[i] = a_in;
            let delta = unwrap_step(&mut core.total[i], c);
            let lo = core.total[i] as f64 * q;
            let hi = lo + q;
            let (th, w, e0) = (core.theta[i], core.omega[i], core.eps[i]);
            let a = e0 + a_in;
            // Eq. 13 (over every period since the last frame after lost ones).
            let (th_p, w_p) = sslkf_f64::predict(th, w, a, t * f64::from(periods));
            let age = f.edge_age(j);
            let edge = (self.clock).classify(
                age,
                delta,
                periods,
                &mut st.since_edge_ns[i],
                &mut st.upper[i],
            );
            let off = &mut st.offsets[i];
            off.elapse(periods);
            // A learnt offset (Q24 counts) in rad.
            let rad = |o: i32| f64::from(o) * (q / f64::from(1u32 << OFFSET_BITS));
            // The count total's boundaries, wrapped as the wire's counts are.
            let c32 = core.total[i] as i32;
            let (err, d) = match edge {
                Edge::Unknown => (lo - th_p, 1),
                Edge::New { tau_q, d } => {
                    let (b, dir) = edge_boundary(c32, st.upper[i]);
                    if learn && tau_q < MAX_TAU_Q {
                        off.edge(b, dir, tau_q);
                    }
                    let tau = tau_q as f64 / FRACTION_SCALE * t;
                    let at_edge = th_p - w_p * tau + 0.5 * a * tau * tau;
                    let edge = if st.upper[i] { hi } else { lo } + rad(off.offset(b));
                    (edge - at_edge, d)
                }
                Edge::None { d } => {
                    let lo = lo + rad(off.offset(c32));
                    let hi = hi + rad(off.offset(c32.wrapping_add(1)));
                    let upper = st.upper[i];
                    if th_p < lo {
                        (lo - th_p, if upper { d } else { 1 })
                    } else if th_p > hi {
                        (hi - th_p, if upper { 1 } else { d })
                    } else {
                        (0.0, d)
                    }
                }
            };
            let g = if gap == 0 { self.gains[d] } else { g_gap };
            (core.theta[i], core.omega[i], core.eps[i]) =
                sslkf_f64::correct((th_p, w_p), e0, g, err);
        }
    }
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)]
mod tests {
    use super::*;
    use crate::design::{Gains, SslkfDesign};
    use crate::encoder::{EdgeTracker, Profile, Simulation};
    use crate::filter::AxisEstimate;
    use crate::filter::BatchEstimator;
    use crate::filter::bank::testing::limits_case;
    use crate::filter::fixed::TWO_POW_32;
    use crate::filter::sslkf::MAX_GAP_PERIODS;
    use crate::filter::sslkf::SslkfBank;
    use crate::params::{AxisConfig, SslkfParams};
    use core::f64::consts::TAU;
    use proptest::prelude::*;

    const AXIS: AxisConfig = AxisConfig::PAPER_DRIVE;

    fn estimate<B: BatchEstimator + ?Sized>(b: &B) -> AxisEstimate {
        let mut out = [AxisEstimate::default()];
        b.write(&mut out, &[]);
        out[0]
    }

    /// One count per period, rad/s.
    fn count_rate(axis: &AxisConfig) -> f64 {
        TAU / f64::from(axis.counts_per_rev) / axis.period_s
    }

    /// Runs filters on a profile with edge ages at `clock_mhz`; per sample
    /// (true ω, ω̂ of each filter, any SATURATED).
    fn run(
        axis: &AxisConfig,
        profile: Profile,
        n: u64,
        clock_mhz: f64,
        banks: &mut [&mut dyn BatchEstimator],
    ) -> Vec<(f64, Vec<f64>, bool)> {
        let sim = Simulation {
            profile,
            counts_per_rev: axis.counts_per_rev,
            period_s: axis.period_s,
        };
        let mut edges = EdgeTracker::new(sim, clock_mhz);
        let c0 = edges.next(0).0.count as i32;
        for b in banks.iter_mut() {
            b.reset_axis(0, c0);
        }
        let mut rows = Vec::with_capacity(n as usize);
        for k in 1..=n {
            let (s, age) = edges.next(k);
            let mut w = Vec::with_capacity(banks.len());
            let mut sat = false;
            for b in banks.iter_mut() {
                b.step(&[s.count as i32], &[0.0], &[age], 1);
                let e = estimate(&**b);
                assert!(e.velocity.is_finite() && e.position.is_finite());
                sat |= e.status & axis_status::SATURATED != 0;
                w.push(f64::from(e.velocity));
            }
            rows.push((s.truth.omega, w, sat));
        }
        rows
    }

    fn rms(x: impl Iterator<Item = f64>) -> f64 {
        let (s, n) = x.fold((0.0, 0usize), |(s, n), v| (s + v * v, n + 1));
        (s / n.max(1) as f64).sqrt()
    }

    fn paper() -> (SslkfEdgesBank, SslkfEdgesF64Bank) {
        let fixed = SslkfEdgesBank::from_params(&SslkfParams::default(), &AXIS, 1).unwrap();
        let float = SslkfEdgesF64Bank::matching(&fixed, 1);
        (fixed, float)
    }

    #[test]
    fn gain_rows_place_the_poles_to_the_power_d_works() {
        let (sut, _) = paper();
        let design = *sut.design();
        // Row 1 is the design's own quantised gain.
        assert_eq!(sut.coefficients().gains[1], GainRow::new(design.g_fixed));
        for d in [2usize, 5, 10, 40, 128] {
            let t = d as f64 * AXIS.period_s;
            let g = gain_table_f64(&design, design.gains.g)[d];
            // A_D(I − g cᵀ) analysed by the design module from g alone: its
            // characteristic polynomial (eq. 7) is that of the poles^D, and (where
            // the eigenvalues are well conditioned, not near a triple root at 0)
            // its eigenvalues are the poles^D.
            let analysed = Gains::from_g(t, g).unwrap();
            let [z0, z1, z2] = design.gains.poles.map(|z| z.powi(d as i32));
            let want = [
                -(z0 * z1 * z2).re,
                (z0 * z1 + z0 * z2 + z1 * z2).re,
                -(z0 + z1 + z2).re,
            ];
            for i in 0..3 {
                assert!((analysed.c[i] - want[i]).abs() < 1e-9, "d {d}: c{i}");
            }
            if d <= 40 {
                for want in [z0, z1, z2] {
                    let best = analysed
                        .poles
                        .iter()
                        .map(|p| (p - want).norm())
                        .fold(f64::MAX, f64::min);
                    assert!(best < 1e-6, "d {d}: pole {want} not placed");
                }
            }
            // The quantised row is within 2^-14 of it (15-bit mantissas).
            let q = sut.gain_for_periods(d);
            for i in 0..3 {
                assert!(
                    (q[i] - g[i]).abs() <= g[i].abs() * 2f64.powi(-13),
                    "d {d} g{i}"
                );
            }
        }
    }

    #[test]
    fn project_matches_f64_works() {
        // The i64 projection against ω̃τ − ½aτ² in f64, at the format limits.
        let (sut, _) = paper();
        let k = sut.coefficients().base.shifts;
        let omega_shift = 16 + k.k1_shift;
        let accel_shift = 1 + TAU_BITS + k.k3_shift;
        for &(w, a, tau_q) in &[
            (i32::MAX, i32::MIN, 1i64 << 23),
            (i32::MIN, i32::MAX, 1 << 23),
            (123_456_789, -98_765_432, 655_360),
            (-5, 7, 1),
        ] {
            let u = i64::from(w) - ((i64::from(a) * tau_q) >> accel_shift);
            let back = ((u * tau_q) >> omega_shift) as i32;
            let tau = tau_q as f64 / 65536.0;
            let want = f64::from(w) * tau / 2f64.powi(k.k1_shift as i32)
                - f64::from(a) * tau * tau / 2f64.powi(k.k2_shift as i32);
            let want = want.rem_euclid(TWO_POW_32);
            let got = f64::from(back as u32);
            let diff = (got - want).abs().min(TWO_POW_32 - (got - want).abs());
            assert!(diff <= 2.0 + tau, "{w} {a} {tau_q}: {got} vs {want}");
        }
    }

    /// (fixed − f64) speed in Sω over the rows after the first tenth: (RMS, first-tenth max, last-tenth max).
    fn fixed_vs_f64(rows: &[(f64, Vec<f64>, bool)], s_omega: f64) -> (f64, f64, f64) {
        let tenth = rows.len() / 10;
        let d = |r: &(f64, Vec<f64>, bool)| (r.1[0] - r.1[1]).abs() / s_omega;
        let max = |s: &[(f64, Vec<f64>, bool)]| s.iter().map(d).fold(0.0, f64::max);
        (
            rms(rows[tenth..].iter().map(d)),
            max(&rows[tenth..2 * tenth]),
            max(&rows[rows.len() - tenth..]),
        )
    }

    #[test]
    fn fixed_vs_f64_every_profile_works() {
        let w1 = count_rate(&AXIS);
        let s_omega = paper().0.design().scaling.s_omega;
        let profiles = [
            (Profile::Constant { omega: 1.1 * w1 }, 40_000),
            (Profile::Constant { omega: 0.5 * w1 }, 40_000),
            (Profile::Constant { omega: -0.1 * w1 }, 40_000),
            (Profile::Constant { omega: 300.0 }, 40_000),
            (Profile::Ramp { accel: 1000.0 }, 4000),
            (
                Profile::Sine {
                    omega_amp: 20.0,
                    freq_hz: 2.0,
                },
                40_000,
            ),
            (
                Profile::Trapezoid {
                    accel: 1000.0,
                    omega: 50.0,
                    hold_s: 1.0,
                },
                20_000,
            ),
        ];
        for (p, n) in profiles {
            let (mut fixed, mut float) = paper();
            let rows = run(&AXIS, p, n, 10.0, &mut [&mut fixed, &mut float]);
            let (r, first, last) = fixed_vs_f64(&rows, s_omega);
            eprintln!("{p:?}: fixed vs f64 RMS {r:.3} Sω, max {first:.3} → {last:.3}");
            assert!(r <= 2.0, "{p:?}: RMS {r} Sω");
            assert!(
                last <= first.max(1.0) * 1.5,
                "{p:?}: drift {first} → {last}"
            );
            assert!(
                rows[n as usize / 10..].iter().all(|r| !r.2),
                "{p:?} saturated"
            );
        }
    }

    #[test]
    fn low_speed_noise_far_below_sslkf_works() {
        let w1 = count_rate(&AXIS);
        for (f, factor) in [(1.1, 10.0), (0.5, 3.0), (0.1, 3.0)] {
            let mut edges = SslkfEdgesBank::from_params(&SslkfParams::default(), &AXIS, 1).unwrap();
            let mut plain = SslkfBank::from_params(&SslkfParams::default(), &AXIS, 1).unwrap();
            let p = Profile::Constant { omega: f * w1 };
            let n = 40_000;
            let rows = run(&AXIS, p, n, 10.0, &mut [&mut edges, &mut plain]);
            let tail = &rows[n as usize / 10..];
            let e = rms(tail.iter().map(|r| r.1[0] - r.0));
            let s = rms(tail.iter().map(|r| r.1[1] - r.0));
            let max = tail
                .iter()
                .map(|r| (r.1[0] - r.0).abs())
                .fold(0.0, f64::max);
            eprintln!(
                "{f} counts/period: sslkf:edges RMS {e:.5} (max {max:.5}), sslkf {s:.5} rad/s: {:.0}×",
                s / e
            );
            assert!(e * factor < s, "{f}: {e} vs {s}");
        }
    }

    #[test]
    fn unknown_age_is_the_count_measurement_works() {
        // u32::MAX everywhere: the SSLKF on counts (32-bit error), i.e. the f64 SSLKF with the same gains.
        let (mut fixed, _) = paper();
        let design = *fixed.design();
        let mut float =
            crate::filter::sslkf_f64::SslkfF64Bank::with_gains(&design, design.gains_fixed.g, 1);
        let rows = run(
            &AXIS,
            Profile::Constant { omega: 123.4 },
            20_000,
            0.0,
            &mut [&mut fixed, &mut float],
        );
        let (r, _, last) = fixed_vs_f64(&rows, design.scaling.s_omega);
        assert!(r <= 2.0 && last <= 4.0, "RMS {r}, last {last}");
    }

    #[test]
    fn stops_when_the_axis_stops_works() {
        // Trapezoid to 20 rad/s and back to rest: after the stop no edge
        // comes, and the boundary correction brings the speed to zero.
        let (mut fixed, mut float) = paper();
        let p = Profile::Trapezoid {
            accel: 1000.0,
            omega: 20.0,
            hold_s: 0.02,
        };
        let rows = run(&AXIS, p, 4000, 10.0, &mut [&mut fixed, &mut float]);
        // Rest from 0.06 s = sample 400. Inside the count the estimate then
        // bounces between the two boundaries (gentle gain towards the next
        // edge, one-period gain back through the entry edge): a limit cycle,
        // measured ±0.07 rad/s here (sslkf's own at rest: ±0.04 rad/s).
        let rest = &rows[2000..];
        for r in rest {
            assert_eq!(r.0, 0.0);
            assert!(r.1[0].abs() < 0.15 && r.1[1].abs() < 0.15, "{:?}", r.1);
        }
        let e = rms(rest.iter().map(|r| r.1[0]));
        eprintln!("at rest: RMS {e:.4} rad/s");
        assert!(e < 0.1, "{e}");
    }

    #[test]
    fn negative_speed_uses_the_upper_edge_works() {
        let w = -1.1 * count_rate(&AXIS);
        let (mut fixed, _) = paper();
        let rows = run(
            &AXIS,
            Profile::Constant { omega: w },
            20_000,
            10.0,
            &mut [&mut fixed],
        );
        let tail = &rows[2000..];
        let mean = tail.iter().map(|r| r.1[0] - r.0).sum::<f64>() / tail.len() as f64;
        let e = rms(tail.iter().map(|r| r.1[0] - r.0));
        assert!(mean.abs() < 0.01 && e < 0.02, "mean {mean}, rms {e}");
    }

    #[test]
    fn non_power_of_two_cpr_works() {
        let axis = AxisConfig {
            counts_per_rev: 10_000,
            ..AXIS
        };
        let mut fixed = SslkfEdgesBank::from_params(&SslkfParams::default(), &axis, 1).unwrap();
        let mut float = SslkfEdgesF64Bank::matching(&fixed, 1);
        let w = 0.3 * count_rate(&axis);
        let rows = run(
            &axis,
            Profile::Constant { omega: w },
            20_000,
            10.0,
            &mut [&mut fixed, &mut float],
        );
        let (r, _, _) = fixed_vs_f64(&rows, fixed.design().scaling.s_omega);
        let tail = &rows[2000..];
        let e = rms(tail.iter().map(|r| r.1[0] - r.0));
        assert!(r <= 2.0 && e < 0.02, "fixed vs f64 {r} Sω, error {e}");
    }

    /// Issue 39's drive (T = 1 ms, 8192 counts/rev) at `omega` rad/s on an
    /// encoder with phase 10°, duty 6°, through both banks (`model`), `n`
    /// periods: the fixed and f64 banks, and the encoder's own offsets (from
    /// its model, about their mean).
    fn real_encoder(
        omega: f64,
        model: EdgeModel,
        n: u64,
    ) -> (SslkfEdgesBank, SslkfEdgesF64Bank, [f64; 4]) {
        use crate::encoder::EncoderErrors;
        let axis = AxisConfig {
            counts_per_rev: 8192,
            period_s: 1e-3,
            ..AXIS
        };
        let sim = Simulation {
            profile: Profile::Constant { omega },
            counts_per_rev: 8192,
            period_s: 1e-3,
        };
        let errors = EncoderErrors {
            phase_deg: 10.0,
            duty_deg: 6.0,
            ..EncoderErrors::IDEAL
        };
        let truth = [0, 1, 2, 3].map(|b| errors.edge_offset(b, 8192));
        let mut edges = EdgeTracker::with_errors(sim, 10.0, errors, 7).unwrap();
        let p = SslkfParams::default();
        let mut fixed = SslkfEdgesBank::with_model(&p, model, &axis, 1).unwrap();
        let mut float = SslkfEdgesF64Bank::with_model(&p, model, &axis, 1).unwrap();
        let c0 = edges.next(0).0.count as i32;
        fixed.reset_axis(0, c0);
        float.reset_axis(0, c0);
        for k in 1..=n {
            let (s, age) = edges.next(k);
            fixed.step(&[s.count as i32], &[0.0], &[age], 1);
            float.step(&[s.count as i32], &[0.0], &[age], 1);
        }
        (fixed, float, truth)
    }

    #[test]
    fn both_banks_learn_the_encoders_offsets_works() {
        for omega in [0.5, 3.0, 30.0] {
            let (fixed, float, truth) = real_encoder(omega, EdgeModel::Learn, 3000);
            for (name, got) in [
                ("fixed", fixed.offsets(0).unwrap()),
                ("f64", float.offsets(0).unwrap()),
            ] {
                let c = got.counts();
                let err = (0..4).map(|i| (c[i] - truth[i]).abs()).fold(0.0, f64::max);
                assert!(err < 2e-3, "{omega} rad/s {name}: {c:?} vs {truth:?}");
                assert!(got.learnt() > 100, "{omega} {name}: {}", got.learnt());
            }
            // The speed is the true one to the ideal encoder's noise.
            let w = f64::from(estimate(&fixed).velocity);
            assert!((w - omega).abs() < 2e-3, "{omega}: ω̂ {w}");
        }
    }

    #[test]
    fn ideal_model_reset_and_a_new_model_forget_the_offsets_works() {
        let (mut fixed, _, truth) = real_encoder(3.0, EdgeModel::Learn, 2000);
        assert!((fixed.offsets(0).unwrap().counts()[0] - truth[0]).abs() < 2e-3);
        // Seeding the axis (a retune to another kind or model) and a reset start afresh.
        let state = fixed.state(0).unwrap();
        fixed.seed_state(0, &state);
        assert_eq!(fixed.offsets(0).unwrap().counts(), [0.0; 4]);
        let (mut fixed, _, _) = real_encoder(3.0, EdgeModel::Learn, 2000);
        fixed.reset_axis(0, 0);
        assert_eq!(fixed.offsets(0).unwrap().counts(), [0.0; 4]);
        assert_eq!(fixed.offsets(0).unwrap().learnt(), 0);
        // The ideal model never learns.
        let (fixed, float, _) = real_encoder(3.0, EdgeModel::Ideal, 2000);
        assert_eq!(fixed.offsets(0).unwrap().learnt(), 0);
        assert_eq!(float.offsets(0).unwrap().learnt(), 0);
        // A retune between the models is not the same format: the axis is seeded.
        let learn = SslkfEdges::new(fixed.design());
        assert!(!learn.same_format(&learn.clone().with_model(EdgeModel::Ideal)));
        assert!(learn.same_format(&learn.clone()));
    }

    #[test]
    fn short_slices_and_gaps_do_not_panic_works() {
        let mut sut = SslkfEdgesBank::from_params(&SslkfParams::default(), &AXIS, 4).unwrap();
        sut.step(&[1, 2], &[], &[5], 1);
        sut.step(&[], &[1.0; 9], &[0; 9], 0);
        sut.step(&[3, 4, 5, 6], &[0.0; 4], &[u32::MAX - 1, 0, 7, u32::MAX], 9);
        sut.step(&[3, 4, 5, 6], &[0.0; 4], &[0; 4], MAX_GAP_PERIODS + 5);
        let mut out = [AxisEstimate::default(); 4];
        sut.write(&mut out, &[]);
        assert!(out.iter().all(|e| e.velocity == 0.0));
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 40, ..ProptestConfig::default() })]

        /// Random design, encoder, capture clock and smooth profile to ±ωmax at
        /// up to amax, plus random edge ages on some frames: no panic (the debug
        /// build checks every non-wrapping operation), finite outputs, and a
        /// bounded difference to the f64 filter on the true ages when nothing saturated.
        #[test]
        fn random_designs_at_limits_do_not_overflow_works(
            (axis, params, [wa, amax, t_r]) in limits_case(),
            clock_mhz in prop_oneof![Just(0.0), 0.5f64..200.0],
            garbage in proptest::collection::vec(any::<u32>(), 64),
        ) {
            let period = axis.period_s;
            let Ok(design) = SslkfDesign::new(&params, &axis) else {
                return Ok(());
            };
            let mut fixed = SslkfEdgesBank::new(&design, 1).unwrap();
            let mut float = SslkfEdgesF64Bank::matching(&fixed, 1);
            let n = ((t_r / period) as u64).min(10_000) + 2000;
            let profile = Profile::Trapezoid { accel: amax, omega: wa, hold_s: 1e3 };
            let rows = run(&axis, profile, n, clock_mhz, &mut [&mut fixed, &mut float]);
            if !rows.iter().any(|r| r.2) {
                let s = design.scaling.s_omega;
                let d = rows[rows.len() / 2..].iter().map(|r| (r.1[0] - r.1[1]).abs() / s).fold(0.0, f64::max);
                let bound = 16.0 + 8.0 * design.g_star[1];
                prop_assert!(d <= bound, "diff {} Sω > {}", d, bound);
            }
            // Arbitrary ages and counts: still no panic, finite.
            for (j, g) in garbage.chunks(2).enumerate() {
                fixed.step(&[g[0] as i32], &[f32::from_bits(g[1])], &[g[1]], 1 + (j as u32 % 3));
                let e = estimate(&fixed);
                prop_assert!(e.velocity.is_finite() && e.position.is_finite());
            }
        }
    }
}
