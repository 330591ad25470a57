//! The key of the authenticated mode ([`super::auth`]): a 256-bit key
//! loaded from a file with ssh-like permission checks, zeroed on drop, never
//! printed; and the errors of loading it and of verifying frames.

use super::wire_error::WireError;
use std::path::{Path, PathBuf};

/// Key length in bytes (256-bit HMAC-SHA256 key).
pub const KEY_LEN: usize = 32;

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
    #[error("freshness window {window_us} µs out of range 1..={max_us} µs")]
    BadWindow { window_us: u64, max_us: u64 },
    #[error("authenticated {frame} 0x{id:X} must be a CAN FD frame (got classic CAN)")]
    NotFd { frame: &'static str, id: u32 },
    #[error("authenticated {frame} 0x{id:X}: data length {got}, expected {expected}")]
    Length {
        frame: &'static str,
        id: u32,
        got: usize,
        expected: usize,
    },
    #[error("frame 0x{id:X} is not a COMMAND frame")]
    NotCommand { id: u32 },
    #[error(
        "{frame} 0x{id:X}: not a kind the authenticated mode signs (COMMAND, SENSOR_FD), not accepted \
            while it is on"
    )]
    NotSigned { frame: &'static str, id: u32 },
    #[error(
        "{frame} 0x{id:X}: MAC does not verify (forged, corrupted, wrong key or wrong freshness)"
    )]
    BadMac { frame: &'static str, id: u32 },
    #[error(
        "{frame} 0x{id:X}: freshness {freshness} not newer than the last accepted {last} (replay or \
            reordered)"
    )]
    Replay {
        frame: &'static str,
        id: u32,
        freshness: u64,
        last: u64,
    },
    #[error(
        "{frame} 0x{id:X}: freshness {offset_us:+} µs from this clock, outside the window ±{window_us} µs"
    )]
    Stale {
        frame: &'static str,
        id: u32,
        offset_us: i64,
        window_us: u64,
    },
    #[error("signed payload: {0}")]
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
            Self::NotFd { .. }
            | Self::Length { .. }
            | Self::NotCommand { .. }
            | Self::NotSigned { .. } => "format",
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
    /// The key bytes, for the MAC (never printed).
    pub(super) fn bytes(&self) -> &[u8; KEY_LEN] {
        &self.0
    }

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
