//! Distributions: overlaid histograms and x–y scatter (e.g. measured vs configured delay).

use plotters::coord::Shift;
use plotters::prelude::*;

use super::panel::{Legend, Panel, Series};
use super::panel_draw::draw_panel;
use super::{
    DEFAULT_SIZE, FONT, PALETTE, PlotError, check_range, draw_err, figure_io, finite_range,
    fmt_tick, pad_range,
};

/// One sample set of a [`Histogram`].
#[derive(Debug, Clone, PartialEq)]
pub struct HistSeries {
    pub name: String,
    pub values: Vec<f64>,
    pub color: Option<RGBColor>,
}

impl HistSeries {
    pub fn new(name: impl Into<String>, values: Vec<f64>) -> Self {
        Self {
            name: name.into(),
            values,
            color: None,
        }
    }
    pub fn color(mut self, c: RGBColor) -> Self {
        self.color = Some(c);
        self
    }
}

/// Overlaid histograms on shared bins, with optional vertical reference lines
/// (e.g. the configured mean delay, or h). Non-finite values are skipped and counted
/// in the legend, as are values outside a fixed `range`.
#[derive(Debug, Clone, PartialEq)]
pub struct Histogram {
    pub title: String,
    pub x_label: String,
    pub series: Vec<HistSeries>,
    /// Number of equal-width bins (default 40).
    pub bins: usize,
    /// Bin range; `None`: finite min..max of all series.
    pub range: Option<(f64, f64)>,
    /// Plot the fraction of each series per bin instead of counts (default true, so
    /// sets of different sizes compare).
    pub fraction: bool,
    /// Vertical reference lines (label, x).
    pub vlines: Vec<(String, f64)>,
    pub size: (u32, u32),
}

impl Histogram {
    pub fn new(title: impl Into<String>, x_label: impl Into<String>) -> Self {
        Self {
            title: title.into(),
            x_label: x_label.into(),
            series: Vec::new(),
            bins: 40,
            range: None,
            fraction: true,
            vlines: Vec::new(),
            size: DEFAULT_SIZE,
        }
    }
    pub fn with(mut self, s: HistSeries) -> Self {
        self.series.push(s);
        self
    }
    pub fn bins(mut self, n: usize) -> Self {
        self.bins = n;
        self
    }
    pub fn range(mut self, lo: f64, hi: f64) -> Self {
        self.range = Some((lo, hi));
        self
    }
    pub fn counts(mut self) -> Self {
        self.fraction = false;
        self
    }
    pub fn vline(mut self, label: impl Into<String>, x: f64) -> Self {
        self.vlines.push((label.into(), x));
        self
    }
    pub fn size(mut self, w: u32, h: u32) -> Self {
        self.size = (w, h);
        self
    }

    /// Bin heights per series (counts or fractions of the series' finite values),
    /// with the bin range; values equal to the upper edge go in the last bin.
    pub fn binned(&self) -> Result<(f64, f64, Vec<Vec<f64>>), PlotError> {
        if self.series.is_empty() {
            return Err(PlotError::Empty {
                what: format!("histogram '{}' series list", self.title),
            });
        }
        if !(1..=10_000).contains(&self.bins) {
            return Err(PlotError::Invalid {
                name: "bins".into(),
                reason: format!("{} must be 1..=10000", self.bins),
            });
        }
        for s in &self.series {
            let what = format!("histogram series '{}'", s.name);
            if s.values.is_empty() {
                return Err(PlotError::Empty { what });
            }
            if !s.values.iter().any(|v| v.is_finite()) {
                return Err(PlotError::NoFiniteData { what });
            }
        }
        let (lo, hi) = match self.range {
            Some(r) => {
                check_range("histogram range", r)?;
                r
            }
            None => {
                let r = finite_range(self.series.iter().flat_map(|s| s.values.iter().copied()))
                    .ok_or_else(|| PlotError::NoFiniteData {
                        what: "histogram values".into(),
                    })?;
                if r.0 < r.1 { r } else { pad_range(r, 0.0) }
            }
        };
        let w = (hi - lo) / self.bins as f64;
        let heights = self
            .series
            .iter()
            .map(|s| {
                let mut h = vec![0.0; self.bins];
                let finite = s.values.iter().filter(|v| v.is_finite()).count() as f64;
                for &v in s
                    .values
                    .iter()
                    .filter(|v| v.is_finite() && **v >= lo && **v <= hi)
                {
                    let i = (((v - lo) / w) as usize).min(self.bins - 1);
                    h[i] += 1.0;
                }
                if self.fraction {
                    h.iter_mut().for_each(|c| *c /= finite);
                }
                h
            })
            .collect();
        Ok((lo, hi, heights))
    }

