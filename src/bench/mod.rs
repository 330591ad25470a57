//! `dsmc bench`: measured figures, each beside the tool a user would otherwise
//! pick (its *anchor*), in the same run on the same machine.
//!
//! | section      | what                                                             | needs   |
//! |--------------|------------------------------------------------------------------|---------|
//! | `law`        | [`crate::control::law::Law::step`] cost, every kind/compensator, n = 2 and 8 | –       |
//! | `sim`        | simulator periods/s (exact propagation, random delays); reproduce wall time | –       |
//! | `timer`      | [`crate::rt::PeriodicTimer`] wake-up lateness at h = 1, 5, 30 ms, ± `--rt`  | –       |
//! | `buswire`    | wire time per frame (worst-case stuffing), bus load per loop       | –       |
//! | `busmodel`   | CAN bus model cost: simulated frames/s on one core                 | –       |
//! | `controller` | sensor kernel RX → command TX                                      | vcan    |
//! | `gateway`    | forwarding latency, ours vs `cangw`                                | vcan    |
//! | `delay`      | delay error |actual − requested|, ours vs `tc netem`               | vcan, echo=1 |
//! | `throughput` | frames/s forwarded without loss, queue memory                      | vcan    |
//!
//! Benchmarks print figures; nothing here asserts a time. A [`Report`] is
//! serialisable (`--json`) and renders to docs/performance.md ([`markdown`]).
//!
//! Files: `report.rs` (the report's types), `goals.rs` (the goal table), `render.rs`
//! (Markdown and text), one file or folder per section (`can/` holds sections 4–7).

use serde::{Deserialize, Serialize};

pub mod busmodel;
pub mod buswire;
pub mod can;
mod goals;
pub mod law;
pub mod machine;
pub mod profile;
mod render;
mod report;
pub mod simspeed;
pub mod timer;

pub use goals::goals;
pub use machine::Machine;
pub use render::{markdown, text};
pub use report::{Goal, Report, Row, Section, Status, Summary};

/// Every section, in report order.
pub const SECTIONS: [&str; 10] = [
    "law",
    "sim",
    "timer",
    "controller",
    "gateway",
    "delay",
    "throughput",
    "buswire",
    "profile",
    "busmodel",
];

/// Sections that need SocketCAN (vcan0, vcan1).
pub const CAN_SECTIONS: [&str; 4] = ["controller", "gateway", "delay", "throughput"];

/// Format version of the JSON report.
pub const REPORT_VERSION: u32 = 1;

/// What to run.
#[derive(Debug, Clone, Default)]
pub struct Options {
    /// Short runs (seconds in total per section), for tests and smoke checks.
    pub quick: bool,
    /// Sections to run (`None`: all).
    pub only: Option<Vec<String>>,
    /// The `dsmc` binary to spawn for daemon/reproduce measurements (default: this executable).
    pub dsmc: Option<std::path::PathBuf>,
    /// Print progress lines to stderr.
    pub progress: bool,
}

impl Options {
    pub fn wants(&self, section: &str) -> bool {
        self.only
            .as_ref()
            .is_none_or(|o| o.iter().any(|s| s == section))
    }
    pub(crate) fn say(&self, msg: &str) {
        if self.progress {
            eprintln!("bench: {msg}");
        }
    }
    pub(crate) fn dsmc_exe(&self) -> std::path::PathBuf {
        self.dsmc
            .clone()
            .or_else(|| std::env::current_exe().ok())
            .unwrap_or_else(|| "dsmc".into())
    }
}

/// Is this a debug build?
pub fn is_debug_build() -> bool {
    cfg!(debug_assertions)
}

/// Whether SocketCAN with vcan0 and vcan1 is usable here; `Err(reason)` otherwise.
pub fn can_available() -> Result<(), String> {
    crate::can::probe_can_support().map_err(|e| format!("no SocketCAN ({e})"))?;
    for i in ["vcan0", "vcan1"] {
        if crate::can::socket::is_up(i) != Some(true) {
            return Err(format!(
                "interface {i} missing or down (scripts/vcan-up creates vcan0, vcan1)"
            ));
        }
    }
    Ok(())
}

