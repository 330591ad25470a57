//! Stacked time-series panels sharing one time axis.

use plotters::coord::Shift;
use plotters::prelude::*;

use super::panel::Panel;
use super::panel_draw::draw_panel;
use super::{
    DEFAULT_SIZE, FONT, PALETTE, PlotError, check_range, draw_err, figure_io, finite_range,
    pad_range,
};

/// Stacked panels sharing the time axis, with a figure title.
#[derive(Debug, Clone, PartialEq)]
pub struct TimeSeriesFigure {
    pub title: String,
    pub x_label: String,
    pub panels: Vec<Panel>,
    pub size: (u32, u32),
    /// Shared x range; `None`: all finite x of all series.
    pub x_range: Option<(f64, f64)>,
}

impl TimeSeriesFigure {
    /// Empty figure with x label `"t [s]"` and [`DEFAULT_SIZE`].
    pub fn new(title: impl Into<String>) -> Self {
        Self {
            title: title.into(),
            x_label: "t [s]".into(),
            panels: Vec::new(),
            size: DEFAULT_SIZE,
            x_range: None,
        }
    }
    /// Adds a panel (drawn below the previous ones).
    pub fn panel(mut self, p: Panel) -> Self {
        self.panels.push(p);
        self
    }
    pub fn x_label(mut self, l: impl Into<String>) -> Self {
        self.x_label = l.into();
        self
    }
    pub fn x_range(mut self, lo: f64, hi: f64) -> Self {
        self.x_range = Some((lo, hi));
        self
    }
    pub fn size(mut self, w: u32, h: u32) -> Self {
        self.size = (w, h);
        self
    }

    fn draw(&self, root: &DrawingArea<BitMapBackend<'_>, Shift>) -> Result<(), PlotError> {
        if self.panels.is_empty() {
            return Err(PlotError::Empty {
                what: format!("figure '{}' panels", self.title),
            });
        }
        for (i, p) in self.panels.iter().enumerate() {
            p.validate(i)?;
        }
        let xr = match self.x_range {
            Some(r) => {
                check_range("x_range", r)?;
                r
            }
            None => {
                let r = finite_range(
                    self.panels
                        .iter()
                        .flat_map(|p| &p.series)
                        .flat_map(|s| s.finite_points())
                        .map(|p| p.0),
                )
                .ok_or_else(|| PlotError::NoFiniteData {
                    what: "x values".into(),
                })?;
                if r.0 < r.1 { r } else { pad_range(r, 0.0) }
            }
        };
        let area = if self.title.is_empty() {
            root.clone()
        } else {
            root.titled(&self.title, (FONT, 26)).map_err(draw_err)?
        };
        let n = self.panels.len();
        let rows = area.split_evenly((n, 1));
        let mut color_idx = 0;
        for (i, (p, row)) in self.panels.iter().zip(rows).enumerate() {
            let bottom = i + 1 == n;
            let colors: Vec<RGBColor> = p
                .series
                .iter()
                .map(|s| {
                    s.color.unwrap_or_else(|| {
                        let c = PALETTE[color_idx % PALETTE.len()];
                        color_idx += 1;
                        c
                    })
                })
                .collect();
            match p.zoom {
                None => draw_panel(
                    &row,
                    p,
                    &colors,
                    xr,
                    (&p.title, 19),
                    &self.x_label,
                    bottom,
                    true,
                )?,
                Some(z) => {
                    let w = row.dim_in_pixel().0;
                    let (main, side) = row.split_horizontally((w as f64 * 0.68) as u32);
                    draw_panel(
                        &main,
                        p,
                        &colors,
                        xr,
                        (&p.title, 19),
                        &self.x_label,
                        bottom,
                        true,
                    )?;
                    let t = format!("{} (magnified)", p.title);
                    draw_panel(&side, p, &colors, z, (&t, 19), &self.x_label, bottom, false)?;
                }
            }
        }
        Ok(())
    }
}

figure_io!(TimeSeriesFigure);
