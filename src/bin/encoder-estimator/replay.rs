//! `evaluate --replay FILE`: the filters offline on a recorded `samples`
//! stream (from `record` or `iox2 service record`), with the recorded counts,
//! ă and sample times.
//!
//! Each filter spec gets the server's own [`FrameProcessor`], built as a
//! server builds it for N axes of that filter on the encoder and limits of
//! `--counts-per-rev`, `--omega-max-rpm` and `--accel-max` (by default the
//! paper's drive: what `serve --axes N --period-us T --filter SPEC` runs;
//! otherwise a `serve --config` with those keys on every axis), and sees the
//! frames in recorded order — sequence gaps become extra prediction periods,
//! a new publisher (a change in iceoryx2's system header ids) re-initialises —
//! so its estimates are bit for bit those a live server with that spec
//! published for the same input.
//!
//! There is no ground truth in a recording, so the metrics compare against a
//! zero-lag reference made from the same data: the central difference
//! `(θ(k+W) − θ(k−W)) / (t(k+W) − t(k−W))` of the unwrapped counts over the
//! real sample times (W = [`REFERENCE_HALF_WIDTH`] frames), symmetric and so
//! without lag for motion that is smooth over 2W periods.

// Frames, axes and filters are parallel arrays indexed together (k ± W, k − L).
#![allow(clippy::needless_range_loop)]

use crate::cli::EvaluateArgs;
use crate::plot::Mark;
use anyhow::{Result, bail};
use encoder_estimator::config::{self, AxisSetup};
use encoder_estimator::filter::{AxisConfig, FilterSpec, count_step};
use encoder_estimator::ipc::abi::AxisEstimate;
use encoder_estimator::record::{Recording, SampleFrameRecord};
use encoder_estimator::rt::frame::{FrameProcessor, Outcome};
use std::io::Write;
use std::path::Path;

/// Half width of the reference's central difference, frames.
pub(crate) const REFERENCE_HALF_WIDTH: usize = 25;
/// Largest lag searched, frames.
const MAX_LAG: usize = 200;

/// One filter's estimates for every stepped frame (index into the frames).
struct Replayed {
    spec: FilterSpec,
    /// (frame index, estimates) for each frame the processor stepped.
    outputs: Vec<(usize, Vec<AxisEstimate>)>,
    lost: u64,
    restarts: u64,
}

/// Steps `frames` through a fresh server frame processor for `spec`, every
/// one of the `axes` axes on `drive` (as `serve --config` builds it).
fn replay(
    frames: &[SampleFrameRecord],
    axes: usize,
    drive: &AxisConfig,
    spec: &FilterSpec,
) -> Result<Replayed> {
    config::check_server_spec(spec).map_err(|e| anyhow::anyhow!("--filters {e}"))?;
    let mut p = FrameProcessor::new(&AxisSetup::uniform(axes, *drive, spec))
        .map_err(|e| anyhow::anyhow!("filter `{}`: {}", spec.text, e.source))?;
    let mut outputs = Vec::with_capacity(frames.len());
    let mut origin: Option<&[u8]> = None;
    for (i, f) in frames.iter().enumerate() {
        // As the server: a new publisher is a new source.
        if origin.is_some_and(|o| o != f.origin.as_slice()) {
            p.source_changed();
        }
        origin = Some(&f.origin);
        if let Outcome::Updated { .. } = p.process(&f.header, &f.samples) {
            outputs.push((i, p.estimates().to_vec()));
        }
    }
    let c = *p.counters();
    Ok(Replayed {
        spec: spec.clone(),
        outputs,
        lost: c.lost,
        restarts: c.restarts,
    })
}

#[derive(Debug, serde::Serialize)]
struct ReplayMetrics {
    name: String,
    frames_stepped: usize,
    velocity_noise_rms: f64,
    lag_s: f64,
    velocity_rms_vs_reference: f64,
    velocity_rms_difference_vs_first: f64,
    acceleration_rms_difference_vs_first: f64,
}

