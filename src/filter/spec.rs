//! Filter specifications: `name[:key=value[,key=value...]]`, as written on the
//! command line (`--filters`) and in the server's axis configuration.
//!
//! The text as given is kept: it names the filter's CSV columns and JSON
//! entry. Parsing validates every value, so building a filter from a parsed
//! spec only fails for reasons of design (an unstable pole choice, a speed
//! range that does not fit the fixed-point scaling).

pub use super::sslkf_edges::EdgeModel;
use super::{AxisConfig, BatchEstimator, baseline, mt_method, sdkf, sslkf, sslkf_edges, sslkf_f64};
use crate::design::{DesignError, SslkfDesign};
use core::fmt;

pub use crate::params::{
    MtMethodParams, RiccatiParams, SdkfAccel, SdkfParams, SdkfQ, SdkfTime, SslkfParams,
};

/// Which filter, with its parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum FilterKind {
    /// `sslkf`: Bellini's SSLKF in 16/32-bit fixed point.
    Sslkf(SslkfParams),
    /// `sslkf-f64`: the same filter in f64 (the reference).
    SslkfF64(SslkfParams),
    /// `sdkf`: Wang & Wan's SDKF with adaptive Q and PLL acceleration.
    Sdkf(SdkfParams),
    /// `m-method`: count difference per period; acceleration by difference.
    MMethod,
    /// `iir:tau=N`: first-order low-pass of the M-method speed, time constant N periods.
    Iir {
        /// Time constant, in sampling periods (> 0).
        tau_periods: f64,
    },
    /// `pll:bw=B`: second-order tracking PLL, kp = 2·B, ki = B² (B in rad/s).
    Pll {
        /// Bandwidth, rad/s (> 0).
        bw: f64,
    },
    /// `sslkf:edges`: the fixed-point SSLKF measuring the last edge's position
    /// at its instant, and what it assumes of the encoder's edges (`offsets`).
    SslkfEdges(SslkfParams, EdgeModel),
    /// `sslkf-f64:edges`: the same in f64 (the reference).
    SslkfF64Edges(SslkfParams, EdgeModel),
    /// `mt-method[:timeout_ms=N]`: the M/T method with edge timestamps.
    MtMethod(MtMethodParams),
}

impl FilterKind {
    /// Whether the filter reads each axis's last-edge age
    /// (`AxisSample::edge_age_ns`): `sslkf:edges`, `sslkf-f64:edges` and
    /// `mt-method`; the others step on the counts alone.
    pub fn uses_edge_times(&self) -> bool {
        matches!(
            self,
            Self::SslkfEdges(..) | Self::SslkfF64Edges(..) | Self::MtMethod(_)
        )
    }
}

/// A parsed filter specification.
#[derive(Debug, Clone, PartialEq)]
pub struct FilterSpec {
    /// The spec as the user wrote it (names the CSV columns and JSON entry).
    pub text: String,
    /// The filter and its parameters.
    pub kind: FilterKind,
    /// Feed-forward fraction for simulations: ă = ff × the true acceleration (`evaluate` only).
    pub ff: f64,
}

/// Why a filter spec was refused.
#[derive(Debug, Clone, PartialEq)]
#[non_exhaustive]
pub enum SpecError {
    /// The spec was empty.
    Empty,
    /// The name is not one of the known filters.
    UnknownFilter(String),
    /// A key given twice (which one was meant is not clear).
    DuplicateKey {
        /// The spec.
        spec: String,
        /// The key.
        key: String,
    },
    /// A `key=value` item had no `=`.
    Malformed {
        /// The spec.
        spec: String,
        /// The offending item.
        item: String,
    },
    /// The key is not a parameter of this filter.
    UnknownKey {
        /// The filter name.
        filter: String,
        /// The key.
        key: String,
        /// The keys this filter accepts.
        allowed: &'static str,
    },
    /// The value did not parse or is out of range.
    BadValue {
        /// The filter name.
        filter: String,
        /// The key.
        key: String,
        /// The value given.
        value: String,
        /// What is expected.
        expected: &'static str,
    },
    /// The gain design failed.
    Design(DesignError),
    /// The SDKF's PLL (eqs. 9–11) is unstable at this sampling period: a closed-loop pole
    /// lies on or outside the unit circle.
    UnstablePll {
        /// The largest |z| of the PLL's closed-loop poles.
        pole_abs: f64,
        /// The sampling period, µs.
        period_us: f64,
    },
    /// `pll:bw=B` is unstable at this sampling period: the discrete loop is
    /// stable exactly for 0 < B·T < 2(√2 − 1) ([`pll_bw_max`]).
    UnstablePllBandwidth {
        /// The bandwidth asked for, rad/s.
        bw: f64,
        /// The sampling period, µs.
        period_us: f64,
        /// The stable range's upper end at this period, rad/s (exclusive).
        bw_max: f64,
        /// The largest |z| of the loop's closed-loop poles.
        pole_abs: f64,
    },
}

/// bw·T below which `pll:bw` is stable: 2(√2 − 1) ≈ 0.828 (docs/filters.md).
pub const PLL_BW_T_MAX: f64 = 2.0 * (core::f64::consts::SQRT_2 - 1.0);

