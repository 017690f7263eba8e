//! Re-initialising and re-seeding an axis: where its new state starts
//! from ([`Why`]), the one place every re-initialisation goes through
//! ([`reinit_slot`]) and the two-point speed after a restart.

use crate::filter::{AxisState, BatchEstimator, nearest_total};
use crate::ipc::abi::axis_status;

/// Why an axis re-initialises: what its new speed is started from
/// ([`reinit_slot`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Why {
    /// `RESET` or the first frame: the position becomes the count, speed 0.
    Rebase,
    /// A gap beyond [`MAX_GAP_FRAMES`](super::MAX_GAP_FRAMES) from the same source: the mean speed
    /// over the gap, Δ(count total) / (elapsed periods · T).
    Gap,
    /// A new source or a sequence gone back: no time relation to the last
    /// frame. The last speed as the prior, replaced at the next frame by the
    /// two-point speed (the count difference of the first two frames).
    Restart,
    /// A `COUNT_JUMP` of one axis: the count jumped, not the motion; the
    /// speed and its prediction are kept.
    CountJump,
    /// A `reset_axis` control request: speed 0, position continuous.
    Request,
}

/// One axis's constants for a re-initialisation.
#[derive(Debug, Clone, Copy)]
struct Reinit {
    /// Periods since the last accepted frame.
    elapsed: u64,
    /// Periods the bank steps this frame.
    periods: u32,
    rad_per_count: f64,
    period_s: f64,
    /// The largest plausible |speed|, rad/s: a seed beyond it is 0.
    speed_max: f64,
}

/// `v` if it is a plausible speed (finite, within `max`), else 0.
fn plausible(v: f64, max: f64) -> f64 {
    if v.is_finite() && v.abs() <= max {
        v
    } else {
        0.0
    }
}

/// Seed `slot` so that its step of this frame (`r.periods` periods) lands on
/// count total `total` at speed `v`, acceleration 0: the state of a motion at
/// constant speed `v` through `total`, `r.periods` periods before it (a whole
/// number of counts back, the fraction in the offset, so that fixed-point
/// filters get it exactly). `v = 0` is the filter at rest at `total`.
fn seed_through(filter: &mut dyn BatchEstimator, slot: usize, total: i64, v: f64, r: &Reinit) {
    let back = v * f64::from(r.periods) * r.period_s;
    let d = (back / r.rad_per_count).round();
    filter.seed_state(
        slot,
        &AxisState {
            total: total.wrapping_sub(d as i64),
            offset: d * r.rad_per_count - back,
            velocity: v,
            ..AxisState::default()
        },
    );
}

/// Re-initialise slot `slot` of `filter` at raw count `count`, for reason
/// `why`. `Rebase`: the position becomes the count (RESET, first frame),
/// speed 0. Otherwise the multi-turn position is kept: the new count total is
/// the one with `count` as its low 32 bits nearest the filter's last position
/// predicted over the elapsed periods ([`nearest_total`]), and the speed is
/// the best one there is ([`Why`]): the mean over a gap beyond the limit, the
/// last estimate after a count jump or (until the next frame's two-point
/// speed) a restart, 0 for a `reset_axis` request. The one place every
/// re-initialisation goes through.
fn reinit_slot(filter: &mut dyn BatchEstimator, slot: usize, count: i32, why: Why, r: &Reinit) {
    if why == Why::Rebase {
        filter.reset_axis(slot, count);
        return;
    }
    let dt = r.elapsed as f64 * r.period_s;
    let Some(s) = filter.state(slot) else {
        filter.reset_axis(slot, count);
        return;
    };
    let last = plausible(s.velocity, r.speed_max);
    let near = s.total as f64 + (s.offset + last * dt) / r.rad_per_count;
    let total = nearest_total(count, near);
    let v = match why {
        Why::Gap => plausible(
            total.wrapping_sub(s.total) as f64 * r.rad_per_count / dt,
            r.speed_max,
        ),
        Why::Restart | Why::CountJump => last,
        Why::Request | Why::Rebase => 0.0,
    };
    seed_through(filter, slot, total, v, r);
}

