//! Golden run: every filter kind on a fixed, fully deterministic set of
//! profiles, compared **bit for bit** with `tests/data/golden/<kind>.txt`.
//!
//! The files were written by the filter code as it was before the batched
//! kernels were rewritten (issue 11): they are not a check of correctness
//! (the unit tests and the papers are), they pin the arithmetic so that a
//! faster kernel provably computes the same bits. Regenerate a file only when
//! a change of arithmetic is intended, and say so in the commit:
//!
//! ```text
//! cargo test --release --test integration golden::generate -- --ignored
//! ```
//!
//! The inputs are made with integer arithmetic only (no `sin`, no libm), so
//! they are the same on every platform. The filters' own designs call libm
//! (`exp_m1`, `sqrt`, …) off the hot path; the files were made on x86-64
//! Linux (glibc).
//!
//! What a run covers, per counts-per-rev (8192, 10 000, 3600, 2^16): 40 axes
//! with constant, triangular-ramp, sine and trapezoid speed profiles at
//! eight speeds from 0 to 1.2 ωmax (beyond: saturation), random counts, half-
//! turn jumps, a counter wrapping at ±2^31; ă of 0, fed forward at two
//! fractions, 10^6 × too large, and the edge values NaN, ±Inf, ±f32::MAX,
//! ±2^31, subnormals, −0; gaps of 2–5 periods, one gap beyond
//! `MAX_GAP_PERIODS` (re-initialisation), single-axis resets, and frames
//! whose count and ă slices are shorter than the bank.
//!
//! Recorded per frame: every axis's [`AxisEstimate`] (all bits) and, for
//! `sslkf`, its raw fixed-point state, folded into a running hash that is
//! written every [`HASH_EVERY`] frames; the last frame is written in full.

use encoder_estimator::test_rng::TestRng as Rng;
use std::fmt::Write as _;
use std::path::PathBuf;

use encoder_estimator::filter::simd::KERNEL_ENV;
use encoder_estimator::filter::sslkf::{MAX_GAP_PERIODS, SslkfBank};
use encoder_estimator::filter::{
    AxisConfig, AxisEstimate, BatchEstimator, Dispatch, FilterKind, FilterSpec, kernel_name,
};

/// Frames per run.
pub const FRAMES: usize = 3000;
/// Axes per bank.
pub const AXES: usize = 40;
/// The running hash is written every this many frames.
pub const HASH_EVERY: usize = 100;
/// Counts per revolution of the runs.
pub const CPRS: [u32; 4] = [8192, 10_000, 3600, 1 << 16];
/// (file name, filter spec).
pub const KINDS: [(&str, &str); 6] = [
    ("sslkf", "sslkf"),
    ("sslkf-f64", "sslkf-f64"),
    ("m-method", "m-method"),
    ("iir", "iir:tau=2"),
    ("pll", "pll:bw=1000"),
    ("sdkf", "sdkf"),
];

/// ă values at the edges of the f32 → fixed conversion.
const ACCEL_EDGES: [f32; 14] = [
    f32::NAN,
    f32::INFINITY,
    f32::NEG_INFINITY,
    f32::MAX,
    -f32::MAX,
    2_147_483_648.0,
    -2_147_483_648.0,
    1e-40,
    -1e-40,
    -0.0,
    f32::MIN_POSITIVE,
    1e9,
    -1e9,
    12_345.678,
];

/// Speeds as fractions (numerator, denominator) of ωmax.
const SPEEDS: [(i64, i64); 8] = [
    (0, 1),
    (1, 1000),
    (1, 100),
    (1, 10),
    (1, 2),
    (95, 100),
    (-3, 10),
    (12, 10),
];

/// How one axis moves.
#[derive(Debug, Clone, Copy)]
enum Law {
    /// Constant speed.
    Constant,
    /// Speed ramps between ±v at a constant acceleration (a triangle).
    Ramp { accel: i64 },
    /// Speed v·sin by an integer (Minsky) oscillator: `aux` is the cosine part.
    Sine { aux: i64, shift: u32 },
    /// Accelerate to +v, hold, decelerate to −v, hold, …
    Trapezoid {
        accel: i64,
        hold: u32,
        held: u32,
        target: i64,
    },
    /// Random counts.
    Random,
    /// A half-turn jump every 7 periods.
    Jumps,
}

