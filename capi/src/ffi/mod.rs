//! The C API: status codes, the per-thread error message, the panic guard
//! every exported call goes through, and the two halves — the in-process
//! processor ([`processor`]) and the shared-memory ports ([`shm`]).
//!
//! Every call returns an `int` status: [`EE_OK`] (0), a positive status
//! that is not an error ([`EE_TIMEOUT`], [`EE_NO_DATA`], [`EE_REJECTED`]),
//! or a negative error code; on an error, `ee_last_error_message()` says
//! what happened, on the calling thread, until its next failing call.
//! No panic crosses the boundary: a panic is caught and becomes
//! [`EE_ERR_PANIC`].

use std::cell::RefCell;
use std::ffi::{CStr, CString, c_char, c_int};
use std::panic::{AssertUnwindSafe, catch_unwind};

pub mod processor;
pub mod shm;

/// Done.
pub const EE_OK: c_int = 0;
/// A wait ended without a frame (`ee_estimates_wait`, `ee_stats_wait`).
pub const EE_TIMEOUT: c_int = 1;
/// Nothing new: no frame received (`*_take`), or a duplicate / late input
/// frame the processor ignored (`ee_processor_step`: nothing written).
pub const EE_NO_DATA: c_int = 2;
/// `ee_processor_step`: the input frame was refused (ABI version, axis
/// count, slice length); the held estimates were written, flagged
/// `EE_FRAME_REJECTED`, as `serve` publishes them.
pub const EE_REJECTED: c_int = 3;

/// A required pointer argument was NULL.
pub const EE_ERR_NULL: c_int = -1;
/// An output buffer is shorter than the frame (`capacity` < axes).
pub const EE_ERR_BUFFER: c_int = -2;
/// An argument is out of range or not UTF-8 (an axis index, a name, a count).
pub const EE_ERR_INVALID_ARGUMENT: c_int = -3;
/// A configuration, TOML text or filter spec was refused (the message says where and why).
pub const EE_ERR_CONFIG: c_int = -4;
/// iceoryx2 failed (open, loan, send, receive, wait), or the service exists with other types or QoS.
pub const EE_ERR_IPC: c_int = -5;
/// A frame of another ABI version, or of another axis count than expected.
pub const EE_ERR_ABI: c_int = -6;
/// No server runs on the instance (none within the time asked for, or no control service).
pub const EE_ERR_NO_SERVER: c_int = -7;
/// A wait was interrupted by SIGINT or SIGTERM.
pub const EE_ERR_INTERRUPTED: c_int = -8;
/// The server refused a control request (`EE_ControlResponse.message` says why).
pub const EE_ERR_REFUSED: c_int = -9;
/// A bug: a panic inside the library was caught at the boundary.
pub const EE_ERR_PANIC: c_int = -10;

thread_local! {
    /// The last error of this thread (allocates: error paths only).
    static LAST_ERROR: RefCell<Option<CString>> = const { RefCell::new(None) };
}

/// An error: its code and message.
#[derive(Debug)]
pub struct Error {
    /// One of the `EE_ERR_*` codes.
    pub code: c_int,
    /// What happened.
    pub message: String,
}

impl Error {
    /// An error with `code` and `message`.
    pub fn new(code: c_int, message: impl Into<String>) -> Self {
        Self {
            code,
            message: message.into(),
        }
    }

    /// A NULL `what`.
    pub fn null(what: &str) -> Self {
        Self::new(EE_ERR_NULL, format!("{what} is NULL"))
    }
}

impl From<ee::ipc::client::ClientError> for Error {
    fn from(e: ee::ipc::client::ClientError) -> Self {
        use ee::ipc::client::ClientError as C;
        let code = match &e {
            C::InvalidInstance(_) | C::WrongSliceLength { .. } => EE_ERR_INVALID_ARGUMENT,
            C::ServerNotRunning { .. } => EE_ERR_NO_SERVER,
            C::AbiVersionMismatch { .. } | C::AxisCountMismatch { .. } => EE_ERR_ABI,
            C::Interrupted => EE_ERR_INTERRUPTED,
            _ => EE_ERR_IPC,
        };
        Self::new(code, ee::log::chain(&e))
    }
}

/// What an exported call's body returns: a non-negative status or an error.
pub type Status = Result<c_int, Error>;

fn set_last_error(message: &str) {
    let text = CString::new(message.replace('\0', " ")).unwrap_or_default();
    let _ = LAST_ERROR.try_with(|m| *m.borrow_mut() = Some(text));
}

/// Runs `body` for an exported call: its status, or its error's code with
/// the message kept for [`ee_last_error_message`]; a panic becomes
/// [`EE_ERR_PANIC`] and never unwinds into C.
pub fn guard(body: impl FnOnce() -> Status) -> c_int {
    match catch_unwind(AssertUnwindSafe(body)) {
        Ok(Ok(status)) => status,
        Ok(Err(e)) => {
            set_last_error(&e.message);
            e.code
        }
        Err(panic) => {
            let what = panic
                .downcast_ref::<&str>()
                .map(|s| (*s).to_owned())
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown".to_owned());
            set_last_error(&format!("internal error (panic): {what}"));
            EE_ERR_PANIC
        }
    }
}

