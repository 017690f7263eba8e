//! The server's axis configuration: embedded defaults (the paper's drive) or
//! a TOML file. Every error names the file, the axis and the key.
//!
//! ```toml
//! period_us = 150.0          # the loop's sampling period (all axes)
//! filter = "sslkf"           # default filter for axes that name none
//!
//! [[axis]]
//! name = "spindle"
//! counts_per_rev = 8192
//! omega_max_rpm = 6000.0
//! accel_max = 50000.0        # rad/s²
//! filter = "sslkf:p0=1000,w=1000,phi=40"
//! ```

use crate::filter::{AxisConfig, FilterSpec};
use core::f64::consts::TAU;
use serde::Deserialize;
use std::path::Path;

/// Largest number of axes a server accepts.
pub const MAX_AXES: usize = 65_536;

/// A configuration error, already phrased for the user.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ConfigError(pub String);

impl core::fmt::Display for ConfigError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for ConfigError {}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileConfig {
    period_us: Option<f64>,
    filter: Option<String>,
    #[serde(default)]
    axis: Vec<FileAxis>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct FileAxis {
    name: Option<String>,
    counts_per_rev: Option<i64>,
    omega_max_rpm: Option<f64>,
    accel_max: Option<f64>,
    filter: Option<String>,
}

/// One axis as the server runs it.
#[derive(Debug, Clone, PartialEq)]
pub struct AxisSetup {
    /// Name (for messages and summaries).
    pub name: String,
    /// The encoder and drive limits.
    pub axis: AxisConfig,
    /// The filter.
    pub filter: FilterSpec,
}

impl AxisSetup {
    /// `n` identical axes named `axis0`, `axis1`, …
    pub fn uniform(n: usize, axis: AxisConfig, filter: &FilterSpec) -> Vec<AxisSetup> {
        (0..n)
            .map(|i| AxisSetup {
                name: format!("axis{i}"),
                axis,
                filter: filter.clone(),
            })
            .collect()
    }
}

/// A validated server configuration: every axis designed.
#[derive(Debug, Clone, PartialEq)]
pub struct ServerConfig {
    /// The loop period, s.
    pub period_s: f64,
    /// The axes, in wire order.
    pub axes: Vec<AxisSetup>,
}

/// Refuses a spec the server cannot honour: `ff=` scales the *true*
/// acceleration, which only `evaluate`'s simulation has (the server, `tune`
/// and `evaluate --replay` take ă from each frame's `expected_accel`).
pub fn check_server_spec(spec: &FilterSpec) -> Result<(), String> {
    if spec.ff != 0.0 {
        return Err(format!(
            "`{}`: ff= is for `evaluate`'s simulation only (ă = ff × the true acceleration); a server takes ă from each frame's expected_accel: drop ff=",
            spec.text
        ));
    }
    Ok(())
}

impl ServerConfig {
    /// `axes` axes of the paper's drive at `period_us`, all with `filter`.
    pub fn uniform(axes: usize, period_us: f64, filter: &str) -> Result<Self, ConfigError> {
        if axes == 0 || axes > MAX_AXES {
            return Err(ConfigError(format!(
                "--axes {axes}: must be between 1 and {MAX_AXES}"
            )));
        }
        let period_s =
            check_period(period_us).map_err(|m| ConfigError(format!("--period-us: {m}")))?;
        let spec = FilterSpec::parse(filter).map_err(|e| ConfigError(format!("--filter: {e}")))?;
        check_server_spec(&spec).map_err(|e| ConfigError(format!("--filter: {e}")))?;
        let axis = AxisConfig {
            period_s,
            ..AxisConfig::PAPER_DRIVE
        };
        let cfg = Self {
            period_s,
            axes: AxisSetup::uniform(axes, axis, &spec),
        };
        cfg.check_design(|name, e| format!("--filter `{filter}` for {name}: {e}"))?;
        Ok(cfg)
    }

    /// Read and validate a TOML file.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path)
            .map_err(|e| ConfigError(format!("{file}: cannot read: {e}")))?;
        Self::from_toml(&text, &file)
    }

