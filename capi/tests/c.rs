//! The tests' side of the C ABI: each exported call made as a C caller makes
//! it (raw pointers to its own buffers, NULL where the header allows), in
//! small owners that free their handle on drop. Every `unsafe` of the tests
//! is here.

use std::ffi::{CStr, CString, c_int};
use std::ptr;

use ee::ipc::abi::{AxisEstimate, AxisSample, EstimateHeader, LoopStats, SampleHeader};

use crate::ffi;
use crate::ffi::processor::Processor as RawProcessor;
use crate::ffi::shm::{
    Control as RawControl, Estimates as RawEstimates, Source as RawSource, Stats as RawStats,
};

/// This thread's `ee_last_error_message()`.
pub fn last_error() -> String {
    // SAFETY: the library returns a NUL-terminated string that stays valid
    // until this thread's next failing call (none happens while it is copied).
    unsafe { CStr::from_ptr(ffi::ee_last_error_message()) }
        .to_string_lossy()
        .into_owned()
}

/// `ee_status_name(status)`.
pub fn status_name(status: c_int) -> String {
    // SAFETY: a static NUL-terminated string.
    unsafe { CStr::from_ptr(ffi::ee_status_name(status)) }
        .to_string_lossy()
        .into_owned()
}

/// A failed call: its status and this thread's message.
#[derive(Debug, Clone, PartialEq)]
pub struct Failure {
    pub status: c_int,
    pub message: String,
}

fn failure(status: c_int) -> Failure {
    Failure {
        status,
        message: last_error(),
    }
}

fn cstring(s: &str) -> CString {
    CString::new(s).expect("no NUL in a test string")
}

/// An `EE_Processor *`, freed on drop.
#[derive(Debug)]
pub struct Processor(pub *mut RawProcessor);

impl Processor {
    /// `ee_processor_create_uniform(axes, period_us, filter, &p)`.
    pub fn uniform(axes: u32, period_us: f64, filter: Option<&str>) -> Result<Self, Failure> {
        let filter = filter.map(cstring);
        let mut p = ptr::null_mut();
        // SAFETY: `filter` is NULL or a live C string, `p` a live out pointer.
        let s = unsafe {
            ffi::processor::ee_processor_create_uniform(
                axes,
                period_us,
                filter.as_ref().map_or(ptr::null(), |f| f.as_ptr()),
                &mut p,
            )
        };
        if s == ffi::EE_OK {
            Ok(Self(p))
        } else {
            Err(failure(s))
        }
    }

    /// `ee_processor_create_toml(toml, file_name, &p)`.
    pub fn toml(toml: &str, file_name: Option<&str>) -> Result<Self, Failure> {
        let (toml, name) = (cstring(toml), file_name.map(cstring));
        let mut p = ptr::null_mut();
        // SAFETY: live C strings (or NULL) and a live out pointer.
        let s = unsafe {
            ffi::processor::ee_processor_create_toml(
                toml.as_ptr(),
                name.as_ref().map_or(ptr::null(), |n| n.as_ptr()),
                &mut p,
            )
        };
        if s == ffi::EE_OK {
            Ok(Self(p))
        } else {
            Err(failure(s))
        }
    }

    /// `ee_processor_create_file(path, &p)`.
    pub fn file(path: &str) -> Result<Self, Failure> {
        let path = cstring(path);
        let mut p = ptr::null_mut();
        // SAFETY: a live C string and a live out pointer.
        let s = unsafe { ffi::processor::ee_processor_create_file(path.as_ptr(), &mut p) };
        if s == ffi::EE_OK {
            Ok(Self(p))
        } else {
            Err(failure(s))
        }
    }

    pub fn axes(&self) -> u32 {
        // SAFETY: a live processor.
        unsafe { ffi::processor::ee_processor_axes(self.0) }
    }

    /// `ee_processor_step` with `out.len()` as the capacity: the status and the header.
    pub fn step(
        &mut self,
        header: &SampleHeader,
        samples: &[AxisSample],
        out: &mut [AxisEstimate],
    ) -> (c_int, EstimateHeader) {
        let mut h = EstimateHeader::default();
        // SAFETY: a live processor used by this thread only; every pointer
        // is a live buffer of the length passed with it.
        let s = unsafe {
            ffi::processor::ee_processor_step(
                self.0,
                header,
                samples.as_ptr(),
                samples.len(),
                &mut h,
                out.as_mut_ptr(),
                out.len(),
            )
        };
        (s, h)
    }

