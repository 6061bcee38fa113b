//! Measurement period against measurement accuracy, for both stations, on the
//! deterministic harness with the scenes' seeded sensor noise.
//!
//! Marsh funnel: every combination of fill volume (the height of level sensor
//! LS17 on tank 15), number of pressure steps of control valve CV7, length of
//! a step's steady data, and settling time (the rest's minimum and the gas
//! check after the weigh), for water, oil and two muds. Helical channel: every
//! combination of the number of valve-8 openings, their spacing (the sweep's
//! shape) and the length of one point, for a Newtonian oil, two power-law
//! muds and a Herschel–Bulkley mud (its yield-stress table built first).
//!
//! For each setting and fluid, `SEEDS` seeds of the noise, each run for
//! `CYCLES` measurements: the period (median gap between records) and the
//! median and 95th percentile of the absolute errors against the sim's truth.
//! A measurement that does not give a value counts as missing.
//!
//! Writes `docs/sweep-marsh.csv`, `docs/sweep-helical.csv` and the charts
//! `docs/sweep-marsh.svg`, `docs/sweep-helical.svg`, and prints the fastest
//! setting that meets the accuracy targets for every fluid.
//!
//! The yield plan (the sweep a helical station turns to after an interval
//! finds a yield stress) is swept apart: its point length, on two
//! yield-stress muds, counting the intervals after the one that learned the
//! mud (`SWEEP_ONLY=helical-yield`; `docs/sweep-helical-yield.csv`).
//!
//! `SWEEP_FAST_FINISH=0` runs the Marsh half with the finish of the fills
//! as it was before `fill_finish_fast` (issue 17's "before"), and writes
//! `docs/sweep-marsh-without-fast-finish.csv` and `.svg` instead.
//!
//! `cargo bench -p rheo-core --bench sweep` (on the 2-core dev VM the Marsh
//! half took 21 min on 2026-12-18, the helical half 3-4 min when last run);
//! `SWEEP_SEEDS=4 cargo bench -p rheo-core --bench sweep` for a quick look.

mod svg;

use device_sim::fluid::Rheology;
use device_sim::Scene;
use rheo_core::harness::Harness;
use rheo_core::harness::{
    helical_config_for, helical_truth, station_config_for, truth, HelicalTruth,
};
use rheo_core::helical::{HelicalConfig, HelicalStation};
use rheo_core::multi::{AnyStation, StationSet};
use rheo_core::record::{IntervalRecord, SweepPlan};
use rheo_core::step_plan::StepSource;
use rheo_core::{OperatorCommand, StationConfig};
use std::fmt::Write as _;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// Accuracy targets a recommended setting must meet for every fluid (95th
/// percentile of the absolute error, every measurement giving its values).
const MARSH_VISCOSITY_P95_PCT: f64 = 1.0;
const MARSH_N_P95: f64 = 0.02;
const MARSH_K_P95_PCT: f64 = 5.0;
const MARSH_DENSITY_P95_PCT: f64 = 0.2;
/// Issue 13: τy within 5 % (the muds swept have τy ≥ 5 Pa, where 5 % is
/// above the 0.3 Pa floor).
const MARSH_YIELD_P95_PCT: f64 = 5.0;
const HELICAL_N_P95: f64 = 0.02;
const HELICAL_M_P95_PCT: f64 = 5.0;
/// Issue 13: τy within 5 % on the helical channel too.
const HELICAL_YIELD_P95_PCT: f64 = 5.0;
const MARSH_TARGETS: [f64; 5] = [
    MARSH_VISCOSITY_P95_PCT,
    MARSH_N_P95,
    MARSH_K_P95_PCT,
    MARSH_DENSITY_P95_PCT,
    MARSH_YIELD_P95_PCT,
];
const HELICAL_TARGETS: [f64; 3] = [HELICAL_N_P95, HELICAL_M_P95_PCT, HELICAL_YIELD_P95_PCT];

/// A recommended setting keeps every p95 within this fraction of its target:
/// the 95th percentile of 100 cycles is itself uncertain by about ±20 %.
const HEADROOM: f64 = 0.8;
/// Periods within this fraction of the fastest count as a tie; the tie goes
/// to the setting with the most headroom.
const TIE: f64 = 0.02;

/// A recommended setting keeps the model check: the Marsh station's χ² test
/// of the power law needs three steps, the helical fit's curvature needs four
/// distinct flows (two parameters and two degrees of freedom left). Settings
/// with fewer are swept and charted, not recommended.
const MIN_STEPS_RECOMMENDED: usize = 3;
const MIN_OPENINGS_RECOMMENDED: usize = 4;

const MARSH_FLUIDS: [&str; 6] = [
    "water",
    "oil",
    "mud-power-law",
    "mud-suspension",
    "mud-herschel-bulkley",
    "mud-hb-weighted",
];
/// The helical fluids with a yield stress: swept and charted, not used to
/// choose the default (see `main`).
const HELICAL_YIELD_FLUIDS: [&str; 1] = ["helical-hb-mud"];
/// The yield-stress muds the yield plan is swept on: the sweep's channel
/// (α 0.5) and the default one (α 0.25).
const HELICAL_YIELD_PLAN_FLUIDS: [&str; 2] = ["helical-hb-mud", "helical-hb-default"];
/// The yield plan's point lengths swept (its openings the default's).
const YIELD_POINT_S: [f64; 3] = [4.0, 8.0, 12.0];
const HELICAL_FLUIDS: [&str; 4] = [
    "helical-oil",
    "helical-mud",
    "helical-mud-n0.7",
    "helical-hb-mud",
];

