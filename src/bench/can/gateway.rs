//! Sections 5 and 6: forwarding latency of `dsmc gateway` beside `cangw` and an in-process
//! stand-in, and delay accuracy beside `tc netem`.

use super::*;
// ---------- section 5: forwarding latency ----------

fn latency_count(opts: &Options) -> usize {
    if opts.quick { 300 } else { 3000 }
}

pub fn gateway_latency(opts: &Options, machine: &Machine) -> Section {
    let mut sec = Section::new("gateway", crate::bench::title_of("gateway"), machine);
    let n = latency_count(opts);
    let gap = Duration::from_millis(1);
    sec.notes.push(format!(
        "{n} SENSOR frames, one per ms, written on {A}; latency = kernel RX timestamp of the copy on {B} − \
            kernel RX \
         timestamp of the original on {A} (monitor sockets, SO_TIMESTAMPING software stamps, \
             CLOCK_REALTIME). \
         Each forwarder runs alone."
    ));
    let mut cangw_p99 = None;
    match Cangw::add() {
        Ok(g) => {
            let t = trial(n, gap, 1, Duration::from_millis(200));
            drop(g);
            match t {
                Ok(t) => {
                    let s = Summary::of(&t.latency_us);
                    cangw_p99 = s.map(|x| x.p99);
                    sec.rows.push(
                        Row::dist("cangw -A -s vcan0 -d vcan1 -e (kernel can-gw)", "µs", s)
                            .note(format!("{} of {} received", t.received_b, t.sent)),
                    );
                }
                Err(e) => sec.notes.push(format!("cangw trial failed: {e}")),
            }
        }
        Err(e) => sec.notes.push(format!("cangw not usable: {e}")),
    }
    let anchor = "cangw (same run)";
    match gateway_available(opts) {
        Ok(()) => match spawn_gateway(opts, &gateway_delay_args(&GwDelay::Zero)) {
            Ok(g) => {
                let t = trial(n, gap, 1, Duration::from_millis(300));
                let counters = g.finish();
                match t {
                    Ok(t) => sec.rows.push(
                        Row::dist("dsmc gateway, zero delay", "µs", Summary::of(&t.latency_us))
                            .against(anchor, cangw_p99, "p99")
                            .note(format!(
                                "{} of {} received; {counters}",
                                t.received_b, t.sent
                            )),
                    ),
                    Err(e) => sec.notes.push(format!("dsmc gateway trial failed: {e}")),
                }
            }
            Err(e) => sec
                .rows
                .push(Row::dist("dsmc gateway, zero delay", "µs", None).note(e)),
        },
        Err(e) => sec.rows.push(
            Row::dist("dsmc gateway, zero delay", "µs", None).note(format!("not measured: {e}")),
        ),
    }
    // txtime's frames carry their txtime as RX stamp on the egress: measured
    // through a cangw hop, against two cangw hops
    let two_hops = Hop::add().and_then(|h| {
        sh(&["cangw", "-A", "-s", A, "-d", C, "-e"])?;
        let t = trial(n, gap, 1, Duration::from_millis(200));
        drop(h);
        t
    });
    let hop_anchor = match two_hops {
        Ok(t) => {
            let s = Summary::of(&t.latency_us);
            sec.rows.push(
                Row::dist(
                    format!("cangw {A} → {C}, then cangw {C} → {B} (two hops)"),
                    "µs",
                    s,
                )
                .note(format!("{} of {} received", t.received_b, t.sent)),
            );
            s.map(|x| x.p99)
        }
        Err(e) => {
            sec.notes.push(format!("two-hop cangw trial: {e}"));
            None
        }
    };
    if gateway_available(opts).is_ok() {
        let name = format!("dsmc gateway txtime, zero delay, then cangw {C} → {B}");
        let delay = gateway_delay_args(&GwDelay::Zero);
        match gateway_via_hop(
            opts,
            Release::Txtime,
            &delay,
            n,
            gap,
            Duration::from_millis(300),
        ) {
            Ok((t, counters)) => sec.rows.push(
                Row::dist(name, "µs", Summary::of(&t.latency_us))
                    .against("two cangw hops (same run)", hop_anchor, "p99")
                    .note(format!(
                        "{} of {} received; {counters}",
                        t.received_b, t.sent
                    )),
            ),
            Err(e) => sec.rows.push(Row::dist(name, "µs", None).note(e)),
        }
    }
    match StandIn::start() {
        Ok(s) => {
            let t = trial(n, gap, 1, Duration::from_millis(200));
            drop(s);
            match t {
                Ok(t) => sec.rows.push(
                    Row::dist(
                        "stand-in: in-process CanBus::recv → CanBus::send thread",
                        "µs",
                        Summary::of(&t.latency_us),
                    )
                    .against(anchor, cangw_p99, "p99")
                    .note(format!(
                        "library path without delay queue; {} of {} received",
                        t.received_b, t.sent
                    )),
                ),
                Err(e) => sec.notes.push(format!("stand-in trial failed: {e}")),
            }
        }
        Err(e) => sec.notes.push(format!("stand-in forwarder: {e}")),
    }
    sec
}

