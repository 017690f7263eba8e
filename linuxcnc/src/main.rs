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
    // Now, for SIGTERM/SIGINT during start-up, and again once iceoryx2's nodes
    // exist (they install their own handler), so that this one is what stays.
    install_termination_handler();
    let mut server = start_server(a)?;
    let mut source = SampleSource::new(&a.instance, a.axes).map_err(|e| e.to_string())?;
    let mut stream = EstimateStream::new(&a.instance)
        .map_err(|e| e.to_string())?
        .expect_axes(a.axes);
    if !meet_server(a, &source, server.as_mut())? {
        return Ok(());
    }
    install_termination_handler();
    let (scheduling, refused) = set_priority(a.priority);
    if let Some(e) = refused {
        eprintln!("encoder-estimator-hal {}: {e}", a.name);
    }

    let comp = Component::new(&a.name).map_err(|e| e.to_string())?;
    let pins = make_pins(&comp, a.axes).map_err(|e| e.to_string())?;
    comp.ready().map_err(|e| e.to_string())?;
    let alias = program_alias(&comp);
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

    let mut bridge = Bridge::new(a);
    bridge.serve(&pins, &mut source, &mut stream, server.as_mut());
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
        "encoder-estimator-hal {}: stopped after {} frames, {} misses",
        a.name, bridge.frames, bridge.misses
    );
    Ok(())
}

/// `--serve`: checks the generated configuration in-process (the server's own
/// one-line messages), then starts the server before HAL is told we are ready.
fn start_server(a: &Args) -> Result<Option<ServerChild>, String> {
    if !a.serve {
        return Ok(None);
    }
    let toml = a.server_config()?;
    ServerConfig::from_toml(&toml, "the --serve configuration")
        .map_err(|e| encoder_estimator::log::chain(&e))?;
    let exe = child::find_server(a.server.as_deref())?;
    cleanup_dead_nodes();
    Ok(Some(ServerChild::start(
        &exe,
        &a.instance,
        &toml,
        &a.serve_args,
    )?))
}

