//! The control plane: a thread that is not real-time serves the instance's
//! `control` service (iceoryx2 request-response) and SIGHUP.
//!
//! Everything that can fail or allocate happens here: parsing the spec,
//! designing the gains, building the new bank ([`Retune::new`]), re-reading
//! the configuration file. The finished change goes to the loop through a
//! bounded channel the loop only `try_recv`s, at a frame boundary; the loop
//! swaps it in ([`FrameProcessor::apply_retune`](crate::rt::frame::FrameProcessor::apply_retune))
//! and sends the box back with what it replaced inside, to be dropped here.
//! The thread polls both channels (it never blocks on one), so the loop's
//! `try_send` never has a waiter to wake.

use crate::config::{AxisSetup, ServerConfig};
use crate::design::SslkfDesign;
use crate::filter::{AxisConfig, FilterKind, FilterSpec};
use crate::ipc::abi::{
    ABI_VERSION, CONTROL_ALL_AXES, CONTROL_BY_NAME, ControlRequest, ControlResponse, DesignSummary,
    control_kind, control_status, get_str, put_str,
};
use crate::ipc::error::{ClientError, iceoryx};
use crate::ipc::qos;
use crate::ipc::services::ServiceNames;
use crate::rt::frame::Retune;
use crate::rt::reporter::Shared;
use iceoryx2::prelude::*;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, SyncSender, TryRecvError};
use std::time::{Duration, Instant};

/// A change for the loop, prepared here.
#[derive(Debug)]
pub enum Change {
    /// New filters for some axes.
    Retune(Retune),
    /// Re-initialise these axes at their next count.
    Reset(Vec<usize>),
}

/// The `control` service: requests of [`ControlRequest`], responses of [`ControlResponse`].
pub type ControlService = iceoryx2::service::port_factory::request_response::PortFactory<
    ipc::Service,
    ControlRequest,
    (),
    ControlResponse,
    (),
>;

/// Opens (or creates) `encoder-estimator/<instance>/control` with iceoryx2's default
/// What follows the spec in a `GET_DESIGN` answer's message when the axis's
/// filter learns edge offsets: "; edge offsets D0 D1 D2 D3 counts from N
/// differences" (counts, by boundary mod 4; `tune --show` reads them).
pub const EDGE_OFFSETS: &str = "edge offsets";

/// request-response QoS (clients open it the same way).
pub fn control_service(
    node: &Node<ipc::Service>,
    names: &ServiceNames,
) -> Result<ControlService, ClientError> {
    let name =
        ServiceName::new(&names.control).map_err(|e| iceoryx("service name", &names.control, e))?;
    node.service_builder(&name)
        .request_response::<ControlRequest, ControlResponse>()
        .open_or_create()
        .map_err(|e| iceoryx("open_or_create", &names.control, e))
}

/// Opens — never creates — `encoder-estimator/<instance>/control`, as a
/// client does (`tune`, the C library's `ee_control_open`): without a server
/// there is nobody to answer, so a missing service is
/// [`ClientError::ServerNotRunning`].
pub fn open_control_service(
    node: &Node<ipc::Service>,
    names: &ServiceNames,
    instance: &str,
) -> Result<ControlService, ClientError> {
    use iceoryx2::service::builder::request_response::RequestResponseOpenError;
    let name =
        ServiceName::new(&names.control).map_err(|e| iceoryx("service name", &names.control, e))?;
    node.service_builder(&name)
        .request_response::<ControlRequest, ControlResponse>()
        .open()
        .map_err(|e| match e {
            RequestResponseOpenError::DoesNotExist => ClientError::ServerNotRunning {
                instance: instance.to_owned(),
            },
            e => iceoryx("open", &names.control, e),
        })
}

/// How long a request waits for the loop to take its change (the loop looks
/// between frames, and at least once a second without input).
const APPLY_PATIENCE: Duration = Duration::from_secs(3);
/// Poll period of the control thread.
const POLL: Duration = Duration::from_millis(10);

