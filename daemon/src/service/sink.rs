//! The service's [`Sink`] and the store writer: one pipeline from the loop
//! to every consumer.
//!
//! The loop's side ([`ServiceSink`]) serialises each report once, into the
//! JSON line the store keeps, and hands that line with what the status needs
//! of the report, typed ([`Pending`], [`Update`]), to the **store writer**, a
//! thread of its own that owns the [`Store`]. Nothing is parsed back: stdout
//! prints the stored line (with its id), the status keeps the typed phase,
//! fault and bus state and, for a measurement, the stored line itself. The loop never waits for a commit (nor
//! its fsync): a slow disk delays the records, never a frame or a valve
//! command. The writer commits what has queued up in one transaction, and
//! only after the commit publishes each entry with its id: the stdout line,
//! the [`Status`] snapshot (a `tokio::sync::watch`) for HTTP, the `/events`
//! broadcast and, for measurements, the WITS0 port. "Committed before
//! published" holds for every consumer.
//!
//! Live readings do not wait for the store and do not take the status's
//! lock per frame: the sink keeps each instrument's last reading and
//! publishes them all at the loop's tick (about once a second).
//!
//! When the store cannot write (the disk full, an I/O error) that is a fault
//! of the service, not a crash: it is logged and shown on `/status`,
//! `/readyz` and `/metrics`, and the reports wait in memory, in order, and
//! are committed and published when the store writes again (retried every
//! [`RETRY`]). Nothing is lost silently: beyond [`MAX_PENDING`] waiting
//! reports the oldest is dropped, counted (`rheod_store_dropped_total`) and
//! written to stdout as an `unstored` line; at shutdown
//! ([`ServiceSink::finish`]) every waiting report is committed or, when
//! the store still cannot write, written to stdout as an `unstored` line
//! and counted in the exit report:
//!
//! ```json
//! {"event":"unstored","reason":"store full: …","record":{…the report's line…}}
//! ```
//!
//! A damaged database (see [`super::store`]) is moved aside and a fresh one
//! started; the service stays in store fault (`/readyz` 503) until it is
//! restarted, so that someone looks at the file kept aside.

use super::notify::Notifier;
use super::store::{Entry, NewEntry, Store, StoreError, MAX_BATCH};
use super::units::MudReport;
use super::wits;
use super::WitsConfig;
use crate::run::{JsonLines, LoopEvent, RunError, Sink};
use protocol::{Message, Reading, ValvePosition};
use rheo_core::multi::{AnyStation, StationSet};
use rheo_core::record::{FaultRecord, InterlockKind, PhaseName};
use serde::Serialize;
use serde_json::value::RawValue;
use std::collections::{BTreeMap, VecDeque};
use std::io::Write;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::{Duration, SystemTime};
use transport::{BusState, TransportStats};

/// Reports waiting for a store that cannot write, at most; beyond this the
/// oldest are dropped, counted (`rheod_store_dropped_total`) and written to
/// stdout as `unstored` lines.
pub const MAX_PENDING: usize = 100_000;

/// How often the writer retries a store that cannot write.
pub const RETRY: Duration = Duration::from_secs(1);

/// How often the writer deletes entries past the retention.
const PRUNE_EVERY_S: f64 = 3600.0;

/// Seconds since the Unix epoch, now.
pub fn unix_now_s() -> f64 {
    SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// One instrument's last reading.
#[derive(Debug, Clone, Serialize)]
pub struct ReadingStatus {
    /// The value (1/0 for switches and on/off states).
    pub value: f64,
    /// Its unit, or what the number means (`wet`, `open`, `running`).
    pub unit: &'static str,
    /// The instrument flags it bad.
    pub sensor_fault: bool,
    /// When it arrived (Unix seconds).
    pub unix_s: f64,
}

/// One station, as the service sees it.
#[derive(Debug, Clone)]
pub struct StationStatus {
    /// Name.
    pub name: String,
    /// `marsh` or `helical`.
    pub kind: &'static str,
    /// Bus slot.
    pub slot: u8,
    /// The CAN interface it is on.
    pub interface: String,
    /// Phase (`rest`, `fill`, …, `faulted`, `idle`, `sweep`).
    pub phase: PhaseName,
    /// Since when (Unix seconds).
    pub phase_since_unix_s: f64,
    /// Cycle or interval number of the phase.
    pub cycle: u64,
    /// The latched fault while the station is faulted.
    pub active_fault: Option<FaultRecord>,
    /// Last measurement: the record's JSON line as the store keeps it.
    pub last_measurement: Option<Box<RawValue>>,
    /// The last measurement in oilfield units.
    pub last_mud_report: Option<MudReport>,
    /// When it was made (Unix seconds).
    pub last_measurement_unix_s: Option<f64>,
    /// Last reading of each instrument, by its Fig. 2.1 / 2.9 tag.
    pub readings: BTreeMap<&'static str, ReadingStatus>,
    /// Measurements made since the service started.
    pub measurements: u64,
    /// Faults since the service started, by cause.
    pub faults: BTreeMap<InterlockKind, u64>,
    /// Sum and count of the computation times of its measurements (the
    /// station-core call that produced each), and the last.
    pub compute_s: (f64, u64, f64),
    /// The tube calibration in use (Marsh stations): `nominal` or the
    /// calibration file's date, fluid, `d_eff_m` and `k_entrance`.
    pub calibration: Option<rheo_core::calibration::CalibrationCite>,
    /// A calibration in progress: fluid, cycles in and wanted.
    pub calibrating: Option<CalibrationProgress>,
    density_kg_m3: Option<f64>,
}

impl Default for StationStatus {
    fn default() -> Self {
        StationStatus {
            name: String::new(),
            kind: "",
            slot: 0,
            interface: String::new(),
            phase: PhaseName::Idle,
            phase_since_unix_s: 0.0,
            cycle: 0,
            active_fault: None,
            last_measurement: None,
            last_mud_report: None,
            last_measurement_unix_s: None,
            readings: BTreeMap::new(),
            measurements: 0,
            faults: BTreeMap::new(),
            compute_s: (0.0, 0, 0.0),
            calibration: None,
            calibrating: None,
            density_kg_m3: None,
        }
    }
}

/// A calibration in progress, on `/status`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CalibrationProgress {
    /// Reference fluid.
    pub fluid: rheo_core::calibration::ReferenceFluid,
    /// Calibration cycles in.
    pub cycles_done: usize,
    /// Calibration cycles wanted.
    pub cycles_wanted: u32,
}

/// The calibration state of a station core, for its status.
fn calibration_status(
    s: &AnyStation,
) -> (
    Option<rheo_core::calibration::CalibrationCite>,
    Option<CalibrationProgress>,
) {
    match s {
        AnyStation::Marsh(m) => (
            Some(m.calibration().clone()),
            m.calibration_run().map(|r| {
                let (done, wanted) = r.progress();
                CalibrationProgress {
                    fluid: r.fluid(),
                    cycles_done: done,
                    cycles_wanted: wanted,
                }
            }),
        ),
        AnyStation::Helical(_) | AnyStation::Concentric(_) => (None, None),
    }
}

