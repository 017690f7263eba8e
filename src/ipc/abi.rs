//! The wire ABI: every type that crosses shared memory, its flag bits and its
//! language-neutral type name.
//!
//! Layout is `#[repr(C)]`, little-endian (the machine's), with explicit
//! reserved fields so that no padding is implicit. The layout is frozen for
//! [`ABI_VERSION`]; any change bumps the version *and* the type names, so an
//! old client fails at open time with `IncompatibleTypes` instead of reading
//! garbage. Tests at the bottom of this file pin every size and offset, and
//! `include/encoder_estimator.h` mirrors it for C and C++.

use crate::counters::Counters;
use bytemuck::{Pod, Zeroable};
use iceoryx2::prelude::ZeroCopySend;

/// Version of this wire layout. Carried in every header and in the type names.
pub const ABI_VERSION: u32 = 2;

/// Type name of [`SampleHeader`] as iceoryx2 sees it (other languages must use the same string).
pub const SAMPLE_HEADER_TYPE_NAME: &str = "EncoderEstimator.SampleHeader.v2";
/// Type name of [`AxisSample`].
pub const AXIS_SAMPLE_TYPE_NAME: &str = "EncoderEstimator.AxisSample.v2";
/// Type name of [`EstimateHeader`].
pub const ESTIMATE_HEADER_TYPE_NAME: &str = "EncoderEstimator.EstimateHeader.v2";
/// Type name of [`AxisEstimate`].
pub const AXIS_ESTIMATE_TYPE_NAME: &str = "EncoderEstimator.AxisEstimate.v2";
/// Type name of [`LoopStats`].
pub const LOOP_STATS_TYPE_NAME: &str = "EncoderEstimator.LoopStats.v2";
/// Type name of [`ControlRequest`].
pub const CONTROL_REQUEST_TYPE_NAME: &str = "EncoderEstimator.ControlRequest.v2";
/// Type name of [`ControlResponse`].
pub const CONTROL_RESPONSE_TYPE_NAME: &str = "EncoderEstimator.ControlResponse.v2";

/// Bits of [`SampleHeader::flags`].
pub mod sample_flags {
    /// Re-initialise every axis from this frame's counts (after a homing, a fault reset, ...).
    pub const RESET: u32 = 1 << 0;
}

/// Bits of [`EstimateHeader::flags`].
pub mod frame_flags {
    /// `publish_time_ns - sample_time_ns` exceeded the server's budget.
    pub const LATE: u32 = 1 << 0;
    /// One or more input frames were missing before this one; the filters predicted through them.
    pub const GAP: u32 = 1 << 1;
    /// The filters were re-initialised at this frame (RESET flag, sequence went backwards, first frame).
    pub const REINIT: u32 = 1 << 2;
    /// No input arrived for the stale limit: this frame is a hold, not a measurement update.
    pub const STALE: u32 = 1 << 3;
    /// The newest input frame was rejected (wrong axis count, short slice, wrong ABI version,
    /// or it came from a second publisher while the followed one is alive); the estimates are
    /// the last good ones.
    pub const REJECTED: u32 = 1 << 4;
    /// A control request changed the filter of one or more axes just before this frame
    /// (the axes concerned carry [`axis_status::RETUNED`](super::axis_status::RETUNED)).
    pub const RETUNED: u32 = 1 << 5;
    /// This frame's `sample_time_ns` disagrees with its sequence: it did not
    /// move by (sequence difference) × the server's period, to within half a
    /// period, or it went backwards (a source publishing at another period
    /// than `serve --period-us`). The filters stepped by the sequence.
    pub const TIME_MISMATCH: u32 = 1 << 6;
}

pub use crate::estimate::{AxisEstimate, axis_status};

/// User header of the `samples` service: one per frame, written by the encoder source.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("EncoderEstimator.SampleHeader.v2")]
#[repr(C)]
pub struct SampleHeader {
    /// +1 per frame. A gap means lost frames; equal means a duplicate; smaller means a restart.
    pub sequence: u64,
    /// CLOCK_MONOTONIC, ns, when the counts were latched.
    pub sample_time_ns: u64,
    /// Number of valid [`AxisSample`]s in the slice.
    pub axis_count: u32,
    /// [`sample_flags`] bits.
    pub flags: u32,
    /// Must be [`ABI_VERSION`].
    pub abi_version: u32,
    /// Zero.
    pub reserved: u32,
}

