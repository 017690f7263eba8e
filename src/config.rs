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

use crate::filter::{AxisConfig, FilterSpec, SpecError};
use core::f64::consts::TAU;
use serde::Deserialize;
use std::path::Path;

/// Largest number of axes a server accepts.
pub const MAX_AXES: usize = 65_536;

/// A configuration the server refuses. `Display` says where ([`at`](Self::at):
/// the file, line, axis and key) and what is wrong with which value; for
/// [`ServerConfig::uniform`]'s arguments it names the argument (`axes 0: …`),
/// and the command line puts its own flag there. [`source`](std::error::Error::source)
/// is the cause when there is one: the file's I/O error, the filter spec's error.
#[derive(Debug)]
pub struct ConfigError {
    at: Option<String>,
    // Boxed: a `SpecError` is large, and every `Result` of this module carries one.
    kind: Box<ConfigErrorKind>,
}

/// What is wrong with a configuration.
#[derive(Debug)]
#[non_exhaustive]
pub enum ConfigErrorKind {
    /// An axis count outside 1..=[`MAX_AXES`] ([`ServerConfig::uniform`]).
    Axes(usize),
    /// A file with more than [`MAX_AXES`] `[[axis]]` tables.
    TooManyAxes(usize),
    /// A file with no `[[axis]]` table.
    NoAxes,
    /// A period outside 1..=10⁶ µs ([`check_period_us`]).
    PeriodUs(f64),
    /// A filter spec that does not parse.
    Spec(SpecError),
    /// A filter spec that only `evaluate`'s simulation can run ([`check_server_spec`]).
    NotForServer(ServerSpecError),
    /// A filter whose design fails with its axis's encoder, limits and period.
    Design {
        /// The axis.
        axis: String,
        /// The filter spec, as given.
        spec: String,
        /// Why the design failed.
        source: SpecError,
    },
    /// The file could not be read.
    Read(std::io::Error),
    /// Any other refusal of a file: TOML syntax, an unknown key, a value out
    /// of range (the value and the allowed range, phrased).
    Invalid(String),
}

impl ConfigError {
    fn new(at: impl Into<String>, kind: ConfigErrorKind) -> Self {
        Self {
            at: Some(at.into()),
            kind: Box::new(kind),
        }
    }

    fn argument(kind: ConfigErrorKind) -> Self {
        Self {
            at: None,
            kind: Box::new(kind),
        }
    }

    /// Where in a file, e.g. ``axes.toml: axis `spindle` (#0): key `filter` ``;
    /// `None` for [`ServerConfig::uniform`]'s arguments.
    pub fn at(&self) -> Option<&str> {
        self.at.as_deref()
    }

    /// What is wrong.
    pub fn kind(&self) -> &ConfigErrorKind {
        &self.kind
    }

    /// What is wrong with the value, without where: `0: must be between 1
    /// and 65536` (`None` when the [`source`](std::error::Error::source) says it).
    pub fn reason(&self) -> Option<String> {
        use ConfigErrorKind as K;
        match &*self.kind {
            K::Axes(n) => Some(format!("{n}: must be between 1 and {MAX_AXES}")),
            K::TooManyAxes(n) => Some(format!("{n} axes: at most {MAX_AXES}")),
            K::NoAxes => Some("no [[axis]] tables: configure at least one axis".into()),
            K::PeriodUs(p) => Some(format!(
                "{p}: must be between {MIN_PERIOD_US} and {MAX_PERIOD_US} µs"
            )),
            K::Read(_) => Some("cannot read".into()),
            K::Invalid(m) => Some(m.clone()),
            K::Spec(_) | K::NotForServer(_) | K::Design { .. } => None,
        }
    }
}

impl core::fmt::Display for ConfigError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        use ConfigErrorKind as K;
        let what = self.reason();
        match (&self.at, &*self.kind) {
            (Some(at), _) => f.write_str(at)?,
            (None, K::Axes(_)) => f.write_str("axes")?,
            (None, K::PeriodUs(_)) => f.write_str("period_us")?,
            (None, K::Spec(_) | K::NotForServer(_)) => f.write_str("filter")?,
            (None, K::Design { axis, spec, .. }) => write!(f, "filter `{spec}` for {axis}")?,
            (None, _) => {}
        }
        match what {
            Some(w) if self.at.is_some() => write!(f, ": {w}"),
            Some(w) => match *self.kind {
                K::Axes(_) | K::PeriodUs(_) => write!(f, " {w}"),
                _ => f.write_str(&w),
            },
            None => Ok(()),
        }
    }
}

