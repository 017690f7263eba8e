//! `monitor`: one line a second from a running server's stats service
//! (`--instance`), or one line a second per instance visible (`--all`: every
//! `encoder-estimator/*/stats` service, local or tunnelled).

use crate::cli::MonitorArgs;
use anyhow::{Context, bail};
use encoder_estimator::ipc::abi::LoopStats;
use encoder_estimator::ipc::client::StatsStream;
use encoder_estimator::ipc::qos;
use encoder_estimator::ipc::services::ServiceNames;
use iceoryx2::prelude::*;
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

pub(crate) fn run(args: &MonitorArgs) -> anyhow::Result<()> {
    if !(args.timeout.is_finite() && args.timeout > 0.0) {
        bail!(
            "--timeout {}: must be a number of seconds > 0",
            args.timeout
        );
    }
    if args.count == Some(0) {
        bail!("--count 0: must be at least 1");
    }
    if args.all {
        return run_all(args);
    }
    let instance = &args.instance.instance;
    let mut stats = StatsStream::new(instance).context("monitor")?;
    // Its own node only to sleep on: `Node::wait` ends on SIGINT/SIGTERM, and
    // the loop then returns normally, so every iceoryx2 resource is dropped.
    let node = qos::create_node("monitor-wait").context("monitor")?;
    let timeout = Duration::from_secs_f64(args.timeout);
    let mut printed = 0u64;
    let mut last: Option<(u64, u64)> = None;
    while args.count.is_none_or(|n| printed < n) {
        let give_up = Instant::now() + timeout;
        let s = loop {
            if let Some(s) = stats.try_next()? {
                break s;
            }
            if Instant::now() >= give_up {
                bail!(
                    "no server statistics on instance `{instance}` within {:.1} s: is `encoder-estimator serve --instance {instance}` running?",
                    args.timeout
                );
            }
            if node.wait(StatsStream::POLL_INTERVAL).is_err() {
                return Ok(()); // SIGINT or SIGTERM
            }
        };
        let rate = match last {
            Some((frames, up)) if s.uptime_ns > up => {
                (s.frames - frames.min(s.frames)) as f64 / ((s.uptime_ns - up) as f64 / 1e9)
            }
            _ => s.interval_frames as f64,
        };
        last = Some((s.frames, s.uptime_ns));
        if args.json {
            println!(
                "{}",
                serde_json::json!({
                    "uptime_s": s.uptime_ns as f64 / 1e9, "frames": s.frames, "rate_hz": rate,
                    "misses": s.misses, "lost": s.lost, "rejected": s.rejected, "duplicates": s.duplicates,
                    "e2e_p99_ns": s.e2e_p99_ns, "e2e_max_ns": s.e2e_max_ns,
                    "compute_p99_ns": s.compute_p99_ns, "axes": s.axis_count,
                })
            );
        } else {
            println!(
                "{:>8.1} s  frames {:>10}  rate {:>8.0}/s  misses {:>6}  lost {:>6}  rejected {:>4}  e2e p99 {:>7.1} µs  max {:>8.1} µs  compute p99 {:>5.1} µs",
                s.uptime_ns as f64 / 1e9,
                s.frames,
                rate,
                s.misses,
                s.lost,
                s.rejected,
                s.e2e_p99_ns as f64 / 1e3,
                s.e2e_max_ns as f64 / 1e3,
                s.compute_p99_ns as f64 / 1e3
            );
        }
        printed += 1;
    }
    Ok(())
}

/// The instance of a service name `encoder-estimator/<instance>/stats`, if it is one.
fn stats_instance(service: &str) -> Option<&str> {
    let instance = service
        .strip_prefix("encoder-estimator/")?
        .strip_suffix("/stats")?;
    // A valid instance name has no '/' (ServiceNames checks the whole rule).
    ServiceNames::new(instance).ok().map(|_| instance)
}

/// Every instance with a publish-subscribe `stats` service visible to this
/// process (iceoryx2 lists local services and those a tunnel mirrors alike).
fn visible_instances() -> anyhow::Result<Vec<String>> {
    let mut found = Vec::new();
    ipc::Service::list(Config::global_config(), |details| {
        let config = &details.static_details;
        if matches!(
            config.messaging_pattern(),
            iceoryx2::service::static_config::messaging_pattern::MessagingPattern::PublishSubscribe(
                _
            )
        ) && let Some(instance) = stats_instance(config.name().as_str())
        {
            found.push(instance.to_owned());
        }
        CallbackProgression::Continue
    })
    .map_err(|e| anyhow::anyhow!("listing iceoryx2 services: {e:?}"))?;
    found.sort();
    found.dedup();
    Ok(found)
}

/// One instance followed by `--all`.
struct Followed {
    /// `None` while the service cannot be opened (tried again every round).
    stream: Option<StatsStream>,
    /// Why the instance cannot be followed (open or receive failure), printed in its line.
    error: Option<String>,
    last: Option<(LoopStats, Instant)>,
    /// (frames, uptime_ns) of the sample before `last`, for the rate.
    previous: Option<(u64, u64)>,
}

