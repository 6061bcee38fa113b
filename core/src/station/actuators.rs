//! The station's actuators: what each one was told, what it reports, and when
//! a disagreement becomes a fault. Owns no I/O: it hands frames to the station.

use protocol::{Command, Component, Message, Node, StationSlot, ValveCommand, ValvePosition};
use std::time::Duration;

/// The on/off actuators the cycle drives, with their safe state.
pub const SWITCHED: [Component; 6] = [
    Component::ValveEv6,
    Component::ValveEv10,
    Component::ValveEv13,
    Component::DeflationValve16,
    Component::ValveEv21,
    Component::Compressor12,
];

/// Desired on/off state of every switched actuator in a phase.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Pattern {
    /// Valve 6 open.
    pub ev6: bool,
    /// Valve 10 open.
    pub ev10: bool,
    /// Valve 13 open.
    pub ev13: bool,
    /// Deflation valve 16 open.
    pub dv16: bool,
    /// Valve 21 open.
    pub ev21: bool,
    /// Compressor 12 running.
    pub cp12: bool,
}

impl Pattern {
    /// The safe state: 6, 10, 13, 21 closed, 12 off, 16 open.
    pub const SAFE: Pattern = Pattern {
        ev6: false,
        ev10: false,
        ev13: false,
        dv16: true,
        ev21: false,
        cp12: false,
    };
    /// Fill: 6 and 10 open, tank vented.
    pub const FILL: Pattern = Pattern {
        ev6: true,
        ev10: true,
        ..Pattern::SAFE
    };
    /// Pressurise: 16 closed, 13 open, compressor on.
    pub const PRESSURISE: Pattern = Pattern {
        dv16: false,
        ev13: true,
        cp12: true,
        ..Pattern::SAFE
    };
    /// Return: as pressurise with 21 open.
    pub const RETURN: Pattern = Pattern {
        ev21: true,
        ..Pattern::PRESSURISE
    };

    fn get(&self, c: Component) -> bool {
        match c {
            Component::ValveEv6 => self.ev6,
            Component::ValveEv10 => self.ev10,
            Component::ValveEv13 => self.ev13,
            Component::DeflationValve16 => self.dv16,
            Component::ValveEv21 => self.ev21,
            Component::Compressor12 => self.cp12,
            _ => false,
        }
    }
}

/// What an actuator last reported.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Report {
    /// A valve's position.
    Valve(ValvePosition),
    /// The compressor's status.
    Compressor {
        /// Running.
        running: bool,
        /// Fault bit.
        fault: bool,
    },
}

impl Report {
    fn matches(self, want: bool) -> bool {
        match self {
            Report::Valve(p) => {
                p == if want {
                    ValvePosition::Open
                } else {
                    ValvePosition::Closed
                }
            }
            Report::Compressor { running, fault } => !fault && running == want,
        }
    }

    /// Text for fault records.
    pub fn describe(self) -> String {
        match self {
            Report::Valve(p) => format!("{p:?}").to_lowercase(),
            Report::Compressor { running, fault } => {
                if fault {
                    "fault".into()
                } else if running {
                    "running".into()
                } else {
                    "stopped".into()
                }
            }
        }
    }
}

#[derive(Debug, Clone)]
struct Actuator {
    component: Component,
    want: bool,
    since: Duration,
    report: Option<Report>,
    /// When the reports began to disagree with the command (`None` while
    /// they agree).
    disagrees_since: Option<Duration>,
    /// When its last report arrived.
    heard_at: Option<Duration>,
    /// Its allowance ended with only an older report in hand: the next
    /// report decides (no timer until then).
    awaiting_report: bool,
    alarmed: bool,
}

/// How long a report must have disagreed with the command, once the travel
/// allowance is over, before it trips: one report period or two. A single
/// disagreeing report (a glitch, or a recording's feedback a sample ahead of
/// a replayed station) does not; a valve that moves on its own trips within
/// this of moving.
pub const MISMATCH_DEBOUNCE: Duration = Duration::from_millis(300);

