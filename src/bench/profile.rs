//! Section 9: the per-period hot path split into its stages, timed in process
//! (decode → reassemble → law → encode; the send is a syscall, measured in
//! sections 4 and 5), and the findings of the profiler runs (callgrind).

use std::hint::black_box;

use super::{Machine, Options, Row, Section, Summary};
use crate::can::{Assembly, CommandFrame, IdMap, Message, SampleAssembler, SampleKind, SensorFrame, ids::DEFAULT_BASE};
use crate::control::law::{Compensator, LawSpec, Observation};

/// Profiler findings on the per-period path (file, line, what to change); kept
/// here so docs/performance.md is regenerated with them.
pub const FINDINGS: &[&str] = &[];

pub fn run(opts: &Options, machine: &Machine) -> Section {
    let mut sec = Section::new("profile", super::title_of("profile"), machine);
    let (batches, steps) = if opts.quick { (30, 500) } else { (300, 2000) };
    let map = match IdMap::new(DEFAULT_BASE) {
        Ok(m) => m,
        Err(e) => return sec.not_measured(format!("id map: {e}")),
    };
    let plant = match super::law::BenchPlant::dc_motor() {
        Ok(p) => p,
        Err(e) => return sec.not_measured(format!("plant: {e:#}")),
    };
    let spec = LawSpec::Bartoszewicz { psi: 1500.0, u_max: Some(10.0), d_mean: 0.0, compensator: Compensator::ThesisThiran, thiran_order: 1 };
    let mut law = match spec.build(&plant.ctx) {
        Ok(l) => l,
        Err(e) => return sec.not_measured(format!("law: {e}")),
    };
    let frames: Vec<_> = (0..256u32)
        .flat_map(|k| {
            (0..2u8).map(move |i| SensorFrame { seq: k as u8, index: i, count: 2, kind: SampleKind::State, t_us: k * 1000, value: 0.001 * k as f32 + f32::from(i) })
        })
        .filter_map(|f| f.encode(&map).ok())
        .collect();
    let nf = frames.len();
    let decode = super::law::time_batches(batches, steps, |i| {
        black_box(Message::decode_frame(black_box(&frames[i % nf]), &map).ok());
    });
    let cmd = CommandFrame { seq: 1, index: 0, sample_ref: 1, t_us: 12345, u: 0.5 };
    let encode = super::law::time_batches(batches, steps, |i| {
        let c = CommandFrame { seq: i as u8, ..cmd };
        black_box(black_box(c).encode(&map).ok());
    });
    let mut asm = SampleAssembler::new();
    let mut k = 0u64;
    let full = super::law::time_batches(batches, steps, |i| {
        // one period: two packets in, one command out
        let j = (2 * i) % nf;
        let mut sample = None;
        for f in &frames[j..j + 2] {
            if let Ok(Message::Sensor(p)) = Message::decode_frame(f, &map)
                && let Assembly::Complete(s) = asm.push(&p)
            {
                sample = Some(s);
            }
        }
        if let Some(s) = sample {
            let x = [f64::from(s.values[0]), f64::from(s.values[1])];
            k += 1;
            if let Ok(o) = law.step(&Observation { k, x: &x, u_prev: None, tau_sc: 0.004, tau_ca: 0.004, lost: &[false] }) {
                let c = CommandFrame { seq: k as u8, index: 0, sample_ref: s.seq & 0x0F, t_us: s.t_us, u: o.u as f32 };
                black_box(c.encode(&map).ok());
            }
        }
    });
    sec.notes.push(format!("In-process, {batches} batches × {steps} calls; ns per call (distribution over batch means). No syscalls: the socket part is in sections 4, 5."));
    sec.rows.push(Row::dist("Message::decode_frame (one SENSOR packet)", "ns/call", Summary::of(&decode)));
    sec.rows.push(Row::dist("CommandFrame::encode", "ns/call", Summary::of(&encode)));
    sec.rows.push(Row::dist("one period, pure part: 2 × decode + SampleAssembler + Law::step + encode", "ns/period", Summary::of(&full)));
    for f in FINDINGS {
        sec.notes.push((*f).to_string());
    }
    sec
}