fn utc_now() -> String {
    let t = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs() as i64)
        .unwrap_or(0);
    let days = t.div_euclid(86_400);
    let secs = t.rem_euclid(86_400);
    // civil from days (H. Hinnant's algorithm)
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let y = yoe + era * 400;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = if m <= 2 { y + 1 } else { y };
    format!(
        "{y:04}-{m:02}-{d:02} {:02}:{:02}:{:02} UTC",
        secs / 3600,
        secs % 3600 / 60,
        secs % 60
    )
}

/// Run the selected sections.
pub fn run(opts: &Options) -> Report {
    let machine = Machine::detect();
    let mut sections = Vec::new();
    let can = can_available();
    for id in SECTIONS {
        if !opts.wants(id) {
            continue;
        }
        opts.say(&format!("section {id} ..."));
        let t0 = std::time::Instant::now();
        let s = if CAN_SECTIONS.contains(&id) && can.is_err() {
            let reason = can.as_ref().err().cloned().unwrap_or_default();
            Section::new(id, title_of(id), &machine)
                .not_measured(format!("not measured here ({reason}): run scripts/bench"))
        } else {
            match id {
                "law" => law::run(opts, &machine),
                "sim" => simspeed::run(opts, &machine),
                "timer" => timer::run(opts, &machine),
                "buswire" => buswire::run(&machine),
                "controller" => can::controller(opts, &machine),
                "gateway" => can::gateway_latency(opts, &machine),
                "delay" => can::delay_accuracy(opts, &machine),
                "throughput" => can::throughput(opts, &machine),
                "profile" => profile::run(opts, &machine),
                "busmodel" => busmodel::run(opts, &machine),
                _ => unreachable!("SECTIONS lists every id"),
            }
        };
        opts.say(&format!(
            "section {id} done in {:.1} s",
            t0.elapsed().as_secs_f64()
        ));
        sections.push(s);
    }
    let mut r = Report {
        version: REPORT_VERSION,
        generated: utc_now(),
        quick: opts.quick,
        build: if is_debug_build() {
            "debug".into()
        } else {
            "release".into()
        },
        machines: vec![machine],
        sections,
        goals: vec![],
    };
    can::link_controller_anchor(&mut r);
    r.goals = goals(&r);
    r
}

/// Section titles.
pub fn title_of(id: &str) -> &'static str {
    match id {
        "law" => "1. Law step cost",
        "sim" => "2. Simulator speed",
        "timer" => "3. Period jitter (timer wake-up lateness)",
        "controller" => "4. Controller latency (sensor kernel RX → command TX)",
        "gateway" => "5. Gateway forwarding latency, zero configured delay",
        "delay" => "6. Gateway delay accuracy",
        "throughput" => "7. Gateway throughput",
        "buswire" => "8. Bus load",
        "profile" => "9. Hot-path profile (decode → law → encode → send)",
        "busmodel" => "10. CAN bus model cost (simulated frames per second)",
        _ => "?",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summary_nearest_rank() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        let s = Summary::of(&v).unwrap();
        assert_eq!((s.min, s.p50, s.p99, s.max), (1.0, 50.0, 99.0, 100.0));
        assert!(Summary::of(&[]).is_none());
        assert_eq!(Summary::of(&[f64::NAN, 2.0]).unwrap().n, 1);
    }

    #[test]
    fn ratio_uses_named_statistic() {
        let r = Row::dist("x", "µs", Summary::of(&[1.0, 2.0, 4.0])).against("a", Some(2.0), "max");
        assert_eq!(r.ratio, Some(2.0));
        let r = Row::value("y", "", 3.0).against("a", Some(0.0), "value");
        assert_eq!(r.ratio, None);
    }

    #[test]
    fn utc_format() {
        let s = utc_now();
        assert_eq!(s.len(), 23, "{s}");
        assert!(s.ends_with(" UTC"));
    }
}
