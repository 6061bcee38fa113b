//! Calibration of a Marsh station's tube on a reference fluid: pure
//! functions, SI units, no I/O and no clock (the shell gives the timestamp
//! and stores the file, `calibration_file`).
//!
//! From the steps of N cycles on a fluid of known viscosity (water at its
//! temperature, or a certified oil) the tube's effective diameter `d_eff`
//! and its entrance coefficient `k_entrance` are fitted, with standard
//! uncertainties, by weighted least squares on
//!
//! `Δp_i = 128 η_i l Q_i/(π d_eff⁴) + (α + k_entrance) ρ_i v̄_i²/2`,
//! `v̄_i = 4 Q_i/(π d_eff²)`, α = 2 (a Newtonian reference).
//!
//! Both terms go as `d_eff⁻⁴`, so with `a = (d_nom/d_eff)⁴` and
//! `b = a (α + k_entrance)` the model is linear in `(a, b)`. The length `l`
//! is measured (a tape is good to 0.1 % over 2 m) and the diameter is the
//! calibrated one: `η ∝ d⁴`, so a 0.5 % error in `d` is a 2 % error in `η`,
//! and with `d_eff` the tube's `τ_w = Δp d/(4l)` and `γ̇ = 32Q/(πd³)` stay
//! consistent for non-Newtonian muds (a calibrated tube constant alone would
//! fix η of a Newtonian fluid but split its error between τ_w and γ̇).
//!
//! Gains of the pressure gauges and flow meter are absorbed in `d_eff`: the
//! same instruments measure afterwards.

pub use crate::config::{CalibrationConfig, ReferenceFluid};
use serde::{Deserialize, Serialize};

/// The exit kinetic-energy coefficient of a Newtonian reference fluid's
/// developed profile.
pub const ALPHA_NEWTONIAN: f64 = 2.0;

/// Water's viscosity at 20 °C and 0.1 MPa, ISO/TR 3666:1998 (the reference
/// value of viscometer calibration), Pa·s.
pub const WATER_VISCOSITY_20C_PA_S: f64 = 1.0016e-3;

/// Relative standard uncertainty given to [`water_viscosity_pa_s`]: the
/// reference value's (0.17 % expanded, k = 2, ISO/TR 3666) and the
/// correlation's (under 0.13 % over 10–70 °C) in quadrature, rounded up.
pub const WATER_CORRELATION_REL_STD: f64 = 1.2e-3;

/// Viscosity of liquid water at 0.1 MPa (Pa·s), relative to the 20 °C
/// value `η_20` = 1.0016 mPa·s of ISO/TR 3666 by the NBS correlations
/// printed with it in the handbooks (J. F. Swindells, NBS; R. C. Hardy and
/// R. L. Cottington, J. Res. NBS 42, 573 (1949)):
///
/// - 20–100 °C (Swindells): `log10(η_t/η_20) = (1.3272 (20 − t) −
///   0.001053 (t − 20)²)/(t + 105)`;
/// - 0–20 °C (Hardy & Cottington): `log10 η_cP = 1301/(998.333 + 8.1855 (t −
///   20) + 0.00585 (t − 20)²) − 3.30233`, scaled to the same `η_20`.
///
/// Against the standard values (IAPWS 2008 at 0.1 MPa): within 0.06 % over
/// 10–60 °C, 0.10 % at 65 °C and 0.13 % at 70 °C (the test checks). Not the
/// IAPWS formulation itself (the simulator's), so the station's reference
/// is independent of it. Outside 0–100 °C it extrapolates.
pub fn water_viscosity_pa_s(temperature_c: f64) -> f64 {
    let t = temperature_c;
    if t >= 20.0 {
        let e = (1.3272 * (20.0 - t) - 0.001053 * (t - 20.0).powi(2)) / (t + 105.0);
        WATER_VISCOSITY_20C_PA_S * 10f64.powf(e)
    } else {
        let hc = |t: f64| {
            10f64.powf(
                1301.0 / (998.333 + 8.1855 * (t - 20.0) + 0.00585 * (t - 20.0).powi(2)) - 3.30233,
            )
        };
        WATER_VISCOSITY_20C_PA_S * hc(t) / hc(20.0)
    }
}

