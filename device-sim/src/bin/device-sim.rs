//! The `device-sim` binary: the simulated rig on a real CAN interface.

use rheo_device_sim as device_sim;

use device_sim::live::run_plant;
use device_sim::{Plant, Scene};
use protocol::StationSlot;
use std::process::ExitCode;
use transport::{Filter, SocketCan};

const USAGE: &str = "\
usage:
  device-sim run --scene NAME|FILE --interface IF [--slot N[,N…]] [--seed S]
      Emulate every gauge, meter, valve and the compressor of the rig(s) in the
      given station slots (default 0) on CAN interface IF (vcan0, can0), in
      real time, until SIGINT or SIGTERM. Node ids are 32·slot + the component
      numbers of Fig. 2.1 (Marsh) or Fig. 2.9 (helical scenes).
  device-sim scenes
      List the built-in scenes.
";

fn main() -> ExitCode {
    transport::init_logging();
    let args: Vec<String> = std::env::args().skip(1).collect();
    match run(&args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("device-sim: {e}");
            ExitCode::from(2)
        }
    }
}

struct Options {
    scene: String,
    interface: String,
    slots: Vec<StationSlot>,
    seed: Option<u64>,
}

fn parse(args: &[String]) -> Result<Options, String> {
    let mut o = Options {
        scene: String::new(),
        interface: String::new(),
        slots: vec![StationSlot::new(0).ok_or("slot 0")?],
        seed: None,
    };
    let mut it = args.iter();
    while let Some(a) = it.next() {
        if a == "-h" || a == "--help" {
            return Err(USAGE.trim_end().into());
        }
        let v = it.next().ok_or(format!("{a} needs a value"))?;
        match a.as_str() {
            "--scene" => o.scene = v.clone(),
            "--interface" => o.interface = v.clone(),
            "--seed" => {
                o.seed = Some(
                    v.parse()
                        .map_err(|_| format!("--seed: {v:?} is not a number"))?,
                )
            }
            "--slot" => {
                o.slots = v
                    .split(',')
                    .map(|s| {
                        s.trim()
                            .parse::<u8>()
                            .ok()
                            .and_then(StationSlot::new)
                            .ok_or(format!("--slot: {s:?} is not a slot 0–3"))
                    })
                    .collect::<Result<_, _>>()?;
            }
            _ => return Err(format!("unknown argument {a:?}\n{USAGE}")),
        }
    }
    if o.scene.is_empty() || o.interface.is_empty() {
        return Err(format!("run needs --scene and --interface\n{USAGE}"));
    }
    Ok(o)
}

fn run(args: &[String]) -> Result<(), String> {
    match args.first().map(String::as_str) {
        Some("scenes") => {
            for (name, _) in device_sim::scene::BUILTIN {
                let s = Scene::load(name).map_err(|e| e.to_string())?;
                println!("{name:22} {}", s.description);
            }
            Ok(())
        }
        Some("run") => {
            let o = parse(&args[1..])?;
            let mut scene = Scene::load(&o.scene).map_err(|e| e.to_string())?;
            if let Some(seed) = o.seed {
                scene.seed = seed;
            }
            let plant = Plant::new(&scene, &o.slots);
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .map_err(|e| format!("tokio runtime: {e}"))?;
            rt.block_on(async {
                let mut filters: Vec<Filter> = o.slots.iter().map(|&s| Filter::slot(s)).collect();
                filters.push(Filter::NMT);
                let bus = SocketCan::open(&o.interface, &filters).map_err(|e| e.to_string())?;
                let slots: Vec<u8> = o.slots.iter().map(|s| s.get()).collect();
                let summary = run_plant(plant, bus, transport::shutdown_signal(), || {
                    println!(
                        "{{\"event\":\"ready\",\"scene\":{:?},\"interface\":{:?},\"slots\":{slots:?}}}",
                        scene.name, o.interface
                    );
                })
                .await
                .map_err(|e| e.to_string())?;
                eprintln!("device-sim: stopped; {summary:?}");
                Ok(())
            })
        }
        _ => Err(USAGE.trim_end().into()),
    }
}
