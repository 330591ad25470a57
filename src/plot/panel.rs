//! The pieces of a time-series panel: series and their styles, bands,
//! markers, the legend's place, and the panel that holds them.

use plotters::prelude::*;

use super::clip::clip_polyline;
use super::{PlotError, check_range, finite_range, pad_range};
/// How a series is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Style {
    /// Straight lines between samples.
    #[default]
    Line,
    /// Stairs: each value held until the next sample (zero-order hold, e.g. u(k)).
    Step,
    /// One dot per sample, no line (e.g. per-period delays).
    Points,
}

/// One named signal.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    pub name: String,
    pub x: Vec<f64>,
    pub y: Vec<f64>,
    pub style: Style,
    /// `None`: next colour of [`PALETTE`](super::PALETTE).
    pub color: Option<RGBColor>,
    pub dashed: bool,
}

impl Series {
    /// A line series.
    pub fn line(name: impl Into<String>, x: Vec<f64>, y: Vec<f64>) -> Self {
        Self {
            name: name.into(),
            x,
            y,
            style: Style::Line,
            color: None,
            dashed: false,
        }
    }
    /// A stairs series (held values).
    pub fn step(name: impl Into<String>, x: Vec<f64>, y: Vec<f64>) -> Self {
        Self {
            style: Style::Step,
            ..Self::line(name, x, y)
        }
    }
    /// A point series.
    pub fn points(name: impl Into<String>, x: Vec<f64>, y: Vec<f64>) -> Self {
        Self {
            style: Style::Points,
            ..Self::line(name, x, y)
        }
    }
    /// Sets the colour.
    pub fn color(mut self, c: RGBColor) -> Self {
        self.color = Some(c);
        self
    }
    /// Draws the line dashed (e.g. a reference).
    pub fn dashed(mut self) -> Self {
        self.dashed = true;
        self
    }

    pub(crate) fn validate(&self, ctx: &str) -> Result<(), PlotError> {
        let what = format!("{ctx}series '{}'", self.name);
        if self.x.is_empty() {
            return Err(PlotError::Empty { what });
        }
        if self.x.len() != self.y.len() {
            return Err(PlotError::LengthMismatch {
                what: format!("{what} y"),
                expected: self.x.len(),
                got: self.y.len(),
            });
        }
        if !self.finite_points().any(|_| true) {
            return Err(PlotError::NoFiniteData { what });
        }
        Ok(())
    }

    pub(crate) fn finite_points(&self) -> impl Iterator<Item = (f64, f64)> + '_ {
        self.x
            .iter()
            .zip(&self.y)
            .map(|(&x, &y)| (x, y))
            .filter(|(x, y)| x.is_finite() && y.is_finite())
    }

    /// Runs of consecutive finite points, as polyline vertices for the style (stairs
    /// get the extra corner vertices).
    pub(super) fn runs(&self) -> Vec<Vec<(f64, f64)>> {
        let mut out = Vec::new();
        let mut cur: Vec<(f64, f64)> = Vec::new();
        for (&x, &y) in self.x.iter().zip(&self.y) {
            if !(x.is_finite() && y.is_finite()) {
                if !cur.is_empty() {
                    out.push(std::mem::take(&mut cur));
                }
                continue;
            }
            if let (Style::Step, Some(&(_, py))) = (self.style, cur.last()) {
                cur.push((x, py));
            }
            cur.push((x, y));
        }
        if !cur.is_empty() {
            out.push(cur);
        }
        out
    }

    /// What is visible inside `rect` = (x0, x1, y0, y1): polylines clipped exactly to
    /// the rectangle (plotters would clamp out-of-range vertices onto the border), or
    /// for [`Style::Points`] the points inside, one per run.
    pub(crate) fn clipped(&self, rect: (f64, f64, f64, f64)) -> Vec<Vec<(f64, f64)>> {
        let (x0, x1, y0, y1) = rect;
        if self.style == Style::Points {
            let pts: Vec<(f64, f64)> = self
                .finite_points()
                .filter(|&(x, y)| x >= x0 && x <= x1 && y >= y0 && y <= y1)
                .collect();
            return if pts.is_empty() {
                Vec::new()
            } else {
                vec![pts]
            };
        }
        self.runs()
            .iter()
            .flat_map(|r| clip_polyline(r, rect))
            .collect()
    }
}

/// A shaded horizontal band lo ≤ y ≤ hi across the panel (e.g. |s| ≤ δ).
#[derive(Debug, Clone, PartialEq)]
pub struct Band {
    pub lo: f64,
    pub hi: f64,
    pub label: String,
    pub color: RGBColor,
}

impl Band {
    /// −half ≤ y ≤ half.
    pub fn symmetric(half: f64, label: impl Into<String>) -> Self {
        Self {
            lo: -half.abs(),
            hi: half.abs(),
            label: label.into(),
            color: RGBColor(44, 160, 44),
        }
    }
    /// lo ≤ y ≤ hi.
    pub fn new(lo: f64, hi: f64, label: impl Into<String>) -> Self {
        Self {
            lo,
            hi,
            label: label.into(),
            color: RGBColor(44, 160, 44),
        }
    }
}

