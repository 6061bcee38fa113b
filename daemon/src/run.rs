//! `rheod run`: the tokio shell around the station cores (after mini-redis).
//!
//! One task owns a [`StationSet`] and one [`Transport`] and `select!`s over
//! the bus, the cores' next deadline and shutdown. Time is the monotonic clock
//! since start, handed to the cores as a [`Duration`]; the cores do no I/O.
//! Every measurement, fault, phase change and bus state goes out as one JSON
//! line. On shutdown every station is aborted to its safe state and the safe
//! commands are sent before the loop returns.
//!
//! This module owns the run configuration (the TOML file) and the loop; it
//! must not hold station logic — that lives in the cores.

use crate::config::{ConfigError, StationConfig};
use crate::helical::{HelicalConfig, HelicalError, HelicalStation};
use crate::multi::{AnyStation, StationSet};
use crate::station::{OperatorCommand, Output, Station};
use serde::{Deserialize, Serialize};
use std::future::Future;
use std::io::Write;
use std::path::Path;
use std::time::Duration;
use tokio::time::Instant;
use transport::{BusEvent, Filter, Transport, TransportError, TransportStats};

/// The `rheod run` configuration file.
///
/// ```toml
/// interface = "vcan0"
///
/// [[marsh]]          # one table per Marsh-funnel station (StationConfig)
/// name = "marsh-1"
/// slot = 0           # node ids 32·slot + the Fig. 2.1 numbers
///
/// [[helical]]        # one table per helical-channel station (HelicalConfig)
/// name = "helical-1"
/// slot = 1
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunConfig {
    /// CAN interface (`can0`, `vcan0`).
    pub interface: String,
    /// Start cycling as soon as the daemon is up (default true).
    #[serde(default = "yes")]
    pub start: bool,
    /// Marsh-funnel stations.
    #[serde(default)]
    pub marsh: Vec<StationConfig>,
    /// Helical-channel stations.
    #[serde(default)]
    pub helical: Vec<HelicalConfig>,
}

fn yes() -> bool {
    true
}

/// Why `rheod run` could not start or had to stop.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    /// The config file could not be read.
    #[error("reading {path}: {source}")]
    Read {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// The config file is not valid TOML or has unknown or mistyped keys.
    #[error("{path}: {message}")]
    Parse {
        /// The file.
        path: String,
        /// The parser's account, with line and column.
        message: String,
    },
    /// A Marsh station's config cannot work.
    #[error("marsh station {index}: {source}")]
    Marsh {
        /// Position in the file (from 0).
        index: usize,
        /// Why.
        source: ConfigError,
    },
    /// A helical station's config cannot work.
    #[error("helical station {index}: {source}")]
    Helical {
        /// Position in the file (from 0).
        index: usize,
        /// Why.
        source: HelicalError,
    },
    /// No station, or two on one slot.
    #[error("stations: {0}")]
    Stations(String),
    /// The bus could not be opened or failed for good.
    #[error(transparent)]
    Transport(#[from] TransportError),
    /// Writing stdout failed.
    #[error("writing output: {0}")]
    Io(#[from] std::io::Error),
}

impl RunConfig {
    /// Read and check `path`.
    pub fn load(path: &Path) -> Result<Self, RunError> {
        let p = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|source| RunError::Read {
            path: p.clone(),
            source,
        })?;
        Self::parse(&text).map_err(|e| match e {
            RunError::Parse { message, .. } => RunError::Parse { path: p, message },
            other => other,
        })
    }

    /// Parse and check a config's text.
    pub fn parse(text: &str) -> Result<Self, RunError> {
        let cfg: RunConfig = toml::from_str(text).map_err(|e| RunError::Parse {
            path: String::new(),
            message: e.to_string(),
        })?;
        if cfg.marsh.is_empty() && cfg.helical.is_empty() {
            return Err(RunError::Stations(
                "no station: add a [[marsh]] or [[helical]] table".into(),
            ));
        }
        for (index, m) in cfg.marsh.iter().enumerate() {
            m.validate()
                .map_err(|source| RunError::Marsh { index, source })?;
        }
        for (index, h) in cfg.helical.iter().enumerate() {
            h.validate()
                .map_err(|source| RunError::Helical { index, source })?;
        }
        Ok(cfg)
    }

    /// Build the stations at `now` (the helical ones build their duct tables
    /// here, before the bus opens).
    pub fn stations(&self, now: Duration) -> Result<StationSet, RunError> {
        let mut all = Vec::new();
        for (index, m) in self.marsh.iter().enumerate() {
            let s =
                Station::new(m.clone(), now).map_err(|source| RunError::Marsh { index, source })?;
            all.push(AnyStation::Marsh(Box::new(s)));
        }
        for (index, h) in self.helical.iter().enumerate() {
            let s = HelicalStation::new(h.clone(), now)
                .map_err(|source| RunError::Helical { index, source })?;
            all.push(AnyStation::Helical(Box::new(s)));
        }
        StationSet::from_stations(all).map_err(|e| RunError::Stations(e.reason))
    }
}

/// The kernel filters for a set of stations: their slots' nodes only.
pub fn receive_filters(set: &StationSet) -> Vec<Filter> {
    set.stations()
        .iter()
        .map(|s| Filter::slot(s.slot()))
        .collect()
}

/// What a run did, when it ends.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RunSummary {
    /// Cycle and interval records written.
    pub records: u64,
    /// Fault records written.
    pub faults: u64,
    /// Frames the stations wanted sent while the bus was down (since the last
    /// return of the bus; logged when it returns).
    pub unsent_while_down: u64,
    /// The transport's counters.
    pub bus: TransportStats,
}

