//! The shared-memory half: a source publishes count frames to a server
//! instance, a consumer receives its estimates and stats, a control client
//! sends tune requests — on `encoder_estimator::ipc::client`, so the QoS,
//! the service names and the type names are the Rust side's.
//!
//! After open, publish and receive make no heap allocation: iceoryx2 0.10
//! allocates a small block per loan and per received sample, and those
//! calls run inside [`ee::rt::alloc::foreign`] on an armed thread, where the
//! library's global allocator (the server's, `rt::alloc`) serves them from
//! its static pool (no `malloc`, no lock, no syscall). `capi/tests/shm.rs`
//! counts it.
//!
//! iceoryx2's ports are not `Send`: every handle here is used by the thread
//! that opened it.

use std::ffi::{c_char, c_int};
use std::time::{Duration, Instant};

use ee::ipc::abi::{
    AxisEstimate, AxisSample, CONTROL_SPEC_LEN, ControlRequest, ControlResponse, EstimateHeader,
    LoopStats, control_kind, control_status,
};
use ee::ipc::client::{EstimateFrame, EstimateStream, SampleSource, StatsStream};
use ee::ipc::services::ServiceNames;
use ee::rt::alloc;
use iceoryx2::prelude::*;

use super::{
    EE_ERR_BUFFER, EE_ERR_INVALID_ARGUMENT, EE_ERR_IPC, EE_ERR_NO_SERVER, EE_ERR_REFUSED,
    EE_NO_DATA, EE_OK, EE_TIMEOUT, Error, Status, free_handle, guard, hand_out, put, str_arg,
};

/// Runs `f` (a publish or a receive) with the thread armed and iceoryx2's
/// allocations served by the static pool; the thread's armed state is
/// restored after (a caller that counts its own allocations keeps counting).
#[inline]
fn pooled<R>(f: impl FnOnce() -> R) -> R {
    let was_armed = alloc::is_armed();
    alloc::arm_current_thread(true);
    let r = alloc::foreign(f);
    alloc::arm_current_thread(was_armed);
    r
}

/// Touches every page of the static pool once per process, at the first
/// open, so that no publish or receive page-faults on it later.
fn prefault_pool_once() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(alloc::prefault_pool);
}

fn not_null<T>(out: *mut *mut T) -> Result<(), Error> {
    if out.is_null() {
        Err(Error::null("out"))
    } else {
        Ok(())
    }
}

fn timeout(ns: u64) -> Duration {
    Duration::from_nanos(ns)
}

// ---------------------------------------------------------------- source

/// A publisher of count frames on one instance (`EE_Source`).
#[derive(Debug)]
pub struct Source(SampleSource);

/// Opens (or creates) the `samples` services of `instance` and a publisher
/// of frames of `axes` axes. Allocates: not for a real-time cycle.
///
/// # Safety
/// `instance` is a NUL-terminated string; `out` valid for a write.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_source_open(
    instance: *const c_char,
    axes: u32,
    out: *mut *mut Source,
) -> c_int {
    guard(|| {
        not_null(out)?;
        // SAFETY: the caller's contract for `instance`.
        let instance = unsafe { str_arg(instance, "instance") }?;
        if axes == 0 || axes as usize > ee::config::MAX_AXES {
            return Err(Error::new(
                EE_ERR_INVALID_ARGUMENT,
                format!(
                    "axes {axes}: must be between 1 and {}",
                    ee::config::MAX_AXES
                ),
            ));
        }
        prefault_pool_once();
        let source = SampleSource::new(instance, axes as usize)?;
        // SAFETY: `out` checked non-NULL; writable by the caller's contract.
        unsafe { hand_out(out, Source(source)) }
    })
}

/// Frees a source (NULL: nothing).
///
/// # Safety
/// `source` is NULL or came from `ee_source_open` and is not used after.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_source_free(source: *mut Source) {
    let _ = guard(|| {
        // SAFETY: the caller's contract.
        unsafe { free_handle(source) };
        Ok(EE_OK)
    });
}

/// # Safety
/// NULL or a live handle used by this thread only.
unsafe fn handle<'a, T>(ptr: *mut T, what: &str) -> Result<&'a mut T, Error> {
    // SAFETY: the caller's contract.
    unsafe { ptr.as_mut() }.ok_or_else(|| Error::null(what))
}

