//! What the plant does with one received frame: commands (verified first in
//! the authenticated mode) applied at their RX instant, delay reports, SYNC,
//! other nodes' STATUS; everything else is counted as a rejection.

use super::shell::Plant;
use super::*;

impl<B: Bus> Plant<'_, B> {
    /// One received frame: a command is applied at its RX instant (never
    /// before `floor`, never after `ceil`, plant time). In SYNC mode a SYNC
    /// returns the k it starts and its RX time.
    pub(super) fn handle(
        &mut self,
        rx: &can::Received,
        floor: f64,
        ceil: f64,
    ) -> anyhow::Result<Option<(u64, i64)>> {
        self.log.rx(&RxEvent::Frame(*rx));
        self.frames_rx += 1;
        self.rx_clocks.note(rx.clock);
        // With auth on, a COMMAND is verified (MAC, freshness) before it is decoded.
        let msg = match self.auth.as_mut() {
            Some(a) if matches!(self.map.kind_of(rx.frame.id), Some(FrameKind::Command(_))) => {
                match a.verify(&rx.frame, &self.map, rx.t_rx_ns) {
                    Ok(v) => Ok(Message::Command(v.command)),
                    Err(e) => {
                        self.rejects.record_auth(&e);
                        if let Some(s) = self.warn.ready(Instant::now()) {
                            tracing::warn!(
                                "plant: rejected command {}: {e} ({}); {s} similar warnings suppressed",
                                rx.frame.candump_body(),
                                e.kind()
                            );
                        }
                        return Ok(None);
                    }
                }
            }
            // [packetized]: every command is a packet of N inputs (plant/ppc.rs).
            _ if self.core.packetized()
                && matches!(self.map.kind_of(rx.frame.id), Some(FrameKind::Command(_))) =>
            {
                crate::can::packet::CommandPacket::decode(&rx.frame, &self.map).map(|p| {
                    self.core.stash_packet(&p);
                    Message::Command(p.command())
                })
            }
            _ => Message::decode_frame(&rx.frame, &self.map),
        };
        match msg {
            Ok(Message::Command(c)) => {
                let ch = self.health.on_good(rx.t_rx_ns);
                self.on_health(ch, rx.t_rx_ns)?;
                self.on_command(&c, rx, floor, ceil)?
            }
            Ok(Message::DelayReport(r)) => {
                self.frames_other += 1;
                if matches!(r.frame, FrameKind::Command(_))
                    && let Some(d) = r.delay_us
                {
                    self.core.on_report(f64::from(d) * 1e-6);
                }
            }
            Ok(Message::Sync(s)) if self.on_sync => {
                match self.core.on_sync(s.counter, rx.t_rx_ns) {
                    Ok(Some(k)) => return Ok(Some((k, rx.t_rx_ns))),
                    Ok(None) => {}
                    Err(e) => {
                        self.rejects.record_implausible(&e);
                        if let Some(n) = self.warn.ready(Instant::now()) {
                            tracing::warn!(
                                "plant: SYNC counter {} rejected as implausible ({}): {e}; {n} similar warnings \
                                suppressed",
                                s.counter,
                                e.kind()
                            );
                        }
                    }
                }
            }
            Ok(Message::Sync(_)) => self.frames_other += 1,
            Ok(Message::Status(st)) => {
                if st.node != NodeKind::Plant {
                    self.frames_other += 1;
                } else {
                    self.rejects.id_conflict += 1;
                    if let Some(s) = self.warn.ready(Instant::now()) {
                        tracing::warn!(
                            "plant: a STATUS frame on this plant's own ID: another node uses it (ID \
                                conflict); {s} suppressed"
                        );
                    }
                }
            }
            Ok(other) => {
                self.rejects.unexpected += 1;
                if let Some(s) = self.warn.ready(Instant::now()) {
                    tracing::warn!(
                        "plant: unexpected {} frame (another sensor on this loop's IDs?); {s} suppressed",
                        other.kind().name()
                    );
                }
            }
            Err(e) => {
                self.rejects.record(&e);
                if let Some(s) = self.warn.ready(Instant::now()) {
                    tracing::warn!(
                        "plant: rejected frame {}: {e}; {s} similar warnings suppressed",
                        rx.frame.candump_body()
                    );
                }
            }
        }
        Ok(None)
    }

    fn on_command(
        &mut self,
        c: &CommandFrame,
        rx: &can::Received,
        floor: f64,
        ceil: f64,
    ) -> anyhow::Result<()> {
        let t = self.to_plant(rx.t_rx_ns).clamp(floor, ceil);
        let stamp_delay = can::stamp_delay_ns(c.t_us, rx.t_rx_ns) as f64 * 1e-9;
        match self.core.on_command(c, t, stamp_delay)? {
            CommandOutcome::Rejected(class) => {
                if let Some(s) = self.warn.ready(Instant::now()) {
                    tracing::warn!(
                        "plant: command seq {} rejected ({class:?}); {s} similar warnings suppressed",
                        c.seq
                    );
                }
            }
            CommandOutcome::Implausible { why, failsafe } => {
                self.rejects.record_implausible(&why);
                if failsafe {
                    let what = format!(
                        "plant: {} implausible commands in a row (the last: {why}): \
                        applying the safe input {} until two consecutive in-order commands \
                        arrive",
                        self.cfg.implausible_failsafe, self.cfg.safe_input
                    );
                    if let Some(m) = self.mode_logged(ActuatorMode::Safe, &what) {
                        tracing::warn!("{m}");
                    }
                } else if let Some(s) = self.warn.ready(Instant::now()) {
                    tracing::warn!(
                        "plant: command seq {} u = {} rejected as implausible ({}): {why}; {s} \
                            similar warnings suppressed",
                        c.seq,
                        c.u,
                        why.kind()
                    );
                }
            }
            CommandOutcome::Applied { .. }
            | CommandOutcome::Held
            | CommandOutcome::Scheduled { .. } => {}
        }
        Ok(())
    }
}
