//! Section 4: controller latency (stand-in on the library path, and the `dsmc controller`
//! daemon), with the cangw anchor.

use super::*;
// ---------- section 4: controller latency ----------

/// Stand-in controller on the library path: SENSOR packets of the DC motor sample
/// are written every h on vcan0 by a sensor thread; the controller thread
/// receives them (kernel RX timestamps), reassembles, steps the law, encodes and
/// sends the COMMAND; latency = TX time of the command − kernel RX of the last packet.
fn standin_controller(h: Duration, total: Duration) -> Result<(Vec<f64>, u64), String> {
    use crate::can::{Assembly, CommandFrame, SampleAssembler};
    use crate::control::law::{Compensator, LawSpec, Observation};
    let map = IdMap::new(DEFAULT_BASE).map_err(|e| e.to_string())?;
    let plant = crate::bench::law::BenchPlant::dc_motor().map_err(|e| e.to_string())?;
    let spec = LawSpec::Bartoszewicz {
        psi: 1500.0,
        u_max: Some(10.0),
        d_mean: 0.0,
        compensator: Compensator::ThesisThiran,
        thiran_order: 1,
    };
    let mut law = spec
        .build(&crate::control::law::LawContext {
            h: h.as_secs_f64(),
            ..plant.ctx.clone()
        })
        .map_err(|e| e.to_string())?;
    let ctl = CanBus::open(
        A,
        BusOptions {
            error_frames: false,
            filters: Some(vec![map.sensor_filter()]),
            ..BusOptions::default()
        },
    )
    .map_err(|e| e.to_string())?;
    let sensor = CanBus::open(
        A,
        BusOptions {
            error_frames: false,
            filters: Some(vec![]),
            ..BusOptions::default()
        },
    )
    .map_err(|e| e.to_string())?;
    let n_periods = (total.as_nanos() / h.as_nanos()).max(2) as u64;
    let stop = Arc::new(AtomicBool::new(false));
    let st = stop.clone();
    let sensor_thread = std::thread::spawn(move || {
        let mut t = match crate::rt::PeriodicTimer::new(h) {
            Ok(t) => t,
            Err(_) => return,
        };
        for k in 0..n_periods {
            if st.load(Ordering::Relaxed) || t.wait().is_err() {
                break;
            }
            let now = crate::can::now_realtime_ns();
            for i in 0..2u8 {
                let f = SensorFrame {
                    seq: k as u8,
                    index: i,
                    count: 2,
                    kind: SampleKind::State,
                    t_us: stamp_us(now),
                    value: 0.01 * f32::from(i) + 0.001 * (k % 100) as f32,
                };
                if let Ok(w) = f.encode(&map) {
                    let _ = sensor.send(&w);
                }
            }
        }
    });
    let mut asm = SampleAssembler::new();
    let mut lat = Vec::new();
    let mut errors = 0u64;
    let deadline = Instant::now() + total + Duration::from_millis(500);
    let mut cmd_seq = 0u8;
    let hs = h.as_secs_f64();
    while Instant::now() < deadline && (lat.len() as u64) < n_periods {
        let r = match ctl.recv(Some(Duration::from_millis(50))) {
            Ok(Some(RxEvent::Frame(r))) => r,
            Ok(_) => continue,
            Err(_) => {
                errors += 1;
                continue;
            }
        };
        let Ok(Message::Sensor(p)) = Message::decode_frame(&r.frame, &map) else {
            errors += 1;
            continue;
        };
        let sample = match asm.push(&p) {
            Assembly::Complete(s) => s,
            _ => continue,
        };
        let x = [f64::from(sample.values[0]), f64::from(sample.values[1])];
        let tau_sc = (crate::can::stamp_delay_ns(sample.t_us, r.t_rx_ns).max(0) as f64 * 1e-9)
            .min(hs * 15.0);
        let out = match law.step(&Observation {
            k: u64::from(sample.seq),
            x: &x,
            u_prev: None,
            tau_sc,
            tau_ca: 0.0,
            lost: &[false],
        }) {
            Ok(o) => o,
            Err(_) => {
                errors += 1;
                law.reset();
                continue;
            }
        };
        let now = crate::can::now_realtime_ns();
        let c = CommandFrame {
            seq: cmd_seq,
            index: 0,
            sample_ref: sample.seq & 0x0F,
            t_us: stamp_us(now),
            u: out.u as f32,
        };
        cmd_seq = cmd_seq.wrapping_add(1);
        let Ok(w) = c.encode(&map) else {
            errors += 1;
            continue;
        };
        match ctl.send(&w) {
            Ok(tx) => lat.push((tx.t_tx_ns - r.t_rx_ns) as f64 / 1e3),
            Err(_) => errors += 1,
        }
    }
    stop.store(true, Ordering::Relaxed);
    let _ = sensor_thread.join();
    Ok((lat, errors))
}

