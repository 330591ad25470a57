//! The gateway's STATUS frame, pure: its fault bits come from the counters'
//! change since the previous frame.

use super::stats::DirSnapshot;
use crate::can::{IdMap, NodeKind, NodeState, Status, WireFrame, fault};

/// The STATUS frame for counters `cur` (both directions) after `prev`; the
/// link's INTERFACE_DOWN bit comes in `link_faults`.
pub fn status_frame(
    ids: &IdMap,
    seq: u8,
    state: NodeState,
    cur: [DirSnapshot; 2],
    prev: [DirSnapshot; 2],
    link_faults: u16,
) -> Option<WireFrame> {
    let d = |f: fn(&DirSnapshot) -> u64| {
        (0..2)
            .map(|i| f(&cur[i]).saturating_sub(f(&prev[i])))
            .sum::<u64>()
    };
    // INTERFACE_DOWN from the interfaces' LinkWatch: while one is down and
    // for 1 s / 3 heartbeats after it is back.
    let mut faults = link_faults & fault::INTERFACE_DOWN;
    if d(|s| s.malformed) > 0 {
        faults |= fault::BAD_FRAMES;
    }
    if d(|s| s.dropped_overflow + s.tx_errors) > 0 {
        faults |= fault::TX_OVERFLOW;
    }
    if d(|s| s.error_frames) > 0 {
        faults |= fault::BUS_ERROR;
    }
    if d(|s| s.late) > 0 {
        faults |= fault::DEADLINE_MISS;
    }
    let st = Status {
        node: NodeKind::Gateway,
        seq,
        state,
        faults,
        rejected: (cur[0].malformed + cur[1].malformed) as u16,
        lost: (cur[0].dropped() + cur[1].dropped()) as u16,
    };
    st.encode(ids).ok()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::can::Message;

    fn decode(f: &WireFrame, ids: &IdMap) -> Status {
        match Message::decode_frame(f, ids).unwrap() {
            Message::Status(s) => s,
            m => panic!("not a STATUS: {m:?}"),
        }
    }

    #[test]
    fn status_faults_follow_the_change_of_the_counters_since_the_last_frame() {
        let ids = IdMap::default();
        let prev = [DirSnapshot::default(); 2];
        let quiet = status_frame(&ids, 3, NodeState::Running, prev, prev, 0).unwrap();
        let s = decode(&quiet, &ids);
        assert_eq!((s.node, s.seq, s.faults), (NodeKind::Gateway, 3, 0));
        let mut cur = prev;
        cur[0].malformed = 2;
        cur[1].late = 1;
        cur[1].dropped_model = 5;
        let f = status_frame(
            &ids,
            4,
            NodeState::Running,
            cur,
            prev,
            fault::INTERFACE_DOWN,
        )
        .unwrap();
        let s = decode(&f, &ids);
        assert_eq!(
            s.faults,
            fault::BAD_FRAMES | fault::DEADLINE_MISS | fault::INTERFACE_DOWN
        );
        assert_eq!((s.rejected, s.lost), (2, 5));
        // the same counters one frame later: no new faults, totals stay
        let s = decode(
            &status_frame(&ids, 5, NodeState::Running, cur, cur, 0).unwrap(),
            &ids,
        );
        assert_eq!(s.faults, 0);
        assert_eq!((s.rejected, s.lost), (2, 5));
    }
}
