//! The in-process processor through the C ABI: against the Rust library's
//! `FrameProcessor` driven as `serve` drives it (every filter kind, every
//! frame event), against the true motion, and its errors.

use std::ffi::c_int;
use std::ptr;

use ee::config::ServerConfig;
use ee::encoder::{Profile, Simulation};
use ee::filter::FilterSpec;
use ee::ipc::abi::{
    ABI_VERSION, AxisEstimate, AxisSample, CONTROL_ALL_AXES, EstimateHeader, SampleHeader,
    axis_status, frame_flags, sample_flags,
};
use ee::rt::frame::{FrameProcessor, Outcome, Retune};

use crate::c::{Processor, bits, last_error, status_name};
use crate::ffi;
use crate::util::{KINDS, Scratch};

const PERIOD_US: f64 = 150.0;
const PERIOD_NS: u64 = 150_000;

/// `FrameProcessor` as the server runs it: check, step, write into a zeroed
/// buffer (the loaned sample); a refused frame answered with the held
/// estimates, flagged REJECTED.
struct Reference(FrameProcessor);

impl Reference {
    fn step(&mut self, h: &SampleHeader, s: &[AxisSample]) -> Option<(u32, Vec<AxisEstimate>)> {
        let flags = match self.0.check(h, s) {
            Ok(checked) => match self.0.step(checked) {
                Outcome::Updated { flags } => flags,
                other => panic!("step: {other:?}"),
            },
            Err(Outcome::Rejected(_)) => frame_flags::REJECTED,
            Err(_) => return None,
        };
        let mut out = vec![AxisEstimate::default(); self.0.axes()];
        self.0.write_estimates(&mut out);
        Some((flags, out))
    }

    fn retune(&mut self, config: &ServerConfig, axes: Vec<usize>, spec: &str) {
        let spec = FilterSpec::parse(spec).unwrap();
        let mut r = Retune::new(
            axes.clone(),
            config.axes.len(),
            &spec,
            &config.axes[axes[0]].axis,
        )
        .unwrap();
        self.0.apply_retune(&mut r);
        assert!(r.applied());
    }
}

/// Three axes on three motions, at the paper's drive.
fn frame(k: u64) -> [AxisSample; 3] {
    let sims = [
        Profile::Sine {
            omega_amp: 200.0,
            freq_hz: 5.0,
        },
        Profile::Ramp { accel: 500.0 },
        Profile::Constant { omega: -40.0 },
    ]
    .map(|profile| Simulation {
        profile,
        counts_per_rev: 8192,
        period_s: PERIOD_US * 1e-6,
    });
    sims.map(|sim| {
        let s = sim.sample(k);
        AxisSample {
            count: s.count as i32,
            expected_accel: s.truth.alpha as f32,
            // One edge a third of a period before the sample: edge filters use it.
            edge_age_ns: if k > 0 { 50_000 } else { u32::MAX },
            reserved: 0,
        }
    })
}

fn header(sequence: u64, k: u64) -> SampleHeader {
    SampleHeader {
        sequence,
        sample_time_ns: k * PERIOD_NS,
        axis_count: 3,
        flags: 0,
        abi_version: ABI_VERSION,
        reserved: 0,
    }
}

