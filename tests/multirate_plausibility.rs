//! The range check of the controller's multirate output samples (SENSOR_j,
//! kind = output; issue 17 item 15's robustness): a y no state within
//! ±`limits.x_max` can give (|y| > Σ |c_i| x_max_i) is a counted, logged
//! rejection (`y_range`) that never reaches the output stack or the
//! estimator; y up to the bound is used.

use dsmc_can::can::{IdMap, Message, SampleKind, SensorFrame, stamp_us};
use dsmc_can::config::LoopConfig;
use dsmc_can::daemon::controller::{ControllerCore, StepKind};
use dsmc_can::daemon::reject::RejectCounts;

#[path = "support/loop_toml.rs"]
mod loop_toml;

const H_NS: i64 = 30_000_000;
const ZETA_NS: i64 = 10_000_000;
const T0: i64 = 1_765_000_000_000_000_000;

fn cfg(extra: &str) -> LoopConfig {
    let src = loop_toml::dc_motor_loop(&format!(
        "[law]\nkind = \"multirate\"\npsi = 1500.0\nlambda = 3\n{extra}"
    ));
    LoopConfig::from_toml_str(&src).unwrap_or_else(|e| panic!("test config: {e}"))
}

fn output(k: u64, j: usize, y: f32) -> Message {
    let map = IdMap::default();
    let f = SensorFrame {
        seq: k as u8,
        index: j as u8,
        count: 3,
        kind: SampleKind::Output,
        t_us: stamp_us(T0 + k as i64 * H_NS + j as i64 * ZETA_NS),
        value: y,
    }
    .encode(&map)
    .expect("encode");
    Message::decode_frame(&f, &map).expect("decode")
}

/// Periods 0 ..= `periods` of outputs `y(k, j)` into a fresh core: the
/// rejections and the kinds of the steps.
fn run(
    c: &LoopConfig,
    periods: u64,
    y: impl Fn(u64, usize) -> f32,
) -> (RejectCounts, Vec<StepKind>, u64) {
    let mut core = ControllerCore::new(c, None).expect("controller");
    let mut rej = RejectCounts::default();
    let mut kinds = Vec::new();
    for k in 0..=periods {
        for j in 0..3 {
            let rx = T0 + k as i64 * H_NS + j as i64 * ZETA_NS + 1_000_000;
            while let Some(s) = core.poll_deadline(rx) {
                kinds.push(s.kind);
            }
            for s in core
                .on_message(&output(k, j, y(k, j)), rx, &mut rej)
                .into_iter()
                .flatten()
            {
                kinds.push(s.kind);
            }
        }
    }
    (rej, kinds, core.stats().packets_implausible)
}

#[test]
fn a_wild_output_sample_is_a_counted_rejection_never_stacked() {
    // the DC motor's y is the angle (C = [1, 0]): |y| ≤ x_max[0] = 10
    let c = cfg("[limits]\nx_max = [10.0, 50.0]\n");
    let (rej, kinds, implausible) = run(&c, 6, |k, j| if k == 3 && j == 1 { 1.0e6 } else { 0.1 });
    assert_eq!((rej.y_range, implausible), (1, 1), "{rej:?}");
    assert_eq!(rej.total(), 1, "{}", rej.summary());
    assert!(rej.summary().contains("y_range=1"), "{}", rej.summary());
    // period 4 steps on period 3's stack, which lacks the rejected output
    assert_eq!(kinds.len(), 7, "one step per period: {kinds:?}");
    assert_eq!(kinds[4], StepKind::Partial, "{kinds:?}");
    assert!(
        kinds
            .iter()
            .enumerate()
            .all(|(k, s)| k == 4 || *s == StepKind::Sample),
        "{kinds:?}"
    );
    // at the bound: used
    let (rej, kinds, _) = run(&c, 3, |_, _| -10.0);
    assert_eq!(rej.total(), 0, "{}", rej.summary());
    assert!(kinds.iter().all(|s| *s == StepKind::Sample), "{kinds:?}");
    // without [limits] the bound is the default x_max (1e6) on the angle
    let (rej, _, _) = run(
        &cfg(""),
        3,
        |k, j| if k == 2 && j == 2 { -2.0e6 } else { 0.0 },
    );
    assert_eq!(rej.y_range, 1, "{rej:?}");
}
