//! A real encoder's edge offsets, learnt online from the edges themselves
//! (`sslkf:edges`, `sslkf-f64:edges`; issue 39).
//!
//! # The error
//!
//! A line of an incremental encoder has four edges (A↑, B↑, A↓, B↓). An ideal
//! encoder places them exactly a quarter line apart; a real one moves B's
//! edges by its A/B phase error and the falling edges by its duty-cycle error
//! (±10–45 electrical degrees in datasheets, a few degrees on good optical
//! encoders). So the edge into count boundary b is not at b counts but at
//! b + δ\[b mod 4\], with |δ| up to a sixth of a count at 10° / 6°. The edge
//! measurement of `sslkf:edges` ("the last edge is at boundary b, at its
//! instant") is then wrong by δ, and at low speed one edge decides the
//! estimate: the gain of edges falls from thousands to 3–23×.
//!
//! # What is measured: the chord between edges of one kind
//!
//! Two edges of the same kind r (b ≡ b′ mod 4) carry the same offset, so the
//! straight line through them, (t′, b′ + δr) → (t, b + δr), is free of it. At
//! the instant t_s of an edge of another kind s between them, the motion was
//! at that chord plus its curvature, and the encoder said b_s + δs:
//!
//! ```text
//! δs − δr = b′ + (b − b′)·(t_s − t′)/(t − t′) − ½·a·(t_s − t′)·(t − t_s) − b_s
//! ```
//!
//! with a the acceleration (counts/period²), itself from the edges: the
//! slope of a chord between edges of one kind is the speed at its midpoint
//! (exactly, for constant acceleration), so two successive chords of kind r
//! give a. The difference is measured from edge times and counts alone:
//! nothing of the filter's estimate enters, so the learning does not close a
//! loop through the filter it corrects. (Three designs that did were tried
//! first: per-kind means of the filter's innovations lost the offsets to the
//! filter near 4 counts per period, where the kinds alias into a slow
//! pattern the filter follows; differences of innovations went unstable near
//! 7.3 counts per period; and the chords above with the filter's own
//! acceleration for the curvature were biased by 0.01 count near 4 counts
//! per period, where that acceleration carries the offsets' pattern.)
//!
//! A difference is used only when all three edges went the same way, the
//! chord is at most [`MAX_CHORD_PERIODS`] long and spans at most
//! [`MAX_CHORD_COUNTS`], the chord before it of the same kind is known (the
//! acceleration: none after a start or a reversal), the curvature correction
//! is at most [`MAX_CURVATURE`], and the difference is under a count (larger
//! ones are unmodelled motion, not an encoder).
//!
//! # The estimate: a least-mean-squares step per difference
//!
//! Each measured difference m moves the pair's estimates towards it,
//! d_s += μ/2·(m − (d_s − d_r)), d_r −= the same, μ = 2^−[`MU_SHIFT`]. The sum
//! of the four stays zero (the mean offset is the encoder's zero, which
//! nothing can observe), and since m does not depend on the estimates, the
//! step is a contraction for any 0 < μ < 2 on any sequence of pairs:
//! nothing to tune against the filter's poles. An estimate moves by at most
//! μ/2 of a count per difference, so the measurement it corrects moves
//! smoothly (bumpless). Integer arithmetic only: offsets in Q24 counts,
//! times in Q16 periods (the edge clock's τ), i64 products bounded below.
//!
//! # What it costs: a chord at most every [`LEARN_PERIODS`]
//!
//! Every edge is remembered (its kind's last two: a few stores), but a chord
//! costs two 64-bit divisions (its slope, the acceleration) and up to three
//! differences, about as much as the whole filter's step at an edge every
//! period. So an axis learns from one chord in [`LEARN_PERIODS`] = 8 periods
//! at most (a chord holding an edge of another kind; the cheap tests come
//! first and most edges stop there). On `cargo bench --bench edges` (1024
//! axes, nearly all with an edge every frame) that is about 1.4× the step of
//! `offsets=ideal`, against 2.9× learning from every edge. With μ = 1/8 it
//! learns a 10° / 6° encoder's offsets to 10⁻³ count within 350–500 periods
//! at 0.65, 3.9 and 39 counts per period (0.5, 3 and 30 rad/s on issue 39's
//! drive; from every edge it took 100–450), and costs an ideal encoder
//! ≤ 3 % of its noise. μ = 1/4 converged in 250 periods but, on an ideal
//! encoder at a constant 164 counts per period, learnt the 10 MHz clock's
//! periodic pattern into offsets of 0.006 count after a re-initialisation
//! (speed spikes of twice the steady state's error); 1/4 for the first
//! differences only did the same. A frame in which every axis learns (a
//! bank's first edges) still costs about 3× `offsets=ideal`'s.
//!
//! A lost or doubled count relabels every later edge by one kind: the
//! offsets are then learnt again, at the same rate as at the start.
//! Eccentricity (a once-per-revolution line-spacing error) is not learnt: it
//! is a smooth position error at the turn's frequency, which the chords see
//! as motion.
#![forbid(unsafe_code)]