/// A mismatch that has outlasted the travel allowance.
#[derive(Debug, Clone, PartialEq)]
pub struct Mismatch {
    /// Which actuator.
    pub component: Component,
    /// What it was told.
    pub commanded: String,
    /// What it says.
    pub reported: String,
}

/// The switched actuators and control valve 7 of one station.
#[derive(Debug, Clone)]
pub struct Actuators {
    slot: StationSlot,
    items: Vec<Actuator>,
    cv7_setpoint_pa: f64,
    cv4_setpoint_pa: f64,
    allowance: Duration,
    refresh: Duration,
    next_refresh: Duration,
}

impl Actuators {
    /// All actuators commanded safe at `now`.
    pub fn new(
        slot: StationSlot,
        now: Duration,
        allowance: Duration,
        refresh: Duration,
        cv4_setpoint_pa: f64,
    ) -> Self {
        Actuators {
            slot,
            items: SWITCHED
                .iter()
                .map(|&component| Actuator {
                    component,
                    want: Pattern::SAFE.get(component),
                    since: now,
                    report: None,
                    disagrees_since: Some(now),
                    heard_at: None,
                    awaiting_report: false,
                    alarmed: false,
                })
                .collect(),
            cv7_setpoint_pa: 0.0,
            cv4_setpoint_pa,
            allowance,
            refresh,
            next_refresh: now,
        }
    }

    fn command(&self, a: &Actuator) -> Message {
        let node = Node::new(self.slot, a.component);
        let command = if a.component == Component::Compressor12 {
            Command::Compressor { run: a.want }
        } else {
            Command::Valve(if a.want {
                ValveCommand::Open
            } else {
                ValveCommand::Close
            })
        };
        Message::Command { node, command }
    }

    fn setpoints(&self) -> [Message; 2] {
        [
            Message::Command {
                node: Node::new(self.slot, Component::ControlValve7),
                command: Command::ControlValveSetpoint {
                    pressure_pa: self.cv7_setpoint_pa,
                },
            },
            Message::Command {
                node: Node::new(self.slot, Component::ControlValve4),
                command: Command::ControlValveSetpoint {
                    pressure_pa: self.cv4_setpoint_pa,
                },
            },
        ]
    }

    /// Drive to `pattern`; the commands that changed go to `out`.
    pub fn apply(&mut self, now: Duration, pattern: Pattern, out: &mut Vec<Message>) {
        for i in 0..self.items.len() {
            let want = pattern.get(self.items[i].component);
            if self.items[i].want != want {
                let a = &mut self.items[i];
                a.want = want;
                a.since = now;
                a.alarmed = false;
                a.awaiting_report = false;
                if !a.report.is_some_and(|r| r.matches(want)) {
                    a.disagrees_since.get_or_insert(now);
                } else {
                    a.disagrees_since = None;
                }
                out.push(self.command(&self.items[i]));
            }
        }
    }

    /// Set control valve 7's setpoint.
    pub fn set_cv7(&mut self, pressure_pa: f64, out: &mut Vec<Message>) {
        if self.cv7_setpoint_pa != pressure_pa {
            self.cv7_setpoint_pa = pressure_pa;
            out.push(self.setpoints()[0]);
        }
    }

    /// Count every actuator's travel allowance afresh from `now` (after the bus
    /// returns: no report could arrive while it was gone).
    pub fn restart_allowance(&mut self, now: Duration) {
        for a in &mut self.items {
            a.since = now;
            a.alarmed = false;
            a.awaiting_report = false;
        }
    }

    /// The station could not listen for `gap` up to `now` (a stall of the
    /// daemon): the travel allowances and the disagreements' debounce move
    /// on by `gap`, so a report queued behind the stall is read before an
    /// actuator is judged. A valve that really is stuck still trips, its
    /// allowance counted on the time the station listened.
    pub fn excuse(&mut self, gap: Duration, now: Duration) {
        let shift = |t: Duration| (t + gap).min(now).max(t);
        for a in &mut self.items {
            a.awaiting_report = false;
            a.since = shift(a.since);
            a.disagrees_since = a.disagrees_since.map(shift);
        }
    }

