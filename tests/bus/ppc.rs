//! Packetized predictive control on a real (virtual) CAN FD bus (issue 17
//! item 13): `dsmc plant` and `dsmc controller` with `[packetized]` N = 5
//! through `dsmc gateway`, which drops command packets Bernoulli(p = 0.3).
//! Checked by behaviour:
//!
//! * the loop tracks the step like `dsmc sim` of the same config, which
//!   draws its own losses (the gateway draws its own). Under PPC a lost
//!   packet is bridged by the previous packet's prediction, so the loss
//!   pattern hardly matters, except at the reference step: a horizon
//!   predicted before the step knows nothing of it, so each packet lost in a
//!   row from the step's period on delays the response by one period. Each
//!   run's response is therefore counted from its first packet after the
//!   step (the periods lost at the step taken out: h·|r| of IAE and h of
//!   settling time each). Tolerances: IAE within `IAE_TOL_PERIODS` = 2
//!   periods of the full step error (h·|r|) and the 2 % settling time within
//!   `SETTLE_TOL` = 4 h of the simulation's, |e| of the last 20 periods
//!   inside the 2 % band, |y_bus − y_sim| (aligned) at most `DY_TOL` = 1.5
//!   times the simulated response's largest step of y in one period (0.235):
//!   a run shifted by one period more. What remains is the vcan
//!   delay, which the simulation (τ = 0) does not have: measured 1–6 ms,
//!   more under load in the VM; at the step, where u is largest, the law's
//!   delay compensation then gives a different u(k) (1490–1800 against 1886
//!   simulated in the runs measured), and a packet later than its deadline
//!   acts later still. Measured over 31 runs (bus − sim): IAE −0.001 …
//!   +0.047 (≤ 1.6 periods), settling −0.048 … +0.088 s, |Δy| ≤ 1.08 × 0.235.
//!   The step comes at 0.3 s, after the buffer has packets: a loss before the
//!   first packet cannot be bridged by anything;
//! * lost packets were bridged: the plant's stop summary plays buffered
//!   inputs in about as many periods as the gateway dropped packets (both
//!   counted independently from candump on both sides of the gateway), and
//!   holds only rarely;
//! * every packet candump saw decodes with cantools and dbc/dsmc-ppc.dbc,
//!   N = 5, reserved 0, and u0 = u(k) equals the u the controller logged for
//!   that command counter;
//! * forged packets (well-formed FD frames, counter 5 ahead of the newest
//!   real packet, entries beyond u_max; sent by canplayer) that reached the
//!   plant, counted by candump on its interface, are each either a counted
//!   rejection (`u_range`) or dropped by the command counter (the real packet
//!   with that counter came first), none acts, and the loop still settles.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use dsmc_can::can::packet::CommandPacket;
use dsmc_can::can::{BusOptions, CanBus, IdMap, RxEvent};
use dsmc_can::closedloop::trace::{TraceRow, read_trace};
use dsmc_can::config::LoopConfig;
use dsmc_can::demo::compare::{Comparison, compare};

use crate::common::{ChildGuard, TempVcan, candump, project_dir, run_ok};
use crate::harness::*;

const H: f64 = 0.03;
const N: usize = 5;
const P: f64 = 0.3;
const STEP_AT: f64 = 0.3;
/// IAE tolerance in periods of the full step error (see the header).
const IAE_TOL_PERIODS: f64 = 2.0;
/// tests/bus/e2e.rs's 3 h, plus one period for a packet late at the step.
const SETTLE_TOL: f64 = 4.0 * H;
/// Largest |y_bus − y_sim| (aligned) in units of the simulated response's
/// largest step of y in one period: one period of shift (a packet at the
/// step that acts up to h late, which the alignment by lost periods does not
/// see) and the law's different u(k) under the vcan delay (up to 20 %).
const DY_TOL: f64 = 1.5;
const COMMAND_ID: u32 = 0x104;
const LIMIT: Duration = Duration::from_secs(120);

/// An FD-capable (mtu 72) private vcan interface.
fn fd_up(name: &str) {
    run_ok("ip", &["link", "set", "dev", name, "down"]);
    run_ok("ip", &["link", "set", "dev", name, "mtu", "72"]);
    run_ok("ip", &["link", "set", "dev", name, "up"]);
}

