//! Multirate output feedback through a CiA 402 drive (thesis ch.5: estimator
//! (5.6), law (5.16)). A physical drive reports a position, not the state:
//! with `law.kind = "multirate"` the master sends SYNC every ζ = h/Λ, the
//! drive answers every SYNC with its TPDOs (0x6064 position actual = the
//! output y), and the master keeps the Λ positions of each control period in
//! the same [`OutputStacks`] the controller daemon uses. Every Λ-th SYNC
//! (the first included) starts control period k: its TPDOs complete the
//! master's set as in state feedback, and the law steps on the stack of
//! period k − 1, oldest first, as error values y_j − y_ref (y_ref = C ·
//! `loop.reference`), exactly as `dsmc sim` steps it; the RPDO goes out
//! once per h. The other SYNCs only add their position to the stack.
//!
//! Loss policy (as the controller daemon's): a period whose previous stack
//! misses any output (a TPDO lost, late, or a position rejected) steps with
//! `lost = true`: the law predicts x̂(k) = F x̂(k−1) + G u(k−1) (its model
//! step), counted in [`OutputStats::periods_lost`] and
//! [`OutputStats::outputs_missing`]; a stack is never mixed across periods
//! nor used stale. The first step after start, an enable or a fail-safe uses
//! the trigger's y(kh) Λ times unless the previous stack is complete, as the
//! simulator does at k = 0.
//!
//! Period phase: the master's SYNC thread is an absolute-time timer and
//! passes its tick index n (skipped ticks included) with each SYNC, so the
//! SYNC is sub-period j = n mod Λ of period k = n div Λ, on the k h grid
//! even after the timer skipped SYNCs (a thread woken more than ζ late). A
//! skipped sub-period SYNC leaves a hole in its stack (the next period steps
//! lost); a skipped period start makes that period incomplete (counted in
//! [`OutputStats::periods_skipped`] and by the master as an incomplete
//! period, like a lost TPDO set). Without tick indices ([`OutputFeed::on_sync`])
//! the feed counts SYNCs.
//!
//! Attribution: a TPDO counts for the last SYNC seen before it (TPDOs carry
//! no SYNC counter). A second position after the same SYNC means the drive
//! answered late and the first one may be the previous SYNC's: both are
//! distrusted (the period holding them steps lost), never put at the wrong
//! instant. A drive late on every SYNC cannot be told apart from a punctual
//! one: keep τ_sc well below ζ.
//!
//! Plausibility: a position is an integer, never NaN, but a forged or wild
//! one (beyond ±`loop.x_max` of the position state, default 1e6 rad) is a
//! counted rejection ([`OutputStats::outputs_rejected`], the last one kept
//! for the shell's log), never fed to the estimator.

use super::config::{CanopenFile, ConfigError, StateSource};
use crate::closedloop::multirate::{MAX_LAMBDA_BUS, OutputStacks};
use crate::control::law::LawSpec;
use crate::control::model::StateSpace;

/// The shortest SYNC period ζ the master sends (s): the cycle time most
/// drives accept at the least.
pub const MIN_SYNC_PERIOD: f64 = 0.001;

/// The range of a state component when `loop.x_max` is not given (the loop
/// config's `limits.x_max` default).
const DEFAULT_X_MAX: f64 = 1e6;

fn err(key: impl Into<String>, msg: impl Into<String>) -> ConfigError {
    ConfigError {
        file: String::new(),
        key: key.into(),
        msg: msg.into(),
    }
}

impl CanopenFile {
    /// Λ when `[loop.law]` is the multirate law (None: state feedback or no `[loop]`).
    pub fn multirate_lambda(&self) -> Option<usize> {
        match self.loop_section().ok()?.law {
            LawSpec::Multirate { lambda, .. } => Some(lambda),
            _ => None,
        }
    }
}