/// What the control thread knows and owns.
pub(crate) struct ControlPlane {
    names: ServiceNames,
    /// The axes as they run now (updated by every applied change).
    current: Vec<AxisSetup>,
    period_s: f64,
    config_path: Option<PathBuf>,
    to_loop: SyncSender<Box<Change>>,
    from_loop: Receiver<Box<Change>>,
    /// What the loop last stored of its filters (the learnt edge offsets).
    learnt: Arc<Shared>,
}

impl ControlPlane {
    pub(crate) fn new(
        names: ServiceNames,
        config: &ServerConfig,
        config_path: Option<PathBuf>,
        to_loop: SyncSender<Box<Change>>,
        from_loop: Receiver<Box<Change>>,
        learnt: Arc<Shared>,
    ) -> Self {
        Self {
            names,
            current: config.axes.clone(),
            period_s: config.period_s,
            config_path,
            to_loop,
            from_loop,
            learnt,
        }
    }

    /// Serve requests and SIGHUP until `done`.
    pub(crate) fn run(mut self, done: &AtomicBool, hup: &AtomicBool) {
        let service = qos::create_server_node("control").and_then(|node| {
            let svc = control_service(&node, &self.names)?;
            let server = svc
                .server_builder()
                .create()
                .map_err(|e| iceoryx("create server", &self.names.control, e))?;
            Ok((node, svc, server))
        });
        let server = match &service {
            Ok((_, _, server)) => Some(server),
            Err(e) => {
                crate::log::emitf!(
                    "warning: no control service (tune will not reach this server): {e}"
                );
                None
            }
        };
        while !done.load(Ordering::Relaxed) {
            if let Some(server) = server {
                while let Ok(Some(active)) = server.receive() {
                    let response = self.handle(&active);
                    let _ = active.send_copy(response);
                }
            }
            if hup.swap(false, Ordering::Relaxed) {
                let r = self.reload();
                match r.status {
                    control_status::OK => crate::log::emitf!("reload (SIGHUP): {}", message(&r)),
                    _ => crate::log::emitf!(
                        "reload (SIGHUP) refused, the running configuration stays: {}",
                        message(&r)
                    ),
                }
            }
            // Drop what the loop gave back (replaced banks) here, off the real-time thread.
            while self.from_loop.try_recv().is_ok() {}
            std::thread::sleep(POLL);
        }
    }

    fn handle(&mut self, req: &ControlRequest) -> ControlResponse {
        if req.abi_version != ABI_VERSION {
            return self.refuse(format!(
                "ABI version mismatch: request v{}, server v{ABI_VERSION}",
                req.abi_version
            ));
        }
        match req.kind {
            control_kind::SET_FILTER => {
                let Some(text) = get_str(&req.spec) else {
                    return self.refuse("the filter spec is not valid UTF-8".into());
                };
                let spec = match FilterSpec::parse(text) {
                    Ok(s) => s,
                    Err(e) => return self.refuse(e.to_string()),
                };
                match self.axes_of(req) {
                    Ok(axes) => self.set_filter(&axes, &spec),
                    Err(m) => self.refuse(m),
                }
            }
            control_kind::GET_DESIGN => match self.axes_of(req) {
                Ok(axes) if axes.len() == 1 => {
                    let a = axes[0];
                    let mut text = format!(
                        "axis {a} (`{}`): {}",
                        self.current[a].name, self.current[a].filter.text
                    );
                    // As the loop stored them last (once a second).
                    if let Some((q, n)) = self.learnt.edge_offsets_of(a) {
                        text += &format!(
                            "; {EDGE_OFFSETS} {:+.4} {:+.4} {:+.4} {:+.4} counts from {n} differences",
                            q[0], q[1], q[2], q[3]
                        );
                    }
                    let mut r = self.ok(text);
                    r.design = self.summary(axes[0]);
                    r
                }
                Ok(_) => self.refuse("get_design takes one axis (by index or name)".into()),
                Err(m) => self.refuse(m),
            },
            control_kind::RESET_AXIS => match self.axes_of(req) {
                Ok(axes) => {
                    let n = axes.len() as u32;
                    match self.hand_over(Change::Reset(axes)) {
                        Ok(()) => {
                            let mut r =
                                self.ok(format!("{n} axis(es) re-initialise at their next count"));
                            r.axes_changed = n;
                            r
                        }
                        Err(m) => self.refuse(m),
                    }
                }
                Err(m) => self.refuse(m),
            },
            control_kind::RELOAD => self.reload(),
            other => self.refuse(format!(
                "unknown request kind {other} (1 set_filter, 2 get_design, 3 reset_axis, 4 reload)"
            )),
        }
    }

