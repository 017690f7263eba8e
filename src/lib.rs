//! # encoder-estimator
//!
//! A real-time shared-memory estimation server for low-resolution incremental
//! encoders. Motion-control processes publish raw quadrature counts for many
//! axes every sampling period over zero-copy iceoryx2 publish-subscribe; a
//! pinned real-time loop runs batched fixed-point filters — the steady-state
//! Kalman filter of Bellini et al. with pole-placement gains and power-of-two
//! scaling, the adaptive-noise single-dimensional Kalman filter with PLL
//! acceleration of Wang & Wan, and the baselines they are compared with — and
//! publishes position, speed and acceleration back through shared memory,
//! recording HDR latency histograms that prove every frame met its deadline.
//!
//! Tour:
//! - [`params`]: axis and filter parameters, plain values (the bottom layer);
//! - [`counters`], [`clock`], [`estimate`]: the run's counters (defined
//!   once), the monotonic clock and the estimate record the filters write
//!   (bottom layer too);
//! - [`filter`]: the estimators (no `unsafe`, no allocation in `step`);
//! - [`design`]: gain design (pole placement, Riccati) and fixed-point scaling;
//! - [`encoder`]: motion profiles and exact encoder quantisation;
//! - [`ipc`]: the wire ABI and the client library;
//! - [`rt`]: the real-time loop, scheduling, clocks;
//! - [`metrics`]: latency histograms, deadline accounting, export;
//! - [`log`]: the one sink for the library's warnings (stderr unless the
//!   binary or an embedder sets another), and [`log::chain`] for errors.
#![warn(missing_docs, missing_debug_implementations, unreachable_pub)]
#![deny(unsafe_op_in_unsafe_fn)]

#[cfg(feature = "server")]
mod cast;
pub mod clock;
#[cfg(feature = "server")]
pub mod config;
pub mod counters;
#[cfg(feature = "server")]
pub mod design;
pub mod encoder;
pub mod estimate;
#[cfg(feature = "server")]
pub mod filter;
pub mod ipc;
pub mod log;
#[cfg(feature = "server")]
pub mod metrics;
pub mod params;
#[cfg(feature = "record")]
pub mod record;
#[cfg(feature = "server")]
pub mod rt;
#[cfg(all(test, any(feature = "server", feature = "record")))]
mod scratch;
#[doc(hidden)]
pub mod test_rng;
