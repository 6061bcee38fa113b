//! Velocity-profile rheometry (report §3.1, eqs 3.1–3.8): the flow curve
//! of a fluid from its velocity profile across a slot or a pipe under a
//! known driving stress gradient (a pressure gradient or a body force ρg),
//! as in-line rheometers do with an ultrasonic velocity profiler and a
//! pressure drop, or the report with particle tracking.
//!
//! Owns the profile laws, their fit with the centre as a nuisance
//! parameter, the rules for the wall band and outliers, and the flags of a
//! profile that is not symmetric or not developed. Does no I/O and keeps
//! no state: `rheod analyze profile` reads the CSV and prints the result.
//! The model choice is the stations' ([`crate::tube_fit`]'s nested tests).
//!
//! - **Law.** In developed, steady, laminar flow the shear stress is linear
//!   in the distance `s` from the centre for any rheology (eq 3.3):
//!   `τ = G s / c` with `c = 1` in a slot and `c = 2` in a pipe, `G` the
//!   driving gradient, and `τ_w = G h / c` at the wall `s = h` (half the
//!   width, or the radius). With `τ = τy + K γ̇ⁿ`, `m = 1/n`,
//!   `x0 = τy/τ_w` (the plug's half-width over `h`) and `u = s/h`:
//!   `v(u) = (τ_w/K)^m h/(m+1) · [(1−x0)^(m+1) − (max(u, x0) − x0)^(m+1)]`,
//!   eq 3.6 for `τy = 0`. Newtonian, power law and Bingham are its nested
//!   cases, as in the stations.
//! - **Fit.** The parameters are the centre `y_c` (a profiler's positions
//!   are rarely centred), `x0`, `ln K` and `n`; residuals in velocity,
//!   weighted by each point's `velocity_std_m_s` when every point has one
//!   (the noise is known), with unit weights otherwise (the scatter stands
//!   in for the noise). Levenberg–Marquardt with a central-difference
//!   Jacobian, `x0` in `[0, 0.95]`, `n` in `[0.05, 3]`, from a few starts.
//! - **Wall band.** Points within `wall_band_fraction · h` of a wall (at
//!   the centre found) are not fitted: a profiler's measuring volume
//!   straddles the wall there and the wall's echo biases the velocity.
//!   Points beyond a wall are outside the channel and dropped.
//! - **Outliers.** After a fit, a point whose residual is more than
//!   `outlier_z` robust standard deviations (1.4826 × the median absolute
//!   residual; with known noise at least the stated σ) is rejected, and
//!   the fit is made again, up to five rounds; a point may come back.
//! - **Model choice and uncertainty** as the stations: the simplest law no
//!   richer one beats at 1 %; `n` and `K` withheld (`n_unresolved`) when
//!   `n` could not be told to `max_n_std`; the covariance `(JᵀJ)⁻¹` scaled
//!   by the scatter (unknown noise) or by the Birge ratio² when the chosen
//!   law misfits at 0.1 % (known noise: the χ² test; unknown: a runs test
//!   on the residuals' signs, which needs no noise level). The stated
//!   uncertainties are of the fit alone: an error in `G` moves `τy` and
//!   `K` by the same fraction and is not in them.
//! - **Flags.** `profile_asymmetric`: the two halves' scales differ by more
//!   than 1 % at 0.1 % significance. `profile_not_developed`: the profile
//!   has its maximum off the centre (the entrance flow's "cat's ears"),
//!   which no developed profile of these laws has. A developing profile
//!   without an off-centre maximum reads as a misfit (`model_misfit`) or,
//!   near the end of the entrance length, as a yield stress: one profile
//!   cannot tell those apart; a second station downstream can.
//! - **Eq 3.8** beside the fit: `v_max/v_av` of the measured points
//!   (`(2n+1)/(n+1)` in a slot, `(3n+1)/(n+1)` in a pipe) and the `n` and
//!   `K` it gives (eq 3.7), as the report proposes; exact for a power law,
//!   biased by a yield stress, noise and the wall band.

use crate::levmar::{self, quad, LeastSquares};
use crate::record::Flag;
use crate::stats;
use crate::tube_fit::{self, Candidate, Model, MISFIT_LEVEL, N_RANGE, P};
use serde::Serialize;

/// The channel across which the profile was measured.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "geometry", rename_all = "snake_case")]
pub enum Geometry {
    /// A narrow slot (parallel plates) of this width; positions across it.
    Slot {
        /// Wall to wall, m.
        width_m: f64,
    },
    /// A pipe of this diameter; positions along a diameter.
    Pipe {
        /// Inner diameter, m.
        diameter_m: f64,
    },
}

impl Geometry {
    /// Half the width, or the radius, m.
    pub fn half_width_m(self) -> f64 {
        match self {
            Geometry::Slot { width_m } => width_m / 2.0,
            Geometry::Pipe { diameter_m } => diameter_m / 2.0,
        }
    }

    /// `c` of `τ = G s / c`: 1 in a slot, 2 in a pipe.
    fn stress_divisor(self) -> f64 {
        match self {
            Geometry::Slot { .. } => 1.0,
            Geometry::Pipe { .. } => 2.0,
        }
    }
}

