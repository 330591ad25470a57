//! Host tests of the gateway's pure core (`daemon::gateway::shaper`): rule
//! precedence, per-frame vs per-sample decisions, FIFO vs reorder, counters,
//! delay reports. Times are synthetic; no sockets.

use std::sync::Arc;

use dsmc_can::can::{
    CommandFrame, Direction, FrameKind, IdMap, SampleKind, SensorFrame, WireFrame,
};
use dsmc_can::config::daemon::{Direction as RuleDir, GatewayRule, Granularity};
use dsmc_can::daemon::gateway::shaper::{Ingress, Shaper, ShaperConfig};
use dsmc_can::daemon::gateway::stats::DirCounters;
use dsmc_can::net::{DelaySpec, LinkSpec, LossSpec, OrderPolicy};
use socketcan::{ExtendedId, Id, StandardId};

const MS: u64 = 1_000_000;
/// Realtime − monotonic of the synthetic clocks.
const OFFSET: i64 = 1_700_000_000_000_000_000;

fn cfg(delay: DelaySpec, loss: LossSpec) -> ShaperConfig {
    ShaperConfig {
        direction: Direction::AtoB,
        default_link: LinkSpec { delay, loss },
        default_key: "network.sc".into(),
        default_stream: "sc".into(),
        rules: Vec::new(),
        seed: 3,
        granularity: Granularity::Frame,
        order: OrderPolicy::FifoPerId,
        ids: IdMap::default(),
        reports: true,
        queue_capacity: 1024,
        late_threshold_ns: MS,
    }
}

fn shaper(c: &ShaperConfig) -> Shaper {
    Shaper::new(c, Arc::new(DirCounters::default())).expect("build shaper")
}

fn std_frame(id: u16, data: &[u8]) -> WireFrame {
    WireFrame::new(Id::Standard(StandardId::new(id).expect("id")), false, data)
}

fn push(sh: &mut Shaper, f: WireFrame, t_mono: u64) -> Ingress {
    sh.ingress(f, t_mono as i64 + OFFSET, t_mono)
}

/// Pops everything, sending "on time", and returns (first data byte, release).
fn drain(sh: &mut Shaper) -> Vec<(u8, u64)> {
    let mut out = Vec::new();
    while let Some(t) = sh.next_release() {
        let r = sh.pop_due(t).expect("due at its release time");
        sh.sent(&r, r.release as i64 + OFFSET);
        out.push((r.item.frame.data[0], r.release));
    }
    out
}

#[test]
fn uniform_delay_reorders_only_without_fifo() {
    let mut c = cfg(DelaySpec::Uniform { min: 0.0, max: 0.05 }, LossSpec::None);
    for (order, want_inversions) in [(OrderPolicy::FifoPerId, false), (OrderPolicy::AllowReorder, true)] {
        c.order = order;
        let mut sh = shaper(&c);
        for k in 0..60u8 {
            push(&mut sh, std_frame(0x123, &[k]), 1000 * MS + u64::from(k) * 2 * MS);
        }
        let got: Vec<u8> = drain(&mut sh).into_iter().map(|x| x.0).collect();
        let inv = got.windows(2).filter(|w| w[0] > w[1]).count();
        assert_eq!(inv > 0, want_inversions, "{order:?}: {inv} inversions in {got:?}");
    }
}
