//! `evaluate`: run filters on a simulated motion profile with exact encoder
//! quantisation, and report speed and acceleration errors, lag and noise
//! (see [`cli::EVALUATE_METRICS`]), a per-sample CSV and a plot.

use crate::cli::{self, ProfileName};
use crate::evaluate_common::{check_outputs, csv_error, csv_writer, drive};
use crate::plot::Mark;
use anyhow::{Context, Result, bail};
use core::f64::consts::TAU;
use encoder_estimator::encoder::{EdgeTracker, Profile, Simulation};
use encoder_estimator::filter::{AxisConfig, AxisEstimate, BatchEstimator, FilterSpec};
use std::io::{IsTerminal, Write};
use std::path::Path;
use std::time::Instant;

/// `--period-us` when not given (the paper's drive).
pub(crate) const DEFAULT_PERIOD_US: f64 = 150.0;
/// Largest lag searched, periods.
const MAX_LAG: usize = 200;
/// Points per plotted series at most (the series are decimated to this).
const PLOT_POINTS: usize = 4000;

/// The validated run.
struct Setup {
    profile: Profile,
    axis: AxisConfig,
    samples: u64,
    specs: Vec<FilterSpec>,
}

/// Metrics of one filter, SI.
#[derive(Debug, Clone, serde::Serialize)]
struct FilterMetrics {
    name: String,
    velocity_rms_error: f64,
    velocity_max_error: f64,
    velocity_noise_rms: f64,
    lag_s: f64,
    acceleration_rms_error: f64,
}

/// Runs `evaluate`.
pub fn run(args: &cli::EvaluateArgs) -> Result<()> {
    if let Some(file) = &args.replay {
        return crate::replay::run(args, file);
    }
    if args.json && args.csv.as_deref() == Some(Path::new("-")) {
        bail!("--json conflicts with --csv - (both write to stdout): write the CSV to a file");
    }
    let setup = validate(args)?;
    check_outputs(args)?;
    let n = usize::try_from(setup.samples).context("--samples does not fit in memory")?;
    let mut banks: Vec<Box<dyn BatchEstimator>> = setup
        .specs
        .iter()
        .map(|s| {
            s.build(&setup.axis, 1)
                .map_err(|e| anyhow::anyhow!("filter `{}`: {e}", s.text))
        })
        .collect::<Result<_>>()?;

    // Truth and estimates, index 0 = sample 1: the metrics need every sample.
    let Some(mut series) = series(n, banks.len()) else {
        bail!(
            "cannot hold {n} samples in memory (about {} for the series); use fewer --samples or a shorter --duration-ms",
            gib(series_bytes(n, banks.len()))
        );
    };
    let (started, simulated_s) = simulate(args, &setup, &mut banks, &mut series)?;
    let (true_omega, true_alpha, est_omega, est_alpha) = series;

    let skip = startup_window(n);
    let metrics: Vec<FilterMetrics> = setup
        .specs
        .iter()
        .enumerate()
        .map(|(i, s)| {
            measure(
                &s.text,
                &true_omega,
                &true_alpha,
                &est_omega[i],
                &est_alpha[i],
                skip,
                setup.axis.period_s,
            )
        })
        .collect();
    let elapsed_s = started.elapsed().as_secs_f64();

    // The results first: a plot that cannot be written does not lose them.
    let profile = args.profile.name();
    if args.json {
        let json = serde_json::json!({
            "profile": profile,
            "samples": setup.samples,
            "period_s": setup.axis.period_s,
            "counts_per_rev": setup.axis.counts_per_rev,
            "encoder": args.encoder.json(),
            "startup_samples": skip,
            "elapsed_s": elapsed_s,
            "filters": metrics,
        });
        println!("{json}");
    } else if args.csv.as_deref() != Some(Path::new("-")) {
        print_table(&profile, &setup, &metrics, skip, simulated_s, elapsed_s);
    }

    if let Some(path) = &args.plot {
        plot(
            path,
            args,
            &setup,
            &true_omega,
            &true_alpha,
            &est_omega,
            &est_alpha,
        )
        .map_err(|e| {
            anyhow::anyhow!("--plot {}: cannot draw: {}", path.display(), cli::plain(&e))
        })?;
    }
    Ok(())
}