/// One measured point of the profile.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProfilePoint {
    /// Position across the channel, m, from any origin (the centre is
    /// estimated).
    pub position_m: f64,
    /// Velocity along the channel, m/s.
    pub velocity_m_s: f64,
    /// Its standard uncertainty, m/s, if the profiler gives one.
    pub velocity_std_m_s: Option<f64>,
}

/// What the analysis needs besides the points.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProfileSetup {
    /// The channel.
    pub geometry: Geometry,
    /// The driving stress gradient `G`, Pa/m: the pressure gradient
    /// `−dp/dx`, or `ρg` for a flow driven by gravity.
    pub stress_gradient_pa_m: f64,
    /// The band next to each wall that is not fitted, as a fraction of the
    /// half-width ([`WALL_BAND_FRACTION`]).
    pub wall_band_fraction: f64,
    /// Residual, in robust standard deviations, beyond which a point is an
    /// outlier ([`OUTLIER_Z`]).
    pub outlier_z: f64,
    /// Largest `u(n)` at which `n` counts as told (the stations'
    /// `max_n_std`).
    pub max_n_std: f64,
}

/// Default wall band: a tenth of the half-width next to each wall.
pub const WALL_BAND_FRACTION: f64 = 0.1;
/// Default outlier threshold, robust standard deviations.
pub const OUTLIER_Z: f64 = 4.0;
/// At least this many points must be left to fit (a Herschel–Bulkley fit
/// with its centre has four parameters).
pub const MIN_POINTS: usize = 6;
/// Rounds of outlier rejection at most.
const OUTLIER_ROUNDS: usize = 5;
/// Two-sided significance at which the halves' scales differ, and the
/// relative difference below which they are not said to.
const ASYMMETRY_LEVEL: f64 = 0.001;
const ASYMMETRY_MIN_REL: f64 = 0.01;

impl ProfileSetup {
    /// A setup with the default wall band, outlier threshold and `max_n_std`.
    pub fn new(geometry: Geometry, stress_gradient_pa_m: f64) -> Self {
        ProfileSetup {
            geometry,
            stress_gradient_pa_m,
            wall_band_fraction: WALL_BAND_FRACTION,
            outlier_z: OUTLIER_Z,
            max_n_std: crate::StationConfig::default().max_n_std,
        }
    }
}

/// Why a profile could not be analysed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProfileError {
    /// A geometry, gradient or option out of its range.
    #[error("{name} must be {range}, got {value}")]
    Argument {
        /// The option (`--width`, `--dp-per-m`, …).
        name: &'static str,
        /// What it must be.
        range: &'static str,
        /// What it was.
        value: f64,
    },
    /// A point's value is not a finite number, or its σ is not positive.
    #[error("point {index}: {message}")]
    Point {
        /// 0-based index of the point.
        index: usize,
        /// What is wrong.
        message: &'static str,
    },
    /// Some points carry a σ and others not: the weights would mix scales.
    #[error("velocity_std_m_s is given for some points and not others: give it for all or none")]
    MixedStd,
    /// No velocity above zero: no flow to fit.
    #[error("no point has a positive velocity: no flow to fit")]
    NoFlow,
    /// Too few points inside the channel past the wall bands and outliers.
    #[error("{used} of {given} points are left inside the channel past the wall bands and outliers; at least {needed} are needed")]
    TooFewPoints {
        /// Points given.
        given: usize,
        /// Points left to fit.
        used: usize,
        /// Points needed.
        needed: usize,
    },
}

/// How the points were used.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct PointCounts {
    /// Points given.
    pub given: usize,
    /// Points fitted.
    pub used: usize,
    /// Points in a wall band (not fitted).
    pub wall_band: usize,
    /// Points beyond a wall (dropped).
    pub outside_channel: usize,
    /// Points rejected as outliers.
    pub outliers: usize,
}

/// Eq 3.8 (and 3.7) from the measured points, beside the full fit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Eq38 {
    /// `v_max/v_av` of the points (centre mean over the cross-section mean).
    pub velocity_ratio: f64,
    /// The `n` the ratio gives; none outside the power law's range.
    pub flow_behaviour_n: Option<f64>,
    /// The `K` eq 3.7 gives with that `n` and the mean velocity.
    pub consistency_k_pa_sn: Option<f64>,
}