    /// Every command again (start-up and periodic refresh).
    pub fn all_commands(&self, out: &mut Vec<Message>) {
        out.extend(self.items.iter().map(|a| self.command(a)));
        out.extend(self.setpoints());
    }

    /// A report arrived from an actuator at `now`.
    pub fn handle_report(&mut self, now: Duration, component: Component, report: Report) {
        if let Some(a) = self.items.iter_mut().find(|a| a.component == component) {
            a.report = Some(report);
            a.heard_at = Some(now);
            // A fresh report: judged at once if its allowance is over.
            a.awaiting_report = false;
            if report.matches(a.want) {
                a.alarmed = false;
                a.disagrees_since = None;
            } else {
                a.disagrees_since.get_or_insert(now);
            }
        }
    }

    /// When `a`'s disagreement becomes a mismatch: the travel allowance over
    /// and the disagreement [`MISMATCH_DEBOUNCE`] old.
    fn due(&self, a: &Actuator) -> Option<Duration> {
        a.disagrees_since
            .map(|d| (a.since + self.allowance).max(d + MISMATCH_DEBOUNCE))
    }

    /// Mismatches due at `now` (each reported once until the command changes).
    ///
    /// A disagreeing report counts only if it arrived at or after the due
    /// time: the allowance is over when the actuator *still* says it is
    /// elsewhere. A report from before (its node or the bus delayed the next
    /// one) leaves the judgement to the next report; a node that sends none
    /// is the silence check's. An actuator never heard from trips at its due
    /// time.
    pub fn check(&mut self, now: Duration) -> Vec<Mismatch> {
        let mut found = Vec::new();
        let due: Vec<Option<Duration>> = self.items.iter().map(|a| self.due(a)).collect();
        for (a, due) in self.items.iter_mut().zip(due) {
            let Some(due) = due else { continue };
            if a.alarmed || now < due {
                continue;
            }
            let ok = a.report.is_some_and(|r| r.matches(a.want));
            if !ok && a.heard_at.is_some_and(|h| h < due) {
                a.awaiting_report = true;
                continue;
            }
            if !ok {
                a.alarmed = true;
                let commanded = match (a.component, a.want) {
                    (Component::Compressor12, true) => "running",
                    (Component::Compressor12, false) => "stopped",
                    (_, true) => "open",
                    (_, false) => "closed",
                };
                found.push(Mismatch {
                    component: a.component,
                    commanded: commanded.into(),
                    reported: a.report.map_or("nothing".into(), Report::describe),
                });
            }
        }
        found
    }

    /// Refresh due: queue every command and schedule the next refresh.
    pub fn refresh_due(&mut self, now: Duration, out: &mut Vec<Message>) {
        if now >= self.next_refresh {
            self.all_commands(out);
            self.next_refresh = now + self.refresh;
        }
    }

    /// When the next command refresh is due.
    pub fn next_refresh(&self) -> Duration {
        self.next_refresh
    }

    /// Earliest time something here needs attention.
    pub fn deadline(&self) -> Duration {
        self.items
            .iter()
            .filter(|a| {
                !a.alarmed && !a.awaiting_report && !a.report.is_some_and(|r| r.matches(a.want))
            })
            .filter_map(|a| self.due(a))
            .fold(self.next_refresh, Duration::min)
    }

    /// Whether `c` is commanded closed and reports closed.
    pub fn is_closed(&self, c: Component) -> bool {
        self.items.iter().any(|a| {
            a.component == c && !a.want && a.report == Some(Report::Valve(ValvePosition::Closed))
        })
    }

    /// Whether `c` has reported its state at all since this station started
    /// (before its first report it is as the last run left it, unknown).
    pub fn has_reported(&self, c: Component) -> bool {
        self.items
            .iter()
            .any(|a| a.component == c && a.report.is_some())
    }

