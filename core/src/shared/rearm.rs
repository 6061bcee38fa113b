//! Re-arming after a transient fault, for both station cores. Pure: time
//! comes in as an argument.
//!
//! A hazard (overfill, overpressure, a stuck valve, a leak, a return against
//! the line, a phase timeout, a sensor reporting itself bad) latches until
//! the operator starts the station again. A transient fault (an instrument
//! silent, its data or its heartbeat) is the instrument's, and an unattended
//! station must not stop measuring for good after a one-second blip: once
//! every required instrument has been heard for `rearm_after_s` the station
//! re-arms on its own and, if it was cycling, cycles on. At most
//! `rearm_max_per_hour` re-arms in any hour; after that the fault latches
//! as a hazard does. Each re-arm goes out on the phase change that leaves
//! `faulted`, so it is stored with it.
//!
//! This module decides when; the latch ([`super::Latch`]) holds it, and the
//! cores make the transition.

use crate::record::{Interlock, Rearmed};
use std::collections::VecDeque;
use std::time::Duration;

/// The longest `rearm_after_s` a config may give (a day).
pub const REARM_AFTER_MAX_S: f64 = crate::config::DURATION_MAX_S;

/// An hour, the span of the re-arm cap.
const HOUR: Duration = Duration::from_secs(3600);

/// The policy, from the station's config.
#[derive(Debug, Clone, Copy)]
pub(crate) struct RearmPolicy {
    /// Every required instrument heard for this long before a re-arm.
    pub(crate) after: Duration,
    /// Re-arms allowed in any hour (0: every fault latches).
    pub(crate) max_per_hour: u32,
}

impl RearmPolicy {
    /// The policy of `rearm_after_s` and `rearm_max_per_hour` (validated:
    /// 0 to [`REARM_AFTER_MAX_S`]; anything else never re-arms).
    pub(crate) fn from_config(rearm_after_s: f64, max_per_hour: u32) -> Self {
        match Duration::try_from_secs_f64(rearm_after_s) {
            Ok(after) if rearm_after_s <= REARM_AFTER_MAX_S => RearmPolicy {
                after,
                max_per_hour,
            },
            _ => RearmPolicy {
                after: Duration::ZERO,
                max_per_hour: 0,
            },
        }
    }
}

/// What the latch holds, for the re-arm: which transient causes, and whether
/// anything else (a hazard) latched with them.
#[derive(Debug, Clone, Default)]
pub(crate) struct Rearm {
    /// Transient causes latched since the last start or re-arm, as the
    /// component and channel (`HPG2 data`).
    causes: Vec<String>,
    /// A hazard latched too: only the operator re-arms.
    hazard: bool,
    /// Whether the station was cycling (or about to) when it first tripped.
    resume: bool,
    /// Since when every required instrument has been heard, while latched on
    /// transient causes only.
    healthy_since: Option<Duration>,
    /// When the re-arms of the last hour happened.
    recent: VecDeque<Duration>,
    /// The cap was reached: latched until the operator's start.
    exhausted: bool,
}

impl Rearm {
    /// `interlock` tripped (`running`: the station was cycling).
    pub(crate) fn tripped(&mut self, interlock: &Interlock, running: bool) {
        if self.causes.is_empty() && !self.hazard {
            self.resume = running;
        }
        match interlock.transient_cause() {
            Some(cause) => {
                if !self.causes.contains(&cause) {
                    self.causes.push(cause);
                }
            }
            // The bus loss has its own resume (`BusLink`); anything else is a
            // hazard.
            None => self.hazard |= !matches!(interlock, Interlock::BusLost { .. }),
        }
        self.healthy_since = None;
    }

    /// The operator started the station: the latch and the cap begin again.
    pub(crate) fn cleared(&mut self) {
        *self = Rearm::default();
    }

    /// Whether a re-arm may come: transient causes only, the cap not reached.
    fn eligible(&self) -> bool {
        !self.causes.is_empty() && !self.hazard && !self.exhausted
    }

