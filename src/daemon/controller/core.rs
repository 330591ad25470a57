//! Building the core, what it tells the shell, the time grid and the
//! deadlines.

use super::*;

impl ControllerCore {
    /// Build from a validated config (law, design, reference, `[controller]`).
    pub fn new(cfg: &LoopConfig, base: Option<&Path>) -> anyhow::Result<ControllerCore> {
        let design = Design::new(cfg)?;
        let multirate = multirate::Multirate::for_config(cfg, &design)?;
        let ppc = ppc::ControllerPpc::for_config(cfg, &design)?;
        let n = design.plant.n();
        let h = cfg.timing.h;
        let law = TrackingLaw::new(&design, cfg.build_law(&design.law_context())?);
        let mut bounds = [0usize; MAX_STATES + 1];
        let mut packets = 1;
        bounds[1] = n;
        if let LawSpec::MultiPacket { packets: sizes, .. } = &cfg.law {
            packets = sizes.len();
            for (i, s) in sizes.iter().enumerate() {
                bounds[i + 1] = bounds[i] + s;
            }
        }
        let reference = ReferenceGen::new(&cfg.reference, base)?;
        let ca = cfg
            .network
            .ca
            .build(cfg.sim.seed, crate::net::STREAM_CA, "network.ca")?;
        let tau_ca = ca
            .delay
            .mean()
            .filter(|m| m.is_finite() && *m >= 0.0 && *m < crate::control::limits::max_delay(h))
            .unwrap_or(0.0);
        let ctl = &cfg.controller;
        let w = ctl.seq_window;
        let h_ns = (h * 1e9).round() as i64;
        let future_tol_ns = if ctl.delay_source == DelaySource::Timestamp {
            FUTURE_TOLERANCE_NS
        } else {
            h_ns.max(FUTURE_TOLERANCE_NS)
        };
        let limits = Bounds::new(cfg, n);
        let d_max = DisturbanceGen::new(&cfg.disturbance, h, cfg.sim.seed, base)?.bound();
        let envelope = Envelope::new(
            &design.sim_plant,
            h,
            limits.u_max(),
            d_max,
            ctl.state_jump_margin,
        )
        .context("physics envelope of the sensor plausibility check")?;
        Ok(ControllerCore {
            n,
            h,
            h_ns,
            fd: cfg.can.fd,
            law,
            bounds,
            packets,
            reference,
            delay_source: ctl.delay_source,
            failsafe_periods: ctl.failsafe_periods,
            safe_command: ctl.safe_command,
            time_triggered: ctl.time_triggered,
            sync_producer: ctl.sync_producer,
            trackers: std::array::from_fn(|_| SeqTracker::new(w)),
            assembler: SampleAssembler::new(),
            pending: None,
            ready: None,
            newest_k: None,
            last_decided: None,
            base: None,
            missing: 0,
            mode: CtlMode::Init,
            recover: None,
            bus_hold: false,
            future_tol_ns,
            warn: std::array::from_fn(|_| RateLimit::new(Duration::from_secs(1))),
            limits,
            envelope,
            stream: SeqTracker::with_max_delta(128, ctl.max_delta()),
            run: ErrorRun::new(ctl.implausible_failsafe),
            prev_x: None,
            seq_offset: 0,
            last_u: 0.0,
            tau_sc: 0.0,
            tau_ca,
            fixed_tau: cfg.playout.map(|p| p.split()),
            report_sc: [(0, 0.0); 16],
            report_sc_valid: 0,
            report_latest: None,
            sync_times: [(0, 0); 16],
            sync_valid: 0,
            multirate,
            ppc,
            stats: CtlStats::default(),
        })
    }

    pub fn mode(&self) -> CtlMode {
        self.mode
    }
    pub fn stats(&self) -> CtlStats {
        self.stats
    }
    pub fn h(&self) -> f64 {
        self.h
    }
    pub fn n(&self) -> usize {
        self.n
    }
    /// τca the law is given (configured mean until a gateway report arrives).
    pub fn tau_ca(&self) -> f64 {
        self.tau_ca
    }
    /// The current τsc estimate (s).
    pub fn tau_sc(&self) -> f64 {
        self.tau_sc
    }

    /// `[limits]` of commands and states.
    pub fn limits(&self) -> &Bounds {
        &self.limits
    }

    /// The bus went off: fail-safe (if not already), and every packet is
    /// ignored until [`bus_back`](Self::bus_back).
    pub fn bus_off(&mut self) {
        if self.bus_hold {
            return;
        }
        self.bus_hold = true;
        self.stats.failsafe_bus_off += 1;
        if self.mode != CtlMode::FailSafe {
            self.enter_failsafe();
        }
    }

    /// The bus is trusted again (restart confirmed): packets count again and
    /// the fail-safe ends after [`RECOVER_SAMPLES`] consecutive in-order samples.
    pub fn bus_back(&mut self) {
        self.bus_hold = false;
        self.recover = None;
    }

    /// Whether the bus holds the controller in fail-safe.
    pub fn bus_held(&self) -> bool {
        self.bus_hold
    }

    /// A command the shell did not send because the bus is off.
    pub fn count_withheld(&mut self) {
        self.stats.commands_withheld += 1;
    }

    /// The shell's latest-wins command slot: attempts that found the transmit
    /// queue full, commands replaced by a newer one, dropped at a bus-off.
    pub fn set_tx_counts(&mut self, queue_full: u64, replaced: u64, discarded: u64) {
        self.stats.tx_queue_full = queue_full;
        self.stats.commands_replaced = replaced;
        self.stats.commands_discarded = discarded;
    }