/// Publishes one frame: `samples` holds exactly the source's axes
/// (`count`), stamped with the next sequence number, `sample_time_ns`
/// (CLOCK_MONOTONIC when the counts were latched), the axis count, the
/// pending RESET flag and the ABI version; then notifies the server. Never
/// blocks (a slow server loses the oldest frames). `sequence` (may be NULL)
/// receives the frame's sequence number. No heap allocation.
///
/// # Safety
/// `source` is a live source of this thread; `samples` valid for `count` reads.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_source_publish(
    source: *mut Source,
    sample_time_ns: u64,
    samples: *const AxisSample,
    count: usize,
    sequence: *mut u64,
) -> c_int {
    guard(|| {
        // SAFETY: the caller's contract for `source`.
        let s = unsafe { handle(source, "source") }?;
        if samples.is_null() {
            return Err(Error::null("samples"));
        }
        if count != s.0.axes() {
            return Err(Error::new(
                EE_ERR_BUFFER,
                format!("samples holds {count} axes, the source {}", s.0.axes()),
            ));
        }
        // SAFETY: non-NULL, `count` readable elements by the caller's contract.
        let samples = unsafe { std::slice::from_raw_parts(samples, count) };
        let seq = pooled(|| s.0.publish(sample_time_ns, |i| samples[i]))?;
        // SAFETY: NULL or writable by the caller's contract.
        unsafe { put(sequence, seq) };
        Ok(EE_OK)
    })
}

/// Sets `EE_SAMPLE_RESET` on the next published frame (the server
/// re-initialises every axis from it: after a homing, a fault reset).
///
/// # Safety
/// `source` is a live source of this thread.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_source_reset(source: *mut Source) -> c_int {
    guard(|| {
        // SAFETY: the caller's contract for `source`.
        unsafe { handle(source, "source") }?.0.reset();
        Ok(EE_OK)
    })
}

/// Sets the sequence number of the next frame (it starts at 0).
///
/// # Safety
/// `source` is a live source of this thread.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_source_set_next_sequence(source: *mut Source, sequence: u64) -> c_int {
    guard(|| {
        // SAFETY: the caller's contract for `source`.
        unsafe { handle(source, "source") }?
            .0
            .set_next_sequence(sequence);
        Ok(EE_OK)
    })
}

/// 1 when a subscriber (normally the server) is connected to `samples`, 0
/// when not or `source` is NULL.
///
/// # Safety
/// `source` is NULL or a live source of this thread.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_source_server_connected(source: *const Source) -> c_int {
    // SAFETY: NULL or live by the caller's contract.
    c_int::from(unsafe { source.as_ref() }.is_some_and(|s| s.0.server_connected()))
}

// ------------------------------------------------------------- estimates

/// A subscriber of one instance's estimate frames (`EE_Estimates`).
#[derive(Debug)]
pub struct Estimates(EstimateStream);

/// Opens (or creates) the `estimates` services of `instance` and
/// subscribes. `expect_axes` > 0 makes a frame of another axis count an
/// `EE_ERR_ABI` error; 0 takes any. Allocates: not for a real-time cycle.
///
/// # Safety
/// `instance` is a NUL-terminated string; `out` valid for a write.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_estimates_open(
    instance: *const c_char,
    expect_axes: u32,
    out: *mut *mut Estimates,
) -> c_int {
    guard(|| {
        not_null(out)?;
        // SAFETY: the caller's contract for `instance`.
        let instance = unsafe { str_arg(instance, "instance") }?;
        prefault_pool_once();
        let mut stream = EstimateStream::new(instance)?;
        if expect_axes > 0 {
            stream = stream.expect_axes(expect_axes as usize);
        }
        // SAFETY: `out` checked non-NULL; writable by the caller's contract.
        unsafe { hand_out(out, Estimates(stream)) }
    })
}

/// Frees an estimates subscriber (NULL: nothing).
///
/// # Safety
/// `estimates` is NULL or came from `ee_estimates_open` and is not used after.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_estimates_free(estimates: *mut Estimates) {
    let _ = guard(|| {
        // SAFETY: the caller's contract.
        unsafe { free_handle(estimates) };
        Ok(EE_OK)
    });
}

