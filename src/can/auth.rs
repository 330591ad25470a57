//! Optional authenticated frames, in the spirit of AUTOSAR SecOC: a
//! truncated MAC and a freshness value appended to the payload of the two
//! kinds that carry control data, COMMAND_j (signed by the controller) and
//! SENSOR_FD (signed by the plant). One implementation for both kinds.
//!
//! Classic CAN COMMAND frames are full (8 bytes: header + f32 u), so the
//! authenticated mode is **CAN FD** only: a signed frame is an FD frame on
//! its usual identifier, laid out the same way whatever its kind:
//!
//! | bytes | field |
//! |---|---|
//! | 0 … c−1 | the plain payload's content, unchanged (COMMAND: c = 8; SENSOR_FD: c = 4 + 4·count) |
//! | c … L−13 | zero padding up to a valid FD length (none for COMMAND) |
//! | L−12 … L−9 | freshness, low 32 bits, little-endian |
//! | L−8 … L−1 | MAC: first 8 bytes of HMAC-SHA256(key, domain ‖ id ‖ bytes 0 … L−13 ‖ freshness) |
//!
//! with L = [`signed_len`]`(c)`, the smallest FD length ≥ c + 12: 20 bytes for
//! a COMMAND, 20, 24, 32, 32, 48, 48, 48, 48 for a SENSOR_FD of count 1…8. The
//! domain string differs per kind (COMMAND `"dsmc-can cmd v1\0"`, SENSOR_FD
//! `"dsmc-can sfd v1\0"`).
//!
//! The MAC covers the full 64-bit freshness and the CAN identifier (with its
//! 29-bit flag), so a frame moved to another ID, or a freshness the receiver
//! reconstructs wrongly, fails verification.
//!
//! **Freshness** is a time stamp, not a persisted counter: the sender uses its
//! CLOCK_REALTIME in µs, forced strictly increasing. The receiver rebuilds the
//! 64-bit value from the 32 low bits nearest to its own clock and accepts it
//! only if it lies within `window` of its clock *and* is newer than the last
//! accepted one on that identifier (each ID has its own freshness history).
//! This survives restarts of either side without state on disk (a counter
//! would restart at 0 and be refused, or need storage), at the price of
//! needing the clocks within `window` of each other, which delay measurement
//! already assumes (docs/protocol.md, clock domain). A recorded sequence of
//! genuine frames replayed later is older than what was accepted (`replay`)
//! or outside the window (`stale`).
//!
//! Why not a second authenticator frame on classic CAN: it doubles the command
//! traffic, the actuator must hold a command until its authenticator arrives
//! (one more frame time of delay, and two independently lost or delayed frames
//! where there was one), and 8 bytes hold only a 32–48-bit MAC beside the
//! pairing/freshness bits. CAN FD puts command, freshness and a 64-bit MAC in
//! one frame that is delivered or lost atomically. See docs/robustness.md.
//!
//! Constant-time comparison: [`hmac::Mac::verify_truncated_left`].

use super::frame::{CommandFrame, Message, SensorFdFrame, WireFrame, fd_len};
use super::ids::{BLOCK, FrameKind, IdMap, split_id};
use super::wire_error::WireError;
use hmac::{Hmac, Mac};
use sha2::Sha256;

pub use super::auth_key::{AuthError, KEY_LEN, Key};

type HmacSha256 = Hmac<Sha256>;

/// Bytes of the truncated MAC on the wire (64 bits).
pub const MAC_LEN: usize = 8;
/// Bytes of freshness on the wire (low 32 bits of the µs time stamp).
pub const FRESHNESS_LEN: usize = 4;
/// Bytes after the signed part of every authenticated frame: freshness, MAC.
pub const TRAILER_LEN: usize = FRESHNESS_LEN + MAC_LEN;
/// Data length of an authenticated COMMAND frame (CAN FD).
pub const AUTH_LEN: usize = 8 + TRAILER_LEN;
/// Default acceptance window: freshness within ±1 s of the receiver's clock.
pub const DEFAULT_WINDOW_US: u64 = 1_000_000;
/// Largest window allowed (60 s); far below the 2^31 µs the 32 wire bits resolve.
pub const MAX_WINDOW_US: u64 = 60_000_000;

