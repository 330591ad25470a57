//! The demo's comparison figures: bus run against the simulation, and the
//! measured delays against the configured ones.

use std::path::{Path, PathBuf};

use plotters::style::RGBColor;

use crate::closedloop::trace::TraceRow;
use crate::plot::{Band, HistSeries, Histogram, Panel, PlotError, Series, TimeSeriesFigure};

const RED: RGBColor = RGBColor(200, 40, 40);
const BLUE: RGBColor = RGBColor(30, 90, 200);
const GREEN: RGBColor = RGBColor(30, 150, 60);
const GREY: RGBColor = RGBColor(90, 90, 90);
const ORANGE: RGBColor = RGBColor(230, 130, 20);

fn col(rows: &[TraceRow], f: fn(&TraceRow) -> f64) -> Vec<f64> {
    rows.iter().map(f).collect()
}

/// `compare.png`: y (bus, sim, r), s (bus, sim), u and u_a (bus) with u (sim), Δy.
pub fn write_compare(
    path: &Path,
    title: &str,
    bus: &[TraceRow],
    sim: &[TraceRow],
    band: Option<f64>,
) -> Result<PathBuf, PlotError> {
    let tb = col(bus, |r| r.t);
    let ts = col(sim, |r| r.t);
    let y = Panel::new("output y: bus run vs offline simulation", "y")
        .with(Series::line("y (bus)", tb.clone(), col(bus, |r| r.y)).color(BLUE))
        .with(
            Series::line("y (sim)", ts.clone(), col(sim, |r| r.y))
                .color(ORANGE)
                .dashed(),
        )
        .with(
            Series::step("r", tb.clone(), col(bus, |r| r.r))
                .color(GREY)
                .dashed(),
        );
    let mut s = Panel::new("sliding variable s(k)", "s")
        .with(Series::step("s (bus)", tb.clone(), col(bus, |r| r.s)).color(BLUE))
        .with(
            Series::step("s (sim)", ts.clone(), col(sim, |r| r.s))
                .color(ORANGE)
                .dashed(),
        );
    if let Some(b) = band.filter(|b| b.is_finite() && *b > 0.0) {
        s = s.band(Band::symmetric(b, format!("|s| <= {b:.3}")));
    }
    let u = Panel::new("control u(k) and applied u_a(k)", "u")
        .with(Series::step("u (bus)", tb.clone(), col(bus, |r| r.u)).color(BLUE))
        .with(Series::step("u_a (bus)", tb.clone(), col(bus, |r| r.u_a)).color(RED))
        .with(
            Series::step("u (sim)", ts.clone(), col(sim, |r| r.u))
                .color(ORANGE)
                .dashed(),
        );
    let by_k: std::collections::HashMap<u64, f64> = sim.iter().map(|r| (r.k, r.y)).collect();
    let (mut tk, mut dy) = (Vec::new(), Vec::new());
    for r in bus {
        if let Some(ys) = by_k.get(&r.k) {
            tk.push(r.t);
            dy.push(r.y - ys);
        }
    }
    let mut d = Panel::new("difference y(bus) - y(sim)", "dy");
    if !tk.is_empty() {
        d = d.with(Series::line("dy", tk, dy).color(GREEN));
    }
    // Magnify the transient: from just before the reference first changes
    // (or the start) over the next 20 periods.
    let h = (tb.get(1).copied().unwrap_or(0.03) - tb.first().copied().unwrap_or(0.0)).max(1e-6);
    let t_step = bus
        .windows(2)
        .find(|w| w[1].r != w[0].r)
        .map_or(0.0, |w| w[1].t);
    let (z0, z1) = ((t_step - 2.0 * h).max(0.0), t_step + 20.0 * h);
    let fig = TimeSeriesFigure::new(title)
        .panel(y.zoom(z0, z1))
        .panel(s.zoom(z0, z1))
        .panel(u.zoom(z0, z1))
        .panel(d)
        .size(1400, 1400);
    let p = path.to_path_buf();
    fig.save_png(&p)?;
    Ok(p)
}

/// `delays.png`: histograms of the measured τsc and τca (ms) with the configured values.
pub fn write_delays(
    path: &Path,
    title: &str,
    tau_sc: &[f64],
    tau_ca: &[f64],
    configured_sc: Option<f64>,
    configured_ca: Option<f64>,
) -> Result<PathBuf, PlotError> {
    let ms = |v: &[f64]| {
        v.iter()
            .filter(|x| x.is_finite())
            .map(|x| x * 1e3)
            .collect::<Vec<f64>>()
    };
    let mut hist = Histogram::new(title, "delay (ms)")
        .with(HistSeries::new("tau_sc measured by the controller", ms(tau_sc)).color(BLUE))
        .with(HistSeries::new("tau_ca measured by the actuator", ms(tau_ca)).color(GREEN))
        .bins(60)
        .size(1200, 700);
    match (configured_sc, configured_ca) {
        (Some(s), Some(c)) if (s - c).abs() <= 1e-12 => {
            hist = hist.vline(
                format!("configured tau_sc = tau_ca = {:.2} ms", c * 1e3),
                c * 1e3,
            )
        }
        (s, c) => {
            if let Some(s) = s {
                hist = hist.vline(format!("configured tau_sc {:.2} ms", s * 1e3), s * 1e3);
            }
            if let Some(c) = c {
                hist = hist.vline(format!("configured tau_ca {:.2} ms", c * 1e3), c * 1e3);
            }
        }
    }
    let p = path.to_path_buf();
    hist.save_png(&p)?;
    Ok(p)
}
