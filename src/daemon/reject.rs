//! Rejected frames counted by kind (issue 7: every rejection is counted), for
//! the controller and the plant alike.

use crate::can::WireError;

/// Rejected frames, counted by kind (issue 7: every rejection is counted).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct RejectCounts {
    /// ID inside the loop's block but at a reserved offset.
    pub unknown_id: u64,
    /// Wrong data length.
    pub dlc: u64,
    /// NaN / infinite value.
    pub not_finite: u64,
    /// Field out of range, index ≥ count, reserved bits, inconsistent report.
    pub out_of_range: u64,
    /// Classic frame where FD expected or vice versa, remote frames.
    pub format: u64,
    /// CAN error frames.
    pub error_frames: u64,
    /// Valid frame this node does not consume from that sender (e.g. a second
    /// sensor), or a sample whose shape differs from the plant's (count, kind).
    pub unexpected: u64,
    /// A frame on this node's own STATUS identifier: another node uses our ID
    /// (a node never receives its own frames).
    pub id_conflict: u64,
    /// Authenticated mode (`can.auth_key`), by [`AuthError::kind`](crate::can::auth::AuthError::kind):
    /// MAC does not verify (forged, wrong key).
    pub auth_bad_mac: u64,
    /// Freshness not newer than the last accepted (replayed or reordered).
    pub auth_replay: u64,
    /// Freshness outside the window of this clock (an old recording, clock skew).
    pub auth_stale: u64,
    /// Not an authenticated frame: a classic (unsigned) COMMAND, wrong FD length.
    pub auth_format: u64,
    /// MAC verified but the payload is invalid (e.g. NaN u from a key holder).
    pub auth_malformed: u64,
    /// Implausible well-formed frames ([`Implausible::kind`](super::plausibility::Implausible::kind)):
    /// counter more than `max_delta_counter` ahead.
    pub counter_jump: u64,
    /// Command for a sample not taken yet or older than `max_sample_lag`.
    pub sample_ref: u64,
    /// Command outside ±`limits.u_max`.
    pub u_range: u64,
    /// Sample whose counter does not name the period of its stamp.
    pub stamp_period: u64,
    /// Sample whose period had not started by its reception.
    pub sample_ahead: u64,
    /// State component outside ±`limits.x_max`.
    pub x_range: u64,
    /// Output sample (multirate) outside what a state within ±`limits.x_max` gives.
    pub y_range: u64,
    /// State outside the physics envelope from the previous sample.
    pub x_jump: u64,
    /// SYNC earlier than its counter step allows.
    pub sync_timing: u64,
}