pub fn controller(opts: &Options, machine: &Machine) -> Section {
    let mut sec = Section::new("controller", crate::bench::title_of("controller"), machine);
    let total_of = |h_ms: u64| {
        if opts.quick {
            Duration::from_millis(if h_ms >= 30 { 1500 } else { 1000 })
        } else {
            Duration::from_secs(if h_ms >= 30 { 30 } else { 10 })
        }
    };
    sec.notes.push(
        "Latency = command transmit time (CLOCK_REALTIME just before write(2)) − kernel RX timestamp of the \
            sample's last SENSOR packet. \
         Anchor: cangw's forwarding p99 from section 5 when it ran in the same report (goal: within 3×)."
            .into(),
    );
    for h_ms in [30u64, 1] {
        let h = Duration::from_millis(h_ms);
        match standin_controller(h, total_of(h_ms)) {
            Ok((lat, errs)) => {
                let mut row = Row::dist(format!("stand-in controller loop (library path), h = {h_ms} \
                    ms"), "µs", Summary::of(&lat)).note(
                    "CanBus::recv → Message::decode_frame → SampleAssembler → Law::step (bartoszewicz, \
                        thesis-thiran) → CommandFrame::encode → CanBus::send, one thread; sensor thread \
                            writes 2 packets per period",
                );
                if errs > 0 {
                    row.note = Some(format!("{}; {errs} errors", row.note.unwrap_or_default()));
                }
                sec.rows.push(row);
            }
            Err(e) => sec.notes.push(format!("stand-in h = {h_ms} ms: {e}")),
        }
    }
    for h_ms in [30u64, 1] {
        let name = format!("dsmc controller (daemon) + dsmc plant on {A}, h = {h_ms} ms");
        match daemon_controller(opts, Duration::from_millis(h_ms), total_of(h_ms)) {
            Ok((lat, rows)) => {
                sec.rows
                    .push(Row::dist(name, "µs", Summary::of(&lat)).note(format!(
                        "compute_us column of --log-csv \
                    ({rows} rows): command TX time − kernel RX of the sample's last packet"
                    )))
            }
            Err(e) => sec
                .rows
                .push(Row::dist(name, "µs", None).note(format!("not measured: {e}"))),
        }
    }
    sec
}

/// A minimal loop config for the daemons (DC motor, Bartoszewicz + Thiran, no modelled network).
fn daemon_config(h: Duration) -> String {
    format!(
        "title = \"dsmc bench controller latency\"\n[plant]\npreset = \"dc-motor\"\nx0 = [0.0, 0.0]\n\
            [timing]\nh = {:?}\n\
         [design]\nmethod = \"dlqr\"\n[law]\nkind = \"bartoszewicz\"\npsi = 1500.0\n\
             compensator = \"thesis-thiran\"\n\
         [reference]\nkind = \"step\"\nvalue = 1.0\n[can]\ninterface = \"{A}\"\n",
        h.as_secs_f64()
    )
}

fn has_subcommand(opts: &Options, name: &str, flag: &str) -> bool {
    Command::new(opts.dsmc_exe())
        .args([name, "--help"])
        .output()
        .is_ok_and(|o| o.status.success() && String::from_utf8_lossy(&o.stdout).contains(flag))
}

