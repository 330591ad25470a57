//! The plant emulator's I/O shell: the absolute-time period loop (or SYNC
//! frames), CAN I/O, STATUS frames, the trace file.

use super::*;
use crate::daemon::health::HealthWatch;
use crate::daemon::heartbeat::Heartbeat;
use crate::daemon::link::LinkWatch;
use std::collections::VecDeque;

/// Options of [`run`] beyond the config (command-line flags).
#[derive(Debug, Clone, Default)]
pub struct PlantOptions {
    /// Stop after this long (None: until Ctrl-C / SIGTERM).
    pub duration: Option<Duration>,
    /// Trace CSV path (overrides `plant_daemon.trace`).
    pub trace: Option<String>,
    /// Seconds between summary log lines.
    pub summary_every: Duration,
    /// Wake before kh and send at kh (`--sample-lead`, plant/sampling.rs).
    pub sample_lead: super::lead::SampleLead,
}

/// Run the plant emulator on SocketCAN until `stop` or the duration ends.
pub fn run(
    cfg: &LoopConfig,
    base: Option<&Path>,
    opts: &PlantOptions,
    stop: &StopFlag,
) -> anyhow::Result<PlantStats> {
    let core = PlantCore::new(cfg, base)?;
    let bus = open_loop_bus(cfg)?;
    Plant::new(&bus, core, cfg, base, opts)?.run(stop)
}

/// The plant on a bus: the core and everything around it.
pub struct Plant<'a, B: Bus> {
    pub(super) bus: &'a B,
    pub(super) map: IdMap,
    pub(super) core: PlantCore,
    pub(super) cfg: crate::config::daemon::PlantDaemon,
    pub(super) n: usize,
    pub(super) h: f64,
    pub(super) h_ns: i64,
    pub(super) fd: bool,
    /// Samples on SYNC frames instead of the local timer.
    pub(super) on_sync: bool,
    pub(super) log: BusLog,
    pub(super) trace: Option<TraceWriter<LineWriter<std::fs::File>>>,
    /// Authenticated mode: only signed FD COMMAND frames act (src/can/auth.rs).
    pub(super) auth: Option<crate::can::auth::Authenticator>,
    pub(super) rejects: RejectCounts,
    pub(super) warn: RateLimit,
    summary: RateLimit,
    hb: Heartbeat,
    pub(super) link: LinkWatch,
    /// Error frames → bus state: bus-off holds the actuator in its safe state.
    pub(super) health: HealthWatch,
    /// Frames received by the clock of their RX time (the τca measurements').
    pub(super) rx_clocks: crate::daemon::clocks::RxClocks,
    pub(super) timer: PeriodicTimer,
    /// CLOCK_REALTIME ns of sample 0: plant time 0.
    pub(super) t0_real: i64,
    end: Option<MonoTime>,
    /// Frames received between t_k and the next sampling instant: applied
    /// right after sample k.
    pending: Vec<can::Received>,
    /// Timer mode, plant thread behind schedule: frames read from the socket
    /// that were received after the next sampling instant wait here for the
    /// period they belong to (a command for sample k + 1 must not meet sample k).
    pub(super) backlog: VecDeque<can::Received>,
    /// Every frame received, and those used for something other than a command
    /// (delay reports, SYNC in timer mode, other nodes' STATUS): with the
    /// outcome counters they account for every frame (final summary).
    pub(super) frames_rx: u64,
    pub(super) frames_other: u64,
    /// Changes to each actuator mode are logged at most once a second (a flood
    /// of implausible commands can flip the mode every period).
    mode_log: [RateLimit; 4],
    pub(super) k: u64,
    pub(super) tx_failed: u64,
    /// Kernel TX stamps of the samples (`can.tx_stamps`) against k h.
    pub(super) txs: crate::daemon::txstamps::TxStampLog,
    /// `law.kind = "multirate"`: Λ output samples per period (output.rs).
    pub(super) lambda: Option<usize>,
    /// Sampling ahead of kh (sampling.rs).
    pub(super) early: super::lead::Early,
}