/// Level sensor LS17 heights (m); tank 15 is 5e-3 m², LS18 at 0.03 m.
const LS17_M: [f64; 3] = [0.06, 0.09, 0.12];
const STEPS: [usize; 3] = [2, 3, 4];
const STEP_S: [f64; 4] = [2.0, 3.0, 4.0, 8.0];
/// Not 2.0: a rest as long as the 2 s steadiness window would end at the very
/// sample that first fills it, which a replay timed a few ms differently can
/// see one sample later.
const SETTLE_S: [f64; 3] = [2.5, 4.0, 8.0];

const OPENINGS: [usize; 4] = [3, 4, 6, 8];
const SHAPES: [&str; 3] = ["geometric", "linear", "hand"];
/// The hand-made sweep of the first helical stations (the default before this
/// sweep), thinned by `openings` keeping both ends.
const HAND_MADE_PCT: [f64; 8] = [100.0, 45.0, 30.0, 22.0, 16.0, 12.0, 9.0, 7.0];
const POINT_S: [f64; 3] = [1.0, 2.0, 4.0];

#[derive(Clone, Copy, Debug, PartialEq)]
struct MarshSetting {
    ls17_m: f64,
    steps: usize,
    step_s: f64,
    settle_s: f64,
}

#[derive(Clone, Copy, Debug, PartialEq)]
struct HelicalSetting {
    openings: usize,
    shape: &'static str,
    point_s: f64,
}

