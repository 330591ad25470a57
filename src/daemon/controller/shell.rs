//! The controller's I/O shell: socket, timer, CSV log, STATUS frames.

use super::ppc::command_frame;
use super::steplog::tau_summary;
use super::*;
use crate::can::LatestSlot;
use crate::daemon::clocks::RxClocks;
use crate::daemon::health::HealthWatch;
use crate::daemon::heartbeat::Heartbeat;
use crate::daemon::link::LinkWatch;

/// How soon a command waiting for room in the transmit queue is tried again, ns.
const TX_RETRY_NS: i64 = 1_000_000;

/// Options of [`run`] beyond the config (command-line flags).
#[derive(Debug, Clone, Default)]
pub struct ControllerOptions {
    pub duration: Option<Duration>,
    /// Per-period CSV (overrides `controller.log_csv`).
    pub log_csv: Option<String>,
    pub summary_every: Duration,
}

/// Run the controller on SocketCAN until `stop` or the duration ends.
pub fn run(
    cfg: &LoopConfig,
    base: Option<&Path>,
    opts: &ControllerOptions,
    stop: &StopFlag,
) -> anyhow::Result<CtlStats> {
    let core = ControllerCore::new(cfg, base)?;
    let bus = open_loop_bus(cfg)?;
    Controller::new(&bus, core, cfg, base, opts)?.run(stop)
}

/// The CSV log the shell writes.
type Csv = StepLog<LineWriter<std::fs::File>>;

/// The controller on a bus: the core and everything around it (log files,
/// heartbeat, link state, timer, the counters of what the shell saw).
pub struct Controller<'a, B: Bus> {
    bus: &'a B,
    map: IdMap,
    ctl: crate::config::daemon::Controller,
    core: ControllerCore,
    log: BusLog,
    auth: Option<crate::can::auth::Authenticator>,
    csv: Option<Csv>,
    rejects: RejectCounts,
    /// Receive-side warnings (rejected frames, error frames).
    warn: RateLimit,
    /// Send-side warnings (command not sent / not encodable).
    send_warn: RateLimit,
    /// Mode changes: [fail-safe entries, recoveries].
    mode_warn: [RateLimit; 2],
    summary: RateLimit,
    hb: Heartbeat,
    link: LinkWatch,
    /// Error frames → bus state: bus-off holds the core in fail-safe.
    health: HealthWatch,
    /// The command waiting while the transmit queue is full: the newest
    /// replaces it, a bus-off drops it; the loop never blocks on a send.
    tx: LatestSlot<can::WireFrame>,
    /// Kernel TX stamps (`can.tx_stamps`) against the sample RX time `tx_ref_ns`.
    txs: crate::daemon::txstamps::TxStampLog,
    tx_ref_ns: i64,
    tx_queue_full: u64,
    /// RX frames by the clock of their RX time; steps by the source of τsc.
    rx_clocks: RxClocks,
    tau_sources: [u64; 5],
    cmd_seq: u8,
    /// Frames received, and those other than sensor packets used (reports,
    /// SYNC, other nodes' STATUS): with the packet and reject counters they
    /// account for every frame.
    frames_rx: u64,
    frames_other: u64,
    tx_failed: u64,
    /// Deadline steps superseded in the same pass (the controller fell
    /// behind): the law steps for each, only the newest command goes on the bus.
    superseded: u64,
    h_ns: u64,
    end: Option<MonoTime>,
    timer: PeriodicTimer,
    /// Steps on a local timer (time-triggered or SYNC producer).
    ticking: bool,
    sync_counter: u8,
    prev_mode: CtlMode,
    fs_implausible_seen: u64,
}

