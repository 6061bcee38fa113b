//! `rheod run`: the tokio shell around the station cores (after mini-redis).
//!
//! One task owns a [`StationSet`] and its [`Buses`] (one [`Transport`] per
//! CAN interface: a bus addresses four station slots, so a rig of more
//! stations is several buses) and `select!`s over the buses, the cores'
//! next deadline and shutdown. Time is the monotonic clock
//! since start, handed to the cores as a [`Duration`]; the cores do no I/O.
//! Every measurement, fault, phase change and bus state goes out as one JSON
//! line. On shutdown every station is aborted to its safe state and the safe
//! commands are sent before the loop returns.
//!
//! The helical stations' yield-stress tables ([`rheo_core::duct_hb::table`])
//! are made on a background thread started with the loop, at the lowest
//! scheduling priority, and go to the stations through a channel. They come
//! from the shipped surface ([`rheo_core::duct_surface`]) in microseconds;
//! the thread stays so that nothing on the loop depends on how they are
//! made. Until one arrives the intervals fit Newtonian and power law only
//! and say so.
//!
//! A concentric station's interval fits (35–290 ms) would stall the loop
//! past [`LOOP_STALL_MIN`]: the station hands them out as a job
//! ([`Output::Analyse`]), which runs on tokio's blocking pool while the loop
//! goes on; its record comes back through the `select!` and goes out like
//! any other, and shutdown waits for the jobs still running.
//!
//! This module owns the loop; it must not hold station logic — that lives in
//! the cores — nor the configuration, which is [`crate::config`]'s (imported
//! here, as by the service; `RunConfig` is re-exported at its old path). It
//! imports nothing from [`crate::service`]: the service wraps the loop.

use crate::config::RunConfigError;
pub use crate::config::{RunConfig, RunConfigExt};
use protocol::Message;
use rheo_core::multi::{BusId, StationSet};
use rheo_core::record::{ConcentricRecord, CycleRecord, FaultRecord, IntervalRecord, PhaseChange};
use rheo_core::station::{OperatorCommand, Output};
use serde::Serialize;
use std::future::Future;
use std::io::Write;
use std::time::Duration;
use tokio::time::Instant;
use transport::{BusEvent, BusState, Filter, Transport, TransportError, TransportStats};

/// Why `rheod run` could not start or had to stop.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The config could not be read, parsed or turned into stations.
    #[error(transparent)]
    Config(#[from] RunConfigError),
    /// The bus could not be opened or failed for good.
    #[error(transparent)]
    Transport(#[from] TransportError),
    /// Writing stdout failed.
    #[error("writing output: {0}")]
    Io(#[from] std::io::Error),
    /// The stations are on more buses than the loop was given.
    #[error("the stations are on {stations} bus(es) but {given} interface(s) were opened")]
    Buses {
        /// Buses the stations span.
        stations: usize,
        /// Transports handed to the loop.
        given: usize,
    },
}

/// The kernel filters for the stations on the first bus: their slots' nodes
/// only ([`receive_filters_on`] for another bus).
pub fn receive_filters(set: &StationSet) -> Vec<Filter> {
    receive_filters_on(set, BusId::FIRST)
}

/// The kernel filters for the stations on `bus`: their slots' nodes only.
pub fn receive_filters_on(set: &StationSet, bus: BusId) -> Vec<Filter> {
    set.stations_on(bus)
        .map(|s| Filter::slot(s.slot()))
        .collect()
}

/// The CAN buses a loop drives: bus `k` (a [`BusId`]) is the `k`-th, with
/// its interface's name. Receiving takes the buses in turn, so a busy bus
/// does not keep another's frames waiting; a bus that failed is rested, or
/// not retried, on its own, so a bad bus slows no other.
#[derive(Debug)]
pub struct Buses<T> {
    buses: Vec<(String, T)>,
    /// The bus polled first at the next receive.
    first: usize,
    /// Per bus: not received from before this (a receive error).
    resting: Vec<Option<Instant>>,
    /// Per bus: its transmit queue stayed full; until this its sends are not
    /// retried (each retry round holds the loop up to
    /// [`QUEUE_FULL_HOLD`]'s order, and the other buses' stations with it).
    queue_full_until: Vec<Option<Instant>>,
    /// Per bus: sends failed at once in such a hold (counted in the bus's
    /// `tx_failed`, which its transport did not see).
    not_retried: Vec<u64>,
    /// Per bus: frames the stations wanted sent while it was down, since
    /// it last came back (logged when it does).
    unsent_while_down: Vec<u64>,
}

/// How long a bus whose receive failed is left alone (the loop slept this
/// long when it had one bus; now the bus rests and the others go on).
pub const RECEIVE_ERROR_REST: Duration = Duration::from_millis(50);

/// After a send to a bus found its transmit queue full through every retry
/// (about 100 ms: nothing acknowledges on that bus), its next sends for this
/// long fail at once rather than each holding the loop through the retries.
/// The stations refresh their commands, so a command lost here is sent
/// again.
pub const QUEUE_FULL_HOLD: Duration = Duration::from_secs(1);

impl<T: Transport> Buses<T> {
    /// One bus, on `interface`.
    pub fn one(interface: impl Into<String>, bus: T) -> Self {
        Self::new(vec![(interface.into(), bus)])
    }

    /// Several buses, in the stations' [`BusId`] order.
    pub fn new(buses: Vec<(String, T)>) -> Self {
        let n = buses.len();
        Buses {
            buses,
            first: 0,
            resting: vec![None; n],
            queue_full_until: vec![None; n],
            not_retried: vec![0; n],
            unsent_while_down: vec![0; n],
        }
    }

    /// A frame for `bus` not sent: the bus was down.
    fn unsent_while_down(&mut self, bus: BusId) {
        if let Some(c) = self.unsent_while_down.get_mut(bus.index()) {
            *c += 1;
        }
    }

    /// The frames for `bus` not sent while it was down, counted from zero
    /// again.
    fn take_unsent_while_down(&mut self, bus: BusId) -> u64 {
        self.unsent_while_down
            .get_mut(bus.index())
            .map_or(0, std::mem::take)
    }

    /// Leave `bus` alone until `until` (its receive failed).
    fn rest(&mut self, bus: BusId, until: Instant) {
        if let Some(r) = self.resting.get_mut(bus.index()) {
            *r = Some(until);
        }
    }

    /// How many.
    pub fn len(&self) -> usize {
        self.buses.len()
    }

    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.buses.is_empty()
    }

    /// The interface of `bus` (`?` for one not opened).
    pub fn interface(&self, bus: BusId) -> &str {
        self.buses.get(bus.index()).map_or("?", |(n, _)| n.as_str())
    }

    /// Each bus's name and counters.
    pub fn reports(&self) -> Vec<BusReport<'_>> {
        self.buses
            .iter()
            .zip(&self.not_retried)
            .map(|((interface, t), not_retried)| {
                let mut stats = t.stats();
                stats.tx_failed += not_retried;
                BusReport { interface, stats }
            })
            .collect()
    }

    /// Every bus's counters added up.
    pub fn stats(&self) -> TransportStats {
        total(&self.reports())
    }

    /// The next frame or state change of any bus, with its bus; a resting
    /// bus is received from once its rest is over. Cancel-safe as each
    /// [`Transport::recv`] is (a rest's sleep holds nothing). No bus: never.
    async fn recv(&mut self) -> (BusId, Result<BusEvent, TransportError>) {
        if self.buses.is_empty() {
            return std::future::pending().await;
        }
        let n = self.buses.len();
        let first = self.first % n;
        let resting = &self.resting;
        let (before, after) = self.buses.split_at_mut(first);
        let waits: Vec<_> = after
            .iter_mut()
            .enumerate()
            .map(|(i, b)| (first + i, b))
            .chain(before.iter_mut().enumerate())
            .map(|(k, (_, t))| {
                let rest = resting.get(k).copied().flatten();
                Box::pin(async move {
                    if let Some(until) = rest {
                        tokio::time::sleep_until(until).await;
                    }
                    (k, t.recv().await)
                })
            })
            .collect();
        let ((bus, ev), _, _) = futures_util::future::select_all(waits).await;
        self.first = bus + 1;
        if let Some(r) = self.resting.get_mut(bus) {
            *r = None;
        }
        (BusId::new(bus), ev)
    }

    /// Put `frame` on `bus`. A bus whose queue stayed full a moment ago
    /// ([`QUEUE_FULL_HOLD`]) is not retried: the send fails at once.
    async fn send(&mut self, bus: BusId, frame: &protocol::CanFrame) -> Result<(), TransportError> {
        let k = bus.index();
        let now = Instant::now();
        if self
            .queue_full_until
            .get(k)
            .copied()
            .flatten()
            .is_some_and(|u| now < u)
        {
            if let Some(c) = self.not_retried.get_mut(k) {
                *c += 1;
            }
            return Err(TransportError::QueueFull {
                tries: 0,
                waited_ms: 0,
            });
        }
        let sent = match self.buses.get_mut(k) {
            Some((_, t)) => t.send(frame).await,
            // `run_stations` checks that every station's bus was opened.
            None => Err(TransportError::Closed),
        };
        if let (Err(TransportError::QueueFull { .. }), Some(u)) =
            (&sent, self.queue_full_until.get_mut(k))
        {
            *u = Some(Instant::now() + QUEUE_FULL_HOLD);
        }
        sent
    }
}

