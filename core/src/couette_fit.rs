//! The concentric-cylinder station's two flow curves (report §2.2: "two
//! independent opportunities for real-time measurement of the viscosity")
//! and what the station makes of them: one from the torques of a speed
//! sweep, one from the axial points of a flow sweep, a test of their
//! agreement, and a combined flow curve when they agree.
//!
//! Owns the fits, the agreement statistic, the points a fit may not use and
//! the combined value. Pure; no state. The relations it inverts are
//! [`crate::couette`]'s decoupled ones, whose approximation it accounts for
//! point by point.
//!
//! - **The laws and their choice** as the stations': Newtonian, power law,
//!   Bingham, Herschel–Bulkley, parameters `[τy, ln K, n]`, the simplest law
//!   no richer one beats at 1 % ([`crate::tube_fit`]'s nested tests), with
//!   the noise known (every point comes with its σ).
//! - **Residuals** in the variable that needs no inversion: a torque point's
//!   in angular speed (`ω(T)` is an integral; `T(ω)` a root), an axial
//!   point's in flux. Each point's σ is its effective variance: its own
//!   measured σ and the other variable's σ through the law's slope, with
//!   the slopes of a first (Newtonian) fit, then again with those of each
//!   law's own fit.
//! - **Dropped points.** A point taken while the cylinder turns whose
//!   Taylor number is above 80 % of the critical one (vortices add torque
//!   no laminar law has: `taylor_vortices`), an axial point whose Reynolds
//!   number is above 2000 (`turbulent`), and any point taken with both
//!   flows on whose coupling bound is above
//!   [`crate::couette::MAX_COUPLING_BOUND`]. The counts are reported.
//! - **Coupling as a systematic.** The largest coupling bound of the
//!   points a fit used, as a relative error of the stress, is its
//!   `coupling_bound`. Every point shares its sign, so it enters the
//!   viscosity's σ (and the agreement's covariance) at its full size, in
//!   quadrature with the statistical part, not divided down by the number
//!   of points. It is 0 for the default sweeps, which take each flow
//!   alone.
//! - **Agreement.** At `k` shear rates log-spaced across the rates both
//!   fits measured (`k` the larger of their parameter counts, so the
//!   covariance of the difference is full rank; `k = 1` at the geometric
//!   middle when the common range is under a factor 1.5 or empty), the
//!   difference of the two fits' `ln τ` and its covariance (the two fits
//!   are independent: their data are) give `χ² = dᵀ S⁻¹ d` with `k`
//!   degrees of freedom. They agree when its p-value is at least
//!   [`AGREEMENT_LEVEL`]. A covariance that cannot be inverted (a law the
//!   data cannot fix) gives no statistic: the torque's value (else the
//!   flux's) is given, flagged `methods_unchecked`.
//! - **Combined.** When they agree, one law is fitted to both sets of
//!   points at once (chosen by the same rule), with Mooney's wall-slip
//!   coefficient free: the two flows feel slip by different amounts, so
//!   together they tell it from the viscosity (`wall_slip` beyond 3σ of
//!   none); its viscosity at the reference shear rate is the station's
//!   value, its σ with each side's calibration by the fit's response. When they disagree
//!   nothing is combined and no viscosity is given (`methods_disagree`):
//!   wall slip buys speed and flux by different amounts, a settling mud
//!   changes between the sweeps, gas changes the flux a meter reads; any
//!   of them makes one of the two wrong, and which one is not known.

use crate::couette::{self, Annulus, Law, CRITICAL_TAYLOR_NUMBER, MAX_COUPLING_BOUND};
use crate::levmar::{self, quad, LeastSquares};
use crate::record::Flag;
use crate::stats;
use crate::tube_fit::{self, Candidate, Model, I_LNK, I_N, I_TY, MISFIT_LEVEL, N_RANGE, P};

/// The fits agree when the p-value of their difference is at least this.
pub const AGREEMENT_LEVEL: f64 = 0.01;

/// Fewer points than this on a side: that side gives no fit.
pub const MIN_POINTS: usize = 3;

/// Fraction of the critical Taylor number above which a torque point is
/// dropped.
const TAYLOR_MARGIN: f64 = 0.8;

/// One point of the speed sweep.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TorquePoint {
    /// The motor's measured speed, rad/s.
    pub omega_rad_s: f64,
    /// Its standard uncertainty, rad/s.
    pub omega_std_rad_s: f64,
    /// The torque on the inner cylinder (the transducer's reading less its
    /// zero), N·m.
    pub torque_n_m: f64,
    /// Its standard uncertainty, N·m.
    pub torque_std_n_m: f64,
    /// The axial gradient `−dp/dz` while the point was taken, Pa/m.
    pub gradient_pa_m: f64,
}

/// One point of the flow sweep.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxialPoint {
    /// `−dp/dz` from the inlet and outlet gauges, Pa/m.
    pub gradient_pa_m: f64,
    /// Its standard uncertainty, Pa/m.
    pub gradient_std_pa_m: f64,
    /// The flow meter's reading, m³/s.
    pub flow_m3_s: f64,
    /// Its standard uncertainty, m³/s.
    pub flow_std_m3_s: f64,
    /// The motor's speed while the point was taken, rad/s.
    pub omega_rad_s: f64,
}

