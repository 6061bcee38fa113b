//! The tokio shells of `rheod run` and `device-sim run`, wired together over
//! the in-process bus with tokio's clock paused (it jumps to the next timer
//! when both sides are idle): the same loops the binaries run on SocketCAN,
//! exercised on every host, with a bus outage injected mid-cycle.

use device_sim::live::run_plant;
use device_sim::{Plant, Scene};
use protocol::StationSlot;
use rheod::config::RunConfigExt as _;
use rheod::run::{receive_filters, receive_filters_on, run_stations, Buses, JsonLines, RunConfig};
use serde_json::Value;
use std::cell::RefCell;
use std::io::Write;
use std::path::Path;
use std::rc::Rc;
use std::time::Duration;
use transport::{Filter, MemoryBus};

/// Collects the shell's JSON lines.
#[derive(Clone, Default)]
struct Lines(Rc<RefCell<Vec<u8>>>);

impl Write for Lines {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.borrow_mut().extend_from_slice(buf);
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl Lines {
    fn values(&self) -> Vec<Value> {
        String::from_utf8_lossy(&self.0.borrow())
            .lines()
            .map(|l| serde_json::from_str(l).expect("every line is JSON"))
            .collect()
    }
    fn count(&self, key: &str, value: &str) -> usize {
        self.values().iter().filter(|v| v[key] == value).count()
    }
}

fn marsh_only() -> RunConfig {
    let p = concat!(env!("CARGO_MANIFEST_DIR"), "/../deploy/rheod-sim.toml");
    let mut cfg = RunConfig::load(Path::new(p)).unwrap();
    cfg.helical.clear();
    cfg
}

async fn wait_for(lines: &Lines, limit_s: u64, mut pred: impl FnMut(&Lines) -> bool) -> bool {
    for _ in 0..limit_s * 10 {
        if pred(lines) {
            return true;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    false
}

/// The rheod shell (Marsh station of the shipped config) and the device-sim
/// shell (quick-oil) on one in-process bus; `control` gets the bus and the
/// output lines and returns when the test has seen enough, then both shells
/// are stopped (the station first, as at a SIGTERM).
async fn wired<Fut: std::future::Future<Output = ()>>(
    control: impl FnOnce(MemoryBus, Lines) -> Fut,
) -> (
    rheod::run::RunSummary,
    device_sim::live::LiveSummary,
    Vec<Value>,
) {
    let cfg = marsh_only();
    let set = cfg.stations(Duration::ZERO).unwrap();
    let bus = MemoryBus::new();
    let station_end = bus.endpoint(&receive_filters(&set));
    let slot0 = StationSlot::new(0).unwrap();
    let plant_end = bus.endpoint(&[Filter::slot(slot0), Filter::NMT]);
    let plant = Plant::new(&Scene::load("quick-oil").unwrap(), &[slot0]);
    let (stop_station, station_stopped) = tokio::sync::oneshot::channel::<()>();
    let (stop_plant, plant_stopped) = tokio::sync::oneshot::channel::<()>();
    let lines = Lines::default();
    let mut out = lines.clone();
    let opts = rheod::run::RunOptions {
        start: true,
        clock_from_first_frame: false,
        first_frame_lead: Duration::ZERO,
    };
    let mut sink = JsonLines::new(&mut out);
    let station = run_stations(
        set,
        Buses::one("vcan0", station_end),
        opts,
        None,
        async {
            let _ = station_stopped.await;
        },
        &mut sink,
    );
    let plant = run_plant(
        plant,
        plant_end,
        async {
            let _ = plant_stopped.await;
        },
        || {},
    );
    let test = control(bus.clone(), lines.clone());
    let control = async {
        test.await;
        let _ = stop_station.send(());
        tokio::time::sleep(Duration::from_millis(200)).await;
        let _ = stop_plant.send(());
    };
    let (summary, plant_summary, ()) = tokio::join!(station, plant, control);
    (summary.unwrap(), plant_summary.unwrap(), lines.values())
}

fn in_fill(cycle: u64) -> impl FnMut(&Lines) -> bool {
    move |l| {
        l.values()
            .iter()
            .any(|v| v["event"] == "phase" && v["to"] == "fill" && v["cycle"] == cycle)
    }
}

#[tokio::test(flavor = "current_thread", start_paused = true)]
async fn shells_run_a_cycle_survive_an_outage_and_stop_safe() {
    let (summary, plant_summary, values) = wired(|bus, lines| async move {
        assert!(
            wait_for(&lines, 60, |l| l.count("record", "cycle") >= 1).await,
            "first cycle"
        );
        // Into the next fill, then pull the bus for 5 s.
        assert!(wait_for(&lines, 30, in_fill(2)).await);
        tokio::time::sleep(Duration::from_secs(1)).await;
        bus.set_up(false);
        tokio::time::sleep(Duration::from_secs(5)).await;
        bus.set_up(true);
        assert!(
            wait_for(&lines, 90, |l| l.count("record", "cycle") >= 2).await,
            "a cycle after the outage"
        );
    })
    .await;
    let faults: Vec<&Value> = values.iter().filter(|v| v["event"] == "fault").collect();
    assert_eq!(faults.len(), 1, "{faults:?}");
    assert_eq!(faults[0]["interlock"], "bus_lost");
    assert_eq!(faults[0]["phase"], "fill");
    let bus_states: Vec<&Value> = values
        .iter()
        .filter(|v| v["event"] == "bus")
        .map(|v| &v["state"])
        .collect();
    assert_eq!(bus_states, ["down", "up"]);
    let cycles: Vec<&Value> = values.iter().filter(|v| v["record"] == "cycle").collect();
    let last = cycles.last().unwrap();
    assert_eq!(last["flags"], serde_json::json!([]), "{last}");
    let mu = last["viscosity_pa_s"].as_f64().unwrap();
    assert!((mu / 0.02 - 1.0).abs() < 0.02, "{mu}");
    // Shutdown aborted to the safe state: the last phase change is to idle.
    let last_phase = values.iter().rev().find(|v| v["event"] == "phase").unwrap();
    assert_eq!(last_phase["to"], "idle");
    assert!(
        summary.bus.tx_failed > 0,
        "commands refused while the bus was down"
    );
    assert!(plant_summary.unsent_while_down > 0);
}

/// Bus-off and controller restart (from error frames) act as loss and return.
#[tokio::test(flavor = "current_thread", start_paused = true)]
async fn bus_off_trips_and_a_controller_restart_resumes() {
    let (_, _, values) = wired(|bus, lines| async move {
        assert!(wait_for(&lines, 60, in_fill(1)).await);
        bus.report(transport::BusState::ErrorPassive);
        bus.report(transport::BusState::BusOff);
        tokio::time::sleep(Duration::from_secs(2)).await;
        bus.report(transport::BusState::Restarted);
        assert!(
            wait_for(&lines, 90, |l| l.count("record", "cycle") >= 1).await,
            "a cycle after the restart"
        );
    })
    .await;
    let faults: Vec<&Value> = values.iter().filter(|v| v["event"] == "fault").collect();
    assert_eq!(faults.len(), 1, "{faults:?}");
    assert_eq!(faults[0]["interlock"], "bus_lost");
    assert_eq!(faults[0]["state"], "bus_off");
    let states: Vec<&Value> = values
        .iter()
        .filter(|v| v["event"] == "bus")
        .map(|v| &v["state"])
        .collect();
    assert_eq!(states, ["error_passive", "bus_off", "restarted"]);
    let cycle = values.iter().find(|v| v["record"] == "cycle").unwrap();
    assert_eq!(cycle["flags"], serde_json::json!([]));
}

/// One loop on two buses: a Marsh station in slot 0 of each (the same node
/// ids), each bus with its own simulated rig, the second rig's oil twice as
/// viscous. Each station measures its own rig's oil (a frame routed by slot
/// alone would mix the two), and an outage of the second bus stops its
/// station only: the first goes on measuring through it.
#[tokio::test(flavor = "current_thread", start_paused = true)]
async fn one_loop_on_two_buses_routes_by_bus_and_an_outage_stops_its_stations_only() {
    let mut cfg = marsh_only();
    let mut second = cfg.marsh[0].clone();
    second.name = "marsh-b".into();
    second.interface = Some("vcan1".into());
    cfg.marsh.push(second);
    assert_eq!(cfg.interfaces(), ["vcan0", "vcan1"]);
    let set = cfg.stations(Duration::ZERO).unwrap();
    let slot0 = StationSlot::new(0).unwrap();
    let oil = Scene::load("quick-oil").unwrap();
    let mut thick = oil.clone();
    thick.fluid.rheology = device_sim::fluid::Rheology::Newtonian {
        viscosity_pa_s: 0.04,
    };
    let buses = [MemoryBus::new(), MemoryBus::new()];
    let station_ends = Buses::new(
        cfg.interfaces()
            .into_iter()
            .zip(&buses)
            .enumerate()
            .map(|(k, (i, b))| {
                let filters = receive_filters_on(&set, rheo_core::multi::BusId::new(k));
                assert_eq!(filters.len(), 1, "one station on each bus");
                (i, b.endpoint(&filters))
            })
            .collect(),
    );
    let (stop_station, station_stopped) = tokio::sync::oneshot::channel::<()>();
    let (stop_plants, plants_stopped) = tokio::sync::watch::channel(false);
    let plant_on = |bus: &MemoryBus, scene: &Scene| {
        let mut stopped = plants_stopped.clone();
        run_plant(
            Plant::new(scene, &[slot0]),
            bus.endpoint(&[Filter::slot(slot0), Filter::NMT]),
            async move {
                let _ = stopped.changed().await;
            },
            || {},
        )
    };
    let lines = Lines::default();
    let mut out = lines.clone();
    let opts = rheod::run::RunOptions {
        start: true,
        ..rheod::run::RunOptions::default()
    };
    let mut sink = JsonLines::new(&mut out);
    let station = run_stations(
        set,
        station_ends,
        opts,
        None,
        async {
            let _ = station_stopped.await;
        },
        &mut sink,
    );
    let cycles_of = |l: &Lines, name: &str| {
        l.values()
            .iter()
            .filter(|v| v["record"] == "cycle" && v["station"] == name)
            .count()
    };
    let second_bus = buses[1].clone();
    let probe = lines.clone();
    let control = async move {
        assert!(
            wait_for(&probe, 120, |l| cycles_of(l, "marsh-1") >= 1
                && cycles_of(l, "marsh-b") >= 1)
            .await,
            "a cycle on each bus"
        );
        let before = cycles_of(&probe, "marsh-1");
        second_bus.set_up(false);
        // Long enough for the first station to finish another cycle.
        assert!(
            wait_for(&probe, 120, |l| cycles_of(l, "marsh-1") > before).await,
            "the first bus's station measures through the second's outage"
        );
        second_bus.set_up(true);
        let after = cycles_of(&probe, "marsh-b");
        assert!(
            wait_for(&probe, 120, |l| cycles_of(l, "marsh-b") > after).await,
            "the second bus's station measures again once its bus is back"
        );
        let _ = stop_station.send(());
        tokio::time::sleep(Duration::from_millis(200)).await;
        let _ = stop_plants.send(true);
    };
    let (summary, a, b, ()) = tokio::join!(
        station,
        plant_on(&buses[0], &oil),
        plant_on(&buses[1], &thick),
        control
    );
    summary.unwrap();
    a.unwrap();
    b.unwrap();
    let values = lines.values();
    let faults: Vec<(&Value, &Value)> = values
        .iter()
        .filter(|v| v["event"] == "fault")
        .map(|v| (&v["station"], &v["interlock"]))
        .collect();
    assert_eq!(
        faults,
        [(&Value::from("marsh-b"), &Value::from("bus_lost"))]
    );
    let bus_events: Vec<(&Value, &Value)> = values
        .iter()
        .filter(|v| v["event"] == "bus")
        .map(|v| (&v["interface"], &v["state"]))
        .collect();
    assert_eq!(
        bus_events,
        [
            (&Value::from("vcan1"), &Value::from("down")),
            (&Value::from("vcan1"), &Value::from("up"))
        ]
    );
    for (name, truth_pa_s) in [("marsh-1", 0.02), ("marsh-b", 0.04)] {
        let mus: Vec<f64> = values
            .iter()
            .filter(|v| v["record"] == "cycle" && v["station"] == name)
            .filter(|v| v["flags"] == serde_json::json!([]))
            .map(|v| v["viscosity_pa_s"].as_f64().unwrap())
            .collect();
        assert!(!mus.is_empty(), "{name}: an unflagged cycle");
        for mu in mus {
            assert!(
                (mu / truth_pa_s - 1.0).abs() < 0.03,
                "{name}: {mu} Pa·s against its own rig's {truth_pa_s}"
            );
        }
    }
}
