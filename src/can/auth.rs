//! Optional authenticated command frames, in the spirit of AUTOSAR SecOC: a
//! truncated MAC and a freshness value appended to the COMMAND payload.
//!
//! Classic CAN COMMAND frames are full (8 bytes: header + f32 u), so the
//! authenticated form is a **CAN FD** frame on the same identifier, 20 bytes
//! (a valid FD length):
//!
//! | bytes | field |
//! |---|---|
//! | 0–7 | the classic COMMAND payload, unchanged (seq, t_us, sample_ref, u) |
//! | 8–11 | freshness, low 32 bits, little-endian |
//! | 12–19 | MAC: first 8 bytes of HMAC-SHA256(key, domain ‖ id ‖ bytes 0–7 ‖ freshness) |
//!
//! The MAC covers the full 64-bit freshness and the CAN identifier (with its
//! 29-bit flag), so a frame moved to another command ID, or a freshness the
//! receiver reconstructs wrongly, fails verification.
//!
//! **Freshness** is a time stamp, not a persisted counter: the sender uses its
//! CLOCK_REALTIME in µs, forced strictly increasing. The receiver rebuilds the
//! 64-bit value from the 32 low bits nearest to its own clock and accepts it
//! only if it lies within `window` of its clock *and* is newer than the last
//! accepted one on that identifier. This survives restarts of either side
//! without state on disk (a counter would restart at 0 and be refused, or need
//! storage), at the price of needing the clocks within `window` of each other,
//! which delay measurement already assumes (docs/protocol.md, clock domain).
//!
//! Why not a second authenticator frame on classic CAN: it doubles the command
//! traffic, the actuator must hold a command until its authenticator arrives
//! (one more frame time of delay, and two independently lost or delayed frames
//! where there was one), and 8 bytes hold only a 32–48-bit MAC beside the
//! pairing/freshness bits. CAN FD puts command, freshness and a 64-bit MAC in
//! one frame that is delivered or lost atomically. See docs/robustness.md.
//!
//! Constant-time comparison: [`hmac::Mac::verify_truncated_left`].

use super::frame::{CommandFrame, Message, WireFrame};
use super::ids::{FrameKind, IdMap, MAX_INPUTS, split_id};
use super::wire_error::WireError;
use hmac::{Hmac, Mac};
use sha2::Sha256;
use std::path::{Path, PathBuf};

type HmacSha256 = Hmac<Sha256>;

/// Key length in bytes (256-bit HMAC-SHA256 key).
pub const KEY_LEN: usize = 32;
/// Bytes of the truncated MAC on the wire (64 bits).
pub const MAC_LEN: usize = 8;
/// Bytes of freshness on the wire (low 32 bits of the µs time stamp).
pub const FRESHNESS_LEN: usize = 4;
/// Data length of an authenticated COMMAND frame (CAN FD).
pub const AUTH_LEN: usize = 8 + FRESHNESS_LEN + MAC_LEN;
/// Default acceptance window: freshness within ±1 s of the receiver's clock.
pub const DEFAULT_WINDOW_US: u64 = 1_000_000;
/// Largest window allowed (60 s); far below the 2^31 µs the 32 wire bits resolve.
pub const MAX_WINDOW_US: u64 = 60_000_000;

/// Domain separation: these MACs cannot be confused with any other use of the key.
const DOMAIN: &[u8; 16] = b"dsmc-can cmd v1\0";