    fn draw(&self, root: &DrawingArea<BitMapBackend<'_>, Shift>) -> Result<(), PlotError> {
        let (lo, hi, heights) = self.binned()?;
        for (name, x) in &self.vlines {
            if !x.is_finite() {
                return Err(PlotError::Invalid {
                    name: format!("vline '{name}'"),
                    reason: format!("x = {x} is not finite"),
                });
            }
        }
        let xr = pad_range(
            finite_range([lo, hi].into_iter().chain(self.vlines.iter().map(|v| v.1)))
                .unwrap_or((lo, hi)),
            0.03,
        );
        let top = heights.iter().flatten().copied().fold(0.0_f64, f64::max);
        let yr = (0.0, if top > 0.0 { top * 1.12 } else { 1.0 });
        let mut chart = ChartBuilder::on(root)
            .caption(&self.title, (FONT, 26))
            .margin(16)
            .x_label_area_size(56)
            .y_label_area_size(90)
            .build_cartesian_2d(xr.0..xr.1, yr.0..yr.1)
            .map_err(draw_err)?;
        let (xs, ys) = (xr.1 - xr.0, yr.1 - yr.0);
        let xf = move |v: &f64| fmt_tick(*v, xs);
        let yf = move |v: &f64| fmt_tick(*v, ys);
        chart
            .configure_mesh()
            .x_desc(self.x_label.as_str())
            .y_desc(if self.fraction {
                "fraction of samples"
            } else {
                "count"
            })
            .x_label_formatter(&xf)
            .y_label_formatter(&yf)
            .label_style((FONT, 14))
            .axis_desc_style((FONT, 17))
            .light_line_style(RGBColor(244, 244, 244))
            .bold_line_style(RGBColor(205, 205, 205))
            .draw()
            .map_err(draw_err)?;
        let w = (hi - lo) / self.bins as f64;
        for (i, (s, h)) in self.series.iter().zip(&heights).enumerate() {
            let c = s.color.unwrap_or(PALETTE[i % PALETTE.len()]);
            let bars: Vec<_> = h
                .iter()
                .enumerate()
                .filter(|(_, v)| **v > 0.0)
                .map(|(b, &v)| {
                    Rectangle::new(
                        [(lo + b as f64 * w, 0.0), (lo + (b + 1) as f64 * w, v)],
                        c.mix(0.45).filled(),
                    )
                })
                .collect();
            let edges: Vec<_> = h
                .iter()
                .enumerate()
                .filter(|(_, v)| **v > 0.0)
                .map(|(b, &v)| {
                    Rectangle::new(
                        [(lo + b as f64 * w, 0.0), (lo + (b + 1) as f64 * w, v)],
                        c.stroke_width(1),
                    )
                })
                .collect();
            chart.draw_series(edges).map_err(draw_err)?;
            let nonfinite = s.values.iter().filter(|v| !v.is_finite()).count();
            let outside = s
                .values
                .iter()
                .filter(|v| v.is_finite() && (**v < lo || **v > hi))
                .count();
            let mut label = format!("{} (n = {})", s.name, s.values.len() - nonfinite);
            if nonfinite + outside > 0 {
                label.push_str(&format!(
                    ", skipped {nonfinite} non-finite, {outside} outside"
                ));
            }
            chart
                .draw_series(bars)
                .map_err(draw_err)?
                .label(label)
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 6), (x + 20, y + 6)], c.mix(0.6).filled())
                });
        }
        for (j, (name, x)) in self.vlines.iter().enumerate() {
            let c = PALETTE[(self.series.len() + j) % PALETTE.len()];
            let ann = chart
                .draw_series(DashedLineSeries::new(
                    [(*x, yr.0), (*x, yr.1)],
                    8,
                    5,
                    c.stroke_width(2),
                ))
                .map_err(draw_err)?;
            if !name.is_empty() {
                ann.label(name.as_str()).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
                });
            }
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(160, 160, 160))
            .label_font((FONT, 15))
            .draw()
            .map_err(draw_err)?;
        Ok(())
    }
}

