//! Bus and node configuration (the `[bus]` part of a config), with validation.

use serde::{Deserialize, Serialize};

use crate::net::NetError;
use crate::net::canbus::fault::Recovery;
use crate::net::canbus::inject::ErrorSpec;
use crate::net::canbus::queue::{MAX_DEPTH, QueueOrder};
use crate::net::canbus::timing::LengthMode;

/// Largest nominal (arbitration) bit rate, bit/s (ISO 11898-2).
pub const MAX_BITRATE: u32 = 1_000_000;
/// Smallest bit rate accepted, bit/s.
pub const MIN_BITRATE: u32 = 1_000;
/// Largest CAN FD data bit rate accepted, bit/s.
pub const MAX_DATA_BITRATE: u32 = 16_000_000;
/// Most nodes on one bus.
pub const MAX_NODES: usize = 1024;

fn default_depth() -> usize {
    32
}

/// The bus: bit rates, frame length mode, errors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BusSpec {
    /// Nominal (classic, or CAN FD arbitration phase) bit rate, bit/s.
    pub bitrate: u32,
    /// CAN FD data-phase bit rate, bit/s; `None`: a classic bus (FD frames are refused).
    #[serde(default)]
    pub data_bitrate: Option<u32>,
    #[serde(default)]
    pub length: LengthMode,
    #[serde(default)]
    pub errors: ErrorSpec,
}

impl BusSpec {
    /// A classic CAN bus without errors.
    pub fn classic(bitrate: u32) -> BusSpec {
        BusSpec {
            bitrate,
            data_bitrate: None,
            length: LengthMode::Exact,
            errors: ErrorSpec::default(),
        }
    }

    /// A CAN FD bus without errors.
    pub fn fd(bitrate: u32, data_bitrate: u32) -> BusSpec {
        BusSpec {
            data_bitrate: Some(data_bitrate),
            ..BusSpec::classic(bitrate)
        }
    }

    /// Check every value; `key` is the config path of the bus, e.g. `"bus"`.
    pub fn validate(&self, key: &str) -> Result<(), NetError> {
        if !(MIN_BITRATE..=MAX_BITRATE).contains(&self.bitrate) {
            return Err(NetError::invalid(
                &format!("{key}.bitrate"),
                self.bitrate,
                format!("{MIN_BITRATE} ≤ bitrate ≤ {MAX_BITRATE} bit/s"),
            ));
        }
        if let Some(d) = self.data_bitrate
            && !(self.bitrate..=MAX_DATA_BITRATE).contains(&d)
        {
            return Err(NetError::invalid(
                &format!("{key}.data_bitrate"),
                d,
                format!("bitrate ≤ data_bitrate ≤ {MAX_DATA_BITRATE} bit/s"),
            ));
        }
        self.errors.validate(&format!("{key}.errors"))
    }
}

/// What happens to a node's queue when it goes bus-off.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BusOffQueue {
    /// Every queued frame is dropped ([`DropReason::BusOff`](super::event::DropReason::BusOff)), as Linux drops the frames in
    /// flight; frames submitted while bus-off are refused.
    #[default]
    Drop,
    /// The queue is kept and sent after recovery (submissions are still refused).
    Keep,
}

/// One node (one CAN controller).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NodeSpec {
    #[serde(default)]
    pub queue: QueueOrder,
    /// Frames the TX queue holds (1..=65536).
    #[serde(default = "default_depth")]
    pub depth: usize,
    #[serde(default)]
    pub recovery: Recovery,
    #[serde(default)]
    pub on_bus_off: BusOffQueue,
    /// No automatic retransmission: a frame that meets an error is dropped (Linux
    /// `one-shot on`).
    #[serde(default)]
    pub one_shot: bool,
}

impl Default for NodeSpec {
    fn default() -> Self {
        NodeSpec {
            queue: QueueOrder::Priority,
            depth: default_depth(),
            recovery: Recovery::Auto,
            on_bus_off: BusOffQueue::Drop,
            one_shot: false,
        }
    }
}

impl NodeSpec {
    pub fn fifo(depth: usize) -> NodeSpec {
        NodeSpec {
            queue: QueueOrder::Fifo,
            depth,
            ..NodeSpec::default()
        }
    }

    pub fn validate(&self, key: &str) -> Result<(), NetError> {
        if !(1..=MAX_DEPTH).contains(&self.depth) {
            return Err(NetError::invalid(
                &format!("{key}.depth"),
                self.depth,
                format!("1 ≤ depth ≤ {MAX_DEPTH}"),
            ));
        }
        Ok(())
    }
}