/// What the fits need besides the points.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CouetteSetup {
    /// The gap.
    pub annulus: Annulus,
    /// The mud's density (for the Taylor number), kg/m³.
    pub density_kg_m3: f64,
    /// Where the station's viscosity is given, 1/s.
    pub reference_shear_rate_1_s: f64,
    /// `n` is flagged unresolved above this standard uncertainty.
    pub max_n_std: f64,
    /// The torque side's calibration (the transducer's accuracy, the
    /// torque length's), a relative error of the stress shared by every
    /// torque point: 0 when the points' σ is all there is.
    pub torque_systematic_rel: f64,
    /// The flow meter's calibration, a relative error of every axial
    /// point's flux.
    pub flow_systematic_rel: f64,
    /// The gradient's calibration (the gauges' gain on the span, the taps'
    /// distance), a relative error of every axial point's gradient.
    pub gradient_systematic_rel: f64,
}

/// Which instrument's calibration a scale perturbation stands for.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Scaled {
    Torque,
    Flow,
    Gradient,
}

/// A point a side's fit sees: its kind, its σ for the current pass.
#[derive(Debug, Clone, Copy)]
enum Point {
    Torque(TorquePoint),
    Axial(AxialPoint),
}

/// The fourth parameter: Mooney's wall-slip coefficient `β` in mm/(Pa·s)
/// (0 and fixed except in the combined fit).
const I_SLIP: usize = 3;

/// `β` in m/(Pa·s) for the parameter vector's mm/(Pa·s).
fn slip_of(th: &[f64; P]) -> f64 {
    th[I_SLIP] * 1e-3
}

/// The points of one fit with their effective σ.
struct Data<'a> {
    annulus: &'a Annulus,
    points: &'a [Point],
    sigma: Vec<f64>,
    /// The wall-slip coefficient is free (the combined fit).
    slip: bool,
    /// Ceiling of `τy`: the smallest stress any point's flow needs.
    yield_ceiling_pa: f64,
}

fn law_of(th: &[f64; P]) -> Law {
    Law {
        yield_stress_pa: th[I_TY],
        consistency_k_pa_sn: th[I_LNK].exp(),
        flow_behaviour_n: th[I_N],
    }
}

/// Measured minus model, in the point's own variable (ω or Q), with wall
/// slip `beta` (m/(Pa·s)) to first order: the mud slides at `β τ_w` along
/// each wall. The rotation gains `β (τ1/R1 + τ2/R2)`; the axial flux gains
/// the annulus' area times `β` times the mean wall stress, `G (R2 − R1)/2`
/// by the force balance (exact with equal wall stresses; the simulator
/// solves the slipping flow in full, so the two differ where this does).
fn misfit(a: &Annulus, law: &Law, beta: f64, p: &Point) -> f64 {
    let (r1, r2) = (a.inner_radius_m, a.outer_radius_m);
    match p {
        Point::Torque(t) => {
            let per_len = t.torque_n_m / (2.0 * std::f64::consts::PI * a.torque_length_m);
            let slip = beta * per_len * (r1.powi(-3) + r2.powi(-3));
            t.omega_rad_s - couette::omega_rad_s(a, law, t.torque_n_m) - slip
        }
        Point::Axial(x) => {
            let area = std::f64::consts::PI * (r2 * r2 - r1 * r1);
            let slip = beta * area * x.gradient_pa_m * (r2 - r1) / 2.0;
            x.flow_m3_s - couette::axial_flow_m3_s(a, law, x.gradient_pa_m) - slip
        }
    }
}

impl LeastSquares for Data<'_> {
    fn points(&self) -> usize {
        self.points.len()
    }

    fn residual(&self, th: &[f64; P], i: usize) -> f64 {
        misfit(self.annulus, &law_of(th), slip_of(th), &self.points[i]) / self.sigma[i]
    }

    /// χ² to 1e-9: a change of 1e-9 χ² moves no parameter by more than
    /// 1e-4 of its σ, and each residual costs a root and two quadratures.
    fn tolerance(&self) -> f64 {
        1e-9
    }

    fn steps(&self, th: &[f64; P]) -> [f64; P] {
        [
            1e-6 * self.yield_ceiling_pa.max(1e-9),
            1e-6,
            1e-6 * th[I_N].max(0.1),
            1e-5,
        ]
    }

    fn project(&self, th: &mut [f64; P], free: &[bool; P]) {
        th[I_TY] = if free[I_TY] {
            th[I_TY].clamp(0.0, self.yield_ceiling_pa)
        } else {
            0.0
        };
        th[I_N] = if free[I_N] {
            th[I_N].clamp(N_RANGE.0, N_RANGE.1)
        } else {
            1.0
        };
        // Either sign: a nuisance parameter, so that its σ is two-sided
        // (a calibration difference between the sides reads as either).
        th[I_SLIP] = if free[I_SLIP] {
            th[I_SLIP].clamp(-100.0, 100.0)
        } else {
            0.0
        };
    }
}

/// The decoupled relations' error bound at a point under a law, relative,
/// in the point's own variable (speed or flux): [`couette::COUPLING_SAFETY`]
/// times the first-order coupled estimate's departure. 0 for a point taken
/// with the other flow off.
fn coupling_of(setup: &CouetteSetup, law: &Law, p: &Point) -> f64 {
    let a = &setup.annulus;
    let err = match p {
        Point::Torque(t) => couette::coupled_speed_error(a, law, t.torque_n_m, t.gradient_pa_m),
        Point::Axial(x) => {
            if x.omega_rad_s <= 0.0 {
                return 0.0;
            }
            match couette::torque_n_m(a, law, x.omega_rad_s) {
                Some(torque) => couette::coupled_flow_error(a, law, x.gradient_pa_m, torque),
                None => f64::INFINITY,
            }
        }
    };
    couette::COUPLING_SAFETY * err.abs()
}