/// One bus's name and counters, as the loop hands them to [`Sink::tick`].
#[derive(Debug, Clone, Copy)]
pub struct BusReport<'a> {
    /// Its interface (`can0`).
    pub interface: &'a str,
    /// Its transport's counters.
    pub stats: TransportStats,
}

/// The counters of several buses added up.
pub fn total(buses: &[BusReport<'_>]) -> TransportStats {
    let mut t = TransportStats::default();
    for b in buses {
        let s = b.stats;
        t.rx_frames += s.rx_frames;
        t.tx_frames += s.tx_frames;
        t.tx_retried += s.tx_retried;
        t.tx_failed += s.tx_failed;
        t.error_frames += s.error_frames;
        t.losses += s.losses;
    }
    t
}

/// What a run did, when it ends.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RunSummary {
    /// Cycle and interval records written.
    pub records: u64,
    /// Fault records written.
    pub faults: u64,
    /// Frames the stations wanted sent while their bus was down, over the
    /// run (each bus's own count is logged when it returns).
    pub unsent_while_down: u64,
    /// Bus state changes seen.
    pub bus_events: u64,
    /// The transport's counters.
    pub bus: TransportStats,
}

/// One thing the station loop reports, in the order it happened. Borrowed:
/// a sink that keeps it copies it.
#[derive(Debug, Clone, Copy)]
pub enum LoopEvent<'a> {
    /// Waiting for the first frame on the bus (replay).
    Waiting,
    /// On the bus: the stations, and their clock's zero on the wall clock.
    Ready {
        /// Station names.
        stations: &'a [String],
        /// The clock zero, seconds since the Unix epoch.
        epoch_unix_s: f64,
    },
    /// A CAN bus changed state (`down`, `bus_off`, `up`, …).
    Bus {
        /// Station clock, s.
        t_s: f64,
        /// Its interface (`can0`).
        interface: &'a str,
        /// The new state.
        state: BusState,
    },
    /// The loop itself woke this much later than its next timer (the process
    /// was stopped, swapped out or starved): the stations were told, and
    /// counted no silence in it.
    LoopStalled {
        /// Station clock when the loop ran again, s.
        t_s: f64,
        /// How long past its timer the loop woke, s (the stall lasted at
        /// least this).
        stalled_s: f64,
        /// The span since the loop last woke, s, which the stations counted
        /// no silence in (the stall lies in it: at most a tick more).
        excused_s: f64,
    },
    /// A Marsh-funnel cycle's measurement.
    Cycle(&'a CycleRecord),
    /// A helical interval's measurement.
    Interval(&'a IntervalRecord),
    /// A concentric interval's measurement.
    Concentric(&'a ConcentricRecord),
    /// A station went to its safe state.
    Fault(&'a FaultRecord),
    /// A station changed phase.
    Phase {
        /// Station clock, s.
        t_s: f64,
        /// The change.
        change: &'a PhaseChange,
    },
    /// An operator command from the control channel was applied.
    Control {
        /// Station clock, s.
        t_s: f64,
        /// The station.
        station: &'a str,
        /// `start`, `stop` or `abort`.
        action: &'static str,
        /// Who asked (`http`, `shutdown`).
        by: &'static str,
    },
}

/// Where the loop's reports go: JSON lines on stdout ([`JsonLines`]) or the
/// service ([`crate::service::sink::ServiceSink`]: handed to the store
/// writer's thread, committed there first, then stdout, HTTP, events,
/// WITS0).
pub trait Sink {
    /// One report. Must not block on I/O that can be slow (a commit, an
    /// fsync): the loop's frames and valve commands wait behind it. An
    /// error stops the loop (after the safe state).
    fn emit(&mut self, ev: LoopEvent<'_>) -> Result<(), RunError>;
    /// A frame that went to station `station` (its index in
    /// [`StationSet::stations`]), as the stations decoded it, at its
    /// station-clock time (live readings for a status page). Called for
    /// every such frame: must not lock anything a reader holds. Default:
    /// ignored.
    fn frame(&mut self, _now: Duration, _station: usize, _msg: &Message) {}
    /// Called about once a second from the loop with the stations' state
    /// and each bus's counters (the systemd watchdog, status, store
    /// retries). Default: nothing.
    fn tick(
        &mut self,
        _set: &StationSet,
        _now: Duration,
        _buses: &[BusReport<'_>],
    ) -> Result<(), RunError> {
        Ok(())
    }
    /// How long the station-core call took that produced the measurement
    /// reported next (its computations). Default: ignored.
    fn computed(&mut self, _took: Duration) {}
    /// A station timer ran `late` after its deadline. Default: ignored.
    fn timer_ran(&mut self, _late: Duration) {}
    /// Shutdown began: the stations go to their safe state next.
    fn stopping(&mut self) {}
}

/// An operator command for one station, with the answer.
#[derive(Debug)]
pub struct Control {
    /// Station name.
    pub station: String,
    /// What to do.
    pub command: OperatorCommand,
    /// With `Start`: run the cycles as a calibration (Marsh stations).
    pub calibrate: Option<rheo_core::calibration::CalibrateRequest>,
    /// `Ok` once applied, `Err` naming an unknown station.
    pub reply: tokio::sync::oneshot::Sender<Result<(), String>>,
}

/// The tag of a command.
pub fn action_name(cmd: OperatorCommand) -> &'static str {
    match cmd {
        OperatorCommand::Start => "start",
        OperatorCommand::Stop => "stop",
        OperatorCommand::Abort => "abort",
    }
}

/// One line of `rheod run`'s output that is not a record: its kind, its
/// station-clock time, the store id when a store committed it first, and
/// the report's own fields.
#[derive(Debug, Serialize)]
pub struct EventLine<'a, T: Serialize> {
    /// `fault`, `phase`, `bus`, …
    pub event: &'static str,
    /// Station clock, s.
    pub t_s: f64,
    /// The store id (none on a plain `rheod run` without a store).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub id: Option<i64>,
    /// The report's fields.
    #[serde(flatten)]
    pub body: &'a T,
}

/// One stdout line of a record, of `rheod run` and of the demo: the kind
/// (`cycle`, `interval`), the record's own fields, and, in the demo, what the
/// sim knows under `truth`.
#[derive(Debug, Serialize)]
pub struct RecordLine<'a, R, T> {
    /// `cycle` or `interval`.
    pub record: &'static str,
    /// The cycle or interval record.
    #[serde(flatten)]
    pub body: &'a R,
    /// What the sim knows (none outside the demo).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub truth: Option<T>,
}

/// The bodies of the event lines that are not records of the cores. Their
/// fields are in the order of their names, as the lines always had them.
mod body {
    use serde::Serialize;

    #[derive(Serialize)]
    pub struct Waiting {
        #[serde(rename = "for")]
        pub for_: &'static str,
    }

    #[derive(Serialize)]
    pub struct Ready<'a> {
        pub epoch_unix_s: f64,
        pub stations: &'a [String],
    }

    #[derive(Serialize)]
    pub struct Bus<'a> {
        pub interface: &'a str,
        pub state: &'static str,
    }

    #[derive(Serialize)]
    pub struct LoopStalled {
        pub excused_s: f64,
        pub stalled_s: f64,
    }

    #[derive(Serialize)]
    pub struct Control<'a> {
        pub action: &'static str,
        pub by: &'static str,
        pub station: &'a str,
    }
}