    /// `ee_processor_hold_stale`.
    pub fn hold_stale(&mut self, now_ns: u64, out: &mut [AxisEstimate]) -> (c_int, EstimateHeader) {
        let mut h = EstimateHeader::default();
        // SAFETY: as in `step`.
        let s = unsafe {
            ffi::processor::ee_processor_hold_stale(
                self.0,
                now_ns,
                &mut h,
                out.as_mut_ptr(),
                out.len(),
            )
        };
        (s, h)
    }

    /// `ee_processor_retune`.
    pub fn retune(&mut self, axis: u32, spec: &str) -> Result<(), Failure> {
        let spec = cstring(spec);
        // SAFETY: a live processor and C string.
        let s = unsafe { ffi::processor::ee_processor_retune(self.0, axis, spec.as_ptr()) };
        if s == ffi::EE_OK {
            Ok(())
        } else {
            Err(failure(s))
        }
    }

    /// `ee_processor_reset`.
    pub fn reset(&mut self, axis: u32) -> c_int {
        // SAFETY: a live processor.
        unsafe { ffi::processor::ee_processor_reset(self.0, axis) }
    }

    /// `ee_processor_source_changed`.
    pub fn source_changed(&mut self) -> c_int {
        // SAFETY: a live processor.
        unsafe { ffi::processor::ee_processor_source_changed(self.0) }
    }

    /// `ee_processor_counters`.
    pub fn counters(&self) -> LoopStats {
        let mut out = LoopStats::default();
        // SAFETY: a live processor and a live out buffer.
        let s = unsafe { ffi::processor::ee_processor_counters(self.0, &mut out) };
        assert_eq!(s, ffi::EE_OK, "{}", last_error());
        out
    }
}

impl Drop for Processor {
    fn drop(&mut self) {
        // SAFETY: made by a create call, freed once.
        unsafe { ffi::processor::ee_processor_free(self.0) }
    }
}

/// An `EE_Source *`, freed on drop.
#[derive(Debug)]
pub struct Source(pub *mut RawSource);

impl Source {
    pub fn open(instance: &str, axes: u32) -> Result<Self, Failure> {
        let instance = cstring(instance);
        let mut p = ptr::null_mut();
        // SAFETY: a live C string and out pointer.
        let s = unsafe { ffi::shm::ee_source_open(instance.as_ptr(), axes, &mut p) };
        if s == ffi::EE_OK {
            Ok(Self(p))
        } else {
            Err(failure(s))
        }
    }

    /// `ee_source_publish`: the status and the frame's sequence.
    pub fn publish(&mut self, time_ns: u64, samples: &[AxisSample]) -> (c_int, u64) {
        let mut seq = u64::MAX;
        // SAFETY: a live source of this thread; `samples` live for its length.
        let s = unsafe {
            ffi::shm::ee_source_publish(self.0, time_ns, samples.as_ptr(), samples.len(), &mut seq)
        };
        (s, seq)
    }

    pub fn reset(&mut self) -> c_int {
        // SAFETY: a live source of this thread.
        unsafe { ffi::shm::ee_source_reset(self.0) }
    }

    pub fn set_next_sequence(&mut self, sequence: u64) -> c_int {
        // SAFETY: a live source of this thread.
        unsafe { ffi::shm::ee_source_set_next_sequence(self.0, sequence) }
    }

    pub fn server_connected(&self) -> bool {
        // SAFETY: a live source of this thread.
        unsafe { ffi::shm::ee_source_server_connected(self.0) == 1 }
    }
}

impl Drop for Source {
    fn drop(&mut self) {
        // SAFETY: made by ee_source_open, freed once, on the opening thread.
        unsafe { ffi::shm::ee_source_free(self.0) }
    }
}

/// An `EE_Estimates *`, freed on drop.
#[derive(Debug)]
pub struct Estimates(pub *mut RawEstimates);