/// A relative error of a speed or flux at fixed stress as one of the
/// stress at fixed rate: `d ln τ/d ln γ̇ ≤ n` for these laws, so at most
/// `max(1, n)` times (conservative for a shear-thinning mud).
fn as_stress_error(law: &Law, rate_error: f64) -> f64 {
    rate_error * law.flow_behaviour_n.max(1.0)
}

/// A point's effective σ under a law, in its residual's variable.
fn effective_sigma(setup: &CouetteSetup, law: &Law, p: &Point) -> f64 {
    let a = &setup.annulus;
    let var = match p {
        Point::Torque(t) => {
            let slope = couette::omega_per_torque(a, law, t.torque_n_m);
            t.omega_std_rad_s.powi(2) + (slope * t.torque_std_n_m).powi(2)
        }
        Point::Axial(x) => {
            let g = x.gradient_pa_m;
            let eps = 1e-4;
            let slope = (couette::axial_flow_m3_s(a, law, g * (1.0 + eps))
                - couette::axial_flow_m3_s(a, law, g * (1.0 - eps)))
                / (2.0 * eps * g);
            x.flow_std_m3_s.powi(2) + (slope * x.gradient_std_pa_m).powi(2)
        }
    };
    var.sqrt().max(1e-300)
}

/// The rate a point shears the mud at (its inner wall's), 1/s.
fn point_rate_1_s(a: &Annulus, law: &Law, p: &Point) -> f64 {
    match p {
        Point::Torque(t) => couette::inner_rate_1_s(a, law, t.torque_n_m),
        Point::Axial(x) => couette::axial_solution(a, law, x.gradient_pa_m).map_or(0.0, |s| {
            let (i, o) = s.wall_rates_1_s;
            i.max(o)
        }),
    }
}

/// One side's (or the combined) fitted and chosen law.
#[derive(Debug, Clone, PartialEq)]
pub struct FlowCurveFit {
    /// The law chosen.
    pub model: Model,
    /// Its parameters.
    pub law: Law,
    /// `τy`'s standard uncertainty (laws with a yield stress), Pa.
    pub yield_stress_std_pa: Option<f64>,
    /// `K`'s standard uncertainty, Pa·sⁿ.
    pub consistency_k_std_pa_sn: Option<f64>,
    /// `n`'s standard uncertainty (laws with an `n`).
    pub flow_behaviour_n_std: Option<f64>,
    /// χ² and its degrees of freedom.
    pub chi2: f64,
    /// Points minus parameters.
    pub dof: usize,
    /// Points fitted.
    pub points_used: usize,
    /// Points not fitted: not finite or not positive, vortices or
    /// turbulence, coupling too strong.
    pub points_dropped: usize,
    /// Shear rates the points covered, 1/s.
    pub rate_range_1_s: (f64, f64),
    /// The χ² test says the law misfits; the σ include the misfit.
    pub misfit: bool,
    /// The decoupled relations' error bound as a relative error of the
    /// stress, from the largest of the points used (0 when every point had
    /// one flow alone).
    pub coupling_bound: f64,
    /// The instruments' calibration (`CouetteSetup`'s systematics) as a
    /// relative error of the stress: in the viscosity's σ and the
    /// agreement's covariance at full size, like the coupling bound. The
    /// combined fit's is the two sides' weighted as their values are.
    pub systematic_rel: f64,
    /// The combined fit's wall-slip coefficient and its standard
    /// uncertainty, m/(Pa·s): a nuisance parameter, so that a slipping mud's
    /// value is corrected and its σ says how well.
    pub slip_m_per_pa_s: Option<(f64, f64)>,
    th: [f64; P],
    free: [bool; P],
    /// Parameter covariance over the free parameters (compact order).
    cov: [[f64; P]; P],
}

impl FlowCurveFit {
    /// `ln τ` at a rate and its gradient over the parameters.
    fn ln_stress_and_gradient(&self, rate_1_s: f64) -> (f64, [f64; P]) {
        let f = |th: &[f64; P]| law_of(th).stress_pa(rate_1_s).ln();
        let mut g = [0.0; P];
        for j in levmar::free_index(&self.free) {
            let h = 1e-6 * self.th[j].abs().max(1e-3);
            let (mut hi, mut lo) = (self.th, self.th);
            hi[j] += h;
            lo[j] -= h;
            g[j] = (f(&hi) - f(&lo)) / (2.0 * h);
        }
        (f(&self.th), g)
    }

    /// Viscosity at a shear rate and its standard uncertainty, Pa·s (an
    /// infinite σ when the fit cannot tell it).
    pub fn viscosity_at(&self, rate_1_s: f64) -> (f64, f64) {
        let (ln_tau, g) = self.ln_stress_and_gradient(rate_1_s);
        let idx = levmar::free_index(&self.free);
        let eta = ln_tau.exp() / rate_1_s;
        // A variance that is negative or not finite (a covariance the data
        // could not fix) is no σ: infinite, never the coupling term alone.
        let stat = quad(&self.cov, &idx, &g);
        let stat = if stat.is_finite() && stat >= 0.0 {
            stat
        } else {
            f64::INFINITY
        };
        let sys = self.coupling_bound.powi(2) + self.systematic_rel.powi(2);
        (eta, eta * (stat + sys).sqrt())
    }
}