/// One CAN interface in the [`Status`].
#[derive(Debug, Clone, PartialEq)]
pub struct BusStatus {
    /// Its name (`can0`).
    pub interface: String,
    /// Its last state (`up` until told otherwise).
    pub state: BusState,
    /// Its transport's counters (as of the last tick).
    pub stats: TransportStats,
}

/// What the HTTP thread reads.
#[derive(Debug, Clone)]
pub struct Status {
    /// When the service started (Unix seconds).
    pub started_unix_s: f64,
    /// The stations.
    pub stations: Vec<StationStatus>,
    /// The CAN buses' state: a lost one's when any is lost (the first of
    /// them), else the last change's (`up` until told otherwise).
    pub bus_state: BusState,
    /// Bus state changes seen (every bus), by state's tag.
    pub bus_events: BTreeMap<&'static str, u64>,
    /// The transports' counters, every bus added up.
    pub bus: TransportStats,
    /// Each CAN interface, in the stations' bus order.
    pub buses: Vec<BusStatus>,
    /// Entries committed to the store since start.
    pub store_entries: u64,
    /// Entries waiting for the store.
    pub store_pending: usize,
    /// Entries dropped from a full wait queue.
    pub store_dropped: u64,
    /// Why the store cannot write, while it cannot.
    pub store_fault: Option<String>,
    /// WITS0 blocks queued for the port, and dropped for a full queue.
    pub wits_blocks: (u64, u64),
    /// How late the loop ran the stations' timers (as of the last tick).
    pub timer_lateness: Lateness,
    /// The fleet publisher's state (`None` without `[mqtt]`).
    pub fleet: Option<FleetStatus>,
}

/// The fleet publisher on `/status` (`mqtt`) and `/metrics`: written by
/// [`super::fleet`], read by HTTP.
#[derive(Debug, Clone, Default, Serialize)]
pub struct FleetStatus {
    /// The broker's URL.
    pub broker: String,
    /// `connecting`, `waiting_for_host`, `connected`, `disconnected`,
    /// `stopped`.
    pub state: &'static str,
    /// Why it is not connected (a refusal names the keys to look at).
    pub error: Option<String>,
    /// Every entry up to this id is acknowledged by the broker.
    pub cursor_id: i64,
    /// Stored entries not yet acknowledged.
    pub backlog: i64,
    /// Messages handed to the broker since start (births included).
    pub published_total: u64,
    /// Entries the broker acknowledged since start.
    pub acknowledged_total: u64,
    /// Sessions the broker accepted since start.
    pub connections_total: u64,
    /// The current session's Sparkplug `bdSeq`.
    pub bd_seq: u64,
}

impl Default for Status {
    fn default() -> Self {
        Status {
            started_unix_s: 0.0,
            stations: Vec::new(),
            bus_state: BusState::Up,
            bus_events: BTreeMap::new(),
            bus: TransportStats::default(),
            buses: Vec::new(),
            store_entries: 0,
            store_pending: 0,
            store_dropped: 0,
            store_fault: None,
            wits_blocks: (0, 0),
            timer_lateness: Lateness::default(),
            fleet: None,
        }
    }
}

/// Upper bounds (seconds) of the timer-lateness histogram's buckets.
pub const LATENESS_BUCKETS_S: [f64; 8] = [0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1];

/// A histogram of how late the loop ran the stations' timers: the time from
/// a deadline to the core being called for it. This is the station's timing
/// as the rig sees it; HTTP load must not move it.
#[derive(Debug, Clone, Copy, Default, Serialize)]
pub struct Lateness {
    /// Counts at or below each of [`LATENESS_BUCKETS_S`] (not cumulative).
    pub buckets: [u64; 8],
    /// Sum, seconds; count; the largest, seconds.
    pub sum_s: f64,
    /// Timers run.
    pub count: u64,
    /// The latest any timer ran, seconds.
    pub max_s: f64,
}

impl Lateness {
    /// Count one timer run `late`.
    pub fn add(&mut self, late: Duration) {
        let s = late.as_secs_f64();
        if let Some(i) = LATENESS_BUCKETS_S.iter().position(|b| s <= *b) {
            self.buckets[i] += 1;
        }
        self.sum_s += s;
        self.count += 1;
        self.max_s = self.max_s.max(s);
    }
}

/// State shared between the loop, the store writer and the HTTP thread.
#[derive(Debug)]
pub struct Shared {
    /// The status snapshot: the loop updates the live parts (readings, bus
    /// counters, timer lateness), the writer what it committed.
    pub status: tokio::sync::watch::Sender<Status>,
    /// New entries, for `/events`.
    pub events: tokio::sync::broadcast::Sender<Arc<Entry>>,
    /// On the bus with the store open.
    pub ready: AtomicBool,
    /// Wall-clock milliseconds of the loop's last tick (liveness).
    pub last_tick_ms: AtomicU64,
    /// The data directory (the HTTP thread opens its own reader).
    pub data_dir: std::path::PathBuf,
    /// A reader met a corruption error (its message): the writer checks the
    /// file and, if it is damaged, moves it aside.
    pub corruption: std::sync::Mutex<Option<String>>,
}

impl Shared {
    /// The current status snapshot (a read lock: hold it briefly).
    pub fn status(&self) -> tokio::sync::watch::Ref<'_, Status> {
        self.status.borrow()
    }

    /// A reader's error: if it says the file is damaged, tell the writer.
    pub fn corruption_seen(&self, e: &StoreError) {
        if e.is_corrupt() {
            *self.corruption.lock().unwrap_or_else(|p| p.into_inner()) = Some(e.to_string());
        }
    }

    /// Change the status.
    pub fn update(&self, f: impl FnOnce(&mut Status)) {
        self.status.send_modify(f);
    }
}

/// One report on its way to the store: what is committed, and what the
/// writer publishes after the commit.
#[derive(Debug)]
pub struct Pending {
    /// Wall-clock time, Unix seconds.
    pub unix_s: f64,
    /// Station (`""` for the service's own reports).
    pub station: String,
    /// Kind (`cycle`, `phase`, …): the store's column.
    pub kind: &'static str,
    /// The JSON line as stored: the report's one serialisation.
    pub line: String,
    /// What the report changes in the status, once committed.
    pub update: Update,
}

/// What a committed report changes in the [`Status`], typed: the writer
/// dispatches on this, never on the kind's string or the line's fields.
#[derive(Debug)]
pub enum Update {
    /// Nothing (waiting, ready, a stall, a control, a calibration cycle).
    None,
    /// A bus changed state.
    Bus {
        /// Its interface.
        interface: String,
        /// The new state.
        state: BusState,
    },
    /// A station changed phase.
    Phase {
        /// The new phase.
        to: PhaseName,
        /// The cycle it belongs to.
        cycle: u64,
    },
    /// A station went to its safe state.
    Fault(Box<FaultRecord>),
    /// A measurement (the stored line is the status's last measurement).
    Measurement {
        /// A helical interval (else a Marsh cycle): WITS0 sends it so.
        interval: bool,
        /// In mud-report units (for WITS0 and the status).
        report: Box<MudReport>,
        /// The computation time of the core call that made it.
        compute: Option<Duration>,
    },
}