    /// Parse and validate TOML text; `file` names the source in messages.
    pub fn from_toml(text: &str, file: &str) -> Result<Self, ConfigError> {
        let raw: FileConfig = toml::from_str(text).map_err(|e| toml_error(&e, text, file))?;
        let period_us = raw.period_us.unwrap_or(150.0);
        let period_s = check_period(period_us)
            .map_err(|m| ConfigError(format!("{file}: key `period_us`: {m}")))?;
        let default_filter = raw.filter.as_deref().unwrap_or("sslkf");
        FilterSpec::parse(default_filter)
            .map_err(|e| e.to_string())
            .and_then(|s| check_server_spec(&s))
            .map_err(|e| ConfigError(format!("{file}: key `filter`: {e}")))?;
        if raw.axis.is_empty() {
            return Err(ConfigError(format!(
                "{file}: no [[axis]] tables: configure at least one axis"
            )));
        }
        if raw.axis.len() > MAX_AXES {
            return Err(ConfigError(format!(
                "{file}: {} axes: at most {MAX_AXES}",
                raw.axis.len()
            )));
        }
        let mut axes: Vec<AxisSetup> = Vec::with_capacity(raw.axis.len());
        for (i, a) in raw.axis.iter().enumerate() {
            let name = a.name.clone().unwrap_or_else(|| format!("axis{i}"));
            let at = |key: &str, msg: String| {
                ConfigError(format!("{file}: axis `{name}` (#{i}): key `{key}`: {msg}"))
            };
            if name.is_empty() {
                return Err(at("name", "must not be empty".into()));
            }
            if axes.iter().any(|x| x.name == name) {
                return Err(at("name", format!("duplicate axis name `{name}`")));
            }
            let cpr = a.counts_per_rev.unwrap_or(8192);
            if !(1..=i64::from(u32::MAX)).contains(&cpr) {
                return Err(at(
                    "counts_per_rev",
                    format!("{cpr}: must be between 1 and 4294967295"),
                ));
            }
            let omega_max_rpm = a.omega_max_rpm.unwrap_or(6000.0);
            if !(omega_max_rpm.is_finite() && omega_max_rpm > 0.0) {
                return Err(at(
                    "omega_max_rpm",
                    format!("{omega_max_rpm}: must be a number > 0 (r/min)"),
                ));
            }
            let accel_max = a.accel_max.unwrap_or(50_000.0);
            if !(accel_max.is_finite() && accel_max > 0.0) {
                return Err(at(
                    "accel_max",
                    format!("{accel_max}: must be a number > 0 (rad/s²)"),
                ));
            }
            let text = a.filter.as_deref().unwrap_or(default_filter);
            let filter = FilterSpec::parse(text).map_err(|e| at("filter", e.to_string()))?;
            check_server_spec(&filter).map_err(|e| at("filter", e))?;
            axes.push(AxisSetup {
                name,
                axis: AxisConfig {
                    counts_per_rev: cpr as u32,
                    period_s,
                    omega_max: omega_max_rpm * TAU / 60.0,
                    accel_max,
                },
                filter,
            });
        }
        let cfg = Self { period_s, axes };
        cfg.check_design(|name, e| {
            let i = cfg_index(&cfg.axes, name);
            format!("{file}: axis `{name}` (#{i}): key `filter` (with counts_per_rev, omega_max_rpm, accel_max, period_us): {e}")
        })?;
        Ok(cfg)
    }

    /// Design every axis's filter once, so that a design error refuses to start.
    fn check_design(
        &self,
        msg: impl Fn(&str, &dyn core::fmt::Display) -> String,
    ) -> Result<(), ConfigError> {
        for a in &self.axes {
            a.filter
                .validate(&a.axis)
                .map_err(|e| ConfigError(msg(&a.name, &e)))?;
        }
        Ok(())
    }
}

/// A TOML or schema error located by line, `[[axis]]` table (with its name when
/// the text parses as TOML) and key, like the validation errors.
fn toml_error(e: &toml::de::Error, text: &str, file: &str) -> ConfigError {
    let msg = e.message().trim();
    let Some(span) = e.span() else {
        return ConfigError(format!("{file}: {msg}"));
    };
    let start = span.start.min(text.len());
    // 1-based: the number of line breaks before the error, plus one.
    let line = text[..start].matches('\n').count() + 1;
    let lines: Vec<&str> = text.lines().collect();
    let here = lines.get(line - 1).map_or("", |l| l.trim());
    let key = here
        .split_once('=')
        .map(|(k, _)| k.trim().trim_matches('"'))
        .filter(|k| !k.is_empty() && !k.starts_with('['));
    // The table the line belongs to: the last header at or above it.
    let header = lines[..line.min(lines.len())]
        .iter()
        .rev()
        .map(|l| l.trim())
        .find(|l| l.starts_with('['));
    let mut at = format!("{file}:{line}: ");
    if header.is_some_and(|h| h.starts_with("[[axis]]")) {
        let i = lines[..line.min(lines.len())]
            .iter()
            .filter(|l| l.trim().starts_with("[[axis]]"))
            .count()
            - 1;
        let name = toml::from_str::<toml::Table>(text).ok().and_then(|t| {
            t.get("axis")?
                .as_array()?
                .get(i)?
                .get("name")?
                .as_str()
                .map(str::to_owned)
        });
        let name = name.unwrap_or_else(|| format!("axis{i}"));
        at += &format!("axis `{name}` (#{i}): ");
    }
    if let Some(k) = key {
        at += &format!("key `{k}`: ");
    }
    ConfigError(format!("{at}{msg}"))
}

fn cfg_index(axes: &[AxisSetup], name: &str) -> usize {
    axes.iter().position(|a| a.name == name).unwrap_or(0)
}

fn check_period(period_us: f64) -> Result<f64, String> {
    if (1.0..=1e6).contains(&period_us) {
        Ok(period_us * 1e-6)
    } else {
        Err(format!("{period_us}: must be between 1 and 1000000 µs"))
    }
}