/// The analysis of one profile. Field names as in the station records.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ProfileAnalysis {
    /// The channel.
    #[serde(flatten)]
    pub geometry: Geometry,
    /// The driving stress gradient, Pa/m.
    pub stress_gradient_pa_m: f64,
    /// The law the profile supports; none when `n` cannot be told.
    pub model: Option<Model>,
    /// Flow behaviour index `n` (withheld with no model).
    pub flow_behaviour_n: Option<f64>,
    /// Its standard uncertainty.
    pub flow_behaviour_n_std: Option<f64>,
    /// Consistency `K`, Pa·sⁿ (withheld with no model).
    pub consistency_k_pa_sn: Option<f64>,
    /// Its standard uncertainty.
    pub consistency_k_std_pa_sn: Option<f64>,
    /// Yield stress, Pa (0 for a law without one).
    pub yield_stress_pa: f64,
    /// Its standard uncertainty (none for a law without one).
    pub yield_stress_std_pa: Option<f64>,
    /// Wall shear stress `G h / c`, Pa (exact, given `G`).
    pub wall_shear_stress_pa: f64,
    /// Wall shear rate of the law, 1/s.
    pub wall_shear_rate_1_s: f64,
    /// Its standard uncertainty.
    pub wall_shear_rate_std_1_s: Option<f64>,
    /// The plug's width (across a slot) or diameter (in a pipe), m.
    pub plug_width_m: f64,
    /// Its standard uncertainty (none for a law without a yield stress).
    pub plug_width_std_m: Option<f64>,
    /// The centre found, in the input's positions, m.
    pub centre_m: f64,
    /// Its standard uncertainty.
    pub centre_std_m: Option<f64>,
    /// Centre velocity of the fitted law, m/s.
    pub max_velocity_m_s: f64,
    /// Cross-section mean velocity of the fitted law, m/s.
    pub mean_velocity_m_s: f64,
    /// χ² per degree of freedom (unit weights when the noise is unknown:
    /// the residual variance, (m/s)²).
    pub fit_chi2_per_dof: f64,
    /// Whether every point carried its σ.
    pub noise_known: bool,
    /// The halves' scale difference in its standard deviations (none with
    /// fewer than three fitted points on a side).
    pub asymmetry_z: Option<f64>,
    /// The eq 3.8 estimate from the points.
    pub eq_3_8: Eq38,
    /// The band next to each wall that was not fitted, m.
    pub wall_band_m: f64,
    /// How the points were used.
    pub points: PointCounts,
    /// Flags, as the stations'.
    pub flags: Vec<Flag>,
}

const I_YC: usize = 0;
const I_X0: usize = 1;
const I_LNK: usize = 2;
const I_N: usize = 3;
const X0_MAX: f64 = 0.95;

/// The law's velocity at distance `s` from the centre (`tw`: wall stress,
/// `h`: half-width).
fn law_velocity(th: &[f64; P], s: f64, h: f64, tw: f64) -> f64 {
    let (x0, n) = (th[I_X0], th[I_N]);
    let m = 1.0 / n;
    let u = (s / h).min(1.0);
    let scale = (tw / th[I_LNK].exp()).powf(m) * h / (m + 1.0);
    let plug = (1.0 - x0).max(0.0).powf(m + 1.0);
    let sheared = if u > x0 { (u - x0).powf(m + 1.0) } else { 0.0 };
    scale * (plug - sheared)
}

/// Centre and cross-section mean velocities of the law.
fn law_max_mean(th: &[f64; P], h: f64, tw: f64, c: f64) -> (f64, f64) {
    let (x0, n) = (th[I_X0], th[I_N]);
    let m = 1.0 / n;
    let scale = (tw / th[I_LNK].exp()).powf(m) * h / (m + 1.0);
    let w = 1.0 - x0;
    let max = scale * w.powf(m + 1.0);
    // Mean of (u − x0)^(m+1) over u ∈ [x0, 1]: in a slot du, in a pipe 2u du.
    let sheared = if c == 1.0 {
        w.powf(m + 2.0) / (m + 2.0)
    } else {
        2.0 * (w.powf(m + 3.0) / (m + 3.0) + x0 * w.powf(m + 2.0) / (m + 2.0))
    };
    (max, max - scale * sheared)
}

/// The points a fit sees.
#[derive(Debug, Clone)]
struct Data {
    y: Vec<f64>,
    v: Vec<f64>,
    /// `1/σ`, or 1 with unknown noise.
    w: Vec<f64>,
    h: f64,
    tw: f64,
    /// Bounds of the centre.
    yc_range: (f64, f64),
}

impl Data {
    fn residuals(&self, th: &[f64; P], r: &mut Vec<f64>) {
        r.clear();
        r.extend((0..self.y.len()).map(|i| self.residual(th, i)));
    }
}

impl LeastSquares for Data {
    fn points(&self) -> usize {
        self.y.len()
    }

    /// Weighted residual of point `i` under `th`.
    fn residual(&self, th: &[f64; P], i: usize) -> f64 {
        let s = (self.y[i] - th[I_YC]).abs();
        (self.v[i] - law_velocity(th, s, self.h, self.tw)) * self.w[i]
    }

    fn steps(&self, th: &[f64; P]) -> [f64; P] {
        [1e-7 * self.h, 1e-7, 1e-7, 1e-7 * th[I_N].max(0.1)]
    }

    fn project(&self, th: &mut [f64; P], free: &[bool; P]) {
        th[I_YC] = th[I_YC].clamp(self.yc_range.0, self.yc_range.1);
        th[I_X0] = if free[I_X0] {
            th[I_X0].clamp(0.0, X0_MAX)
        } else {
            0.0
        };
        th[I_N] = if free[I_N] {
            th[I_N].clamp(N_RANGE.0, N_RANGE.1)
        } else {
            1.0
        };
    }
}

/// One law's fit.
#[derive(Debug, Clone)]
struct LawFit {
    model: Model,
    th: [f64; P],
    free: [bool; P],
    chi2: f64,
    dof: usize,
}