/// The service sink: the loop's end of the pipeline. See the module docs.
#[derive(Debug)]
pub struct ServiceSink {
    tx: Option<mpsc::Sender<Pending>>,
    writer: Option<std::thread::JoinHandle<WriterEnd>>,
    shared: Arc<Shared>,
    notifier: Notifier,
    epoch_unix_s: f64,
    last_compute: Option<Duration>,
    lateness: Lateness,
    /// The helical stations' configured densities, by name.
    densities: BTreeMap<String, f64>,
    /// Each station's last reading of each instrument (the status's order),
    /// published at the tick.
    readings: Vec<BTreeMap<&'static str, ReadingStatus>>,
    /// Readings arrived since the last tick.
    readings_new: bool,
}

/// What the store writer did, when it ends.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct WriterEnd {
    /// Entries committed.
    pub committed: u64,
    /// Entries that could not be committed (each written to stdout as an
    /// `unstored` line): dropped from a full queue, or still waiting at
    /// shutdown.
    pub unstored: u64,
}

/// The store writer's state (its thread's).
struct Writer<W: Write> {
    store: Store,
    lines: JsonLines<W>,
    shared: Arc<Shared>,
    wits: Option<(tokio::sync::mpsc::Sender<String>, WitsConfig)>,
    pending: VecDeque<Pending>,
    /// A fault that stays until restart (a damaged database moved aside).
    latched: Option<String>,
    last_prune_unix_s: f64,
    end: WriterEnd,
}

fn reading_value(r: &Reading) -> (f64, &'static str, bool) {
    match *r {
        Reading::Pressure {
            pressure_pa,
            sensor_fault,
        } => (pressure_pa, "Pa", sensor_fault),
        Reading::Flow {
            flow_m3_s,
            sensor_fault,
        } => (flow_m3_s, "m3/s", sensor_fault),
        Reading::GasFlow {
            gas_flow_m3_s,
            sensor_fault,
        } => (gas_flow_m3_s, "m3/s", sensor_fault),
        Reading::Level {
            level_m,
            sensor_fault,
        } => (level_m, "m", sensor_fault),
        Reading::Mass {
            mass_kg,
            sensor_fault,
        } => (mass_kg, "kg", sensor_fault),
        Reading::LevelSwitch { wet, sensor_fault } => {
            (f64::from(u8::from(wet)), "wet", sensor_fault)
        }
        Reading::ValvePosition(p) => (
            f64::from(u8::from(p == ValvePosition::Open)),
            "open",
            p == ValvePosition::Fault,
        ),
        Reading::ControlValve { setpoint_pa, .. } => (setpoint_pa, "Pa setpoint", false),
        Reading::ThrottlePosition { opening_pct } => (opening_pct, "% open", false),
        Reading::Compressor { running, fault } => (f64::from(u8::from(running)), "running", fault),
        Reading::Temperature {
            temperature_c,
            sensor_fault,
        } => (temperature_c, "degC", sensor_fault),
        Reading::MotorSpeed {
            speed_rad_s,
            drive_fault,
        } => (speed_rad_s, "rad/s", drive_fault),
        Reading::Torque {
            torque_n_m,
            sensor_fault,
        } => (torque_n_m, "N.m", sensor_fault),
    }
}

impl ServiceSink {
    /// A sink for `set`, whose bus `k` is on `interfaces[k]`, with its
    /// store open, its writer thread started (writing the published lines
    /// to `out`) and its shared state.
    pub fn new<W: Write + Send + 'static>(
        set: &StationSet,
        interfaces: &[String],
        store: Store,
        data_dir: &std::path::Path,
        out: W,
        wits: Option<WitsConfig>,
    ) -> Result<(Self, Arc<Shared>), String> {
        let now = unix_now_s();
        let mut densities = BTreeMap::new();
        let stations = set
            .stations()
            .iter()
            .zip(set.buses())
            .map(|(s, bus)| {
                let (kind, density) = match s {
                    AnyStation::Marsh(_) => ("marsh", None),
                    AnyStation::Helical(h) => ("helical", Some(h.config().density_kg_m3)),
                    // Its density enters the Taylor and Reynolds numbers
                    // only; it is not the mud weight the page shows.
                    AnyStation::Concentric(_) => ("concentric", None),
                };
                if let Some(d) = density {
                    densities.insert(s.name().to_string(), d);
                }
                let (calibration, calibrating) = calibration_status(s);
                StationStatus {
                    name: s.name().to_string(),
                    kind,
                    slot: s.slot().get(),
                    interface: interfaces
                        .get(bus.index())
                        .cloned()
                        .unwrap_or_else(|| format!("bus {}", bus.index())),
                    phase: s.phase(),
                    phase_since_unix_s: now,
                    cycle: 0,
                    active_fault: None,
                    last_measurement: None,
                    last_mud_report: None,
                    last_measurement_unix_s: None,
                    readings: BTreeMap::new(),
                    measurements: 0,
                    faults: BTreeMap::new(),
                    compute_s: (0.0, 0, 0.0),
                    calibration,
                    calibrating,
                    density_kg_m3: density,
                }
            })
            .collect();
        let mut status = Status {
            started_unix_s: now,
            stations,
            bus_state: BusState::Up,
            bus_events: BTreeMap::new(),
            bus: TransportStats::default(),
            buses: interfaces
                .iter()
                .map(|i| BusStatus {
                    interface: i.clone(),
                    state: BusState::Up,
                    stats: TransportStats::default(),
                })
                .collect(),
            store_entries: 0,
            store_pending: 0,
            store_dropped: 0,
            store_fault: None,
            wits_blocks: (0, 0),
            timer_lateness: Lateness::default(),
            fleet: None,
        };
        seed_last_measurements(&store, &mut status);
        let stations_n = status.stations.len();
        let latched = store
            .aside()
            .map(|a| format!("{}: {a}", store.path().display()));
        status.store_fault.clone_from(&latched);
        let shared = Arc::new(Shared {
            status: tokio::sync::watch::channel(status).0,
            events: tokio::sync::broadcast::channel(256).0,
            ready: AtomicBool::new(false),
            last_tick_ms: AtomicU64::new((now * 1e3) as u64),
            data_dir: data_dir.to_path_buf(),
            corruption: std::sync::Mutex::new(None),
        });
        let mut lines = JsonLines::new(out);
        if let Some(f) = &latched {
            let line = serde_json::json!({"event": "store", "state": "fault", "corrupt": true, "message": f});
            let _ = lines.raw_line(&line.to_string());
        }
        let writer = Writer {
            store,
            lines,
            shared: shared.clone(),
            wits: wits.map(|cfg| (wits::spawn_writer(&cfg), cfg)),
            pending: VecDeque::new(),
            latched,
            last_prune_unix_s: 0.0,
            end: WriterEnd::default(),
        };
        let (tx, rx) = mpsc::channel();
        let handle = std::thread::Builder::new()
            .name("store-writer".into())
            .spawn(move || writer.run(&rx))
            .map_err(|e| format!("cannot start the store writer thread: {e}"))?;
        let sink = ServiceSink {
            tx: Some(tx),
            writer: Some(handle),
            shared: shared.clone(),
            notifier: Notifier::from_env(),
            epoch_unix_s: now,
            last_compute: None,
            lateness: Lateness::default(),
            densities,
            readings: vec![BTreeMap::new(); stations_n],
            readings_new: false,
        };
        Ok((sink, shared))
    }

    /// The last cycle of a calibration: store its result as the station's
    /// calibration file (the station uses it already), on a thread of its
    /// own (the write is fsynced; the loop must not wait for it).
    fn calibration_finished(&self, r: &rheo_core::record::CycleRecord) {
        match &r.calibration_result {
            Some(rheo_core::record::CalibrationOutcome::Calibrated(cal)) => {
                let (dir, cal) = (self.shared.data_dir.clone(), (**cal).clone());
                let spawned = std::thread::Builder::new()
                    .name("calibration-file".into())
                    .spawn(move || match crate::calibration_file::store(&dir, &cal) {
                        Ok(path) => tracing::info!(path = %path.display(), d_eff_m = cal.d_eff_m, k_entrance = cal.k_entrance, "calibration stored"),
                        Err(e) => tracing::error!(error = %e, "calibration in use but not stored: the next start runs on the old file"),
                    });
                if let Err(e) = spawned {
                    tracing::error!(error = %e, station = %r.station, "cannot start the calibration writer; calibration not stored");
                }
            }
            Some(rheo_core::record::CalibrationOutcome::Failed(why)) => {
                tracing::error!(station = %r.station, why = %why, "calibration failed; the station keeps its calibration");
            }
            None => {}
        }
    }

    /// `STATUS=` text: each station's phase and cycle.
    fn status_line(&self) -> String {
        status_line(&self.shared.status())
    }

    /// Close the pipeline: the writer commits every waiting report (or, when
    /// the store cannot write, writes each to stdout as an `unstored` line),
    /// publishes, and ends. Blocks until it has.
    pub fn finish(&mut self) -> WriterEnd {
        self.tx = None;
        match self.writer.take().map(std::thread::JoinHandle::join) {
            Some(Ok(end)) => end,
            Some(Err(_)) => {
                tracing::error!("the store writer thread panicked; reports it held are lost");
                WriterEnd::default()
            }
            None => WriterEnd::default(),
        }
    }
}

