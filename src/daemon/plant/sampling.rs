//! Sampling ahead (`dsmc plant --sample-lead`, issue 13 item 3): the plant
//! wakes `lead` before the sampling instant kh, computes x(kh) with the exact
//! physics and encodes the frames, then spins to kh and writes them, so the
//! frames leave at kh instead of kh + the wake-up and compute latency.
//!
//! A sample computed ahead assumes the input stays as it is until kh. A
//! command received in the window (compute instant, kh] is still honoured
//! exactly, at its kernel RX time t: the core's state is already at kh, and
//! the plant is linear, so the difference the command makes is added:
//! x(kh) += Γ(kh − t)·(u_new − u_old), Γ(s) = ∫₀ˢ e^{Aσ} B dσ (the same
//! propagator with zero state and zero disturbance). That holds while the
//! input was constant on (t, kh], which the core checks (`ahead_from`); the
//! shell then re-encodes the frames from the corrected state (counted). The
//! sample is not ahead (the usual path) when an input change the core itself
//! makes could fall in the window: a hold timeout before kh, `[packetized]`
//! (the deadline that plays a buffered input) or `[playout]`
//! (commands applied at k h + τ_max).
//!
//! The lead is calibrated from what it has to cover: per sample, the wake-up
//! lateness of the early wake plus the compute and encode time; `auto` takes
//! the 95th percentile of the last [`WINDOW`] samples plus [`MARGIN_NS`](super::lead::MARGIN_NS).

use super::lead::{SampleLead, WINDOW};
use super::shell::Plant;
use super::*;

/// What the core knows of a sample computed ahead.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct Ahead {
    /// Some(t): the state is at the coming sampling instant already, and the
    /// input has been constant since plant time t.
    pub(super) from: Option<f64>,
    /// Samples computed ahead / corrected for a command in the window.
    pub(super) prepared: u64,
    pub(super) corrected: u64,
    /// Not computed ahead: an input change of the core's own in the window.
    pub(super) deferred: u64,
}

impl PlantCore {
    /// Compute the sample at `t_k` ahead: the physics goes to `t_k` now,
    /// with the input as it is; returns x(t_k), or None when the sample must
    /// be taken the usual way (a hold timeout or a playout instant could
    /// change the input before `t_k`; or `t_k` is not ahead). Then call
    /// [`sample`](Self::sample) at `t_k` as always: commands received in
    /// between act at their instant (see the module doc).
    pub fn prepare_sample(&mut self, t_k: f64) -> anyhow::Result<Option<[f64; MAX_STATES]>> {
        let timeout_in_window = matches!(self.mode, ActuatorMode::Running | ActuatorMode::Hold)
            && self.last_cmd_t + self.hold_timeout <= t_k;
        if self.playout.is_some()
            || self.ppc.is_some()
            || timeout_in_window
            || self.bus_hold
            || t_k <= self.t
        {
            self.ahead.deferred += 1;
            return Ok(None);
        }
        let from = self.t;
        self.advance_to(t_k)?;
        self.ahead.from = Some(from);
        self.ahead.prepared += 1;
        Ok(Some(self.x))
    }

    /// (computed ahead, corrected for a command in the window, not ahead).
    pub fn ahead_counts(&self) -> (u64, u64, u64) {
        (
            self.ahead.prepared,
            self.ahead.corrected,
            self.ahead.deferred,
        )
    }

    /// Bring the physics to an event at plant time `t`: Some(t) when the
    /// state is already past `t` because the sample was computed ahead and
    /// the input was constant since (then [`correct_since`](Self::correct_since)
    /// after the input changed); otherwise propagate to `t` (None).
    pub(super) fn reach(&mut self, t: f64) -> anyhow::Result<Option<f64>> {
        match self.ahead.from {
            Some(from) if t < self.t && t >= from => Ok(Some(t)),
            _ => {
                self.advance_to(t)?;
                Ok(None)
            }
        }
    }

    /// The input changed from `u_before` to `self.u_a` at plant time `at`,
    /// before the state's time (sampled ahead): add its effect on (at, t],
    /// Γ(t − at)·Δu, exact for the linear plant.
    pub(super) fn correct_since(&mut self, at: f64, u_before: f64) -> anyhow::Result<()> {
        self.ahead.from = Some(at);
        let du = self.u_a - u_before;
        if du == 0.0 {
            return Ok(());
        }
        let zero = [0.0; MAX_STATES];
        let dx = self
            .phys
            .state_at(&zero, 0.0, du, self.t - at, 0.0)
            .ok_or_else(|| anyhow::anyhow!("plant propagation of a command at t = {at:.6} s"))?;
        for i in 0..self.n {
            self.x[i] += dx[i];
        }
        self.ahead.corrected += 1;
        if let Some(f) = self.limits.state_fault(&self.x[..self.n], self.t) {
            return Err(f.into());
        }
        Ok(())
    }
}

