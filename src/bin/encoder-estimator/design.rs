//! The `design` command: print the SSLKF gain design (pole placement or
//! Riccati) and its fixed-point scaling, or (`--filter sdkf[...]`) the SDKF's
//! steady gain range and its PLL's closed-loop poles, as a table or one JSON
//! object.

use crate::cli::DesignArgs;
use core::f64::consts::TAU;
use encoder_estimator::design::{Complex, SslkfDesign};
use encoder_estimator::filter::sdkf::SdkfDesign;
use encoder_estimator::filter::spec::{
    RiccatiParams, SdkfAccel, SdkfParams, SdkfQ, SdkfTime, SslkfParams,
};
use encoder_estimator::filter::{AxisConfig, FilterKind, FilterSpec};
use serde_json::json;

/// Run `design`.
pub fn run(args: &DesignArgs) -> anyhow::Result<()> {
    let spec = match &args.filter {
        None => None,
        Some(text) => Some(FilterSpec::parse(text).map_err(|e| anyhow::anyhow!("--filter: {e}"))?),
    };
    let given = design_flags_given(args);
    let kind = spec.as_ref().map(|s| &s.kind);
    let takes_flags = match kind {
        None => true,
        // A bare `sslkf` (or `sslkf:edges`) takes the flags; a spec with parameters, its own.
        Some(
            FilterKind::Sslkf(_)
            | FilterKind::SslkfF64(_)
            | FilterKind::SslkfEdges(..)
            | FilterKind::SslkfF64Edges(..),
        ) => !has_keys(&args.filter),
        Some(FilterKind::Sdkf(_)) => false,
        // Not designed here at all: refused below, whatever the flags.
        Some(_) => true,
    };
    if let (false, Some(flag)) = (takes_flags, given) {
        let text = args.filter.as_deref().unwrap_or_default();
        if matches!(kind, Some(FilterKind::Sdkf(_))) {
            anyhow::bail!("{flag} is an SSLKF flag: `{text}` takes its parameters in the spec");
        }
        anyhow::bail!(
            "{flag}: the spec `{text}` is the design; give the parameters in --filter or in the flags, not both"
        );
    }
    match kind {
        None => run_sslkf(args, None),
        Some(FilterKind::Sslkf(p) | FilterKind::SslkfF64(p)) => {
            run_sslkf(args, (!takes_flags).then_some(*p))
        }
        Some(FilterKind::SslkfEdges(p, _) | FilterKind::SslkfF64Edges(p, _)) => {
            // docs/filters.md: with an edge every period or more, the gain is
            // exactly the one-period design; between edges the filter predicts.
            eprintln!(
                "note: `{}`: the one-period design (the gain used whenever an edge arrives each period; see docs/filters.md, Gain design)",
                args.filter.as_deref().unwrap_or_default()
            );
            run_sslkf(args, (!takes_flags).then_some(*p))
        }
        Some(FilterKind::Sdkf(p)) => run_sdkf(args, spec.as_ref().map_or("sdkf", |s| &s.text), p),
        Some(_) => anyhow::bail!(
            "--filter: design covers sslkf, sslkf-f64 (and their :edges variants) and sdkf, not `{}`",
            args.filter.as_deref().unwrap_or_default()
        ),
    }
}

/// Whether a `--filter` spec gives parameters (`key=value`; a bare `edges` is none).
fn has_keys(filter: &Option<String>) -> bool {
    filter.as_deref().is_some_and(|t| t.contains('='))
}

/// The first SSLKF design flag given, if any (they are for a bare `sslkf`).
fn design_flags_given(args: &DesignArgs) -> Option<&'static str> {
    [
        ("--p0", args.p0),
        ("--w", args.w),
        ("--phi-deg", args.phi_deg),
        ("--q-theta", args.q_theta),
        ("--q-omega", args.q_omega),
        ("--q-eps", args.q_eps),
        ("--r", args.r),
    ]
    .into_iter()
    .find_map(|(flag, v)| v.map(|_| flag))
}

