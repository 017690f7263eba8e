//! Throughput of one batched `step` per filter kind, per axis count
//! (`spec/<spec>/<axes>`, `sslkf:edges` among them, `direct/sslkf/{fixed,f64}/<axes>`), and of one
//! `write` of every estimate (`write/<spec>/<axes>`).
//!
//! The banks run the kernel variant [`kernel_name`] reports (printed first);
//! `ENCODER_ESTIMATOR_KERNEL=baseline` forces the baseline variant.
//! `cargo bench --bench filters -- '/1024$'` measures 1024 axes alone.

use criterion::{BenchmarkId, Criterion, Throughput, black_box, criterion_group, criterion_main};
use encoder_estimator::filter::spec::SslkfParams;
use encoder_estimator::filter::sslkf::SslkfBank;
use encoder_estimator::filter::sslkf_f64::SslkfF64Bank;
use encoder_estimator::filter::{
    AxisConfig, AxisEstimate, BatchEstimator, FilterSpec, kernel_name,
};

const AXES: [usize; 4] = [1, 64, 1024, 4096];

/// Counts of axes moving at different constant speeds (≈ 0 … 5000 r/min).
struct Input {
    counts: Vec<i32>,
    speed: Vec<i32>,
    accel: Vec<f32>,
}

impl Input {
    fn new(axes: usize) -> Self {
        Self {
            counts: vec![0; axes],
            speed: (0..axes).map(|i| (i % 100) as i32).collect(),
            accel: (0..axes).map(|i| (i % 7) as f32 * 100.0).collect(),
        }
    }

    fn advance(&mut self) {
        for (c, s) in self.counts.iter_mut().zip(&self.speed) {
            *c = c.wrapping_add(*s);
        }
    }
}

fn bench_step<B: BatchEstimator + ?Sized>(
    b: &mut criterion::Bencher<'_>,
    bank: &mut B,
    axes: usize,
) {
    let mut input = Input::new(axes);
    for i in 0..axes {
        bank.reset_axis(i, 0);
    }
    b.iter(|| {
        input.advance();
        bank.step(black_box(&input.counts), black_box(&input.accel), &[], 1);
    });
}

/// Every kind through `FilterSpec::build` (dyn dispatch, as the server runs them).
fn by_spec(c: &mut Criterion, name: &str) {
    let axis = AxisConfig::PAPER_DRIVE;
    let mut group = c.benchmark_group(format!("spec/{name}"));
    for axes in AXES {
        group.throughput(Throughput::Elements(axes as u64));
        let spec = FilterSpec::parse(name).expect("valid spec");
        group.bench_with_input(BenchmarkId::from_parameter(axes), &axes, |b, &axes| {
            let mut bank = spec.build(&axis, axes).expect("design");
            bench_step(b, bank.as_mut(), axes);
        });
    }
    group.finish();
}

/// `write` of every axis's estimate after one step (the output a frame publishes).
fn write_by_spec(c: &mut Criterion) {
    let axis = AxisConfig::PAPER_DRIVE;
    for name in SPECS {
        let mut group = c.benchmark_group(format!("write/{name}"));
        for axes in AXES {
            group.throughput(Throughput::Elements(axes as u64));
            let spec = FilterSpec::parse(name).expect("valid spec");
            group.bench_with_input(BenchmarkId::from_parameter(axes), &axes, |b, &axes| {
                let mut bank = spec.build(&axis, axes).expect("design");
                let mut input = Input::new(axes);
                input.advance();
                bank.step(&input.counts, &input.accel, &[], 1);
                let mut out = vec![AxisEstimate::default(); axes];
                b.iter(|| bank.write(black_box(&mut out), &[]));
            });
        }
        group.finish();
    }
}

/// Every filter spec the benches run.
const SPECS: [&str; 6] = [
    "sslkf",
    "sslkf-f64",
    "sdkf",
    "m-method",
    "iir:tau=2",
    "pll:bw=1000",
];

fn sslkf_spec(c: &mut Criterion) {
    by_spec(c, "sslkf");
    by_spec(c, "sslkf-f64");
    by_spec(c, "sslkf:edges");
}

fn other_specs(c: &mut Criterion) {
    for name in &SPECS[2..] {
        by_spec(c, name);
    }
}

/// The two SSLKF banks called directly (no dyn).
fn sslkf_direct(c: &mut Criterion) {
    eprintln!("kernel {}", kernel_name());
    let axis = AxisConfig::PAPER_DRIVE;
    let p = SslkfParams::default();
    let mut group = c.benchmark_group("direct/sslkf");
    for axes in AXES {
        group.throughput(Throughput::Elements(axes as u64));
        group.bench_with_input(BenchmarkId::new("fixed", axes), &axes, |b, &axes| {
            let mut bank = SslkfBank::from_params(&p, &axis, axes).expect("design");
            bench_step(b, &mut bank, axes);
        });
        group.bench_with_input(BenchmarkId::new("f64", axes), &axes, |b, &axes| {
            let mut bank = SslkfF64Bank::from_params(&p, &axis, axes).expect("design");
            bench_step(b, &mut bank, axes);
        });
    }
    group.finish();
}

criterion_group!(
    benches,
    sslkf_direct,
    sslkf_spec,
    other_specs,
    write_by_spec
);
criterion_main!(benches);
