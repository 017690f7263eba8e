//! The in-process half: the server's per-frame logic ([`FrameProcessor`])
//! without the server, for a process that wants the estimate inside its own
//! cycle (a LinuxCNC realtime component, a drive loop) with no IPC.
//!
//! `ee_processor_step` is what `serve` does with one received frame: check
//! (ABI version, axis count, slice length, sequence: duplicate, late, gap,
//! restart, RESET), step every filter bank, write the estimates with their
//! status bits and stamp the estimate header as the server stamps it — but
//! for the transport's times (`receive_time_ns`, `publish_time_ns`,
//! `compute_ns`: 0, there is no transport; two clock reads were a quarter of
//! a step's time at 8 axes). It allocates nothing and reads no clock.

use std::ffi::{c_char, c_int};
use std::path::Path;

use ee::config::{AxisSetup, ServerConfig};
use ee::filter::{AxisConfig, FilterSpec};
use ee::ipc::abi::{
    ABI_VERSION, AxisEstimate, AxisSample, CONTROL_ALL_AXES, EstimateHeader, LoopStats,
    SampleHeader, frame_flags,
};
use ee::rt::frame::{FrameProcessor, Outcome, Retune};

use super::{
    EE_ERR_BUFFER, EE_ERR_CONFIG, EE_ERR_INVALID_ARGUMENT, EE_NO_DATA, EE_OK, EE_REJECTED, Error,
    free_handle, guard, hand_out, put, str_arg,
};

/// An in-process processor: one server's axes, filters and frame state.
/// Opaque to C (`EE_Processor`).
#[derive(Debug)]
pub struct Processor {
    frames: FrameProcessor,
    /// The axes as configured, their filters as retuned since.
    setups: Vec<AxisSetup>,
    output_sequence: u64,
}

impl Processor {
    fn new(config: ServerConfig) -> Result<Self, Error> {
        let frames = FrameProcessor::new(&config.axes)
            .map_err(|e| Error::new(EE_ERR_CONFIG, ee::log::chain(&e)))?;
        Ok(Self {
            frames,
            setups: config.axes,
            output_sequence: 0,
        })
    }

    /// One frame in, one frame out (see `ee_processor_step`). `out` holds at
    /// least `axes` elements.
    pub fn step(
        &mut self,
        header: &SampleHeader,
        samples: &[AxisSample],
        out_header: &mut EstimateHeader,
        out: &mut [AxisEstimate],
    ) -> c_int {
        let (flags, status) = match self.frames.check(header, samples) {
            Ok(checked) => match self.frames.step(checked) {
                Outcome::Updated { flags } => (flags, EE_OK),
                _ => unreachable!("step always updates"),
            },
            Err(Outcome::Rejected(_)) => (frame_flags::REJECTED, EE_REJECTED),
            Err(_) => return EE_NO_DATA,
        };
        self.answer(header, flags, out_header, out);
        status
    }

    /// The held estimates flagged STALE, as `serve` publishes them once a
    /// period while no input comes.
    pub fn hold_stale(
        &mut self,
        now_ns: u64,
        out_header: &mut EstimateHeader,
        out: &mut [AxisEstimate],
    ) {
        self.frames.mark_stale();
        let header = SampleHeader {
            sequence: self.frames.last_sequence().unwrap_or(0),
            sample_time_ns: now_ns,
            ..SampleHeader::default()
        };
        self.answer(&header, frame_flags::STALE, out_header, out);
    }

    /// Writes the estimates and the header answering `input` (what the
    /// server's `EstimateSender::publish` writes, without `LATE`: no budget,
    /// and without the transport's times).
    fn answer(
        &mut self,
        input: &SampleHeader,
        flags: u32,
        out_header: &mut EstimateHeader,
        out: &mut [AxisEstimate],
    ) {
        let n = self.frames.axes();
        let out = &mut out[..n];
        out.fill(AxisEstimate::default());
        self.frames.write_estimates(out);
        self.output_sequence += 1;
        *out_header = EstimateHeader {
            sequence: input.sequence,
            sample_time_ns: input.sample_time_ns,
            receive_time_ns: 0,
            publish_time_ns: 0,
            output_sequence: self.output_sequence,
            compute_ns: 0,
            flags,
            axis_count: n as u32,
            abi_version: ABI_VERSION,
        };
    }

    /// The axes `axis_index` names (one index, or every axis).
    fn axes_of(&self, axis_index: u32) -> Result<Vec<usize>, Error> {
        let n = self.setups.len();
        if axis_index == CONTROL_ALL_AXES {
            Ok((0..n).collect())
        } else if (axis_index as usize) < n {
            Ok(vec![axis_index as usize])
        } else {
            Err(Error::new(
                EE_ERR_INVALID_ARGUMENT,
                format!("axis index {axis_index}: the processor has {n} axes"),
            ))
        }
    }

