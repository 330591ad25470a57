//! Sharded sweeps: one shard's CSV and manifest, and the merge of shard
//! directories into the single run's rows (byte for byte).

use std::path::PathBuf;

use super::csv::{csv_header, csv_line};
use super::*;

/// One shard K of N (1-based): the jobs j with j mod N = K − 1.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub k: usize,
    pub n: usize,
}

impl Shard {
    /// Parse `K/N` with 1 ≤ K ≤ N.
    pub fn parse(s: &str) -> anyhow::Result<Shard> {
        let bad = || anyhow::anyhow!("--shard {s:?}: expected K/N with 1 <= K <= N (e.g. 3/8)");
        let (k, n) = s.split_once('/').ok_or_else(bad)?;
        let k: usize = k.trim().parse().map_err(|_| bad())?;
        let n: usize = n.trim().parse().map_err(|_| bad())?;
        if k == 0 || k > n {
            return Err(bad());
        }
        Ok(Shard { k, n })
    }

    pub fn owns(&self, job: usize) -> bool {
        job % self.n == self.k - 1
    }

    /// File stem of this shard's output: `shard-K-of-N`.
    pub fn stem(&self) -> String {
        format!("shard-{}-of-{}", self.k, self.n)
    }
}

/// Version tag of the shard files.
pub const SHARD_FORMAT: &str = "dsmc-sweep-shard/1";

/// What a shard writes beside its rows (`shard-K-of-N.json`): enough for the
/// merge to check the shards belong together and to draw the heatmaps.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ShardManifest {
    pub format: String,
    pub fingerprint: String,
    pub shard: usize,
    pub of: usize,
    /// Jobs of the whole sweep.
    pub jobs: usize,
    pub config: String,
    /// The `--grid` arguments as given (re-parsed by the merge).
    pub grid: Vec<String>,
    pub laws: Vec<String>,
    pub seeds: u64,
    pub loss_design: String,
}

/// The rows of a shard as CSV: a `job` column, then the columns of [`to_csv`].
pub fn shard_csv(rows: &[(usize, SweepRow)], axes: &[Axis]) -> String {
    let mut out = format!("job,{}", csv_header(axes));
    for (j, r) in rows {
        out.push_str(&format!("{j},{}", csv_line(r)));
    }
    out
}

/// A merged sweep: the manifest of its first shard, the axes and the rows in job order.
#[derive(Debug, Clone)]
pub struct Merged {
    pub manifest: ShardManifest,
    pub axes: Vec<Axis>,
    pub rows: Vec<SweepRow>,
    pub shards: usize,
}

/// Read every `shard-K-of-N.{json,csv}` pair in `dirs` and merge them. Errors if
/// they come from different sweeps, a shard is missing or repeated, or a job is
/// missing or repeated.
pub fn merge_shards(dirs: &[PathBuf]) -> anyhow::Result<Merged> {
    let mut found: Vec<(ShardManifest, PathBuf)> = Vec::new();
    for d in dirs {
        let rd = std::fs::read_dir(d).map_err(|e| anyhow::anyhow!("{}: {e}", d.display()))?;
        let mut names: Vec<PathBuf> = rd
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.extension().is_some_and(|x| x == "json")
                    && p.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.starts_with("shard-"))
            })
            .collect();
        names.sort();
        for p in names {
            let text =
                std::fs::read_to_string(&p).map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
            let m: ShardManifest = serde_json::from_str(&text)
                .map_err(|e| anyhow::anyhow!("{}: not a shard manifest: {e}", p.display()))?;
            found.push((m, p));
        }
    }
    let Some((first, first_path)) = found.first().cloned() else {
        anyhow::bail!(
            "no shard-K-of-N.json in {}",
            dirs.iter()
                .map(|d| d.display().to_string())
                .collect::<Vec<_>>()
                .join(", ")
        );
    };
    if first.format != SHARD_FORMAT {
        anyhow::bail!(
            "{}: format {:?}, this dsmc reads {SHARD_FORMAT:?}",
            first_path.display(),
            first.format
        );
    }
    let mut seen = vec![None::<PathBuf>; first.of];
    for (m, p) in &found {
        if m.fingerprint != first.fingerprint || m.of != first.of || m.jobs != first.jobs {
            anyhow::bail!(
                "{} is from another sweep than {} (config, --set, --grid, --laws, --seeds, \
                 --loss-design or the shard count differ)",
                p.display(),
                first_path.display()
            );
        }
        if m.shard == 0 || m.shard > m.of {
            anyhow::bail!("{}: shard {} of {}", p.display(), m.shard, m.of);
        }
        if let Some(prev) = &seen[m.shard - 1] {
            anyhow::bail!(
                "shard {} of {} twice: {} and {}",
                m.shard,
                m.of,
                prev.display(),
                p.display()
            );
        }
        seen[m.shard - 1] = Some(p.clone());
    }
    if let Some(k) = seen.iter().position(Option::is_none) {
        anyhow::bail!(
            "shard {} of {} is missing (found {} of {})",
            k + 1,
            first.of,
            found.len(),
            first.of
        );
    }
    let axes: Vec<Axis> = first
        .grid
        .iter()
        .map(|g| parse_axis(g))
        .collect::<anyhow::Result<_>>()?;
    let mut rows: Vec<Option<SweepRow>> = vec![None; first.jobs];
    for (m, p) in &found {
        let csv = p.with_extension("csv");
        let text =
            std::fs::read_to_string(&csv).map_err(|e| anyhow::anyhow!("{}: {e}", csv.display()))?;
        for (line, rec) in parse_csv(&text)
            .map_err(|e| anyhow::anyhow!("{}: {e}", csv.display()))?
            .into_iter()
            .enumerate()
            .skip(1)
        {
            let (j, row) = parse_row(&rec, axes.len())
                .map_err(|e| anyhow::anyhow!("{} record {}: {e}", csv.display(), line + 1))?;
            let shard = Shard {
                k: m.shard,
                n: m.of,
            };
            if j >= rows.len() || !shard.owns(j) {
                anyhow::bail!(
                    "{}: job {j} does not belong to shard {} of {}",
                    csv.display(),
                    m.shard,
                    m.of
                );
            }
            if rows[j].is_some() {
                anyhow::bail!("{}: job {j} twice", csv.display());
            }
            rows[j] = Some(row);
        }
    }
    if let Some(j) = rows.iter().position(Option::is_none) {
        anyhow::bail!("job {j} is missing from its shard (was that shard's run interrupted?)");
    }
    Ok(Merged {
        manifest: first,
        axes,
        rows: rows.into_iter().flatten().collect(),
        shards: found.len(),
    })
}

