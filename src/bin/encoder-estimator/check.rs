//! `check`: can this machine meet the budget? One line per item — ✓ (fine),
//! ⚠ (works, but costs latency) or ✗ (`serve` cannot do what it needs) — with
//! what to change, then a 2-second timer wake-up measurement on the CPU
//! `serve` would use (the cyclictest method, in process).
//!
//! It never changes the system: everything is read from `/proc`, `/sys`,
//! `getrlimit` and `statvfs`; the measurement runs in a thread of its own
//! (SCHED_FIFO, pinned, 1 ns timer slack — attributes of that thread only,
//! gone when it exits) and does not hold `/dev/cpu_dma_latency`.

use crate::cli::CheckArgs;
use anyhow::{Result, bail};
use encoder_estimator::rt::{clock, sched};
use hdrhistogram::Histogram;
use serde::Serialize;
use std::path::Path;

/// How an item stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
enum Status {
    /// Nothing to change.
    Ok,
    /// `serve` runs, but this costs latency or margin.
    Warn,
    /// `serve` cannot do what it needs (its start-up prints a warning and carries on degraded).
    Fail,
}

impl Status {
    /// `Ok` when `ok`, else `Warn` when `warn`, else `Fail`.
    fn of(ok: bool, warn: bool) -> Self {
        match (ok, warn) {
            (true, _) => Self::Ok,
            (false, true) => Self::Warn,
            (false, false) => Self::Fail,
        }
    }

    fn symbol(self) -> &'static str {
        match self {
            Self::Ok => "✓",
            Self::Warn => "⚠",
            Self::Fail => "✗",
        }
    }
}

/// One checked item: a value always, advice when it is not ✓.
#[derive(Debug, Clone, Serialize)]
struct Item {
    name: &'static str,
    status: Status,
    value: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    advice: Option<String>,
    /// Numbers behind `value`, where there are any.
    #[serde(skip_serializing_if = "serde_json::Value::is_null")]
    data: serde_json::Value,
}

impl Item {
    fn new(name: &'static str, status: Status, value: impl Into<String>) -> Self {
        Self {
            name,
            status,
            value: value.into(),
            advice: None,
            data: serde_json::Value::Null,
        }
    }

    fn advise(mut self, advice: impl Into<String>) -> Self {
        if self.status != Status::Ok {
            self.advice = Some(advice.into());
        }
        self
    }

    fn data(mut self, data: serde_json::Value) -> Self {
        self.data = data;
        self
    }
}

/// Runs `check`.
pub(crate) fn run(args: &CheckArgs) -> Result<()> {
    if !(args.period_us.is_finite() && args.period_us >= 10.0) {
        bail!("--period-us {}: must be a number ≥ 10", args.period_us);
    }
    if !(args.duration.is_finite() && args.duration > 0.0 && args.duration <= 3600.0) {
        bail!(
            "--duration {}: must be a number of seconds in (0, 3600]",
            args.duration
        );
    }
    if args.duration * 1e6 < args.period_us {
        bail!(
            "--duration {}: shorter than one period (--period-us {}): no wake-up would be measured",
            args.duration,
            args.period_us
        );
    }
    crate::cli::check_priority(args.priority)?;
    let cpu = match args.cpu {
        Some(c) => {
            if sched::pin_check(c).is_err() {
                bail!(
                    "--cpu {c}: no such CPU available to this process (have {})",
                    sched::cpu_count()
                );
            }
            Some(c)
        }
        None => sched::last_cpu(),
    };
    encoder_estimator::ipc::client::quiet_iceoryx2_logs();
    let caps = effective_caps();
    let items = vec![
        sched_fifo(caps),
        mlock(caps),
        rt_throttling(),
        isolated(cpu),
        governor(cpu),
        c_states(cpu),
        preempt_rt(),
        dev_shm(),
        iceoryx2_root(),
        timer(cpu, args),
    ];
    let fails = items.iter().filter(|i| i.status == Status::Fail).count();
    let warns = items.iter().filter(|i| i.status == Status::Warn).count();
    if args.json {
        let out = serde_json::json!({
            "ok": fails == 0,
            "fails": fails,
            "warnings": warns,
            "cpu": cpu,
            "items": items,
        });
        println!("{}", serde_json::to_string(&out)?);
    } else {
        for i in &items {
            println!("{} {:<14} {}", i.status.symbol(), i.name, i.value);
            if let Some(a) = &i.advice {
                println!("  {:<14} → {a}", "");
            }
        }
        println!(
            "{} ✗, {} ⚠ of {} items (✗: change it before relying on the budget; ⚠: serve runs, at a cost in latency)",
            fails,
            warns,
            items.len()
        );
    }
    Ok(())
}