/// Why a key could not be loaded or a frame was not accepted.
#[derive(Debug, thiserror::Error)]
pub enum AuthError {
    #[error("cannot read key file {}: {source}", path.display())]
    KeyIo {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("key file {} is not a regular file", path.display())]
    KeyNotFile { path: PathBuf },
    #[error(
        "key file {} has mode {mode:03o}: it must not be readable or writable by group or others; run `chmod \
            600 {}`",
        path.display(), path.display()
    )]
    KeyPermissions { path: PathBuf, mode: u32 },
    #[error("key file {} is owned by uid {owner}, not by this user (uid {euid}) or root", path.display())]
    KeyOwner {
        path: PathBuf,
        owner: u32,
        euid: u32,
    },
    #[error("key must be {expected} bytes ({} hex digits), got {got} bytes", expected * 2)]
    KeyLength { expected: usize, got: usize },
    #[error("key file {}: not {KEY_LEN} raw bytes and not {} hex digits", path.display(), KEY_LEN * 2)]
    KeyFormat { path: PathBuf },
    #[error("key is all zero bytes: generate a random key")]
    WeakKey,
    #[error("freshness window {window_us} µs out of range 1..={MAX_WINDOW_US} µs")]
    BadWindow { window_us: u64 },
    #[error("authenticated COMMAND 0x{id:X} must be a CAN FD frame (got classic CAN)")]
    NotFd { id: u32 },
    #[error("authenticated COMMAND 0x{id:X}: data length {got}, expected {AUTH_LEN}")]
    Length { id: u32, got: usize },
    #[error("frame 0x{id:X} is not a COMMAND frame")]
    NotCommand { id: u32 },
    #[error(
        "COMMAND 0x{id:X}: MAC does not verify (forged, corrupted, wrong key or wrong freshness)"
    )]
    BadMac { id: u32 },
    #[error(
        "COMMAND 0x{id:X}: freshness {freshness} not newer than the last accepted {last} (replay or \
            reordered)"
    )]
    Replay { id: u32, freshness: u64, last: u64 },
    #[error(
        "COMMAND 0x{id:X}: freshness {offset_us:+} µs from this clock, outside the window ±{window_us} µs"
    )]
    Stale {
        id: u32,
        offset_us: i64,
        window_us: u64,
    },
    #[error("COMMAND payload: {0}")]
    Wire(#[from] WireError),
}

impl AuthError {
    /// Short name of the rejection kind, for per-kind counters and logs.
    pub fn kind(&self) -> &'static str {
        match self {
            Self::KeyIo { .. }
            | Self::KeyNotFile { .. }
            | Self::KeyPermissions { .. }
            | Self::KeyOwner { .. }
            | Self::KeyLength { .. }
            | Self::KeyFormat { .. }
            | Self::WeakKey
            | Self::BadWindow { .. } => "key",
            Self::NotFd { .. } | Self::Length { .. } | Self::NotCommand { .. } => "format",
            Self::BadMac { .. } => "bad_mac",
            Self::Replay { .. } => "replay",
            Self::Stale { .. } => "stale",
            Self::Wire(_) => "malformed",
        }
    }
}

/// A 256-bit MAC key. Its bytes are zeroed on drop and never printed.
pub struct Key([u8; KEY_LEN]);

impl std::fmt::Debug for Key {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Key(<redacted>)")
    }
}

impl Drop for Key {
    fn drop(&mut self) {
        for b in self.0.iter_mut() {
            // Volatile so the wipe is not optimised away.
            // SAFETY: `b` is a unique reference to a live, aligned u8 of the key.
            unsafe { std::ptr::write_volatile(b, 0) };
        }
    }
}

impl Key {
    /// A key from exactly [`KEY_LEN`] bytes; all-zero keys are refused.
    pub fn from_bytes(bytes: &[u8]) -> Result<Key, AuthError> {
        let arr: [u8; KEY_LEN] = bytes.try_into().map_err(|_| AuthError::KeyLength {
            expected: KEY_LEN,
            got: bytes.len(),
        })?;
        if arr.iter().all(|b| *b == 0) {
            return Err(AuthError::WeakKey);
        }
        Ok(Key(arr))
    }

    /// A key from 64 hex digits (surrounding whitespace ignored).
    pub fn from_hex(text: &str) -> Result<Key, AuthError> {
        let t = text.trim();
        if t.len() != 2 * KEY_LEN {
            return Err(AuthError::KeyLength {
                expected: KEY_LEN,
                got: t.len() / 2,
            });
        }
        let mut b = [0u8; KEY_LEN];
        for (i, out) in b.iter_mut().enumerate() {
            *out = t
                .get(2 * i..2 * i + 2)
                .and_then(|s| u8::from_str_radix(s, 16).ok())
                .ok_or(AuthError::KeyFormat {
                    path: PathBuf::from("<text>"),
                })?;
        }
        let k = Key::from_bytes(&b);
        b.fill(0);
        k
    }