impl Candidate for LawFit {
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

fn free_of(model: Model) -> [bool; P] {
    [true, model.has_yield(), true, model.has_n()]
}

/// Levenberg–Marquardt from `start` for `model`.
fn fit_law(d: &Data, model: Model, start: [f64; P]) -> Option<LawFit> {
    let free = free_of(model);
    let (th, chi2) = levmar::minimise(d, start, &free)?;
    Some(LawFit {
        model,
        th,
        free,
        chi2,
        dof: d.y.len() - levmar::free_index(&free).len(),
    })
}

/// Every law's best fit from a few starts, simplest first.
fn fit_all(d: &Data, start: [f64; P]) -> Vec<LawFit> {
    let best = |fits: Vec<Option<LawFit>>| {
        fits.into_iter()
            .flatten()
            .min_by(|a, b| a.chi2.total_cmp(&b.chi2))
    };
    let mut out = Vec::with_capacity(4);
    let Some(newt) = fit_law(d, Model::Newtonian, start) else {
        return out;
    };
    let with = |th: &[f64; P], x0: f64, n: f64| {
        let mut t = *th;
        t[I_X0] = x0;
        t[I_N] = n;
        t
    };
    let pl = best(
        [1.0, 0.6, 0.35]
            .iter()
            .map(|&n| fit_law(d, Model::PowerLaw, with(&newt.th, 0.0, n)))
            .collect(),
    );
    let bi = best(
        [0.05, 0.2, 0.45]
            .iter()
            .map(|&x0| fit_law(d, Model::Bingham, with(&newt.th, x0, 1.0)))
            .collect(),
    );
    let mut hb_starts = vec![with(&newt.th, 0.2, 0.6)];
    if let Some(p) = &pl {
        hb_starts.push(with(&p.th, 0.05, p.th[I_N]));
    }
    if let Some(b) = &bi {
        hb_starts.push(with(&b.th, b.th[I_X0], 0.8));
    }
    let hb = best(
        hb_starts
            .into_iter()
            .map(|s| fit_law(d, Model::HerschelBulkley, s))
            .collect(),
    );
    out.push(newt);
    out.extend(pl);
    out.extend(bi);
    out.extend(hb);
    out
}

/// Median of `x` (sorted in place); 0 for none.
fn median(x: &mut [f64]) -> f64 {
    if x.is_empty() {
        return 0.0;
    }
    x.sort_by(f64::total_cmp);
    let k = x.len() / 2;
    if x.len() % 2 == 1 {
        x[k]
    } else {
        0.5 * (x[k - 1] + x[k])
    }
}

/// One-sided p-value of too few runs of the residuals' signs in position
/// order (Wald–Wolfowitz): a law that misses the profile's shape leaves
/// long runs whatever the noise.
fn runs_p_value(signs_in_order: &[bool]) -> f64 {
    let n = signs_in_order.len() as f64;
    let pos = signs_in_order.iter().filter(|&&s| s).count() as f64;
    let neg = n - pos;
    if pos == 0.0 || neg == 0.0 || n < 3.0 {
        return 1.0;
    }
    let runs = 1.0 + signs_in_order.windows(2).filter(|w| w[0] != w[1]).count() as f64;
    let mean = 2.0 * pos * neg / n + 1.0;
    let var = 2.0 * pos * neg * (2.0 * pos * neg - n) / (n * n * (n - 1.0));
    if var <= 0.0 {
        return 1.0;
    }
    let z = (runs - mean) / var.sqrt();
    if z >= 0.0 {
        1.0
    } else {
        0.5 * stats::chi2_p_value(z * z, 1)
    }
}

fn finite_std(var: f64) -> Option<f64> {
    (var.is_finite() && var >= 0.0).then(|| var.sqrt())
}

fn check_setup(points: &[ProfilePoint], setup: &ProfileSetup) -> Result<bool, ProfileError> {
    let positive = |name: &'static str, v: f64| {
        if v.is_finite() && v > 0.0 {
            Ok(())
        } else {
            Err(ProfileError::Argument {
                name,
                range: "a positive number",
                value: v,
            })
        }
    };
    match setup.geometry {
        Geometry::Slot { width_m } => positive("--width", width_m)?,
        Geometry::Pipe { diameter_m } => positive("--diameter", diameter_m)?,
    }
    positive("--dp-per-m or --body-force", setup.stress_gradient_pa_m)?;
    positive("--outlier-z", setup.outlier_z)?;
    positive("max_n_std", setup.max_n_std)?;
    if !(setup.wall_band_fraction.is_finite() && (0.0..0.5).contains(&setup.wall_band_fraction)) {
        return Err(ProfileError::Argument {
            name: "--wall-band",
            range: "in [0, 0.5) (a fraction of the half-width)",
            value: setup.wall_band_fraction,
        });
    }
    let mut with_std = 0;
    for (index, p) in points.iter().enumerate() {
        if !(p.position_m.is_finite() && p.velocity_m_s.is_finite()) {
            return Err(ProfileError::Point {
                index,
                message: "position and velocity must be finite numbers",
            });
        }
        if let Some(s) = p.velocity_std_m_s {
            if !(s.is_finite() && s > 0.0) {
                return Err(ProfileError::Point {
                    index,
                    message: "velocity_std_m_s must be a positive number",
                });
            }
            with_std += 1;
        }
    }
    if with_std != 0 && with_std != points.len() {
        return Err(ProfileError::MixedStd);
    }
    if !points.iter().any(|p| p.velocity_m_s > 0.0) {
        return Err(ProfileError::NoFlow);
    }
    Ok(with_std > 0)
}

