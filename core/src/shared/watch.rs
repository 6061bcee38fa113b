//! Liveness of one required instrument: when its data and heartbeat were last
//! heard, its sequence counter, and which silence has been reported. Shared by
//! both station cores; pure, time comes in as an argument.

use crate::record::Interlock;
use protocol::Component;
use std::time::Duration;

/// Counters not newer than the last one, in a row, taken as a restarted
/// node's counter.
pub(crate) const RESYNC_AFTER: u8 = 4;

/// What a measurement is to its watch.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Arrival {
    /// Newer than the last: use it; `lost` frames were missed between.
    Fresh {
        /// Counter values skipped.
        lost: u64,
    },
    /// Counted lost when a newer one came, and here now: no longer lost,
    /// but older than a reading already used, so dropped.
    Late,
    /// A duplicate, or too old to tell: drop it.
    Repeat,
}

/// One instrument's liveness.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Watch {
    last_data: Duration,
    last_heartbeat: Duration,
    last_seq: Option<u8>,
    /// Which of the 64 counters up to `last_seq` have arrived (bit `i`:
    /// `last_seq − i`), as an anti-replay window does it.
    seen: u64,
    /// Measurements in a row that were repeats.
    behind: u8,
    data_alarmed: bool,
    heartbeat_alarmed: bool,
}

impl Watch {
    /// Heard at `now` (start-up grace: both timeouts count from here).
    pub(crate) fn new(now: Duration) -> Self {
        Watch {
            last_data: now,
            last_heartbeat: now,
            last_seq: None,
            seen: 0,
            behind: 0,
            data_alarmed: false,
            heartbeat_alarmed: false,
        }
    }

    /// A heartbeat arrived.
    pub(crate) fn heartbeat(&mut self, now: Duration) {
        // Never earlier than a stall's excuse ([`Watch::excuse`]): a frame
        // queued during the stall is older than the time listening resumed.
        self.last_heartbeat = self.last_heartbeat.max(now);
        self.heartbeat_alarmed = false;
    }

    /// A measurement with counter `seq` arrived at `now`: is it news?
    ///
    /// The counter is read as a serial number (8 bits): up to 127 ahead of
    /// the last one is newer, and the gap is counted as lost. Behind it, a
    /// window of the last 64 counters tells a late frame (one counted lost,
    /// overtaken by a newer one: no longer lost, but too old to use) from a
    /// duplicate. [`RESYNC_AFTER`] repeats in a row mean the node restarted
    /// its counter, and the next is taken as news.
    pub(crate) fn data(&mut self, now: Duration, seq: u8) -> Arrival {
        let lost = match self.last_seq {
            None => 0,
            Some(p) => match seq.wrapping_sub(p) {
                ahead @ 1..=127 => {
                    self.seen = self.seen.checked_shl(u32::from(ahead)).unwrap_or(0);
                    u64::from(ahead - 1)
                }
                _ => {
                    let back = p.wrapping_sub(seq);
                    let bit = 1u64.checked_shl(u32::from(back)).unwrap_or(0);
                    if bit != 0 && self.seen & bit == 0 {
                        self.seen |= bit;
                        return Arrival::Late;
                    }
                    if self.behind + 1 < RESYNC_AFTER {
                        self.behind += 1;
                        return Arrival::Repeat;
                    }
                    self.seen = 0;
                    0
                }
            },
        };
        self.seen |= 1;
        self.behind = 0;
        self.last_data = self.last_data.max(now);
        self.data_alarmed = false;
        self.last_seq = Some(seq);
        Arrival::Fresh { lost }
    }

    /// The station could not listen for `gap` up to `now` (the daemon was
    /// stalled: stopped, swapped out, starved): silence is counted on the
    /// time it listened, so both clocks move on by `gap` (never past `now`).
    /// A node that really went silent then trips its bound after listening
    /// resumed; frames queued during the stall (kernel timestamps inside it)
    /// do not move the clocks back.
    pub(crate) fn excuse(&mut self, gap: Duration, now: Duration) {
        self.last_data = (self.last_data + gap).min(now).max(self.last_data);
        self.last_heartbeat = (self.last_heartbeat + gap)
            .min(now)
            .max(self.last_heartbeat);
    }

    /// Heard within both bounds: no silence raised since it was last heard.
    pub(crate) fn healthy(&self) -> bool {
        !self.data_alarmed && !self.heartbeat_alarmed
    }

    /// The next time this watch can raise an alarm.
    pub(crate) fn deadline(&self, data: Duration, heartbeat: Duration) -> Option<Duration> {
        let d = (!self.data_alarmed).then_some(self.last_data + data);
        let h = (!self.heartbeat_alarmed).then_some(self.last_heartbeat + heartbeat);
        match (d, h) {
            (Some(a), Some(b)) => Some(a.min(b)),
            (a, b) => a.or(b),
        }
    }