    /// Load a key file: a regular file, owned by this user or root, with no
    /// group/other permission bits (like ssh private keys), holding either
    /// 32 raw bytes or 64 hex digits (optionally with a trailing newline).
    /// 32 hex digits are refused as a 128-bit key, not read as raw bytes.
    pub fn load(path: impl AsRef<Path>) -> Result<Key, AuthError> {
        use std::io::Read;
        use std::os::unix::fs::{MetadataExt, OpenOptionsExt};
        let path = path.as_ref();
        let io = |source| AuthError::KeyIo {
            path: path.to_path_buf(),
            source,
        };
        // O_NONBLOCK: opening a FIFO named as the key must not hang (it is then
        // refused as not a regular file); no effect on regular files.
        let mut f = std::fs::OpenOptions::new()
            .read(true)
            .custom_flags(libc::O_NONBLOCK)
            .open(path)
            .map_err(io)?;
        // Check the opened file itself (no race with a rename between check and read).
        let meta = f.metadata().map_err(io)?;
        if !meta.is_file() {
            return Err(AuthError::KeyNotFile {
                path: path.to_path_buf(),
            });
        }
        let mode = meta.mode() & 0o7777;
        if mode & 0o077 != 0 {
            return Err(AuthError::KeyPermissions {
                path: path.to_path_buf(),
                mode,
            });
        }
        let euid = nix::unistd::geteuid().as_raw();
        if meta.uid() != euid && meta.uid() != 0 {
            return Err(AuthError::KeyOwner {
                path: path.to_path_buf(),
                owner: meta.uid(),
                euid,
            });
        }
        // Bounded read: a key file is tiny; refuse anything large without reading it all.
        let mut buf = Vec::with_capacity(128);
        f.by_ref().take(256).read_to_end(&mut buf).map_err(io)?;
        // 32 bytes that are all hex digits are a 128-bit key in hex, not a raw
        // key (a random raw key is all hex digits with probability (22/256)^32).
        let looks_hex = buf.iter().all(|c| c.is_ascii_hexdigit());
        let key = if buf.len() == KEY_LEN && !looks_hex {
            Key::from_bytes(&buf)
        } else {
            match std::str::from_utf8(&buf) {
                Ok(s) if s.trim().len() == 2 * KEY_LEN => Key::from_hex(s).map_err(|e| match e {
                    AuthError::KeyFormat { .. } => AuthError::KeyFormat {
                        path: path.to_path_buf(),
                    },
                    other => other,
                }),
                Ok(s)
                    if s.trim().bytes().all(|c| c.is_ascii_hexdigit()) && !s.trim().is_empty() =>
                {
                    Err(AuthError::KeyLength {
                        expected: KEY_LEN,
                        got: s.trim().len() / 2,
                    })
                }
                _ if buf.len() < 2 * KEY_LEN => Err(AuthError::KeyLength {
                    expected: KEY_LEN,
                    got: buf.len(),
                }),
                _ => Err(AuthError::KeyFormat {
                    path: path.to_path_buf(),
                }),
            }
        };
        buf.fill(0);
        key
    }

    /// Create a new random key file (hex, mode 0600); fails if `path` exists.
    /// Randomness from /dev/urandom.
    pub fn generate(path: impl AsRef<Path>) -> Result<Key, AuthError> {
        use std::io::{Read, Write};
        use std::os::unix::fs::OpenOptionsExt;
        let path = path.as_ref();
        let io = |source| AuthError::KeyIo {
            path: path.to_path_buf(),
            source,
        };
        let mut raw = [0u8; KEY_LEN];
        std::fs::File::open("/dev/urandom")
            .and_then(|mut r| r.read_exact(&mut raw))
            .map_err(io)?;
        let key = Key::from_bytes(&raw)?;
        raw.fill(0);
        let mut hex = String::with_capacity(2 * KEY_LEN + 1);
        for b in key.0 {
            hex.push_str(&format!("{b:02x}"));
        }
        hex.push('\n');
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .open(path)
            .map_err(io)?;
        f.write_all(hex.as_bytes())
            .and_then(|_| f.sync_all())
            .map_err(io)?;
        Ok(key)
    }
}

/// A command that passed verification.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Verified {
    pub command: CommandFrame,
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

