//! The library's one voice: the warnings and notes a server run has for its
//! operator (a refused SCHED_FIFO, a stats service that could not be opened,
//! a reload's outcome) go through one sink, never straight to stderr.
//!
//! Unset, the sink writes each line to stderr, so that an embedder who sets
//! nothing still sees "SCHED_FIFO refused". The command line sets it once at
//! start (to stderr, the same text); an embedder may route the lines to its
//! own log instead ([`set_sink`]). Every line is emitted from start-up, the
//! reporter, the control plane or the end of a run, never from the real-time
//! loop: a call formats and may allocate.
//!
//! Errors are values, not lines: the library returns them, and
//! [`chain`] words one with its causes the way the command line prints it.

use std::sync::OnceLock;

/// Where the library's lines go: one complete line, without the newline.
pub type Sink = fn(&str);

static SINK: OnceLock<Sink> = OnceLock::new();

/// Sets the sink once per process. `false` when one was already set (the
/// first stays: lines already emitted went there).
///
/// ```
/// fn to_my_log(line: &str) {
///     // e.g. rtapi_print_msg, syslog, a ring buffer
///     let _ = line;
/// }
/// encoder_estimator::log::set_sink(to_my_log);
/// encoder_estimator::log::emit("warning: this goes to to_my_log");
/// ```
pub fn set_sink(sink: Sink) -> bool {
    SINK.set(sink).is_ok()
}

/// The default sink: the line on stderr.
pub fn stderr(line: &str) {
    eprintln!("{line}");
}

/// Emits one line through the sink ([`stderr`] when none was set).
pub fn emit(line: &str) {
    SINK.get().copied().unwrap_or(stderr)(line);
}

/// `emitf!("…", args)`: [`emit`] of the formatted line (crate-internal; the
/// server's modules are its only users).
#[cfg(feature = "server")]
macro_rules! emitf {
    ($($arg:tt)*) => {
        $crate::log::emit(&format!($($arg)*))
    };
}
#[cfg(feature = "server")]
pub(crate) use emitf;

/// An error and each of its [`source`](std::error::Error::source)s, joined
/// by `": "` on one line (what `anyhow`'s `{:#}` prints).
pub fn chain(e: &dyn std::error::Error) -> String {
    let mut line = e.to_string();
    let mut next = e.source();
    while let Some(s) = next {
        line.push_str(": ");
        line.push_str(&s.to_string());
        next = s.source();
    }
    line
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug)]
    struct Outer(std::io::Error);

    impl core::fmt::Display for Outer {
        fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
            f.write_str("cannot read x")
        }
    }

    impl std::error::Error for Outer {
        fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
            Some(&self.0)
        }
    }

    #[test]
    fn chain_joins_every_cause_works() {
        let sut = Outer(std::io::Error::other("disk on fire"));
        assert_eq!(chain(&sut), "cannot read x: disk on fire");
    }
}
