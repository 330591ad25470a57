//! The shell side of `--release` ([`crate::rt::release`]): find the root
//! qdisc of an egress interface with `tc`, set up `fq` when allowed
//! (CAP_NET_ADMIN) and the interface has the default qdisc, and say what was
//! decided in one log line (with the exact `tc` line when txtime is not
//! possible).

use crate::rt::release::{Decision, Mechanism, QdiscState, ReleaseChoice, decide, fq_tc_args};
use std::process::Command;

/// Root qdiscs the gateway may replace by `fq`: the defaults of a CAN
/// interface (vcan: `noqueue`; real adapters: `pfifo_fast`/`pfifo`).
const DEFAULT_QDISCS: [&str; 4] = ["noqueue", "pfifo_fast", "pfifo", "fq"];

/// `tc qdisc show dev IF` → the root qdisc's kind (`fq`, `netem`, ...).
fn root_qdisc(ifname: &str) -> Result<String, String> {
    let out = Command::new("tc")
        .args(["qdisc", "show", "dev", ifname])
        .output()
        .map_err(|e| format!("cannot run `tc` ({e}; Debian package iproute2)"))?;
    if !out.status.success() {
        return Err(format!(
            "`tc qdisc show dev {ifname}` failed: {}",
            String::from_utf8_lossy(&out.stderr).trim()
        ));
    }
    Ok(parse_root_qdisc(&String::from_utf8_lossy(&out.stdout)).unwrap_or_default())
}

/// The kind of the `root` line of `tc qdisc show` output.
pub fn parse_root_qdisc(text: &str) -> Option<String> {
    text.lines().find_map(|l| {
        let w: Vec<&str> = l.split_whitespace().collect();
        if w.first() == Some(&"qdisc") && w.contains(&"root") {
            w.get(1).map(|s| s.to_string())
        } else {
            None
        }
    })
}

/// The `tc` command line that sets `fq` up on `ifname`, for the log.
pub fn tc_line(ifname: &str) -> String {
    format!("tc {}", fq_tc_args(ifname).join(" "))
}

/// Make sure `ifname` has a root `fq`: found, or set up now.
pub fn probe(ifname: &str) -> QdiscState {
    let kind = match root_qdisc(ifname) {
        Ok(k) => k,
        Err(e) => return QdiscState::Missing(e),
    };
    if kind == "fq" {
        return QdiscState::Fq;
    }
    if !DEFAULT_QDISCS.contains(&kind.as_str()) {
        return QdiscState::Missing(format!(
            "its root qdisc is `{kind}`, which the gateway does not replace"
        ));
    }
    let out = Command::new("tc").args(fq_tc_args(ifname)).output();
    match out {
        Ok(o) if o.status.success() => QdiscState::Fq,
        Ok(o) => QdiscState::Missing(format!(
            "setting up fq failed ({}; it needs CAP_NET_ADMIN and the sch_fq module)",
            String::from_utf8_lossy(&o.stderr).trim()
        )),
        Err(e) => QdiscState::Missing(format!("cannot run `tc` ({e})")),
    }
}

/// The mechanism for egress interface `ifname`, logged in one line; an
/// error when `txtime` was asked for and is not possible.
pub fn resolve(choice: ReleaseChoice, ifname: &str) -> Result<Mechanism, String> {
    let state = (choice != ReleaseChoice::Timer).then(|| probe(ifname));
    match decide(choice, state.as_ref()) {
        Decision::Use(m) => {
            tracing::info!("release on {ifname}: {m} (--release {choice})");
            Ok(m)
        }
        Decision::FallBack { why } => {
            tracing::warn!(
                "release on {ifname}: txtime not available ({why}); falling back to the timer. \
                 To use it, run as root: {}",
                tc_line(ifname)
            );
            Ok(Mechanism::Timer)
        }
        Decision::Refuse { why } => Err(format!(
            "--release txtime: {ifname} has no fq qdisc ({why}); run as root: {} (or use \
             --release auto|timer)",
            tc_line(ifname)
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_root_qdisc_is_read_from_tc_output() {
        let fq = "qdisc fq 8001: root refcnt 2 limit 20000p flow_limit 10000p buckets 1024\n";
        assert_eq!(parse_root_qdisc(fq).as_deref(), Some("fq"));
        assert_eq!(
            parse_root_qdisc("qdisc noqueue 0: root refcnt 2 \n").as_deref(),
            Some("noqueue")
        );
        let netem = "qdisc netem 8002: root refcnt 2 limit 1000 delay 6.4ms\n\
                     qdisc fq 10: parent 8002:1 limit 100p\n";
        assert_eq!(parse_root_qdisc(netem).as_deref(), Some("netem"));
        assert_eq!(parse_root_qdisc(""), None);
    }

    #[test]
    fn the_tc_line_is_a_command_to_paste() {
        assert_eq!(
            tc_line("can1"),
            "tc qdisc replace dev can1 root fq limit 20000 flow_limit 10000 horizon 60s"
        );
    }
}