    /// Replaces the filter of `axes` by `spec`, bumplessly, as the server's
    /// control thread and loop do together (`SET_FILTER`): designs one bank
    /// per distinct encoder among them, then swaps them in between frames.
    pub fn retune(&mut self, axis_index: u32, spec: &str) -> Result<(), Error> {
        let axes = self.axes_of(axis_index)?;
        let config = |e: &dyn std::error::Error| {
            Error::new(
                EE_ERR_CONFIG,
                format!("filter `{spec}`: {}", ee::log::chain(e)),
            )
        };
        let parsed = FilterSpec::parse(spec).map_err(|e| config(&e))?;
        ee::config::check_server_spec(&parsed).map_err(|e| config(&e))?;
        let mut groups: Vec<(AxisConfig, Vec<usize>)> = Vec::new();
        for &i in &axes {
            let axis = self.setups[i].axis;
            match groups.iter_mut().find(|(a, _)| *a == axis) {
                Some((_, list)) => list.push(i),
                None => groups.push((axis, vec![i])),
            }
        }
        // Design every bank first: a refusal changes nothing.
        let mut changes = Vec::with_capacity(groups.len());
        for (axis, list) in groups {
            parsed.validate(&axis).map_err(|e| config(&e))?;
            changes.push(
                Retune::new(list, self.setups.len(), &parsed, &axis).map_err(|e| config(&e))?,
            );
        }
        for mut r in changes {
            self.frames.apply_retune(&mut r);
            if !r.applied() {
                return Err(Error::new(
                    EE_ERR_INVALID_ARGUMENT,
                    format!("filter `{spec}`: the change was not applied"),
                ));
            }
            for &i in r.axes() {
                self.setups[i].filter = parsed.clone();
            }
        }
        Ok(())
    }
}

/// `*out`, after checking it is not NULL.
fn out_arg<T>(out: *mut *mut T) -> Result<*mut *mut T, Error> {
    if out.is_null() {
        Err(Error::null("out"))
    } else {
        Ok(out)
    }
}

fn config_error(e: ee::config::ConfigError) -> Error {
    Error::new(EE_ERR_CONFIG, ee::log::chain(&e))
}

/// Creates a processor from a configuration file's text, the TOML that
/// `serve --config` reads (period, default filter, `[[axis]]` tables).
/// `file_name` (may be NULL) names it in error messages. Designs every
/// filter: not for a real-time thread.
///
/// # Safety
/// `toml` is a NUL-terminated string, `file_name` NULL or one, `out` valid for a write.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_processor_create_toml(
    toml: *const c_char,
    file_name: *const c_char,
    out: *mut *mut Processor,
) -> c_int {
    guard(|| {
        let out = out_arg(out)?;
        // SAFETY: the caller's contract for `toml`.
        let text = unsafe { str_arg(toml, "toml") }?;
        let name = if file_name.is_null() {
            "<toml>"
        } else {
            // SAFETY: the caller's contract for `file_name`.
            unsafe { str_arg(file_name, "file_name") }?
        };
        let config = ServerConfig::from_toml(text, name).map_err(config_error)?;
        let processor = Processor::new(config)?;
        // SAFETY: `out` was checked non-NULL; writable by contract.
        unsafe { hand_out(out, processor) }
    })
}

/// Creates a processor from a configuration file (`serve --config PATH`).
///
/// # Safety
/// `path` is a NUL-terminated string, `out` valid for a write.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_processor_create_file(
    path: *const c_char,
    out: *mut *mut Processor,
) -> c_int {
    guard(|| {
        let out = out_arg(out)?;
        // SAFETY: the caller's contract for `path`.
        let path = unsafe { str_arg(path, "path") }?;
        let config = ServerConfig::from_file(Path::new(path)).map_err(config_error)?;
        let processor = Processor::new(config)?;
        // SAFETY: `out` was checked non-NULL; writable by contract.
        unsafe { hand_out(out, processor) }
    })
}

