//! `tune`: a client of a running server's `control` service. Exit status 0
//! when done, 1 when the server refused (its reason is printed), 2 when no
//! server answered within `--timeout-ms`.

use crate::cli::TuneArgs;
use anyhow::{Context, anyhow};
use encoder_estimator::ipc::abi::{
    CONTROL_ALL_AXES, CONTROL_BY_NAME, ControlRequest, ControlResponse, DesignSummary,
    control_kind, control_status, get_str, put_str,
};
use encoder_estimator::ipc::client::ClientError;
use encoder_estimator::ipc::qos;
use encoder_estimator::ipc::services::ServiceNames;
use encoder_estimator::rt::control::{EDGE_OFFSETS, open_control_service};
use iceoryx2::prelude::*;
use serde_json::json;
use std::time::{Duration, Instant};

/// A failure of this command with the exit status it means (`main` uses `code`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub(crate) struct Failure {
    /// 1: refused by the server; 2: no server answered.
    pub code: i32,
    message: String,
}

impl core::fmt::Display for Failure {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for Failure {}

/// Refused by the server: exit 1 with its message.
fn refused(message: &str) -> anyhow::Error {
    anyhow::Error::new(Failure {
        code: 1,
        message: format!("refused by the server: {message}"),
    })
}

/// No server: exit 2.
fn no_server(instance: &str, why: &str) -> anyhow::Error {
    anyhow::Error::new(Failure {
        code: 2,
        message: format!(
            "no server answers on instance `{instance}` ({why}); start `encoder-estimator serve --instance {instance}`"
        ),
    })
}

type Client = iceoryx2::port::client::Client<ipc::Service, ControlRequest, (), ControlResponse, ()>;

/// Run `tune`.
pub(crate) fn run(args: &TuneArgs) -> anyhow::Result<()> {
    if let Some(spec) = &args.filter {
        // Before asking the server: it would ignore ff= (it has no true acceleration).
        let parsed = encoder_estimator::filter::FilterSpec::parse(spec)
            .map_err(|e| anyhow!("--filter: {e}"))?;
        encoder_estimator::config::check_server_spec(&parsed)
            .map_err(|e| anyhow!("--filter: {e}"))?;
    }
    if args.timeout_ms == 0 {
        anyhow::bail!("--timeout-ms 0: must be at least 1");
    }
    let instance = &args.instance.instance;
    let names = ServiceNames::new(instance)?;
    let timeout = Duration::from_millis(args.timeout_ms);
    let node = qos::create_node("tune")?;
    let service = match open_control_service(&node, &names, instance) {
        Ok(s) => s,
        Err(ClientError::ServerNotRunning { .. }) => {
            return Err(no_server(instance, "no control service"));
        }
        Err(e) => return Err(e.into()),
    };
    let client = service
        .client_builder()
        .create()
        .map_err(|e| anyhow!("cannot create a client of {}: {e:?}", names.control))?;
    let ask = |req: ControlRequest| request(&client, req, timeout, instance);

    let mut req = ControlRequest::default();
    if let Some(axis) = &args.axis {
        match axis.parse::<u32>() {
            Ok(i) if i < CONTROL_BY_NAME => req.axis_index = i,
            _ => {
                req.axis_index = CONTROL_BY_NAME;
                put_flag(
                    &mut req.axis_name,
                    axis,
                    &format!("--axis {axis}: names are"),
                )?;
            }
        }
    } else if args.all {
        req.axis_index = CONTROL_ALL_AXES;
    }

    if args.show {
        // Each answer's message is "axis I (`NAME`): SPEC": the name comes from there.
        let named = |r: &ControlResponse| {
            let message = get_str(&r.message).unwrap_or("");
            (r.design, axis_name(message), edge_offsets(message))
        };
        req.kind = control_kind::GET_DESIGN;
        let designs = if args.axis.is_some() {
            vec![named(&answered(ask(req)?)?)]
        } else {
            req.axis_index = 0;
            let first = answered(ask(req)?)?;
            let mut all = vec![named(&first)];
            for i in 1..first.axis_count {
                req.axis_index = i;
                all.push(named(&answered(ask(req)?)?));
            }
            all
        };
        if args.json {
            let list: Vec<_> = designs
                .iter()
                .map(|(d, name, learnt)| {
                    let mut o = design_json(d);
                    o["name"] = json!(name);
                    if let Some((offsets, n)) = learnt {
                        o["edge_offsets"] = json!(offsets);
                        o["edge_offset_differences"] = json!(n);
                    }
                    o
                })
                .collect();
            println!("{}", serde_json::to_string(&json!({ "axes": list }))?);
        } else {
            for (d, name, learnt) in &designs {
                println!("{}", design_line(d, name.as_deref()));
                if let Some((q, n)) = learnt {
                    println!(
                        "  edge offsets (counts, boundary mod 4 = 0..3): {:+.4} {:+.4} {:+.4} {:+.4}, from {n} differences",
                        q[0], q[1], q[2], q[3]
                    );
                }
            }
        }
        return Ok(());
    }

    if let Some(spec) = &args.filter {
        req.kind = control_kind::SET_FILTER;
        put_flag(&mut req.spec, spec, "--filter: a spec is")?;
    } else if args.reset {
        req.kind = control_kind::RESET_AXIS;
    } else {
        req.kind = control_kind::RELOAD;
    }
    let r = answered(ask(req)?)?;
    let message = get_str(&r.message).unwrap_or("");
    if args.json {
        let mut o = json!({
            "status": "ok",
            "message": message,
            "axes_changed": r.axes_changed,
            "axis_count": r.axis_count,
        });
        if r.design.has_sslkf_design == 1 || r.design.spec[0] != 0 {
            o["design"] = design_json(&r.design);
        }
        println!("{}", serde_json::to_string(&o)?);
    } else {
        println!("{message}");
    }
    Ok(())
}

/// A flag's text into a fixed request field; a text longer than the field is
/// refused, `what` naming the flag (`"--filter: a spec is"` at most N bytes).
fn put_flag(field: &mut [u8], text: &str, what: &str) -> anyhow::Result<()> {
    if text.len() > field.len() {
        return Err(anyhow!("{what} at most {} bytes", field.len()));
    }
    put_str(field, text);
    Ok(())
}

/// An OK response, or the refusal as this command's error (exit 1).
fn answered(r: ControlResponse) -> anyhow::Result<ControlResponse> {
    if r.status == control_status::OK {
        Ok(r)
    } else {
        Err(refused(get_str(&r.message).unwrap_or("(no message)")))
    }
}

/// Send one request and wait for its response (exit 2 when none comes in time).
fn request(
    client: &Client,
    req: ControlRequest,
    timeout: Duration,
    instance: &str,
) -> anyhow::Result<ControlResponse> {
    let pending = client
        .send_copy(req)
        .map_err(|e| anyhow!("cannot send the request: {e:?}"))?;
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if let Some(response) = pending
            .receive()
            .map_err(|e| anyhow!("cannot receive the response: {e:?}"))
            .context("control service")?
        {
            return Ok(*response.payload());
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    Err(no_server(
        instance,
        &format!("no answer within {} ms", timeout.as_millis()),
    ))
}

fn design_json(d: &DesignSummary) -> serde_json::Value {
    let mut o = json!({
        "axis": d.axis_index,
        "spec": get_str(&d.spec).unwrap_or(""),
    });
    if d.has_sslkf_design == 1 {
        o["g"] = json!(d.gain);
        o["g_star"] = json!(d.gain_scaled);
        o["g_fixed"] = (0..3)
            .map(|k| json!({ "mantissa": d.gain_mantissa[k], "shift": d.gain_shift[k] }))
            .collect();
        o["k_omega"] = json!(d.k_omega);
        o["k_a"] = json!(d.k_a);
        o["poles"] = (0..3)
            .map(|k| json!({ "re": d.poles_re[k], "im": d.poles_im[k] }))
            .collect();
    }
    o
}

/// The axis name in a `get_design` answer's message, "axis I (`NAME`): SPEC".
fn axis_name(message: &str) -> Option<String> {
    let start = message.find("(`")? + 2;
    let len = message[start..].find("`)")?;
    Some(message[start..start + len].to_owned())
}

/// The learnt edge offsets in a `get_design` answer's message, after
/// "; edge offsets ": four numbers (counts) and the differences learnt from.
fn edge_offsets(message: &str) -> Option<([f64; 4], u64)> {
    let tail = &message[message.find(&format!("; {EDGE_OFFSETS} "))? + EDGE_OFFSETS.len() + 3..];
    let words: Vec<&str> = tail.split_whitespace().collect();
    let mut q = [0.0; 4];
    for (v, w) in q.iter_mut().zip(&words) {
        *v = w.parse().ok()?;
    }
    // "... counts from N differences"
    let n = words.get(6)?.parse().ok()?;
    Some((q, n))
}

/// One z-plane pole as text: `0.86` or `0.84±0.11i`.
fn pole(re: f64, im: f64) -> String {
    if im.abs() < 1e-12 {
        format!("{re:.5}")
    } else {
        format!("{re:.5}±{:.5}i", im.abs())
    }
}

fn design_line(d: &DesignSummary, name: Option<&str>) -> String {
    let spec = get_str(&d.spec).unwrap_or("");
    let axis = match name {
        Some(n) => format!("axis {} `{n}`", d.axis_index),
        None => format!("axis {}", d.axis_index),
    };
    if d.has_sslkf_design == 1 {
        // The poles: the real one, then one of the complex pair (its conjugate is implied).
        let mut poles: Vec<String> = vec![pole(d.poles_re[0], d.poles_im[0])];
        for k in 1..3 {
            if d.poles_im[k] >= 0.0 || d.poles_im[k].abs() < 1e-12 {
                poles.push(pole(d.poles_re[k], d.poles_im[k]));
            }
        }
        format!(
            "{axis}: {spec}  g = ({:.5}, {:.3}, {:.0})  kω = {}, ka = {}  g* = {}·2^-{}, {}·2^-{}, {}·2^-{}  poles z = {}",
            d.gain[0],
            d.gain[1],
            d.gain[2],
            d.k_omega,
            d.k_a,
            d.gain_mantissa[0],
            d.gain_shift[0],
            d.gain_mantissa[1],
            d.gain_shift[1],
            d.gain_mantissa[2],
            d.gain_shift[2],
            poles.join(", "),
        )
    } else {
        format!("{axis}: {spec}")
    }
}
