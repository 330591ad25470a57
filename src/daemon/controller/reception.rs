//! Packet reception: classification, plausibility, reassembly, the
//! fail-safe's recovery and the frames that are not samples.

use super::*;

impl ControllerCore {
    /// A decoded frame received at `rx_ns`: the steps it triggers (at most
    /// two: an older partial sample it supersedes, and its own).
    pub fn on_message(
        &mut self,
        msg: &Message,
        rx_ns: i64,
        rejects: &mut RejectCounts,
    ) -> [Option<Step>; 2] {
        match msg {
            Message::Sensor(p) => self.on_sensor(p, rx_ns, rejects),
            Message::SensorFd(p) => [self.on_sensor_fd(p, rx_ns, rejects), None],
            Message::DelayReport(r) => {
                self.on_report(r);
                [None, None]
            }
            Message::Sync(s) => {
                if self.sync_producer {
                    // We send the loop's SYNC and never receive our own
                    // frames: another node uses our ID (it must not move the
                    // SYNC-relative delay measurement).
                    rejects.id_conflict += 1;
                } else {
                    self.on_sync(s, rx_ns);
                }
                [None, None]
            }
            Message::Status(st) => {
                if st.node == NodeKind::Controller {
                    rejects.id_conflict += 1;
                }
                [None, None]
            }
            Message::Command(_) => {
                // Another controller on this loop's IDs.
                rejects.unexpected += 1;
                [None, None]
            }
        }
    }

    /// Classify one sensor packet (its state components `values`): the k it
    /// belongs to when it is fresh, in order and plausible; None otherwise
    /// (counted). A packet rejected as implausible changes no tracker, grid
    /// or counter state: one forged frame cannot become the reference that
    /// the real sensor is measured against.
    pub(super) fn classify(
        &mut self,
        slot: usize,
        seq: u8,
        t_us: u32,
        rx_ns: i64,
        values: &[(usize, f32)],
        rejects: &mut RejectCounts,
    ) -> Option<u64> {
        self.classify_for(slot, seq, (t_us, 0), rx_ns, values, 0, rejects)
    }

