//! The real-time side: clocks, scheduling and pinning, frame processing, and
//! the server loop.

pub mod alloc;
/// The clock moved to the bottom layer ([`crate::clock`]); kept here for old paths.
pub use crate::clock;
pub mod control;
pub mod frame;
pub mod hist_dir;
pub mod lock;
pub mod metrics_http;
pub mod ports;
pub mod preflight;
pub(crate) mod reporter;
pub mod sched;
pub mod server;
pub mod signals;
pub mod wait;
