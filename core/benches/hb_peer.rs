//! Our Marsh-tube Herschel–Bulkley fit (`tube_fit::fit`: the exact laminar
//! tube law, the kinetic-energy coefficient as a nuisance parameter with its
//! prior, model choice by nested tests) against a published peer method
//! (`benches/peer`: Rabinowitsch–Mooney wall rates from a quadratic in
//! log–log, then Mullineux's 2008 least squares), on the same data.
//!
//! Data: six fluids (τy 2–20 Pa, n 0.4–1, K 0.05–1 Pa·sⁿ, one of them
//! Bingham) through a 4 mm × 2 m tube, 4, 5 or 8 steps with wall stresses
//! geometric over 1.25–5 τy. Flows from the closed-form tube law (written
//! out here, independently of `tube_fit`), Δp with the kinetic-energy loss
//! `k ρ v̄²/2` added (`k` 1.1, ρ 1200 kg/m³). Each setting exactly, and with
//! 0.1 % Gaussian relative noise on Q and Δp for `SEEDS` seeds (splitmix64
//! and Box–Muller, below). Our fit is told that noise (the steps' standard
//! errors) and the KE prior `k` 1.1 ± 0.05 of the tube_fit tests; the peer
//! gets `τ_w` from Δp less the nominal KE loss at the measured flow, and
//! `γ̇_a = 32Q/(πd³)`, as a practitioner would compute them.
//!
//! Measured, per method, fluid, steps and noise: the 95th percentile of the
//! absolute errors of τy (%), n and the apparent viscosity at 511 s⁻¹ (%),
//! over the fits that gave a value, and the median time of one fit (the
//! conversion from Q and Δp included), each data set fitted `TIMING_REPS`
//! times, the two methods interleaved. Our fit counts as giving a value when
//! it chooses a model, and its value is the chosen model's; the
//! Herschel–Bulkley candidate alone is a third row ("tube_fit HB
//! candidate"), to tell the fit from the model choice.
//!
//! Writes `docs/hb-peer.csv` (a row per method, fluid, steps and noise, and
//! rows of fluid `all` pooling the six fluids' fits: their errors' p95, and
//! the mean of the fluids' median times) and the chart `docs/hb-peer.svg` of
//! the pooled rows.
//!
//! `cargo bench -p rheo-core --bench hb_peer` (about a minute on 2 cores);
//! `HB_PEER_SEEDS=20` for a quick look.

// The peer's `#[cfg(test)]` module compiles here without its `#[test]`
// functions (no test harness), leaving its `use super::*` unused; its tests
// run from tests/peer.rs.
#[allow(unused_imports)]
mod peer;
mod svg;

use rheo_core::rheology::{FlowCurveSetup, StepMeans, TubeGeometry};
use rheo_core::tube_fit::{self, Model};
use std::f64::consts::PI;
use std::fmt::Write as _;
use std::hint::black_box;
use std::time::Instant;

const TUBE: TubeGeometry = TubeGeometry {
    diameter_m: 0.004,
    length_m: 2.0,
};
const DENSITY_KG_M3: f64 = 1200.0;
/// Kinetic-energy coefficient of the synthetic data, and the nominal one
/// both methods are given.
const KE_K: f64 = 1.1;
/// Relative standard deviation of the noise on Q and on Δp.
const NOISE_REL: f64 = 1e-3;
const STEPS: [usize; 3] = [4, 5, 8];
const RATE_1_S: f64 = 511.0;
/// Each data set is fitted this many times for the timing.
const TIMING_REPS: usize = 10;

#[derive(Clone, Copy)]
struct Fluid {
    name: &'static str,
    ty: f64,
    k: f64,
    n: f64,
}