    /// One command went out (the shell counts what it sends).
    pub fn count_command(&mut self) {
        self.stats.commands += 1;
    }

    /// The `sample_ref` of a command for the newest decided sample (0 before any).
    pub fn last_sample_ref(&self) -> u8 {
        self.last_decided
            .map_or(0, |k| (k as u8).wrapping_add(self.seq_offset) & 0x0F)
    }

    /// The command sent on a clean stop / in fail-safe.
    pub fn safe_u(&self) -> f64 {
        match self.safe_command {
            SafeCommand::Zero => 0.0,
            SafeCommand::Hold => self.last_u,
        }
    }
    /// Sequence-tracker counts summed over the components.
    pub fn seq_counts(&self) -> can::SeqCounts {
        let mut c = can::SeqCounts::default();
        for t in &self.trackers {
            let s = t.counts();
            c.in_order += s.in_order;
            c.gaps += s.gaps;
            c.lost += s.lost;
            c.late += s.late;
            c.duplicate += s.duplicate;
            c.stale += s.stale;
        }
        c
    }

    /// Sample instant of k on the newest time grid (realtime ns).
    pub(super) fn t_of(&self, k: u64) -> Option<i64> {
        self.base
            .map(|(k0, t0)| t0 + (k as i64 - k0 as i64) * self.h_ns)
    }

    /// When the next undecided sample is due at the latest (event-driven mode).
    pub fn next_deadline(&self) -> Option<i64> {
        if self.time_triggered || self.mode == CtlMode::Init {
            return None;
        }
        let k = self.last_decided.map_or(0, |k| k + 1);
        self.t_of(k).map(|t| t + self.h_ns)
    }

    /// k of a packet and the counter offset it implies. Normally k ≡ seq −
    /// offset (mod 256), the one nearest the period its stamp falls in on the
    /// current time grid (robust to silences longer than 128 periods); without
    /// a grid, the one nearest the newest k. In fail-safe a counter that
    /// disagrees with its stamp's period by more than 2 is a restarted sensor:
    /// its k is the period of its stamp (the caller counts it late if that
    /// period is decided already) and the offset becomes its counter − k, so
    /// that no counter value can move the period count away from the time.
    pub(super) fn unwrap_k(&self, seq: u8, stamp_ns: i64) -> (u64, u8) {
        let c = seq.wrapping_sub(self.seq_offset);
        let near = |est: i64| -> u64 {
            let d = c.wrapping_sub(est as u8) as i8;
            (est + i64::from(d)).max(0) as u64
        };
        let k_time = self.base.map(|b| timing::period_of(b, self.h_ns, stamp_ns));
        let on_grid = match (k_time, self.newest_k) {
            (Some(kt), _) => near(kt),
            (None, Some(nk)) => near(nk as i64),
            (None, None) => u64::from(c),
        };
        if self.mode == CtlMode::FailSafe
            && let Some(kt) = k_time
            && (on_grid as i64 - kt).abs() > 2
        {
            let k = kt.max(0) as u64;
            return (k, seq.wrapping_sub(k as u8));
        }
        // The same sensor (possibly only late: the caller counts it).
        (on_grid, self.seq_offset)
    }

    /// Deadline steps due at `now_ns` (call until it returns None).
    pub fn poll_deadline(&mut self, now_ns: i64) -> Option<Step> {
        let due = self.next_deadline()?;
        if now_ns < due {
            return None;
        }
        let k = self.last_decided.map_or(0, |k| k + 1);
        if let Some((pk, _)) = self.pending
            && pk == k
            && let Some(s) = self.assembler.take()
        {
            let rx = self.pending_rx(k, due);
            self.pending = None;
            return Some(self.decide(k, Some(&s), rx));
        }
        Some(self.decide(k, None, 0))
    }

    pub(super) fn pending_rx(&self, _k: u64, fallback: i64) -> i64 {
        self.pending.map_or(fallback, |(_, rx)| rx)
    }

    /// Time-triggered mode: one step per local tick at `now_ns`.
    pub fn on_tick(&mut self, _now_ns: i64) -> Option<Step> {
        if !self.time_triggered || self.mode == CtlMode::Init {
            return None;
        }
        if let Some((k, s, rx)) = self.ready.take() {
            return Some(self.decide(k, Some(&s), rx));
        }
        if let Some((k, rx)) = self.pending
            && let Some(s) = self.assembler.take()
        {
            self.pending = None;
            return Some(self.decide(k, Some(&s), rx));
        }
        let k = self.last_decided.map_or(0, |k| k + 1);
        Some(self.decide(k, None, 0))
    }

    /// A gateway delay report.
    pub fn on_report(&mut self, r: &DelayReport) {
        let Some(d) = r.delay_us else { return };
        let d = f64::from(d) * 1e-6;
        match r.frame {
            FrameKind::Sensor(_) | FrameKind::SensorFd => {
                let i = usize::from(r.frame_seq & 0x0F);
                self.report_sc[i] = (r.frame_seq, d);
                self.report_sc_valid |= 1 << i;
                self.report_latest = Some(d);
            }
            FrameKind::Command(_) if d < crate::control::limits::max_delay(self.h) => {
                self.tau_ca = d
            }
            _ => {}
        }
    }

    /// A SYNC frame seen (received, or sent by us) at `t_ns`.
    pub fn on_sync(&mut self, s: &SyncFrame, t_ns: i64) {
        let i = usize::from(s.counter & 0x0F);
        self.sync_times[i] = (s.counter, t_ns);
        self.sync_valid |= 1 << i;
    }
}