impl<'a, B: Bus> Controller<'a, B> {
    /// The shell for `core` on `bus` (opened with the loop's [`BusRole::Loop`](crate::daemon::bus::BusRole::Loop)):
    /// opens the candump and CSV logs, loads the authenticator, logs the setup.
    pub fn new(
        bus: &'a B,
        core: ControllerCore,
        cfg: &LoopConfig,
        base: Option<&Path>,
        opts: &ControllerOptions,
    ) -> anyhow::Result<Self> {
        let h = cfg.timing.h;
        let h_ns = (h * 1e9).round() as u64;
        let iface = cfg.can.interface.clone();
        let map = loop_ids(cfg)?;
        let log = BusLog::open(cfg.can.log.as_deref(), &iface)?;
        // Authenticated mode: commands are signed CAN FD frames (src/can/auth.rs).
        let auth = crate::daemon::common::load_authenticator(
            cfg,
            base,
            "controller",
            "COMMAND frames are signed 20-byte CAN FD frames; unsigned, forged, replayed and stale sensor \
                frames are rejected",
        )?;
        let csv_path = opts
            .log_csv
            .clone()
            .or_else(|| cfg.controller.log_csv.clone());
        let csv = match &csv_path {
            Some(p) => {
                let f = crate::daemon::common::create_output(Path::new(p), "--log-csv")?;
                Some(
                    StepLog::new(LineWriter::new(f), h)
                        .with_context(|| format!("--log-csv {p}"))?,
                )
            }
            None => None,
        };
        let ctl = &cfg.controller;
        tracing::info!(
            "controller: {} on {iface} (base 0x{:03X}), law {} ({}), h = {h} s, tau_sc from {:?}, tau_ca {} s \
                until reported, {}, fail-safe after {} periods -> {:?}{}",
            cfg.title,
            map.base(),
            cfg.law.kind(),
            match &cfg.law {
                LawSpec::MultiPacket { .. } => "per-packet hold (ch.7)",
                LawSpec::RandomDelay { .. } => "loss weighting (ch.6)",
                _ => "hold last sample on loss",
            },
            ctl.delay_source,
            core.tau_ca(),
            if ctl.time_triggered {
                "time-triggered"
            } else {
                "event-driven"
            },
            ctl.failsafe_periods,
            ctl.safe_command,
            if ctl.sync_producer {
                ", SYNC producer"
            } else {
                ""
            },
        );
        if ctl.delay_source == DelaySource::Sync && !ctl.sync_producer {
            tracing::info!(
                "controller: delay_source = sync: tau_sc = sample RX - RX time of the SYNC with the same counter \
                    (another node produces SYNC)"
            );
        }
        let mut summary = RateLimit::new(opts.summary_every.max(Duration::from_millis(100)));
        let _ = summary.ready(Instant::now());
        let start = MonoTime::now();
        let timer = PeriodicTimer::starting_at(
            start.plus(Duration::from_nanos(h_ns)),
            Duration::from_nanos(h_ns),
        )?;
        let prev_mode = core.mode();
        Ok(Controller {
            bus,
            map,
            ctl: ctl.clone(),
            log,
            auth,
            csv,
            rejects: RejectCounts::default(),
            warn: RateLimit::new(Duration::from_secs(1)),
            send_warn: RateLimit::new(Duration::from_secs(1)),
            mode_warn: std::array::from_fn(|_| RateLimit::new(Duration::from_secs(1))),
            summary,
            hb: Heartbeat::new(NodeKind::Controller, cfg.can.heartbeat),
            link: LinkWatch::new("controller"),
            health: HealthWatch::new("controller", &cfg.can.interface),
            tx: LatestSlot::new(),
            txs: crate::daemon::txstamps::TxStampLog::new("command", "sample RX"),
            tx_ref_ns: 0,
            tx_queue_full: 0,
            rx_clocks: RxClocks::default(),
            tau_sources: [0; 5],
            cmd_seq: 0,
            frames_rx: 0,
            frames_other: 0,
            tx_failed: 0,
            superseded: 0,
            h_ns,
            end: opts.duration.map(|d| start.plus(d)),
            timer,
            ticking: ctl.time_triggered || ctl.sync_producer,
            sync_counter: 0,
            prev_mode,
            fs_implausible_seen: 0,
            core,
        })
    }

    /// Run until `stop` or the duration ends, then stop cleanly: the safe
    /// command, the stopping STATUS and the final summary.
    pub fn run(mut self, stop: &StopFlag) -> anyhow::Result<CtlStats> {
        let result = self.serve(stop);
        self.finish(result)
    }