/// The reference viscosity at `temperature_c` and its relative standard
/// uncertainty (the correlation's or certificate's and the
/// temperature's, `temperature_std_c` the temperature's σ). `None` for
/// oil without a certified viscosity.
pub fn reference_viscosity(
    cfg: &CalibrationConfig,
    fluid: ReferenceFluid,
    temperature_c: f64,
    temperature_std_c: f64,
) -> Option<(f64, f64)> {
    match fluid {
        ReferenceFluid::Water => {
            let eta = water_viscosity_pa_s(temperature_c);
            let h = 0.05;
            let dln = (water_viscosity_pa_s(temperature_c + h).ln()
                - water_viscosity_pa_s(temperature_c - h).ln())
                / (2.0 * h);
            let rel =
                (WATER_CORRELATION_REL_STD.powi(2) + (dln * temperature_std_c).powi(2)).sqrt();
            Some((eta, rel))
        }
        ReferenceFluid::Oil => {
            let eta_ref = cfg.oil_viscosity_pa_s?;
            let b = cfg.oil_temperature_coeff_1_c;
            let eta = eta_ref * (-b * (temperature_c - cfg.oil_reference_temperature_c)).exp();
            let rel = (cfg.oil_viscosity_rel_std.powi(2) + (b * temperature_std_c).powi(2)).sqrt();
            Some((eta, rel))
        }
    }
}

/// One step of a calibration cycle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CalibrationStep {
    /// Mean flow (meter 9), zero-corrected.
    pub flow_m3_s: f64,
    /// Its standard error.
    pub flow_sem_m3_s: f64,
    /// Mean raw Δp (no end-loss correction).
    pub dp_pa: f64,
    /// Its standard error.
    pub dp_sem_pa: f64,
    /// Density of the fluid (the cycle's).
    pub density_kg_m3: f64,
    /// Reference viscosity at the step's temperature.
    pub viscosity_pa_s: f64,
}

/// Why the fit cannot be made.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CalibrationError {
    /// No steps at all.
    #[error("no steps to calibrate on")]
    NoSteps,
    /// A step with zero, negative or non-finite flow, Δp, density or viscosity.
    #[error("step {index}: {what} must be a positive number, got {value}")]
    BadStep {
        /// Step index, from 0.
        index: usize,
        /// Which input.
        what: &'static str,
        /// Its value.
        value: f64,
    },
    /// The flows do not differ enough to separate the viscous term (∝ Q)
    /// from the end loss (∝ Q²).
    #[error(
        "the steps need at least two distinct flows (got {distinct}); run more pressure steps"
    )]
    OneFlow {
        /// Distinct flows found.
        distinct: usize,
    },
    /// The tube length or nominal diameter is not positive.
    #[error("tube {what} must be positive, got {value}")]
    BadTube {
        /// `length` or `diameter`.
        what: &'static str,
        /// Its value.
        value: f64,
    },
    /// Oil was chosen without a certified viscosity in the configuration.
    #[error(
        "calibration on oil needs calibration.oil_viscosity_pa_s in the station's configuration"
    )]
    NoReference,
    /// The fit gave a non-physical viscous term (a negative tube constant).
    #[error("the fit gave no positive viscous term: the steps are not laminar flow of the reference fluid")]
    Degenerate,
}

/// The fitted tube.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationFit {
    /// Effective inner diameter.
    pub d_eff_m: f64,
    /// Its standard uncertainty.
    pub d_eff_std_m: f64,
    /// Entrance coefficient over the exit kinetic energy α.
    pub k_entrance: f64,
    /// Its standard uncertainty.
    pub k_entrance_std: f64,
    /// Correlation coefficient of `d_eff` and `k_entrance`.
    pub correlation: f64,
    /// Residual of each step, measured minus fitted Δp.
    pub residuals_pa: Vec<f64>,
    /// `χ²/dof` of the fit (with known noise).
    pub chi2_per_dof: Option<f64>,
    /// Steps fitted.
    pub steps: usize,
}

