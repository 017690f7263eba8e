//! libFuzzer target: the text parsers a user feeds the server — filter spec
//! strings (`--filter`, `--filters`, the TOML `filter` keys) and the TOML
//! axis configuration (`serve --config`). The first byte picks the parser,
//! the rest is the text. Crashes: any panic (overflow included: cargo fuzz
//! builds with debug assertions), and a broken promise of the API:
//! - `FilterSpec::parse(t)` = `Ok(s)` ⇒ parsing `s.text` again gives `s`;
//! - `validate` is `Ok` exactly when `build` succeeds;
//! - `ServerConfig::from_toml` = `Ok(c)` ⇒ 1..=MAX_AXES axes, a finite period > 0,
//!   and `FrameProcessor::new(&c.axes)` builds (a validated config always runs).
//!
//! Run: `.ci/fuzz` (both targets, time-boxed), or
//! `cargo fuzz run --sanitizer none spec fuzz/corpus/spec fuzz/seeds/spec`.
#![no_main]

use encoder_estimator::config::{MAX_AXES, ServerConfig};
use encoder_estimator::filter::{AxisConfig, FilterSpec};
use encoder_estimator::rt::frame::FrameProcessor;
use libfuzzer_sys::fuzz_target;

fn check_spec(spec: &FilterSpec) {
    let again = FilterSpec::parse(&spec.text).expect("a parsed spec's own text parses");
    assert_eq!(&again, spec, "parse(spec.text) differs");
    let axis = AxisConfig::PAPER_DRIVE;
    let valid = spec.validate(&axis).is_ok();
    let built = spec.build(&axis, 1).is_ok();
    assert_eq!(valid, built, "validate and build disagree on {:?}", spec.text);
}

fuzz_target!(|data: &[u8]| {
    let Some((&which, rest)) = data.split_first() else {
        return;
    };
    let text = String::from_utf8_lossy(rest);
    match which % 3 {
        0 => {
            if let Ok(spec) = FilterSpec::parse(&text) {
                check_spec(&spec);
            }
        }
        1 => {
            if let Ok(specs) = FilterSpec::parse_list(&text) {
                assert!(!specs.is_empty());
                specs.iter().for_each(check_spec);
            }
        }
        _ => {
            if let Ok(cfg) = ServerConfig::from_toml(&text, "fuzz.toml") {
                assert!((1..=MAX_AXES).contains(&cfg.axes.len()));
                assert!(cfg.period_s.is_finite() && cfg.period_s > 0.0);
                if let Err(e) = FrameProcessor::new(&cfg.axes) {
                    panic!("validated config does not build: {e}: {}", e.source);
                }
            }
        }
    }
});