    fn serve(&mut self, stop: &StopFlag) -> anyhow::Result<()> {
        loop {
            if stop.is_stopped() || self.end.is_some_and(|e| MonoTime::now() >= e) {
                return Ok(());
            }
            // Frames already queued first (by their RX time), so that a period
            // whose packets sit in our queue is not declared lost by "now".
            while let Some(ev) =
                self.link
                    .recv_on(self.bus, Some(Duration::ZERO), Duration::from_millis(5))?
            {
                self.on_event(ev)?;
            }
            self.flush_deadlines(can::now_realtime_ns())?;
            self.pump_tx()?;
            self.txs.poll(self.bus);
            if self.ticking && MonoTime::now() >= self.timer.deadline(self.timer.next_k()) {
                self.tick()?;
            }
            self.log_mode_change();
            self.heartbeat();
            self.periodic_summary();
            // Sleep until a frame, the next deadline/tick or heartbeat.
            let mut wait_ns = (self.hb.every().as_nanos() as u64).min(self.h_ns) as i64;
            if let Some(d) = self.core.next_deadline() {
                wait_ns = wait_ns.min(d - can::now_realtime_ns());
            }
            if self.ticking {
                wait_ns = wait_ns.min(
                    self.timer
                        .deadline(self.timer.next_k())
                        .signed_since(MonoTime::now()),
                );
            }
            if self.tx.is_pending() {
                // a command waits for room in the transmit queue: try again soon
                wait_ns = wait_ns.min(TX_RETRY_NS);
            }
            let wait = Duration::from_nanos(wait_ns.max(0) as u64);
            if let Some(ev) =
                self.link
                    .recv_on(self.bus, Some(wait), wait.min(Duration::from_millis(20)))?
            {
                self.on_event(ev)?;
            }
        }
    }

    /// Deadline steps due at `now_ns`: the law steps for each, only the
    /// newest command goes on the bus (the others were superseded).
    fn flush_deadlines(&mut self, now_ns: i64) -> anyhow::Result<()> {
        let mut due = None;
        while let Some(st) = self.core.poll_deadline(now_ns) {
            if let Some(prev) = due.replace(st) {
                self.send_cmd(&prev, false)?;
            }
        }
        if let Some(st) = due {
            self.send_cmd(&st, true)?;
        }
        Ok(())
    }

    /// One received event: deadlines due by its RX time, then the frame.
    fn on_event(&mut self, ev: RxEvent) -> anyhow::Result<()> {
        self.frames_rx += 1;
        self.log.rx(&ev);
        let rx = match ev {
            RxEvent::Frame(rx) => rx,
            RxEvent::Error(e) => {
                self.rejects.error_frames += 1;
                let ch = self.health.on_error(&e);
                self.on_health(ch);
                return Ok(());
            }
        };
        self.rx_clocks.note(rx.clock);
        self.flush_deadlines(rx.t_rx_ns)?;
        // With auth on, sensor frames are verified (MAC, freshness) before decoding.
        let sensor = |k| matches!(k, FrameKind::Sensor(_) | FrameKind::SensorFd);
        match crate::daemon::reject::decode_received(self.auth.as_mut(), sensor, &rx, &self.map) {
            Ok(msg) => {
                if matches!(msg, Message::Sensor(_) | Message::SensorFd(_)) {
                    let ch = self.health.on_good(rx.t_rx_ns);
                    self.on_health(ch);
                }
                if matches!(msg, Message::DelayReport(_))
                    || matches!(msg, Message::Sync(_) if !self.ctl.sync_producer)
                    || matches!(msg, Message::Status(s) if s.node != NodeKind::Controller)
                {
                    self.frames_other += 1;
                }
                let steps = self.core.on_message(&msg, rx.t_rx_ns, &mut self.rejects);
                for st in steps.into_iter().flatten() {
                    self.send_cmd(&st, true)?;
                }
            }
            Err(e) => {
                self.rejects.record_frame(&e);
                if let Some(s) = self.warn.ready(Instant::now()) {
                    tracing::warn!(
                        "controller: rejected frame {}: {e}; {s} similar warnings suppressed",
                        rx.frame.candump_body()
                    );
                }
            }
        }
        Ok(())
    }