/// [`AxisSample::edge_age_ns`] when the source does not know the time of the last edge.
pub const EDGE_AGE_UNKNOWN: u32 = u32::MAX;

/// One axis of a sample frame.
///
/// v2 added `edge_age_ns` (and `reserved`, so that the element stays a
/// multiple of 8 bytes with no implicit padding). `Default` is count 0, ă 0,
/// edge age unknown.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend, Pod, Zeroable)]
#[type_name("EncoderEstimator.AxisSample.v2")]
#[repr(C)]
pub struct AxisSample {
    /// Raw accumulated quadrature count; wraps at i32 (differences are taken wrapping).
    pub count: i32,
    /// Expected acceleration ă in rad/s² for the period ending at this sample (0.0 when unknown).
    pub expected_accel: f32,
    /// Time from this axis's last count edge (the last change of `count`) to
    /// the instant the counts were latched (`sample_time_ns`), ns, as an
    /// edge-capture unit measures it (TI eQEP capture, Mesa hostmot2 encoder
    /// timestamps, timer input capture). [`EDGE_AGE_UNKNOWN`] (`u32::MAX`): not
    /// known (no edge capture, no edge yet, or older than `u32::MAX − 1` ns).
    pub edge_age_ns: u32,
    /// Zero.
    pub reserved: u32,
}

impl AxisSample {
    /// A sample without an edge time (what a v1 source sent).
    pub const fn new(count: i32, expected_accel: f32) -> Self {
        Self {
            count,
            expected_accel,
            edge_age_ns: EDGE_AGE_UNKNOWN,
            reserved: 0,
        }
    }

    /// A sample with the age of the last edge, ns.
    pub const fn with_edge_age(count: i32, expected_accel: f32, edge_age_ns: u32) -> Self {
        Self {
            count,
            expected_accel,
            edge_age_ns,
            reserved: 0,
        }
    }
}

impl Default for AxisSample {
    fn default() -> Self {
        Self::new(0, 0.0)
    }
}

const _: () = assert!(core::mem::size_of::<AxisSample>() == 16);
const _: () = assert!(core::mem::align_of::<AxisSample>() == 4);
const _: () = assert!(core::mem::offset_of!(AxisSample, edge_age_ns) == 8);
const _: () = assert!(core::mem::offset_of!(AxisSample, reserved) == 12);

/// User header of the `estimates` service: one per published frame, written by the server.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("EncoderEstimator.EstimateHeader.v2")]
#[repr(C)]
pub struct EstimateHeader {
    /// `sequence` of the input frame these estimates answer.
    pub sequence: u64,
    /// `sample_time_ns` of that input frame.
    pub sample_time_ns: u64,
    /// CLOCK_MONOTONIC, ns, when the server took the input frame.
    pub receive_time_ns: u64,
    /// CLOCK_MONOTONIC, ns, just before the estimates were sent.
    pub publish_time_ns: u64,
    /// +1 per published frame since this server started (resets when the server restarts).
    pub output_sequence: u64,
    /// Receive → publish, ns.
    pub compute_ns: u32,
    /// [`frame_flags`] bits.
    pub flags: u32,
    /// Number of valid [`AxisEstimate`]s in the slice.
    pub axis_count: u32,
    /// [`ABI_VERSION`] of the server.
    pub abi_version: u32,
}