/// One axis of the input generator: position and speed in counts·2^16 (per period).
#[derive(Debug, Clone)]
struct Axis {
    law: Law,
    pos: i64,
    vel: i64,
    /// Speed amplitude, counts·2^16 per period.
    v: i64,
    /// The last acceleration, counts·2^16 per period².
    acc: i64,
    /// 0: ă = 0, 1: ff 1, 2: ff ½, 3: edge values, 4: 10^6 × the true ă.
    accel_mode: usize,
}

impl Axis {
    fn advance(&mut self, rng: &mut Rng, half_turn: i64) {
        let before = self.vel;
        match &mut self.law {
            Law::Constant => {}
            Law::Ramp { accel } => {
                if self.vel + *accel > self.v.abs() || self.vel + *accel < -self.v.abs() {
                    *accel = -*accel;
                }
                self.vel += *accel;
            }
            Law::Sine { aux, shift } => {
                self.vel -= *aux >> *shift;
                *aux += self.vel >> *shift;
            }
            Law::Trapezoid {
                accel,
                hold,
                held,
                target,
            } => {
                if self.vel == *target {
                    *held += 1;
                    if *held >= *hold {
                        *held = 0;
                        *target = -*target;
                    }
                } else {
                    let step = (*target - self.vel).clamp(-*accel, *accel);
                    self.vel += step;
                }
            }
            Law::Random => {
                self.pos = (rng.next() as i64) >> 16 << 16;
            }
            Law::Jumps => {}
        }
        self.acc = self.vel - before;
        self.pos = self.pos.wrapping_add(self.vel);
        if let Law::Jumps = self.law {
            if rng.next() % 7 == 0 {
                self.pos = self.pos.wrapping_add(half_turn << 16);
            }
        }
    }

    fn count(&self) -> i32 {
        (self.pos >> 16) as i32
    }
}

/// The 40 axes of a run for an encoder of `cpr` counts per rev.
fn axes(axis: &AxisConfig) -> Vec<Axis> {
    let cpr = f64::from(axis.counts_per_rev);
    // ωmax in counts·2^16 per period, rounded to an integer once.
    let vmax = (axis.omega_max * axis.period_s * cpr / core::f64::consts::TAU * 65536.0) as i64;
    let mut out = Vec::new();
    for (k, law) in ["constant", "ramp", "sine", "trapezoid"].iter().enumerate() {
        for (s, &(num, den)) in SPEEDS.iter().enumerate() {
            let v = vmax * num / den;
            let j = k * SPEEDS.len() + s;
            let (law, vel) = match *law {
                "constant" => (Law::Constant, v),
                "ramp" => (
                    Law::Ramp {
                        accel: (v.abs() / 700).max(1),
                    },
                    0,
                ),
                // Period 2π·2^shift frames: 2^7 → ≈ 804 frames, 2^5 → ≈ 201.
                "sine" => (
                    Law::Sine {
                        aux: v,
                        shift: 5 + (s as u32 % 3),
                    },
                    0,
                ),
                _ => (
                    Law::Trapezoid {
                        accel: (v.abs() / (50 + 100 * s as i64)).max(1),
                        hold: 150 + 40 * s as u32,
                        held: 0,
                        target: v,
                    },
                    0,
                ),
            };
            out.push(Axis {
                law,
                pos: (j as i64 * 7919) << 16,
                vel,
                v,
                acc: 0,
                accel_mode: j % 5,
            });
        }
    }
    let extra = [
        (Law::Random, 0, 0),
        (Law::Random, 0, 0),
        (Law::Jumps, vmax / 3, 0),
        (Law::Jumps, 0, 0),
        // Wraps the i32 counter within the run, both ways.
        (Law::Constant, vmax / 2, i64::from(i32::MAX - 100_000) << 16),
        (
            Law::Constant,
            -vmax / 2,
            i64::from(i32::MIN + 100_000) << 16,
        ),
        (Law::Constant, 1 << 15, -5 << 16),
        (Law::Constant, vmax * 2, 0),
    ];
    for (i, (law, vel, pos)) in extra.into_iter().enumerate() {
        out.push(Axis {
            law,
            pos,
            vel,
            v: vel,
            acc: 0,
            accel_mode: (i + 3) % 5,
        });
    }
    assert_eq!(out.len(), AXES);
    out
}