/// Fit `d_eff` and `k_entrance` to `steps` on a tube of measured length
/// `length_m` and nominal diameter `nominal_diameter_m` (the scale of the
/// fit only). `viscosity_rel_std` is the reference viscosity's relative
/// standard uncertainty, common to all steps (type B). Weights come from the
/// steps' standard errors (Δp's and, through the slope, Q's); the statistical
/// covariance is scaled up by `χ²/dof` when that exceeds 1 (Birge), and with
/// no standard errors the residual scatter stands in for the noise.
pub fn fit(
    steps: &[CalibrationStep],
    length_m: f64,
    nominal_diameter_m: f64,
    viscosity_rel_std: f64,
) -> Result<CalibrationFit, CalibrationError> {
    if steps.is_empty() {
        return Err(CalibrationError::NoSteps);
    }
    for (what, value) in [("length", length_m), ("diameter", nominal_diameter_m)] {
        if !(value.is_finite() && value > 0.0) {
            return Err(CalibrationError::BadTube { what, value });
        }
    }
    for (index, s) in steps.iter().enumerate() {
        for (what, value) in [
            ("flow", s.flow_m3_s),
            ("Δp", s.dp_pa),
            ("density", s.density_kg_m3),
            ("viscosity", s.viscosity_pa_s),
        ] {
            if !(value.is_finite() && value > 0.0) {
                return Err(CalibrationError::BadStep { index, what, value });
            }
        }
        for (what, value) in [("flow σ", s.flow_sem_m3_s), ("Δp σ", s.dp_sem_pa)] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(CalibrationError::BadStep { index, what, value });
            }
        }
    }
    let q_max = steps.iter().map(|s| s.flow_m3_s).fold(0.0, f64::max);
    let mut distinct: Vec<f64> = Vec::new();
    for s in steps {
        if !distinct
            .iter()
            .any(|q| (q - s.flow_m3_s).abs() <= 0.02 * q_max)
        {
            distinct.push(s.flow_m3_s);
        }
    }
    if distinct.len() < 2 {
        return Err(CalibrationError::OneFlow {
            distinct: distinct.len(),
        });
    }
    let noise_known = steps.iter().all(|s| s.dp_sem_pa > 0.0);
    let lin = Linear::new(steps, length_m, nominal_diameter_m);
    // Unweighted first, then weights from the first fit's slope dΔp/dQ.
    let first = lin
        .solve(&vec![1.0; steps.len()])
        .ok_or(CalibrationError::Degenerate)?;
    let w: Vec<f64> = if noise_known {
        steps
            .iter()
            .zip(&lin.rows)
            .map(|(s, &(x, y))| {
                let slope = (first.a * x + 2.0 * first.b * y) / s.flow_m3_s;
                1.0 / (s.dp_sem_pa.powi(2) + (slope * s.flow_sem_m3_s).powi(2))
            })
            .collect()
    } else {
        vec![1.0; steps.len()]
    };
    let main = lin.solve(&w).ok_or(CalibrationError::Degenerate)?;
    let dof = steps.len().saturating_sub(2);
    let chi2_per_dof = (dof > 0).then(|| main.chi2 / dof as f64);
    let scale = match (noise_known, chi2_per_dof) {
        (true, Some(r)) => r.max(1.0),
        (true, None) => 1.0,
        (false, Some(r)) => r,
        // Two unweighted points: no noise estimate at all.
        (false, None) => f64::INFINITY,
    };
    let (d, k_total) = main
        .physical(nominal_diameter_m)
        .ok_or(CalibrationError::Degenerate)?;
    // Gradients of (d, k) in (a, b).
    let (a, b) = (main.a, main.b);
    let gd = [-d / (4.0 * a), 0.0];
    let gk = [-b / (a * a), 1.0 / a];
    let c = main.cov;
    let quad = |g: [f64; 2], h: [f64; 2]| {
        g[0] * (c[0][0] * h[0] + c[0][1] * h[1]) + g[1] * (c[1][0] * h[0] + c[1][1] * h[1])
    };
    let mut var_d = scale * quad(gd, gd);
    let mut var_k = scale * quad(gk, gk);
    let correlation = quad(gd, gk) / (quad(gd, gd) * quad(gk, gk)).sqrt().max(1e-300);
    // The reference viscosity, common to every step: refit at η (1 ± u).
    if viscosity_rel_std > 0.0 {
        let shifted = |f: f64| {
            let l = Linear {
                rows: lin.rows.iter().map(|&(x, y)| (x * f, y)).collect(),
                dp: lin.dp.clone(),
            };
            l.solve(&w)?.physical(nominal_diameter_m)
        };
        if let (Some(hi), Some(lo)) = (
            shifted(1.0 + viscosity_rel_std),
            shifted(1.0 - viscosity_rel_std),
        ) {
            var_d += (0.5 * (hi.0 - lo.0)).powi(2);
            var_k += (0.5 * (hi.1 - lo.1)).powi(2);
        }
    }
    let residuals_pa = lin
        .rows
        .iter()
        .zip(&lin.dp)
        .map(|(&(x, y), dp)| dp - (a * x + b * y))
        .collect();
    Ok(CalibrationFit {
        d_eff_m: d,
        d_eff_std_m: var_d.sqrt(),
        k_entrance: k_total - ALPHA_NEWTONIAN,
        k_entrance_std: var_k.sqrt(),
        correlation,
        residuals_pa,
        chi2_per_dof: chi2_per_dof.filter(|_| noise_known),
        steps: steps.len(),
    })
}