#[test]
fn processor_step_is_bit_identical_to_the_frame_processor_for_every_kind_works() {
    for kind in KINDS {
        let config = ServerConfig::uniform(3, PERIOD_US, kind).unwrap();
        let mut reference = Reference(FrameProcessor::new(&config.axes).unwrap());
        let mut sut = Processor::uniform(3, PERIOD_US, Some(kind)).unwrap();
        assert_eq!(sut.axes(), 3);
        let mut out = [AxisEstimate::default(); 3];
        let mut seq = 0u64;
        let (mut updated, mut flagged) = (0u64, 0u32);
        for k in 0..2600u64 {
            let mut h = header(seq, k);
            let mut s = frame(k);
            let slice_len = if k == 1550 { 2 } else { 3 };
            match k {
                500 => h.sequence += 5, // a gap of 5 frames
                1000 => h.flags |= sample_flags::RESET,
                1200 => s[1].count = s[1].count.wrapping_add(100_000), // a count jump
                1300 => s[2].expected_accel = f32::NAN,
                1400 => h.abi_version = ABI_VERSION + 1,
                1500 => h.axis_count = 2,
                1550 => {}                 // a short slice (below)
                1600 => h.sequence -= 500, // the source restarted its sequence
                1800 => {
                    reference.retune(&config, vec![1], "sdkf");
                    sut.retune(1, "sdkf").unwrap();
                }
                2000 => {
                    reference.0.request_reset(0);
                    assert_eq!(sut.reset(0), ffi::EE_OK);
                }
                2200 => {
                    reference.0.source_changed();
                    assert_eq!(sut.source_changed(), ffi::EE_OK);
                }
                _ => {}
            }
            let slice = &s[..slice_len];
            seq = h.sequence + 1;
            let want = reference.step(&h, slice);
            let (status, got) = sut.step(&h, slice, &mut out);
            match want {
                None => assert_eq!(status, ffi::EE_NO_DATA, "{kind} k={k}"),
                Some((flags, estimates)) => {
                    let expect = if flags & frame_flags::REJECTED != 0 {
                        ffi::EE_REJECTED
                    } else {
                        updated += 1;
                        ffi::EE_OK
                    };
                    assert_eq!(status, expect, "{kind} k={k}: {}", status_name(status));
                    assert_eq!(got.flags, flags, "{kind} k={k}");
                    flagged |= flags;
                    assert_eq!(got.sequence, h.sequence);
                    assert_eq!(got.sample_time_ns, h.sample_time_ns);
                    assert_eq!((got.axis_count, got.abi_version), (3, ABI_VERSION));
                    // No transport, no times (and no clock read).
                    assert_eq!(
                        (got.receive_time_ns, got.publish_time_ns, got.compute_ns),
                        (0, 0, 0)
                    );
                    assert_eq!(got.output_sequence, updated + rejected_before(k));
                    assert_eq!(
                        out.map(|e| bits(&e)),
                        [0, 1, 2].map(|i| bits(&estimates[i])),
                        "{kind} k={k}"
                    );
                }
            }
            // A duplicate of the frame just sent: nothing written.
            if k == 800 {
                out = [AxisEstimate::default(); 3];
                assert!(reference.step(&h, &s).is_none());
                assert_eq!(sut.step(&h, &s, &mut out).0, ffi::EE_NO_DATA);
                assert_eq!(out.map(|e| bits(&e)), [bits(&AxisEstimate::default()); 3]);
            }
        }
        // Every event happened, on both sides alike.
        for f in [
            frame_flags::GAP,
            frame_flags::REINIT,
            frame_flags::REJECTED,
            frame_flags::RETUNED,
        ] {
            assert_ne!(flagged & f, 0, "{kind}: flag {f:#x} never seen");
        }
        // The stale hold as `serve` publishes it.
        reference.0.mark_stale();
        let mut held = vec![AxisEstimate::default(); 3];
        reference.0.write_estimates(&mut held);
        let (status, h) = sut.hold_stale(123, &mut out);
        assert_eq!(
            (status, h.flags, h.sample_time_ns),
            (ffi::EE_OK, frame_flags::STALE, 123)
        );
        assert_eq!(out.map(|e| bits(&e)), [0, 1, 2].map(|i| bits(&held[i])));
        assert!(out.iter().all(|e| e.status & axis_status::STALE != 0));
        // The counters are the processor's.
        let c = reference.0.counters();
        let got = sut.counters();
        assert_eq!(
            (
                got.frames,
                got.lost,
                got.duplicates,
                got.rejected,
                got.restarts
            ),
            (c.frames, c.lost, c.duplicates, c.rejected, c.restarts),
            "{kind}"
        );
        assert_eq!(
            (got.count_jumps, got.invalid_inputs),
            (c.count_jumps, c.invalid_inputs)
        );
        assert!(
            c.count_jumps >= 1 && c.invalid_inputs >= 1 && c.rejected == 3,
            "{c:?}"
        );
        assert_eq!(got.published, updated + 3 + 1);
    }
}