    /// The axes a request addresses.
    fn axes_of(&self, req: &ControlRequest) -> Result<Vec<usize>, String> {
        let n = self.current.len();
        match req.axis_index {
            CONTROL_ALL_AXES => Ok((0..n).collect()),
            CONTROL_BY_NAME => {
                let name = get_str(&req.axis_name).ok_or("the axis name is not valid UTF-8")?;
                self.current
                    .iter()
                    .position(|a| a.name == name)
                    .map(|i| vec![i])
                    .ok_or_else(|| format!("no axis named `{name}`"))
            }
            i if (i as usize) < n => Ok(vec![i as usize]),
            i => Err(format!(
                "axis index {i} is out of range: the server has {n} axes (0..{n})"
            )),
        }
    }

    /// Design, build and hand over new filters for `axes`; refused with the
    /// design's reason, in which case nothing changes.
    fn set_filter(&mut self, axes: &[usize], spec: &FilterSpec) -> ControlResponse {
        // A client other than `tune` (Python, C) may send ff=: refuse it
        // rather than drop it silently (a server has no true acceleration).
        if let Err(e) = crate::config::check_server_spec(spec) {
            return self.refuse(format!("{e}; the running filter stays"));
        }
        let spec = spec.clone();
        // One bank per distinct encoder among the axes.
        let mut groups: Vec<(AxisConfig, Vec<usize>)> = Vec::new();
        for &i in axes {
            let axis = self.current[i].axis;
            match groups.iter_mut().find(|(a, _)| *a == axis) {
                Some((_, list)) => list.push(i),
                None => groups.push((axis, vec![i])),
            }
        }
        let mut changes = Vec::with_capacity(groups.len());
        for (axis, list) in groups {
            let first = list[0];
            let retune = spec
                .validate(&axis)
                .and_then(|()| Retune::new(list, self.current.len(), &spec, &axis));
            match retune {
                Ok(r) => changes.push(r),
                Err(e) => {
                    return self.refuse(format!(
                        "axis {first} (`{}`): {e}; the running filter stays",
                        self.current[first].name
                    ));
                }
            }
        }
        for r in changes {
            let list = r.axes().to_vec();
            if let Err(m) = self.hand_over(Change::Retune(r)) {
                return self.refuse(m);
            }
            for i in list {
                self.current[i].filter = spec.clone();
            }
        }
        let mut r = self.ok(if axes.len() == 1 {
            format!(
                "axis {} (`{}`) now runs {}",
                axes[0], self.current[axes[0]].name, spec.text
            )
        } else {
            format!("{} axes now run {}", axes.len(), spec.text)
        });
        r.axes_changed = axes.len() as u32;
        r.design = self.summary(axes[0]);
        r
    }

