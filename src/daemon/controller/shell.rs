//! The controller's I/O shell: socket, timer, CSV log, STATUS frames.

use super::*;

/// Options of [`run`] beyond the config (command-line flags).
#[derive(Debug, Clone, Default)]
pub struct ControllerOptions {
    pub duration: Option<Duration>,
    /// Per-period CSV (overrides `controller.log_csv`).
    pub log_csv: Option<String>,
    pub summary_every: Duration,
}

/// Columns of the controller's per-period CSV log.
pub const LOG_COLUMNS: &[&str] = &[
    "k",
    "seq",
    "t",
    "kind",
    "mode",
    "tau_sc",
    "tau_source",
    "tau_ca",
    "alpha",
    "s",
    "u",
    "u_unsat",
    "saturated",
    "lost_packets",
    "compute_us",
    "cmd_seq",
    "packets",
    "duplicate",
    "out_of_order",
    "stale",
    "late",
    "gap_lost",
    "samples_lost",
    "failsafe_entries",
    "rejected",
];

/// Per-period CSV writer (line-buffered: complete rows survive a crash).
pub struct StepLog<W: Write> {
    w: W,
    h: f64,
}

impl<W: Write> StepLog<W> {
    /// Header first; `h` turns k into the `t` column (k·h).
    pub fn new(mut w: W, h: f64) -> std::io::Result<Self> {
        writeln!(w, "{}", LOG_COLUMNS.join(","))?;
        Ok(StepLog { w, h })
    }
    pub fn write(
        &mut self,
        st: &Step,
        compute_us: f64,
        cmd_seq: u8,
        c: &CtlStats,
        rejected: u64,
    ) -> std::io::Result<()> {
        writeln!(
            self.w,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            st.k,
            st.seq,
            st.k as f64 * self.h,
            st.kind.name(),
            st.mode.name(),
            st.tau_sc,
            st.tau_source.name(),
            st.tau_ca,
            st.alpha,
            st.s,
            st.u,
            st.u_unsat,
            u8::from(st.saturated),
            st.lost_packets,
            compute_us,
            cmd_seq,
            c.packets,
            c.packets_duplicate,
            c.packets_out_of_order,
            c.packets_stale,
            c.packets_late,
            c.packets_lost,
            c.samples_lost,
            c.failsafe_entries,
            rejected
        )
    }
    pub fn flush(&mut self) -> std::io::Result<()> {
        self.w.flush()
    }
}