/// Creates a processor of `axes` identical axes of the paper's drive at
/// `period_us`, all running `filter` (NULL: "sslkf"), as
/// `serve --axes N --period-us P --filter SPEC`.
///
/// # Safety
/// `filter` is NULL or a NUL-terminated string, `out` valid for a write.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_processor_create_uniform(
    axes: u32,
    period_us: f64,
    filter: *const c_char,
    out: *mut *mut Processor,
) -> c_int {
    guard(|| {
        let out = out_arg(out)?;
        let filter = if filter.is_null() {
            "sslkf"
        } else {
            // SAFETY: the caller's contract for `filter`.
            unsafe { str_arg(filter, "filter") }?
        };
        let config =
            ServerConfig::uniform(axes as usize, period_us, filter).map_err(config_error)?;
        let processor = Processor::new(config)?;
        // SAFETY: `out` was checked non-NULL; writable by contract.
        unsafe { hand_out(out, processor) }
    })
}

/// Frees a processor (NULL: nothing).
///
/// # Safety
/// `processor` is NULL or came from an `ee_processor_create_*` and is not used after.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_processor_free(processor: *mut Processor) {
    let _ = guard(|| {
        // SAFETY: the caller's contract.
        unsafe { free_handle(processor) };
        Ok(EE_OK)
    });
}

/// The processor's axis count (0 for NULL).
///
/// # Safety
/// `processor` is NULL or a live processor.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_processor_axes(processor: *const Processor) -> u32 {
    // SAFETY: NULL or live by the caller's contract.
    unsafe { processor.as_ref() }.map_or(0, |p| p.frames.axes() as u32)
}

/// `&mut *processor`, or the NULL error.
///
/// # Safety
/// `processor` is NULL or a live processor no other thread uses now.
unsafe fn processor_mut<'a>(processor: *mut Processor) -> Result<&'a mut Processor, Error> {
    // SAFETY: NULL or live and exclusive by the caller's contract.
    unsafe { processor.as_mut() }.ok_or_else(|| Error::null("processor"))
}

/// The output buffers, checked: `header` and `out` not NULL, `capacity` ≥ `axes`.
///
/// # Safety
/// `out` is valid for `capacity` writes, `header` for one.
unsafe fn outputs<'a>(
    header: *mut EstimateHeader,
    out: *mut AxisEstimate,
    capacity: usize,
    axes: usize,
) -> Result<(&'a mut EstimateHeader, &'a mut [AxisEstimate]), Error> {
    if header.is_null() {
        return Err(Error::null("out_header"));
    }
    if out.is_null() {
        return Err(Error::null("out"));
    }
    if capacity < axes {
        return Err(Error::new(
            EE_ERR_BUFFER,
            format!("out holds {capacity} estimates, the frame has {axes}"),
        ));
    }
    // SAFETY: both non-NULL; `out` valid for `capacity` ≥ `axes` elements
    // and `header` for one, by the caller's contract; they do not alias
    // (different types the caller owns).
    Ok(unsafe { (&mut *header, std::slice::from_raw_parts_mut(out, axes)) })
}

/// Processes one input frame as `serve` does and writes the answer.
///
/// `samples`: `count` elements (the frame's slice; a count other than
/// `header->axis_count` or the processor's axes is a refused frame, as on
/// the wire). `out`: room for `capacity` estimates, at least the
/// processor's axes. Returns `EE_OK` (estimates and header written),
/// `EE_REJECTED` (the frame was refused: the held estimates written, flagged
/// `EE_FRAME_REJECTED`), `EE_NO_DATA` (a duplicate or late frame: nothing
/// written), or an error (NULL, short `out`). The header's
/// `receive_time_ns`, `publish_time_ns` and `compute_ns` are 0 (no
/// transport). No allocation, no clock read, no system call.
///
/// # Safety
/// `processor` is a live processor used by no other thread during the
/// call; `header` valid for a read; `samples` valid for `count` reads (or
/// NULL with `count` 0); `out_header` valid for a write; `out` for
/// `capacity` writes.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_processor_step(
    processor: *mut Processor,
    header: *const SampleHeader,
    samples: *const AxisSample,
    count: usize,
    out_header: *mut EstimateHeader,
    out: *mut AxisEstimate,
    capacity: usize,
) -> c_int {
    guard(|| {
        // SAFETY: the caller's contract for `processor`.
        let p = unsafe { processor_mut(processor) }?;
        // SAFETY: NULL or readable by the caller's contract.
        let header = unsafe { header.as_ref() }.ok_or_else(|| Error::null("header"))?;
        let samples = if count == 0 {
            &[][..]
        } else if samples.is_null() {
            return Err(Error::null("samples"));
        } else {
            // SAFETY: non-NULL, `count` readable elements by the caller's contract.
            unsafe { std::slice::from_raw_parts(samples, count) }
        };
        // SAFETY: the caller's contract for the outputs.
        let (out_header, out) = unsafe { outputs(out_header, out, capacity, p.frames.axes()) }?;
        Ok(p.step(header, samples, out_header, out))
    })
}

