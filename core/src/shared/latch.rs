//! The latch: which causes have tripped since the operator's last start,
//! each kept once by its typed key ([`InterlockKey`]), and the re-arm of
//! transient ones (module `rearm`). Pure: time comes in as an argument.

use super::rearm::{Rearm, RearmPolicy};
use crate::record::{Interlock, InterlockKey, InterlockKind, Rearmed};
use std::time::Duration;

/// A station's latched causes and its re-arm.
#[derive(Debug, Clone)]
pub(crate) struct Latch {
    /// The causes latched since the last start (or re-arm, or the bus's
    /// return).
    raised: Vec<InterlockKey>,
    /// Whether the latch may re-arm itself (transient causes only).
    rearm: Rearm,
    policy: RearmPolicy,
    /// The re-arm the next phase change carries.
    rearmed: Option<Rearmed>,
}

impl Latch {
    /// Nothing latched; re-arming by `policy`.
    pub(crate) fn new(policy: RearmPolicy) -> Self {
        Latch {
            raised: Vec::new(),
            rearm: Rearm::default(),
            policy,
            rearmed: None,
        }
    }

    /// `interlock` tripped (`running`: the station was cycling). Whether it
    /// is a new cause, to report and act on; a cause latched already is not.
    pub(crate) fn admit(&mut self, interlock: &Interlock, running: bool) -> bool {
        let key = interlock.key();
        if self.raised.contains(&key) {
            return false;
        }
        self.raised.push(key);
        self.rearm.tripped(interlock, running);
        true
    }

    /// The operator started the station: nothing latched, the re-arm's cap
    /// begins again.
    pub(crate) fn clear(&mut self) {
        self.raised.clear();
        self.rearm.cleared();
    }

    /// Whether the bus loss is latched and nothing else: only then is
    /// resuming on the bus's return safe.
    pub(crate) fn bus_loss_only(&self) -> bool {
        !self.raised.is_empty() && self.raised.iter().all(|k| k.kind == InterlockKind::BusLost)
    }

    /// The bus is back and its loss was the only cause: let it go.
    pub(crate) fn release(&mut self) {
        self.raised.clear();
    }

    /// Whether a re-arm is still possible (transient causes only, the cap
    /// not reached).
    pub(crate) fn pending(&self) -> bool {
        self.rearm.pending()
    }

    /// When [`Latch::poll_rearm`] has work.
    pub(crate) fn deadline(&self) -> Option<Duration> {
        self.rearm.deadline(self.policy)
    }

    /// The latched station's instruments at `now` (`healthy`: every required
    /// one heard, the bus up). On a re-arm the causes are let go, the re-arm
    /// waits for the next phase change, and the answer is whether to resume
    /// cycling. `station` names it in the log.
    pub(crate) fn poll_rearm(
        &mut self,
        now: Duration,
        healthy: bool,
        station: &str,
    ) -> Option<bool> {
        let (rearmed, resume) = self.rearm.poll(now, healthy, self.policy)?;
        tracing::info!(%station, causes = ?rearmed.causes, "re-armed after transient faults");
        self.raised.clear();
        self.rearmed = Some(rearmed);
        Some(resume)
    }

    /// The re-arm for the phase change that leaves faulted, once.
    pub(crate) fn take_rearmed(&mut self) -> Option<Rearmed> {
        self.rearmed.take()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn silent(component: &str, channel: &'static str, silent_s: f64) -> Interlock {
        Interlock::InstrumentSilent {
            component: component.into(),
            channel,
            silent_s,
        }
    }

    #[test]
    fn a_cause_latches_once_by_kind_component_and_channel() {
        let mut l = Latch::new(RearmPolicy::from_config(30.0, 3));
        assert!(l.admit(&silent("PG8", "data", 1.0), true));
        assert!(
            !l.admit(&silent("PG8", "data", 2.5), true),
            "the reading differs, the cause not"
        );
        assert!(
            l.admit(&silent("PG8", "heartbeat", 1.0), true),
            "another channel"
        );
        assert!(
            l.admit(&silent("FM9", "data", 1.0), true),
            "another component"
        );
        assert!(l.admit(&Interlock::BusLost { state: "down" }, true));
        assert!(!l.admit(&Interlock::BusLost { state: "bus_off" }, true));
        assert!(!l.bus_loss_only());
        l.clear();
        assert!(
            l.admit(&silent("PG8", "data", 1.0), true),
            "cleared by a start"
        );
    }

    #[test]
    fn only_a_lone_bus_loss_lets_the_station_resume() {
        let mut l = Latch::new(RearmPolicy::from_config(30.0, 3));
        assert!(!l.bus_loss_only(), "nothing latched");
        l.admit(&Interlock::BusLost { state: "down" }, true);
        assert!(l.bus_loss_only());
        l.admit(&Interlock::TankOverpressure { pressure_pa: 9e5 }, true);
        assert!(!l.bus_loss_only());
        l.release();
        assert!(!l.bus_loss_only());
    }
}