/// Steps every filter of `banks` through the simulated encoder sample by
/// sample, filling `series` and writing the `--csv` rows as it goes. Returns
/// when the stepping started and how long it took, s.
fn simulate(
    args: &cli::EvaluateArgs,
    setup: &Setup,
    banks: &mut [Box<dyn BatchEstimator>],
    series: &mut Series,
) -> Result<(Instant, f64)> {
    let (true_omega, true_alpha, est_omega, est_alpha) = series;
    let sim = Simulation {
        profile: setup.profile,
        counts_per_rev: setup.axis.counts_per_rev,
        period_s: setup.axis.period_s,
    };
    let csv_to_stdout = args.csv.as_deref() == Some(Path::new("-"));
    let csv_path = args.csv.as_deref().unwrap_or(Path::new("-"));
    let csv_err = csv_error(csv_path);
    let mut csv = args.csv.as_deref().map(csv_writer).transpose()?;
    if let Some(w) = csv.as_mut() {
        write!(w, "k,t,true_position,true_velocity,true_acceleration,count").map_err(&csv_err)?;
        for s in &setup.specs {
            write!(w, ",{0}.velocity,{0}.acceleration", s.text).map_err(&csv_err)?;
        }
        writeln!(w).map_err(&csv_err)?;
    }

    let mut edges = EdgeTracker::with_errors(sim, args.edge_clock_mhz, args.encoder.errors()?, 1)?;
    let first = edges.next(0).0;
    for b in banks.iter_mut() {
        b.reset_axis(0, first.count as i32);
    }
    let ff: Vec<f64> = setup.specs.iter().map(|s| s.ff).collect();
    let progress = progress_bar(setup.samples, csv_to_stdout);
    let started = Instant::now();
    let mut out = [AxisEstimate::default()];
    for k in 1..=setup.samples {
        let (s, edge_age) = edges.next(k);
        true_omega.push(s.truth.omega);
        true_alpha.push(s.truth.alpha);
        let count = [s.count as i32];
        if let Some(w) = csv.as_mut() {
            write!(
                w,
                "{k},{},{},{},{},{}",
                s.t, s.truth.theta, s.truth.omega, s.truth.alpha, s.count
            )
            .map_err(&csv_err)?;
        }
        for (i, b) in banks.iter_mut().enumerate() {
            b.step(&count, &[(ff[i] * s.truth.alpha) as f32], &[edge_age], 1);
            b.write(&mut out, &[]);
            est_omega[i].push(out[0].velocity);
            est_alpha[i].push(out[0].acceleration);
            if let Some(w) = csv.as_mut() {
                write!(w, ",{},{}", out[0].velocity, out[0].acceleration).map_err(&csv_err)?;
            }
        }
        if let Some(w) = csv.as_mut() {
            writeln!(w).map_err(&csv_err)?;
        }
        if k % 8192 == 0 {
            progress.set_position(k);
        }
    }
    if let Some(w) = csv.as_mut() {
        w.flush().map_err(&csv_err)?;
    }
    drop(csv);
    let simulated_s = started.elapsed().as_secs_f64();
    progress.finish_and_clear();
    Ok((started, simulated_s))
}

/// The per-sample series of a run: true speed and acceleration, and each
/// filter's estimates of them.
type Series = (Vec<f64>, Vec<f64>, Vec<Vec<f32>>, Vec<Vec<f32>>);

/// Empty [`Series`] with room for `n` samples of `filters` filters, or `None`
/// when that memory cannot be had (reserved fallibly: a run too long for
/// this machine is refused, never aborted).
fn series(n: usize, filters: usize) -> Option<Series> {
    fn room<T>(n: usize) -> Option<Vec<T>> {
        let mut v = Vec::new();
        v.try_reserve_exact(n).ok()?;
        Some(v)
    }
    let estimates = || (0..filters).map(|_| room(n)).collect::<Option<Vec<_>>>();
    Some((room(n)?, room(n)?, estimates()?, estimates()?))
}

/// Bytes of the [`Series`] of `n` samples and `filters` filters.
fn series_bytes(n: usize, filters: usize) -> u128 {
    let per_sample = 2 * size_of::<f64>() + 2 * filters * size_of::<f32>();
    n as u128 * per_sample as u128
}

