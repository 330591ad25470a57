//! Section 7: throughput of the gateway over a sweep of frame rates.

use super::*;
// ---------- section 7: throughput ----------

/// Rates tried (frames/s).
/// 7,400/s: a saturated 1 Mbit/s bus of worst-case 8-byte frames (issue 13).
pub const RATES: [u32; 7] = [1_000, 2_000, 5_000, 7_400, 10_000, 20_000, 40_000];

/// TX queue depth of the emulated bus's nodes: deep enough for the sender's
/// catch-up bursts when it falls behind its schedule, so a refusal means the
/// bus itself was over its capacity for long.
const BUSEMU_DEPTH: usize = 256;

struct RateResult {
    rate: u32,
    achieved: f64,
    sent: usize,
    received: usize,
    tx_failed: usize,
}

fn sweep(opts: &Options, settle: Duration, mut mem: impl FnMut()) -> Vec<RateResult> {
    let secs = if opts.quick { 0.25 } else { 1.0 };
    let mut out = Vec::new();
    for rate in RATES {
        let count = (f64::from(rate) * secs) as usize;
        // one burst per ms
        let burst = (rate / 1000).max(1) as usize;
        match trial(count, Duration::from_millis(1), burst, settle) {
            Ok(t) => {
                let lossless = t.received_b == t.sent && t.tx_failed == 0;
                out.push(RateResult {
                    rate,
                    achieved: t.sent as f64 / t.wall.max(1e-9),
                    sent: t.sent,
                    received: t.received_b,
                    tx_failed: t.tx_failed,
                });
                mem();
                if !lossless {
                    break;
                }
            }
            Err(_) => break,
        }
    }
    out
}

fn sweep_rows(
    sec: &mut Section,
    name: &str,
    res: &[RateResult],
    anchor: Option<(&str, f64)>,
) -> f64 {
    let best = res
        .iter()
        .filter(|r| r.received == r.sent && r.tx_failed == 0)
        .map(|r| r.achieved.min(f64::from(r.rate)))
        .fold(0.0, f64::max);
    let detail: Vec<String> = res
        .iter()
        .map(|r| {
            format!(
                "{}/s: {}/{} ({:.0}/s sent{})",
                r.rate,
                r.received,
                r.sent,
                r.achieved,
                if r.tx_failed > 0 {
                    format!(", {} TX failed", r.tx_failed)
                } else {
                    String::new()
                }
            )
        })
        .collect();
    let mut row = Row::value(name, "frames/s", best)
        .note(format!("highest lossless step; {}", detail.join("; ")));
    if let Some((a, v)) = anchor {
        row = row.against(a, Some(v), "value");
    }
    sec.rows.push(row);
    best
}