impl<'a, B: Bus> Plant<'a, B> {
    /// The shell for `core` on `bus` (opened with the loop's [`BusRole::Loop`](crate::daemon::bus::BusRole::Loop)):
    /// opens the candump log and the trace, loads the authenticator, logs the setup.
    pub fn new(
        bus: &'a B,
        core: PlantCore,
        cfg: &LoopConfig,
        base: Option<&Path>,
        opts: &PlantOptions,
    ) -> anyhow::Result<Self> {
        let n = core.n();
        let h = cfg.timing.h;
        let h_ns = (h * 1e9).round() as i64;
        let iface = cfg.can.interface.clone();
        let map = loop_ids(cfg)?;
        let log = BusLog::open(cfg.can.log.as_deref(), &iface)?;
        let trace_path = opts
            .trace
            .clone()
            .or_else(|| cfg.plant_daemon.trace.clone());
        let trace = match &trace_path {
            Some(p) => {
                let f = crate::daemon::common::create_output(Path::new(p), "trace")?;
                // Line-buffered: every completed row is on disk even after a crash.
                Some(
                    TraceWriter::new(LineWriter::new(f), n)
                        .with_context(|| format!("trace {p}"))?,
                )
            }
            None => None,
        };
        let fd = cfg.can.fd;
        let lambda = crate::closedloop::multirate::bus_lambda(cfg)
            .map_err(crate::daemon::error::DaemonError::Config)?;
        let on_sync = cfg.plant_daemon.sample_on_sync;
        let auth = crate::daemon::common::load_authenticator(
            cfg,
            base,
            "plant",
            "unsigned, forged, replayed and stale COMMAND frames are rejected; SENSOR_FD frames are signed",
        )?;
        tracing::info!(
            "plant: {} on {iface} (base 0x{:03X}, {}), h = {h} s, n = {n}, actuator {:?}, tau_ca from {:?}, hold \
                {} periods then u = {}, sampling on {}",
            cfg.title,
            map.base(),
            match (lambda, fd) {
                (Some(_), _) => "classic CAN, multirate: y at h/lambda, 1 frame/output sample",
                (None, true) => "CAN FD, 1 frame/sample",
                (None, false) => "classic CAN, 1 frame/component",
            },
            cfg.actuator,
            cfg.plant_daemon.delay_source,
            cfg.plant_daemon.hold_timeout_periods,
            cfg.plant_daemon.safe_input,
            if on_sync {
                "SYNC frames"
            } else {
                "the local timer"
            },
        );
        let mut summary = RateLimit::new(opts.summary_every.max(Duration::from_millis(100)));
        let _ = summary.ready(Instant::now());
        let hb = Heartbeat::new(NodeKind::Plant, cfg.can.heartbeat);
        let start = MonoTime::now().plus(Duration::from_millis(20));
        let link = LinkWatch::new("plant");
        let timer = PeriodicTimer::starting_at(start, Duration::from_nanos(h_ns as u64))?;
        let offset = ClockOffset::measure();
        let t0_real = offset.to_real(timer.deadline(0)).as_nanos() as i64;
        Ok(Plant {
            bus,
            map,
            core,
            cfg: cfg.plant_daemon.clone(),
            n,
            h,
            h_ns,
            fd,
            on_sync,
            log,
            trace,
            auth,
            rejects: RejectCounts::default(),
            warn: RateLimit::new(Duration::from_secs(1)),
            summary,
            hb,
            link,
            health: HealthWatch::new("plant", &cfg.can.interface),
            rx_clocks: Default::default(),
            timer,
            t0_real,
            end: opts.duration.map(|d| start.plus(d)),
            pending: Vec::with_capacity(64),
            backlog: VecDeque::new(),
            frames_rx: 0,
            frames_other: 0,
            mode_log: std::array::from_fn(|_| RateLimit::new(Duration::from_secs(1))),
            k: 0,
            tx_failed: 0,
            txs: crate::daemon::txstamps::TxStampLog::new("sample", "sampling instant"),
            lambda,
            early: super::lead::Early::new(opts.sample_lead, h_ns),
        })
    }

    /// Plant time (s since sample 0) of a CLOCK_REALTIME instant.
    pub(super) fn to_plant(&self, t_ns: i64) -> f64 {
        (t_ns - self.t0_real) as f64 * 1e-9
    }

    /// The line for a change to actuator mode `to`, unless one was logged
    /// less than a second ago.
    pub(super) fn mode_logged(&mut self, to: ActuatorMode, what: &str) -> Option<String> {
        self.mode_log[to as usize]
            .ready(Instant::now())
            .map(|n| format!("{what} ({n} more such changes not logged since the last message)"))
    }

    /// Run until `stop` or the duration ends, then stop cleanly: the last
    /// trace row, the stopping (or fault) STATUS, the final summary.
    pub fn run(mut self, stop: &StopFlag) -> anyhow::Result<PlantStats> {
        let result = self.serve(stop);
        self.finish(result)
    }