impl Drop for ServiceSink {
    fn drop(&mut self) {
        if self.writer.is_some() {
            let _ = self.finish();
        }
    }
}

fn status_line(st: &Status) -> String {
    let mut parts: Vec<String> = st
        .stations
        .iter()
        .map(|s| format!("{}: {} (cycle {})", s.name, s.phase, s.cycle))
        .collect();
    if let Some(f) = &st.store_fault {
        parts.push(format!("STORE FAULT: {f}"));
    }
    parts.join("; ")
}

/// `{"event":"unstored","reason":…,"record":<line>}`: a report that could
/// not be stored, so that it is not lost.
fn unstored_line(reason: &str, line: &str) -> String {
    let reason = serde_json::Value::from(reason);
    format!("{{\"event\":\"unstored\",\"reason\":{reason},\"record\":{line}}}")
}

impl<W: Write> Writer<W> {
    /// The thread: take what the loop sends, commit, publish; until the loop
    /// closes the channel, then the last commit (or report) of what waits.
    fn run(mut self, rx: &mpsc::Receiver<Pending>) -> WriterEnd {
        loop {
            // Nothing waiting: sleep until a report comes (waking now and
            // then for retention); reports waiting on a failed store: retry.
            let wait = if self.pending.is_empty() {
                Duration::from_secs(60)
            } else {
                RETRY
            };
            match rx.recv_timeout(wait) {
                Ok(p) => self.push(p),
                Err(mpsc::RecvTimeoutError::Timeout) => {}
                Err(mpsc::RecvTimeoutError::Disconnected) => break,
            }
            // Everything queued meanwhile goes in the same commit.
            // (Taking all of it keeps the wait queue's bound in force.)
            while let Ok(p) = rx.try_recv() {
                self.push(p);
            }
            self.check_if_told();
            self.flush();
            self.maybe_prune();
        }
        self.flush();
        let left = self.pending.len();
        if left > 0 {
            let reason = self
                .shared
                .status()
                .store_fault
                .clone()
                .unwrap_or_else(|| "store cannot write".into());
            tracing::error!(entries = left, error = %reason, "shutdown: reports the store could not commit are written to stdout as unstored lines");
            while let Some(p) = self.pending.pop_front() {
                self.unstored(&reason, &p);
            }
            self.shared.update(|st| st.store_pending = 0);
        }
        self.end
    }

    /// A reader met a corruption error: check the file; damaged, it goes
    /// aside like one found by a write.
    fn check_if_told(&mut self) {
        let told = self
            .shared
            .corruption
            .lock()
            .unwrap_or_else(|p| p.into_inner())
            .take();
        let Some(told) = told else {
            return;
        };
        match self.store.check() {
            Ok(()) => {
                tracing::warn!(error = %told, "store: a reader saw a corruption error, but the file checks sound");
            }
            Err(e) if e.is_corrupt() => {
                self.quarantine(&e);
            }
            Err(e) => {
                tracing::warn!(error = %e, reader = %told, "store: the check after a reader's corruption error failed")
            }
        }
    }

    /// Move the damaged file aside; on into a fresh one, in store fault.
    /// Whether the fresh one is open.
    fn quarantine(&mut self, e: &StoreError) -> bool {
        match self.store.quarantine(e) {
            Ok(a) => {
                let msg = format!("{}: {a}", self.store.path().display());
                let line = serde_json::json!({"event": "store", "state": "fault", "corrupt": true, "message": msg});
                let _ = self.lines.raw_line(&line.to_string());
                self.latched = Some(msg.clone());
                self.shared.update(|st| st.store_fault = Some(msg));
                true
            }
            Err(e) => {
                self.failed(&e);
                false
            }
        }
    }

    fn unstored(&mut self, reason: &str, p: &Pending) {
        self.end.unstored += 1;
        if let Err(e) = self.lines.raw_line(&unstored_line(reason, &p.line)) {
            tracing::error!(error = %e, line = %p.line, "stdout: an unstored report");
        }
    }

    fn push(&mut self, p: Pending) {
        if self.pending.len() >= MAX_PENDING {
            if let Some(old) = self.pending.pop_front() {
                self.unstored("store wait queue full", &old);
                self.shared.update(|st| st.store_dropped += 1);
            }
        }
        self.pending.push_back(p);
    }