/// The model `Δp = a X + b Y` row by row.
struct Linear {
    /// `(X_i, Y_i)`: `128 η l Q/(π d_nom⁴)` and `8 ρ Q²/(π² d_nom⁴)`.
    rows: Vec<(f64, f64)>,
    dp: Vec<f64>,
}

/// A weighted solution of [`Linear`].
struct Solved {
    a: f64,
    b: f64,
    chi2: f64,
    /// Covariance of `(a, b)` from the weights.
    cov: [[f64; 2]; 2],
}

impl Solved {
    /// `(d_eff, α + k_entrance)`; `None` unless `a > 0`.
    fn physical(&self, nominal_diameter_m: f64) -> Option<(f64, f64)> {
        (self.a > 0.0).then(|| (nominal_diameter_m * self.a.powf(-0.25), self.b / self.a))
    }
}

impl Linear {
    fn new(steps: &[CalibrationStep], length_m: f64, d_nom: f64) -> Self {
        let pi = std::f64::consts::PI;
        let d4 = d_nom.powi(4);
        Linear {
            rows: steps
                .iter()
                .map(|s| {
                    let q = s.flow_m3_s;
                    (
                        128.0 * s.viscosity_pa_s * length_m * q / (pi * d4),
                        8.0 * s.density_kg_m3 * q * q / (pi * pi * d4),
                    )
                })
                .collect(),
            dp: steps.iter().map(|s| s.dp_pa).collect(),
        }
    }

    /// Weighted least squares of `(a, b)`; `None` when singular.
    fn solve(&self, w: &[f64]) -> Option<Solved> {
        let (mut sxx, mut sxy, mut syy, mut sxd, mut syd) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for ((&(x, y), &d), &wi) in self.rows.iter().zip(&self.dp).zip(w) {
            sxx += wi * x * x;
            sxy += wi * x * y;
            syy += wi * y * y;
            sxd += wi * x * d;
            syd += wi * y * d;
        }
        let det = sxx * syy - sxy * sxy;
        if !(det.is_finite() && det > 1e-12 * sxx * syy) {
            return None;
        }
        let a = (syy * sxd - sxy * syd) / det;
        let b = (sxx * syd - sxy * sxd) / det;
        let chi2 = self
            .rows
            .iter()
            .zip(&self.dp)
            .zip(w)
            .map(|((&(x, y), &d), &wi)| wi * (d - a * x - b * y).powi(2))
            .sum();
        let cov = [[syy / det, -sxy / det], [-sxy / det, sxx / det]];
        Some(Solved { a, b, chi2, cov })
    }
}

/// A calibration in progress on one station: the calibration cycles'
/// records go in, the [`Calibration`] comes out once `cycles` are in.
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrationRun {
    station: String,
    at: String,
    fluid: ReferenceFluid,
    cfg: CalibrationConfig,
    cycles_wanted: u32,
    tube_length_m: f64,
    diameter_before_m: f64,
    steps: Vec<CalibrationStep>,
    /// Per cycle used: temperature, its σ, whether measured.
    temperatures: Vec<(f64, f64, bool)>,
    cycles: usize,
    /// Cycles that gave no step to use (no density, no flowing step).
    unusable: usize,
}

impl CalibrationRun {
    /// A run of `cycles` cycles on `fluid` for the station configured as
    /// `station`, started at `at` (the shell's timestamp, RFC 3339).
    pub fn new(
        station: &crate::config::StationConfig,
        fluid: ReferenceFluid,
        cycles: u32,
        at: String,
    ) -> Self {
        CalibrationRun {
            station: station.name.clone(),
            at,
            fluid,
            cfg: station.calibration.clone(),
            cycles_wanted: cycles.max(1),
            tube_length_m: station.tube_length_m,
            diameter_before_m: station.tube_diameter_m,
            steps: Vec::new(),
            temperatures: Vec::new(),
            cycles: 0,
            unusable: 0,
        }
    }

    /// Cycles in so far, and wanted.
    pub fn progress(&self) -> (usize, u32) {
        (self.cycles, self.cycles_wanted)
    }

    /// The reference fluid.
    pub fn fluid(&self) -> ReferenceFluid {
        self.fluid
    }

