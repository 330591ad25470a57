//! Drawing one panel of a time-series figure: axes, band, series, markers, legend (shared
//! with the distribution figures).

use plotters::coord::Shift;
use plotters::prelude::*;

use super::panel::{Legend, Panel, Style};
use super::{FONT, PlotError, draw_err, fmt_tick};

#[allow(clippy::too_many_arguments)]
pub(crate) fn draw_panel(
    area: &DrawingArea<BitMapBackend<'_>, Shift>,
    p: &Panel,
    colors: &[RGBColor],
    xr: (f64, f64),
    (title, title_size): (&str, u32),
    x_label: &str,
    bottom: bool,
    legend: bool,
) -> Result<(), PlotError> {
    let yr = p.fit_y(xr);
    let mut chart = ChartBuilder::on(area)
        .caption(title, (FONT, title_size))
        .margin(8)
        .margin_right(16)
        .x_label_area_size(if bottom { 48 } else { 28 })
        .y_label_area_size(84)
        .build_cartesian_2d(xr.0..xr.1, yr.0..yr.1)
        .map_err(draw_err)?;
    let (xspan, yspan) = (xr.1 - xr.0, yr.1 - yr.0);
    let xf = move |v: &f64| fmt_tick(*v, xspan);
    let yf = move |v: &f64| fmt_tick(*v, yspan);
    let mut mesh = chart.configure_mesh();
    mesh.x_labels(10)
        .y_labels(6)
        .x_label_formatter(&xf)
        .y_label_formatter(&yf)
        .y_desc(p.y_label.as_str())
        .label_style((FONT, 14))
        .axis_desc_style((FONT, 16))
        .light_line_style(RGBColor(244, 244, 244))
        .bold_line_style(RGBColor(205, 205, 205));
    if bottom {
        mesh.x_desc(x_label);
    }
    mesh.draw().map_err(draw_err)?;

    if let Some(b) = &p.band {
        let c = b.color;
        let (lo, hi) = (b.lo.max(yr.0), b.hi.min(yr.1));
        if lo < hi {
            let ann = chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(xr.0, lo), (xr.1, hi)],
                    c.mix(0.18).filled(),
                )))
                .map_err(draw_err)?;
            if !b.label.is_empty() {
                ann.label(b.label.as_str()).legend(move |(x, y)| {
                    Rectangle::new([(x, y - 6), (x + 20, y + 6)], c.mix(0.3).filled())
                });
            }
            for v in [b.lo, b.hi] {
                if v >= yr.0 && v <= yr.1 {
                    chart
                        .draw_series(DashedLineSeries::new(
                            [(xr.0, v), (xr.1, v)],
                            6,
                            4,
                            c.mix(0.8).stroke_width(1),
                        ))
                        .map_err(draw_err)?;
                }
            }
        }
    }

    for (s, &c) in p.series.iter().zip(colors) {
        let style = c.stroke_width(2);
        let mut labelled = false;
        for seg in s.clipped((xr.0, xr.1, yr.0, yr.1)) {
            let ann = match (s.style, s.dashed) {
                (Style::Points, _) => chart
                    .draw_series(seg.into_iter().map(|pt| Circle::new(pt, 3, c.filled())))
                    .map_err(draw_err)?,
                (_, true) => chart
                    .draw_series(DashedLineSeries::new(seg, 8, 5, style))
                    .map_err(draw_err)?,
                (_, false) => chart
                    .draw_series(LineSeries::new(seg, style))
                    .map_err(draw_err)?,
            };
            if !labelled && !s.name.is_empty() {
                labelled = true;
                if s.style == Style::Points {
                    ann.label(s.name.as_str())
                        .legend(move |(x, y)| Circle::new((x + 10, y), 4, c.filled()));
                } else {
                    ann.label(s.name.as_str()).legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(3))
                    });
                }
            }
        }
    }

    for m in &p.markers {
        let c = m.color;
        let inside = |x: f64| x.is_finite() && x >= xr.0 && x <= xr.1;
        let ann = match &m.y {
            Some(y) => {
                let pts: Vec<(f64, f64)> =
                    m.x.iter()
                        .zip(y)
                        .map(|(&x, &y)| (x, y))
                        .filter(|&(x, y)| inside(x) && y >= yr.0 && y <= yr.1)
                        .collect();
                chart
                    .draw_series(
                        pts.into_iter()
                            .map(|pt| Cross::new(pt, 5, c.stroke_width(2))),
                    )
                    .map_err(draw_err)?
            }
            None => {
                let y0 = yr.0 + 0.04 * (yr.1 - yr.0);
                let pts: Vec<(f64, f64)> =
                    m.x.iter()
                        .copied()
                        .filter(|&x| inside(x))
                        .map(|x| (x, y0))
                        .collect();
                chart
                    .draw_series(
                        pts.into_iter()
                            .map(|pt| TriangleMarker::new(pt, 6, c.filled())),
                    )
                    .map_err(draw_err)?
            }
        };
        if !m.name.is_empty() {
            if m.y.is_some() {
                ann.label(m.name.as_str())
                    .legend(move |(x, y)| Cross::new((x + 10, y), 5, c.stroke_width(2)));
            } else {
                ann.label(m.name.as_str())
                    .legend(move |(x, y)| TriangleMarker::new((x + 10, y), 6, c.filled()));
            }
        }
    }

    let has_labels = p.series.iter().any(|s| !s.name.is_empty())
        || p.band.as_ref().is_some_and(|b| !b.label.is_empty())
        || p.markers.iter().any(|m| !m.name.is_empty());
    let pos = match p.legend {
        Legend::UpperRight => Some(SeriesLabelPosition::UpperRight),
        Legend::LowerRight => Some(SeriesLabelPosition::LowerRight),
        Legend::UpperLeft => Some(SeriesLabelPosition::UpperLeft),
        Legend::LowerLeft => Some(SeriesLabelPosition::LowerLeft),
        Legend::Hidden => None,
    };
    if let (true, true, Some(pos)) = (legend, has_labels, pos) {
        chart
            .configure_series_labels()
            .position(pos)
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(160, 160, 160))
            .label_font((FONT, 15))
            .draw()
            .map_err(draw_err)?;
    }
    Ok(())
}