    /// Whether every switched actuator reports the commanded state.
    pub fn settled(&self) -> bool {
        self.items
            .iter()
            .all(|a| a.report.is_some_and(|r| r.matches(a.want)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(v: u64) -> Duration {
        Duration::from_millis(v)
    }

    fn closed() -> Report {
        Report::Valve(ValvePosition::Closed)
    }

    fn moving() -> Report {
        Report::Valve(ValvePosition::Moving)
    }

    /// Safe state commanded at 0, every actuator reporting it.
    fn settled_at_zero() -> Actuators {
        let mut a = Actuators::new(
            StationSlot::new(0).unwrap(),
            Duration::ZERO,
            ms(2500),
            ms(10_000),
            0.0,
        );
        a.apply(Duration::ZERO, Pattern::SAFE, &mut Vec::new());
        for c in SWITCHED {
            let r = match c {
                Component::Compressor12 => Report::Compressor {
                    running: false,
                    fault: false,
                },
                Component::DeflationValve16 => Report::Valve(ValvePosition::Open),
                _ => closed(),
            };
            a.handle_report(ms(100), c, r);
        }
        assert!(a.settled());
        // The next command refresh far off (at 10.1 s).
        a.refresh_due(ms(100), &mut Vec::new());
        a
    }

    #[test]
    fn one_disagreeing_report_does_not_trip_a_lasting_one_does() {
        let mut a = settled_at_zero();
        // Long after the allowance: EV6 reports moving once, then closed.
        a.handle_report(ms(5000), Component::ValveEv6, moving());
        assert!(a.check(ms(5100)).is_empty());
        a.handle_report(ms(5200), Component::ValveEv6, closed());
        assert!(a.check(ms(5400)).is_empty(), "a glitch is not a mismatch");
        // EV6 moves on its own and stays moving: a mismatch at its first
        // report 300 ms or more later.
        a.handle_report(ms(6000), Component::ValveEv6, moving());
        assert_eq!(a.deadline(), ms(6000) + MISMATCH_DEBOUNCE);
        assert!(a.check(ms(6299)).is_empty());
        a.handle_report(ms(6300), Component::ValveEv6, moving());
        let m = a.check(ms(6300));
        assert_eq!(m.len(), 1);
        assert_eq!(m[0].component, Component::ValveEv6);
        assert!(a.check(ms(7000)).is_empty(), "reported once");
    }

    #[test]
    fn a_valve_stuck_since_its_command_trips_at_the_allowance() {
        let mut a = settled_at_zero();
        let mut out = Vec::new();
        a.apply(ms(1000), Pattern::FILL, &mut out);
        assert!(!out.is_empty());
        // EV6 never leaves closed: disagreeing since the command.
        a.handle_report(ms(1100), Component::ValveEv6, closed());
        assert_eq!(a.deadline(), ms(3500));
        assert!(a.check(ms(3499)).is_empty());
        a.handle_report(ms(3500), Component::ValveEv6, closed());
        let m = a.check(ms(3500));
        assert!(
            m.iter().any(|m| m.component == Component::ValveEv6),
            "{m:?}"
        );
    }

    /// The allowance ends while the last report is older (the node or the
    /// bus held the next one back: a stalled process, a busy bus): no trip
    /// on that stale word, and no timer spinning on it; the next report
    /// decides, a trip if it still disagrees, nothing if the valve arrived.
    #[test]
    fn a_report_from_before_the_allowance_ended_does_not_trip_the_next_one_decides() {
        for arrived in [false, true] {
            let mut a = settled_at_zero();
            a.apply(ms(1000), Pattern::FILL, &mut Vec::new());
            a.handle_report(ms(1100), Component::ValveEv6, moving());
            assert_eq!(a.deadline(), ms(3500));
            assert!(a.check(ms(3500)).is_empty(), "the report is from 1.1 s");
            assert!(a.deadline() > ms(3500), "no timer on a stale report");
            let late = if arrived {
                Report::Valve(ValvePosition::Open)
            } else {
                moving()
            };
            a.handle_report(ms(4700), Component::ValveEv6, late);
            let m = a.check(ms(4700));
            assert_eq!(
                m.iter().any(|m| m.component == Component::ValveEv6),
                !arrived,
                "arrived {arrived}: {m:?}"
            );
        }
    }
}