    /// Commit what waits, in batches, publishing each batch; stop at the
    /// first failure (the rest wait for the next try).
    fn flush(&mut self) {
        while !self.pending.is_empty() {
            let n = self.pending.len().min(MAX_BATCH);
            let result = {
                let batch: Vec<NewEntry<'_>> = self
                    .pending
                    .iter()
                    .take(n)
                    .map(|p| NewEntry {
                        unix_s: p.unix_s,
                        station: &p.station,
                        kind: p.kind,
                        body: &p.line,
                    })
                    .collect();
                self.store.append_batch(&batch)
            };
            match result {
                Ok(ids) => {
                    for id in ids {
                        let Some(p) = self.pending.pop_front() else {
                            break;
                        };
                        self.publish(id, p);
                    }
                }
                Err(e) if e.is_corrupt() => {
                    // Never write the damaged file again: aside, and on
                    // into a fresh one (the batch was rolled back).
                    if !self.quarantine(&e) {
                        break;
                    }
                }
                Err(e) => {
                    self.failed(&e);
                    break;
                }
            }
        }
        let waiting = self.pending.len();
        let latched = self.latched.clone();
        let mut recovered = false;
        self.shared.update(|st| {
            st.store_pending = waiting;
            if waiting == 0 && st.store_fault.is_some() && st.store_fault != latched {
                st.store_fault = latched;
                recovered = true;
            }
        });
        if recovered {
            tracing::warn!("store writes again; every waiting report committed");
        }
    }

    fn failed(&mut self, e: &StoreError) {
        let msg = e.to_string();
        let fresh = self.shared.status().store_fault.as_deref() != Some(msg.as_str());
        if fresh {
            tracing::error!(error = %msg, full = e.is_full(), "store cannot write: reports wait in memory");
            self.shared.update(|st| st.store_fault = Some(msg.clone()));
            // A line of its own on stdout; it cannot be stored.
            let line = serde_json::json!({"event": "store", "state": "fault", "full": e.is_full(), "message": msg});
            let _ = self.lines.raw_line(&line.to_string());
        }
    }

    fn maybe_prune(&mut self) {
        let now = unix_now_s();
        if now - self.last_prune_unix_s > PRUNE_EVERY_S {
            self.last_prune_unix_s = now;
            match self.store.prune(now) {
                Ok(0) => {}
                Ok(n) => tracing::info!(entries = n, "store: entries past retention deleted"),
                Err(e) => tracing::warn!(error = %e, "store: retention"),
            }
        }
    }

    /// Committed as `id`: now tell everyone else.
    fn publish(&mut self, id: i64, p: Pending) {
        self.end.committed += 1;
        // The stored line with its id first: `{"id":N,` + the rest.
        let line = format!("{{\"id\":{id},{}", &p.line[1..]);
        if let Err(e) = self.lines.raw_line(&line) {
            tracing::warn!(error = %e, "stdout");
        }
        let mut wits_sent = None;
        if let (
            Update::Measurement {
                interval, report, ..
            },
            Some((tx, cfg)),
        ) = (&p.update, &self.wits)
        {
            if let Some(block) = wits::station_block(&p.station, *interval, report, cfg) {
                wits_sent = Some(tx.try_send(block).is_ok());
            }
        }
        // The status keeps the stored text of a measurement, not a parse.
        let stored = match &p.update {
            Update::Measurement { .. } => match RawValue::from_string(p.line.clone()) {
                Ok(raw) => Some(raw),
                Err(e) => {
                    tracing::error!(error = %e, "a measurement's line is not JSON; not on /status");
                    None
                }
            },
            _ => None,
        };
        let Pending {
            unix_s,
            station,
            kind,
            update,
            ..
        } = p;
        self.shared.update(|st| {
            st.store_entries += 1;
            update_status(st, &station, unix_s, update, stored);
            match wits_sent {
                Some(true) => st.wits_blocks.0 += 1,
                Some(false) => st.wits_blocks.1 += 1,
                None => {}
            }
        });
        let _ = self.shared.events.send(Arc::new(Entry {
            id,
            unix_s,
            station,
            kind: kind.to_string(),
            body: line,
        }));
    }
}

/// Each station's last stored measurement (from before a restart), so the
/// status page shows the last values at once. A store that cannot be read
/// leaves them empty (logged); the loop does not depend on it.
fn seed_last_measurements(store: &Store, st: &mut Status) {
    for s in &mut st.stations {
        let q = super::store::Query {
            kinds: super::store::MEASUREMENT_KINDS,
            station: Some(&s.name),
            since_unix_s: None,
            after_id: None,
            limit: 1,
        };
        match store.query(&q) {
            Ok(mut v) => {
                if let Some(e) = v.pop() {
                    // Read from the store once, at start: the mud report
                    // from its fields, the line itself kept as it is.
                    let value: serde_json::Value =
                        serde_json::from_str(&e.body).unwrap_or_default();
                    s.last_mud_report = MudReport::from_stored(&e.kind, &value, s.density_kg_m3);
                    s.last_measurement = RawValue::from_string(e.body).ok();
                    s.last_measurement_unix_s = Some(e.unix_s);
                }
            }
            Err(e) => tracing::warn!(station = %s.name, error = %e, "last measurement not read"),
        }
    }
}

/// A committed report's change to the status (`stored`: a measurement's
/// stored line).
fn update_status(
    st: &mut Status,
    station: &str,
    unix_s: f64,
    update: Update,
    stored: Option<Box<RawValue>>,
) {
    if let Update::Bus { interface, state } = update {
        *st.bus_events.entry(state.tag()).or_default() += 1;
        match st.buses.iter_mut().find(|b| b.interface == interface) {
            Some(b) => b.state = state,
            None => st.buses.push(BusStatus {
                interface,
                state,
                stats: TransportStats::default(),
            }),
        }
        st.bus_state = st
            .buses
            .iter()
            .map(|b| b.state)
            .find(|s| s.is_lost())
            .unwrap_or(state);
        return;
    }
    let Some(s) = st.stations.iter_mut().find(|s| s.name == station) else {
        return;
    };
    match update {
        Update::None | Update::Bus { .. } => {}
        Update::Phase { to, cycle } => {
            if s.phase == PhaseName::Faulted {
                s.active_fault = None;
            }
            s.phase = to;
            s.phase_since_unix_s = unix_s;
            s.cycle = cycle;
        }
        Update::Fault(f) => {
            *s.faults.entry(f.interlock.kind()).or_default() += 1;
            s.active_fault = Some(*f);
        }
        Update::Measurement {
            report, compute, ..
        } => {
            s.last_measurement = stored;
            s.last_mud_report = Some(*report);
            s.last_measurement_unix_s = Some(unix_s);
            s.measurements += 1;
            if let Some(d) = compute {
                let d = d.as_secs_f64();
                s.compute_s = (s.compute_s.0 + d, s.compute_s.1 + 1, d);
            }
        }
    }
}

/// The station, kind and station-clock time of a report.
fn describe<'a>(ev: &LoopEvent<'a>) -> (&'a str, &'static str, Option<f64>) {
    match *ev {
        LoopEvent::Waiting => ("", "waiting", None),
        LoopEvent::Ready { .. } => ("", "ready", None),
        LoopEvent::Bus { t_s, .. } => ("", "bus", Some(t_s)),
        LoopEvent::LoopStalled { t_s, .. } => ("", "loop_stalled", Some(t_s)),
        // A calibration cycle is stored as one, not as a measurement.
        LoopEvent::Cycle(r) if r.calibration_cycle => {
            (&r.station, "calibration", Some(r.finished_s))
        }
        LoopEvent::Cycle(r) => (&r.station, "cycle", Some(r.finished_s)),
        LoopEvent::Interval(r) => (&r.station, "interval", Some(r.finished_s)),
        LoopEvent::Concentric(r) => (&r.station, "concentric", Some(r.finished_s)),
        LoopEvent::Fault(f) => (&f.station, "fault", Some(f.at_s)),
        LoopEvent::Phase { t_s, change } => (&change.station, "phase", Some(t_s)),
        LoopEvent::Control { t_s, station, .. } => (station, "control", Some(t_s)),
    }
}