// ---------- section 6: delay accuracy ----------

pub const DELAYS_MS: [f64; 3] = [1.0, 6.4, 12.8];
/// Random model: uniform on [1, 12.8] ms (netem: `delay 6.9ms 5.9ms`, uniform jitter).
pub const UNIFORM_MS: (f64, f64) = (1.0, 12.8);

/// |actual − requested| (µs) per frame for a constant delay.
fn const_errors(lat_us: &[f64], d_ms: f64) -> Vec<f64> {
    lat_us.iter().map(|l| (l - d_ms * 1e3).abs()).collect()
}

/// Quantile error (µs) against U[lo, hi] ms: |x_(i) − F⁻¹((i + ½)/N)| over the sorted sample.
fn uniform_quantile_errors(lat_us: &[f64], lo_ms: f64, hi_ms: f64) -> Vec<f64> {
    let mut v = lat_us.to_vec();
    v.sort_by(f64::total_cmp);
    let n = v.len() as f64;
    v.iter()
        .enumerate()
        .map(|(i, x)| (x - 1e3 * (lo_ms + (hi_ms - lo_ms) * (i as f64 + 0.5) / n)).abs())
        .collect()
}

pub fn delay_accuracy(opts: &Options, machine: &Machine) -> Section {
    let mut sec = Section::new("delay", crate::bench::title_of("delay"), machine);
    if !vcan_echo() {
        return sec.not_measured(
            "not measured here: netem acts on vcan only with the vcan module loaded with \
            echo=1 (scripts/vm-run --echo; scripts/bench does this)",
        );
    }
    let n = if opts.quick { 200 } else { 1500 };
    let gap = Duration::from_millis(2);
    sec.notes.push(format!(
        "{n} SENSOR frames, one per 2 ms, {A} → {B}; actual = kernel RX on {B} − kernel RX on {A}; error = \
            |actual − requested|. \
         netem anchor: `cangw -A -s {A} -d {B} -e` plus `tc qdisc add dev {B} root netem delay D` (vcan \
             echo=1), so both include one forwarding hop. \
         dsmc gateway rows: its egress is {C}, then `cangw -A -s {C} -d {B} -e` (the hop clears the skb \
             timestamp, so --release txtime, whose frames carry their txtime as RX stamp on {C}, cannot fool \
             the measurement); like netem's, each row includes one cangw hop. \
         Random model: uniform on [1, 12.8] ms (netem `delay 6.9ms 5.9ms`, whose jitter is uniform); the \
             requested delay of each frame is not \
         visible from outside, so the error is the quantile error |x₍ᵢ₎ − F⁻¹((i+½)/N)| of the sorted sample \
             against the model."
    ));
    let gw = gateway_available(opts);
    if let Err(e) = &gw {
        sec.notes
            .push(format!("dsmc gateway rows not measured: {e}"));
    }
    let mut cases: Vec<(String, GwDelay, Vec<String>)> = DELAYS_MS
        .iter()
        .map(|d| {
            (
                format!("constant {d} ms"),
                GwDelay::Constant(d / 1e3),
                vec!["delay".to_string(), format!("{d}ms")],
            )
        })
        .collect();
    let (lo, hi) = UNIFORM_MS;
    cases.push((
        format!("uniform [{lo}, {hi}] ms"),
        GwDelay::Uniform(lo / 1e3, hi / 1e3),
        vec![
            "delay".into(),
            format!("{}ms", (lo + hi) / 2.0),
            format!("{}ms", (hi - lo) / 2.0),
        ],
    ));
    let mut lost_by = [0usize; 2];
    for (name, gd, netem) in cases {
        let errs = |lat: &[f64]| match gd {
            GwDelay::Constant(s) => const_errors(lat, s * 1e3),
            GwDelay::Uniform(a, b) => uniform_quantile_errors(lat, a * 1e3, b * 1e3),
            GwDelay::Zero => const_errors(lat, 0.0),
        };
        let settle = Duration::from_millis(400);
        // netem anchor
        let netem_p99 = {
            let netem_args: Vec<&str> = netem.iter().map(|s| s.as_str()).collect();
            match (Cangw::add(), Netem::add(B, &netem_args)) {
                (Ok(g), Ok(q)) => {
                    let t = trial(n, gap, 1, settle);
                    drop(q);
                    drop(g);
                    match t {
                        Ok(t) => {
                            let s = Summary::of(&errs(&t.latency_us));
                            sec.rows.push(
                                Row::dist(format!("netem {}: {name}", netem.join(" ")), "µs", s)
                                    .note(format!(
                                        "actual p50 {:.0} µs; {} of {} received",
                                        Summary::of(&t.latency_us)
                                            .map(|x| x.p50)
                                            .unwrap_or(f64::NAN),
                                        t.received_b,
                                        t.sent
                                    )),
                            );
                            s.map(|x| x.p99)
                        }
                        Err(e) => {
                            sec.notes.push(format!("netem {name}: {e}"));
                            None
                        }
                    }
                }
                (Err(e), _) | (_, Err(e)) => {
                    sec.notes.push(format!("netem {name}: {e}"));
                    None
                }
            }
        };
        if gw.is_ok() {
            for m in Release::ALL {
                let row = format!("dsmc gateway {}: {name}", m.name());
                match gateway_via_hop(opts, m, &gateway_delay_args(&gd), n, gap, settle) {
                    Ok((t, counters)) => {
                        let lost = t.sent.saturating_sub(t.received_b);
                        lost_by[m as usize] += lost;
                        sec.rows.push(
                            Row::dist(row, "µs", Summary::of(&errs(&t.latency_us)))
                                .against("netem (same delay)", netem_p99, "p99")
                                .note(format!(
                                    "actual p50 {:.0} µs; {} of {} received ({lost} lost); {counters}",
                                    Summary::of(&t.latency_us)
                                        .map(|x| x.p50)
                                        .unwrap_or(f64::NAN),
                                    t.received_b,
                                    t.sent
                                )),
                        );
                    }
                    Err(e) => sec.rows.push(Row::dist(row, "µs", None).note(e)),
                }
            }
        }
    }
    if gw.is_ok() {
        for m in Release::ALL {
            sec.rows.push(
                Row::value(
                    format!(
                        "dsmc gateway {}: frames lost by the release mechanism",
                        m.name()
                    ),
                    "frames",
                    lost_by[m as usize] as f64,
                )
                .note("sent − received over the four delay rows (no loss model)"),
            );
        }
    }
    sec
}

/// One trial through `dsmc gateway --release m` (egress vcan2) and the cangw
/// hop vcan2 → vcan1; the gateway's counter line.
fn gateway_via_hop(
    opts: &Options,
    m: Release,
    delay: &[String],
    n: usize,
    gap: Duration,
    settle: Duration,
) -> Result<(Trial, String), String> {
    let hop = Hop::add()?;
    let fq = (m == Release::Txtime).then(FqCleanup::new);
    let mut args = m.args();
    args.extend(delay.iter().cloned());
    let g = spawn_gateway_to(opts, C, &args)?;
    let t = trial(n, gap, 1, settle);
    let counters = g.finish();
    drop(fq);
    drop(hop);
    Ok((t?, counters))
}
