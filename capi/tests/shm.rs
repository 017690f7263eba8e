//! The shared-memory half through the C ABI, against a real `serve`: a C
//! source's frames, the server's answers taken by a C subscriber, compared
//! bit for bit with the in-process processor fed the same frames (every
//! filter kind, a gap, a RESET, a count jump, a restart and a live retune);
//! the stats, the control client, the errors; and the allocation count of
//! publish, receive and step after open.

use std::ffi::c_int;
use std::ptr;
use std::time::{Duration, Instant};

use ee::encoder::{Profile, Simulation};
use ee::ipc::abi::{
    ABI_VERSION, AxisEstimate, AxisSample, EstimateHeader, SampleHeader, frame_flags, sample_flags,
};
use ee::rt::alloc;

use crate::c::{Control, Estimates, Processor, Source, Stats, bits, last_error};
use crate::ffi;
use crate::util::{
    ChildGuard, InstanceCleanup, KINDS, PATIENCE, Scratch, Stderr, serve, skip, unique_instance,
};

/// The server's period here: lockstep frames, far from any deadline.
pub(crate) const PERIOD_US: u64 = 1000;
const SECOND_NS: u64 = 1_000_000_000;

/// A configuration of one axis per filter kind.
pub(crate) fn config() -> String {
    let mut toml = format!("period_us = {PERIOD_US}.0\n");
    for (i, kind) in KINDS.iter().enumerate() {
        toml.push_str(&format!(
            "\n[[axis]]\nname = \"a{i}\"\nfilter = \"{kind}\"\n"
        ));
    }
    toml
}

/// The server binary, or a skip (a failure under CI) when it is not built.
pub(crate) fn server_built() -> bool {
    let bin = crate::util::bin();
    if bin.exists() {
        return true;
    }
    skip(&format!(
        "{} not built (`cargo build --release` first)",
        bin.display()
    ));
    false
}

/// `serve --axes 8` at 1 ms on `instance`, woken by each frame (`--wait
/// event`), never holding STALE: a server for lockstep round trips.
pub(crate) fn lockstep_server(instance: &str) -> ChildGuard {
    serve(
        instance,
        &[
            "--axes",
            "8",
            "--period-us",
            "1000",
            "--stale-periods",
            "100000",
            "--wait",
            "event",
        ],
        Stderr::Null,
    )
}

/// Frame `k` of every axis: axis i on a sine of its own amplitude.
fn samples(k: u64, out: &mut [AxisSample]) {
    for (i, s) in out.iter_mut().enumerate() {
        let sim = Simulation {
            profile: Profile::Sine {
                omega_amp: 50.0 + 20.0 * i as f64,
                freq_hz: 2.0,
            },
            counts_per_rev: 8192,
            period_s: PERIOD_US as f64 * 1e-6,
        };
        let x = sim.sample(k);
        *s = AxisSample {
            count: x.count as i32,
            expected_accel: x.truth.alpha as f32,
            edge_age_ns: if k > 0 { 300_000 } else { u32::MAX },
            reserved: 0,
        };
    }
}

/// A running server on a fresh instance, a C source and a C subscriber on it.
struct Run {
    source: Source,
    estimates: Estimates,
    out: Vec<AxisEstimate>,
    axes: usize,
}

impl Run {
    /// Waits until the server subscribed to `samples` and publishes estimates.
    fn start(instance: &str, axes: usize) -> Self {
        let mut estimates = Estimates::open(instance, axes as u32).unwrap();
        assert_eq!(
            estimates.wait_for_server(PATIENCE.as_nanos() as u64),
            ffi::EE_OK,
            "{}",
            last_error()
        );
        let source = Source::open(instance, axes as u32).unwrap();
        let deadline = Instant::now() + PATIENCE;
        while !source.server_connected() {
            assert!(Instant::now() < deadline, "the server never subscribed");
            std::thread::sleep(Duration::from_millis(5));
        }
        Self {
            source,
            estimates,
            out: vec![AxisEstimate::default(); axes],
            axes,
        }
    }

