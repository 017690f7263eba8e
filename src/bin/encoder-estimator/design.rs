//! The `design` command: print the SSLKF gain design (pole placement or
//! Riccati) and its fixed-point scaling, as a table or one JSON object.

use crate::cli::DesignArgs;
use core::f64::consts::TAU;
use encoder_estimator::design::{Complex, SslkfDesign};
use encoder_estimator::filter::AxisConfig;
use encoder_estimator::filter::spec::{RiccatiParams, SslkfParams};
use serde_json::json;

/// Run `design`.
pub fn run(args: &DesignArgs) -> anyhow::Result<()> {
    let riccati = [args.q_theta, args.q_omega, args.q_eps, args.r]
        .iter()
        .any(Option::is_some)
        .then(|| RiccatiParams {
            q_theta: args.q_theta.unwrap_or(0.0),
            q_omega: args.q_omega.unwrap_or(0.0),
            q_eps: args.q_eps.unwrap_or(0.0),
            r: args.r.unwrap_or(1.0),
        });
    let params = SslkfParams {
        p0: args.p0,
        w: args.w,
        phi_deg: args.phi_deg,
        riccati,
    };
    let axis = AxisConfig {
        counts_per_rev: args.counts_per_rev,
        period_s: args.period_us * 1e-6,
        omega_max: args.omega_max_rpm * TAU / 60.0,
        accel_max: args.accel_max,
    };
    let d = SslkfDesign::new(&params, &axis)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&to_json(&d, &params))?);
    } else {
        print_table(&d, &params);
    }
    Ok(())
}

fn pole_json(p: &Complex<f64>) -> serde_json::Value {
    json!({ "re": p.re, "im": p.im, "abs": p.norm() })
}

fn to_json(d: &SslkfDesign, p: &SslkfParams) -> serde_json::Value {
    let s = &d.scaling;
    json!({
        "design": d.method.name(),
        "period_s": d.axis.period_s,
        "counts_per_rev": d.axis.counts_per_rev,
        "omega_max": d.axis.omega_max,
        "accel_max": d.axis.accel_max,
        "p0": p.riccati.is_none().then_some(p.p0),
        "w": p.riccati.is_none().then_some(p.w),
        "phi_deg": p.riccati.is_none().then_some(p.phi_deg),
        "riccati": p.riccati.map(|q| json!({
            "q_theta": q.q_theta, "q_omega": q.q_omega, "q_eps": q.q_eps, "r": q.r
        })),
        "g": d.gains.g,
        "l": d.gains.l,
        "c": d.gains.c,
        "poles": d.gains.poles.iter().map(pole_json).collect::<Vec<_>>(),
        "placed": d.gains.placed.map(|pp| json!({
            "rho0": pp.rho0, "rho1": pp.rho1, "varphi": pp.varphi
        })),
        "k_omega": s.k_omega,
        "k_a": s.k_a,
        "k_shifts": [s.k1_shift(), s.k2_shift(), s.k3_shift()],
        "s_theta": s.s_theta,
        "s_omega": s.s_omega,
        "s_a": s.s_a,
        "omega_min": s.omega_min,
        "a_min": s.a_min,
        "g_star": d.g_star,
        "g_fixed": d.g_fixed.iter().map(|g| json!({
            "mantissa": g.mantissa, "shift": g.shift, "value": g.value()
        })).collect::<Vec<_>>(),
        "poles_fixed": d.gains_fixed.poles.iter().map(pole_json).collect::<Vec<_>>(),
    })
}

fn fmt_pole(p: &Complex<f64>) -> String {
    format!("{:+.9} {:+.9}j   |λ| = {:.9}", p.re, p.im, p.norm())
}

fn print_table(d: &SslkfDesign, p: &SslkfParams) {
    let s = &d.scaling;
    let a = &d.axis;
    println!("SSLKF design ({})", d.method.name());
    println!(
        "  axis     T = {} µs, {} counts/rev, ωmax = {:.3} rad/s, amax = {} rad/s²",
        a.period_s * 1e6,
        a.counts_per_rev,
        a.omega_max,
        a.accel_max
    );
    match &p.riccati {
        None => println!(
            "  poles    p0 = {} rad/s, w = {} rad/s, φ = {}°",
            p.p0, p.w, p.phi_deg
        ),
        Some(q) => println!(
            "  noise    Q = diag({}, {}, {}), r = {}",
            q.q_theta, q.q_omega, q.q_eps, q.r
        ),
    }
    println!("gains (eq. 10)");
    for (i, name) in ["g1", "g2", "g3"].iter().enumerate() {
        println!(
            "  {name} = {:<18.9}  l{} = {:<18.9}  c{} = {:.9}",
            d.gains.g[i],
            i + 1,
            d.gains.l[i],
            i,
            d.gains.c[i]
        );
    }
    println!("poles of Â = A(I − g cᵀ)");
    for pole in &d.gains.poles {
        println!("  {}", fmt_pole(pole));
    }
    if let Some(pp) = d.gains.placed {
        println!(
            "  placed   ρ0 = {:.9}, ρ1·e^(±jϕ) with ρ1 = {:.9}, ϕ = {:.9} rad",
            pp.rho0, pp.rho1, pp.varphi
        );
    }
    println!("fixed-point scaling (eqs. 14–18)");
    println!(
        "  kω = {}, ka = {};  k1 = 2^-{}, k2 = 2^-{}, k3 = 2^-{}",
        s.k_omega,
        s.k_a,
        s.k1_shift(),
        s.k2_shift(),
        s.k3_shift()
    );
    println!(
        "  Sθ = {:.6e} rad, Sω = {:.6e} rad/s, Sa = {:.6e} rad/s²  (ωmin = {:.6} rad/s, amin = {:.3} rad/s²)",
        s.s_theta, s.s_omega, s.s_a, s.omega_min, s.a_min
    );
    println!("scaled gains (eq. 20)");
    for (i, (gs, gf)) in d.g_star.iter().zip(&d.g_fixed).enumerate() {
        println!(
            "  g{}* = {:<14.8}  = {:>6}·2^-{:<2}  = {:.8}",
            i + 1,
            gs,
            gf.mantissa,
            gf.shift,
            gf.value()
        );
    }
    println!("poles with the fixed-point gains");
    for pole in &d.gains_fixed.poles {
        println!("  {}", fmt_pole(pole));
    }
}
