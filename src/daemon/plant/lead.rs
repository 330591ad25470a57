//! The lead of sampling ahead (`dsmc plant --sample-lead`, sampling.rs):
//! off, fixed, or calibrated from what it must cover, per sample the early
//! wake's lateness plus the compute and encode time (`auto`: the 95th
//! percentile of the last [`WINDOW`] samples + [`MARGIN_NS`], within
//! [`MIN_LEAD_NS`]..=h/4). Pure: the shell feeds it measured ns.

use super::*;

/// Samples the automatic lead is calibrated on (the latest ones).
pub const WINDOW: usize = 64;
/// Added to the measured 95th percentile of wake lateness + compute time.
pub const MARGIN_NS: u64 = 100_000;
/// Smallest automatic lead.
pub const MIN_LEAD_NS: u64 = 200_000;
/// Samples before the automatic lead follows its measurements.
const WARMUP: usize = 8;

/// `--sample-lead`: off, automatic (calibrated), or a fixed lead.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum SampleLead {
    /// Wake at kh (the default).
    #[default]
    Off,
    /// Calibrated from the measured wake lateness and compute time.
    Auto,
    /// A fixed lead.
    Fixed(Duration),
}

impl std::str::FromStr for SampleLead {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "off" => Ok(SampleLead::Off),
            "auto" => Ok(SampleLead::Auto),
            _ => {
                let us: u64 = s.strip_suffix("us").unwrap_or(s).parse().map_err(|_| {
                    format!("--sample-lead {s:?}: expected off, auto or microseconds (e.g. 1500)")
                })?;
                if us == 0 || us > 1_000_000 {
                    return Err(format!(
                        "--sample-lead {us}: a lead must be 1..=1000000 us (use off for none)"
                    ));
                }
                Ok(SampleLead::Fixed(Duration::from_micros(us)))
            }
        }
    }
}

/// The lead and its calibration (pure: the shell feeds it measured ns).
#[derive(Debug, Clone)]
pub struct LeadCalibrator {
    mode: SampleLead,
    /// Largest lead: a quarter period.
    max_ns: u64,
    lead_ns: u64,
    /// Wake lateness + compute time of the latest samples, ns (a ring).
    cost: [u64; WINDOW],
    seen: usize,
}

impl LeadCalibrator {
    /// For period `h_ns`; `auto` starts at min(1 ms, h/8).
    pub fn new(mode: SampleLead, h_ns: u64) -> Self {
        let max_ns = (h_ns / 4).max(1);
        let lead_ns = match mode {
            SampleLead::Off => 0,
            SampleLead::Auto => (h_ns / 8).min(1_000_000),
            SampleLead::Fixed(d) => (d.as_nanos() as u64).min(max_ns),
        };
        LeadCalibrator {
            mode,
            max_ns,
            lead_ns,
            cost: [0; WINDOW],
            seen: 0,
        }
    }

    pub fn mode(&self) -> SampleLead {
        self.mode
    }

    /// The lead now, ns (0 = off).
    pub fn lead_ns(&self) -> u64 {
        self.lead_ns
    }

    /// One sample: it woke `late_ns` after its wake instant and took
    /// `compute_ns` to be ready to send (0 when it woke after kh and was not
    /// computed ahead). `auto` re-calibrates.
    pub fn record(&mut self, late_ns: u64, compute_ns: u64) {
        self.cost[self.seen % WINDOW] = late_ns.saturating_add(compute_ns);
        self.seen += 1;
        if self.mode != SampleLead::Auto || self.seen < WARMUP {
            return;
        }
        let p95 = self.cost_quantile(0.95).unwrap_or(0);
        self.lead_ns = (p95 + MARGIN_NS).clamp(MIN_LEAD_NS.min(self.max_ns), self.max_ns);
    }

    /// Quantile `q` of the recorded costs (the latest `WINDOW` = 64), ns.
    pub fn cost_quantile(&self, q: f64) -> Option<u64> {
        let n = self.seen.min(WINDOW);
        if n == 0 {
            return None;
        }
        let mut v = self.cost;
        let v = &mut v[..n];
        v.sort_unstable();
        let i = ((q * n as f64).ceil() as usize).clamp(1, n) - 1;
        Some(v[i])
    }
}

/// The shell's side: the calibrator, the frames encoded ahead, counters.
#[derive(Debug)]
pub(super) struct Early {
    pub(super) cal: LeadCalibrator,
    /// The state the frames in `frames` carry, and the frames.
    pub(super) prepared: Option<[f64; MAX_STATES]>,
    pub(super) frames: Vec<WireFrame>,
    /// Samples whose early wake came after kh (taken the usual way).
    pub(super) woke_late: u64,
    /// Samples re-encoded because a command changed the state in the window.
    pub(super) reencoded: u64,
}

impl Early {
    pub(super) fn new(mode: SampleLead, h_ns: i64) -> Self {
        Early {
            cal: LeadCalibrator::new(mode, h_ns.max(1) as u64),
            prepared: None,
            frames: Vec::with_capacity(MAX_STATES),
            woke_late: 0,
            reencoded: 0,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lead_parses_and_refuses_nonsense() {
        assert_eq!("off".parse::<SampleLead>(), Ok(SampleLead::Off));
        assert_eq!("auto".parse::<SampleLead>(), Ok(SampleLead::Auto));
        assert_eq!(
            "1500".parse::<SampleLead>(),
            Ok(SampleLead::Fixed(Duration::from_micros(1500)))
        );
        assert_eq!(
            "250us".parse::<SampleLead>(),
            Ok(SampleLead::Fixed(Duration::from_micros(250)))
        );
        for bad in ["", "0", "-3", "1.5ms", "fast"] {
            assert!(bad.parse::<SampleLead>().is_err(), "{bad}");
        }
    }

    #[test]
    fn auto_lead_follows_the_95th_percentile_plus_margin_within_bounds() {
        let h = 30_000_000;
        let mut c = LeadCalibrator::new(SampleLead::Auto, h);
        assert_eq!(c.lead_ns(), 1_000_000, "starts at min(1 ms, h/8)");
        // 100 samples: cost 300 us, one in ten 900 us
        for i in 0..100u64 {
            let late = if i % 10 == 0 { 800_000 } else { 200_000 };
            c.record(late, 100_000);
        }
        // the window holds the last 64 (36..=99): 6 of them at 900 us → p95 900 us
        let p95 = c.cost_quantile(0.95).unwrap();
        assert_eq!(p95, 900_000);
        assert_eq!(c.lead_ns(), 900_000 + MARGIN_NS);
        // a huge lateness is capped at h/4
        for _ in 0..64 {
            c.record(50_000_000, 0);
        }
        assert_eq!(c.lead_ns(), h / 4);
        // a fast machine gets the floor
        for _ in 0..64 {
            c.record(1_000, 1_000);
        }
        assert_eq!(c.lead_ns(), MIN_LEAD_NS);
    }

    #[test]
    fn fixed_and_off_leads_do_not_move() {
        let mut f = LeadCalibrator::new(SampleLead::Fixed(Duration::from_micros(700)), 30_000_000);
        let mut o = LeadCalibrator::new(SampleLead::Off, 30_000_000);
        for _ in 0..20 {
            f.record(5_000_000, 0);
            o.record(5_000_000, 0);
        }
        assert_eq!((f.lead_ns(), o.lead_ns()), (700_000, 0));
        // a fixed lead longer than h/4 is capped
        let big = LeadCalibrator::new(SampleLead::Fixed(Duration::from_millis(20)), 30_000_000);
        assert_eq!(big.lead_ns(), 7_500_000);
    }
}