/// Payload of the `stats` service, published by the server once a second.
///
/// Counters are totals since the server started; latency figures cover the
/// last interval (`interval_frames` frames), in ns.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("EncoderEstimator.LoopStats.v2")]
#[repr(C)]
pub struct LoopStats {
    /// [`ABI_VERSION`] of the server.
    pub abi_version: u32,
    /// Axes served.
    pub axis_count: u32,
    /// Deadline, ns.
    pub budget_ns: u64,
    /// ns since the server started.
    pub uptime_ns: u64,
    /// Input frames processed (accepted).
    pub frames: u64,
    /// Estimate frames published.
    pub published: u64,
    /// Frames whose e2e latency exceeded the budget.
    pub misses: u64,
    /// Input frames lost, from sequence gaps.
    pub lost: u64,
    /// Duplicate and late (out-of-order) input frames ignored.
    pub duplicates: u64,
    /// Input frames rejected (axis count, slice length, ABI version).
    pub rejected: u64,
    /// Re-initialisations: a new source, a sequence more than 64 frames back,
    /// a RESET flag, or a gap over 1000 frames.
    pub restarts: u64,
    /// Axis updates flagged COUNT_JUMP.
    pub count_jumps: u64,
    /// Axis updates flagged INVALID_INPUT.
    pub invalid_inputs: u64,
    /// Times the input went stale.
    pub stale_events: u64,
    /// Frames in the last interval.
    pub interval_frames: u64,
    /// e2e (publish − sample time) over the last interval: p50, p99, p99.9, max.
    pub e2e_p50_ns: u64,
    /// See `e2e_p50_ns`.
    pub e2e_p99_ns: u64,
    /// See `e2e_p50_ns`.
    pub e2e_p999_ns: u64,
    /// See `e2e_p50_ns`.
    pub e2e_max_ns: u64,
    /// compute (receive → publish) over the last interval: p50, p99, p99.9, max.
    pub compute_p50_ns: u64,
    /// See `compute_p50_ns`.
    pub compute_p99_ns: u64,
    /// See `compute_p50_ns`.
    pub compute_p999_ns: u64,
    /// See `compute_p50_ns`.
    pub compute_max_ns: u64,
    /// Input frames from a second publisher while the followed one was alive (rejected; v2).
    pub foreign_frames: u64,
    /// Failed writes of the `--hist-dir` evidence so far (a full disk; retried; v2).
    pub report_errors: u64,
}

impl LoopStats {
    /// Set the counter fields from the run's [`Counters`]. The v2 layout is
    /// fixed: its `duplicates` counts duplicate and late (out-of-order)
    /// frames (`Counters::duplicates + Counters::reordered`), and it has no
    /// field for `time_mismatch` (that one is in `summary.json` and `/metrics`).
    pub fn set_counters(&mut self, c: &Counters) {
        self.frames = c.frames;
        self.published = c.published;
        self.misses = c.misses;
        self.lost = c.lost;
        self.duplicates = c.duplicates.saturating_add(c.reordered);
        self.rejected = c.rejected;
        self.restarts = c.restarts;
        self.count_jumps = c.count_jumps;
        self.invalid_inputs = c.invalid_inputs;
        self.stale_events = c.stale_events;
        self.foreign_frames = c.foreign_frames;
        self.report_errors = c.report_errors;
    }
}

/// Bytes of [`ControlRequest::axis_name`].
pub const CONTROL_NAME_LEN: usize = 64;
/// Bytes of [`ControlRequest::spec`] and [`DesignSummary::spec`].
pub const CONTROL_SPEC_LEN: usize = 192;
/// Bytes of [`ControlResponse::message`].
pub const CONTROL_MESSAGE_LEN: usize = 256;

/// [`ControlRequest::kind`] values.
pub mod control_kind {
    /// Replace the filter of the addressed axes by [`spec`](super::ControlRequest::spec).
    pub const SET_FILTER: u32 = 1;
    /// The addressed axis's current spec, gains, scaling and poles.
    pub const GET_DESIGN: u32 = 2;
    /// Re-initialise the addressed axes at their next count.
    pub const RESET_AXIS: u32 = 3;
    /// Re-read the server's `--config` file and apply what changed.
    pub const RELOAD: u32 = 4;
}

/// [`ControlRequest::axis_index`] meaning "every axis" (with [`control_kind::SET_FILTER`] and
/// [`control_kind::RESET_AXIS`]).
pub const CONTROL_ALL_AXES: u32 = u32::MAX;
/// [`ControlRequest::axis_index`] meaning "the axis named in [`ControlRequest::axis_name`]".
pub const CONTROL_BY_NAME: u32 = u32::MAX - 1;

/// [`ControlResponse::status`] values.
pub mod control_status {
    /// Done (for `SET_FILTER`: handed to the loop, which swaps at the next frame boundary).
    pub const OK: u32 = 0;
    /// Refused; [`message`](super::ControlResponse::message) says why; nothing changed.
    pub const REFUSED: u32 = 1;
}