impl std::error::Error for ConfigError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        use ConfigErrorKind as K;
        match &*self.kind {
            K::Spec(e) | K::Design { source: e, .. } => Some(e),
            K::NotForServer(e) => Some(e),
            K::Read(e) => Some(e),
            _ => None,
        }
    }
}

/// A filter spec a server cannot honour ([`check_server_spec`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ServerSpecError {
    /// The spec, as given.
    pub spec: String,
}

impl core::fmt::Display for ServerSpecError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(
            f,
            "`{}`: ff= is for `evaluate`'s simulation only (ă = ff × the true acceleration); a server takes ă from each frame's expected_accel: drop ff=",
            self.spec
        )
    }
}

impl std::error::Error for ServerSpecError {}

/// The shortest sampling period a server or a source runs, µs.
pub const MIN_PERIOD_US: f64 = 1.0;
/// The longest sampling period a server or a source runs, µs.
pub const MAX_PERIOD_US: f64 = 1e6;

/// The one check of a sampling period (a server's, a source's, a bench's),
/// in µs: `Ok` the period in seconds.
pub fn check_period_us(period_us: f64) -> Result<f64, ConfigError> {
    if (MIN_PERIOD_US..=MAX_PERIOD_US).contains(&period_us) {
        Ok(period_us * 1e-6)
    } else {
        Err(ConfigError::argument(ConfigErrorKind::PeriodUs(period_us)))
    }
}

/// The one check of an axis count (a server's, a source's, a bench's).
pub fn check_axes(axes: usize) -> Result<(), ConfigError> {
    if axes == 0 || axes > MAX_AXES {
        Err(ConfigError::argument(ConfigErrorKind::Axes(axes)))
    } else {
        Ok(())
    }
}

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
pub fn check_server_spec(spec: &FilterSpec) -> Result<(), ServerSpecError> {
    if spec.ff != 0.0 {
        return Err(ServerSpecError {
            spec: spec.text.clone(),
        });
    }
    Ok(())
}

impl ServerConfig {
    /// `axes` axes of the paper's drive at `period_us`, all with `filter`.
    pub fn uniform(axes: usize, period_us: f64, filter: &str) -> Result<Self, ConfigError> {
        check_axes(axes)?;
        let period_s = check_period_us(period_us)?;
        let spec = FilterSpec::parse(filter)
            .map_err(|e| ConfigError::argument(ConfigErrorKind::Spec(e)))?;
        check_server_spec(&spec)
            .map_err(|e| ConfigError::argument(ConfigErrorKind::NotForServer(e)))?;
        let axis = AxisConfig {
            period_s,
            ..AxisConfig::PAPER_DRIVE
        };
        let cfg = Self {
            period_s,
            axes: AxisSetup::uniform(axes, axis, &spec),
        };
        cfg.check_design(|_| None)?;
        Ok(cfg)
    }