/// The effective capability bits of this process (`CapEff` of /proc/self/status).
fn effective_caps() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("CapEff:"))?;
    u64::from_str_radix(line["CapEff:".len()..].trim(), 16).ok()
}

const CAP_IPC_LOCK: u32 = 14;
const CAP_SYS_NICE: u32 = 23;

fn has_cap(caps: Option<u64>, cap: u32) -> bool {
    caps.is_some_and(|c| c & (1 << cap) != 0)
}

/// (soft, hard) of a resource limit; `None` for RLIM_INFINITY.
fn rlimit(resource: libc::__rlimit_resource_t) -> (Option<u64>, Option<u64>) {
    let mut r = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: `r` is a valid, writable rlimit; getrlimit only reads the resource number.
    unsafe { libc::getrlimit(resource, &mut r) };
    let f = |v: libc::rlim_t| (v != libc::RLIM_INFINITY).then_some(v);
    (f(r.rlim_cur), f(r.rlim_max))
}

fn show_limit(v: Option<u64>) -> String {
    v.map_or("unlimited".into(), |v| v.to_string())
}

fn sched_fifo(caps: Option<u64>) -> Item {
    let (soft, hard) = rlimit(libc::RLIMIT_RTPRIO);
    let cap = has_cap(caps, CAP_SYS_NICE);
    let allowed = cap || soft.is_none_or(|s| s >= 80);
    let value = format!(
        "RLIMIT_RTPRIO {} (hard {}), CAP_SYS_NICE {}",
        show_limit(soft),
        show_limit(hard),
        if cap { "yes" } else { "no" }
    );
    let status = Status::of(allowed, soft.is_some_and(|s| s > 0));
    Item::new("sched_fifo", status, value)
        .advise("SCHED_FIFO 80 needs CAP_SYS_NICE or `ulimit -r 99` (limits.conf `rtprio`, systemd LimitRTPRIO=99)")
        .data(serde_json::json!({"rtprio_soft": soft, "rtprio_hard": hard, "cap_sys_nice": cap}))
}

fn mlock(caps: Option<u64>) -> Item {
    let (soft, hard) = rlimit(libc::RLIMIT_MEMLOCK);
    let cap = has_cap(caps, CAP_IPC_LOCK);
    let ok = cap || soft.is_none();
    let value = format!(
        "RLIMIT_MEMLOCK {} (hard {}), CAP_IPC_LOCK {}",
        soft.map_or("unlimited".into(), |v| format!("{} KiB", v / 1024)),
        hard.map_or("unlimited".into(), |v| format!("{} KiB", v / 1024)),
        if cap { "yes" } else { "no" }
    );
    Item::new("mlockall", if ok { Status::Ok } else { Status::Fail }, value)
        .advise("mlockall(MCL_CURRENT|MCL_FUTURE) locks the whole process: `ulimit -l unlimited` (limits.conf `memlock`, systemd LimitMEMLOCK=infinity) or CAP_IPC_LOCK")
        .data(serde_json::json!({"memlock_soft": soft, "memlock_hard": hard, "cap_ipc_lock": cap}))
}

fn read_trim(path: impl AsRef<Path>) -> Option<String> {
    std::fs::read_to_string(path)
        .ok()
        .map(|s| s.trim().to_owned())
}

