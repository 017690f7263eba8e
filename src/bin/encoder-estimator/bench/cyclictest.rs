//! `cyclictest` (rt-tests) on the server's CPU, for the machine's own wake-up count over the budget.

use super::*;

fn s<T: ToString>(v: T) -> String {
    v.to_string()
}

/// What `cyclictest` measured right after the modes.
#[derive(Debug, Clone, Serialize)]
pub(super) struct Cyclictest {
    pub(super) command: String,
    pub(super) loops: u64,
    pub(super) over_budget: u64,
    pub(super) overflows: u64,
    pub(super) max_us: Option<u64>,
    pub(super) budget_us: f64,
}

/// Run `cyclictest` on the server's CPU; `Ok(None)` when it is not installed.
pub(super) fn cyclictest(ctx: &Ctx<'_>) -> anyhow::Result<Option<Cyclictest>> {
    let budget_us = ctx.plan.budget_us;
    let hist = (budget_us * 2.0).ceil().max(1.0) as u64;
    let args = [
        s("-p"),
        s(80),
        s("-m"),
        s("-a"),
        s(ctx.place.server),
        s("-i"),
        s(ctx.args.period_us.round() as u64),
        s("-l"),
        s(ctx.plan.frames),
        s("-q"),
        s("-h"),
        s(hist),
    ];
    let command = format!("cyclictest {}", args.join(" "));
    let out = match Command::new("cyclictest")
        .args(&args)
        .stdin(Stdio::null())
        .output()
    {
        Ok(o) => o,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => bail!("cannot run cyclictest: {e}"),
    };
    if !out.status.success() {
        bail!(
            "{command} failed ({}): {}",
            describe(out.status),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    Ok(Some(parse_cyclictest(
        &String::from_utf8_lossy(&out.stdout),
        command,
        ctx.plan.frames,
        budget_us,
    )))
}

/// Count cyclictest's histogram buckets above the budget (bucket k holds
/// latencies of k µs, so "over 150 µs" is buckets 151.. plus the overflows).
pub(super) fn parse_cyclictest(
    text: &str,
    command: String,
    loops: u64,
    budget_us: f64,
) -> Cyclictest {
    let mut over = 0u64;
    let mut overflows = 0u64;
    let mut max_us = None;
    for line in text.lines() {
        let line = line.trim();
        if let Some(rest) = line.strip_prefix("# Histogram Overflows:") {
            overflows = rest
                .split_whitespace()
                .filter_map(|v| v.parse::<u64>().ok())
                .sum();
        } else if let Some(rest) = line.strip_prefix("# Max Latencies:") {
            max_us = rest
                .split_whitespace()
                .filter_map(|v| v.parse::<u64>().ok())
                .max();
        } else if !line.starts_with('#') {
            let mut cols = line.split_whitespace().map(|v| v.parse::<u64>());
            if let (Some(Ok(bucket)), Some(Ok(count))) = (cols.next(), cols.next()) {
                if bucket as f64 > budget_us {
                    over += count;
                }
            }
        }
    }
    Cyclictest {
        command,
        loops,
        over_budget: over + overflows,
        overflows,
        max_us,
        budget_us,
    }
}
