//! `record`: an instance's samples and estimates into `DIR/samples.iox2` and
//! `DIR/estimates.iox2`, in iceoryx2's record format (what `iox2 service
//! record` writes), as a plain subscriber of each service: the server does
//! not notice it beyond one more subscriber.

use crate::cli::{RecordArgs, RecordFormat};
use anyhow::{Context, Result, bail};
use encoder_estimator::ipc::qos;
use encoder_estimator::ipc::services::ServiceNames;
use encoder_estimator::record::{
    RecordWriter, Representation, estimate_header_bytes, estimates_bytes, sample_header_bytes,
    samples_bytes,
};
use encoder_estimator::rt::signals;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::publish_subscribe;
use iceoryx2_userland_record_and_replay::prelude::ServiceTypes;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

/// A new record file at `path` of `service`: its name and message types.
fn record_file<P, H>(
    path: &std::path::Path,
    service: &publish_subscribe::PortFactory<ipc::Service, P, H>,
    representation: Representation,
) -> Result<RecordWriter>
where
    P: IceoryxSend + core::fmt::Debug + ?Sized,
    H: core::fmt::Debug + ZeroCopySend,
{
    let d = service.static_config().message_type_details();
    let types = ServiceTypes {
        payload: d.payload,
        user_header: d.user_header,
        system_header: d.header,
    };
    let name = service.name().as_str();
    Ok(RecordWriter::create(path, name, types, representation)?)
}

/// The bytes of `value` as they lie in shared memory.
fn bytes_of<T>(value: &T) -> &[u8] {
    // SAFETY: `value` is a live reference to a `#[repr(C)]` shared-memory
    // header (iceoryx2's system header); reading its `size_of::<T>()` bytes as
    // `u8` is what `iox2 service record` does with the same header.
    unsafe { core::slice::from_raw_parts((value as *const T).cast::<u8>(), size_of::<T>()) }
}

/// Runs `record`.
pub(crate) fn run(args: &RecordArgs) -> Result<()> {
    if args.frames == Some(0) {
        bail!("--frames 0: must be at least 1");
    }
    if let Some(d) = args.duration {
        if !(d.is_finite() && d > 0.0) {
            bail!("--duration {d}: must be a number of seconds > 0");
        }
    }
    if !(args.timeout.is_finite() && args.timeout > 0.0) {
        bail!(
            "--timeout {}: must be a number of seconds > 0",
            args.timeout
        );
    }
    let instance = &args.instance.instance;
    let names = ServiceNames::new(instance)?;
    let created_dir = !args.out.exists();
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("cannot create {}", args.out.display()))?;
    let samples_path = args.out.join("samples.iox2");
    let estimates_path = args.out.join("estimates.iox2");
    for p in [&samples_path, &estimates_path] {
        if p.exists() {
            bail!(
                "{} exists: record into another --out directory (or remove it)",
                p.display()
            );
        }
    }
    // A failed or empty recording leaves nothing behind: neither file, nor the
    // directory if this run created it. One cut short by a silent source
    // keeps what it recorded, and fails.
    let result = record(args, &names, &samples_path, &estimates_path);
    if result.is_err() {
        let _ = std::fs::remove_file(&samples_path);
        let _ = std::fs::remove_file(&estimates_path);
        if created_dir {
            let _ = std::fs::remove_dir(&args.out);
        }
    }
    match result? {
        Some(short) => Err(anyhow::anyhow!(short)),
        None => Ok(()),
    }
}

/// One frame copied out of shared memory, on its way to its file.
struct Pending {
    /// `true`: `samples.iox2`; `false`: `estimates.iox2`.
    sample: bool,
    timestamp: Duration,
    system_header: Vec<u8>,
    user_header: Vec<u8>,
    payload: Vec<u8>,
}

/// Frames the receiving loop may hand on while the writer is blocked on the
/// disk (a page-cache flush can stall a write for tens of ms; the subscriber
/// buffers hold 4 frames): about 4.9 s of both services at 150 µs (9.8 s of one).
const PENDING_FRAMES: usize = 1 << 16;

/// The writer thread: appends each frame to its file, in the order received,
/// until the loop hangs up; returns the records written to each file, or the
/// first write error (the loop sees the hang-up and stops).
fn write_all(
    rx: &std::sync::mpsc::Receiver<Pending>,
    mut samples_file: RecordWriter,
    mut estimates_file: RecordWriter,
) -> Result<(u64, u64)> {
    for p in rx {
        let file = if p.sample {
            &mut samples_file
        } else {
            &mut estimates_file
        };
        file.write(p.timestamp, &p.system_header, &p.user_header, &p.payload)?;
    }
    Ok((samples_file.written, estimates_file.written))
}