    fn fluid_viscosity(&self, t: f64, t_std: f64) -> Option<(f64, f64)> {
        reference_viscosity(&self.cfg, self.fluid, t, t_std)
    }

    /// Take a calibration cycle: its density, its temperature and σ (none:
    /// the configured one) and its steps `(Q, σQ, raw Δp, σΔp)`; `true` once
    /// enough cycles are in. A cycle without a density or a step counts but
    /// gives no step.
    pub fn add(
        &mut self,
        density_kg_m3: Option<f64>,
        temperature_c: Option<(f64, Option<f64>)>,
        steps: &[(f64, f64, f64, f64)],
    ) -> bool {
        self.cycles += 1;
        let (t, t_std, measured) = match temperature_c {
            Some((t, u)) if t.is_finite() => (
                t,
                u.filter(|u| u.is_finite())
                    .unwrap_or(self.cfg.temperature_std_c),
                true,
            ),
            _ => (self.cfg.temperature_c, self.cfg.temperature_std_c, false),
        };
        let eta = self.fluid_viscosity(t, t_std).map(|(eta, _)| eta);
        match (density_kg_m3, eta) {
            (Some(rho), Some(eta)) if !steps.is_empty() => {
                self.temperatures.push((t, t_std, measured));
                self.steps
                    .extend(steps.iter().map(|&(q, q_sem, dp, dp_sem)| CalibrationStep {
                        flow_m3_s: q,
                        flow_sem_m3_s: q_sem,
                        dp_pa: dp,
                        dp_sem_pa: dp_sem,
                        density_kg_m3: rho,
                        viscosity_pa_s: eta,
                    }));
            }
            _ => self.unusable += 1,
        }
        self.cycles >= self.cycles_wanted as usize
    }

    /// Fit the steps so far.
    pub fn finish(&self) -> Result<Calibration, CalibrationError> {
        let n = self.temperatures.len().max(1) as f64;
        let t_mean = self.temperatures.iter().map(|t| t.0).sum::<f64>() / n;
        let t_std = (self.temperatures.iter().map(|t| t.1 * t.1).sum::<f64>() / n).sqrt();
        let measured = !self.temperatures.is_empty() && self.temperatures.iter().all(|t| t.2);
        let (t_mean, t_std) = if self.temperatures.is_empty() {
            (self.cfg.temperature_c, self.cfg.temperature_std_c)
        } else {
            (t_mean, t_std)
        };
        let (eta, rel) = self
            .fluid_viscosity(t_mean, t_std)
            .ok_or(CalibrationError::NoReference)?;
        let f = fit(&self.steps, self.tube_length_m, self.diameter_before_m, rel)?;
        Ok(Calibration {
            station: self.station.clone(),
            at: self.at.clone(),
            fluid: self.fluid,
            temperature_c: t_mean,
            temperature_std_c: t_std,
            temperature_source: if measured { "measured" } else { "configured" }.into(),
            reference_viscosity_pa_s: eta,
            tube_length_m: self.tube_length_m,
            nominal_diameter_m: self.diameter_before_m,
            d_eff_m: f.d_eff_m,
            d_eff_std_m: f.d_eff_std_m,
            k_entrance: f.k_entrance,
            k_entrance_std: f.k_entrance_std,
            correlation: f.correlation,
            cycles: self.cycles,
            steps: f.steps,
            residuals_pa: f.residuals_pa,
            chi2_per_dof: f.chi2_per_dof,
        })
    }
}

/// Why a calibration cannot be started as asked.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RequestError {
    /// `cycles` out of range.
    #[error("cycles must be 1 to 1000, got {0}")]
    Cycles(u32),
    /// The station's configuration with the request's values is not valid
    /// (oil without its certified viscosity, …).
    #[error(transparent)]
    Config(#[from] crate::config::ConfigError),
}

/// The station configuration `cfg` with a calibration's overrides (fluid,
/// cycles, certified oil viscosity) applied and checked, and the fluid and
/// cycles to run.
pub fn configure(
    mut cfg: crate::config::StationConfig,
    fluid: Option<ReferenceFluid>,
    cycles: Option<u32>,
    oil_viscosity_pa_s: Option<f64>,
) -> Result<(crate::config::StationConfig, ReferenceFluid, u32), RequestError> {
    if let Some(f) = fluid {
        cfg.calibration.fluid = f;
    }
    if let Some(c) = cycles {
        if !(1..=1000).contains(&c) {
            return Err(RequestError::Cycles(c));
        }
        cfg.calibration.cycles = c;
    }
    if oil_viscosity_pa_s.is_some() {
        cfg.calibration.oil_viscosity_pa_s = oil_viscosity_pa_s;
    }
    cfg.validate()?;
    let (fluid, cycles) = (cfg.calibration.fluid, cfg.calibration.cycles);
    Ok((cfg, fluid, cycles))
}

