//! Background traffic: periodic and sporadic frames from a list or from a DBC's cycle
//! times, and frames replayed from a recorded log.
//!
//! A source belongs to a node of the bus ([`super::Bus::add_source`],
//! [`super::Bus::add_replay`]); the bus releases its frames into that node's TX queue at
//! their release instants, so background frames queue, arbitrate and fail like any other.
//! Their tags have [`TRAFFIC_TAG`] set, with the source index in bits 32..62 and the
//! instance number in the low 32 bits.
//!
//! Replay takes timed frames; reading a candump `-L` log into them is
//! `can::dump::replay_frames` (the log format has one home, in `can/`).

use std::cmp::Reverse;
use std::collections::BinaryHeap;

use rand::{Rng, RngCore};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::frame::{Frame, Id};
use crate::net::NetError;

/// Tags of background frames have this bit set.
pub const TRAFFIC_TAG: u64 = 1 << 63;

/// The source index of a background frame's tag (`None` for a caller's own frame).
pub fn traffic_source(tag: u64) -> Option<usize> {
    (tag & TRAFFIC_TAG != 0).then_some(((tag >> 32) & 0x7FFF_FFFF) as usize)
}

/// What a background frame carries.
#[derive(Clone, Debug, PartialEq, Default, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Payload {
    #[default]
    Zeros,
    /// These bytes (zero-padded or cut to the frame length).
    Fixed { bytes: Vec<u8> },
    /// Fresh random bytes for every frame (seeded), so stuffing varies as on a real bus.
    Random,
}

/// When a source releases its frames (ns).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Release {
    /// Instance k at `offset_ns + k·period_ns + U[0, jitter_ns]`, `jitter_ns < period_ns`.
    Periodic {
        period_ns: u64,
        #[serde(default)]
        offset_ns: u64,
        #[serde(default)]
        jitter_ns: u64,
    },
    /// The first at `offset_ns`, then gaps of `min_gap_ns + E`, E ~ Exp(mean `mean_extra_ns`).
    Sporadic {
        min_gap_ns: u64,
        #[serde(default)]
        mean_extra_ns: u64,
        #[serde(default)]
        offset_ns: u64,
    },
}

/// One background frame stream.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SourceSpec {
    pub id: u32,
    #[serde(default)]
    pub extended: bool,
    /// Data bytes (≤ 8 classic, ≤ 64 FD).
    pub len: u8,
    #[serde(default)]
    pub fd: bool,
    #[serde(default)]
    pub brs: bool,
    #[serde(default)]
    pub payload: Payload,
    pub release: Release,
    /// Stop after this many frames (default: never).
    #[serde(default)]
    pub count: Option<u64>,
}

impl SourceSpec {
    /// A periodic classic data frame of `len` zero bytes.
    pub fn periodic(id: Id, len: u8, period_ns: u64, offset_ns: u64) -> SourceSpec {
        SourceSpec {
            id: id.raw(),
            extended: id.is_extended(),
            len,
            fd: false,
            brs: false,
            payload: Payload::Zeros,
            release: Release::Periodic {
                period_ns,
                offset_ns,
                jitter_ns: 0,
            },
            count: None,
        }
    }

    /// Check the values; `key` names the source in errors.
    pub fn validate(&self, key: &str) -> Result<Frame, NetError> {
        let bad = |what: &str, v: String, allowed: &str| {
            NetError::invalid(&format!("{key}.{what}"), v, allowed)
        };
        let id = Id::new(self.id, self.extended)
            .map_err(|e| bad("id", format!("0x{:X}", self.id), &e.to_string()))?;
        let data = [0u8; 64];
        let len = usize::from(self.len);
        let frame = if self.fd {
            Frame::fd(id, data.get(..len).unwrap_or(&data), self.brs)
        } else {
            Frame::data(id, data.get(..len).unwrap_or(&data))
        }
        .map_err(|e| bad("len", self.len.to_string(), &e.to_string()))?;
        if self.brs && !self.fd {
            return Err(bad("brs", "true".into(), "brs only with fd = true"));
        }
        match self.release {
            Release::Periodic {
                period_ns,
                jitter_ns,
                ..
            } => {
                if period_ns == 0 {
                    return Err(bad("release.period_ns", "0".into(), "> 0"));
                }
                if jitter_ns >= period_ns {
                    return Err(bad(
                        "release.jitter_ns",
                        jitter_ns.to_string(),
                        "jitter_ns < period_ns",
                    ));
                }
            }
            Release::Sporadic {
                min_gap_ns,
                mean_extra_ns,
                ..
            } => {
                if min_gap_ns == 0 && mean_extra_ns == 0 {
                    return Err(bad(
                        "release",
                        "min_gap_ns = mean_extra_ns = 0".into(),
                        "a gap > 0",
                    ));
                }
            }
        }
        Ok(frame)
    }
}