/// Mixes a 64-bit word into a running hash (multiply-rotate, FNV prime).
fn mix(h: u64, w: u64) -> u64 {
    (h ^ w).wrapping_mul(0x0000_0100_0000_01b3).rotate_left(29)
}

/// A bank to run: built through [`FilterSpec::build`], or prepared by a caller.
pub type Build<'a> = &'a dyn Fn(&str, &AxisConfig, usize) -> Bank;

/// What a run records: the text of the golden file.
pub fn run(spec_text: &str, build: Build<'_>) -> String {
    let mut text = String::new();
    let _ = writeln!(
        text,
        "# golden run of `{spec_text}`: {FRAMES} frames × {AXES} axes per cpr; \
         `h FRAME HASH` every {HASH_EVERY} frames, then the last frame in full \
         (`a AXIS position velocity acceleration status [theta omega eps]`, bits in hex)"
    );
    for cpr in CPRS {
        let axis = AxisConfig {
            counts_per_rev: cpr,
            ..AxisConfig::PAPER_DRIVE
        };
        let _ = writeln!(text, "cpr {cpr}");
        run_one(spec_text, &axis, build, &mut text);
    }
    text
}

fn run_one(spec_text: &str, axis: &AxisConfig, build: Build<'_>, text: &mut String) {
    let mut sut = build(spec_text, axis, AXES);
    let mut motion = axes(axis);
    let mut rng = Rng::new(0x9E37_79B9_7F4A_7C15 ^ u64::from(axis.counts_per_rev));
    let half_turn = i64::from(axis.counts_per_rev / 2);
    let cpr = f64::from(axis.counts_per_rev);
    // counts·2^16 per period² → rad/s².
    let to_rad_s2 = core::f64::consts::TAU / cpr / 65536.0 / (axis.period_s * axis.period_s);
    let mut counts = [0i32; AXES];
    let mut accel = [0f32; AXES];
    let mut out = [AxisEstimate::default(); AXES];
    let bank = sut.as_dyn();
    for (i, a) in motion.iter().enumerate() {
        bank.reset_axis(i, a.count());
    }
    let mut hash = 0u64;
    for frame in 1..=FRAMES {
        let periods: u32 = if frame == 1500 {
            MAX_GAP_PERIODS + 2
        } else if frame % 211 == 0 {
            2 + (frame / 211) as u32 % 4
        } else {
            1
        };
        for _ in 0..periods {
            for a in &mut motion {
                a.advance(&mut rng, half_turn);
            }
        }
        for (i, a) in motion.iter().enumerate() {
            counts[i] = a.count();
            let true_accel = a.acc as f64 * to_rad_s2;
            accel[i] = match a.accel_mode {
                0 => 0.0,
                1 => true_accel as f32,
                2 => (0.5 * true_accel) as f32,
                3 => ACCEL_EDGES[(i + frame) % ACCEL_EDGES.len()],
                _ => (1e6 * true_accel) as f32,
            };
        }
        if frame % 397 == 0 {
            let j = (frame / 397) % AXES;
            sut.as_dyn().reset_axis(j, counts[j]);
        }
        // Now and then a frame whose slices are shorter than the bank.
        let (nc, na) = if frame % 503 == 0 {
            (AXES - 5, AXES - 9)
        } else if frame % 719 == 0 {
            (AXES, 3)
        } else {
            (AXES, AXES)
        };
        let bank = sut.as_dyn();
        bank.step(&counts[..nc], &accel[..na], &[], periods);
        bank.write(&mut out, &[]);
        for o in &out {
            hash = mix(hash, o.position.to_bits());
            hash = mix(hash, u64::from(o.velocity.to_bits()));
            hash = mix(hash, u64::from(o.acceleration.to_bits()));
            hash = mix(hash, u64::from(o.status) | u64::from(o.reserved) << 32);
        }
        for r in (0..AXES).map_while(|i| sut.raw_state(i)) {
            hash = mix(hash, u64::from(r.0 as u32));
            hash = mix(hash, u64::from(r.1 as u32));
            hash = mix(hash, u64::from(r.2 as u32));
        }
        if frame % HASH_EVERY == 0 {
            let _ = writeln!(text, "h {frame} {hash:016x}");
        }
        if frame == FRAMES {
            for (i, o) in out.iter().enumerate() {
                let _ = write!(
                    text,
                    "a {i} {:016x} {:08x} {:08x} {:x}",
                    o.position.to_bits(),
                    o.velocity.to_bits(),
                    o.acceleration.to_bits(),
                    o.status
                );
                if let Some(r) = sut.raw_state(i) {
                    let _ = write!(text, " {:08x} {:08x} {:08x}", r.0, r.1, r.2);
                }
                text.push('\n');
            }
        }
    }
}

