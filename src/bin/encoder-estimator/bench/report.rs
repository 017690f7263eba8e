//! The bench's results: per-mode rows, the JSON report, the table and the verdict.

use super::*;

/// One mode's row of the table and of the JSON.
#[derive(Debug, Clone, Serialize)]
pub(super) struct ModeResult {
    pub(super) wait: &'static str,
    pub(super) frames: u64,
    pub(super) received: u64,
    pub(super) lost: u64,
    pub(super) budget_ns: u64,
    pub(super) misses: u64,
    /// Delivery latency: subscriber receive − the source's publish instant.
    pub(super) e2e_ns: Percentiles,
    /// Age of the data: subscriber receive − `sample_time_ns` (the instant the
    /// counts describe; the source's wake-up lateness is in it).
    pub(super) sample_age_ns: Percentiles,
    pub(super) floor_ns: Option<Percentiles>,
    pub(super) floor_received: Option<u64>,
    pub(super) floor_lost: Option<u64>,
    pub(super) floor_misses: Option<u64>,
    pub(super) ratio_p50: Option<f64>,
    pub(super) ratio_p99: Option<f64>,
    pub(super) server_cpu_percent: Option<f64>,
    pub(super) server_compute_ns: Option<Percentiles>,
    /// The server's compute split: receive → checked.
    pub(super) server_check_ns: Option<Percentiles>,
    /// Checked → stepped (the filter).
    pub(super) server_filter_ns: Option<Percentiles>,
    /// Stepped → sent (estimates into shared memory, send, notify).
    pub(super) server_publish_ns: Option<Percentiles>,
    pub(super) server_e2e_ns: Option<Percentiles>,
    pub(super) server_misses: Option<u64>,
    pub(super) server_policy: Option<String>,
    pub(super) subscriber_blocking: bool,
    pub(super) server_pid: u32,
    pub(super) floor_pid: Option<u32>,
    pub(super) interrupted: bool,
    pub(super) verdict: String,
}

#[derive(Debug, Serialize)]
pub(super) struct Report {
    pub(super) machine: String,
    /// The filter kernel the server's binary picked at run time (`avx512`, `avx2`, `baseline`).
    pub(super) kernel: &'static str,
    pub(super) cpus: usize,
    pub(super) axes: usize,
    pub(super) period_us: f64,
    pub(super) filter: String,
    pub(super) placement: Placement,
    pub(super) modes: Vec<ModeResult>,
    pub(super) cyclictest: Option<Cyclictest>,
    pub(super) verdict: String,
    pub(super) pids: Vec<u32>,
}

impl ModeResult {
    /// One mode's row from its server path and (unless --no-floor) floor path.
    pub(super) fn new(
        name: &'static str,
        server: &PathResult,
        floor: Option<&PathResult>,
        frames: u64,
        budget_us: f64,
    ) -> Self {
        let d = &server.delivery;
        let f = floor.map(|f| &f.delivery);
        let s = server.summary.as_ref();
        // An interrupted run counts only the frames the source had reached.
        let (frames, lost) = if server.interrupted {
            (d.reached, d.reached.saturating_sub(d.received))
        } else {
            (frames, d.lost)
        };
        Self {
            wait: name,
            frames,
            received: d.received,
            lost,
            budget_ns: d.budget_ns,
            misses: d.misses,
            e2e_ns: d.e2e_ns,
            sample_age_ns: d.sample_age_ns,
            floor_ns: f.map(|f| f.e2e_ns),
            floor_received: f.map(|f| f.received),
            floor_lost: f.map(|f| f.lost),
            floor_misses: f.map(|f| f.misses),
            ratio_p50: f.and_then(|f| ratio(d.e2e_ns.p50, f.e2e_ns.p50)),
            ratio_p99: f.and_then(|f| ratio(d.e2e_ns.p99, f.e2e_ns.p99)),
            server_cpu_percent: s.map(|s| s.cpu_percent),
            server_compute_ns: s.map(|s| s.compute_ns),
            server_check_ns: s.map(|s| s.check_ns),
            server_filter_ns: s.map(|s| s.filter_ns),
            server_publish_ns: s.map(|s| s.publish_ns),
            server_e2e_ns: s.map(|s| s.e2e_ns),
            server_misses: s.map(|s| s.counters.misses),
            server_policy: s.map(|s| s.policy.clone()),
            subscriber_blocking: d.blocking,
            server_pid: server.head_pid,
            floor_pid: floor.map(|f| f.head_pid),
            interrupted: server.interrupted || floor.is_some_and(|f| f.interrupted),
            verdict: verdict(d.misses, lost, frames, budget_us, d.e2e_ns.max),
        }
    }
}

impl Report {
    /// The whole run's report, with its overall verdict.
    pub(super) fn new(
        args: &BenchArgs,
        cpus: usize,
        placement: Placement,
        modes: Vec<ModeResult>,
        cyclictest: Option<Cyclictest>,
        pids: Vec<u32>,
        budget_us: f64,
    ) -> Self {
        let total_frames: u64 = modes.iter().map(|m| m.frames).sum();
        let total_misses: u64 = modes.iter().map(|m| m.misses).sum();
        let total_lost: u64 = modes.iter().map(|m| m.lost).sum();
        let worst = modes.iter().map(|m| m.e2e_ns.max).max().unwrap_or(0);
        Self {
            machine: machine(),
            kernel: encoder_estimator::filter::kernel_name(),
            cpus,
            axes: args.axes,
            period_us: args.period_us,
            filter: args.filter.clone(),
            placement,
            verdict: verdict(total_misses, total_lost, total_frames, budget_us, worst),
            modes,
            cyclictest,
            pids,
        }
    }
}

