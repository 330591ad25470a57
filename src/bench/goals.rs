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

/// The goals, evaluated on the report's figures.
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