/// The SSLKF design: the flags' parameters, or `spec`'s.
fn run_sslkf(args: &DesignArgs, spec: Option<SslkfParams>) -> anyhow::Result<()> {
    let riccati = [args.q_theta, args.q_omega, args.q_eps, args.r]
        .iter()
        .any(Option::is_some)
        .then(|| RiccatiParams {
            q_theta: args.q_theta.unwrap_or(0.0),
            q_omega: args.q_omega.unwrap_or(0.0),
            q_eps: args.q_eps.unwrap_or(0.0),
            r: args.r.unwrap_or(1.0),
        });
    let paper = SslkfParams::default();
    let params = spec.unwrap_or(SslkfParams {
        p0: args.p0.unwrap_or(paper.p0),
        w: args.w.unwrap_or(paper.w),
        phi_deg: args.phi_deg.unwrap_or(paper.phi_deg),
        riccati,
    });
    let axis = AxisConfig {
        counts_per_rev: args.counts_per_rev.unwrap_or(8192),
        period_s: args.period_us.unwrap_or(150.0) * 1e-6,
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

/// The SDKF design on Wang & Wan's encoder unless the flags say otherwise.
fn run_sdkf(args: &DesignArgs, text: &str, p: &SdkfParams) -> anyhow::Result<()> {
    let period_us = args.period_us.unwrap_or(100.0);
    if !(period_us.is_finite() && period_us > 0.0) {
        anyhow::bail!("--period-us must be a finite number > 0, got {period_us}");
    }
    let counts_per_rev = args.counts_per_rev.unwrap_or(10_000);
    if counts_per_rev == 0 {
        anyhow::bail!("--counts-per-rev must be at least 1, got 0");
    }
    let axis = AxisConfig {
        counts_per_rev,
        period_s: period_us / 1e6,
        omega_max: args.omega_max_rpm * TAU / 60.0,
        accel_max: args.accel_max,
    };
    let d = SdkfDesign::new(p, &axis);
    if args.json {
        println!("{}", serde_json::to_string_pretty(&sdkf_json(text, &d))?);
    } else {
        print_sdkf(text, &d);
    }
    Ok(())
}

fn q_name(q: SdkfQ) -> &'static str {
    match q {
        SdkfQ::AdaptiveExp => "adaptive-exp",
        SdkfQ::AdaptiveRational => "adaptive-rational",
        SdkfQ::Const => "const",
    }
}

fn time_name(t: SdkfTime) -> &'static str {
    match t {
        SdkfTime::Millis => "ms",
        SdkfTime::Periods => "periods",
    }
}

fn accel_name(a: SdkfAccel) -> &'static str {
    match a {
        SdkfAccel::Pll => "pll",
        SdkfAccel::Diff => "diff",
    }
}

/// The SDKF design as JSON; an infinite `q_max` (bound lifted) is `null`.
fn sdkf_json(text: &str, d: &SdkfDesign) -> serde_json::Value {
    let p = &d.params;
    let finite = |x: f64| x.is_finite().then_some(x);
    json!({
        "design": "sdkf",
        "filter": text,
        "period_s": d.axis.period_s,
        "counts_per_rev": d.axis.counts_per_rev,
        "q": q_name(p.q),
        "q_min": finite(d.q_min),
        "q_max": finite(d.q_max),
        "r": d.r,
        "gain_min": d.gain_min,
        "gain_max": d.gain_max,
        "accel": accel_name(p.accel),
        "time": time_name(p.time),
        "time_unit_s": d.time_unit_s,
        "t": d.t,
        "kp": p.kp,
        "ki": p.ki,
        "tau_s": p.tau_s,
        "lp_gain": d.lp_gain,
        "pll_poles": d.pll_poles_s.iter().map(|s| json!({ "re": s.re, "im": s.im })).collect::<Vec<_>>(),
        "pll_poles_z": d.pll_poles_z.iter().map(pole_json).collect::<Vec<_>>(),
        "pll_natural_hz": d.pll_natural_hz,
        "pll_damping": d.pll_damping,
    })
}

fn print_sdkf(text: &str, d: &SdkfDesign) {
    let p = &d.params;
    println!("SDKF design (`{text}`, Wang & Wan)");
    println!(
        "  axis     T = {} µs, {} counts/rev; speeds in u = counts per period (1 u = {:.4} rad/s)",
        d.axis.period_s * 1e6,
        d.axis.counts_per_rev,
        TAU / (f64::from(d.axis.counts_per_rev) * d.axis.period_s)
    );
    println!(
        "  Kalman   Q {} in [{}, {}] u², R = {} u²  →  steady gain G in [{:.6}, {:.6}]",
        q_name(p.q),
        d.q_min,
        d.q_max,
        d.r,
        d.gain_min,
        d.gain_max
    );
    println!(
        "  time     eqs. 7–11 in {} (T = {} in that unit); acceleration by {}",
        time_name(p.time),
        d.t,
        accel_name(p.accel)
    );
    println!(
        "PLL (eqs. 9–11): kp = {}, ki = {} per unit, τ = {} µs, low-pass gain 1 − e^(−T/τ) = {:.6}",
        p.kp,
        p.ki,
        p.tau_s * 1e6,
        d.lp_gain
    );
    println!("closed-loop poles: z, and s = ln(z)/T");
    for (z, s) in d.pll_poles_z.iter().zip(&d.pll_poles_s) {
        println!(
            "  {}    s = {:+.3} {:+.3}j s⁻¹  ({:.2} Hz)",
            fmt_pole(z),
            s.re,
            s.im,
            s.norm() / TAU
        );
    }
    println!(
        "  dominant: natural frequency {:.3} Hz, damping {:.4}",
        d.pll_natural_hz, d.pll_damping
    );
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