    /// Publishes `samples` and waits for the server's answer to it (STALE
    /// holds and older answers skipped): its header and estimates in `self.out`.
    fn round_trip(&mut self, time_ns: u64, samples: &[AxisSample]) -> (u64, EstimateHeader) {
        let (status, seq) = self.source.publish(time_ns, samples);
        assert_eq!(status, ffi::EE_OK, "{}", last_error());
        let deadline = Instant::now() + PATIENCE;
        loop {
            let (status, h, n) = self.estimates.receive(Some(SECOND_NS), &mut self.out);
            assert!(Instant::now() < deadline, "no answer to frame {seq}");
            match status {
                ffi::EE_OK if h.sequence == seq && h.flags & frame_flags::STALE == 0 => {
                    assert_eq!(n, self.axes);
                    return (seq, h);
                }
                ffi::EE_OK | ffi::EE_TIMEOUT => {}
                other => panic!("ee_estimates_wait: {other}: {}", last_error()),
            }
        }
    }
}

#[test]
fn c_source_to_serve_to_c_subscriber_matches_the_in_process_processor_works() {
    if !server_built() {
        return;
    }
    let instance = unique_instance("capi-shm");
    let _cleanup = InstanceCleanup::new(&instance);
    let dir = Scratch::new("capi-shm");
    let path = dir.path("axes.toml");
    std::fs::write(&path, config()).unwrap();
    let log = dir.path("serve.log");
    let _server = serve(
        &instance,
        &[
            "--config",
            path.to_str().unwrap(),
            "--stale-periods",
            "100000",
            "--wait",
            "event",
        ],
        Stderr::File(&log),
    );
    let axes = KINDS.len();
    let mut run = Run::start(&instance, axes);
    let mut sut = Processor::file(path.to_str().unwrap()).unwrap();
    let mut inproc = vec![AxisEstimate::default(); axes];
    let mut frame = vec![AxisSample::default(); axes];
    let (mut answered, mut seen) = (0u64, 0u32);
    let mut next_seq = 0u64;
    for k in 0..1500u64 {
        samples(k, &mut frame);
        let mut flags = 0;
        match k {
            300 => {
                assert_eq!(run.source.set_next_sequence(next_seq + 4), ffi::EE_OK); // a gap of 4
            }
            500 => {
                assert_eq!(run.source.reset(), ffi::EE_OK);
                flags = sample_flags::RESET;
            }
            700 => frame[3].count = frame[3].count.wrapping_add(1 << 20), // a count jump
            900 => {
                assert_eq!(run.source.set_next_sequence(next_seq - 300), ffi::EE_OK); // a restart
            }
            1100 => {
                // A live retune of axis 0, and the same in-process: the next
                // frame is flagged RETUNED by both.
                let mut control = Control::open(&instance).unwrap();
                control
                    .set_filter(0, "sslkf:p0=600,w=600,phi=30", 10 * SECOND_NS)
                    .unwrap();
                sut.retune(0, "sslkf:p0=600,w=600,phi=30").unwrap();
            }
            _ => {}
        }
        let time = k * PERIOD_US * 1000;
        let (seq, got) = run.round_trip(time, &frame);
        next_seq = seq + 1;
        let h = SampleHeader {
            sequence: seq,
            sample_time_ns: time,
            axis_count: axes as u32,
            flags,
            abi_version: ABI_VERSION,
            reserved: 0,
        };
        let (status, want) = sut.step(&h, &frame, &mut inproc);
        assert_eq!(status, ffi::EE_OK, "k={k}: {}", last_error());
        answered += 1;
        seen |= got.flags;
        // The server may be LATE (no budget in-process); everything else is the same.
        assert_eq!(got.flags & !frame_flags::LATE, want.flags, "k={k}");
        for (i, (a, b)) in run.out.iter().zip(&inproc).enumerate() {
            assert_eq!(bits(a), bits(b), "k={k} axis {i} ({})", KINDS[i]);
        }
    }
    for f in [frame_flags::GAP, frame_flags::REINIT, frame_flags::RETUNED] {
        assert_ne!(seen & f, 0, "flag {f:#x} never seen");
    }
    // The server's counters (its once-a-second stats, through the C ABI)
    // are the in-process processor's.
    let mut stats = Stats::open(&instance).unwrap();
    let want = sut.counters();
    let deadline = Instant::now() + PATIENCE;
    let got = loop {
        let (status, s) = stats.wait(2 * SECOND_NS);
        if status == ffi::EE_OK && s.frames == want.frames {
            break s;
        }
        assert!(
            Instant::now() < deadline,
            "stats never reached {} frames",
            want.frames
        );
    };
    assert_eq!(want.frames, answered);
    assert_eq!(
        (
            got.lost,
            got.duplicates,
            got.restarts,
            got.count_jumps,
            got.axis_count
        ),
        (
            want.lost,
            want.duplicates,
            want.restarts,
            want.count_jumps,
            axes as u32
        )
    );
    assert_eq!((got.lost, got.restarts), (4, 2), "{got:?}"); // the gap; RESET and the restart
    // A short buffer: EE_ERR_BUFFER, with the frame's axis count.
    samples(1500, &mut frame);
    let (status, _) = run.source.publish(1500 * PERIOD_US * 1000, &frame);
    assert_eq!(status, ffi::EE_OK);
    let mut short = [AxisEstimate::default(); 2];
    let deadline = Instant::now() + PATIENCE;
    let (status, _, n) = loop {
        let r = run.estimates.receive(Some(SECOND_NS), &mut short);
        if r.0 != ffi::EE_TIMEOUT || Instant::now() > deadline {
            break r;
        }
    };
    assert_eq!((status, n), (ffi::EE_ERR_BUFFER, axes), "{}", last_error());
    assert!(last_error().contains("holds 2"), "{}", last_error());
    // Nothing more: EE_NO_DATA without blocking.
    assert_eq!(run.estimates.receive(None, &mut run.out).0, ffi::EE_NO_DATA);
}

