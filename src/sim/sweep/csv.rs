//! The sweep's CSV: one row per (law, grid point, seed).

use super::*;

/// CSV of all rows.
pub fn to_csv(rows: &[SweepRow], axes: &[Axis]) -> String {
    let mut out = csv_header(axes);
    for r in rows {
        out.push_str(&csv_line(r));
    }
    out
}

/// The header line of [`to_csv`].
pub(super) fn csv_header(axes: &[Axis]) -> String {
    let mut out = String::from("law");
    for a in axes {
        out.push(',');
        out.push_str(&a.name);
    }
    out.push_str(
        ",seed,stable,iae,settling,s_band,chattering,max_u,max_u_a,alpha_bar,beta_bar,lost_sc,\
         lost_ca,error\n",
    );
    out
}

/// One row of [`to_csv`]; floats in shortest round-trip form (the merge reads them back exactly).
pub(super) fn csv_line(r: &SweepRow) -> String {
    let f = |v: Option<f64>| v.map_or(String::new(), |v| v.to_string());
    let mut out = csv_field(&r.law);
    for v in &r.point {
        out.push_str(&format!(",{v}"));
    }
    out.push_str(&format!(
        ",{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
        r.seed,
        r.stable.map_or(String::new(), |b| u8::from(b).to_string()),
        f(r.iae),
        f(r.settling),
        f(r.s_band),
        f(r.chattering),
        f(r.max_u),
        f(r.max_u_a),
        f(r.alpha_bar),
        f(r.beta_bar),
        r.lost_sc,
        r.lost_ca,
        csv_field(r.error.as_deref().unwrap_or(""))
    ));
    out
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}