/// A bank under test: the SSLKF typed (its raw state is recorded too), any other kind boxed.
pub enum Bank {
    /// The fixed-point SSLKF.
    Sslkf(Box<SslkfBank>),
    /// Any other kind.
    Other(Box<dyn BatchEstimator>),
}

impl Bank {
    fn as_dyn(&mut self) -> &mut dyn BatchEstimator {
        match self {
            Self::Sslkf(b) => b.as_mut(),
            Self::Other(b) => b.as_mut(),
        }
    }

    fn raw_state(&self, axis: usize) -> Option<(i32, i32, i32)> {
        match self {
            Self::Sslkf(b) => b.raw_state(axis),
            Self::Other(_) => None,
        }
    }
}

/// Builds through [`FilterSpec::build`], except `sslkf`, which is built by
/// the constructor `build` uses, kept typed.
pub fn build_by_spec(text: &str, axis: &AxisConfig, axes: usize) -> Bank {
    let spec = FilterSpec::parse(text).expect("valid spec");
    match spec.kind {
        FilterKind::Sslkf(p) => Bank::Sslkf(Box::new(
            SslkfBank::from_params(&p, axis, axes).expect("design"),
        )),
        _ => Bank::Other(spec.build(axis, axes).expect("design")),
    }
}

pub fn golden_path(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/golden")
        .join(format!("{name}.txt"))
}

/// Compares a run with its golden file; panics at the first differing line.
pub fn check(name: &str, got: &str) {
    let path = golden_path(name);
    let want = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("{}: {e} (generate it: see tests/golden.rs)", path.display()));
    let mut cpr = "";
    for (i, (w, g)) in want.lines().zip(got.lines()).enumerate() {
        if w.starts_with("cpr ") {
            cpr = w;
        }
        assert_eq!(
            g,
            w,
            "{name}: first difference at line {} of {} ({cpr})",
            i + 1,
            path.display()
        );
    }
    assert_eq!(
        want.lines().count(),
        got.lines().count(),
        "{name}: line count differs from {}",
        path.display()
    );
}

/// Writes the golden files from the code as it is. Run only to record an
/// intended change of arithmetic.
#[test]
#[ignore = "writes tests/data/golden/*.txt"]
fn generate() {
    std::fs::create_dir_all(golden_path("x").parent().unwrap()).unwrap();
    for (name, spec) in KINDS {
        std::fs::write(golden_path(name), run(spec, &build_by_spec)).unwrap();
    }
}

#[test]
fn golden_sslkf_matches_works() {
    check("sslkf", &run("sslkf", &build_by_spec));
}

#[test]
fn golden_sslkf_f64_matches_works() {
    check("sslkf-f64", &run("sslkf-f64", &build_by_spec));
}

