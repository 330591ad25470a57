//! Writes the simulated experiments of docs/can-bus.md (issue 14 item 5 a–d) and their
//! figures (docs/img/bus-*.png). Not a check: run it to regenerate, in release mode
//! (≈ a minute):
//!
//! ```text
//! cargo test --release --test busnet_experiments -- --ignored
//! ```
//!
//! It replaces the text between the `experiments:begin` and `experiments:end` markers.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use dsmc_can::closedloop::TraceRow;
use dsmc_can::config::LoopConfig;
use dsmc_can::plot::{Heatmap, Markers, Panel, Series, TimeSeriesFigure};
use dsmc_can::sim::busnet::{BusRun, simulate_bus};
use dsmc_can::sim::simulate;
use dsmc_can::sim::summary::trace_metrics;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn load(example: &str, sets: &[&str]) -> LoopConfig {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    LoopConfig::load(root().join("examples").join(example), &sets)
        .unwrap_or_else(|e| panic!("{example} {sets:?}: {e}"))
}

fn run(cfg: &LoopConfig) -> BusRun {
    simulate_bus(cfg, Some(&root().join("examples"))).unwrap_or_else(|e| panic!("{e:#}"))
}

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v
        .filter(|x| x.is_finite())
        .fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 { f64::NAN } else { s / n as f64 }
}

fn max(v: impl Iterator<Item = f64>) -> f64 {
    v.filter(|x| x.is_finite()).fold(f64::NAN, f64::max)
}

fn ms(v: f64) -> String {
    if v.is_finite() {
        format!("{:.2}", v * 1e3)
    } else {
        "–".into()
    }
}

fn opt(v: Option<f64>, d: usize) -> String {
    v.map_or("–".into(), |v| format!("{v:.d$}"))
}

const NO_NET: [&str; 2] = ["network.sc={}", "network.ca={}"];

/// (a) The ch.4 TrueTime CAN experiment with the delay from the bus.
fn truetime(md: &mut String) {
    let cases: Vec<(&str, Vec<String>)> = vec![
        (
            "80 kbit/s, the loop alone",
            vec!["bus={bitrate=80000}".into()],
        ),
        (
            "80 kbit/s + 2 higher-priority frames every 10 ms (34 % load)",
            vec![bg(80_000, 2, 10_000_000)],
        ),
        (
            "80 kbit/s + 4 higher-priority frames every 10 ms (68 % load)",
            vec![bg(80_000, 4, 10_000_000)],
        ),
        (
            "80 kbit/s + 5 higher-priority frames every 10 ms (85 % load)",
            vec![bg(80_000, 5, 10_000_000)],
        ),
    ];
    let reference = load("ch4_truetime_can.toml", &[]);
    let rr = simulate(&reference, None).unwrap();
    // the bus runs have no inter-sample grid: judge the constant run on its samples too
    let rm = trace_metrics(&reference, &rr.rows).unwrap();
    writeln!(
        md,
        "| setup | τsc mean / max, ms | τca mean / max, ms | total mean / max, ms | lost sc / ca | stable | IAE | settling, s |\n|---|---|---|---|---|---|---|---|"
    )
    .unwrap();
    let ct = reference.sim.compute_time;
    writeln!(
        md,
        "| configured constant (the example: 7.3 + 0.5 + 6.9 ms) | 7.30 / 7.30 | 6.90 / 6.90 | 14.70 / 14.70 | 0 / 0 | {} | {} | {} |",
        if rm.verdict.stable { "yes" } else { "no" },
        opt(rm.iae, 3),
        opt(rm.settling_time, 2)
    )
    .unwrap();
    for (name, sets) in cases {
        let mut s: Vec<&str> = NO_NET.to_vec();
        s.extend(sets.iter().map(String::as_str));
        let cfg = load("ch4_truetime_can.toml", &s);
        let r = run(&cfg);
        let l = &r.loops[0];
        let rows = &l.result.rows;
        let m = trace_metrics(&l.cfg, rows).unwrap();
        let tot = |r: &TraceRow| r.tau_sc + ct + r.tau_ca;
        writeln!(
            md,
            "| {name} | {} / {} | {} / {} | {} / {} | {} / {} | {} | {} | {} |",
            ms(mean(rows.iter().map(|r| r.tau_sc))),
            ms(max(rows.iter().map(|r| r.tau_sc))),
            ms(mean(rows.iter().map(|r| r.tau_ca))),
            ms(max(rows.iter().map(|r| r.tau_ca))),
            ms(mean(rows.iter().map(tot))),
            ms(max(rows.iter().map(tot))),
            l.result.stats.sensor_samples_lost,
            l.result.stats.commands_lost,
            if m.verdict.stable { "yes" } else { "no" },
            opt(m.iae, 3),
            opt(m.settling_time, 2)
        )
        .unwrap();
    }
}