/// A frame at a time (ns, relative to the start of the replay).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct TimedFrame {
    pub t_ns: u64,
    pub frame: Frame,
}

#[derive(Debug)]
struct Generator {
    spec: SourceSpec,
    template: Frame,
    rng: ChaCha8Rng,
}

#[derive(Debug)]
enum Kind {
    Gen(Box<Generator>),
    Replay {
        frames: Vec<TimedFrame>,
        pos: usize,
        /// Time of `frames[0]` in this pass.
        base: u64,
        /// Restart the log this long after the start of the previous pass.
        repeat_ns: Option<u64>,
    },
}

#[derive(Debug)]
struct Source {
    node: u16,
    kind: Kind,
    /// Next release time (u64::MAX: exhausted).
    next: u64,
    released: u64,
}

impl Source {
    fn frame_now(&mut self, f: &mut Frame) {
        match &mut self.kind {
            Kind::Gen(g) => {
                *f = g.template;
                match &g.spec.payload {
                    Payload::Zeros => {}
                    Payload::Fixed { bytes } => {
                        let d = f.payload_mut();
                        let n = bytes.len().min(d.len());
                        d[..n].copy_from_slice(&bytes[..n]);
                    }
                    Payload::Random => g.rng.fill_bytes(f.payload_mut()),
                }
            }
            Kind::Replay { frames, pos, .. } => *f = frames[*pos].frame,
        }
    }

    /// Move to the next release after the one at `self.next`.
    fn advance(&mut self) {
        self.released += 1;
        let released = self.released;
        self.next = match &mut self.kind {
            Kind::Gen(g) => {
                let Generator { spec, rng, .. } = &mut **g;
                if spec.count.is_some_and(|c| released >= c) {
                    u64::MAX
                } else {
                    match spec.release {
                        Release::Periodic {
                            period_ns,
                            offset_ns,
                            jitter_ns,
                        } => {
                            let j = if jitter_ns > 0 {
                                rng.random_range(0..=jitter_ns)
                            } else {
                                0
                            };
                            offset_ns
                                .saturating_add(released.saturating_mul(period_ns))
                                .saturating_add(j)
                        }
                        Release::Sporadic {
                            min_gap_ns,
                            mean_extra_ns,
                            ..
                        } => {
                            let extra = if mean_extra_ns > 0 {
                                let u: f64 = 1.0 - rng.random::<f64>();
                                (-u.ln() * mean_extra_ns as f64).round() as u64
                            } else {
                                0
                            };
                            self.next
                                .saturating_add(min_gap_ns.max(1))
                                .saturating_add(extra)
                        }
                    }
                }
            }
            Kind::Replay {
                frames,
                pos,
                base,
                repeat_ns,
            } => {
                *pos += 1;
                if *pos == frames.len()
                    && let Some(r) = repeat_ns
                {
                    *pos = 0;
                    *base = base.saturating_add(*r);
                }
                match frames.get(*pos) {
                    Some(f) => base.saturating_add(f.t_ns - frames[0].t_ns),
                    None => u64::MAX,
                }
            }
        };
    }
}

fn heap_key(next: u64, source: u32) -> u128 {
    (u128::from(next) << 32) | u128::from(source)
}