impl Candidate for FlowCurveFit {
    fn law(&self) -> Model {
        self.model
    }
    fn chi2(&self) -> f64 {
        self.chi2
    }
    fn dof(&self) -> usize {
        self.dof
    }
}

/// The two fits' agreement.
#[derive(Debug, Clone, PartialEq)]
pub struct Agreement {
    /// `dᵀ S⁻¹ d`.
    pub chi2: f64,
    /// Rates compared (its degrees of freedom).
    pub dof: usize,
    /// p-value of a difference this large if the two measured one law.
    pub p_value: f64,
    /// The rates compared at, 1/s.
    pub rates_1_s: Vec<f64>,
}

impl Agreement {
    /// Whether the two agree at [`AGREEMENT_LEVEL`].
    pub fn agree(&self) -> bool {
        self.p_value >= AGREEMENT_LEVEL
    }
}

/// What an interval's sweeps give.
#[derive(Debug, Clone, PartialEq)]
pub struct CouetteAnalysis {
    /// The flow curve from the torques (eq 2.9's way).
    pub torque: Option<FlowCurveFit>,
    /// The flow curve from the axial points (eq 2.10's way).
    pub axial: Option<FlowCurveFit>,
    /// Their agreement, when both fitted.
    pub agreement: Option<Agreement>,
    /// Both sets fitted at once, when they agree.
    pub combined: Option<FlowCurveFit>,
    /// The combined law's viscosity at the reference shear rate and its
    /// standard uncertainty, Pa·s.
    pub viscosity_pa_s: Option<(f64, f64)>,
    /// What the station should say about it.
    pub flags: Vec<Flag>,
}

fn free_of(model: Model) -> [bool; P] {
    [model.has_yield(), true, model.has_n(), false]
}

fn fit_law(d: &Data, model: Model, start: [f64; P]) -> Option<FlowCurveFit> {
    let mut free = free_of(model);
    free[I_SLIP] = d.slip;
    let (th, chi2) = levmar::minimise(d, start, &free)?;
    let idx = levmar::free_index(&free);
    let dof = d.points.len() - idx.len();
    Some(FlowCurveFit {
        model,
        law: law_of(&th),
        yield_stress_std_pa: None,
        consistency_k_std_pa_sn: None,
        flow_behaviour_n_std: None,
        chi2,
        dof,
        points_used: d.points.len(),
        points_dropped: 0,
        rate_range_1_s: (0.0, 0.0),
        misfit: false,
        coupling_bound: 0.0,
        systematic_rel: 0.0,
        slip_m_per_pa_s: None,
        th,
        free,
        cov: [[0.0; P]; P],
    })
}

/// The Newtonian start: eq 2.9 or 2.10 at each point, their median.
fn newtonian_start(a: &Annulus, points: &[Point]) -> f64 {
    let mut mu: Vec<f64> = points
        .iter()
        .map(|p| match p {
            Point::Torque(t) => {
                couette::newtonian_viscosity_from_torque_pa_s(a, t.torque_n_m, t.omega_rad_s)
            }
            Point::Axial(x) => {
                couette::newtonian_viscosity_from_flux_pa_s(a, x.gradient_pa_m, x.flow_m3_s)
            }
        })
        .filter(|m| m.is_finite() && *m > 0.0)
        .collect();
    if mu.is_empty() {
        return 1e-3;
    }
    mu.sort_by(f64::total_cmp);
    mu[mu.len() / 2]
}

/// Every law's best fit, simplest first. Cold (`warm` empty): from a few
/// starts each with the σ of a Newtonian first guess, then once more with
/// the σ of the law's own fit. Warm: from each given fit of the same law,
/// with its σ (the sweeps' points less the dropped ones, or both sweeps
/// together, start where the fits of their parts ended).
fn fit_all(
    setup: &CouetteSetup,
    points: &[Point],
    ceiling: f64,
    warm: &[&FlowCurveFit],
    slip: bool,
) -> Vec<FlowCurveFit> {
    let a = &setup.annulus;
    let data_for = |law: &Law| data_of(setup, points, ceiling, law, slip);
    let best = |fits: Vec<Option<FlowCurveFit>>| {
        fits.into_iter()
            .flatten()
            .min_by(|x, y| x.chi2.total_cmp(&y.chi2))
    };
    let mut out = Vec::new();
    let models = [
        Model::Newtonian,
        Model::PowerLaw,
        Model::Bingham,
        Model::HerschelBulkley,
    ];
    if !warm.is_empty() {
        for model in models {
            let fits = warm
                .iter()
                .filter(|w| w.model == model)
                .map(|w| {
                    // From the warm fit's σ, then once more with the new
                    // fit's own, so every candidate is judged under its own
                    // law's σ as the cold path's are.
                    let first = fit_law(&data_for(&w.law), model, w.th)?;
                    let own = data_for(&first.law);
                    let mut fit = fit_law(&own, model, first.th)?;
                    finish(setup, &own, &mut fit);
                    Some(fit)
                })
                .collect();
            out.extend(best(fits));
        }
        return out;
    }
    let mu = newtonian_start(a, points);
    let first = data_for(&Law::newtonian(mu));
    let base = [0.0, mu.ln(), 1.0, 0.0];
    let with = |ty: f64, n: f64| [ty, mu.ln(), n, 0.0];
    for model in models {
        let starts: Vec<[f64; P]> = match model {
            Model::Newtonian => vec![base],
            Model::PowerLaw => [0.8, 0.4].iter().map(|&n| with(0.0, n)).collect(),
            Model::Bingham => [0.1, 0.5].iter().map(|&f| with(f * ceiling, 1.0)).collect(),
            Model::HerschelBulkley => [(0.1, 0.7), (0.4, 0.5)]
                .iter()
                .map(|&(f, n)| with(f * ceiling, n))
                .collect(),
        };
        let Some(first_fit) = best(starts.iter().map(|s| fit_law(&first, model, *s)).collect())
        else {
            continue;
        };
        let own = data_for(&first_fit.law);
        let Some(mut fit) = fit_law(&own, model, first_fit.th) else {
            continue;
        };
        finish(setup, &own, &mut fit);
        out.push(fit);
    }
    out
}