/// Why this CANopen file cannot run the multirate law (Ok for any other
/// law): Λ ≤ [`MAX_LAMBDA_BUS`], ζ = h/Λ ≥ [`MIN_SYNC_PERIOD`], the plant's
/// output y = C x is the position state (what 0x6064 reports), every TPDO
/// on every SYNC (transmission 1), every RPDO applied on arrival (255: a
/// synchronous one would wait for the next sub-period SYNC).
pub fn check_config(cfg: &CanopenFile, plant: &StateSpace) -> Result<(), ConfigError> {
    let Some(lambda) = cfg.multirate_lambda() else {
        return Ok(());
    };
    let l = cfg.loop_section()?;
    if lambda > MAX_LAMBDA_BUS {
        return Err(err(
            "loop.law.lambda",
            format!(
                "{lambda}: the CANopen master takes at most {MAX_LAMBDA_BUS} outputs per period"
            ),
        ));
    }
    if l.h / (lambda as f64) < MIN_SYNC_PERIOD {
        return Err(err(
            "loop.h",
            format!(
                "{} s with lambda = {lambda} gives a SYNC every {:.6} s: the multirate master needs \
                 h / lambda >= {MIN_SYNC_PERIOD} s",
                l.h,
                l.h / lambda as f64
            ),
        ));
    }
    let state = &cfg.canopen.scaling.state;
    let Some(p) = state.iter().position(|s| *s == StateSource::Position) else {
        return Err(err(
            "canopen.scaling.state",
            "law.kind = \"multirate\" needs a position state: the drive reports the output y as 0x6064",
        ));
    };
    let c: Vec<f64> = plant.c.iter().copied().collect();
    let is_position = c
        .iter()
        .enumerate()
        .all(|(i, v)| (*v - f64::from(u8::from(i == p))).abs() <= 1e-12);
    if !is_position {
        return Err(err(
            "loop.plant",
            format!(
                "law.kind = \"multirate\" on a drive: the output y = C x must be the position the drive \
                 reports (C = e_{p}, state[{p}] = position), but C = {c:?}"
            ),
        ));
    }
    for (i, t) in cfg.tpdos()?.iter().enumerate() {
        if t.transmission != 1 {
            return Err(err(
                format!("canopen.tpdo[{i}].transmission"),
                format!(
                    "{}: law.kind = \"multirate\" takes y from every SYNC's TPDOs: use 1 (every SYNC)",
                    t.transmission
                ),
            ));
        }
    }
    for (i, r) in cfg.rpdos()?.iter().enumerate() {
        if r.transmission != 255 {
            return Err(err(
                format!("canopen.rpdo[{i}].transmission"),
                format!(
                    "{}: law.kind = \"multirate\" sends SYNC every h / lambda; a synchronous RPDO would \
                     act at the next of them: use 255 (apply on arrival)",
                    r.transmission
                ),
            ));
        }
    }
    Ok(())
}

/// What the multirate master counted.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct OutputStats {
    /// SYNCs seen (every ζ, the period starts included).
    pub syncs: u64,
    /// SYNC ticks the master's timer skipped (the tick index jumped).
    pub syncs_skipped: u64,
    /// Of those, period starts (j = 0): periods with no start SYNC.
    pub periods_skipped: u64,
    /// Positions stored in a stack (at most one per SYNC).
    pub outputs: u64,
    /// Positions beyond ±x_max: counted, not stored.
    pub outputs_rejected: u64,
    /// A second position after the same SYNC (a late TPDO, or two TPDOs
    /// mapping 0x6064): ignored, and the period's stack distrusted.
    pub outputs_duplicate: u64,
    /// Outputs missing from the stacks of the periods stepped with lost = true.
    pub outputs_missing: u64,
    /// Periods the law stepped with lost = true (an incomplete stack).
    pub periods_lost: u64,
}

/// A position that failed the range check (for the shell's log).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RejectedOutput {
    /// Control period and sub-period SYNC j it came with.
    pub k: u64,
    pub j: usize,
    /// 0x6064 as received (counts) and in rad.
    pub counts: i64,
    pub y: f64,
    /// The bound it exceeded (rad).
    pub bound: f64,
}

/// The multirate part of the master: which SYNC of the period this is, the
/// stacks of positions, the law's observation.
#[derive(Debug, Clone)]
pub struct OutputFeed {
    stacks: OutputStacks,
    lambda: usize,
    h: f64,
    counts_per_rad: f64,
    y_ref: f64,
    y_max: f64,
    /// Tick index n of the current SYNC (None: none yet).
    tick: Option<u64>,
    /// The current SYNC's position was taken (stored or rejected).
    taken: bool,
    /// Last period the law stepped on outputs (None: (re)start).
    last_step: Option<u64>,
    obs: [f64; MAX_LAMBDA_BUS],
    /// Per period (slot k mod 2, as the stacks): (k, whether a duplicate
    /// made its stack untrustworthy).
    distrusted: [Option<u64>; 2],
    rejected: Option<RejectedOutput>,
    pub stats: OutputStats,
}

impl OutputFeed {
    /// For a validated config (None: not the multirate law).
    pub fn for_config(cfg: &CanopenFile) -> Result<Option<OutputFeed>, ConfigError> {
        let Some(lambda) = cfg.multirate_lambda() else {
            return Ok(None);
        };
        let l = cfg.loop_section()?;
        let plant = l
            .plant
            .build()
            .map_err(|e| err("loop.plant", e.to_string()))?;
        check_config(cfg, &plant)?;
        let state = &cfg.canopen.scaling.state;
        let p = state
            .iter()
            .position(|s| *s == StateSource::Position)
            .unwrap_or(0);
        let y_ref = l.reference.as_ref().map_or(0.0, |r| {
            plant.c.iter().zip(r).map(|(c, r)| c * r).sum::<f64>()
        });
        let y_max = l
            .x_max
            .as_ref()
            .and_then(|x| x.get(p).copied())
            .unwrap_or(DEFAULT_X_MAX);
        Ok(Some(OutputFeed {
            stacks: OutputStacks::new(lambda, l.h),
            lambda,
            h: l.h,
            counts_per_rad: cfg.canopen.scaling.position_counts_per_rad,
            y_ref,
            y_max,
            tick: None,
            taken: false,
            last_step: None,
            obs: [0.0; MAX_LAMBDA_BUS],
            distrusted: [None; 2],
            rejected: None,
            stats: OutputStats::default(),
        }))
    }