/// Fractional bits of an offset, in counts.
pub const OFFSET_BITS: u32 = 24;

/// μ = 2^−MU_SHIFT: the learning step per measured difference.
pub const MU_SHIFT: u32 = 3;

/// The longest chord used, periods.
pub const MAX_CHORD_PERIODS: i64 = 256;

/// The most counts a chord may span.
pub const MAX_CHORD_COUNTS: i32 = 1 << 14;

/// The largest |offset|, Q24 counts (4 counts: an edge further off than
/// that has passed its neighbours). Keeps |step| < 2^26 and o·2^36/cpr < 2^62.
pub const MAX_OFFSET: i32 = 1 << 26;

/// The largest curvature correction used, Q24 counts (1/16 count): a
/// longer chord in a stronger acceleration than that depends on the
/// acceleration's estimate more than the offsets are worth.
pub const MAX_CURVATURE: i64 = 1 << (OFFSET_BITS - 4);

/// The fewest periods between two chords learnt from, per axis (see
/// [What it costs](self#what-it-costs-a-chord-at-most-every-learn_periods)):
/// at an edge every period one edge in 8 pays a chord's divisions, and an
/// axis with an edge every 8 periods or fewer learns from every chord.
pub const LEARN_PERIODS: i64 = 8;

/// Fractional bits of the edge times (the edge clock's τ).
const TIME_BITS: u32 = 16;

/// An edge seen: its instant, boundary and direction.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct SeenEdge {
    /// Its instant, Q16 periods on the axis's clock (`i64::MIN`: none yet).
    t: i64,
    /// Its boundary (the edge between counts b − 1 and b), wrapping.
    b: i32,
    /// +1 when the count rose through it, −1 when it fell.
    dir: i8,
}

const NO_EDGE: SeenEdge = SeenEdge {
    t: i64::MIN,
    b: 0,
    dir: 0,
};

/// One axis's learnt offsets and the edges they are learnt from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AxisOffsets {
    /// The axis's clock: Q16 periods since the filter started (it only
    /// orders and subtracts edge times; wraps after 2^47 periods).
    now: i64,
    /// The last edge of each kind (boundary mod 4) …
    last: [SeenEdge; 4],
    /// … and the one of the same kind before it.
    before: [SeenEdge; 4],
    /// No chord is learnt from before this instant (Q16 periods):
    /// [`LEARN_PERIODS`] after the last one.
    next: i64,
    /// δ\[b mod 4\] in Q24 counts, summing to zero.
    offsets: [i32; 4],
    /// Differences measured so far (saturating), for the output.
    learnt: u32,
}

impl Default for AxisOffsets {
    fn default() -> Self {
        Self::NEW
    }
}

impl AxisOffsets {
    /// Nothing learnt yet: the ideal encoder's offsets.
    pub const NEW: Self = Self {
        now: 0,
        last: [NO_EDGE; 4],
        before: [NO_EDGE; 4],
        next: 0,
        offsets: [0; 4],
        learnt: 0,
    };

    /// Advance the axis's clock by `periods` sampling periods.
    #[inline(always)]
    pub fn elapse(&mut self, periods: u32) {
        self.now = self.now.wrapping_add(i64::from(periods) << TIME_BITS);
    }

    /// The offset of boundary `b`'s edge, Q24 counts.
    #[inline(always)]
    pub fn offset(&self, b: i32) -> i32 {
        self.offsets[(b & 3) as usize]
    }

    /// The four offsets, counts (index: boundary mod 4).
    pub fn counts(&self) -> [f64; 4] {
        counts_of(self.offsets)
    }

    /// The four offsets as kept, Q24 counts (index: boundary mod 4).
    pub fn q24(&self) -> [i32; 4] {
        self.offsets
    }