/// A fit's data: the points with their effective σ under `law`.
fn data_of<'a>(
    setup: &'a CouetteSetup,
    points: &'a [Point],
    ceiling: f64,
    law: &Law,
    slip: bool,
) -> Data<'a> {
    Data {
        annulus: &setup.annulus,
        points,
        sigma: points
            .iter()
            .map(|p| effective_sigma(setup, law, p))
            .collect(),
        yield_ceiling_pa: ceiling,
        slip,
    }
}

/// The covariance (scaled by the Birge ratio² when the law misfits), the
/// parameters' σ and the rate range.
fn finish(setup: &CouetteSetup, d: &Data, fit: &mut FlowCurveFit) {
    let idx = levmar::free_index(&fit.free);
    let (normal, _) = d.normal_equations(&fit.th, &idx);
    let mut cov = tube_fit::invert_normal(&normal, idx.len());
    fit.misfit = fit.dof > 0 && stats::chi2_gof_p_value(fit.chi2, fit.dof) < MISFIT_LEVEL;
    if fit.misfit {
        let birge = fit.chi2 / fit.dof as f64;
        for row in cov.iter_mut() {
            for c in row.iter_mut() {
                *c *= birge;
            }
        }
    }
    fit.cov = cov;
    let std_of = |j: usize| {
        idx.iter()
            .position(|&k| k == j)
            .map(|p| cov[p][p])
            .filter(|v| v.is_finite() && *v >= 0.0)
            .map(f64::sqrt)
    };
    fit.yield_stress_std_pa = fit.free[I_TY].then(|| std_of(I_TY)).flatten();
    fit.consistency_k_std_pa_sn = std_of(I_LNK).map(|s| s * fit.law.consistency_k_pa_sn);
    fit.flow_behaviour_n_std = fit.free[I_N].then(|| std_of(I_N)).flatten();
    fit.slip_m_per_pa_s = fit.free[I_SLIP]
        .then(|| std_of(I_SLIP).map(|s| (slip_of(&fit.th), s * 1e-3)))
        .flatten();
    let rates: Vec<f64> = d
        .points
        .iter()
        .map(|p| point_rate_1_s(&setup.annulus, &fit.law, p))
        .filter(|r| *r > 0.0)
        .collect();
    fit.rate_range_1_s = (
        rates.iter().copied().fold(f64::INFINITY, f64::min),
        rates.iter().copied().fold(0.0, f64::max),
    );
}

/// The points a fit may use under a preliminary law, and how many it drops.
fn usable(setup: &CouetteSetup, law: &Law, points: &[Point]) -> (Vec<Point>, usize, Unstable) {
    let a = &setup.annulus;
    let mut unstable = Unstable::default();
    // Taylor's test of a rotation at `omega` with the torque it takes.
    let vortex = |omega: f64, torque: Option<f64>| {
        let rate = torque.map_or(0.0, |t| couette::inner_rate_1_s(a, law, t));
        if omega <= 0.0 || rate <= 0.0 {
            return false;
        }
        let ta = couette::taylor_number(a, omega, setup.density_kg_m3, law.viscosity_pa_s(rate));
        ta > TAYLOR_MARGIN * CRITICAL_TAYLOR_NUMBER
    };
    let kept: Vec<Point> = points
        .iter()
        .copied()
        .filter(|p| {
            match p {
                Point::Torque(t) => {
                    if vortex(t.omega_rad_s, Some(t.torque_n_m)) {
                        unstable.vortices = true;
                        return false;
                    }
                }
                Point::Axial(x) => {
                    if x.omega_rad_s > 0.0
                        && vortex(x.omega_rad_s, couette::torque_n_m(a, law, x.omega_rad_s))
                    {
                        unstable.vortices = true;
                        return false;
                    }
                    if axial_reynolds(setup, law, x) > AXIAL_LAMINAR_RE {
                        unstable.turbulent = true;
                        return false;
                    }
                }
            }
            coupling_of(setup, law, p) <= MAX_COUPLING_BOUND
        })
        .collect();
    let dropped = points.len() - kept.len();
    (kept, dropped, unstable)
}

/// What made a sweep drop points for their flow, not their data.
#[derive(Debug, Clone, Copy, Default)]
struct Unstable {
    /// Taylor vortices.
    vortices: bool,
    /// An axial flow past the laminar limit.
    turbulent: bool,
}

/// The annular flow's laminar limit in [`axial_reynolds`]: pipe flow's
/// 2100 less a margin (annuli go turbulent at about the same Reynolds
/// number on the hydraulic diameter; Hanks 1979).
const AXIAL_LAMINAR_RE: f64 = 2000.0;

