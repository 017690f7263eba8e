//! The command line (what follows `loadusr -Wn ee encoder-estimator-hal` in a `.hal` file).

use std::path::PathBuf;

use encoder_estimator::config::ServerConfig;

/// The filter `--serve` gives every axis unless `--filter` says otherwise: the
/// SSLKF with its poles at 50/50 rad/s, φ = 40°, a compromise for 100–1000
/// ppr encoders sampled at 1 ms (docs/linuxcnc.md#choosing-the-filter).
pub const DEFAULT_FILTER: &str = "sslkf:p0=50,w=50,phi=40";
/// The SCHED_FIFO priority the component takes when `--priority` is not given
/// and CAP_SYS_NICE permits it: below the server's default 80, so that the
/// server it waits for is never preempted by it (issue 37: the two-line recipe
/// without `--priority` missed 260 of 1 248 periods on a busy machine).
pub const DEFAULT_PRIORITY: i32 = 70;

pub const HELP: &str = "\
encoder-estimator-hal: a LinuxCNC userspace HAL component that sends encoder counts
from HAL pins to an encoder-estimator server every period and puts its estimates
(position, velocity, acceleration) back on HAL pins.

In a .hal file (two lines, after the encoder that produces the counts):

    loadusr -Wn ee encoder-estimator-hal --name ee --instance spindle --axes 1 --serve \\
        --period-us 1000 --counts-per-rev 400 --position-scale 400
    net spindle-counts encoder.0.rawcounts => ee.0.counts

(`-Wn ee`: halcmd waits until the component named `ee` is ready; plain `-W` would
wait for one named after the program.)

