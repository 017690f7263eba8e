//! What the PNG plots (`evaluate --plot`, `evaluate --replay --plot`, `bench
//! --plot`) draw alike: the palette, the legend marks and the legend box.

use plotters::chart::{ChartContext, SeriesAnno, SeriesLabelPosition};
use plotters::coord::CoordTranslate;
use plotters::drawing::DrawingAreaErrorKind;
use plotters::element::{DashedPathElement, IntoDynElement, PathElement};
use plotters::prelude::*;

/// The line colours, one per filter, in order (matplotlib's tab10).
pub const PALETTE: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// How a legend entry marks its series: as the series is drawn, a short
/// solid or dashed line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mark {
    /// A solid line.
    Line,
    /// A dashed line.
    Dashed,
}

/// Names a drawn series in the legend, marked by a short line of `mark` in `style`.
pub fn legend<'a, DB: DrawingBackend + 'a>(
    series: &mut SeriesAnno<'a, DB>,
    label: impl Into<String>,
    style: ShapeStyle,
    mark: Mark,
) {
    series.label(label).legend(move |(x, y)| {
        let ends = [(x, y), (x + 20, y)];
        match mark {
            Mark::Line => PathElement::new(ends, style).into_dyn(),
            Mark::Dashed => DashedPathElement::new(ends, 5, 3, style).into_dyn(),
        }
    });
}

/// Draws the legend box at `position`: framed, on translucent white, in `font_px` text.
pub fn draw_legend<'a, DB: DrawingBackend + 'a, CT: CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
    position: SeriesLabelPosition,
    font_px: u32,
) -> Result<(), DrawingAreaErrorKind<DB::ErrorType>> {
    chart
        .configure_series_labels()
        .position(position)
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", font_px))
        .draw()
}