/// Domain separation: these MACs cannot be confused with any other use of
/// the key, nor a COMMAND's with a SENSOR_FD's.
const COMMAND_DOMAIN: &[u8; 16] = b"dsmc-can cmd v1\0";
const SENSOR_FD_DOMAIN: &[u8; 16] = b"dsmc-can sfd v1\0";

/// Data length of the authenticated form of a frame whose plain payload has
/// `content` bytes of content: the smallest CAN FD length ≥ content + 12.
pub fn signed_len(content: usize) -> usize {
    fd_len(content + TRAILER_LEN)
}

/// Data length of an authenticated SENSOR_FD frame of `count` components.
pub fn sensor_fd_len(count: u8) -> usize {
    signed_len(4 + 4 * usize::from(count))
}

/// The kinds the authenticated mode signs: their MAC domain and the bytes of
/// content at the start of payload `d` (`None`: not a signed kind, or no header).
fn signed_layout(kind: FrameKind, d: &[u8]) -> Option<(&'static [u8; 16], usize)> {
    match kind {
        FrameKind::Command(_) => Some((COMMAND_DOMAIN, 8)),
        FrameKind::SensorFd => Some((SENSOR_FD_DOMAIN, SensorFdFrame::content_len(d)?)),
        _ => None,
    }
}

/// A command that passed verification.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Verified {
    pub command: CommandFrame,
    /// Full 64-bit freshness (sender's CLOCK_REALTIME µs, strictly increasing).
    pub freshness: u64,
}

/// A frame of any signed kind (COMMAND_j, SENSOR_FD) that passed verification.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VerifiedMessage {
    pub message: Message,
    /// Full 64-bit freshness (sender's CLOCK_REALTIME µs, strictly increasing).
    pub freshness: u64,
}

/// Accepted/rejected counts by kind.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct AuthCounts {
    pub accepted: u64,
    pub format: u64,
    pub bad_mac: u64,
    pub replay: u64,
    pub stale: u64,
    pub malformed: u64,
}

/// Signs outgoing and verifies incoming frames of the signed kinds (COMMAND_j,
/// SENSOR_FD) with one key. Pure: the caller passes the clock (`now_ns`,
/// CLOCK_REALTIME ns; for received frames the kernel RX time stamp).
pub struct Authenticator {
    mac: HmacSha256,
    window_us: u64,
    /// Last freshness this side sent (one sequence over all kinds it signs).
    tx_last: u64,
    /// Last freshness accepted, per ID offset in the loop's block.
    rx_last: [Option<u64>; BLOCK as usize],
    counts: AuthCounts,
}

impl std::fmt::Debug for Authenticator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Authenticator")
            .field("window_us", &self.window_us)
            .field("tx_last", &self.tx_last)
            .field("rx_last", &self.rx_last)
            .field("counts", &self.counts)
            .finish_non_exhaustive()
    }
}

fn id_word(frame_id: socketcan::Id) -> u32 {
    let (raw, ext) = split_id(frame_id);
    raw | if ext { 0x8000_0000 } else { 0 }
}

impl Authenticator {
    /// With the default window ([`DEFAULT_WINDOW_US`]).
    pub fn new(key: &Key) -> Self {
        Self::build(key, DEFAULT_WINDOW_US)
    }

    /// `window_us`: how far (either way) a freshness may be from the receiver's clock.
    pub fn with_window(key: &Key, window_us: u64) -> Result<Self, AuthError> {
        if window_us == 0 || window_us > MAX_WINDOW_US {
            return Err(AuthError::BadWindow {
                window_us,
                max_us: MAX_WINDOW_US,
            });
        }
        Ok(Self::build(key, window_us))
    }

    fn build(key: &Key, window_us: u64) -> Self {
        // HMAC takes keys of any length; 32 bytes is the SHA-256 block-friendly size.
        #[allow(clippy::expect_used)]
        let mac = <HmacSha256 as Mac>::new_from_slice(key.bytes())
            .expect("HMAC accepts keys of any length");
        Self {
            mac,
            window_us,
            tx_last: 0,
            rx_last: [None; BLOCK as usize],
            counts: AuthCounts::default(),
        }
    }

    pub fn window_us(&self) -> u64 {
        self.window_us
    }

    pub fn counts(&self) -> AuthCounts {
        self.counts
    }