/// Waits until a server publishes on the instance: `EE_OK`, or
/// `EE_ERR_NO_SERVER` after `timeout_ns`.
///
/// # Safety
/// `estimates` is a live subscriber of this thread.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_estimates_wait_for_server(
    estimates: *mut Estimates,
    timeout_ns: u64,
) -> c_int {
    guard(|| {
        // SAFETY: the caller's contract for `estimates`.
        let e = unsafe { handle(estimates, "estimates") }?;
        e.0.wait_for_server(timeout(timeout_ns))?;
        Ok(EE_OK)
    })
}

/// Copies a received frame out: `EE_ERR_BUFFER` (with `*count` the axes it
/// had) when `out` is too short.
///
/// # Safety
/// As [`ee_estimates_take`]'s outputs.
unsafe fn copy_frame(
    frame: Option<EstimateFrame>,
    header: *mut EstimateHeader,
    out: *mut AxisEstimate,
    capacity: usize,
    count: *mut usize,
    none: c_int,
) -> Status {
    let Some(frame) = frame else {
        return Ok(none);
    };
    let estimates = frame.estimates();
    // SAFETY: NULL or writable by the caller's contract.
    unsafe { put(count, estimates.len()) };
    // SAFETY: as above.
    unsafe { put(header, *frame.header()) };
    if estimates.len() > capacity {
        return Err(Error::new(
            EE_ERR_BUFFER,
            format!(
                "out holds {capacity} estimates, the frame has {} (it is dropped)",
                estimates.len()
            ),
        ));
    }
    if !estimates.is_empty() {
        // SAFETY: `out` checked non-NULL by the caller of this function,
        // valid for `capacity` ≥ len writes by contract; shared memory and
        // the caller's buffer do not overlap.
        unsafe { std::ptr::copy_nonoverlapping(estimates.as_ptr(), out, estimates.len()) };
    }
    Ok(EE_OK)
}

/// Takes the newest estimate frame received since the last call (older ones
/// still queued are skipped) without blocking: `EE_OK` (header and
/// `*count` estimates written), `EE_NO_DATA` (none). `header` and `count`
/// may be NULL. No heap allocation.
///
/// # Safety
/// `estimates` is a live subscriber of this thread; `header` NULL or valid
/// for a write, `out` for `capacity` writes, `count` NULL or for a write.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_estimates_take(
    estimates: *mut Estimates,
    header: *mut EstimateHeader,
    out: *mut AxisEstimate,
    capacity: usize,
    count: *mut usize,
) -> c_int {
    guard(|| {
        // SAFETY: the caller's contract for `estimates`.
        let e = unsafe { handle(estimates, "estimates") }?;
        if out.is_null() {
            return Err(Error::null("out"));
        }
        pooled(|| {
            let frame = e.0.try_next()?;
            // SAFETY: the caller's contract for the outputs.
            unsafe { copy_frame(frame, header, out, capacity, count, EE_NO_DATA) }
        })
    })
}

/// Like [`ee_estimates_take`], waiting on `estimates-ready` up to
/// `timeout_ns` for a frame: `EE_OK`, `EE_TIMEOUT` (none came), or
/// `EE_ERR_INTERRUPTED` (SIGINT or SIGTERM). Blocking: a wake-up costs
/// ~30 µs across cores. No heap allocation.
///
/// # Safety
/// As [`ee_estimates_take`].
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_estimates_wait(
    estimates: *mut Estimates,
    timeout_ns: u64,
    header: *mut EstimateHeader,
    out: *mut AxisEstimate,
    capacity: usize,
    count: *mut usize,
) -> c_int {
    guard(|| {
        // SAFETY: the caller's contract for `estimates`.
        let e = unsafe { handle(estimates, "estimates") }?;
        if out.is_null() {
            return Err(Error::null("out"));
        }
        pooled(|| {
            let frame = e.0.next_timeout(timeout(timeout_ns))?;
            // SAFETY: the caller's contract for the outputs.
            unsafe { copy_frame(frame, header, out, capacity, count, EE_TIMEOUT) }
        })
    })
}