/// A record's line with its store id.
#[derive(Serialize)]
struct IdRecordLine<'a, B: Serialize> {
    #[serde(skip_serializing_if = "Option::is_none")]
    id: Option<i64>,
    #[serde(flatten)]
    line: RecordLine<'a, B, ()>,
}

/// The one JSON line of a report (no newline), with the store's `id` when
/// it has one: what `rheod run` prints and what the store keeps. Each report
/// is serialised once, here.
pub fn render_line(ev: LoopEvent<'_>, id: Option<i64>) -> serde_json::Result<String> {
    fn event<T: Serialize>(
        event: &'static str,
        t_s: f64,
        id: Option<i64>,
        body: &T,
    ) -> serde_json::Result<String> {
        serde_json::to_string(&EventLine {
            event,
            t_s,
            id,
            body,
        })
    }
    fn record<B: Serialize>(
        kind: &'static str,
        id: Option<i64>,
        body: &B,
    ) -> serde_json::Result<String> {
        serde_json::to_string(&IdRecordLine {
            id,
            line: RecordLine {
                record: kind,
                body,
                truth: None::<()>,
            },
        })
    }
    match ev {
        LoopEvent::Waiting => event(
            "waiting",
            0.0,
            id,
            &body::Waiting {
                for_: "first frame",
            },
        ),
        LoopEvent::Ready {
            stations,
            epoch_unix_s,
        } => event(
            "ready",
            0.0,
            id,
            &body::Ready {
                epoch_unix_s,
                stations,
            },
        ),
        LoopEvent::Bus {
            t_s,
            interface,
            state,
        } => event(
            "bus",
            t_s,
            id,
            &body::Bus {
                interface,
                state: state.tag(),
            },
        ),
        LoopEvent::LoopStalled {
            t_s,
            stalled_s,
            excused_s,
        } => event(
            "loop_stalled",
            t_s,
            id,
            &body::LoopStalled {
                excused_s,
                stalled_s,
            },
        ),
        LoopEvent::Cycle(r) => record("cycle", id, r),
        LoopEvent::Interval(r) => record("interval", id, r),
        LoopEvent::Concentric(r) => record("concentric", id, r),
        LoopEvent::Fault(f) => event("fault", f.at_s, id, f),
        LoopEvent::Phase { t_s, change } => event("phase", t_s, id, change),
        LoopEvent::Control {
            t_s,
            station,
            action,
            by,
        } => event(
            "control",
            t_s,
            id,
            &body::Control {
                action,
                by,
                station,
            },
        ),
    }
}

/// The JSON-lines sink: one line per report on `W` (stdout), flushed.
#[derive(Debug)]
pub struct JsonLines<W: Write> {
    out: W,
    /// The store id of the next line, when a store committed it first.
    pub next_id: Option<i64>,
}

impl<W: Write> JsonLines<W> {
    /// Lines to `out`.
    pub fn new(out: W) -> Self {
        JsonLines { out, next_id: None }
    }

    /// The writer back.
    pub fn into_inner(self) -> W {
        self.out
    }

    /// The writer.
    pub fn out_ref(&self) -> &W {
        &self.out
    }

    /// A finished line, newline added, flushed.
    pub fn raw_line(&mut self, line: &str) -> std::io::Result<()> {
        self.out.write_all(line.as_bytes())?;
        self.out.write_all(b"\n")?;
        self.out.flush()
    }
}

impl<W: Write> Sink for JsonLines<W> {
    fn emit(&mut self, ev: LoopEvent<'_>) -> Result<(), RunError> {
        let line = render_line(ev, self.next_id.take()).map_err(std::io::Error::from)?;
        self.raw_line(&line)?;
        Ok(())
    }
}

/// How a run begins.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RunOptions {
    /// Send every station the operator's start at once.
    pub start: bool,
    /// Start the stations' clock at the first frame on the bus instead of at
    /// once (`rheod run --replay`): a recording cut at the original run's
    /// first frame and replayed by `canplayer` then lines up with the
    /// stations' clock to within the bus latency, so every timed decision
    /// falls on the same samples as in the original run.
    pub clock_from_first_frame: bool,
    /// With `clock_from_first_frame`: how long after its clock's zero the
    /// original run's first frame went out (its ready line's `epoch_unix_s`
    /// against the frame's timestamp in the recording), so that the replay's
    /// zero falls where the original's did, not a send latency later.
    pub first_frame_lead: Duration,
}

/// How often the loop calls [`Sink::tick`].
pub const TICK: Duration = Duration::from_secs(1);

/// A wake this much past the loop's next timer is a stall of the loop, not
/// of the instruments (a timer on a busy 2-core machine runs a few ms late,
/// tens of ms at worst; the instruments' silence bounds are seconds).
pub const LOOP_STALL_MIN: Duration = Duration::from_millis(250);

/// How far past `wake_by` (the earliest timer the loop slept on) it woke at
/// `woke`: a stall when at least [`LOOP_STALL_MIN`].
fn stall(wake_by: Instant, woke: Instant) -> Option<Duration> {
    let late = woke.saturating_duration_since(wake_by);
    (late >= LOOP_STALL_MIN).then_some(late)
}

async fn next_control(rx: &mut Option<tokio::sync::mpsc::Receiver<Control>>) -> Option<Control> {
    match rx {
        Some(r) => r.recv().await,
        None => std::future::pending().await,
    }
}

type HbTableResult =
    Result<std::sync::Arc<rheo_core::duct_hb::HbFluxTable>, rheo_core::duct_hb::DuctHbError>;

/// Build the yield-stress tables for `alphas` on one background thread, at
/// the lowest priority, each sent on as soon as it is built. The thread is
/// detached: it ends after the last table, or with the process.
pub(crate) fn spawn_hb_tables(
    alphas: Vec<f64>,
) -> Option<tokio::sync::mpsc::UnboundedReceiver<HbTableResult>> {
    if alphas.is_empty() {
        return None;
    }
    let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
    let spawned = std::thread::Builder::new()
        .name("hb-table".into())
        .spawn(move || {
            // Linux: PRIO_PROCESS with who = 0 sets this thread's nice value
            // (and the table's worker threads inherit it). Failure only
            // leaves the normal priority.
            let _ = rustix::process::setpriority_process(None, 19);
            for alpha in alphas {
                let t0 = std::time::Instant::now();
                let table = rheo_core::duct_hb::table(alpha);
                tracing::info!(
                    alpha,
                    took_s = t0.elapsed().as_secs_f64(),
                    ok = table.is_ok(),
                    "yield-stress table built"
                );
                if tx.send(table).is_err() {
                    return;
                }
            }
        });
    match spawned {
        Ok(_) => Some(rx),
        Err(e) => {
            tracing::error!(error = %e, "cannot start the yield-stress table thread; no yield stress will be tested");
            None
        }
    }
}

