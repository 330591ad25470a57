//! The PNG figures of one run, in the style of the thesis's figures: output vs
//! reference (with a magnified view of the first samples), s(k) with its
//! quasi-sliding band, u(k) and u_a(k), delays and losses per period.

use std::path::Path;

use plotters::style::RGBColor;

use crate::closedloop::trace::TraceRow;
use crate::plot::{Band, Markers, Panel, PlotError, Series, TimeSeriesFigure};

const RED: RGBColor = RGBColor(200, 40, 40);
const BLUE: RGBColor = RGBColor(30, 90, 200);
const GREEN: RGBColor = RGBColor(30, 150, 60);
const GREY: RGBColor = RGBColor(90, 90, 90);

/// Write `response.png` (y, r, s, u, u_a, delays/losses) into `dir`.
/// `band`: half-width of the theoretical |s| band, if any.
pub fn write_plots(
    dir: &Path,
    title: &str,
    rows: &[TraceRow],
    h: f64,
    band: Option<f64>,
) -> Result<Vec<String>, PlotError> {
    let t: Vec<f64> = rows.iter().map(|r| r.t).collect();
    let col = |f: fn(&TraceRow) -> f64| rows.iter().map(f).collect::<Vec<f64>>();
    let zoom_end = (10.0 * h).min(t.last().copied().unwrap_or(h));
    let mut out = Panel::new("output y(k) and reference r(k)", "y")
        .with(Series::line("y", t.clone(), col(|r| r.y)).color(BLUE))
        .with(
            Series::step("r", t.clone(), col(|r| r.r))
                .color(GREY)
                .dashed(),
        );
    if zoom_end > 0.0 {
        out = out.zoom(0.0, zoom_end);
    }
    let mut s = Panel::new("sliding variable s(k)", "s")
        .with(Series::step("s", t.clone(), col(|r| r.s)).color(BLUE));
    if let Some(b) = band.filter(|b| b.is_finite() && *b > 0.0) {
        s = s.band(Band::symmetric(b, format!("|s| <= {b:.3}")));
    }
    if zoom_end > 0.0 {
        s = s.zoom(0.0, zoom_end);
    }
    let mut u = Panel::new("control u(k) and applied u_a(k)", "u")
        .with(Series::step("u", t.clone(), col(|r| r.u)).color(BLUE))
        .with(Series::step("u_a", t.clone(), col(|r| r.u_a)).color(RED));
    if zoom_end > 0.0 {
        u = u.zoom(0.0, zoom_end);
    }
    let ms = |f: fn(&TraceRow) -> f64| rows.iter().map(f).map(|v| v * 1e3).collect::<Vec<f64>>();
    let lost_sc: Vec<f64> = rows.iter().filter(|r| r.lost_sc > 0).map(|r| r.t).collect();
    let lost_ca: Vec<f64> = rows.iter().filter(|r| r.lost_ca).map(|r| r.t).collect();
    let mut net = Panel::new("network delays per period (lost frames marked)", "ms")
        .with(Series::points("tau_sc", t.clone(), ms(|r| r.tau_sc)).color(BLUE))
        .with(Series::points("tau_ca", t.clone(), ms(|r| r.tau_ca)).color(GREEN))
        .with(
            Series::line(
                "h",
                vec![t[0], *t.last().unwrap_or(&t[0])],
                vec![h * 1e3, h * 1e3],
            )
            .color(GREY)
            .dashed(),
        );
    if !lost_sc.is_empty() {
        net = net.markers(Markers::at_times("sc lost", lost_sc).color(BLUE));
    }
    if !lost_ca.is_empty() {
        net = net.markers(Markers::at_times("ca lost", lost_ca).color(RED));
    }
    let fig = TimeSeriesFigure::new(title)
        .panel(out)
        .panel(s)
        .panel(u)
        .panel(net)
        .size(1400, 1400);
    let p = dir.join("response.png");
    fig.save_png(&p)?;
    Ok(vec![p.display().to_string()])
}