const FLUIDS: [Fluid; 6] = [
    Fluid {
        name: "ty2-k1-n0.4",
        ty: 2.0,
        k: 1.0,
        n: 0.4,
    },
    Fluid {
        name: "ty5-k0.3-n0.6",
        ty: 5.0,
        k: 0.3,
        n: 0.6,
    },
    Fluid {
        name: "ty10-k0.5-n0.5",
        ty: 10.0,
        k: 0.5,
        n: 0.5,
    },
    Fluid {
        name: "ty15-k0.1-n0.8",
        ty: 15.0,
        k: 0.1,
        n: 0.8,
    },
    Fluid {
        name: "ty20-k0.05-n0.9",
        ty: 20.0,
        k: 0.05,
        n: 0.9,
    },
    Fluid {
        name: "bingham-ty8-k0.05",
        ty: 8.0,
        k: 0.05,
        n: 1.0,
    },
];

const METHODS: [&str; 3] = ["tube_fit", "tube_fit HB candidate", "peer"];

impl Fluid {
    /// Apparent viscosity `(τy + K γ̇ⁿ)/γ̇`.
    fn viscosity_pa_s(&self, rate: f64) -> f64 {
        (self.ty + self.k * rate.powf(self.n)) / rate
    }

    /// Flow at wall stress `tw` from the closed-form tube law (DEVICES.md §1).
    fn flow_m3_s(&self, tw: f64) -> f64 {
        if tw <= self.ty {
            return 0.0;
        }
        let r = TUBE.diameter_m / 2.0;
        let m = 1.0 / self.n;
        let e = tw - self.ty;
        PI * r.powi(3) * e.powf(1.0 + m) / (self.k.powf(m) * tw.powi(3))
            * (e * e / (3.0 + m) + 2.0 * self.ty * e / (2.0 + m) + self.ty * self.ty / (1.0 + m))
    }

    /// True wall shear rate at wall stress `tw`.
    fn wall_rate_1_s(&self, tw: f64) -> f64 {
        ((tw - self.ty) / self.k).powf(1.0 / self.n)
    }

    /// `steps` wall stresses geometric over 1.25–5 τy.
    fn wall_stresses(&self, steps: usize) -> Vec<f64> {
        let (t0, t1) = (1.25 * self.ty, 5.0 * self.ty);
        (0..steps)
            .map(|i| t0 * (t1 / t0).powf(i as f64 / (steps - 1) as f64))
            .collect()
    }

    /// Exact `(Q, Δp)` of the steps, Δp with the KE loss.
    fn exact_steps(&self, steps: usize) -> Vec<(f64, f64)> {
        self.wall_stresses(steps)
            .into_iter()
            .map(|tw| {
                let q = self.flow_m3_s(tw);
                let dp = 4.0 * TUBE.length_m * tw / TUBE.diameter_m
                    + TUBE.kinetic_energy_pa(KE_K, DENSITY_KG_M3, q);
                (q, dp)
            })
            .collect()
    }
}

/// splitmix64 (Steele, Lea and Flood 2014) with Box–Muller normals.
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in (0, 1].
    fn uniform(&mut self) -> f64 {
        ((self.next_u64() >> 11) + 1) as f64 / (1u64 << 53) as f64
    }

    /// Standard normal (Box–Muller, one of the pair).
    fn normal(&mut self) -> f64 {
        let (u1, u2) = (self.uniform(), self.uniform());
        (-2.0 * u1.ln()).sqrt() * (2.0 * PI * u2).cos()
    }
}

/// The setup of the tube_fit tests: KE prior 1.1 ± 0.05, ρ 1200 ± 1, no
/// type-B inputs, the noise known.
fn setup() -> FlowCurveSetup {
    FlowCurveSetup {
        tube: TUBE,
        density_kg_m3: DENSITY_KG_M3,
        density_std_kg_m3: 1.0,
        entrance_loss_k: KE_K,
        entrance_loss_k_std: 0.05,
        tube_constant_rel_std: 0.0,
        dp_gain_rel_std: 0.0,
        dp_zero_std_pa: 0.0,
        flow_gain_rel_std: 0.0,
        flow_zero_std_m3_s: 0.0,
        reference_shear_rate_1_s: RATE_1_S,
        max_n_std: 0.05,
        yield_floor_pa: 0.0,
        noise_known: true,
    }
}