/// Runs `evaluate --replay`.
pub(crate) fn run(args: &EvaluateArgs, path: &Path) -> Result<()> {
    let rec = Recording::open(path)?;
    let frames = rec.sample_frames().map_err(|e| {
        anyhow::anyhow!("{}: {e} (replay needs a samples recording)", path.display())
    })?;
    let axes = check_frames(&frames, path)?;
    let period_us = period_of(&frames, args.period_us, path)?;
    let period_s = config::check_period_us(period_us).map_err(crate::cli::flagged)?;
    let drive = crate::evaluate_common::drive(args, period_s)?;
    crate::evaluate_common::check_outputs(args)?;
    if args.json && args.csv.as_deref() == Some(Path::new("-")) {
        bail!("--json conflicts with --csv - (both write to stdout): write the CSV to a file");
    }
    let text = if args.filters.is_empty() {
        "sslkf".to_owned()
    } else {
        args.filters.join(",")
    };
    let specs = FilterSpec::parse_list(&text).map_err(|e| anyhow::anyhow!("--filters: {e}"))?;
    let runs: Vec<Replayed> = specs
        .iter()
        .map(|s| replay(&frames, axes, &drive, s))
        .collect::<Result<_>>()?;

    let n = frames.len();
    let (t, theta) = positions(&frames, axes, f64::from(drive.counts_per_rev));
    let w = REFERENCE_HALF_WIDTH;
    let reference = |a: usize, k: usize| -> Option<f64> {
        if k < w || k + w >= n {
            return None;
        }
        let dt = t[k + w] - t[k - w];
        (dt > 0.0).then(|| (theta[a][k + w] - theta[a][k - w]) / dt)
    };
    let speed = per_frame(&runs, axes, n, |e| e.velocity);
    let accel = per_frame(&runs, axes, n, |e| e.acceleration);
    let startup = (n / 10).max(20).min(n.saturating_sub(1));
    let metrics = measure(&runs, &speed, &accel, &reference, startup, period_s);

    let json = serde_json::json!({
        "replay": path,
        "service": rec.service_name,
        "representation": rec.representation,
        "frames": n,
        "axes": axes,
        "period_us": period_us,
        "duration_s": t.last().copied().unwrap_or(0.0),
        "lost": runs[0].lost,
        "restarts": runs[0].restarts,
        "reference": {"kind": "central difference of the counts", "half_width_frames": w},
        "startup_frames": startup,
        "filters": metrics,
    });
    if args.json {
        println!("{json}");
    } else if args.csv.as_deref() != Some(Path::new("-")) {
        print_table(path, &t, axes, runs[0].lost, &metrics);
    }
    // After the results: a file that cannot be written does not lose them.
    if let Some(csv) = &args.csv {
        write_csv(csv, &frames, &runs, axes, &reference)?;
    }
    if let Some(png) = &args.plot {
        plot(png, path, &t, &runs, &speed, &reference).map_err(|e| {
            anyhow::anyhow!(
                "--plot {}: cannot draw: {}",
                png.display(),
                crate::cli::plain(&e)
            )
        })?;
    }
    Ok(())
}

/// The recording's frames checked for a replay: enough of them for the
/// reference, one axis count throughout, one a server takes. Returns that
/// axis count.
fn check_frames(frames: &[SampleFrameRecord], path: &Path) -> Result<usize> {
    let Some(first) = frames.first() else {
        bail!("{}: no frames recorded", path.display());
    };
    // The reference of frame k needs frames k ± W: a shorter recording has
    // none, and every metric would be NaN.
    let needed = 2 * REFERENCE_HALF_WIDTH + 1;
    if frames.len() < needed {
        bail!(
            "{}: {} frames recorded; the metrics need at least {needed} (the reference speed is a central difference over ±{REFERENCE_HALF_WIDTH} frames)",
            path.display(),
            frames.len()
        );
    }
    let axes = first.header.axis_count as usize;
    if frames.iter().any(|f| f.samples.len() != axes) {
        bail!(
            "{}: the axis count changes within the recording",
            path.display()
        );
    }
    if config::check_axes(axes).is_err() {
        bail!(
            "{}: frames of {axes} axes: a server takes 1 to {}",
            path.display(),
            config::MAX_AXES
        );
    }
    Ok(axes)
}