/// The axial flow's Reynolds number `ρ v̄ D_h/η_w`, `D_h = 2 (R2 − R1)`,
/// `η_w` the apparent viscosity at the larger wall rate.
fn axial_reynolds(setup: &CouetteSetup, law: &Law, x: &AxialPoint) -> f64 {
    let a = &setup.annulus;
    let Some(sol) = couette::axial_solution(a, law, x.gradient_pa_m) else {
        return 0.0;
    };
    let rate = sol.wall_rates_1_s.0.max(sol.wall_rates_1_s.1);
    if rate <= 0.0 {
        return 0.0;
    }
    let v = x.flow_m3_s / a.area_m2();
    setup.density_kg_m3 * v * 2.0 * a.gap_m() / law.viscosity_pa_s(rate)
}

/// The yield-stress ceiling: below the smallest inner-wall stress of the
/// torque points, and below the axial points' `G (R2 − R1)/2` (the stress
/// a slot of the gap's width would have at its walls).
fn ceiling_of(a: &Annulus, points: &[Point]) -> f64 {
    let c = points
        .iter()
        .map(|p| match p {
            Point::Torque(t) => a.inner_stress_pa(t.torque_n_m),
            Point::Axial(x) => 0.5 * x.gradient_pa_m * a.gap_m(),
        })
        .fold(f64::INFINITY, f64::min);
    if c.is_finite() {
        c * (1.0 - 1e-9)
    } else {
        0.0
    }
}

/// One sweep's fits: every law's, the chosen one, and the points used.
struct Side {
    chosen: FlowCurveFit,
    fits: Vec<FlowCurveFit>,
    kept: Vec<Point>,
}

/// Fit one set of points: drop what cannot be used, fit every law, choose.
fn fit_side(setup: &CouetteSetup, points: &[Point], flags: &mut Vec<Flag>) -> Option<Side> {
    let good: Vec<Point> = points.iter().copied().filter(point_is_finite).collect();
    if good.len() < MIN_POINTS {
        return None;
    }
    // A preliminary law for the drop rules: the best of a plain fit.
    let ceiling = ceiling_of(&setup.annulus, &good);
    let prelim = fit_all(setup, &good, ceiling, &[], false);
    let law = tube_fit::choose(&prelim, true)?.law;
    let (kept, dropped, unstable) = usable(setup, &law, &good);
    if unstable.vortices && !flags.contains(&Flag::TaylorVortices) {
        flags.push(Flag::TaylorVortices);
    }
    if unstable.turbulent && !flags.contains(&Flag::Turbulent) {
        flags.push(Flag::Turbulent);
    }
    if kept.len() < MIN_POINTS {
        return None;
    }
    let fits = if dropped == 0 {
        prelim
    } else {
        let warm: Vec<&FlowCurveFit> = prelim.iter().collect();
        fit_all(
            setup,
            &kept,
            ceiling_of(&setup.annulus, &kept),
            &warm,
            false,
        )
    };
    let chosen = chosen_of(setup, &fits, &kept, dropped + (points.len() - good.len()))?;
    Some(Side { chosen, fits, kept })
}

/// Both sweeps' points under one law, from where each sweep's fits ended,
/// with the wall-slip coefficient free: the two flows feel slip by
/// different amounts (the flux about three times the rotation in a narrow
/// gap), so together they tell it from the viscosity, and a slipping mud's
/// value is corrected instead of averaged from two biased ones.
fn fit_combined(setup: &CouetteSetup, t: &Side, x: &Side) -> Option<FlowCurveFit> {
    let mut all = t.kept.clone();
    all.extend(x.kept.iter().copied());
    let warm: Vec<&FlowCurveFit> = t.fits.iter().chain(&x.fits).collect();
    let ceiling = ceiling_of(&setup.annulus, &all);
    let fits = fit_all(setup, &all, ceiling, &warm, true);
    let mut combined = chosen_of(
        setup,
        &fits,
        &all,
        t.chosen.points_dropped + x.chosen.points_dropped,
    )?;
    let (value, slip) = calibration_share(setup, &combined, &all, ceiling);
    combined.systematic_rel = value;
    // The slip's σ with the calibration's share: a gain error of one side
    // reads as slip as much as slip does.
    if let Some((b, s)) = combined.slip_m_per_pa_s {
        combined.slip_m_per_pa_s = Some((b, s.hypot(slip)));
    }
    Some(combined)
}

