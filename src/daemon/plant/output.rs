//! Multirate output feedback (thesis ch.5, 5.3): the plant sends its output
//! y = C x at the sub-period ζ = h/Λ, one classic SENSOR_j frame per output
//! sample j of period k (kind = output, count = Λ, seq = k mod 256, stamp =
//! the instant kh + jζ it was taken; docs/protocol.md). Sample j = 0 goes out
//! at the sampling instant in place of the state frames; j = 1..Λ−1 follow on
//! the same absolute timer. Commands received before an output instant act
//! before that output is taken, later ones after it, so the emulated y is
//! exact whatever order the thread sees them in.

use super::shell::Plant;
use super::*;
use crate::closedloop::multirate::{output_instant, output_offset_ns};

impl PlantCore {
    /// The output y = C x of a state `x` of this plant.
    pub fn output_of(&self, x: &[f64]) -> f64 {
        (0..self.n).map(|i| self.c[i] * x[i]).sum()
    }

    /// The output at plant time `t` (propagating to it; after an overrun the
    /// state is already later: counted in `events_reordered`).
    pub fn output_at(&mut self, t: f64) -> anyhow::Result<f64> {
        self.advance_to(t)?;
        Ok(self.output_of(&self.x[..self.n]))
    }

    /// Output samples not sent: the thread reached them after the next
    /// sampling instant.
    pub fn count_outputs_skipped(&mut self, n: u64) {
        self.stats.outputs_skipped += n;
    }
}

impl<B: Bus> Plant<'_, B> {
    /// Output sample `j` of the period with counter `seq`, taken at stamp `t_us`.
    pub(super) fn output_frame(
        &self,
        seq: u8,
        j: usize,
        lambda: usize,
        t_us: u32,
        y: f64,
    ) -> Result<WireFrame, can::WireError> {
        SensorFrame {
            seq,
            index: j as u8,
            count: lambda as u8,
            kind: can::SampleKind::Output,
            t_us,
            value: y as f32,
        }
        .encode(&self.map)
    }

    /// Multirate: output samples j = 1..Λ−1 of period k (sampled at `t_k_ns`,
    /// realtime), each at its instant on the period timer; frames received
    /// meanwhile are applied at their RX time, before or after the output
    /// they precede or follow.
    pub(super) fn sub_samples(&mut self, k: u64, t_k_ns: i64) -> anyhow::Result<()> {
        let Some(lambda) = self.lambda else {
            return Ok(());
        };
        let start = self.timer.deadline(self.k);
        let next = self.timer.deadline(self.k + 1);
        let t_next = (k + 1) as f64 * self.h;
        for j in 1..lambda {
            let off = output_offset_ns(j, self.h_ns, lambda);
            let (t_j, t_j_ns) = (output_instant(k, j, self.h, lambda), t_k_ns + off);
            let due = start.plus(Duration::from_nanos(off as u64));
            if MonoTime::now() >= next {
                self.core.count_outputs_skipped((lambda - j) as u64);
                return Ok(());
            }
            let mut after: Vec<can::Received> = Vec::new();
            loop {
                let now = MonoTime::now();
                if now >= due {
                    break;
                }
                let left = due.saturating_since(now);
                match self.link.recv_on(
                    self.bus,
                    Some(left),
                    left.min(Duration::from_millis(20)),
                )? {
                    Some(RxEvent::Frame(rx)) if rx.t_rx_ns > t_j_ns => {
                        after.push(rx);
                        break;
                    }
                    Some(RxEvent::Frame(rx)) => {
                        self.handle(&rx, f64::NEG_INFINITY, t_j)?;
                    }
                    Some(ev @ RxEvent::Error(_)) => self.on_error_frame(&ev)?,
                    None => {}
                }
            }
            sleep_until(due)?;
            while let Some(ev) =
                self.link
                    .recv_on(self.bus, Some(Duration::ZERO), Duration::from_millis(1))?
            {
                match ev {
                    RxEvent::Frame(rx) if rx.t_rx_ns <= t_j_ns && after.is_empty() => {
                        self.handle(&rx, f64::NEG_INFINITY, t_j)?;
                    }
                    RxEvent::Frame(rx) => after.push(rx),
                    RxEvent::Error(_) => self.on_error_frame(&ev)?,
                }
            }
            let y = self.core.output_at(t_j)?;
            if self.health.tx_allowed() {
                let f = self.output_frame(k as u8, j, lambda, can::stamp_us(t_j_ns), y);
                match f.map(|f| (self.bus.send(&f), f)) {
                    Ok((Ok(info), f)) => {
                        self.log.tx(info.t_tx_ns, &f);
                        self.txs.note(&info, t_j_ns);
                        self.core.count_sample_sent(1);
                    }
                    _ => self.tx_failed += 1,
                }
            } else {
                self.core.count_sample_withheld();
            }
            for rx in after {
                if rx.t_rx_ns > t_k_ns + self.h_ns {
                    self.backlog.push_back(rx);
                } else {
                    self.handle(&rx, t_j, t_next)?;
                }
            }
        }
        Ok(())
    }
}
