//! The simulator's two actuation schemes beyond the thesis: the playout
//! buffer (`[playout]`, fixed actuation instant k h + τ_max,
//! [`crate::control::playout`]) and packetized predictive control
//! (`[packetized]`, [`crate::control::ppc`], [`crate::closedloop::ppc`]).
//!
//! Playout: every sample k schedules an actuation event at k h + τ_max; the
//! command of k is buffered if it arrives by then and applied at that
//! instant; otherwise the actuator holds. A row is finished when both its
//! sample was handled and its actuation instant passed.
//!
//! PPC: the controller computes a packet of N inputs per sample; the
//! actuator plays entry k − j of the newest packet j (at the command's
//! arrival, or at k h + τ_max with playout on), so a lost packet is bridged.

use super::{RING, Simulation};
use crate::closedloop::Design;
use crate::closedloop::ppc::PacketizedLaw;
use crate::config::LoopConfig;
use crate::control::law::Observation;
use crate::control::playout::{PlayoutBuffer, Receipt};
use crate::control::ppc::{MAX_HORIZON, PacketBuffer, Play};

/// What the actuator side of one run does beyond the thesis's compensators.
#[derive(Debug)]
pub(super) struct Actuation {
    pub(super) playout: Option<PlayoutBuffer>,
    /// (τ_sc, τ_ca) the law and the compensator are given under playout.
    pub(super) fixed_tau: (f64, f64),
    ppc: Option<(PacketizedLaw, PacketBuffer)>,
    packets: Box<[[f64; MAX_HORIZON]]>,
    /// Per row: events still to come before it is finished (playout).
    need: Box<[u8]>,
}

impl Actuation {
    pub(super) fn new(cfg: &LoopConfig, design: &Design) -> anyhow::Result<Actuation> {
        let h = cfg.timing.h;
        let playout = match &cfg.playout {
            Some(p) => Some(PlayoutBuffer::new(h, p.tau_max)?),
            None => None,
        };
        let ppc = match &cfg.packetized {
            Some(p) => Some((
                PacketizedLaw::new(design, p.horizon)?,
                PacketBuffer::new(p.horizon)?,
            )),
            None => None,
        };
        Ok(Actuation {
            fixed_tau: cfg.playout.map_or((0.0, 0.0), |p| p.split()),
            playout,
            packets: vec![[0.0; MAX_HORIZON]; if ppc.is_some() { RING } else { 0 }]
                .into_boxed_slice(),
            ppc,
            need: vec![0; RING].into_boxed_slice(),
        })
    }
}

impl Simulation {
    /// Playout: schedule the actuation instant of sample k (called at k h).
    pub(super) fn schedule_actuation(&mut self, k: u64) {
        if let Some(p) = &self.actuation.playout {
            let t = p.instant(k);
            self.actuation.need[(k as usize) % RING] = 2;
            self.push(t, k, super::Kind::Actuate);
        }
    }

    /// One of a playout row's two events is done; true when the row is finished.
    pub(super) fn row_step_done(&mut self, k: u64) {
        let i = (k as usize) % RING;
        if self.actuation.playout.is_none() {
            self.done[i] = true;
            return;
        }
        let n = &mut self.actuation.need[i];
        *n = n.saturating_sub(1);
        if *n == 0 {
            self.done[i] = true;
        }
    }

    /// PPC: the packet of sample k, after the law returned `u` for `obs`.
    pub(super) fn make_packet(
        &mut self,
        obs: &Observation<'_>,
        u: f64,
        r: f64,
    ) -> anyhow::Result<()> {
        if let Some((law, _)) = &self.actuation.ppc {
            let i = (obs.k as usize) % RING;
            law.horizon_of(&self.law, obs, u, r, &mut self.actuation.packets[i])
                .map_err(|e| anyhow::anyhow!("packetized horizon at k = {}: {e}", obs.k))?;
        }
        Ok(())
    }

    /// PPC without playout: the input for period k when its command arrives
    /// (`None` = lost); `None` back means hold (the compensator's own hold).
    pub(super) fn ppc_play(&mut self, k: u64, received: Option<f64>) -> Option<f64> {
        let Some((law, buf)) = &mut self.actuation.ppc else {
            return received;
        };
        if received.is_some() {
            let i = (k as usize) % RING;
            buf.receive(k, &self.actuation.packets[i][..law.horizon()]);
        }
        match buf.step(k) {
            Play::Hold(_) => None,
            p => Some(p.u()),
        }
    }

    /// Playout: the command of k arrives at t (lost or not): buffer it if in time.
    pub(super) fn on_command_playout(&mut self, k: u64, t: f64) {
        let i = (k as usize) % RING;
        let cmd = self.cmds[i];
        if cmd.lost {
            self.stats.commands_lost += 1;
            return;
        }
        let Some(p) = self.actuation.playout.as_mut() else {
            return;
        };
        match p.receive(k, cmd.u, t) {
            Receipt::Buffered { .. } => {
                if let Some((law, buf)) = &mut self.actuation.ppc {
                    buf.receive(k, &self.actuation.packets[i][..law.horizon()]);
                }
            }
            Receipt::Late { .. } => self.stats.commands_after_playout += 1,
            Receipt::Stale => self.stats.commands_stale += 1,
            Receipt::NotFinite => self.mark_diverged(),
        }
    }

    /// Playout: the actuation instant k h + τ_max.
    pub(super) fn on_actuate(&mut self, k: u64, t: f64) {
        self.advance_to(t);
        let i = (k as usize) % RING;
        let own = self.actuation.playout.as_mut().and_then(|p| p.step(k));
        let u = match &mut self.actuation.ppc {
            Some((_, buf)) => match buf.step(k) {
                Play::Hold(_) => None,
                p => Some(p.u()),
            },
            None => own,
        };
        let out = self.act.apply(u, self.actuation.fixed_tau.1);
        if out.u_a.is_finite() {
            self.u_a = out.u_a;
        } else {
            self.mark_diverged();
        }
        let row = &mut self.rows[i];
        row.u_a = self.u_a;
        row.alpha_p = out.alpha;
        row.lost_ca = own.is_none();
        self.row_step_done(k);
    }
}
