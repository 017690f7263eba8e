//! The percentile-distribution plot of server and floor (`bench --plot`).

use super::*;
use crate::plot::Mark;

/// (1/(1−percentile), µs) points of a `.hgrm` file.
pub(super) fn read_hgrm(path: &Path) -> Vec<(f64, f64)> {
    let Ok(text) = std::fs::read_to_string(path) else {
        return Vec::new();
    };
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .filter_map(|l| {
            let c: Vec<f64> = l
                .split_whitespace()
                .map(|v| v.parse::<f64>())
                .collect::<Result<_, _>>()
                .ok()?;
            (c.len() == 4 && c[3].is_finite() && c[0] > 0.0).then(|| (c[3], c[0]))
        })
        .collect()
}

pub(super) fn plot(path: &Path, r: &Report, hist_root: &Path) -> anyhow::Result<()> {
    use plotters::prelude::*;
    let colours = [
        RGBColor(31, 119, 180),
        RGBColor(214, 39, 40),
        RGBColor(44, 160, 44),
    ];
    let mut series = Vec::new();
    for m in &r.modes {
        for (what, dir) in [("server", "subscriber"), ("floor", "floor")] {
            let pts = read_hgrm(&hist_root.join(m.wait).join(dir).join("delivery.hgrm"));
            if !pts.is_empty() {
                series.push((m.wait, what, pts));
            }
        }
    }
    if series.is_empty() {
        bail!("nothing was measured");
    }
    let x_max = 1e5f64;
    let (lo, hi) = series
        .iter()
        .flat_map(|(_, _, p)| p.iter().map(|&(_, v)| v))
        .fold((f64::INFINITY, 0.0f64), |(a, b), v| (a.min(v), b.max(v)));
    let (lo, hi) = ((lo * 0.7).max(0.01), hi * 1.5);
    let root = BitMapBackend::new(path, (1400, 900)).into_drawing_area();
    root.fill(&WHITE)?;
    let caption = format!(
        "encoder-estimator bench: delivery latency, {} axes, T = {} µs, filter {} — {} ({} CPUs)",
        r.axes, r.period_us, r.filter, r.machine, r.cpus
    );
    let root = root.titled(&caption, ("sans-serif", 22))?;
    let mut chart = ChartBuilder::on(&root)
        .margin(20)
        .margin_right(60)
        .x_label_area_size(50)
        .y_label_area_size(80)
        .build_cartesian_2d(
            (1.0f64..x_max)
                .log_scale()
                .with_key_points(vec![2.0, 10.0, 100.0, 1000.0, 10000.0, 100000.0]),
            (lo..hi).log_scale(),
        )?;
    chart
        .configure_mesh()
        .x_desc("percentile")
        .y_desc("delivery latency [µs]")
        .x_label_formatter(&|x| {
            let p = 100.0 * (1.0 - 1.0 / x);
            match p {
                p if (p - 50.0).abs() < 1e-6 => "50 %".to_owned(),
                p if (p - 90.0).abs() < 1e-6 => "90 %".to_owned(),
                p if (p - 99.0).abs() < 1e-6 => "99 %".to_owned(),
                p if (p - 99.9).abs() < 1e-6 => "99.9 %".to_owned(),
                p if (p - 99.99).abs() < 1e-6 => "99.99 %".to_owned(),
                p => format!("{p:.3} %"),
            }
        })
        .y_label_formatter(&|y| {
            if *y >= 10.0 {
                format!("{y:.0}")
            } else {
                format!("{y:.1}")
            }
        })
        .light_line_style(RGBColor(235, 235, 235))
        .label_style(("sans-serif", 16))
        .axis_desc_style(("sans-serif", 18))
        .draw()?;
    // Budget line.
    let budget = r.modes.first().map_or(0.0, |m| m.budget_ns as f64 / 1e3);
    if budget > lo && budget < hi {
        let style = BLACK.mix(0.6).stroke_width(1);
        let line = chart.draw_series(DashedLineSeries::new(
            [(1.0, budget), (x_max, budget)],
            8,
            6,
            style,
        ))?;
        crate::plot::legend(line, format!("budget {budget} µs"), style, Mark::Dashed);
    }
    for (wait, what, pts) in &series {
        let i = r.modes.iter().position(|m| m.wait == *wait).unwrap_or(0);
        let c = colours[i % colours.len()];
        let pts: Vec<(f64, f64)> = pts
            .iter()
            .map(|&(x, y)| (x.min(x_max), y.clamp(lo, hi)))
            .collect();
        let label = format!("{wait} {what}");
        if *what == "server" {
            let line = chart.draw_series(LineSeries::new(pts, c.stroke_width(3)))?;
            crate::plot::legend(line, label, c.stroke_width(3), Mark::Line);
        } else {
            let style = c.stroke_width(2);
            let line = chart.draw_series(DashedLineSeries::new(pts, 6, 4, style))?;
            crate::plot::legend(line, label, style, Mark::Dashed);
        }
    }
    crate::plot::draw_legend(&mut chart, SeriesLabelPosition::UpperLeft, 16)?;
    root.present()?;
    Ok(())
}
