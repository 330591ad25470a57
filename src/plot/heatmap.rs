//! Heatmaps of sweep results with a colour bar; missing cells hatched.

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::{
    DEFAULT_SIZE, FONT, PlotError, check_range, draw_err, figure_io, finite_range, fmt_tick,
    pad_range,
};

/// Fill of cells whose value is NaN or infinite ("no data"), under the hatching.
pub const NO_DATA_FILL: RGBColor = RGBColor(224, 224, 224);
const HATCH: RGBColor = RGBColor(140, 140, 140);

/// Values on a rectilinear grid: `values[iy * x.len() + ix]` is the cell centred at
/// (`x[ix]`, `y[iy]`). Cell edges lie halfway between neighbouring grid values.
/// Non-finite values are drawn hatched grey and listed as "no data".
#[derive(Debug, Clone, PartialEq)]
pub struct Heatmap {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub colorbar_label: String,
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    pub values: Vec<f64>,
    /// Colour scale limits; `None`: finite min..max. Values outside are clamped.
    pub value_range: Option<(f64, f64)>,
    /// Print each cell's value in it (readable for grids up to ~20×20).
    pub annotate: bool,
    pub size: (u32, u32),
}

impl Heatmap {
    /// `values` row-major with x varying fastest. Default size [`DEFAULT_SIZE`];
    /// annotation on when the grid has at most 400 cells.
    pub fn new(title: impl Into<String>, x: Vec<f64>, y: Vec<f64>, values: Vec<f64>) -> Self {
        let annotate = x.len() * y.len() <= 400;
        Self {
            title: title.into(),
            x_label: String::new(),
            y_label: String::new(),
            colorbar_label: String::new(),
            x,
            y,
            values,
            value_range: None,
            annotate,
            size: DEFAULT_SIZE,
        }
    }
    pub fn labels(mut self, x_label: impl Into<String>, y_label: impl Into<String>) -> Self {
        self.x_label = x_label.into();
        self.y_label = y_label.into();
        self
    }
    pub fn colorbar_label(mut self, l: impl Into<String>) -> Self {
        self.colorbar_label = l.into();
        self
    }
    pub fn value_range(mut self, lo: f64, hi: f64) -> Self {
        self.value_range = Some((lo, hi));
        self
    }
    pub fn annotate(mut self, on: bool) -> Self {
        self.annotate = on;
        self
    }
    pub fn size(mut self, w: u32, h: u32) -> Self {
        self.size = (w, h);
        self
    }

    fn validate(&self) -> Result<(f64, f64), PlotError> {
        for (name, g) in [("x grid", &self.x), ("y grid", &self.y)] {
            let what = format!("heatmap '{}' {name}", self.title);
            if g.is_empty() {
                return Err(PlotError::Empty { what });
            }
            if let Some(i) = g.iter().position(|v| !v.is_finite()) {
                return Err(PlotError::Invalid {
                    name: what,
                    reason: format!("value {} at index {i} is not finite", g[i]),
                });
            }
            if let Some(i) = (1..g.len()).find(|&i| g[i] <= g[i - 1]) {
                return Err(PlotError::Invalid {
                    name: what,
                    reason: format!("not strictly increasing at index {i}"),
                });
            }
        }
        let n = self.x.len() * self.y.len();
        if self.values.len() != n {
            return Err(PlotError::LengthMismatch {
                what: format!(
                    "heatmap '{}' values ({} x {} grid)",
                    self.title,
                    self.x.len(),
                    self.y.len()
                ),
                expected: n,
                got: self.values.len(),
            });
        }
        match self.value_range {
            Some(r) => {
                check_range("value_range", r)?;
                Ok(r)
            }
            None => {
                let r = finite_range(self.values.iter().copied()).ok_or_else(|| {
                    PlotError::NoFiniteData {
                        what: format!("heatmap '{}' values", self.title),
                    }
                })?;
                Ok(if r.0 < r.1 { r } else { pad_range(r, 0.0) })
            }
        }
    }

