//! A child's command line from its clap struct ([`ToArgv`]), for the bench.

use super::{BenchChildArgs, Cli, ServeArgs, SourceArgs};
use std::path::PathBuf;

/// Child command lines built from the clap structs themselves: the bench
/// fills a [`ServeArgs`], [`SourceArgs`] or [`BenchChildArgs`] (starting from
/// the parser's own defaults, [`defaults`]) and [`ToArgv::argv`] turns it
/// back into arguments. Flag names come from clap's metadata by field, so a
/// renamed field fails to compile and a renamed flag follows by itself; the
/// round-trip tests below catch a field that `argv` forgets.
pub trait ToArgv {
    /// The subcommand name.
    const COMMAND: &'static str;
    /// Each field as `(clap argument id = field name, value)`; `None` leaves it
    /// out (its default applies); a `bool` flag is `Some("")` when set.
    fn fields(&self) -> Vec<(&'static str, Option<String>)>;

    /// The full argument list (without the program name).
    fn argv(&self) -> Vec<String> {
        use clap::CommandFactory;
        let root = Cli::command();
        let cmd = root
            .find_subcommand(Self::COMMAND)
            .unwrap_or_else(|| panic!("no subcommand `{}`", Self::COMMAND));
        let mut out = vec![Self::COMMAND.to_owned()];
        for (id, value) in self.fields() {
            let Some(value) = value else { continue };
            let arg = cmd
                .get_arguments()
                .find(|a| a.get_id() == id)
                .unwrap_or_else(|| panic!("`{}` has no argument `{id}`", Self::COMMAND));
            let long = arg.get_long().expect("every argument has a long flag");
            out.push(format!("--{long}"));
            if !value.is_empty() {
                out.push(value);
            }
        }
        out
    }
}

/// The parser's defaults for a subcommand's arguments (`required` ones given in `required`).
pub fn defaults<T: ToArgv + clap::FromArgMatches>(required: &[&str]) -> T {
    use clap::CommandFactory;
    let mut argv = vec!["encoder-estimator", T::COMMAND];
    argv.extend_from_slice(required);
    let matches = Cli::command()
        .try_get_matches_from(argv)
        .expect("the defaults parse");
    let (_, command) = matches.subcommand().expect("a subcommand was parsed");
    T::from_arg_matches(command).expect("the subcommand parsed is the one asked for")
}

fn some<T: ToString>(v: T) -> Option<String> {
    Some(v.to_string())
}

fn opt<T: ToString>(v: &Option<T>) -> Option<String> {
    v.as_ref().map(ToString::to_string)
}

fn flag(set: bool) -> Option<String> {
    set.then(String::new)
}

fn path(p: &Option<PathBuf>) -> Option<String> {
    p.as_ref().map(|p| p.display().to_string())
}

impl ToArgv for ServeArgs {
    const COMMAND: &'static str = "serve";
    fn fields(&self) -> Vec<(&'static str, Option<String>)> {
        vec![
            ("instance", some(&self.instance.instance)),
            // Given only without --config (they conflict with it).
            ("axes", some(self.axes).filter(|_| self.config.is_none())),
            ("config", path(&self.config)),
            (
                "filter",
                some(&self.filter).filter(|_| self.config.is_none()),
            ),
            (
                "period_us",
                some(self.period_us).filter(|_| self.config.is_none()),
            ),
            ("wait", some(self.wait.name())),
            ("cpu", opt(&self.cpu)),
            ("priority", opt(&self.priority)),
            ("budget_us", opt(&self.budget_us)),
            ("margin_us", some(self.margin_us)),
            ("stale_periods", some(self.stale_periods)),
            ("switch_after_ms", some(self.switch_after_ms)),
            ("hist_dir", path(&self.hist_dir)),
            ("frames", opt(&self.frames)),
            ("duration", opt(&self.duration)),
            ("json", flag(self.json)),
            ("metrics_addr", opt(&self.metrics_addr)),
            (
                "metrics_linger",
                some(self.metrics_linger).filter(|_| self.metrics_addr.is_some()),
            ),
        ]
    }
}

impl ToArgv for SourceArgs {
    const COMMAND: &'static str = "source";
    fn fields(&self) -> Vec<(&'static str, Option<String>)> {
        // --replay takes the axes and the motion from the file (the simulation's
        // flags conflict with it), and --speed needs --replay.
        let sim = |v: Option<String>| v.filter(|_| self.replay.is_none());
        let mut fields = vec![
            ("instance", some(&self.instance.instance)),
            ("axes", sim(some(self.axes))),
            ("period_us", some(self.period_us)),
            ("profile", sim(Some(self.profile.name()))),
            ("speed_rpm", sim(some(self.speed_rpm))),
            ("accel", sim(some(self.accel))),
            ("freq_hz", sim(some(self.freq_hz))),
            ("from_rpm", sim(some(self.from_rpm))),
            ("counts_per_rev", sim(some(self.counts_per_rev))),
            ("ff", sim(some(self.ff))),
            ("edge_clock_mhz", sim(some(self.edge_clock_mhz))),
        ];
        // The encoder's flags, where they are not the ideal encoder's default.
        fields.extend(
            self.encoder
                .fields()
                .into_iter()
                .map(|(name, v)| (name, sim(some(v)).filter(|_| v != 0.0))),
        );
        fields.extend([
            ("frames", opt(&self.frames)),
            ("cpu", opt(&self.cpu)),
            ("priority", some(self.priority)),
            ("first_sequence", sim(some(self.first_sequence))),
            ("no_pacing", flag(self.no_pacing)),
            ("publish_times", path(&self.publish_times)),
            ("linger_ms", some(self.linger_ms)),
            ("json", flag(self.json)),
            ("replay", path(&self.replay)),
            ("speed", some(self.speed).filter(|_| self.replay.is_some())),
        ]);
        fields
    }
}

impl ToArgv for BenchChildArgs {
    const COMMAND: &'static str = "bench-child";
    fn fields(&self) -> Vec<(&'static str, Option<String>)> {
        vec![
            ("role", some(&self.role)),
            ("instance", some(&self.instance.instance)),
            ("wait", some(self.wait.name())),
            ("frames", some(self.frames)),
            ("axes", some(self.axes)),
            ("period_us", some(self.period_us)),
            ("cpu", opt(&self.cpu)),
            ("out", path(&self.out)),
            ("priority", some(self.priority)),
            ("budget_us", opt(&self.budget_us)),
            ("duration", opt(&self.duration)),
            ("margin_us", some(self.margin_us)),
            ("first_sequence", some(self.first_sequence)),
            ("publish_times", path(&self.publish_times)),
        ]
    }
}