/// A first guess of the centre: the mean position of the points within
/// 10 % of the (95th-percentile) top velocity.
fn centre_guess(points: &[ProfilePoint]) -> (f64, f64) {
    let mut v: Vec<f64> = points.iter().map(|p| p.velocity_m_s).collect();
    v.sort_by(f64::total_cmp);
    let top = v[((v.len() as f64 * 0.95) as usize).min(v.len() - 1)];
    let near: Vec<f64> = points
        .iter()
        .filter(|p| p.velocity_m_s >= 0.9 * top)
        .map(|p| p.position_m)
        .collect();
    let yc = if near.is_empty() {
        points.iter().map(|p| p.position_m).sum::<f64>() / points.len() as f64
    } else {
        near.iter().sum::<f64>() / near.len() as f64
    };
    (yc, top)
}

/// The fit's points: inside the channel, past the wall bands, not rejected.
fn select(
    points: &[ProfilePoint],
    yc: f64,
    h: f64,
    band: f64,
    rejected: &[bool],
) -> (Vec<usize>, usize, usize) {
    let (mut used, mut in_band, mut outside) = (Vec::new(), 0, 0);
    for (i, p) in points.iter().enumerate() {
        let s = (p.position_m - yc).abs();
        if s > h {
            outside += 1;
        } else if s > h - band {
            in_band += 1;
        } else if !rejected[i] {
            used.push(i);
        }
    }
    (used, in_band, outside)
}

fn data_of(points: &[ProfilePoint], used: &[usize], base: &Data) -> Data {
    Data {
        y: used.iter().map(|&i| points[i].position_m).collect(),
        v: used.iter().map(|&i| points[i].velocity_m_s).collect(),
        w: used
            .iter()
            .map(|&i| points[i].velocity_std_m_s.map_or(1.0, |s| 1.0 / s))
            .collect(),
        ..base.clone()
    }
}

