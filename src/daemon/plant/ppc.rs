//! Packetized predictive control on the bus, the actuator's side
//! (`[packetized]`, issue 17 item 13). Each command is a packet of N inputs
//! computed from sample j ([`crate::can::packet::CommandPacket`]); the plant
//! keeps the newest in [`crate::control::ppc::PacketBuffer`] (the simulator's
//! buffer) and in period k plays entry k − j of it, else holds.
//!
//! When: a packet passes the checks of every command (counter, `sample_ref`,
//! every entry within ±`limits.u_max`) and acts at its RX instant, like a
//! COMMAND: entry 0 when it answers the newest sample k, entry `lag` when it
//! answers sample k − lag. Period k without its packet: the plant takes the
//! packet as lost once it is later than the last packet's actuation delay d
//! (its RX − the sampling instant it answered) plus [`LATE_MARGIN`]·h, at
//! most at (k+1) h, and plays the buffered entry from k h + that offset
//! (exact in emulated time, as the playout buffer does). A packet that comes
//! after that still acts when it arrives (counted late). Without a covering
//! packet (N periods lost in a row) the actuator holds. In the safe state,
//! or while the bus is off, nothing is played.

use super::*;
use crate::can::packet::CommandPacket;
use crate::control::ppc::{MAX_HORIZON, PacketBuffer, Play};

/// How much later than the last packet's actuation delay a packet may come,
/// in periods, before its period plays the buffered input.
pub const LATE_MARGIN: f64 = 0.125;

/// What happened to the packets and periods of a packetized plant (the stop
/// summary; host tests).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct PpcCounts {
    /// Packets that passed the checks and entered the buffer.
    pub packets: u64,
    /// Of those: for a sample older than the newest (lag ≥ 1).
    pub older_sample: u64,
    /// Of those: after their period had played the buffered input.
    pub after_deadline: u64,
    /// Passed the checks but not newer than the buffered packet (dropped).
    pub stale: u64,
    /// Periods whose packet had not come by the deadline (lost or late).
    pub periods_missing: u64,
    /// Of those: played a buffered input û(k | j), j < k.
    pub buffered_played: u64,
    /// Of those: held (no packet covered the period, or safe / bus off).
    pub held: u64,
}

/// The packet state of the plant core.
#[derive(Debug)]
pub(super) struct PlantPpc {
    buf: PacketBuffer,
    /// The inputs of the packet being checked (set by [`PlantCore::stash_packet`]).
    incoming: Option<[f64; MAX_HORIZON]>,
    /// The newest period that played its input (its packet or the buffer).
    played: Option<u64>,
    /// Actuation delay of the last packet for the newest sample, s.
    delay: f64,
    counts: PpcCounts,
}

impl PlantPpc {
    pub(super) fn new(cfg: &LoopConfig) -> anyhow::Result<Option<PlantPpc>> {
        let Some(n) = crate::daemon::common::packetized_horizon(cfg)? else {
            return Ok(None);
        };
        Ok(Some(PlantPpc {
            buf: PacketBuffer::new(n).context("packetized")?,
            incoming: None,
            played: None,
            delay: 0.0,
            counts: PpcCounts::default(),
        }))
    }
}

impl PlantCore {
    /// Whether commands are packets (`[packetized]`).
    pub fn packetized(&self) -> bool {
        self.ppc.is_some()
    }

    /// The counters of `[packetized]` (None when off).
    pub fn ppc_counts(&self) -> Option<PpcCounts> {
        self.ppc.as_ref().map(|p| p.counts)
    }

    /// Keep the inputs of a decoded packet for the [`on_command`](Self::on_command)
    /// of its header ([`CommandPacket::command`]) that follows.
    pub fn stash_packet(&mut self, packet: &CommandPacket) {
        if let Some(p) = self.ppc.as_mut() {
            let mut v = [0.0; MAX_HORIZON];
            for (d, s) in v.iter_mut().zip(packet.horizon()) {
                *d = f64::from(*s);
            }
            p.incoming = Some(v);
        }
    }

    /// A packet received at plant time `t`: [`stash_packet`](Self::stash_packet)
    /// then [`on_command`](Self::on_command) of its header.
    pub fn on_packet(
        &mut self,
        packet: &CommandPacket,
        t: f64,
        stamp_delay: f64,
    ) -> anyhow::Result<CommandOutcome> {
        self.stash_packet(packet);
        self.on_command(&packet.command(), t, stamp_delay)
    }