/// Frames refused before frame `k` of the scenario above (each is answered).
fn rejected_before(k: u64) -> u64 {
    [1400, 1500, 1550].iter().filter(|&&r| r <= k).count() as u64
}

#[test]
fn processor_tracks_the_true_motion_works() {
    // The paper's drive at a constant 100 rad/s and on a 5 Hz sine of 200 rad/s.
    for (profile, bound) in [
        (Profile::Constant { omega: 100.0 }, 0.1),
        (
            Profile::Sine {
                omega_amp: 200.0,
                freq_hz: 5.0,
            },
            0.3,
        ),
    ] {
        let sim = Simulation {
            profile,
            counts_per_rev: 8192,
            period_s: PERIOD_US * 1e-6,
        };
        let mut sut = Processor::uniform(1, PERIOD_US, None).unwrap();
        let mut out = [AxisEstimate::default()];
        let (mut sum2, mut n) = (0.0f64, 0u32);
        for k in 0..20_000u64 {
            let s = sim.sample(k);
            let h = SampleHeader {
                axis_count: 1,
                ..header(k, k)
            };
            let sample = AxisSample {
                count: s.count as i32,
                expected_accel: s.truth.alpha as f32,
                edge_age_ns: u32::MAX,
                reserved: 0,
            };
            assert_eq!(sut.step(&h, &[sample], &mut out).0, ffi::EE_OK);
            if k >= 2000 {
                sum2 += (f64::from(out[0].velocity) - s.truth.omega).powi(2);
                n += 1;
                // Within two counts of the true angle.
                let count = std::f64::consts::TAU / 8192.0;
                assert!(
                    (out[0].position - s.truth.theta).abs() < 2.0 * count,
                    "k={k}"
                );
            }
        }
        let rms = (sum2 / f64::from(n)).sqrt();
        eprintln!("{profile:?}: RMS speed error {rms:.4} rad/s");
        assert!(rms < bound, "{profile:?}: RMS speed error {rms} rad/s");
    }
}

#[test]
fn processor_retune_is_bumpless_and_a_refused_spec_changes_nothing_works() {
    let mut sut = Processor::uniform(2, PERIOD_US, Some("sslkf")).unwrap();
    let mut twin = Processor::uniform(2, PERIOD_US, Some("sslkf")).unwrap();
    let (mut a, mut b) = ([AxisEstimate::default(); 2], [AxisEstimate::default(); 2]);
    let two = |k| {
        let f = frame(k);
        [f[0], f[1]]
    };
    let h = |k| SampleHeader {
        axis_count: 2,
        ..header(k, k)
    };
    for k in 0..1000 {
        sut.step(&h(k), &two(k), &mut a);
        twin.step(&h(k), &two(k), &mut b);
    }
    // Refused: an unknown kind, an unstable design, an axis it does not have.
    let e = sut.retune(0, "no-such-filter").unwrap_err();
    assert_eq!(e.status, ffi::EE_ERR_CONFIG, "{e:?}");
    assert!(e.message.contains("no-such-filter"), "{e:?}");
    let e = sut.retune(7, "sdkf").unwrap_err();
    assert_eq!(e.status, ffi::EE_ERR_INVALID_ARGUMENT, "{e:?}");
    assert!(e.message.contains('7'), "{e:?}");
    for k in 1000..1100 {
        sut.step(&h(k), &two(k), &mut a);
        twin.step(&h(k), &two(k), &mut b);
        assert_eq!(a.map(|e| bits(&e)), b.map(|e| bits(&e)), "k={k}");
    }
    // To the running spec: every estimate bit-identical, flagged RETUNED once.
    sut.retune(CONTROL_ALL_AXES, "sslkf").unwrap();
    let (_, got) = sut.step(&h(1100), &two(1100), &mut a);
    twin.step(&h(1100), &two(1100), &mut b);
    assert_eq!(got.flags & frame_flags::RETUNED, frame_flags::RETUNED);
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(x.status, y.status | axis_status::RETUNED);
        let (p, v, a, _) = bits(x);
        let (q, w, b, _) = bits(y);
        assert_eq!((p, v, a), (q, w, b));
    }
    // To another kind: no jump in speed (the sine's axis moves ~0.8 rad/s per period).
    sut.retune(0, "iir:tau=0.3").unwrap();
    let before = a[0].velocity;
    let (_, got) = sut.step(&h(1101), &two(1101), &mut a);
    assert_eq!(got.flags & frame_flags::RETUNED, frame_flags::RETUNED);
    assert_eq!(a[0].status & axis_status::REINIT, 0);
    assert!(
        (a[0].velocity - before).abs() < 2.0,
        "{before} -> {}",
        a[0].velocity
    );
}