/// A calibration asked for over the control channel (`POST
/// /stations/{name}/calibrate`).
#[derive(Debug, Clone, PartialEq)]
pub struct CalibrateRequest {
    /// Reference fluid (default: the station's `calibration.fluid`).
    pub fluid: Option<ReferenceFluid>,
    /// Cycles (default: the station's `calibration.cycles`).
    pub cycles: Option<u32>,
    /// The shell's timestamp of the request (RFC 3339).
    pub at: String,
}

/// A station's calibration as stored in `<data_dir>/calibration/<station>.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Calibration {
    /// Station name.
    pub station: String,
    /// When it was made (RFC 3339, UTC, from the shell's clock).
    pub at: String,
    /// Reference fluid.
    pub fluid: ReferenceFluid,
    /// Mean temperature of the reference fluid.
    pub temperature_c: f64,
    /// Its standard uncertainty.
    pub temperature_std_c: f64,
    /// Where the temperature came from: `measured` (the records') or
    /// `configured` (`calibration.temperature_c`: the records had none).
    pub temperature_source: String,
    /// Reference viscosity at that temperature.
    pub reference_viscosity_pa_s: f64,
    /// The tube's measured length the fit used.
    pub tube_length_m: f64,
    /// The diameter the station had before (its nominal one, or an earlier
    /// calibration's).
    pub nominal_diameter_m: f64,
    /// The fitted effective diameter.
    pub d_eff_m: f64,
    /// Its standard uncertainty.
    pub d_eff_std_m: f64,
    /// The fitted entrance coefficient (over α = 2).
    pub k_entrance: f64,
    /// Its standard uncertainty.
    pub k_entrance_std: f64,
    /// Correlation of the two.
    pub correlation: f64,
    /// Cycles used.
    pub cycles: usize,
    /// Steps used.
    pub steps: usize,
    /// Residuals, measured minus fitted Δp, per step.
    pub residuals_pa: Vec<f64>,
    /// `χ²/dof` of the fit.
    pub chi2_per_dof: Option<f64>,
}

impl Calibration {
    /// Checks a loaded file: the values a station would run on.
    pub fn problem(&self) -> Option<String> {
        for (what, v) in [
            ("d_eff_m", self.d_eff_m),
            ("tube_length_m", self.tube_length_m),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Some(format!("{what} must be a positive number, got {v}"));
            }
        }
        for (what, v) in [
            ("d_eff_std_m", self.d_eff_std_m),
            ("k_entrance_std", self.k_entrance_std),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Some(format!("{what} must be a non-negative number, got {v}"));
            }
        }
        if !self.k_entrance.is_finite() {
            return Some(format!(
                "k_entrance must be a number, got {}",
                self.k_entrance
            ));
        }
        None
    }

    /// What a record cites of it.
    pub fn cite(&self) -> CalibrationCite {
        CalibrationCite {
            source: CalibrationSource::Calibrated,
            at: Some(self.at.clone()),
            fluid: Some(self.fluid),
            temperature_c: Some(self.temperature_c),
            d_eff_m: self.d_eff_m,
            k_entrance: self.k_entrance,
            problem: None,
        }
    }

    /// Configure `cfg` with it: the diameter becomes `d_eff`, `k_entrance`
    /// and its σ the fitted ones, the tube constant's relative σ that of
    /// `d_eff⁴`. The length stays the configured one (the file's is what
    /// the fit used; a changed length voids it, see [`Calibration::length_matches`]).
    pub fn apply(&self, cfg: &mut crate::config::StationConfig) {
        cfg.tube_diameter_m = self.d_eff_m;
        cfg.k_entrance = self.k_entrance;
        cfg.k_entrance_std = self.k_entrance_std;
        cfg.tube_constant_rel_std = 4.0 * self.d_eff_std_m / self.d_eff_m;
    }

    /// Whether it was fitted with the configured length (within 1e-6 rel).
    pub fn length_matches(&self, tube_length_m: f64) -> bool {
        (self.tube_length_m - tube_length_m).abs() <= 1e-6 * tube_length_m
    }
}

/// Where a record's tube constants come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CalibrationSource {
    /// The configured nominal diameter and `k_entrance` (no calibration
    /// file, or one that could not be used).
    Nominal,
    /// A calibration file.
    Calibrated,
}