    fn draw(&self, root: &DrawingArea<BitMapBackend<'_>, Shift>) -> Result<(), PlotError> {
        let (vlo, vhi) = self.validate()?;
        let xe = edges(&self.x);
        let ye = edges(&self.y);
        let nx = self.x.len();
        let any_missing = self.values.iter().any(|v| !v.is_finite());

        let area = if self.title.is_empty() {
            root.clone()
        } else {
            root.titled(&self.title, (FONT, 26)).map_err(draw_err)?
        };
        let w = area.dim_in_pixel().0;
        let (main, bar) = area.split_horizontally(w.saturating_sub(190));
        let (top, bottom_lab, left_lab) = (14, 56, 90);

        let xk = key_points(&self.x);
        let yk = key_points(&self.y);
        let mut chart = ChartBuilder::on(&main)
            .margin(top)
            .margin_right(20)
            .x_label_area_size(bottom_lab)
            .y_label_area_size(left_lab)
            .build_cartesian_2d(
                GridAxis::new(xe[0], xe[nx], xk),
                GridAxis::new(ye[0], ye[self.y.len()], yk),
            )
            .map_err(draw_err)?;
        let (xspan, yspan) = (min_step(&self.x), min_step(&self.y));
        let xf = move |v: &f64| fmt_tick(*v, 8.0 * xspan);
        let yf = move |v: &f64| fmt_tick(*v, 8.0 * yspan);
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc(self.x_label.as_str())
            .y_desc(self.y_label.as_str())
            .x_label_formatter(&xf)
            .y_label_formatter(&yf)
            .label_style((FONT, 14))
            .axis_desc_style((FONT, 17))
            .draw()
            .map_err(draw_err)?;

        let norm = |v: f64| ((v - vlo) / (vhi - vlo)).clamp(0.0, 1.0);
        let mut hatch_cells = Vec::new();
        let cells = self.values.iter().enumerate().map(|(i, &v)| {
            let (ix, iy) = (i % nx, i / nx);
            let r = [(xe[ix], ye[iy]), (xe[ix + 1], ye[iy + 1])];
            let fill = if v.is_finite() {
                viridis(norm(v))
            } else {
                NO_DATA_FILL
            };
            if !v.is_finite() {
                hatch_cells.push(r);
            }
            Rectangle::new(r, fill.filled())
        });
        chart
            .draw_series(cells.collect::<Vec<_>>())
            .map_err(draw_err)?;
        for r in &hatch_cells {
            let (a, b) = (chart.backend_coord(&r[0]), chart.backend_coord(&r[1]));
            hatch(
                root,
                (a.0.min(b.0), a.0.max(b.0), a.1.min(b.1), a.1.max(b.1)),
            )?;
        }
        if self.annotate {
            let span = vhi - vlo;
            let texts: Vec<_> = self
                .values
                .iter()
                .enumerate()
                .filter(|(_, v)| v.is_finite())
                .map(|(i, &v)| {
                    let (ix, iy) = (i % nx, i / nx);
                    let c = viridis(norm(v));
                    let lum = 0.299 * c.0 as f64 + 0.587 * c.1 as f64 + 0.114 * c.2 as f64;
                    let tc: &'static RGBColor = if lum > 140.0 { &BLACK } else { &WHITE };
                    let style = TextStyle::from((FONT, 12).into_font())
                        .color(tc)
                        .pos(Pos::new(HPos::Center, VPos::Center));
                    Text::new(fmt_tick(v, span / 10.0), (self.x[ix], self.y[iy]), style)
                })
                .collect();
            chart.draw_series(texts).map_err(draw_err)?;
        }
        // Outline of the grid.
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(xe[0], ye[0]), (xe[nx], ye[self.y.len()])],
                BLACK.stroke_width(1),
            )))
            .map_err(draw_err)?;

        draw_colorbar(
            root,
            &bar,
            (vlo, vhi),
            &self.colorbar_label,
            any_missing,
            (top, bottom_lab),
        )
    }
}

figure_io!(Heatmap);

fn draw_colorbar(
    root: &DrawingArea<BitMapBackend<'_>, Shift>,
    bar: &DrawingArea<BitMapBackend<'_>, Shift>,
    (lo, hi): (f64, f64),
    label: &str,
    any_missing: bool,
    (top, bottom_lab): (u32, u32),
) -> Result<(), PlotError> {
    let mut cb = ChartBuilder::on(bar)
        .margin_top(top)
        .margin_bottom(top)
        .margin_left(10)
        .margin_right(10)
        .x_label_area_size(bottom_lab)
        .set_label_area_size(LabelAreaPosition::Right, 100)
        .build_cartesian_2d(0.0..1.0, lo..hi)
        .map_err(draw_err)?;
    let span = hi - lo;
    let yf = move |v: &f64| fmt_tick(*v, span);
    cb.configure_mesh()
        .disable_mesh()
        .disable_x_axis()
        .y_desc(label)
        .y_label_formatter(&yf)
        .label_style((FONT, 14))
        .axis_desc_style((FONT, 17))
        .draw()
        .map_err(draw_err)?;
    let n = 256;
    cb.draw_series((0..n).map(|i| {
        let (a, b) = (i as f64 / n as f64, (i + 1) as f64 / n as f64);
        Rectangle::new(
            [(0.0, lo + a * span), (1.0, lo + b * span)],
            viridis(0.5 * (a + b)).filled(),
        )
    }))
    .map_err(draw_err)?;
    cb.draw_series(std::iter::once(Rectangle::new(
        [(0.0, lo), (1.0, hi)],
        BLACK.stroke_width(1),
    )))
    .map_err(draw_err)?;
    if any_missing {
        // A "no data" swatch in the space below the bar.
        let p = cb.backend_coord(&(0.0, lo));
        let q = cb.backend_coord(&(1.0, lo));
        let (x0, x1) = (p.0.min(q.0), p.0.max(q.0));
        let (y0, y1) = (p.1 + 14, p.1 + 34);
        root.draw(&Rectangle::new([(x0, y0), (x1, y1)], NO_DATA_FILL.filled()))
            .map_err(draw_err)?;
        hatch(root, (x0, x1, y0, y1))?;
        root.draw(&Rectangle::new([(x0, y0), (x1, y1)], BLACK.stroke_width(1)))
            .map_err(draw_err)?;
        root.draw(&Text::new("no data", (x1 + 6, y0 + 2), (FONT, 14)))
            .map_err(draw_err)?;
    }
    Ok(())
}