    pub fn lambda(&self) -> usize {
        self.lambda
    }

    /// The SYNC period ζ = h/Λ (s).
    pub fn sync_period(&self) -> f64 {
        self.h / self.lambda as f64
    }

    /// (period k, sub-period j) of the current SYNC.
    fn slot(&self) -> (u64, usize) {
        let n = self.tick.unwrap_or(0);
        let l = self.lambda as u64;
        (n / l, (n % l) as usize)
    }

    /// Period k of the current SYNC (0 before the first).
    pub fn period(&self) -> u64 {
        self.slot().0
    }

    /// Our own SYNC came back, counted (the one after the previous): true
    /// when it starts a control period (every Λ-th, the first included),
    /// false for a sub-period SYNC.
    pub fn on_sync(&mut self) -> bool {
        let n = self.tick.map_or(0, |t| t + 1);
        self.on_sync_at(n)
    }

    /// Our own SYNC came back, sent on the timer's tick `n` (its period
    /// number, skipped ticks included): sub-period j = n mod Λ of period
    /// k = n div Λ. True when it starts a period. The ticks it jumps over
    /// are counted skipped; a tick not after the current one (never from
    /// the timer) is taken as the next.
    pub fn on_sync_at(&mut self, n: u64) -> bool {
        let l = self.lambda as u64;
        let n = match self.tick {
            Some(c) if n <= c => c + 1,
            _ => n,
        };
        if let Some(c) = self.tick {
            // ticks c+1 .. n−1 were skipped; the starts among them
            self.stats.syncs_skipped += n - c - 1;
            self.stats.periods_skipped += (n - 1) / l - c / l;
        }
        self.tick = Some(n);
        self.stats.syncs += 1;
        self.taken = false;
        n % l == 0
    }

    /// A TPDO received after the current SYNC, with its 0x6064 position
    /// actual (counts) if it maps it: the position goes into the stack of
    /// the SYNC's period at the SYNC's place j. True when the SYNC starts a
    /// period (the master's TPDO set and step go on), false for a
    /// sub-period SYNC (nothing else to do).
    pub fn on_tpdo(&mut self, position: Option<i64>) -> bool {
        if self.tick.is_none() {
            // before our first SYNC: not part of any period
            return false;
        }
        let (k, j) = self.slot();
        if let Some(counts) = position {
            if self.taken {
                self.stats.outputs_duplicate += 1;
                // the first one may have been the previous SYNC's, late: distrust
                // this period (and the previous one, when j = 0)
                self.distrusted[(k % 2) as usize] = Some(k);
                if j == 0
                    && let Some(p) = k.checked_sub(1)
                {
                    self.distrusted[(p % 2) as usize] = Some(p);
                }
            } else {
                self.taken = true;
                let y = counts as f64 / self.counts_per_rad;
                if y.is_finite() && y.abs() <= self.y_max {
                    self.stacks.push(k, j, y);
                    self.stats.outputs += 1;
                } else {
                    self.stats.outputs_rejected += 1;
                    self.rejected = Some(RejectedOutput {
                        k,
                        j,
                        counts,
                        y,
                        bound: self.y_max,
                    });
                }
            }
        }
        j == 0
    }

    /// The law's observation for its step of period `k` (thesis 5.6): the Λ
    /// errors y_j − y_ref of period k − 1, oldest first, and whether the
    /// stack is lost for the law (the loss policy above).
    pub fn observation(&mut self, k: u64) -> (&[f64], bool) {
        let n = self.lambda;
        let restart = self.last_step.is_none_or(|l| l + 1 != k);
        self.last_step = Some(k);
        let prev = k
            .checked_sub(1)
            .filter(|p| self.distrusted[(p % 2) as usize] != Some(*p))
            .and_then(|p| self.stacks.get(p))
            .copied();
        if let Some(s) = prev.filter(|s| s.count() as usize == n) {
            for (o, y) in self.obs[..n].iter_mut().zip(&s.y[..n]) {
                *o = y - self.y_ref;
            }
            return (&self.obs[..n], false);
        }
        let trigger = self
            .stacks
            .get(k)
            .filter(|s| s.have & 1 != 0 && self.distrusted[(k % 2) as usize] != Some(k))
            .map(|s| s.y[0]);
        if restart && let Some(y0) = trigger {
            self.obs[..n].fill(y0 - self.y_ref);
            return (&self.obs[..n], false);
        }
        // (a distrusted stack counts as missing whole)
        let have = prev.map_or(0, |s| s.count() as usize);
        self.stats.outputs_missing += (n - have.min(n)) as u64;
        self.stats.periods_lost += 1;
        self.obs[..n].fill(0.0);
        (&self.obs[..n], true)
    }

    /// The law was reset (enable, fail-safe, law error): its next step is a start.
    pub fn restart(&mut self) {
        self.last_step = None;
    }

    /// The last rejected position since the previous call (for the log).
    pub fn take_rejected(&mut self) -> Option<RejectedOutput> {
        self.rejected.take()
    }
}