/// Request of the `control` service (iceoryx2 request-response), sent by `tune` or any client.
///
/// Strings are UTF-8, NUL-padded (a string of exactly the field's length has no NUL).
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("EncoderEstimator.ControlRequest.v2")]
#[repr(C)]
pub struct ControlRequest {
    /// [`ABI_VERSION`] of the client.
    pub abi_version: u32,
    /// One of [`control_kind`].
    pub kind: u32,
    /// Axis index (wire order), or [`CONTROL_ALL_AXES`], or [`CONTROL_BY_NAME`].
    pub axis_index: u32,
    /// Zero.
    pub reserved: u32,
    /// Axis name when `axis_index` is [`CONTROL_BY_NAME`].
    pub axis_name: [u8; CONTROL_NAME_LEN],
    /// Filter spec for `SET_FILTER` (e.g. `sslkf:p0=600,w=600,phi=30`).
    pub spec: [u8; CONTROL_SPEC_LEN],
}

impl Default for ControlRequest {
    fn default() -> Self {
        Self {
            abi_version: ABI_VERSION,
            kind: 0,
            axis_index: 0,
            reserved: 0,
            axis_name: [0; CONTROL_NAME_LEN],
            spec: [0; CONTROL_SPEC_LEN],
        }
    }
}

/// The design of one axis's filter, as `design --json` reports it (SSLKF fields are zero for
/// other filters).
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("EncoderEstimator.DesignSummary.v2")]
#[repr(C)]
pub struct DesignSummary {
    /// The axis's current filter spec (UTF-8, NUL-padded).
    pub spec: [u8; CONTROL_SPEC_LEN],
    /// Axis index.
    pub axis_index: u32,
    /// 1 when the fields below hold an SSLKF design.
    pub has_sslkf_design: u32,
    /// Gain g = (g1, g2, g3) in SI units (Bellini eq. 10).
    pub gain: [f64; 3],
    /// Scaled gains g* (eq. 20).
    pub gain_scaled: [f64; 3],
    /// Fixed-point gains: 16-bit mantissas.
    pub gain_mantissa: [i32; 3],
    /// Fixed-point gains: right shifts.
    pub gain_shift: [u32; 3],
    /// kω (eq. 16).
    pub k_omega: u32,
    /// ka (eq. 18).
    pub k_a: u32,
    /// Closed-loop poles (z plane): real parts.
    pub poles_re: [f64; 3],
    /// Closed-loop poles (z plane): imaginary parts.
    pub poles_im: [f64; 3],
}

impl Default for DesignSummary {
    fn default() -> Self {
        Self {
            spec: [0; CONTROL_SPEC_LEN],
            axis_index: 0,
            has_sslkf_design: 0,
            gain: [0.0; 3],
            gain_scaled: [0.0; 3],
            gain_mantissa: [0; 3],
            gain_shift: [0; 3],
            k_omega: 0,
            k_a: 0,
            poles_re: [0.0; 3],
            poles_im: [0.0; 3],
        }
    }
}

/// Response of the `control` service.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("EncoderEstimator.ControlResponse.v2")]
#[repr(C)]
pub struct ControlResponse {
    /// [`ABI_VERSION`] of the server.
    pub abi_version: u32,
    /// One of [`control_status`].
    pub status: u32,
    /// Axes the server serves.
    pub axis_count: u32,
    /// Axes the request changed (`SET_FILTER`, `RESET_AXIS`, `RELOAD`).
    pub axes_changed: u32,
    /// What happened, or why it was refused (UTF-8, NUL-padded).
    pub message: [u8; CONTROL_MESSAGE_LEN],
    /// For `GET_DESIGN` (and `SET_FILTER` of one axis): the axis's design.
    pub design: DesignSummary,
}

impl Default for ControlResponse {
    fn default() -> Self {
        Self {
            abi_version: ABI_VERSION,
            status: control_status::OK,
            axis_count: 0,
            axes_changed: 0,
            message: [0; CONTROL_MESSAGE_LEN],
            design: DesignSummary::default(),
        }
    }
}

/// Writes `text` into a NUL-padded fixed field, cut at a UTF-8 character boundary if too long.
pub fn put_str(field: &mut [u8], text: &str) {
    let mut n = text.len().min(field.len());
    while !text.is_char_boundary(n) {
        n -= 1;
    }
    field.fill(0);
    field[..n].copy_from_slice(&text.as_bytes()[..n]);
}

