//! `encoder-estimator-hal`: a LinuxCNC userspace HAL component between HAL
//! pins and an `encoder-estimator` server. Every period, on an absolute
//! CLOCK_MONOTONIC timer, it reads each axis's `counts` (and `expected-accel`,
//! `edge-age-ns`) pins, publishes one sample frame, waits for the server's
//! answer until 80 % of the period has gone, and writes the newest estimates
//! to the output pins. See `--help` and docs/linuxcnc.md.

mod args;
mod bridge;
mod child;
mod hal;

use std::process::ExitCode;
use std::time::Duration;

use encoder_estimator::clock::sleep_until_ns;
use encoder_estimator::config::ServerConfig;
use encoder_estimator::ipc::abi::{AxisEstimate, AxisSample, EDGE_AGE_UNKNOWN};
use encoder_estimator::ipc::client::{
    ClientError, EstimateStream, SampleSource, StatsStream, cleanup_dead_nodes, monotonic_now_ns,
};
use encoder_estimator::rt::signals::{install_termination_handler, termination_requested};

use args::{Args, Parsed};
use bridge::{Agreement, Answer, AxisOut, Link, Units, Verdict, axis_out};
use child::ServerChild;
use hal::{Component, HalError, Pin};

/// A tick whose pins are read more than period / LATE_FRACTION after its time is
/// skipped (a gap the server predicts through), not sent.
const LATE_FRACTION: u64 = 4;

fn main() -> ExitCode {
    let me = "encoder-estimator-hal";
    match args::parse(std::env::args().skip(1)) {
        Ok(Parsed::Help) => {
            print!("{}", args::HELP);
            ExitCode::SUCCESS
        }
        Ok(Parsed::Version) => {
            println!("{me} {}", env!("CARGO_PKG_VERSION"));
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("{me}: {e}");
            ExitCode::from(2)
        }
        Ok(Parsed::Run(a)) => match run(&a) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("{me} {}: {e}", a.name);
                ExitCode::FAILURE
            }
        },
    }
}

/// The pins of one axis.
struct AxisPins<'c> {
    counts: Pin<'c, i32>,
    expected_accel: Pin<'c, f64>,
    edge_age_ns: Pin<'c, u32>,
    edge_seq: Pin<'c, u32>,
    position: Pin<'c, f64>,
    velocity: Pin<'c, f64>,
    acceleration: Pin<'c, f64>,
    status: Pin<'c, u32>,
    valid: Pin<'c, bool>,
}

struct Pins<'c> {
    axes: Vec<AxisPins<'c>>,
    frames: Pin<'c, u32>,
    misses: Pin<'c, u32>,
    connected: Pin<'c, bool>,
}

fn make_pins(comp: &Component, axes: usize) -> Result<Pins<'_>, HalError> {
    let mut v = Vec::with_capacity(axes);
    for i in 0..axes {
        let p = AxisPins {
            counts: comp.input(&format!("{i}.counts"))?,
            expected_accel: comp.input(&format!("{i}.expected-accel"))?,
            edge_age_ns: comp.input(&format!("{i}.edge-age-ns"))?,
            edge_seq: comp.input(&format!("{i}.edge-seq"))?,
            position: comp.output(&format!("{i}.position"))?,
            velocity: comp.output(&format!("{i}.velocity"))?,
            acceleration: comp.output(&format!("{i}.acceleration"))?,
            status: comp.output(&format!("{i}.status"))?,
            valid: comp.output(&format!("{i}.valid"))?,
        };
        // An unconnected edge-age pin reads 0, which would claim an edge right now.
        p.edge_age_ns.set(EDGE_AGE_UNKNOWN);
        v.push(p);
    }
    Ok(Pins {
        axes: v,
        frames: comp.output("frames")?,
        misses: comp.output("misses")?,
        connected: comp.output("connected")?,
    })
}

/// `counts` and `edge-age-ns` of one sample, read under `edge-seq`
/// ([`bridge::read_consistent`]).
fn read_counts_and_age(p: &AxisPins<'_>) -> (i32, u32) {
    bridge::read_consistent(
        || p.edge_seq.get(),
        || (p.counts.get(), p.edge_age_ns.get()),
    )
}

