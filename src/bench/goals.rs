//! The goal table: each goal of the project judged from the sections that measured it.

use super::render::fmt_num;
use super::*;

fn goal_row(
    sections: &Report,
    goal: &str,
    f: impl Fn(&Report) -> Option<(String, bool, String)>,
    missing: &str,
) -> Goal {
    match f(sections) {
        Some((m, met, ctx)) => Goal {
            goal: goal.into(),
            measured: Some(m),
            met: Some(met),
            context: ctx,
        },
        None => Goal {
            goal: goal.into(),
            measured: None,
            met: None,
            context: missing.into(),
        },
    }
}

/// The issue's goals, evaluated on the report's figures.
pub fn goals(r: &Report) -> Vec<Goal> {
    let mut g = Vec::new();
    g.push(goal_row(
        r,
        "law step < 1 µs (slowest law, p50 of batch means)",
        |r| {
            let s = r.section("law")?;
            let worst = s
                .rows
                .iter()
                .filter(|x| x.unit == "ns/step")
                .filter_map(|x| x.get("p50").map(|v| (v, x.name.clone())))
                .max_by(|a, b| a.0.total_cmp(&b.0))?;
            Some((
                format!("{} ns ({})", fmt_num(worst.0), worst.1),
                worst.0 < 1000.0,
                s.machine.clone(),
            ))
        },
        "law section not run",
    ));
    g.push(goal_row(
        r,
        "simulator ≥ 10⁶ periods/s on one core",
        |r| {
            let s = r.section("sim")?;
            let row = s.rows.iter().find(|x| x.unit == "periods/s")?;
            let v = row.get("p50")?;
            Some((
                format!("{} periods/s ({})", fmt_num(v), row.name),
                v >= 1e6,
                s.machine.clone(),
            ))
        },
        "sim section not run",
    ));
    g.push(goal_row(
        r,
        "CAN bus model ≥ 10⁷ simulated frames/s on one core (slowest exact-length row, CPU time)",
        |r| {
            let s = r.section("busmodel")?;
            let worst = s
                .rows
                .iter()
                .filter(|x| x.unit == "frames/CPU-s" && !x.name.contains("worst-case lengths"))
                .filter_map(|x| x.get("p50").map(|v| (v, x.name.clone())))
                .min_by(|a, b| a.0.total_cmp(&b.0))?;
            Some((
                format!("{} frames/s ({})", fmt_num(worst.0), worst.1),
                worst.0 >= busmodel::GOAL_FRAMES_PER_S,
                s.machine.clone(),
            ))
        },
        "busmodel section not run",
    ));
    g.push(goal_row(
        r,
        "controller latency p99 within 3× of cangw's forwarding p99",
        |r| {
            let c = r.section("controller")?;
            let gw = r.section("gateway")?;
            let cangw = gw
                .rows
                .iter()
                .find(|x| x.name.starts_with("cangw"))?
                .get("p99")?;
            let worst = c
                .rows
                .iter()
                .filter(|x| x.unit == "µs")
                .filter_map(|x| x.get("p99").map(|v| (v, x.name.clone())))
                .max_by(|a, b| a.0.total_cmp(&b.0))?;
            let ratio = worst.0 / cangw;
            Some((
                format!(
                    "{} µs vs cangw {} µs: {:.2}× ({})",
                    fmt_num(worst.0),
                    fmt_num(cangw),
                    ratio,
                    worst.1
                ),
                ratio <= 3.0,
                c.machine.clone(),
            ))
        },
        "needs the controller and gateway sections (SocketCAN)",
    ));
    g.push(goal_row(
        r,
        "gateway delay error p99 no worse than netem's",
        |r| {
            let s = r.section("delay")?;
            let rows: Vec<&Row> = s
                .rows
                .iter()
                .filter(|x| x.ratio.is_some() && x.name.starts_with("dsmc"))
                .collect();
            if rows.is_empty() {
                return None;
            }
            let worst = rows
                .iter()
                .max_by(|a, b| a.ratio.unwrap_or(0.0).total_cmp(&b.ratio.unwrap_or(0.0)))?;
            let ratio = worst.ratio?;
            Some((
                format!(
                    "worst ours/netem p99 error ratio {:.2} ({})",
                    ratio, worst.name
                ),
                ratio <= 1.0,
                s.machine.clone(),
            ))
        },
        "needs the delay section (SocketCAN, vcan echo=1) and `dsmc gateway`",
    ));
    issue13_goals(r, &mut g);
    for label in ["native", "vm"] {
        g.push(goal_row(
            r,
            &format!("timer wake-up p99 ≤ 100 µs at h = 1 ms ({label}; judged with --rt)"),
            |r| {
                let s = r.sections.iter().find(|s| {
                    s.id == "timer" && s.machine == label && s.status == Status::Measured
                })?;
                let rt = s
                    .rows
                    .iter()
                    .find(|x| x.name == "PeriodicTimer h = 1 ms, --rt")
                    .and_then(|x| x.get("p99"));
                let plain = s
                    .rows
                    .iter()
                    .find(|x| x.name == "PeriodicTimer h = 1 ms, no --rt")
                    .and_then(|x| x.get("p99"));
                let best = rt.or(plain)?;
                let ctx = if label == "vm" {
                    "vm (qemu TCG software emulation: expected worse)".to_string()
                } else {
                    "native".to_string()
                };
                let m = format!(
                    "{} µs with --rt, {} µs without",
                    rt.map(fmt_num).unwrap_or("–".into()),
                    plain.map(fmt_num).unwrap_or("–".into())
                );
                Some((m, best <= 100.0, ctx))
            },
            if label == "native" {
                "timer not run natively"
            } else {
                "timer not run in the VM"
            },
        ));
    }
    g
}