    /// Forget the accepted freshness history (e.g. after a long silence).
    pub fn reset_rx(&mut self) {
        self.rx_last = [None; BLOCK as usize];
    }

    fn tag(&self, domain: &[u8; 16], id: u32, signed: &[u8], freshness: u64) -> HmacSha256 {
        let mut m = self.mac.clone();
        m.update(domain);
        m.update(&id.to_le_bytes());
        m.update(signed);
        m.update(&freshness.to_le_bytes());
        m
    }

    /// The authenticated FD frame of `msg` (a COMMAND or SENSOR_FD) with an
    /// explicit freshness (no state change; [`sign_message`](Self::sign_message)
    /// picks the freshness). The layout is the module's table.
    pub fn sign_message_with(
        &self,
        msg: &Message,
        map: &IdMap,
        freshness: u64,
    ) -> Result<WireFrame, AuthError> {
        let plain = msg.encode(map)?;
        let kind = msg.kind();
        let (domain, content) = signed_layout(kind, plain.data()).ok_or(AuthError::NotSigned {
            frame: kind.name(),
            id: plain.raw_id(),
        })?;
        let len = signed_len(content);
        let at = len - TRAILER_LEN;
        let mut d = [0u8; 64];
        d[..content].copy_from_slice(&plain.data()[..content]);
        d[at..at + FRESHNESS_LEN].copy_from_slice(&(freshness as u32).to_le_bytes());
        let tag = self
            .tag(domain, id_word(plain.id), &d[..at], freshness)
            .finalize()
            .into_bytes();
        d[at + FRESHNESS_LEN..len].copy_from_slice(&tag[..MAC_LEN]);
        Ok(WireFrame::new(plain.id, true, &d[..len]))
    }

    /// Sign `msg` with freshness max(now in µs, last + 1).
    pub fn sign_message(
        &mut self,
        msg: &Message,
        map: &IdMap,
        now_ns: i64,
    ) -> Result<WireFrame, AuthError> {
        let now_us = u64::try_from(now_ns.div_euclid(1000)).unwrap_or(0);
        let fv = now_us.max(self.tx_last.saturating_add(1));
        let f = self.sign_message_with(msg, map, fv)?;
        self.tx_last = fv;
        Ok(f)
    }

    /// Encode `cmd` as an authenticated FD frame with an explicit freshness.
    pub fn sign_with(
        &self,
        cmd: &CommandFrame,
        map: &IdMap,
        freshness: u64,
    ) -> Result<WireFrame, AuthError> {
        self.sign_message_with(&Message::Command(*cmd), map, freshness)
    }

    /// Encode and sign `cmd` with freshness max(now in µs, last + 1).
    pub fn sign(
        &mut self,
        cmd: &CommandFrame,
        map: &IdMap,
        now_ns: i64,
    ) -> Result<WireFrame, AuthError> {
        self.sign_message(&Message::Command(*cmd), map, now_ns)
    }

    /// Encode and sign a sensor sample with freshness max(now in µs, last + 1).
    pub fn sign_sensor(
        &mut self,
        sample: &SensorFdFrame,
        map: &IdMap,
        now_ns: i64,
    ) -> Result<WireFrame, AuthError> {
        self.sign_message(&Message::SensorFd(*sample), map, now_ns)
    }

    /// Check a received COMMAND frame ([`verify_message`](Self::verify_message)
    /// restricted to COMMAND IDs: any other kind is `NotCommand`).
    pub fn verify(
        &mut self,
        frame: &WireFrame,
        map: &IdMap,
        now_ns: i64,
    ) -> Result<Verified, AuthError> {
        let r = self.check(frame, map, now_ns, true);
        match self.count(r)? {
            VerifiedMessage {
                message: Message::Command(command),
                freshness,
            } => Ok(Verified { command, freshness }),
            _ => Err(AuthError::NotCommand { id: frame.raw_id() }),
        }
    }

    /// Check a received frame of a signed kind: FD, the authenticated length
    /// of its content, MAC, freshness within the window of `now_ns` and newer
    /// than the last one accepted on that ID, then the strict decoding of the
    /// plain payload. Counts by kind; state changes only when the frame is
    /// accepted.
    pub fn verify_message(
        &mut self,
        frame: &WireFrame,
        map: &IdMap,
        now_ns: i64,
    ) -> Result<VerifiedMessage, AuthError> {
        let r = self.check(frame, map, now_ns, false);
        self.count(r)
    }