/// τy, n, apparent viscosity at 511 s⁻¹.
type Values = [f64; 3];

/// One data set: the measured `(Q, Δp)` and the steps our fit takes.
struct DataSet {
    q_dp: Vec<(f64, f64)>,
    steps: Vec<StepMeans>,
}

fn data_set(exact: &[(f64, f64)], noise: f64, rng: &mut Rng) -> DataSet {
    let q_dp: Vec<(f64, f64)> = exact
        .iter()
        .map(|&(q, dp)| {
            if noise == 0.0 {
                (q, dp)
            } else {
                (
                    q * (1.0 + noise * rng.normal()),
                    dp * (1.0 + noise * rng.normal()),
                )
            }
        })
        .collect();
    let steps = q_dp
        .iter()
        .map(|&(q, dp)| StepMeans {
            flow_m3_s: q,
            flow_sem_m3_s: noise * q,
            dp_pa: dp,
            dp_sem_pa: noise * dp,
        })
        .collect();
    DataSet { q_dp, steps }
}

/// The peer on measured steps: `τ_w` from Δp less the nominal KE loss,
/// `γ̇_a` from Q.
fn peer_fit(q_dp: &[(f64, f64)]) -> Option<peer::PeerFit> {
    let mut tau = Vec::with_capacity(q_dp.len());
    let mut rate = Vec::with_capacity(q_dp.len());
    for &(q, dp) in q_dp {
        let ke = TUBE.kinetic_energy_pa(KE_K, DENSITY_KG_M3, q);
        tau.push(TUBE.wall_shear_stress_pa(dp - ke));
        rate.push(TUBE.apparent_shear_rate_1_s(q));
    }
    peer::fit_pipe_steps(&tau, &rate)
}

fn peer_values(f: &peer::PeerFit) -> Values {
    [
        f.yield_stress_pa,
        f.flow_behaviour_n,
        f.viscosity_pa_s(RATE_1_S),
    ]
}

fn model_values(f: &tube_fit::ModelFit) -> Values {
    [
        f.yield_stress_pa(),
        f.flow_behaviour_n(),
        f.viscosity_pa_s(RATE_1_S),
    ]
}

/// Errors against the fluid: τy %, n absolute, μ511 %.
fn errors(f: &Fluid, v: Values) -> Values {
    [
        100.0 * (v[0] / f.ty - 1.0),
        v[1] - f.n,
        100.0 * (v[2] / f.viscosity_pa_s(RATE_1_S) - 1.0),
    ]
}

/// 95th percentile (nearest rank) of absolute values.
fn p95(v: &[f64]) -> f64 {
    let mut a: Vec<f64> = v.iter().map(|x| x.abs()).collect();
    if a.is_empty() {
        return f64::NAN;
    }
    a.sort_by(f64::total_cmp);
    a[((0.95 * a.len() as f64).ceil() as usize).clamp(1, a.len()) - 1]
}

fn median(v: &[f64]) -> f64 {
    let mut a = v.to_vec();
    if a.is_empty() {
        return f64::NAN;
    }
    a.sort_by(f64::total_cmp);
    a[a.len() / 2]
}

/// One method on one setting: errors of the fits that gave a value, times.
struct Cell {
    datasets: usize,
    errs: [Vec<f64>; 3],
    times_us: Vec<f64>,
    /// Pooled cells: the median time of each merged cell.
    merged_medians_us: Vec<f64>,
    /// Models our fit chose (None: no model claimed).
    models: Vec<Option<Model>>,
    /// Our fit's 95 % intervals of τy and of μ511 that hold the truth, and
    /// how many intervals were given (noisy data only).
    covered: [usize; 2],
    intervals: [usize; 2],
}

