//! The CANopen master's reports: the stop summary's clock, statusword
//! changes in the log, the trace rows.

use std::io::Write;

use crate::canopen::cia402::{State, Statusword};
use crate::canopen::master::{MasterStats, Step};

/// Which clock the τ_sc figures came from, for the summary.
pub(super) fn tau_clocks(s: &MasterStats) -> String {
    use crate::can::StampClock;
    match (s.tau_hw, s.steps) {
        (0, _) => StampClock::Kernel.name().to_string(),
        (h, n) if h == n => StampClock::Hardware.name().to_string(),
        (h, n) => format!(
            "{h} of {n} periods from the {}, the rest from {}",
            StampClock::Hardware.name(),
            StampClock::Kernel.name()
        ),
    }
}

pub(super) fn log_status(node: u8, from: Option<State>, to: Option<State>, sw: Statusword) {
    let name = |s: Option<State>| s.map_or("(undefined)", State::name);
    if to == Some(State::Fault) || to == Some(State::FaultReactionActive) {
        tracing::warn!(
            "drive {node}: {} -> {}: statusword {sw}",
            name(from),
            name(to)
        );
    } else {
        tracing::info!(
            "drive {node}: {} -> {}: statusword {sw}",
            name(from),
            name(to)
        );
    }
}

pub(super) fn write_step(w: &mut impl Write, s: &Step) -> std::io::Result<()> {
    let xs: Vec<String> = s.x.iter().map(|v| format!("{v:.9e}")).collect();
    let (sv, alpha) = s.law.map_or((f64::NAN, f64::NAN), |o| (o.s, o.alpha));
    writeln!(
        w,
        "{},{},{:.9},{},{:?},{},{sv:.6e},{alpha:.6},{:.6e},{},{},{}",
        s.k,
        s.t_sync_ns,
        s.tau_sc,
        s.statusword,
        s.state,
        xs.join(","),
        s.u,
        s.controlword,
        s.target,
        s.tau_clock.short()
    )
}
