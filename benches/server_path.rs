//! The server's per-frame path without IPC: `FrameProcessor::process` on a
//! prepared `SampleHeader` + `[AxisSample]` frame (checks, gap accounting,
//! one batched step per filter bank, estimate assembly), per axis count and
//! filter. `Throughput::Elements(axes)` reports axes per second.
//!
//! `cargo bench --bench server_path` (add `-- m-method` to run one filter).

use criterion::{BenchmarkId, Criterion, Throughput, black_box, criterion_group, criterion_main};
use encoder_estimator::config::ServerConfig;
use encoder_estimator::ipc::abi::{ABI_VERSION, AxisSample, SampleHeader};
use encoder_estimator::rt::frame::FrameProcessor;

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

criterion_group!(benches, server_path);
criterion_main!(benches);
