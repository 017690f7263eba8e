//! Publishes a simulated encoder (sine speed profile, 8192 counts/rev) on n
//! axes every 150 µs to an `encoder-estimator serve` instance.
//!
//! `cargo run --release --example encoder_publisher [INSTANCE] [AXES]`

use encoder_estimator::ipc::abi::AxisSample;
use encoder_estimator::ipc::client::{SampleSource, monotonic_now_ns};
use std::f64::consts::TAU;
use std::time::{Duration, Instant};

const PERIOD: Duration = Duration::from_micros(150);
const COUNTS_PER_REV: f64 = 8192.0;
/// Peak speed 1000 r/min, swept at 0.5 Hz.
const PEAK_OMEGA: f64 = 1000.0 / 60.0 * TAU;
const FREQ_HZ: f64 = 0.5;

fn main() -> Result<(), Box<dyn core::error::Error>> {
    let mut args = std::env::args().skip(1);
    let instance = args.next().unwrap_or_else(|| "default".into());
    let axes: usize = args.next().map_or(Ok(8), |a| a.parse())?;
    let mut source = SampleSource::new(&instance, axes)?;
    println!("publishing {axes} axes on instance {instance} every {PERIOD:?}");

    let start = Instant::now();
    for k in 0u64.. {
        // Absolute-time pacing: sleep to the k-th deadline, never accumulate drift.
        let deadline = start + PERIOD * k as u32;
        if let Some(wait) = deadline.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        let t = k as f64 * PERIOD.as_secs_f64();
        // θ(t) = ∫ ω̂ sin(2π f t) dt; axis i turns (1 + i/axes) times as fast.
        let theta = PEAK_OMEGA / (TAU * FREQ_HZ) * (1.0 - (TAU * FREQ_HZ * t).cos());
        source.publish(monotonic_now_ns(), |i| {
            let scale = 1.0 + i as f64 / axes as f64;
            AxisSample {
                count: (scale * theta * COUNTS_PER_REV / TAU).floor() as i64 as i32,
                expected_accel: 0.0, // unknown to a plain encoder (see speed_controller)
            }
        })?;
        if k % 10_000 == 0 && !source.server_connected() {
            println!(
                "no server on {instance} yet (start `encoder-estimator serve --instance {instance}`)"
            );
        }
    }
    Ok(())
}