/// The recording itself, into the two files (which do not exist yet).
/// `Some(why)`: the files hold a recording cut short of `--frames`.
///
/// Receiving and writing are two threads: the loop (at `--priority`, pinned
/// to `--cpu`) only copies each frame out of shared memory and hands it on,
/// so a disk that stalls does not make the 4-deep subscriber buffers
/// overflow; the writer (SCHED_OTHER, unpinned) appends to the files.
fn record(
    args: &RecordArgs,
    names: &ServiceNames,
    samples_path: &std::path::Path,
    estimates_path: &std::path::Path,
) -> Result<Option<String>> {
    let instance = &args.instance.instance;
    let representation = match args.format {
        RecordFormat::HumanReadable => Representation::HumanReadable,
        RecordFormat::Iox2Dump => Representation::Iox2Dump,
    };
    let stop = signals::install_termination_handler();
    let node = qos::create_node("recorder")?;
    let samples_svc = qos::samples_service_for_subscriber(&node, names)?;
    let estimates_svc = qos::estimates_service_for_subscriber(&node, names)?;
    let (samples_sub, samples_depth) = qos::deep_samples_subscriber(&samples_svc)?;
    let (estimates_sub, estimates_depth) = qos::deep_estimates_subscriber(&estimates_svc)?;
    let depth = samples_depth.min(estimates_depth);
    if depth < qos::RECORDER_BUFFER_SIZE {
        eprintln!(
            "warning: instance `{instance}`'s services hold at most {depth} frames a subscriber (not {}): they were created by an older server or a tunnel, and a stall of the recorder over {depth} periods loses frames",
            qos::RECORDER_BUFFER_SIZE
        );
    }
    let samples_file = record_file(samples_path, &samples_svc, representation)?;
    let estimates_file = record_file(estimates_path, &estimates_svc, representation)?;
    // Started before this thread is pinned and made real-time: the writer
    // keeps the default policy and may run on any CPU.
    let (tx, rx) = std::sync::mpsc::sync_channel::<Pending>(PENDING_FRAMES);
    let writer = std::thread::Builder::new()
        .name("ee-record-writer".into())
        .spawn(move || write_all(&rx, samples_file, estimates_file))
        .context("start the writer thread")?;
    crate::cli::make_realtime(args.cpu, args.priority)?;
    eprintln!(
        "encoder-estimator record: recording {} and {} into {}",
        names.samples,
        names.estimates,
        args.out.display()
    );

    let start = Instant::now();
    // The loop ends on its own terms or with an error; either way the writer
    // is hung up on and joined before the files are looked at (or removed).
    let looped = receive_all(args, (&samples_sub, &estimates_sub), &tx, start, stop);
    drop(tx);
    let written = writer
        .join()
        .map_err(|_| anyhow::anyhow!("the writer thread panicked"))?;
    let Received {
        sample_gaps,
        estimate_gaps,
        silent,
        longest_pause,
    } = looped?;
    let (samples, estimates) = written?;
    if samples == 0 && estimates == 0 {
        bail!(
            "no frames recorded from instance `{instance}` in {:.1} s (is a source or server running? the empty files were removed)",
            start.elapsed().as_secs_f64()
        );
    }
    let summary = serde_json::json!({
        "samples": samples,
        "estimates": estimates,
        "sample_gaps": sample_gaps,
        "estimate_gaps": estimate_gaps,
        "duration_s": start.elapsed().as_secs_f64(),
        "buffer_frames": depth,
        "longest_pause_ms": longest_pause.as_secs_f64() * 1e3,
        "samples_file": samples_path,
        "estimates_file": estimates_path,
    });
    if args.json {
        println!("{summary}");
    } else {
        eprintln!(
            "encoder-estimator record: {samples} sample frames ({sample_gaps} missing by sequence), {estimates} estimate frames ({estimate_gaps} missing) in {:.1} s",
            start.elapsed().as_secs_f64()
        );
    }
    if silent {
        return Ok(Some(format!(
            "only {samples} of the {} sample frames asked for: none arrived on instance `{instance}` for {} s (the source ended or frames were lost; the files keep what was recorded)",
            args.frames.unwrap_or_default(),
            args.timeout
        )));
    }
    Ok((sample_gaps > 0 || estimate_gaps > 0)
        .then(|| lost_frames(args, (sample_gaps, estimate_gaps), depth, longest_pause)))
}

/// Why a recording misses frames by sequence, and what helps: the recorder
/// lost them when it was not scheduled for longer than its buffer holds (its
/// longest pause between two polls says so), else its source or server did
/// not send them (a restart, frames the server did not answer).
fn lost_frames(
    args: &RecordArgs,
    (sample_gaps, estimate_gaps): (u64, u64),
    depth: usize,
    longest_pause: Duration,
) -> String {
    let what = format!(
        "the recording misses {sample_gaps} sample and {estimate_gaps} estimate frames by sequence (the files keep what was recorded)"
    );
    let pause_ms = longest_pause.as_secs_f64() * 1e3;
    let policy = if args.priority > 0 && encoder_estimator::rt::sched::is_fifo() {
        format!("at SCHED_FIFO {}", args.priority)
    } else {
        "at SCHED_OTHER: give it --priority".to_owned()
    };
    format!(
        "{what}: the recorder's subscribers hold {depth} frames and its receiving thread paused up to {pause_ms:.1} ms between polls ({policy}); a pause longer than {depth} periods loses frames, and frames its source never sent count too"
    )
}