/// `[bus]` at `bitrate` with `n` random 8-byte frames above the loop every `period_ns`.
fn bg(bitrate: u32, n: usize, period_ns: u64) -> String {
    let src: Vec<String> = (0..n)
        .map(|i| {
            format!(
                "{{id={},len=8,payload={{kind=\"random\"}},release={{kind=\"periodic\",period_ns={period_ns},offset_ns={}}}}}",
                0x10 + i,
                i as u64 * 997_000
            )
        })
        .collect();
    format!("bus={{bitrate={bitrate},sources=[{}]}}", src.join(","))
}

/// (b) How many DC-motor loops fit: loops × bitrate × h.
fn capacity(md: &mut String, img: &Path) {
    let rates = [125_000u32, 250_000, 500_000, 1_000_000];
    let counts = [1usize, 2, 3, 4, 6, 8, 12, 16, 24, 32];
    for (h, label) in [(0.03, "30"), (0.01, "10")] {
        let mut stable_frac = Vec::new();
        let mut fit_sim = vec![0usize; rates.len()];
        let mut fit_rta = vec![0usize; rates.len()];
        let mut worst = vec![String::new(); rates.len()];
        for &n in &counts {
            for (ri, &rate) in rates.iter().enumerate() {
                let hset = format!("timing.h={h}");
                let bus = format!("bus={{bitrate={rate},copies={n}}}");
                let mut sets: Vec<&str> = NO_NET.to_vec();
                sets.extend(["sim.duration=1.5", "sim.compute_time=0.0005", &hset, &bus]);
                if h != 0.03 {
                    sets.push("design={}");
                }
                let cfg = load("ch4_dc_motor_bartoszewicz.toml", &sets);
                let r = run(&cfg);
                let stable = r
                    .loops
                    .iter()
                    .filter(|l| {
                        trace_metrics(&l.cfg, &l.result.rows)
                            .map(|m| m.verdict.stable)
                            .unwrap_or(false)
                    })
                    .count();
                stable_frac.push(stable as f64 / n as f64);
                let lost: u64 = r
                    .loops
                    .iter()
                    .map(|l| l.result.stats.sensor_samples_lost + l.result.stats.commands_lost)
                    .sum();
                if stable == n && lost == 0 {
                    fit_sim[ri] = fit_sim[ri].max(n);
                }
                // the bound: every loop's COMMAND (queued after its sample's last frame)
                // delivered within h
                let cmd_ok = r
                    .summary
                    .ids
                    .iter()
                    .filter(|i| i.name.ends_with(".COMMAND"))
                    .all(|i| i.bound_us.is_some_and(|b| b * 1e-6 < h));
                if cmd_ok {
                    fit_rta[ri] = fit_rta[ri].max(n);
                }
                let last = r.loops.last().unwrap();
                let total = max(last
                    .result
                    .rows
                    .iter()
                    .map(|r| r.tau_sc + 0.0005 + r.tau_ca));
                if stable == n && lost == 0 {
                    worst[ri] = format!("{} ms", ms(total));
                }
            }
        }
        let file = format!("bus-capacity-h{label}ms.png");
        Heatmap::new(
            format!("DC-motor loops on one bus, h = {label} ms: fraction of loops stable"),
            rates.iter().map(|r| *r as f64 / 1e3).collect(),
            counts.iter().map(|c| *c as f64).collect(),
            stable_frac,
        )
        .labels("bit rate, kbit/s", "loops on the bus")
        .colorbar_label("stable loops / loops")
        .value_range(0.0, 1.0)
        .save_png(img.join(&file))
        .unwrap();
        writeln!(
            md,
            "\n**h = {label} ms**\n\n![capacity, h = {label} ms](img/{file})\n\n| bit rate | loops that fit (simulated: all stable, nothing lost) | worst τsc + c + τca of the last loop then | loops that fit by the bound (every COMMAND's R < h) |\n|---|---|---|---|"
        )
        .unwrap();
        for (ri, rate) in rates.iter().enumerate() {
            writeln!(
                md,
                "| {} kbit/s | {} | {} | {} |",
                rate / 1000,
                fit_sim[ri],
                worst[ri],
                fit_rta[ri]
            )
            .unwrap();
        }
    }
}

