//! `evaluate` end to end: the real binary, its CSV and JSON, checked against
//! the papers' numbers (Wang & Wan Table 1) and claims (Bellini §5, Wang & Wan
//! Figs. 2–3, 5 and 6). Golden values come from the papers or from hand
//! computation, never from the code under test.

use crate::util::Scratch;
use std::process::{Command, Output};

fn evaluate(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_encoder-estimator"))
        .arg("evaluate")
        .args(args)
        .output()
        .expect("the binary runs")
}

fn json(args: &[&str]) -> serde_json::Value {
    let mut all = args.to_vec();
    all.push("--json");
    let out = evaluate(&all);
    assert!(
        out.status.success(),
        "evaluate {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("one JSON object")
}

/// (velocity_noise_rms, lag_s, acceleration_rms_error) of filter `name`.
fn metrics(v: &serde_json::Value, name: &str) -> (f64, f64, f64) {
    let f = v["filters"]
        .as_array()
        .unwrap()
        .iter()
        .find(|f| f["name"] == name)
        .unwrap_or_else(|| panic!("no filter {name}"));
    let get = |k: &str| f[k].as_f64().unwrap_or_else(|| panic!("{name}.{k}"));
    (
        get("velocity_noise_rms"),
        get("lag_s"),
        get("acceleration_rms_error"),
    )
}

const BELLINI: [&str; 4] = ["--counts-per-rev", "8192", "--period-us", "150"];
const WANG: [&str; 4] = ["--counts-per-rev", "10000", "--period-us", "100"];

fn with(base: &[&str], more: &[&str]) -> Vec<String> {
    base.iter().chain(more).map(|s| s.to_string()).collect()
}

fn refs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

#[test]
fn evaluate_table1_csv_works() {
    // Wang & Wan Table 1: 96 r/min, 2500 lines ×4, T = 100 µs.
    let out = evaluate(&[
        "--profile",
        "constant",
        "--speed-rpm",
        "96",
        "--counts-per-rev",
        "10000",
        "--period-us",
        "100",
        "--samples",
        "10",
        "--filters",
        "m-method",
        "--csv",
        "-",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next().unwrap(),
        "k,t,true_position,true_velocity,true_acceleration,count,m-method.velocity,m-method.acceleration"
    );
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|x| x.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 10);
    let counts: Vec<f64> = rows.iter().map(|r| r[5]).collect();
    assert_eq!(
        counts,
        [1.0, 3.0, 4.0, 6.0, 8.0, 9.0, 11.0, 12.0, 14.0, 16.0]
    );
    let rpm = [
        60.0, 120.0, 60.0, 120.0, 120.0, 60.0, 120.0, 60.0, 120.0, 120.0,
    ];
    for (r, n) in rows.iter().zip(rpm) {
        let want = n * core::f64::consts::TAU / 60.0;
        assert!((r[6] - want).abs() < 1e-5, "k={}: {} vs {want}", r[0], r[6]);
        assert!((r[3] - 96.0 * core::f64::consts::TAU / 60.0).abs() < 1e-12);
    }
}

#[test]
fn evaluate_json_has_the_contract_keys() {
    let v = json(&[
        "--profile",
        "ramp",
        "--samples",
        "500",
        "--filters",
        "m-method,iir:tau=2",
    ]);
    assert_eq!(v["profile"], "ramp");
    assert_eq!(v["samples"], 500);
    assert_eq!(v["counts_per_rev"], 8192);
    assert!((v["period_s"].as_f64().unwrap() - 150e-6).abs() < 1e-15);
    let f = v["filters"].as_array().unwrap();
    assert_eq!(f.len(), 2);
    assert_eq!(f[1]["name"], "iir:tau=2");
    for k in [
        "velocity_rms_error",
        "velocity_max_error",
        "velocity_noise_rms",
        "lag_s",
        "acceleration_rms_error",
    ] {
        assert!(f[0][k].as_f64().unwrap().is_finite(), "{k}");
    }
}

#[test]
fn evaluate_iir_lag_matches_its_time_constant() {
    // A first-order low-pass lags a ramp by τ (plus the M-method's half period):
    // τ = 5T → about 5.5 periods, i.e. 5 or 6 whole periods.
    let v = json(&refs(&with(
        &BELLINI,
        &["--profile", "ramp", "--filters", "iir:tau=5"],
    )));
    let (_, lag, _) = metrics(&v, "iir:tau=5");
    let periods = lag / 150e-6;
    assert!(
        (5.0..=6.0).contains(&periods.round()),
        "lag {periods} periods"
    );
}

// Bellini §5.
#[test]
fn evaluate_sslkf_lags_less_than_iir_on_a_ramp() {
    let v = json(&refs(&with(
        &BELLINI,
        &[
            "--profile",
            "ramp",
            "--accel",
            "1000",
            "--duration-ms",
            "200",
            "--filters",
            "sslkf,iir:tau=2,iir:tau=5",
        ],
    )));
    let (n_k, lag_k, _) = metrics(&v, "sslkf");
    let (n_2, lag_2, _) = metrics(&v, "iir:tau=2");
    let (_, lag_5, _) = metrics(&v, "iir:tau=5");
    assert!(
        lag_k < lag_2 && lag_k < lag_5,
        "lags {lag_k} {lag_2} {lag_5}"
    );
    assert!(n_k <= n_2, "noise {n_k} vs {n_2}");
}

/// The per-sample CSV of `evaluate`: the header and the rows as numbers.
fn csv(args: &[&str]) -> (Vec<String>, Vec<Vec<f64>>) {
    let mut all = args.to_vec();
    all.extend(["--csv", "-"]);
    let out = evaluate(&all);
    assert!(
        out.status.success(),
        "evaluate {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let mut lines = text.lines();
    let header = lines
        .next()
        .unwrap()
        .split(',')
        .map(str::to_owned)
        .collect();
    let rows = lines
        .map(|l| l.split(',').map(|x| x.parse().unwrap()).collect())
        .collect();
    (header, rows)
}

/// The column called `name`.
fn column(header: &[String], rows: &[Vec<f64>], name: &str) -> Vec<f64> {
    let i = header
        .iter()
        .position(|h| h == name)
        .unwrap_or_else(|| panic!("no column {name}"));
    rows.iter().map(|r| r[i]).collect()
}

/// The shift L (0..=40 periods) of the true speed that best explains the
/// estimate over `window` samples from `start`: the lag at that place.
fn local_lag(est: &[f64], truth: &[f64], start: usize, window: usize) -> usize {
    (0..=40usize)
        .map(|lag| {
            let s: f64 = (start..start + window)
                .map(|k| (est[k] - truth[k - lag]).powi(2))
                .sum();
            (lag, s)
        })
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap()
        .0
}

#[test]
fn evaluate_sslkf_feed_forward_lags_less_on_a_trapezoid() {
    // Bellini: ă = 0.5a reduces the lag around acceleration changes. The
    // third-order model follows a constant acceleration without steady lag,
    // so the lag shows only in the transient after each jump of the
    // acceleration: the lag is measured there, as the best shift of the true
    // speed over the 20 periods after the deceleration starts (where the
    // speed moves, so a shift is observable), and the error's peak and RMS
    // over the run.
    let args = with(
        &BELLINI,
        &[
            "--profile",
            "trapezoid",
            "--accel",
            "1000",
            "--speed-rpm",
            "600",
            "--duration-ms",
            "300",
            "--filters",
            "sslkf,sslkf:ff=0.5",
        ],
    );
    let (header, rows) = csv(&refs(&args));
    let truth = column(&header, &rows, "true_velocity");
    let accel = column(&header, &rows, "true_acceleration");
    let plain = column(&header, &rows, "sslkf.velocity");
    let ff = column(&header, &rows, "sslkf:ff=0.5.velocity");
    // The deceleration's start: the acceleration jumps from 0 to −1000 rad/s².
    let corner = (1..accel.len())
        .find(|&k| accel[k - 1] == 0.0 && accel[k] < 0.0)
        .expect("a deceleration");
    let lag_0 = local_lag(&plain, &truth, corner, 20);
    let lag_ff = local_lag(&ff, &truth, corner, 20);
    assert!(
        lag_0 >= 1,
        "the plain SSLKF shows no lag to reduce: {lag_0}"
    );
    assert!(lag_ff < lag_0, "lags {lag_ff} vs {lag_0} periods");

    let v = json(&refs(&args));
    let entry = |name: &str| {
        v["filters"]
            .as_array()
            .unwrap()
            .iter()
            .find(|f| f["name"] == name)
            .unwrap()
            .clone()
    };
    let (plain, ff) = (entry("sslkf"), entry("sslkf:ff=0.5"));
    let max = |f: &serde_json::Value| f["velocity_max_error"].as_f64().unwrap();
    let rms = |f: &serde_json::Value| f["velocity_rms_error"].as_f64().unwrap();
    assert!(
        max(&ff) < max(&plain),
        "peak error {} vs {}",
        max(&ff),
        max(&plain)
    );
    assert!(
        rms(&ff) < rms(&plain),
        "rms error {} vs {}",
        rms(&ff),
        rms(&plain)
    );
}

#[test]
fn evaluate_sslkf_is_ten_times_quieter_at_1_1_omega_min() {
    // ωmin = 2π/(2^16·T) = 0.63917 rad/s; 1.1·ωmin = 0.70309 rad/s = 6.7141 r/min.
    let omega_min = core::f64::consts::TAU / (65_536.0 * 150e-6);
    let rpm = format!("{}", 1.1 * omega_min * 60.0 / core::f64::consts::TAU);
    let v = json(&refs(&with(
        &BELLINI,
        &[
            "--profile",
            "constant",
            "--speed-rpm",
            &rpm,
            "--duration-ms",
            "1000",
            "--filters",
            "sslkf,m-method",
        ],
    )));
    let (n_k, _, _) = metrics(&v, "sslkf");
    let (n_m, _, _) = metrics(&v, "m-method");
    assert!(n_k * 10.0 <= n_m, "noise {n_k} vs {n_m}");
}

/// Wang & Wan Fig. 2–3's run: 96 → 420 r/min.
fn wang_speed_change(filters: &str) -> serde_json::Value {
    json(&refs(&with(
        &WANG,
        &[
            "--profile",
            "speed-change",
            "--from-rpm",
            "96",
            "--speed-rpm",
            "420",
            "--accel",
            "1000",
            "--duration-ms",
            "200",
            "--filters",
            filters,
        ],
    )))
}

/// Wang & Wan's SDKF written again from the paper, in f64, independently of
/// `src/filter/sdkf.rs`: eq. 1 on the counts (u = counts per period), eq. 6,
/// Q constant or by eq. 7 clamped to [1, 20] with λ²T² = 10²·0.1² (time in
/// ms), γ·(ω/50)² (ω per unit of 3000 r/min = 50 u), R = 5; and the PLL of
/// eq. 11 with kp = 0.9, ki = 0.5, T = τ = 0.1 ms. Returns (speed rad/s,
/// acceleration rad/s²) per sample. 10 000 counts/rev, 100 µs.
fn paper_sdkf(counts: &[f64], q_const: Option<f64>) -> (Vec<f64>, Vec<f64>) {
    let u = core::f64::consts::TAU / (10_000.0 * 100e-6);
    let (r, t, kp, ki) = (5.0, 0.1, 0.9, 0.5);
    let c = 1.0 - (-1.0f64).exp();
    let (mut w, mut p) = (0.0, r);
    let (mut w_pll, mut alpha, mut alpha_f, mut e_prev) = (0.0, 0.0, 0.0, 0.0);
    let mut last = 0.0;
    let mut out = (Vec::new(), Vec::new());
    for &count in counts {
        let m = count - last;
        last = count;
        let gamma = m - w;
        let q = q_const.unwrap_or_else(|| {
            (10.0f64 * 10.0 * t * t * gamma * gamma * (-(m / 50.0).powi(2)).exp()).clamp(1.0, 20.0)
        });
        let pp = p + q;
        let g = pp / (pp + r);
        w += g * gamma;
        p = (1.0 - g) * pp;
        let e = w - w_pll;
        alpha += (kp + ki * t) * e - kp * e_prev;
        e_prev = e;
        alpha_f += c * (alpha - alpha_f);
        w_pll += t * alpha_f;
        out.0.push(w * u);
        out.1.push(alpha * u / 1e-3);
    }
    out
}

#[test]
fn evaluate_sdkf_defaults_are_the_papers_filter() {
    // `sdkf` and `sdkf:q=const` with their defaults are the paper's filters
    // (R = 5, Q ∈ [1, 20] / Q = 10, kp = 0.9, ki = 0.5, τ = 100 µs), sample
    // by sample, on the 96 → 420 r/min run.
    let args = with(
        &WANG,
        &[
            "--profile",
            "speed-change",
            "--from-rpm",
            "96",
            "--speed-rpm",
            "420",
            "--accel",
            "1000",
            "--duration-ms",
            "200",
            "--filters",
            "sdkf,sdkf:q=const",
        ],
    );
    let (header, rows) = csv(&refs(&args));
    let counts = column(&header, &rows, "count");
    for (name, q) in [("sdkf", None), ("sdkf:q=const", Some(10.0))] {
        let (w, a) = paper_sdkf(&counts, q);
        let got_w = column(&header, &rows, &format!("{name}.velocity"));
        let got_a = column(&header, &rows, &format!("{name}.acceleration"));
        for k in 0..counts.len() {
            assert!(
                (got_w[k] - w[k]).abs() < 1e-3,
                "{name} k={k}: speed {} vs {}",
                got_w[k],
                w[k]
            );
            assert!(
                (got_a[k] - a[k]).abs() < 1.0 + 1e-4 * a[k].abs(),
                "{name} k={k}: acceleration {} vs {}",
                got_a[k],
                a[k]
            );
        }
    }
}

#[test]
fn evaluate_sdkf_adaptive_vs_constant_q() {
    // Wang & Wan Figs. 2 b and 3: adaptive Q (λ = 10, γ = 1, Q ∈ [1, 20]) is
    // smoother than constant Q = 10 (R = 5 both), with almost no delay.
    // Measured: noise 0.448 vs 1.071 rad/s, lag 0.2 vs 0.1 ms. Both are
    // filters: clearly quieter than the M-method (1.687 rad/s). A filter
    // stuck at gain 1 is the M-method and fails every comparison here.
    let v = wang_speed_change("sdkf,sdkf:q=const,m-method");
    let (n_a, lag_a, _) = metrics(&v, "sdkf");
    let (n_c, lag_c, _) = metrics(&v, "sdkf:q=const");
    let (n_m, _, _) = metrics(&v, "m-method");
    assert!(n_a < 0.6 * n_c, "noise {n_a} vs {n_c}");
    assert!(n_c < 0.8 * n_m, "noise {n_c} vs the M-method's {n_m}");
    assert!(lag_a <= lag_c + 100e-6 + 1e-12, "lags {lag_a} vs {lag_c}");
}

/// (velocity_noise_rms, acceleration_rms_error) of `filters` on `profile` at 600 r/min, 1 Hz, 1 s.
fn wang_sine(profile: &str, filters: &str) -> serde_json::Value {
    json(&refs(&with(
        &WANG,
        &[
            "--profile",
            profile,
            "--speed-rpm",
            "600",
            "--freq-hz",
            "1",
            "--duration-ms",
            "1000",
            "--filters",
            filters,
        ],
    )))
}

#[test]
fn evaluate_sdkf_pll_acceleration_vs_differentiation_on_a_sine() {
    // Wang & Wan Fig. 5: 600 sin(2πt) r/min, the PLL's acceleration against
    // the paper's baseline, differentiating the same SDKF's speed. Measured:
    // RMS error 677 vs 10 644 rad/s² (15.7×). A PLL that differentiates its
    // reference is that baseline and fails here.
    let v = wang_sine("sine", "sdkf,sdkf:accel=diff");
    let (n_pll, _, a_pll) = metrics(&v, "sdkf");
    let (n_diff, _, a_diff) = metrics(&v, "sdkf:accel=diff");
    assert!(a_pll < 0.2 * a_diff, "{a_pll} vs {a_diff}");
    // The same speed estimate: only the acceleration differs.
    assert_eq!(n_pll, n_diff);
}

#[test]
fn evaluate_sdkf_pll_vs_differentiation_on_the_irregular_sine() {
    // Wang & Wan Fig. 5: on an irregular sine differentiation has "obvious
    // noise and glitches", the PLL less. Measured: 694 vs 10 961 rad/s².
    let v = wang_sine("irregular-sine", "sdkf,sdkf:accel=diff");
    let (_, _, a_pll) = metrics(&v, "sdkf");
    let (_, _, a_diff) = metrics(&v, "sdkf:accel=diff");
    assert!(a_pll < 0.2 * a_diff, "{a_pll} vs {a_diff}");
}

#[test]
fn evaluate_sdkf_step_of_fig6() {
    // Wang & Wan Fig. 6: a 0 → 500 r/min step. Adaptive Q is smoother than
    // constant Q = 10 and reaches the step as fast (it raises Q to 20 there);
    // the PLL's acceleration is smoother than differentiation. Measured over
    // the run: speed noise 0.744 vs 1.753 rad/s; acceleration RMS error 3 539
    // vs 15 258 rad/s² (differentiating the same SDKF).
    let v = json(&refs(&with(
        &WANG,
        &[
            "--profile",
            "step",
            "--speed-rpm",
            "500",
            "--duration-ms",
            "200",
            "--filters",
            "sdkf,sdkf:q=const,sdkf:accel=diff,sdkf:q=const:qc=1",
        ],
    )));
    let (n_a, lag_a, a_pll) = metrics(&v, "sdkf");
    let (n_c, lag_c, _) = metrics(&v, "sdkf:q=const");
    let (_, _, a_diff) = metrics(&v, "sdkf:accel=diff");
    let (n_1, _, _) = metrics(&v, "sdkf:q=const:qc=1");
    assert!(n_a < 0.6 * n_c, "noise {n_a} vs {n_c}");
    assert!(lag_a <= lag_c, "lags {lag_a} vs {lag_c}");
    // Adaptation, not just a small Q: a constant Q = 1 is slower through the step.
    assert!(n_a < 0.9 * n_1, "noise {n_a} vs constant Q = 1: {n_1}");
    assert!(a_pll < 0.5 * a_diff, "{a_pll} vs {a_diff}");
}

#[test]
fn evaluate_plot_is_a_png_of_the_expected_size() {
    let dir = Scratch::new("eval-plot");
    let path = dir.join("ramp.png");
    let out = evaluate(&[
        "--profile",
        "ramp",
        "--samples",
        "2000",
        "--filters",
        "m-method,iir:tau=2",
        "--plot",
        path.to_str().unwrap(),
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let file = std::fs::File::open(&path).unwrap();
    assert!(file.metadata().unwrap().len() > 10_000);
    let decoder = png::Decoder::new(file);
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!((info.width, info.height), (1400, 1000));
    // Not a blank image: some pixels are not white.
    assert!(buf.iter().any(|&b| b < 200));
}

fn fails_with(args: &[&str], needle: &str) {
    let out = evaluate(args);
    assert!(!out.status.success(), "{args:?} should fail");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.trim_end().lines().count(), 1, "one line: {err}");
    assert!(err.contains(needle), "{err:?} should name {needle}");
}

#[test]
fn evaluate_unknown_filter_fails() {
    fails_with(&["--filters", "kalman"], "unknown filter `kalman`");
}

#[test]
fn evaluate_malformed_spec_fails() {
    fails_with(&["--filters", "iir:tau"], "malformed filter spec");
}

#[test]
fn evaluate_bad_period_fails() {
    fails_with(&["--period-us", "0"], "--period-us");
    fails_with(&["--period-us=-5"], "--period-us");
    fails_with(&["--period-us", "NaN"], "--period-us");
    fails_with(&["--period-us", "inf"], "--period-us");
}

#[test]
fn evaluate_zero_counts_per_rev_fails() {
    fails_with(&["--counts-per-rev", "0"], "--counts-per-rev");
}

#[test]
fn evaluate_speed_above_omega_max_fails() {
    fails_with(
        &[
            "--profile",
            "constant",
            "--speed-rpm",
            "7000",
            "--filters",
            "m-method",
        ],
        "--omega-max-rpm",
    );
    fails_with(
        &[
            "--profile",
            "ramp",
            "--accel",
            "1000000",
            "--filters",
            "m-method",
        ],
        "--omega-max-rpm",
    );
}

#[test]
fn evaluate_non_positive_samples_or_duration_fails() {
    fails_with(&["--samples", "0"], "--samples");
    fails_with(&["--duration-ms", "0"], "--duration-ms");
    fails_with(&["--duration-ms=-1"], "--duration-ms");
}

/// `evaluate ARGS` under a virtual-memory limit of `kib` KiB (`ulimit -v`).
fn evaluate_limited(kib: u64, args: &[&str]) -> Output {
    Command::new("sh")
        .arg("-c")
        .arg(format!("ulimit -v {kib} && exec \"$0\" evaluate \"$@\""))
        .arg(env!("CARGO_BIN_EXE_encoder-estimator"))
        .args(args)
        .output()
        .expect("sh runs")
}

#[test]
fn evaluate_run_too_long_for_memory_fails() {
    // Before: `capacity overflow` (a panic, exit 101). 24 bytes a sample
    // (two f64 truths, two f32 estimates): 2^64 − 1 samples are 4·10^11 GiB.
    let out = evaluate(&[
        "--profile",
        "constant",
        "--samples",
        "18446744073709551615",
        "--filters",
        "m-method",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert_eq!(err.trim_end().lines().count(), 1, "one line: {err}");
    assert!(
        err.contains("cannot hold 18446744073709551615 samples") && err.contains("--samples"),
        "{err}"
    );
    // Before: `memory allocation of 2400000000 bytes failed`, SIGABRT. 10^8
    // samples of one filter are 2.4·10^9 bytes (2.2 GiB), beyond a 1.5 GiB limit.
    let out = evaluate_limited(
        1_500_000,
        &[
            "--profile",
            "constant",
            "--samples",
            "100000000",
            "--filters",
            "m-method",
        ],
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("cannot hold 100000000 samples in memory (about 2.2 GiB"),
        "{err}"
    );
    // The same through --duration-ms: 10^9 ms at 150 µs are 6.7·10^9 samples.
    let out = evaluate_limited(
        1_500_000,
        &[
            "--profile",
            "constant",
            "--duration-ms",
            "1e9",
            "--filters",
            "m-method",
        ],
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("cannot hold 6666666667 samples") && err.contains("--duration-ms"),
        "{err}"
    );
}

#[test]
fn evaluate_output_files_are_checked_before_the_run() {
    let dir = Scratch::new("eval-outputs");
    let csv = dir.join("run.csv");
    let csv_s = csv.to_str().unwrap();
    let quick = [
        "--profile",
        "ramp",
        "--samples",
        "300",
        "--filters",
        "m-method",
    ];
    // One file for both: before, the PNG silently replaced the CSV.
    let same = dir.join("same.png");
    std::fs::write(&same, "kept").unwrap();
    let same_s = same.to_str().unwrap();
    let other = format!("{}/./same.png", dir.display());
    for (c, p) in [(same_s, same_s), (other.as_str(), same_s)] {
        let args = [&quick[..], &["--csv", c, "--plot", p]].concat();
        fails_with(&args, "are the same file");
        fails_with(&args, "--csv");
        fails_with(&args, "--plot");
    }
    assert_eq!(std::fs::read_to_string(&same).unwrap(), "kept");
    // A format the plot cannot be written in: refused before anything is
    // written (before: the run, the CSV, then a Debug dump and no results).
    for (name, why) in [
        ("q.jpeg2", "ending in `.jpeg2`"),
        ("q", "without an extension"),
    ] {
        let p = dir.join(name);
        let args = [&quick[..], &["--csv", csv_s, "--plot", p.to_str().unwrap()]].concat();
        fails_with(&args, why);
        fails_with(&args, "--plot");
        assert!(!csv.exists() && !p.exists());
    }
    // Every format the help names is written, the table printed.
    for ext in ["png", "JPG", "jpeg", "bmp"] {
        let p = dir.join(format!("q.{ext}"));
        let out = evaluate(&[&quick[..], &["--plot", p.to_str().unwrap()]].concat());
        assert!(
            out.status.success(),
            "{ext}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(String::from_utf8_lossy(&out.stdout).starts_with("profile ramp, 300 samples"));
        assert!(std::fs::metadata(&p).unwrap().len() > 1000, "{ext}");
    }
    // A write error names the flag and the file (before: the bare OS error).
    fails_with(
        &[&quick[..], &["--csv", "/dev/full"]].concat(),
        "--csv /dev/full: cannot write: ",
    );
}

#[test]
fn evaluate_bad_freq_fails() {
    fails_with(&["--profile", "sine", "--freq-hz", "0"], "--freq-hz");
    fails_with(&["--profile", "sine", "--freq-hz", "nan"], "--freq-hz");
}

// ---- --replay ----

/// [`write_recording`] of one axis turning `per_frame` counts a frame, ă 0,
/// every frame on time at 150 µs.
fn steady_recording(path: &std::path::Path, frames: u64, per_frame: i32) {
    let count = move |k: u64, _| per_frame * k as i32;
    write_recording(path, frames, 1, 150_000, count, 0.0, on_time(150_000));
}

/// Writes a samples recording (HUMANREADABLE) of `frames` frames of `axes`
/// axes, one every `period_ns` (sequence 1, 2, …), frame k's axis a at count
/// `count(k, a)` with ă = `accel` rad/s²; record k is stamped `stamp_ms(k)`.
fn write_recording(
    path: &std::path::Path,
    frames: u64,
    axes: usize,
    period_ns: u64,
    count: impl Fn(u64, usize) -> i32,
    accel: f32,
    stamp_ms: impl Fn(u64) -> u64,
) {
    let rep = encoder_estimator::record::Representation::HumanReadable;
    write_recording_as(rep, path, frames, axes, period_ns, count, accel, stamp_ms);
}

/// [`write_recording`] in representation `rep`.
#[allow(clippy::too_many_arguments)]
fn write_recording_as(
    rep: encoder_estimator::record::Representation,
    path: &std::path::Path,
    frames: u64,
    axes: usize,
    period_ns: u64,
    count: impl Fn(u64, usize) -> i32,
    accel: f32,
    stamp_ms: impl Fn(u64) -> u64,
) {
    use encoder_estimator::ipc::abi::{ABI_VERSION, AxisSample, SampleHeader};
    use encoder_estimator::record::{RecordWriter, sample_header_bytes, samples_bytes};
    let types = crate::util::sample_types();
    let system = vec![0x5au8; types.system_header.size()];
    let mut w =
        RecordWriter::create(path, "encoder-estimator/evaluate/samples", types, rep).unwrap();
    for k in 0..frames {
        let h = SampleHeader {
            sequence: 1 + k,
            sample_time_ns: 1_000_000_000 + k * period_ns,
            axis_count: axes as u32,
            flags: 0,
            abi_version: ABI_VERSION,
            reserved: 0,
        };
        let s: Vec<AxisSample> = (0..axes)
            .map(|a| AxisSample {
                count: count(k, a),
                expected_accel: accel,
                edge_age_ns: u32::MAX,
                reserved: 0,
            })
            .collect();
        w.write(
            std::time::Duration::from_millis(stamp_ms(k)),
            &system,
            &sample_header_bytes(&h),
            &samples_bytes(&s),
        )
        .unwrap();
    }
}

/// Milliseconds since the first frame of a frame at `period_ns`.
fn on_time(period_ns: u64) -> impl Fn(u64) -> u64 {
    move |k| k * period_ns / 1_000_000
}

/// `evaluate --replay FILE ARGS --csv -`: the header and the rows, as text
/// (`reference_velocity` is empty near the ends).
fn replay_csv(file: &std::path::Path, args: &[&str]) -> (Vec<String>, Vec<Vec<String>>) {
    let mut all = vec!["--replay", file.to_str().unwrap()];
    all.extend_from_slice(args);
    all.extend(["--csv", "-"]);
    let out = evaluate(&all);
    assert!(
        out.status.success(),
        "evaluate {all:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let mut lines = text
        .lines()
        .map(|l| l.split(',').map(str::to_owned).collect());
    let header = lines.next().expect("a header");
    (header, lines.collect())
}

/// The column `name` of a replay CSV, as numbers (`None` where empty).
fn replay_column(header: &[String], rows: &[Vec<String>], name: &str) -> Vec<Option<f64>> {
    let i = header
        .iter()
        .position(|h| h == name)
        .unwrap_or_else(|| panic!("no column {name} in {header:?}"));
    rows.iter().map(|r| r[i].parse().ok()).collect()
}

#[test]
fn evaluate_replay_takes_the_encoder_from_counts_per_rev() {
    // Before: the paper's 8192 counts/rev whatever --counts-per-rev said.
    // A 4096-count encoder turning at 50 rad/s, sampled every 150 µs
    // (4.89 counts a period).
    let dir = Scratch::new("eval-replay-cpr");
    let file = dir.join("samples.iox2");
    let (omega, t, cpr) = (50.0, 150e-6, 4096.0);
    let count = |k: u64| (omega * k as f64 * t * cpr / core::f64::consts::TAU).floor() as i32;
    write_recording(
        &file,
        600,
        1,
        150_000,
        |k, _| count(k),
        0.0,
        on_time(150_000),
    );
    let (h4, r4) = replay_csv(
        &file,
        &["--counts-per-rev", "4096", "--filters", "m-method,sslkf"],
    );
    let (h8, r8) = replay_csv(&file, &["--filters", "m-method,sslkf"]);
    assert_eq!(r4.len(), r8.len());
    // A count is 2π/4096 rad against 2π/8192: the position-linear M-method
    // and the reference are twice as fast: the reference (f64, a power of two
    // scales without rounding) exactly, the M-method's f32 within a few ulps.
    for (name, ulps) in [("reference_velocity", 0.0), ("m-method.velocity", 4.0)] {
        let (a, b) = (replay_column(&h4, &r4, name), replay_column(&h8, &r8, name));
        assert!(a.iter().filter(|v| v.is_some()).count() > 500, "{name}");
        for (k, (a, b)) in a.iter().zip(&b).enumerate() {
            let (Some(a), Some(b)) = (a, b) else {
                assert_eq!(a.is_some(), b.is_some(), "{name}, row {k}");
                continue;
            };
            let tolerance = ulps * f64::from(f32::EPSILON) * a.abs();
            assert!(
                (a - 2.0 * b).abs() <= tolerance,
                "{name}, row {k}: {a} vs 2 × {b}"
            );
        }
    }
    // With the right encoder the estimates are the true 50 rad/s: the
    // M-method's mean over the last 500 frames is the count advance over
    // them (within a count: 2π/4096/(500 T) = 0.02 rad/s), the SSLKF tracks it.
    let mean = |v: &[Option<f64>]| v.iter().map(|x| x.unwrap()).sum::<f64>() / v.len() as f64;
    let m4 = replay_column(&h4, &r4, "m-method.velocity");
    let m8 = replay_column(&h8, &r8, "m-method.velocity");
    let (m4, m8) = (mean(&m4[m4.len() - 500..]), mean(&m8[m8.len() - 500..]));
    assert!(
        (m4 - omega).abs() < 0.03,
        "M-method at 4096 counts/rev: {m4}"
    );
    assert!(
        (m8 - omega / 2.0).abs() < 0.03,
        "M-method at 8192 counts/rev: {m8}"
    );
    let s4 = replay_column(&h4, &r4, "sslkf.velocity");
    let s4 = mean(&s4[s4.len() - 500..]);
    assert!((s4 - omega).abs() < 0.1, "sslkf at 4096 counts/rev: {s4}");
}

#[test]
fn evaluate_replay_takes_the_limits_from_omega_max_and_accel_max() {
    // As `serve` with these limits: a count step beyond 1.5·ωmax·T (in counts)
    // + 2 is a jump, an ă beyond --accel-max is clamped; both flagged per axis.
    // 60 r/min at 150 µs on 8192 counts/rev is 1.2288 counts a period:
    // ceil(1.5 · 1.2288) + 2 = 4 counts, so 5 counts a period jump; the
    // default 6000 r/min allows 187.
    const COUNT_JUMP: u32 = 1 << 1;
    const INVALID_INPUT: u32 = 1 << 3;
    let dir = Scratch::new("eval-replay-limits");
    let file = dir.join("samples.iox2");
    write_recording(
        &file,
        200,
        1,
        150_000,
        |k, _| 5 * k as i32,
        30_000.0,
        on_time(150_000),
    );
    let flags = |args: &[&str]| -> Vec<u32> {
        let mut all = vec!["--filters", "sslkf"];
        all.extend_from_slice(args);
        let (h, r) = replay_csv(&file, &all);
        replay_column(&h, &r, "sslkf.status")
            .iter()
            .map(|s| s.unwrap() as u32)
            .collect()
    };
    let all_rows = |v: &[u32], bit: u32| v[1..].iter().all(|s| s & bit != 0);
    let no_row = |v: &[u32], bit: u32| v.iter().all(|s| s & bit == 0);
    let default = flags(&[]);
    assert!(
        no_row(&default, COUNT_JUMP) && no_row(&default, INVALID_INPUT),
        "{default:?}"
    );
    let slow = flags(&["--omega-max-rpm", "60"]);
    assert!(
        all_rows(&slow, COUNT_JUMP) && no_row(&slow, INVALID_INPUT),
        "{slow:?}"
    );
    let weak = flags(&["--accel-max", "20000"]);
    assert!(
        all_rows(&weak, INVALID_INPUT) && no_row(&weak, COUNT_JUMP),
        "{weak:?}"
    );
    // A value the drive cannot have is refused as for a simulation.
    let f = file.to_str().unwrap();
    fails_with(
        &["--replay", f, "--counts-per-rev", "0"],
        "--counts-per-rev must be at least 1",
    );
    fails_with(
        &["--replay", f, "--omega-max-rpm", "0"],
        "--omega-max-rpm must be",
    );
    fails_with(
        &["--replay", f, "--accel-max", "nan"],
        "--accel-max must be",
    );
}

#[test]
fn evaluate_replay_refuses_the_simulation_flags() {
    // Before: accepted and silently ignored (only --profile was refused).
    let dir = Scratch::new("eval-replay-sim");
    let file = dir.join("samples.iox2");
    steady_recording(&file, 60, 1);
    let f = file.to_str().unwrap();
    for (flag, value) in [
        ("--profile", "sine"),
        ("--speed-rpm", "100"),
        ("--accel", "5"),
        ("--freq-hz", "2"),
        ("--from-rpm", "1"),
        ("--samples", "10"),
        ("--duration-ms", "5"),
        ("--edge-clock-mhz", "0"),
    ] {
        let out = evaluate(&["--replay", f, flag, value]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{flag}: {err}");
        assert!(
            err.contains("cannot be used with") && err.contains(flag) && err.contains("--replay"),
            "{flag}: {err}"
        );
    }
}

#[test]
fn evaluate_replay_of_a_recording_too_short_for_the_reference_fails() {
    // The reference at frame k is (θ(k+25) − θ(k−25))/(t(k+25) − t(k−25)):
    // it needs 2·25 + 1 = 51 frames. Before: NaN metrics (JSON null), exit 0.
    let dir = Scratch::new("eval-replay-short");
    for frames in [2u64, 5, 50] {
        let file = dir.join(format!("{frames}.iox2"));
        steady_recording(&file, frames, 3);
        let args = ["--replay", file.to_str().unwrap(), "--json"];
        fails_with(
            &args,
            &format!("{frames} frames recorded; the metrics need at least 51"),
        );
    }
    let file = dir.join("51.iox2");
    steady_recording(&file, 51, 3);
    let out = evaluate(&["--replay", file.to_str().unwrap(), "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["frames"], 51);
    let f = &v["filters"][0];
    for k in ["velocity_noise_rms", "velocity_rms_vs_reference", "lag_s"] {
        assert!(f[k].as_f64().is_some_and(f64::is_finite), "{k}: {f}");
    }
}

#[test]
fn evaluate_replay_of_a_recording_back_in_time_is_refused_as_not_a_record_file() {
    // iceoryx2's reader refuses records stamped earlier than the one before;
    // before, the validator let them through and the error was
    // `corrupted record (CorruptedTimeline)`. Now it is the one line of every
    // other malformed file, naming the record.
    use encoder_estimator::record::Representation;
    let dir = Scratch::new("eval-replay-reversed");
    // HUMANREADABLE, 100 frames 1 ms apart, records in reverse order:
    // record 0 is stamped 99 ms, record 1 98 ms.
    let forward = dir.join("forward.iox2");
    write_recording(&forward, 100, 1, 1_000_000, |k, _| k as i32, 0.0, |k| k);
    let text = std::fs::read_to_string(&forward).unwrap();
    let marker = "### Recorded Data Start ###\n";
    let (head, body) = text.split_once(marker).unwrap();
    let records: Vec<&str> = body
        .split("\n\n")
        .filter(|r| !r.trim().is_empty())
        .collect();
    assert_eq!(records.len(), 100);
    assert!(records[99].starts_with("time:     99\n"));
    let reversed: Vec<&str> = records.into_iter().rev().collect();
    let human = dir.join("reversed.iox2");
    std::fs::write(
        &human,
        format!("{head}{marker}{}\n\n", reversed.join("\n\n")),
    )
    .unwrap();
    // IOX2DUMP: the first record's timestamp (the 8 bytes after the header)
    // set to 1000 ms, after the 1 ms of record 1.
    let dump = dir.join("dump.iox2");
    write_recording_as(
        Representation::Iox2Dump,
        &dump,
        100,
        1,
        1_000_000,
        |k, _| k as i32,
        0.0,
        |k| k,
    );
    let mut bytes = std::fs::read(&dump).unwrap();
    let h = size_of::<iceoryx2_userland_record_and_replay::record_header::RecordHeader>();
    assert_eq!(bytes[h..h + 8], 0u64.to_le_bytes());
    bytes[h..h + 8].copy_from_slice(&1000u64.to_le_bytes());
    std::fs::write(&dump, &bytes).unwrap();
    for (file, why) in [
        (
            &human,
            "record 1 is stamped 98 ms, before the 99 ms of the record before it",
        ),
        (
            &dump,
            "record 1 is stamped 1 ms, before the 1000 ms of the record before it",
        ),
    ] {
        let f = file.to_str().unwrap();
        let args = ["--replay", f];
        fails_with(
            &args,
            &format!("{f}: not an iceoryx2 record file of this build: {why}"),
        );
        let err = String::from_utf8_lossy(&evaluate(&args).stderr).into_owned();
        assert!(!err.contains("CorruptedTimeline"), "{err}");
    }
    // The forward file is read.
    let out = evaluate(&["--replay", forward.to_str().unwrap(), "--json"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn evaluate_replay_does_not_overwrite_its_recording() {
    // Before: `--csv` the recording's own path replaced it by the CSV.
    let dir = Scratch::new("eval-replay-self");
    let file = dir.join("samples.png");
    steady_recording(&file, 60, 1);
    let before = std::fs::read(&file).unwrap();
    let f = file.to_str().unwrap();
    let other = format!("{}/./samples.png", dir.display());
    fails_with(&["--replay", f, "--csv", f], "--csv");
    fails_with(
        &["--replay", f, "--csv", &other],
        "is the --replay recording",
    );
    fails_with(&["--replay", f, "--plot", f], "--plot");
    fails_with(
        &["--replay", f, "--plot", &other],
        "is the --replay recording",
    );
    assert_eq!(std::fs::read(&file).unwrap(), before);
}