/// Event marks: crosses at (x, y), or, without y, triangles along the panel's bottom
/// edge (e.g. the periods whose frame was lost).
#[derive(Debug, Clone, PartialEq)]
pub struct Markers {
    pub name: String,
    pub x: Vec<f64>,
    pub y: Option<Vec<f64>>,
    pub color: RGBColor,
}

impl Markers {
    /// Marks at times `x` along the bottom edge.
    pub fn at_times(name: impl Into<String>, x: Vec<f64>) -> Self {
        Self {
            name: name.into(),
            x,
            y: None,
            color: RGBColor(214, 39, 40),
        }
    }
    /// Crosses at points (x, y).
    pub fn at_points(name: impl Into<String>, x: Vec<f64>, y: Vec<f64>) -> Self {
        Self {
            name: name.into(),
            x,
            y: Some(y),
            color: RGBColor(214, 39, 40),
        }
    }
    /// Sets the colour.
    pub fn color(mut self, c: RGBColor) -> Self {
        self.color = c;
        self
    }
}

/// Where a panel puts its legend.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Legend {
    #[default]
    UpperRight,
    LowerRight,
    UpperLeft,
    LowerLeft,
    /// No legend.
    Hidden,
}

/// One panel of a [`TimeSeriesFigure`](super::TimeSeriesFigure).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Panel {
    pub title: String,
    pub y_label: String,
    pub series: Vec<Series>,
    pub band: Option<Band>,
    pub markers: Vec<Markers>,
    /// Fixed y range; `None`: fitted to the data, the band and the markers.
    pub y_range: Option<(f64, f64)>,
    /// If set, a magnified view of this x range is drawn to the right of the panel.
    pub zoom: Option<(f64, f64)>,
    pub legend: Legend,
}

impl Panel {
    pub fn new(title: impl Into<String>, y_label: impl Into<String>) -> Self {
        Self {
            title: title.into(),
            y_label: y_label.into(),
            ..Default::default()
        }
    }
    /// Adds a series.
    pub fn with(mut self, s: Series) -> Self {
        self.series.push(s);
        self
    }
    /// Sets the shaded band.
    pub fn band(mut self, b: Band) -> Self {
        self.band = Some(b);
        self
    }
    /// Adds markers.
    pub fn markers(mut self, m: Markers) -> Self {
        self.markers.push(m);
        self
    }
    /// Fixes the y range.
    pub fn y_range(mut self, lo: f64, hi: f64) -> Self {
        self.y_range = Some((lo, hi));
        self
    }
    /// Moves or hides the legend.
    pub fn legend(mut self, l: Legend) -> Self {
        self.legend = l;
        self
    }
    /// Adds a magnified view of x0 ≤ t ≤ x1 (e.g. the first samples).
    pub fn zoom(mut self, x0: f64, x1: f64) -> Self {
        self.zoom = Some((x0, x1));
        self
    }

    pub(super) fn validate(&self, i: usize) -> Result<(), PlotError> {
        let ctx = format!("panel {i} '{}': ", self.title);
        if self.series.is_empty() {
            return Err(PlotError::Empty {
                what: format!("{ctx}series list"),
            });
        }
        for s in &self.series {
            s.validate(&ctx)?;
        }
        for m in &self.markers {
            if let Some(y) = m.y.as_ref().filter(|y| y.len() != m.x.len()) {
                return Err(PlotError::LengthMismatch {
                    what: format!("{ctx}markers '{}' y", m.name),
                    expected: m.x.len(),
                    got: y.len(),
                });
            }
        }
        if let Some(b) = &self.band {
            check_range(&format!("{ctx}band"), (b.lo, b.hi))?;
        }
        if let Some(r) = self.y_range {
            check_range(&format!("{ctx}y_range"), r)?;
        }
        if let Some(r) = self.zoom {
            check_range(&format!("{ctx}zoom"), r)?;
        }
        Ok(())
    }

    /// y range over data with x inside `xr`, the band and point markers.
    pub(super) fn fit_y(&self, xr: (f64, f64)) -> (f64, f64) {
        if let Some(r) = self.y_range {
            return r;
        }
        let inside = |x: f64| x >= xr.0 && x <= xr.1;
        let rect = (xr.0, xr.1, f64::NEG_INFINITY, f64::INFINITY);
        let data = self
            .series
            .iter()
            .flat_map(|s| s.clipped(rect))
            .flatten()
            .map(|p| p.1);
        let marks = self
            .markers
            .iter()
            .filter_map(|m| m.y.as_ref().map(|y| m.x.iter().zip(y)))
            .flatten()
            .filter(|(x, _)| inside(**x))
            .map(|(_, y)| *y);
        let band = self.band.iter().flat_map(|b| [b.lo, b.hi]);
        let r = finite_range(data.chain(marks).chain(band))
            // Nothing inside the window (e.g. a zoom before the first sample): all data.
            .or_else(|| {
                finite_range(
                    self.series
                        .iter()
                        .flat_map(|s| s.finite_points())
                        .map(|p| p.1),
                )
            })
            .unwrap_or((-1.0, 1.0));
        pad_range(r, 0.06)
    }
}
