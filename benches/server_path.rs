//! The server's per-frame path without IPC: `FrameProcessor::process` on a
//! prepared `SampleHeader` + `[AxisSample]` frame (checks, gap accounting,
//! one batched step per filter bank, estimate assembly), per axis count and
//! filter. `Throughput::Elements(axes)` reports axes per second.
//!
//! `retune/…`: `FrameProcessor::apply_retune` of every axis at a frame
//! boundary (on the real-time thread), from one bank serving a range
//! (`range`) and from a bank serving a scattered list (`list`: one axis
//! retuned before), to the same kind (the state adopted) and to `pll` (a
//! seed across kinds).
//!
//! `linuxcnc/…`: the realtime LinuxCNC component's call, 6 `sslkf` axes at
//! 1 ms of two encoders (400 and 4 000 counts per turn: two banks of 3, as
//! `examples/linuxcnc/step-time-rt.hal`), the banks' axes adjacent
//! (`sorted`, the order the component gives the processor) or interleaved
//! (`interleaved`: each bank gathers and scatters its axes).
//!
//! `cargo bench --bench server_path` (add `-- m-method` to run one filter).

use criterion::{
    BatchSize, BenchmarkId, Criterion, Throughput, black_box, criterion_group, criterion_main,
};
use encoder_estimator::config::ServerConfig;
use encoder_estimator::filter::{AxisConfig, FilterSpec};
use encoder_estimator::ipc::abi::{ABI_VERSION, AxisSample, SampleHeader};
use encoder_estimator::rt::frame::{FrameProcessor, Retune};

const AXES: [usize; 4] = [1, 64, 1024, 4096];
const FILTERS: [&str; 4] = ["sslkf", "m-method", "sdkf", "pll:bw=1000"];
const PERIOD_US: f64 = 150.0;

fn server_path(c: &mut Criterion) {
    for filter in FILTERS {
        let mut group = c.benchmark_group(format!("server_path/{filter}"));
        for axes in AXES {
            let config = ServerConfig::uniform(axes, PERIOD_US, filter).expect("valid filter");
            let mut sut = FrameProcessor::new(&config.axes).expect("design");
            // Axis i turns at i % 50 counts per period (≈ 0 … 2400 r/min at 8192 counts/rev).
            let speed: Vec<i32> = (0..axes).map(|i| (i % 50) as i32).collect();
            let mut frame = vec![AxisSample::default(); axes];
            let mut header = SampleHeader {
                sequence: 0,
                sample_time_ns: 0,
                axis_count: axes as u32,
                flags: 0,
                abi_version: ABI_VERSION,
                reserved: 0,
            };
            group.throughput(Throughput::Elements(axes as u64));
            group.bench_with_input(BenchmarkId::from_parameter(axes), &axes, |b, _| {
                b.iter(|| {
                    header.sequence += 1;
                    header.sample_time_ns += 150_000;
                    for (s, v) in frame.iter_mut().zip(&speed) {
                        s.count = s.count.wrapping_add(*v);
                    }
                    black_box(sut.process(black_box(&header), black_box(&frame)))
                });
            });
        }
        group.finish();
    }
}

fn retune(c: &mut Criterion) {
    const AXES: usize = 4096;
    let config = ServerConfig::uniform(AXES, PERIOD_US, "sslkf").expect("valid filter");
    let axis = AxisConfig {
        period_s: PERIOD_US * 1e-6,
        ..AxisConfig::PAPER_DRIVE
    };
    let mut group = c.benchmark_group("retune");
    group.throughput(Throughput::Elements(AXES as u64));
    for (from, to) in [
        ("range", "sslkf"),
        ("list", "sslkf"),
        ("range", "pll:bw=1000"),
    ] {
        let spec = FilterSpec::parse(to).expect("valid filter");
        group.bench_function(format!("{from}/{to}/{AXES}"), |b| {
            b.iter_batched(
                || {
                    let mut sut = FrameProcessor::new(&config.axes).expect("design");
                    if from == "list" {
                        let mut one = Retune::new(vec![1], AXES, &spec, &axis).expect("design");
                        sut.apply_retune(&mut one);
                    }
                    let all = Retune::new((0..AXES).collect(), AXES, &spec, &axis).expect("design");
                    (sut, all)
                },
                |(mut sut, mut all)| {
                    sut.apply_retune(&mut all);
                    assert!(all.applied());
                    (sut, all)
                },
                BatchSize::LargeInput,
            );
        });
    }
    group.finish();
}

/// The `[[axis]]` tables of 6 `sslkf` axes of these counts per turn, 1 ms.
fn linuxcnc_config(counts_per_rev: [u32; 6]) -> ServerConfig {
    let mut toml = String::from("period_us = 1000.0\n");
    for (i, cpr) in counts_per_rev.iter().enumerate() {
        toml += &format!(
            "[[axis]]\nname = \"a{i}\"\ncounts_per_rev = {cpr}\nomega_max_rpm = 6000.0\n\
             accel_max = 50000.0\nfilter = \"sslkf:p0=50,w=50,phi=40\"\n"
        );
    }
    ServerConfig::from_toml(&toml, "linuxcnc").expect("valid configuration")
}

fn linuxcnc(c: &mut Criterion) {
    let mut group = c.benchmark_group("linuxcnc");
    group.throughput(Throughput::Elements(6));
    for (order, cpr) in [
        ("sorted", [400, 400, 400, 4000, 4000, 4000]),
        ("interleaved", [400, 4000, 400, 4000, 400, 4000]),
    ] {
        let config = linuxcnc_config(cpr);
        let mut sut = FrameProcessor::new(&config.axes).expect("design");
        // 1.5 rev/s: 0.6 and 6 counts per period.
        let step: Vec<f64> = cpr.iter().map(|&c| 1.5 * f64::from(c) / 1000.0).collect();
        let mut position = [0.0f64; 6];
        let mut frame = vec![AxisSample::default(); 6];
        let mut header = SampleHeader {
            sequence: 0,
            sample_time_ns: 0,
            axis_count: 6,
            flags: 0,
            abi_version: ABI_VERSION,
            reserved: 0,
        };
        group.bench_function(format!("sslkf/{order}/6"), |b| {
            b.iter(|| {
                header.sequence += 1;
                header.sample_time_ns += 1_000_000;
                for ((s, p), v) in frame.iter_mut().zip(&mut position).zip(&step) {
                    *p += v;
                    s.count = *p as i32;
                }
                black_box(sut.process(black_box(&header), black_box(&frame)))
            });
        });
    }
    group.finish();
}

criterion_group!(benches, server_path, retune, linuxcnc);
criterion_main!(benches);