/// The time of every frame (s, from the first) and the unwrapped position of
/// every axis at it (rad; `[axis][frame]`).
fn positions(
    frames: &[SampleFrameRecord],
    axes: usize,
    counts_per_rev: f64,
) -> (Vec<f64>, Vec<Vec<f64>>) {
    let first = &frames[0];
    let n = frames.len();
    let t: Vec<f64> = frames
        .iter()
        .map(|f| {
            (f.header
                .sample_time_ns
                .wrapping_sub(first.header.sample_time_ns)) as f64
                * 1e-9
        })
        .collect();
    let mut theta = vec![vec![0.0f64; n]; axes];
    for a in 0..axes {
        let mut acc: i64 = i64::from(first.samples[a].count);
        let mut last = first.samples[a].count;
        for (k, f) in frames.iter().enumerate() {
            acc += i64::from(count_step(&mut last, f.samples[a].count));
            theta[a][k] = acc as f64 * core::f64::consts::TAU / counts_per_rev;
        }
    }
    (t, theta)
}

/// Per filter and axis, one output of each frame index (NaN where not stepped).
fn per_frame(
    runs: &[Replayed],
    axes: usize,
    n: usize,
    output: fn(&AxisEstimate) -> f32,
) -> Vec<Vec<Vec<f64>>> {
    runs.iter()
        .map(|r| {
            let mut v = vec![vec![f64::NAN; n]; axes];
            for (i, e) in &r.outputs {
                for a in 0..axes {
                    v[a][*i] = f64::from(output(&e[a]));
                }
            }
            v
        })
        .collect()
}

/// The metrics of every filter from frame `startup` on: `speed` and `accel`
/// are [`per_frame`]'s, `reference(axis, frame)` the reference speed.
fn measure(
    runs: &[Replayed],
    speed: &[Vec<Vec<f64>>],
    accel: &[Vec<Vec<f64>>],
    reference: &dyn Fn(usize, usize) -> Option<f64>,
    startup: usize,
    period_s: f64,
) -> Vec<ReplayMetrics> {
    let axes = speed.first().map_or(0, Vec::len);
    let n = speed.first().and_then(|s| s.first()).map_or(0, Vec::len);
    let rms_at = |f: usize, lag: usize| -> f64 {
        let (mut s, mut c) = (0.0, 0usize);
        for a in 0..axes {
            for k in startup.max(lag)..n {
                if let Some(r) = reference(a, k - lag) {
                    let e = speed[f][a][k];
                    if e.is_finite() {
                        s += (e - r).powi(2);
                        c += 1;
                    }
                }
            }
        }
        if c == 0 {
            f64::NAN
        } else {
            (s / c as f64).sqrt()
        }
    };
    let diff = |x: &[Vec<Vec<f64>>], f: usize| -> f64 {
        let (mut s, mut c) = (0.0, 0usize);
        for a in 0..axes {
            for k in startup..n {
                let d = x[f][a][k] - x[0][a][k];
                if d.is_finite() {
                    s += d * d;
                    c += 1;
                }
            }
        }
        if c == 0 {
            f64::NAN
        } else {
            (s / c as f64).sqrt()
        }
    };
    runs.iter()
        .enumerate()
        .map(|(f, r)| {
            let (lag, noise) = (0..=MAX_LAG.min(startup))
                .map(|l| (l, rms_at(f, l)))
                .filter(|(_, v)| v.is_finite())
                .min_by(|a, b| a.1.total_cmp(&b.1))
                .unwrap_or((0, f64::NAN));
            ReplayMetrics {
                name: r.spec.text.clone(),
                frames_stepped: r.outputs.len(),
                velocity_noise_rms: noise,
                lag_s: lag as f64 * period_s,
                velocity_rms_vs_reference: rms_at(f, 0),
                velocity_rms_difference_vs_first: diff(speed, f),
                acceleration_rms_difference_vs_first: diff(accel, f),
            }
        })
        .collect()
}