/// Before HAL is told we are ready: the server started waited for (bounded)
/// until it subscribes, so that the first frames are answered; a running one
/// attached to refused when it serves another axis count. `false`: a
/// termination was asked for meanwhile.
fn meet_server(
    a: &Args,
    source: &SampleSource,
    server: Option<&mut ServerChild>,
) -> Result<bool, String> {
    if let Some(child) = server {
        // Wait (bounded) for the server to subscribe, so that the first frames are answered.
        let deadline = monotonic_now_ns() + 10_000_000_000;
        while !source.server_connected() && monotonic_now_ns() < deadline {
            if termination_requested() {
                return Ok(false);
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
    Ok(true)
}

/// `loadusr -W encoder-estimator-hal --name ee ...` waits for a component named
/// after the program: give it one (no pins) when --name differs, so that the
/// line does not hang halcmd. A second instance finds the name taken and goes
/// on without it (it should be loaded with `-Wn NAME`).
fn program_alias(comp: &Component) -> Option<Component> {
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
    alias
}

/// The state of the periodic loop: the link to the server, what was sent and
/// answered, and the pins' next values.
struct Bridge<'a> {
    a: &'a Args,
    period_ns: u64,
    units: Vec<Units>,
    link: Link,
    agreement: Agreement,
    /// Why the server's estimates are not used (its speeds disagree with the counts).
    mismatch: Option<String>,
    said: Said,
    samples: Vec<AxisSample>,
    counts: Vec<i32>,
    estimates: Vec<AxisEstimate>,
    out: Vec<AxisOut>,
    frames: u32,
    misses: u32,
}

impl<'a> Bridge<'a> {
    fn new(a: &'a Args) -> Self {
        let period_ns = a.period_ns();
        Self {
            a,
            period_ns,
            units: a
                .counts_per_rev
                .iter()
                .zip(&a.position_scale)
                .map(|(&c, &s)| Units::new(c, s))
                .collect(),
            link: Link::new(a.timeout_ns()),
            agreement: Agreement::new(&a.counts_per_rev, period_ns as f64 * 1e-9, 2000),
            mismatch: None,
            said: Said::default(),
            samples: vec![AxisSample::default(); a.axes],
            counts: vec![0i32; a.axes],
            estimates: Vec::with_capacity(a.axes),
            out: vec![AxisOut::default(); a.axes],
            frames: 0,
            misses: 0,
        }
    }

    /// Every period until a termination is asked for: one frame sent, its
    /// answer awaited, the pins written.
    fn serve(
        &mut self,
        pins: &Pins<'_>,
        source: &mut SampleSource,
        stream: &mut EstimateStream,
        mut server: Option<&mut ServerChild>,
    ) {
        let period_ns = self.period_ns;
        let mut server_reported = false;
        let mut next = monotonic_now_ns() + period_ns;
        while !termination_requested() {
            sleep_until_ns(next);
            if termination_requested() {
                break;
            }
            let Some((sent, sample_time)) = self.send(pins, source, &mut next) else {
                next += period_ns;
                continue;
            };
            // Wait for the answer until 80 % of the period has gone.
            let on_time = self.await_answer(stream, sent, sample_time, next + period_ns * 4 / 5);
            if !on_time {
                self.misses = self.misses.wrapping_add(1);
            }
            if self.mismatch.is_some() {
                self.link.drop_answers();
            }
            self.write_pins(pins, sent);
            if let Some(c) = server.as_deref_mut()
                && !server_reported
                && let Some(status) = c.exited()
            {
                eprintln!(
                    "encoder-estimator-hal {}: the server it started exited ({status}); connected goes false",
                    self.a.name
                );
                server_reported = true;
            }
            next += period_ns;
        }
    }

    /// Reads the pins and publishes one frame for the tick at `next`: its
    /// sequence and sample time, or `None` when the tick is a miss (read too
    /// late, or not published). A wake one or more periods late first moves
    /// `next` past the ticks missed.
    fn send(
        &mut self,
        pins: &Pins<'_>,
        source: &mut SampleSource,
        next: &mut u64,
    ) -> Option<(u64, u64)> {
        let period_ns = self.period_ns;
        let now = monotonic_now_ns();
        if now >= *next + period_ns {
            // Woke one or more periods late: those ticks are missed; keep the phase.
            // Their sequence numbers are skipped too, so that the server sees a gap and
            // predicts through it instead of taking two periods' travel for one.
            let skipped = (now - *next) / period_ns;
            self.misses = self.misses.wrapping_add(skipped as u32);
            *next += skipped * period_ns;
            source.set_next_sequence(source.next_sequence().wrapping_add(skipped));
        }
        for (i, p) in pins.axes.iter().enumerate() {
            let (c, age) = read_counts_and_age(p);
            self.counts[i] = c;
            self.samples[i] = AxisSample::with_edge_age(
                c,
                self.units[i].accel_to_rad(p.expected_accel.get()),
                age,
            );
        }
        let sample_time = monotonic_now_ns();
        if sample_time > *next + period_ns / LATE_FRACTION {
            // Read too late: these counts belong to another instant than the filter
            // assumes (it steps by whole periods). Not sending them, and skipping their
            // sequence number, makes the server predict through the tick instead.
            self.misses = self.misses.wrapping_add(1);
            source.set_next_sequence(source.next_sequence().wrapping_add(1));
            return None;
        }
        let sent = match source.publish_slice(sample_time, &self.samples) {
            Ok(s) => s,
            Err(e) => {
                self.said.say(&self.a.name, format!("publishing: {e}"));
                self.misses = self.misses.wrapping_add(1);
                source.set_next_sequence(source.next_sequence().wrapping_add(1));
                return None;
            }
        };
        self.frames = self.frames.wrapping_add(1);
        Some((sent, sample_time))
    }

    /// Takes the server's answers until the one to frame `sent` or
    /// `answer_deadline`; whether that answer came in time.
    fn await_answer(
        &mut self,
        stream: &mut EstimateStream,
        sent: u64,
        sample_time: u64,
        answer_deadline: u64,
    ) -> bool {
        loop {
            let now = monotonic_now_ns();
            let left = Duration::from_nanos(answer_deadline.saturating_sub(now));
            let got = if left.is_zero() {
                stream.try_next()
            } else {
                stream.next_timeout(left)
            };
            match got {
                Ok(Some(frame)) => {
                    let header = *frame.header();
                    let kind = self.link.take(&header, sent, sample_time);
                    if kind == Answer::Stale {
                        continue;
                    }
                    frame.copy_into(&mut self.estimates);
                    drop(frame);
                    if self.mismatch.is_none() {
                        for (i, e) in self.estimates.iter().enumerate() {
                            self.out[i] = axis_out(&self.units[i], e, header.flags, true);
                        }
                    }
                    if kind == Answer::OnTime {
                        self.check_agreement(sent);
                        return true;
                    }
                }
                Ok(None) => return false,
                Err(ClientError::Interrupted) => return false,
                Err(e) => {
                    // Another axis count, ABI version or a malformed frame: not ours to use.
                    self.said.say(&self.a.name, e.to_string());
                    self.link.drop_answers();
                    return false;
                }
            }
            if left.is_zero() {
                return false;
            }
        }
    }

    /// Compares the on-time answer to frame `sent` with the counts: a server
    /// whose speeds disagree is reported, and its estimates not used, until
    /// they agree again.
    fn check_agreement(&mut self, sent: u64) {
        let a = self.a;
        match self.agreement.add(sent, &self.counts, &self.estimates) {
            Verdict::Disagrees { axis, ratio } if self.mismatch.is_none() => {
                let m = format!(
                    "the server's speeds on instance {} are {ratio:.3} × what axis {axis}'s counts say: its period or counts/rev differ from this component's (--period-us {}, --counts-per-rev {}); its estimates are not used",
                    a.instance, a.period_us, a.counts_per_rev[axis]
                );
                self.said.say(&a.name, m.clone());
                self.mismatch = Some(m);
            }
            Verdict::Agrees if self.mismatch.is_some() => {
                eprintln!(
                    "encoder-estimator-hal {}: the server's speeds agree with the counts again",
                    a.name
                );
                self.mismatch = None;
            }
            _ => {}
        }
    }

    /// Writes the estimates, counters and `connected` to the pins after frame
    /// `sent`, saying when the connection comes or goes.
    fn write_pins(&mut self, pins: &Pins<'_>, sent: u64) {
        let a = self.a;
        let connected = self.link.connected(monotonic_now_ns());
        // Valid: the pins hold the answer to this frame or to one of the two before.
        let recent = self.link.newest_sequence().is_some_and(|s| sent - s <= 2);
        for (p, o) in pins.axes.iter().zip(&self.out) {
            p.position.set(o.position);
            p.velocity.set(o.velocity);
            p.acceleration.set(o.acceleration);
            p.status.set(o.status);
            p.valid.set(connected && recent && o.valid);
        }
        pins.frames.set(self.frames);
        pins.misses.set(self.misses);
        if connected != pins.connected.get() {
            if connected {
                self.said.clear();
                eprintln!(
                    "encoder-estimator-hal {}: connected to instance {}",
                    a.name, a.instance
                );
            } else if self.mismatch.is_none() {
                self.said.say(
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
    }
}