/// Median and 95th percentile (nearest rank) of absolute values.
fn median_p95(mut v: Vec<f64>) -> (f64, f64) {
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    v.iter_mut().for_each(|x| *x = x.abs());
    v.sort_by(f64::total_cmp);
    let rank = |q: f64| v[((q * v.len() as f64).ceil() as usize).clamp(1, v.len()) - 1];
    (rank(0.5), rank(0.95))
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// `count` setpoints spaced geometrically from `first` to `last`.
fn geometric(first: f64, last: f64, count: usize) -> Vec<f64> {
    if count == 1 {
        return vec![last];
    }
    (0..count)
        .map(|i| first * (last / first).powf(i as f64 / (count - 1) as f64))
        .collect()
}

fn linear(first: f64, last: f64, count: usize) -> Vec<f64> {
    (0..count)
        .map(|i| first + (last - first) * i as f64 / (count - 1) as f64)
        .collect()
}

fn marsh_config(scene: &Scene, s: &MarshSetting) -> StationConfig {
    let mut cfg = station_config_for(scene, 0);
    // A scene without steps of its own surveys with the defaults.
    let first = cfg.fill_steps_pa[0];
    let last = *cfg.fill_steps_pa.last().expect("a config has steps");
    cfg.fill_steps_pa = geometric(first, last, s.steps);
    cfg.step_steady_s = s.step_s;
    cfg.steady_window_s = cfg.steady_window_s.min(s.step_s);
    cfg.rest_min_s = s.settle_s;
    cfg.gas_check_s = s.settle_s;
    // `SWEEP_FAST_FINISH=0`: the finish as before `fill_finish_fast` (the
    // chart's "before").
    cfg.fill_finish_fast = fast_finish();
    cfg
}

/// `SWEEP_FAST_FINISH=0` turns `fill_finish_fast` off (the chart's
/// "before"); anything else, or nothing, leaves it on.
fn fast_finish() -> bool {
    std::env::var("SWEEP_FAST_FINISH").map_or(true, |v| v != "0")
}

fn marsh_scene(fluid: &str, s: &MarshSetting, seed: u64) -> Scene {
    let mut scene = Scene::load(fluid).expect("built-in scene");
    scene.seed = seed;
    scene.rig.high_level_m = s.ls17_m;
    scene
}

/// What one setting gave for one fluid, with `K` error kinds.
struct Outcome<const K: usize> {
    /// Median time between records.
    period_s: f64,
    /// Median time from the start to the first record.
    first_s: f64,
    measured: usize,
    /// Measurements not made, or made without one of the `K` values.
    missing: usize,
    /// (median, p95) of each |error|.
    errors: [(f64, f64); K],
}

impl<const K: usize> Outcome<K> {
    /// The largest p95/target ratio (infinite if a measurement gave no value).
    fn worst(&self, targets: &[f64; K]) -> f64 {
        if self.missing > 0 {
            return f64::INFINITY;
        }
        self.errors
            .iter()
            .zip(targets)
            .map(|(e, t)| {
                if e.1.is_finite() {
                    e.1 / t
                } else {
                    f64::INFINITY
                }
            })
            .fold(0.0, f64::max)
    }

    /// The error columns of a CSV row.
    fn csv_errors(&self, csv: &mut String) {
        for (m, p) in self.errors {
            let _ = write!(csv, ",{m:.4},{p:.4}");
        }
        csv.push('\n');
    }
}

/// Collects one setting's measurements across seeds.
struct Tally<const K: usize> {
    errs: [Vec<f64>; K],
    gaps: Vec<f64>,
    firsts: Vec<f64>,
    measured: usize,
    missing: usize,
}

impl<const K: usize> Tally<K> {
    fn new() -> Self {
        Tally {
            errs: std::array::from_fn(|_| Vec::new()),
            gaps: Vec::new(),
            firsts: Vec::new(),
            measured: 0,
            missing: 0,
        }
    }

    /// One seed's records: their finish times and errors; `wanted` of them
    /// were asked for.
    fn seed(
        &mut self,
        wanted: usize,
        records: impl ExactSizeIterator<Item = (f64, [Option<f64>; K])>,
    ) {
        self.missing += wanted - records.len().min(wanted);
        let mut previous = None;
        for (finished_s, values) in records {
            self.measured += 1;
            match previous {
                None => self.firsts.push(finished_s),
                Some(p) => self.gaps.push(finished_s - p),
            }
            previous = Some(finished_s);
            if values.iter().any(Option::is_none) {
                self.missing += 1;
            }
            for (e, v) in self.errs.iter_mut().zip(values) {
                e.extend(v);
            }
        }
    }

    fn finish(self) -> Outcome<K> {
        Outcome {
            period_s: median(self.gaps),
            first_s: median(self.firsts),
            measured: self.measured,
            missing: self.missing,
            errors: self.errs.map(median_p95),
        }
    }
}

/// One row of the Marsh CSV: viscosity %, n, K %, density %, τy %.
struct MarshRow {
    setting: MarshSetting,
    fluid: &'static str,
    out: Outcome<5>,
}

fn run_marsh(fluid: &'static str, s: MarshSetting, seeds: u64, cycles: usize) -> MarshRow {
    let mut tally = Tally::new();
    for seed in 0..seeds {
        let scene = marsh_scene(fluid, &s, 1000 + seed);
        let cfg = marsh_config(&scene, &s);
        let mut h = Harness::new(&scene, vec![cfg]).expect("valid sweep config");
        h.command(OperatorCommand::Start);
        let limit = Duration::from_secs(1200 * cycles as u64);
        while h.records().len() < cycles && h.now() < limit {
            h.step();
        }
        // The cycles that learn the mud (the survey, and a plan raised past
        // steps that did not flow) are not the steady state a setting is
        // judged by; each record is compared at its own shear rate.
        let records: Vec<_> = h
            .records()
            .into_iter()
            .filter(|r| !matches!(r.step_plan, StepSource::Survey | StepSource::Raised { .. }))
            .collect();
        let learning = h.records().len() - records.len();
        tally.seed(
            cycles.saturating_sub(learning),
            records.iter().map(|r| {
                let t = truth(&scene.fluid, r.reference_shear_rate_1_s);
                (
                    r.finished_s,
                    [
                        r.viscosity_pa_s
                            .map(|v| 100.0 * (v / t.viscosity_pa_s - 1.0)),
                        r.flow_behaviour_n.map(|n| n - t.flow_behaviour_n),
                        r.consistency_k_pa_sn
                            .map(|k| 100.0 * (k / t.consistency_k_pa_sn - 1.0)),
                        r.density_kg_m3.map(|d| 100.0 * (d / t.density_kg_m3 - 1.0)),
                        yield_error_pct(r.yield_stress_pa, t.yield_stress_pa),
                    ],
                )
            }),
        );
    }
    MarshRow {
        setting: s,
        fluid,
        out: tally.finish(),
    }
}

fn helical_scene(fluid: &str, seed: u64) -> Scene {
    let (base, n, m) = match fluid {
        // A thinner, less shear-thinning mud than helical-mud's n = 0.5.
        "helical-mud-n0.7" => ("helical-mud", Some(0.7), Some(0.2)),
        other => (other, None, None),
    };
    let mut scene = Scene::load(base).expect("built-in scene");
    scene.seed = seed;
    if let (Some(n), Some(m)) = (n, m) {
        scene.fluid.rheology = Rheology::PowerLaw {
            consistency_k_pa_sn: m,
            flow_behaviour_n: n,
        };
    }
    scene
}

/// Valve-8 openings (%) of a setting, to 0.1 %: from fully open down to 7 %.
fn openings(s: &HelicalSetting) -> Vec<f64> {
    let (first, last) = (100.0, 7.0);
    let raw = match s.shape {
        "geometric" => geometric(first, last, s.openings),
        "linear" => linear(first, last, s.openings),
        _ => {
            let h = &HAND_MADE_PCT;
            (0..s.openings)
                .map(|i| h[(i * (h.len() - 1) + (s.openings - 1) / 2) / (s.openings - 1)])
                .collect()
        }
    };
    raw.into_iter().map(|p| (p * 10.0).round() / 10.0).collect()
}

/// The config of a grid setting: the default plan alone (the yield plan
/// off), so that every interval of every fluid measures the setting.
fn helical_config(scene: &Scene, s: &HelicalSetting) -> HelicalConfig {
    let mut cfg = helical_config_for(scene, 0);
    cfg.sweep_openings_pct = openings(s);
    cfg.point_s = s.point_s;
    cfg.yield_sweep_openings_pct.clear();
    cfg
}

/// One row of the yield-plan CSV.
struct YieldRow {
    point_s: f64,
    fluid: &'static str,
    /// Seeds whose first (default-plan) interval found the yield stress, so
    /// that the second swept the yield plan.
    switched: u64,
    /// Placed intervals whose 95 % interval of n, M, τy held the truth.
    covered: [usize; 3],
    /// Mean and RMS of τy's error over its stated standard uncertainty.
    z_yield: (f64, f64),
    out: Outcome<3>,
}

/// A yield-stress mud with the default config but `yield_point_s`: the first
/// interval sweeps the default plan and learns the mud; the errors are those
/// of the `placed` yield-plan intervals after it (as the Marsh sweep counts
/// the placed cycles, not the survey).
fn run_helical_yield(fluid: &'static str, point_s: f64, seeds: u64, placed: usize) -> YieldRow {
    let d = HelicalConfig::default();
    let mut tally = Tally::new();
    let mut switched = 0;
    let mut covered = [0usize; 3];
    let mut z_yield = Vec::new();
    for seed in 0..seeds {
        let scene = helical_scene(fluid, 2000 + seed);
        let mut cfg = helical_config_for(&scene, 0);
        cfg.sweep_openings_pct = d.sweep_openings_pct.clone();
        cfg.point_s = d.point_s;
        cfg.yield_sweep_openings_pct = d.yield_sweep_openings_pct.clone();
        cfg.yield_point_s = point_s;
        let mut h = helical_harness(&scene, cfg);
        h.build_hb_tables()
            .expect("the yield-stress table of a swept channel");
        h.command(OperatorCommand::Start);
        let limit = Duration::from_secs(600 * (placed as u64 + 2));
        let on_plan = |h: &Harness| {
            h.intervals()
                .iter()
                .filter(|r| r.sweep_plan == SweepPlan::YieldStress)
                .count()
        };
        while on_plan(&h) < placed && h.now() < limit {
            h.step();
        }
        let rs = h.intervals();
        if rs
            .get(1)
            .is_some_and(|r| r.sweep_plan == SweepPlan::YieldStress)
        {
            switched += 1;
        }
        let t = helical_truth(&scene.fluid, 511.0);
        let placed_rs: Vec<_> = rs
            .iter()
            .filter(|r| r.sweep_plan == SweepPlan::YieldStress)
            .take(placed)
            .collect();
        let holds = |ci: Option<(f64, f64)>, truth: f64| {
            usize::from(ci.is_some_and(|(lo, hi)| lo <= truth && truth <= hi))
        };
        for r in &placed_rs {
            if let (Some(y), Some(u)) = (r.yield_stress_pa, r.yield_stress_std_pa) {
                z_yield.push((y - t.yield_stress_pa) / u);
            }
            covered[0] += holds(r.flow_behaviour_n_ci95, t.flow_behaviour_n);
            covered[1] += holds(r.consistency_m_ci95, t.consistency_m_pa_sn);
            covered[2] += holds(r.yield_stress_ci95, t.yield_stress_pa);
        }
        tally.seed(placed, placed_rs.iter().map(|r| helical_errors(r, &t)));
    }
    YieldRow {
        point_s,
        fluid,
        switched,
        covered,
        z_yield: {
            let k = z_yield.len().max(1) as f64;
            (
                z_yield.iter().sum::<f64>() / k,
                (z_yield.iter().map(|z| z * z).sum::<f64>() / k).sqrt(),
            )
        },
        out: tally.finish(),
    }
}

/// One row of the helical CSV: n, M %, τy %.
struct HelicalRow {
    setting: HelicalSetting,
    fluid: &'static str,
    out: Outcome<3>,
}

fn run_helical(fluid: &'static str, s: HelicalSetting, seeds: u64, intervals: usize) -> HelicalRow {
    let mut tally = Tally::new();
    for seed in 0..seeds {
        let scene = helical_scene(fluid, 2000 + seed);
        let cfg = helical_config(&scene, &s);
        let mut h = helical_harness(&scene, cfg);
        // The yield-stress table (built once per aspect ratio in the
        // process). One that cannot be built leaves the station as a real
        // one would be: fitting without a yield stress, flagged.
        let _ = h.build_hb_tables();
        h.command(OperatorCommand::Start);
        let limit = Duration::from_secs(600 * intervals as u64);
        while h.intervals().len() < intervals && h.now() < limit {
            h.step();
        }
        let t = helical_truth(&scene.fluid, 511.0);
        tally.seed(
            intervals,
            h.intervals().iter().map(|r| helical_errors(r, &t)),
        );
    }
    HelicalRow {
        setting: s,
        fluid,
        out: tally.finish(),
    }
}

/// The harness of one helical station with `cfg` on `scene`.
fn helical_harness(scene: &Scene, cfg: HelicalConfig) -> Harness {
    let station = HelicalStation::new(cfg, Duration::ZERO).expect("valid sweep config");
    let set = StationSet::from_stations(vec![AnyStation::Helical(Box::new(station))])
        .expect("one station");
    Harness::with_stations(scene, set).expect("harness")
}

/// A helical record's finish time and its errors: n, M (%), τy (%).
fn helical_errors(r: &IntervalRecord, t: &HelicalTruth) -> (f64, [Option<f64>; 3]) {
    (
        r.finished_s,
        [
            r.flow_behaviour_n.map(|n| n - t.flow_behaviour_n),
            r.consistency_m_pa_sn
                .map(|m| 100.0 * (m / t.consistency_m_pa_sn - 1.0)),
            yield_error_pct(r.yield_stress_pa, t.yield_stress_pa),
        ],
    )
}

/// The τy error (%) of a record: against the truth where the fluid has a
/// yield stress; where it has none, a reported τy counts against the
/// target's absolute floor of 0.3 Pa (0.3 Pa reads as the 5 % target), so a
/// yield stress claimed for a fluid without one is seen, not hidden as 0.
/// No τy reported for such a fluid is no error.
fn yield_error_pct(reported_pa: Option<f64>, truth_pa: f64) -> Option<f64> {
    if truth_pa > 0.0 {
        reported_pa.map(|y| 100.0 * (y / truth_pa - 1.0))
    } else {
        Some(reported_pa.map_or(0.0, |y| 5.0 * y / 0.3))
    }
}

/// Run `jobs` on every core, keeping the input order.
fn parallel<J: Sync, R: Send>(jobs: &[J], f: impl Fn(&J) -> R + Sync) -> Vec<R> {
    let next = AtomicUsize::new(0);
    let out: Mutex<Vec<Option<R>>> = Mutex::new((0..jobs.len()).map(|_| None).collect());
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    std::thread::scope(|scope| {
        for _ in 0..threads {
            scope.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some(job) = jobs.get(i) else { break };
                let r = f(job);
                out.lock().expect("no worker panicked")[i] = Some(r);
            });
        }
    });
    out.into_inner()
        .expect("no worker panicked")
        .into_iter()
        .map(|r| r.expect("every job ran"))
        .collect()
}

