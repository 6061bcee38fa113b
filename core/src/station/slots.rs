//! The station's cycle slots: with `cycle_period_s` > 0 a fill may start
//! only in a slot, `origin + k · P`, so a station keeps its rhythm and
//! several stations on one rig, started `P/N` apart, stay `P/N` apart
//! (issue 17) instead of drifting until two fill at once.
//!
//! What it owns: the origin, the period and the last slot used, and the
//! rule for the next one. A slot stays open for a quarter of the period: a
//! rest that becomes ready in that time starts its fill late, one that
//! becomes ready later (an overrun: a long gel test, a drain) waits for the
//! next slot, so no fill is ever more than `P/4` off its grid. What it must
//! not do: read the clock (times come in as arguments) or decide when a
//! rest is ready (the station does).

use std::time::Duration;

/// Slots `origin + k · period`, `k = 0, 1, …`; at most one fill per slot.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Slots {
    origin: Duration,
    period: Duration,
    /// The slot the last fill used.
    used: Option<u64>,
}

impl Slots {
    /// Slots from `origin` (the operator's start plus the start delay) every
    /// `period_s`; none for a period of 0 (each fill starts as soon as its
    /// rest is ready) or one that is not a positive number.
    pub(super) fn new(origin: Duration, period_s: f64) -> Option<Slots> {
        (period_s.is_finite() && period_s > 0.0).then(|| Slots {
            origin,
            period: crate::config::saturating_duration_s(period_s),
            used: None,
        })
    }

    fn slot_at(&self, k: u64) -> Duration {
        let nanos = self.period.as_nanos().saturating_mul(u128::from(k));
        self.origin.saturating_add(Duration::from_nanos(
            u64::try_from(nanos).unwrap_or(u64::MAX),
        ))
    }

    /// The slot `now` falls in (the last to have opened), if any has.
    fn current(&self, now: Duration) -> Option<u64> {
        let since = now.checked_sub(self.origin)?;
        let k = since.as_nanos() / self.period.as_nanos().max(1);
        Some(u64::try_from(k).unwrap_or(u64::MAX))
    }

    /// When a rest that is ready at `now` may start its fill: `now` if a
    /// slot after the last used one is open (opened at most `P/4` ago),
    /// else the next slot to open.
    pub(super) fn fill_at(&self, now: Duration) -> Duration {
        let first_free = self.used.map_or(0, |k| k.saturating_add(1));
        match self.current(now) {
            Some(k) if k >= first_free && now - self.slot_at(k) <= self.period / 4 => now,
            Some(k) => self.slot_at(k.saturating_add(1).max(first_free)),
            None => self.slot_at(first_free),
        }
    }

    /// A fill starts at `now` (at or after [`Slots::fill_at`]): it uses the
    /// slot `now` falls in.
    pub(super) fn take(&mut self, now: Duration) {
        self.used = self.current(now).or(self.used);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(x: f64) -> Duration {
        Duration::from_secs_f64(x)
    }

    #[test]
    fn a_fill_waits_for_its_slot_and_an_overrun_for_the_next() {
        let mut slots = Slots::new(s(10.0), 80.0).unwrap();
        // Before the origin: the origin.
        assert_eq!(slots.fill_at(s(3.0)), s(10.0));
        // Ready inside slot 0's open quarter: now.
        assert_eq!(slots.fill_at(s(14.0)), s(14.0));
        slots.take(s(14.0));
        // The next cycle's rest is ready early: slot 1 at 90 s.
        assert_eq!(slots.fill_at(s(75.0)), s(90.0));
        slots.take(s(90.0));
        // Slot 2 opens at 170 s; ready at 185 s (within 20 s): now.
        assert_eq!(slots.fill_at(s(185.0)), s(185.0));
        slots.take(s(185.0));
        // An overrun: ready at 280 s, 30 s into slot 3 (past its quarter):
        // slot 4 at 330 s, so the grid holds.
        assert_eq!(slots.fill_at(s(280.0)), s(330.0));
        slots.take(s(330.0));
        // Never a second fill in a slot already used.
        assert_eq!(slots.fill_at(s(331.0)), s(410.0));
    }

    #[test]
    fn no_period_no_slots() {
        assert_eq!(Slots::new(s(0.0), 0.0), None);
        assert_eq!(Slots::new(s(0.0), f64::NAN), None);
        assert_eq!(Slots::new(s(0.0), -5.0), None);
    }
}