    /// As [`classify`](Self::classify), for a packet stamped `offset_ns`
    /// after its period's start (`stamp` = (t_us, offset): the period grid
    /// and the recovery run see t_us − offset, the future and age checks
    /// t_us itself) that serves the decision of period k + `serves`: late
    /// only once that period is decided (multirate outputs: jζ, 1).
    #[allow(clippy::too_many_arguments)]
    pub(super) fn classify_for(
        &mut self,
        slot: usize,
        seq: u8,
        stamp: (u32, i64),
        rx_ns: i64,
        values: &[(usize, f32)],
        serves: u64,
        rejects: &mut RejectCounts,
    ) -> Option<u64> {
        let (t_us, offset_ns) = stamp;
        self.stats.packets += 1;
        if self.bus_hold {
            self.stats.packets_bus_off += 1;
            return None;
        }
        let stamp_ns = can::unwrap_stamp_ns(t_us, rx_ns);
        if stamp_ns - rx_ns > self.future_tol_ns {
            // Stamped after its reception: not a sample of our clock, e.g. an old
            // frame replayed at a multiple of the 2^20 µs stamp wrap.
            self.stats.packets_future += 1;
            self.stats.packets_stale += 1;
            if let Some(n) = self.warn[0].ready(rx_ns) {
                tracing::warn!(
                    "controller: sensor packet seq {seq} stamped {:.1} ms after its reception rejected \
                        (replayed?); {n} similar suppressed",
                    (stamp_ns - rx_ns) as f64 * 1e-6
                );
            }
            return None;
        }
        if self.mode != CtlMode::Running && rx_ns - stamp_ns >= self.h_ns {
            // Starting or recovering: a packet older than h (Assumption 1) is a
            // leftover, not the start of a fresh sample stream.
            self.stats.packets_late += 1;
            return None;
        }
        // A state no plant inside its bounds can have, in every mode.
        if let Some(e) = values
            .iter()
            .find_map(|&(i, v)| self.limits.check_component(i, v).err())
        {
            self.implausible(e, seq, rx_ns, rejects);
            return None;
        }
        // the period grid: the start of the packet's period
        let stamp_ns = stamp_ns - offset_ns;
        if self.mode == CtlMode::FailSafe && !self.confirms_recovery(seq, stamp_ns, rx_ns) {
            return None;
        }
        if self.mode == CtlMode::Running
            && let SeqClass::Jump { ahead } = self.stream.classify(seq)
        {
            self.implausible(Implausible::CounterJump { ahead }, seq, rx_ns, rejects);
            return None;
        }
        match self.trackers[slot].classify(seq) {
            SeqClass::First | SeqClass::InOrder | SeqClass::Gap { .. } => {}
            _ => {
                match self.trackers[slot].observe(seq) {
                    SeqClass::Duplicate => self.stats.packets_duplicate += 1,
                    SeqClass::Late { .. } => self.stats.packets_out_of_order += 1,
                    _ => self.stats.packets_stale += 1,
                }
                return None;
            }
        }
        let (k, offset) = self.unwrap_k(seq, stamp_ns);
        if self.last_decided.is_some_and(|l| k + serves <= l) {
            // Its deadline passed: decided already (lost/partial), never twice.
            self.trackers[slot].observe(seq);
            self.stats.packets_late += 1;
            return None;
        }
        if self.mode == CtlMode::Running {
            // Its period must have begun by its RX time, its counter must name
            // the period its stamp falls in ...
            if let Some(base) = self.base
                && let Err(e) =
                    timing::check_taken_by(k, base, self.h_ns, rx_ns, self.future_tol_ns)
                        .and_then(|_| timing::check_stamp_period(k, base, self.h_ns, stamp_ns))
            {
                self.implausible(e, seq, rx_ns, rejects);
                return None;
            }
            // ... and its state be reachable from the previous sample.
            if let Some((kp, xp)) = self.prev_x
                && let Some(e) = values
                    .iter()
                    .find_map(|&(i, v)| self.envelope.check(i, v, &xp, k.saturating_sub(kp)).err())
            {
                self.implausible(e, seq, rx_ns, rejects);
                return None;
            }
        }
        if let SeqClass::Gap { lost } = self.trackers[slot].observe(seq) {
            self.stats.packets_lost += u64::from(lost);
        }
        if self.stream.classify(seq).is_new() {
            self.stream.observe(seq);
        }
        self.run.ok();
        self.stats.packets_used += 1;
        self.seq_offset = offset;
        if self.newest_k.is_none_or(|nk| k > nk) || self.mode == CtlMode::FailSafe {
            self.newest_k = Some(k);
        }
        Some(k)
    }

    /// A well-formed packet not believed: counted by kind, warned about at most
    /// once a second; `implausible_failsafe` of them in a row while running
    /// put the controller in fail-safe.
    pub(super) fn implausible(
        &mut self,
        e: Implausible,
        seq: u8,
        rx_ns: i64,
        rejects: &mut RejectCounts,
    ) {
        rejects.record_implausible(&e);
        self.stats.packets_implausible += 1;
        if let Some(n) = self.warn[2].ready(rx_ns) {
            tracing::warn!(
                "controller: sensor packet seq {seq} rejected as implausible ({}): {e}; {n} similar \
                    suppressed",
                e.kind()
            );
        }
        if self.mode == CtlMode::Running && self.run.error() {
            self.stats.failsafe_implausible += 1;
            self.enter_failsafe();
        }
    }

    /// Fail-safe from now on: the counters, the partial sample and the
    /// envelope's start are forgotten (a restarted sensor counts from 0 again).
    pub(super) fn enter_failsafe(&mut self) {
        self.mode = CtlMode::FailSafe;
        self.stats.failsafe_entries += 1;
        for t in &mut self.trackers {
            t.reset();
        }
        self.stream.reset();
        self.recover = None;
        self.assembler.take();
        self.pending = None;
        self.ready = None;
        self.prev_x = None;
        self.reset_outputs();
    }

    /// Fail-safe: whether this fresh packet belongs to the [`RECOVER_SAMPLES`]-th
    /// of consecutive in-order samples (counter + 1 and stamp + h ± h/2 each).
    /// Earlier ones are held: counted, never acted on, not seen by the
    /// sequence trackers (a replayed counter must not make a restarted
    /// sensor's counters look old).
    pub(super) fn confirms_recovery(&mut self, seq: u8, stamp_ns: i64, rx_ns: i64) -> bool {
        let tol = self.h_ns / 2;
        let run = match self.recover {
            // another packet (component) of the same sample
            Some((s, t, n)) if s == seq && (stamp_ns - t).abs() <= tol => n,
            Some((s, t, n))
                if seq == s.wrapping_add(1) && (stamp_ns - t - self.h_ns).abs() <= tol =>
            {
                n.saturating_add(1)
            }
            _ => 1,
        };
        self.recover = Some((seq, stamp_ns, run));
        if run >= RECOVER_SAMPLES {
            return true;
        }
        self.stats.packets_unconfirmed += 1;
        if let Some(n) = self.warn[1].ready(rx_ns) {
            tracing::info!(
                "controller: fail-safe: sensor packet seq {seq} held until {RECOVER_SAMPLES} consecutive \
                    in-order samples confirm the sensor is back; {n} similar suppressed"
            );
        }
        false
    }