    fn serve(&mut self, stop: &StopFlag) -> anyhow::Result<()> {
        loop {
            if stop.is_stopped() || self.end.is_some_and(|e| MonoTime::now() >= e) {
                return Ok(());
            }
            // When (and as what k) the next sample is taken.
            let (sample_k, t_k, t_k_ns) = if self.on_sync {
                match self.wait_for_sync(stop)? {
                    Some((kk, t_ns)) => (kk, self.to_plant(t_ns), t_ns),
                    None => {
                        let t = self.to_plant(can::now_realtime_ns());
                        if let Some(m) = self.core.check_timeout(t)?
                            && let Some(line) = self
                                .mode_logged(m, &format!("plant: actuator {m:?} at t = {t:.3} s"))
                        {
                            tracing::warn!("{line}");
                        }
                        self.heartbeat();
                        continue;
                    }
                }
            } else {
                self.until_sampling_instant()?
            };
            self.take_queued(t_k, t_k_ns)?;
            self.check_timeout(t_k)?;
            let (done, x) = self.core.sample(sample_k, t_k)?;
            let late = MonoTime::now().saturating_since(self.timer.deadline(self.k));
            if !self.health.tx_allowed() {
                // Bus-off: a sample taken now must not go out after the restart.
                self.core.count_sample_withheld();
            } else if self.on_sync || late < Duration::from_nanos(self.h_ns as u64) {
                let (_, failed) = self.send_sample(sample_k as u8, t_k_ns, &x);
                self.tx_failed += failed;
                let frames = match self.lambda {
                    Some(_) => 1,
                    None if self.fd => 1,
                    None => self.n as u64,
                };
                self.core.count_sample_sent(frames);
            } else {
                self.core.count_sample_skipped();
            }
            // After an overrun, late-read frames are applied by the next sample instant.
            let pending: Vec<can::Received> = self.pending.drain(..).collect();
            for rx in pending {
                self.handle(&rx, t_k, t_k + self.h)?;
            }
            if let (Some(row), Some(w)) = (done, self.trace.as_mut()) {
                w.write(&row).context("writing the trace")?;
            }
            if self.core.mode() == ActuatorMode::Running
                && self.hb.last_state() != NodeState::Running
                && let Some(line) = self.mode_logged(
                    ActuatorMode::Running,
                    "plant: commands arriving, actuator running",
                )
            {
                tracing::info!("{line}");
            }
            self.heartbeat();
            self.periodic_summary(sample_k, &x);
            if !self.on_sync {
                self.sub_samples(sample_k, t_k_ns)?;
                self.k += 1;
            }
        }
    }

    /// SYNC mode: wait (at most one period) for a SYNC frame; the k it
    /// starts and its RX time. Heartbeats keep going meanwhile.
    fn wait_for_sync(&mut self, stop: &StopFlag) -> anyhow::Result<Option<(u64, i64)>> {
        let mut got = None;
        let wait_until = MonoTime::now().plus(Duration::from_nanos(self.h_ns as u64));
        while got.is_none() && MonoTime::now() < wait_until && !stop.is_stopped() {
            let left = wait_until.saturating_since(MonoTime::now());
            match self
                .link
                .recv_on(self.bus, Some(left), left.min(Duration::from_millis(20)))?
            {
                Some(RxEvent::Frame(rx)) => {
                    got = self.handle(&rx, f64::NEG_INFINITY, f64::INFINITY)?;
                }
                Some(ev @ RxEvent::Error(_)) => self.on_error_frame(&ev)?,
                None => {}
            }
        }
        Ok(got)
    }