/// The largest stable `pll` bandwidth at period `period_s` (exclusive), rad/s.
pub fn pll_bw_max(period_s: f64) -> f64 {
    PLL_BW_T_MAX / period_s
}

/// The largest |z| of the closed-loop poles of `pll:bw` at period `t`.
///
/// The loop (baseline.rs `PllBank`): e = θ − θ̃, ω̂' = ω̂ + ki·T·e,
/// θ̃' = θ̃ + T·(ω̂' + kp·e), kp = 2·bw, ki = bw². Its error (θ − θ̃, ω − ω̂)
/// at constant speed evolves by A = [[1 − kp·T − ki·T², T], [−ki·T, 1]]:
/// z² − (2 − 2a − a²)·z + (1 − 2a) with a = bw·T. Jury: |1 − 2a| < 1 and
/// 4 − 4a − a² > 0 (the other condition is a² > 0), so 0 < a < 2(√2 − 1).
pub fn pll_pole_abs(bw: f64, t: f64) -> f64 {
    let a = bw * t;
    let (tr, det) = (2.0 - 2.0 * a - a * a, 1.0 - 2.0 * a);
    let disc = tr * tr - 4.0 * det;
    if disc >= 0.0 {
        let r = disc.sqrt();
        ((tr + r) / 2.0).abs().max(((tr - r) / 2.0).abs())
    } else {
        // A complex pair: |z|² = det.
        det.abs().sqrt()
    }
}

impl fmt::Display for SpecError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Empty => write!(f, "empty filter spec"),
            Self::UnknownFilter(name) => write!(
                f,
                "unknown filter `{name}` (known: {})",
                FilterSpec::KNOWN_NAMES.join(", ")
            ),
            Self::DuplicateKey { spec, key } => {
                write!(f, "filter spec `{spec}` gives `{key}` twice")
            }
            Self::Malformed { spec, item } => {
                write!(
                    f,
                    "malformed filter spec `{spec}`: `{item}` is not key=value"
                )
            }
            Self::UnknownKey {
                filter,
                key,
                allowed,
            } => write!(
                f,
                "filter `{filter}` has no parameter `{key}` (parameters: {allowed})"
            ),
            Self::BadValue {
                filter,
                key,
                value,
                expected,
            } => write!(
                f,
                "filter `{filter}`: {key}={value} is invalid: expected {expected}"
            ),
            Self::Design(e) => write!(f, "gain design failed: {e}"),
            Self::UnstablePll {
                pole_abs,
                period_us,
            } => write!(
                f,
                "gain design failed: the SDKF's PLL is unstable at T = {period_us} µs (a closed-loop pole at |z| = {pole_abs:.3} ≥ 1; see `design --filter sdkf --period-us {period_us}`); use accel=diff, smaller kp/ki, or a shorter period"
            ),
            Self::UnstablePllBandwidth {
                bw,
                period_us,
                bw_max,
                pole_abs,
            } => write!(
                f,
                "gain design failed: `pll` with bw={bw} rad/s is unstable at T = {period_us} µs (a closed-loop pole at |z| = {pole_abs:.3} ≥ 1): the loop is stable for 0 < bw·T < 2(√2 − 1) ≈ 0.828, i.e. 0 < bw < {bw_max:.1} rad/s at this period; use a smaller bw or a shorter period"
            ),
        }
    }
}

/// No `source()`: every message already carries its cause's words (a
/// [`SpecError::Design`] says the [`DesignError`]'s
/// text, and the variant holds it), so a chain printer — anyhow's `{:#}`,
/// [`crate::log::chain`] — that wraps a `SpecError` says each cause once.
impl std::error::Error for SpecError {}

/// Largest `sdkf:tau=` accepted, s: the PLL low-pass of eq. 10 is 100 µs in
/// the paper; a second or more is a unit mistake (periods or ms given as s).
pub const SDKF_TAU_MAX_S: f64 = 1.0;

impl FilterSpec {
    /// The filter names this parser knows.
    pub const KNOWN_NAMES: [&'static str; 7] = [
        "sslkf",
        "sslkf-f64",
        "sdkf",
        "m-method",
        "iir",
        "pll",
        "mt-method",
    ];

    /// The comparison of the two papers: `sslkf`, `sslkf:ff=0.5`, `sslkf-f64`,
    /// `sdkf`, `m-method`, `iir:tau=2`, `iir:tau=5`, `pll:bw=1000`; then the
    /// filters with edge timestamps, `sslkf:edges` and `mt-method`.
    pub const DEFAULT_SET: &'static str = "sslkf,sslkf:ff=0.5,sslkf-f64,sdkf,m-method,iir:tau=2,iir:tau=5,pll:bw=1000,sslkf:edges,mt-method";

