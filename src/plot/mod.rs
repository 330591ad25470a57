//! PNG plots drawn with plotters and an embedded font (no system fonts needed).
//!
//! Three figure kinds cover the simulator, the sweeps and the demo:
//! - [`TimeSeriesFigure`]: stacked [`Panel`]s sharing the time axis, each with named
//!   [`Series`] (line, stairs for held signals such as u(k), points), an optional
//!   shaded [`Band`] (the quasi-sliding band of s(k)), [`Markers`] (lost frames) and an
//!   optional magnified view of the first samples beside it;
//! - [`Heatmap`]: values on an (x, y) grid with a colour bar; non-finite cells hatched;
//! - [`Histogram`] and [`Scatter`]: delay distributions, measured against configured.
//!
//! Every figure has `render_rgb()` (the RGB8 pixels, row-major, `3·w·h` bytes) and
//! `save_png(path)`; the PNG holds exactly the rendered pixels. Bad data (empty,
//! NaN-only, mismatched lengths) and unwritable paths are a [`PlotError`], never a panic.
//! Non-finite samples inside otherwise valid series are skipped (lines break there).
//!
//! The font is DejaVu Sans (Bitstream Vera licence, `assets/fonts/DejaVuSans-LICENSE.txt`),
//! compiled into the binary and registered with plotters on first use.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::prelude::*;
use plotters::style::FontStyle;
use thiserror::Error;

mod clip;
mod dist;
mod heatmap;
mod panel;
mod panel_draw;
mod timeseries;

pub use dist::{HistSeries, Histogram, Scatter};
pub use heatmap::{Heatmap, NO_DATA_FILL, viridis};
pub use panel::{Band, Legend, Markers, Panel, Series, Style};
/// Colour type of series, bands and markers (re-exported from plotters).
pub use plotters::style::RGBColor;
pub use timeseries::TimeSeriesFigure;

/// Default figure size in pixels (width, height).
pub const DEFAULT_SIZE: (u32, u32) = (1200, 900);

/// Font family name used by every figure (registered from embedded bytes).
pub(crate) const FONT: &str = "sans-serif";

static FONT_BYTES: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

/// Why a figure could not be drawn or written.
#[derive(Debug, Error)]
pub enum PlotError {
    /// Something that needs data has none.
    #[error("{what}: no data")]
    Empty { what: String },
    /// Data exist but none of it is finite.
    #[error("{what}: no finite values to plot")]
    NoFiniteData { what: String },
    /// Paired arrays differ in length.
    #[error("{what}: {got} values, expected {expected}")]
    LengthMismatch {
        what: String,
        expected: usize,
        got: usize,
    },
    /// A parameter is out of range.
    #[error("invalid {name}: {reason}")]
    Invalid { name: String, reason: String },
    /// The output file cannot be written.
    #[error("cannot write {}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// The embedded font was rejected (should not happen with the shipped TTF).
    #[error("the embedded font could not be registered with plotters")]
    Font,
    /// plotters failed while drawing or encoding.
    #[error("drawing failed: {0}")]
    Draw(String),
}

pub(crate) fn draw_err<E: std::fmt::Display>(e: E) -> PlotError {
    PlotError::Draw(e.to_string())
}

/// Registers the embedded DejaVu Sans with plotters (idempotent, thread-safe).
///
/// Called by every render; exposed for callers that draw with plotters directly.
pub fn register_embedded_font() -> Result<(), PlotError> {
    static DONE: OnceLock<bool> = OnceLock::new();
    let ok = *DONE.get_or_init(|| {
        // Other styles (bold, italic) fall back to Normal inside plotters.
        ["sans-serif", "serif", "monospace"]
            .iter()
            .all(|name| plotters::style::register_font(name, FontStyle::Normal, FONT_BYTES).is_ok())
    });
    if ok { Ok(()) } else { Err(PlotError::Font) }
}

/// A qualitative palette (matplotlib's tab10), used in order for series without a colour.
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