/// The summary line and one line per filter (what `--json` does not print).
fn print_table(path: &Path, t: &[f64], axes: usize, lost: u64, metrics: &[ReplayMetrics]) {
    let w = REFERENCE_HALF_WIDTH;
    println!(
        "replay {}: {} frames of {} axes over {:.3} s ({} lost by sequence), reference: central difference over ±{w} frames",
        path.display(),
        t.len(),
        axes,
        t.last().copied().unwrap_or(0.0),
        lost
    );
    println!(
        "{:<28} {:>14} {:>10} {:>14} {:>14}",
        "filter", "noise rad/s", "lag ms", "vs ref rad/s", "vs first rad/s"
    );
    for m in metrics {
        println!(
            "{:<28} {:>14.4} {:>10.3} {:>14.4} {:>14.4}",
            m.name,
            m.velocity_noise_rms,
            m.lag_s * 1e3,
            m.velocity_rms_vs_reference,
            m.velocity_rms_difference_vs_first
        );
    }
}

/// Largest relative difference between `--period-us` and the recording's period.
const PERIOD_TOLERANCE: f64 = 0.01;

/// Frames a run needs for its end-to-end slope to be the recording's period.
const MIN_RUN: usize = 16;

/// [`period_of`]'s estimate from (sequence, sample time ns) pairs, µs.
fn recorded_period_us(frames: &[(u64, u64)]) -> Option<f64> {
    let step = |a: (u64, u64), b: (u64, u64)| -> Option<(u64, u64)> {
        let ds = b.0.checked_sub(a.0).filter(|&d| d > 0)?;
        let dt = b.1.checked_sub(a.1).filter(|&d| d > 0)?;
        Some((ds, dt))
    };
    // The longest run of increasing sequence and sample time.
    let (mut best, mut start) = ((0, 0), 0);
    for i in 1..=frames.len() {
        if i == frames.len() || step(frames[i - 1], frames[i]).is_none() {
            if i - start > best.1 - best.0 {
                best = (start, i);
            }
            start = i;
        }
    }
    if best.1 - best.0 >= MIN_RUN {
        let run = &frames[best.0..best.1];
        let slope = |a: (u64, u64), b: (u64, u64)| step(a, b).map(|(ds, dt)| dt as f64 / ds as f64);
        // A late frame is never early: the least-late frame of the first and
        // of the last quarter (against the end-to-end slope) lie on the schedule.
        let p0 = slope(run[0], run[run.len() - 1])?;
        let late = |f: &(u64, u64)| f.1 as f64 - (f.0 - run[0].0) as f64 * p0;
        let quarter = run.len() / 4;
        let least_late = |part: &[(u64, u64)]| {
            part.iter()
                .copied()
                .min_by(|x, y| late(x).total_cmp(&late(y)))
        };
        let a = least_late(&run[..quarter])?;
        let b = least_late(&run[run.len() - quarter..])?;
        return slope(a, b).map(|p| p / 1e3);
    }
    let mut steps: Vec<f64> = frames
        .windows(2)
        .filter_map(|w| step(w[0], w[1]).map(|(ds, dt)| dt as f64 / ds as f64 / 1e3))
        .collect();
    steps.sort_by(f64::total_cmp);
    steps.get(steps.len() / 2).copied()
}