/// Analyse one profile.
pub fn analyse(
    points: &[ProfilePoint],
    setup: &ProfileSetup,
) -> Result<ProfileAnalysis, ProfileError> {
    let noise_known = check_setup(points, setup)?;
    let h = setup.geometry.half_width_m();
    let c = setup.geometry.stress_divisor();
    let tw = setup.stress_gradient_pa_m * h / c;
    let band = setup.wall_band_fraction * h;
    let (yc0, top) = centre_guess(points);
    let base = Data {
        y: Vec::new(),
        v: Vec::new(),
        w: Vec::new(),
        h,
        tw,
        yc_range: (yc0 - 0.5 * h, yc0 + 0.5 * h),
    };
    // A Newtonian start whose centre velocity is the top one.
    let start = [yc0, 0.0, (tw * h / (2.0 * top.max(1e-300))).ln(), 1.0];
    let too_few = |used: usize| ProfileError::TooFewPoints {
        given: points.len(),
        used,
        needed: MIN_POINTS,
    };

    // Centre, wall bands and outliers, from the richest law's fit.
    let mut rejected = vec![false; points.len()];
    let mut yc = yc0;
    let mut th = start;
    for _ in 0..=OUTLIER_ROUNDS {
        let (used, _, _) = select(points, yc, h, band, &rejected);
        if used.len() < MIN_POINTS {
            return Err(too_few(used.len()));
        }
        let d = data_of(points, &used, &base);
        let fits = fit_all(&d, [yc, th[I_X0], th[I_LNK], th[I_N]]);
        let Some(rich) = fits.last() else {
            return Err(too_few(used.len()));
        };
        th = rich.th;
        yc = th[I_YC];
        // Residuals of every point inside the bands, against the robust
        // scatter of the fitted ones.
        let mut r = Vec::new();
        d.residuals(&th, &mut r);
        let mut abs: Vec<f64> = r.iter().map(|x| x.abs()).collect();
        let floor = if noise_known { 1.0 } else { 1e-9 * top.abs() };
        let scale = (1.4826 * median(&mut abs)).max(floor);
        let mut next = vec![false; points.len()];
        for (i, p) in points.iter().enumerate() {
            let s = (p.position_m - yc).abs();
            if s > h - band {
                continue;
            }
            let w = p.velocity_std_m_s.map_or(1.0, |s| 1.0 / s);
            let res = (p.velocity_m_s - law_velocity(&th, s, h, tw)) * w;
            next[i] = res.abs() > setup.outlier_z * scale;
        }
        if next == rejected {
            break;
        }
        rejected = next;
    }
    let (used, in_band, outside) = select(points, yc, h, band, &rejected);
    if used.len() < MIN_POINTS {
        return Err(too_few(used.len()));
    }
    let d = data_of(points, &used, &base);
    let candidates = fit_all(&d, th);
    let chosen = tube_fit::choose(&candidates, noise_known)
        .ok_or_else(|| too_few(used.len()))?
        .clone();

    // Misfit and the type-A scale.
    let s2 = chosen.chi2 / chosen.dof.max(1) as f64;
    let mut r = Vec::new();
    d.residuals(&chosen.th, &mut r);
    let misfit = if noise_known {
        stats::chi2_gof_p_value(chosen.chi2, chosen.dof) < MISFIT_LEVEL
    } else {
        let mut order: Vec<usize> = (0..d.y.len()).collect();
        order.sort_by(|&a, &b| d.y[a].total_cmp(&d.y[b]));
        let signs: Vec<bool> = order.iter().map(|&i| r[i] > 0.0).collect();
        // Residuals at rounding level (exact data) have no shape to test.
        s2.sqrt() > 1e-9 * top.abs() && runs_p_value(&signs) < MISFIT_LEVEL
    };
    let scale_a = if noise_known {
        if misfit {
            s2.max(1.0)
        } else {
            1.0
        }
    } else {
        s2
    };
    let idx = levmar::free_index(&chosen.free);
    let (normal, _) = d.normal_equations(&chosen.th, &idx);
    let mut cov = tube_fit::invert_normal(&normal, idx.len());
    for row in cov.iter_mut() {
        for v in row.iter_mut() {
            *v *= scale_a;
        }
    }
    let std_of = |j: usize| {
        let mut g = [0.0; P];
        g[j] = 1.0;
        chosen.free[j]
            .then(|| finite_std(quad(&cov, &idx, &g)))
            .flatten()
    };
    // Could `n` have been told? The law with a free `n` that nests the
    // chosen one says: the power law a Newtonian fit, Herschel–Bulkley a
    // Bingham one (the tube asks Herschel–Bulkley for both: its few steps
    // seldom tell the power law apart, a profile's many points do).
    let nesting = if chosen.model.has_yield() {
        Model::HerschelBulkley
    } else {
        Model::PowerLaw
    };
    let n_std_resolvable = candidates
        .iter()
        .find(|f| f.model == nesting)
        .and_then(|f| {
            let fidx = levmar::free_index(&f.free);
            let (a, _) = d.normal_equations(&f.th, &fidx);
            let fc = tube_fit::invert_normal(&a, fidx.len());
            let p = fidx.iter().position(|&j| j == I_N)?;
            let s = if noise_known {
                1.0
            } else {
                f.chi2 / f.dof.max(1) as f64
            };
            finite_std(fc[p][p] * s)
        });
    let n_resolved = (chosen.model.has_n() && std_of(I_N).is_some())
        || n_std_resolvable.is_some_and(|s| s <= setup.max_n_std);
    let model = n_resolved.then_some(chosen.model);

    let th = chosen.th;
    let (x0, lnk, n) = (th[I_X0], th[I_LNK], th[I_N]);
    let k = lnk.exp();
    let m = 1.0 / n;
    let ln_rate_arg = (1.0 - x0).ln() + tw.ln() - lnk;
    let rate = (m * ln_rate_arg).exp();
    let mut g_rate = [0.0; P];
    g_rate[I_X0] = -m / (1.0 - x0) * rate;
    g_rate[I_LNK] = -m * rate;
    g_rate[I_N] = -m * m * ln_rate_arg * rate;
    let (max_v, mean_v) = law_max_mean(&th, h, tw, c);

    // Asymmetry: each half's scale against the fitted law.
    let side = |left: bool| {
        let (mut num, mut den, mut count) = (0.0, 0.0, 0usize);
        for i in 0..d.y.len() {
            if (d.y[i] < th[I_YC]) != left || d.y[i] == th[I_YC] {
                continue;
            }
            let f = law_velocity(&th, (d.y[i] - th[I_YC]).abs(), h, tw);
            let w2 = d.w[i] * d.w[i];
            num += w2 * f * d.v[i];
            den += w2 * f * f;
            count += 1;
        }
        (count >= 3 && den > 0.0).then(|| (num / den, scale_a / den))
    };
    let asymmetry = match (side(true), side(false)) {
        (Some((al, vl)), Some((ar, vr))) => Some((al - ar, (vl + vr).sqrt(), 0.5 * (al + ar))),
        _ => None,
    };
    let asymmetry_z = asymmetry.map(|(diff, sd, _)| if sd > 0.0 { diff / sd } else { 0.0 });

    let mut flags = Vec::new();
    if model.is_none() {
        flags.push(Flag::NUnresolved);
    }
    if misfit {
        flags.push(Flag::ModelMisfit);
    }
    if asymmetry.is_some_and(|(diff, sd, mid)| {
        diff.abs() > ASYMMETRY_MIN_REL * mid.abs()
            && stats::chi2_p_value((diff / sd.max(1e-300)).powi(2), 1) < ASYMMETRY_LEVEL
    }) {
        flags.push(Flag::ProfileAsymmetric);
    }
    let folded: Vec<(f64, f64, f64)> = used
        .iter()
        .map(|&i| {
            let p = &points[i];
            (
                (p.position_m - th[I_YC]).abs() / h,
                p.velocity_m_s,
                p.velocity_std_m_s.unwrap_or(0.0),
            )
        })
        .collect();
    if off_centre_maximum(&folded, noise_known) {
        flags.push(Flag::ProfileNotDeveloped);
    }

    let eq_3_8 = eq_3_8(
        points
            .iter()
            .zip(&rejected)
            .filter(|(_, &rej)| !rej)
            .map(|(p, _)| ((p.position_m - th[I_YC]).abs() / h, p.velocity_m_s))
            .filter(|&(u, _)| u <= 1.0),
        h,
        tw,
        c,
    );

    Ok(ProfileAnalysis {
        geometry: setup.geometry,
        stress_gradient_pa_m: setup.stress_gradient_pa_m,
        model,
        flow_behaviour_n: model.map(|_| n),
        flow_behaviour_n_std: model.and_then(|_| std_of(I_N)),
        consistency_k_pa_sn: model.map(|_| k),
        consistency_k_std_pa_sn: model.and_then(|_| std_of(I_LNK).map(|s| s * k)),
        yield_stress_pa: x0 * tw,
        yield_stress_std_pa: std_of(I_X0).map(|s| s * tw),
        wall_shear_stress_pa: tw,
        wall_shear_rate_1_s: rate,
        wall_shear_rate_std_1_s: finite_std(quad(&cov, &idx, &g_rate)),
        plug_width_m: 2.0 * x0 * h,
        plug_width_std_m: std_of(I_X0).map(|s| 2.0 * h * s),
        centre_m: th[I_YC],
        centre_std_m: std_of(I_YC),
        max_velocity_m_s: max_v,
        mean_velocity_m_s: mean_v,
        fit_chi2_per_dof: s2,
        noise_known,
        asymmetry_z,
        eq_3_8,
        wall_band_m: band,
        points: PointCounts {
            given: points.len(),
            used: used.len(),
            wall_band: in_band,
            outside_channel: outside,
            outliers: rejected.iter().filter(|&&r| r).count(),
        },
        flags,
    })
}