/// 1 when a publisher (normally the server) is connected to `estimates`.
///
/// # Safety
/// `estimates` is NULL or a live subscriber of this thread.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_estimates_server_connected(estimates: *const Estimates) -> c_int {
    // SAFETY: NULL or live by the caller's contract.
    c_int::from(unsafe { estimates.as_ref() }.is_some_and(|e| e.0.server_connected()))
}

// ----------------------------------------------------------------- stats

/// A subscriber of one instance's once-a-second `EE_LoopStats` (`EE_Stats`).
#[derive(Debug)]
pub struct Stats(StatsStream);

/// Opens (or creates) the `stats` service of `instance` and subscribes.
///
/// # Safety
/// `instance` is a NUL-terminated string; `out` valid for a write.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_stats_open(instance: *const c_char, out: *mut *mut Stats) -> c_int {
    guard(|| {
        not_null(out)?;
        // SAFETY: the caller's contract for `instance`.
        let instance = unsafe { str_arg(instance, "instance") }?;
        prefault_pool_once();
        let stream = StatsStream::new(instance)?;
        // SAFETY: `out` checked non-NULL; writable by the caller's contract.
        unsafe { hand_out(out, Stats(stream)) }
    })
}

/// Frees a stats subscriber (NULL: nothing).
///
/// # Safety
/// `stats` is NULL or came from `ee_stats_open` and is not used after.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_stats_free(stats: *mut Stats) {
    let _ = guard(|| {
        // SAFETY: the caller's contract.
        unsafe { free_handle(stats) };
        Ok(EE_OK)
    });
}

/// The newest stats, polling every 10 ms up to `timeout_ns` (0: look once):
/// `EE_OK` (written to `out`), `EE_TIMEOUT` (none; the server publishes
/// once a second).
///
/// # Safety
/// `stats` is a live subscriber of this thread; `out` valid for a write.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_stats_wait(
    stats: *mut Stats,
    timeout_ns: u64,
    out: *mut LoopStats,
) -> c_int {
    guard(|| {
        // SAFETY: the caller's contract for `stats`.
        let s = unsafe { handle(stats, "stats") }?;
        if out.is_null() {
            return Err(Error::null("out"));
        }
        match pooled(|| s.0.next_timeout(timeout(timeout_ns)))? {
            Some(v) => {
                // SAFETY: non-NULL, writable by the caller's contract.
                unsafe { put(out, v) };
                Ok(EE_OK)
            }
            None => Ok(EE_TIMEOUT),
        }
    })
}

// --------------------------------------------------------------- control

type ControlClient =
    iceoryx2::port::client::Client<ipc::Service, ControlRequest, (), ControlResponse, ()>;

/// A client of one instance's `control` service (`EE_Control`): what `tune` uses.
pub struct Control {
    client: ControlClient,
    // Dropped after the port.
    _service: ee::rt::control::ControlService,
    _node: Node<ipc::Service>,
}

impl core::fmt::Debug for Control {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str("Control")
    }
}

/// Opens the `control` service of `instance` (never creates it: without a
/// server nobody answers; `EE_ERR_NO_SERVER` then) and a client on it.
///
/// # Safety
/// `instance` is a NUL-terminated string; `out` valid for a write.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_control_open(instance: *const c_char, out: *mut *mut Control) -> c_int {
    guard(|| {
        not_null(out)?;
        // SAFETY: the caller's contract for `instance`.
        let instance = unsafe { str_arg(instance, "instance") }?;
        let names = ServiceNames::new(instance)
            .map_err(|e| Error::new(EE_ERR_INVALID_ARGUMENT, e.to_string()))?;
        let node = ee::ipc::qos::create_node("tune")?;
        let service = ee::rt::control::open_control_service(&node, &names, instance)?;
        let client = service.client_builder().create().map_err(|e| {
            Error::new(
                EE_ERR_IPC,
                format!("cannot create a client of {}: {e:?}", names.control),
            )
        })?;
        let control = Control {
            client,
            _service: service,
            _node: node,
        };
        // SAFETY: `out` checked non-NULL; writable by the caller's contract.
        unsafe { hand_out(out, control) }
    })
}