/// The background sources of a bus, ordered by next release.
#[derive(Debug, Default)]
pub(crate) struct Traffic {
    sources: Vec<Source>,
    /// (next release << 32 | source index): one integer compare per heap step.
    heap: BinaryHeap<Reverse<u128>>,
}

impl Traffic {
    /// Add a generated source sending from `node`, seeded by `rng`.
    pub fn add(&mut self, node: u16, spec: &SourceSpec, template: Frame, rng: ChaCha8Rng) {
        let first = match spec.release {
            Release::Periodic { offset_ns, .. } | Release::Sporadic { offset_ns, .. } => offset_ns,
        };
        let mut src = Source {
            node,
            kind: Kind::Gen(Box::new(Generator {
                spec: spec.clone(),
                template,
                rng,
            })),
            next: first,
            released: 0,
        };
        if let Kind::Gen(g) = &mut src.kind
            && let Release::Periodic { jitter_ns, .. } = g.spec.release
            && jitter_ns > 0
        {
            src.next = first.saturating_add(g.rng.random_range(0..=jitter_ns));
        }
        if spec.count == Some(0) {
            src.next = u64::MAX;
        }
        self.push(src);
    }

    /// Add a replay from `node`: `frames` sorted by time, shifted to start at `start_ns`.
    pub fn add_replay(
        &mut self,
        node: u16,
        frames: Vec<TimedFrame>,
        start_ns: u64,
        repeat_ns: Option<u64>,
    ) {
        let next = if frames.is_empty() {
            u64::MAX
        } else {
            start_ns
        };
        self.push(Source {
            node,
            kind: Kind::Replay {
                frames,
                pos: 0,
                base: start_ns,
                repeat_ns,
            },
            next,
            released: 0,
        });
    }

    fn push(&mut self, src: Source) {
        let i = self.sources.len() as u32;
        if src.next != u64::MAX {
            self.heap.push(Reverse(heap_key(src.next, i)));
        }
        self.sources.push(src);
    }

    pub fn len(&self) -> usize {
        self.sources.len()
    }

    #[inline]
    pub fn next_time(&self) -> Option<u64> {
        self.heap.peek().map(|r| (r.0 >> 32) as u64)
    }

    /// Release the next frame: (node, frame, tag).
    #[cfg(test)]
    pub fn pop(&mut self) -> Option<(u16, Frame, u64)> {
        let mut f = Frame::data(Id::Standard(0), &[]).expect("empty frame");
        self.pop_into(&mut f).map(|(n, tag)| (n, f, tag))
    }

    /// Release the next frame into `frame`: (node, tag).
    pub fn pop_into(&mut self, frame: &mut Frame) -> Option<(u16, u64)> {
        let mut top = self.heap.peek_mut()?;
        let i = top.0 as u32;
        let src = &mut self.sources[i as usize];
        src.frame_now(frame);
        let tag = TRAFFIC_TAG | (u64::from(i) << 32) | (src.released & 0xFFFF_FFFF);
        let node = src.node;
        src.advance();
        if src.next == u64::MAX {
            std::collections::binary_heap::PeekMut::pop(top);
        } else {
            // one sift-down instead of a pop and a push
            *top = Reverse(heap_key(src.next, i));
        }
        Some((node, tag))
    }
}

// ---------- DBC ----------

/// A message of a DBC file, as far as the bus model needs it.
#[derive(Clone, Debug, PartialEq)]
pub struct DbcMessage {
    pub id: Id,
    pub name: String,
    /// Data bytes.
    pub len: u8,
    pub sender: String,
    /// `GenMsgCycleTime` of the message, or the attribute's default; `None` or 0: not
    /// periodic.
    pub cycle_ms: Option<u32>,
}