impl RejectCounts {
    pub fn record(&mut self, e: &WireError) {
        match e {
            WireError::UnknownId { .. } | WireError::BadIdMap { .. } => self.unknown_id += 1,
            WireError::Dlc { .. } => self.dlc += 1,
            WireError::NotFinite { .. } => self.not_finite += 1,
            WireError::OutOfRange { .. }
            | WireError::IndexNotBelowCount { .. }
            | WireError::Reserved { .. }
            | WireError::Inconsistent { .. } => self.out_of_range += 1,
            WireError::Format { .. } | WireError::Remote { .. } => self.format += 1,
            WireError::ErrorFrame { .. } => self.error_frames += 1,
        }
    }
    /// Count an implausible frame by its kind.
    pub fn record_implausible(&mut self, e: &super::plausibility::Implausible) {
        use super::plausibility::Implausible as I;
        match e {
            I::CounterJump { .. } => self.counter_jump += 1,
            I::SampleRef { .. } => self.sample_ref += 1,
            I::CommandRange { .. } => self.u_range += 1,
            I::StampPeriod { .. } => self.stamp_period += 1,
            I::SampleAhead { .. } => self.sample_ahead += 1,
            I::StateRange { .. } => self.x_range += 1,
            I::OutputRange { .. } => self.y_range += 1,
            I::StateJump { .. } => self.x_jump += 1,
            I::SyncTiming { .. } => self.sync_timing += 1,
        }
    }
    /// Implausible frames of every kind.
    pub fn implausible(&self) -> u64 {
        self.counter_jump
            + self.sample_ref
            + self.u_range
            + self.stamp_period
            + self.sample_ahead
            + self.x_range
            + self.y_range
            + self.x_jump
            + self.sync_timing
    }
    /// Count a rejected authenticated frame (COMMAND or SENSOR_FD) by its kind.
    pub fn record_auth(&mut self, e: &crate::can::auth::AuthError) {
        match e.kind() {
            "bad_mac" => self.auth_bad_mac += 1,
            "replay" => self.auth_replay += 1,
            "stale" => self.auth_stale += 1,
            "malformed" => self.auth_malformed += 1,
            _ => self.auth_format += 1,
        }
    }
    /// Count a frame [`decode_received`] rejected.
    pub fn record_frame(&mut self, e: &FrameRejection) {
        match e {
            FrameRejection::Wire(w) => self.record(w),
            FrameRejection::Auth(a) => self.record_auth(a),
        }
    }
    pub fn total(&self) -> u64 {
        self.unknown_id
            + self.dlc
            + self.not_finite
            + self.out_of_range
            + self.format
            + self.error_frames
            + self.unexpected
            + self.id_conflict
            + self.auth_bad_mac
            + self.auth_replay
            + self.auth_stale
            + self.auth_format
            + self.auth_malformed
            + self.implausible()
    }
    /// `kind=count` pairs of the non-zero counters.
    pub fn summary(&self) -> String {
        let v = [
            ("unknown_id", self.unknown_id),
            ("dlc", self.dlc),
            ("not_finite", self.not_finite),
            ("out_of_range", self.out_of_range),
            ("format", self.format),
            ("error_frames", self.error_frames),
            ("unexpected", self.unexpected),
            ("id_conflict", self.id_conflict),
            ("auth_bad_mac", self.auth_bad_mac),
            ("auth_replay", self.auth_replay),
            ("auth_stale", self.auth_stale),
            ("auth_format", self.auth_format),
            ("auth_malformed", self.auth_malformed),
            ("counter_jump", self.counter_jump),
            ("sample_ref", self.sample_ref),
            ("u_range", self.u_range),
            ("stamp_period", self.stamp_period),
            ("sample_ahead", self.sample_ahead),
            ("x_range", self.x_range),
            ("y_range", self.y_range),
            ("x_jump", self.x_jump),
            ("sync_timing", self.sync_timing),
        ];
        let s: Vec<String> = v
            .iter()
            .filter(|(_, c)| *c > 0)
            .map(|(k, c)| format!("{k}={c}"))
            .collect();
        if s.is_empty() {
            "none".into()
        } else {
            s.join(" ")
        }
    }
}

/// Why a received frame was not accepted: its strict decoding, or (the
/// authenticated mode) its verification.
#[derive(Debug, thiserror::Error)]
pub enum FrameRejection {
    #[error("{0}")]
    Wire(#[from] WireError),
    #[error("{0} ({kind})", kind = .0.kind())]
    Auth(#[from] crate::can::auth::AuthError),
}

/// Decode a received frame; with an authenticator, frames of the kinds
/// `signed` selects are verified first (MAC, freshness: src/can/auth.rs) and
/// only a verified one is decoded, anything unsigned on those IDs is rejected.
pub fn decode_received(
    auth: Option<&mut crate::can::auth::Authenticator>,
    signed: fn(crate::can::FrameKind) -> bool,
    rx: &crate::can::Received,
    map: &crate::can::IdMap,
) -> Result<crate::can::Message, FrameRejection> {
    match auth {
        Some(a) if map.kind_of(rx.frame.id).is_some_and(signed) => {
            Ok(a.verify_message(&rx.frame, map, rx.t_rx_ns)?.message)
        }
        _ => Ok(crate::can::Message::decode_frame(&rx.frame, map)?),
    }
}
