//! libFuzzer target: the recording reader behind `evaluate --replay` and
//! `source --replay` — any bytes as a record file. Crashes: any panic or
//! abort (a text file once made iceoryx2's reader allocate 6.7 EB), and a
//! broken promise of the API:
//! - [`validate`] is `Err` ⇒ [`Recording::open`] is `Err` (nothing it
//!   refuses reaches iceoryx2's reader);
//! - `Recording::open` = `Ok(r)` ⇒ `validate` was `Ok` with `r`'s
//!   representation, its records are the ones iceoryx2's own reader
//!   (`read_into_buffer`, safe on a file `validate` passed) gives, and
//!   decoding the frames (`sample_frames`, `estimate_frames`) returns (`Ok`
//!   or `Err`) without panicking.
//!
//! The bytes go through a file, as the commands read them (one path per
//! fuzzing process, rewritten each run).
//!
//! Run: `.ci/fuzz`, or `cargo fuzz run --sanitizer none record fuzz/corpus/record fuzz/seeds/record`.
#![no_main]

use encoder_estimator::record::{Recording, Representation, validate};
use iceoryx2::prelude::SemanticString;
use iceoryx2_userland_record_and_replay::prelude::{
    DataRepresentation, FilePath, Record, ReplayerOpener,
};
use libfuzzer_sys::fuzz_target;
use std::path::PathBuf;
use std::sync::OnceLock;

fn path() -> &'static PathBuf {
    static PATH: OnceLock<PathBuf> = OnceLock::new();
    PATH.get_or_init(|| {
        std::env::temp_dir().join(format!("ee-fuzz-record-{}.iox2", std::process::id()))
    })
}

fuzz_target!(|data: &[u8]| {
    let valid = validate(data);
    std::fs::write(path(), data).expect("the fuzz file is writable");
    match Recording::open(path()) {
        Ok(rec) => {
            assert_eq!(
                valid.as_ref().ok(),
                Some(&rec.representation),
                "open accepted what validate did not"
            );
            let theirs = ReplayerOpener::new(
                &FilePath::new(path().to_str().expect("a UTF-8 path").as_bytes())
                    .expect("a valid path"),
            )
            .data_representation(match rec.representation {
                Representation::HumanReadable => DataRepresentation::HumanReadable,
                Representation::Iox2Dump => DataRepresentation::Iox2Dump,
            })
            .open()
            .and_then(|r| r.read_into_buffer());
            let fields = |r: &Record| {
                (
                    r.timestamp,
                    r.system_header.clone(),
                    r.user_header.clone(),
                    r.payload.clone(),
                )
            };
            match theirs {
                Ok(theirs) => assert_eq!(
                    rec.records.iter().map(fields).collect::<Vec<_>>(),
                    theirs.iter().map(fields).collect::<Vec<_>>(),
                    "open's records are not iceoryx2's"
                ),
                Err(e) => panic!("open accepted what iceoryx2's reader refuses: {e:?}"),
            }
            let _ = rec.sample_frames();
            let _ = rec.estimate_frames();
        }
        Err(_) => {}
    }
});