    /// Parse one spec, `name[:key=value[,key=value | :key=value]...]`.
    ///
    /// ```
    /// use encoder_estimator::filter::{FilterKind, FilterSpec};
    /// let spec = FilterSpec::parse("iir:tau=5").unwrap();
    /// assert_eq!(spec.kind, FilterKind::Iir { tau_periods: 5.0 });
    /// assert_eq!(spec.text, "iir:tau=5");
    /// ```
    pub fn parse(text: &str) -> Result<Self, SpecError> {
        let text = text.trim();
        if text.is_empty() {
            return Err(SpecError::Empty);
        }
        let (name, rest) = match text.split_once(':') {
            Some((n, r)) => (n.trim(), Some(r)),
            None => (text, None),
        };
        let items = key_values(text, rest)?;
        // Only the SSLKF takes `ff`; the others refuse it as an unknown key.
        let (kind, ff) = match name {
            "sslkf" | "sslkf-f64" => parse_sslkf(name, &items)?,
            _ => (parse_other(name, &items)?, 0.0),
        };
        Ok(Self {
            text: text.to_owned(),
            kind,
            ff,
        })
    }

    /// Parse a comma-separated list of specs. A comma starts a new spec when
    /// the item after it is not a bare `key=value` (or the bare `edges`), so
    /// `sslkf:p0=900,w=900,iir:tau=2` is two specs and `sslkf:p0=900,edges`
    /// one, as [`parse`](Self::parse) reads it.
    pub fn parse_list(text: &str) -> Result<Vec<Self>, SpecError> {
        let mut groups: Vec<String> = Vec::new();
        for item in text.split(',') {
            let item = item.trim();
            let continues = !item.contains(':')
                && (item.contains('=') || item == "edges")
                && !groups.is_empty();
            if continues {
                let last = groups.last_mut().expect("non-empty checked");
                // `sslkf,edges` is `sslkf:edges`: the first item after a name.
                last.push(if last.contains(':') { ',' } else { ':' });
                last.push_str(item);
            } else {
                groups.push(item.to_owned());
            }
        }
        groups.iter().map(|g| Self::parse(g)).collect()
    }

    /// Build a bank of `axes` filters of this kind for the given axis.
    pub fn build(
        &self,
        axis: &AxisConfig,
        axes: usize,
    ) -> Result<Box<dyn BatchEstimator>, SpecError> {
        let design = SpecError::Design;
        Ok(match &self.kind {
            FilterKind::Sslkf(p) => {
                Box::new(sslkf::SslkfBank::from_params(p, axis, axes).map_err(design)?)
            }
            FilterKind::SslkfF64(p) => {
                Box::new(sslkf_f64::SslkfF64Bank::from_params(p, axis, axes).map_err(design)?)
            }
            FilterKind::Sdkf(p) => {
                self.validate(axis)?;
                Box::new(sdkf::SdkfBank::new(p, axis, axes))
            }
            FilterKind::MMethod => Box::new(baseline::MMethodBank::new(axis, axes)),
            FilterKind::Iir { tau_periods } => {
                Box::new(baseline::IirBank::new(*tau_periods, axis, axes))
            }
            FilterKind::Pll { bw } => {
                self.validate(axis)?;
                Box::new(baseline::PllBank::new(*bw, axis, axes))
            }
            FilterKind::SslkfEdges(p, model) => Box::new(
                sslkf_edges::SslkfEdgesBank::with_model(p, *model, axis, axes).map_err(design)?,
            ),
            FilterKind::SslkfF64Edges(p, model) => Box::new(
                sslkf_edges::SslkfEdgesF64Bank::with_model(p, *model, axis, axes)
                    .map_err(design)?,
            ),
            FilterKind::MtMethod(p) => {
                Box::new(mt_method::MtMethodBank::new(p.timeout_s, axis, axes))
            }
        })
    }

    /// Run this filter's gain design for `axis` without building a bank:
    /// `Ok` exactly when [`build`](Self::build) would succeed.
    pub fn validate(&self, axis: &AxisConfig) -> Result<(), SpecError> {
        match &self.kind {
            FilterKind::Sslkf(p)
            | FilterKind::SslkfF64(p)
            | FilterKind::SslkfEdges(p, _)
            | FilterKind::SslkfF64Edges(p, _) => SslkfDesign::new(p, axis)
                .map(|_| ())
                .map_err(SpecError::Design),
            FilterKind::Sdkf(p) => {
                // The PLL of eqs. 9–11 is a fixed discrete loop: with a long
                // period its poles leave the unit circle and the acceleration
                // diverges (to ±inf, then NaN). Refuse such a design.
                if p.accel == SdkfAccel::Pll {
                    let d = sdkf::SdkfDesign::new(p, axis);
                    let pole_abs = d.pll_poles_z.iter().map(|z| z.norm()).fold(0.0, f64::max);
                    if pole_abs.is_nan() || pole_abs >= 1.0 {
                        return Err(SpecError::UnstablePll {
                            pole_abs,
                            period_us: axis.period_s * 1e6,
                        });
                    }
                }
                Ok(())
            }
            FilterKind::Pll { bw } => {
                // A fixed discrete loop: stable only for bw·T below
                // 2(√2 − 1) (`pll_pole_abs`); beyond, it diverges to NaN.
                let t = axis.period_s;
                let bw_max = pll_bw_max(t);
                if !bw.is_finite() || *bw >= bw_max {
                    return Err(SpecError::UnstablePllBandwidth {
                        bw: *bw,
                        period_us: t * 1e6,
                        bw_max,
                        pole_abs: pll_pole_abs(*bw, t),
                    });
                }
                Ok(())
            }
            FilterKind::MMethod | FilterKind::Iir { .. } | FilterKind::MtMethod(_) => Ok(()),
        }
    }
}