/// `bytes` in GiB, for a message.
fn gib(bytes: u128) -> String {
    let g = bytes as f64 / f64::from(1u32 << 30);
    if g < 10.0 {
        format!("{g:.1} GiB")
    } else {
        format!("{g:.0} GiB")
    }
}

/// Check every argument; a one-line error names the problem.
fn validate(args: &cli::EvaluateArgs) -> Result<Setup> {
    let period_us = args.period_us.unwrap_or(DEFAULT_PERIOD_US);
    if !(period_us.is_finite() && period_us > 0.0) {
        bail!("--period-us must be a finite number > 0, got {period_us}");
    }
    let period_s = period_us / 1e6;
    let axis = drive(args, period_s)?;
    if !(args.edge_clock_mhz.is_finite() && args.edge_clock_mhz >= 0.0) {
        bail!(
            "--edge-clock-mhz must be a finite number >= 0, got {}",
            args.edge_clock_mhz
        );
    }
    if !args.speed_rpm.is_finite() {
        bail!("--speed-rpm must be finite, got {}", args.speed_rpm);
    }
    let samples = match args.samples {
        Some(0) => bail!("--samples must be at least 1, got 0"),
        Some(n) => n,
        None => {
            if !(args.duration_ms.is_finite() && args.duration_ms > 0.0) {
                bail!(
                    "--duration-ms must be a finite number > 0, got {}",
                    args.duration_ms
                );
            }
            let n = (args.duration_ms * 1e-3 / period_s).round();
            if n < 1.0 {
                bail!(
                    "--duration-ms {} is shorter than one period ({} µs)",
                    args.duration_ms,
                    period_us
                );
            }
            if n > 1e10 {
                bail!(
                    "--duration-ms {} gives more than 10^10 samples",
                    args.duration_ms
                );
            }
            n as u64
        }
    };
    let duration_s = samples as f64 * period_s;
    let accel_needed = matches!(
        args.profile,
        ProfileName::Ramp | ProfileName::Trapezoid | ProfileName::SpeedChange
    );
    if accel_needed && !(args.accel.is_finite() && args.accel > 0.0) {
        bail!(
            "--accel must be a finite number > 0 for this profile, got {}",
            args.accel
        );
    }
    args.profile.check_frequency(args.freq_hz)?;
    if args.profile == ProfileName::SpeedChange && !args.from_rpm.is_finite() {
        bail!("--from-rpm must be finite, got {}", args.from_rpm);
    }
    let profile = args.profile.profile(&cli::Motion {
        speed_rpm: args.speed_rpm,
        from_rpm: args.from_rpm,
        accel: args.accel,
        freq_hz: args.freq_hz,
        scale: 1.0,
        duration_s,
        period_s,
    });
    let peak = profile.max_speed(duration_s);
    if peak > axis.omega_max {
        bail!(
            "the profile reaches {:.1} r/min, above --omega-max-rpm {}",
            peak * 60.0 / TAU,
            args.omega_max_rpm
        );
    }
    let text = if args.filters.is_empty() {
        FilterSpec::DEFAULT_SET.to_owned()
    } else {
        args.filters.join(",")
    };
    let specs = FilterSpec::parse_list(&text).map_err(|e| anyhow::anyhow!("--filters: {e}"))?;
    Ok(Setup {
        profile,
        axis,
        samples,
        specs,
    })
}

/// Samples excluded at the start: 10 % of the run, at least 20, at most N − 1.
fn startup_window(n: usize) -> usize {
    (n / 10).max(20).min(n.saturating_sub(1))
}