    /// Timer mode: apply commands as they arrive until the sampling instant
    /// of k, then sleep until it. A frame received after it (this thread was
    /// late) acts after sample k, like the queued ones: a command for sample
    /// k must not be judged before sample k is taken.
    fn until_sampling_instant(&mut self) -> anyhow::Result<(u64, f64, i64)> {
        let k = self.k;
        let deadline = self.timer.deadline(k);
        let t_k_ns = self.t0_real + k as i64 * self.h_ns;
        let t_k = k as f64 * self.h;
        // Sampling ahead: the frames are computed at `wake` (sampling.rs).
        let wake = self.wake_for(deadline);
        self.early.prepared = None;
        loop {
            let now = MonoTime::now();
            if now >= wake {
                break;
            }
            let left = wake.saturating_since(now);
            match self
                .link
                .recv_on(self.bus, Some(left), left.min(Duration::from_millis(20)))?
            {
                Some(RxEvent::Frame(rx)) if rx.t_rx_ns > t_k_ns => {
                    self.backlog.push_back(rx);
                    break;
                }
                Some(RxEvent::Frame(rx)) => {
                    self.handle(&rx, f64::NEG_INFINITY, t_k)?;
                }
                Some(ev @ RxEvent::Error(_)) => self.on_error_frame(&ev)?,
                None => {}
            }
        }
        if self.samples_ahead() {
            self.prepare_ahead(wake, deadline, t_k, t_k_ns)?;
        }
        sleep_until(deadline)?;
        Ok((k, t_k, t_k_ns))
    }

    /// Frames already queued (the backlog first, it is older): those
    /// received up to t_k act before the sample, those up to the next
    /// sampling instant after it; later ones (timer mode) wait.
    fn take_queued(&mut self, t_k: f64, t_k_ns: i64) -> anyhow::Result<()> {
        let mut incoming: Vec<can::Received> = self.backlog.drain(..).collect();
        while let Some(ev) =
            self.link
                .recv_on(self.bus, Some(Duration::ZERO), Duration::from_millis(1))?
        {
            match ev {
                RxEvent::Frame(rx) => incoming.push(rx),
                RxEvent::Error(_) => self.on_error_frame(&ev)?,
            }
        }
        for rx in incoming {
            if rx.t_rx_ns <= t_k_ns {
                self.handle(&rx, f64::NEG_INFINITY, t_k)?;
            } else if !self.on_sync && rx.t_rx_ns > t_k_ns + self.h_ns {
                self.backlog.push_back(rx);
            } else if self.pending.len() < self.pending.capacity() {
                self.pending.push(rx);
            } else {
                self.handle(&rx, t_k, t_k + self.h)?;
            }
        }
        Ok(())
    }

    /// Hold, then the safe input, when commands stop (logged, rate limited).
    pub(super) fn check_timeout(&mut self, t_k: f64) -> anyhow::Result<()> {
        let Some(m) = self.core.check_timeout(t_k)? else {
            return Ok(());
        };
        let line = match m {
            ActuatorMode::Hold => {
                let what = format!(
                    "plant: no command for {:.1} periods: holding u_a = {}",
                    1.5,
                    self.core.applied_input()
                );
                self.mode_logged(m, &what)
            }
            ActuatorMode::Safe => {
                let what = format!(
                    "plant: no command for {} periods: applying the safe input {}",
                    self.cfg.hold_timeout_periods, self.cfg.safe_input
                );
                self.mode_logged(m, &what)
            }
            _ => None,
        };
        if let Some(line) = line {
            tracing::warn!("{line}");
        }
        Ok(())
    }

    pub(super) fn on_error_frame(&mut self, ev: &RxEvent) -> anyhow::Result<()> {
        self.rejects.error_frames += 1;
        self.log.rx(ev);
        if let RxEvent::Error(e) = ev {
            let ch = self.health.on_error(e);
            self.on_health(ch, e.t_rx_ns)?;
        }
        Ok(())
    }

    /// Act on a bus state change at `t_ns`: bus-off holds the actuator in its
    /// safe state, the confirmed restart releases it (then two consecutive
    /// in-order commands resume, as after any safe state).
    pub(super) fn on_health(
        &mut self,
        change: Option<crate::can::health::HealthChange>,
        t_ns: i64,
    ) -> anyhow::Result<()> {
        use crate::can::health::Health;
        let Some(c) = change else { return Ok(()) };
        match c.to {
            Health::BusOff => self.core.bus_off(self.to_plant(t_ns))?,
            Health::Active | Health::Warning | Health::Passive if self.core.bus_held() => {
                self.core.bus_back()
            }
            _ => {}
        }
        Ok(())
    }

    fn periodic_summary(&mut self, sample_k: u64, x: &[f64; MAX_STATES]) {
        if self.summary.ready(Instant::now()).is_none() {
            return;
        }
        let core = &self.core;
        let s = core.stats();
        tracing::info!(
            "plant: k = {sample_k}, t = {:.2} s, x = {:?}, u_a = {:.4}, {:?}; commands applied {} \
                (lost {}, dup {}, out-of-order {}), rejected frames {}",
            core.time(),
            &x[..self.n],
            core.applied_input(),
            core.mode(),
            s.commands_applied,
            s.commands_lost,
            s.commands_duplicate,
            s.commands_out_of_order,
            self.rejects.total()
        );
    }