/// The receiving loop: every frame of both services, copied and handed to
/// the writer, until a signal, `--duration`, `--frames` or the writer's
/// failure, or with `--frames` a silence of `--timeout` before the count is
/// reached; returns the frames missing by sequence (samples, estimates) and
/// whether it ended on that silence.
fn receive_all(
    args: &RecordArgs,
    (samples_sub, estimates_sub): (&qos::SamplesSubscriber, &qos::EstimatesSubscriber),
    tx: &std::sync::mpsc::SyncSender<Pending>,
    start: Instant,
    stop: &std::sync::atomic::AtomicBool,
) -> Result<Received> {
    let instance = &args.instance.instance;
    let deadline = args.duration.map(|d| start + Duration::from_secs_f64(d));
    let patience = Duration::from_secs_f64(args.timeout);
    let timeout = start + patience;
    let mut last_frame = start;
    let mut silent = false;
    let (mut samples, mut estimates) = (Seen::default(), Seen::default());
    // `false` once the writer has gone (it failed: its error is returned below).
    let mut writing = true;
    let to_writer = (tx, start);
    let (mut last_poll, mut longest_pause) = (start, Duration::ZERO);
    while writing {
        let polled = Instant::now();
        longest_pause = longest_pause.max(polled - last_poll);
        last_poll = polled;
        let (got_samples, samples_taken) =
            drain(samples_sub, true, &mut samples, to_writer, |h, p| {
                (h.sequence, sample_header_bytes(h), samples_bytes(p))
            })?;
        let (got_estimates, estimates_taken) =
            drain(estimates_sub, false, &mut estimates, to_writer, |h, p| {
                (
                    h.output_sequence,
                    estimate_header_bytes(h),
                    estimates_bytes(p),
                )
            })?;
        writing = samples_taken && estimates_taken;
        let got = got_samples || got_estimates;
        let now = Instant::now();
        if got {
            last_frame = now;
        }
        // Asked for a count the source stopped short of: the source ended
        // (or lost frames the count included), so do not wait for ever.
        if args.frames.is_some() && samples.frames > 0 && now - last_frame >= patience {
            silent = true;
            break;
        }
        if stop.load(Ordering::Relaxed)
            || deadline.is_some_and(|d| now >= d)
            || args.frames.is_some_and(|n| samples.frames >= n)
        {
            break;
        }
        if samples.frames == 0 && estimates.frames == 0 && now >= timeout {
            bail!(
                "no frames on instance `{instance}` within {} s (is a source or server running?)",
                args.timeout
            );
        }
        if !got {
            // Poll well inside what the subscriber buffers hold (64 frames,
            // 9.6 ms at 150 µs; a tunnel's service may allow only 2).
            std::thread::sleep(Duration::from_micros(100));
        }
    }
    Ok(Received {
        sample_gaps: samples.gaps,
        estimate_gaps: estimates.gaps,
        silent,
        longest_pause,
    })
}

/// What the receiving loop saw.
struct Received {
    /// Sample frames missing by sequence.
    sample_gaps: u64,
    /// Estimate frames missing by (output) sequence.
    estimate_gaps: u64,
    /// It ended on a silence of `--timeout` before `--frames` was reached.
    silent: bool,
    /// The longest time between two polls of the subscribers (how long the
    /// receiving thread was not scheduled, or a burst took to copy).
    longest_pause: Duration,
}

/// Hands every frame waiting at `sub` to the writer, for `samples.iox2`
/// when `sample` (else `estimates.iox2`), timed from `start`, and counts it
/// in `seen`; `copy` gives a frame's sequence number and the record bytes of
/// its user header and payload. Returns whether any frame arrived and
/// whether the writer took them all (`false`: it has gone).
fn drain<T, H>(
    sub: &Subscriber<ipc::Service, [T], H>,
    sample: bool,
    seen: &mut Seen,
    (tx, start): (&std::sync::mpsc::SyncSender<Pending>, Instant),
    copy: impl Fn(&H, &[T]) -> (u64, Vec<u8>, Vec<u8>),
) -> Result<(bool, bool)>
where
    T: core::fmt::Debug + ZeroCopySend,
    H: core::fmt::Debug + ZeroCopySend,
{
    let what = if sample {
        "receive samples"
    } else {
        "receive estimates"
    };
    let (mut got, mut taken) = (false, true);
    while let Some(s) = sub.receive().context(what)? {
        let (sequence, user_header, payload) = copy(s.user_header(), s.payload());
        seen.saw(sequence);
        let p = Pending {
            sample,
            timestamp: start.elapsed(),
            system_header: bytes_of(s.header()).to_vec(),
            user_header,
            payload,
        };
        taken &= tx.send(p).is_ok();
        got = true;
    }
    Ok((got, taken))
}

/// One service's frames received and the frames missing between them by sequence.
#[derive(Default)]
struct Seen {
    frames: u64,
    gaps: u64,
    last: Option<u64>,
}

impl Seen {
    fn saw(&mut self, sequence: u64) {
        if let Some(l) = self.last {
            self.gaps += sequence.saturating_sub(l + 1);
        }
        self.last = Some(sequence);
        self.frames += 1;
    }
}