/// The largest p95/target ratio over a setting's fluids.
fn worst_of<'a, const K: usize>(
    outcomes: impl Iterator<Item = &'a Outcome<K>>,
    targets: &[f64; K],
) -> f64 {
    outcomes.map(|o| o.worst(targets)).fold(0.0, f64::max)
}

/// The recommended setting among `(period, worst ratio, index)`: the fastest
/// within `HEADROOM`, ties (within `TIE`) to the most headroom.
fn recommend(candidates: &[(f64, f64, usize)]) -> Option<(f64, f64, usize)> {
    let ok: Vec<_> = candidates
        .iter()
        .copied()
        .filter(|c| c.1 <= HEADROOM && c.0.is_finite())
        .collect();
    let fastest = ok.iter().map(|c| c.0).fold(f64::INFINITY, f64::min);
    ok.into_iter()
        .filter(|c| c.0 <= fastest * (1.0 + TIE))
        .min_by(|a, b| a.1.total_cmp(&b.1))
}

fn main() {
    let seeds: u64 = std::env::var("SWEEP_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(20);
    let only = std::env::var("SWEEP_ONLY").unwrap_or_default();
    let docs = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs");
    let t0 = Instant::now();

    if only.is_empty() || only == "marsh" {
        let mut jobs = Vec::new();
        for &ls17_m in &LS17_M {
            for &steps in &STEPS {
                for &step_s in &STEP_S {
                    for &settle_s in &SETTLE_S {
                        for fluid in MARSH_FLUIDS {
                            let s = MarshSetting {
                                ls17_m,
                                steps,
                                step_s,
                                settle_s,
                            };
                            jobs.push((fluid, s));
                        }
                    }
                }
            }
        }
        let cycles = 5;
        let rows = parallel(&jobs, |&(fluid, s)| run_marsh(fluid, s, seeds, cycles));
        let mut csv = String::from(
            "ls17_m,fill_volume_ml,steps,step_s,settle_s,fluid,period_s,first_record_s,measured,missing,\
             viscosity_err_median_pct,viscosity_err_p95_pct,n_err_median,n_err_p95,\
             k_err_median_pct,k_err_p95_pct,density_err_median_pct,density_err_p95_pct,\
             yield_stress_err_median_pct,yield_stress_err_p95_pct\n",
        );
        for r in &rows {
            let s = r.setting;
            let _ = write!(
                csv,
                "{},{:.0},{},{},{},{},{:.1},{:.1},{},{}",
                s.ls17_m,
                (s.ls17_m - 0.03) * 5e-3 * 1e6,
                s.steps,
                s.step_s,
                s.settle_s,
                r.fluid,
                r.out.period_s,
                r.out.first_s,
                r.out.measured,
                r.out.missing
            );
            r.out.csv_errors(&mut csv);
        }
        // The "before" of the fast finish goes beside the chart, not over it.
        let (stem, title) = if fast_finish() {
            (
                "sweep-marsh",
                "Marsh funnel: 95th-percentile error against cycle period",
            )
        } else {
            (
                "sweep-marsh-without-fast-finish",
                "Marsh funnel, fast finish off: 95th-percentile error against cycle period",
            )
        };
        let csv_path = docs.join(format!("{stem}.csv"));
        std::fs::write(&csv_path, csv)
            .unwrap_or_else(|e| panic!("write {}: {e}", csv_path.display()));

        // The recommendation for each LS17 height (a rig's, not a config's),
        // the slowest fluid's period deciding.
        let chunks: Vec<&[MarshRow]> = rows.chunks(MARSH_FLUIDS.len()).collect();
        println!(
            "marsh: {} settings x {} fluids x {seeds} seeds x {cycles} cycles",
            chunks.len(),
            MARSH_FLUIDS.len()
        );
        let mut highlight = Vec::new();
        for &ls17 in &LS17_M {
            let cands: Vec<(f64, f64, usize)> = chunks
                .iter()
                .enumerate()
                .filter(|(_, c)| {
                    c[0].setting.ls17_m == ls17 && c[0].setting.steps >= MIN_STEPS_RECOMMENDED
                })
                .map(|(i, c)| {
                    (
                        c.iter().map(|r| r.out.period_s).fold(0.0, f64::max),
                        worst_of(c.iter().map(|r| &r.out), &MARSH_TARGETS),
                        i,
                    )
                })
                .collect();
            match recommend(&cands) {
                Some((p, w, i)) => {
                    highlight.extend(i * MARSH_FLUIDS.len()..(i + 1) * MARSH_FLUIDS.len());
                    println!(
                        "marsh, LS17 at {ls17} m: recommended {:?}, period {p:.1} s (the slowest fluid), worst p95/target {w:.2}",
                        chunks[i][0].setting
                    );
                    for r in chunks[i] {
                        println!(
                            "  {:>20}: period {:.1} s, first {:.1} s; p95 viscosity {:.3} %, n {:.4}, K {:.2} %, density {:.3} %, τy {:.2} %",
                            r.fluid, r.out.period_s, r.out.first_s, r.out.errors[0].1, r.out.errors[1].1, r.out.errors[2].1, r.out.errors[3].1, r.out.errors[4].1
                        );
                    }
                }
                None => println!(
                    "marsh, LS17 at {ls17} m: no setting within {HEADROOM} of every target"
                ),
            }
        }
        let svg = chart(
            title,
            &[
                "viscosity at 511 1/s (%)",
                "n (absolute)",
                "K (%)",
                "density (%)",
                "yield stress (%)",
            ],
            &MARSH_FLUIDS,
            &rows.iter().map(|r| (r.fluid, &r.out)).collect::<Vec<_>>(),
            &MARSH_TARGETS,
            &highlight,
        );
        let svg_path = docs.join(format!("{stem}.svg"));
        std::fs::write(&svg_path, svg)
            .unwrap_or_else(|e| panic!("write {}: {e}", svg_path.display()));
        let d = StationConfig::default();
        let default = MarshSetting {
            ls17_m: 0.12,
            steps: d.fill_steps_pa.len(),
            step_s: d.step_steady_s,
            settle_s: d.rest_min_s,
        };
        for r in rows.iter().filter(|r| r.setting == default) {
            // With the defaults' own spacing the sweep's geometric steps agree
            // only if the defaults are geometric; the count, lengths and
            // settling are what this row checks.
            println!(
                "  default {:>20}: period {:.1} s; p95 viscosity {:.3} %, n {:.4}, K {:.2} %, density {:.3} %, τy {:.2} %, missing {}",
                r.fluid, r.out.period_s, r.out.errors[0].1, r.out.errors[1].1, r.out.errors[2].1, r.out.errors[3].1, r.out.errors[4].1, r.out.missing
            );
        }
    }

    if only.is_empty() || only == "helical" {
        let mut jobs = Vec::new();
        for &n in &OPENINGS {
            for &shape in &SHAPES {
                for &point_s in &POINT_S {
                    for fluid in HELICAL_FLUIDS {
                        jobs.push((
                            fluid,
                            HelicalSetting {
                                openings: n,
                                shape,
                                point_s,
                            },
                        ));
                    }
                }
            }
        }
        let intervals = 5;
        let rows = parallel(&jobs, |&(fluid, s)| run_helical(fluid, s, seeds, intervals));
        let mut csv = String::from(
            "openings,shape,openings_pct,point_s,fluid,period_s,measured,missing,\
             n_err_median,n_err_p95,m_err_median_pct,m_err_p95_pct,\
             yield_err_median_pct,yield_err_p95_pct\n",
        );
        for r in &rows {
            let s = r.setting;
            let o: Vec<String> = openings(&s).iter().map(|p| format!("{p:.1}")).collect();
            let _ = write!(
                csv,
                "{},{},{},{},{},{:.1},{},{}",
                s.openings,
                s.shape,
                o.join(" "),
                s.point_s,
                r.fluid,
                r.out.period_s,
                r.out.measured,
                r.out.missing
            );
            r.out.csv_errors(&mut csv);
        }
        std::fs::write(docs.join("sweep-helical.csv"), csv).expect("write docs/sweep-helical.csv");
        let chunks: Vec<&[HelicalRow]> = rows.chunks(HELICAL_FLUIDS.len()).collect();
        println!(
            "helical: {} settings x {} fluids x {seeds} seeds x {intervals} intervals",
            chunks.len(),
            HELICAL_FLUIDS.len()
        );
        // The setting is chosen over the fluids without a yield stress: no
        // setting of this family meets the targets on the Herschel–Bulkley
        // mud (its best is printed below, and charted with the rest).
        let chosen_over = |r: &&HelicalRow| !HELICAL_YIELD_FLUIDS.contains(&r.fluid);
        let cands: Vec<(f64, f64, usize)> = chunks
            .iter()
            .enumerate()
            .filter(|(_, c)| c[0].setting.openings >= MIN_OPENINGS_RECOMMENDED)
            .map(|(i, c)| {
                (
                    c.iter()
                        .filter(chosen_over)
                        .map(|r| r.out.period_s)
                        .fold(0.0, f64::max),
                    worst_of(
                        c.iter().filter(chosen_over).map(|r| &r.out),
                        &HELICAL_TARGETS,
                    ),
                    i,
                )
            })
            .collect();
        for fluid in HELICAL_YIELD_FLUIDS {
            let best = rows.iter().filter(|r| r.fluid == fluid).min_by(|a, b| {
                a.out
                    .worst(&HELICAL_TARGETS)
                    .total_cmp(&b.out.worst(&HELICAL_TARGETS))
            });
            if let Some(r) = best {
                println!(
                    "helical: best for {fluid}: {:?} (openings {:?}), interval {:.1} s, p95 n {:.4}, M {:.2} %, τy {:.2} %, worst p95/target {:.2}",
                    r.setting,
                    openings(&r.setting),
                    r.out.period_s,
                    r.out.errors[0].1,
                    r.out.errors[1].1,
                    r.out.errors[2].1,
                    r.out.worst(&HELICAL_TARGETS)
                );
            }
        }
        let mut highlight = Vec::new();
        match recommend(&cands) {
            Some((p, w, i)) => {
                highlight.extend(i * HELICAL_FLUIDS.len()..(i + 1) * HELICAL_FLUIDS.len());
                let s = chunks[i][0].setting;
                println!(
                    "helical: recommended {s:?} (openings {:?}), interval {p:.1} s, worst p95/target {w:.2}",
                    openings(&s)
                );
                for r in chunks[i] {
                    println!(
                        "  {:>16}: interval {:.1} s; p95 n {:.4}, M {:.2} %, τy {:.2} %",
                        r.fluid,
                        r.out.period_s,
                        r.out.errors[0].1,
                        r.out.errors[1].1,
                        r.out.errors[2].1
                    );
                }
            }
            None => println!("helical: no setting within {HEADROOM} of every target"),
        }
        let svg = chart(
            "Helical channel: 95th-percentile error against interval",
            &["n (absolute)", "M (%)", "τy (%)"],
            &HELICAL_FLUIDS,
            &rows.iter().map(|r| (r.fluid, &r.out)).collect::<Vec<_>>(),
            &HELICAL_TARGETS,
            &highlight,
        );
        std::fs::write(docs.join("sweep-helical.svg"), svg).expect("write docs/sweep-helical.svg");
        let d = HelicalConfig::default();
        for c in &chunks {
            let s = c[0].setting;
            if openings(&s) == d.sweep_openings_pct && s.point_s == d.point_s {
                for r in c.iter() {
                    println!(
                        "  default {:>16}: interval {:.1} s; p95 n {:.4}, M {:.2} %, τy {:.2} %, missing {}",
                        r.fluid,
                        r.out.period_s,
                        r.out.errors[0].1,
                        r.out.errors[1].1,
                        r.out.errors[2].1,
                        r.out.missing
                    );
                }
            }
        }
    }
    if only.is_empty() || only == "helical" || only == "helical-yield" {
        let placed = 5;
        let mut jobs = Vec::new();
        for &point_s in &YIELD_POINT_S {
            for fluid in HELICAL_YIELD_PLAN_FLUIDS {
                jobs.push((fluid, point_s));
            }
        }
        let rows = parallel(&jobs, |&(fluid, p)| {
            run_helical_yield(fluid, p, seeds, placed)
        });
        let d = HelicalConfig::default();
        let o: Vec<String> = d
            .yield_sweep_openings_pct
            .iter()
            .map(|p| format!("{p:.1}"))
            .collect();
        let mut csv = String::from(
            "yield_openings_pct,yield_point_s,fluid,switched,seeds,covered_n,covered_m,covered_yield,\
             yield_z_mean,yield_z_rms,period_s,measured,missing,n_err_median,n_err_p95,m_err_median_pct,m_err_p95_pct,\
             yield_err_median_pct,yield_err_p95_pct\n",
        );
        println!(
            "helical yield plan (openings {:?}): {} point lengths x {} muds x {seeds} seeds x {placed} placed intervals",
            d.yield_sweep_openings_pct,
            YIELD_POINT_S.len(),
            HELICAL_YIELD_PLAN_FLUIDS.len()
        );
        for r in &rows {
            let _ = write!(
                csv,
                "{},{},{},{},{seeds},{},{},{},{:.2},{:.2},{:.1},{},{}",
                o.join(" "),
                r.point_s,
                r.fluid,
                r.switched,
                r.covered[0],
                r.covered[1],
                r.covered[2],
                r.z_yield.0,
                r.z_yield.1,
                r.out.period_s,
                r.out.measured,
                r.out.missing
            );
            r.out.csv_errors(&mut csv);
            println!(
                "  {:>18}, {:>4} s points: switched {}/{seeds}, interval {:.1} s; p95 n {:.4}, M {:.2} %, τy {:.2} %, worst p95/target {:.2}, missing {}; 95 % intervals hold n {}, M {}, τy {} of {}; τy z mean {:.2}, RMS {:.2}",
                r.fluid,
                r.point_s,
                r.switched,
                r.out.period_s,
                r.out.errors[0].1,
                r.out.errors[1].1,
                r.out.errors[2].1,
                r.out.worst(&HELICAL_TARGETS),
                r.out.missing,
                r.covered[0],
                r.covered[1],
                r.covered[2],
                r.out.measured,
                r.z_yield.0,
                r.z_yield.1
            );
        }
        std::fs::write(docs.join("sweep-helical-yield.csv"), csv)
            .expect("write docs/sweep-helical-yield.csv");
        let cands: Vec<(f64, f64, usize)> = YIELD_POINT_S
            .iter()
            .enumerate()
            .map(|(i, &p)| {
                let of_p = || rows.iter().filter(move |r| r.point_s == p);
                (
                    of_p().map(|r| r.out.period_s).fold(0.0, f64::max),
                    worst_of(of_p().map(|r| &r.out), &HELICAL_TARGETS),
                    i,
                )
            })
            .collect();
        match recommend(&cands) {
            Some((p, w, i)) => println!(
                "helical yield plan: recommended {} s points, interval {p:.1} s, worst p95/target {w:.2} (the default is {} s)",
                YIELD_POINT_S[i], d.yield_point_s
            ),
            None => println!("helical yield plan: no point length within {HEADROOM} of every target"),
        }
    }
    println!("sweep took {:.0} s", t0.elapsed().as_secs_f64());
}

/// One panel per error, x the period (linear), y the error (log), one colour
/// per fluid; each fluid's curve is its Pareto front (the least error reached
/// at or below each period). Settings with a missing value are hollow. The
/// dashed line is the target; black rings mark the recommended setting.
fn chart<const K: usize>(
    title: &str,
    panels: &[&str],
    fluids: &[&str],
    outcomes: &[(&str, &Outcome<K>)],
    targets: &[f64; K],
    highlight: &[usize],
) -> String {
    // (fluid, period, every value given, p95 of each error)
    let points: Vec<(&str, f64, bool, [f64; K])> = outcomes
        .iter()
        .map(|(f, o)| (*f, o.period_s, o.missing == 0, o.errors.map(|e| e.1)))
        .collect();
    let (pw, ph, m) = (420.0, 300.0, 60.0);
    let cols = 2usize;
    let rows = panels.len().div_ceil(cols);
    let (w, h) = (cols as f64 * pw, rows as f64 * ph + 76.0);
    let colours = [
        "#1b9e77", "#d95f02", "#7570b3", "#e7298a", "#66a61e", "#a6761d",
    ];
    // The legend: one entry per fluid and the ring, spread over the width.
    let legend_step = ((w - 40.0) / (fluids.len() + 1) as f64).min(150.0);
    let pmax = points
        .iter()
        .map(|p| p.1)
        .filter(|p| p.is_finite())
        .fold(0.0, f64::max)
        * 1.05;
    let mut s = String::new();
    svg::page(&mut s, w, h, 11.0, title);
    for (k, fluid) in fluids.iter().enumerate() {
        let lx = 20.0 + legend_step * k as f64;
        let _ = writeln!(
            s,
            r#"<circle cx="{lx}" cy="42" r="5" fill="{}"/><text x="{}" y="46">{fluid}</text>"#,
            colours[k],
            lx + 9.0
        );
    }
    let lx = 20.0 + legend_step * fluids.len() as f64;
    let _ = writeln!(
        s,
        r#"<circle cx="{lx}" cy="42" r="6" fill="none" stroke="black" stroke-width="1.5"/><text x="{}" y="46">recommended</text>"#,
        lx + 9.0
    );
    let _ = writeln!(
        s,
        r##"<text x="20" y="64" fill="#555">hollow: some measurement of the setting gave no value · line: the least error reached by that period · dashed: the target</text>"##
    );
    for (pi, panel) in panels.iter().enumerate() {
        let ox = (pi % cols) as f64 * pw;
        let oy = 76.0 + (pi / cols) as f64 * ph;
        let vals: Vec<f64> = points
            .iter()
            .map(|p| p.3[pi])
            .filter(|v| v.is_finite() && *v > 0.0)
            .collect();
        let lo = vals
            .iter()
            .copied()
            .fold(f64::INFINITY, f64::min)
            .min(targets[pi]);
        let hi = vals.iter().copied().fold(0.0, f64::max).max(targets[pi]);
        let (e0, e1) = svg::decades(lo, hi);
        let x = |p: f64| ox + m + p / pmax * (pw - 1.5 * m);
        let y = |e: f64| {
            oy + ph - m - (e.max(1e-12).log10().clamp(e0, e1) - e0) / (e1 - e0) * (ph - 1.6 * m)
        };
        svg::log_panel(&mut s, panel, ox, oy, pw, m, (e0, e1), y);
        let step = if pmax > 600.0 {
            200.0
        } else if pmax > 300.0 {
            100.0
        } else {
            50.0
        };
        let mut t = 0.0;
        while t <= pmax {
            let px = x(t);
            let _ = writeln!(
                s,
                r##"<line x1="{px}" y1="{}" x2="{px}" y2="{}" stroke="#eee"/><text x="{px}" y="{}" text-anchor="middle">{t}</text>"##,
                oy + 0.6 * m,
                oy + ph - m,
                oy + ph - m + 14.0
            );
            t += step;
        }
        let _ = writeln!(
            s,
            r#"<text x="{}" y="{}" text-anchor="middle">period (s)</text>"#,
            ox + pw / 2.0,
            oy + ph - m + 30.0
        );
        let ty = y(targets[pi]);
        let _ = writeln!(
            s,
            r##"<line x1="{}" y1="{ty}" x2="{}" y2="{ty}" stroke="#999" stroke-dasharray="4 3"/>"##,
            ox + m,
            ox + pw - 0.5 * m
        );
        for (k, fluid) in fluids.iter().enumerate() {
            let mut mine: Vec<(f64, f64, bool)> = points
                .iter()
                .filter(|p| p.0 == *fluid && p.1.is_finite())
                .map(|p| (p.1, p.3[pi], p.2))
                .collect();
            mine.sort_by(|a, b| a.0.total_cmp(&b.0));
            for &(p, e, complete) in &mine {
                let fill = if complete { colours[k] } else { "none" };
                let _ = writeln!(
                    s,
                    r#"<circle cx="{:.1}" cy="{:.1}" r="3" fill="{fill}" stroke="{}" fill-opacity="0.5"/>"#,
                    x(p),
                    y(e),
                    colours[k]
                );
            }
            for &i in highlight.iter().filter(|&&i| points[i].0 == *fluid) {
                let _ = writeln!(
                    s,
                    r#"<circle cx="{:.1}" cy="{:.1}" r="6" fill="none" stroke="black" stroke-width="1.5"/>"#,
                    x(points[i].1),
                    y(points[i].3[pi])
                );
            }
            // Pareto front over complete settings.
            let mut best = f64::INFINITY;
            let mut path = String::new();
            for &(p, e, complete) in &mine {
                if complete && e.is_finite() && e < best {
                    best = e;
                    let _ = write!(
                        path,
                        "{}{:.1},{:.1} ",
                        if path.is_empty() { "M" } else { "L" },
                        x(p),
                        y(e)
                    );
                }
            }
            if !path.is_empty() {
                let _ = writeln!(
                    s,
                    r#"<path d="{path}" fill="none" stroke="{}" stroke-width="1.8"/>"#,
                    colours[k]
                );
            }
        }
    }
    s.push_str("</svg>\n");
    s
}