/// One line per kind of trouble, printed when it starts (not every period).
#[derive(Default)]
struct Said(Option<String>);

impl Said {
    fn say(&mut self, name: &str, line: String) {
        if self.0.as_deref() != Some(line.as_str()) {
            eprintln!("encoder-estimator-hal {name}: {line}");
            self.0 = Some(line);
        }
    }
    fn clear(&mut self) {
        self.0 = None;
    }
}

/// Takes SCHED_FIFO at `--priority` (or [`args::DEFAULT_PRIORITY`] when none was
/// given). Returns what the thread got, for the start-up line, and a warning
/// when SCHED_FIFO was asked for (or is the default) and refused.
fn set_priority(priority: Option<i32>) -> (String, Option<String>) {
    let (p, asked) = match priority {
        Some(0) => return ("SCHED_OTHER (--priority 0)".to_owned(), None),
        Some(p) => (p, format!("--priority {p}")),
        None => (
            args::DEFAULT_PRIORITY,
            format!("SCHED_FIFO {} (the default)", args::DEFAULT_PRIORITY),
        ),
    };
    let param = libc::sched_param { sched_priority: p };
    // SAFETY: a valid sched_param for this thread (pid 0 = the caller).
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } == 0 {
        return (format!("SCHED_FIFO {p}"), None);
    }
    let e = std::io::Error::last_os_error();
    let exe = std::env::current_exe()
        .map(|p| p.display().to_string())
        .unwrap_or_else(|_| "encoder-estimator-hal".to_owned());
    (
        "SCHED_OTHER (SCHED_FIFO refused)".to_owned(),
        Some(format!(
            "{asked}: SCHED_FIFO refused ({e}); running at normal priority, so a busy machine makes it miss periods. Grant it CAP_SYS_NICE: `sudo setcap cap_sys_nice+ep {exe}` (after the last copy: copying drops capabilities; docs/linuxcnc.md), or --priority 0 to ask for none"
        )),
    )
}