/// How the instruments' calibration moves the combined value (as a
/// relative error of the stress) and its slip coefficient (m/(Pa·s)): the
/// fit's linear response (one Gauss–Newton step) to every torque scaled by
/// `1 + ε`, and to every flux, each side's share times its systematic, in
/// quadrature. With slip free the response is not the sides' weights: the
/// slip term turns a difference between the sides into a correction.
fn calibration_share(
    setup: &CouetteSetup,
    fit: &FlowCurveFit,
    points: &[Point],
    ceiling: f64,
) -> (f64, f64) {
    const EPS: f64 = 1e-3;
    let idx = levmar::free_index(&fit.free);
    let d = data_of(setup, points, ceiling, &fit.law, fit.free[I_SLIP]);
    let (normal, g0) = d.normal_equations(&fit.th, &idx);
    let rate = setup.reference_shear_rate_1_s;
    let (_, grad) = fit.ln_stress_and_gradient(rate);
    let response = |what: Scaled| -> (f64, f64) {
        let scaled: Vec<Point> = points
            .iter()
            .map(|p| match (*p, what) {
                (Point::Torque(mut tp), Scaled::Torque) => {
                    tp.torque_n_m *= 1.0 + EPS;
                    Point::Torque(tp)
                }
                (Point::Axial(mut ap), Scaled::Flow) => {
                    ap.flow_m3_s *= 1.0 + EPS;
                    Point::Axial(ap)
                }
                (Point::Axial(mut ap), Scaled::Gradient) => {
                    ap.gradient_pa_m *= 1.0 + EPS;
                    Point::Axial(ap)
                }
                (other, _) => other,
            })
            .collect();
        let dp = Data {
            points: &scaled,
            sigma: d.sigma.clone(),
            ..data_of(setup, points, ceiling, &fit.law, fit.free[I_SLIP])
        };
        let (_, g1) = dp.normal_equations(&fit.th, &idx);
        let mut rhs = [0.0; P];
        for k in 0..idx.len() {
            rhs[k] = g1[k] - g0[k];
        }
        let Some(step) = tube_fit::solve_spd(normal, rhs, idx.len()) else {
            return (f64::INFINITY, f64::INFINITY);
        };
        let moved: f64 = idx
            .iter()
            .enumerate()
            .map(|(k, &j)| grad[j] * step[k])
            .sum();
        let slip = idx
            .iter()
            .position(|&j| j == I_SLIP)
            .map_or(0.0, |k| step[k] * 1e-3);
        ((moved / EPS).abs(), (slip / EPS).abs())
    };
    let mut value = 0.0f64;
    let mut slip = 0.0f64;
    for (what, sys) in [
        (Scaled::Torque, setup.torque_systematic_rel),
        (Scaled::Flow, setup.flow_systematic_rel),
        (Scaled::Gradient, setup.gradient_systematic_rel),
    ] {
        let (v, b) = response(what);
        value = value.hypot(v * sys);
        slip = slip.hypot(b * sys);
    }
    (value, slip)
}

/// The chosen law of `fits`, with its drop count, coupling bound and (a
/// side's) calibration systematic.
fn chosen_of(
    setup: &CouetteSetup,
    fits: &[FlowCurveFit],
    kept: &[Point],
    dropped: usize,
) -> Option<FlowCurveFit> {
    let mut chosen = tube_fit::choose(fits, true)?.clone();
    chosen.points_dropped = dropped;
    let worst = kept
        .iter()
        .map(|p| coupling_of(setup, &chosen.law, p))
        .fold(0.0, f64::max);
    chosen.coupling_bound = as_stress_error(&chosen.law, worst);
    let torque = kept
        .iter()
        .filter(|p| matches!(p, Point::Torque(_)))
        .count();
    chosen.systematic_rel = if torque == kept.len() {
        setup.torque_systematic_rel
    } else if torque == 0 {
        // At full size (a flux error moves the stress at a given rate by
        // n times itself, the gradient's by itself): conservative for a
        // shear-thinning mud.
        setup
            .flow_systematic_rel
            .hypot(setup.gradient_systematic_rel)
    } else {
        // Both sides' points: `fit_combined` finds each one's share.
        0.0
    };
    Some(chosen)
}

fn point_is_finite(p: &Point) -> bool {
    let v = match p {
        Point::Torque(t) => [
            t.omega_rad_s,
            t.omega_std_rad_s,
            t.torque_n_m,
            t.torque_std_n_m,
            t.gradient_pa_m,
        ],
        Point::Axial(x) => [
            x.gradient_pa_m,
            x.gradient_std_pa_m,
            x.flow_m3_s,
            x.flow_std_m3_s,
            x.omega_rad_s,
        ],
    };
    v.iter().all(|x| x.is_finite() && *x >= 0.0)
        && match p {
            Point::Torque(t) => {
                t.omega_rad_s > 0.0
                    && t.torque_n_m > 0.0
                    && t.omega_std_rad_s + t.torque_std_n_m > 0.0
            }
            Point::Axial(x) => {
                x.gradient_pa_m > 0.0
                    && x.flow_m3_s > 0.0
                    && x.flow_std_m3_s + x.gradient_std_pa_m > 0.0
            }
        }
}