    fn count(
        &mut self,
        r: Result<(VerifiedMessage, usize), AuthError>,
    ) -> Result<VerifiedMessage, AuthError> {
        let c = &mut self.counts;
        match r {
            Ok((v, slot)) => {
                c.accepted += 1;
                self.rx_last[slot] = Some(v.freshness);
                Ok(v)
            }
            Err(e) => {
                match e.kind() {
                    "bad_mac" => c.bad_mac += 1,
                    "replay" => c.replay += 1,
                    "stale" => c.stale += 1,
                    "malformed" => c.malformed += 1,
                    _ => c.format += 1,
                }
                Err(e)
            }
        }
    }

    /// The verified message and its freshness slot (ID offset).
    fn check(
        &self,
        frame: &WireFrame,
        map: &IdMap,
        now_ns: i64,
        command_only: bool,
    ) -> Result<(VerifiedMessage, usize), AuthError> {
        let raw = frame.raw_id();
        if frame.rtr {
            return Err(WireError::Remote { id: raw }.into());
        }
        let Some(kind) = map.kind_of(frame.id) else {
            let (id, extended) = split_id(frame.id);
            return Err(WireError::UnknownId {
                id,
                extended,
                base: map.base(),
            }
            .into());
        };
        if command_only && !matches!(kind, FrameKind::Command(_)) {
            return Err(AuthError::NotCommand { id: raw });
        }
        let name = kind.name();
        if signed_layout(kind, &[0; 4]).is_none() {
            return Err(AuthError::NotSigned {
                frame: name,
                id: raw,
            });
        }
        if !frame.fd {
            return Err(AuthError::NotFd {
                frame: name,
                id: raw,
            });
        }
        let d = frame.data();
        let layout = d
            .len()
            .checked_sub(TRAILER_LEN)
            .and_then(|at| signed_layout(kind, &d[..at]));
        let expected = layout.map_or(signed_len(8), |(_, c)| signed_len(c));
        let (Some((domain, content)), true) = (layout, d.len() == expected) else {
            return Err(AuthError::Length {
                frame: name,
                id: raw,
                got: d.len(),
                expected,
            });
        };
        let at = d.len() - TRAILER_LEN;
        let now_us = now_ns.div_euclid(1000);
        let low = u32::from_le_bytes([d[at], d[at + 1], d[at + 2], d[at + 3]]);
        let fv = unwrap_freshness(low, now_us);
        self.tag(domain, id_word(frame.id), &d[..at], fv as u64)
            .verify_truncated_left(&d[at + FRESHNESS_LEN..])
            .map_err(|_| AuthError::BadMac {
                frame: name,
                id: raw,
            })?;
        let offset_us = fv - now_us;
        if offset_us.unsigned_abs() > self.window_us {
            return Err(AuthError::Stale {
                frame: name,
                id: raw,
                offset_us,
                window_us: self.window_us,
            });
        }
        let fv = fv as u64;
        let slot = kind.offset() as usize;
        if let Some(last) = self.rx_last[slot]
            && fv <= last
        {
            return Err(AuthError::Replay {
                frame: name,
                id: raw,
                freshness: fv,
                last,
            });
        }
        // Padding between content and trailer must be zero, like the plain
        // frame's; the plain payload is the content with its own padding.
        if let Some(pos) = d[content..at].iter().position(|b| *b != 0) {
            return Err(WireError::Reserved {
                frame: name,
                byte: (content + pos) as u8,
            }
            .into());
        }
        let mut plain = [0u8; 64];
        plain[..content].copy_from_slice(&d[..content]);
        let message = Message::decode(frame.id, &plain[..fd_len(content)], map)?;
        Ok((
            VerifiedMessage {
                message,
                freshness: fv,
            },
            slot,
        ))
    }
}

/// The 64-bit value with these low 32 bits nearest to `now_us`.
pub fn unwrap_freshness(low: u32, now_us: i64) -> i64 {
    const WRAP: i64 = 1 << 32;
    let base = now_us.div_euclid(WRAP) * WRAP + i64::from(low);
    let mut best = base;
    for cand in [base - WRAP, base + WRAP] {
        if (cand - now_us).abs() < (best - now_us).abs() {
            best = cand;
        }
    }
    best
}