    /// Give a change to the loop and wait until it has taken it.
    fn hand_over(&mut self, change: Change) -> Result<(), String> {
        let deadline = Instant::now() + APPLY_PATIENCE;
        let mut change = Box::new(change);
        loop {
            match self.to_loop.try_send(change) {
                Ok(()) => break,
                Err(std::sync::mpsc::TrySendError::Full(c)) if Instant::now() < deadline => {
                    change = c;
                    std::thread::sleep(POLL);
                }
                Err(_) => return Err(
                    "the real-time loop is not taking changes (busy or stopping); nothing changed"
                        .into(),
                ),
            }
        }
        while Instant::now() < deadline {
            match self.from_loop.try_recv() {
                Ok(back) => {
                    if let Change::Retune(r) = &*back {
                        if !r.applied() {
                            return Err(
                                "the loop had no room for another bank; nothing changed".into()
                            );
                        }
                    }
                    return Ok(());
                }
                Err(TryRecvError::Empty) => std::thread::sleep(POLL),
                Err(TryRecvError::Disconnected) => break,
            }
        }
        Err("the real-time loop did not take the change in time".into())
    }

    /// Re-read `--config` and apply what changed (a filter or an encoder of an axis).
    fn reload(&mut self) -> ControlResponse {
        let Some(path) = self.config_path.clone() else {
            return self.refuse("the server runs without --config: nothing to reload".into());
        };
        let new = match ServerConfig::from_file(&path) {
            Ok(c) => c,
            Err(e) => return self.refuse(crate::log::chain(&e)),
        };
        if new.axes.len() != self.current.len()
            || new
                .axes
                .iter()
                .zip(&self.current)
                .any(|(a, b)| a.name != b.name)
        {
            return self.refuse(format!(
                "{}: the axes (count, names or order) changed; that needs a restart",
                path.display()
            ));
        }
        if new.period_s != self.period_s {
            return self.refuse(format!(
                "{}: period_us changed; that needs a restart",
                path.display()
            ));
        }
        let changed: Vec<usize> = (0..new.axes.len())
            .filter(|&i| {
                new.axes[i].filter != self.current[i].filter
                    || new.axes[i].axis != self.current[i].axis
            })
            .collect();
        for &i in &changed {
            let setup = &new.axes[i];
            let r = Retune::new(vec![i], self.current.len(), &setup.filter, &setup.axis)
                .map_err(|e| format!("axis {i} (`{}`): {e}", setup.name))
                .and_then(|r| self.hand_over(Change::Retune(r)));
            if let Err(m) = r {
                return self.refuse(m);
            }
            self.current[i] = setup.clone();
        }
        let mut r = self.ok(format!(
            "{}: {} axis(es) changed",
            path.display(),
            changed.len()
        ));
        r.axes_changed = changed.len() as u32;
        r
    }

    fn summary(&self, axis: usize) -> DesignSummary {
        let setup = &self.current[axis];
        let mut d = DesignSummary {
            axis_index: axis as u32,
            ..DesignSummary::default()
        };
        put_str(&mut d.spec, &setup.filter.text);
        if let FilterKind::Sslkf(p) | FilterKind::SslkfF64(p) = &setup.filter.kind {
            if let Ok(design) = SslkfDesign::new(p, &setup.axis) {
                d.has_sslkf_design = 1;
                d.gain = design.gains.g;
                d.gain_scaled = design.g_star;
                for k in 0..3 {
                    d.gain_mantissa[k] = i32::from(design.g_fixed[k].mantissa);
                    d.gain_shift[k] = design.g_fixed[k].shift;
                    d.poles_re[k] = design.gains.poles[k].re;
                    d.poles_im[k] = design.gains.poles[k].im;
                }
                d.k_omega = design.scaling.k_omega;
                d.k_a = design.scaling.k_a;
            }
        }
        d
    }

    fn ok(&self, text: String) -> ControlResponse {
        self.response(control_status::OK, &text)
    }

    fn refuse(&self, text: String) -> ControlResponse {
        self.response(control_status::REFUSED, &text)
    }

    fn response(&self, status: u32, text: &str) -> ControlResponse {
        let mut r = ControlResponse {
            status,
            axis_count: self.current.len() as u32,
            ..ControlResponse::default()
        };
        put_str(&mut r.message, text);
        r
    }
}

fn message(r: &ControlResponse) -> &str {
    get_str(&r.message).unwrap_or("")
}
