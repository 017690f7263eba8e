//! The estimate record the filters write and the estimate service carries:
//! one [`AxisEstimate`] per axis, with its [`axis_status`] bits.
//!
//! It lies below both the filters and the wire ABI (which re-exports it as
//! `ipc::abi::AxisEstimate`), so that a filter writes straight into the
//! loaned shared-memory sample without knowing about IPC. Its layout is part
//! of the ABI (docs/wire-format.md) and frozen by the ABI's layout tests.
#![forbid(unsafe_code)]

use bytemuck::{Pod, Zeroable};
use iceoryx2::prelude::ZeroCopySend;

/// Bits of [`AxisEstimate::status`].
pub mod axis_status {
    /// No fresh count for this axis for the stale limit (source gone or frames rejected).
    pub const STALE: u32 = 1 << 0;
    /// The count moved further in one period than the axis's ωmax allows; the axis was re-initialised.
    pub const COUNT_JUMP: u32 = 1 << 1;
    /// A fixed-point state hit its range limit (speed or acceleration beyond ωmax / amax).
    pub const SATURATED: u32 = 1 << 2;
    /// The expected acceleration was NaN, infinite or beyond amax; it was replaced by 0 or clamped.
    pub const INVALID_INPUT: u32 = 1 << 3;
    /// This axis was predicted through missing frames before this update.
    pub const GAP: u32 = 1 << 4;
    /// This axis was (re-)initialised at this frame: speed and acceleration restart from 0.
    pub const REINIT: u32 = 1 << 5;
    /// This axis's filter was replaced just before this frame; the new one started from the old
    /// one's position, speed and acceleration (bumpless).
    pub const RETUNED: u32 = 1 << 6;
}

/// One axis of an estimate frame.
#[derive(Debug, Clone, Copy, Default, PartialEq, ZeroCopySend, Pod, Zeroable)]
#[type_name("EncoderEstimator.AxisEstimate.v2")]
#[repr(C)]
pub struct AxisEstimate {
    /// Unwrapped multi-turn position, rad.
    pub position: f64,
    /// Speed, rad/s.
    pub velocity: f32,
    /// Acceleration ε̂ + ă, rad/s².
    pub acceleration: f32,
    /// [`axis_status`] bits.
    pub status: u32,
    /// Zero.
    pub reserved: u32,
}
