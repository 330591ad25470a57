//! NMT (CiA 301 §7.2.8.3): module control commands, the slave's state
//! machine, heartbeat producer and consumer.

use super::{CoFrame, cob};

/// NMT module control command specifiers.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NmtCommand {
    Start = 0x01,
    Stop = 0x02,
    EnterPreOperational = 0x80,
    ResetNode = 0x81,
    ResetCommunication = 0x82,
}

impl NmtCommand {
    pub fn from_byte(b: u8) -> Option<Self> {
        Some(match b {
            0x01 => Self::Start,
            0x02 => Self::Stop,
            0x80 => Self::EnterPreOperational,
            0x81 => Self::ResetNode,
            0x82 => Self::ResetCommunication,
            _ => return None,
        })
    }
}

/// NMT module control frame to `node` (0 = all nodes).
pub fn nmt_frame(cmd: NmtCommand, node: u8) -> CoFrame {
    CoFrame::new(cob::NMT, &[cmd as u8, node])
}

/// Why an NMT frame was rejected.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum NmtError {
    #[error("NMT frame has {0} data bytes, expected 2")]
    Length(usize),
    #[error("unknown NMT command specifier 0x{0:02X}")]
    Command(u8),
    #[error("heartbeat frame has {0} data bytes, expected 1")]
    HeartbeatLength(usize),
    #[error("unknown NMT state 0x{0:02X} in heartbeat")]
    State(u8),
}

/// Decode an NMT payload into (command, addressed node; 0 = all).
pub fn parse_nmt(data: &[u8]) -> Result<(NmtCommand, u8), NmtError> {
    if data.len() != 2 {
        return Err(NmtError::Length(data.len()));
    }
    let cmd = NmtCommand::from_byte(data[0]).ok_or(NmtError::Command(data[0]))?;
    Ok((cmd, data[1]))
}

/// NMT states as carried in heartbeat frames (bit 7, the node-guarding toggle, masked off).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NmtState {
    /// 0x00: sent once as the boot-up message.
    Initialising = 0x00,
    Stopped = 0x04,
    Operational = 0x05,
    PreOperational = 0x7F,
}

impl NmtState {
    pub fn from_byte(b: u8) -> Option<Self> {
        Some(match b & 0x7F {
            0x00 => Self::Initialising,
            0x04 => Self::Stopped,
            0x05 => Self::Operational,
            0x7F => Self::PreOperational,
            _ => return None,
        })
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Initialising => "initialising (boot-up)",
            Self::Stopped => "stopped",
            Self::Operational => "operational",
            Self::PreOperational => "pre-operational",
        }
    }
}

impl std::fmt::Display for NmtState {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Heartbeat (or boot-up, with `Initialising`) frame of `node`.
pub fn heartbeat_frame(node: u8, state: NmtState) -> CoFrame {
    CoFrame::new(cob::heartbeat(node), &[state as u8])
}

/// Decode a heartbeat payload.
pub fn parse_heartbeat(data: &[u8]) -> Result<NmtState, NmtError> {
    if data.len() != 1 {
        return Err(NmtError::HeartbeatLength(data.len()));
    }
    NmtState::from_byte(data[0]).ok_or(NmtError::State(data[0]))
}

/// What an NMT command does to a slave.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum NmtEffect {
    /// The command was for another node.
    NotForUs,
    /// State changed (or stayed) to this one.
    State(NmtState),
    /// Reset the application (whole object dictionary) then boot up into pre-operational.
    ResetNode,
    /// Reset the communication parameters then boot up into pre-operational.
    ResetCommunication,
}

/// Slave side: the effect of `cmd` addressed to `target` on node `me`
/// (every command is valid in every state, CiA 301 Fig. 48).
pub fn slave_apply(me: u8, cmd: NmtCommand, target: u8) -> NmtEffect {
    if target != 0 && target != me {
        return NmtEffect::NotForUs;
    }
    match cmd {
        NmtCommand::Start => NmtEffect::State(NmtState::Operational),
        NmtCommand::Stop => NmtEffect::State(NmtState::Stopped),
        NmtCommand::EnterPreOperational => NmtEffect::State(NmtState::PreOperational),
        NmtCommand::ResetNode => NmtEffect::ResetNode,
        NmtCommand::ResetCommunication => NmtEffect::ResetCommunication,
    }
}

/// Heartbeat producer with period 0x1017 (ms; 0 = off), on absolute deadlines.
#[derive(Clone, Copy, Debug)]
pub struct HeartbeatProducer {
    period_ns: i64,
    next_ns: Option<i64>,
}