    /// A classic sensor packet.
    pub fn on_sensor(
        &mut self,
        p: &SensorFrame,
        rx_ns: i64,
        rejects: &mut RejectCounts,
    ) -> [Option<Step>; 2] {
        if self.multirate.is_some() {
            // ch.5: outputs only (a state frame is another loop's or forged)
            if p.kind != SampleKind::Output {
                rejects.unexpected += 1;
                return [None, None];
            }
            return [self.on_output(p, rx_ns, rejects), None];
        }
        if self.fd || usize::from(p.count) != self.n || p.kind != SampleKind::State {
            rejects.unexpected += 1;
            return [None, None];
        }
        let values = [(usize::from(p.index), p.value)];
        let Some(k) = self.classify(usize::from(p.index), p.seq, p.t_us, rx_ns, &values, rejects)
        else {
            return [None, None];
        };
        self.rebase(k, p.t_us, rx_ns);
        let mut out = [None, None];
        match self.assembler.push(p) {
            can::Assembly::Partial => self.pending = Some((k, rx_ns)),
            can::Assembly::Complete(s) => {
                self.pending = None;
                out[1] = self.complete(k, s, rx_ns);
            }
            can::Assembly::Superseded(old) => {
                let (ok, _) = self.unwrap_k(old.seq, can::unwrap_stamp_ns(old.t_us, rx_ns));
                let old_rx = self.pending_rx(ok, rx_ns);
                self.pending = Some((k, rx_ns));
                if self.last_decided.is_none_or(|l| ok > l) {
                    out[0] = self.complete(ok, old, old_rx);
                }
            }
            can::Assembly::Ignored => {}
        }
        out
    }

    /// A CAN FD sensor frame (the whole sample).
    pub fn on_sensor_fd(
        &mut self,
        p: &SensorFdFrame,
        rx_ns: i64,
        rejects: &mut RejectCounts,
    ) -> Option<Step> {
        if !self.fd || usize::from(p.count) != self.n || p.kind != SampleKind::State {
            rejects.unexpected += 1;
            return None;
        }
        let mut values = [(0usize, 0f32); MAX_STATES];
        for (i, v) in values.iter_mut().enumerate() {
            *v = (i, p.values[i]);
        }
        let values = &values[..usize::from(p.count).min(MAX_STATES)];
        let k = self.classify(MAX_STATES, p.seq, p.t_us, rx_ns, values, rejects)?;
        self.rebase(k, p.t_us, rx_ns);
        let have = if p.count >= 8 {
            0xFF
        } else {
            (1u8 << p.count) - 1
        };
        let s = Sample {
            seq: p.seq,
            count: p.count,
            kind: p.kind,
            t_us: p.t_us,
            values: p.values,
            have,
        };
        self.complete(k, s, rx_ns)
    }

    pub(super) fn rebase(&mut self, k: u64, t_us: u32, rx_ns: i64) {
        if self.base.is_none_or(|(k0, _)| k >= k0) || self.mode == CtlMode::FailSafe {
            self.base = Some((k, can::unwrap_stamp_ns(t_us, rx_ns)));
        }
        if self.mode == CtlMode::Init {
            // First sample: decisions start here.
            self.last_decided = k.checked_sub(1);
            self.mode = CtlMode::Running;
        } else if self.mode == CtlMode::FailSafe {
            // Samples are back: the periods in between are not stepped one by one.
            self.last_decided = k.checked_sub(1).max(self.last_decided);
            self.missing = 0;
        }
    }

    pub(super) fn complete(&mut self, k: u64, s: Sample, rx_ns: i64) -> Option<Step> {
        if self.time_triggered {
            self.ready = Some((k, s, rx_ns));
            return None;
        }
        Some(self.decide(k, Some(&s), rx_ns))
    }
}