#[test]
fn golden_baselines_match_works() {
    for (name, spec) in &KINDS[2..5] {
        check(name, &run(spec, &build_by_spec));
    }
}

/// `sdkf` belongs to another change; its file pins today's arithmetic too.
#[test]
fn golden_sdkf_matches_works() {
    check("sdkf", &run("sdkf", &build_by_spec));
}

/// The run itself is deterministic and sensitive: two runs agree, and a
/// different input (another cpr order) gives a different file.
#[test]
fn golden_run_is_deterministic_and_sensitive_works() {
    let a = run("m-method", &build_by_spec);
    let b = run("m-method", &build_by_spec);
    assert_eq!(a, b);
    let c = run("iir:tau=2", &build_by_spec);
    assert_ne!(a, c);
    // Every hash line differs between two filters that differ in every frame.
    let hashes = |t: &str| -> Vec<String> {
        t.lines()
            .filter(|l| l.starts_with("h "))
            .map(str::to_owned)
            .collect()
    };
    assert_eq!(hashes(&a).len(), CPRS.len() * FRAMES / HASH_EVERY);
    assert!(hashes(&a).iter().zip(hashes(&c)).all(|(x, y)| *x != y));
}

/// The golden run with every bank forced to the baseline variant and to the
/// widest one the CPU runs: both equal the file, bit for bit.
#[test]
fn golden_baseline_and_widest_kernels_match_works() {
    eprintln!("widest kernel here: {}", Dispatch::Widest.name());
    for (name, spec) in KINDS {
        let mut texts = Vec::new();
        for dispatch in [Dispatch::Baseline, Dispatch::Widest] {
            let build = |t: &str, a: &AxisConfig, n: usize| {
                let mut bank = build_by_spec(t, a, n);
                bank.as_dyn().set_dispatch(dispatch);
                bank
            };
            let text = run(spec, &build);
            check(name, &text);
            texts.push(text);
        }
        assert_eq!(texts[0], texts[1], "{name}");
    }
}

/// Kills and reaps a child process on drop.
struct ChildGuard(std::process::Child);

impl Drop for ChildGuard {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// `ENCODER_ESTIMATOR_KERNEL=baseline` makes a process's banks run the
/// baseline variant (read once per process, so checked in a child: this test
/// binary, running [`env_forced_baseline_child`]).
#[test]
fn env_forces_baseline_kernel_works() {
    let exe = std::env::current_exe().expect("test binary");
    let child = std::process::Command::new(exe)
        .args([
            "golden::env_forced_baseline_child",
            "--exact",
            "--ignored",
            "--nocapture",
        ])
        .env(KERNEL_ENV, "baseline")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("spawn the test binary");
    let mut guard = ChildGuard(child);
    let start = std::time::Instant::now();
    let status = loop {
        if let Some(s) = guard.0.try_wait().expect("wait") {
            break s;
        }
        assert!(
            start.elapsed() < std::time::Duration::from_secs(120),
            "child hangs"
        );
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    let mut out = String::new();
    use std::io::Read as _;
    if let Some(mut s) = guard.0.stdout.take() {
        let _ = s.read_to_string(&mut out);
    }
    assert!(status.success(), "child failed:\n{out}");
    assert!(out.contains("1 passed"), "child ran no test:\n{out}");
    assert!(out.contains("kernel baseline"), "{out}");
}

/// Run by [`env_forces_baseline_kernel_works`] with the variable set.
#[test]
#[ignore = "run by env_forces_baseline_kernel_works in a child process"]
fn env_forced_baseline_child() {
    assert_eq!(
        std::env::var(KERNEL_ENV).as_deref(),
        Ok("baseline"),
        "run through env_forces_baseline_kernel_works"
    );
    assert_eq!(kernel_name(), "baseline");
    assert_eq!(Dispatch::from_env(), Dispatch::Baseline);
    println!("kernel {}", kernel_name());
    // Banks built the ordinary way run the baseline and still match.
    for (name, spec) in KINDS {
        check(name, &run(spec, &build_by_spec));
    }
}