    /// The silences of `component` due at `now`, each once until it is heard
    /// again, as interlocks with their messages.
    pub(crate) fn silences(
        &mut self,
        component: Component,
        now: Duration,
        data: Duration,
        heartbeat: Duration,
    ) -> Vec<(Interlock, String)> {
        let mut out = Vec::new();
        if !self.data_alarmed && now >= self.last_data + data {
            self.data_alarmed = true;
            let silent_s = (now - self.last_data).as_secs_f64();
            out.push((
                Interlock::InstrumentSilent {
                    component: component.tag().into(),
                    channel: "data",
                    silent_s,
                },
                format!("no data from {component} for {silent_s:.1} s"),
            ));
        }
        if !self.heartbeat_alarmed && now >= self.last_heartbeat + heartbeat {
            self.heartbeat_alarmed = true;
            let silent_s = (now - self.last_heartbeat).as_secs_f64();
            out.push((
                Interlock::InstrumentSilent {
                    component: component.tag().into(),
                    channel: "heartbeat",
                    silent_s,
                },
                format!("no heartbeat from {component} for {silent_s:.1} s"),
            ));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(n: u64) -> Duration {
        Duration::from_millis(n)
    }

    #[test]
    fn duplicates_and_overtaken_frames_are_not_news() {
        let mut w = Watch::new(ms(0));
        assert_eq!(w.data(ms(100), 10), Arrival::Fresh { lost: 0 });
        assert_eq!(w.data(ms(200), 10), Arrival::Repeat, "a duplicate");
        assert_eq!(w.data(ms(300), 12), Arrival::Fresh { lost: 1 });
        assert_eq!(w.data(ms(310), 11), Arrival::Late, "overtaken");
        assert_eq!(w.data(ms(320), 11), Arrival::Repeat, "and again");
        assert_eq!(w.data(ms(400), 13), Arrival::Fresh { lost: 0 });
        // Across the wrap.
        let mut w = Watch::new(ms(0));
        w.data(ms(0), 254);
        assert_eq!(w.data(ms(1), 1), Arrival::Fresh { lost: 2 });
        assert_eq!(w.data(ms(2), 255), Arrival::Late);
        assert_eq!(w.data(ms(3), 254), Arrival::Repeat);
    }

    #[test]
    fn a_restarted_counter_is_taken_after_a_few() {
        let mut w = Watch::new(ms(0));
        // Counters up to 50, then the node restarts at 0: 0 is 50 behind.
        for seq in 0..=50 {
            w.data(ms(0), seq);
        }
        for (i, seq) in (0..RESYNC_AFTER - 1).enumerate() {
            assert_eq!(w.data(ms(i as u64 + 1), seq), Arrival::Repeat);
        }
        assert_eq!(
            w.data(ms(10), RESYNC_AFTER - 1),
            Arrival::Fresh { lost: 0 },
            "the node restarted"
        );
        assert_eq!(w.data(ms(11), RESYNC_AFTER), Arrival::Fresh { lost: 0 });
    }

    #[test]
    fn a_stall_is_not_silence_but_silence_after_it_still_trips() {
        let (data, hb) = (ms(1500), ms(5000));
        let mut w = Watch::new(ms(0));
        w.data(ms(1000), 1);
        w.heartbeat(ms(1000));
        // The loop was stopped from 1.1 s to 5.1 s: nothing heard in it.
        w.excuse(ms(4000), ms(5100));
        assert!(w.silences(Component::Gauge5, ms(5100), data, hb).is_empty());
        // A frame queued during the stall (kernel time 2 s) is heard, and
        // does not take back the excuse.
        w.data(ms(2000), 2);
        assert!(w.silences(Component::Gauge5, ms(6000), data, hb).is_empty());
        // Nothing more: silent 1.5 s of listening after the stall, it trips.
        let alarms = w.silences(Component::Gauge5, ms(6500), data, hb);
        assert_eq!(alarms.len(), 1, "{alarms:?}");
        // Without the excuse the same stall is blamed on the instrument.
        let mut w = Watch::new(ms(0));
        w.data(ms(1000), 1);
        w.heartbeat(ms(1000));
        assert_eq!(w.silences(Component::Gauge5, ms(5100), data, hb).len(), 1);
    }

    #[test]
    fn a_repeat_does_not_count_as_hearing_the_node() {
        let mut w = Watch::new(ms(0));
        w.data(ms(0), 5);
        w.data(ms(900), 5);
        let alarms = w.silences(Component::FlowMeter9, ms(1000), ms(1000), ms(60_000));
        assert_eq!(alarms.len(), 1, "silent since 0 ms: {alarms:?}");
    }
}