/// The metrics of one filter over samples `skip..` (index 0 = sample 1).
fn measure(
    name: &str,
    true_omega: &[f64],
    true_alpha: &[f64],
    est_omega: &[f32],
    est_alpha: &[f32],
    skip: usize,
    period_s: f64,
) -> FilterMetrics {
    let window = skip..true_omega.len();
    let count = window.len().max(1) as f64;
    let mut sq = 0.0;
    let mut max: f64 = 0.0;
    let mut sq_a = 0.0;
    for k in window.clone() {
        let e = f64::from(est_omega[k]) - true_omega[k];
        sq += e * e;
        max = max.max(e.abs());
        let ea = f64::from(est_alpha[k]) - true_alpha[k];
        sq_a += ea * ea;
    }
    // Lag: the same sample set for every shift, so the start-up window bounds it.
    let mut best = (0usize, sq);
    for lag in 1..=MAX_LAG.min(skip) {
        let s: f64 = window
            .clone()
            .map(|k| {
                let e = f64::from(est_omega[k]) - true_omega[k - lag];
                e * e
            })
            .sum();
        if s < best.1 {
            best = (lag, s);
        }
    }
    FilterMetrics {
        name: name.to_owned(),
        velocity_rms_error: (sq / count).sqrt(),
        velocity_max_error: max,
        velocity_noise_rms: (best.1 / count).sqrt(),
        lag_s: best.0 as f64 * period_s,
        acceleration_rms_error: (sq_a / count).sqrt(),
    }
}

/// A progress bar on stderr when both stdout and stderr are terminals (and stdout carries no CSV).
fn progress_bar(samples: u64, csv_to_stdout: bool) -> indicatif::ProgressBar {
    let on_terminal =
        std::io::stdout().is_terminal() && std::io::stderr().is_terminal() && !csv_to_stdout;
    if !on_terminal || samples < 100_000 {
        return indicatif::ProgressBar::hidden();
    }
    let bar = indicatif::ProgressBar::new(samples);
    if let Ok(style) =
        indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} samples ({eta} left)")
    {
        bar.set_style(style);
    }
    bar
}

fn print_table(
    profile: &str,
    setup: &Setup,
    metrics: &[FilterMetrics],
    skip: usize,
    simulated_s: f64,
    elapsed_s: f64,
) {
    println!(
        "profile {profile}, {} samples at T = {} µs, {} counts/rev (first {skip} samples excluded)",
        setup.samples,
        setup.axis.period_s * 1e6,
        setup.axis.counts_per_rev
    );
    let width = metrics
        .iter()
        .map(|m| m.name.len())
        .max()
        .unwrap_or(6)
        .max(6);
    println!(
        "{:<width$}  {:>16}  {:>16}  {:>16}  {:>10}  {:>18}",
        "filter",
        "vel rms [rad/s]",
        "vel max [rad/s]",
        "noise [rad/s]",
        "lag [ms]",
        "acc rms [rad/s²]"
    );
    for m in metrics {
        println!(
            "{:<width$}  {:>16.5}  {:>16.5}  {:>16.5}  {:>10.3}  {:>18.2}",
            m.name,
            m.velocity_rms_error,
            m.velocity_max_error,
            m.velocity_noise_rms,
            m.lag_s * 1e3,
            m.acceleration_rms_error
        );
    }
    println!(
        "{} samples × {} filters simulated in {simulated_s:.3} s ({elapsed_s:.3} s with metrics)",
        setup.samples,
        metrics.len()
    );
}

/// One plot panel: axis label, truth, one estimate series per filter.
/// and the margin around the truth as a fraction of its peak (acceleration
/// estimates are far noisier than speed estimates).
type Panel<'a> = (&'a str, &'a [f64], &'a [Vec<f32>], f64);