/// Frees a control client (NULL: nothing).
///
/// # Safety
/// `control` is NULL or came from `ee_control_open` and is not used after.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_control_free(control: *mut Control) {
    let _ = guard(|| {
        // SAFETY: the caller's contract.
        unsafe { free_handle(control) };
        Ok(EE_OK)
    });
}

fn request(
    control: &Control,
    req: &ControlRequest,
    timeout_ns: u64,
) -> Result<ControlResponse, Error> {
    let pending = control
        .client
        .send_copy(*req)
        .map_err(|e| Error::new(EE_ERR_IPC, format!("cannot send the request: {e:?}")))?;
    let deadline = Instant::now() + timeout(timeout_ns);
    loop {
        if let Some(r) = pending
            .receive()
            .map_err(|e| Error::new(EE_ERR_IPC, format!("cannot receive the response: {e:?}")))?
        {
            return Ok(*r.payload());
        }
        if Instant::now() >= deadline {
            return Err(Error::new(
                EE_ERR_NO_SERVER,
                format!(
                    "no answer within {} ms",
                    Duration::from_nanos(timeout_ns).as_millis()
                ),
            ));
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// Sends `request` (any `EE_CONTROL_*` kind) and waits up to `timeout_ns`
/// for the answer, written to `response`: `EE_OK`, `EE_ERR_REFUSED` (the
/// server refused; `response->message` says why), `EE_ERR_NO_SERVER` (no
/// answer in time). Not for a real-time cycle (it sleeps 1 ms between looks).
///
/// # Safety
/// `control` is a live client of this thread; `request` valid for a read,
/// `response` for a write.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_control_request(
    control: *mut Control,
    request_: *const ControlRequest,
    timeout_ns: u64,
    response: *mut ControlResponse,
) -> c_int {
    guard(|| {
        // SAFETY: the caller's contract for `control`.
        let c = unsafe { handle(control, "control") }?;
        // SAFETY: NULL or readable by the caller's contract.
        let req = unsafe { request_.as_ref() }.ok_or_else(|| Error::null("request"))?;
        if response.is_null() {
            return Err(Error::null("response"));
        }
        let r = request(c, req, timeout_ns)?;
        // SAFETY: non-NULL, writable by the caller's contract.
        unsafe { put(response, r) };
        answered(&r)
    })
}

fn answered(r: &ControlResponse) -> Status {
    if r.status == control_status::OK {
        return Ok(EE_OK);
    }
    let end = r
        .message
        .iter()
        .position(|&b| b == 0)
        .unwrap_or(r.message.len());
    Err(Error::new(
        EE_ERR_REFUSED,
        String::from_utf8_lossy(&r.message[..end]).into_owned(),
    ))
}

/// Replaces the filter of axis `axis_index` (`EE_CONTROL_ALL_AXES`: every
/// axis) of the running server by `spec`, bumplessly: `tune --axis I
/// --filter SPEC`. `response` (may be NULL) receives the answer, with the
/// axis's new design.
///
/// # Safety
/// `control` is a live client of this thread; `spec` a NUL-terminated
/// string; `response` NULL or valid for a write.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_control_set_filter(
    control: *mut Control,
    axis_index: u32,
    spec: *const c_char,
    timeout_ns: u64,
    response: *mut ControlResponse,
) -> c_int {
    guard(|| {
        // SAFETY: the caller's contract for `control`.
        let c = unsafe { handle(control, "control") }?;
        // SAFETY: the caller's contract for `spec`.
        let spec = unsafe { str_arg(spec, "spec") }?;
        if spec.len() > CONTROL_SPEC_LEN {
            return Err(Error::new(
                EE_ERR_INVALID_ARGUMENT,
                format!("spec is {} bytes: at most {CONTROL_SPEC_LEN}", spec.len()),
            ));
        }
        let mut req = ControlRequest {
            kind: control_kind::SET_FILTER,
            axis_index,
            ..ControlRequest::default()
        };
        req.spec[..spec.len()].copy_from_slice(spec.as_bytes());
        let r = request(c, &req, timeout_ns)?;
        // SAFETY: NULL or writable by the caller's contract.
        unsafe { put(response, r) };
        answered(&r)
    })
}
