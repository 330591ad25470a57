//! A daemon's bus health: every error frame it receives goes through a
//! [`BusHealth`] (src/can/health.rs); the state changes are logged here, and
//! the shell acts on them (docs/hardware.md):
//!
//! * error-warning / error-passive: a warning (rate limited), STATUS bit 9 in
//!   the passive state; the loop keeps running.
//! * bus-off: the plant applies its safe input, the controller goes
//!   fail-safe; nothing computed while the bus is off is queued or sent. One
//!   STATUS reports it (bit 10), at once; then none until the restart
//!   ([`HealthWatch::status_due`]).
//! * restart: good frames (the other node's samples / commands) confirm the
//!   bus ([`BusHealth::on_good`], 2 of them); then the node's own two-sample
//!   (two-command) rule ends the fail-safe.

use super::common::RateLimit;
use crate::can::health::{BusHealth, Health, HealthChange};
use crate::can::socket::ErrorReport;
use std::time::{Duration, Instant};

/// Good frames that confirm the bus after a restart (the 2-sample rule).
pub const CONFIRM_FRAMES: u32 = 2;

/// [`BusHealth`] with the daemon's log lines.
#[derive(Debug)]
pub struct HealthWatch {
    who: &'static str,
    iface: String,
    health: BusHealth,
    /// Warning/passive entries and per-cause error-frame lines: at most one a second.
    warn: RateLimit,
    frames_warn: RateLimit,
    /// The STATUS reporting the current bus-off has been let out.
    off_reported: bool,
}

impl HealthWatch {
    pub fn new(who: &'static str, iface: &str) -> Self {
        HealthWatch {
            who,
            iface: iface.to_string(),
            health: BusHealth::new(CONFIRM_FRAMES),
            warn: RateLimit::new(Duration::from_secs(1)),
            frames_warn: RateLimit::new(Duration::from_secs(1)),
            off_reported: false,
        }
    }

    pub fn health(&self) -> &BusHealth {
        &self.health
    }
    pub fn state(&self) -> Health {
        self.health.state()
    }
    /// False while the bus is off: nothing may be sent or queued.
    pub fn tx_allowed(&self) -> bool {
        self.health.tx_allowed()
    }
    /// Whether to send a STATUS now, given whether the heartbeat is `due`.
    /// While the bus is off: one at once, the one that reports the bus-off
    /// (on an adapter it waits in the stopped queue and tells of the outage
    /// after the restart), then none until the restart (a heartbeat queued
    /// meanwhile would only go out stale, after it).
    pub fn status_due(&mut self, due: bool) -> bool {
        if self.health.state() != Health::BusOff {
            self.off_reported = false;
            return due;
        }
        !std::mem::replace(&mut self.off_reported, true)
    }
    /// STATUS fault bits of the bus state.
    pub fn status_faults(&self) -> u16 {
        self.health.status_faults()
    }

    /// One received error frame: decoded, counted, the change (if any) logged.
    pub fn on_error(&mut self, e: &ErrorReport) -> Option<HealthChange> {
        let ch = self.health.on_error(&e.error, e.t_rx_ns);
        if ch.is_none()
            && let Some(n) = self.frames_warn.ready(Instant::now())
        {
            tracing::warn!(
                "{}: CAN error frame on {}: {} ({}); {n} suppressed",
                self.who,
                self.iface,
                e.error.headline(),
                self.health.summary()
            );
        }
        if let Some(c) = ch {
            self.log(c);
        }
        ch
    }

    /// A good frame from the other node: counts towards leaving Recovering.
    pub fn on_good(&mut self, t_ns: i64) -> Option<HealthChange> {
        let ch = self.health.on_good(t_ns);
        if let Some(c) = ch {
            self.log(c);
        }
        ch
    }

    fn log(&mut self, c: HealthChange) {
        let (who, iface) = (self.who, &self.iface);
        match c.to {
            Health::Warning | Health::Passive => {
                if let Some(n) = self.warn.ready(Instant::now()) {
                    tracing::warn!(
                        "{who}: {iface} is {} (was {}): frames still go out, STATUS flags it; {n} \
                            such changes not logged since the last message",
                        c.to,
                        c.from
                    );
                }
            }
            Health::BusOff => tracing::warn!(
                "{who}: {iface} is bus-off: fail-safe, pending commands dropped, nothing sent until \
                    the controller restarts"
            ),
            Health::Recovering => tracing::info!(
                "{who}: {iface} restarted after bus-off: waiting for {CONFIRM_FRAMES} good frames"
            ),
            Health::Active if c.from == Health::Recovering => tracing::info!(
                "{who}: {iface} back after bus-off: resuming after two consecutive in-order frames"
            ),
            Health::Active => tracing::info!("{who}: {iface} is error-active again"),
        }
    }

    /// The summary line (`bus health …`).
    pub fn summary(&self) -> String {
        self.health.summary()
    }
}