/// The second frame after a restart: seed `slot` at the last frame's count
/// total with the two-point speed, so that this frame's step lands on
/// `count`. The speed is the count difference over the time between the
/// last edges before the two frames (`ages`: their edge ages, ns) when both
/// are known and an edge came in between, else over `r.periods` periods.
fn two_point_slot(
    filter: &mut dyn BatchEstimator,
    slot: usize,
    count: i32,
    ages: (u32, u32),
    r: &Reinit,
) {
    let Some(s) = filter.state(slot) else {
        return;
    };
    let delta = count.wrapping_sub(s.total as i32);
    let frames = f64::from(r.periods) * r.period_s;
    let between_edges = frames - f64::from(ages.1) * 1e-9 + f64::from(ages.0) * 1e-9;
    let known = ages.0 != u32::MAX && ages.1 != u32::MAX && delta != 0;
    let dt = if known && between_edges > 0.0 {
        between_edges
    } else {
        frames
    };
    let v = f64::from(delta) * r.rad_per_count / dt;
    let v = plausible(v, r.speed_max);
    filter.seed_state(
        slot,
        &AxisState {
            total: s.total,
            velocity: v,
            ..AxisState::default()
        },
    );
}

/// One axis before its bank steps: re-initialise it when flagged REINIT
/// (for the frame's reason `frame_why`, else its own: `COUNT_JUMP` or a
/// `reset_axis` request), or, the frame after a restart, re-seed it with the
/// two-point speed. `age`: the frame's edge age of the axis; `two_point`:
/// its "re-seed at the next frame", `armed_age` the edge age when it was set.
#[inline]
fn prepare_slot(
    filter: &mut dyn BatchEstimator,
    slot: usize,
    count: i32,
    status: u32,
    frame_why: Option<Why>,
    r: &Reinit,
    (age, two_point, armed_age): (u32, &mut bool, &mut u32),
) {
    if status & axis_status::REINIT != 0 {
        let why = frame_why.unwrap_or(if status & axis_status::COUNT_JUMP != 0 {
            Why::CountJump
        } else {
            Why::Request
        });
        reinit_slot(filter, slot, count, why, r);
        // A count jump before the two-point re-seed leaves it due.
        if why == Why::Restart {
            *armed_age = age;
        }
        *two_point = why == Why::Restart || (why == Why::CountJump && *two_point);
    } else if *two_point {
        two_point_slot(filter, slot, count, (*armed_age, age), r);
        *two_point = false;
    }
}

/// Per axis (wire order): the constants of a re-initialisation and the
/// two-point re-seed state.
#[derive(Debug)]
pub(super) struct Reseed {
    /// Rad per count and the period, s (continuity of a re-initialisation).
    pub(super) rad_per_count: Vec<f64>,
    pub(super) period_s: Vec<f64>,
    /// The largest plausible |speed| of a seed, rad/s (1.5 ωmax).
    pub(super) speed_max: Vec<f64>,
    /// Re-seed with the two-point speed at the next frame (after a restart,
    /// [`Why::Restart`]).
    pub(super) two_point: Vec<bool>,
    /// The edge age (ns) of the frame that set `two_point`.
    pub(super) two_point_age: Vec<u32>,
}

/// What [`Reseed::prepare`] reads of the frame (arrays in wire order).
pub(super) struct FrameReinit<'a> {
    pub(super) elapsed: u64,
    pub(super) periods: u32,
    pub(super) frame_why: Option<Why>,
    pub(super) counts: &'a [i32],
    pub(super) status: &'a [u32],
    pub(super) edge_age: &'a [u32],
}

impl Reseed {
    /// [`prepare_slot`] for wire axis `axis`, slot `slot` of its bank's `filter`.
    #[inline]
    pub(super) fn prepare(
        &mut self,
        filter: &mut dyn BatchEstimator,
        slot: usize,
        axis: usize,
        frame: &FrameReinit,
    ) {
        let r = Reinit {
            elapsed: frame.elapsed,
            periods: frame.periods,
            rad_per_count: self.rad_per_count[axis],
            period_s: self.period_s[axis],
            speed_max: self.speed_max[axis],
        };
        let tp = (
            frame.edge_age[axis],
            &mut self.two_point[axis],
            &mut self.two_point_age[axis],
        );
        let (count, status) = (frame.counts[axis], frame.status[axis]);
        prepare_slot(filter, slot, count, status, frame.frame_why, &r, tp);
    }
}
