//! Lost frames: the measurement that ends a gap, for every observer kind
//! (the SSLKF family and the PLL).
//!
//! After `p` periods without a measurement the prediction is eq. 13 over
//! `p` periods (its closed form `sslkf_f64::predict`). What was wrong before is the
//! correction: it used the one-period steady-state gain `g`, which is the
//! right weight only for a prediction one period old. Bellini's Kalman
//! algorithm (§3, steps 2–3) says what the weight is after `p` predictions:
//! P̃ = A^p·P̂·(A^p)ᵀ (+ process noise, none at constant speed) and
//! g_p = P̃c/(cᵀP̃c + r). P̂ is the filter's own steady-state error covariance
//! after a correction, which for a fixed gain `g` solves the Lyapunov
//! equation P̂ = (I − gcᵀ)A·P̂·Aᵀ(I − gcᵀ)ᵀ + r·ggᵀ, r the quantisation
//! variance q²/12 of one count q. P̂ is dominated by the noise of ε̂ (and ω̂),
//! which the prediction multiplies by (pT)²/2 (and pT): the prediction error
//! after a gap grows like p², and corrected with `g` it took the filter's
//! whole transient to go away (speed error ∝ p²). With g_p the measurement
//! after the gap sets θ̂ to about the measured angle and ω̂ to about the mean
//! speed across the gap.
#![forbid(unsafe_code)]

/// An i64 saturated to i32; the second value is −1 when it saturated.
#[inline(always)]
pub(crate) fn sat_i32(x: i64) -> (i32, i32) {
    let c = x.clamp(i64::from(i32::MIN), i64::from(i32::MAX));
    (c as i32, -i32::from(c != x))
}

/// The Kalman gain of the measurement after a gap, from a fixed-gain
/// observer's steady-state covariance (module doc).
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct GapGain {
    /// P̂, (θ, ω, ε) in rad, rad/s, rad/s².
    p: [[f64; 3]; 3],
    /// r, rad².
    r: f64,
    t: f64,
    /// The one-period gain (what [`gain`](Self::gain) returns when P̂ could
    /// not be found: an unstable or non-finite design).
    g: [f64; 3],
    ok: bool,
}

type M3 = [[f64; 3]; 3];

fn mul(a: &M3, b: &M3) -> M3 {
    let mut c = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            c[i][j] = (0..3).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    c
}

fn transpose(a: &M3) -> M3 {
    let mut c = [[0.0; 3]; 3];
    for i in 0..3 {
        for j in 0..3 {
            c[i][j] = a[j][i];
        }
    }
    c
}

/// A of the constant-acceleration model over `dt`.
fn transition(dt: f64) -> M3 {
    [[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]]
}

impl GapGain {
    /// For an observer x̂ = x̃ + g·(θ_meas − θ̃) with period `t` s, measuring
    /// whole counts of `rad_per_count` rad. A two-state observer (θ, ω) has
    /// g[2] = 0: its ε stays 0.
    pub(crate) fn new(g: [f64; 3], t: f64, rad_per_count: f64) -> Self {
        let r = rad_per_count * rad_per_count / 12.0;
        let mut m = [[0.0; 3]; 3];
        for (i, row) in m.iter_mut().enumerate() {
            row[i] = 1.0;
            row[0] -= g[i];
        }
        let ma = mul(&m, &transition(t));
        let mat = transpose(&ma);
        let ggt = |i: usize, j: usize| r * g[i] * g[j];
        let mut p = [[0.0; 3]; 3];
        for (i, row) in p.iter_mut().enumerate() {
            for (j, x) in row.iter_mut().enumerate() {
                *x = ggt(i, j);
            }
        }
        let mut ok = false;
        for _ in 0..200_000 {
            let mut next = mul(&mul(&ma, &p), &mat);
            let mut change: f64 = 0.0;
            let mut size: f64 = 0.0;
            for i in 0..3 {
                for j in 0..3 {
                    next[i][j] += ggt(i, j);
                    change = change.max((next[i][j] - p[i][j]).abs());
                    size = size.max(next[i][j].abs());
                }
            }
            p = next;
            if !size.is_finite() || size > 1e300 {
                break;
            }
            if change <= 1e-14 * size {
                ok = true;
                break;
            }
        }
        let ok = ok && t.is_finite() && t > 0.0 && r.is_finite();
        Self { p, r, t, g, ok }
    }

    /// The gain of the measurement `periods` periods after the last one
    /// (the one-period gain for `periods` ≤ 1).
    pub(crate) fn gain(&self, periods: u32) -> [f64; 3] {
        if periods <= 1 || !self.ok {
            return self.g;
        }
        let a = transition(self.t * f64::from(periods));
        let pp = mul(&mul(&a, &self.p), &transpose(&a));
        let s = pp[0][0] + self.r;
        let g = [pp[0][0] / s, pp[1][0] / s, pp[2][0] / s];
        if g.iter().all(|x| x.is_finite()) {
            g
        } else {
            self.g
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn gain_tends_to_measurement_and_mean_speed_works() {
        // A two-state observer (PLL-like): after a long gap θ̂ ≈ θ_meas and the
        // ω correction ≈ e/(pT) (the prediction error spread over the gap).
        let t = 1e-3;
        let bw: f64 = 100.0;
        let sut = GapGain::new([2.0 * bw * t, bw * bw * t, 0.0], t, 1e-3);
        assert!(sut.ok);
        let p = 500;
        let g = sut.gain(p);
        assert!((g[0] - 1.0).abs() < 0.02, "{g:?}");
        let mean = 1.0 / (f64::from(p) * t);
        assert!((g[1] - mean).abs() < 0.1 * mean, "{g:?}");
        assert_eq!(g[2], 0.0);
        // One period: the fixed gain.
        assert_eq!(sut.gain(1), [2.0 * bw * t, bw * bw * t, 0.0]);
    }

    #[test]
    fn unstable_gain_falls_back_works() {
        let sut = GapGain::new([-1.0, 0.0, 0.0], 1e-3, 1e-3);
        assert!(!sut.ok);
        assert_eq!(sut.gain(10), [-1.0, 0.0, 0.0]);
    }
}
