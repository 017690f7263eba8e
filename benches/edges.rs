//! `sslkf:edges` against `sslkf`: one batched step at 1024 axes, in the same
//! run, both through `FilterSpec::build` (dyn dispatch, as the server runs
//! them) and both called with `step_with_edges` (`sslkf` ignores the ages).
//!
//! `cargo bench --bench edges`

use criterion::{BenchmarkId, Criterion, Throughput, black_box, criterion_group, criterion_main};
use encoder_estimator::filter::{AxisConfig, FilterSpec};

const AXES: usize = 1024;

/// Frames in the input cycle: speeds are multiples of 1/8 count per period,
/// so positions inside the count, deltas and ages repeat every 8 frames.
const CYCLE: usize = 8;

/// Axes at different speeds (1/8 … 20 counts per period) with edge ages as a
/// 10 MHz capture unit reports them, precomputed for one cycle so that the
/// timed loop only adds the deltas.
struct Input {
    counts: Vec<i32>,
    deltas: Vec<Vec<i32>>,
    ages: Vec<Vec<u32>>,
    accel: Vec<f32>,
    frame: usize,
}

impl Input {
    fn new(axes: usize) -> Self {
        const T_NS: i64 = 150_000;
        let speed: Vec<i64> = (0..axes)
            .map(|i| 125 * (1 + (i as i64 * 37) % 160))
            .collect();
        let mut milli: Vec<i64> = (0..axes).map(|i| (i as i64 * 131) % 1000).collect();
        let mut deltas = vec![vec![0; axes]; CYCLE];
        let mut ages = vec![vec![0; axes]; CYCLE];
        for f in 0..CYCLE {
            for i in 0..axes {
                let before = milli[i] / 1000;
                milli[i] += speed[i];
                deltas[f][i] = (milli[i] / 1000 - before) as i32;
                let age_ns = (milli[i] % 1000) * T_NS / speed[i];
                ages[f][i] = (age_ns / 100 * 100) as u32;
            }
        }
        Self {
            counts: vec![0; axes],
            deltas,
            ages,
            accel: (0..axes).map(|i| (i % 7) as f32 * 100.0).collect(),
            frame: 0,
        }
    }

    /// The next frame's counts; returns its index into `ages`.
    fn advance(&mut self) -> usize {
        self.frame = (self.frame + 1) % CYCLE;
        for (c, d) in self.counts.iter_mut().zip(&self.deltas[self.frame]) {
            *c = c.wrapping_add(*d);
        }
        self.frame
    }
}

fn edges_vs_sslkf(c: &mut Criterion) {
    let axis = AxisConfig::PAPER_DRIVE;
    let mut group = c.benchmark_group("edges");
    group.throughput(Throughput::Elements(AXES as u64));
    for name in ["sslkf", "sslkf:edges", "sslkf-f64:edges", "mt-method"] {
        let spec = FilterSpec::parse(name).expect("valid spec");
        group.bench_with_input(BenchmarkId::new(name, AXES), &AXES, |b, &axes| {
            let mut bank = spec.build(&axis, axes).expect("design");
            let mut input = Input::new(axes);
            for i in 0..axes {
                bank.reset_axis(i, 0);
            }
            b.iter(|| {
                let f = input.advance();
                bank.step_with_edges(
                    black_box(&input.counts),
                    black_box(&input.accel),
                    black_box(&input.ages[f]),
                    1,
                );
            });
        });
    }
    group.finish();
}

criterion_group!(benches, edges_vs_sslkf);
criterion_main!(benches);