/// Two panels, speed and acceleration against time, truth and every filter.
fn plot(
    path: &Path,
    args: &cli::EvaluateArgs,
    setup: &Setup,
    true_omega: &[f64],
    true_alpha: &[f64],
    est_omega: &[Vec<f32>],
    est_alpha: &[Vec<f32>],
) -> Result<()> {
    use plotters::prelude::*;
    let t_ms = |i: usize| (i + 1) as f64 * setup.axis.period_s * 1e3;
    let n = true_omega.len();
    let stride = n.div_ceil(PLOT_POINTS).max(1);
    let idx: Vec<usize> = (0..n).step_by(stride).collect();
    let t_end = t_ms(n.saturating_sub(1));
    let colours = crate::plot::PALETTE;
    let root = BitMapBackend::new(path, (1400, 1000)).into_drawing_area();
    root.fill(&WHITE)?;
    let caption = format!(
        "evaluate --profile {}: {} counts/rev, T = {} µs, {} samples",
        args.profile.name(),
        setup.axis.counts_per_rev,
        setup.axis.period_s * 1e6,
        setup.samples
    );
    let root = root.titled(&caption, ("sans-serif", 26))?;
    let panels = root.split_evenly((2, 1));
    let series: [Panel<'_>; 2] = [
        ("speed [rad/s]", true_omega, est_omega, 0.1),
        ("acceleration [rad/s²]", true_alpha, est_alpha, 1.5),
    ];
    for (panel, (label, truth, est, peak_margin)) in panels.iter().zip(series) {
        // The range follows the truth with a margin, so one filter's start-up
        // spike does not flatten every curve.
        let (lo, hi) = truth
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
                (a.min(x), b.max(x))
            });
        let span = (hi - lo).max(1e-9);
        let margin = (0.25 * span)
            .max(peak_margin * hi.abs().max(lo.abs()))
            .max(1.0);
        let (lo, hi) = (lo - margin, hi + margin);
        let mut chart = ChartBuilder::on(panel)
            .margin(15)
            .x_label_area_size(45)
            .y_label_area_size(80)
            .build_cartesian_2d(0.0..t_end, lo..hi)?;
        chart
            .configure_mesh()
            .x_desc("time [ms]")
            .y_desc(label)
            .light_line_style(RGBColor(238, 238, 238))
            .label_style(("sans-serif", 16))
            .axis_desc_style(("sans-serif", 18))
            .draw()?;
        for (i, (spec, e)) in setup.specs.iter().zip(est).enumerate() {
            let c = colours[i % colours.len()];
            let line = chart.draw_series(LineSeries::new(
                idx.iter()
                    .map(|&k| (t_ms(k), f64::from(e[k]).clamp(lo, hi))),
                c.stroke_width(1),
            ))?;
            crate::plot::legend(line, spec.text.as_str(), c.stroke_width(2), Mark::Line);
        }
        let line = chart.draw_series(LineSeries::new(
            idx.iter().map(|&k| (t_ms(k), truth[k])),
            BLACK.stroke_width(2),
        ))?;
        crate::plot::legend(line, "true", BLACK.stroke_width(2), Mark::Line);
        crate::plot::draw_legend(&mut chart, SeriesLabelPosition::UpperLeft, 15)?;
    }
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn startup_window_is_ten_percent_at_least_20() {
        assert_eq!(startup_window(10), 9);
        assert_eq!(startup_window(100), 20);
        assert_eq!(startup_window(1000), 100);
    }

    #[test]
    fn series_beyond_memory_is_refused_not_aborted_works() {
        // Two f64 truths and, per filter, two f32 estimates a sample.
        assert_eq!(series_bytes(100_000_000, 1), 2_400_000_000);
        assert_eq!(series_bytes(1000, 3), 40_000);
        assert_eq!(gib(2_400_000_000), "2.2 GiB");
        assert_eq!(gib(80 << 30), "80 GiB");
        assert!(series(usize::MAX, 1).is_none());
        assert!(series(usize::MAX / 4, 0).is_none());
        let (a, b, c, d) = series(10, 2).unwrap();
        assert!(a.capacity() >= 10 && b.capacity() >= 10);
        assert_eq!((c.len(), d.len()), (2, 2));
    }

    #[test]
    fn measure_finds_a_known_lag() {
        // The estimate is the truth delayed by 7 periods plus ±0.1 alternating noise.
        let truth: Vec<f64> = (0..1000).map(|k| k as f64 * 0.01).collect();
        let est: Vec<f32> = (0..1000)
            .map(|k| {
                let d = if k >= 7 { truth[k - 7] } else { 0.0 };
                (d + if k % 2 == 0 { 0.1 } else { -0.1 }) as f32
            })
            .collect();
        let zeros = vec![0.0f32; 1000];
        let m = measure("x", &truth, &vec![0.0; 1000], &est, &zeros, 100, 1e-3);
        assert!((m.lag_s - 7e-3).abs() < 1e-12);
        assert!((m.velocity_noise_rms - 0.1).abs() < 1e-3);
        assert!((m.velocity_rms_error - (0.07f64 * 0.07 + 0.01).sqrt()).abs() < 1e-3);
    }
}