/// Run `dsmc plant` and `dsmc controller` on vcan0 for `total`; the controller's
/// per-period CSV gives compute_us = command TX − sample kernel RX.
fn daemon_controller(
    opts: &Options,
    h: Duration,
    total: Duration,
) -> Result<(Vec<f64>, usize), String> {
    if !has_subcommand(opts, "controller", "--log-csv")
        || !has_subcommand(opts, "plant", "--config")
    {
        return Err(
            "this build has no `dsmc controller`/`dsmc plant` (the `daemons` branch is not merged)"
                .into(),
        );
    }
    let dir = std::env::temp_dir().join(format!(
        "dsmc-bench-ctl-{}-{}",
        std::process::id(),
        h.as_millis()
    ));
    std::fs::create_dir_all(&dir).map_err(|e| e.to_string())?;
    let cfg = dir.join("loop.toml");
    std::fs::write(&cfg, daemon_config(h)).map_err(|e| e.to_string())?;
    let csv = dir.join("controller.csv");
    let secs = total.as_secs_f64();
    let spawn = |args: Vec<String>| {
        Command::new(opts.dsmc_exe())
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| e.to_string())
    };
    let cfgs = cfg.to_string_lossy().to_string();
    let mut ctl = spawn(vec![
        "controller".into(),
        "--config".into(),
        cfgs.clone(),
        "--log-csv".into(),
        csv.to_string_lossy().into(),
        "--duration".into(),
        format!("{}", secs + 0.5),
    ])?;
    std::thread::sleep(Duration::from_millis(300));
    let plant = spawn(vec![
        "plant".into(),
        "--config".into(),
        cfgs,
        "--duration".into(),
        format!("{secs}"),
    ])?;
    let p = plant.wait_with_output().map_err(|e| e.to_string())?;
    let deadline = Instant::now() + Duration::from_secs(5);
    let status = loop {
        if let Ok(Some(st)) = ctl.try_wait() {
            break Some(st);
        }
        if Instant::now() > deadline {
            let _ = ctl.kill();
            let _ = ctl.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    let text = std::fs::read_to_string(&csv).unwrap_or_default();
    let _ = std::fs::remove_dir_all(&dir);
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
    let Some(col) = header.iter().position(|c| *c == "compute_us") else {
        let mut err = String::new();
        if let Some(mut e) = ctl.stderr.take() {
            use std::io::Read;
            let _ = e.read_to_string(&mut err);
        }
        return Err(format!(
            "no compute_us column in the controller CSV (controller {status:?}: {}; plant {}: {})",
            err.lines().last().unwrap_or(""),
            p.status,
            String::from_utf8_lossy(&p.stderr)
                .lines()
                .last()
                .unwrap_or("")
        ));
    };
    let mut rows = 0;
    let lat: Vec<f64> = lines
        .filter_map(|l| {
            rows += 1;
            l.split(',').nth(col)?.parse::<f64>().ok()
        })
        .filter(|v| v.is_finite())
        .collect();
    if lat.is_empty() {
        return Err(format!(
            "the controller logged {rows} periods but no latency (plant exit {})",
            p.status
        ));
    }
    Ok((lat, rows))
}

/// Attach the cangw anchor to the controller rows once both sections ran.
pub fn link_controller_anchor(r: &mut crate::bench::Report) {
    let cangw = r
        .sections
        .iter()
        .find(|s| s.id == "gateway" && s.status == crate::bench::Status::Measured)
        .and_then(|s| s.rows.iter().find(|x| x.name.starts_with("cangw")))
        .and_then(|x| x.get("p99"));
    if let Some(c) = cangw {
        for s in r.sections.iter_mut().filter(|s| s.id == "controller") {
            for row in &mut s.rows {
                if row.unit == "µs" {
                    *row = row
                        .clone()
                        .against("cangw forwarding p99 (section 5)", Some(c), "p99");
                }
            }
        }
    }
}
