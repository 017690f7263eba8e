//! "After open/create, publish, receive and step make no heap allocation and
//! no syscall beyond iceoryx2's own": the C program `syscalls.c`, built
//! against the installed library, runs against a real `serve` under
//! `strace -k -f`, which records every system call with its stack. Between
//! its markers:
//! - the in-process steps make none at all;
//! - every call of the round trips (publish, wait, step) and of the waits
//!   that time out is made inside iceoryx2 (its innermost frame outside libc
//!   is an `iceoryx2…` function), but for one: the `ppoll` on the
//!   listener's descriptor with which `ee_estimates_wait` blocks, in place of
//!   iceoryx2's `timed_wait` (its `SO_RCVTIMEO` is rounded to whole jiffies;
//!   `src/ipc/client.rs`, `wait_on`).

use std::collections::BTreeMap;
use std::process::Command;

use crate::examples::{C_FLAGS, Installed, have};
use crate::shm::{lockstep_server, server_built};
use crate::util::{InstanceCleanup, PATIENCE, Scratch, unique_instance};
use ee::ipc::client::EstimateStream;

/// One traced system call: its name and the innermost frame of its stack
/// outside the C library and the loader.
#[derive(Debug)]
struct Call {
    name: String,
    line: String,
    frame: Option<String>,
}

/// The calls of `trace` (strace -k -f output) between the write of marker
/// `begin` and the write of `end`.
fn between(trace: &str, begin: &str, end: &str) -> Vec<Call> {
    let mut calls: Vec<Call> = Vec::new();
    let mut on = false;
    for line in trace.lines() {
        if let Some(frame) = line.strip_prefix(" > ") {
            let outside_libc = !(frame.contains("/libc.so") || frame.contains("/ld-linux"));
            if let Some(last) = calls
                .last_mut()
                .filter(|c| c.frame.is_none() && outside_libc)
            {
                last.frame = Some(frame.to_owned());
            }
            continue;
        }
        // "PID name(args) = result"; signals, exits and resumptions are not calls.
        let text = line.split_once(' ').map_or(line, |(_, t)| t).trim_start();
        if text.contains(&format!("\"{begin}\"")) {
            on = true;
            calls.clear();
            continue;
        }
        if text.contains(&format!("\"{end}\"")) {
            return calls;
        }
        if !on || text.starts_with("<...") || text.starts_with("---") || text.starts_with("+++") {
            continue;
        }
        let Some((name, _)) = text.split_once('(') else {
            continue;
        };
        calls.push(Call {
            name: name.to_owned(),
            line: text.to_owned(),
            frame: None,
        });
    }
    panic!("markers {begin} … {end} not both in the trace");
}

/// Whose call it is: iceoryx2's, the wait's own `ppoll`, or neither (the message).
fn foreign(call: &Call) -> Option<String> {
    let frame = call.frame.as_deref().unwrap_or("");
    let in_iceoryx2 = frame.contains("(iceoryx2");
    let the_wait = call.name == "ppoll" && frame.contains("EstimateStream::next_timeout");
    (!(in_iceoryx2 || the_wait)).then(|| format!("{} from {frame}", call.line))
}

fn by_name(calls: &[Call]) -> BTreeMap<&str, usize> {
    let mut counts = BTreeMap::new();
    for c in calls {
        *counts.entry(c.name.as_str()).or_default() += 1;
    }
    counts
}

#[test]
fn publish_receive_and_step_make_no_syscall_beyond_iceoryx2s_works() {
    let Some(sut) = Installed::new() else { return };
    if !(server_built() && have("strace")) {
        return;
    }
    let exe = sut.build("cc", C_FLAGS, "capi/tests/syscalls.c", "syscalls");
    let instance = unique_instance("capi-syscalls");
    let _cleanup = InstanceCleanup::new(&instance);
    let _server = lockstep_server(&instance);
    EstimateStream::new(&instance)
        .unwrap()
        .wait_for_server(PATIENCE)
        .unwrap();
    let dir = Scratch::new("capi-syscalls");
    let trace = dir.path("trace.txt");
    let frames = 300u64;
    let mut strace = Command::new("strace");
    strace
        .args(["-k", "-f", "-qq", "-o"])
        .arg(&trace)
        .arg(&exe)
        .args([instance.as_str(), &frames.to_string()])
        .env("LD_LIBRARY_PATH", sut.prefix.join("lib"));
    let out = strace.output().unwrap();
    let said = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{said}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Every round trip was answered: the loop did what it is traced for.
    assert!(
        said.contains(&format!("answered {0} of {0}", 2 * frames)),
        "{said}"
    );
    let trace = std::fs::read_to_string(&trace).unwrap();
    // strace -k found the stacks (a build without an unwinder prints none).
    assert!(trace.contains(" > "), "strace -k printed no stacks");

    let steps = between(&trace, "ee-steps-begin", "ee-steps-end");
    assert!(steps.is_empty(), "{frames} steps made calls: {steps:#?}");
    let round_trips = between(&trace, "ee-round-trips-begin", "ee-round-trips-end");
    let waits = between(&trace, "ee-waits-begin", "ee-waits-end");
    for (stretch, calls) in [("round trips", &round_trips), ("waits", &waits)] {
        let foreign: Vec<String> = calls.iter().filter_map(foreign).collect();
        assert!(foreign.is_empty(), "{stretch}: {foreign:#?}");
        eprintln!(
            "{stretch}: {} calls {:?}, all iceoryx2's or the wait's ppoll",
            calls.len(),
            by_name(calls)
        );
    }
    // The timed-out waits blocked: 20 of them, one ppoll each at least.
    assert!(by_name(&waits).get("ppoll").copied().unwrap_or(0) >= 20);
}