    /// The latched station's instruments at `now` (`healthy`: every required
    /// one heard within its bounds, the bus up). Returns the re-arm when it
    /// is due, with whether to resume cycling.
    pub(crate) fn poll(
        &mut self,
        now: Duration,
        healthy: bool,
        policy: RearmPolicy,
    ) -> Option<(Rearmed, bool)> {
        if !self.eligible() {
            return None;
        }
        if !healthy {
            self.healthy_since = None;
            return None;
        }
        let since = *self.healthy_since.get_or_insert(now);
        if now < since + policy.after {
            return None;
        }
        while self
            .recent
            .front()
            .is_some_and(|&t| now.saturating_sub(t) >= HOUR)
        {
            self.recent.pop_front();
        }
        if self.recent.len() >= policy.max_per_hour as usize {
            self.exhausted = true;
            tracing::warn!(
                causes = ?self.causes,
                max_per_hour = policy.max_per_hour,
                "transient faults: re-arm cap reached; latched until the operator's start"
            );
            return None;
        }
        self.recent.push_back(now);
        let rearmed = Rearmed {
            causes: std::mem::take(&mut self.causes),
            healthy_s: (now - since).as_secs_f64(),
            in_last_hour: self.recent.len() as u32,
        };
        self.healthy_since = None;
        Some((rearmed, std::mem::take(&mut self.resume)))
    }

    /// When [`Rearm::poll`] has work: the healthy span's end.
    pub(crate) fn deadline(&self, policy: RearmPolicy) -> Option<Duration> {
        if !self.eligible() {
            return None;
        }
        self.healthy_since.map(|s| s + policy.after)
    }

    /// Whether a re-arm is still possible (the latch holds transient causes
    /// only and the cap is not reached): the cores then poll for health.
    pub(crate) fn pending(&self) -> bool {
        self.eligible()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(n: u64) -> Duration {
        Duration::from_secs(n)
    }

    fn silent(c: &str) -> Interlock {
        Interlock::InstrumentSilent {
            component: c.into(),
            channel: "data",
            silent_s: 1.0,
        }
    }

    const POLICY: RearmPolicy = RearmPolicy {
        after: Duration::from_secs(30),
        max_per_hour: 3,
    };

    #[test]
    fn a_transient_fault_rearms_after_the_healthy_span_and_a_hazard_never() {
        let mut r = Rearm::default();
        r.tripped(&silent("PG8"), true);
        assert!(r.poll(s(10), true, POLICY).is_none(), "healthy from 10 s");
        assert_eq!(r.deadline(POLICY), Some(s(40)));
        assert!(r.poll(s(20), false, POLICY).is_none(), "silent again");
        assert!(r.poll(s(25), true, POLICY).is_none());
        assert!(r.poll(s(54), true, POLICY).is_none(), "healthy only 29 s");
        let (rearmed, resume) = r.poll(s(55), true, POLICY).unwrap();
        assert!(resume);
        assert_eq!(rearmed.causes, ["PG8 data"]);
        assert_eq!(rearmed.healthy_s, 30.0);
        assert_eq!(rearmed.in_last_hour, 1);
        assert!(r.poll(s(200), true, POLICY).is_none(), "nothing latched");

        let mut r = Rearm::default();
        r.tripped(&silent("PG8"), true);
        r.tripped(&Interlock::TankOverpressure { pressure_pa: 9e5 }, true);
        assert!(r.poll(s(0), true, POLICY).is_none());
        assert!(r.poll(s(3600), true, POLICY).is_none(), "a hazard latches");
        assert_eq!(r.deadline(POLICY), None);
    }

    #[test]
    fn the_cap_latches_until_the_operator_starts() {
        let mut r = Rearm::default();
        let mut t = 0;
        for i in 1..=3 {
            r.tripped(&silent("LT14"), true);
            r.poll(s(t), true, POLICY);
            t += 30;
            let (rearmed, _) = r.poll(s(t), true, POLICY).unwrap();
            assert_eq!(rearmed.in_last_hour, i);
            t += 100;
        }
        r.tripped(&silent("LT14"), true);
        r.poll(s(t), true, POLICY);
        assert!(
            r.poll(s(t + 30), true, POLICY).is_none(),
            "fourth in the hour"
        );
        assert!(!r.pending());
        assert!(r.poll(s(t + 7200), true, POLICY).is_none(), "latched");
        r.cleared();
        r.tripped(&silent("LT14"), false);
        r.poll(s(t + 8000), true, POLICY);
        let (_, resume) = r.poll(s(t + 8030), true, POLICY).unwrap();
        assert!(!resume, "it was idle when it tripped");
    }
}
