//! The run's counters, each named and explained once.
//!
//! [`Counters`] is the one struct of totals a server run keeps. The real-time
//! loop fills its part (the frame processor's counts, and its own
//! `published` and `misses`) and hands it to the reporter through
//! [`AtomicCounters`]; the reporter adds `report_errors`. Everything that
//! shows them is derived from it: the server's exit line
//! ([`Counters::listed`]), `summary.json` (the struct itself, flattened: one key per counter),
//! `/metrics` (one `encoder_estimator_<name>_total` counter each, with
//! [`CounterInfo::help`] as its help) and the stats service's `LoopStats`
//! (`ipc::abi::LoopStats::set_counters`: its fixed v2 layout folds
//! `reordered` into `duplicates` and has no room for `time_mismatch`).
//!
//! This module depends on nothing else of the crate: it is the bottom layer,
//! beside `params`, `clock` and `estimate`.
#![forbid(unsafe_code)]

use core::sync::atomic::{AtomicU64, Ordering};

/// A counter's name (its `summary.json` key; its `/metrics` name is
/// `encoder_estimator_<name>_total`), what it counts, and its word in the
/// server's exit line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CounterInfo {
    /// The field's name.
    pub name: &'static str,
    /// One line on what it counts (the field's doc comment).
    pub help: &'static str,
    /// What the exit line calls it (`count jumps`, `invalid ă`).
    pub label: &'static str,
}

/// Defines [`Counters`], its [`CounterInfo`] table and [`AtomicCounters`]
/// from one list, so that a counter cannot be added to one and forgotten in
/// another.
macro_rules! counters {
    ($( #[doc = $help:literal] $name:ident = $label:literal, )*) => {
        /// Totals since the server started (or, for the frame processor's own
        /// copy, since it was built). One key each in `summary.json`.
        #[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
        pub struct Counters {
            $(
                #[doc = $help]
                #[serde(default)]
                pub $name: u64,
            )*
        }

        impl Counters {
            /// Every counter's name and help, in field order.
            pub const INFO: &'static [CounterInfo] = &[
                $( CounterInfo { name: stringify!($name), help: $help.trim_ascii(), label: $label }, )*
            ];

            /// Every counter with its value, in field order.
            pub fn values(&self) -> impl Iterator<Item = (&'static CounterInfo, u64)> {
                Self::INFO.iter().zip([$( self.$name, )*])
            }

            /// Each counter the sum of `self`'s and `other`'s (saturating):
            /// the loop's counts and the frame processor's, which keep apart
            /// ones, make the run's totals.
            #[must_use]
            pub fn plus(&self, other: &Counters) -> Counters {
                Counters { $( $name: self.$name.saturating_add(other.$name), )* }
            }
        }

        /// [`Counters`] as relaxed atomics: the real-time loop stores, the
        /// reporter loads (each counter only grows; no ordering between them
        /// is promised or needed).
        #[derive(Debug, Default)]
        pub struct AtomicCounters {
            $( $name: AtomicU64, )*
        }

        impl AtomicCounters {
            /// Store every counter of `c`.
            pub fn store(&self, c: &Counters) {
                $( self.$name.store(c.$name, Ordering::Relaxed); )*
            }

            /// The counters as last stored.
            pub fn load(&self) -> Counters {
                Counters { $( $name: self.$name.load(Ordering::Relaxed), )* }
            }
        }
    };
}

counters! {
    /// Input frames accepted and stepped.
    frames = "frames",
    /// Estimate frames published.
    published = "published",
    /// Frames whose e2e latency (publish - sample time) exceeded the budget.
    misses = "misses",
    /// Input frames lost, from sequence gaps.
    lost = "lost",
    /// Duplicate input frames ignored (late ones are counted in `reordered`).
    duplicates = "duplicates",
    /// Late (out-of-order) input frames ignored.
    reordered = "reordered",
    /// Input frames rejected (axis count, slice length, ABI version).
    rejected = "rejected",
    /// Re-initialisations: a new source, a sequence far back, a RESET flag, a long gap.
    restarts = "restarts",
    /// Axis updates flagged COUNT_JUMP.
    count_jumps = "count jumps",
    /// Axis updates flagged INVALID_INPUT.
    invalid_inputs = "invalid ă",
    /// Times the input went stale.
    stale_events = "stale events",
    /// Input frames from a second publisher while the followed one was alive (rejected).
    foreign_frames = "foreign frames",
    /// Frames whose sample_time_ns disagreed with their sequence (flagged TIME_MISMATCH).
    time_mismatch = "time mismatch",
    /// Failed writes of the --hist-dir evidence (a full disk, a removed directory; retried).
    report_errors = "report errors",
}

