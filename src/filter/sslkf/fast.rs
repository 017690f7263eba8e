//! The SSLKF's fast path (the module doc of [`super`], "One pass"): per
//! block of 16 axes the exact pass's arithmetic with wrapping additions and
//! one sign test per lane where it could saturate, committed where nothing
//! did.
#![forbid(unsafe_code)]

use super::maths::{Wrapping, correct, error16, predict};
use super::pass::{MeasureStep, Pass, Slices, fused};
use crate::cast::f32_to_i32_checked;
use crate::filter::fixed::lane_count_step;

/// Axes per block of the fast path: one AVX-512 register of i32 lanes.
pub(super) const FAST_BLOCK: usize = 16;

/// The fast path of one block of [`FAST_BLOCK`] axes (every slice that
/// long), `gap = 0`: the arithmetic of [`fused`] with wrapping additions and
/// one sign test per lane of every place that could saturate — ă out of
/// i32, a = ε̂ + ă, ω̃, the corrections of ω and ε (through |e|), ω̂ and ε̂.
/// Where nothing saturates, saturating and wrapping arithmetic give the same
/// bits and the status is 0, so the block's state is committed and `true`
/// returned. Otherwise the state (θ̂, ω̂, ε̂, the count, its wraps and
/// residue) is left as it was and `false` returned, for the caller to run
/// the exact pass on the block (which rewrites ă, θ_meas and the status this
/// pass wrote).
#[inline(always)]
pub(super) fn fast_block<M: MeasureStep, const ROUND: bool>(
    p: Pass<'_, M>,
    counts: &[i32],
    expected_accel: &[f32],
    mut l: Slices<'_>,
) -> bool {
    let Pass {
        k,
        f,
        measure,
        accel_to_q16,
    } = p;
    const B: usize = FAST_BLOCK;
    let (counts, expected_accel) = (&counts[..B], &expected_accel[..B]);
    let Slices {
        theta,
        omega,
        eps,
        accel,
        meas,
        last,
        wraps,
        residue,
        status,
    } = l.range(0..B);
    let [mut nt, mut nw, mut ne, mut nwr] = [[0i32; B]; 4];
    let mut nres = [0u32; B];
    let mut flags = [0i32; B];
    for j in 0..B {
        let (accel_q16, in_range) = f32_to_i32_checked(expected_accel[j] * accel_to_q16);
        let f_accel = -i32::from(!in_range);
        accel[j] = accel_q16;
        status[j] = 0;
        let (c, mut l, mut wr) = (counts[j], last[j], wraps[j]);
        let delta = lane_count_step(&mut l, &mut wr, c);
        let mut r = residue[j];
        let theta_meas = measure.step(c, delta, &mut r);
        meas[j] = theta_meas;
        // Eq. 13, wrapping; a sign bit in f01 marks an overflow.
        let e0 = eps[j];
        let (theta_pred, omega_pred, _, f01) =
            predict::<true>(k, theta[j], omega[j], e0, accel_q16);
        // Eq. 19.
        let e = i32::from(error16(theta_meas.wrapping_sub(theta_pred)));
        let f_e = f.e_limit - e.abs();
        let [d_theta, d_omega, d_eps] = [0, 1, 2].map(|i| {
            let p = f.mantissa[i].wrapping_mul(e);
            if ROUND {
                p.wrapping_add(f.round[i]) >> f.right[i]
            } else {
                p
            }
        });
        let increments = [d_theta, d_omega, d_eps].map(Wrapping);
        let f23;
        (nt[j], nw[j], ne[j], f23) = correct(theta_pred, omega_pred, e0, increments);
        nwr[j] = wr;
        nres[j] = r;
        flags[j] = f_accel | f01 | f_e | f23;
    }
    if flags.iter().any(|&x| x < 0) {
        return false;
    }
    theta.copy_from_slice(&nt);
    omega.copy_from_slice(&nw);
    eps.copy_from_slice(&ne);
    last.copy_from_slice(counts);
    wraps.copy_from_slice(&nwr);
    residue.copy_from_slice(&nres);
    true
}

/// [`fast_block`] on the whole blocks of [`FAST_BLOCK`] axes of the slices
/// (all `counts.len()` long or longer), in order, until one returns `false`:
/// the number of blocks it committed.
#[inline(always)]
pub(super) fn fast_run<M: MeasureStep, const ROUND: bool>(
    p: Pass<'_, M>,
    counts: &[i32],
    expected_accel: &[f32],
    l: Slices<'_>,
) -> usize {
    const B: usize = FAST_BLOCK;
    // Chunk iterators, zipped: no bounds check inside the loop.
    let blocks = counts
        .chunks_exact(B)
        .zip(expected_accel.chunks_exact(B))
        .zip(l.theta.chunks_exact_mut(B))
        .zip(l.omega.chunks_exact_mut(B))
        .zip(l.eps.chunks_exact_mut(B))
        .zip(l.accel.chunks_exact_mut(B))
        .zip(l.meas.chunks_exact_mut(B))
        .zip(l.last.chunks_exact_mut(B))
        .zip(l.wraps.chunks_exact_mut(B))
        .zip(l.residue.chunks_exact_mut(B))
        .zip(l.status.chunks_exact_mut(B));
    let mut done = 0;
    for ((((((((((c, a), theta), omega), eps), accel), meas), last), wraps), residue), status) in
        blocks
    {
        let l = Slices {
            theta,
            omega,
            eps,
            accel,
            meas,
            last,
            wraps,
            residue,
            status,
        };
        if !fast_block::<M, ROUND>(p, c, a, l) {
            break;
        }
        done += 1;
    }
    done
}

/// The widest variants' pass, `gap = 0`: [`fast_block`] per block of
/// [`FAST_BLOCK`] axes, the exact [`fused`] pass for a block that could
/// saturate somewhere and for the axes after the last whole block.
#[inline(always)]
pub(super) fn fused_fast<M: MeasureStep>(
    p: Pass<'_, M>,
    counts: &[i32],
    expected_accel: &[f32],
    mut l: Slices<'_>,
) {
    let n = counts.len();
    let whole = n - n % FAST_BLOCK;
    let mut start = 0;
    loop {
        // Fast blocks until one could saturate (the common case: to the end).
        let (c, a) = (&counts[start..], &expected_accel[start..n]);
        let lanes = l.range(start..n);
        // A design whose shifts are all ≤ 16 (the usual case) needs no rounding.
        start += FAST_BLOCK
            * if p.f.rounds {
                fast_run::<M, true>(p, c, a, lanes)
            } else {
                fast_run::<M, false>(p, c, a, lanes)
            };
        // The exact pass for that block, or for the tail.
        let end = if start < whole { start + FAST_BLOCK } else { n };
        let (c, a) = (&counts[start..end], &expected_accel[start..end]);
        fused::<_, false>(p, c, a, l.range(start..end));
        if end == n {
            return;
        }
        start = end;
    }
}