/// Issue 13's goals: delay error per release mechanism against netem,
/// zero-delay forwarding against cangw, lossless throughput.
fn issue13_goals(r: &Report, g: &mut Vec<Goal>) {
    for m in ["timer", "txtime"] {
        g.push(goal_row(
            r,
            &format!(
                "gateway delay error, --release {m}: p50 ≤ ½ netem's and p99 ≤ netem's at 1, 6.4, 12.8 ms \
                 and uniform, 0 frames lost by the release mechanism"
            ),
            |r| {
                let s = r.section("delay")?;
                let prefix = format!("dsmc gateway {m}: ");
                let mut worst = (0.0f64, 0.0f64);
                let mut cases = 0;
                for row in s
                    .rows
                    .iter()
                    .filter(|x| x.name.starts_with(&prefix) && x.unit == "µs")
                {
                    let case = &row.name[prefix.len()..];
                    let netem = s
                        .rows
                        .iter()
                        .find(|x| x.name.starts_with("netem") && x.name.ends_with(&format!(": {case}")))?;
                    let p50 = row.get("p50")? / netem.get("p50")?;
                    let p99 = row.get("p99")? / netem.get("p99")?;
                    worst = (worst.0.max(p50), worst.1.max(p99));
                    cases += 1;
                }
                let lost = s
                    .rows
                    .iter()
                    .find(|x| x.name == format!("dsmc gateway {m}: frames lost by the release mechanism"))?
                    .value?;
                (cases == 4).then(|| {
                    (
                        format!(
                            "worst ours/netem: p50 {:.2}×, p99 {:.2}×; {lost} frames lost",
                            worst.0, worst.1
                        ),
                        worst.0 <= 0.5 && worst.1 <= 1.0 && lost == 0.0,
                        s.machine.clone(),
                    )
                })
            },
            "needs the delay section (SocketCAN, vcan echo=1, vcan2) and `dsmc gateway`",
        ));
    }
    for (row_name, anchor) in [
        ("dsmc gateway, zero delay", "cangw"),
        ("dsmc gateway txtime, zero delay", "two cangw hops"),
    ] {
        g.push(goal_row(
            r,
            &format!("zero-delay forwarding p99 ≤ 3× {anchor}'s ({row_name})"),
            |r| {
                let s = r.section("gateway")?;
                let row = s.rows.iter().find(|x| x.name.starts_with(row_name))?;
                let ratio = row.ratio?;
                Some((
                    format!("{} µs: {ratio:.2}× {anchor}", fmt_num(row.get("p99")?)),
                    ratio <= 3.0,
                    s.machine.clone(),
                ))
            },
            "needs the gateway section (SocketCAN)",
        ));
    }
    g.push(goal_row(
        r,
        "lossless throughput ≥ 7,400 frames/s and ≥ 0.9× cangw (every dsmc gateway row)",
        |r| {
            let s = r.section("throughput")?;
            let rows: Vec<&Row> = s
                .rows
                .iter()
                .filter(|x| x.name.starts_with("dsmc gateway") && x.unit == "frames/s")
                .collect();
            let worst = rows
                .iter()
                .min_by(|a, b| a.value.unwrap_or(0.0).total_cmp(&b.value.unwrap_or(0.0)))?;
            let v = worst.value?;
            let ratio = worst.ratio?;
            Some((
                format!(
                    "lowest {} frames/s, {ratio:.2}× cangw ({})",
                    fmt_num(v),
                    worst.name
                ),
                v >= 7400.0 && ratio >= 0.9,
                s.machine.clone(),
            ))
        },
        "needs the throughput section (SocketCAN)",
    ));
}