/// (c) A FIFO plant node with low-priority traffic.
fn inversion(md: &mut String, img: &Path) {
    writeln!(
        md,
        "| loop 0's plant queue | loop 0 (0x100) τsc mean / max, ms | loop 1 (0x120) τsc mean / max, ms | loop 0 IAE | loop 1 IAE |\n|---|---|---|---|---|"
    )
    .unwrap();
    let mut fig = TimeSeriesFigure::new(
        "τsc per period: loop 0 (0x100) behind 0x700/0x701 in its node's queue",
    )
    .x_label("t, s")
    .size(1200, 700);
    for q in ["priority", "fifo"] {
        let bus = format!(
            "bus={{bitrate=125000,copies=2,sources_node=1,plant_node={{queue=\"{q}\",depth=10}},sources=[\
             {{id=0x700,len=8,release={{kind=\"periodic\",period_ns=30000000,offset_ns=29990000}}}},\
             {{id=0x701,len=8,release={{kind=\"periodic\",period_ns=30000000,offset_ns=29995000}}}}]}}"
        );
        let mut sets: Vec<&str> = NO_NET.to_vec();
        sets.push(&bus);
        let cfg = load("ch4_dc_motor_bartoszewicz.toml", &sets);
        let r = run(&cfg);
        let sc = |i: usize| {
            let rows = &r.loops[i].result.rows[1..];
            (
                mean(rows.iter().map(|r| r.tau_sc)),
                max(rows.iter().map(|r| r.tau_sc)),
            )
        };
        let iae = |i: usize| {
            trace_metrics(&r.loops[i].cfg, &r.loops[i].result.rows)
                .unwrap()
                .iae
        };
        let (a, b) = (sc(0), sc(1));
        writeln!(
            md,
            "| {q} | {} / {} | {} / {} | {} | {} |",
            ms(a.0),
            ms(a.1),
            ms(b.0),
            ms(b.1),
            opt(iae(0), 4),
            opt(iae(1), 4)
        )
        .unwrap();
        let mut p = Panel::new(format!("plant queue {q}"), "τsc, ms");
        for i in 0..2 {
            let rows = &r.loops[i].result.rows;
            p = p.with(Series::points(
                format!("loop {i}"),
                rows.iter().map(|r| r.t).collect(),
                rows.iter().map(|r| r.tau_sc * 1e3).collect(),
            ));
        }
        fig = fig.panel(p);
    }
    fig.save_png(img.join("bus-inversion.png")).unwrap();
    writeln!(md, "\n![priority inversion](img/bus-inversion.png)").unwrap();
}