#[test]
fn publish_receive_and_step_allocate_nothing_after_open_works() {
    if !server_built() {
        return;
    }
    assert!(alloc::counting_installed());
    // The counter counts: a box made on an armed thread is one allocation.
    let before = alloc::armed_allocations();
    alloc::arm_current_thread(true);
    let probe = std::hint::black_box(Box::new(7u64));
    alloc::arm_current_thread(false);
    drop(probe);
    assert!(alloc::armed_allocations() > before);
    let instance = unique_instance("capi-alloc");
    let _cleanup = InstanceCleanup::new(&instance);
    let axes = 8;
    let _server = lockstep_server(&instance);
    let mut run = Run::start(&instance, axes);
    let mut sut = Processor::uniform(axes as u32, 1000.0, None).unwrap();
    let mut frame = vec![AxisSample::default(); axes];
    let mut inproc = vec![AxisEstimate::default(); axes];
    let frames = 2000u64;
    let warm_up = 100;
    let mut start = (0, 0, 0);
    let mut take_empty = 0;
    for k in 0..frames {
        if k == warm_up {
            start = (
                alloc::armed_allocations(),
                alloc::foreign_allocations(),
                alloc::pool_allocations(),
            );
        }
        samples(k, &mut frame);
        let h = SampleHeader {
            sequence: k,
            sample_time_ns: k * PERIOD_US * 1000,
            axis_count: axes as u32,
            flags: 0,
            abi_version: ABI_VERSION,
            reserved: 0,
        };
        // Counted: the three calls, armed as the server's loop is.
        alloc::arm_current_thread(k >= warm_up);
        let (status, _) = run.source.publish(h.sample_time_ns, &frame);
        let answer = wait_for(&mut run, k);
        let stepped = sut.step(&h, &frame, &mut inproc).0;
        let (taken, _, _) = run.estimates.receive(None, &mut run.out);
        alloc::arm_current_thread(false);
        assert_eq!(
            (status, answer, stepped),
            (ffi::EE_OK, ffi::EE_OK, ffi::EE_OK),
            "k={k}"
        );
        take_empty += u64::from(taken == ffi::EE_NO_DATA);
    }
    let counted = frames - warm_up;
    let own = alloc::armed_allocations() - start.0;
    let heap = alloc::foreign_allocations() - start.1;
    let pool = alloc::pool_allocations() - start.2;
    eprintln!(
        "{counted} frames of publish + wait + step + take: {own} allocations of the library's own \
         code, {heap} of iceoryx2's on the heap, {pool} of iceoryx2's from the static pool \
         ({:.2} per frame)",
        pool as f64 / counted as f64
    );
    assert_eq!(own, 0, "the library's own code allocated");
    assert_eq!(heap, 0, "iceoryx2 allocated on the heap");
    // iceoryx2 0.10 does allocate a block per loan and per received sample:
    // the pool served them (a count of 0 here would mean the test measured nothing).
    assert!(pool >= counted, "pool served {pool} for {counted} frames");
    assert!(take_empty > 0);
}