impl Sink for ServiceSink {
    fn emit(&mut self, ev: LoopEvent<'_>) -> Result<(), RunError> {
        if let LoopEvent::Ready { epoch_unix_s, .. } = ev {
            self.epoch_unix_s = epoch_unix_s;
        }
        let (station, kind, t_s) = describe(&ev);
        let unix_s = t_s.map_or_else(unix_now_s, |t| self.epoch_unix_s + t);
        if let LoopEvent::Cycle(r) = ev {
            self.calibration_finished(r);
        }
        let update = match ev {
            LoopEvent::Bus {
                interface, state, ..
            } => Update::Bus {
                interface: interface.to_string(),
                state,
            },
            LoopEvent::Phase { change, .. } => Update::Phase {
                to: change.to,
                cycle: change.cycle,
            },
            LoopEvent::Fault(f) => Update::Fault(Box::new(f.clone())),
            LoopEvent::Cycle(r) if r.calibration_cycle => Update::None,
            LoopEvent::Cycle(r) => Update::Measurement {
                interval: false,
                report: Box::new(MudReport::from_cycle(r)),
                compute: self.last_compute.take(),
            },
            LoopEvent::Interval(r) => Update::Measurement {
                interval: true,
                report: Box::new(MudReport::from_interval(
                    r,
                    self.densities.get(&r.station).copied(),
                )),
                compute: self.last_compute.take(),
            },
            LoopEvent::Concentric(r) => Update::Measurement {
                interval: true,
                report: Box::new(MudReport::from_concentric(r)),
                compute: self.last_compute.take(),
            },
            LoopEvent::Waiting
            | LoopEvent::Ready { .. }
            | LoopEvent::LoopStalled { .. }
            | LoopEvent::Control { .. } => Update::None,
        };
        // The report's one serialisation: the line the store keeps.
        let line = crate::run::render_line(ev, None).map_err(std::io::Error::from)?;
        let p = Pending {
            unix_s,
            station: station.to_string(),
            kind,
            line,
            update,
        };
        // Never blocks: the writer commits on its own thread.
        let sent = self.tx.as_ref().is_some_and(|tx| tx.send(p).is_ok());
        if !sent {
            return Err(RunError::Io(std::io::Error::other(
                "the store writer has stopped; no report can be stored",
            )));
        }
        if matches!(ev, LoopEvent::Ready { .. }) {
            // The bus is open (the loop runs) and so is the store.
            self.shared.ready.store(true, Ordering::SeqCst);
            let status = self.status_line();
            self.notifier.ready(&status);
        }
        Ok(())
    }

    fn frame(&mut self, now: Duration, i: usize, msg: &Message) {
        let Message::Measurement { node, reading, .. } = msg else {
            return;
        };
        let Some(readings) = self.readings.get_mut(i) else {
            return;
        };
        let (value, unit, sensor_fault) = reading_value(reading);
        // Kept here, published at the tick: no lock per frame.
        readings.insert(
            node.component.tag(),
            ReadingStatus {
                value,
                unit,
                sensor_fault,
                unix_s: self.epoch_unix_s + now.as_secs_f64(),
            },
        );
        self.readings_new = true;
    }

    fn computed(&mut self, took: Duration) {
        self.last_compute = Some(took);
    }

    fn timer_ran(&mut self, late: Duration) {
        self.lateness.add(late);
    }

    fn stopping(&mut self) {
        self.notifier.stopping();
    }