    /// Act on a bus state change: bus-off holds the core in fail-safe, the
    /// confirmed restart releases it (the two-sample rule then resumes the loop).
    fn on_health(&mut self, change: Option<crate::can::health::HealthChange>) {
        use crate::can::health::Health;
        let Some(c) = change else { return };
        match c.to {
            Health::BusOff => {
                self.core.bus_off();
                self.tx.discard();
                self.sync_tx_counts();
            }
            Health::Active | Health::Warning | Health::Passive if self.core.bus_held() => {
                self.core.bus_back()
            }
            _ => {}
        }
    }

    /// The command of step `st` (only logged when `transmit` is false: a
    /// newer step superseded it).
    fn send_cmd(&mut self, st: &Step, transmit: bool) -> anyhow::Result<()> {
        self.tau_sources[st.tau_source as usize] += 1;
        if !transmit {
            self.superseded += 1;
            return self.write_csv(st, f64::NAN);
        }
        if !self.health.tx_allowed() {
            // Bus-off: a command computed now must never go out after the restart.
            self.core.count_withheld();
            return self.write_csv(st, f64::NAN);
        }
        let t_ns = can::now_realtime_ns();
        let cmd = CommandFrame {
            seq: self.cmd_seq,
            index: 0,
            sample_ref: st.seq & 0x0F,
            t_us: can::stamp_us(t_ns),
            u: st.u as f32,
        };
        let mut compute_us = f64::NAN;
        match command_frame(
            &mut self.core,
            Some(st),
            &cmd,
            &self.map,
            self.auth.as_mut(),
            t_ns,
        ) {
            Ok(f) => {
                self.tx.offer(f);
                self.tx_ref_ns = st.rx_ns;
                if let Some(info) = self.pump_tx()?
                    && st.rx_ns > 0
                {
                    compute_us = (info.t_tx_ns - st.rx_ns) as f64 * 1e-3;
                }
            }
            Err(e) => {
                if let Some(n) = self.send_warn.ready(Instant::now()) {
                    tracing::warn!(
                        "controller: command u = {} not encodable: {e}; {n} similar warnings suppressed",
                        st.u
                    );
                }
            }
        }
        self.core.count_command();
        self.write_csv(st, compute_us)?;
        self.cmd_seq = self.cmd_seq.wrapping_add(1);
        Ok(())
    }

    /// Try to send the pending command once, never blocking: its send info
    /// when it went out; a full queue keeps it pending (a newer command
    /// replaces it); any other error drops it (counted, warned).
    fn pump_tx(&mut self) -> anyhow::Result<Option<can::TxInfo>> {
        let Some(f) = self.tx.take() else {
            return Ok(None);
        };
        let out = match self.bus.try_send(&f) {
            Ok(Some(info)) => {
                self.log.tx(info.t_tx_ns, &f);
                self.txs.note(&info, self.tx_ref_ns);
                Some(info)
            }
            Ok(None) => {
                self.tx_queue_full += 1;
                self.tx.restore(f);
                if let Some(n) = self.send_warn.ready(Instant::now()) {
                    tracing::warn!(
                        "controller: transmit queue of {} full: the command waits, a newer one replaces \
                            it; {n} similar warnings suppressed",
                        self.bus.ifname()
                    );
                }
                None
            }
            Err(e) => {
                self.tx_failed += 1;
                if e.is_no_can() && !e.is_interface_down() {
                    return Err(crate::daemon::error::socket_error(e));
                }
                if let Some(n) = self.send_warn.ready(Instant::now()) {
                    tracing::warn!(
                        "controller: command not sent: {e}; {n} similar warnings suppressed"
                    );
                }
                None
            }
        };
        self.sync_tx_counts();
        Ok(out)
    }

    fn sync_tx_counts(&mut self) {
        self.core
            .set_tx_counts(self.tx_queue_full, self.tx.replaced(), self.tx.discarded());
    }

    fn write_csv(&mut self, st: &Step, compute_us: f64) -> anyhow::Result<()> {
        if let Some(w) = self.csv.as_mut() {
            w.write(
                st,
                compute_us,
                self.cmd_seq,
                &self.core.stats(),
                self.rejects.total(),
            )
            .context("writing --log-csv")?;
        }
        Ok(())
    }