/// `ee_estimates_wait` until the answer to frame `seq` (no allocation in the loop).
fn wait_for(run: &mut Run, seq: u64) -> c_int {
    let deadline = Instant::now() + PATIENCE;
    loop {
        let (status, h, _) = run.estimates.receive(Some(SECOND_NS), &mut run.out);
        if status < 0 || (status == ffi::EE_OK && h.sequence == seq) || Instant::now() > deadline {
            return status;
        }
    }
}

#[test]
fn shm_open_errors_are_statuses_works() {
    let instance = unique_instance("capi-errors");
    let _cleanup = InstanceCleanup::new(&instance);
    let e = Source::open("not a valid/name", 4).unwrap_err();
    assert_eq!(e.status, ffi::EE_ERR_INVALID_ARGUMENT, "{e:?}");
    assert!(e.message.contains("not a valid/name"), "{e:?}");
    let e = Source::open(&instance, 0).unwrap_err();
    assert_eq!(e.status, ffi::EE_ERR_INVALID_ARGUMENT, "{e:?}");
    // No server: the control service does not exist, the wait times out.
    let e = Control::open(&instance).unwrap_err();
    assert_eq!(e.status, ffi::EE_ERR_NO_SERVER, "{e:?}");
    assert!(e.message.contains(&instance), "{e:?}");
    let mut estimates = Estimates::open(&instance, 4).unwrap();
    assert_eq!(estimates.wait_for_server(20_000_000), ffi::EE_ERR_NO_SERVER);
    let mut out = [AxisEstimate::default(); 4];
    assert_eq!(estimates.receive(None, &mut out).0, ffi::EE_NO_DATA);
    assert_eq!(
        estimates.receive(Some(1_000_000), &mut out).0,
        ffi::EE_TIMEOUT
    );
    let mut stats = Stats::open(&instance).unwrap();
    assert_eq!(stats.wait(0).0, ffi::EE_TIMEOUT);
    // A source of 4 axes given 3 samples, and NULLs: errors, nothing sent.
    let mut source = Source::open(&instance, 4).unwrap();
    let (status, seq) = source.publish(0, &[AxisSample::default(); 3]);
    assert_eq!((status, seq), (ffi::EE_ERR_BUFFER, u64::MAX));
    assert!(last_error().contains("3 axes"), "{}", last_error());
    // SAFETY: NULL handles and buffers are what is under test; the others are live.
    unsafe {
        let one = [AxisSample::default(); 4];
        let s = ffi::shm::ee_source_publish(ptr::null_mut(), 0, one.as_ptr(), 4, ptr::null_mut());
        assert_eq!(s, ffi::EE_ERR_NULL);
        let s = ffi::shm::ee_source_publish(source.0, 0, ptr::null(), 4, ptr::null_mut());
        assert_eq!(s, ffi::EE_ERR_NULL);
        let s = ffi::shm::ee_estimates_take(
            estimates.0,
            ptr::null_mut(),
            ptr::null_mut(),
            4,
            ptr::null_mut(),
        );
        assert_eq!(s, ffi::EE_ERR_NULL);
        let mut h = EstimateHeader::default();
        let s = ffi::shm::ee_estimates_take(
            ptr::null_mut(),
            &mut h,
            out.as_mut_ptr(),
            4,
            ptr::null_mut(),
        );
        assert_eq!(s, ffi::EE_ERR_NULL);
        assert_eq!(
            ffi::shm::ee_stats_wait(stats.0, 0, ptr::null_mut()),
            ffi::EE_ERR_NULL
        );
        let s = ffi::shm::ee_estimates_open(ptr::null(), 0, &mut ptr::null_mut());
        assert_eq!(s, ffi::EE_ERR_NULL);
        assert_eq!(ffi::shm::ee_source_server_connected(ptr::null()), 0);
        ffi::shm::ee_source_free(ptr::null_mut());
        ffi::shm::ee_control_free(ptr::null_mut());
    }
}