    /// Read and validate a TOML file.
    pub fn from_file(path: &Path) -> Result<Self, ConfigError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path)
            .map_err(|e| ConfigError::new(&file, ConfigErrorKind::Read(e)))?;
        Self::from_toml(&text, &file)
    }

    /// Parse and validate TOML text; `file` names the source in messages.
    pub fn from_toml(text: &str, file: &str) -> Result<Self, ConfigError> {
        let raw: FileConfig = toml::from_str(text).map_err(|e| toml_error(&e, text, file))?;
        let period_us = raw.period_us.unwrap_or(150.0);
        let period_s = check_period_us(period_us).map_err(|e| ConfigError {
            at: Some(format!("{file}: key `period_us`")),
            kind: e.kind,
        })?;
        let default_filter = raw.filter.as_deref().unwrap_or("sslkf");
        let at_filter = || format!("{file}: key `filter`");
        let spec = FilterSpec::parse(default_filter)
            .map_err(|e| ConfigError::new(at_filter(), ConfigErrorKind::Spec(e)))?;
        check_server_spec(&spec)
            .map_err(|e| ConfigError::new(at_filter(), ConfigErrorKind::NotForServer(e)))?;
        if raw.axis.is_empty() {
            return Err(ConfigError::new(file, ConfigErrorKind::NoAxes));
        }
        if raw.axis.len() > MAX_AXES {
            return Err(ConfigError::new(
                file,
                ConfigErrorKind::TooManyAxes(raw.axis.len()),
            ));
        }
        let mut axes: Vec<AxisSetup> = Vec::with_capacity(raw.axis.len());
        for (i, a) in raw.axis.iter().enumerate() {
            let name = a.name.clone().unwrap_or_else(|| format!("axis{i}"));
            let shown = shorten(&name);
            let place = |key: &str| format!("{file}: axis `{shown}` (#{i}): key `{key}`");
            let at = |key: &str, msg: String| {
                ConfigError::new(place(key), ConfigErrorKind::Invalid(msg))
            };
            if name.is_empty() {
                return Err(at("name", "must not be empty".into()));
            }
            if axes.iter().any(|x| x.name == name) {
                return Err(at("name", format!("duplicate axis name `{name}`")));
            }
            if let Some(why) = unaddressable(&name) {
                return Err(at("name", why));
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
            let filter = FilterSpec::parse(text)
                .map_err(|e| ConfigError::new(place("filter"), ConfigErrorKind::Spec(e)))?;
            check_server_spec(&filter)
                .map_err(|e| ConfigError::new(place("filter"), ConfigErrorKind::NotForServer(e)))?;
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
        cfg.check_design(|name| {
            let i = cfg_index(&cfg.axes, name);
            Some(format!("{file}: axis `{name}` (#{i}): key `filter` (with counts_per_rev, omega_max_rpm, accel_max, period_us)"))
        })?;
        Ok(cfg)
    }

    /// Design every axis's filter once, so that a design error refuses to
    /// start; `at` places an axis's error in a file (`None`: an argument).
    fn check_design(&self, at: impl Fn(&str) -> Option<String>) -> Result<(), ConfigError> {
        for a in &self.axes {
            a.filter.validate(&a.axis).map_err(|source| ConfigError {
                at: at(&a.name),
                kind: Box::new(ConfigErrorKind::Design {
                    axis: a.name.clone(),
                    spec: a.filter.text.clone(),
                    source,
                }),
            })?;
        }
        Ok(())
    }
}

/// A TOML or schema error located by line, `[[axis]]` table (with its name when
/// the text parses as TOML) and key, like the validation errors.
fn toml_error(e: &toml::de::Error, text: &str, file: &str) -> ConfigError {
    let msg = e.message().trim();
    let Some(span) = e.span() else {
        return ConfigError::new(file, ConfigErrorKind::Invalid(msg.to_owned()));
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
    let mut at = format!("{file}:{line}");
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
        at += &format!(": axis `{name}` (#{i})");
    }
    if let Some(k) = key {
        at += &format!(": key `{k}`");
    }
    ConfigError::new(at, ConfigErrorKind::Invalid(msg.to_owned()))
}

/// `name` for a message: a name too long to address is cut to its first
/// 32 characters (a 100 kB name would be the whole message).
fn shorten(name: &str) -> std::borrow::Cow<'_, str> {
    match name.char_indices().nth(32) {
        Some((cut, _)) if name.len() > crate::ipc::abi::CONTROL_NAME_LEN => {
            format!("{}…", &name[..cut]).into()
        }
        _ => name.into(),
    }
}

/// Why `tune --axis NAME` (the control wire) could not address an axis of
/// this name, if it could not: longer than the request's name field, a
/// control character (NUL ends the field, a newline breaks `tune --show`),
/// or digits only (read as the axis index).
fn unaddressable(name: &str) -> Option<String> {
    use crate::ipc::abi::CONTROL_NAME_LEN;
    if name.len() > CONTROL_NAME_LEN {
        return Some(format!(
            "{} bytes: at most {CONTROL_NAME_LEN} (what a control request carries)",
            name.len()
        ));
    }
    if name.chars().any(char::is_control) {
        return Some(format!(
            "{name:?}: must not contain control characters (NUL, newline, tab, …)"
        ));
    }
    // `tune --axis` reads what parses as a u32 as the index (digits, or `+` and digits).
    if name.parse::<u32>().is_ok() || name.bytes().all(|b| b.is_ascii_digit()) {
        return Some(format!(
            "`{name}`: a number reads as an axis index (`tune --axis {name}`); add a letter"
        ));
    }
    None
}