impl DbcMessage {
    /// A periodic background source of this message (`None` if it has no cycle time):
    /// classic if it has ≤ 8 bytes, otherwise CAN FD with BRS.
    pub fn source(&self, payload: Payload, offset_ns: u64) -> Option<SourceSpec> {
        let ms = self.cycle_ms.filter(|&c| c > 0)?;
        Some(SourceSpec {
            id: self.id.raw(),
            extended: self.id.is_extended(),
            len: self.len,
            fd: self.len > 8,
            brs: self.len > 8,
            payload,
            release: Release::Periodic {
                period_ns: u64::from(ms) * 1_000_000,
                offset_ns,
                jitter_ns: 0,
            },
            count: None,
        })
    }
}

/// Read the messages of a DBC text: `BO_` lines and the `GenMsgCycleTime` attribute
/// (`BA_DEF_DEF_` and per-message `BA_`). Everything else is ignored; so is the
/// `VECTOR__INDEPENDENT_SIG_MSG` pseudo-message. `source_name` names the text in errors.
pub fn parse_dbc(text: &str, source_name: &str) -> Result<Vec<DbcMessage>, NetError> {
    let err = |line: usize, message: String| NetError::Dbc {
        source_name: source_name.to_string(),
        line,
        message,
    };
    let mut msgs: Vec<DbcMessage> = Vec::new();
    let mut cycle: Vec<(u32, u32)> = Vec::new();
    let mut default_cycle: Option<u32> = None;
    let parse_raw_id = |s: &str, line: usize| -> Result<(u32, bool), NetError> {
        let v: u32 = s
            .parse()
            .map_err(|_| err(line, format!("message ID \"{s}\" is not a decimal number")))?;
        Ok((v & 0x1FFF_FFFF, v & 0x8000_0000 != 0))
    };
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        let l = raw.trim();
        if let Some(rest) = l.strip_prefix("BO_ ") {
            // BO_ <id> <name>: <len> <sender>
            let mut it = rest.split_whitespace();
            let (Some(id_s), Some(name_s), Some(len_s)) = (it.next(), it.next(), it.next()) else {
                return Err(err(
                    line,
                    "expected `BO_ <id> <name>: <len> <sender>`".into(),
                ));
            };
            let name = name_s.trim_end_matches(':').to_string();
            if name == "VECTOR__INDEPENDENT_SIG_MSG" {
                continue;
            }
            let (raw_id, ext) = parse_raw_id(id_s, line)?;
            let id = Id::new(raw_id, ext).map_err(|e| err(line, e.to_string()))?;
            let len: u8 = len_s
                .parse()
                .ok()
                .filter(|&n: &u8| n <= 64)
                .ok_or_else(|| err(line, format!("message length \"{len_s}\" not in 0..=64")))?;
            msgs.push(DbcMessage {
                id,
                name,
                len,
                sender: it.next().unwrap_or("").to_string(),
                cycle_ms: None,
            });
        } else if let Some(rest) = l.strip_prefix("BA_DEF_DEF_ ") {
            let mut it = rest.split_whitespace();
            if it.next() == Some("\"GenMsgCycleTime\"") {
                let v = it.next().unwrap_or("").trim_end_matches(';');
                default_cycle = Some(v.parse().map_err(|_| {
                    err(
                        line,
                        format!("GenMsgCycleTime default \"{v}\" is not a number"),
                    )
                })?);
            }
        } else if let Some(rest) = l.strip_prefix("BA_ ") {
            let mut it = rest.split_whitespace();
            if it.next() == Some("\"GenMsgCycleTime\"") && it.next() == Some("BO_") {
                let (Some(id_s), Some(v)) = (it.next(), it.next()) else {
                    return Err(err(
                        line,
                        "expected `BA_ \"GenMsgCycleTime\" BO_ <id> <ms>;`".into(),
                    ));
                };
                let (raw_id, _) = parse_raw_id(id_s, line)?;
                let v = v.trim_end_matches(';');
                let ms: u32 = v
                    .parse()
                    .map_err(|_| err(line, format!("GenMsgCycleTime \"{v}\" is not a number")))?;
                cycle.push((raw_id, ms));
            }
        }
    }
    for m in &mut msgs {
        m.cycle_ms = cycle
            .iter()
            .rev()
            .find(|(id, _)| *id == m.id.raw())
            .map(|c| c.1)
            .or(default_cycle);
    }
    Ok(msgs)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn rng() -> ChaCha8Rng {
        ChaCha8Rng::seed_from_u64(3)
    }

    #[test]
    fn periodic_and_count() {
        let mut t = Traffic::default();
        let mut s = SourceSpec::periodic(Id::Standard(0x10), 2, 1000, 50);
        s.count = Some(3);
        let f = s.validate("s").unwrap();
        t.add(4, &s, f, rng());
        let mut times = vec![];
        while let Some(tm) = t.next_time() {
            let (node, frame, tag) = t.pop().unwrap();
            assert_eq!((node, frame.len()), (4, 2));
            assert_eq!(traffic_source(tag), Some(0));
            times.push(tm);
        }
        assert_eq!(times, [50, 1050, 2050]);
    }

    #[test]
    fn sporadic_gaps_have_the_configured_mean() {
        let mut t = Traffic::default();
        let s = SourceSpec {
            release: Release::Sporadic {
                min_gap_ns: 1000,
                mean_extra_ns: 4000,
                offset_ns: 0,
            },
            ..SourceSpec::periodic(Id::Standard(1), 0, 1, 0)
        };
        t.add(0, &s, s.validate("s").unwrap(), rng());
        let mut last = 0;
        let mut gaps = vec![];
        for _ in 0..20_000 {
            let tm = t.next_time().unwrap();
            t.pop();
            if tm > 0 {
                gaps.push(tm - last);
            }
            last = tm;
        }
        assert!(gaps.iter().all(|&g| g >= 1000));
        let mean = gaps.iter().sum::<u64>() as f64 / gaps.len() as f64;
        // 1000 + Exp(4000): mean 5000, sd of the mean ≈ 28
        assert!((mean - 5000.0).abs() < 150.0, "{mean}");
    }

    #[test]
    fn replay_repeats() {
        let f = Frame::data(Id::Standard(7), &[1]).unwrap();
        let frames = vec![
            TimedFrame {
                t_ns: 100,
                frame: f,
            },
            TimedFrame {
                t_ns: 350,
                frame: f,
            },
        ];
        let mut t = Traffic::default();
        t.add_replay(1, frames, 1000, Some(500));
        let times: Vec<u64> = (0..5)
            .map(|_| {
                let tm = t.next_time().unwrap();
                t.pop();
                tm
            })
            .collect();
        assert_eq!(times, [1000, 1250, 1500, 1750, 2000]);
    }

    #[test]
    fn bad_sources_are_named() {
        let mut s = SourceSpec::periodic(Id::Standard(1), 9, 10, 0);
        let e = s.validate("bus.sources[2]").unwrap_err().to_string();
        assert!(e.contains("bus.sources[2].len"), "{e}");
        s.len = 8;
        s.release = Release::Periodic {
            period_ns: 10,
            offset_ns: 0,
            jitter_ns: 10,
        };
        let e = s.validate("x").unwrap_err().to_string();
        assert!(e.contains("x.release.jitter_ns"), "{e}");
        s.id = 0x800;
        assert!(s.validate("x").unwrap_err().to_string().contains("x.id"));
    }

    #[test]
    fn dbc_errors_name_the_line() {
        let e = parse_dbc("VERSION \"\"\n\nBO_ 12x A: 8 N\n", "t.dbc").unwrap_err();
        assert_eq!(
            e.to_string(),
            "t.dbc:3: message ID \"12x\" is not a decimal number"
        );
        let e = parse_dbc("BO_ 1 A: 99 N\n", "t.dbc").unwrap_err();
        assert!(e.to_string().contains("t.dbc:1"), "{e}");
        let m = parse_dbc(
            "BO_ 2147483905 X: 8 N\nBA_DEF_DEF_ \"GenMsgCycleTime\" 0;\n\
             BA_ \"GenMsgCycleTime\" BO_ 2147483905 20;\n",
            "t.dbc",
        )
        .unwrap();
        assert_eq!(m[0].id, Id::Extended(0x101));
        assert_eq!(m[0].cycle_ms, Some(20));
    }
}
