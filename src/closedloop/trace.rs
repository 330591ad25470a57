//! The per-period trace (closed-loop floor): one row per sampling period k, the same columns for
//! the simulator and the plant/controller daemons, so runs compare directly.
//!
//! Columns (CSV header, in order; `x0..x{n-1}` expand to the state dimension):
//!
//! | column      | unit | meaning                                                         |
//! |-------------|------|-----------------------------------------------------------------|
//! | `k`         |      | period index                                                    |
//! | `t`         | s    | sampling instant k·h                                            |
//! | `r`         |      | reference r(kh) for the output (0 when regulating)              |
//! | `x0`…       |      | true plant state x(kh)                                          |
//! | `y`         |      | output C x(kh)                                                  |
//! | `e`         |      | tracking error r − y (or −y when regulating)                    |
//! | `s`         |      | sliding variable s(k) computed by the controller for sample k   |
//! | `u`         |      | controller output u(k) (after saturation)                       |
//! | `u_a`       |      | actuator-applied (compensated) input from command k's arrival   |
//! | `d`         |      | disturbance d(kh)                                               |
//! | `tau_sc`    | s    | sensor→controller delay of sample k (drawn/measured)            |
//! | `tau_ca`    | s    | controller→actuator delay of command k                          |
//! | `alpha`     |      | surface compensation parameter α (ς, Thiran a_N) used for k     |
//! | `alpha_p`   |      | actuator parameter α′ (γ′, β′) used for command k               |
//! | `lost_sc`   |      | sensor packets of sample k not used (lost, late or stale)       |
//! | `lost_ca`   |      | 1 if command k never reached the actuator (lost or late)        |
//! | `saturated` |      | 1 if |u_unsat| > u_max                                          |
//!
//! Values not known for a period (e.g. `s` when no command was computed) are
//! written as `NaN`.

use std::io::{BufRead, Write};

use crate::control::model::MAX_STATES;

/// One period of a run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TraceRow {
    pub k: u64,
    pub t: f64,
    pub r: f64,
    /// State x(kh); entries beyond n are 0.
    pub x: [f64; MAX_STATES],
    pub y: f64,
    pub e: f64,
    pub s: f64,
    pub u: f64,
    pub u_a: f64,
    pub d: f64,
    pub tau_sc: f64,
    pub tau_ca: f64,
    pub alpha: f64,
    pub alpha_p: f64,
    pub lost_sc: u32,
    pub lost_ca: bool,
    pub saturated: bool,
}

impl TraceRow {
    /// A row with every value unknown (NaN) for period k.
    pub fn empty(k: u64, t: f64) -> Self {
        let nan = f64::NAN;
        TraceRow {
            k,
            t,
            r: nan,
            x: [0.0; MAX_STATES],
            y: nan,
            e: nan,
            s: nan,
            u: nan,
            u_a: nan,
            d: nan,
            tau_sc: nan,
            tau_ca: nan,
            alpha: nan,
            alpha_p: nan,
            lost_sc: 0,
            lost_ca: false,
            saturated: false,
        }
    }

    /// The row of sample k as the sensor side fills it at t = k·h: the true
    /// state `x` (length n), y = C x, reference `r`, e = r − y, disturbance
    /// `d`; the rest as [`empty`](Self::empty).
    pub fn sampled(k: u64, t: f64, x: &[f64], c: &[f64], r: f64, d: f64) -> Self {
        let n = x.len();
        let y: f64 = (0..n).map(|i| c[i] * x[i]).sum();
        let mut row = TraceRow::empty(k, t);
        row.r = r;
        row.x[..n].copy_from_slice(x);
        row.y = y;
        row.e = r - y;
        row.d = d;
        row
    }
}

/// Column names for state dimension n.
pub fn columns(n: usize) -> Vec<String> {
    let mut c: Vec<String> = ["k", "t", "r"].iter().map(|s| s.to_string()).collect();
    c.extend((0..n).map(|i| format!("x{i}")));
    c.extend(
        [
            "y",
            "e",
            "s",
            "u",
            "u_a",
            "d",
            "tau_sc",
            "tau_ca",
            "alpha",
            "alpha_p",
            "lost_sc",
            "lost_ca",
            "saturated",
        ]
        .iter()
        .map(|s| s.to_string()),
    );
    c
}

/// Writes trace rows as CSV (header first). Floats use Rust's shortest
/// round-trip formatting, so a written trace reads back bit-exact.
pub struct TraceWriter<W: Write> {
    out: W,
    n: usize,
}

impl<W: Write> TraceWriter<W> {
    /// Write the header for state dimension `n` (1 ..= MAX_STATES).
    pub fn new(mut out: W, n: usize) -> std::io::Result<Self> {
        if n == 0 || n > MAX_STATES {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!("state dimension {n} not in 1..={MAX_STATES}"),
            ));
        }
        writeln!(out, "{}", columns(n).join(","))?;
        Ok(TraceWriter { out, n })
    }

    pub fn write(&mut self, r: &TraceRow) -> std::io::Result<()> {
        let o = &mut self.out;
        write!(o, "{},{},{}", r.k, r.t, r.r)?;
        for x in &r.x[..self.n] {
            write!(o, ",{x}")?;
        }
        writeln!(
            o,
            ",{},{},{},{},{},{},{},{},{},{},{},{},{}",
            r.y,
            r.e,
            r.s,
            r.u,
            r.u_a,
            r.d,
            r.tau_sc,
            r.tau_ca,
            r.alpha,
            r.alpha_p,
            r.lost_sc,
            u8::from(r.lost_ca),
            u8::from(r.saturated)
        )
    }

    pub fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }

    pub fn into_inner(self) -> W {
        self.out
    }
}

