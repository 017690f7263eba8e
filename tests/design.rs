//! `design` through the real binary: the JSON contract and Bellini §5's numbers.

use std::process::Command;

use crate::util::bin;

fn design(args: &[&str]) -> std::process::Output {
    Command::new(bin())
        .arg("design")
        .args(args)
        .output()
        .unwrap()
}

fn json(args: &[&str]) -> serde_json::Value {
    let out = design(args);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

fn close(a: f64, b: f64, rel: f64) -> bool {
    (a - b).abs() <= rel * b.abs()
}

/// Bellini et al. §5: T = 150 µs, p0 = w = 1000, φ = 40°, 8192 counts/rev,
/// 6000 r/min, 50 000 rad/s² — the defaults.
#[test]
fn design_defaults_reproduce_the_paper_works() {
    let sut = json(&["--json"]);
    assert_eq!(sut["k_omega"], 5);
    assert_eq!(sut["k_a"], 6);
    let g: Vec<f64> = sut["g"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    // The paper's digits: 0.31601, 315.106, 124212.
    assert!(
        close(g[0], 0.31601, 5e-5) && close(g[1], 315.106, 5e-6) && close(g[2], 124212.0, 5e-6),
        "{g:?}"
    );
    let gs: Vec<f64> = sut["g_star"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert!(
        close(gs[0], 0.31601, 5e-5) && close(gs[1], 1.5125, 5e-5) && close(gs[2], 5.7237, 5e-5),
        "{gs:?}"
    );
    let fixed: Vec<(i64, i64)> = sut["g_fixed"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| {
            (
                v["mantissa"].as_i64().unwrap(),
                v["shift"].as_i64().unwrap(),
            )
        })
        .collect();
    assert_eq!(fixed, [(20710, 16), (24780, 14), (23444, 12)]);
    // Sθ = 2π/2^16, Sω = π/2^20·10^6/150, Sa = π/2^26·10^12/150² (the paper's closed forms).
    let pi = std::f64::consts::PI;
    assert!(close(
        sut["s_theta"].as_f64().unwrap(),
        2.0 * pi / 65536.0,
        1e-12
    ));
    assert!(close(
        sut["s_omega"].as_f64().unwrap(),
        pi / 1048576.0 * 1e6 / 150.0,
        1e-12
    ));
    assert!(close(
        sut["s_a"].as_f64().unwrap(),
        pi / 67108864.0 * 1e12 / 22500.0,
        1e-12
    ));
    // The poles equal ρ0 = e^{−p0T} and ρ1·e^{±jwT sin φ}, ρ1 = e^{−wT cos φ}.
    let t = 150e-6;
    let phi = 40f64.to_radians();
    let rho1 = (-1000.0 * t * phi.cos()).exp();
    let mut want = [
        ((-1000.0 * t).exp(), 0.0),
        (
            rho1 * (1000.0 * t * phi.sin()).cos(),
            rho1 * (1000.0 * t * phi.sin()).sin(),
        ),
        (
            rho1 * (1000.0 * t * phi.sin()).cos(),
            -rho1 * (1000.0 * t * phi.sin()).sin(),
        ),
    ];
    let mut got: Vec<(f64, f64)> = sut["poles"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| (p["re"].as_f64().unwrap(), p["im"].as_f64().unwrap()))
        .collect();
    let key = |p: &(f64, f64)| (p.1 * 1e6).round() as i64;
    got.sort_by_key(key);
    want.sort_by_key(key);
    for (g, w) in got.iter().zip(&want) {
        assert!(
            (g.0 - w.0).abs() < 1e-9 && (g.1 - w.1).abs() < 1e-9,
            "{got:?} vs {want:?}"
        );
    }
}

#[test]
fn design_table_names_the_gains_works() {
    let out = design(&[]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for needle in ["20710", "24780", "23444", "kω = 5", "ka = 6"] {
        assert!(text.contains(needle), "missing {needle}:\n{text}");
    }
}

#[test]
fn design_riccati_flags_select_the_riccati_design_works() {
    let sut = json(&["--q-eps", "1e9", "--r", "1e-8", "--json"]);
    assert_eq!(sut["design"], "riccati");
    for p in sut["poles"].as_array().unwrap() {
        let (re, im) = (p["re"].as_f64().unwrap(), p["im"].as_f64().unwrap());
        assert!(re.hypot(im) < 1.0, "unstable pole {p}");
    }
}

#[test]
fn design_invalid_parameters_fail() {
    let cases: [(&[&str], &str); 6] = [
        (&["--period-us", "0"], "period"),
        (&["--p0=-5"], "p0"),
        (&["--phi-deg", "90"], "phi"),
        (&["--counts-per-rev", "0"], "counts"),
        (&["--omega-max-rpm", "1e12"], "omega_max"),
        (&["--accel-max", "0"], "accel_max"),
    ];
    for (args, needle) in cases {
        let out = design(args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} accepted");
        assert_eq!(err.trim().lines().count(), 1, "{args:?}: {err}");
        assert!(
            err.to_lowercase().contains(&needle.to_lowercase()),
            "{args:?}: {err}"
        );
    }
}

#[test]
fn design_flags_beside_a_spec_that_sets_the_design_fail() {
    // Before, the spec silently won (`sslkf:p0=500 --p0 700` designed 500;
    // `sdkf --p0 500` ignored --p0).
    for (args, needle) in [
        (
            &["--filter", "sslkf:p0=500", "--p0", "700"][..],
            "--p0: the spec `sslkf:p0=500` is the design",
        ),
        (
            &["--filter", "sslkf:edges,w=900", "--phi-deg", "30"],
            "--phi-deg: the spec",
        ),
        (
            &["--filter", "sdkf", "--q-theta", "1"],
            "--q-theta is an SSLKF flag",
        ),
        // A filter design does not cover is refused as such, flags or not.
        (&["--filter", "pll", "--p0", "5"], "design covers sslkf"),
    ] {
        let out = design(args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{args:?}: {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
    }
    // A bare `sslkf` (and `sslkf:edges`) is designed by the flags.
    for filter in ["sslkf", "sslkf:edges"] {
        let sut = json(&["--filter", filter, "--p0", "700", "--json"]);
        let flags = json(&["--p0", "700", "--json"]);
        assert_eq!(sut["g"], flags["g"], "{filter}");
        assert_ne!(sut["g"], json(&["--json"])["g"], "{filter}");
    }
}

/// (re, im) of every entry of a JSON list of poles.
fn poles(v: &serde_json::Value) -> Vec<(f64, f64)> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|p| (p["re"].as_f64().unwrap(), p["im"].as_f64().unwrap()))
        .collect()
}

/// Wang & Wan: R = 5, Q ∈ [1, 20]; kp = 0.9, ki = 0.5, τ = 100 µs at T = 100 µs, time in ms.
#[test]
fn design_sdkf_defaults_are_the_papers_works() {
    let sut = json(&["--filter", "sdkf", "--json"]);
    assert_eq!(sut["r"], 5.0);
    assert_eq!(
        (sut["q_min"].as_f64(), sut["q_max"].as_f64()),
        (Some(1.0), Some(20.0))
    );
    // Steady gain of eq. 6: P⁻ = (Q + √(Q² + 4QR))/2, G = P⁻/(P⁻ + R).
    let g = |q: f64| {
        let p = (q + (q * q + 20.0 * q).sqrt()) / 2.0;
        p / (p + 5.0)
    };
    assert!(close(sut["gain_min"].as_f64().unwrap(), g(1.0), 1e-12));
    assert!(close(sut["gain_max"].as_f64().unwrap(), g(20.0), 1e-12));
    // Every s-pole, as z = e^{sT}, is a root of the loop's characteristic
    // polynomial (z − 1)²(z − (1 − c)) + T·c·z·((kp + ki·T)z − kp), T = 0.1,
    // c = 1 − e^{−1}, written here from eq. 11.
    let (t, kp, ki) = (0.1, 0.9, 0.5);
    let c = 1.0 - (-1.0f64).exp();
    let s = poles(&sut["pll_poles"]);
    assert_eq!(s.len(), 3);
    for &(re, im) in &s {
        let (m, a) = ((re * 100e-6).exp(), im * 100e-6);
        let z = (m * a.cos(), m * a.sin());
        let mul = |x: (f64, f64), y: (f64, f64)| (x.0 * y.0 - x.1 * y.1, x.0 * y.1 + x.1 * y.0);
        let zm1 = (z.0 - 1.0, z.1);
        let lhs = mul(mul(zm1, zm1), (z.0 - (1.0 - c), z.1));
        let inner = ((kp + ki * t) * z.0 - kp, (kp + ki * t) * z.1);
        let rhs = mul(z, inner);
        let res = (lhs.0 + t * c * rhs.0, lhs.1 + t * c * rhs.1);
        assert!(
            res.0.hypot(res.1) < 1e-12,
            "s = {re} + {im}j: residual {res:?}"
        );
    }
    // The dominant pair, by an independent root finder (Durand–Kerner):
    // s = −482.68 ± 569.81j s⁻¹: 118.85 Hz, ζ = 0.6464.
    assert!((sut["pll_natural_hz"].as_f64().unwrap() - 118.851).abs() < 0.01);
    assert!((sut["pll_damping"].as_f64().unwrap() - 0.64636).abs() < 1e-4);
    assert!(
        s.iter()
            .any(|p| (p.0 + 482.68).abs() < 0.01 && (p.1 - 569.81).abs() < 0.01)
    );
}

#[test]
fn design_sdkf_per_period_reading_works() {
    // T = τ = 1 period: the loop near 1.58 kHz with ζ ≈ 0.22 (the same root finder).
    let sut = json(&["--filter", "sdkf:time=periods", "--json"]);
    assert!((sut["pll_natural_hz"].as_f64().unwrap() - 1576.48).abs() < 0.05);
    assert!((sut["pll_damping"].as_f64().unwrap() - 0.21981).abs() < 1e-4);
}

#[test]
fn design_sdkf_constant_and_lifted_q_works() {
    // Q = 10, R = 5: G = √3 − 1 (P⁻ = 5 + 5√3).
    let sut = json(&["--filter", "sdkf:q=const", "--json"]);
    let want = 3f64.sqrt() - 1.0;
    assert!(close(sut["gain_min"].as_f64().unwrap(), want, 1e-12));
    assert!(close(sut["gain_max"].as_f64().unwrap(), want, 1e-12));
    // Bounds lifted: Q ∈ [0, ∞), G ∈ [0, 1]; the unbounded end is null.
    let sut = json(&["--filter", "sdkf:qmin=0,qmax=inf", "--json"]);
    assert_eq!(sut["q_max"], serde_json::Value::Null);
    assert_eq!(
        (sut["gain_min"].as_f64(), sut["gain_max"].as_f64()),
        (Some(0.0), Some(1.0))
    );
}

#[test]
fn design_sdkf_table_names_the_poles_works() {
    let out = design(&["--filter", "sdkf"]);
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for needle in ["SDKF", "R = 5", "118.85", "0.6464"] {
        assert!(text.contains(needle), "missing {needle}:\n{text}");
    }
}

#[test]
fn design_other_filters_fail() {
    for (filter, needle) in [("m-method", "design covers"), ("kalman", "unknown filter")] {
        let out = design(&["--filter", filter]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{filter} accepted");
        assert!(err.contains(needle), "{filter}: {err}");
    }
}