    /// Every entry of the packet being checked within ±u_max: part of the
    /// command checks, before its counter becomes the reference (a packet
    /// rejected after that would make the next real packets look old).
    pub(super) fn check_packet_entries(&self) -> Result<(), Implausible> {
        let Some(inputs) = self.ppc.as_ref().and_then(|p| p.incoming.as_ref()) else {
            return Ok(());
        };
        let n = self.ppc.as_ref().map_or(1, |p| p.buf.horizon());
        inputs[..n]
            .iter()
            .try_for_each(|u| self.limits.check_command(*u as f32))
    }

    /// A packet that passed the command checks, for sample newest − `lag`:
    /// into the buffer, and its entry for the current period acts now.
    pub(super) fn accept_packet(
        &mut self,
        lag: u8,
        t: f64,
        stamp_delay: f64,
        recovered: bool,
    ) -> anyhow::Result<CommandOutcome> {
        let Some(inputs) = self.ppc.as_mut().and_then(|p| p.incoming.take()) else {
            anyhow::bail!("internal: a command without its packet under [packetized]");
        };
        let n = self.ppc.as_ref().map_or(1, |p| p.buf.horizon());
        // a period whose deadline passed before this packet came has played the buffer
        self.play_buffered_due(t)?;
        let now = self.newest_sample.unwrap_or(0);
        let k = now.saturating_sub(u64::from(lag));
        let Some(p) = self.ppc.as_mut() else {
            unreachable!("checked above")
        };
        if !p.buf.receive(k, &inputs[..n]) {
            p.counts.stale += 1;
            self.stats.commands_stale += 1;
            return Ok(CommandOutcome::Held);
        }
        p.counts.packets += 1;
        p.counts.older_sample += u64::from(lag > 0);
        p.counts.after_deadline += u64::from(p.played == Some(now));
        p.played = Some(now);
        if lag == 0 {
            p.delay = t - now as f64 * self.h;
        }
        let (Play::Fresh(u) | Play::Buffered { u, .. }) = p.buf.step(now) else {
            // older than its horizon: nothing of it is for this period
            p.counts.held += 1;
            return Ok(CommandOutcome::Held);
        };
        self.advance_to(t)?;
        if recovered {
            self.stats.recoveries += 1;
        }
        let tau_ca = self.tau_ca(stamp_delay);
        let alpha_p = self.actuate(u, tau_ca);
        self.last_cmd_t = self.t;
        if lag == 0 {
            self.record_command(u, tau_ca, alpha_p);
        } else {
            self.stats.commands_late_sample += 1;
        }
        Ok(CommandOutcome::Applied {
            u_a: self.u_a,
            alpha_p,
            tau_ca,
            recovered,
        })
    }

    /// The newest period's packet is missing at its deadline ≤ `t`: play the
    /// buffered entry from the deadline (propagating to it with the old input
    /// first). Called before every advance of the physics.
    pub(super) fn play_buffered_due(&mut self, t: f64) -> anyhow::Result<()> {
        let (Some(p), Some(k)) = (self.ppc.as_mut(), self.newest_sample) else {
            return Ok(());
        };
        if p.played.is_none_or(|j| j >= k) {
            return Ok(()); // played already, or no packet yet (nothing to bridge)
        }
        let at = k as f64 * self.h + (p.delay + LATE_MARGIN * self.h).min(self.h);
        if at > t {
            return Ok(());
        }
        p.played = Some(k);
        p.counts.periods_missing += 1;
        if self.mode == ActuatorMode::Safe || self.bus_hold {
            p.counts.held += 1;
            return Ok(());
        }
        let Play::Buffered { u, .. } = p.buf.step(k) else {
            p.counts.held += 1;
            return Ok(());
        };
        p.counts.buffered_played += 1;
        self.advance_to(at)?;
        let out = self.act.apply(Some(u), self.last_tau_ca);
        if out.u_a.is_finite() {
            let (u_a, limited) = self.limits.clip(out.u_a);
            self.stats.inputs_limited += u64::from(limited);
            self.u_a = u_a;
        }
        Ok(())
    }

    /// One line for the stop summary (`[packetized]` on).
    pub fn ppc_summary(&self) -> Option<String> {
        self.ppc.as_ref().map(|p| {
            let c = p.counts;
            format!(
                "packetized horizon N = {}: packets buffered {} (for an older sample {}, after their \
                 period's deadline {}), stale {}; periods without their packet {}: buffered inputs \
                 played {}, held {}",
                p.buf.horizon(),
                c.packets,
                c.older_sample,
                c.after_deadline,
                c.stale,
                c.periods_missing,
                c.buffered_played,
                c.held
            )
        })
    }
}