fn rt_throttling() -> Item {
    let runtime: Option<i64> =
        read_trim("/proc/sys/kernel/sched_rt_runtime_us").and_then(|s| s.parse().ok());
    let period: Option<i64> =
        read_trim("/proc/sys/kernel/sched_rt_period_us").and_then(|s| s.parse().ok());
    let data = serde_json::json!({"sched_rt_runtime_us": runtime, "sched_rt_period_us": period});
    match (runtime, period) {
        (Some(r), Some(p)) if r >= 0 && r < p => Item::new(
            "rt_throttling",
            Status::Ok,
            format!(
                "{r}/{p} µs: real-time tasks get at most {:.0} % of a CPU; fine for --wait hybrid/event (they sleep), a SCHED_FIFO spin stalls ~{} ms each second",
                100.0 * r as f64 / p as f64,
                (p - r) / 1000
            ),
        )
        .data(data),
        (Some(r), Some(p)) => Item::new("rt_throttling", Status::Ok, format!("off ({r}/{p} µs)"))
            .data(data),
        _ => Item::new(
            "rt_throttling",
            Status::Warn,
            "unknown (/proc/sys/kernel/sched_rt_runtime_us not readable)",
        )
        .advise("check the kernel's RT group scheduling settings")
        .data(data),
    }
}

/// Parses a kernel CPU list (`1-3,5`).
fn cpu_list(text: &str) -> Vec<usize> {
    let mut out = Vec::new();
    for part in text.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        match part.split_once('-') {
            Some((a, b)) => {
                if let (Ok(a), Ok(b)) = (a.parse::<usize>(), b.parse::<usize>()) {
                    out.extend(a..=b);
                }
            }
            None => out.extend(part.parse::<usize>().ok()),
        }
    }
    out
}

fn isolated(cpu: Option<usize>) -> Item {
    let isolated = read_trim("/sys/devices/system/cpu/isolated").unwrap_or_default();
    let nohz = read_trim("/sys/devices/system/cpu/nohz_full")
        .filter(|s| s != "(null)")
        .unwrap_or_default();
    let iso = cpu_list(&isolated);
    let nz = cpu_list(&nohz);
    let both = cpu.is_some_and(|c| iso.contains(&c) && nz.contains(&c));
    let show = |s: &str| {
        if s.is_empty() {
            "none".to_owned()
        } else {
            s.to_owned()
        }
    };
    let value = format!(
        "isolated {}, nohz_full {}; serve's CPU {}",
        show(&isolated),
        show(&nohz),
        cpu.map_or("-".into(), |c| c.to_string())
    );
    // Only isolated and tick-free together keep the CPU to serve alone.
    let status = if both { Status::Ok } else { Status::Warn };
    let c = cpu.unwrap_or(1);
    Item::new("isolated_cpus", status, value)
        .advise(format!(
            "boot with `isolcpus={c} nohz_full={c} rcu_nocbs={c}` and run serve --cpu {c}: other tasks and the tick then stay off it"
        ))
        .data(serde_json::json!({"isolated": iso, "nohz_full": nz, "cpu": cpu}))
}

fn governor(cpu: Option<usize>) -> Item {
    let c = cpu.unwrap_or(0);
    let path = format!("/sys/devices/system/cpu/cpu{c}/cpufreq/scaling_governor");
    match read_trim(&path) {
        None => Item::new(
            "cpu_governor",
            Status::Ok,
            format!("no cpufreq on CPU {c} (the hypervisor or firmware sets the frequency)"),
        )
        .data(serde_json::json!({"governor": null})),
        Some(g) => {
            let ok = g == "performance";
            Item::new(
                "cpu_governor",
                if ok { Status::Ok } else { Status::Warn },
                format!("CPU {c}: {g}"),
            )
            .advise(format!(
                "`cpupower -c {c} frequency-set -g performance` (or write `performance` to {path}): a ramping clock lengthens the first frames after idle"
            ))
            .data(serde_json::json!({"governor": g}))
        }
    }
}

