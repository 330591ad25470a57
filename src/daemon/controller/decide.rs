//! The loop decision of one period: τsc from the configured source, the
//! law step (or the fail-safe command), the step record.

use super::*;

impl ControllerCore {
    pub(super) fn measure_tau(&mut self, s: &Sample, rx_ns: i64) -> (f64, TauSource) {
        let stamp = can::stamp_delay_ns(s.t_us, rx_ns) as f64 * 1e-9;
        let (raw, src) = match self.delay_source {
            DelaySource::Timestamp => (stamp, TauSource::Timestamp),
            DelaySource::GatewayReport => {
                let i = usize::from(s.seq & 0x0F);
                if self.report_sc_valid & (1 << i) != 0 && self.report_sc[i].0 == s.seq {
                    (self.report_sc[i].1, TauSource::Report)
                } else if let Some(d) = self.report_latest {
                    (d, TauSource::ReportLatest)
                } else {
                    self.stats.delay_fallback += 1;
                    (stamp, TauSource::Timestamp)
                }
            }
            DelaySource::Sync => {
                let i = usize::from(s.seq & 0x0F);
                if self.sync_valid & (1 << i) != 0 && self.sync_times[i].0 == s.seq {
                    (
                        (rx_ns - self.sync_times[i].1) as f64 * 1e-9,
                        TauSource::Sync,
                    )
                } else {
                    self.stats.delay_fallback += 1;
                    (stamp, TauSource::Timestamp)
                }
            }
        };
        match check_measured_delay(raw, self.h) {
            MeasuredDelay::Valid(v) => (v, src),
            MeasuredDelay::Negative => {
                self.stats.delay_negative += 1;
                (0.0, src)
            }
            MeasuredDelay::Implausible => {
                self.stats.delay_implausible += 1;
                (self.tau_sc, TauSource::Held)
            }
        }
    }

    /// Decide period k from what arrived of its sample (None: nothing).
    pub(super) fn decide(&mut self, k: u64, s: Option<&Sample>, rx_ns: i64) -> Step {
        self.last_decided = Some(k);
        let got_any = if self.multirate.is_some() {
            self.output_got_any(k, s)
        } else {
            s.is_some_and(|s| s.have != 0)
        };
        let mut step = Step {
            k,
            seq: (k as u8).wrapping_add(self.seq_offset),
            kind: StepKind::Lost,
            mode: self.mode,
            u: self.last_u,
            u_unsat: f64::NAN,
            s: f64::NAN,
            alpha: f64::NAN,
            saturated: false,
            tau_sc: self.tau_sc,
            tau_source: TauSource::Held,
            tau_ca: self.tau_ca,
            lost_packets: self.n as u32,
            rx_ns,
            law_error: false,
        };
        if !got_any {
            self.missing = self.missing.saturating_add(1);
            self.stats.samples_lost += 1;
            if self.mode == CtlMode::FailSafe || self.missing >= self.failsafe_periods {
                if self.mode != CtlMode::FailSafe {
                    self.enter_failsafe();
                }
                self.stats.failsafe_periods += 1;
                step.kind = StepKind::FailSafe;
                step.mode = self.mode;
                step.u = self.safe_u();
                self.last_u = step.u;
                return step;
            }
        } else {
            self.missing = 0;
            if self.mode == CtlMode::FailSafe {
                self.mode = CtlMode::Running;
                self.stats.recoveries += 1;
                self.law.reset();
                if let Some(m) = self.multirate.as_mut() {
                    m.started = false;
                }
            }
        }
        step.mode = self.mode;
        // Observation: error state x − x_ref r(kh), lost flags per law packet.
        let t = k as f64 * self.h;
        let r = self.reference.at(t);
        let mut x = [0.0; MAX_STATES];
        let mut lost = [true; MAX_STATES];
        let mut lost_packets = self.n as u32;
        let mut len = self.n;
        if let Some(lambda) = self.lambda() {
            // ch.5: the outputs of period k − 1 (multirate.rs)
            len = lambda;
            let (stack_lost, have) = self.output_observation(k, s, &mut x[..lambda]);
            lost[0] = stack_lost;
            // outputs the law lacked (none when it started on y(kh))
            lost_packets = if stack_lost { lambda as u32 - have } else { 0 };
            step.kind = match (stack_lost, have) {
                (false, _) => StepKind::Sample,
                (true, 0) => StepKind::Lost,
                (true, _) => StepKind::Partial,
            };
            match step.kind {
                StepKind::Sample => self.stats.samples_complete += 1,
                StepKind::Partial => self.stats.samples_partial += 1,
                // (a period without anything was counted lost above)
                _ if got_any => self.stats.samples_lost += 1,
                _ => {}
            }
            if let Some(s) = s {
                let (tau, src) = self.measure_tau(s, rx_ns);
                self.tau_sc = tau;
                step.tau_sc = tau;
                step.tau_source = src;
            }
        } else if let Some(s) = s.filter(|s| s.have != 0) {
            lost_packets = 0;
            for i in 0..self.n {
                if s.have & (1 << i) != 0 {
                    x[i] = self.law.error(i, f64::from(s.values[i]), r);
                } else {
                    lost_packets += 1;
                }
            }
            for p in 0..self.packets {
                lost[p] = (self.bounds[p]..self.bounds[p + 1]).any(|i| s.have & (1 << i) == 0);
            }
            if self.packets == 1 && lost[0] {
                x = [0.0; MAX_STATES];
            }
            if s.is_complete() {
                step.kind = StepKind::Sample;
                self.stats.samples_complete += 1;
                let mut xs = [0.0; MAX_STATES];
                for i in 0..self.n {
                    xs[i] = f64::from(s.values[i]);
                }
                self.prev_x = Some((k, xs));
            } else {
                step.kind = StepKind::Partial;
                self.stats.samples_partial += 1;
            }
            let (tau, src) = self.measure_tau(s, rx_ns);
            self.tau_sc = tau;
            step.tau_sc = tau;
            step.tau_source = src;
        }
        step.lost_packets = lost_packets;
        let (tau_sc, tau_ca) = self.fixed_tau.unwrap_or((self.tau_sc, self.tau_ca));
        let obs = Observation {
            k,
            x: &x[..len],
            u_prev: None,
            tau_sc,
            tau_ca,
            lost: &lost[..self.packets],
        };
        match self.law.step(&obs, r) {
            Ok(o) => {
                self.ppc_horizon(&obs, o.u, r);
                step.u = o.u;
                step.u_unsat = o.u_unsat;
                step.s = o.s;
                step.alpha = o.alpha;
                step.saturated = o.saturated;
            }
            Err(e) => {
                self.stats.law_errors += 1;
                step.law_error = true;
                tracing::debug!("law refused period {k}: {e}");
                if matches!(e, crate::control::law::LawError::NonFiniteOutput { .. }) {
                    self.law.reset();
                }
            }
        }
        if !step.u.is_finite() {
            step.u = self.last_u;
            step.law_error = true;
        }
        // The actuator's range (`limits.u_max`): the plant rejects anything beyond.
        let (u, clipped) = self.limits.clip(step.u);
        if clipped {
            step.u = u;
            step.saturated = true;
            self.stats.commands_clipped += 1;
        }
        self.last_u = step.u;
        step
    }
}