/// Reads a NUL-padded fixed field; `None` when it is not valid UTF-8.
pub fn get_str(field: &[u8]) -> Option<&str> {
    let end = field.iter().position(|&b| b == 0).unwrap_or(field.len());
    core::str::from_utf8(&field[..end]).ok()
}

#[cfg(test)]
mod tests {
    use super::*;
    use core::mem::{align_of, offset_of, size_of};

    #[test]
    fn loop_stats_carries_every_counter_but_time_mismatch_works() {
        let c = crate::counters::one_bit_each();
        let mut s = LoopStats::default();
        s.set_counters(&c);
        // Every u64 of the v2 layout, by its wire name.
        let wire = [
            ("budget_ns", s.budget_ns),
            ("uptime_ns", s.uptime_ns),
            ("frames", s.frames),
            ("published", s.published),
            ("misses", s.misses),
            ("lost", s.lost),
            ("duplicates", s.duplicates),
            ("rejected", s.rejected),
            ("restarts", s.restarts),
            ("count_jumps", s.count_jumps),
            ("invalid_inputs", s.invalid_inputs),
            ("stale_events", s.stale_events),
            ("interval_frames", s.interval_frames),
            ("e2e_p50_ns", s.e2e_p50_ns),
            ("e2e_p99_ns", s.e2e_p99_ns),
            ("e2e_p999_ns", s.e2e_p999_ns),
            ("e2e_max_ns", s.e2e_max_ns),
            ("compute_p50_ns", s.compute_p50_ns),
            ("compute_p99_ns", s.compute_p99_ns),
            ("compute_p999_ns", s.compute_p999_ns),
            ("compute_max_ns", s.compute_max_ns),
            ("foreign_frames", s.foreign_frames),
            ("report_errors", s.report_errors),
        ];
        for (i, info) in Counters::INFO.iter().enumerate() {
            let holders: Vec<_> = wire
                .iter()
                .filter(|(_, v)| v & (1 << i) != 0)
                .map(|(n, _)| *n)
                .collect();
            let want = match info.name {
                "time_mismatch" => vec![],
                "reordered" => vec!["duplicates"],
                name => vec![name],
            };
            assert_eq!(holders, want, "counter {}", info.name);
        }
    }

    /// Asserts `$t`'s size, alignment and the offset of each field: its
    /// frozen wire layout (docs/wire-format.md, include/encoder_estimator.h).
    macro_rules! assert_layout {
        ($t:ty, size $size:expr, align $align:expr, { $($field:ident: $offset:expr),* $(,)? }) => {
            assert_eq!(size_of::<$t>(), $size, "size of {}", stringify!($t));
            assert_eq!(align_of::<$t>(), $align, "alignment of {}", stringify!($t));
            $(
                assert_eq!(
                    offset_of!($t, $field),
                    $offset,
                    "offset of {}.{}",
                    stringify!($t),
                    stringify!($field)
                );
            )*
        };
    }

    #[test]
    fn sample_header_layout_is_frozen() {
        assert_layout!(SampleHeader, size 32, align 8, {
            sequence: 0,
            sample_time_ns: 8,
            axis_count: 16,
            flags: 20,
            abi_version: 24,
            reserved: 28,
        });
    }

    #[test]
    fn axis_sample_layout_is_frozen() {
        assert_layout!(AxisSample, size 16, align 4, {
            count: 0,
            expected_accel: 4,
            edge_age_ns: 8,
            reserved: 12,
        });
        assert_eq!(AxisSample::default().edge_age_ns, u32::MAX);
    }

    #[test]
    fn estimate_header_layout_is_frozen() {
        assert_layout!(EstimateHeader, size 56, align 8, {
            sequence: 0,
            sample_time_ns: 8,
            receive_time_ns: 16,
            publish_time_ns: 24,
            output_sequence: 32,
            compute_ns: 40,
            flags: 44,
            axis_count: 48,
            abi_version: 52,
        });
    }

    #[test]
    fn axis_estimate_layout_is_frozen() {
        assert_layout!(AxisEstimate, size 24, align 8, {
            position: 0,
            velocity: 8,
            acceleration: 12,
            status: 16,
            reserved: 20,
        });
    }

