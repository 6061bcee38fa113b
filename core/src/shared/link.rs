//! A station's link to its nodes: which slot and nodes are its, the
//! liveness of its required instruments, the frames lost and repeated, the
//! bus's state, the latch, and the queue of outputs. Both cores hold one
//! and hand it every frame of the bus; it answers with the readings to
//! handle. Pure: time comes in as an argument.

use super::bus::BusLink;
use super::watch::{Arrival, Watch};
use super::{Latch, Output};
use crate::record::{FaultRecord, Interlock, PhaseChange, PhaseName};
use protocol::{Component, Message, NmtCommand, NmtState, Node, Reading, StationSlot};
use std::collections::VecDeque;
use std::time::Duration;

/// What a station needs to know of its instruments to build its link.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Nodes {
    /// The nodes it starts (every node of its rig).
    pub(crate) all: &'static [Component],
    /// The instruments it watches for liveness; a measurement from one of
    /// them is news only once (module `watch`).
    pub(crate) required: &'static [Component],
    /// Whether a node that is not required is heard at all (its heartbeat
    /// answered with a start, its readings handled).
    pub(crate) heard: fn(Component) -> bool,
}

/// The shared state of one station.
#[derive(Debug, Clone)]
pub(crate) struct Link {
    /// The station's name.
    pub(crate) name: String,
    /// The bus slot it owns.
    pub(crate) slot: StationSlot,
    nodes: Nodes,
    /// One watch per required instrument, and whether its silence trips
    /// (an instrument the config leaves out is watched but not judged).
    watches: Vec<(Watch, bool)>,
    data_timeout: Duration,
    heartbeat_timeout: Duration,
    /// Frames detected lost from sequence gaps.
    pub(crate) lost_frames: u64,
    /// Measurements dropped as duplicates or overtaken (not news).
    pub(crate) repeated_frames: u64,
    /// Whether the bus is there.
    pub(crate) bus: BusLink,
    /// The causes latched.
    pub(crate) latch: Latch,
    out: VecDeque<Output>,
}

impl Link {
    /// The link of a station `name` at `now` (every instrument heard now:
    /// the timeouts count from here). `judged(c)`: whether the silence of
    /// required instrument `c` trips.
    pub(crate) fn new(
        name: String,
        slot: StationSlot,
        nodes: Nodes,
        judged: impl Fn(Component) -> bool,
        timeouts_s: (f64, f64),
        latch: Latch,
        now: Duration,
    ) -> Self {
        Link {
            name,
            slot,
            watches: nodes
                .required
                .iter()
                .map(|&c| (Watch::new(now), judged(c)))
                .collect(),
            nodes,
            data_timeout: crate::config::saturating_duration_s(timeouts_s.0),
            heartbeat_timeout: crate::config::saturating_duration_s(timeouts_s.1),
            lost_frames: 0,
            repeated_frames: 0,
            bus: BusLink::default(),
            latch,
            out: VecDeque::new(),
        }
    }

    /// Encode commands into `Transmit` outputs. Commands are built from
    /// validated configuration; a value the wire cannot carry is logged and
    /// dropped, never sent wrong.
    pub(crate) fn send(&mut self, msgs: Vec<Message>) {
        for m in msgs {
            match m.encode() {
                Ok(f) => self.out.push_back(Output::Transmit(f)),
                Err(e) => {
                    tracing::error!(station = %self.name, error = %e, "command not encodable")
                }
            }
        }
    }

    /// Queue an output.
    pub(crate) fn push(&mut self, output: Output) {
        self.out.push_back(output);
    }

    /// The next output, if any.
    pub(crate) fn poll_output(&mut self) -> Option<Output> {
        self.out.pop_front()
    }

    /// NMT start to every node.
    pub(crate) fn start_nodes(&mut self) {
        let slot = self.slot;
        let msgs = self
            .nodes
            .all
            .iter()
            .map(|&c| Message::Nmt {
                command: NmtCommand::Start,
                target_node: Node::new(slot, c).id(),
            })
            .collect();
        self.send(msgs);
    }