/// The `key=value` items of a spec after its name (`rest`; the bare `edges`
/// as `("edges", "")`), each key at most once; `text` (the whole spec) names
/// the spec in an error.
fn key_values<'a>(text: &str, rest: Option<&'a str>) -> Result<Vec<(&'a str, &'a str)>, SpecError> {
    let mut items: Vec<(&str, &str)> = Vec::new();
    if let Some(rest) = rest {
        for item in rest.split([':', ',']) {
            let item = item.trim();
            if item == "edges" {
                items.push(("edges", ""));
                continue;
            }
            let Some((k, v)) = item.split_once('=') else {
                return Err(SpecError::Malformed {
                    spec: text.to_owned(),
                    item: item.to_owned(),
                });
            };
            items.push((k.trim(), v.trim()));
        }
    }
    for (i, &(k, _)) in items.iter().enumerate() {
        if items[..i].iter().any(|&(seen, _)| seen == k) {
            return Err(SpecError::DuplicateKey {
                spec: text.to_owned(),
                key: k.to_owned(),
            });
        }
    }
    Ok(items)
}

/// The keys of `sslkf` and `sslkf-f64` (`name`): the filter and `ff`.
fn parse_sslkf(name: &str, items: &[(&str, &str)]) -> Result<(FilterKind, f64), SpecError> {
    let mut p = SslkfParams::default();
    let mut ric = [None::<f64>; 4];
    let mut edges = false;
    let mut model = None;
    let mut ff = 0.0;
    const KEYS: &str = "p0, w, phi (degrees), ff, edges, offsets (with edges: learn or ideal), or q_theta, q_omega, q_eps, r for the Riccati design";
    for &(k, v) in items {
        match k {
            "edges" => edges = true,
            "offsets" => {
                model = Some(match v {
                    "learn" => EdgeModel::Learn,
                    "ideal" => EdgeModel::Ideal,
                    _ => {
                        return Err(SpecError::BadValue {
                            filter: name.to_owned(),
                            key: k.to_owned(),
                            value: v.to_owned(),
                            expected: "learn or ideal",
                        });
                    }
                })
            }
            "p0" => p.p0 = positive(name, k, v)?,
            "w" => p.w = positive(name, k, v)?,
            "phi" => p.phi_deg = in_open_range(name, k, v, 0.0, 90.0)?,
            "ff" => ff = finite(name, k, v)?,
            "q_theta" => ric[0] = Some(non_negative(name, k, v)?),
            "q_omega" => ric[1] = Some(non_negative(name, k, v)?),
            "q_eps" => ric[2] = Some(non_negative(name, k, v)?),
            "r" => ric[3] = Some(positive(name, k, v)?),
            _ => return Err(unknown_key(name, k, KEYS)),
        }
    }
    if ric.iter().any(Option::is_some) {
        p.riccati = Some(RiccatiParams {
            q_theta: ric[0].unwrap_or(0.0),
            q_omega: ric[1].unwrap_or(0.0),
            q_eps: ric[2].unwrap_or(0.0),
            r: ric[3].unwrap_or(1.0),
        });
    }
    if let (false, Some(_)) = (edges, model) {
        return Err(SpecError::BadValue {
            filter: name.to_owned(),
            key: "offsets".to_owned(),
            value: items
                .iter()
                .find(|(k, _)| *k == "offsets")
                .map_or("", |kv| kv.1)
                .to_owned(),
            expected: "`edges` too (the places of the edges that `sslkf:edges` measures)",
        });
    }
    let model = model.unwrap_or_default();
    let kind = match (name == "sslkf", edges) {
        (true, false) => FilterKind::Sslkf(p),
        (false, false) => FilterKind::SslkfF64(p),
        (true, true) => FilterKind::SslkfEdges(p, model),
        (false, true) => FilterKind::SslkfF64Edges(p, model),
    };
    Ok((kind, ff))
}

/// The keys of every filter but the SSLKF (`name`): `sdkf`'s, `mt-method`'s
/// `timeout_ms`, `iir`'s `tau`, `pll`'s `bw`; `m-method` has none.
fn parse_other(name: &str, items: &[(&str, &str)]) -> Result<FilterKind, SpecError> {
    let kind = match name {
        "sdkf" => parse_sdkf(name, items)?,
        "m-method" => {
            if let Some(&(k, _)) = items.first() {
                return Err(unknown_key(name, k, "none"));
            }
            FilterKind::MMethod
        }
        "mt-method" => {
            let mut p = MtMethodParams::default();
            if let Some(ms) = one_positive(name, items, "timeout_ms", "timeout_ms")? {
                p.timeout_s = ms * 1e-3;
            }
            FilterKind::MtMethod(p)
        }
        "iir" => FilterKind::Iir {
            tau_periods: one_positive(name, items, "tau", "tau (periods)")?.unwrap_or(2.0),
        },
        "pll" => FilterKind::Pll {
            bw: one_positive(name, items, "bw", "bw (rad/s)")?.unwrap_or(1000.0),
        },
        other => return Err(SpecError::UnknownFilter(other.to_owned())),
    };
    Ok(kind)
}

