//! Kernel TX timestamps of the frames a loop daemon sends (`can.tx_stamps`,
//! issue 16 item 3): per frame, the instant the driver took it (`SND`, read
//! from the socket's error queue by [`crate::can::CanBus::poll_tx_stamps`]),
//! set against two instants of ours: the write(2) call, and the instant the
//! frame answers (the controller: the sample's kernel RX stamp, so RX → TX is
//! the controller's latency as the wire sees it; the plant: the sampling
//! instant k h, so the sample's age when it leaves). A clock read before
//! write(2) cannot see a queue or a driver; the stamp can.
//!
//! Off by default: it costs one `recvmsg(MSG_ERRQUEUE)` per stamp, two per
//! frame. Statistics are log-bucket histograms: nothing allocates per frame.

use std::collections::VecDeque;

use crate::can::{StampClock, TxInfo, TxStamp, TxStampKind};

use super::bus::Bus;
use super::gateway::stats::Histogram;

/// Frames sent whose stamp has not arrived yet, at most.
const PENDING: usize = 256;

/// TX stamps of one kind of frame (commands or samples) of one daemon.
pub struct TxStampLog {
    /// What the frames are, for the summary ("command", "sample").
    what: &'static str,
    /// What the reference instant is, for the summary.
    since: &'static str,
    /// (stamp id, reference instant ns) of frames sent, oldest first.
    pending: VecDeque<(u32, i64)>,
    write_to_tx: Histogram,
    ref_to_tx: Histogram,
    clock: Option<StampClock>,
    /// Stamps whose frame never left (qdisc drop, interface down).
    dropped: u64,
    /// Noted frames whose `SND` stamp never came (a later one did).
    missing: u64,
    /// Stamps of frames this log does not track (STATUS, SYNC: the socket
    /// stamps every write).
    other: u64,
    buf: Vec<TxStamp>,
}

impl TxStampLog {
    pub fn new(what: &'static str, since: &'static str) -> Self {
        TxStampLog {
            what,
            since,
            pending: VecDeque::with_capacity(PENDING),
            write_to_tx: Histogram::new(),
            ref_to_tx: Histogram::new(),
            clock: None,
            dropped: 0,
            missing: 0,
            other: 0,
            buf: Vec::with_capacity(64),
        }
    }

    /// A frame went out with `info`; `ref_ns` (CLOCK_REALTIME) is the instant
    /// it answers (0: none; only its write → TX is measured). Without a stamp
    /// id (stamps off) nothing is kept.
    pub fn note(&mut self, info: &TxInfo, ref_ns: i64) {
        let Some(id) = info.stamp_id else { return };
        if self.pending.len() == PENDING {
            self.pending.pop_front();
            self.missing += 1;
        }
        self.pending.push_back((id, ref_ns));
    }

    /// Read the stamps that arrived (non-blocking) and account for them.
    pub fn poll<B: Bus>(&mut self, bus: &B) {
        self.buf.clear();
        if bus.poll_tx_stamps(&mut self.buf).is_err() {
            return; // a socket error shows on the next send/recv
        }
        for i in 0..self.buf.len() {
            let s = self.buf[i];
            self.on_stamp(&s);
        }
    }

    /// One stamp (pure: the tests feed it).
    pub fn on_stamp(&mut self, s: &TxStamp) {
        if s.dropped {
            self.dropped += 1;
            self.forget(s.id);
            return;
        }
        if s.kind != TxStampKind::Sent {
            return; // SCHED: the qdisc's entry, not the wire
        }
        let Some(pos) = self.pending.iter().position(|(id, _)| *id == s.id) else {
            self.other += 1;
            return;
        };
        let (_, ref_ns) = self.pending[pos];
        // Older entries never got their SND stamp (dropped without a report).
        for _ in 0..=pos {
            self.pending.pop_front();
        }
        self.missing += pos as u64;
        self.clock = Some(s.clock);
        if s.clock == StampClock::Hardware {
            return; // the adapter's clock: not comparable with our CLOCK_REALTIME
        }
        if let Some(w) = s.t_user_ns {
            self.write_to_tx.record((s.t_ns - w).max(0) as u64);
        }
        // A frame that answers no instant (a deadline or fail-safe command,
        // noted with 0) has no reference latency.
        if ref_ns > 0 {
            self.ref_to_tx.record((s.t_ns - ref_ns).max(0) as u64);
        }
    }

    fn forget(&mut self, id: u32) {
        if let Some(pos) = self.pending.iter().position(|(i, _)| *i == id) {
            self.pending.remove(pos);
        }
    }

    /// Frames with a `SND` stamp.
    pub fn count(&self) -> u64 {
        self.write_to_tx.count()
    }