/// Diagonal hatching inside the pixel rectangle (x0, x1, y0, y1) of the whole image.
fn hatch(
    root: &DrawingArea<BitMapBackend<'_>, Shift>,
    (x0, x1, y0, y1): (i32, i32, i32, i32),
) -> Result<(), PlotError> {
    let step = 8;
    let mut c = x0 + y0 + step / 2;
    while c < x1 + y1 {
        // Line x + y = c clipped to the rectangle.
        let xa = x0.max(c - y1);
        let xb = x1.min(c - y0);
        if xa <= xb {
            root.draw(&PathElement::new(
                vec![(xa, c - xa), (xb, c - xb)],
                HATCH.stroke_width(1),
            ))
            .map_err(draw_err)?;
        }
        c += step;
    }
    Ok(())
}

/// A linear f64 axis whose ticks sit at given values (the grid), thinned to the hint.
struct GridAxis {
    lo: f64,
    hi: f64,
    keys: Vec<f64>,
}

impl GridAxis {
    fn new(lo: f64, hi: f64, keys: Vec<f64>) -> Self {
        Self { lo, hi, keys }
    }
}

impl plotters::coord::ranged1d::Ranged for GridAxis {
    type FormatOption = plotters::coord::ranged1d::DefaultFormatting;
    type ValueType = f64;

    fn map(&self, v: &f64, limit: (i32, i32)) -> i32 {
        let f = (v - self.lo) / (self.hi - self.lo);
        limit.0 + (f * (limit.1 - limit.0) as f64).round() as i32
    }

    fn key_points<H: plotters::coord::ranged1d::KeyPointHint>(&self, hint: H) -> Vec<f64> {
        let max = hint.max_num_points().max(1);
        let k = self.keys.len().div_ceil(max).max(1);
        self.keys.iter().step_by(k).copied().collect()
    }

    fn range(&self) -> std::ops::Range<f64> {
        self.lo..self.hi
    }
}

/// Cell edges: midpoints between grid values, ends extended by half a step.
fn edges(g: &[f64]) -> Vec<f64> {
    let n = g.len();
    if n == 1 {
        let d = if g[0] == 0.0 { 0.5 } else { 0.5 * g[0].abs() };
        return vec![g[0] - d, g[0] + d];
    }
    let mut e = Vec::with_capacity(n + 1);
    e.push(g[0] - 0.5 * (g[1] - g[0]));
    e.extend(g.windows(2).map(|w| 0.5 * (w[0] + w[1])));
    e.push(g[n - 1] + 0.5 * (g[n - 1] - g[n - 2]));
    e
}

/// Smallest grid step (sets tick decimals); for one value, its magnitude or 1.
fn min_step(g: &[f64]) -> f64 {
    if g.len() < 2 {
        return if g[0] == 0.0 { 1.0 } else { g[0].abs() };
    }
    g.windows(2)
        .map(|w| w[1] - w[0])
        .fold(f64::INFINITY, f64::min)
}

/// Axis ticks at grid values: all of them for short grids, else every k-th (≤ 12).
fn key_points(g: &[f64]) -> Vec<f64> {
    let k = g.len().div_ceil(12).max(1);
    g.iter().step_by(k).copied().collect()
}

/// The viridis colour map (matplotlib), piecewise linear through 9 samples; t in [0, 1].
pub fn viridis(t: f64) -> RGBColor {
    const C: [(f64, f64, f64); 9] = [
        (68.0, 1.0, 84.0),
        (71.0, 44.0, 122.0),
        (59.0, 81.0, 139.0),
        (44.0, 113.0, 142.0),
        (33.0, 144.0, 141.0),
        (39.0, 173.0, 129.0),
        (92.0, 200.0, 99.0),
        (170.0, 220.0, 50.0),
        (253.0, 231.0, 37.0),
    ];
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let s = t * 8.0;
    let i = (s.floor() as usize).min(7);
    let f = s - i as f64;
    let (a, b) = (C[i], C[i + 1]);
    let mix = |p: f64, q: f64| (p + f * (q - p)).round() as u8;
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}