    /// A local tick: the SYNC when we produce it, the time-triggered step.
    fn tick(&mut self) -> anyhow::Result<()> {
        let tick = self.timer.wait()?;
        // The counter follows the periods, also those the timer skipped
        // after an overrun: the plant's period count follows the time.
        self.sync_counter = self.sync_counter.wrapping_add(tick.missed_periods as u8);
        if self.ctl.sync_producer {
            let t_ns = can::now_realtime_ns();
            let s = SyncFrame {
                counter: self.sync_counter,
                t_us: can::stamp_us(t_ns),
            };
            if let Ok(f) = s.encode(&self.map) {
                match self.bus.send(&f) {
                    Ok(info) => {
                        self.log.tx(info.t_tx_ns, &f);
                        self.core.on_sync(&s, info.t_tx_ns);
                    }
                    Err(_) => self.tx_failed += 1,
                }
            }
            self.sync_counter = self.sync_counter.wrapping_add(1);
        }
        if let Some(st) = self.core.on_tick(can::now_realtime_ns()) {
            self.send_cmd(&st, true)?;
        }
        Ok(())
    }

    /// Fail-safe entries and recoveries, logged (rate limited).
    fn log_mode_change(&mut self) {
        let mode = self.core.mode();
        if mode == self.prev_mode {
            return;
        }
        let s = self.core.stats();
        let ctl = &self.ctl;
        match mode {
            CtlMode::FailSafe => {
                if let Some(n) = self.mode_warn[0].ready(Instant::now()) {
                    let why = if self.core.bus_held() {
                        "the bus is off".to_string()
                    } else if s.failsafe_implausible > self.fs_implausible_seen {
                        format!(
                            "{} implausible sensor packets in a row",
                            ctl.implausible_failsafe
                        )
                    } else {
                        format!("no valid sample for {} periods", ctl.failsafe_periods)
                    };
                    tracing::warn!(
                        "controller: {why}: fail-safe, sending {:?} command (entry {}; {n} more \
                            entries not logged since the last message)",
                        ctl.safe_command,
                        s.failsafe_entries
                    );
                }
                self.fs_implausible_seen = s.failsafe_implausible;
            }
            CtlMode::Running if self.prev_mode == CtlMode::FailSafe => {
                if let Some(n) = self.mode_warn[1].ready(Instant::now()) {
                    tracing::info!(
                        "controller: samples back, law reset, loop resumed (recovery {}; {n} more \
                            recoveries not logged since the last message)",
                        s.recoveries
                    )
                }
            }
            CtlMode::Running => tracing::info!("controller: first sample, loop running"),
            CtlMode::Init => {}
        }
        self.prev_mode = mode;
    }

    fn periodic_summary(&mut self) {
        if self.summary.ready(Instant::now()).is_none() {
            return;
        }
        let (core, rejects) = (&self.core, &self.rejects);
        let s = core.stats();
        tracing::info!(
            "controller: {:?}, tau_sc {:.3} ms, samples complete {} partial {} lost {}; packets dup \
                {} out-of-order {} late {} stale {} lost {}; fail-safe entries {}; law errors {}; \
                    rejected {} ({})",
            core.mode(),
            core.tau_sc() * 1e3,
            s.samples_complete,
            s.samples_partial,
            s.samples_lost,
            s.packets_duplicate,
            s.packets_out_of_order,
            s.packets_late,
            s.packets_stale,
            s.packets_lost,
            s.failsafe_entries,
            s.law_errors,
            rejects.total(),
            rejects.summary()
        );
    }