pub fn throughput(opts: &Options, machine: &Machine) -> Section {
    let mut sec = Section::new("throughput", crate::bench::title_of("throughput"), machine);
    sec.notes.push(format!(
        "Rates {:?} frames/s, sent in one burst per ms (one sendmmsg), {} s each, stopped at the first \
         step with loss; \"lossless\" = every frame written on {A} arrived on {B} (counted by a receiver \
         socket on {B}, batched reads). Sender and receivers share the CPU with the forwarder: the cangw \
         row is the ceiling of this setup.",
        RATES,
        if opts.quick { 0.25 } else { 1.0 }
    ));
    // ceiling: sender → receiver on the same interface (vcan0 → vcan0 via a "gateway" that is vcan's own loopback)
    let ceiling = {
        // measure with cangw; a separate ceiling would need a receiver on vcan0 only
        match Cangw::add() {
            Ok(g) => {
                let r = sweep(opts, Duration::from_millis(200), || {});
                drop(g);
                sweep_rows(
                    &mut sec,
                    "cangw -A -s vcan0 -d vcan1 -e, no delay",
                    &r,
                    None,
                )
            }
            Err(e) => {
                sec.notes.push(format!("cangw: {e}"));
                0.0
            }
        }
    };
    match gateway_available(opts) {
        Ok(()) => {
            for (name, gd, rel) in [
                ("dsmc gateway, no delay", GwDelay::Zero, Release::Timer),
                (
                    "dsmc gateway, constant 12.8 ms delay",
                    GwDelay::Constant(0.0128),
                    Release::Timer,
                ),
                (
                    "dsmc gateway txtime, constant 12.8 ms delay",
                    GwDelay::Constant(0.0128),
                    Release::Txtime,
                ),
            ] {
                let fq = (rel == Release::Txtime).then(FqCleanup::new);
                let mut args = rel.args();
                args.extend(gateway_delay_args(&gd));
                match spawn_gateway(opts, &args) {
                    Ok(g) => {
                        let pid = g.0.id();
                        let before = rss_kb(pid);
                        let mut peak = before.map(|x| x.1).unwrap_or(0);
                        let r = sweep(opts, Duration::from_millis(400), || {
                            if let Some((_, hwm)) = rss_kb(pid) {
                                peak = peak.max(hwm);
                            }
                        });
                        let counters = g.finish();
                        let best = sweep_rows(
                            &mut sec,
                            name,
                            &r,
                            if ceiling > 0.0 {
                                Some(("cangw (same run)", ceiling))
                            } else {
                                None
                            },
                        );
                        if let Some(last) = sec.rows.last_mut()
                            && !counters.is_empty()
                        {
                            last.note = Some(format!(
                                "{}; {counters}",
                                last.note.clone().unwrap_or_default()
                            ));
                        }
                        if let Some((rss0, _)) = before {
                            let in_flight = match gd {
                                GwDelay::Constant(d) => best * d,
                                _ => 0.0,
                            };
                            sec.rows.push(Row::value(format!("{name}: peak RSS \
                                (VmHWM)"), "KiB", peak as f64).note(format!(
                                "RSS at start {rss0} KiB; frames in flight at {best:.0}/s = rate × delay = \
                                    {in_flight:.0}"
                            )));
                        }
                    }
                    Err(e) => sec
                        .rows
                        .push(Row::value(name, "frames/s", f64::NAN).note(e)),
                }
                drop(fq);
            }
        }
        Err(e) => sec
            .notes
            .push(format!("dsmc gateway rows not measured: {e}")),
    }
    // The live bus emulator (issue 14 item 6): at 1 Mbit/s the test frames
    // (SENSOR_0, 8 bytes) take about 125 bits, so the bus carries about 8,000
    // of them a second; the 7,400/s step is the saturated bus, faster steps
    // overflow the writer's TX queue in the model (refused), as on a real bus.
    match BusEmu::spawn(opts, 1_000_000, BUSEMU_DEPTH) {
        Ok(emu) => {
            let r = sweep(opts, Duration::from_millis(400), || {});
            let st = emu.finish();
            sweep_rows(
                &mut sec,
                &format!("dsmc bus (live emulator), 1 Mbit/s, priority queue depth {BUSEMU_DEPTH}"),
                &r,
                None,
            );
            let late = &st["release_late"];
            // the emulator's lateness histogram ends at 100 ms
            let top = |v: &serde_json::Value| match v.as_f64() {
                Some(us) if us >= 100_000.0 => "≥ 100000".to_string(),
                Some(us) => format!("{us:.0}"),
                None => "–".into(),
            };
            let em = &st["emulator"];
            if let Some(last) = sec.rows.last_mut() {
                last.note = Some(format!(
                    "{}; bus load {:.3} over the emulator's run; frames delivered {}, refused \
                     (queue full) {}, arrivals clamped {}; release late (its own clock) p50 {} µs, \
                     p99 {} µs, max {} µs",
                    last.note.clone().unwrap_or_default(),
                    st["load"].as_f64().unwrap_or(f64::NAN),
                    st["frames"],
                    em["refused_queue_full"],
                    em["clamped"],
                    top(&late["p50_us"]),
                    top(&late["p99_us"]),
                    late["max_us"],
                ));
            }
        }
        Err(e) => sec.notes.push(format!("dsmc bus rows not measured: {e}")),
    }
    match StandIn::start() {
        Ok(s) => {
            let r = sweep(opts, Duration::from_millis(200), || {});
            drop(s);
            sweep_rows(
                &mut sec,
                "stand-in: in-process CanBus::recv → send thread, no delay",
                &r,
                if ceiling > 0.0 {
                    Some(("cangw (same run)", ceiling))
                } else {
                    None
                },
            );
        }
        Err(e) => sec.notes.push(format!("stand-in: {e}")),
    }
    sec
}
