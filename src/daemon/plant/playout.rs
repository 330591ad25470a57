//! The plant's playout buffer (`[playout]`, issue 17 item 12): a command is
//! not applied at its RX instant but held until k·h + τ_max of the sample k
//! it answers, and applied then; one that arrives later is not applied (the
//! actuator holds). The decision is [`crate::control::playout::PlayoutBuffer`];
//! this file connects it to the plant core.
//!
//! Which sample a command answers: its 4-bit `sample_ref` is k mod 16 of
//! the sample the controller used. The plant knows every k it sampled (at
//! k·h of its own clock); `check_sample_ref` turns `sample_ref` into the lag
//! behind the newest sample taken (0 ..= `max_sample_lag`), so k = newest −
//! lag. As τ_max < h, only lag 0 can be in time.
//!
//! Applying "at k·h + τ_max" is exact in emulated time: the physics is
//! propagated to that instant with the old input and switched there, the
//! next time the core advances past it (the next sample at (k+1)·h at the
//! latest), so nothing that reads the state can see the difference.

use super::*;
use crate::control::playout::{PlayoutBuffer, Receipt};

/// The playout state of the plant core.
#[derive(Debug)]
pub(super) struct PlantPlayout {
    buf: PlayoutBuffer,
    /// τ_ca the actuator compensator is given: τ_max − `playout.tau_sc`.
    tau_ca: f64,
    /// Sample k of the buffered command.
    pending: Option<u64>,
    buffered: u64,
    applied: u64,
    late: u64,
}

impl PlantPlayout {
    pub(super) fn new(cfg: &LoopConfig) -> anyhow::Result<Option<PlantPlayout>> {
        let Some(p) = cfg.playout else {
            return Ok(None);
        };
        Ok(Some(PlantPlayout {
            buf: PlayoutBuffer::new(cfg.timing.h, p.tau_max).context("playout")?,
            tau_ca: p.split().1,
            pending: None,
            buffered: 0,
            applied: 0,
            late: 0,
        }))
    }
}

impl PlantCore {
    /// With playout on: buffer a checked command of sample newest − `lag`
    /// received at plant time `t` for its actuation instant.
    pub(super) fn schedule_command(
        &mut self,
        cmd: &CommandFrame,
        lag: u8,
        t: f64,
    ) -> anyhow::Result<CommandOutcome> {
        let k = self
            .newest_sample
            .unwrap_or(0)
            .saturating_sub(u64::from(lag));
        let Some(p) = self.playout.as_mut() else {
            anyhow::bail!("internal: schedule_command without [playout]");
        };
        match p.buf.receive(k, f64::from(cmd.u), t) {
            Receipt::Buffered { apply_at } => {
                p.pending = Some(k);
                p.buffered += 1;
                self.last_cmd_t = t;
                Ok(CommandOutcome::Scheduled { at: apply_at })
            }
            Receipt::Late { .. } => {
                p.late += 1;
                Ok(CommandOutcome::Held)
            }
            Receipt::Stale | Receipt::NotFinite => {
                self.stats.commands_stale += 1;
                Ok(CommandOutcome::Held)
            }
        }
    }

    /// Apply the buffered command if its instant is ≤ `t` (propagating to it
    /// with the old input first). Called before every advance of the physics.
    pub(super) fn play_due(&mut self, t: f64) -> anyhow::Result<()> {
        let Some(p) = self.playout.as_mut() else {
            return Ok(());
        };
        let Some(k) = p.pending else {
            return Ok(());
        };
        let at = p.buf.instant(k);
        if at > t {
            return Ok(());
        }
        p.pending = None;
        let tau_ca = p.tau_ca;
        let u = p.buf.step(k);
        self.advance_to(at)?;
        let Some(u) = u else { return Ok(()) };
        if self.bus_hold {
            self.stats.commands_bus_off += 1;
            return Ok(());
        }
        if let Some(p) = self.playout.as_mut() {
            p.applied += 1;
        }
        if self.mode == ActuatorMode::Safe {
            self.stats.recoveries += 1;
        }
        let alpha_p = self.actuate(u, tau_ca);
        if self.row.as_ref().is_some_and(|r| r.k == k) {
            self.record_command(u, tau_ca, alpha_p);
        }
        Ok(())
    }

    /// One line for the stop summary (playout on).
    pub fn playout_summary(&self) -> Option<String> {
        self.playout.as_ref().map(|p| {
            format!(
                "playout at k h + {:.6} s: commands buffered {}, applied at their instant {}, later \
                 than their instant (held) {}",
                p.buf.tau_max(),
                p.buffered,
                p.applied,
                p.late
            )
        })
    }
}