/// The sampling period of a recording, µs.
///
/// The frames are split into runs where both the sequence and the sample
/// time increase (a source restart or a clock step starts a new run). On the
/// longest run of at least [`MIN_RUN`] frames it is the slope,
/// Δ(sample time) ÷ Δ(sequence), between the least-late frame of its first
/// quarter and that of its last: exact for a source on its schedule, and not
/// fooled by the bunches a starved source sends when it catches up (frames
/// stamped late by a varying amount, never early; the median of per-frame
/// steps is then the bunches' spacing). A shorter recording takes the median
/// of the per-frame steps.
/// A `--period-us` given must agree with it within 1 %.
fn period_of(frames: &[SampleFrameRecord], given: Option<f64>, path: &Path) -> Result<f64> {
    let recorded = recorded_period_us(
        &frames
            .iter()
            .map(|f| (f.header.sequence, f.header.sample_time_ns))
            .collect::<Vec<_>>(),
    );
    match (recorded, given) {
        (Some(r), Some(g)) if !(g.is_finite() && (g - r).abs() <= PERIOD_TOLERANCE * r) => bail!(
            "--period-us {g} contradicts the recording {}, whose sample times are {r:.3} µs apart (omit --period-us: it is taken from the file)",
            path.display()
        ),
        // A given period that agrees is the server's configured one: the
        // recorded steps carry the source's jitter, and a replay with their
        // median would design other gains than the live server did.
        (_, Some(g)) if g.is_finite() && g > 0.0 => Ok(g),
        (Some(r), _) => Ok((r * 1e3).round() / 1e3),
        (None, _) => bail!(
            "{}: too few frames with increasing sample times to tell the period; give --period-us",
            path.display()
        ),
    }
}

/// One row per stepped frame and axis; floats in Rust's shortest round-trip
/// form, so the values read back bit for bit.
fn write_csv(
    path: &Path,
    frames: &[SampleFrameRecord],
    runs: &[Replayed],
    axes: usize,
    reference: &dyn Fn(usize, usize) -> Option<f64>,
) -> Result<()> {
    let mut w = crate::evaluate_common::csv_writer(path)?;
    write_rows(&mut w, frames, runs, axes, reference)
        .map_err(crate::evaluate_common::csv_error(path))
}

fn write_rows(
    w: &mut dyn Write,
    frames: &[SampleFrameRecord],
    runs: &[Replayed],
    axes: usize,
    reference: &dyn Fn(usize, usize) -> Option<f64>,
) -> std::io::Result<()> {
    write!(
        w,
        "k,sequence,sample_time_ns,axis,count,expected_accel,reference_velocity"
    )?;
    for r in runs {
        write!(
            w,
            ",{0}.position,{0}.velocity,{0}.acceleration,{0}.status",
            r.spec.text
        )?;
    }
    writeln!(w)?;
    // Frames stepped by the first filter; every filter steps the same frames
    // (the checks do not depend on the filter).
    let mut cursors = vec![0usize; runs.len()];
    for (k, f) in frames.iter().enumerate() {
        let stepped: Vec<Option<&Vec<AxisEstimate>>> = runs
            .iter()
            .zip(cursors.iter_mut())
            .map(|(r, c)| match r.outputs.get(*c) {
                Some((i, e)) if *i == k => {
                    *c += 1;
                    Some(e)
                }
                _ => None,
            })
            .collect();
        if stepped.iter().all(Option::is_none) {
            continue;
        }
        for a in 0..axes {
            write!(
                w,
                "{k},{},{},{a},{},{},{}",
                f.header.sequence,
                f.header.sample_time_ns,
                f.samples[a].count,
                f.samples[a].expected_accel,
                reference(a, k).map_or(String::new(), |v| v.to_string())
            )?;
            for e in &stepped {
                match e {
                    Some(e) => write!(
                        w,
                        ",{},{},{},{}",
                        e[a].position, e[a].velocity, e[a].acceleration, e[a].status
                    )?,
                    None => write!(w, ",,,,")?,
                }
            }
            writeln!(w)?;
        }
    }
    w.flush()?;
    Ok(())
}