/// Whether the folded profile (`u = s/h`, velocity, σ or 0) has its
/// maximum significantly off the centre: a ring of width 0.1 h between
/// 0.15 h and 0.75 h whose mean exceeds the centre's (`u ≤ 0.15`) by more
/// than 0.5 % at 0.1 % significance.
fn off_centre_maximum(folded: &[(f64, f64, f64)], noise_known: bool) -> bool {
    // Mean and its variance of the points in [lo, hi).
    let mean_of = |lo: f64, hi: f64| {
        let pts: Vec<&(f64, f64, f64)> = folded
            .iter()
            .filter(|(u, _, _)| *u >= lo && *u < hi)
            .collect();
        if pts.len() < 3 {
            return None;
        }
        if noise_known {
            let wsum: f64 = pts.iter().map(|p| 1.0 / (p.2 * p.2)).sum();
            let mean = pts.iter().map(|p| p.1 / (p.2 * p.2)).sum::<f64>() / wsum;
            Some((mean, 1.0 / wsum))
        } else {
            let k = pts.len() as f64;
            let mean = pts.iter().map(|p| p.1).sum::<f64>() / k;
            let var = pts.iter().map(|p| (p.1 - mean).powi(2)).sum::<f64>() / (k - 1.0);
            Some((mean, var / k))
        }
    };
    let Some((centre, var_c)) = mean_of(0.0, 0.15) else {
        return false;
    };
    let z_crit = stats::normal_quantile(1.0 - 0.001);
    (0..6).any(|k| {
        let lo = 0.15 + 0.1 * k as f64;
        mean_of(lo, lo + 0.1).is_some_and(|(ring, var_r)| {
            let diff = ring - centre;
            diff > 0.005 * centre.abs() && diff > z_crit * (var_c + var_r).sqrt()
        })
    })
}