    fn tick(
        &mut self,
        set: &StationSet,
        _now: Duration,
        buses: &[crate::run::BusReport<'_>],
    ) -> Result<(), RunError> {
        let now = unix_now_s();
        self.shared
            .last_tick_ms
            .store((now * 1e3) as u64, Ordering::Relaxed);
        let lateness = self.lateness;
        let readings = std::mem::take(&mut self.readings_new).then_some(&self.readings);
        // One write of the snapshot a second: the readings since the last
        // tick, the counters, each core's phase and calibration.
        self.shared.update(|st| {
            st.bus = crate::run::total(buses);
            for r in buses {
                match st.buses.iter_mut().find(|b| b.interface == r.interface) {
                    Some(b) => b.stats = r.stats,
                    None => st.buses.push(BusStatus {
                        interface: r.interface.to_string(),
                        state: BusState::Up,
                        stats: r.stats,
                    }),
                }
            }
            st.timer_lateness = lateness;
            for (i, (s, core)) in st.stations.iter_mut().zip(set.stations()).enumerate() {
                (s.calibration, s.calibrating) = calibration_status(core);
                let phase = core.phase();
                if s.phase != phase {
                    s.phase = phase;
                    s.phase_since_unix_s = now;
                }
                if let Some(r) = readings.and_then(|r| r.get(i)) {
                    s.readings.clone_from(r);
                }
            }
        });
        let status = self.status_line();
        self.notifier.tick(std::time::Instant::now(), &status);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::StoreConfig;
    use rheo_core::record::{PhaseChange, PhaseName};

    fn marsh_only() -> StationSet {
        crate::config::RunConfig::parse(
            "interface = \"vcan0\"\n[[marsh]]\nname = \"marsh-1\"\nslot = 0\n",
        )
        .unwrap()
        .stations(Duration::ZERO)
        .unwrap()
    }

    fn phase(to: PhaseName, at_s: f64) -> PhaseChange {
        PhaseChange {
            station: "marsh-1".into(),
            at_s,
            from: PhaseName::Idle,
            to,
            cycle: 1,
            rearmed: None,
        }
    }

    /// A `Write` whose bytes the test reads while the writer thread writes.
    #[derive(Clone, Default)]
    struct Out(Arc<std::sync::Mutex<Vec<u8>>>);

    impl Write for Out {
        fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
            self.0.lock().unwrap().extend_from_slice(b);
            Ok(b.len())
        }
        fn flush(&mut self) -> std::io::Result<()> {
            Ok(())
        }
    }

    impl Out {
        fn lines(&self) -> Vec<serde_json::Value> {
            String::from_utf8(self.0.lock().unwrap().clone())
                .unwrap()
                .lines()
                .map(|l| serde_json::from_str(l).unwrap())
                .collect()
        }
    }

    fn eventually(what: &str, f: impl Fn() -> bool) {
        let t0 = std::time::Instant::now();
        while !f() {
            assert!(t0.elapsed() < Duration::from_secs(30), "never: {what}");
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    fn tmp(name: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("rheod-sink-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn emit_phases(sink: &mut ServiceSink, n: usize) {
        let tos = [PhaseName::Rest, PhaseName::Fill, PhaseName::Weigh];
        for i in 0..n {
            let c = phase(tos[i % 3], i as f64);
            sink.emit(LoopEvent::Phase {
                t_s: i as f64,
                change: &c,
            })
            .expect("the loop never waits for, nor fails on, the store");
        }
    }

    fn all(dir: &std::path::Path) -> Vec<Entry> {
        let r = super::super::store::open_reader(dir).unwrap();
        super::super::store::query(
            &r,
            &super::super::store::Query {
                limit: 100_000,
                ..Default::default()
            },
        )
        .unwrap()
    }

    /// A fault, a bus change and a phase land in the status typed; /status
    /// prints the fault as the stdout line (less its id) and the names
    /// serde gives them, with nothing parsed back on the way.
    #[test]
    fn reports_land_typed_in_the_status_and_print_as_their_lines() {
        use rheo_core::record::{FaultRecord, Interlock};
        let dir = tmp("typed");
        let set = marsh_only();
        let store = Store::open(&dir, &StoreConfig::default()).unwrap();
        let out = Out::default();
        let (mut sink, shared) =
            ServiceSink::new(&set, &["vcan0".to_string()], store, &dir, out.clone(), None).unwrap();
        let f = FaultRecord {
            station: "marsh-1".into(),
            at_s: 2.0,
            phase: PhaseName::Fill,
            interlock: Interlock::OverfillLevel { level_m: 0.5 },
            message: "overfill".into(),
        };
        let c = phase(PhaseName::Fill, 1.0);
        sink.emit(LoopEvent::Phase {
            t_s: 1.0,
            change: &c,
        })
        .unwrap();
        sink.emit(LoopEvent::Fault(&f)).unwrap();
        sink.emit(LoopEvent::Bus {
            t_s: 3.0,
            interface: "vcan0",
            state: BusState::BusOff,
        })
        .unwrap();
        eventually("all committed", || shared.status().store_entries == 3);
        let view = {
            let st = shared.status();
            assert_eq!(st.bus_state, BusState::BusOff);
            assert_eq!(st.bus_events.get("bus_off"), Some(&1));
            let s = &st.stations[0];
            assert_eq!((s.phase, s.cycle), (PhaseName::Fill, 1));
            assert_eq!(s.faults.get(&InterlockKind::OverfillLevel), Some(&1));
            assert_eq!(s.active_fault.as_ref(), Some(&f));
            serde_json::to_string(&super::super::http::status_json(&st, true, 10.0)).unwrap()
        };
        let v: serde_json::Value = serde_json::from_str(&view).unwrap();
        let mut fault_line = out.lines()[1].clone();
        assert_eq!(fault_line["event"], "fault", "{fault_line}");
        fault_line.as_object_mut().unwrap().remove("id");
        let station = &v["stations"][0];
        assert_eq!(station["active_faults"][0], fault_line, "{view}");
        assert_eq!(station["faults"]["overfill_level"], 1, "{view}");
        assert_eq!(station["phase"], "fill");
        assert_eq!(v["bus_state"], "bus_off");
        assert_eq!(v["buses"][0]["interface"], "vcan0", "{view}");
        assert_eq!(v["buses"][0]["state"], "bus_off", "{view}");
        assert_eq!(station["interface"], "vcan0", "{view}");

        // Live readings wait for the tick: none per frame.
        let node = protocol::Node::new(
            protocol::StationSlot::new(0).unwrap(),
            protocol::Component::Gauge11,
        );
        let msg = Message::Measurement {
            node,
            seq: 0,
            reading: Reading::Pressure {
                pressure_pa: 2.5e5,
                sensor_fault: false,
            },
        };
        sink.frame(Duration::from_secs(4), 0, &msg);
        assert!(shared.status().stations[0].readings.is_empty());
        sink.tick(
            &set,
            Duration::from_secs(5),
            &[crate::run::BusReport {
                interface: "vcan0",
                stats: TransportStats::default(),
            }],
        )
        .unwrap();
        let r = shared.status().stations[0].readings.get("PG11").cloned();
        assert_eq!(r.map(|r| (r.value, r.unit)), Some((2.5e5, "Pa")));
        sink.finish();
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_full_disk_holds_the_reports_in_order_until_it_writes_again() {
        let dir = tmp("full");
        let set = marsh_only();
        let full = StoreConfig {
            min_free_bytes: u64::MAX,
            ..StoreConfig::default()
        };
        let store = Store::open(&dir, &full).unwrap();
        let floor = store.free_space_floor();
        let out = Out::default();
        let (mut sink, shared) =
            ServiceSink::new(&set, &["vcan0".to_string()], store, &dir, out.clone(), None).unwrap();
        emit_phases(&mut sink, 3);
        eventually("the store fault with 3 waiting", || {
            let st = shared.status();
            st.store_fault
                .as_deref()
                .is_some_and(|f| f.contains("full"))
                && st.store_pending == 3
        });
        assert_eq!(shared.status().store_entries, 0);
        let lines = out.lines();
        assert_eq!(
            lines.len(),
            1,
            "only the store fault is reported: {lines:?}"
        );
        assert!(
            lines[0]["event"] == "store" && lines[0]["full"] == true,
            "{lines:?}"
        );

        // Space again: the writer's next try commits them, in order, and
        // publishes them.
        floor.store(0, Ordering::Relaxed);
        eventually("all committed", || shared.status().store_entries == 3);
        let reported = &out.lines()[1..];
        let tos: Vec<&str> = reported.iter().map(|v| v["to"].as_str().unwrap()).collect();
        assert_eq!(tos, ["rest", "fill", "weigh"]);
        let ids: Vec<i64> = reported.iter().map(|v| v["id"].as_i64().unwrap()).collect();
        assert_eq!(ids, [1, 2, 3]);
        {
            let st = shared.status();
            assert_eq!((st.store_pending, st.store_entries), (0, 3));
            assert!(st.store_fault.is_none());
        }
        let end = sink.finish();
        assert_eq!((end.committed, end.unstored), (3, 0));
        assert_eq!(all(&dir).len(), 3);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn shutdown_on_a_full_disk_writes_out_every_waiting_report() {
        let dir = tmp("full-stop");
        let set = marsh_only();
        let full = StoreConfig {
            min_free_bytes: u64::MAX,
            ..StoreConfig::default()
        };
        let store = Store::open(&dir, &full).unwrap();
        let out = Out::default();
        let (mut sink, _shared) =
            ServiceSink::new(&set, &["vcan0".to_string()], store, &dir, out.clone(), None).unwrap();
        emit_phases(&mut sink, 5);
        let end = sink.finish();
        assert_eq!((end.committed, end.unstored), (0, 5));
        let unstored: Vec<serde_json::Value> = out
            .lines()
            .into_iter()
            .filter(|v| v["event"] == "unstored")
            .collect();
        assert_eq!(unstored.len(), 5, "{:?}", out.lines());
        let ats: Vec<f64> = unstored
            .iter()
            .map(|v| v["record"]["at_s"].as_f64().unwrap())
            .collect();
        assert_eq!(ats, [0.0, 1.0, 2.0, 3.0, 4.0], "every report, in order");
        assert!(unstored
            .iter()
            .all(|v| v["reason"].as_str().unwrap().contains("store full")));
        assert!(all(&dir).is_empty());
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_slow_store_never_holds_up_the_loop_and_publishes_only_what_is_committed() {
        let dir = tmp("slow");
        let set = marsh_only();
        let mut store = Store::open(&dir, &StoreConfig::default()).unwrap();
        store.set_commit_delay(Duration::from_secs(2));
        let out = Out::default();
        let (mut sink, shared) =
            ServiceSink::new(&set, &["vcan0".to_string()], store, &dir, out.clone(), None).unwrap();
        // A subscriber checks each published entry against the store.
        let mut events = shared.events.subscribe();
        let check_dir = dir.clone();
        let checker = std::thread::spawn(move || {
            let mut seen = Vec::new();
            while let Ok(e) = events.blocking_recv() {
                let stored = all(&check_dir);
                assert!(
                    stored.iter().any(|s| s.id == e.id),
                    "entry {} published before it was committed",
                    e.id
                );
                seen.push(e.id);
            }
            seen
        });
        let t0 = std::time::Instant::now();
        emit_phases(&mut sink, 60);
        let took = t0.elapsed();
        // 60 reports against a 2 s commit: the loop's side took no commit's time.
        assert!(took < Duration::from_millis(1000), "emits took {took:?}");
        let end = sink.finish();
        drop(sink);
        drop(shared);
        let seen = checker.join().unwrap();
        assert_eq!(end.committed, 60);
        assert_eq!(seen.len(), 60);
        assert!(seen.windows(2).all(|w| w[0] < w[1]), "{seen:?}");
        let stored = all(&dir);
        assert_eq!(stored.len(), 60);
        let lines = out.lines();
        assert_eq!(lines.len(), 60);
        for (l, e) in lines.iter().zip(&stored) {
            assert_eq!(l["id"].as_i64(), Some(e.id));
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_damaged_store_at_start_is_a_store_fault_and_measuring_goes_on() {
        let dir = tmp("corrupt");
        let damaged = super::super::store::tests::damaged_store(&dir, 2000);
        let set = marsh_only();
        let store = Store::open(&dir, &StoreConfig::default()).unwrap();
        let aside = store.aside().cloned().unwrap();
        let out = Out::default();
        let (mut sink, shared) =
            ServiceSink::new(&set, &["vcan0".to_string()], store, &dir, out.clone(), None).unwrap();
        emit_phases(&mut sink, 3);
        eventually("committed to the fresh file", || {
            shared.status().store_entries == 3
        });
        let fault = shared.status().store_fault.clone();
        assert!(
            fault.as_deref().is_some_and(|f| f.contains("kept as")),
            "stays in fault after commits: {fault:?}"
        );
        assert_eq!(out.lines()[0]["corrupt"], true, "{:?}", out.lines());
        sink.finish();
        assert_eq!(all(&dir).len(), 3);
        assert_eq!(std::fs::read(&aside.path).unwrap(), damaged);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_corruption_error_on_a_write_moves_the_file_aside_and_loses_nothing() {
        let dir = tmp("corrupt-write");
        let (store, damaged) = super::super::store::tests::damaged_after_the_check(&dir);
        let set = marsh_only();
        let out = Out::default();
        let (mut sink, shared) =
            ServiceSink::new(&set, &["vcan0".to_string()], store, &dir, out.clone(), None).unwrap();
        emit_phases(&mut sink, 3);
        eventually("committed to a fresh file", || {
            shared.status().store_entries == 3
        });
        let fault = shared.status().store_fault.clone();
        assert!(
            fault.as_deref().is_some_and(|f| f.contains("kept as")),
            "{fault:?}"
        );
        let end = sink.finish();
        assert_eq!((end.committed, end.unstored), (3, 0));
        let lines = out.lines();
        assert_eq!(lines[0]["corrupt"], true, "{lines:?}");
        let ids: Vec<i64> = lines[1..]
            .iter()
            .map(|v| v["id"].as_i64().unwrap())
            .collect();
        assert_eq!(ids, [1, 2, 3], "the batch went to the fresh file, in order");
        assert_eq!(all(&dir).len(), 3);
        let aside = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .find(|p| {
                let n = p.file_name().unwrap().to_string_lossy().into_owned();
                n.contains(".corrupt-") && !n.ends_with("-wal") && !n.ends_with("-shm")
            })
            .expect("the damaged file kept");
        assert_eq!(std::fs::read(&aside).unwrap(), damaged, "kept untouched");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_readers_corruption_error_has_the_writer_check_and_move_the_file_aside() {
        let dir = tmp("corrupt-read");
        // Damage in old pages that appends never touch: only a reader meets it.
        let damaged = super::super::store::tests::damaged_store(&dir, 2000);
        let store = Store::open_unchecked(&dir);
        let set = marsh_only();
        let out = Out::default();
        let (mut sink, shared) =
            ServiceSink::new(&set, &["vcan0".to_string()], store, &dir, out.clone(), None).unwrap();
        emit_phases(&mut sink, 1);
        eventually("the first committed into the damaged file", || {
            shared.status().store_entries == 1
        });
        assert!(shared.status().store_fault.is_none());
        let reader = super::super::store::open_reader(&dir).unwrap();
        let e = super::super::store::query(
            &reader,
            &super::super::store::Query {
                limit: 100_000,
                ..Default::default()
            },
        )
        .expect_err("the reader meets the damage");
        assert!(e.is_corrupt(), "{e}");
        drop(reader);
        shared.corruption_seen(&e);
        emit_phases(&mut sink, 2);
        eventually("a store fault naming the file kept", || {
            shared
                .status()
                .store_fault
                .as_deref()
                .is_some_and(|f| f.contains("kept as"))
        });
        eventually("the rest committed to a fresh file", || {
            shared.status().store_entries == 3
        });
        sink.finish();
        assert_eq!(all(&dir).len(), 2, "the fresh file has what came after");
        let kept = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().path())
            .find(|p| {
                let n = p.file_name().unwrap().to_string_lossy().into_owned();
                n.contains(".corrupt-") && !n.ends_with("-wal") && !n.ends_with("-shm")
            })
            .expect("the damaged file kept");
        // Kept as it was, plus the one entry committed before the damage
        // was known (in its WAL, kept beside it, or checkpointed before).
        let kept_len = std::fs::metadata(&kept).unwrap().len() as usize;
        assert!(kept_len >= damaged.len(), "{kept_len} < {}", damaged.len());
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// With two buses, one lost keeps the overall state lost while the
    /// other changes; each bus keeps its own.
    #[test]
    fn one_lost_bus_of_two_is_the_overall_state_until_it_returns() {
        let mut st = Status::default();
        let bus = |st: &mut Status, interface: &str, state| {
            let update = Update::Bus {
                interface: interface.into(),
                state,
            };
            update_status(st, "", 0.0, update, None);
        };
        bus(&mut st, "can0", BusState::Up);
        bus(&mut st, "can1", BusState::Down);
        bus(&mut st, "can0", BusState::ErrorWarning);
        assert_eq!(st.bus_state, BusState::Down);
        let states: Vec<(&str, BusState)> = st
            .buses
            .iter()
            .map(|b| (b.interface.as_str(), b.state))
            .collect();
        assert_eq!(
            states,
            [("can0", BusState::ErrorWarning), ("can1", BusState::Down)]
        );
        bus(&mut st, "can1", BusState::Up);
        assert_eq!(st.bus_state, BusState::Up);
    }
}