/// What an analysis off the loop gives back: the record and how long its
/// fits took, or why it gave none (a panic in the fits, caught).
type Analysed = Result<(Box<ConcentricRecord>, Duration), String>;

/// The concentric stations' analyses ([`Output::Analyse`]), each on tokio's
/// blocking pool so that the loop driving the valves never waits for the
/// fits (35–290 ms); their records come back through the loop's `select!`
/// in the order they finish. At shutdown the loop waits for those still
/// running: none is lost.
struct Analyses {
    tx: tokio::sync::mpsc::UnboundedSender<Analysed>,
    rx: tokio::sync::mpsc::UnboundedReceiver<Analysed>,
    pending: usize,
}

impl Analyses {
    fn new() -> Self {
        let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
        Analyses { tx, rx, pending: 0 }
    }

    fn start(&mut self, job: Box<rheo_core::concentric::ConcentricJob>) {
        let tx = self.tx.clone();
        self.pending += 1;
        tokio::task::spawn_blocking(move || {
            // The real time the fits took, not tokio's (paused in a
            // paced demo).
            let t0 = std::time::Instant::now();
            // A panic in the fits must not lose the interval: its points,
            // zero and flags are reported, with the error.
            let fallback = job.unanalysed();
            let out = match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| job.analyse()))
            {
                Ok(r) => Ok((Box::new(r), t0.elapsed())),
                Err(_) => {
                    tracing::error!(station = %fallback.station, interval = fallback.interval, "the analysis panicked; the interval is reported without fits");
                    let mut r = fallback;
                    r.error =
                        Some("the analysis failed (a panic in the fits): no flow curve".into());
                    Ok((Box::new(r), t0.elapsed()))
                }
            };
            // The loop has stopped only after every pending one came back.
            let _ = tx.send(out);
        });
    }

    /// The next finished analysis; never ready while none is running.
    async fn next(&mut self) -> Analysed {
        if self.pending == 0 {
            return std::future::pending().await;
        }
        let out = self.rx.recv().await;
        self.pending -= 1;
        // The sender lives in `self`: the channel cannot close.
        out.unwrap_or_else(|| Err("the analysis channel closed".into()))
    }
}

/// A finished analysis to the sink.
fn report_analysed(
    out: Analysed,
    sink: &mut impl Sink,
    summary: &mut RunSummary,
) -> Result<(), RunError> {
    match out {
        Ok((r, took)) => {
            summary.records += 1;
            sink.computed(took);
            sink.emit(LoopEvent::Concentric(&r))
        }
        Err(why) => {
            tracing::error!(%why, "no record for an interval");
            Ok(())
        }
    }
}

async fn next_hb_table(
    rx: &mut Option<tokio::sync::mpsc::UnboundedReceiver<HbTableResult>>,
) -> Option<HbTableResult> {
    match rx {
        Some(r) => r.recv().await,
        None => std::future::pending().await,
    }
}

