//! What a run hands to the metrics ([`Signals`], [`FineSignals`]) and the
//! window helpers the metrics and the stability verdict share.

/// Borrowed signals of one run, all sampled at `t` (e: error, u: control, s: sliding
/// variable). The optional parts may be left empty (`..Default::default()`).
#[derive(Debug, Clone, Copy, Default)]
pub struct Signals<'a> {
    pub t: &'a [f64],
    pub e: &'a [f64],
    pub u: &'a [f64],
    pub s: &'a [f64],
    /// Applied input u_a (empty: max |u_a| not reported).
    pub u_a: &'a [f64],
    /// Reference r (empty: no steps, the run is one segment).
    pub r: &'a [f64],
    /// State errors x_i − x_ref,i·r, one vector per state (empty: states not judged).
    pub x: &'a [Vec<f64>],
    /// The same run on a finer grid between the samples, if available.
    pub fine: Option<FineSignals<'a>>,
}

/// A run on the inter-sample grid (the sampling instants included): t, e, r and
/// the state errors, as in [`Signals`].
#[derive(Debug, Clone, Copy, Default)]
pub struct FineSignals<'a> {
    pub t: &'a [f64],
    pub e: &'a [f64],
    pub r: &'a [f64],
    pub x: &'a [Vec<f64>],
    /// Grid points per sampling period.
    pub per_period: usize,
}

/// Index windows of the stability rule: (start of the tail, start of the window before it).
pub(super) fn tail_windows(t: &[f64], tail_fraction: f64) -> (usize, usize) {
    let n = t.len();
    let dur = t[n - 1] - t[0];
    let t_tail = t[n - 1] - tail_fraction * dur;
    let t_prev = t_tail - tail_fraction * dur;
    // Windows by time; each holds at least its last sample so short runs stay defined.
    let i_tail = t
        .iter()
        .position(|&v| v >= t_tail)
        .unwrap_or(n - 1)
        .min(n - 1);
    let i_prev = t
        .iter()
        .position(|&v| v >= t_prev)
        .unwrap_or(0)
        .min(i_tail.saturating_sub(1));
    (i_tail, i_prev)
}

pub(super) fn maxabs(a: &[f64]) -> f64 {
    a.iter().fold(0.0_f64, |m, v| m.max(v.abs()))
}