    /// (p50, p99, max) of write → TX and of reference → TX, µs.
    pub fn percentiles_us(&self) -> Option<([f64; 3], [f64; 3])> {
        let us = |h: &Histogram| {
            Some([
                h.quantile(0.5)? as f64 * 1e-3,
                h.quantile(0.99)? as f64 * 1e-3,
                h.max()? as f64 * 1e-3,
            ])
        };
        Some((
            us(&self.write_to_tx)?,
            us(&self.ref_to_tx).unwrap_or([f64::NAN; 3]),
        ))
    }

    /// The stop-summary line (None when no stamp came).
    pub fn summary(&self, who: &str) -> Option<String> {
        let (w, r) = self.percentiles_us()?;
        let clock = self.clock.map_or("unknown clock", StampClock::name);
        Some(format!(
            "{who}: kernel TX stamps ({clock}) of {} {}s: write -> TX p50 {:.0} us, p99 {:.0} us, \
             max {:.0} us; {} -> TX p50 {:.0} us, p99 {:.0} us, max {:.0} us; never sent {}, \
             missing {}; stamps of other frames {}",
            self.count(),
            self.what,
            w[0],
            w[1],
            w[2],
            self.since,
            r[0],
            r[1],
            r[2],
            self.dropped,
            self.missing,
            self.other
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info(id: u32, t: i64) -> TxInfo {
        TxInfo {
            t_tx_ns: t,
            retries: 0,
            stamp_id: Some(id),
        }
    }

    fn stamp(id: u32, kind: TxStampKind, t_ns: i64, user: i64) -> TxStamp {
        TxStamp {
            id,
            kind,
            clock: StampClock::Kernel,
            t_ns,
            can_id: Some(0x104),
            t_user_ns: Some(user),
            dropped: false,
            verified: true,
        }
    }

    #[test]
    fn snd_stamps_give_write_and_reference_latencies() {
        let mut log = TxStampLog::new("command", "sample RX");
        log.note(&info(7, 1_000_000), 900_000);
        log.on_stamp(&stamp(7, TxStampKind::Scheduled, 1_010_000, 1_000_000));
        assert_eq!(log.count(), 0, "SCHED is not the wire");
        log.on_stamp(&stamp(7, TxStampKind::Sent, 1_050_000, 1_000_000));
        assert_eq!(log.count(), 1);
        let (w, r) = log.percentiles_us().unwrap();
        // log buckets: within their width of 50 and 150 us
        assert!((w[2] - 50.0).abs() < 1e-9, "{w:?}");
        assert!((r[2] - 150.0).abs() < 1e-9, "{r:?}");
        assert!(w[0] > 40.0 && w[0] <= 50.0 && r[0] > 120.0 && r[0] <= 150.0);
        let line = log.summary("controller").unwrap();
        assert!(
            line.contains("1 commands") && line.contains("sample RX -> TX"),
            "{line}"
        );
    }

    #[test]
    fn dropped_and_unknown_stamps_are_counted_not_measured() {
        let mut log = TxStampLog::new("sample", "sampling instant");
        log.note(&info(1, 0), 0);
        log.note(&info(2, 0), 0);
        let mut d = stamp(1, TxStampKind::Scheduled, 10, 0);
        d.dropped = true;
        log.on_stamp(&d);
        log.on_stamp(&stamp(99, TxStampKind::Sent, 10, 0));
        log.on_stamp(&stamp(2, TxStampKind::Sent, 20, 0));
        assert_eq!((log.count(), log.dropped, log.other), (1, 1, 1));
        // a noted frame passed over by a later stamp is missing
        log.note(&info(3, 0), 0);
        log.note(&info(4, 0), 0);
        log.on_stamp(&stamp(4, TxStampKind::Sent, 30, 0));
        assert_eq!((log.count(), log.missing), (2, 1));
        assert!(log.pending.is_empty());
    }

    #[test]
    fn a_frame_answering_no_instant_has_no_reference_latency() {
        // a deadline step's command (reference 0) beside a sample's
        let mut log = TxStampLog::new("command", "sample RX");
        log.note(&info(1, 1_000_000), 0);
        log.note(&info(2, 2_000_000), 1_900_000);
        log.on_stamp(&stamp(1, TxStampKind::Sent, 1_040_000, 1_000_000));
        log.on_stamp(&stamp(2, TxStampKind::Sent, 2_040_000, 2_000_000));
        assert_eq!((log.count(), log.ref_to_tx.count()), (2, 1));
        let (_, r) = log.percentiles_us().unwrap();
        assert!(
            r[2] > 120.0 && r[2] <= 150.0,
            "140 us, not the epoch: {r:?}"
        );
    }

    #[test]
    fn stamps_off_keeps_nothing() {
        let mut log = TxStampLog::new("command", "sample RX");
        log.note(
            &TxInfo {
                t_tx_ns: 0,
                retries: 0,
                stamp_id: None,
            },
            0,
        );
        assert!(log.pending.is_empty() && log.summary("x").is_none());
    }
}