impl HeartbeatProducer {
    pub fn new(period_ms: u16) -> Self {
        HeartbeatProducer {
            period_ns: i64::from(period_ms) * 1_000_000,
            next_ns: None,
        }
    }

    /// Change the period (a write to 0x1017); the next beat is one new period after `now`.
    pub fn set_period(&mut self, period_ms: u16, now_ns: i64) {
        self.period_ns = i64::from(period_ms) * 1_000_000;
        self.next_ns = (self.period_ns > 0).then_some(now_ns + self.period_ns);
    }

    /// True when a heartbeat is due at `now`; advances to the next deadline
    /// (skipping missed ones, so a stall does not cause a burst).
    pub fn due(&mut self, now_ns: i64) -> bool {
        if self.period_ns <= 0 {
            return false;
        }
        match self.next_ns {
            None => {
                self.next_ns = Some(now_ns + self.period_ns);
                true
            }
            Some(t) if now_ns >= t => {
                let behind = (now_ns - t) / self.period_ns;
                self.next_ns = Some(t + (behind + 1) * self.period_ns);
                true
            }
            Some(_) => false,
        }
    }

    /// The next deadline (for the event loop's timeout), if the producer is on.
    pub fn next_deadline(&self) -> Option<i64> {
        if self.period_ns <= 0 {
            None
        } else {
            self.next_ns
        }
    }
}

/// Events a heartbeat consumer reports.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HeartbeatEvent {
    /// First heartbeat, or the first one after a timeout.
    Alive(NmtState),
    /// The node reported a different NMT state.
    StateChanged { from: NmtState, to: NmtState },
    /// A boot-up message: the node (re)started.
    BootUp,
    /// No heartbeat for longer than the timeout (reported once per loss).
    Timeout {
        last_state: Option<NmtState>,
        silent_ns: i64,
    },
}

/// Heartbeat consumer (0x1016 semantics) for one node. Unlike CiA 301, which
/// only starts monitoring at the first heartbeat, it also times out if none
/// arrives within `timeout` of [`start`](Self::start): a master must notice
/// a drive that never comes up.
#[derive(Clone, Copy, Debug)]
pub struct HeartbeatConsumer {
    timeout_ns: i64,
    reference_ns: i64,
    state: Option<NmtState>,
    timed_out: bool,
    heartbeats: u64,
}

impl HeartbeatConsumer {
    /// Monitoring starts at `now_ns`.
    pub fn start(timeout_ms: u32, now_ns: i64) -> Self {
        HeartbeatConsumer {
            timeout_ns: i64::from(timeout_ms) * 1_000_000,
            reference_ns: now_ns,
            state: None,
            timed_out: false,
            heartbeats: 0,
        }
    }

    /// Feed a heartbeat/boot-up frame received at `t_ns`.
    pub fn on_heartbeat(&mut self, state: NmtState, t_ns: i64) -> Option<HeartbeatEvent> {
        self.reference_ns = self.reference_ns.max(t_ns);
        self.heartbeats += 1;
        let prev = self.state.replace(state);
        let was_out = std::mem::replace(&mut self.timed_out, false);
        if state == NmtState::Initialising {
            return Some(HeartbeatEvent::BootUp);
        }
        match prev {
            _ if was_out => Some(HeartbeatEvent::Alive(state)),
            None => Some(HeartbeatEvent::Alive(state)),
            Some(p) if p != state => Some(HeartbeatEvent::StateChanged { from: p, to: state }),
            Some(_) => None,
        }
    }

    /// Check for a timeout at `now_ns` (edge-triggered: reported once per loss).
    pub fn check(&mut self, now_ns: i64) -> Option<HeartbeatEvent> {
        if self.timeout_ns <= 0 || self.timed_out {
            return None;
        }
        let silent = now_ns - self.reference_ns;
        if silent > self.timeout_ns {
            self.timed_out = true;
            return Some(HeartbeatEvent::Timeout {
                last_state: self.state,
                silent_ns: silent,
            });
        }
        None
    }

    /// Heard from within the timeout (and not timed out since).
    pub fn alive(&self) -> bool {
        self.state.is_some() && !self.timed_out
    }

    /// Last reported state.
    pub fn state(&self) -> Option<NmtState> {
        self.state
    }

    pub fn heartbeats(&self) -> u64 {
        self.heartbeats
    }

    /// When the next timeout would fire if nothing arrives.
    pub fn deadline(&self) -> i64 {
        self.reference_ns + self.timeout_ns
    }
}