fn run(a: &Args) -> Result<(), String> {
    let period_ns = a.period_ns();
    // Now, for SIGTERM/SIGINT during start-up, and again once iceoryx2's nodes
    // exist (they install their own handler), so that this one is what stays.
    install_termination_handler();
    // --serve: check the generated configuration in-process (the server's own
    // one-line messages), then start the server before HAL is told we are ready.
    let mut server = None;
    if a.serve {
        let toml = a.server_config()?;
        ServerConfig::from_toml(&toml, "the --serve configuration")
            .map_err(|e| encoder_estimator::log::chain(&e))?;
        let exe = child::find_server(a.server.as_deref())?;
        cleanup_dead_nodes();
        server = Some(ServerChild::start(&exe, &a.instance, &toml, &a.serve_args)?);
    }

    let mut source = SampleSource::new(&a.instance, a.axes).map_err(|e| e.to_string())?;
    let mut stream = EstimateStream::new(&a.instance)
        .map_err(|e| e.to_string())?
        .expect_axes(a.axes);
    if let Some(child) = server.as_mut() {
        // Wait (bounded) for the server to subscribe, so that the first frames are answered.
        let deadline = monotonic_now_ns() + 10_000_000_000;
        while !source.server_connected() && monotonic_now_ns() < deadline {
            if termination_requested() {
                return Ok(());
            }
            if let Some(status) = child.exited() {
                return Err(format!(
                    "encoder-estimator serve exited ({status}) before serving instance {} (its message is above)",
                    a.instance
                ));
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        if !source.server_connected() {
            eprintln!(
                "encoder-estimator-hal {}: the server (pid {}) has not subscribed after 10 s; going on, connected stays false until it answers",
                a.name,
                child.id()
            );
        }
    } else {
        // Attach: refuse a running server with another axis count.
        let mut stats = StatsStream::new(&a.instance).map_err(|e| e.to_string())?;
        match stats.next_timeout(Duration::from_millis(1500)) {
            Ok(Some(s)) if s.axis_count as usize != a.axes => {
                return Err(format!(
                    "the server on instance {} serves {} axes, this component has --axes {}: start it with as many axes (or use --serve)",
                    a.instance, s.axis_count, a.axes
                ));
            }
            Ok(Some(_)) => {}
            Ok(None) => eprintln!(
                "encoder-estimator-hal {}: no server answers on instance {} yet; connected stays false until one does (or use --serve)",
                a.name, a.instance
            ),
            Err(e) => return Err(e.to_string()),
        }
    }
    install_termination_handler();
    let (scheduling, refused) = set_priority(a.priority);
    if let Some(e) = refused {
        eprintln!("encoder-estimator-hal {}: {e}", a.name);
    }

    let comp = Component::new(&a.name).map_err(|e| e.to_string())?;
    let pins = make_pins(&comp, a.axes).map_err(|e| e.to_string())?;
    comp.ready().map_err(|e| e.to_string())?;
    // `loadusr -W encoder-estimator-hal --name ee ...` waits for a component named
    // after the program: give it one (no pins) when --name differs, so that the
    // line does not hang halcmd. A second instance finds the name taken and goes
    // on without it (it should be loaded with `-Wn NAME`).
    let program = std::env::args()
        .next()
        .and_then(|p| p.rsplit('/').next().map(str::to_owned))
        .unwrap_or_default();
    let alias = (program != comp.name() && !program.is_empty())
        .then(|| Component::new(&program).ok())
        .flatten();
    if let Some(alias) = &alias {
        let _ = alias.ready();
    }
    eprintln!(
        "encoder-estimator-hal {}: {} axes every {} µs on instance {}{}, {scheduling}",
        a.name,
        a.axes,
        a.period_us,
        a.instance,
        match &server {
            Some(c) => format!(", server pid {} ({})", c.id(), a.filter),
            None => " (attached)".to_owned(),
        }
    );

    let units: Vec<Units> = a
        .counts_per_rev
        .iter()
        .zip(&a.position_scale)
        .map(|(&c, &s)| Units::new(c, s))
        .collect();
    let mut link = Link::new(a.timeout_ns());
    let mut agreement = Agreement::new(&a.counts_per_rev, period_ns as f64 * 1e-9, 2000);
    let mut mismatch: Option<String> = None;
    let mut said = Said::default();
    let mut samples = vec![AxisSample::default(); a.axes];
    let mut counts = vec![0i32; a.axes];
    let mut estimates: Vec<AxisEstimate> = Vec::with_capacity(a.axes);
    let mut out = vec![AxisOut::default(); a.axes];
    let (mut frames, mut misses) = (0u32, 0u32);
    let mut server_reported = false;

    let mut next = monotonic_now_ns() + period_ns;
    while !termination_requested() {
        sleep_until_ns(next);
        if termination_requested() {
            break;
        }
        let mut now = monotonic_now_ns();
        if now >= next + period_ns {
            // Woke one or more periods late: those ticks are missed; keep the phase.
            // Their sequence numbers are skipped too, so that the server sees a gap and
            // predicts through it instead of taking two periods' travel for one.
            let skipped = (now - next) / period_ns;
            misses = misses.wrapping_add(skipped as u32);
            next += skipped * period_ns;
            source.set_next_sequence(source.next_sequence().wrapping_add(skipped));
        }
        for (i, p) in pins.axes.iter().enumerate() {
            let (c, age) = read_counts_and_age(p);
            counts[i] = c;
            samples[i] =
                AxisSample::with_edge_age(c, units[i].accel_to_rad(p.expected_accel.get()), age);
        }
        let sample_time = monotonic_now_ns();
        if sample_time > next + period_ns / LATE_FRACTION {
            // Read too late: these counts belong to another instant than the filter
            // assumes (it steps by whole periods). Not sending them, and skipping their
            // sequence number, makes the server predict through the tick instead.
            misses = misses.wrapping_add(1);
            source.set_next_sequence(source.next_sequence().wrapping_add(1));
            next += period_ns;
            continue;
        }
        let sent = match source.publish_slice(sample_time, &samples) {
            Ok(s) => s,
            Err(e) => {
                said.say(&a.name, format!("publishing: {e}"));
                misses = misses.wrapping_add(1);
                source.set_next_sequence(source.next_sequence().wrapping_add(1));
                next += period_ns;
                continue;
            }
        };
        frames = frames.wrapping_add(1);

        // Wait for the answer until 80 % of the period has gone.
        let answer_deadline = next + period_ns * 4 / 5;
        let mut on_time = false;
        loop {
            now = monotonic_now_ns();
            let left = Duration::from_nanos(answer_deadline.saturating_sub(now));
            let got = if left.is_zero() {
                stream.try_next()
            } else {
                stream.next_timeout(left)
            };
            match got {
                Ok(Some(frame)) => {
                    let header = *frame.header();
                    let kind = link.take(&header, sent, sample_time);
                    if kind == Answer::Stale {
                        continue;
                    }
                    frame.copy_into(&mut estimates);
                    drop(frame);
                    if mismatch.is_none() {
                        for (i, e) in estimates.iter().enumerate() {
                            out[i] = axis_out(&units[i], e, header.flags, true);
                        }
                    }
                    if kind == Answer::OnTime {
                        on_time = true;
                        match agreement.add(sent, &counts, &estimates) {
                            Verdict::Disagrees { axis, ratio } if mismatch.is_none() => {
                                let m = format!(
                                    "the server's speeds on instance {} are {ratio:.3} × what axis {axis}'s counts say: its period or counts/rev differ from this component's (--period-us {}, --counts-per-rev {}); its estimates are not used",
                                    a.instance, a.period_us, a.counts_per_rev[axis]
                                );
                                said.say(&a.name, m.clone());
                                mismatch = Some(m);
                            }
                            Verdict::Agrees if mismatch.is_some() => {
                                eprintln!(
                                    "encoder-estimator-hal {}: the server's speeds agree with the counts again",
                                    a.name
                                );
                                mismatch = None;
                            }
                            _ => {}
                        }
                        break;
                    }
                }
                Ok(None) => break,
                Err(ClientError::Interrupted) => break,
                Err(e) => {
                    // Another axis count, ABI version or a malformed frame: not ours to use.
                    said.say(&a.name, e.to_string());
                    link.drop_answers();
                    break;
                }
            }
            if left.is_zero() {
                break;
            }
        }
        if !on_time {
            misses = misses.wrapping_add(1);
        }
        if mismatch.is_some() {
            link.drop_answers();
        }
        let connected = link.connected(monotonic_now_ns());
        // Valid: the pins hold the answer to this frame or to one of the two before.
        let recent = link.newest_sequence().is_some_and(|s| sent - s <= 2);
        for (p, o) in pins.axes.iter().zip(&out) {
            p.position.set(o.position);
            p.velocity.set(o.velocity);
            p.acceleration.set(o.acceleration);
            p.status.set(o.status);
            p.valid.set(connected && recent && o.valid);
        }
        pins.frames.set(frames);
        pins.misses.set(misses);
        if connected != pins.connected.get() {
            if connected {
                said.clear();
                eprintln!(
                    "encoder-estimator-hal {}: connected to instance {}",
                    a.name, a.instance
                );
            } else if mismatch.is_none() {
                said.say(
                    &a.name,
                    format!(
                        "no answer from the server on instance {} for {} ms: connected and valid are false",
                        a.instance,
                        a.timeout_ns() / 1_000_000
                    ),
                );
            }
        }
        pins.connected.set(connected);
        if let Some(c) = server.as_mut()
            && !server_reported
            && let Some(status) = c.exited()
        {
            eprintln!(
                "encoder-estimator-hal {}: the server it started exited ({status}); connected goes false",
                a.name
            );
            server_reported = true;
        }
        next += period_ns;
    }
    pins.connected.set(false);
    for p in &pins.axes {
        p.valid.set(false);
    }
    drop(pins);
    drop(alias);
    drop(comp);
    drop(stream);
    drop(source);
    if let Some(mut c) = server.take() {
        c.stop(Duration::from_secs(3));
    }
    eprintln!(
        "encoder-estimator-hal {}: stopped after {frames} frames, {misses} misses",
        a.name
    );
    Ok(())
}