/// Drive `set` over `buses` (bus `k` of the set on the `k`-th) until
/// `shutdown` completes, reporting to `sink`; operator commands arrive on
/// `control` (none: only `opts.start`).
pub async fn run_stations<T: Transport>(
    mut set: StationSet,
    mut bus: Buses<T>,
    opts: RunOptions,
    mut control: Option<tokio::sync::mpsc::Receiver<Control>>,
    shutdown: impl Future<Output = ()>,
    sink: &mut impl Sink,
) -> Result<RunSummary, RunError> {
    tokio::pin!(shutdown);
    if set.bus_count() > bus.len() {
        return Err(RunError::Buses {
            stations: set.bus_count(),
            given: bus.len(),
        });
    }
    let mut first = None;
    if opts.clock_from_first_frame {
        sink.emit(LoopEvent::Waiting)?;
        tokio::select! {
            () = &mut shutdown => return Ok(RunSummary { bus: bus.stats(), ..RunSummary::default() }),
            ev = async {
                loop {
                    if let (b, Ok(BusEvent::Frame(f, at))) = bus.recv().await {
                        break (b, f, at);
                    }
                }
            } => first = Some(ev),
        }
    }
    let lead = if first.is_some() {
        opts.first_frame_lead
    } else {
        Duration::ZERO
    };
    let mut clock = StationClock::new(first.and_then(|(_, _, at)| at), lead);
    let epoch = clock.epoch;
    let start = opts.start;
    let mut summary = RunSummary::default();
    let names: Vec<String> = set
        .stations()
        .iter()
        .map(|s| s.name().to_string())
        .collect();
    sink.emit(LoopEvent::Ready {
        stations: &names,
        epoch_unix_s: clock
            .epoch_wall
            .duration_since(std::time::SystemTime::UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64()),
    })?;
    if start {
        // At the clock's zero, where the original run of a replay started too.
        set.handle_command(Duration::ZERO, OperatorCommand::Start);
    }
    if let Some((b, f, at)) = first {
        let t = clock.frame_time(at);
        if let Some((Some(i), msg)) = set.handle_frame_on(t, b, &f) {
            sink.frame(t, i, &msg);
        }
    }
    let mut analyses = Analyses::new();
    drain(
        &mut set,
        &mut bus,
        clock.peek(),
        sink,
        &mut summary,
        &mut analyses,
    )
    .await?;
    let mut next_tick = Instant::now() + TICK;
    let mut hb_tables = spawn_hb_tables(set.hb_tables_wanted());
    // When the loop last woke: a turn (the cores' work, the reports, the
    // frames sent) takes milliseconds, so one that ends much later stalled
    // too (a blocked write, a slow commit, the process stopped mid-turn). The
    // first turn counts from the clock's zero, where the stations' timers
    // began.
    let mut woke_at = epoch;
    loop {
        let mut turn_start = Instant::now();
        if let Some(late) = stall(woke_at, turn_start) {
            handle_stall(&mut set, &mut clock, sink, late, woke_at)?;
            turn_start = Instant::now();
        }
        let deadline = set.poll_timeout().map(|d| epoch + d);
        // The loop wakes by its next timer at the latest (the tick is always
        // set), or at once if that is past: waking much later means the loop
        // itself stalled while it waited.
        let wake_by = deadline
            .map_or(next_tick, |d| d.min(next_tick))
            .max(turn_start);
        let woken = WakeCheck { wake_by };
        tokio::pin!(woken);
        // The `select!` only says what woke the loop; the turn's work is
        // done after it, timed from the wake, so a stall anywhere in the
        // turn (in a station's computation, a report, a frame sent, or the
        // process stopped there) is seen at the next turn's start.
        let wake = tokio::select! {
            biased;
            // First of all after any wake: a stall of the loop is told to
            // the stations before a frame, a timer or a command reaches
            // them, so no silence check blames it on the instruments, and
            // the frames queued behind it keep their kernel timestamps (the
            // stations' clock is not moved: `peek`).
            late = &mut woken => Wake::Late(late),
            () = &mut shutdown => Wake::Shutdown,
            (b, ev) = bus.recv() => Wake::Bus(b, ev),
            c = next_control(&mut control) => Wake::Control(c),
            t = next_hb_table(&mut hb_tables) => Wake::HbTable(t),
            a = analyses.next() => Wake::Analysed(a),
            () = tokio::time::sleep_until(next_tick) => Wake::Tick,
            () = sleep_until(deadline) => Wake::Timer,
        };
        // The loop was last awake at `slept_since`: a stall found now may
        // have begun any time after it.
        let slept_since = woke_at;
        woke_at = Instant::now();
        // Woken past its timer by a branch other than the check: the loop
        // stopped inside the `select!`'s poll, after the check had been
        // polled (a SIGSTOP takes effect at the thread's next system call,
        // and the next one is the socket read). The frame it brought was
        // queued behind the stall; the stations hear of the stall first.
        if !matches!(wake, Wake::Late(_)) {
            if let Some(late) = stall(wake_by, woke_at) {
                handle_stall(&mut set, &mut clock, sink, late, slept_since)?;
                woke_at = Instant::now();
            }
        }
        // How long the core call of this turn took (attributed to a
        // measurement it produced).
        let mut took = Duration::ZERO;
        match wake {
            Wake::Late(late) => {
                handle_stall(&mut set, &mut clock, sink, late, slept_since)?;
                woke_at = Instant::now();
                continue;
            }
            Wake::Shutdown => {
                tracing::info!("shutdown: every station to its safe state");
                sink.stopping();
                set.handle_command(clock.now(), OperatorCommand::Abort);
                drain(
                    &mut set,
                    &mut bus,
                    clock.now(),
                    sink,
                    &mut summary,
                    &mut analyses,
                )
                .await?;
                // The intervals whose fits are still running are not lost.
                while analyses.pending > 0 {
                    let out = analyses.next().await;
                    report_analysed(out, sink, &mut summary)?;
                }
                break;
            }
            Wake::Bus(b, ev) => match ev {
                Ok(BusEvent::Frame(f, at)) => {
                    let t = clock.frame_time(at);
                    let c0 = std::time::Instant::now();
                    // Decoded once, by the stations; the sink gets what they read.
                    let routed = set.handle_frame_on(t, b, &f);
                    took = c0.elapsed();
                    if let Some((Some(i), msg)) = &routed {
                        sink.frame(t, *i, msg);
                    }
                }
                Ok(BusEvent::State(state)) => {
                    let t = clock.now();
                    let interface = bus.interface(b);
                    tracing::warn!(interface, state = state.tag(), "CAN bus state");
                    summary.bus_events += 1;
                    sink.emit(LoopEvent::Bus {
                        t_s: t.as_secs_f64(),
                        interface,
                        state,
                    })?;
                    // Only the stations on that bus: the others still reach
                    // their instruments.
                    if state.is_lost() {
                        set.handle_bus_lost_on(t, b, state.tag());
                    } else if state.is_restored() {
                        let unsent = bus.take_unsent_while_down(b);
                        if unsent > 0 {
                            tracing::warn!(
                                interface = bus.interface(b),
                                frames = unsent,
                                "frames not sent while the bus was down"
                            );
                        }
                        set.handle_bus_restored_on(t, b);
                    }
                }
                Err(TransportError::Closed) => return Err(TransportError::Closed.into()),
                Err(e) => {
                    // A socket error that is not the bus going away: say so and
                    // go on; a persistent one shows as silent instruments.
                    tracing::error!(interface = bus.interface(b), error = %e, "CAN receive");
                    bus.rest(b, Instant::now() + RECEIVE_ERROR_REST);
                }
            },
            Wake::Control(c) => match c {
                Some(c) => {
                    let t = clock.now();
                    let calibrating = match &c.calibrate {
                        Some(req) => set.start_calibration(&c.station, req),
                        None => Ok(()),
                    };
                    if let Err(e) = calibrating {
                        let _ = c.reply.send(Err(e));
                        continue;
                    }
                    let ok = set.handle_command_for(t, &c.station, c.command);
                    if ok {
                        tracing::info!(station = %c.station, action = action_name(c.command), "operator command");
                        sink.emit(LoopEvent::Control {
                            t_s: t.as_secs_f64(),
                            station: &c.station,
                            action: if c.calibrate.is_some() {
                                "calibrate"
                            } else {
                                action_name(c.command)
                            },
                            by: "http",
                        })?;
                    }
                    // The asker may have gone; the command stands.
                    let _ = c.reply.send(if ok {
                        Ok(())
                    } else {
                        Err(format!("no station {:?}", c.station))
                    });
                }
                None => control = None,
            },
            Wake::Analysed(out) => report_analysed(out, sink, &mut summary)?,
            Wake::HbTable(t) => match t {
                Some(Ok(table)) => set.handle_hb_table(&table),
                Some(Err(e)) => {
                    tracing::error!(error = %e, "yield-stress table not built; no yield stress will be tested")
                }
                None => hb_tables = None,
            },
            Wake::Tick => {
                next_tick = Instant::now() + TICK;
                sink.tick(&set, clock.peek(), &bus.reports())?;
            }
            Wake::Timer => {
                let c0 = std::time::Instant::now();
                if let Some(d) = deadline {
                    sink.timer_ran(tokio::time::Instant::now().saturating_duration_since(d));
                }
                set.handle_timeout(clock.now());
                took = c0.elapsed();
            }
        }
        sink.computed(took);
        drain(
            &mut set,
            &mut bus,
            clock.peek(),
            sink,
            &mut summary,
            &mut analyses,
        )
        .await?;
    }
    summary.bus = bus.stats();
    Ok(summary)
}

/// Frames and timers more than this far apart from the monotonic clock are
/// timed by the monotonic clock (the wall clock was stepped).
const MAX_TIMESTAMP_SKEW: Duration = Duration::from_millis(500);

/// The stations' time since the epoch. Timers run on the monotonic clock; a
/// frame is timed by its kernel receive timestamp on the same scale, so the
/// samples of a measurement carry their bus arrival times, not the loop's
/// scheduling delay (and a recording replayed by canplayer is timed as it was
/// recorded). Never goes backwards; a timestamp far from the monotonic clock
/// (a stepped wall clock) is ignored.
struct StationClock {
    epoch: Instant,
    epoch_wall: std::time::SystemTime,
    last: Duration,
    /// When the last stall of the loop began (station time): frames stamped
    /// since then were queued behind it, and keep their kernel timestamps
    /// although these lag the monotonic clock by up to the stall.
    stalled_from: Option<Duration>,
}

impl StationClock {
    /// Epoch now, or (replay) `lead` before the wall-clock time `first_frame`.
    fn new(first_frame: Option<std::time::SystemTime>, lead: Duration) -> Self {
        let now = Instant::now();
        StationClock {
            epoch: now.checked_sub(lead).unwrap_or(now),
            epoch_wall: first_frame.map_or_else(std::time::SystemTime::now, |t| t - lead),
            last: Duration::ZERO,
            stalled_from: None,
        }
    }

    /// The loop stalled for `late` until now.
    fn stalled(&mut self, late: Duration) {
        self.stalled_from = Some(self.peek().saturating_sub(late));
    }

    /// Time for a call into the cores (a timer, a command): from here on no
    /// frame is timed earlier.
    fn now(&mut self) -> Duration {
        self.last = self.epoch.elapsed().max(self.last);
        self.last
    }

    /// Time for reports only: does not move the cores' clock. Frames queued
    /// behind a report keep their kernel timestamps; with `now` here they
    /// were all timed at the moment the report was written, later than they
    /// arrived (and a replay of the recording, timed by those timestamps,
    /// saw a different timeline from the original's).
    fn peek(&self) -> Duration {
        self.epoch.elapsed().max(self.last)
    }