    /// How many differences have been learnt from (saturating).
    pub fn learnt(&self) -> u32 {
        self.learnt
    }

    /// A new edge: boundary `b`, crossed upwards (`dir` +1) or downwards
    /// (−1), `tau_q` periods (Q16) before the sample just counted.
    /// Remembers it, and learns from the chord it closes with the last edge
    /// of its kind when that chord holds an edge of another kind and none
    /// was learnt from in the last [`LEARN_PERIODS`].
    #[inline(always)]
    pub fn edge(&mut self, b: i32, dir: i8, tau_q: i64) {
        let t = self.now.wrapping_sub(tau_q);
        let r = (b & 3) as usize;
        let (first, prev) = (self.before[r], self.last[r]);
        self.before[r] = prev;
        self.last[r] = SeenEdge { t, b, dir };
        // The cheap tests first (a few compares, no division): most edges
        // stop here, and only a chord that passes them costs the divisions.
        if t.wrapping_sub(self.next) < 0 || prev.dir != dir {
            return;
        }
        let inside = |e: SeenEdge| e.dir == dir && e.t > prev.t && e.t < t;
        let [e0, e1, e2, e3] = self.last;
        if !(inside(e0) || inside(e1) || inside(e2) || inside(e3)) {
            return;
        }
        self.chord(r, first, prev, SeenEdge { t, b, dir });
    }

    /// The chord of kind `r` from `prev` to `e` (`first` the edge of that
    /// kind before `prev`), which holds an edge of another kind: its
    /// differences, if it passes the gates. Out of line: one edge in
    /// [`LEARN_PERIODS`] at most comes here, and the step's loop stays small.
    #[inline(never)]
    fn chord(&mut self, r: usize, first: SeenEdge, prev: SeenEdge, e: SeenEdge) {
        let SeenEdge { t, b, dir } = e;
        let span = t.wrapping_sub(prev.t);
        // Counts moved, in the direction of motion: a positive multiple of 4.
        let moved = b.wrapping_sub(prev.b).wrapping_mul(i32::from(dir));
        // The chord of the same kind before it, for the acceleration: also
        // the same way (none after a start or a reversal: nothing learnt).
        let span0 = prev.t.wrapping_sub(first.t);
        let moved0 = prev.b.wrapping_sub(first.b).wrapping_mul(i32::from(dir));
        if span > MAX_CHORD_PERIODS << TIME_BITS
            || moved <= 0
            || moved > MAX_CHORD_COUNTS
            || first.t == i64::MIN
            || first.dir != dir
            || span0 <= 0
            || span0 > MAX_CHORD_PERIODS << TIME_BITS
            || moved0 <= 0
            || moved0 > MAX_CHORD_COUNTS
        {
            return;
        }
        // 2^62/span, once: the chord's slope and positions are products
        // (i128; span ≥ 1, so inv ≤ 2^62, and its relative error ≤ 2^24/2^62).
        let inv = i128::from((1i64 << 62) / span);
        // The chord's slope, Q16 counts/period: moved·2^32/span < 2^46.
        let slope = ((i128::from(moved) * inv) >> 30) as i64;
        // The acceleration (Q16 counts/period²), from the slopes of this
        // chord and the one before it: the slopes of a parabola's chords are
        // its speeds at their midpoints, and the offset cancels in each. The
        // midpoints are gap = (span0 + span)/2 apart, so a = Δslope/gap, and
        // with the earlier slope moved0/span0 that is one division:
        // a = (slope·span0 − moved0)/(span0·gap). The numerator is Q32
        // counts, exact but for the slope's rounding; over 2^14 counts (a
        // speed change no curvature correction of 1/16 count survives) the
        // chord is not used, so << 16 stays under 2^63, and span0·gap ≤ 2^48.
        let dspan = i128::from(slope) * i128::from(span0) - (i128::from(moved0) << 32);
        if dspan.unsigned_abs() >= 1 << 46 {
            return;
        }
        let gap = (span0 + span) / 2;
        let accel = ((dspan as i64) << TIME_BITS) / (span0 * gap);
        self.next = t.wrapping_add(LEARN_PERIODS << TIME_BITS);
        self.learn(r, prev, span, inv, moved, accel);
    }

