//! `sslkf:edges` against `sslkf`: one batched step at 1024 axes, in the same
//! run, both through `FilterSpec::build` (dyn dispatch, as the server runs
//! them) and both called with the edge ages (`sslkf` ignores the ages); and
//! `sslkf:edges` (which learns the edges' places) against
//! `sslkf:edges:offsets=ideal` (which assumes them).
//!
//! `source/<clock>/64`: one frame of the simulated encoders of the `source`
//! that `bench` starts (64 axes, `bench`'s default, of `source`'s default
//! profile: the 1 Hz, 600 r/min sine, axis i at (1 + i/64) × the speed): the
//! counts and each axis's last edge for a 10 MHz capture clock, against the
//! counts alone (clock 0) in the same run.
//!
//! `cargo bench --bench edges`

use criterion::{BenchmarkId, Criterion, Throughput, black_box, criterion_group, criterion_main};
use encoder_estimator::encoder::{EdgeTracker, Profile, Simulation};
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
    for name in [
        "sslkf",
        "sslkf:edges",
        "sslkf:edges:offsets=ideal",
        "sslkf-f64:edges",
        "mt-method",
    ] {
        let spec = FilterSpec::parse(name).expect("valid spec");
        group.bench_with_input(BenchmarkId::new(name, AXES), &AXES, |b, &axes| {
            let mut bank = spec.build(&axis, axes).expect("design");
            let mut input = Input::new(axes);
            for i in 0..axes {
                bank.reset_axis(i, 0);
            }
            b.iter(|| {
                let f = input.advance();
                bank.step(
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

fn source_frame(c: &mut Criterion) {
    const SOURCE_AXES: usize = 64;
    let mut group = c.benchmark_group("source");
    group.throughput(Throughput::Elements(SOURCE_AXES as u64));
    for clock_mhz in [0.0, 10.0] {
        let id = BenchmarkId::new(format!("{clock_mhz}MHz"), SOURCE_AXES);
        group.bench_function(id, |b| {
            let mut axes: Vec<EdgeTracker> = (0..SOURCE_AXES)
                .map(|i| {
                    let scale = 1.0 + i as f64 / SOURCE_AXES as f64;
                    let sim = Simulation {
                        profile: Profile::Sine {
                            omega_amp: 600.0 * std::f64::consts::TAU / 60.0 * scale,
                            freq_hz: 1.0,
                        },
                        counts_per_rev: 8192,
                        period_s: 150e-6,
                    };
                    EdgeTracker::new(sim, clock_mhz)
                })
                .collect();
            let mut k = 0u64;
            b.iter(|| {
                for axis in &mut axes {
                    black_box(axis.next(k));
                }
                k += 1;
            });
        });
    }
    group.finish();
}

criterion_group!(benches, edges_vs_sslkf, source_frame);
criterion_main!(benches);