/// The keys of `sdkf`.
fn parse_sdkf(name: &str, items: &[(&str, &str)]) -> Result<FilterKind, SpecError> {
    let mut p = SdkfParams::default();
    const KEYS: &str = "q (adaptive-exp|adaptive-rational|const), qc, qmin, qmax (or inf), r (or eq3), lambda, gamma, delta, rated_rpm, kp, ki, tau (s), time (ms|periods), accel (pll|diff)";
    for &(k, v) in items {
        match k {
            "q" => {
                p.q = match v {
                    "adaptive-exp" | "adaptive" | "exp" => SdkfQ::AdaptiveExp,
                    "adaptive-rational" | "rational" => SdkfQ::AdaptiveRational,
                    "const" => SdkfQ::Const,
                    _ => {
                        return Err(bad_value(
                            name,
                            k,
                            v,
                            "adaptive-exp, adaptive-rational or const",
                        ));
                    }
                }
            }
            "qc" => p.q_const = non_negative(name, k, v)?,
            "qmin" => p.q_min = non_negative(name, k, v)?,
            "qmax" => {
                p.q_max = match v {
                    "inf" | "none" => f64::INFINITY,
                    _ => non_negative(name, k, v)
                        .map_err(|_| bad_value(name, k, v, "a number >= 0, or inf"))?,
                }
            }
            "r" => {
                p.r = match v {
                    "eq3" => None,
                    _ => Some(
                        positive(name, k, v)
                            .map_err(|_| bad_value(name, k, v, "a number > 0, or eq3"))?,
                    ),
                }
            }
            "lambda" => p.lambda = non_negative(name, k, v)?,
            "gamma" => p.gamma = non_negative(name, k, v)?,
            "delta" => p.delta = in_open_range(name, k, v, -1.0, 1.0)?,
            "rated_rpm" => p.rated_rpm = positive(name, k, v)?,
            "kp" => p.kp = non_negative(name, k, v)?,
            "ki" => p.ki = non_negative(name, k, v)?,
            "tau" => {
                // Seconds (iir's tau is periods): a value of periods
                // here would silently give a seconds-long low-pass.
                p.tau_s = non_negative(name, k, v)?;
                if p.tau_s > SDKF_TAU_MAX_S {
                    return Err(bad_value(
                        name,
                        k,
                        v,
                        "seconds, at most 1 (the paper's is 0.0001 = 100 µs; iir's tau is in periods, sdkf's in s)",
                    ));
                }
            }
            "time" => {
                p.time = match v {
                    "ms" => SdkfTime::Millis,
                    "periods" => SdkfTime::Periods,
                    _ => return Err(bad_value(name, k, v, "ms or periods")),
                }
            }
            "accel" => {
                p.accel = match v {
                    "pll" => SdkfAccel::Pll,
                    "diff" => SdkfAccel::Diff,
                    _ => return Err(bad_value(name, k, v, "pll or diff")),
                }
            }
            _ => return Err(unknown_key(name, k, KEYS)),
        }
    }
    if p.q_min > p.q_max {
        return Err(bad_value(
            name,
            "qmin",
            &format!("{} (qmax={})", p.q_min, p.q_max),
            "qmin <= qmax",
        ));
    }
    Ok(FilterKind::Sdkf(p))
}

fn number(filter: &str, key: &str, value: &str, expected: &'static str) -> Result<f64, SpecError> {
    value
        .parse::<f64>()
        .ok()
        .filter(|x| x.is_finite())
        .ok_or_else(|| bad_value(filter, key, value, expected))
}

fn finite(filter: &str, key: &str, value: &str) -> Result<f64, SpecError> {
    number(filter, key, value, "a finite number")
}

fn positive(filter: &str, key: &str, value: &str) -> Result<f64, SpecError> {
    let x = number(filter, key, value, "a number > 0")?;
    if x > 0.0 {
        Ok(x)
    } else {
        Err(bad_value(filter, key, value, "a number > 0"))
    }
}

/// The one parameter of a filter that has one, `key` (a number > 0), when
/// given (the last of repeats); any other key is refused.
fn one_positive(
    filter: &str,
    items: &[(&str, &str)],
    key: &str,
    allowed: &'static str,
) -> Result<Option<f64>, SpecError> {
    let mut x = None;
    for &(k, v) in items {
        if k != key {
            return Err(unknown_key(filter, k, allowed));
        }
        x = Some(positive(filter, k, v)?);
    }
    Ok(x)
}

fn non_negative(filter: &str, key: &str, value: &str) -> Result<f64, SpecError> {
    let x = number(filter, key, value, "a number >= 0")?;
    if x >= 0.0 {
        Ok(x)
    } else {
        Err(bad_value(filter, key, value, "a number >= 0"))
    }
}