/// The exit line's list of counters: `label value` of each but those named
/// in `except` (which the line has said already), comma-separated, in field
/// order ([`Counters::listed`]).
#[derive(Debug, Clone, Copy)]
pub struct CounterList<'a> {
    counters: &'a Counters,
    except: &'a [&'a str],
}

impl core::fmt::Display for CounterList<'_> {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        let shown = self
            .counters
            .values()
            .filter(|(i, _)| !self.except.contains(&i.name));
        for (n, (info, value)) in shown.enumerate() {
            let sep = if n == 0 { "" } else { ", " };
            write!(f, "{sep}{} {value}", info.label)?;
        }
        Ok(())
    }
}

impl Counters {
    /// Every counter but those named in `except`, as the exit line lists
    /// them: `lost 0, duplicates 0, …, count jumps 0, invalid ă 0, …`.
    pub fn listed<'a>(&'a self, except: &'a [&'a str]) -> CounterList<'a> {
        CounterList {
            counters: self,
            except,
        }
    }
}

/// Counters with distinct values, one bit each (counter `i` is `1 << i`),
/// set by name through serde rather than by field, so that a test can trace
/// where each went.
#[cfg(test)]
pub(crate) fn one_bit_each() -> Counters {
    let mut json = serde_json::Map::new();
    for (i, info) in Counters::INFO.iter().enumerate() {
        json.insert(info.name.to_owned(), (1u64 << i).into());
    }
    serde_json::from_value(json.into()).expect("every counter is a u64 key")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn info_names_every_field_once_with_help_works() {
        let c = one_bit_each();
        let names: Vec<_> = Counters::INFO.iter().map(|i| i.name).collect();
        let mut unique = names.clone();
        unique.sort_unstable();
        unique.dedup();
        assert_eq!(unique.len(), names.len());
        // `values` pairs each name with its own field: the value set from
        // the JSON key of that name comes back under that name.
        for (i, (info, v)) in c.values().enumerate() {
            assert_eq!(info.name, names[i]);
            assert_eq!(v, 1 << i, "{}", info.name);
            assert!(!info.help.is_empty() && !info.help.starts_with(' '));
            assert!(!info.help.contains('\n'));
        }
        assert_eq!(c.values().count(), Counters::INFO.len());
    }

    #[test]
    fn json_keys_are_the_counter_names_works() {
        let v = serde_json::to_value(one_bit_each()).unwrap();
        let obj = v.as_object().unwrap();
        assert_eq!(obj.len(), Counters::INFO.len());
        for (i, info) in Counters::INFO.iter().enumerate() {
            assert_eq!(obj[info.name], 1u64 << i, "{}", info.name);
        }
        // A summary.json written before a counter existed still reads.
        let old: Counters = serde_json::from_str(r#"{"frames": 7}"#).unwrap();
        assert_eq!((old.frames, old.report_errors), (7, 0));
    }

    #[test]
    fn listed_names_every_counter_but_the_excepted_once_works() {
        let c = one_bit_each();
        let line = c.listed(&["frames", "misses"]).to_string();
        let items: Vec<&str> = line.split(", ").collect();
        assert_eq!(items.len(), Counters::INFO.len() - 2, "{line}");
        for (i, (info, _)) in c.values().enumerate() {
            let item = format!("{} {}", info.label, 1u64 << i);
            let shown = items.contains(&item.as_str());
            assert_eq!(shown, !["frames", "misses"].contains(&info.name), "{line}");
        }
        // The words the exit line always had, and its order.
        let at = |w: &str| line.find(w).unwrap_or_else(|| panic!("{w}: {line}"));
        assert!(at("lost ") < at("duplicates ") && at("restarts ") < at("count jumps "));
        assert!(at("count jumps ") < at("invalid ă ") && at("invalid ă ") < at("stale events "));
    }

    #[test]
    fn plus_adds_each_counter_works() {
        let c = one_bit_each();
        let sum = c.plus(&c);
        for ((info, a), (_, b)) in c.values().zip(sum.values()) {
            assert_eq!(b, 2 * a, "{}", info.name);
        }
        let max = Counters {
            frames: u64::MAX,
            ..Counters::default()
        };
        assert_eq!(max.plus(&c).frames, u64::MAX);
    }

    #[test]
    fn atomic_round_trip_works() {
        let c = one_bit_each();
        let a = AtomicCounters::default();
        assert_eq!(a.load(), Counters::default());
        a.store(&c);
        assert_eq!(a.load(), c);
    }
}
