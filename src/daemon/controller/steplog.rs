//! The controller's per-period CSV log ([`StepLog`], [`LOG_COLUMNS`]) and the
//! summary line of the τsc sources.

use super::*;
/// Columns of the controller's per-period CSV log.
pub const LOG_COLUMNS: &[&str] = &[
    "k",
    "seq",
    "t",
    "kind",
    "mode",
    "tau_sc",
    "tau_source",
    "tau_ca",
    "alpha",
    "s",
    "u",
    "u_unsat",
    "saturated",
    "lost_packets",
    "compute_us",
    "cmd_seq",
    "packets",
    "duplicate",
    "out_of_order",
    "stale",
    "late",
    "gap_lost",
    "samples_lost",
    "failsafe_entries",
    "rejected",
];

/// Per-period CSV writer (line-buffered: complete rows survive a crash).
pub struct StepLog<W: Write> {
    w: W,
    h: f64,
}

impl<W: Write> StepLog<W> {
    /// Header first; `h` turns k into the `t` column (k·h).
    pub fn new(mut w: W, h: f64) -> std::io::Result<Self> {
        writeln!(w, "{}", LOG_COLUMNS.join(","))?;
        Ok(StepLog { w, h })
    }
    pub fn write(
        &mut self,
        st: &Step,
        compute_us: f64,
        cmd_seq: u8,
        c: &CtlStats,
        rejected: u64,
    ) -> std::io::Result<()> {
        writeln!(
            self.w,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            st.k,
            st.seq,
            st.k as f64 * self.h,
            st.kind.name(),
            st.mode.name(),
            st.tau_sc,
            st.tau_source.name(),
            st.tau_ca,
            st.alpha,
            st.s,
            st.u,
            st.u_unsat,
            u8::from(st.saturated),
            st.lost_packets,
            compute_us,
            cmd_seq,
            c.packets,
            c.packets_duplicate,
            c.packets_out_of_order,
            c.packets_stale,
            c.packets_late,
            c.packets_lost,
            c.samples_lost,
            c.failsafe_entries,
            rejected
        )
    }
    pub fn flush(&mut self) -> std::io::Result<()> {
        self.w.flush()
    }
}

/// Steps by the source of their τsc, naming the clocks: e.g. `sender stamp →
/// RX time 1200, held 3`.
pub(super) fn tau_summary(counts: &[u64; 5]) -> String {
    const NAMES: [&str; 5] = [
        "sender stamp -> RX time (the clock below)",
        "gateway report of the sample",
        "latest gateway report",
        "RX time - SYNC RX time (SYNC-relative)",
        "held (no measurement)",
    ];
    let parts: Vec<String> = NAMES
        .iter()
        .zip(counts)
        .filter(|(_, n)| **n > 0)
        .map(|(name, n)| format!("{name} {n}"))
        .collect();
    if parts.is_empty() {
        "no step".into()
    } else {
        parts.join(", ")
    }
}