fn c_states(cpu: Option<usize>) -> Item {
    let c = cpu.unwrap_or(0);
    let driver = read_trim("/sys/devices/system/cpu/cpuidle/current_driver")
        .unwrap_or_else(|| "none".into());
    let mut states = Vec::new();
    for s in 0..16 {
        let dir = format!("/sys/devices/system/cpu/cpu{c}/cpuidle/state{s}");
        let Some(name) = read_trim(format!("{dir}/name")) else {
            break;
        };
        let latency: Option<u64> = read_trim(format!("{dir}/latency")).and_then(|v| v.parse().ok());
        let disabled = read_trim(format!("{dir}/disable")).is_some_and(|v| v == "1");
        states.push(
            serde_json::json!({"name": name, "exit_latency_us": latency, "disabled": disabled}),
        );
    }
    let deepest = states
        .iter()
        .filter(|s| s["disabled"] == false)
        .filter_map(|s| s["exit_latency_us"].as_u64())
        .max()
        .unwrap_or(0);
    let c_path = std::ffi::CString::new("/dev/cpu_dma_latency").expect("no NUL");
    // SAFETY: `access` only reads the NUL-terminated path; it opens nothing.
    let writable = unsafe { libc::access(c_path.as_ptr(), libc::W_OK) } == 0;
    let value = format!(
        "/dev/cpu_dma_latency {}; idle driver {driver}, {} state(s) on CPU {c}, deepest exit latency {deepest} µs",
        if writable {
            "writable (serve holds it at 0 while running)"
        } else {
            "not writable"
        },
        states.len()
    );
    let status = Status::of(writable, deepest <= 10);
    Item::new("c_states", status, value)
        .advise("serve needs write access to /dev/cpu_dma_latency (root, or a udev rule) to keep idle CPUs out of deep C-states; else boot with `processor.max_cstate=1 intel_idle.max_cstate=0`")
        .data(serde_json::json!({"dma_latency_writable": writable, "driver": driver, "states": states}))
}

fn preempt_rt() -> Item {
    let release = read_trim("/proc/sys/kernel/osrelease").unwrap_or_default();
    let version = read_trim("/proc/sys/kernel/version").unwrap_or_default();
    let realtime = read_trim("/sys/kernel/realtime").is_some_and(|v| v == "1")
        || version.contains("PREEMPT_RT");
    Item::new(
        "preempt_rt",
        if realtime { Status::Ok } else { Status::Warn },
        format!(
            "{} ({release} {version})",
            if realtime { "PREEMPT_RT" } else { "not PREEMPT_RT" }
        ),
    )
    .advise("a PREEMPT_RT kernel (Debian: linux-image-rt-amd64) bounds the kernel's own latency; without it expect rare ms stalls")
    .data(serde_json::json!({"realtime": realtime, "release": release, "version": version}))
}

fn dev_shm() -> Item {
    let path = std::ffi::CString::new("/dev/shm").expect("no NUL");
    // SAFETY: zeroed statvfs is a valid out-parameter.
    let mut st: libc::statvfs = unsafe { core::mem::zeroed() };
    // SAFETY: `path` is NUL-terminated, `st` valid and writable.
    let rc = unsafe { libc::statvfs(path.as_ptr(), &mut st) };
    if rc != 0 {
        return Item::new("dev_shm", Status::Fail, "/dev/shm: not mounted")
            .advise("mount a tmpfs on /dev/shm: iceoryx2 keeps its shared memory there");
    }
    let free = st.f_bavail as u64 * st.f_frsize as u64;
    let total = st.f_blocks as u64 * st.f_frsize as u64;
    const NEED: u64 = 64 << 20;
    Item::new(
        "dev_shm",
        if free >= NEED { Status::Ok } else { Status::Fail },
        format!(
            "{} MiB free of {} MiB",
            free >> 20,
            total >> 20
        ),
    )
    .advise("free or enlarge /dev/shm (`mount -o remount,size=256M /dev/shm`): a server with its clients needs a few MiB, 64 MiB leaves room")
    .data(serde_json::json!({"free_bytes": free, "total_bytes": total}))
}

fn iceoryx2_root() -> Item {
    use std::os::unix::fs::MetadataExt;
    let root = iceoryx2::config::Config::global_config()
        .global
        .root_path()
        .to_string();
    // SAFETY: geteuid has no preconditions.
    let me = unsafe { libc::geteuid() };
    let path = root.trim_end_matches('/');
    match std::fs::metadata(path) {
        Err(_) => Item::new(
            "iceoryx2_root",
            Status::Ok,
            format!("{path}: absent (the first iceoryx2 process creates it)"),
        )
        .data(serde_json::json!({"path": path, "exists": false})),
        Ok(m) => {
            let owner = m.uid();
            let ok = owner == me || me == 0;
            Item::new(
                "iceoryx2_root",
                if ok { Status::Ok } else { Status::Fail },
                format!(
                    "{path}: owner uid {owner}, mode {:o} (you: uid {me})",
                    m.mode() & 0o7777
                ),
            )
            .advise(format!(
                "run serve and its clients as uid {owner}, or remove {path} when no iceoryx2 process runs"
            ))
            .data(serde_json::json!({"path": path, "exists": true, "owner_uid": owner, "uid": me}))
        }
    }
}