/// The agreement of two fits over the rates both measured.
fn agreement(t: &FlowCurveFit, x: &FlowCurveFit) -> Option<Agreement> {
    let k = t
        .free
        .iter()
        .filter(|f| **f)
        .count()
        .max(x.free.iter().filter(|f| **f).count());
    let lo = t.rate_range_1_s.0.max(x.rate_range_1_s.0);
    let hi = t.rate_range_1_s.1.min(x.rate_range_1_s.1);
    // No overlap: compare at the geometric middle between the ranges.
    let (lo, hi) = if lo < hi {
        (lo, hi)
    } else {
        let mid = (lo * hi).sqrt();
        (mid, mid)
    };
    let rates: Vec<f64> = (0..k)
        .map(|j| {
            let f = if k == 1 {
                0.5
            } else {
                j as f64 / (k - 1) as f64
            };
            lo * (hi / lo).powf(f)
        })
        .collect();
    let mut d = [0.0; P];
    let mut s = [[0.0; P]; P];
    let (ti, xi) = (levmar::free_index(&t.free), levmar::free_index(&x.free));
    let evals_t: Vec<_> = rates.iter().map(|&r| t.ln_stress_and_gradient(r)).collect();
    let evals_x: Vec<_> = rates.iter().map(|&r| x.ln_stress_and_gradient(r)).collect();
    for p in 0..k {
        d[p] = evals_t[p].0 - evals_x[p].0;
        for q in 0..k {
            // Each side's coupling systematic moves its ln τ at every rate
            // alike.
            s[p][q] = cross(&t.cov, &ti, &evals_t[p].1, &evals_t[q].1)
                + cross(&x.cov, &xi, &evals_x[p].1, &evals_x[q].1)
                + t.coupling_bound.powi(2)
                + x.coupling_bound.powi(2)
                + t.systematic_rel.powi(2)
                + x.systematic_rel.powi(2);
        }
    }
    // A covariance that is not finite or not positive definite (a law
    // the data cannot fix) tells nothing: no agreement statistic.
    if !s[..k]
        .iter()
        .all(|row| row[..k].iter().all(|v| v.is_finite()))
    {
        return None;
    }
    let sol = tube_fit::solve_spd(s, d, k)?;
    let chi2: f64 = (0..k).map(|p| d[p] * sol[p]).sum();
    chi2.is_finite().then(|| Agreement {
        chi2,
        dof: k,
        p_value: stats::chi2_p_value(chi2, k),
        rates_1_s: rates,
    })
}

/// `gᵀ C h` over the free parameters (compact order of `cov`).
fn cross(cov: &[[f64; P]; P], idx: &[usize], g: &[f64; P], h: &[f64; P]) -> f64 {
    let mut v = 0.0;
    for (p, &jp) in idx.iter().enumerate() {
        for (q, &jq) in idx.iter().enumerate() {
            if g[jp] != 0.0 && h[jq] != 0.0 {
                v += g[jp] * cov[p][q] * h[jq];
            }
        }
    }
    v
}

/// Whether a combined fit's slip coefficient is beyond 3 σ of none.
fn slip_shows(c: &FlowCurveFit) -> bool {
    c.slip_m_per_pa_s
        .is_some_and(|(b, s)| s.is_finite() && s > 0.0 && b.abs() > 3.0 * s)
}

/// Analyse one interval's sweeps.
pub fn analyse(
    torque_points: &[TorquePoint],
    axial_points: &[AxialPoint],
    setup: &CouetteSetup,
) -> CouetteAnalysis {
    let mut flags = Vec::new();
    let tp: Vec<Point> = torque_points.iter().copied().map(Point::Torque).collect();
    let ap: Vec<Point> = axial_points.iter().copied().map(Point::Axial).collect();
    let torque = fit_side(setup, &tp, &mut flags);
    let axial = fit_side(setup, &ap, &mut flags);
    let agreement = match (&torque, &axial) {
        (Some(t), Some(x)) => agreement(&t.chosen, &x.chosen),
        _ => None,
    };
    let combined = match (&agreement, &torque, &axial) {
        (Some(ag), Some(t), Some(x)) if ag.agree() => fit_combined(setup, t, x),
        (Some(_), t, x) => {
            flags.push(Flag::MethodsDisagree);
            // Why, if slip explains it: the combined fit's slip, as a
            // diagnosis only (the value stays withheld: a settling mud or
            // gas makes the sides disagree too).
            if let (Some(t), Some(x)) = (t, x) {
                if fit_combined(setup, t, x).is_some_and(|c| slip_shows(&c)) {
                    flags.push(Flag::WallSlip);
                }
            }
            None
        }
        // Both fitted but one cannot be told well enough to compare (an
        // infinite covariance): the torque's (eq 2.9), else the flux's,
        // whichever has a finite σ, unchecked.
        (None, Some(t), Some(x)) => {
            flags.push(Flag::MethodsUnchecked);
            [t, x]
                .into_iter()
                .find(|side| {
                    side.chosen
                        .viscosity_at(setup.reference_shear_rate_1_s)
                        .1
                        .is_finite()
                })
                .map(|side| side.chosen.clone())
        }
        // One method alone: its fit, unchecked by the other.
        (None, Some(only), None) | (None, None, Some(only)) => {
            flags.push(Flag::MethodsUnchecked);
            Some(only.chosen.clone())
        }
        _ => None,
    };
    match &combined {
        Some(c) => {
            if slip_shows(c) && !flags.contains(&Flag::WallSlip) {
                flags.push(Flag::WallSlip);
            }
            if c.misfit {
                flags.push(Flag::ModelMisfit);
            }
            if c.flow_behaviour_n_std.is_some_and(|s| s > setup.max_n_std) {
                flags.push(Flag::NUnresolved);
            }
        }
        None if !flags.contains(&Flag::MethodsDisagree) => flags.push(Flag::NoFlowCurve),
        None => {}
    }
    // A value whose σ is not finite is not given.
    let viscosity_pa_s = combined
        .as_ref()
        .map(|c| c.viscosity_at(setup.reference_shear_rate_1_s))
        .filter(|(eta, std)| eta.is_finite() && std.is_finite());
    if combined.is_some() && viscosity_pa_s.is_none() && !flags.contains(&Flag::NoFlowCurve) {
        flags.push(Flag::NoFlowCurve);
    }
    CouetteAnalysis {
        torque: torque.map(|s| s.chosen),
        axial: axial.map(|s| s.chosen),
        agreement,
        combined,
        viscosity_pa_s,
        flags,
    }
}