/// Writes the held estimates flagged `EE_FRAME_STALE` (and every axis
/// `EE_AXIS_STALE`), as `serve` publishes them once a period after
/// `--stale-periods` without input; `now_ns` is the header's sample time.
/// The next frame clears it. No allocation.
///
/// # Safety
/// As [`ee_processor_step`].
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_processor_hold_stale(
    processor: *mut Processor,
    now_ns: u64,
    out_header: *mut EstimateHeader,
    out: *mut AxisEstimate,
    capacity: usize,
) -> c_int {
    guard(|| {
        // SAFETY: the caller's contract for `processor`.
        let p = unsafe { processor_mut(processor) }?;
        // SAFETY: the caller's contract for the outputs.
        let (out_header, out) = unsafe { outputs(out_header, out, capacity, p.frames.axes()) }?;
        p.hold_stale(now_ns, out_header, out);
        Ok(EE_OK)
    })
}

/// Replaces the filter of axis `axis_index` (or of every axis:
/// `EE_CONTROL_ALL_AXES`) by `spec`, bumplessly, as `tune --filter` does to
/// a server: the new filter continues from the old one's state, and the
/// next frame flags the axes `EE_AXIS_RETUNED`. Designs and allocates: call
/// it between steps, from the thread that steps, not inside a hard
/// real-time cycle. A refused spec changes nothing.
///
/// # Safety
/// `processor` is a live processor used by no other thread; `spec` a NUL-terminated string.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_processor_retune(
    processor: *mut Processor,
    axis_index: u32,
    spec: *const c_char,
) -> c_int {
    guard(|| {
        // SAFETY: the caller's contract for `processor`.
        let p = unsafe { processor_mut(processor) }?;
        // SAFETY: the caller's contract for `spec`.
        let spec = unsafe { str_arg(spec, "spec") }?;
        p.retune(axis_index, spec)?;
        Ok(EE_OK)
    })
}

/// Re-initialises axis `axis_index` (or every axis: `EE_CONTROL_ALL_AXES`)
/// at its next count, speed 0, position continuous (`tune --reset`). No
/// allocation. (Every axis from the counts, position and all: set
/// `EE_SAMPLE_RESET` in the next frame's header.)
///
/// # Safety
/// `processor` is a live processor used by no other thread.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_processor_reset(processor: *mut Processor, axis_index: u32) -> c_int {
    guard(|| {
        // SAFETY: the caller's contract for `processor`.
        let p = unsafe { processor_mut(processor) }?;
        let n = p.frames.axes();
        if axis_index == CONTROL_ALL_AXES {
            (0..n).for_each(|a| p.frames.request_reset(a));
        } else if (axis_index as usize) < n {
            p.frames.request_reset(axis_index as usize);
        } else {
            return Err(Error::new(
                EE_ERR_INVALID_ARGUMENT,
                format!("axis index {axis_index}: the processor has {n} axes"),
            ));
        }
        Ok(EE_OK)
    })
}

/// Frames from now on come from another source: its first frame
/// re-initialises every axis whatever its sequence (what `serve` does when
/// it follows a new publisher). No allocation.
///
/// # Safety
/// `processor` is a live processor used by no other thread.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_processor_source_changed(processor: *mut Processor) -> c_int {
    guard(|| {
        // SAFETY: the caller's contract for `processor`.
        unsafe { processor_mut(processor) }?.frames.source_changed();
        Ok(EE_OK)
    })
}

/// The processor's counters so far in a `EE_LoopStats` (`frames`, `lost`,
/// `duplicates`, `rejected`, `restarts`, `count_jumps`, `invalid_inputs`,
/// `stale_events`; `published`: the frames written; `abi_version`,
/// `axis_count`; the latency fields are 0: there is no loop). No allocation.
///
/// # Safety
/// `processor` is a live processor not being stepped now; `out` valid for a write.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ee_processor_counters(
    processor: *const Processor,
    out: *mut LoopStats,
) -> c_int {
    guard(|| {
        // SAFETY: NULL or live by the caller's contract.
        let p = unsafe { processor.as_ref() }.ok_or_else(|| Error::null("processor"))?;
        if out.is_null() {
            return Err(Error::null("out"));
        }
        let mut stats = LoopStats {
            abi_version: ABI_VERSION,
            axis_count: p.frames.axes() as u32,
            ..LoopStats::default()
        };
        stats.set_counters(p.frames.counters());
        stats.published = p.output_sequence;
        // SAFETY: non-NULL, writable by the caller's contract.
        unsafe { put(out, stats) };
        Ok(EE_OK)
    })
}