    /// The differences the chord of kind `r` from `prev` (`span` long, `inv`
    /// = 2^62/span, `moved` counts, in acceleration `accel`) measures against
    /// the other kinds' last edges inside it.
    #[inline]
    fn learn(&mut self, r: usize, prev: SeenEdge, span: i64, inv: i128, moved: i32, accel: i64) {
        let dir = prev.dir;
        for s in 0..4 {
            if s == r {
                continue;
            }
            let e = self.last[s];
            let u = e.t.wrapping_sub(prev.t);
            let at = e.b.wrapping_sub(prev.b).wrapping_mul(i32::from(dir));
            if e.t == i64::MIN || e.dir != dir || u <= 0 || u >= span || at <= 0 || at >= moved {
                continue;
            }
            // The chord's position at t_s, Q24 counts past b′ in the direction
            // of motion: moved·u·2^24/span = moved·u·inv >> 38, with
            // moved·u < 2^14·2^24 = 2^38 and inv ≤ 2^62: < 2^100 in i128.
            let chord = ((i128::from(i64::from(moved) * u) * inv) >> (62 - OFFSET_BITS)) as i64;
            // ½·a·u·(span − u): u·(span − u) ≤ span²/4 < 2^46 (Q32 periods²)
            // → >> 16 keeps Q16, < 2^30; a clamped to 2^38 (2^22
            // counts/period², far beyond any drive) for `curvature_q24`.
            let uu = (u * (span - u)) >> TIME_BITS;
            let curv = curvature_q24(accel.clamp(-(1 << 38), 1 << 38), uu);
            if curv.abs() > MAX_CURVATURE {
                continue;
            }
            let m = chord - curv - (i64::from(at) << OFFSET_BITS);
            if m.abs() >= 1 << OFFSET_BITS {
                continue;
            }
            // The kinds' offsets as seen in the direction of motion: going
            // down, the same δs − δr appears with the opposite sign.
            let m = m * i64::from(dir);
            let est = i64::from(self.offsets[s]) - i64::from(self.offsets[r]);
            let err = m - est;
            // μ/2 · err, rounded to nearest; |err| < 2^24 + 2^27: no overflow.
            let step = ((err + (1 << MU_SHIFT)) >> (MU_SHIFT + 1)) as i32;
            self.offsets[s] = (self.offsets[s] + step).clamp(-MAX_OFFSET, MAX_OFFSET);
            self.offsets[r] = (self.offsets[r] - step).clamp(-MAX_OFFSET, MAX_OFFSET);
            self.learnt = self.learnt.saturating_add(1);
        }
    }
}

/// Offsets in Q24 counts ([`AxisOffsets::q24`]) in counts.
pub fn counts_of(q24: [i32; 4]) -> [f64; 4] {
    q24.map(|o| f64::from(o) / f64::from(1u32 << OFFSET_BITS))
}