/// Signs outgoing and verifies incoming COMMAND frames with one key.
/// Pure: the caller passes the clock (`now_ns`, CLOCK_REALTIME ns; for received
/// frames the kernel RX time stamp).
pub struct Authenticator {
    mac: HmacSha256,
    window_us: u64,
    /// Last freshness this side sent.
    tx_last: u64,
    /// Last freshness accepted per command index.
    rx_last: [Option<u64>; MAX_INPUTS],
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
            return Err(AuthError::BadWindow { window_us });
        }
        Ok(Self::build(key, window_us))
    }

    fn build(key: &Key, window_us: u64) -> Self {
        // HMAC takes keys of any length; 32 bytes is the SHA-256 block-friendly size.
        #[allow(clippy::expect_used)]
        let mac =
            <HmacSha256 as Mac>::new_from_slice(&key.0).expect("HMAC accepts keys of any length");
        Self {
            mac,
            window_us,
            tx_last: 0,
            rx_last: [None; MAX_INPUTS],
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
        self.rx_last = [None; MAX_INPUTS];
    }

    fn tag(&self, id: u32, payload: &[u8], freshness: u64) -> HmacSha256 {
        let mut m = self.mac.clone();
        m.update(DOMAIN);
        m.update(&id.to_le_bytes());
        m.update(payload);
        m.update(&freshness.to_le_bytes());
        m
    }

    /// Encode `cmd` as an authenticated FD frame with an explicit freshness
    /// (no state change; [`sign`](Self::sign) picks the freshness).
    pub fn sign_with(
        &self,
        cmd: &CommandFrame,
        map: &IdMap,
        freshness: u64,
    ) -> Result<WireFrame, AuthError> {
        let classic = cmd.encode(map)?;
        let mut d = [0u8; AUTH_LEN];
        d[..8].copy_from_slice(classic.data());
        d[8..12].copy_from_slice(&(freshness as u32).to_le_bytes());
        let tag = self
            .tag(id_word(classic.id), &d[..8], freshness)
            .finalize()
            .into_bytes();
        d[12..].copy_from_slice(&tag[..MAC_LEN]);
        Ok(WireFrame::new(classic.id, true, &d))
    }

    /// Encode and sign `cmd` with freshness max(now in µs, last + 1).
    pub fn sign(
        &mut self,
        cmd: &CommandFrame,
        map: &IdMap,
        now_ns: i64,
    ) -> Result<WireFrame, AuthError> {
        let now_us = u64::try_from(now_ns.div_euclid(1000)).unwrap_or(0);
        let fv = now_us.max(self.tx_last.saturating_add(1));
        let f = self.sign_with(cmd, map, fv)?;
        self.tx_last = fv;
        Ok(f)
    }

    /// Check a received frame: FD, 20 bytes, a COMMAND ID of `map`, MAC,
    /// freshness within the window of `now_ns` and newer than the last one
    /// accepted on that ID, then the strict COMMAND decoding. Counts by kind;
    /// state changes only when the frame is accepted.
    pub fn verify(
        &mut self,
        frame: &WireFrame,
        map: &IdMap,
        now_ns: i64,
    ) -> Result<Verified, AuthError> {
        let r = self.check(frame, map, now_ns);
        let c = &mut self.counts;
        match &r {
            Ok(v) => {
                c.accepted += 1;
                self.rx_last[usize::from(v.command.index)] = Some(v.freshness);
            }
            Err(e) => match e.kind() {
                "bad_mac" => c.bad_mac += 1,
                "replay" => c.replay += 1,
                "stale" => c.stale += 1,
                "malformed" => c.malformed += 1,
                _ => c.format += 1,
            },
        }
        r
    }

    fn check(&self, frame: &WireFrame, map: &IdMap, now_ns: i64) -> Result<Verified, AuthError> {
        let raw = frame.raw_id();
        if frame.rtr {
            return Err(WireError::Remote { id: raw }.into());
        }
        let index = match map.kind_of(frame.id) {
            Some(FrameKind::Command(j)) => j,
            Some(_) => return Err(AuthError::NotCommand { id: raw }),
            None => {
                let (id, extended) = split_id(frame.id);
                return Err(WireError::UnknownId {
                    id,
                    extended,
                    base: map.base(),
                }
                .into());
            }
        };
        if !frame.fd {
            return Err(AuthError::NotFd { id: raw });
        }
        let d = frame.data();
        if d.len() != AUTH_LEN {
            return Err(AuthError::Length {
                id: raw,
                got: d.len(),
            });
        }
        let now_us = now_ns.div_euclid(1000);
        let low = u32::from_le_bytes([d[8], d[9], d[10], d[11]]);
        let fv = unwrap_freshness(low, now_us);
        self.tag(id_word(frame.id), &d[..8], fv as u64)
            .verify_truncated_left(&d[12..AUTH_LEN])
            .map_err(|_| AuthError::BadMac { id: raw })?;
        let offset_us = fv - now_us;
        if offset_us.unsigned_abs() > self.window_us {
            return Err(AuthError::Stale {
                id: raw,
                offset_us,
                window_us: self.window_us,
            });
        }
        let fv = fv as u64;
        if let Some(last) = self.rx_last[usize::from(index)]
            && fv <= last
        {
            return Err(AuthError::Replay {
                id: raw,
                freshness: fv,
                last,
            });
        }
        match Message::decode(frame.id, &d[..8], map)? {
            Message::Command(command) => Ok(Verified {
                command,
                freshness: fv,
            }),
            _ => Err(AuthError::NotCommand { id: raw }),
        }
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
