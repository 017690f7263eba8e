//! Making a thread real-time: pinning, SCHED_FIFO, mlockall, timer slack,
//! `/dev/cpu_dma_latency`, pre-faulting. Each step reports what it got; a
//! refused step is one clear warning line and the server carries on.
//!
//! Each step that is one system call returns its [`io::Error`]; pinning,
//! which core_affinity answers with a bool, returns a [`PinError`].

use std::fs::File;
use std::io::{self, Write};

/// Why the calling thread could not be pinned to a CPU.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum PinError {
    /// The CPU does not exist or is not in this process's affinity mask.
    Unavailable {
        /// The CPU asked for.
        cpu: usize,
    },
    /// The CPU is available but the kernel refused the affinity change.
    Refused {
        /// The CPU asked for.
        cpu: usize,
    },
}

impl core::fmt::Display for PinError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Self::Unavailable { cpu } => {
                write!(f, "CPU {cpu} is not available to this process")
            }
            Self::Refused { cpu } => write!(f, "could not pin to CPU {cpu}"),
        }
    }
}

impl std::error::Error for PinError {}

/// What the real-time set-up obtained.
#[derive(Debug, Default)]
pub struct RtSetup {
    /// CPU the thread is pinned to, if pinning worked.
    pub cpu: Option<usize>,
    /// SCHED_FIFO priority, if granted.
    pub fifo_priority: Option<i32>,
    /// Whether mlockall(MCL_CURRENT | MCL_FUTURE) succeeded.
    pub mlocked: bool,
    /// Whether the timer slack is 1 ns.
    pub timer_slack_1ns: bool,
    /// Held open while running: `/dev/cpu_dma_latency` with 0 written.
    pub dma_latency: Option<File>,
    /// One line per refused step.
    pub warnings: Vec<String>,
}

impl RtSetup {
    /// The scheduling policy as text (`SCHED_FIFO 80` or `SCHED_OTHER`).
    pub fn policy(&self) -> String {
        match self.fifo_priority {
            Some(p) => format!("SCHED_FIFO {p}"),
            None => "SCHED_OTHER".to_owned(),
        }
    }
}

/// The last core of the machine (the default real-time CPU).
pub fn last_cpu() -> Option<usize> {
    core_affinity::get_core_ids().and_then(|ids| ids.iter().map(|c| c.id).max())
}

/// Number of CPUs this process may use.
pub fn cpu_count() -> usize {
    core_affinity::get_core_ids().map_or(1, |ids| ids.len().max(1))
}

/// Pin the calling thread to `cpu`.
pub fn pin(cpu: usize) -> Result<(), PinError> {
    let ids = core_affinity::get_core_ids().unwrap_or_default();
    let Some(id) = ids.into_iter().find(|c| c.id == cpu) else {
        return Err(PinError::Unavailable { cpu });
    };
    if core_affinity::set_for_current(id) {
        Ok(())
    } else {
        Err(PinError::Refused { cpu })
    }
}

/// Switch the calling thread to SCHED_FIFO at `priority` (1..=99).
pub fn set_fifo(priority: i32) -> io::Result<()> {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: pid 0 is the calling thread; `param` is a valid sched_param.
    let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
    if rc == 0 {
        Ok(())
    } else {
        Err(io::Error::last_os_error())
    }
}

/// Whether the calling thread runs SCHED_FIFO (what [`set_fifo`] obtained).
pub fn is_fifo() -> bool {
    // SAFETY: sched_getscheduler(0) reads the calling thread's policy; no pointer.
    unsafe { libc::sched_getscheduler(0) == libc::SCHED_FIFO }
}

/// Lock all current and future pages in memory.
pub fn lock_memory() -> io::Result<()> {
    // SAFETY: mlockall has no memory-safety preconditions.
    let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
    if rc == 0 {
        Ok(())
    } else {
        Err(io::Error::last_os_error())
    }
}

/// Set the calling thread's timer slack to 1 ns (the default 50 µs delays every wake-up).
pub fn timer_slack_1ns() -> io::Result<()> {
    // SAFETY: PR_SET_TIMERSLACK takes an unsigned long by value; no pointers.
    let rc = unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong, 0, 0, 0) };
    if rc == 0 {
        Ok(())
    } else {
        Err(io::Error::last_os_error())
    }
}

/// Hold `/dev/cpu_dma_latency` at 0 µs while the returned file is open.
pub fn hold_cpu_dma_latency() -> io::Result<File> {
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .open("/dev/cpu_dma_latency")?;
    f.write_all(&0i32.to_ne_bytes())?;
    Ok(f)
}

/// Touch `bytes` of stack so that the real-time path never faults a stack page in.
#[inline(never)]
pub fn prefault_stack(bytes: usize) {
    const CHUNK: usize = 16 * 1024;
    fn touch(left: usize) {
        let mut buf = [0u8; CHUNK];
        std::hint::black_box(&mut buf);
        if left > CHUNK {
            touch(left - CHUNK);
        }
    }
    touch(bytes);
}

/// Whether the kernel throttles real-time tasks (runtime < period), and the numbers.
pub fn rt_throttling() -> Option<(i64, i64)> {
    let read = |p: &str| -> Option<i64> { std::fs::read_to_string(p).ok()?.trim().parse().ok() };
    let runtime = read("/proc/sys/kernel/sched_rt_runtime_us")?;
    let period = read("/proc/sys/kernel/sched_rt_period_us")?;
    (runtime >= 0 && runtime < period).then_some((runtime, period))
}

/// Apply the whole real-time set-up to the calling thread. `priority` 0 keeps SCHED_OTHER.
pub fn make_realtime(cpu: Option<usize>, priority: i32) -> RtSetup {
    let mut s = RtSetup::default();
    if let Some(cpu) = cpu {
        match pin(cpu) {
            Ok(()) => s.cpu = Some(cpu),
            Err(e) => s.warnings.push(format!("warning: not pinned: {e}")),
        }
    }
    if priority > 0 {
        match set_fifo(priority) {
            Ok(()) => s.fifo_priority = Some(priority),
            Err(e) => s.warnings.push(format!(
                "warning: SCHED_FIFO {priority} refused ({e}); running SCHED_OTHER"
            )),
        }
    }
    match lock_memory() {
        Ok(()) => s.mlocked = true,
        Err(e) => s.warnings.push(format!(
            "warning: mlockall refused ({e}); pages may fault on the RT path"
        )),
    }
    match timer_slack_1ns() {
        Ok(()) => s.timer_slack_1ns = true,
        Err(e) => s
            .warnings
            .push(format!("warning: timer slack not set ({e})")),
    }
    match hold_cpu_dma_latency() {
        Ok(f) => s.dma_latency = Some(f),
        Err(e) => s.warnings.push(format!(
            "warning: /dev/cpu_dma_latency not held at 0 ({e}); idle CPUs wake slower"
        )),
    }
    prefault_stack(256 * 1024);
    s
}

/// Whether `cpu` exists and is in this process's affinity mask (without pinning).
pub fn pin_check(cpu: usize) -> Result<(), PinError> {
    let ids = core_affinity::get_core_ids().unwrap_or_default();
    if ids.iter().any(|c| c.id == cpu) {
        Ok(())
    } else {
        Err(PinError::Unavailable { cpu })
    }
}

/// A CPU other than `rt_cpu` for helper threads (None on a single-CPU machine).
pub fn other_cpu(rt_cpu: Option<usize>) -> Option<usize> {
    let ids = core_affinity::get_core_ids()?;
    ids.iter().map(|c| c.id).find(|&c| Some(c) != rt_cpu)
}