impl Estimates {
    pub fn open(instance: &str, expect_axes: u32) -> Result<Self, Failure> {
        let instance = cstring(instance);
        let mut p = ptr::null_mut();
        // SAFETY: a live C string and out pointer.
        let s = unsafe { ffi::shm::ee_estimates_open(instance.as_ptr(), expect_axes, &mut p) };
        if s == ffi::EE_OK {
            Ok(Self(p))
        } else {
            Err(failure(s))
        }
    }

    pub fn wait_for_server(&mut self, timeout_ns: u64) -> c_int {
        // SAFETY: a live subscriber of this thread.
        unsafe { ffi::shm::ee_estimates_wait_for_server(self.0, timeout_ns) }
    }

    /// `ee_estimates_wait` (or `_take` with `timeout_ns` None): status, header, count.
    pub fn receive(
        &mut self,
        timeout_ns: Option<u64>,
        out: &mut [AxisEstimate],
    ) -> (c_int, EstimateHeader, usize) {
        let mut h = EstimateHeader::default();
        let mut n = usize::MAX;
        // SAFETY: a live subscriber of this thread; `out` live for its length.
        let s = unsafe {
            match timeout_ns {
                Some(t) => ffi::shm::ee_estimates_wait(
                    self.0,
                    t,
                    &mut h,
                    out.as_mut_ptr(),
                    out.len(),
                    &mut n,
                ),
                None => {
                    ffi::shm::ee_estimates_take(self.0, &mut h, out.as_mut_ptr(), out.len(), &mut n)
                }
            }
        };
        (s, h, n)
    }
}

impl Drop for Estimates {
    fn drop(&mut self) {
        // SAFETY: made by ee_estimates_open, freed once, on the opening thread.
        unsafe { ffi::shm::ee_estimates_free(self.0) }
    }
}

/// An `EE_Stats *`, freed on drop.
#[derive(Debug)]
pub struct Stats(pub *mut RawStats);

impl Stats {
    pub fn open(instance: &str) -> Result<Self, Failure> {
        let instance = cstring(instance);
        let mut p = ptr::null_mut();
        // SAFETY: a live C string and out pointer.
        let s = unsafe { ffi::shm::ee_stats_open(instance.as_ptr(), &mut p) };
        if s == ffi::EE_OK {
            Ok(Self(p))
        } else {
            Err(failure(s))
        }
    }

    pub fn wait(&mut self, timeout_ns: u64) -> (c_int, LoopStats) {
        let mut out = LoopStats::default();
        // SAFETY: a live subscriber of this thread and a live out buffer.
        let s = unsafe { ffi::shm::ee_stats_wait(self.0, timeout_ns, &mut out) };
        (s, out)
    }
}

impl Drop for Stats {
    fn drop(&mut self) {
        // SAFETY: made by ee_stats_open, freed once, on the opening thread.
        unsafe { ffi::shm::ee_stats_free(self.0) }
    }
}

/// An `EE_Control *`, freed on drop.
#[derive(Debug)]
pub struct Control(pub *mut RawControl);

impl Control {
    pub fn open(instance: &str) -> Result<Self, Failure> {
        let instance = cstring(instance);
        let mut p = ptr::null_mut();
        // SAFETY: a live C string and out pointer.
        let s = unsafe { ffi::shm::ee_control_open(instance.as_ptr(), &mut p) };
        if s == ffi::EE_OK {
            Ok(Self(p))
        } else {
            Err(failure(s))
        }
    }

    pub fn set_filter(&mut self, axis: u32, spec: &str, timeout_ns: u64) -> Result<(), Failure> {
        let spec = cstring(spec);
        // SAFETY: a live client of this thread, a live C string; response NULL (allowed).
        let s = unsafe {
            ffi::shm::ee_control_set_filter(
                self.0,
                axis,
                spec.as_ptr(),
                timeout_ns,
                ptr::null_mut(),
            )
        };
        if s == ffi::EE_OK {
            Ok(())
        } else {
            Err(failure(s))
        }
    }
}

impl Drop for Control {
    fn drop(&mut self) {
        // SAFETY: made by ee_control_open, freed once, on the opening thread.
        unsafe { ffi::shm::ee_control_free(self.0) }
    }
}

/// The bits of an estimate (bit-identity, NaN included).
pub fn bits(e: &AxisEstimate) -> (u64, u32, u32, u32) {
    (
        e.position.to_bits(),
        e.velocity.to_bits(),
        e.acceleration.to_bits(),
        e.status,
    )
}
