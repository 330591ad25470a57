//! The report: distributions, rows, sections, goals, as printed and saved as JSON.

use super::*;

/// min / p50 / p99 / max of a sample (nearest-rank percentiles).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub n: usize,
    pub min: f64,
    pub p50: f64,
    pub p99: f64,
    pub max: f64,
    pub mean: f64,
}

impl Summary {
    /// `None` for an empty sample; non-finite values are dropped.
    pub fn of(values: &[f64]) -> Option<Summary> {
        let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        let q = |p: f64| v[((p * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
        Some(Summary {
            n: v.len(),
            min: v[0],
            p50: q(0.5),
            p99: q(0.99),
            max: v[v.len() - 1],
            mean: v.iter().sum::<f64>() / v.len() as f64,
        })
    }

    /// Quantile `p` ∈ [0, 1] of a sample (nearest rank), `None` if empty.
    pub fn quantile(values: &[f64], p: f64) -> Option<f64> {
        let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        Some(v[((p * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1])
    }

    /// Scale every statistic (unit conversion).
    pub fn scaled(self, k: f64) -> Summary {
        Summary {
            n: self.n,
            min: self.min * k,
            p50: self.p50 * k,
            p99: self.p99 * k,
            max: self.max * k,
            mean: self.mean * k,
        }
    }
}

/// One figure: a distribution (`stats`) or a single `value`, with its anchor.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Row {
    pub name: String,
    pub unit: String,
    #[serde(default)]
    pub stats: Option<Summary>,
    #[serde(default)]
    pub value: Option<f64>,
    /// What the figure is compared with (a tool, a baseline, or a goal).
    #[serde(default)]
    pub anchor: Option<String>,
    /// The anchor's figure on the compared statistic (`ratio_of`).
    #[serde(default)]
    pub anchor_value: Option<f64>,
    /// ours / anchor on `ratio_of`.
    #[serde(default)]
    pub ratio: Option<f64>,
    /// Which statistic the ratio compares: "p50", "p99" or "value".
    #[serde(default)]
    pub ratio_of: Option<String>,
    #[serde(default)]
    pub note: Option<String>,
}

impl Row {
    pub fn dist(name: impl Into<String>, unit: &str, s: Option<Summary>) -> Row {
        Row {
            name: name.into(),
            unit: unit.into(),
            stats: s,
            ..Row::default()
        }
    }
    pub fn value(name: impl Into<String>, unit: &str, v: f64) -> Row {
        Row {
            name: name.into(),
            unit: unit.into(),
            value: Some(v),
            ..Row::default()
        }
    }
    /// The statistic `which` ("p50", "p99", "max", "value").
    pub fn get(&self, which: &str) -> Option<f64> {
        match which {
            "value" => self.value,
            "p50" => self.stats.map(|s| s.p50),
            "p99" => self.stats.map(|s| s.p99),
            "max" => self.stats.map(|s| s.max),
            "min" => self.stats.map(|s| s.min),
            _ => None,
        }
    }
    /// Set the anchor and the ratio ours/anchor on `which`.
    pub fn against(
        mut self,
        anchor: impl Into<String>,
        anchor_value: Option<f64>,
        which: &str,
    ) -> Row {
        self.anchor = Some(anchor.into());
        self.anchor_value = anchor_value;
        self.ratio_of = Some(which.into());
        self.ratio = match (self.get(which), anchor_value) {
            (Some(a), Some(b)) if b != 0.0 && a.is_finite() && b.is_finite() => Some(a / b),
            _ => None,
        };
        self
    }
    pub fn note(mut self, n: impl Into<String>) -> Row {
        self.note = Some(n.into());
        self
    }
}

/// Whether a section ran.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "state", rename_all = "kebab-case")]
pub enum Status {
    Measured,
    NotMeasured { reason: String },
}

/// One numbered section of the report.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Section {
    pub id: String,
    pub title: String,
    /// Label of the [`Machine`] it ran on (`native` / `vm`).
    pub machine: String,
    pub status: Status,
    pub rows: Vec<Row>,
    pub notes: Vec<String>,
}

impl Section {
    pub fn new(id: &str, title: &str, machine: &Machine) -> Section {
        Section {
            id: id.into(),
            title: title.into(),
            machine: machine.label.clone(),
            status: Status::Measured,
            rows: vec![],
            notes: vec![],
        }
    }
    pub fn not_measured(mut self, reason: impl Into<String>) -> Section {
        self.status = Status::NotMeasured {
            reason: reason.into(),
        };
        self
    }
    pub fn row(&self, name: &str) -> Option<&Row> {
        self.rows.iter().find(|r| r.name == name)
    }
}

/// A goal of issue 6 and how far the run is from it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Goal {
    pub goal: String,
    pub measured: Option<String>,
    pub met: Option<bool>,
    /// Where it was measured (`native`, `vm`), or why not.
    pub context: String,
}

/// A whole `dsmc bench` run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Report {
    pub version: u32,
    /// UTC time the report was assembled.
    pub generated: String,
    pub quick: bool,
    /// "release" or "debug" (debug figures are not representative).
    pub build: String,
    pub machines: Vec<Machine>,
    pub sections: Vec<Section>,
    pub goals: Vec<Goal>,
}

impl Report {
    pub fn section(&self, id: &str) -> Option<&Section> {
        self.sections
            .iter()
            .find(|s| s.id == id && s.status == Status::Measured)
    }

    /// Take the sections of `other` that this report did not measure (e.g. native
    /// host figures merged into a VM run), with their machine.
    pub fn merge(&mut self, other: Report) {
        for m in other.machines {
            if !self.machines.iter().any(|x| x.label == m.label) {
                self.machines.push(m);
            }
        }
        for s in other.sections {
            let have = self.sections.iter().position(|x| x.id == s.id);
            match have {
                Some(i) if self.sections[i].status == Status::Measured => {
                    // both measured: keep ours, keep theirs beside it if from another machine
                    if self.sections[i].machine != s.machine && s.status == Status::Measured {
                        self.sections.insert(i + 1, s);
                    }
                }
                Some(i) => self.sections[i] = s,
                None => self.sections.push(s),
            }
        }
        self.sections.sort_by_key(|s| {
            SECTIONS
                .iter()
                .position(|x| *x == s.id)
                .unwrap_or(usize::MAX)
        });
        can::link_controller_anchor(self);
        self.goals = goals(self);
    }
}