/// What the measuring thread saw.
struct TimerResult {
    cpu: Option<usize>,
    policy: String,
    lateness: Histogram<u64>,
    over_period: u64,
}

/// cyclictest's method in a thread of our own: wake at absolute times one
/// period apart (`clock_nanosleep` TIMER_ABSTIME) and record how late each
/// wake-up is. The thread's policy, affinity and timer slack die with it.
fn measure(cpu: Option<usize>, period_ns: u64, duration_ns: u64, priority: i32) -> TimerResult {
    let mut policy = "SCHED_OTHER".to_owned();
    let pinned = cpu.filter(|&c| sched::pin(c).is_ok());
    if priority > 0 {
        match sched::set_fifo(priority) {
            Ok(()) => policy = format!("SCHED_FIFO {priority}"),
            Err(e) => policy = format!("SCHED_OTHER (SCHED_FIFO refused: {e})"),
        }
    }
    let _ = sched::timer_slack_1ns();
    let mut lateness =
        Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3).expect("valid bounds");
    let mut over = 0;
    let start = clock::monotonic_ns();
    let end = start + duration_ns;
    let mut next = start + period_ns;
    while next <= end {
        clock::sleep_until_ns(next);
        let late = clock::monotonic_ns().saturating_sub(next);
        lateness.saturating_record(late.max(1));
        if late > period_ns {
            over += 1;
        }
        next += period_ns;
    }
    TimerResult {
        cpu: pinned,
        policy,
        lateness,
        over_period: over,
    }
}

fn timer(cpu: Option<usize>, args: &CheckArgs) -> Item {
    let period_ns = (args.period_us * 1e3).round() as u64;
    let duration_ns = (args.duration * 1e9).round() as u64;
    let priority = args.priority;
    let handle = std::thread::Builder::new()
        .name("ee-check-timer".into())
        .spawn(move || measure(cpu, period_ns, duration_ns, priority));
    let r = match handle.map(|h| h.join()) {
        Ok(Ok(r)) => r,
        _ => {
            return Item::new("timer_wakeup", Status::Fail, "the measuring thread failed")
                .advise("re-run; if it persists, report it");
        }
    };
    let h = &r.lateness;
    let q = |p: f64| h.value_at_quantile(p);
    let (p50, p99, p999, max) = (q(0.5), q(0.99), q(0.999), h.max());
    let us = |ns: u64| ns as f64 / 1e3;
    let value = format!(
        "{} wake-ups at {:.0} µs on CPU {}, {}: lateness p50 {:.1} µs, p99 {:.1} µs, p99.9 {:.1} µs, max {:.1} µs; {} over the period (without /dev/cpu_dma_latency held)",
        h.len(),
        args.period_us,
        r.cpu.map_or("unpinned".into(), |c| c.to_string()),
        r.policy,
        us(p50),
        us(p99),
        us(p999),
        us(max),
        r.over_period
    );
    // The loop needs its wake-up plus compute and publish within the period:
    // half the period for the wake-up's p99.9 leaves the other half.
    let status = Status::of(
        p999 <= period_ns / 2 && r.policy.starts_with("SCHED_FIFO"),
        p99 <= period_ns / 2,
    );
    Item::new("timer_wakeup", status, value)
        .advise("late wake-ups come from the items above (SCHED_FIFO, isolated CPU, C-states, PREEMPT_RT) or the hypervisor; --wait spin avoids the wake-up at the cost of a whole CPU")
        .data(serde_json::json!({
            "period_ns": period_ns,
            "wakeups": h.len(),
            "cpu": r.cpu,
            "policy": r.policy,
            "p50_ns": p50,
            "p99_ns": p99,
            "p999_ns": p999,
            "max_ns": max,
            "over_period": r.over_period,
        }))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_list_parses_ranges_and_singles_works() {
        assert_eq!(cpu_list("1-3,5"), vec![1, 2, 3, 5]);
        assert_eq!(cpu_list(""), Vec::<usize>::new());
        assert_eq!(cpu_list("0\n"), vec![0]);
    }
}