/// `ptr` as a `&str`; `what` names the argument in the error.
///
/// # Safety
/// `ptr` is NULL or points to a NUL-terminated string that outlives the call.
pub unsafe fn str_arg<'a>(ptr: *const c_char, what: &str) -> Result<&'a str, Error> {
    if ptr.is_null() {
        return Err(Error::null(what));
    }
    // SAFETY: non-NULL and NUL-terminated by the caller's contract.
    let text = unsafe { CStr::from_ptr(ptr) };
    text.to_str()
        .map_err(|_| Error::new(EE_ERR_INVALID_ARGUMENT, format!("{what} is not UTF-8")))
}

/// Writes `value` to `out` unless `out` is NULL.
///
/// # Safety
/// `out` is NULL or valid for a write of `T`.
pub unsafe fn put<T>(out: *mut T, value: T) {
    if !out.is_null() {
        // SAFETY: non-NULL and writable by the caller's contract.
        unsafe { out.write(value) };
    }
}

/// Boxes `value` and hands it to C through `out` (which must not be NULL).
///
/// # Safety
/// `out` is valid for a write of a pointer.
pub unsafe fn hand_out<T>(out: *mut *mut T, value: T) -> Status {
    // SAFETY: checked non-NULL by the callers before the value was built; the
    // caller's contract makes it writable.
    unsafe { out.write(Box::into_raw(Box::new(value))) };
    Ok(EE_OK)
}

/// Frees a handle made by [`hand_out`] (NULL is a no-op).
///
/// # Safety
/// `ptr` is NULL or came from [`hand_out`] with the same `T` and was not freed.
pub unsafe fn free_handle<T>(ptr: *mut T) {
    if !ptr.is_null() {
        // SAFETY: made by `Box::into_raw` in `hand_out`, freed once (contract).
        drop(unsafe { Box::from_raw(ptr) });
    }
}

/// The message of this thread's last failing call, or "" when none failed
/// yet. Valid until this thread's next failing call; never NULL.
#[unsafe(no_mangle)]
pub extern "C" fn ee_last_error_message() -> *const c_char {
    LAST_ERROR
        .try_with(|m| m.borrow().as_ref().map(|s| s.as_ptr()))
        .ok()
        .flatten()
        .unwrap_or(c"".as_ptr())
}

/// A static name of a status code (`"EE_OK"`, `"EE_ERR_BUFFER"`, …); never NULL.
#[unsafe(no_mangle)]
pub extern "C" fn ee_status_name(status: c_int) -> *const c_char {
    let name: &'static CStr = match status {
        EE_OK => c"EE_OK",
        EE_TIMEOUT => c"EE_TIMEOUT",
        EE_NO_DATA => c"EE_NO_DATA",
        EE_REJECTED => c"EE_REJECTED",
        EE_ERR_NULL => c"EE_ERR_NULL",
        EE_ERR_BUFFER => c"EE_ERR_BUFFER",
        EE_ERR_INVALID_ARGUMENT => c"EE_ERR_INVALID_ARGUMENT",
        EE_ERR_CONFIG => c"EE_ERR_CONFIG",
        EE_ERR_IPC => c"EE_ERR_IPC",
        EE_ERR_ABI => c"EE_ERR_ABI",
        EE_ERR_NO_SERVER => c"EE_ERR_NO_SERVER",
        EE_ERR_INTERRUPTED => c"EE_ERR_INTERRUPTED",
        EE_ERR_REFUSED => c"EE_ERR_REFUSED",
        EE_ERR_PANIC => c"EE_ERR_PANIC",
        _ => c"EE_UNKNOWN_STATUS",
    };
    name.as_ptr()
}

/// The library's version (the crate's, e.g. "0.1.0"); never NULL.
#[unsafe(no_mangle)]
pub extern "C" fn ee_version() -> *const c_char {
    const VERSION: &CStr =
        match CStr::from_bytes_with_nul(concat!(env!("CARGO_PKG_VERSION"), "\0").as_bytes()) {
            Ok(v) => v,
            Err(_) => c"unknown",
        };
    VERSION.as_ptr()
}

/// The wire ABI version this library speaks (`EE_ABI_VERSION`).
#[unsafe(no_mangle)]
pub extern "C" fn ee_abi_version() -> u32 {
    ee::ipc::abi::ABI_VERSION
}

/// CLOCK_MONOTONIC now, ns: the clock of every `*_time_ns` field.
#[unsafe(no_mangle)]
pub extern "C" fn ee_monotonic_ns() -> u64 {
    ee::clock::monotonic_ns()
}