/// Eq 3.8 from the points folded about the centre (`u = s/h`, velocity):
/// `v_max` the mean of the points within 0.1 h of the centre (else the
/// nearest), `v_av` the cross-section mean of the points joined by straight
/// lines, flat to the centre and to zero at the wall.
fn eq_3_8(folded: impl Iterator<Item = (f64, f64)>, h: f64, tw: f64, c: f64) -> Eq38 {
    let mut pts: Vec<(f64, f64)> = folded.collect();
    pts.sort_by(|a, b| a.0.total_cmp(&b.0));
    let near: Vec<f64> = pts.iter().filter(|p| p.0 <= 0.1).map(|p| p.1).collect();
    let v_max = if near.is_empty() {
        pts.first().map_or(0.0, |p| p.1)
    } else {
        near.iter().sum::<f64>() / near.len() as f64
    };
    // ∫ v dA / A over u ∈ [0, 1]: weight 1 in a slot, 2u in a pipe.
    let weight = |u: f64| if c == 1.0 { 1.0 } else { 2.0 * u };
    let mut knots: Vec<(f64, f64)> = Vec::with_capacity(pts.len() + 2);
    if let Some(first) = pts.first() {
        knots.push((0.0, first.1));
    }
    knots.extend(pts.iter().copied());
    knots.push((1.0, 0.0));
    let mut mean = 0.0;
    for w in knots.windows(2) {
        let ((u0, v0), (u1, v1)) = (w[0], w[1]);
        // Simpson on each straight piece (exact for the linear × linear).
        let um = 0.5 * (u0 + u1);
        let vm = 0.5 * (v0 + v1);
        mean += (u1 - u0) / 6.0 * (v0 * weight(u0) + 4.0 * vm * weight(um) + v1 * weight(u1));
    }
    let ratio = v_max / mean;
    let top = c + 1.0;
    let n = (ratio > 1.0 && ratio < top).then(|| (ratio - 1.0) / (top - ratio));
    let k = n.map(|n| tw / (mean * (top * n + 1.0) / (n * h)).powf(n));
    Eq38 {
        velocity_ratio: ratio,
        flow_behaviour_n: n,
        consistency_k_pa_sn: k,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_law_is_eq_3_6_for_a_power_law_and_its_means_are_eq_3_7() {
        // Slot, power law: v(y) = n/(n+1) (ρg/M)^(1/n) ((w/2)^((n+1)/n) − y^((n+1)/n)).
        let (w, rho_g, m_cons, n) = (0.01_f64, 9810.0_f64, 2.0_f64, 0.6_f64);
        let h = w / 2.0;
        let th = [0.0, 0.0, m_cons.ln(), n];
        for y in [0.0_f64, 0.001, 0.003, 0.0049] {
            let want = n / (n + 1.0)
                * (rho_g / m_cons).powf(1.0 / n)
                * (h.powf((n + 1.0) / n) - y.powf((n + 1.0) / n));
            let got = law_velocity(&th, y, h, rho_g * h);
            assert!(
                (got - want).abs() < 1e-12 * want.max(1e-9),
                "{y}: {got} {want}"
            );
        }
        let (vmax, vav) = law_max_mean(&th, h, rho_g * h, 1.0);
        let want_max: f64 = n / (n + 1.0) * (w / 2.0) * (rho_g * w / (2.0 * m_cons)).powf(1.0 / n);
        let want_av: f64 =
            n / (2.0 * n + 1.0) * (w / 2.0) * (rho_g * w / (2.0 * m_cons)).powf(1.0 / n);
        assert!((vmax - want_max).abs() < 1e-12 * want_max);
        assert!((vav - want_av).abs() < 1e-12 * want_av);
        // Pipe, Newtonian: Hagen–Poiseuille, v_av = G R²/(8μ), v_max twice it.
        let (r, g, mu) = (0.02_f64, 500.0_f64, 0.05_f64);
        let th = [0.0, 0.0, mu.ln(), 1.0];
        let (vmax, vav) = law_max_mean(&th, r, g * r / 2.0, 2.0);
        assert!((vav - g * r * r / (8.0 * mu)).abs() < 1e-12 * vav);
        assert!((vmax - 2.0 * vav).abs() < 1e-12 * vmax);
    }

    #[test]
    fn too_few_runs_is_a_small_p_value_and_alternating_signs_are_not() {
        let long: Vec<bool> = (0..40).map(|i| i < 20).collect();
        assert!(runs_p_value(&long) < 1e-6);
        let alt: Vec<bool> = (0..40).map(|i| i % 2 == 0).collect();
        assert_eq!(runs_p_value(&alt), 1.0);
    }

    #[test]
    fn bad_setups_are_refused_naming_the_option() {
        let pts: Vec<ProfilePoint> = (0..10)
            .map(|i| ProfilePoint {
                position_m: i as f64 * 1e-3,
                velocity_m_s: 1.0,
                velocity_std_m_s: None,
            })
            .collect();
        let mut s = ProfileSetup::new(Geometry::Slot { width_m: 0.01 }, 100.0);
        s.stress_gradient_pa_m = -1.0;
        let e = analyse(&pts, &s).unwrap_err().to_string();
        assert!(e.contains("--dp-per-m"), "{e}");
        let s = ProfileSetup::new(Geometry::Pipe { diameter_m: 0.0 }, 100.0);
        assert!(analyse(&pts, &s)
            .unwrap_err()
            .to_string()
            .contains("--diameter"));
        let mut s = ProfileSetup::new(Geometry::Slot { width_m: 0.01 }, 100.0);
        s.wall_band_fraction = 0.5;
        assert!(analyse(&pts, &s)
            .unwrap_err()
            .to_string()
            .contains("--wall-band"));
        let s = ProfileSetup::new(Geometry::Slot { width_m: 0.01 }, 100.0);
        let mut mixed = pts.clone();
        mixed[3].velocity_std_m_s = Some(0.01);
        assert_eq!(analyse(&mixed, &s), Err(ProfileError::MixedStd));
        let mut nan = pts.clone();
        nan[2].velocity_m_s = f64::NAN;
        assert!(matches!(
            analyse(&nan, &s),
            Err(ProfileError::Point { index: 2, .. })
        ));
        let still: Vec<ProfilePoint> = pts
            .iter()
            .map(|p| ProfilePoint {
                velocity_m_s: 0.0,
                ..*p
            })
            .collect();
        assert_eq!(analyse(&still, &s), Err(ProfileError::NoFlow));
        assert!(matches!(
            analyse(&pts[..4], &s),
            Err(ProfileError::TooFewPoints {
                needed: MIN_POINTS,
                ..
            })
        ));
    }
}