/// How often `--all` polls the stats subscribers (the age's resolution).
const ALL_POLL: Duration = Duration::from_millis(10);
/// How often `--all` prints a round of lines (and lists the services again).
const ALL_ROUND: Duration = Duration::from_secs(1);

fn run_all(args: &MonitorArgs) -> anyhow::Result<()> {
    // Its own node only to sleep on: `Node::wait` ends on SIGINT/SIGTERM.
    let node = qos::create_node("monitor-all").context("monitor")?;
    let give_up = Instant::now() + Duration::from_secs_f64(args.timeout);
    let mut followed: BTreeMap<String, Followed> = BTreeMap::new();
    let mut rounds = 0u64;
    let mut next_round = Instant::now();
    let mut just_opened = true;
    while args.count.is_none_or(|n| rounds < n) {
        let now = Instant::now();
        if now >= next_round {
            for instance in visible_instances()? {
                let f = followed
                    .entry(instance.clone())
                    .or_insert_with(|| Followed {
                        stream: None,
                        error: None,
                        last: None,
                        previous: None,
                    });
                // An instance that cannot be opened (another ABI version,
                // another user) is reported in its line; the others go on.
                if f.stream.is_none() {
                    match StatsStream::new(&instance) {
                        Ok(stream) => {
                            f.stream = Some(stream);
                            f.error = None;
                        }
                        Err(e) => f.error = Some(e.to_string()),
                    }
                }
            }
            if followed.is_empty() || just_opened {
                // Print a round only one round after the services were opened,
                // so that each line has had a second to receive its stats.
                just_opened = followed.is_empty();
                if followed.is_empty() && now >= give_up {
                    bail!(
                        "no encoder-estimator instance visible within {:.1} s (no `encoder-estimator/*/stats` service here; is a server or the zenoh tunnel running?)",
                        args.timeout
                    );
                }
            } else {
                for (instance, f) in &followed {
                    print_line(args.json, instance, f, now);
                }
                rounds += 1;
            }
            next_round += ALL_ROUND;
            if next_round < now {
                next_round = now + ALL_ROUND;
            }
        }
        for f in followed.values_mut() {
            let Some(stream) = f.stream.as_mut() else {
                continue;
            };
            match stream.try_next() {
                Ok(Some(stats)) => {
                    f.previous = f.last.map(|(s, _)| (s.frames, s.uptime_ns));
                    f.last = Some((stats, Instant::now()));
                    f.error = None;
                }
                Ok(None) => {}
                Err(e) => f.error = Some(e.to_string()),
            }
        }
        if node.wait(ALL_POLL).is_err() {
            break; // SIGINT or SIGTERM
        }
    }
    Ok(())
}

fn print_line(json: bool, instance: &str, f: &Followed, now: Instant) {
    let Some((s, at)) = f.last.filter(|_| f.error.is_none()) else {
        if json {
            println!(
                "{}",
                serde_json::json!({
                    "instance": instance, "axes": null, "frames": null, "misses": null,
                    "lost": null, "e2e_p99_ns": null, "compute_p99_ns": null, "age_s": null,
                    "uptime_s": null, "rate_hz": null, "error": f.error,
                })
            );
        } else if let Some(error) = &f.error {
            println!("{instance:<24}  error: {error}");
        } else {
            println!("{instance:<24}  no stats received yet");
        }
        return;
    };
    let age_s = now.saturating_duration_since(at).as_secs_f64();
    let rate = match f.previous {
        Some((frames, up)) if s.uptime_ns > up => {
            (s.frames - frames.min(s.frames)) as f64 / ((s.uptime_ns - up) as f64 / 1e9)
        }
        _ => s.interval_frames as f64,
    };
    if json {
        println!(
            "{}",
            serde_json::json!({
                "instance": instance, "axes": s.axis_count, "frames": s.frames,
                "misses": s.misses, "lost": s.lost, "e2e_p99_ns": s.e2e_p99_ns,
                "compute_p99_ns": s.compute_p99_ns, "age_s": age_s,
                "uptime_s": s.uptime_ns as f64 / 1e9, "rate_hz": rate, "error": null,
            })
        );
    } else {
        println!(
            "{instance:<24}  axes {:>4}  frames {:>10}  rate {:>8.0}/s  misses {:>6}  lost {:>6}  e2e p99 {:>7.1} µs  compute p99 {:>5.1} µs  age {:>4.1} s",
            s.axis_count,
            s.frames,
            rate,
            s.misses,
            s.lost,
            s.e2e_p99_ns as f64 / 1e3,
            s.compute_p99_ns as f64 / 1e3,
            age_s
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_instance_takes_only_stats_services_of_valid_instances() {
        assert_eq!(
            stats_instance("encoder-estimator/cell-1/stats"),
            Some("cell-1")
        );
        assert_eq!(stats_instance("encoder-estimator/cell-1/estimates"), None);
        assert_eq!(stats_instance("encoder-estimator/a/b/stats"), None);
        assert_eq!(stats_instance("encoder-estimator//stats"), None);
        assert_eq!(stats_instance("other/cell-1/stats"), None);
    }
}
