//! The stability verdict: the rule's text and the clause checks (b)–(d).

use super::signals::{Signals, maxabs, tail_windows};
use super::*;

/// The stability rule's text with its numbers.
pub(super) fn stability_rule(
    opts: &MetricsOptions,
    scale: f64,
    band: f64,
    state_scale: f64,
    s_tol: Option<f64>,
    tr: &Signals<'_>,
) -> String {
    let tail_pct = 100.0 * opts.tail_fraction;
    let final_tol = opts.final_tol_fraction * scale;
    let bound = opts.bound_factor * scale;
    let states = if tr.x.is_empty() {
        String::new()
    } else {
        format!(
            "; each state error x_i - x_ref,i*r likewise against the state scale {state_scale:.4e} \
             (bound {:.4e}, tail {:.4e}, not-growing band {:.4e})",
            opts.bound_factor * state_scale,
            opts.final_tol_fraction * state_scale,
            opts.band_fraction * state_scale
        )
    };
    let s_clause = match s_tol {
        Some(st) => format!(
            "; |s| over the last {tail_pct:.0}% <= {st:.4e} (max of {}x ||Cs||_1 x state scale and the \
             law's guaranteed band) and not growing",
            opts.final_tol_fraction
        ),
        None => "; s not growing".to_string(),
    };
    let grid = if tr.fine.is_some() {
        "; e and the states are judged on the inter-sample grid (exact plant between samples), s at \
         the samples"
    } else {
        "; judged at the sampling instants"
    };
    format!(
        "stable iff (a) e, u, s and the states are finite; (b) max|e| <= {bound:.4e} ({}x scale \
         {scale:.4e}); (c) max|e| over the last {tail_pct:.0}% of the run <= {final_tol:.4e} ({}x \
         scale); (d) not growing: max|e| over the last {tail_pct:.0}% <= max(max|e| over the \
         {tail_pct:.0}% before it, band {band:.4e}){states}{s_clause}{grid}",
        opts.bound_factor, opts.final_tol_fraction
    )
}

/// Not-growing band, final tolerance and bound of one signal (None: clause off).
type Limits = (f64, Option<f64>, Option<f64>);

/// Thresholds of clauses (b)–(d).
pub(super) struct Judge {
    pub(super) band: f64,
    pub(super) final_tol: f64,
    pub(super) bound: f64,
    pub(super) x_band: f64,
    pub(super) x_final: f64,
    pub(super) x_bound: f64,
    pub(super) s_tol: Option<f64>,
    pub(super) tail_fraction: f64,
}

impl Judge {
    /// (b)–(d) for one signal; None if they hold, else the failed clause.
    fn clauses(
        &self,
        what: &str,
        t: &[f64],
        v: &[f64],
        (band, final_tol, bound): Limits,
    ) -> Option<String> {
        let (i_tail, i_prev) = tail_windows(t, self.tail_fraction);
        let peak = maxabs(v);
        let tail = maxabs(&v[i_tail..]);
        let prev = maxabs(&v[i_prev..i_tail.max(i_prev + 1)]);
        if let Some(b) = bound
            && peak > b
        {
            return Some(format!("(b) fails: max|{what}| = {peak:.4e} > {b:.4e}"));
        }
        if let Some(f) = final_tol
            && tail > f
        {
            return Some(format!(
                "(c) fails: max|{what}| over the tail = {tail:.4e} > {f:.4e}"
            ));
        }
        if tail > prev.max(band) {
            return Some(format!(
                "(d) fails: tail max|{what}| = {tail:.4e} > previous window {prev:.4e} and band {band:.4e}"
            ));
        }
        None
    }

    pub(super) fn verdict(&self, tr: &Signals<'_>, rule: String) -> Verdict {
        let e_lim = (self.band, Some(self.final_tol), Some(self.bound));
        let x_lim = (self.x_band, Some(self.x_final), Some(self.x_bound));

        let (gt, ge, gx, grid) = match &tr.fine {
            Some(f) => (f.t, f.e, f.x, " (between samples)"),
            None => (tr.t, tr.e, tr.x, ""),
        };
        let mut checks: Vec<(String, &[f64], &[f64], Limits)> =
            vec![(format!("e{grid}"), gt, ge, e_lim)];
        for (i, x) in gx.iter().enumerate() {
            checks.push((format!("x{i}{grid}"), gt, x, x_lim));
        }
        if let Some(st) = self.s_tol {
            checks.push(("s".into(), tr.t, tr.s, (st, Some(st), None)));
        }
        for (what, t, v, lim) in &checks {
            if let Some(reason) = self.clauses(what, t, v, *lim) {
                return Verdict {
                    stable: false,
                    rule,
                    reason,
                };
            }
        }
        Verdict {
            stable: true,
            rule,
            reason: "all clauses hold".into(),
        }
    }
}