/// Run the controller until `stop` or the duration ends.
pub fn run(
    cfg: &LoopConfig,
    base: Option<&Path>,
    opts: &ControllerOptions,
    stop: &StopFlag,
) -> anyhow::Result<CtlStats> {
    let mut core = ControllerCore::new(cfg, base)?;
    let h = cfg.timing.h;
    let h_ns = (h * 1e9).round() as u64;
    let iface = cfg.can.interface.clone();
    let map = loop_ids(cfg)?;
    let bus = open_bus(
        &iface,
        &BusRole::Loop {
            fd: cfg.can.fd,
            ids: map,
        },
    )?;
    let mut log = BusLog::open(cfg.can.log.as_deref(), &iface)?;
    // Authenticated mode: commands are signed CAN FD frames (src/can/auth.rs).
    let mut auth = crate::daemon::common::load_authenticator(
        cfg,
        base,
        "controller",
        "COMMAND frames are signed 20-byte CAN FD frames",
    )?;
    let csv_path = opts
        .log_csv
        .clone()
        .or_else(|| cfg.controller.log_csv.clone());
    let mut csv = match &csv_path {
        Some(p) => {
            let f = crate::daemon::common::create_output(Path::new(p), "--log-csv")?;
            Some(StepLog::new(LineWriter::new(f), h).with_context(|| format!("--log-csv {p}"))?)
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

    let mut rejects = RejectCounts::default();
    let mut warn = RateLimit::new(Duration::from_secs(1));
    // Send-side warnings (command not sent / not encodable) and mode changes,
    // each at most once a second with the number suppressed.
    let send_warn = std::cell::RefCell::new(RateLimit::new(Duration::from_secs(1)));
    // [fail-safe entries, recoveries]
    let mut mode_warn: [RateLimit; 2] =
        std::array::from_fn(|_| RateLimit::new(Duration::from_secs(1)));
    // Frames other than sensor packets used (reports, SYNC, other nodes'
    // STATUS): with the packet and reject counters they account for every frame.
    let frames_rx = std::cell::Cell::new(0u64);
    let frames_other = std::cell::Cell::new(0u64);
    let mut summary = RateLimit::new(opts.summary_every.max(Duration::from_millis(100)));
    let _ = summary.ready(Instant::now());
    let mut hb = crate::daemon::heartbeat::Heartbeat::new(NodeKind::Controller, cfg.can.heartbeat);
    let mut cmd_seq = 0u8;
    let tx_failed = std::cell::Cell::new(0u64);
    // Deadline steps superseded in the same pass (the controller fell behind):
    // the law steps for each, only the newest command goes on the bus.
    let superseded = std::cell::Cell::new(0u64);
    let mut link = crate::daemon::link::LinkWatch::new("controller");
    let start = MonoTime::now();
    let end = opts.duration.map(|d| start.plus(d));
    let mut timer = PeriodicTimer::starting_at(
        start.plus(Duration::from_nanos(h_ns)),
        Duration::from_nanos(h_ns),
    )?;
    let ticking = ctl.time_triggered || ctl.sync_producer;
    let mut sync_counter = 0u8;

    let mut send_cmd = |core: &mut ControllerCore,
                        log: &mut BusLog,
                        csv: &mut Option<StepLog<LineWriter<std::fs::File>>>,
                        rejects: &RejectCounts,
                        st: &Step,
                        transmit: bool|
     -> anyhow::Result<()> {
        if !transmit {
            superseded.set(superseded.get() + 1);
            if let Some(w) = csv.as_mut() {
                w.write(st, f64::NAN, cmd_seq, &core.stats(), rejects.total())
                    .context("writing --log-csv")?;
            }
            return Ok(());
        }
        let t_ns = can::now_realtime_ns();
        let cmd = CommandFrame {
            seq: cmd_seq,
            index: 0,
            sample_ref: st.seq & 0x0F,
            t_us: can::stamp_us(t_ns),
            u: st.u as f32,
        };
        let mut compute_us = f64::NAN;
        match command_frame(&cmd, &map, auth.as_mut(), t_ns) {
            Ok(f) => match bus.send(&f) {
                Ok(info) => {
                    log.tx(info.t_tx_ns, &f);
                    if st.rx_ns > 0 {
                        compute_us = (info.t_tx_ns - st.rx_ns) as f64 * 1e-3;
                    }
                }
                Err(e) => {
                    tx_failed.set(tx_failed.get() + 1);
                    if e.is_no_can() && !e.is_interface_down() {
                        return Err(crate::daemon::error::socket_error(e));
                    }
                    if let Some(n) = send_warn.borrow_mut().ready(Instant::now()) {
                        tracing::warn!(
                            "controller: command not sent: {e}; {n} similar warnings suppressed"
                        );
                    }
                }
            },
            Err(e) => {
                if let Some(n) = send_warn.borrow_mut().ready(Instant::now()) {
                    tracing::warn!(
                        "controller: command u = {} not encodable: {e}; {n} similar warnings suppressed",
                        st.u
                    );
                }
            }
        }
        core.stats.commands += 1;
        if let Some(w) = csv.as_mut() {
            w.write(st, compute_us, cmd_seq, &core.stats(), rejects.total())
                .context("writing --log-csv")?;
        }
        cmd_seq = cmd_seq.wrapping_add(1);
        Ok(())
    };

    // One received event: deadlines due by its RX time, then the frame.
    #[allow(clippy::type_complexity)]
    let on_event = |core: &mut ControllerCore,
                    log: &mut BusLog,
                    csv: &mut Option<StepLog<LineWriter<std::fs::File>>>,
                    rejects: &mut RejectCounts,
                    warn: &mut RateLimit,
                    send_cmd: &mut dyn FnMut(
        &mut ControllerCore,
        &mut BusLog,
        &mut Option<StepLog<LineWriter<std::fs::File>>>,
        &RejectCounts,
        &Step,
        bool,
    ) -> anyhow::Result<()>,
                    ev: RxEvent|
     -> anyhow::Result<()> {
        match ev {
            RxEvent::Frame(rx) => {
                log.rx(&RxEvent::Frame(rx));
                frames_rx.set(frames_rx.get() + 1);
                let mut due = None;
                while let Some(st) = core.poll_deadline(rx.t_rx_ns) {
                    if let Some(prev) = due.replace(st) {
                        send_cmd(core, log, csv, rejects, &prev, false)?;
                    }
                }
                if let Some(st) = due {
                    send_cmd(core, log, csv, rejects, &st, true)?;
                }
                match Message::decode_frame(&rx.frame, &map) {
                    Ok(msg) => {
                        if matches!(msg, Message::DelayReport(_))
                            || matches!(msg, Message::Sync(_) if !ctl.sync_producer)
                            || matches!(msg, Message::Status(s) if s.node != NodeKind::Controller)
                        {
                            frames_other.set(frames_other.get() + 1);
                        }
                        for st in core
                            .on_message(&msg, rx.t_rx_ns, rejects)
                            .into_iter()
                            .flatten()
                        {
                            send_cmd(core, log, csv, rejects, &st, true)?;
                        }
                    }
                    Err(e) => {
                        rejects.record(&e);
                        if let Some(s) = warn.ready(Instant::now()) {
                            tracing::warn!(
                                "controller: rejected frame {}: {e}; {s} similar warnings suppressed",
                                rx.frame.candump_body()
                            );
                        }
                    }
                }
            }
            RxEvent::Error(_) => {
                rejects.error_frames += 1;
                frames_rx.set(frames_rx.get() + 1);
                log.rx(&ev);
                if let Some(s) = warn.ready(Instant::now()) {
                    tracing::warn!("controller: CAN error frame on {iface}; {s} suppressed");
                }
            }
        }
        Ok(())
    };

    let result: anyhow::Result<()> = (|| {
        let mut prev_mode = core.mode();
        let mut fs_implausible_seen = 0;
        loop {
            if stop.is_stopped() || end.is_some_and(|e| MonoTime::now() >= e) {
                return Ok(());
            }
            // Frames already queued first (by their RX time), so that a period
            // whose packets sit in our queue is not declared lost by "now".
            while let Some(ev) = link.recv(bus.try_recv(), Duration::from_millis(5))? {
                on_event(
                    &mut core,
                    &mut log,
                    &mut csv,
                    &mut rejects,
                    &mut warn,
                    &mut send_cmd,
                    ev,
                )?;
            }
            let now_ns = can::now_realtime_ns();
            let mut due = None;
            while let Some(st) = core.poll_deadline(now_ns) {
                if let Some(prev) = due.replace(st) {
                    send_cmd(&mut core, &mut log, &mut csv, &rejects, &prev, false)?;
                }
            }
            if let Some(st) = due {
                send_cmd(&mut core, &mut log, &mut csv, &rejects, &st, true)?;
            }
            if ticking && MonoTime::now() >= timer.deadline(timer.next_k()) {
                let tick = timer.wait()?;
                // The counter follows the periods, also those the timer skipped
                // after an overrun: the plant's period count follows the time.
                sync_counter = sync_counter.wrapping_add(tick.missed_periods as u8);
                if ctl.sync_producer {
                    let t_ns = can::now_realtime_ns();
                    let s = SyncFrame {
                        counter: sync_counter,
                        t_us: can::stamp_us(t_ns),
                    };
                    if let Ok(f) = s.encode(&map) {
                        match bus.send(&f) {
                            Ok(info) => {
                                log.tx(info.t_tx_ns, &f);
                                core.on_sync(&s, info.t_tx_ns);
                            }
                            Err(_) => tx_failed.set(tx_failed.get() + 1),
                        }
                    }
                    sync_counter = sync_counter.wrapping_add(1);
                }
                if let Some(st) = core.on_tick(can::now_realtime_ns()) {
                    send_cmd(&mut core, &mut log, &mut csv, &rejects, &st, true)?;
                }
            }
            if core.mode() != prev_mode {
                let s = core.stats();
                match core.mode() {
                    CtlMode::FailSafe => {
                        if let Some(n) = mode_warn[0].ready(Instant::now()) {
                            let why = if s.failsafe_implausible > fs_implausible_seen {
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
                        fs_implausible_seen = s.failsafe_implausible;
                    }
                    CtlMode::Running if prev_mode == CtlMode::FailSafe => {
                        if let Some(n) = mode_warn[1].ready(Instant::now()) {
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
                prev_mode = core.mode();
            }
            heartbeat(&mut hb, &bus, &map, &core, &rejects, &mut log, &mut link);
            if summary.ready(Instant::now()).is_some() {
                let s = core.stats();
                tracing::info!(
                    "controller: {:?}, tau_sc {:.3} ms, samples complete {} partial {} lost {}; packets dup \
                        {} out-of-order {} late {} stale {} lost {}; fail-safe entries {}; law errors {}; \
                            rejected {} ({})",
                    core.mode(),
                    core.tau_sc * 1e3,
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
            // Sleep until a frame, the next deadline/tick or heartbeat.
            let mut wait_ns = (hb.every().as_nanos() as u64).min(h_ns) as i64;
            if let Some(d) = core.next_deadline() {
                wait_ns = wait_ns.min(d - can::now_realtime_ns());
            }
            if ticking {
                wait_ns = wait_ns.min(timer.deadline(timer.next_k()).signed_since(MonoTime::now()));
            }
            let wait = Duration::from_nanos(wait_ns.max(0) as u64);
            if let Some(ev) =
                link.recv(bus.recv(Some(wait)), wait.min(Duration::from_millis(20)))?
            {
                on_event(
                    &mut core,
                    &mut log,
                    &mut csv,
                    &mut rejects,
                    &mut warn,
                    &mut send_cmd,
                    ev,
                )?;
            }
        }
    })();
    // Clean stop: the safe command first, then the stopping status.
    let safe = core.safe_u();
    let t_ns = can::now_realtime_ns();
    let k_ref = core
        .last_decided
        .map_or(0, |k| (k as u8).wrapping_add(core.seq_offset) & 0x0F);
    let safe_cmd = CommandFrame {
        seq: cmd_seq,
        index: 0,
        sample_ref: k_ref,
        t_us: can::stamp_us(t_ns),
        u: safe as f32,
    };
    if let Ok(f) = command_frame(&safe_cmd, &map, auth.as_mut(), t_ns)
        && let Ok(info) = bus.send(&f)
    {
        log.tx(info.t_tx_ns, &f);
    }
    let s = core.stats();
    hb.send(
        &bus,
        &map,
        &mut log,
        &mut link,
        NodeState::Stopping,
        0,
        rejects.total(),
        s.samples_lost,
    );
    if let Some(w) = csv.as_mut() {
        let _ = w.flush();
    }
    log.flush();
    tracing::info!(
        "controller: stopped (sent safe command u = {safe}); commands {} (clipped at u_max = {}: {}), \
            samples complete {} partial {} lost {}; packets {} (used {}, dup {}, out-of-order {}, late {}, \
            stale {} of which future-stamped {}, implausible {}, lost {}); fail-safe entries {} (by \
            implausible packets {}), recoveries {} (packets held in fail-safe awaiting a confirming sample \
            {}); law errors {}; frames received {} (other {}); rejected frames {} ({}); tx failures {}; \
            missed deadlines whose command was superseded {}; interface outages {}",
        s.commands,
        core.limits.u_max(),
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
        frames_rx.get(),
        frames_other.get(),
        rejects.total(),
        rejects.summary(),
        tx_failed.get(),
        superseded.get(),
        link.outages
    );
    result.map(|_| s)
}

/// The COMMAND frame for `cmd`: classic, or signed CAN FD in the
/// authenticated mode (`can.auth_key`, src/can/auth.rs).
fn command_frame(
    cmd: &CommandFrame,
    map: &IdMap,
    auth: Option<&mut crate::can::auth::Authenticator>,
    t_ns: i64,
) -> Result<can::WireFrame, crate::can::auth::AuthError> {
    match auth {
        Some(a) => a.sign(cmd, map, t_ns),
        None => cmd.encode(map).map_err(crate::can::auth::AuthError::from),
    }
}

/// STATUS when due: fail-safe → SENSOR_TIMEOUT, rejected frames → BAD_FRAMES,
/// sequence anomalies → SEQ_ANOMALY (plus INTERFACE_DOWN from the link).
fn heartbeat(
    hb: &mut crate::daemon::heartbeat::Heartbeat,
    bus: &impl Bus,
    map: &IdMap,
    core: &ControllerCore,
    rejects: &RejectCounts,
    log: &mut BusLog,
    link: &mut crate::daemon::link::LinkWatch,
) {
    let state = core.mode().node_state();
    if !hb.due(state) {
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
    hb.send(
        bus,
        map,
        log,
        link,
        state,
        faults,
        rejects.total(),
        s.samples_lost,
    );
}