/// Speed of axis 0: the reference and every filter, against time.
fn plot(
    png: &Path,
    source: &Path,
    t: &[f64],
    runs: &[Replayed],
    speed: &[Vec<Vec<f64>>],
    reference: &dyn Fn(usize, usize) -> Option<f64>,
) -> Result<()> {
    use plotters::prelude::*;
    let n = t.len();
    let stride = n.div_ceil(4000).max(1);
    let reference: Vec<(f64, f64)> = (0..n)
        .step_by(stride)
        .filter_map(|k| reference(0, k).map(|v| (t[k] * 1e3, v)))
        .collect();
    let (lo, hi) = reference
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &(_, v)| {
            (a.min(v), b.max(v))
        });
    let (lo, hi) = if lo.is_finite() {
        let m = (0.25 * (hi - lo)).max(1.0);
        (lo - m, hi + m)
    } else {
        (-1.0, 1.0)
    };
    let t_end = t.last().copied().unwrap_or(0.0) * 1e3;
    let root = BitMapBackend::new(png, (1400, 700)).into_drawing_area();
    root.fill(&WHITE)?;
    let root = root.titled(
        &format!("evaluate --replay {}: axis 0 speed", source.display()),
        ("sans-serif", 24),
    )?;
    let mut chart = ChartBuilder::on(&root)
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(80)
        .build_cartesian_2d(0.0..t_end.max(1e-3), lo..hi)?;
    chart
        .configure_mesh()
        .x_desc("time [ms]")
        .y_desc("speed [rad/s]")
        .label_style(("sans-serif", 16))
        .draw()?;
    let colours = crate::plot::PALETTE;
    for (i, r) in runs.iter().enumerate() {
        let c = colours[i % colours.len()];
        let line = chart.draw_series(LineSeries::new(
            (0..n)
                .step_by(stride)
                .filter(|&k| speed[i][0][k].is_finite())
                .map(|k| (t[k] * 1e3, speed[i][0][k].clamp(lo, hi))),
            c.stroke_width(1),
        ))?;
        crate::plot::legend(line, r.spec.text.as_str(), c.stroke_width(2), Mark::Line);
    }
    let line = chart.draw_series(LineSeries::new(reference, BLACK.stroke_width(2)))?;
    crate::plot::legend(
        line,
        "reference (central difference)",
        BLACK.stroke_width(2),
        Mark::Line,
    );
    crate::plot::draw_legend(&mut chart, SeriesLabelPosition::MiddleRight, 16)?;
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 2 ms source that is starved: its wake-ups are late by a varying
    /// amount and it sends what it missed back to back, stamping each frame
    /// when it sends it (as `source` and the examples do).
    fn starved_source(frames: u64) -> Vec<(u64, u64)> {
        let period = 2_000_000u64;
        let mut now = 0u64;
        (0..frames)
            .map(|k| {
                let due = k * period;
                // Every 5th wake-up is 7 ms late; the four after it catch up at once.
                if k % 5 == 0 {
                    now = now.max(due + 7_000_000);
                } else {
                    now = now.max(due) + 5_000;
                }
                (k + 1, now)
            })
            .collect()
    }

    #[test]
    fn recorded_period_of_a_starved_source_is_its_schedule_works() {
        let frames = starved_source(500);
        let r = recorded_period_us(&frames).unwrap();
        assert!((r - 2000.0).abs() < 1e-9, "{r}");
        // The median of the per-frame steps would be the bunches' spacing.
        let mut steps: Vec<f64> = frames
            .windows(2)
            .map(|w| (w[1].1 - w[0].1) as f64 / 1e3)
            .collect();
        steps.sort_by(f64::total_cmp);
        assert!(steps[steps.len() / 2] < 0.9 * 2000.0);
    }

    #[test]
    fn recorded_period_takes_the_longest_run_and_short_ones_their_median_works() {
        // 40 frames at 100 µs, then a restarted source (sequence from 1 again) at 250 µs for 100.
        let mut frames: Vec<(u64, u64)> = (0..40).map(|k| (k + 1, k * 100_000)).collect();
        frames.extend((0..100).map(|k| (k + 1, 10_000_000 + k * 250_000)));
        assert_eq!(recorded_period_us(&frames), Some(250.0));
        // A gap inside a run counts by sequence.
        let gapped: Vec<(u64, u64)> = (0..50u64)
            .filter(|k| k % 7 != 3)
            .map(|k| (k + 1, k * 150_000))
            .collect();
        assert_eq!(recorded_period_us(&gapped), Some(150.0));
        // Too short for a run: the median step.
        let short = [(1, 0), (2, 100_000), (3, 200_000), (4, 900_000)];
        assert_eq!(recorded_period_us(&short), Some(100.0));
        assert_eq!(recorded_period_us(&[(1, 0)]), None);
    }
}