/// Why a trace could not be read.
#[derive(Debug, thiserror::Error)]
pub enum TraceReadError {
    #[error("trace: {0}")]
    Io(#[from] std::io::Error),
    #[error("trace line {line}: {msg}")]
    Format { line: usize, msg: String },
}

/// Read a trace CSV written by [`TraceWriter`] (or a daemon). Returns the
/// state dimension and the rows. Columns must be exactly [`columns`]`(n)`.
pub fn read_trace<R: BufRead>(input: R) -> Result<(usize, Vec<TraceRow>), TraceReadError> {
    let mut lines = input.lines();
    let header = match lines.next() {
        Some(h) => h?,
        None => {
            return Err(TraceReadError::Format {
                line: 1,
                msg: "empty file (no header)".into(),
            });
        }
    };
    let names: Vec<&str> = header.trim().split(',').collect();
    let n = names
        .iter()
        .filter(|c| c.starts_with('x') && c[1..].parse::<usize>().is_ok())
        .count();
    let expect = columns(n);
    if n == 0 || n > MAX_STATES || names != expect.iter().map(String::as_str).collect::<Vec<_>>() {
        return Err(TraceReadError::Format {
            line: 1,
            msg: format!("header {header:?} is not {:?}", expect.join(",")),
        });
    }
    let mut rows = Vec::new();
    for (i, line) in lines.enumerate() {
        let line = line?;
        let lno = i + 2;
        if line.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = line.trim().split(',').collect();
        if f.len() != expect.len() {
            return Err(TraceReadError::Format {
                line: lno,
                msg: format!("{} fields, expected {}", f.len(), expect.len()),
            });
        }
        let num = |j: usize| -> Result<f64, TraceReadError> {
            f[j].parse::<f64>().map_err(|_| TraceReadError::Format {
                line: lno,
                msg: format!("column {} = {:?} is not a number", expect[j], f[j]),
            })
        };
        let int = |j: usize| -> Result<u64, TraceReadError> {
            f[j].parse::<u64>().map_err(|_| TraceReadError::Format {
                line: lno,
                msg: format!(
                    "column {} = {:?} is not a non-negative integer",
                    expect[j], f[j]
                ),
            })
        };
        let mut row = TraceRow::empty(int(0)?, num(1)?);
        row.r = num(2)?;
        for j in 0..n {
            row.x[j] = num(3 + j)?;
        }
        let b = 3 + n;
        row.y = num(b)?;
        row.e = num(b + 1)?;
        row.s = num(b + 2)?;
        row.u = num(b + 3)?;
        row.u_a = num(b + 4)?;
        row.d = num(b + 5)?;
        row.tau_sc = num(b + 6)?;
        row.tau_ca = num(b + 7)?;
        row.alpha = num(b + 8)?;
        row.alpha_p = num(b + 9)?;
        row.lost_sc = u32::try_from(int(b + 10)?).map_err(|_| TraceReadError::Format {
            line: lno,
            msg: "lost_sc too large".into(),
        })?;
        row.lost_ca = int(b + 11)? != 0;
        row.saturated = int(b + 12)? != 0;
        rows.push(row);
    }
    Ok((n, rows))
}

/// One point of the inter-sample grid (`sim.intersample` points per period,
/// h/M apart, the sampling instants included): the true plant between
/// samples, propagated exactly from the last event (not interpolated).
///
/// CSV columns (`intersample.csv`): `k,j,t,r,x0..x{n-1},y,e,u_a,d` with t = k·h + j·h/M.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FineRow {
    /// Period and point within it (t = k·h + j·h/M).
    pub k: u64,
    pub j: u32,
    pub t: f64,
    pub r: f64,
    /// True state x(t); entries beyond n are 0.
    pub x: [f64; MAX_STATES],
    pub y: f64,
    pub e: f64,
    /// Input applied at t.
    pub u_a: f64,
    pub d: f64,
}

/// Column names of the inter-sample trace for state dimension n.
pub fn fine_columns(n: usize) -> Vec<String> {
    let mut c: Vec<String> = ["k", "j", "t", "r"].iter().map(|s| s.to_string()).collect();
    c.extend((0..n).map(|i| format!("x{i}")));
    c.extend(["y", "e", "u_a", "d"].iter().map(|s| s.to_string()));
    c
}

/// Writes inter-sample rows as CSV (header first, shortest round-trip floats).
pub struct FineWriter<W: Write> {
    out: W,
    n: usize,
}

impl<W: Write> FineWriter<W> {
    /// Write the header for state dimension `n` (1 ..= MAX_STATES).
    pub fn new(mut out: W, n: usize) -> std::io::Result<Self> {
        if n == 0 || n > MAX_STATES {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!("state dimension {n} not in 1..={MAX_STATES}"),
            ));
        }
        writeln!(out, "{}", fine_columns(n).join(","))?;
        Ok(FineWriter { out, n })
    }

    pub fn write(&mut self, r: &FineRow) -> std::io::Result<()> {
        let o = &mut self.out;
        write!(o, "{},{},{},{}", r.k, r.j, r.t, r.r)?;
        for x in &r.x[..self.n] {
            write!(o, ",{x}")?;
        }
        writeln!(o, ",{},{},{},{}", r.y, r.e, r.u_a, r.d)
    }

    pub fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }

    pub fn into_inner(self) -> W {
        self.out
    }
}