/// One line of `rheod run`'s output that is not a record.
#[derive(Debug, Serialize)]
struct EventLine<'a, T: Serialize> {
    event: &'static str,
    t_s: f64,
    #[serde(flatten)]
    body: &'a T,
}

fn write_json(out: &mut impl Write, value: &impl Serialize) -> Result<(), RunError> {
    serde_json::to_writer(&mut *out, value).map_err(std::io::Error::from)?;
    writeln!(out)?;
    out.flush()?;
    Ok(())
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

/// A measurement line: `"record": kind` and the record's fields.
fn write_record(
    out: &mut impl Write,
    kind: &'static str,
    body: &impl Serialize,
) -> Result<(), RunError> {
    let line = crate::demo::DemoLine {
        record: kind,
        body,
        truth: None::<()>,
    };
    write_json(out, &line)
}

/// Drive `set` over `bus` until `shutdown` completes; JSON lines to `out`.
pub async fn run_stations<T: Transport>(
    mut set: StationSet,
    mut bus: T,
    opts: RunOptions,
    shutdown: impl Future<Output = ()>,
    out: &mut impl Write,
) -> Result<RunSummary, RunError> {
    tokio::pin!(shutdown);
    let mut first = None;
    if opts.clock_from_first_frame {
        write_json(
            out,
            &EventLine {
                event: "waiting",
                t_s: 0.0,
                body: &serde_json::json!({"for": "first frame"}),
            },
        )?;
        tokio::select! {
            () = &mut shutdown => return Ok(RunSummary { bus: bus.stats(), ..RunSummary::default() }),
            ev = async {
                loop {
                    if let Ok(BusEvent::Frame(f, at)) = bus.recv().await {
                        break (f, at);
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
    let mut clock = StationClock::new(first.and_then(|(_, at)| at), lead);
    let epoch = clock.epoch;
    let start = opts.start;
    let mut summary = RunSummary::default();
    #[derive(Serialize)]
    struct Ready {
        stations: Vec<String>,
        /// The stations' clock zero on the wall clock.
        epoch_unix_s: f64,
    }
    let names = set
        .stations()
        .iter()
        .map(|s| s.name().to_string())
        .collect();
    write_json(
        out,
        &EventLine {
            event: "ready",
            t_s: 0.0,
            body: &Ready {
                stations: names,
                epoch_unix_s: clock
                    .epoch_wall
                    .duration_since(std::time::SystemTime::UNIX_EPOCH)
                    .map_or(0.0, |d| d.as_secs_f64()),
            },
        },
    )?;
    if start {
        // At the clock's zero, where the original run of a replay started too.
        set.handle_command(Duration::ZERO, OperatorCommand::Start);
    }
    if let Some((f, at)) = first {
        set.handle_frame(clock.frame_time(at), &f);
    }
    drain(&mut set, &mut bus, clock.now(), out, &mut summary).await?;
    loop {
        let deadline = set.poll_timeout().map(|d| epoch + d);
        tokio::select! {
            biased;
            () = &mut shutdown => {
                tracing::info!("shutdown: every station to its safe state");
                set.handle_command(clock.now(), OperatorCommand::Abort);
                drain(&mut set, &mut bus, clock.now(), out, &mut summary).await?;
                break;
            }
            ev = bus.recv() => match ev {
                Ok(BusEvent::Frame(f, at)) => set.handle_frame(clock.frame_time(at), &f),
                Ok(BusEvent::State(state)) => {
                    let t = clock.now();
                    tracing::warn!(state = state.tag(), "CAN bus state");
                    #[derive(Serialize)]
                    struct Bus { state: &'static str }
                    write_json(out, &EventLine { event: "bus", t_s: t.as_secs_f64(), body: &Bus { state: state.tag() } })?;
                    if state.is_lost() {
                        set.handle_bus_lost(t, state.tag());
                    } else if state.is_restored() {
                        if summary.unsent_while_down > 0 {
                            tracing::warn!(frames = summary.unsent_while_down, "frames not sent while the bus was down");
                            summary.unsent_while_down = 0;
                        }
                        set.handle_bus_restored(t);
                    }
                }
                Err(TransportError::Closed) => return Err(TransportError::Closed.into()),
                Err(e) => {
                    // A socket error that is not the bus going away: say so and
                    // go on; a persistent one shows as silent instruments.
                    tracing::error!(error = %e, "CAN receive");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
            },
            () = sleep_until(deadline) => set.handle_timeout(clock.now()),
        }
        drain(&mut set, &mut bus, clock.now(), out, &mut summary).await?;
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
}

impl StationClock {
    /// Epoch now, or (replay) `lead` before the wall-clock time `first_frame`.
    fn new(first_frame: Option<std::time::SystemTime>, lead: Duration) -> Self {
        let now = Instant::now();
        StationClock {
            epoch: now.checked_sub(lead).unwrap_or(now),
            epoch_wall: first_frame.map_or_else(std::time::SystemTime::now, |t| t - lead),
            last: Duration::ZERO,
        }
    }

    fn now(&mut self) -> Duration {
        self.last = self.epoch.elapsed().max(self.last);
        self.last
    }

    fn frame_time(&mut self, at: Option<std::time::SystemTime>) -> Duration {
        let mono = self.epoch.elapsed();
        let t = at
            .and_then(|w| w.duration_since(self.epoch_wall).ok())
            .filter(|t| t.abs_diff(mono) < MAX_TIMESTAMP_SKEW)
            .unwrap_or(mono);
        self.last = t.max(self.last);
        self.last
    }
}

async fn sleep_until(deadline: Option<Instant>) {
    match deadline {
        Some(d) => tokio::time::sleep_until(d).await,
        None => std::future::pending().await,
    }
}

/// Everything the cores want done: frames to the bus, lines to `out`.
async fn drain<T: Transport>(
    set: &mut StationSet,
    bus: &mut T,
    now: Duration,
    out: &mut impl Write,
    summary: &mut RunSummary,
) -> Result<(), RunError> {
    while let Some(o) = set.poll_output() {
        match o {
            Output::Transmit(f) => match bus.send(&f).await {
                Ok(()) => {}
                Err(TransportError::Down) => summary.unsent_while_down += 1,
                Err(e) => tracing::warn!(frame = %f, error = %e, "frame not sent"),
            },
            Output::Record(r) => {
                summary.records += 1;
                write_record(out, "cycle", &*r)?;
            }
            Output::Interval(r) => {
                summary.records += 1;
                write_record(out, "interval", &*r)?;
            }
            Output::Fault(f) => {
                summary.faults += 1;
                write_json(
                    out,
                    &EventLine {
                        event: "fault",
                        t_s: f.at_s,
                        body: &f,
                    },
                )?;
            }
            Output::Phase(p) => {
                tracing::info!(station = %p.station, from = ?p.from, to = ?p.to, cycle = p.cycle, "phase");
                write_json(
                    out,
                    &EventLine {
                        event: "phase",
                        t_s: now.as_secs_f64(),
                        body: &p,
                    },
                )?;
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_errors_name_the_station_and_field() {
        let e = RunConfig::parse("interface = \"vcan0\"\n[[marsh]]\ntube_diameter_m = 0.0\n")
            .unwrap_err();
        assert!(e.to_string().contains("marsh station 0"), "{e}");
        assert!(e.to_string().contains("tube_diameter_m"), "{e}");
        let e = RunConfig::parse("interface = \"vcan0\"\n[[marsh]]\ntube_diameter = 0.004\n")
            .unwrap_err();
        assert!(e.to_string().contains("unknown field"), "{e}");
        let e = RunConfig::parse("interface = \"vcan0\"\n").unwrap_err();
        assert!(e.to_string().contains("no station"), "{e}");
        let e =
            RunConfig::parse("interface = \"vcan0\"\n[[marsh]]\nslot = 0\n[[marsh]]\nslot = 0\n")
                .unwrap()
                .stations(Duration::ZERO)
                .unwrap_err();
        assert!(e.to_string().contains("slot 0"), "{e}");
    }

    #[test]
    fn the_shipped_sim_config_is_valid() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/rheod-sim.toml");
        let cfg = RunConfig::load(Path::new(path)).unwrap();
        assert_eq!(cfg.interface, "vcan0");
        assert_eq!(cfg.marsh.len(), 1);
        assert_eq!(cfg.helical.len(), 1);
    }
}