/// Split CSV text into records (RFC 4180: quoted fields may hold `,`, `""` and newlines).
fn parse_csv(text: &str) -> anyhow::Result<Vec<Vec<String>>> {
    let mut recs = Vec::new();
    let mut rec = Vec::new();
    let mut field = String::new();
    let mut quoted = false;
    let mut chars = text.chars().peekable();
    while let Some(c) = chars.next() {
        match (quoted, c) {
            (true, '"') if chars.peek() == Some(&'"') => {
                chars.next();
                field.push('"');
            }
            (true, '"') => quoted = false,
            (true, c) => field.push(c),
            (false, '"') if field.is_empty() => quoted = true,
            (false, ',') => rec.push(std::mem::take(&mut field)),
            (false, '\n') => {
                rec.push(std::mem::take(&mut field));
                recs.push(std::mem::take(&mut rec));
            }
            (false, c) => field.push(c),
        }
    }
    if quoted {
        anyhow::bail!("unterminated quoted field");
    }
    if !field.is_empty() || !rec.is_empty() {
        rec.push(field);
        recs.push(rec);
    }
    Ok(recs)
}

/// One shard record back into (job, row); the inverse of [`shard_csv`]'s lines.
fn parse_row(f: &[String], n_axes: usize) -> anyhow::Result<(usize, SweepRow)> {
    let want = 2 + n_axes + 13;
    if f.len() != want {
        anyhow::bail!("{} fields, expected {want}", f.len());
    }
    let num = |i: usize| -> anyhow::Result<f64> {
        f[i].parse()
            .map_err(|_| anyhow::anyhow!("field {} = {:?} is not a number", i + 1, f[i]))
    };
    let opt = |i: usize| -> anyhow::Result<Option<f64>> {
        if f[i].is_empty() {
            Ok(None)
        } else {
            num(i).map(Some)
        }
    };
    let int = |i: usize| -> anyhow::Result<u64> {
        f[i].parse()
            .map_err(|_| anyhow::anyhow!("field {} = {:?} is not an integer", i + 1, f[i]))
    };
    let b = 2 + n_axes;
    let stable = match f[b + 1].as_str() {
        "" => None,
        "0" => Some(false),
        "1" => Some(true),
        v => anyhow::bail!("stable = {v:?}"),
    };
    Ok((
        int(0)? as usize,
        SweepRow {
            law: f[1].clone(),
            point: (0..n_axes)
                .map(|i| num(2 + i))
                .collect::<anyhow::Result<_>>()?,
            seed: int(b)?,
            stable,
            iae: opt(b + 2)?,
            settling: opt(b + 3)?,
            s_band: opt(b + 4)?,
            chattering: opt(b + 5)?,
            max_u: opt(b + 6)?,
            max_u_a: opt(b + 7)?,
            alpha_bar: opt(b + 8)?,
            beta_bar: opt(b + 9)?,
            lost_sc: num(b + 10)?,
            lost_ca: num(b + 11)?,
            error: Some(f[b + 12].clone()).filter(|e| !e.is_empty()),
        },
    ))
}
