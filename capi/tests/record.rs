//! The in-process processor fed the frames of a recording: a live `serve
//! --config` (one axis per filter kind) fed by `source`, recorded by
//! `record`; every sample frame of the recording, stepped through
//! `ee_processor_step` in the order it was recorded, gives the estimates the
//! server published (and `record` kept) bit for bit, with the same flags.

use std::collections::{HashMap, HashSet};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use ee::ipc::abi::{AxisEstimate, frame_flags};
use ee::ipc::client::EstimateStream;
use ee::record::Recording;

use crate::c::{Processor, bits, last_error};
use crate::ffi;
use crate::shm::{PERIOD_US, config, server_built};
use crate::util::{
    ChildGuard, InstanceCleanup, KINDS, PATIENCE, Scratch, Stderr, bin, launch, run_with_output,
    serve, signal, summary, u, unique_instance,
};

/// What the server answered: by input sequence, its flags and estimates' bits.
type Answers = HashMap<u64, (u32, Vec<(u64, u32, u32, u32)>)>;

#[test]
fn processor_fed_a_recording_gives_the_recorded_estimates_for_every_filter_kind_works() {
    if !server_built() {
        return;
    }
    let instance = unique_instance("capi-record");
    let _cleanup = InstanceCleanup::new(&instance);
    let dir = Scratch::new("capi-record");
    let path = dir.path("axes.toml");
    std::fs::write(&path, config()).unwrap();
    let (hist, rec) = (dir.path("hist"), dir.path("rec"));
    let frames = 1500u64;
    let server = serve(
        &instance,
        &[
            "--config",
            path.to_str().unwrap(),
            "--frames",
            &frames.to_string(),
            "--hist-dir",
            hist.to_str().unwrap(),
        ],
        Stderr::Piped,
    );
    EstimateStream::new(&instance)
        .unwrap()
        .wait_for_server(PATIENCE)
        .unwrap();
    let recorder = ChildGuard::spawn(
        Command::new(bin())
            .args(["record", "--instance", &instance, "--out"])
            .arg(&rec)
            .args(["--priority", "70"])
            .stdout(Stdio::null())
            .stderr(Stdio::piped()),
    )
    .unwrap();
    // It creates its files once subscribed to both services, estimates last.
    let deadline = Instant::now() + PATIENCE;
    while !rec.join("estimates.iox2").exists() {
        assert!(Instant::now() < deadline, "record never subscribed");
        std::thread::sleep(Duration::from_millis(10));
    }
    let axes = KINDS.len().to_string();
    let period = PERIOD_US.to_string();
    // Runs until dropped (the server's --frames counts from its first read).
    let source = launch(
        "source",
        &instance,
        &["--axes", &axes, "--period-us", &period, "--priority", "60"],
        Stderr::Null,
    );
    let served = run_with_output(server);
    assert!(
        served.status.success(),
        "{}",
        String::from_utf8_lossy(&served.stderr)
    );
    drop(source);
    signal(recorder.id(), libc::SIGTERM);
    let recorded = run_with_output(recorder);
    let recorder_said = String::from_utf8_lossy(&recorded.stderr).into_owned();

    let samples = Recording::open(&rec.join("samples.iox2"))
        .unwrap_or_else(|e| panic!("{e}"))
        .sample_frames()
        .unwrap();
    let estimates = Recording::open(&rec.join("estimates.iox2"))
        .unwrap_or_else(|e| panic!("{e}"))
        .estimate_frames()
        .unwrap();
    // The processor needs every frame the server had: the recording holds
    // the source's frames from its first, none missing.
    // (`source` numbers them from `--first-sequence`, 1 by default.)
    for (k, f) in samples.iter().enumerate() {
        assert_eq!(
            f.header.sequence,
            1 + k as u64,
            "the recording misses sample frames: {recorder_said}"
        );
    }
    let served = summary(&hist);
    // The server answered these inputs (a STALE hold answers none).
    let answered: Answers = estimates
        .iter()
        .filter(|e| e.header.flags & frame_flags::STALE == 0)
        .map(|e| {
            (
                e.header.sequence,
                (e.header.flags, e.estimates.iter().map(bits).collect()),
            )
        })
        .collect();
    // A frame the server lost (its own buffer overflowed) never reached its
    // filters: the processor skips it too. Which frames those were the
    // recording says only if it kept every estimate (`output_sequence`
    // without a hole).
    let lost = u(&served, "lost");
    // Frames sent before the server's first read (its buffer overflowed
    // while it was not scheduled) it never saw: its filters start at
    // `first_sequence`, the processor's too.
    let first = u(&served, "first_sequence");
    if lost > 0 {
        let holes = estimates
            .windows(2)
            .filter(|w| w[1].header.output_sequence != w[0].header.output_sequence + 1)
            .count();
        assert_eq!(
            holes, 0,
            "the server lost {lost} frames and the recording misses estimates: \
             which inputs were answered is unknown ({recorder_said})"
        );
    }
    let seen: HashSet<u64> = answered.keys().copied().collect();

    let mut sut = Processor::file(path.to_str().unwrap()).unwrap();
    let mut out = vec![AxisEstimate::default(); KINDS.len()];
    let (mut compared, mut flags_seen) = (0u64, 0u32);
    let mut fastest = vec![0f32; KINDS.len()];
    for f in &samples {
        let seq = f.header.sequence;
        if seq < first || (lost > 0 && !seen.contains(&seq)) {
            continue;
        }
        let (status, h) = sut.step(&f.header, &f.samples, &mut out);
        assert_eq!(status, ffi::EE_OK, "frame {seq}: {}", last_error());
        let Some((flags, want)) = answered.get(&seq) else {
            continue; // after the server stopped, or an estimate `record` missed
        };
        // LATE is the server's budget; everything else is the frame's.
        assert_eq!(flags & !frame_flags::LATE, h.flags, "frame {seq}");
        for (i, (got, want)) in out.iter().zip(want).enumerate() {
            assert_eq!(bits(got), *want, "frame {seq} axis {i} ({})", KINDS[i]);
            fastest[i] = fastest[i].max(got.velocity.abs());
        }
        flags_seen |= h.flags;
        compared += 1;
    }
    eprintln!(
        "{} sample frames recorded, {} estimate frames, {compared} compared bit for bit \
         (the server's first {first}, {lost} lost by it)",
        samples.len(),
        estimates.len()
    );
    // Nearly every frame the server processed is compared (a loaded
    // recorder may miss a few estimates: fewer comparisons, not a failure).
    assert!(compared >= frames * 9 / 10, "{compared} of {frames}");
    // The axes move: the comparison is of estimates, not of zeros.
    for (i, w) in fastest.iter().enumerate() {
        assert!(*w > 10.0, "axis {i} ({}) peak |ω| {w}", KINDS[i]);
    }
    assert_eq!(flags_seen & frame_flags::REJECTED, 0);
}