/// (d) A bus-off of the plant node during a running loop (in its step response).
fn bus_off(md: &mut String, img: &Path) {
    writeln!(
        md,
        "| plant node recovery | bus-off at, s | back (error active) at, s | samples lost | commands lost | IAE | max abs(y − y without fault) | stable |\n|---|---|---|---|---|---|---|---|"
    )
    .unwrap();
    let mut fig = TimeSeriesFigure::new(
        "loop 0's plant node: every transmission fails in 0.10–0.30 s (500 kbit/s)",
    )
    .x_label("t, s")
    .x_range(0.0, 1.0)
    .size(1200, 1000);
    let mut ys = Panel::new("output y", "y");
    let mut us = Panel::new("applied input u_a", "u_a");
    let mut base_y: Vec<f64> = Vec::new();
    for (name, bus) in [
        ("no fault", "bus={bitrate=500000}".to_string()),
        ("auto (128 × 11 recessive bits)", faulty("{kind=\"auto\"}")),
        ("restart_ms = 100", faulty("{kind=\"restart_ms\",ms=100}")),
        ("restart_ms = 500", faulty("{kind=\"restart_ms\",ms=500}")),
    ] {
        let mut sets: Vec<&str> = NO_NET.to_vec();
        sets.push(&bus);
        let cfg = load("ch4_dc_motor_bartoszewicz.toml", &sets);
        let r = run(&cfg);
        let l = &r.loops[0];
        let rows = &l.result.rows;
        if base_y.is_empty() {
            base_y = rows.iter().map(|r| r.y).collect();
        }
        let changes: Vec<_> = r
            .summary
            .state_changes
            .iter()
            .filter(|c| c.node == 1)
            .collect();
        let off = changes
            .iter()
            .find(|c| c.state == dsmc_can::net::canbus::ErrorState::BusOff)
            .map(|c| c.t_ns as f64 * 1e-9);
        let back = changes
            .iter()
            .rev()
            .find(|c| c.state == dsmc_can::net::canbus::ErrorState::Active)
            .map(|c| c.t_ns as f64 * 1e-9);
        let dev = max(rows.iter().zip(&base_y).map(|(r, b)| (r.y - b).abs()));
        let m = trace_metrics(&l.cfg, rows).unwrap();
        writeln!(
            md,
            "| {name} | {} | {} | {} | {} | {} | {:.4} | {} |",
            opt(off, 4),
            opt(back, 4),
            l.result.stats.sensor_samples_lost,
            l.result.stats.commands_lost,
            opt(m.iae, 4),
            dev,
            if m.verdict.stable { "yes" } else { "no" }
        )
        .unwrap();
        let t: Vec<f64> = rows.iter().map(|r| r.t).collect();
        ys = ys.with(Series::line(
            name,
            t.clone(),
            rows.iter().map(|r| r.y).collect(),
        ));
        us = us.with(Series::step(name, t, rows.iter().map(|r| r.u_a).collect()));
        if name.starts_with("restart_ms = 500") {
            let lost: Vec<f64> = rows.iter().filter(|r| r.lost_sc > 0).map(|r| r.t).collect();
            ys = ys.markers(Markers::at_times("sample lost (restart_ms = 500)", lost));
        }
    }
    fig = fig.panel(ys).panel(us);
    fig.save_png(img.join("bus-off.png")).unwrap();
    writeln!(md, "\n![bus-off during a running loop](img/bus-off.png)").unwrap();
}

fn faulty(recovery: &str) -> String {
    format!(
        "bus={{bitrate=500000,plant_node={{recovery={recovery}}},errors={{bursts=[{{from_ns=100000000,to_ns=300000000,node=1}}]}}}}"
    )
}

#[test]
#[ignore = "regenerates docs/can-bus.md's experiments; run in release"]
fn write_the_can_bus_experiments() {
    let img = root().join("docs/img");
    let mut md = String::new();
    md.push_str("<!-- experiments:begin (written by tests/busnet_experiments.rs) -->\n");
    md.push_str("\n### (a) The ch.4 TrueTime CAN experiment, the delay from the bus\n\n");
    truetime(&mut md);
    md.push_str("\n### (b) How many DC-motor loops fit\n");
    capacity(&mut md, &img);
    md.push_str("\n### (c) Priority inversion of a FIFO-queued node\n\n");
    inversion(&mut md, &img);
    md.push_str("\n### (d) A bus-off during a running loop\n\n");
    bus_off(&mut md, &img);
    md.push_str("\n<!-- experiments:end -->");
    let path = root().join("docs/can-bus.md");
    let doc = std::fs::read_to_string(&path).unwrap();
    let (a, b) = (
        doc.find("<!-- experiments:begin").expect("begin marker"),
        doc.find("<!-- experiments:end -->").expect("end marker")
            + "<!-- experiments:end -->".len(),
    );
    let out = format!("{}{}{}", &doc[..a], md, &doc[b..]);
    std::fs::write(&path, out).unwrap();
    println!("{md}");
}