impl Cell {
    fn new() -> Self {
        Cell {
            datasets: 0,
            errs: std::array::from_fn(|_| Vec::new()),
            times_us: Vec::new(),
            merged_medians_us: Vec::new(),
            models: Vec::new(),
            covered: [0; 2],
            intervals: [0; 2],
        }
    }

    /// Share of the 95 % intervals holding the truth, as text ("" if none).
    fn coverage(&self, j: usize) -> String {
        if self.intervals[j] == 0 {
            return String::new();
        }
        format!("{:.3}", self.covered[j] as f64 / self.intervals[j] as f64)
    }

    fn push(&mut self, e: Option<Values>) {
        self.datasets += 1;
        if let Some(e) = e {
            for (v, x) in self.errs.iter_mut().zip(e) {
                v.push(x);
            }
        }
    }

    /// Time per fit, µs: the median; for a pooled cell, the mean of the
    /// merged cells' medians (pooled over the fluids the times are bimodal,
    /// and a pooled median would fall between the modes).
    fn time_us(&self) -> f64 {
        if self.merged_medians_us.is_empty() {
            median(&self.times_us)
        } else {
            self.merged_medians_us.iter().sum::<f64>() / self.merged_medians_us.len() as f64
        }
    }

    fn fits(&self) -> usize {
        self.errs[0].len()
    }

    fn merge(&mut self, other: &Cell) {
        self.datasets += other.datasets;
        for (a, b) in self.errs.iter_mut().zip(&other.errs) {
            a.extend(b);
        }
        self.times_us.extend(&other.times_us);
        self.merged_medians_us.push(median(&other.times_us));
        self.models.extend(&other.models);
        for j in 0..2 {
            self.covered[j] += other.covered[j];
            self.intervals[j] += other.intervals[j];
        }
    }

    fn models_summary(&self) -> String {
        let mut parts = Vec::new();
        for (label, m) in [
            ("N", Some(Model::Newtonian)),
            ("PL", Some(Model::PowerLaw)),
            ("Bi", Some(Model::Bingham)),
            ("HB", Some(Model::HerschelBulkley)),
            ("none", None),
        ] {
            let c = self.models.iter().filter(|&&x| x == m).count();
            if c > 0 {
                parts.push(format!("{label} {c}"));
            }
        }
        parts.join(" / ")
    }
}

/// `(method, fluid, steps, noisy)` and its cell.
struct Row {
    method: &'static str,
    fluid: &'static str,
    steps: usize,
    noisy: bool,
    cell: Cell,
}

fn timed_us<T>(f: impl FnOnce() -> T) -> (T, f64) {
    let t0 = Instant::now();
    let r = black_box(f());
    (r, t0.elapsed().as_secs_f64() * 1e6)
}

fn run_setting(fluid: &Fluid, steps: usize, noisy: bool, seeds: u64) -> [Cell; 3] {
    let setup = setup();
    let exact = fluid.exact_steps(steps);
    let mut cells = [Cell::new(), Cell::new(), Cell::new()];
    let sets = if noisy { seeds } else { 1 };
    // Exact data: one set, fitted as many times as a noisy setting's sets.
    let reps = if noisy {
        TIMING_REPS
    } else {
        TIMING_REPS * seeds as usize
    };
    for seed in 0..sets {
        let mut rng = Rng(0x5eed_0000 + 7919 * seed + 104_729 * steps as u64);
        let ds = data_set(&exact, if noisy { NOISE_REL } else { 0.0 }, &mut rng);
        let mut ours = None;
        let mut theirs = None;
        for _ in 0..reps {
            let (f, t) = timed_us(|| tube_fit::fit(black_box(&ds.steps), black_box(&setup)));
            cells[0].times_us.push(t);
            cells[1].times_us.push(t);
            ours = f;
            let (p, t) = timed_us(|| peer_fit(black_box(&ds.q_dp)));
            cells[2].times_us.push(t);
            theirs = p;
        }
        cells[0].models.push(ours.as_ref().and_then(|f| f.model));
        if let Some(f) = ours.as_ref().filter(|f| noisy && f.model.is_some()) {
            if let Some((lo, hi)) = f.yield_stress_ci95(0.0) {
                cells[0].intervals[0] += 1;
                cells[0].covered[0] += usize::from(lo <= fluid.ty && fluid.ty <= hi);
            }
            let (v, u) = f.viscosity_at(RATE_1_S);
            if u.is_finite() {
                let truth = fluid.viscosity_pa_s(RATE_1_S);
                cells[0].intervals[1] += 1;
                cells[0].covered[1] += usize::from((v - truth).abs() <= f.coverage_95 * u);
            }
        }
        cells[0].push(
            ours.as_ref()
                .filter(|f| f.model.is_some())
                .map(|f| errors(fluid, model_values(&f.fit))),
        );
        cells[1].push(
            ours.as_ref()
                .and_then(|f| {
                    f.candidates
                        .iter()
                        .find(|c| c.model == Model::HerschelBulkley)
                })
                .map(|c| errors(fluid, model_values(c))),
        );
        cells[2].push(theirs.as_ref().map(|p| errors(fluid, peer_values(p))));
    }
    cells
}