/// ½·a·p in Q24 counts for a in Q16 counts/period² (|a| ≤ 2^38) and p in Q16
/// periods² (0 ≤ p < 2^30): the product split so no step exceeds i64.
#[inline(always)]
fn curvature_q24(accel_q16: i64, p_q16: i64) -> i64 {
    // a·p is Q32; ½ and → Q24: >> 9. a = hi·2^20 + lo, 0 ≤ lo < 2^20,
    // |hi| ≤ 2^18: |hi·p| < 2^48, << 11 (2^20 / 2^9) < 2^59; lo·p < 2^50.
    let (hi, lo) = (accel_q16 >> 20, accel_q16 & ((1 << 20) - 1));
    ((hi * p_q16) << 11) + ((lo * p_q16) >> 9)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Edges of an encoder with offsets `delta` (counts, by boundary mod 4)
    /// moving at `v` counts per period with acceleration `a` counts/period²,
    /// sampled once per period: the learner's offsets after `periods`.
    fn learn(delta: [f64; 4], v: f64, a: f64, periods: u32) -> AxisOffsets {
        let mut sut = AxisOffsets::NEW;
        let x = |t: f64| 0.3 + v * t + 0.5 * a * t * t;
        // The last boundary crossed, by bisection on the edge's place.
        let place = |b: i64| b as f64 + delta[b.rem_euclid(4) as usize];
        let mut count = 0i64;
        while place(count + 1) <= x(0.0) {
            count += 1;
        }
        for k in 1..=periods {
            sut.elapse(1);
            let end = x(f64::from(k));
            let mut c = count;
            while place(c + 1) <= end {
                c += 1;
            }
            while place(c) > end {
                c -= 1;
            }
            if c == count {
                continue;
            }
            // The last edge crossed in this period: boundary c (rising) or c + 1.
            let (b, dir) = if c > count { (c, 1i8) } else { (c + 1, -1i8) };
            let (mut lo, mut hi) = (f64::from(k - 1), f64::from(k));
            for _ in 0..60 {
                let mid = 0.5 * (lo + hi);
                let crossed = if dir > 0 {
                    x(mid) >= place(b)
                } else {
                    x(mid) < place(b)
                };
                if crossed { hi = mid } else { lo = mid }
            }
            // The last crossing is at the period's end side: found from above.
            let tau = f64::from(k) - hi;
            let tau_q = (tau * 65536.0).round() as i64;
            sut.edge(b as i32, dir, tau_q);
            count = c;
        }
        sut
    }

    /// δ about its mean, counts (the encoder model's 10° phase, 6° duty).
    fn phase_10_duty_6() -> [f64; 4] {
        let o = [0.0, 10.0, 6.0, 16.0].map(|d| d / 90.0);
        let mean = o.iter().sum::<f64>() / 4.0;
        o.map(|d| d - mean)
    }

    fn max_error(sut: &AxisOffsets, delta: [f64; 4]) -> f64 {
        let got = sut.counts();
        (0..4)
            .map(|i| (got[i] - delta[i]).abs())
            .fold(0.0, f64::max)
    }

    #[test]
    fn constant_speed_learns_the_offsets_at_any_rate_works() {
        let delta = phase_10_duty_6();
        // Below one count per period, near 4 (the kinds alias into a slow
        // pattern), near 7.3 and far above.
        for v in [0.3, 0.65, 1.7, 3.91, 4.07, 7.3, 39.1] {
            let sut = learn(delta, v, 0.0, 4000);
            let err = max_error(&sut, delta);
            assert!(
                err < 2e-3,
                "{v} counts/period: offsets {:?}, error {err}",
                sut.counts()
            );
            assert!(sut.learnt() > 50, "{v}: {} differences", sut.learnt());
            let sum: i64 = sut.offsets.iter().map(|&o| i64::from(o)).sum();
            assert!(sum.abs() <= 4, "the sum stays zero: {sum}");
        }
    }

    #[test]
    fn backwards_and_accelerating_learns_the_same_offsets_works() {
        let delta = phase_10_duty_6();
        for (v, a) in [(-0.65, 0.0), (-39.1, 0.0), (1.0, 2e-4), (-2.0, -1e-4)] {
            let sut = learn(delta, v, a, 3000);
            let err = max_error(&sut, delta);
            assert!(
                err < 5e-3,
                "v {v}, a {a}: offsets {:?}, error {err}",
                sut.counts()
            );
        }
    }

    #[test]
    fn a_chord_at_most_every_learn_periods_works() {
        let delta = phase_10_duty_6();
        let periods = 4000u32;
        let most = 3 * (periods / LEARN_PERIODS as u32 + 1);
        // An edge every period, each chord holding the three other kinds:
        // the limit decides, and the chords it lets through are learnt from.
        // Slower than an edge every LEARN_PERIODS (0.11 counts per period:
        // 440 edges), the edges decide: most give two or three differences.
        for (v, least) in [(39.1, most * 3 / 4), (7.3, most / 2), (0.11, 2 * 440)] {
            let learnt = learn(delta, v, 0.0, periods).learnt();
            eprintln!("{v} counts/period: {learnt} differences (at most {most})");
            assert!(learnt <= most, "{v}: {learnt} differences, at most {most}");
            assert!(
                learnt >= least,
                "{v}: {learnt} differences, at least {least}"
            );
        }
    }

    #[test]
    fn ideal_encoder_learns_nothing_works() {
        let sut = learn([0.0; 4], 3.91, 0.0, 4000);
        assert!(max_error(&sut, [0.0; 4]) < 1e-4, "{:?}", sut.counts());
    }

    #[test]
    fn curvature_matches_the_exact_product_works() {
        for (a, p) in [
            (1i64 << 38, (1i64 << 30) - 1),
            (-(1 << 38), 12345),
            (987_654_321, 1 << 20),
            (-3, 7),
        ] {
            let exact = (i128::from(a) * i128::from(p)) >> 9;
            assert!(
                (i128::from(curvature_q24(a, p)) - exact).abs() <= 1,
                "{a} {p}"
            );
        }
    }
}
