//! The checks and error wordings the commands share: durations, output
//! files, `--cpu`, `--priority`, axes and period, configuration errors.

/// The longest duration any flag takes, s (~31.7 years: far beyond any run,
/// far below what `Instant + Duration` can hold).
pub const MAX_SECONDS: f64 = 1e9;

/// The one parser of every duration flag given in seconds (`serve
/// --duration`, `monitor --timeout`, `record --duration/--timeout`, `check
/// --duration`, `bench --soak`, `serve --metrics-linger`): a finite number
/// from 0 to [`MAX_SECONDS`]. Commands that need more than 0 say so after.
pub fn seconds(text: &str) -> Result<f64, String> {
    let v: f64 = text
        .trim()
        .parse()
        .map_err(|_| format!("`{text}` is not a number of seconds"))?;
    if !(v.is_finite() && (0.0..=MAX_SECONDS).contains(&v)) {
        return Err(format!(
            "{text} s: must be a number of seconds from 0 to {MAX_SECONDS:e}"
        ));
    }
    Ok(v)
}

/// Checks at start that an output file (`--plot`, `--csv`) can be written, so
/// a long run does not end in a lost result: an existing file is opened for
/// writing (not truncated), a new one created and removed again. The error is
/// one line in plain words naming the flag.
pub fn check_output_file(flag: &str, path: &std::path::Path) -> anyhow::Result<()> {
    let result = if path.exists() {
        std::fs::OpenOptions::new().write(true).open(path).map(drop)
    } else {
        std::fs::File::create(path).and_then(|_| std::fs::remove_file(path))
    };
    result.map_err(|e| anyhow::anyhow!("{flag} {}: cannot write this file: {e}", path.display()))
}

/// An error in plain words: the I/O error inside it if there is one (a
/// plotting error's Display is Rust debug text, `ImageError(IoError(Os …`).
pub fn plain(e: &anyhow::Error) -> String {
    e.chain()
        .find_map(|c| c.downcast_ref::<std::io::Error>().map(ToString::to_string))
        .unwrap_or_else(|| e.to_string())
}

/// The one check of every `--cpu` flag, with one wording.
pub fn check_cpu(cpu: usize) -> anyhow::Result<usize> {
    use encoder_estimator::rt::sched;
    if cpu >= 1024 || sched::pin_check(cpu).is_err() {
        anyhow::bail!(
            "--cpu {cpu}: no such CPU available to this process (have {})",
            sched::cpu_count()
        );
    }
    Ok(cpu)
}

/// Makes the calling thread the real-time one of a `source` or `record`:
/// pinned to `--cpu` (checked; an error names the flag), SCHED_FIFO at
/// `--priority` when above 0 (a refusal is a warning: it runs SCHED_OTHER),
/// and a 1 ns timer slack.
pub fn make_realtime(cpu: Option<usize>, priority: i32) -> anyhow::Result<()> {
    use encoder_estimator::rt::sched;
    check_priority(priority)?;
    if let Some(cpu) = cpu {
        sched::pin(check_cpu(cpu)?).map_err(|e| anyhow::anyhow!("--cpu {cpu}: {e}"))?;
    }
    if priority > 0 {
        if let Err(e) = sched::set_fifo(priority) {
            eprintln!("warning: SCHED_FIFO {priority} refused ({e}); running SCHED_OTHER");
        }
    }
    let _ = sched::timer_slack_1ns();
    Ok(())
}

/// `--priority`: SCHED_FIFO's range, or 0 for SCHED_OTHER. A value outside
/// it is a mistake, refused; a valid one the system does not permit is a
/// warning, and the command runs SCHED_OTHER ([`make_realtime`]).
pub fn check_priority(priority: i32) -> anyhow::Result<()> {
    if !(0..=99).contains(&priority) {
        anyhow::bail!("--priority {priority}: must be between 0 (SCHED_OTHER) and 99");
    }
    Ok(())
}

/// Checks shared by the commands that publish frames: the library's own
/// checks of an axis count and a period, the ones a server makes.
pub fn check_axes_and_period(axes: usize, period_us: f64) -> anyhow::Result<()> {
    use encoder_estimator::config;
    config::check_axes(axes).map_err(flagged)?;
    config::check_period_us(period_us).map_err(flagged)?;
    Ok(())
}

/// A configuration error worded for the command line: an error of
/// `ServerConfig::uniform`'s arguments names the flag that gave the value
/// (`--axes 0: must be between 1 and 65536`); a file's error names the file.
pub fn flagged(e: encoder_estimator::config::ConfigError) -> anyhow::Error {
    use encoder_estimator::config::ConfigErrorKind as K;
    if e.at().is_some() {
        return e.into();
    }
    let flag = match e.kind() {
        K::Axes(_) => "--axes".to_owned(),
        K::PeriodUs(_) => "--period-us".to_owned(),
        K::Spec(_) | K::NotForServer(_) => "--filter".to_owned(),
        // The paper's drive is fixed here: the design depends on the filter and the period.
        K::Design { axis, spec, .. } => format!("--filter `{spec}` for {axis} (with --period-us)"),
        _ => return e.into(),
    };
    match (e.reason(), std::error::Error::source(&e)) {
        (Some(r), _) => anyhow::anyhow!("{flag} {r}"),
        (None, Some(cause)) => {
            anyhow::anyhow!("{flag}: {}", encoder_estimator::log::chain(cause))
        }
        (None, None) => anyhow::anyhow!("{flag}: {e}"),
    }
}
