//! A closed speed loop through the server: a PI controller drives a simulated
//! inertia J from the server's speed estimate, and publishes the motor's
//! encoder counts together with ă = torque / J as the feed-forward
//! `expected_accel` (the SSLKF's known-input term).
//!
//! `cargo run --release --example speed_controller [INSTANCE] [TARGET_RPM]`

use encoder_estimator::ipc::abi::AxisSample;
use encoder_estimator::ipc::client::{EstimateStream, SampleSource, monotonic_now_ns};
use std::f64::consts::TAU;
use std::time::{Duration, Instant};

const T: f64 = 150e-6; // s, the server's period
const J: f64 = 2e-4; // kg·m², motor + load inertia
const KP: f64 = 0.02; // N·m per rad/s
const KI: f64 = 2.0; // N·m per rad
const TORQUE_MAX: f64 = 1.0; // N·m
const COUNTS_PER_REV: f64 = 8192.0;

fn main() -> Result<(), Box<dyn core::error::Error>> {
    let mut args = std::env::args().skip(1);
    let instance = args.next().unwrap_or_else(|| "default".into());
    let target = args.next().map_or(Ok(600.0), |a| a.parse::<f64>())? / 60.0 * TAU;
    let mut source = SampleSource::new(&instance, 1)?;
    let mut estimates = EstimateStream::new(&instance)?;
    estimates.wait_for_server(Duration::from_secs(10))?;

    let (mut theta, mut omega, mut integral, mut torque) = (0.0_f64, 0.0_f64, 0.0_f64, 0.0_f64);
    // The plant steps T a frame, in real time: frame k describes it at
    // start + k·T, which is its `sample_time_ns` (docs/wire-format.md).
    let (start, start_ns) = (Instant::now(), monotonic_now_ns());
    for k in 0u64.. {
        // Plant: one period of J·dω/dt = torque (exact for constant torque).
        let accel = torque / J;
        theta += omega * T + 0.5 * accel * T * T;
        omega += accel * T;
        let due = start + Duration::from_secs_f64(k as f64 * T);
        if let Some(wait) = due.checked_duration_since(Instant::now()) {
            std::thread::sleep(wait);
        }
        source.publish(start_ns + (k as f64 * T * 1e9).round() as u64, |_| {
            AxisSample {
                count: (theta * COUNTS_PER_REV / TAU).floor() as i64 as i32,
                expected_accel: accel as f32, // ă: what the controller commanded
                ..Default::default()
            }
        })?;
        // The estimate of this frame paces the loop (the server answers every frame).
        let Some(frame) = estimates.next_timeout(Duration::from_millis(100))? else {
            println!("no estimate within 100 ms; holding torque");
            continue;
        };
        let omega_hat = f64::from(frame.estimates()[0].velocity);
        let error = target - omega_hat;
        let unclamped = KP * error + KI * (integral + error * T);
        torque = unclamped.clamp(-TORQUE_MAX, TORQUE_MAX);
        if torque == unclamped {
            integral += error * T; // anti-windup: integrate only when not saturated
        }
        if k % 2000 == 0 {
            println!(
                "ω* {target:8.2}  ω̂ {omega_hat:8.2}  ω {omega:8.2} rad/s  torque {torque:+.4} N·m"
            );
        }
    }
    Ok(())
}