pub(crate) fn check_size(size: (u32, u32)) -> Result<(), PlotError> {
    let (w, h) = size;
    if !(200..=8000).contains(&w) || !(150..=8000).contains(&h) {
        return Err(PlotError::Invalid {
            name: "size".into(),
            reason: format!("{w}x{h} px; width must be 200..=8000 and height 150..=8000"),
        });
    }
    Ok(())
}

/// Renders `draw` into a fresh white RGB8 buffer of `size`.
pub(crate) fn render_with<F>(size: (u32, u32), draw: F) -> Result<Vec<u8>, PlotError>
where
    F: FnOnce(&DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>) -> Result<(), PlotError>,
{
    check_size(size)?;
    register_embedded_font()?;
    let mut buf = vec![255u8; 3 * size.0 as usize * size.1 as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, size).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        draw(&root)?;
        root.present().map_err(draw_err)?;
    }
    Ok(buf)
}

/// Writes an RGB8 buffer as a PNG file. The path must end in `.png`; its directory
/// must exist.
pub(crate) fn write_png(path: &Path, size: (u32, u32), rgb: &[u8]) -> Result<(), PlotError> {
    let is_png = path
        .extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| e.eq_ignore_ascii_case("png"));
    if !is_png {
        return Err(PlotError::Invalid {
            name: "path".into(),
            reason: format!("{} must end in .png", path.display()),
        });
    }
    // Probe writability first so the error names the path and the OS reason.
    std::fs::File::create(path).map_err(|source| PlotError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let result = (|| {
        let mut backend = BitMapBackend::new(path, size);
        backend.blit_bitmap((0, 0), size, rgb).map_err(draw_err)?;
        backend.present().map_err(draw_err)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(path);
    }
    result
}

/// Readable tick labels: decimals chosen from the axis span, scientific when tiny/huge.
pub(crate) fn fmt_tick(v: f64, span: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let mag = v.abs().max(span.abs());
    if !(1e-3..1e5).contains(&mag) {
        return format!("{v:.2e}");
    }
    let step = span.abs() / 8.0;
    let dec = if step > 0.0 {
        (-step.log10()).ceil().clamp(0.0, 6.0) as usize
    } else {
        2
    };
    let s = format!("{v:.dec$}");
    if s.trim_start_matches('-')
        .chars()
        .all(|c| c == '0' || c == '.')
    {
        "0".into()
    } else {
        s
    }
}

/// Finite (min, max) over an iterator; None if nothing finite.
pub(crate) fn finite_range(it: impl IntoIterator<Item = f64>) -> Option<(f64, f64)> {
    it.into_iter()
        .filter(|v| v.is_finite())
        .fold(None, |acc, v| match acc {
            None => Some((v, v)),
            Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
        })
}

/// Pads a data range by `frac` of its span; widens a degenerate range.
pub(crate) fn pad_range((lo, hi): (f64, f64), frac: f64) -> (f64, f64) {
    let span = hi - lo;
    if span > 0.0 && span.is_finite() {
        (lo - frac * span, hi + frac * span)
    } else {
        let d = if lo == 0.0 { 1.0 } else { 0.1 * lo.abs() };
        (lo - d, hi + d)
    }
}

pub(crate) fn check_range(name: &str, r: (f64, f64)) -> Result<(), PlotError> {
    if r.0.is_finite() && r.1.is_finite() && r.0 < r.1 {
        Ok(())
    } else {
        Err(PlotError::Invalid {
            name: name.into(),
            reason: format!("({}, {}) must be finite with lo < hi", r.0, r.1),
        })
    }
}

macro_rules! figure_io {
    ($t:ty) => {
        impl $t {
            /// Renders to RGB8 pixels (row-major, 3 bytes per pixel, `size` pixels).
            pub fn render_rgb(&self) -> Result<Vec<u8>, $crate::plot::PlotError> {
                $crate::plot::render_with(self.size, |root| self.draw(root))
            }

            /// Renders and writes a PNG file (path must end in `.png`).
            pub fn save_png(
                &self,
                path: impl AsRef<std::path::Path>,
            ) -> Result<(), $crate::plot::PlotError> {
                let rgb = self.render_rgb()?;
                $crate::plot::write_png(path.as_ref(), self.size, &rgb)
            }
        }
    };
}
pub(crate) use figure_io;
