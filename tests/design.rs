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