    fn frame_time(&mut self, at: Option<std::time::SystemTime>) -> Duration {
        let mono = self.epoch.elapsed();
        let queued_since = self
            .stalled_from
            .map_or(mono, |s| s.min(mono))
            .saturating_sub(MAX_TIMESTAMP_SKEW);
        let stamped = at.and_then(|w| w.duration_since(self.epoch_wall).ok());
        if stamped.is_some_and(|t| t.abs_diff(mono) < MAX_TIMESTAMP_SKEW) {
            // A frame of now: the queue behind the stall (first in, first
            // out) has been read.
            self.stalled_from = None;
        }
        let t = stamped
            .filter(|t| t.abs_diff(mono) < MAX_TIMESTAMP_SKEW || (queued_since..=mono).contains(t))
            .unwrap_or(mono);
        self.last = t.max(self.last);
        self.last
    }
}

/// The loop stalled for `late` until now: the stations count no silence in
/// it, the frames queued behind it keep their kernel timestamps (the
/// stations' clock is not moved: `peek`), and the stall is reported.
///
/// The loop knows it woke `late` past its timer, not when the stall began:
/// anywhere since it last woke (`since`). The stations excuse all of that
/// span (at most a tick more than the stall), and the report gives both.
fn handle_stall(
    set: &mut StationSet,
    clock: &mut StationClock,
    sink: &mut impl Sink,
    late: Duration,
    since: Instant,
) -> Result<(), RunError> {
    let t = clock.peek();
    let span = Instant::now().saturating_duration_since(since).max(late);
    tracing::warn!(
        stalled_s = late.as_secs_f64(),
        excused_s = span.as_secs_f64(),
        "the station loop stalled"
    );
    set.handle_stall(t, span);
    clock.stalled(span);
    let reported = Instant::now();
    sink.emit(LoopEvent::LoopStalled {
        t_s: t.as_secs_f64(),
        stalled_s: late.as_secs_f64(),
        excused_s: span.as_secs_f64(),
    })?;
    // A report that itself stalls (a slow store) is excused without another
    // report, which would stall again.
    let took = reported.elapsed();
    if took >= LOOP_STALL_MIN {
        set.handle_stall(clock.peek(), took);
    }
    Ok(())
}

/// What woke the loop: one branch of its `select!`, with what it carried.
enum Wake {
    /// The loop woke this much past its timer ([`WakeCheck`]).
    Late(Duration),
    /// The shutdown future completed.
    Shutdown,
    /// A frame, a bus state change or a receive error, and its bus.
    Bus(BusId, Result<BusEvent, TransportError>),
    /// An operator command (`None`: the control channel closed).
    Control(Option<Control>),
    /// A yield-stress table (`None`: the table thread is done).
    HbTable(Option<HbTableResult>),
    /// A concentric interval's analysis came back from off the loop.
    Analysed(Analysed),
    /// The once-a-second tick.
    Tick,
    /// The stations' earliest timer.
    Timer,
}

/// Ready when a poll finds the loop awake later than `wake_by` by a stall
/// ([`LOOP_STALL_MIN`]); pending otherwise. Polled first in the loop's
/// `select!`, so it sees every wake before any other branch: the loop is only
/// polled after `wake_by` if its timer failed to wake it then.
struct WakeCheck {
    wake_by: Instant,
}

impl Future for WakeCheck {
    type Output = Duration;

    fn poll(
        self: std::pin::Pin<&mut Self>,
        _cx: &mut std::task::Context<'_>,
    ) -> std::task::Poll<Duration> {
        match stall(self.wake_by, Instant::now()) {
            Some(late) => std::task::Poll::Ready(late),
            None => std::task::Poll::Pending,
        }
    }
}

async fn sleep_until(deadline: Option<Instant>) {
    match deadline {
        Some(d) => tokio::time::sleep_until(d).await,
        None => std::future::pending().await,
    }
}