fn main() {
    let seeds: u64 = std::env::var("HB_PEER_SEEDS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(200);
    let docs = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs");
    let t0 = Instant::now();

    // What the peer's stage 1 gets wrong on exact data: the corrected wall
    // rate against the true one, step by step (0: nearest the yield stress).
    println!("peer stage 1 on exact data: wall-rate relative error per step (first = nearest τy)");
    for f in &FLUIDS {
        for &steps in &STEPS {
            let q_dp = f.exact_steps(steps);
            let tws = f.wall_stresses(steps);
            let rates: Vec<f64> = q_dp
                .iter()
                .map(|&(q, _)| TUBE.apparent_shear_rate_1_s(q))
                .collect();
            let Some((wall, _)) = peer::rabinowitsch_wall_rates(&tws, &rates) else {
                println!("  {:>18} {steps} steps: no stage-1 result", f.name);
                continue;
            };
            let errs: Vec<String> = wall
                .iter()
                .zip(&tws)
                .map(|(w, &tw)| format!("{:+.1}%", 100.0 * (w / f.wall_rate_1_s(tw) - 1.0)))
                .collect();
            // n' from γ̇_w/γ̇_a = (3n'+1)/(4n'): the quadratic's, and the true
            // local slope d ln τ_w / d ln γ̇_a, at the first step.
            let n_prime = |ratio: f64| 1.0 / (4.0 * ratio - 3.0);
            let stage2 = peer::fit_rheogram(&wall, &tws).map_or("no fit".into(), |p| {
                format!(
                    "τy {:.2} Pa (true {}), n {:.3} (true {})",
                    p.yield_stress_pa, f.ty, p.flow_behaviour_n, f.n
                )
            });
            println!(
                "  {:>18} {steps} steps: {}; first step n' {:.3} (true {:.3}); {stage2}",
                f.name,
                errs.join(" "),
                n_prime(wall[0] / rates[0]),
                n_prime(f.wall_rate_1_s(tws[0]) / rates[0])
            );
        }
    }

    let mut rows: Vec<Row> = Vec::new();
    for noisy in [false, true] {
        for &steps in &STEPS {
            for f in &FLUIDS {
                let cells = run_setting(f, steps, noisy, seeds);
                for (method, cell) in METHODS.iter().zip(cells) {
                    rows.push(Row {
                        method,
                        fluid: f.name,
                        steps,
                        noisy,
                        cell,
                    });
                }
            }
        }
    }
    // Pooled over the fluids: what the chart shows.
    let mut pooled: Vec<Row> = Vec::new();
    for noisy in [false, true] {
        for &steps in &STEPS {
            for method in METHODS {
                let mut cell = Cell::new();
                for r in rows
                    .iter()
                    .filter(|r| r.method == method && r.steps == steps && r.noisy == noisy)
                {
                    cell.merge(&r.cell);
                }
                pooled.push(Row {
                    method,
                    fluid: "all",
                    steps,
                    noisy,
                    cell,
                });
            }
        }
    }

    let mut csv = String::from(
        "method,fluid,steps,noise,tau_y_err_p95_pct,n_err_p95,mu511_err_p95_pct,time_median_us,\
         datasets,fits,models,tau_y_ci95_coverage,mu511_ci95_coverage\n",
    );
    for r in rows.iter().chain(&pooled) {
        let c = &r.cell;
        let _ = writeln!(
            csv,
            "{},{},{},{},{:.3e},{:.3e},{:.3e},{:.2},{},{},{},{},{}",
            r.method,
            r.fluid,
            r.steps,
            if r.noisy { "0.1%" } else { "exact" },
            p95(&c.errs[0]),
            p95(&c.errs[1]),
            p95(&c.errs[2]),
            c.time_us(),
            c.datasets,
            c.fits(),
            c.models_summary(),
            c.coverage(0),
            c.coverage(1)
        );
    }
    std::fs::create_dir_all(&docs).expect("docs/");
    std::fs::write(docs.join("hb-peer.csv"), &csv).expect("write docs/hb-peer.csv");
    std::fs::write(docs.join("hb-peer.svg"), chart(&pooled)).expect("write docs/hb-peer.svg");
    println!(
        "\n{:<22} {:>18} {:>5} {:>5} | {:>10} {:>9} {:>10} | {:>9} | {:>9} | models",
        "method", "fluid", "steps", "noise", "τy p95 %", "n p95", "μ511 p95 %", "time µs", "fits"
    );
    for r in rows.iter().chain(&pooled) {
        let c = &r.cell;
        println!(
            "{:<22} {:>18} {:>5} {:>5} | {:>10.4} {:>9.5} {:>10.4} | {:>9.2} | {:>4}/{:<4} | {:>5} {:>5} | {}",
            r.method,
            r.fluid,
            r.steps,
            if r.noisy { "0.1%" } else { "exact" },
            p95(&c.errs[0]),
            p95(&c.errs[1]),
            p95(&c.errs[2]),
            c.time_us(),
            c.fits(),
            c.datasets,
            c.coverage(0),
            c.coverage(1),
            c.models_summary()
        );
    }
    println!(
        "\n{} fluids x {} step counts x (exact + {seeds} seeds), {TIMING_REPS} timed fits each; took {:.0} s",
        FLUIDS.len(),
        STEPS.len(),
        t0.elapsed().as_secs_f64()
    );
}

/// Two panels (p95 |error| of μ511, of τy) against the median time per fit,
/// both log axes; one colour per method, filled circles for the noisy data,
/// hollow squares for the exact data, each marker labelled with its steps.
fn chart(pooled: &[Row]) -> String {
    let (pw, ph, m) = (420.0, 340.0, 60.0);
    let panels = [
        ("viscosity at 511 1/s: p95 |error| (%)", 2usize),
        ("yield stress: p95 |error| (%)", 0usize),
    ];
    let (w, h) = (panels.len() as f64 * pw, ph + 86.0);
    let colour = |method: &str| match method {
        "tube_fit" => "#1b9e77",
        "tube_fit HB candidate" => "#7570b3",
        _ => "#d95f02",
    };
    let charted = ["tube_fit", "peer"];
    let pts: Vec<&Row> = pooled
        .iter()
        .filter(|r| charted.contains(&r.method))
        .collect();
    let times: Vec<f64> = pts.iter().map(|r| r.cell.time_us()).collect();
    let (t0, t1) = (
        times.iter().copied().fold(f64::INFINITY, f64::min),
        times.iter().copied().fold(0.0, f64::max),
    );
    let (x0, x1) = svg::decades(t0, t1);
    // Errors below this (ours on exact data: ~1e-13 %) are drawn on the
    // floor of the axis.
    let floor = 1e-3;
    let mut s = String::new();
    svg::page(
        &mut s,
        w,
        h,
        11.0,
        "Herschel–Bulkley tube fit against the peer: 95th-percentile error against time per fit",
    );
    for (k, method) in charted.iter().enumerate() {
        let lx = 20.0 + 150.0 * k as f64;
        let _ = writeln!(
            s,
            r#"<circle cx="{lx}" cy="42" r="5" fill="{}"/><text x="{}" y="46">{method}</text>"#,
            colour(method),
            lx + 9.0
        );
    }
    let _ = writeln!(
        s,
        r##"<text x="20" y="62" fill="#555">filled circles: 0.1 % noise on Q and Δp · hollow squares: exact data · label: steps · six fluids pooled</text>"##
    );
    let _ = writeln!(
        s,
        r##"<text x="20" y="76" fill="#555">time: mean of the fluids' median times · errors under 1e-3 % (tube_fit on exact data, ~1e-13 %) drawn at 1e-3</text>"##
    );
    for (pi, (panel, e)) in panels.iter().enumerate() {
        let ox = pi as f64 * pw;
        let oy = 86.0;
        let vals: Vec<f64> = pts
            .iter()
            .map(|r| p95(&r.cell.errs[*e]).max(floor))
            .collect();
        let lo = vals.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = vals.iter().copied().fold(0.0, f64::max);
        let (e0, e1) = svg::decades(lo, hi);
        let x = |t: f64| ox + m + (t.log10().clamp(x0, x1) - x0) / (x1 - x0) * (pw - 1.5 * m);
        let y = |v: f64| {
            oy + ph - m - (v.max(floor).log10().clamp(e0, e1) - e0) / (e1 - e0) * (ph - 1.6 * m)
        };
        svg::log_panel(&mut s, panel, ox, oy, pw, m, (e0, e1), y);
        for k in (x0 as i32)..=(x1 as i32) {
            let px = x(10f64.powi(k));
            let _ = writeln!(
                s,
                r##"<line x1="{px}" y1="{}" x2="{px}" y2="{}" stroke="#eee"/><text x="{px}" y="{}" text-anchor="middle">{}</text>"##,
                oy + 0.6 * m,
                oy + ph - m,
                oy + ph - m + 14.0,
                10f64.powi(k)
            );
        }
        let _ = writeln!(
            s,
            r#"<text x="{}" y="{}" text-anchor="middle">median time per fit (µs)</text>"#,
            ox + pw / 2.0,
            oy + ph - m + 30.0
        );
        for (r, &t) in pts.iter().zip(&times) {
            let (px, py) = (x(t), y(p95(&r.cell.errs[*e])));
            let c = colour(r.method);
            let tip = format!(
                "{} {} steps {}: p95 {:.3e} %, {:.1} µs, {}/{} fits",
                r.method,
                r.steps,
                if r.noisy { "0.1 % noise" } else { "exact" },
                p95(&r.cell.errs[*e]),
                t,
                r.cell.fits(),
                r.cell.datasets
            );
            if r.noisy {
                let _ = writeln!(
                    s,
                    r#"<circle cx="{px:.1}" cy="{py:.1}" r="5" fill="{c}" fill-opacity="0.8"><title>{tip}</title></circle>"#
                );
            } else {
                let _ = writeln!(
                    s,
                    r#"<rect x="{:.1}" y="{:.1}" width="9" height="9" fill="none" stroke="{c}" stroke-width="1.5"><title>{tip}</title></rect>"#,
                    px - 4.5,
                    py - 4.5
                );
            }
            let _ = writeln!(
                s,
                r#"<text x="{:.1}" y="{:.1}" fill="{c}">{}</text>"#,
                px + 7.0,
                py - 5.0,
                r.steps
            );
        }
    }
    s.push_str("</svg>\n");
    s
}