pub(super) fn ratio(a: u64, b: u64) -> Option<f64> {
    (b > 0).then(|| a as f64 / b as f64)
}

pub(super) fn fmt_latency(ns: u64) -> String {
    if ns >= 1_000_000 {
        format!("{:.1} ms", ns as f64 / 1e6)
    } else {
        format!("{:.1} µs", ns as f64 / 1e3)
    }
}

pub(super) fn fmt_budget(us: f64) -> String {
    if us.fract() == 0.0 {
        format!("{us:.0} µs")
    } else {
        format!("{us} µs")
    }
}

pub(super) fn verdict(
    misses: u64,
    lost: u64,
    frames: u64,
    budget_us: f64,
    worst_ns: u64,
) -> String {
    let lost_txt = if lost > 0 {
        format!("; {lost} frames lost")
    } else {
        String::new()
    };
    if misses == 0 && lost == 0 {
        format!(
            "deadline met: 0 of {frames} frames over {}",
            fmt_budget(budget_us)
        )
    } else {
        format!(
            "deadline missed: {misses} of {frames} frames over {} (worst {}){lost_txt}",
            fmt_budget(budget_us),
            fmt_latency(worst_ns)
        )
    }
}

pub(super) fn machine() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_owned())
        })
        .unwrap_or_else(|| "unknown CPU".to_owned())
}

pub(super) fn us(ns: u64) -> f64 {
    ns as f64 / 1e3
}

pub(super) fn row(label: &str, p: &Percentiles) -> String {
    format!(
        "  {label:<8} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>10.1}",
        us(p.p50),
        us(p.p90),
        us(p.p99),
        us(p.p999),
        us(p.p9999),
        us(p.max)
    )
}

pub(super) fn print_table(r: &Report, args: &BenchArgs, budget_us: f64) {
    println!(
        "encoder-estimator bench: {} axes, period {} µs, budget {}, filter {}, kernel {}; {} ({} CPUs): server cpu {}, source cpu {} (SCHED_FIFO {SOURCE_PRIORITY}), subscriber cpu {}",
        r.axes,
        r.period_us,
        fmt_budget(budget_us),
        r.filter,
        r.kernel,
        r.machine,
        r.cpus,
        r.placement.server,
        r.placement.source,
        r.placement.subscriber,
    );
    for m in &r.modes {
        println!();
        println!(
            "wait {}{} — delivery latency at the subscriber ({}), µs",
            m.wait,
            if m.interrupted { " (interrupted)" } else { "" },
            if m.subscriber_blocking {
                "blocking"
            } else {
                "busy-poll"
            }
        );
        println!(
            "  {:<8} {:>9} {:>9} {:>9} {:>9} {:>9} {:>10}   {:>8} {:>8} {:>6} {:>7}",
            "path",
            "p50",
            "p90",
            "p99",
            "p99.9",
            "p99.99",
            "max",
            "frames",
            "received",
            "lost",
            "misses"
        );
        println!(
            "{}   {:>8} {:>8} {:>6} {:>7}",
            row("server", &m.e2e_ns),
            m.frames,
            m.received,
            m.lost,
            m.misses
        );
        if let Some(f) = &m.floor_ns {
            println!(
                "{}   {:>8} {:>8} {:>6} {:>7}",
                row("floor", f),
                m.frames,
                m.floor_received.unwrap_or(0),
                m.floor_lost.unwrap_or(0),
                m.floor_misses.unwrap_or(0)
            );
            let rt = |a: u64, b: u64| ratio(a, b).map_or("-".to_owned(), |x| format!("{x:.2}×"));
            println!(
                "  {:<8} {:>9} {:>9} {:>9} {:>9} {:>9} {:>10}",
                "ratio",
                rt(m.e2e_ns.p50, f.p50),
                rt(m.e2e_ns.p90, f.p90),
                rt(m.e2e_ns.p99, f.p99),
                rt(m.e2e_ns.p999, f.p999),
                rt(m.e2e_ns.p9999, f.p9999),
                rt(m.e2e_ns.max, f.max),
            );
        }
        println!(
            "{}   (receive − sample time: the source's wake-up lateness included)",
            row("age", &m.sample_age_ns)
        );
        match (&m.server_compute_ns, m.server_cpu_percent) {
            (Some(c), Some(cpu)) => println!(
                "  server: compute p99 {:.1} µs, CPU {cpu:.1} % (RT thread, {}), its own publish − sample misses {}",
                us(c.p99),
                m.server_policy.as_deref().unwrap_or("-"),
                m.server_misses.unwrap_or(0)
            ),
            _ => println!("  server: no summary (it did not exit cleanly)"),
        }
        println!("  {}: {}", m.wait, m.verdict);
    }
    println!();
    match &r.cyclictest {
        Some(c) => println!(
            "cyclictest: {} of {} over {} (max {} µs)  [{}]",
            c.over_budget,
            c.loops,
            fmt_budget(c.budget_us),
            c.max_us.map_or("-".to_owned(), |m| m.to_string()),
            c.command
        ),
        None if args.cyclictest => println!("cyclictest: not run"),
        None => {}
    }
    println!("{}", r.verdict);
}