fn config() -> String {
    bus_loop(
        "bus test: DC motor, packetized predictive control N = 5, 30 % command loss",
        &[
            "[can]\nfd = true\n",
            &format!("[packetized]\nhorizon = {N}\n"),
            &format!("[reference]\nkind = \"step\"\nvalue = 1.0\nat = {STEP_AT}\n"),
            &format!("[network.ca]\nloss = {{ kind = \"bernoulli\", p = {P} }}\n"),
        ],
    )
}

/// One frame of a candump -L line, classic or FD (`ID##F<data>`).
#[derive(Debug, Clone)]
struct Frame {
    t: f64,
    id: u32,
    fd: bool,
    data: Vec<u8>,
    line: String,
}

fn parse_frames(out: &[u8]) -> Vec<Frame> {
    String::from_utf8_lossy(out)
        .lines()
        .filter_map(|l| {
            let mut it = l.split_whitespace();
            let t = it
                .next()?
                .strip_prefix('(')?
                .strip_suffix(')')?
                .parse()
                .ok()?;
            let _iface = it.next()?;
            let (id, rest) = it.next()?.split_once('#')?;
            let (fd, hex) = match rest.strip_prefix('#') {
                Some(r) => (true, r.get(1..)?),
                None => (false, rest),
            };
            let data = (0..hex.len() / 2)
                .map(|i| u8::from_str_radix(&hex[2 * i..2 * i + 2], 16).ok())
                .collect::<Option<Vec<u8>>>()?;
            Some(Frame {
                t,
                id: u32::from_str_radix(id, 16).ok()?,
                fd,
                data,
                line: l.to_string(),
            })
        })
        .collect()
}

fn stop_dump(d: ChildGuard) -> Vec<Frame> {
    let _ = nix::sys::signal::kill(
        nix::unistd::Pid::from_raw(d.pid() as i32),
        nix::sys::signal::Signal::SIGINT,
    );
    let (out, _) = d.finish(Duration::from_secs(5));
    parse_frames(&out.stdout)
}

fn trace(p: &Path) -> Vec<TraceRow> {
    let text = std::fs::read_to_string(p).unwrap_or_default();
    let end = text.rfind('\n').map_or(0, |i| i + 1);
    read_trace(&text.as_bytes()[..end])
        .map(|t| t.1)
        .unwrap_or_default()
}

fn now_realtime() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs_f64()
}