    /// A message from the bus at `now`: the reading to handle, with whether
    /// its instrument is required; `None` for another slot's, a node not
    /// heard, a heartbeat (noted; a node not operational is started), or a
    /// measurement that is not news (a duplicate or overtaken frame).
    pub(crate) fn arrival(
        &mut self,
        now: Duration,
        msg: &Message,
    ) -> Option<(Component, Reading, bool)> {
        let node = msg.node()?;
        if node.slot != self.slot {
            return None;
        }
        let watch = self
            .nodes
            .required
            .iter()
            .position(|&c| c == node.component);
        if watch.is_none() && !(self.nodes.heard)(node.component) {
            return None;
        }
        match *msg {
            Message::Heartbeat { state, .. } => {
                if let Some(i) = watch {
                    self.watches[i].0.heartbeat(now);
                }
                if state != NmtState::Operational {
                    self.send(vec![Message::Nmt {
                        command: NmtCommand::Start,
                        target_node: node.id(),
                    }]);
                }
                None
            }
            Message::Measurement { seq, reading, .. } => {
                if let Some(i) = watch {
                    match self.watches[i].0.data(now, seq) {
                        Arrival::Fresh { lost } => self.lost_frames += lost,
                        Arrival::Late => {
                            self.lost_frames = self.lost_frames.saturating_sub(1);
                            self.repeated_frames += 1;
                            return None;
                        }
                        Arrival::Repeat => {
                            self.repeated_frames += 1;
                            return None;
                        }
                    }
                }
                Some((node.component, reading, watch.is_some()))
            }
            _ => None,
        }
    }

    /// The silences due at `now`, each once until its instrument is heard
    /// again, as interlocks with their messages; none while the bus is lost.
    pub(crate) fn silences(&mut self, now: Duration) -> Vec<(Interlock, String)> {
        if self.bus.is_lost() {
            return Vec::new();
        }
        let (data, heartbeat) = (self.data_timeout, self.heartbeat_timeout);
        let mut out = Vec::new();
        for (&c, (w, judged)) in self.nodes.required.iter().zip(&mut self.watches) {
            if *judged {
                out.extend(w.silences(c, now, data, heartbeat));
            }
        }
        out
    }

    /// The next time a watch can trip (none while the bus is lost).
    pub(crate) fn watch_deadline(&self) -> Option<Duration> {
        if self.bus.is_lost() {
            return None;
        }
        self.watches
            .iter()
            .filter(|(_, judged)| *judged)
            .filter_map(|(w, _)| w.deadline(self.data_timeout, self.heartbeat_timeout))
            .min()
    }

    /// The bus is up and every judged instrument heard within its bounds.
    pub(crate) fn healthy(&self) -> bool {
        !self.bus.is_lost()
            && self
                .watches
                .iter()
                .all(|(w, judged)| !judged || w.healthy())
    }

    /// Every instrument heard at `now` (the bus is back).
    pub(crate) fn restart_watches(&mut self, now: Duration) {
        for (w, _) in &mut self.watches {
            *w = Watch::new(now);
        }
    }

    /// The station could not listen for `gap` up to `now`: silence is
    /// counted on the time it listened (module `watch`).
    pub(crate) fn excuse(&mut self, gap: Duration, now: Duration) {
        for (w, _) in &mut self.watches {
            w.excuse(gap, now);
        }
    }

    /// The phase changed at `now` (carrying the re-arm, if one is waiting).
    pub(crate) fn phase_change(
        &mut self,
        now: Duration,
        from: PhaseName,
        to: PhaseName,
        cycle: u64,
    ) {
        tracing::debug!(station = %self.name, ?from, ?to, t = now.as_secs_f64(), "phase");
        let change = PhaseChange {
            station: self.name.clone(),
            at_s: now.as_secs_f64(),
            from,
            to,
            cycle,
            rearmed: self.latch.take_rearmed(),
        };
        self.push(Output::Phase(change));
    }

    /// The fault record of a new cause, tripped at `now` in `phase`.
    pub(crate) fn fault(
        &mut self,
        now: Duration,
        phase: PhaseName,
        interlock: Interlock,
        message: String,
    ) {
        tracing::warn!(station = %self.name, ?phase, %message, "interlock");
        let record = FaultRecord {
            station: self.name.clone(),
            at_s: now.as_secs_f64(),
            phase,
            interlock,
            message,
        };
        self.push(Output::Fault(record));
    }
}