#[test]
fn processor_create_from_toml_and_file_works() {
    let toml = "period_us = 150.0\nfilter = \"sslkf\"\n\n[[axis]]\nname = \"spindle\"\n\n\
                [[axis]]\nname = \"table\"\ncounts_per_rev = 10000\nfilter = \"sdkf\"\n";
    let sut = Processor::toml(toml, Some("axes.toml")).unwrap();
    assert_eq!(sut.axes(), 2);
    let dir = Scratch::new("capi-toml");
    let path = dir.path("axes.toml");
    std::fs::write(&path, toml).unwrap();
    let sut = Processor::file(path.to_str().unwrap()).unwrap();
    assert_eq!(sut.axes(), 2);
    // A refusal names the file and the key.
    let e = Processor::toml("period_us = 0.0\n", Some("bad.toml")).unwrap_err();
    assert_eq!(e.status, ffi::EE_ERR_CONFIG);
    assert!(
        e.message.contains("bad.toml") && e.message.contains("period"),
        "{e:?}"
    );
    let e = Processor::toml("[[axis]]\nnmae = \"x\"\n", None).unwrap_err();
    assert_eq!(e.status, ffi::EE_ERR_CONFIG);
    assert!(e.message.contains("nmae"), "{e:?}");
    let e = Processor::file("/nonexistent/axes.toml").unwrap_err();
    assert_eq!(e.status, ffi::EE_ERR_CONFIG);
    assert!(e.message.contains("/nonexistent/axes.toml"), "{e:?}");
    let e = Processor::uniform(0, PERIOD_US, None).unwrap_err();
    assert_eq!(e.status, ffi::EE_ERR_CONFIG, "{e:?}");
    let e = Processor::uniform(1, PERIOD_US, Some("sslkf:p0=")).unwrap_err();
    assert_eq!(e.status, ffi::EE_ERR_CONFIG, "{e:?}");
}