impl<B: Bus> Plant<'_, B> {
    /// Whether this plant samples ahead (timer mode, lead on).
    pub(super) fn samples_ahead(&self) -> bool {
        !self.on_sync && self.early.cal.lead_ns() > 0
    }

    /// At the early wake (before `deadline`, the monotonic instant of t_k):
    /// frames queued act at their RX time, the hold timeout is checked, the
    /// sample is computed and encoded; then spin to `deadline`. Without a
    /// prepared sample (deferred, or woke after kh) it sleeps to `deadline`.
    pub(super) fn prepare_ahead(
        &mut self,
        wake: MonoTime,
        deadline: MonoTime,
        t_k: f64,
        t_k_ns: i64,
    ) -> anyhow::Result<()> {
        let woke = MonoTime::now();
        self.early.prepared = None;
        if woke >= deadline {
            // counted in the calibration too: a lead that is too short shows here
            self.early.woke_late += 1;
            let late = woke.saturating_since(wake).as_nanos() as u64;
            self.early.cal.record(late, 0);
            return Ok(());
        }
        while let Some(ev) =
            self.link
                .recv_on(self.bus, Some(Duration::ZERO), Duration::from_millis(1))?
        {
            match ev {
                RxEvent::Frame(rx) if rx.t_rx_ns > t_k_ns => self.backlog.push_back(rx),
                RxEvent::Frame(rx) => {
                    self.handle(&rx, f64::NEG_INFINITY, t_k)?;
                }
                RxEvent::Error(_) => self.on_error_frame(&ev)?,
            }
        }
        let now = self.to_plant(can::now_realtime_ns()).min(t_k);
        self.check_timeout(now)?;
        let Some(x) = self.core.prepare_sample(t_k)? else {
            return Ok(());
        };
        let seq = self.k as u8;
        let mut frames = std::mem::take(&mut self.early.frames);
        frames.clear();
        let mut encoded = true;
        for f in self.encode_sample(seq, t_k_ns, &x) {
            match f {
                Ok(f) => frames.push(f),
                Err(_) => encoded = false, // encoded again at kh, the failure counted there
            }
        }
        self.early.frames = frames;
        self.early.prepared = encoded.then_some(x);
        let ready = MonoTime::now();
        self.early.cal.record(
            woke.saturating_since(wake).as_nanos() as u64,
            ready.saturating_since(woke).as_nanos() as u64,
        );
        while MonoTime::now() < deadline {
            std::hint::spin_loop();
        }
        Ok(())
    }

    /// The wake instant for the sampling instant `deadline`.
    pub(super) fn wake_for(&self, deadline: MonoTime) -> MonoTime {
        MonoTime(deadline.0.saturating_sub(self.early.cal.lead_ns()))
    }

    /// The sample's frames (one FD frame, or one classic frame per
    /// component, or the multirate output frame j = 0).
    pub(super) fn encode_sample(
        &mut self,
        seq: u8,
        t_k_ns: i64,
        x: &[f64; MAX_STATES],
    ) -> Vec<Result<WireFrame, crate::can::auth::AuthError>> {
        let (n, t_us) = (self.n, can::stamp_us(t_k_ns));
        if let Some(lambda) = self.lambda {
            vec![
                self.output_frame(seq, 0, lambda, t_us, self.core.output_of(&x[..n]))
                    .map_err(Into::into),
            ]
        } else if self.fd {
            let s = SensorFdFrame::state(seq, t_us, &x[..n]);
            // Authenticated mode: the sample is signed (src/can/auth.rs).
            vec![match self.auth.as_mut() {
                Some(a) => a.sign_sensor(&s, &self.map, can::now_realtime_ns()),
                None => s.encode(&self.map).map_err(Into::into),
            }]
        } else {
            SensorFrame::state(seq, t_us, &x[..n])
                .map(|f| f.encode(&self.map).map_err(Into::into))
                .collect()
        }
    }

    /// Send sample `seq` with state `x`: the frames encoded ahead when they
    /// carry exactly `x`, else freshly encoded ones. (sent, failed).
    pub(super) fn send_sample(
        &mut self,
        seq: u8,
        t_k_ns: i64,
        x: &[f64; MAX_STATES],
    ) -> (u64, u64) {
        let n = self.n;
        let ahead = self.early.prepared.take();
        let frames: Vec<Result<WireFrame, crate::can::auth::AuthError>> = match ahead {
            Some(p) if p[..n] == x[..n] => self.early.frames.drain(..).map(Ok).collect(),
            Some(_) => {
                self.early.reencoded += 1;
                self.encode_sample(seq, t_k_ns, x)
            }
            None => self.encode_sample(seq, t_k_ns, x),
        };
        let (mut sent, mut failed) = (0u64, 0u64);
        for f in frames {
            match f.map(|f| (self.bus.send(&f), f)) {
                Ok((Ok(info), f)) => {
                    self.log.tx(info.t_tx_ns, &f);
                    self.txs.note(&info, t_k_ns);
                    sent += 1;
                }
                _ => failed += 1,
            }
        }
        self.txs.poll(self.bus);
        (sent, failed)
    }

    /// The stop-summary line of sampling ahead (None when off).
    pub(super) fn ahead_summary(&self) -> Option<String> {
        let cal = &self.early.cal;
        if cal.mode() == SampleLead::Off {
            return None;
        }
        let (prepared, corrected, deferred) = self.core.ahead_counts();
        let q = |p| cal.cost_quantile(p).map_or(f64::NAN, |v| v as f64 * 1e-3);
        Some(format!(
            "plant: sampling ahead ({}): lead {:.0} us (wake lateness + compute of the last {} samples: \
             p50 {:.0} us, p95 {:.0} us); samples computed ahead {prepared}, corrected for a command \
             in the window {corrected} (re-encoded {}), taken the usual way {} (a timeout or playout \
             instant before kh {deferred}, woke after kh {})",
            match cal.mode() {
                SampleLead::Auto => "auto".to_string(),
                SampleLead::Fixed(d) => format!("fixed {} us", d.as_micros()),
                SampleLead::Off => "off".to_string(),
            },
            cal.lead_ns() as f64 * 1e-3,
            WINDOW,
            q(0.5),
            q(0.95),
            self.early.reencoded,
            deferred + self.early.woke_late,
            self.early.woke_late,
        ))
    }
}
