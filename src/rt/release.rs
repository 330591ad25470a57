//! How a delayed frame is released at its due instant (`dsmc gateway
//! --release`), and the decision `auto` makes. Pure: host-tested; the
//! gateway's shell probes the qdisc and does the I/O.
//!
//! * **timer**: the gateway keeps the frame and writes it when its own
//!   absolute-time timerfd fires; always available.
//! * **txtime**: `sendmsg` at once with `SCM_TXTIME` = due (CLOCK_MONOTONIC);
//!   the `fq` qdisc of the egress interface holds it until then
//!   (`can::txtime`). fq never drops a late frame; it drops only at enqueue,
//!   which the sender sees at once (ENOBUFS, retried, then counted).
//! * **auto**: txtime where the egress interface has (or the gateway could
//!   set up) a root `fq`, else the timer, said in one log line.

use std::fmt;
use std::str::FromStr;

/// The `--release` choice.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum ReleaseChoice {
    /// The default: txtime makes the kernel RX stamps of every local
    /// observer on the egress host (candump too) the txtime.
    #[default]
    Timer,
    Txtime,
    Auto,
}

/// The mechanism actually in use on one egress interface.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Mechanism {
    /// User-space absolute-time timer (timerfd), then `write(2)`.
    Timer,
    /// SO_TXTIME + `fq` (EDT, CLOCK_MONOTONIC).
    Txtime,
}

impl Mechanism {
    pub fn name(self) -> &'static str {
        match self {
            Mechanism::Timer => "timer",
            Mechanism::Txtime => "txtime",
        }
    }
}

impl fmt::Display for Mechanism {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Mechanism::Timer => "timer (timerfd + write)",
            Mechanism::Txtime => "txtime (SO_TXTIME + fq)",
        })
    }
}

/// A bad `--release` value.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("release mechanism `{0}`: expected `timer`, `txtime` or `auto`")]
pub struct BadRelease(pub String);

impl FromStr for ReleaseChoice {
    type Err = BadRelease;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.trim() {
            "timer" | "timerfd" => Ok(ReleaseChoice::Timer),
            "txtime" | "fq" => Ok(ReleaseChoice::Txtime),
            "auto" => Ok(ReleaseChoice::Auto),
            _ => Err(BadRelease(s.to_string())),
        }
    }
}

impl fmt::Display for ReleaseChoice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            ReleaseChoice::Timer => "timer",
            ReleaseChoice::Txtime => "txtime",
            ReleaseChoice::Auto => "auto",
        })
    }
}

/// What the egress interface offers for txtime, as the shell found it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum QdiscState {
    /// Its root qdisc is `fq` (found, or set up by the gateway).
    Fq,
    /// No root `fq`, and it could not be set up: why, for the log line.
    Missing(String),
}

/// The outcome of a [`ReleaseChoice`] on an interface.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Decision {
    Use(Mechanism),
    /// `auto` without fq: the timer, with the reason to log once.
    FallBack {
        why: String,
    },
    /// `txtime` asked for explicitly but unavailable: an error.
    Refuse {
        why: String,
    },
}

/// Decide the mechanism of one egress interface.
pub fn decide(choice: ReleaseChoice, qdisc: Option<&QdiscState>) -> Decision {
    match (choice, qdisc) {
        (ReleaseChoice::Timer, _) => Decision::Use(Mechanism::Timer),
        (_, Some(QdiscState::Fq)) => Decision::Use(Mechanism::Txtime),
        (ReleaseChoice::Txtime, Some(QdiscState::Missing(w))) => {
            Decision::Refuse { why: w.clone() }
        }
        (ReleaseChoice::Auto, Some(QdiscState::Missing(w))) => {
            Decision::FallBack { why: w.clone() }
        }
        (ReleaseChoice::Txtime, None) => Decision::Refuse {
            why: "the qdisc was not probed".into(),
        },
        (ReleaseChoice::Auto, None) => Decision::FallBack {
            why: "the qdisc was not probed".into(),
        },
    }
}

/// The root qdisc line the gateway sets up on an egress interface: `limit`
/// and `flow_limit` far above the frames one delay can hold (7,400 frames/s
/// × 1 s), since all frames of a socket are one fq flow; `horizon` bounds the
/// longest delay a txtime may ask for (a frame beyond it is dropped at
/// enqueue, seen as ENOBUFS).
pub fn fq_tc_args(ifname: &str) -> Vec<String> {
    [
        "qdisc",
        "replace",
        "dev",
        ifname,
        "root",
        "fq",
        "limit",
        "20000",
        "flow_limit",
        "10000",
        "horizon",
        "60s",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn release_choice_parses_and_prints() {
        for (s, c) in [
            ("timer", ReleaseChoice::Timer),
            ("txtime", ReleaseChoice::Txtime),
            ("fq", ReleaseChoice::Txtime),
            ("auto", ReleaseChoice::Auto),
        ] {
            assert_eq!(s.parse(), Ok(c));
        }
        assert_eq!(ReleaseChoice::Txtime.to_string(), "txtime");
        for bad in ["", "etf", "tbf", "Timer "] {
            if bad.trim() == "Timer" {
                assert!(bad.parse::<ReleaseChoice>().is_err());
                continue;
            }
            let e = bad.parse::<ReleaseChoice>().unwrap_err();
            assert!(e.to_string().contains("expected `timer`"), "{e}");
        }
        assert_eq!(ReleaseChoice::default(), ReleaseChoice::Timer);
    }

    #[test]
    fn auto_falls_back_and_txtime_refuses_without_fq() {
        let miss = QdiscState::Missing("no CAP_NET_ADMIN".into());
        assert_eq!(
            decide(ReleaseChoice::Auto, Some(&QdiscState::Fq)),
            Decision::Use(Mechanism::Txtime)
        );
        assert_eq!(
            decide(ReleaseChoice::Txtime, Some(&QdiscState::Fq)),
            Decision::Use(Mechanism::Txtime)
        );
        assert_eq!(
            decide(ReleaseChoice::Auto, Some(&miss)),
            Decision::FallBack {
                why: "no CAP_NET_ADMIN".into()
            }
        );
        assert_eq!(
            decide(ReleaseChoice::Txtime, Some(&miss)),
            Decision::Refuse {
                why: "no CAP_NET_ADMIN".into()
            }
        );
        assert_eq!(
            decide(ReleaseChoice::Timer, Some(&QdiscState::Fq)),
            Decision::Use(Mechanism::Timer)
        );
        assert!(matches!(
            decide(ReleaseChoice::Auto, None),
            Decision::FallBack { .. }
        ));
    }

    #[test]
    fn the_tc_line_names_the_interface() {
        let a = fq_tc_args("vcan1");
        assert_eq!(&a[..6], ["qdisc", "replace", "dev", "vcan1", "root", "fq"]);
    }
}