PINS (N = 0 .. axes-1; velocities in position-scale units per second, like LinuxCNC's encoder)
    <name>.N.counts          s32   in   raw accumulated count (encoder.N.rawcounts, hm2_*.encoder.NN.rawcounts)
    <name>.N.expected-accel  float in   expected acceleration, units/s^2 (feed-forward; 0 if unknown)
    <name>.N.edge-age-ns     u32   in   ns from the last count edge to the moment the counts were read
                                         (for the sslkf:edges filter; 0xFFFFFFFF = unknown, the default;
                                         edge-age.N.edge-age-ns of linuxcnc/hal/edge_age.comp)
    <name>.N.edge-seq        u32   in   the writer's sequence (edge-age.N.sample-seq): counts and
                                         edge-age-ns are read until it is even and unchanged around them
    <name>.N.position        float out  filtered position, units (counts / position-scale)
    <name>.N.velocity        float out  units/s
    <name>.N.acceleration    float out  units/s^2
    <name>.N.status          u32   out  the server's axis status bits (docs/wire-format.md)
    <name>.N.valid           bit   out  the estimates are fresh and trustworthy (gate your loop on it)
    <name>.frames            u32   out  sample frames sent
    <name>.misses            u32   out  periods not answered in time, or skipped because this component woke
                                         more than 1/4 period late (the server predicts through those)
    <name>.connected         bit   out  a server answers (false: none, dead, or mismatched)

OPTIONS
    --name NAME            HAL component name and pin prefix [default: ee]
    --instance NAME        server instance (iceoryx2 services encoder-estimator/NAME/...) [default: default]
    --axes N               number of axes [default: 1]
    --period-us US         sampling period of this component, microseconds [default: 1000]
                           (the servo thread's period is the natural choice)
    --counts-per-rev C     counts per revolution (after x4 decoding: 4 x ppr); one value, or one per
                           axis separated by commas. Required.
    --position-scale S     counts per user unit, as LinuxCNC's encoder.N.position-scale; one value or
                           one per axis [default: counts-per-rev, i.e. revolutions]
    --serve                start `encoder-estimator serve` (found beside this binary, else on PATH)
                           with these axes, period, counts/rev and filter; stop it on exit
    --filter SPEC          filter of every axis, with --serve [default: sslkf:p0=50,w=50,phi=40];
                           e.g. sslkf, sslkf:edges, sdkf, m-method, iir:tau=5 (docs/filters.md)
    --serve-config FILE    with --serve: the server's own axes.toml (docs/server.md) instead of one
                           generated from the flags, e.g. for a filter per axis; --axes, --period-us
                           and --counts-per-rev default to the file's and must agree with it
    --omega-max-rpm R      largest speed, r/min, with --serve (fixed-point range, count-jump limit) [default: 6000]
    --accel-max A          largest acceleration, rad/s^2, with --serve [default: 50000]
    --server PATH          the encoder-estimator binary for --serve
    --serve-arg ARG        one more argument for `encoder-estimator serve` (repeatable), e.g.
                           --serve-arg --cpu --serve-arg 1
    --timeout-ms MS        no answer for this long: connected and valid go false [default: 20 periods, >= 20]
    --priority P           SCHED_FIFO priority of this component's thread (needs CAP_SYS_NICE); 0 = normal
                           [default: 70 when permitted, else normal, said once at start]
    --help                 this text
    --version              the version

Without --serve the component attaches to a server already running on --instance
(`encoder-estimator serve --instance NAME --config ...`, e.g. a systemd unit) and refuses
one with another axis count; a server whose estimates disagree with the counts (another
period or counts/rev) is reported and not used. A missing or dead server never blocks
HAL: connected and valid are false until one answers.

Run it as the LinuxCNC user (rtapi_app refuses root); see docs/linuxcnc.md.
";

/// Parsed options.
#[derive(Debug, Clone, PartialEq)]
pub struct Args {
    pub name: String,
    pub instance: String,
    pub axes: usize,
    pub period_us: f64,
    pub counts_per_rev: Vec<u32>,
    pub position_scale: Vec<f64>,
    pub serve: bool,
    pub filter: String,
    pub serve_config: Option<PathBuf>,
    pub omega_max_rpm: f64,
    pub accel_max: f64,
    pub server: Option<PathBuf>,
    pub serve_args: Vec<String>,
    pub timeout_ms: Option<f64>,
    /// `None`: [`DEFAULT_PRIORITY`] when permitted, else normal (said once).
    pub priority: Option<i32>,
}

/// What the command line asks for.
#[derive(Debug, PartialEq)]
pub enum Parsed {
    Run(Box<Args>),
    Help,
    Version,
}

fn list<T: core::str::FromStr>(flag: &str, text: &str) -> Result<Vec<T>, String> {
    text.split(',')
        .map(|v| {
            v.trim()
                .parse()
                .map_err(|_| format!("{flag}: `{v}` is not a valid value"))
        })
        .collect()
}

fn per_axis<T: Copy>(flag: &str, mut values: Vec<T>, axes: usize) -> Result<Vec<T>, String> {
    match values.len() {
        1 => Ok(vec![values[0]; axes]),
        n if n == axes => Ok(values),
        n => {
            values.truncate(0);
            Err(format!(
                "{flag}: {n} values for {axes} axes (give one, or one per axis)"
            ))
        }
    }
}

/// The flags as given, before their checks and the `--serve-config` file's defaults.
struct Given {
    name: String,
    instance: String,
    axes: Option<usize>,
    period_us: Option<f64>,
    serve_config: Option<PathBuf>,
    cpr: Option<String>,
    scale: Option<String>,
    serve: bool,
    filter: String,
    omega_max_rpm: f64,
    accel_max: f64,
    server: Option<PathBuf>,
    serve_args: Vec<String>,
    timeout_ms: Option<f64>,
    priority: Option<i32>,
}

/// What `--serve-config FILE` says: its path, axes, period (µs) and counts/rev.
type FileAxes = (PathBuf, usize, f64, Vec<u32>);

/// Parses the arguments after the program name.
pub fn parse(argv: impl IntoIterator<Item = String>) -> Result<Parsed, String> {
    let g = match read_flags(argv)? {
        Ok(given) => given,
        Err(help_or_version) => return Ok(help_or_version),
    };
    let Given {
        name,
        instance,
        axes,
        period_us,
        serve_config,
        cpr,
        scale,
        serve,
        filter,
        omega_max_rpm,
        accel_max,
        server,
        serve_args,
        timeout_ms,
        priority,
    } = g;
    if name.is_empty() || name.contains(|c: char| c.is_whitespace() || c == '.') {
        return Err(format!(
            "--name `{name}`: a HAL name without spaces or dots"
        ));
    }
    let file = serve_config_file(serve_config.as_ref(), serve, axes, period_us)?;
    let axes = axes.or(file.as_ref().map(|f| f.1)).unwrap_or(1);
    let period_us = period_us.or(file.as_ref().map(|f| f.2)).unwrap_or(1000.0);
    if axes == 0 || axes > 64 {
        return Err(format!("--axes {axes}: 1 to 64"));
    }
    if !(period_us.is_finite() && (50.0..=1_000_000.0).contains(&period_us)) {
        return Err(format!(
            "--period-us {period_us}: 50 to 1000000 µs (a userspace component cannot keep a faster period)"
        ));
    }
    let counts_per_rev = counts_per_rev(cpr, file.as_ref(), axes)?;
    let position_scale = match scale {
        Some(s) => per_axis(
            "--position-scale",
            list::<f64>("--position-scale", &s)?,
            axes,
        )?,
        None => counts_per_rev.iter().map(|&c| f64::from(c)).collect(),
    };
    if let Some(s) = position_scale.iter().find(|s| !s.is_finite() || **s == 0.0) {
        return Err(format!("--position-scale {s}: a finite, non-zero number"));
    }
    if let Some(t) = timeout_ms
        && !(t.is_finite() && t > 0.0)
    {
        return Err(format!("--timeout-ms {t}: a positive number"));
    }
    if let Some(priority) = priority
        && !(0..=99).contains(&priority)
    {
        return Err(format!("--priority {priority}: 0 to 99"));
    }
    Ok(Parsed::Run(Box::new(Args {
        name,
        instance,
        axes,
        period_us,
        counts_per_rev,
        position_scale,
        serve,
        filter,
        serve_config,
        omega_max_rpm,
        accel_max,
        server,
        serve_args,
        timeout_ms,
        priority,
    })))
}

/// Reads the flags (their values parsed, not yet checked); `Err` is `--help`
/// or `--version`, which end the reading.
fn read_flags(argv: impl IntoIterator<Item = String>) -> Result<Result<Given, Parsed>, String> {
    let mut it = argv.into_iter();
    let mut g = Given {
        name: "ee".to_owned(),
        instance: "default".to_owned(),
        axes: None,
        period_us: None,
        serve_config: None,
        cpr: None,
        scale: None,
        serve: false,
        filter: DEFAULT_FILTER.to_owned(),
        omega_max_rpm: 6000.0,
        accel_max: 50_000.0,
        server: None,
        serve_args: Vec::new(),
        timeout_ms: None,
        priority: None,
    };
    while let Some(arg) = it.next() {
        let (flag, inline) = match arg.split_once('=') {
            Some((f, v)) if f.starts_with("--") => (f.to_owned(), Some(v.to_owned())),
            _ => (arg.clone(), None),
        };
        let mut value = || -> Result<String, String> {
            inline
                .clone()
                .or_else(|| it.next())
                .ok_or_else(|| format!("{flag} needs a value (see --help)"))
        };
        fn num<T: core::str::FromStr>(flag: &str, v: String) -> Result<T, String> {
            v.parse()
                .map_err(|_| format!("{flag}: `{v}` is not a valid number"))
        }
        match flag.as_str() {
            "-h" | "--help" => return Ok(Err(Parsed::Help)),
            "-V" | "--version" => return Ok(Err(Parsed::Version)),
            "--name" => g.name = value()?,
            "--instance" => g.instance = value()?,
            "--axes" => g.axes = Some(num(&flag, value()?)?),
            "--period-us" => g.period_us = Some(num(&flag, value()?)?),
            "--serve-config" => g.serve_config = Some(PathBuf::from(value()?)),
            "--counts-per-rev" => g.cpr = Some(value()?),
            "--position-scale" => g.scale = Some(value()?),
            "--serve" => g.serve = true,
            "--filter" => g.filter = value()?,
            "--omega-max-rpm" => g.omega_max_rpm = num(&flag, value()?)?,
            "--accel-max" => g.accel_max = num(&flag, value()?)?,
            "--server" => g.server = Some(PathBuf::from(value()?)),
            "--serve-arg" => g.serve_args.push(value()?),
            "--timeout-ms" => g.timeout_ms = Some(num(&flag, value()?)?),
            "--priority" => g.priority = Some(num(&flag, value()?)?),
            other => return Err(format!("unknown argument `{other}` (see --help)")),
        }
    }
    Ok(Ok(g))
}

/// `--serve-config`: the file's axes, period and counts/rev, unless the flags
/// say (and agree).
fn serve_config_file(
    serve_config: Option<&PathBuf>,
    serve: bool,
    axes: Option<usize>,
    period_us: Option<f64>,
) -> Result<Option<FileAxes>, String> {
    let Some(path) = serve_config else {
        return Ok(None);
    };
    if !serve {
        return Err("--serve-config needs --serve".into());
    }
    let c = ServerConfig::from_file(path).map_err(|e| encoder_estimator::log::chain(&e))?;
    let f_axes = c.axes.len();
    let f_period = c.period_s * 1e6;
    let f_cpr: Vec<u32> = c.axes.iter().map(|a| a.axis.counts_per_rev).collect();
    if let Some(n) = axes
        && n != f_axes
    {
        return Err(format!(
            "--axes {n} but {} configures {f_axes} axes",
            path.display()
        ));
    }
    if let Some(p) = period_us
        && (p - f_period).abs() > 1e-6 * f_period
    {
        return Err(format!(
            "--period-us {p} but {} has period_us = {f_period}",
            path.display()
        ));
    }
    Ok(Some((path.clone(), f_axes, f_period, f_cpr)))
}

/// `--counts-per-rev` (one, or one per axis), else the `--serve-config` file's;
/// the two agree, and every value is at least 4.
fn counts_per_rev(
    cpr: Option<String>,
    file: Option<&FileAxes>,
    axes: usize,
) -> Result<Vec<u32>, String> {
    let counts_per_rev = match (cpr, file) {
        (Some(cpr), _) => per_axis(
            "--counts-per-rev",
            list::<u32>("--counts-per-rev", &cpr)?,
            axes,
        )?,
        (None, Some(f)) => f.3.clone(),
        (None, None) => {
            return Err("--counts-per-rev is required: the counts per revolution after decoding (4 × ppr for quadrature)".into());
        }
    };
    if let Some((path, _, _, f_cpr)) = file
        && *f_cpr != counts_per_rev
    {
        return Err(format!(
            "--counts-per-rev {counts_per_rev:?} but {} has {f_cpr:?}",
            path.display()
        ));
    }
    if let Some(c) = counts_per_rev.iter().find(|&&c| c < 4) {
        return Err(format!("--counts-per-rev {c}: at least 4"));
    }
    Ok(counts_per_rev)
}

impl Args {
    /// The period, ns.
    pub fn period_ns(&self) -> u64 {
        (self.period_us * 1000.0).round() as u64
    }

    /// No answer for this long: disconnected.
    pub fn timeout_ns(&self) -> u64 {
        match self.timeout_ms {
            Some(ms) => (ms * 1e6) as u64,
            None => (20 * self.period_ns()).max(20_000_000),
        }
    }

    /// The `--config` text `--serve` gives the server: the `--serve-config` file's, or one from the flags.
    pub fn server_config(&self) -> Result<String, String> {
        match &self.serve_config {
            Some(p) => std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display())),
            None => Ok(self.generated_config()),
        }
    }

    /// The server configuration the flags describe.
    pub fn generated_config(&self) -> String {
        let mut s = format!(
            "# written by encoder-estimator-hal --serve for HAL component `{}`\n\
             period_us = {:?}\nfilter = \"{}\"\n",
            self.name,
            self.period_us,
            self.filter.replace('\\', "\\\\").replace('"', "\\\"")
        );
        for (i, cpr) in self.counts_per_rev.iter().enumerate() {
            s.push_str(&format!(
                "\n[[axis]]\nname = \"{}.{i}\"\ncounts_per_rev = {cpr}\nomega_max_rpm = {:?}\naccel_max = {:?}\n",
                self.name, self.omega_max_rpm, self.accel_max
            ));
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(line: &str) -> Result<Args, String> {
        match parse(line.split_whitespace().map(str::to_owned))? {
            Parsed::Run(a) => Ok(*a),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn the_issue_line_parses_works() {
        let a = run("--name ee --instance spindle --axes 1 --serve --period-us 1000 --counts-per-rev 400 --position-scale 400").unwrap();
        assert_eq!(a.name, "ee");
        assert_eq!(a.instance, "spindle");
        assert!(a.serve);
        assert_eq!(a.counts_per_rev, [400]);
        assert_eq!(a.position_scale, [400.0]);
        assert_eq!(a.period_ns(), 1_000_000);
        assert_eq!(a.timeout_ns(), 20_000_000);
        assert_eq!(a.filter, DEFAULT_FILTER);
        // Issue 37: no --priority is "SCHED_FIFO when permitted", not "normal".
        assert_eq!(a.priority, None);
        assert_eq!(
            run("--counts-per-rev 400 --priority 0").unwrap().priority,
            Some(0)
        );
        assert!(run("--counts-per-rev 400 --priority 100").is_err());
    }

    #[test]
    fn per_axis_lists_and_defaults_works() {
        let a = run("--axes 3 --counts-per-rev 400,4000,10000 --filter=sdkf").unwrap();
        assert_eq!(a.counts_per_rev, [400, 4000, 10000]);
        assert_eq!(a.position_scale, [400.0, 4000.0, 10000.0]);
        assert_eq!(a.filter, "sdkf");
        let a = run("--axes 2 --counts-per-rev 400 --position-scale -200").unwrap();
        assert_eq!(a.position_scale, [-200.0, -200.0]);
        assert!(
            run("--axes 2 --counts-per-rev 1,2,3")
                .unwrap_err()
                .contains("3 values for 2 axes")
        );
    }

    #[test]
    fn mistakes_say_what_to_do_works() {
        assert!(
            run("--axes 1")
                .unwrap_err()
                .contains("--counts-per-rev is required")
        );
        assert!(
            run("--counts-per-rev 400 --bogus")
                .unwrap_err()
                .contains("unknown argument `--bogus`")
        );
        assert!(
            run("--counts-per-rev 400 --axes")
                .unwrap_err()
                .contains("--axes needs a value")
        );
        assert!(
            run("--counts-per-rev x")
                .unwrap_err()
                .contains("`x` is not a valid value")
        );
        assert!(
            run("--counts-per-rev 400 --name a.b")
                .unwrap_err()
                .contains("without spaces or dots")
        );
        assert!(
            run("--counts-per-rev 400 --period-us 10")
                .unwrap_err()
                .contains("50 to")
        );
        assert!(
            run("--counts-per-rev 400 --position-scale 0")
                .unwrap_err()
                .contains("non-zero")
        );
        assert_eq!(parse(["--help".to_owned()]), Ok(Parsed::Help));
    }

    #[test]
    fn server_config_is_the_servers_toml_works() {
        let a = run(
            "--name sp --axes 2 --counts-per-rev 400,8192 --period-us 500 --filter sslkf:edges",
        )
        .unwrap();
        let toml = a.generated_config();
        assert!(toml.contains("period_us = 500.0\n"), "{toml}");
        assert!(toml.contains("filter = \"sslkf:edges\"\n"), "{toml}");
        assert!(
            toml.contains("name = \"sp.1\"\ncounts_per_rev = 8192\n"),
            "{toml}"
        );
        assert_eq!(toml.matches("[[axis]]").count(), 2);
    }

    #[test]
    fn serve_config_supplies_and_checks_works() {
        let dir = std::env::temp_dir().join(format!("ee-hal-args-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("axes.toml");
        std::fs::write(
            &f,
            "period_us = 500.0\n[[axis]]\ncounts_per_rev = 400\nfilter = \"sdkf\"\n[[axis]]\ncounts_per_rev = 4000\n",
        )
        .unwrap();
        let p = f.display();
        let a = run(&format!("--serve --serve-config {p}")).unwrap();
        assert_eq!((a.axes, a.period_us), (2, 500.0));
        assert_eq!(a.counts_per_rev, [400, 4000]);
        assert!(a.server_config().unwrap().contains("sdkf"));
        assert!(
            run(&format!("--serve --serve-config {p} --axes 3"))
                .unwrap_err()
                .contains("configures 2 axes")
        );
        assert!(
            run(&format!("--serve --serve-config {p} --period-us 1000"))
                .unwrap_err()
                .contains("period_us = 500")
        );
        assert!(
            run(&format!("--serve --serve-config {p} --counts-per-rev 400"))
                .unwrap_err()
                .contains("has [400, 4000]")
        );
        assert!(
            run(&format!("--serve-config {p}"))
                .unwrap_err()
                .contains("needs --serve")
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn help_names_every_flag_works() {
        for flag in [
            "--name",
            "--instance",
            "--axes",
            "--period-us",
            "--counts-per-rev",
            "--position-scale",
            "--serve",
            "--filter",
            "--serve-config",
            "--omega-max-rpm",
            "--accel-max",
            "--server",
            "--serve-arg",
            "--timeout-ms",
            "--priority",
        ] {
            assert!(HELP.contains(&format!("    {flag} ")), "{flag}");
        }
        assert!(HELP.contains(DEFAULT_FILTER));
    }
}
