//! Which clock each measured delay came from, for the summaries: the RX
//! times of the frames a daemon received (adapter hardware stamp, kernel
//! software stamp, or user-space time when no kernel stamp came), and the
//! sources of the controller's τsc (sender stamp → RX stamp, SYNC-relative,
//! gateway report, held).

use crate::can::StampClock;

/// Frames received, by the clock of their RX time.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RxClocks {
    /// [hardware, kernel, user].
    counts: [u64; 3],
}

impl RxClocks {
    pub fn note(&mut self, c: StampClock) {
        self.counts[match c {
            StampClock::Hardware => 0,
            StampClock::Kernel => 1,
            StampClock::User => 2,
        }] += 1;
    }
    pub fn count(&self, c: StampClock) -> u64 {
        self.counts[match c {
            StampClock::Hardware => 0,
            StampClock::Kernel => 1,
            StampClock::User => 2,
        }]
    }

    /// e.g. `RX times: 1200 kernel software stamp (CLOCK_REALTIME)`; only the
    /// clocks that occurred.
    pub fn summary(&self) -> String {
        let parts: Vec<String> = [StampClock::Hardware, StampClock::Kernel, StampClock::User]
            .into_iter()
            .filter(|&c| self.count(c) > 0)
            .map(|c| format!("{} {}", self.count(c), c.name()))
            .collect();
        if parts.is_empty() {
            "RX times: no frames".into()
        } else {
            format!("RX times: {}", parts.join(", "))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summary_names_only_the_clocks_seen() {
        let mut c = RxClocks::default();
        assert_eq!(c.summary(), "RX times: no frames");
        c.note(StampClock::Kernel);
        c.note(StampClock::Kernel);
        c.note(StampClock::Hardware);
        assert_eq!(
            c.summary(),
            "RX times: 1 adapter hardware clock, 2 kernel software stamp (CLOCK_REALTIME)"
        );
        assert_eq!(c.count(StampClock::User), 0);
    }
}
