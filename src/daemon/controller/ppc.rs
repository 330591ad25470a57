//! Packetized predictive control on the bus, the controller's side
//! (`[packetized]`, issue 17 item 13): after the law's step of period k the
//! core predicts the horizon u(k), û(k+1), …, û(k+N−1) with the very code the
//! simulator uses ([`crate::closedloop::ppc::PacketizedLaw`]), and the shell
//! sends it as one CAN FD packet ([`crate::can::packet::CommandPacket`])
//! instead of the COMMAND frame.
//!
//! Every entry is clipped to ±`limits.u_max` like the command itself (the
//! plant rejects a packet with any entry beyond it). A step that is not the
//! law's (fail-safe, law error) and the safe command at a stop are sent as a
//! constant horizon: the actuator then holds that input for N periods.

use super::*;
use crate::can::WireFrame;
use crate::can::auth::AuthError;
use crate::can::packet::CommandPacket;
use crate::closedloop::ppc::PacketizedLaw;
use crate::control::ppc::MAX_HORIZON;

/// The horizon predictor and the newest horizon of the controller core.
#[derive(Debug)]
pub(super) struct ControllerPpc {
    law: PacketizedLaw,
    horizon: [f64; MAX_HORIZON],
    /// The period the horizon was predicted for.
    k: Option<u64>,
    /// Packets encoded: predicted / constant horizons.
    predicted: u64,
    constant: u64,
    /// Predictions the law refused (the packet is then constant).
    refused: u64,
}

impl ControllerPpc {
    /// For `[packetized]` (None when off); refuses what the bus cannot carry.
    pub(super) fn for_config(
        cfg: &LoopConfig,
        design: &Design,
    ) -> anyhow::Result<Option<ControllerPpc>> {
        let Some(n) = crate::daemon::common::packetized_horizon(cfg)? else {
            return Ok(None);
        };
        if design.disc.g.ncols() != 1 {
            return Err(crate::daemon::error::DaemonError::Config(
                "packetized = { ... }: the daemons send the horizon of a single-input plant only"
                    .into(),
            )
            .into());
        }
        let law = PacketizedLaw::new(design, n).context("packetized")?;
        Ok(Some(ControllerPpc {
            law,
            horizon: [0.0; MAX_HORIZON],
            k: None,
            predicted: 0,
            constant: 0,
            refused: 0,
        }))
    }
}

impl ControllerCore {
    /// Right after the law returned `u` for `obs` (reference value `r`):
    /// predict the rest of the horizon.
    pub(super) fn ppc_horizon(&mut self, obs: &Observation<'_>, u: f64, r: f64) {
        let Some(p) = self.ppc.as_mut() else { return };
        match p.law.horizon_of(&self.law, obs, u, r, &mut p.horizon) {
            Ok(()) => p.k = Some(obs.k),
            Err(e) => {
                p.k = None;
                p.refused += 1;
                tracing::debug!("packetized horizon of period {}: {e}", obs.k);
            }
        }
    }

    /// The packet for command `cmd` (None: `[packetized]` is off, send the
    /// COMMAND frame). With the step it answers (`st`) the predicted horizon
    /// of that period; without (or for a step that is not the law's), `cmd.u`
    /// repeated N times.
    fn packet_frame(
        &mut self,
        st: Option<&Step>,
        cmd: &CommandFrame,
        map: &IdMap,
    ) -> Option<Result<WireFrame, AuthError>> {
        let u_max = self.limits.u_max();
        let p = self.ppc.as_mut()?;
        let n = p.law.horizon();
        let mut inputs = [cmd.u; MAX_HORIZON];
        if st.is_some_and(|s| p.k == Some(s.k) && !s.law_error) {
            p.predicted += 1;
            for i in 1..n {
                inputs[i] = p.horizon[i].clamp(-u_max, u_max) as f32;
            }
        } else {
            p.constant += 1;
        }
        Some(
            CommandPacket::new(cmd.seq, cmd.index, cmd.sample_ref, cmd.t_us, &inputs[..n])
                .and_then(|pk| pk.encode(map))
                .map_err(AuthError::from),
        )
    }

    /// One line for the stop summary (`[packetized]` on).
    pub fn ppc_summary(&self) -> Option<String> {
        self.ppc.as_ref().map(|p| {
            format!(
                "packetized horizon N = {}: packets with a predicted horizon {}, constant \
                 (fail-safe, law error, stop) {}, predictions refused by the law {}",
                p.law.horizon(),
                p.predicted,
                p.constant,
                p.refused
            )
        })
    }
}

/// The frame for command `cmd` of step `st` (None: not a step of the law,
/// e.g. the safe command at a stop): with `[packetized]` the packet, else the
/// COMMAND frame, classic or signed CAN FD in the authenticated mode
/// (`can.auth_key`, src/can/auth.rs).
pub(super) fn command_frame(
    core: &mut ControllerCore,
    st: Option<&Step>,
    cmd: &CommandFrame,
    map: &IdMap,
    auth: Option<&mut crate::can::auth::Authenticator>,
    t_ns: i64,
) -> Result<WireFrame, AuthError> {
    if let Some(packet) = core.packet_frame(st, cmd, map) {
        return packet;
    }
    match auth {
        Some(a) => a.sign(cmd, map, t_ns),
        None => cmd.encode(map).map_err(AuthError::from),
    }
}