    /// STATUS when due: fail-safe → SENSOR_TIMEOUT, rejected frames → BAD_FRAMES,
    /// sequence anomalies → SEQ_ANOMALY (plus INTERFACE_DOWN from the link).
    fn heartbeat(&mut self) {
        let (core, rejects) = (&self.core, &self.rejects);
        let state = core.mode().node_state();
        if !self.health.status_due(self.hb.due(state)) {
            return;
        }
        let s = core.stats();
        let mut faults = 0;
        if core.mode() == CtlMode::FailSafe {
            faults |= fault::SENSOR_TIMEOUT;
        }
        if rejects.total() > 0 {
            faults |= fault::BAD_FRAMES;
        }
        if rejects.implausible() > 0 {
            faults |= fault::IMPLAUSIBLE;
        }
        if s.packets_duplicate + s.packets_out_of_order + s.packets_stale > 0 {
            faults |= fault::SEQ_ANOMALY;
        }
        faults |= self.health.status_faults();
        self.hb.send(
            self.bus,
            &self.map,
            &mut self.log,
            &mut self.link,
            state,
            faults,
            rejects.total(),
            s.samples_lost,
        );
    }

    /// Clean stop: the safe command first, then the stopping status, the
    /// final summary; `result` is how the loop ended.
    fn finish(mut self, result: anyhow::Result<()>) -> anyhow::Result<CtlStats> {
        // the safe command supersedes a command still waiting for the queue
        if self.tx.take().is_some() {
            self.core.set_tx_counts(
                self.tx_queue_full,
                self.tx.replaced() + 1,
                self.tx.discarded(),
            );
        }
        let core = &self.core;
        let safe = core.safe_u();
        let t_ns = can::now_realtime_ns();
        let safe_cmd = CommandFrame {
            seq: self.cmd_seq,
            index: 0,
            sample_ref: core.last_sample_ref(),
            t_us: can::stamp_us(t_ns),
            u: safe as f32,
        };
        if let Ok(f) = command_frame(
            &mut self.core,
            None,
            &safe_cmd,
            &self.map,
            self.auth.as_mut(),
            t_ns,
        ) && let Ok(info) = self.bus.send(&f)
        {
            self.log.tx(info.t_tx_ns, &f);
        }
        let s = self.core.stats();
        self.hb.send(
            self.bus,
            &self.map,
            &mut self.log,
            &mut self.link,
            NodeState::Stopping,
            0,
            self.rejects.total(),
            s.samples_lost,
        );
        if let Some(w) = self.csv.as_mut() {
            let _ = w.flush();
        }
        self.log.flush();
        tracing::info!(
            "controller: stopped (sent safe command u = {safe}); commands {} (clipped at u_max = {}: {}), \
                samples complete {} partial {} lost {}; packets {} (used {}, dup {}, out-of-order {}, late {}, \
                stale {} of which future-stamped {}, implausible {}, lost {}); fail-safe entries {} (by \
                implausible packets {}), recoveries {} (packets held in fail-safe awaiting a confirming sample \
                {}); law errors {}; frames received {} (other {}); rejected frames {} ({}); tx failures {}; \
                missed deadlines whose command was superseded {}; interface outages {}; {}; fail-safe \
                entries by bus-off {}, packets ignored while the bus was off {}, commands withheld {}; transmit \
                queue full {} times, commands replaced by a newer one {}, dropped at bus-off {}; tau_sc per step from {}; {}",
            s.commands,
            self.core.limits().u_max(),
            s.commands_clipped,
            s.samples_complete,
            s.samples_partial,
            s.samples_lost,
            s.packets,
            s.packets_used,
            s.packets_duplicate,
            s.packets_out_of_order,
            s.packets_late,
            s.packets_stale,
            s.packets_future,
            s.packets_implausible,
            s.packets_lost,
            s.failsafe_entries,
            s.failsafe_implausible,
            s.recoveries,
            s.packets_unconfirmed,
            s.law_errors,
            self.frames_rx,
            self.frames_other,
            self.rejects.total(),
            self.rejects.summary(),
            self.tx_failed,
            self.superseded,
            self.link.outages,
            self.health.summary(),
            s.failsafe_bus_off,
            s.packets_bus_off,
            s.commands_withheld,
            s.tx_queue_full,
            s.commands_replaced,
            s.commands_discarded,
            tau_summary(&self.tau_sources),
            self.rx_clocks.summary()
        );
        if let Some(line) = self.core.ppc_summary() {
            tracing::info!("controller: {line}");
        }
        self.txs.poll(self.bus);
        if let Some(line) = self.txs.summary("controller") {
            tracing::info!("{line}");
        }
        result.map(|_| s)
    }
}