    /// STATUS when due: safe input → COMMAND_TIMEOUT, rejected frames → BAD_FRAMES,
    /// sequence anomalies → SEQ_ANOMALY (plus INTERFACE_DOWN from the link).
    fn heartbeat(&mut self) {
        let (core, rejects) = (&self.core, &self.rejects);
        let state = core.mode().node_state();
        if !self.health.status_due(self.hb.due(state)) {
            return;
        }
        let mut faults = 0;
        if core.mode() == ActuatorMode::Safe {
            faults |= fault::COMMAND_TIMEOUT;
        }
        if rejects.total() > 0 {
            faults |= fault::BAD_FRAMES;
        }
        if rejects.implausible() > 0 {
            faults |= fault::IMPLAUSIBLE;
        }
        let s = core.stats();
        if s.commands_duplicate + s.commands_out_of_order + s.commands_stale > 0 {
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
            s.commands_lost,
        );
    }

    /// Clean stop: last row, stopping status, files flushed, the summary.
    fn finish(mut self, result: anyhow::Result<()>) -> anyhow::Result<PlantStats> {
        if let (Some(row), Some(w)) = (self.core.close_row(), self.trace.as_mut()) {
            let _ = w.write(&row);
        }
        if let Some(w) = self.trace.as_mut() {
            let _ = w.flush();
        }
        // A state limit ends the run as a fault: STATUS `Fault` with STATE_LIMIT.
        let limit_fault = result
            .as_ref()
            .err()
            .and_then(|e| e.downcast_ref::<crate::daemon::plausibility::LimitFault>())
            .copied();
        let (last_state, last_faults) = match limit_fault {
            Some(_) => (NodeState::Fault, fault::STATE_LIMIT),
            None => (NodeState::Stopping, 0),
        };
        self.hb.send(
            self.bus,
            &self.map,
            &mut self.log,
            &mut self.link,
            last_state,
            last_faults,
            self.rejects.total(),
            self.core.stats().commands_lost,
        );
        self.log.flush();
        if let Some(f) = limit_fault {
            tracing::error!("{f}");
        }
        let s = self.core.stats();
        let tx_failed = self.tx_failed;
        tracing::info!(
            "plant: stopped after {} samples; commands applied {} (for an older sample {}, largest lag {}), \
                lost {}, duplicate {}, out of order {}, stale {}, implausible {} (held awaiting a second \
                in-order command {}; safe entries by implausible commands {}); actuator outputs clipped at \
                u_max = {}: {}; tau_ca from stamps {} / gateway reports {} (negative {}, implausible {}); holds \
                {}, safe {}, recoveries {}; SYNC taken {} repeated {} implausible {}; frames received {} (other \
                {}); rejected frames {} ({}); tx failures {tx_failed}; interface outages {}; {}; safe \
                entries by bus-off {}, commands ignored while the bus was off {}, samples withheld {}; tau_ca \
                from command stamp -> {}",
            s.samples,
            s.commands_applied,
            s.commands_late_sample,
            s.sample_lag_max,
            s.commands_lost,
            s.commands_duplicate,
            s.commands_out_of_order,
            s.commands_stale,
            s.commands_implausible,
            s.commands_unconfirmed,
            s.safe_implausible,
            self.core.limits().u_max(),
            s.inputs_limited,
            s.delay_from_stamp,
            s.delay_from_report,
            s.delay_negative,
            s.delay_implausible,
            s.hold_entries,
            s.safe_entries,
            s.recoveries,
            s.syncs,
            s.syncs_repeated,
            s.syncs_implausible,
            self.frames_rx + self.rejects.error_frames,
            self.frames_other,
            self.rejects.total(),
            self.rejects.summary(),
            self.link.outages,
            self.health.summary(),
            s.safe_bus_off,
            s.commands_bus_off,
            s.samples_withheld,
            self.rx_clocks.summary()
        );
        if let Some(p) = self.core.playout_summary().or(self.core.ppc_summary()) {
            tracing::info!("plant: {p}");
        }
        if let Some(line) = self.ahead_summary() {
            tracing::info!("{line}");
        }
        self.txs.poll(self.bus);
        if let Some(line) = self.txs.summary("plant") {
            tracing::info!("{line}");
        }
        result.map(|_| s)
    }
}