fn cfg_index(axes: &[AxisSetup], name: &str) -> usize {
    axes.iter().position(|a| a.name == name).unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::log::chain;

    #[test]
    fn uniform_names_the_argument_not_a_flag_fails() {
        let e = ServerConfig::uniform(0, 150.0, "sslkf").unwrap_err();
        assert!(matches!(e.kind(), ConfigErrorKind::Axes(0)), "{e:?}");
        assert_eq!(e.to_string(), "axes 0: must be between 1 and 65536");
        let e = ServerConfig::uniform(8, 0.5, "sslkf").unwrap_err();
        assert_eq!(e.reason().unwrap(), "0.5: must be between 1 and 1000000 µs");
        let e = ServerConfig::uniform(8, 150.0, "sslkf:ff=1").unwrap_err();
        assert!(
            matches!(e.kind(), ConfigErrorKind::NotForServer(_)),
            "{e:?}"
        );
        assert!(
            chain(&e).starts_with("filter: `sslkf:ff=1`: ff= is for"),
            "{e}"
        );
        let e = ServerConfig::uniform(8, 150.0, "sslkf:p0=1e-9").unwrap_err();
        assert!(matches!(e.kind(), ConfigErrorKind::Design { .. }), "{e:?}");
        assert!(!chain(&e).contains("--"), "{e}");
    }

    #[test]
    fn names_tune_could_not_address_are_refused_fails() {
        let file = |name: &str| format!("[[axis]]\nname = {name:?}\n");
        let long = "a".repeat(65);
        for (name, needle) in [
            ("7", "a number reads as an axis index"),
            ("0042", "a number reads"),
            ("+1", "a number reads"),
            ("99999999999", "a number reads"),
            ("x\ny", "control characters"),
            ("x\ty", "control characters"),
            (long.as_str(), "65 bytes: at most 64"),
        ] {
            let e = ServerConfig::from_toml(&file(name), "f.toml").unwrap_err();
            let line = chain(&e);
            assert!(
                line.contains("key `name`") && line.contains(needle),
                "{name:?}: {line}"
            );
        }
        let nul = ServerConfig::from_toml("[[axis]]\nname = \"x\\u0000y\"\n", "f.toml");
        assert!(chain(&nul.unwrap_err()).contains("control characters"));
        // The location of a long name is cut, not the whole name.
        let e = ServerConfig::from_toml(&file(&"b".repeat(100_000)), "f.toml").unwrap_err();
        assert!(chain(&e).len() < 200, "{}", chain(&e).len());
        for name in ["a".repeat(64), "x7".into(), "7x".into(), "spindle ü".into()] {
            let cfg = ServerConfig::from_toml(&file(&name), "f.toml").unwrap();
            assert_eq!(cfg.axes[0].name, name);
        }
    }

    #[test]
    fn file_errors_say_where_and_the_cause_once_fails() {
        let e = ServerConfig::from_toml("period_us = 0\n[[axis]]\n", "f.toml").unwrap_err();
        assert_eq!(
            chain(&e),
            "f.toml: key `period_us`: 0: must be between 1 and 1000000 µs"
        );
        let text = "[[axis]]\nname = \"x\"\nfilter = \"sslkf:p0=1e-9\"\n";
        let e = ServerConfig::from_toml(text, "f.toml").unwrap_err();
        let line = chain(&e);
        assert!(
            line.starts_with("f.toml: axis `x` (#0): key `filter` (with "),
            "{line}"
        );
        let cause = std::error::Error::source(&e).unwrap().to_string();
        assert_eq!(line.matches(&cause).count(), 1, "{line}");
        let e = ServerConfig::from_file(Path::new("/nonexistent/c.toml")).unwrap_err();
        assert!(matches!(e.kind(), ConfigErrorKind::Read(_)), "{e:?}");
        assert!(
            chain(&e).starts_with("/nonexistent/c.toml: cannot read: "),
            "{}",
            chain(&e)
        );
        let e = ServerConfig::from_toml("[[axis]]\nomega_max = 3\n", "f.toml").unwrap_err();
        assert!(
            chain(&e).starts_with("f.toml:2: axis `axis0` (#0): key `omega_max`: "),
            "{e}"
        );
    }
}