fn in_open_range(filter: &str, key: &str, value: &str, lo: f64, hi: f64) -> Result<f64, SpecError> {
    let x = number(filter, key, value, "a number in the open range")?;
    if x > lo && x < hi {
        Ok(x)
    } else {
        Err(SpecError::BadValue {
            filter: filter.to_owned(),
            key: key.to_owned(),
            value: value.to_owned(),
            expected: if lo == 0.0 {
                "a number strictly between 0 and 90"
            } else {
                "a number strictly between -1 and 1"
            },
        })
    }
}

fn bad_value(filter: &str, key: &str, value: &str, expected: &'static str) -> SpecError {
    SpecError::BadValue {
        filter: filter.to_owned(),
        key: key.to_owned(),
        value: value.to_owned(),
        expected,
    }
}

fn unknown_key(filter: &str, key: &str, allowed: &'static str) -> SpecError {
    SpecError::UnknownKey {
        filter: filter.to_owned(),
        key: key.to_owned(),
        allowed,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parse_defaults_are_the_papers() {
        let sut = FilterSpec::parse("sslkf").unwrap();
        assert_eq!(sut.kind, FilterKind::Sslkf(SslkfParams::default()));
        assert_eq!(sut.ff, 0.0);
        let sut = FilterSpec::parse("sdkf").unwrap();
        assert_eq!(sut.kind, FilterKind::Sdkf(SdkfParams::default()));
    }

    /// `uses_edge_times` is true exactly of the kinds whose estimates change
    /// with the edge ages: two banks fed the same counts, one with known
    /// ages and one without, part ways only for those.
    #[test]
    fn uses_edge_times_is_whether_the_ages_change_the_estimates_works() {
        let axis = AxisConfig::PAPER_DRIVE;
        let mut specs: Vec<&str> = FilterSpec::KNOWN_NAMES.to_vec();
        specs.extend(["sslkf:edges", "sslkf-f64:edges"]);
        for text in specs {
            let spec = FilterSpec::parse(text).unwrap();
            let (mut aged, mut blind) =
                (spec.build(&axis, 1).unwrap(), spec.build(&axis, 1).unwrap());
            let mut differ = false;
            // 0.7 counts a period: an edge in most periods, at a known age.
            for k in 1..400u32 {
                let count = (f64::from(k) * 0.7) as i32;
                // The last edge was fract(0.7·k)/0.7 periods ago.
                let age = ((f64::from(k) * 0.7).fract() / 0.7 * 150_000.0) as u32;
                aged.step(&[count], &[0.0], &[age], 1);
                blind.step(&[count], &[0.0], &[u32::MAX], 1);
                let mut e = [crate::filter::AxisEstimate::default(); 2];
                aged.write(&mut e[..1], &[]);
                blind.write(&mut e[1..], &[]);
                differ |= e[0].velocity != e[1].velocity || e[0].position != e[1].position;
            }
            assert_eq!(differ, spec.kind.uses_edge_times(), "{text}");
        }
    }

    #[test]
    fn parse_keys_with_colons_or_commas_works() {
        let a = FilterSpec::parse("sslkf:p0=900:w=800:phi=50:ff=0.5").unwrap();
        let b = FilterSpec::parse("sslkf:p0=900,w=800,phi=50,ff=0.5").unwrap();
        assert_eq!(a.kind, b.kind);
        assert_eq!(a.ff, 0.5);
        let FilterKind::Sslkf(p) = a.kind else {
            panic!("wrong kind")
        };
        assert_eq!((p.p0, p.w, p.phi_deg), (900.0, 800.0, 50.0));
    }

    #[test]
    fn parse_list_splits_specs_not_parameters() {
        let sut = FilterSpec::parse_list("sslkf:p0=900,w=900,iir:tau=2,m-method").unwrap();
        let texts: Vec<&str> = sut.iter().map(|s| s.text.as_str()).collect();
        assert_eq!(texts, ["sslkf:p0=900,w=900", "iir:tau=2", "m-method"]);
        // The bare `edges` belongs to the spec before it, as in `parse`.
        let sut = FilterSpec::parse_list("sslkf:p0=900,edges,sslkf,edges,pll").unwrap();
        let texts: Vec<&str> = sut.iter().map(|s| s.text.as_str()).collect();
        assert_eq!(texts, ["sslkf:p0=900,edges", "sslkf:edges", "pll"]);
        assert!(matches!(sut[0].kind, FilterKind::SslkfEdges(p, _) if p.p0 == 900.0));
        assert_eq!(
            sut[0].kind,
            FilterSpec::parse("sslkf:p0=900,edges").unwrap().kind
        );
    }

    #[test]
    fn a_key_given_twice_is_refused_fails() {
        for text in [
            "sslkf:p0=1000,p0=2000",
            "iir:tau=2,tau=3",
            "sslkf:edges,w=9,edges",
        ] {
            let e = FilterSpec::parse(text).unwrap_err();
            assert!(matches!(e, SpecError::DuplicateKey { .. }), "{text}: {e:?}");
            assert!(e.to_string().contains("twice"), "{e}");
        }
        let e = FilterSpec::parse_list("m-method,sslkf:p0=1,w=2,p0=3").unwrap_err();
        assert_eq!(
            e.to_string(),
            "filter spec `sslkf:p0=1,w=2,p0=3` gives `p0` twice"
        );
    }

    #[test]
    fn pll_stability_bound_matches_the_loop_eigenvalues_works() {
        use crate::filter::AxisEstimate;
        // Independent: the eigenvalues (nalgebra) of the error map of the
        // loop's equations, over a grid of bw·T across the bound.
        let t = 1e-3;
        for i in 1..400 {
            let a = f64::from(i) * 0.0025;
            let bw = a / t;
            let (kp, ki) = (2.0 * bw, bw * bw);
            let m = nalgebra::Matrix2::new(1.0 - kp * t - ki * t * t, t, -ki * t, 1.0);
            let rho = m
                .complex_eigenvalues()
                .iter()
                .map(|z| z.norm())
                .fold(0.0, f64::max);
            assert!((rho - pll_pole_abs(bw, t)).abs() < 1e-9, "a={a}: {rho}");
            assert_eq!(rho < 1.0, bw < pll_bw_max(t), "a={a}: |z| = {rho}");
        }
        assert!((pll_bw_max(1e-3) - 828.427).abs() < 1e-3);
        // The bank itself: from a count step, just inside the bound the error
        // dies out, just beyond it grows.
        let run = |bw: f64| {
            let axis = AxisConfig {
                period_s: t,
                ..AxisConfig::PAPER_DRIVE
            };
            let mut sut = baseline::PllBank::new(bw, &axis, 1);
            sut.reset_axis(0, 0);
            let mut out = [AxisEstimate::default()];
            for _ in 0..20_000 {
                sut.step(&[100], &[0.0], &[], 1);
            }
            sut.write(&mut out, &[]);
            (out[0].position - 100.0 * axis.rad_per_count()).abs()
        };
        let max = pll_bw_max(t);
        assert!(run(0.98 * max) < 1e-9, "{}", run(0.98 * max));
        let beyond = run(1.02 * max);
        assert!(beyond.is_nan() || beyond > 1.0, "{beyond}");
    }

    #[test]
    fn unstable_pll_is_refused_with_the_stable_range_works() {
        let at = |period_s: f64| AxisConfig {
            period_s,
            ..AxisConfig::PAPER_DRIVE
        };
        let pll = FilterSpec::parse("pll").unwrap();
        // serve's default period (150 µs): the default bw = 1000 is stable.
        assert!(pll.validate(&at(150e-6)).is_ok());
        assert!(pll.build(&at(150e-6), 2).is_ok());
        assert!(
            FilterSpec::parse("sslkf")
                .unwrap()
                .build(&at(150e-6), 1)
                .is_ok()
        );
        // At 1 ms it is not (bw·T = 1): refused with the range.
        let err = pll.build(&at(1e-3), 1).expect_err("refused");
        let text = err.to_string();
        assert!(
            matches!(err, SpecError::UnstablePllBandwidth { .. }),
            "{text}"
        );
        assert!(text.contains("0 < bw < 828.4 rad/s"), "{text}");
        assert!(text.contains("T = 1000 µs"), "{text}");
        assert!(
            FilterSpec::parse("pll:bw=800")
                .unwrap()
                .validate(&at(1e-3))
                .is_ok()
        );
        assert!(
            FilterSpec::parse("pll:bw=829")
                .unwrap()
                .validate(&at(1e-3))
                .is_err()
        );
    }

    #[test]
    fn parse_default_set_works() {
        let sut = FilterSpec::parse_list(FilterSpec::DEFAULT_SET).unwrap();
        assert_eq!(sut.len(), 10);
    }

    #[test]
    fn parse_edge_filters_works() {
        let sut = FilterSpec::parse("sslkf:edges").unwrap();
        assert_eq!(
            sut.kind,
            FilterKind::SslkfEdges(SslkfParams::default(), EdgeModel::Learn)
        );
        let sut = FilterSpec::parse("sslkf-f64:edges:p0=900").unwrap();
        let FilterKind::SslkfF64Edges(p, _) = sut.kind else {
            panic!("wrong kind")
        };
        assert_eq!(p.p0, 900.0);
        let sut = FilterSpec::parse("sslkf:edges:ff=0.5").unwrap();
        assert_eq!(sut.ff, 0.5);
        assert!(matches!(sut.kind, FilterKind::SslkfEdges(..)));
        // What the edge filters assume of the edges' places.
        for (text, model) in [
            ("sslkf:edges:offsets=ideal", EdgeModel::Ideal),
            ("sslkf:edges:offsets=learn", EdgeModel::Learn),
            ("sslkf:p0=900,edges,offsets=ideal", EdgeModel::Ideal),
        ] {
            let sut = FilterSpec::parse(text).unwrap();
            assert!(
                matches!(sut.kind, FilterKind::SslkfEdges(_, m) if m == model),
                "{text}"
            );
        }
        let list = FilterSpec::parse_list("sslkf:edges,offsets=ideal,sslkf-f64:edges").unwrap();
        assert!(matches!(
            list[0].kind,
            FilterKind::SslkfEdges(_, EdgeModel::Ideal)
        ));
        assert!(matches!(
            list[1].kind,
            FilterKind::SslkfF64Edges(_, EdgeModel::Learn)
        ));
        for bad in [
            "sslkf:edges:offsets=real",
            "sslkf:offsets=ideal",
            "sslkf-f64:offsets=learn",
        ] {
            let e = FilterSpec::parse(bad).unwrap_err().to_string();
            assert!(e.contains("offsets="), "{bad}: {e}");
        }
        let sut = FilterSpec::parse("mt-method").unwrap();
        assert_eq!(
            sut.kind,
            FilterKind::MtMethod(MtMethodParams { timeout_s: 0.5 })
        );
        let sut = FilterSpec::parse("mt-method:timeout_ms=20").unwrap();
        assert_eq!(
            sut.kind,
            FilterKind::MtMethod(MtMethodParams { timeout_s: 0.02 })
        );
        let list = FilterSpec::parse_list("sslkf,sslkf:edges,mt-method:timeout_ms=5").unwrap();
        let texts: Vec<&str> = list.iter().map(|s| s.text.as_str()).collect();
        assert_eq!(texts, ["sslkf", "sslkf:edges", "mt-method:timeout_ms=5"]);
        assert!(matches!(
            FilterSpec::parse("iir:edges"),
            Err(SpecError::UnknownKey { .. })
        ));
        assert!(matches!(
            FilterSpec::parse("mt-method:timeout_ms=0"),
            Err(SpecError::BadValue { .. })
        ));
    }

    #[test]
    fn parse_riccati_keys_select_the_riccati_design() {
        let sut = FilterSpec::parse("sslkf-f64:q_eps=1e6,r=1e-6").unwrap();
        let FilterKind::SslkfF64(p) = sut.kind else {
            panic!("wrong kind")
        };
        let r = p.riccati.unwrap();
        assert_eq!((r.q_theta, r.q_eps, r.r), (0.0, 1e6, 1e-6));
    }

    #[test]
    fn parse_unknown_filter_fails() {
        assert!(matches!(
            FilterSpec::parse("kalman"),
            Err(SpecError::UnknownFilter(_))
        ));
    }

    #[test]
    fn parse_malformed_item_fails() {
        assert!(matches!(
            FilterSpec::parse("iir:tau"),
            Err(SpecError::Malformed { .. })
        ));
    }

    #[test]
    fn parse_unknown_key_fails() {
        assert!(matches!(
            FilterSpec::parse("pll:tau=3"),
            Err(SpecError::UnknownKey { .. })
        ));
    }

    #[test]
    fn parse_bad_values_fail() {
        for bad in [
            "iir:tau=0",
            "iir:tau=-1",
            "pll:bw=nan",
            "sslkf:phi=90",
            "sslkf:p0=x",
            "sdkf:q=fast",
            "sdkf:time=s",
            "sdkf:accel=pllx",
            "sdkf:r=eq4",
            "sdkf:r=0",
            "sdkf:qmax=-1",
            "sdkf:qmin=30",
        ] {
            assert!(
                matches!(FilterSpec::parse(bad), Err(SpecError::BadValue { .. })),
                "{bad} should fail"
            );
        }
    }

    #[test]
    fn parse_sdkf_keys_works() {
        let sut = FilterSpec::parse("sdkf:r=eq3,qmin=0,qmax=inf,time=periods,accel=diff").unwrap();
        let FilterKind::Sdkf(p) = sut.kind else {
            panic!("wrong kind")
        };
        assert_eq!(p.r, None);
        assert_eq!((p.q_min, p.q_max), (0.0, f64::INFINITY));
        assert_eq!((p.time, p.accel), (SdkfTime::Periods, SdkfAccel::Diff));
        let sut = FilterSpec::parse("sdkf:q=const:qc=7:r=2.5:qmax=30").unwrap();
        let FilterKind::Sdkf(p) = sut.kind else {
            panic!("wrong kind")
        };
        assert_eq!(
            (p.q, p.q_const, p.r, p.q_max),
            (SdkfQ::Const, 7.0, Some(2.5), 30.0)
        );
    }

    #[test]
    fn parse_sdkf_defaults_are_the_papers_numbers() {
        // Wang & Wan: R = 5, Q ∈ [1, 20], constant Q = 10, λ = 10, γ = 1, kp = 0.9, ki = 0.5, τ = 100 µs.
        let FilterKind::Sdkf(p) = FilterSpec::parse("sdkf").unwrap().kind else {
            panic!("wrong kind")
        };
        assert_eq!(
            (p.r, p.q_min, p.q_max, p.q_const),
            (Some(5.0), 1.0, 20.0, 10.0)
        );
        assert_eq!(
            (p.lambda, p.gamma, p.kp, p.ki, p.tau_s),
            (10.0, 1.0, 0.9, 0.5, 100e-6)
        );
        assert_eq!(
            (p.q, p.time, p.accel),
            (SdkfQ::AdaptiveExp, SdkfTime::Millis, SdkfAccel::Pll)
        );
    }
}