/// `dsmc sim` of the run's config: its trace.
fn simulate(run: &LoopRun) -> Vec<TraceRow> {
    let out = run.path("sim");
    let o = Command::new(fast_dsmc())
        .args(["sim", "--config"])
        .arg(&run.config)
        .arg("--out")
        .arg(&out)
        .arg("--no-plots")
        .stdin(Stdio::null())
        .output()
        .expect("run dsmc sim");
    assert!(
        o.status.success(),
        "dsmc sim failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    let rows = trace(&out.join("trace.csv"));
    assert!(rows.len() >= 90, "simulation trace has {} rows", rows.len());
    rows
}

/// The number after `label` in the plant's `packetized horizon N = ` line.
fn ppc_count(plant_err: &str, label: &str) -> u64 {
    number_after(plant_err, "packetized horizon N = ", label)
        .unwrap_or_else(|| panic!("no {label:?} in the plant's PPC summary:\n{plant_err}"))
}

/// The PPC loop as it ran: everything the checks need.
struct Ran {
    run: LoopRun,
    _b: TempVcan,
    cfg: LoopConfig,
    plant_err: String,
    ctl_err: String,
    gw_err: String,
    ctl_csv: PathBuf,
    rows: Vec<TraceRow>,
    /// candump on the controller's side (every packet sent) and the plant's.
    on_b: Vec<Frame>,
    on_a: Vec<Frame>,
    /// CLOCK_REALTIME when the plant was told to stop.
    t_stop: f64,
}

/// Gateway, controller, plant (in that order, as `dsmc demo`) on two FD
/// interfaces; `during` runs once the controller has logged 20 samples; then
/// until the plant's trace holds the config's periods, stop plant,
/// controller, gateway.
fn run_loop(during: impl FnOnce(&LoopRun, &[&Daemon])) -> Ran {
    let text = config();
    let cfg = LoopConfig::from_toml_str(&text).unwrap_or_else(|e| panic!("config: {e}"));
    let periods = cfg.periods();
    let run = LoopRun::new(&text);
    let b = TempVcan::new();
    fd_up(run.iface());
    fd_up(&b.name);
    let dump_b = candump(&b.name, &[]);
    let dump_a = candump(run.iface(), &[]);
    // the loss on the command packets alone, so the gateway's lane counts them
    let rule = format!("ba,0x{COMMAND_ID:X},loss=bernoulli:{P}");
    let stats = run.path("gateway.json");
    let gw = run.gateway(
        "gateway",
        &b.name,
        &[
            "--loss-ba",
            "none",
            "--rule",
            &rule,
            "--stats-json",
            stats.to_str().expect("utf8"),
        ],
    );
    let ctl_csv = run.path("ctl.csv");
    let ctl = run.daemon_on(
        "controller",
        "controller",
        &b.name,
        &["--log-csv", ctl_csv.to_str().expect("utf8")],
    );
    let (plant, plant_csv) = run.plant_traced(&[]);
    wait_samples(&ctl_csv, 20, LIMIT, &[&gw, &ctl, &plant]);
    during(&run, &[&gw, &ctl, &plant]);
    wait_until(
        &format!("{periods} plant periods"),
        LIMIT,
        &[&gw, &ctl, &plant],
        || trace(&plant_csv).len() > periods,
    );
    let t_stop = now_realtime();
    let plant_err = plant.stop();
    let ctl_err = ctl.stop();
    let gw_err = gw.stop();
    std::thread::sleep(Duration::from_millis(100));
    let on_b = stop_dump(dump_b);
    let on_a = stop_dump(dump_a);
    for (who, log) in [
        ("plant", &plant_err),
        ("controller", &ctl_err),
        ("gateway", &gw_err),
    ] {
        assert!(!log.contains("panicked"), "{who} panicked:\n{log}");
    }
    Ran {
        rows: trace(&plant_csv),
        run,
        _b: b,
        cfg,
        plant_err,
        ctl_err,
        gw_err,
        ctl_csv,
        on_b,
        on_a,
        t_stop,
    }
}

/// Periods from the step's on, in a row, whose packet never came (`lost_ca`):
/// the plant plays a horizon predicted before the step, which knows nothing
/// of it, so each delays the response by one period.
fn lost_at_step(rows: &[TraceRow]) -> usize {
    let k0 = (STEP_AT / H).round() as u64;
    rows.iter()
        .filter(|r| r.k >= k0)
        .take_while(|r| r.lost_ca)
        .count()
}

/// The bus run against `dsmc sim` of its config (the header's tolerances),
/// each run's response counted from the first period after the step whose
/// packet came.
fn assert_tracks_like_the_simulation(r: &Ran) -> Comparison {
    let sim = simulate(&r.run);
    let c = compare(&r.rows, &sim, r.cfg.periods(), &r.cfg).expect("compare");
    let (mb, ms) = (lost_at_step(&r.rows), lost_at_step(&sim));
    let shift = mb as i64 - ms as i64;
    let sim_y: HashMap<i64, f64> = sim.iter().map(|s| (s.k as i64, s.y)).collect();
    let k0 = (STEP_AT / H).round() as i64;
    let (mut dy, mut t_dy) = (0.0f64, 0.0);
    for row in r
        .rows
        .iter()
        .filter(|row| (row.k as usize) < c.common_periods)
    {
        let k = row.k as i64;
        let ks = if k >= k0 { (k - shift).max(k0 - 1) } else { k };
        if let Some(ys) = sim_y.get(&ks) {
            let d = (row.y - ys).abs();
            if d > dy {
                (dy, t_dy) = (d, row.t);
            }
        }
    }
    let step = 1.0;
    let (ib, is) = (c.bus.iae.expect("bus IAE"), c.sim.iae.expect("sim IAE"));
    let (ib0, is0) = (ib - mb as f64 * H * step, is - ms as f64 * H * step);
    let (tb, ts) = (
        c.bus.settling_time.expect("bus run never settles"),
        c.sim.settling_time.expect("simulation never settles"),
    );
    let (tb0, ts0) = (tb - mb as f64 * H, ts - ms as f64 * H);
    eprintln!(
        "bus vs sim over {} periods: packets lost at the step {mb} vs {ms}; IAE {ib:.4} vs {is:.4},          without those periods {ib0:.4} vs {is0:.4}; settling {tb:.3} vs {ts:.3} s, without them          {tb0:.3} vs {ts0:.3} s; final error {:?} vs {:?}; max |dy| {:.4} at t = {:.2} s unshifted,          {dy:.4} at t = {t_dy:.2} s shifted by {shift} periods",
        c.common_periods, c.bus.final_error, c.sim.final_error, c.max_abs_dy, c.t_max_abs_dy,
    );
    let rows_near_step: String = r
        .rows
        .iter()
        .filter(|row| (row.k as i64) >= k0 - 2 && (row.k as i64) < k0 + 16)
        .map(|row| {
            let s = sim.iter().find(|s| s.k == row.k);
            format!(
                "k {:3} bus y {:.4} u {:9.2} u_a {:9.2} tau_ca {:6.2} ms lost {} | sim y {:.4} u {:9.2} \
                 lost {}\n",
                row.k,
                row.y,
                row.u,
                row.u_a,
                row.tau_ca * 1e3,
                u8::from(row.lost_ca),
                s.map_or(f64::NAN, |s| s.y),
                s.map_or(f64::NAN, |s| s.u),
                s.map_or(9, |s| u8::from(s.lost_ca)),
            )
        })
        .collect();
    let ctx = || {
        format!(
            "{}\n{rows_near_step}--- plant ---\n{}",
            serde_json::to_string(&c).unwrap(),
            r.plant_err
        )
    };
    assert!(c.common_periods + 5 >= r.cfg.periods(), "{}", ctx());
    assert!(c.bus.stable && c.sim.stable, "{}", ctx());
    let iae_tol = IAE_TOL_PERIODS * H * step;
    assert!(
        (ib0 - is0).abs() <= iae_tol,
        "IAE bus {ib0:.4} vs sim {is0:.4} without the periods lost at the step (tolerance \
         {iae_tol:.3})\n{}",
        ctx()
    );
    assert!(
        (tb0 - ts0).abs() <= SETTLE_TOL,
        "settling bus {tb0:.3} s vs sim {ts0:.3} s without the periods lost at the step \
         (tolerance {SETTLE_TOL} s)\n{}",
        ctx()
    );
    let band = c.sim.settling_band;
    let tail: Vec<f64> = r
        .rows
        .iter()
        .filter(|row| (row.k as usize) < c.common_periods)
        .rev()
        .take(20)
        .map(|row| row.e.abs())
        .collect();
    assert!(
        tail.iter().all(|e| *e <= band),
        "|e| of the last 20 periods {tail:?} not inside the band {band}\n{}",
        ctx()
    );
    // the largest change of the simulated y in one period
    let dy_step = sim
        .windows(2)
        .map(|w| (w[1].y - w[0].y).abs())
        .fold(0.0, f64::max);
    assert!(
        dy <= DY_TOL * dy_step,
        "max |y_bus - y_sim| = {dy:.4} at t = {t_dy:.2} s > {DY_TOL} x {dy_step:.4} (the \
         simulated response's largest step in one period)\n{}",
        ctx()
    );
    c
}

/// Command packets in a candump capture (the forged ones left out).
fn packets(frames: &[Frame]) -> Vec<&Frame> {
    frames
        .iter()
        .filter(|f| f.id == COMMAND_ID && !forged(f))
        .collect()
}

const FORGED_U: f32 = 1.0e9;
/// Counter step of a forged packet over the newest real one: ≤ the plant's
/// max_delta_counter (hold_timeout_periods + 1 = 6), and room for the real
/// packets that come while cansend starts.
const FORGE_AHEAD: u8 = 5;

fn forged(f: &Frame) -> bool {
    f.id == COMMAND_ID
        && f.data.len() >= 16
        && f32::from_le_bytes(f.data[12..16].try_into().unwrap()) == FORGED_U
}

/// Commands lost by the gateway in the plant's lifetime, from candump on both
/// sides: (sent, lost, lost before the first one delivered).
fn lost_commands(r: &Ran) -> (usize, usize, usize) {
    let delivered: std::collections::HashSet<&[u8]> =
        packets(&r.on_a).iter().map(|f| f.data.as_slice()).collect();
    let sent: Vec<&Frame> = packets(&r.on_b)
        .into_iter()
        .filter(|f| f.t < r.t_stop)
        .collect();
    let lost = sent
        .iter()
        .filter(|f| !delivered.contains(f.data.as_slice()))
        .count();
    let before_first = sent
        .iter()
        .take_while(|f| !delivered.contains(f.data.as_slice()))
        .count();
    (sent.len(), lost, before_first)
}

/// The gateway's b->a rule lane from its stats JSON: (matched, dropped).
fn gateway_lane(stats: &Path) -> (u64, u64) {
    let text = std::fs::read_to_string(stats).expect("gateway stats JSON");
    let v: serde_json::Value = serde_json::from_str(&text).expect("gateway stats JSON");
    let lane = &v["ba"]["lanes"][0];
    let num = |k: &str| {
        lane[k]
            .as_u64()
            .unwrap_or_else(|| panic!("no {k} in the b->a lane: {text}"))
    };
    (num("matched"), num("dropped"))
}

/// Decode candump lines with cantools and dbc/dsmc-ppc.dbc: one JSON object
/// per frame, {"name", "signals"} or {"error"}.
fn cantools_decode_ppc(lines: &[&Frame]) -> Vec<serde_json::Value> {
    const SCRIPT: &str = r###"
import json, sys, cantools
db = cantools.database.load_file(sys.argv[1])
out = []
for line in sys.stdin:
    p = line.split()
    if len(p) != 3:
        continue
    fid, _, data = p[2].partition("#")
    if data.startswith("#"):
        data = data[2:]
    try:
        m = db.get_message_by_frame_id(int(fid, 16))
        out.append({"name": m.name, "len": len(data) // 2,
                    "signals": m.decode(bytes.fromhex(data), decode_choices=False,
                                        allow_truncated=True)})
    except Exception as e:
        out.append({"id": fid, "error": repr(e)})
json.dump(out, sys.stdout)
"###;
    let text: String = lines.iter().map(|f| format!("{}\n", f.line)).collect();
    let dbc = project_dir().join("dbc/dsmc-ppc.dbc");
    let out = crate::python::run_script(SCRIPT, &[dbc.as_os_str()], &text);
    serde_json::from_slice(&out).expect("cantools JSON")
}

#[test]
fn ppc_loop_with_command_loss_bridges_losses_and_settles_like_the_simulation() {
    let _g = crate::e2e::lock();
    let r = run_loop(|_, _| {});
    let ctx = format!(
        "--- plant ---\n{}\n--- controller ---\n{}\n--- gateway ---\n{}",
        r.plant_err, r.ctl_err, r.gw_err
    );
    assert!(
        r.plant_err.contains("rejected frames 0 (none)"),
        "the plant rejected frames of the controller:\n{ctx}"
    );

    // 1. the trajectory
    assert_tracks_like_the_simulation(&r);

    // 2. lost packets bridged by buffered inputs
    let (sent, lost, lost_first) = lost_commands(&r);
    let (matched, dropped) = gateway_lane(&r.run.path("gateway.json"));
    let (pk, older, after, missing, played, held) = (
        ppc_count(&r.plant_err, "packets buffered "),
        ppc_count(&r.plant_err, "for an older sample "),
        ppc_count(&r.plant_err, "after their period's deadline "),
        ppc_count(&r.plant_err, "periods without their packet "),
        ppc_count(&r.plant_err, "buffered inputs played "),
        ppc_count(&r.plant_err, "held "),
    );
    eprintln!(
        "packets sent {sent} (candump), lost {lost} ({lost_first} before the first delivered); gateway \
         lane matched {matched} dropped {dropped}; plant: buffered {pk} (older {older}, after deadline \
         {after}), periods without their packet {missing}: played {played}, held {held}"
    );
    assert!(sent >= 90, "only {sent} packets sent\n{ctx}");
    // Bernoulli(p) on the packets the plant lived through: 99.9 % interval
    let (n, p) = (sent as f64, P);
    let sd = (n * p * (1.0 - p)).sqrt();
    assert!(
        (lost as f64 - n * p).abs() <= 3.29 * sd,
        "lost {lost} of {sent}; Binomial 99.9 % interval {:.0} ± {:.0}",
        n * p,
        3.29 * sd
    );
    // the gateway's count covers its whole life (packets after the plant stopped too)
    let after_stop = packets(&r.on_b).len() - sent;
    assert!(
        dropped as usize >= lost && dropped as usize <= lost + after_stop,
        "gateway dropped {dropped}, candump: {lost} lost while the plant ran, {after_stop} packets \
         after\n{ctx}"
    );
    // Every packet lost after the first delivered one leaves a period without its
    // packet (the last one or two may fall after the plant's stop); a period
    // without its packet is lost or late (counted `after their period's deadline`
    // or, later still, `for an older sample`).
    let bridgeable = (lost - lost_first) as u64;
    assert!(
        missing + 2 >= bridgeable && missing <= bridgeable + after + older + 2,
        "periods without their packet {missing}, packets lost {bridgeable} (+ late {after} + older \
         {older})\n{ctx}"
    );
    assert_eq!(
        played + held,
        missing,
        "each missing period plays or holds\n{ctx}"
    );
    assert!(played > 0, "no buffered input played\n{ctx}");
    // held: N losses in a row (expected n (1-p) p^N = 0.2 a run), or under load
    // a late packet in a row of losses
    assert!(
        held <= 2 + missing / 10,
        "{held} of {missing} periods held\n{ctx}"
    );
    assert!(
        played + 2 + held >= bridgeable,
        "buffered inputs played {played} for {bridgeable} packets lost\n{ctx}"
    );

    // 3. the packets on the wire decode with cantools and carry the logged u(k)
    let on_b = packets(&r.on_b);
    assert!(on_b.iter().all(|f| f.fd), "a command that is not CAN FD");
    let decoded = cantools_decode_ppc(&on_b);
    assert_eq!(decoded.len(), on_b.len());
    let mut by_seq: HashMap<u64, Vec<f32>> = HashMap::new();
    for row in csv_rows(&r.ctl_csv) {
        if let (Some(s), Some(u)) = (
            row.get("cmd_seq").and_then(|v| v.parse::<u64>().ok()),
            row.get("u").and_then(|v| v.parse::<f64>().ok()),
        ) && u.is_finite()
        {
            by_seq.entry(s).or_default().push(u as f32);
        }
    }
    let map = IdMap::default();
    let (mut checked, mut equal) = (0, 0);
    for (m, f) in decoded.iter().zip(&on_b) {
        assert_eq!(m["name"], "COMMAND_PACKET_0", "{m} ({})", f.line);
        let s = &m["signals"];
        assert_eq!(s["horizon"], N as u64, "{m}");
        assert_eq!(s["reserved"], 0, "{m}");
        assert_eq!(
            m["len"],
            CommandPacket::len_for(N) as u64,
            "packet length {m}"
        );
        // cantools agrees with our decoder
        let wf = dsmc_can::can::WireFrame::new(
            socketcan::Id::Standard(socketcan::StandardId::new(f.id as u16).unwrap()),
            true,
            &f.data,
        );
        let pk = CommandPacket::decode(&wf, &map).unwrap_or_else(|e| panic!("{e}: {}", f.line));
        for (i, u) in pk.horizon().iter().enumerate() {
            let c = s[format!("u{i}")].as_f64().expect("u_i") as f32;
            assert_eq!(c, *u, "u{i} of {}", f.line);
        }
        let seq = s["seq"].as_u64().unwrap();
        let u0 = s["u0"].as_f64().unwrap() as f32;
        if let Some(us) = by_seq.get(&seq) {
            checked += 1;
            equal += usize::from(us.contains(&u0));
        }
    }
    eprintln!(
        "{} packets decoded; u0 = logged u for {equal} of {checked}",
        decoded.len()
    );
    // the constant (stop, fail-safe) packets are not in the log; every law step is
    assert!(
        checked >= 90 && equal == checked,
        "u0 equals the controller's logged u for {equal} of {checked} packets"
    );
}

#[test]
fn forged_packets_are_rejected_or_dropped_and_the_loop_settles() {
    let _g = crate::e2e::lock();
    let map = IdMap::default();
    let mut forged_sent = 0;
    let r = run_loop(|run, diag| {
        let rx = CanBus::open(
            run.iface(),
            BusOptions {
                fd: true,
                ..BusOptions::default()
            },
        )
        .expect("FD raw socket");
        // canplayer started beforehand: one cansend per frame takes 100-300 ms
        // to start in the emulated VM, longer than the counter's room
        let mut player = ChildGuard::spawn(
            Command::new("canplayer")
                .arg("-t")
                .stdin(Stdio::piped())
                .stdout(Stdio::null())
                .stderr(Stdio::piped()),
        );
        let mut feed = player
            .child
            .as_mut()
            .and_then(|c| c.stdin.take())
            .expect("canplayer stdin");
        // its first frame takes a few hundred ms (start-up): one outside the
        // loop's ID block first, which the daemons' kernel filters drop
        writeln!(feed, "(0.000000) {} 7FF#00", run.iface())
            .and_then(|()| feed.flush())
            .expect("write to canplayer");
        std::thread::sleep(Duration::from_millis(500));
        for _ in 0..10 {
            // the newest packet delivered to the plant: forge its counter +
            // FORGE_AHEAD (a gap the counter accepts, so the entries are checked)
            // what queued on the socket meanwhile is old: the next packet after it
            while let Ok(Some(_)) = rx.recv(Some(Duration::from_millis(1))) {}
            let t = Instant::now();
            let real = loop {
                assert!(
                    t.elapsed() < LIMIT,
                    "no packet on the plant's side\n{}",
                    diag.iter()
                        .map(|d| d.stderr())
                        .collect::<Vec<_>>()
                        .join("\n")
                );
                if let Ok(Some(RxEvent::Frame(f))) = rx.recv(Some(Duration::from_millis(200)))
                    && f.frame.raw_id() == COMMAND_ID
                    && let Ok(p) = CommandPacket::decode(&f.frame, &map)
                {
                    break p;
                }
            };
            let mut inputs = [FORGED_U; N];
            inputs[0] = real.inputs[0];
            let p = CommandPacket::new(
                real.seq.wrapping_add(FORGE_AHEAD),
                0,
                real.sample_ref,
                real.t_us,
                &inputs,
            )
            .unwrap();
            let data = p.encode(&map).unwrap();
            let hex: String = data.data().iter().map(|b| format!("{b:02X}")).collect();
            writeln!(feed, "(0.000000) {} {COMMAND_ID:03X}##0{hex}", run.iface())
                .and_then(|()| feed.flush())
                .expect("write to canplayer");
            forged_sent += 1;
            std::thread::sleep(Duration::from_millis(150));
        }
        drop(feed);
        let (out, exited) = player.finish(Duration::from_secs(5));
        assert!(
            exited && out.status.success(),
            "canplayer: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    });
    let received = r.on_a.iter().filter(|f| forged(f)).count() as u64;
    // how long after the real packet it was forged from each came
    let lag_ms: Vec<String> = r
        .on_a
        .iter()
        .filter(|f| forged(f))
        .filter_map(|f| {
            let seq = f.data[0].wrapping_sub(FORGE_AHEAD);
            let real = packets(&r.on_a).into_iter().find(|g| g.data[0] == seq)?;
            Some(format!("{:.0}", (f.t - real.t) * 1e3))
        })
        .collect();
    eprintln!("forged packets came {lag_ms:?} ms after their real one");
    let (total, kinds) = rejected_by_kind(&r.plant_err);
    let k = |name: &str| kinds.get(name).copied().unwrap_or(0);
    let stop = |label: &str| {
        number_after(&r.plant_err, "plant: stopped after", label)
            .unwrap_or_else(|| panic!("no {label:?} in the plant's stop summary"))
    };
    let (dup, ooo, stale) = (stop("duplicate "), stop("out of order "), stop("stale "));
    eprintln!(
        "forged {forged_sent}, seen on the plant's interface {received}; plant rejected {total} \
         ({kinds:?}), duplicate {dup}, out of order {ooo}, stale {stale}"
    );
    assert_eq!(
        received, forged_sent,
        "candump saw {received} of {forged_sent} forged"
    );
    // every forged packet the plant received is counted: a rejection, or the
    // counter dropped it (the real packet with that counter came first)
    assert_eq!(
        total + dup + ooo + stale,
        received,
        "{received} forged packets received: rejected {total} ({kinds:?}), duplicate {dup}, out of \
         order {ooo}, stale {stale}\n{}",
        r.plant_err
    );
    assert_eq!(
        total,
        k("u_range"),
        "rejections other than u_range: {kinds:?}"
    );
    assert!(
        k("u_range") * 2 >= received,
        "only {} of {received} forged packets reached the range check",
        k("u_range")
    );
    // an entry of 1e9 that acted would be clipped to u_max (the loop's own
    // inputs stay below 2000; u is NaN in a period without its packet)
    let u_max: f64 = r
        .plant_err
        .split_once("clipped at u_max = ")
        .and_then(|(_, rest)| rest.split(':').next()?.trim().parse().ok())
        .expect("u_max in the plant's stop summary");
    for row in &r.rows {
        assert!(
            row.u_a.is_finite()
                && row.u_a.abs() < 0.5 * u_max
                && (row.u.is_nan() || row.u.abs() < 0.5 * u_max),
            "a forged entry acted (u_max = {u_max}): {row:?}"
        );
    }
    assert_tracks_like_the_simulation(&r);
}