    #[test]
    fn loop_stats_layout_is_frozen() {
        assert_layout!(LoopStats, size 8 + 8 * 23, align 8, {
            abi_version: 0,
            axis_count: 4,
            budget_ns: 8,
            uptime_ns: 16,
            frames: 24,
            published: 32,
            misses: 40,
            lost: 48,
            duplicates: 56,
            rejected: 64,
            restarts: 72,
            count_jumps: 80,
            invalid_inputs: 88,
            stale_events: 96,
            interval_frames: 104,
            e2e_p50_ns: 112,
            e2e_p99_ns: 120,
            e2e_p999_ns: 128,
            e2e_max_ns: 136,
            compute_p50_ns: 144,
            compute_p99_ns: 152,
            compute_p999_ns: 160,
            compute_max_ns: 168,
            foreign_frames: 176,
            report_errors: 184,
        });
        assert_eq!(size_of::<LoopStats>(), 192);
    }

    #[test]
    fn type_names_are_version_two_works() {
        for name in [
            SAMPLE_HEADER_TYPE_NAME,
            AXIS_SAMPLE_TYPE_NAME,
            ESTIMATE_HEADER_TYPE_NAME,
            AXIS_ESTIMATE_TYPE_NAME,
            LOOP_STATS_TYPE_NAME,
        ] {
            assert!(name.ends_with(&format!(".v{ABI_VERSION}")), "{name}");
        }
        assert_eq!(ABI_VERSION, 2);
    }

    #[test]
    fn type_name_constants_match_the_derives() {
        // SAFETY: `type_name` only returns the string given to `#[type_name]`; the
        // `unsafe` marks the layout promise of the trait, which this file's
        // layout tests pin down.
        let names = unsafe {
            [
                <SampleHeader as ZeroCopySend>::type_name(),
                <AxisSample as ZeroCopySend>::type_name(),
                <EstimateHeader as ZeroCopySend>::type_name(),
                <AxisEstimate as ZeroCopySend>::type_name(),
                <LoopStats as ZeroCopySend>::type_name(),
            ]
        };
        assert_eq!(
            names,
            [
                SAMPLE_HEADER_TYPE_NAME,
                AXIS_SAMPLE_TYPE_NAME,
                ESTIMATE_HEADER_TYPE_NAME,
                AXIS_ESTIMATE_TYPE_NAME,
                LOOP_STATS_TYPE_NAME,
            ]
        );
    }
}

#[cfg(test)]
mod control_tests {
    use super::*;
    use core::mem::{align_of, offset_of, size_of};

    #[test]
    fn control_layout_is_frozen() {
        assert_eq!(size_of::<ControlRequest>(), 16 + 64 + 192);
        assert_eq!(align_of::<ControlRequest>(), 4);
        assert_eq!(offset_of!(ControlRequest, axis_name), 16);
        assert_eq!(offset_of!(ControlRequest, spec), 80);
        assert_eq!(offset_of!(DesignSummary, axis_index), 192);
        assert_eq!(offset_of!(DesignSummary, gain), 200);
        assert_eq!(offset_of!(DesignSummary, gain_mantissa), 248);
        assert_eq!(offset_of!(DesignSummary, k_omega), 272);
        assert_eq!(offset_of!(DesignSummary, poles_re), 280);
        assert_eq!(size_of::<DesignSummary>(), 328);
        assert_eq!(align_of::<DesignSummary>(), 8);
        assert_eq!(offset_of!(ControlResponse, message), 16);
        assert_eq!(offset_of!(ControlResponse, design), 272);
        assert_eq!(size_of::<ControlResponse>(), 600);
    }

    #[test]
    fn put_str_cuts_at_a_char_boundary_works() {
        let mut sut = [0xffu8; 5];
        put_str(&mut sut, "abcdé"); // é is 2 bytes: only "abcd" fits
        assert_eq!(&sut, b"abcd\0");
        assert_eq!(get_str(&sut), Some("abcd"));
        put_str(&mut sut, "xy");
        assert_eq!(get_str(&sut), Some("xy"));
        assert_eq!(get_str(&[0xff, 0xfe, 0]), None);
    }
}