/// The calibration a record's values were computed with.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationCite {
    /// `nominal` or `calibrated`.
    pub source: CalibrationSource,
    /// The calibration's date (calibrated only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub at: Option<String>,
    /// Its reference fluid (calibrated only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fluid: Option<ReferenceFluid>,
    /// Its temperature (calibrated only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub temperature_c: Option<f64>,
    /// The diameter used.
    pub d_eff_m: f64,
    /// The entrance coefficient used.
    pub k_entrance: f64,
    /// Why a calibration file is not in use (unreadable, bad): the values
    /// are the nominal ones.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub problem: Option<String>,
}

impl CalibrationCite {
    /// The configured nominal values of `cfg`.
    pub fn nominal(cfg: &crate::config::StationConfig) -> Self {
        CalibrationCite {
            source: CalibrationSource::Nominal,
            at: None,
            fluid: None,
            temperature_c: None,
            d_eff_m: cfg.tube_diameter_m,
            k_entrance: cfg.k_entrance,
            problem: None,
        }
    }
}

impl Default for CalibrationCite {
    fn default() -> Self {
        CalibrationCite::nominal(&crate::config::StationConfig::default())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    /// Standard values of water's viscosity at 0.1 MPa, mPa·s: the IAPWS
    /// 2008 formulation (Huber et al., J. Phys. Chem. Ref. Data 38, 101
    /// (2009)) evaluated at the tabulated densities, with the tolerance the
    /// correlation meets there.
    const WATER_TABLE: [(f64, f64, f64); 13] = [
        (10.0, 1.3059, 1e-3),
        (15.0, 1.13757, 1e-3),
        (20.0, 1.00159, 1e-3),
        (25.0, 0.89002, 1e-3),
        (30.0, 0.79722, 1e-3),
        (35.0, 0.71913, 1e-3),
        (40.0, 0.65273, 1e-3),
        (45.0, 0.59577, 1e-3),
        (50.0, 0.54652, 1e-3),
        (55.0, 0.50362, 1e-3),
        (60.0, 0.46604, 1e-3),
        (65.0, 0.43290, 1.1e-3),
        (70.0, 0.40355, 1.4e-3),
    ];

    #[test]
    fn water_correlation_agrees_with_the_standard_values() {
        for (t, mpa_s, tol) in WATER_TABLE {
            let got = water_viscosity_pa_s(t) * 1e3;
            assert!((got / mpa_s - 1.0).abs() < tol, "{t} °C: {got} vs {mpa_s}");
        }
        // Continuous where the two correlations meet.
        let (lo, hi) = (
            water_viscosity_pa_s(20.0 - 1e-9),
            water_viscosity_pa_s(20.0),
        );
        assert!((lo / hi - 1.0).abs() < 1e-9);
    }

    /// Synthetic steps on a tube of diameter `d`, entrance coefficient `ke`,
    /// by the Hagen–Poiseuille law written out here (not the module's
    /// linearisation), with relative noise `rel` on Δp.
    fn synthetic(
        rng: &mut device_sim::rng::Rng,
        d: f64,
        ke: f64,
        rel: f64,
        cycles: usize,
    ) -> Vec<CalibrationStep> {
        let (l, rho) = (2.0, 998.0);
        let mut out = Vec::new();
        for c in 0..cycles {
            let t = 20.0 + c as f64;
            let eta = water_viscosity_pa_s(t);
            for dp_set in [10e3, 16e3, 25e3, 40e3] {
                // The flow at that Δp, from the quadratic in Q.
                let r_visc = 128.0 * eta * l / (PI * d.powi(4));
                let c_ke = (2.0 + ke) * rho / 2.0 * (4.0 / (PI * d * d)).powi(2);
                let q = (-r_visc + (r_visc * r_visc + 4.0 * c_ke * dp_set).sqrt()) / (2.0 * c_ke);
                let sem = rel * dp_set;
                out.push(CalibrationStep {
                    flow_m3_s: q,
                    flow_sem_m3_s: 0.0,
                    dp_pa: dp_set + sem * rng.normal(),
                    dp_sem_pa: sem,
                    density_kg_m3: rho,
                    viscosity_pa_s: eta,
                });
            }
        }
        out
    }

    #[test]
    fn the_fit_recovers_the_tube_within_its_sigma() {
        let mut rng = device_sim::rng::Rng::new(3);
        let (d, ke) = (0.00402, 0.45);
        let steps = synthetic(&mut rng, d, ke, 1e-3, 5);
        let f = fit(&steps, 2.0, 0.004, 0.0).unwrap();
        assert_eq!(f.steps, 20);
        assert!((f.d_eff_m - d).abs() < 3.0 * f.d_eff_std_m, "{f:?}");
        assert!((f.k_entrance - ke).abs() < 3.0 * f.k_entrance_std, "{f:?}");
        assert!(f.d_eff_std_m / d < 1e-3, "{f:?}");
        assert!(f.k_entrance_std < 0.2, "{f:?}");
        assert_eq!(f.residuals_pa.len(), 20);
    }

    /// Over 200 seeds, the truth lies within 1 σ about 68 % of the time.
    #[test]
    fn the_sigma_is_honest_over_seeds() {
        let (d, ke) = (0.00398, 0.3);
        let (mut in_d, mut in_k) = (0, 0);
        let n = 200;
        for seed in 0..n {
            let mut rng = device_sim::rng::Rng::new(1000 + seed);
            let steps = synthetic(&mut rng, d, ke, 2e-3, 3);
            let f = fit(&steps, 2.0, 0.004, 0.0).unwrap();
            in_d += usize::from((f.d_eff_m - d).abs() < f.d_eff_std_m);
            in_k += usize::from((f.k_entrance - ke).abs() < f.k_entrance_std);
        }
        for (what, hits) in [("d_eff", in_d), ("k_entrance", in_k)] {
            let share = hits as f64 / n as f64;
            eprintln!(
                "{what}: truth within 1 σ in {:.1} % of {n} seeds",
                share * 100.0
            );
            assert!((0.58..=0.80).contains(&share), "{what}: {share}");
        }
    }

    #[test]
    fn the_reference_viscosity_sigma_widens_the_diameter_sigma() {
        let mut rng = device_sim::rng::Rng::new(5);
        let steps = synthetic(&mut rng, 0.004, 0.3, 1e-4, 3);
        let tight = fit(&steps, 2.0, 0.004, 0.0).unwrap();
        let wide = fit(&steps, 2.0, 0.004, 4e-3).unwrap();
        // η ∝ d⁴: 0.4 % of η is 0.1 % of d.
        assert!(wide.d_eff_std_m > 0.9e-3 * 0.004, "{wide:?}");
        assert!(tight.d_eff_std_m < wide.d_eff_std_m / 3.0);
    }

    #[test]
    fn bad_inputs_are_typed_errors() {
        assert_eq!(fit(&[], 2.0, 0.004, 0.0), Err(CalibrationError::NoSteps));
        let mut rng = device_sim::rng::Rng::new(1);
        let steps = synthetic(&mut rng, 0.004, 0.3, 1e-3, 1);
        let one_flow: Vec<_> = steps.iter().map(|_| steps[0]).collect();
        assert_eq!(
            fit(&one_flow, 2.0, 0.004, 0.0),
            Err(CalibrationError::OneFlow { distinct: 1 })
        );
        let mut neg = steps.clone();
        neg[2].flow_m3_s = -1e-6;
        assert!(matches!(
            fit(&neg, 2.0, 0.004, 0.0),
            Err(CalibrationError::BadStep {
                index: 2,
                what: "flow",
                ..
            })
        ));
        assert!(matches!(
            fit(&steps, 0.0, 0.004, 0.0),
            Err(CalibrationError::BadTube { what: "length", .. })
        ));
    }

    #[test]
    fn oil_reference_follows_its_temperature_coefficient() {
        let cfg = CalibrationConfig {
            fluid: ReferenceFluid::Oil,
            oil_viscosity_pa_s: Some(0.05),
            oil_reference_temperature_c: 25.0,
            oil_temperature_coeff_1_c: 0.03,
            ..CalibrationConfig::default()
        };
        assert!(cfg.problems().is_empty());
        let (eta, rel) = reference_viscosity(&cfg, ReferenceFluid::Oil, 30.0, 0.5).unwrap();
        assert!((eta - 0.05 * (-0.15f64).exp()).abs() < 1e-12);
        assert!((rel - (2e-3f64.powi(2) + 0.015f64.powi(2)).sqrt()).abs() < 1e-12);
        let no_oil = CalibrationConfig {
            fluid: ReferenceFluid::Oil,
            ..CalibrationConfig::default()
        };
        assert!(no_oil
            .problems()
            .iter()
            .any(|e| e.field == "calibration.oil_viscosity_pa_s"));
    }
}