#[test]
fn processor_null_and_short_buffers_are_errors_works() {
    let sut = Processor::uniform(2, PERIOD_US, None).unwrap();
    let h = SampleHeader {
        axis_count: 2,
        ..header(0, 0)
    };
    let s = [frame(0)[0], frame(0)[1]];
    let mut out = [AxisEstimate::default(); 2];
    let mut oh = EstimateHeader::default();
    let call = |p: *mut ffi::processor::Processor,
                h: *const SampleHeader,
                s: *const AxisSample,
                n: usize,
                oh: *mut EstimateHeader,
                o: *mut AxisEstimate,
                cap: usize|
     -> (c_int, String) {
        // SAFETY: every pointer is NULL or a live buffer of the length
        // passed with it; NULLs are what is under test.
        let status = unsafe { ffi::processor::ee_processor_step(p, h, s, n, oh, o, cap) };
        (status, last_error())
    };
    let (p, o, ohp) = (sut.0, out.as_mut_ptr(), &mut oh as *mut EstimateHeader);
    for (args, what) in [
        (
            (ptr::null_mut(), &h as *const _, s.as_ptr(), 2, ohp, o, 2),
            "processor",
        ),
        ((p, ptr::null(), s.as_ptr(), 2, ohp, o, 2), "header"),
        ((p, &h as *const _, ptr::null(), 2, ohp, o, 2), "samples"),
        (
            (p, &h as *const _, s.as_ptr(), 2, ptr::null_mut(), o, 2),
            "out_header",
        ),
        (
            (p, &h as *const _, s.as_ptr(), 2, ohp, ptr::null_mut(), 2),
            "out",
        ),
    ] {
        let (status, message) = call(args.0, args.1, args.2, args.3, args.4, args.5, args.6);
        assert_eq!(status, ffi::EE_ERR_NULL, "{what}");
        assert_eq!(message, format!("{what} is NULL"));
    }
    let (status, message) = call(p, &h, s.as_ptr(), 2, ohp, o, 1);
    assert_eq!(status, ffi::EE_ERR_BUFFER);
    assert!(
        message.contains("holds 1") && message.contains("has 2"),
        "{message}"
    );
    // A short input slice is a refused frame, as on the wire (nothing stepped yet: zeros).
    let (status, _) = call(p, &h, s.as_ptr(), 1, ohp, o, 2);
    assert_eq!(status, ffi::EE_REJECTED);
    // Then a good frame works; the message stays until the next failure.
    assert_eq!(call(p, &h, s.as_ptr(), 2, ohp, o, 2).0, ffi::EE_OK);
    assert!(last_error().contains("holds 1"));
    // The message is per thread.
    let other = std::thread::spawn(last_error).join().unwrap();
    assert_eq!(other, "");
    // Every other call on NULL: an error, not a crash.
    // SAFETY: NULL handles and buffers are what is under test.
    unsafe {
        assert_eq!(ffi::processor::ee_processor_axes(ptr::null()), 0);
        ffi::processor::ee_processor_free(ptr::null_mut());
        let n = ptr::null_mut();
        assert_eq!(
            ffi::processor::ee_processor_hold_stale(n, 0, ohp, o, 2),
            ffi::EE_ERR_NULL
        );
        assert_eq!(
            ffi::processor::ee_processor_hold_stale(p, 0, ohp, o, 1),
            ffi::EE_ERR_BUFFER
        );
        assert_eq!(
            ffi::processor::ee_processor_retune(n, 0, c"sdkf".as_ptr()),
            ffi::EE_ERR_NULL
        );
        assert_eq!(
            ffi::processor::ee_processor_retune(p, 0, ptr::null()),
            ffi::EE_ERR_NULL
        );
        assert_eq!(ffi::processor::ee_processor_reset(n, 0), ffi::EE_ERR_NULL);
        assert_eq!(
            ffi::processor::ee_processor_reset(p, 2),
            ffi::EE_ERR_INVALID_ARGUMENT
        );
        assert_eq!(
            ffi::processor::ee_processor_source_changed(n),
            ffi::EE_ERR_NULL
        );
        assert_eq!(
            ffi::processor::ee_processor_counters(p, ptr::null_mut()),
            ffi::EE_ERR_NULL
        );
        let mut q = ptr::null_mut();
        let s = ffi::processor::ee_processor_create_toml(ptr::null(), ptr::null(), &mut q);
        assert_eq!(s, ffi::EE_ERR_NULL);
        assert!(q.is_null());
        let s = ffi::processor::ee_processor_create_uniform(1, 150.0, ptr::null(), ptr::null_mut());
        assert_eq!(s, ffi::EE_ERR_NULL);
        let bad = c"\xff\xfe".as_ptr();
        let s = ffi::processor::ee_processor_create_uniform(1, 150.0, bad, &mut q);
        assert_eq!(s, ffi::EE_ERR_INVALID_ARGUMENT);
        assert!(last_error().contains("UTF-8"));
    }
    // Every status has a name.
    assert_eq!(status_name(ffi::EE_ERR_BUFFER), "EE_ERR_BUFFER");
    assert_eq!(status_name(-99), "EE_UNKNOWN_STATUS");
}

#[test]
fn guard_turns_a_panic_into_a_status_works() {
    let sut = ffi::guard(|| panic!("a bug: {}", 42));
    assert_eq!(sut, ffi::EE_ERR_PANIC);
    assert_eq!(last_error(), "internal error (panic): a bug: 42");
    let sut = ffi::guard(|| Err(ffi::Error::new(ffi::EE_ERR_IPC, "nul\0inside")));
    assert_eq!(
        (sut, last_error()),
        (ffi::EE_ERR_IPC, "nul inside".to_owned())
    );
}
