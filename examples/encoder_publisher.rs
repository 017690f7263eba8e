//! Publishes a simulated encoder (sine speed profile, 8192 counts/rev) on n
//! axes every 150 µs to an `encoder-estimator serve` instance.
//!
//! Each axis also carries the age of its last count edge (ABI v2
//! `edge_age_ns`), as a 10 MHz edge-capture unit would report it; the
//! `sslkf:edges` and `mt-method` filters use it, the others ignore it.
//!
//! `cargo run --release --example encoder_publisher [INSTANCE] [AXES] [FRAMES]`
//! (FRAMES 0 or none: forever; else it stops after FRAMES and prints `sent FRAMES`)

use encoder_estimator::encoder::{EdgeTracker, Profile, Simulation};
use encoder_estimator::ipc::abi::AxisSample;
use encoder_estimator::ipc::client::{SampleSource, monotonic_now_ns};
use std::f64::consts::TAU;
use std::time::{Duration, Instant};

const PERIOD: Duration = Duration::from_micros(150);
const COUNTS_PER_REV: f64 = 8192.0;
/// Peak speed 1000 r/min, swept at 0.5 Hz.
const PEAK_OMEGA: f64 = 1000.0 / 60.0 * TAU;
const FREQ_HZ: f64 = 0.5;
/// The edge-capture clock, MHz.
const EDGE_CLOCK_MHZ: f64 = 10.0;

fn main() -> Result<(), Box<dyn core::error::Error>> {
    let mut args = std::env::args().skip(1);
    let instance = args.next().unwrap_or_else(|| "default".into());
    let axes: usize = args.next().map_or(Ok(8), |a| a.parse())?;
    let frames: u64 = args.next().map_or(Ok(0), |a| a.parse())?;
    let mut source = SampleSource::new(&instance, axes)?;
    println!("publishing {axes} axes on instance {instance} every {PERIOD:?}");

    // The simulated encoder of each axis (axis i turns (1 + i/axes) times as
    // fast): its counts and the time of its last edge, found from the profile.
    let mut encoders: Vec<EdgeTracker> = (0..axes)
        .map(|i| {
            let profile = Profile::Sine {
                omega_amp: PEAK_OMEGA * (1.0 + i as f64 / axes as f64),
                freq_hz: FREQ_HZ,
            };
            let sim = Simulation {
                profile,
                counts_per_rev: COUNTS_PER_REV as u32,
                period_s: PERIOD.as_secs_f64(),
            };
            EdgeTracker::new(sim, EDGE_CLOCK_MHZ)
        })
        .collect();
    // Frame k describes the encoder at start + k·T: that instant is its
    // `sample_time_ns` (docs/wire-format.md), however late this process wakes
    // for it. (Instant is CLOCK_MONOTONIC on Linux, like `monotonic_now_ns`.)
    let (start, start_ns) = (Instant::now(), monotonic_now_ns());
    let period_ns = PERIOD.as_nanos() as u64;
    let end = if frames == 0 { u64::MAX } else { frames };
    for k in 0..end {
        // Absolute-time pacing: sleep to the k-th deadline, never accumulate drift.
        let deadline = start + PERIOD * k as u32;
        if let Some(wait) = deadline.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        // A real source latches the count and, from its capture unit, the time
        // since the last count edge: TI eQEP's capture timer (QCTMR × the
        // capture prescaler period), a Mesa hostmot2 encoder's edge timestamp
        // subtracted from the sample timestamp, or a timer's input-capture
        // register, and stamps the frame with the instant it latched them.
        // No capture, or no edge yet: `AxisSample::new` (u32::MAX).
        source.publish(start_ns + k * period_ns, |i| {
            let (sample, edge_age_ns) = encoders[i].next(k);
            // ă: 0.0, unknown to a plain encoder (see speed_controller).
            AxisSample::with_edge_age(sample.count as i32, 0.0, edge_age_ns)
        })?;
        if k % 10_000 == 0 && !source.server_connected() {
            println!(
                "no server on {instance} yet (start `encoder-estimator serve --instance {instance}`)"
            );
        }
    }
    println!("sent {frames}");
    Ok(())
}