/// Everything the cores want done: frames to the bus, reports to the sink.
async fn drain<T: Transport>(
    set: &mut StationSet,
    bus: &mut Buses<T>,
    now: Duration,
    sink: &mut impl Sink,
    summary: &mut RunSummary,
    analyses: &mut Analyses,
) -> Result<(), RunError> {
    while let Some((b, o)) = set.poll_routed() {
        match o {
            Output::Transmit(f) => match bus.send(b, &f).await {
                Ok(()) => {}
                Err(TransportError::Down) => {
                    summary.unsent_while_down += 1;
                    bus.unsent_while_down(b);
                }
                Err(e) => {
                    tracing::warn!(interface = bus.interface(b), frame = %f, error = %e, "frame not sent")
                }
            },
            Output::Record(r) => {
                summary.records += 1;
                sink.emit(LoopEvent::Cycle(&r))?;
            }
            Output::Interval(r) => {
                summary.records += 1;
                sink.emit(LoopEvent::Interval(&r))?;
            }
            Output::Analyse(job) => analyses.start(job),
            Output::Fault(f) => {
                summary.faults += 1;
                tracing::warn!(station = %f.station, cause = %f.message, "fault: safe state");
                sink.emit(LoopEvent::Fault(&f))?;
            }
            Output::Phase(p) => {
                tracing::info!(station = %p.station, from = ?p.from, to = ?p.to, cycle = p.cycle, "phase");
                sink.emit(LoopEvent::Phase {
                    t_s: now.as_secs_f64(),
                    change: &p,
                })?;
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    /// Run `set` over `bus` on a runtime of its own until `done` (polled
    /// every 20 ms; a minute at most, the bound no test here is about).
    fn run_until<T: Transport>(
        set: StationSet,
        bus: T,
        sink: &mut impl Sink,
        done: impl Fn() -> bool,
    ) {
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let shutdown = async move {
            let t0 = std::time::Instant::now();
            while !done() && t0.elapsed() < Duration::from_secs(60) {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        };
        rt.block_on(run_stations(
            set,
            Buses::one("vcan0", bus),
            RunOptions::default(),
            None,
            shutdown,
            sink,
        ))
        .unwrap();
    }

    #[test]
    fn config_errors_name_the_station_and_field() {
        let e = RunConfig::parse("interface = \"vcan0\"\n[[marsh]]\ntube_diameter_m = 0.0\n")
            .unwrap_err();
        assert!(e.to_string().contains("marsh[0].tube_diameter_m"), "{e}");
        let e = RunConfig::parse("interface = \"vcan0\"\n[[marsh]]\ntube_diameter = 0.004\n")
            .unwrap_err();
        assert!(e.to_string().contains("unknown field"), "{e}");
        let e = RunConfig::parse("interface = \"vcan0\"\n").unwrap_err();
        assert!(e.to_string().contains("no station"), "{e}");
        let e = RunConfig::parse(
            "interface = \"vcan0\"\n[[marsh]]\nslot = 0\n[[marsh]]\nname = \"b\"\nslot = 0\n",
        )
        .unwrap_err();
        assert!(e.to_string().contains("marsh[1].slot: slot 0"), "{e}");
    }

    #[test]
    fn the_shipped_sim_config_is_valid() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/rheod-sim.toml");
        let cfg = RunConfig::load(Path::new(path)).unwrap();
        assert_eq!(cfg.interface, "vcan0");
        assert_eq!(cfg.marsh.len(), 1);
        assert_eq!(cfg.helical.len(), 1);
    }

    #[test]
    fn a_stepped_wall_clock_moves_no_station_time() {
        // The fault matrix's "clock jumps": frames' kernel timestamps are
        // wall-clock times, and NTP or an operator can step the wall clock.
        use std::time::SystemTime;
        let mut clock = StationClock::new(None, Duration::ZERO);
        std::thread::sleep(Duration::from_millis(20));
        let wall = SystemTime::now();
        let t0 = clock.frame_time(Some(wall));
        assert!(t0 >= Duration::from_millis(20) && t0 < Duration::from_millis(500));
        // An hour ahead, then an hour behind: timed by the monotonic clock.
        let ahead = clock.frame_time(Some(wall + Duration::from_secs(3600)));
        assert!(ahead < t0 + MAX_TIMESTAMP_SKEW, "{ahead:?} after {t0:?}");
        let behind = clock.frame_time(Some(wall - Duration::from_secs(3600)));
        assert!(
            behind >= ahead,
            "never backwards: {behind:?} after {ahead:?}"
        );
        assert!(behind < t0 + MAX_TIMESTAMP_SKEW);
        // A frame a little older than the last one is clamped, not reversed.
        let late = clock.frame_time(Some(wall - Duration::from_millis(100)));
        assert!(late >= behind);
        // Timers do not see the wall clock at all.
        assert!(clock.now() >= late && clock.now() < Duration::from_secs(1));
    }

    #[test]
    fn frames_queued_behind_a_stall_keep_their_kernel_timestamps() {
        use std::time::SystemTime;
        let mut clock = StationClock::new(None, Duration::ZERO);
        let queued = SystemTime::now();
        std::thread::sleep(Duration::from_millis(700));
        // Without a stall, a stamp 0.7 s behind is taken for a stepped
        // wall clock and timed now.
        let mut plain = StationClock {
            stalled_from: None,
            ..clock
        };
        assert!(plain.frame_time(Some(queued)) >= Duration::from_millis(700));
        // The loop saw its stall: the frame queued in it keeps its stamp.
        clock.stalled(Duration::from_millis(700));
        let t = clock.frame_time(Some(queued));
        assert!(t < Duration::from_millis(300), "{t:?}: timed at the wake");
        // A frame of now ends the queue; an old stamp after it is a stepped
        // clock again.
        let fresh = clock.frame_time(Some(SystemTime::now()));
        assert!(fresh >= Duration::from_millis(700));
        assert!(clock.stalled_from.is_none());
    }

    #[test]
    fn a_wake_past_the_timer_is_a_stall_and_a_wake_on_time_is_not() {
        let t0 = Instant::now();
        assert_eq!(stall(t0, t0 + Duration::from_millis(40)), None);
        assert_eq!(
            stall(t0, t0 + Duration::from_millis(1500)),
            Some(Duration::from_millis(1500))
        );
        assert_eq!(stall(t0 + Duration::from_secs(1), t0), None, "early");
    }

    /// A turn that stalls after the loop woke (here a report that blocks
    /// for 600 ms; a SIGSTOP while a station computes is the same) is a
    /// stall of the loop: the next turn reports it, as long as it was.
    #[test]
    fn a_stall_in_the_middle_of_a_turn_is_reported() {
        use std::sync::{Arc, Mutex};
        #[derive(Default)]
        struct Seen {
            stalled_s: Vec<f64>,
            ticks: usize,
        }
        struct StallingSink(Arc<Mutex<Seen>>);
        impl Sink for StallingSink {
            fn emit(&mut self, ev: LoopEvent<'_>) -> Result<(), RunError> {
                if let LoopEvent::LoopStalled { stalled_s, .. } = ev {
                    self.0.lock().unwrap().stalled_s.push(stalled_s);
                }
                Ok(())
            }
            fn tick(
                &mut self,
                _set: &StationSet,
                _now: Duration,
                _buses: &[BusReport<'_>],
            ) -> Result<(), RunError> {
                let first = {
                    let mut seen = self.0.lock().unwrap();
                    seen.ticks += 1;
                    seen.ticks == 1
                };
                if first {
                    std::thread::sleep(Duration::from_millis(600));
                }
                Ok(())
            }
        }
        let cfg = RunConfig::parse("interface = \"vcan0\"\n[[marsh]]\nname = \"m\"\n").unwrap();
        let set = cfg.stations(Duration::ZERO).unwrap();
        let bus = transport::MemoryBus::new();
        let station_ep = bus.endpoint(&receive_filters(&set));
        let seen = Arc::new(Mutex::new(Seen::default()));
        let watch = seen.clone();
        let mut sink = StallingSink(seen.clone());
        // Until the turn after the stalling one has run.
        run_until(set, station_ep, &mut sink, move || {
            watch.lock().unwrap().ticks >= 3
        });
        let seen = seen.lock().unwrap();
        assert!(seen.ticks >= 3, "the loop ran on: {} ticks", seen.ticks);
        assert!(
            seen.stalled_s.iter().any(|&s| s >= 0.6),
            "the 600 ms stall in a turn was not reported: {:?}",
            seen.stalled_s
        );
    }

    /// The loop stopped inside the `select!`'s poll, after the stall check
    /// was polled and before the socket read returned (where a SIGSTOP lands
    /// when it finds the loop running: at its next system call): the frame
    /// that wakes it comes past the loop's timer, and the stall is reported.
    #[test]
    fn a_stall_inside_the_wait_for_a_frame_is_reported() {
        use std::sync::atomic::{AtomicUsize, Ordering};
        use std::sync::{Arc, Mutex};
        /// A bus whose third receive blocks 1.3 s (longer than a tick) and
        /// then brings a frame; the others wait on the memory bus.
        struct StopsInRecv {
            inner: transport::MemoryEndpoint,
            calls: Arc<AtomicUsize>,
        }
        impl Transport for StopsInRecv {
            async fn recv(&mut self) -> Result<BusEvent, TransportError> {
                if self.calls.fetch_add(1, Ordering::SeqCst) == 2 {
                    std::thread::sleep(Duration::from_millis(1300));
                    let f = protocol::CanFrame::new(protocol::CanId::Standard(0x7ff), &[])
                        .expect("an empty standard frame");
                    return Ok(BusEvent::Frame(f, None));
                }
                self.inner.recv().await
            }
            async fn send(&mut self, frame: &protocol::CanFrame) -> Result<(), TransportError> {
                self.inner.send(frame).await
            }
            fn stats(&self) -> TransportStats {
                self.inner.stats()
            }
        }
        struct Stalls(Arc<Mutex<Vec<f64>>>);
        impl Sink for Stalls {
            fn emit(&mut self, ev: LoopEvent<'_>) -> Result<(), RunError> {
                if let LoopEvent::LoopStalled { stalled_s, .. } = ev {
                    self.0.lock().unwrap().push(stalled_s);
                }
                Ok(())
            }
        }
        let cfg = RunConfig::parse("interface = \"vcan0\"\n[[marsh]]\nname = \"m\"\n").unwrap();
        let set = cfg.stations(Duration::ZERO).unwrap();
        let bus = transport::MemoryBus::new();
        let calls = Arc::new(AtomicUsize::new(0));
        let ep = StopsInRecv {
            inner: bus.endpoint(&receive_filters(&set)),
            calls: calls.clone(),
        };
        let stalls = Arc::new(Mutex::new(Vec::new()));
        let watch = calls.clone();
        let mut sink = Stalls(stalls.clone());
        run_until(set, ep, &mut sink, move || {
            watch.load(Ordering::SeqCst) >= 4
        });
        assert!(calls.load(Ordering::SeqCst) >= 4, "the loop ran on");
        let stalls = stalls.lock().unwrap();
        assert!(
            stalls.iter().any(|&s| s >= 0.25),
            "the stop inside the receive was not reported: {stalls:?}"
        );
    }

    #[test]
    fn a_report_does_not_move_the_frames_timeline() {
        use std::time::SystemTime;
        let mut clock = StationClock::new(None, Duration::ZERO);
        let queued = SystemTime::now();
        std::thread::sleep(Duration::from_millis(30));
        // Writing a report between two frames: the second keeps its time.
        let _ = clock.peek();
        let t = clock.frame_time(Some(queued));
        assert!(t < Duration::from_millis(25), "{t:?}: timed at the report");
        // A timer does move it: no frame may be timed before a call made.
        let timer = clock.now();
        assert!(clock.frame_time(Some(queued)) >= timer);
    }

    /// The keys as a config file gives them: `[marsh.calibration]` under a
    /// station, the old `entrance_loss_k` an override of the total, bad
    /// values named by their key.
    #[test]
    fn the_config_keys_parse_and_check_by_name() {
        let cfg = crate::run::RunConfig::parse(
            "interface = \"vcan0\"\n[[marsh]]\nname = \"m\"\nk_entrance = 0.4\n\
             [marsh.calibration]\nfluid = \"oil\"\ncycles = 3\noil_viscosity_pa_s = 0.05\n\
             at_start = true\n",
        )
        .unwrap();
        let m = &cfg.marsh[0];
        assert_eq!(
            m.calibration.fluid,
            rheo_core::calibration::ReferenceFluid::Oil
        );
        assert_eq!(m.calibration.cycles, 3);
        assert!(m.calibration.at_start);
        assert_eq!(
            m.end_loss(),
            rheo_core::rheology::EndLoss::Developed {
                k_entrance: 0.4,
                k_entrance_std: 0.2
            }
        );
        let old = rheo_core::config::StationConfig {
            entrance_loss_k: Some(1.1),
            ..rheo_core::config::StationConfig::default()
        };
        assert_eq!(
            old.end_loss(),
            rheo_core::rheology::EndLoss::Total {
                k: 1.1,
                k_std: 0.05
            }
        );
        let bad = crate::run::RunConfig::parse(
            "interface = \"vcan0\"\n[[marsh]]\nname = \"m\"\n[marsh.calibration]\ncycles = 0\n",
        );
        let e = bad.unwrap_err().to_string();
        assert!(e.contains("calibration.cycles"), "{e}");
        let unknown = crate::run::RunConfig::parse(
            "interface = \"vcan0\"\n[[marsh]]\nname = \"m\"\n[marsh.calibration]\nfluids = \"oil\"\n",
        );
        assert!(unknown.unwrap_err().to_string().contains("fluids"));
    }

    /// A bus for the [`Buses`] tests: an endless queue of frames (`busy`),
    /// or nothing but receive errors, or silence; sends find the queue full
    /// when `queue_full`.
    struct Scripted {
        recv: Recv,
        queue_full: bool,
        sends: u64,
    }

    #[derive(Clone, Copy)]
    enum Recv {
        Busy,
        Failing,
        Silent,
    }

    impl Transport for Scripted {
        async fn recv(&mut self) -> Result<BusEvent, TransportError> {
            match self.recv {
                Recv::Busy => {
                    let f = protocol::CanFrame::new(protocol::CanId::Standard(0x181), &[0; 8])
                        .expect("a standard frame");
                    Ok(BusEvent::Frame(f, None))
                }
                Recv::Failing => Err(TransportError::Io(std::io::Error::other("scripted"))),
                Recv::Silent => std::future::pending().await,
            }
        }
        async fn send(&mut self, _frame: &protocol::CanFrame) -> Result<(), TransportError> {
            self.sends += 1;
            if self.queue_full {
                Err(TransportError::QueueFull {
                    tries: 12,
                    waited_ms: 100,
                })
            } else {
                Ok(())
            }
        }
        fn stats(&self) -> TransportStats {
            TransportStats::default()
        }
    }

    fn scripted(recv: Recv) -> Scripted {
        Scripted {
            recv,
            queue_full: false,
            sends: 0,
        }
    }

    fn paused() -> tokio::runtime::Runtime {
        tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .start_paused(true)
            .build()
            .unwrap()
    }

    /// Two buses that both always have a frame: they are received from in
    /// turn, so the first never starves the second.
    #[test]
    fn busy_buses_are_received_from_in_turn() {
        let mut buses = Buses::new(vec![
            ("can0".into(), scripted(Recv::Busy)),
            ("can1".into(), scripted(Recv::Busy)),
        ]);
        let got: Vec<usize> = paused().block_on(async {
            let mut got = Vec::new();
            for _ in 0..6 {
                got.push(buses.recv().await.0.index());
            }
            got
        });
        assert_eq!(got, [0, 1, 0, 1, 0, 1]);
    }

    /// A bus whose receive fails rests; the other bus's frames come on
    /// meanwhile, and the failing one is tried again after its rest.
    #[test]
    fn a_failing_bus_rests_and_the_other_goes_on() {
        let mut buses = Buses::new(vec![
            ("can0".into(), scripted(Recv::Failing)),
            ("can1".into(), scripted(Recv::Busy)),
        ]);
        paused().block_on(async {
            let (b, ev) = buses.recv().await;
            assert_eq!(b.index(), 0);
            assert!(ev.is_err());
            let t0 = Instant::now();
            buses.rest(b, t0 + RECEIVE_ERROR_REST);
            // Within the rest: can1 only, and no time passes.
            for _ in 0..5 {
                assert_eq!(buses.recv().await.0.index(), 1);
            }
            assert_eq!(Instant::now(), t0);
            // can1 silent now: the next event is can0's, after its rest.
            buses.buses[1].1.recv = Recv::Silent;
            let (b, ev) = buses.recv().await;
            assert_eq!(b.index(), 0);
            assert!(ev.is_err());
            assert_eq!(Instant::now(), t0 + RECEIVE_ERROR_REST);
        });
    }

    /// A bus whose transmit queue stayed full is not retried for a while:
    /// its next sends fail at once (counted as failed), the other bus's go
    /// through, and after the hold it is tried again.
    #[test]
    fn a_bus_with_a_full_queue_is_not_retried_for_a_while() {
        let mut full = scripted(Recv::Silent);
        full.queue_full = true;
        let mut buses = Buses::new(vec![
            ("can0".into(), full),
            ("can1".into(), scripted(Recv::Silent)),
        ]);
        let f = protocol::CanFrame::new(protocol::CanId::Standard(0x200), &[0; 8]).unwrap();
        paused().block_on(async {
            let (a, b) = (BusId::new(0), BusId::new(1));
            assert!(matches!(
                buses.send(a, &f).await,
                Err(TransportError::QueueFull { tries: 12, .. })
            ));
            for _ in 0..3 {
                assert!(matches!(
                    buses.send(a, &f).await,
                    Err(TransportError::QueueFull { tries: 0, .. })
                ));
                assert!(buses.send(b, &f).await.is_ok());
            }
            assert_eq!(buses.buses[0].1.sends, 1, "not retried in the hold");
            assert_eq!(buses.reports()[0].stats.tx_failed, 3);
            tokio::time::sleep(QUEUE_FULL_HOLD).await;
            assert!(buses.send(a, &f).await.is_err());
            assert_eq!(buses.buses[0].1.sends, 2, "tried again after the hold");
        });
    }

    /// The stations on more buses than were opened: refused before the loop.
    #[test]
    fn stations_on_more_buses_than_opened_are_refused() {
        let cfg = RunConfig::parse(
            "interface = \"vcan0\"\n[[marsh]]\nname = \"a\"\n\
             [[marsh]]\nname = \"b\"\ninterface = \"vcan1\"\n",
        )
        .unwrap();
        let set = cfg.stations(Duration::ZERO).unwrap();
        let r = paused().block_on(run_stations(
            set,
            Buses::one("vcan0", scripted(Recv::Silent)),
            RunOptions::default(),
            None,
            std::future::pending(),
            &mut JsonLines::new(Vec::new()),
        ));
        assert!(
            matches!(
                r,
                Err(RunError::Buses {
                    stations: 2,
                    given: 1
                })
            ),
            "{r:?}"
        );
    }
}