figure_io!(Histogram);

/// x–y plot of any [`Series`] (usually [`Series::points`]), with an optional y = x
/// reference line, e.g. measured against configured delay per frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Scatter {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
    /// Draw the y = x line across the common range.
    pub diagonal: bool,
    pub legend: Legend,
    pub size: (u32, u32),
}

impl Scatter {
    pub fn new(
        title: impl Into<String>,
        x_label: impl Into<String>,
        y_label: impl Into<String>,
    ) -> Self {
        Self {
            title: title.into(),
            x_label: x_label.into(),
            y_label: y_label.into(),
            series: Vec::new(),
            diagonal: false,
            legend: Legend::UpperLeft,
            size: DEFAULT_SIZE,
        }
    }
    pub fn with(mut self, s: Series) -> Self {
        self.series.push(s);
        self
    }
    pub fn legend(mut self, l: Legend) -> Self {
        self.legend = l;
        self
    }
    pub fn diagonal(mut self, on: bool) -> Self {
        self.diagonal = on;
        self
    }
    pub fn size(mut self, w: u32, h: u32) -> Self {
        self.size = (w, h);
        self
    }

    fn draw(&self, root: &DrawingArea<BitMapBackend<'_>, Shift>) -> Result<(), PlotError> {
        if self.series.is_empty() {
            return Err(PlotError::Empty {
                what: format!("scatter '{}' series list", self.title),
            });
        }
        for s in &self.series {
            s.validate(&format!("scatter '{}': ", self.title))?;
        }
        let pts = || self.series.iter().flat_map(|s| s.finite_points());
        let xr0 = finite_range(pts().map(|p| p.0)).ok_or_else(|| PlotError::NoFiniteData {
            what: "scatter x".into(),
        })?;
        let mut panel = Panel::new(self.title.clone(), self.y_label.clone());
        panel.series = self.series.clone();
        panel.legend = self.legend;
        let mut xr = pad_range(xr0, 0.03);
        if self.diagonal {
            let yr0 = finite_range(pts().map(|p| p.1)).unwrap_or(xr0);
            let (lo, hi) = (xr0.0.min(yr0.0), xr0.1.max(yr0.1));
            xr = pad_range((lo, hi), 0.03);
            panel.series.push(
                Series::line("y = x", vec![lo, hi], vec![lo, hi])
                    .color(RGBColor(90, 90, 90))
                    .dashed(),
            );
        }
        let colors: Vec<RGBColor> = panel
            .series
            .iter()
            .enumerate()
            .map(|(i, s)| s.color.unwrap_or(PALETTE[i % PALETTE.len()]))
            .collect();
        let area = root.margin(8, 8, 8, 8);
        draw_panel(
            &area,
            &panel,
            &colors,
            xr,
            (&self.title, 26),
            &self.x_label,
            true,
            true,
        )
    }
}

figure_io!(Scatter);
