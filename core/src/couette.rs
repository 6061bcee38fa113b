//! The concentric-cylinder helical rheometer's physics (report §2.2,
//! Fig. 2.3, eqs 2.3–2.10): the inner cylinder (radius `R1`) turns at `ω1`
//! under a measured torque inside a fixed outer one (`R2`), while the mud
//! flows along the axis under a pressure gradient.
//!
//! Owns the two relations the station inverts: the angular speed of the
//! inner cylinder for a torque (the Couette relation), and the axial flux
//! for a pressure gradient (the annular Poiseuille relation), for the
//! Herschel–Bulkley law and its nested cases, plus the report's Newtonian
//! closed forms (eqs 2.9, 2.10). Pure functions; no state, no I/O.
//!
//! - **Couette, wide gap, exact.** In steady flow the torque per length
//!   fixes the stress at every radius, `τ(r) = T / (2π L r²)` (a momentum
//!   balance, true for any rheology), so with `γ̇(τ)` the law's inverse,
//!   `ω1 = ½ ∫_{τ2}^{τ1} γ̇(τ)/τ dτ` (Krieger & Maron 1952), `τ1 = τ(R1)`,
//!   `τ2 = τ(R2) = κ² τ1`, `κ = R1/R2`. A power law has it in closed form,
//!   `ω1 = (n/2) K^(−1/n) (τ1^(1/n) − τ2^(1/n))`; a yield stress by
//!   quadrature, from `max(τ2, τy)` (the mud beyond the yield radius turns
//!   with the outer cylinder: at rest). No narrow-gap approximation is made;
//!   [`narrow_gap_omega_rad_s`] is the one the textbooks give, kept to show
//!   what it costs (a test measures it).
//! - **Annular Poiseuille, exact.** With `G = −dp/dz`, `τ_rz(r) = (G/2)(λ²/r
//!   − r)`: zero at `r = λ`, where the velocity peaks (or, with a yield
//!   stress, around which a plug rides). `λ` is found by regula falsi so the
//!   velocity climbed from the inner wall equals the one climbed from the
//!   outer wall; the flux is `Q = π [∫_{λ+}^{R2} r² γ̇ dr − ∫_{R1}^{λ−} r² γ̇
//!   dr]` (by parts, no nested integral).
//! - **Coupling: the approximation.** For a Newtonian fluid the rotation
//!   and the axial flow superpose exactly (eq 2.8). For a non-Newtonian one
//!   they do not: the viscosity is set by the total stress `τ = √(τ_rφ² +
//!   τ_rz²)`, so an axial flow thins the mud the torque sees, and a
//!   rotation the mud the gauges see; with a yield stress, the one unplugs
//!   mud the other left at rest. The station treats the two flows as
//!   independent (each relation above with the other flow absent). Its
//!   default sweeps make that exact: the speed sweep with the control
//!   valve shut (the sample trapped in the gap), the flow sweep with the
//!   motor stopped. Where a point was taken with both flows on (a helical
//!   point), [`coupled_speed_error`] and [`coupled_flow_error`] estimate the
//!   decoupled relation's error to first order, across the whole gap (the
//!   rotation's stress falls as `r⁻²`, and the error grows without limit
//!   where the total stress comes down to the yield stress, so no single
//!   wall tells it); [`COUPLING_SAFETY`] times that is the point's bound.
//!   The fit drops a point whose bound is above [`MAX_COUPLING_BOUND`] and
//!   adds the largest bound of the points it used to the viscosity's
//!   uncertainty at its full size, as a systematic (it does not average
//!   down over the points: every point is biased the same way). The simulator
//!   solves the coupled flow instead (`rheo-device-sim`'s `concentric`
//!   module), so the tests measure this approximation rather than assume
//!   it.
//! - **What it leaves out.** Centrifugal pressure (the report's `v_φ²/r ≈
//!   0`), Taylor vortices (the fit drops points above 80 % of the critical
//!   Taylor number, [`taylor_number`]), the end faces' torque (the station's
//!   effective length comes from an oil calibration), wall slip (flagged by
//!   the two fits' disagreement, not modelled).

use std::f64::consts::PI;

/// The annular gap of Fig. 2.3.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Annulus {
    /// Inner (rotating) cylinder's radius `R1`, m.
    pub inner_radius_m: f64,
    /// Outer (fixed) cylinder's radius `R2`, m.
    pub outer_radius_m: f64,
    /// Length the torque acts over (the effective length, end faces
    /// included by calibration), m.
    pub torque_length_m: f64,
}

impl Annulus {
    /// `κ = R1/R2`.
    pub fn radius_ratio(&self) -> f64 {
        self.inner_radius_m / self.outer_radius_m
    }

    /// Gap `R2 − R1`, m.
    pub fn gap_m(&self) -> f64 {
        self.outer_radius_m - self.inner_radius_m
    }

    /// Shear stress on the inner cylinder for a torque, Pa.
    pub fn inner_stress_pa(&self, torque_n_m: f64) -> f64 {
        torque_n_m / (2.0 * PI * self.torque_length_m * self.inner_radius_m.powi(2))
    }

    /// Torque for a shear stress on the inner cylinder, N·m.
    pub fn torque_n_m(&self, inner_stress_pa: f64) -> f64 {
        inner_stress_pa * 2.0 * PI * self.torque_length_m * self.inner_radius_m.powi(2)
    }

    /// Cross-section of the gap, m².
    pub fn area_m2(&self) -> f64 {
        PI * (self.outer_radius_m.powi(2) - self.inner_radius_m.powi(2))
    }
}

/// A Herschel–Bulkley law `τ = τy + K γ̇ⁿ` (`τy = 0`: a power law; `n = 1`:
/// Bingham, or Newtonian with `τy = 0` and `K = μ`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Law {
    /// `τy`, Pa.
    pub yield_stress_pa: f64,
    /// `K`, Pa·sⁿ.
    pub consistency_k_pa_sn: f64,
    /// `n`.
    pub flow_behaviour_n: f64,
}

impl Law {
    /// A Newtonian fluid of this viscosity.
    pub fn newtonian(viscosity_pa_s: f64) -> Law {
        Law {
            yield_stress_pa: 0.0,
            consistency_k_pa_sn: viscosity_pa_s,
            flow_behaviour_n: 1.0,
        }
    }

    /// Shear stress at a shear rate, Pa.
    pub fn stress_pa(&self, rate_1_s: f64) -> f64 {
        self.yield_stress_pa
            + self.consistency_k_pa_sn * rate_1_s.max(0.0).powf(self.flow_behaviour_n)
    }

    /// Shear rate at a shear stress (0 below the yield stress), 1/s.
    pub fn rate_1_s(&self, stress_pa: f64) -> f64 {
        let excess = stress_pa - self.yield_stress_pa;
        if excess <= 0.0 {
            return 0.0;
        }
        (excess / self.consistency_k_pa_sn).powf(1.0 / self.flow_behaviour_n)
    }

    /// Apparent viscosity `τ/γ̇` at a shear rate, Pa·s.
    pub fn viscosity_pa_s(&self, rate_1_s: f64) -> f64 {
        self.stress_pa(rate_1_s) / rate_1_s
    }
}

/// The largest coupling bound ([`COUPLING_SAFETY`] times
/// [`coupled_speed_error`] or [`coupled_flow_error`]) at which a point is
/// used: beyond a few per cent the first-order estimate stops holding.
pub const MAX_COUPLING_BOUND: f64 = 0.03;

/// Eq 2.9 turned round: the viscosity of a Newtonian fluid from the torque
/// at an angular speed, `μ = T (R2² − R1²) / (4π L R1² R2² ω1)`, Pa·s.
pub fn newtonian_viscosity_from_torque_pa_s(a: &Annulus, torque_n_m: f64, omega_rad_s: f64) -> f64 {
    let (r1, r2) = (a.inner_radius_m, a.outer_radius_m);
    let tau = a.inner_stress_pa(torque_n_m);
    tau * (r2 * r2 - r1 * r1) / (2.0 * omega_rad_s * r2 * r2)
}

/// Eq 2.10 turned round (volume flux, not mass flux): the viscosity of a
/// Newtonian fluid from the axial flux under a gradient `G = −dp/dz`,
/// `μ = π G [R2⁴ − R1⁴ − (R2² − R1²)²/ln(R2/R1)] / (8 Q)`, Pa·s.
pub fn newtonian_viscosity_from_flux_pa_s(a: &Annulus, gradient_pa_m: f64, flow_m3_s: f64) -> f64 {
    PI * gradient_pa_m * annular_shape_m4(a) / (8.0 * flow_m3_s)
}

/// `R2⁴ − R1⁴ − (R2² − R1²)²/ln(R2/R1)`, m⁴.
fn annular_shape_m4(a: &Annulus) -> f64 {
    let (r1, r2) = (a.inner_radius_m, a.outer_radius_m);
    r2.powi(4) - r1.powi(4) - (r2 * r2 - r1 * r1).powi(2) / (r2 / r1).ln()
}

/// Angular speed of the inner cylinder under a torque, with no axial flow
/// (the wide-gap Krieger integral; exact for any gap), rad/s.
pub fn omega_rad_s(a: &Annulus, law: &Law, torque_n_m: f64) -> f64 {
    let tau1 = a.inner_stress_pa(torque_n_m);
    let tau2 = tau1 * a.radius_ratio().powi(2);
    krieger_integral(law, tau2, tau1)
}

/// `½ ∫_{lo}^{hi} γ̇(τ)/τ dτ`.
fn krieger_integral(law: &Law, lo: f64, hi: f64) -> f64 {
    let (ty, k, n) = (
        law.yield_stress_pa,
        law.consistency_k_pa_sn,
        law.flow_behaviour_n,
    );
    if hi <= ty || hi <= 0.0 {
        return 0.0;
    }
    if ty == 0.0 {
        let m = 1.0 / n;
        return 0.5 * n * k.powf(-m) * (hi.powf(m) - lo.max(0.0).powf(m));
    }
    // From the yield stress (or the outer wall's stress) up: τ = lo' +
    // (hi − lo')·s², which smooths the rate's (τ − τy)^(1/n) onset.
    let start = lo.max(ty);
    let span = hi - start;
    0.5 * gauss_legendre_01(|s| {
        let tau = start + span * s * s;
        law.rate_1_s(tau) / tau * 2.0 * span * s
    })
}

/// `dω1/dT` at a torque, rad/s per N·m (the sensitivity the fit
/// propagates the torque's noise through): `(γ̇(τ1) − γ̇(τ2)) / (2T)`.
pub fn omega_per_torque(a: &Annulus, law: &Law, torque_n_m: f64) -> f64 {
    let tau1 = a.inner_stress_pa(torque_n_m);
    let tau2 = tau1 * a.radius_ratio().powi(2);
    if torque_n_m <= 0.0 {
        return 0.0;
    }
    (law.rate_1_s(tau1) - law.rate_1_s(tau2)) / (2.0 * torque_n_m)
}

/// The torque that turns the inner cylinder at `target_rad_s` with no axial
/// flow (the Couette relation inverted by bisection on `ln T`), N·m. `None`
/// for a speed that is not positive and finite.
pub fn torque_n_m(a: &Annulus, law: &Law, target_rad_s: f64) -> Option<f64> {
    if !(target_rad_s.is_finite() && target_rad_s > 0.0) {
        return None;
    }
    // The torque at which the inner wall just yields, and one that turns
    // faster than asked.
    let lo = a.torque_n_m(law.yield_stress_pa).max(1e-30);
    let mut hi = lo.max(a.torque_n_m(law.stress_pa(target_rad_s)) * 2.0 + 1e-30);
    while omega_rad_s(a, law, hi) < target_rad_s {
        hi *= 4.0;
        if !hi.is_finite() {
            return None;
        }
    }
    Some(bisect_geometric(
        |t| omega_rad_s(a, law, t) < target_rad_s,
        lo,
        hi,
        1e-13,
    ))
}

/// The point where an increasing function crosses a level, by bisection
/// on the logarithm within the bracket `[lo, hi]` (both positive):
/// `below(x)` says whether the function is still under the level at `x`.
/// Stops when `hi/lo − 1 < rel_tol`, or after 200 halvings.
fn bisect_geometric(below: impl Fn(f64) -> bool, mut lo: f64, mut hi: f64, rel_tol: f64) -> f64 {
    for _ in 0..200 {
        let mid = (lo * hi).sqrt();
        if below(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
        if hi / lo - 1.0 < rel_tol {
            break;
        }
    }
    (lo * hi).sqrt()
}

/// The narrow-gap approximation the textbooks give: the rate is taken
/// uniform across the gap, `γ̇ = ω1 R̄ / (R2 − R1)`, at the mean stress
/// `τ(R̄)`, `R̄ = (R1 + R2)/2`. Exact only as `κ → 1`; kept to measure
/// what it costs (not used by the fit), rad/s.
pub fn narrow_gap_omega_rad_s(a: &Annulus, law: &Law, torque_n_m: f64) -> f64 {
    let r_mean = 0.5 * (a.inner_radius_m + a.outer_radius_m);
    let tau_mean = a.inner_stress_pa(torque_n_m) * (a.inner_radius_m / r_mean).powi(2);
    law.rate_1_s(tau_mean) * a.gap_m() / r_mean
}

/// The shear rate on the inner cylinder at a torque, 1/s.
pub fn inner_rate_1_s(a: &Annulus, law: &Law, torque_n_m: f64) -> f64 {
    law.rate_1_s(a.inner_stress_pa(torque_n_m))
}

/// The axial flow's stress profile `τ_rz(r) = (G/2)(λ²/r − r)`.
fn axial_stress_pa(gradient_pa_m: f64, lambda_m: f64, r_m: f64) -> f64 {
    0.5 * gradient_pa_m * (lambda_m * lambda_m / r_m - r_m)
}

/// The radius where `|τ_rz|` falls to `level` on the inner side of `λ`
/// (`inner = true`) or the outer side.
fn axial_stress_radius_m(gradient_pa_m: f64, lambda_m: f64, level_pa: f64, inner: bool) -> f64 {
    // (G/2)(λ²/r − r) = ±level  ⇒  r² ± (2 level/G) r − λ² = 0.
    let b = 2.0 * level_pa / gradient_pa_m;
    if inner {
        0.5 * (-b + (b * b + 4.0 * lambda_m * lambda_m).sqrt())
    } else {
        0.5 * (b + (b * b + 4.0 * lambda_m * lambda_m).sqrt())
    }
}

/// `∫ r^power γ̇(|τ_rz|) dr` over the sheared band between the wall `wall`
/// and the plug's edge `edge` (where the rate falls to zero).
fn axial_band_integral(
    law: &Law,
    gradient_pa_m: f64,
    lambda_m: f64,
    edge_m: f64,
    wall_m: f64,
    power: i32,
) -> f64 {
    if (wall_m - edge_m).abs() <= 0.0 {
        return 0.0;
    }
    // r = edge + (wall − edge)·s²: the rate's onset at the edge is smoothed.
    let span = wall_m - edge_m;
    gauss_legendre_01(|s| {
        let r = edge_m + span * s * s;
        let tau = axial_stress_pa(gradient_pa_m, lambda_m, r).abs();
        r.powi(power) * law.rate_1_s(tau) * 2.0 * span * s
    })
    .abs()
}

/// The axial flow through the gap under `G = −dp/dz` with no rotation,
/// m³/s (0 when the mud does not yield). The annular Poiseuille relation
/// for the Herschel–Bulkley law, λ by regula falsi (Illinois).
pub fn axial_flow_m3_s(a: &Annulus, law: &Law, gradient_pa_m: f64) -> f64 {
    axial_solution(a, law, gradient_pa_m).map_or(0.0, |s| s.flow_m3_s)
}

/// The axial flow's solution: the radius of zero stress and the flux.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxialSolution {
    /// `λ`, where `τ_rz = 0`, m.
    pub lambda_m: f64,
    /// Flux, m³/s.
    pub flow_m3_s: f64,
    /// Wall shear rates (inner, outer), 1/s.
    pub wall_rates_1_s: (f64, f64),
    /// Wall shear stresses (inner, outer), Pa.
    pub wall_stresses_pa: (f64, f64),
}

/// The root of an increasing `f` on `[lo, hi]` by the Illinois variant of
/// regula falsi (superlinear, bracketed: it cannot leave the interval),
/// to within `tol` in the argument.
fn illinois(f: impl Fn(f64) -> f64, mut lo: f64, mut hi: f64, tol: f64) -> f64 {
    let (mut flo, mut fhi) = (f(lo), f(hi));
    if flo >= 0.0 {
        return lo;
    }
    if fhi <= 0.0 {
        return hi;
    }
    let mut side = 0;
    for _ in 0..100 {
        let x = (lo * fhi - hi * flo) / (fhi - flo);
        let x = if x.is_finite() && x > lo && x < hi {
            x
        } else {
            0.5 * (lo + hi)
        };
        let fx = f(x);
        if fx < 0.0 {
            lo = x;
            flo = fx;
            if side == -1 {
                fhi *= 0.5;
            }
            side = -1;
        } else {
            hi = x;
            fhi = fx;
            if side == 1 {
                flo *= 0.5;
            }
            side = 1;
        }
        if hi - lo < tol || fx == 0.0 {
            return x;
        }
    }
    0.5 * (lo + hi)
}

/// The annular Poiseuille solution, `None` when `G` is not positive or the
/// mud does not yield anywhere.
pub fn axial_solution(a: &Annulus, law: &Law, gradient_pa_m: f64) -> Option<AxialSolution> {
    let (r1, r2) = (a.inner_radius_m, a.outer_radius_m);
    if !(gradient_pa_m.is_finite() && gradient_pa_m > 0.0) {
        return None;
    }
    let ty = law.yield_stress_pa;
    let edges = |lambda: f64| {
        let inner = axial_stress_radius_m(gradient_pa_m, lambda, ty, true).max(r1);
        let outer = axial_stress_radius_m(gradient_pa_m, lambda, ty, false).min(r2);
        (inner, outer)
    };
    // The velocity climbed from each wall to the plug; their difference
    // rises with λ.
    let imbalance = |lambda: f64| {
        let (ei, eo) = edges(lambda);
        let from_inner = axial_band_integral(law, gradient_pa_m, lambda, ei, r1, 0);
        let from_outer = axial_band_integral(law, gradient_pa_m, lambda, eo, r2, 0);
        from_inner - from_outer
    };
    let lambda = illinois(imbalance, r1, r2, 1e-13 * r2);
    let (ei, eo) = edges(lambda);
    let outer = axial_band_integral(law, gradient_pa_m, lambda, eo, r2, 2);
    let inner = axial_band_integral(law, gradient_pa_m, lambda, ei, r1, 2);
    // The plug's own flux is in the by-parts form already (v' = 0 there).
    let flow = PI * (outer - inner);
    // Not positive: no flow; not finite: a law with no consistency.
    if !(flow.is_finite() && flow > 0.0) {
        return None;
    }
    let stress = |r: f64| axial_stress_pa(gradient_pa_m, lambda, r).abs();
    Some(AxialSolution {
        lambda_m: lambda,
        flow_m3_s: flow,
        wall_rates_1_s: (law.rate_1_s(stress(r1)), law.rate_1_s(stress(r2))),
        wall_stresses_pa: (stress(r1), stress(r2)),
    })
}

/// The gradient `G` that drives `flow_m3_s` through the gap with no
/// rotation (the annular relation inverted by bisection on `ln G`), Pa/m.
pub fn axial_gradient_pa_m(a: &Annulus, law: &Law, flow_m3_s: f64) -> Option<f64> {
    if !(flow_m3_s.is_finite() && flow_m3_s > 0.0) {
        return None;
    }
    // A Newtonian guess at the apparent viscosity of the mean wall rate.
    let rate = 6.0 * flow_m3_s / a.area_m2() / a.gap_m();
    let mu = law.viscosity_pa_s(rate.max(1e-9));
    let guess = 8.0 * mu * flow_m3_s / (PI * annular_shape_m4(a));
    let guess = if guess.is_finite() && guess > 0.0 {
        guess
    } else {
        1.0
    };
    if !(law.consistency_k_pa_sn.is_finite() && law.consistency_k_pa_sn > 0.0) {
        return None;
    }
    let (mut lo, mut hi) = (guess, guess);
    // At most 1100 quarterings or quadruplings: 1e-300 to 1e300 and beyond.
    let mut steps = 0;
    while axial_flow_m3_s(a, law, lo) > flow_m3_s {
        lo *= 0.25;
        steps += 1;
        if lo < 1e-300 || steps > 1100 {
            return None;
        }
    }
    while axial_flow_m3_s(a, law, hi) < flow_m3_s {
        hi *= 4.0;
        steps += 1;
        if !hi.is_finite() || steps > 1100 {
            return None;
        }
    }
    Some(bisect_geometric(
        |g| axial_flow_m3_s(a, law, g) < flow_m3_s,
        lo,
        hi,
        1e-12,
    ))
}

/// How many times the first-order coupled estimate's departure from the
/// decoupled relation the bound is (the estimate holds the other flow's
/// decoupled stress field; the coupled flow moves it too).
pub const COUPLING_SAFETY: f64 = 2.0;

/// `∫_{lo}^{hi} f(r) dr` by 20-point Gauss–Legendre on `panels` panels.
fn gauss_legendre_panels(f: impl Fn(f64) -> f64, lo: f64, hi: f64, panels: usize) -> f64 {
    let h = (hi - lo) / panels as f64;
    (0..panels)
        .map(|p| h * gauss_legendre_01(|s| f(lo + h * (p as f64 + s))))
        .sum()
}

/// The radius of zero axial stress under `G` with no rotation (the
/// Newtonian one when the mud does not flow: its stress field is then not
/// fixed by the flow).
fn decoupled_lambda_m(a: &Annulus, law: &Law, gradient_pa_m: f64) -> f64 {
    let (r1, r2) = (a.inner_radius_m, a.outer_radius_m);
    axial_solution(a, law, gradient_pa_m).map_or_else(
        || ((r2 * r2 - r1 * r1) / (2.0 * (r2 / r1).ln())).sqrt(),
        |s| s.lambda_m,
    )
}

/// Panels of the coupled estimates' quadrature across the gap (the total
/// stress's yield onset is not at a node, so more panels than the
/// decoupled relations need).
const COUPLED_PANELS: usize = 8;

/// The relative error of the decoupled Couette relation at a torque point
/// taken with an axial gradient on, to first order: the speed with the
/// rate split by the total stress `√(τ_rφ² + τ_rz²)` (`τ_rz` the decoupled
/// axial field at `G`) over the speed without it, both by the same
/// quadrature across the gap, less one. Positive for a shear-thinning mud
/// (the axial flow thins it: more speed for the torque).
pub fn coupled_speed_error(a: &Annulus, law: &Law, torque_n_m: f64, gradient_pa_m: f64) -> f64 {
    if gradient_pa_m <= 0.0 || torque_n_m <= 0.0 {
        return 0.0;
    }
    let lambda = decoupled_lambda_m(a, law, gradient_pa_m);
    let c = torque_n_m / (2.0 * PI * a.torque_length_m);
    let speed = |with_axial: bool| {
        gauss_legendre_panels(
            |r| {
                let t_phi = c / (r * r);
                let t_z = if with_axial {
                    axial_stress_pa(gradient_pa_m, lambda, r)
                } else {
                    0.0
                };
                let t = t_phi.hypot(t_z);
                law.rate_1_s(t) * t_phi / t / r
            },
            a.inner_radius_m,
            a.outer_radius_m,
            COUPLED_PANELS,
        )
    };
    let plain = speed(false);
    if plain <= 0.0 {
        // The gap does not yield without the axial flow: any speed with it
        // is the coupling's alone.
        return if speed(true) > 0.0 {
            f64::INFINITY
        } else {
            0.0
        };
    }
    speed(true) / plain - 1.0
}

/// The relative error of the decoupled annular relation at an axial point
/// taken with the inner cylinder turning under `torque_n_m`, to first
/// order: the flux with the rate split by the total stress (`τ_rφ = C/r²`
/// of that torque, `λ` found again for the split rates) over the flux
/// without it, by the same quadrature, less one. Positive for a
/// shear-thinning mud (the rotation thins it: more flux for the gradient).
pub fn coupled_flow_error(a: &Annulus, law: &Law, gradient_pa_m: f64, torque_n_m: f64) -> f64 {
    if gradient_pa_m <= 0.0 || torque_n_m <= 0.0 {
        return 0.0;
    }
    let (r1, r2) = (a.inner_radius_m, a.outer_radius_m);
    let c = torque_n_m / (2.0 * PI * a.torque_length_m);
    let flux = |with_rotation: bool| {
        let rate_z = |lambda: f64, r: f64| {
            let t_z = axial_stress_pa(gradient_pa_m, lambda, r).abs();
            let t_phi = if with_rotation { c / (r * r) } else { 0.0 };
            let t = t_phi.hypot(t_z);
            if t <= 0.0 {
                0.0
            } else {
                law.rate_1_s(t) * t_z / t
            }
        };
        let climb = |lambda: f64, lo: f64, hi: f64, power: i32| {
            gauss_legendre_panels(
                |r| r.powi(power) * rate_z(lambda, r),
                lo,
                hi,
                COUPLED_PANELS,
            )
        };
        let imbalance = |lambda: f64| climb(lambda, r1, lambda, 0) - climb(lambda, lambda, r2, 0);
        let lambda = illinois(imbalance, r1, r2, 1e-12 * r2);
        PI * (climb(lambda, lambda, r2, 2) - climb(lambda, r1, lambda, 2))
    };
    let plain = flux(false);
    if plain <= 0.0 {
        return if flux(true) > 0.0 { f64::INFINITY } else { 0.0 };
    }
    flux(true) / plain - 1.0
}

/// The Taylor number `Ta = Re² (R2 − R1)/R1` of the rotation, with `Re =
/// ω1 R1 (R2 − R1) ρ/η` at the inner wall's apparent viscosity. Couette
/// flow with the inner cylinder turning stays laminar and free of vortices
/// below about [`CRITICAL_TAYLOR_NUMBER`] (Taylor 1923, narrow gap).
pub fn taylor_number(
    a: &Annulus,
    omega_rad_s: f64,
    density_kg_m3: f64,
    viscosity_pa_s: f64,
) -> f64 {
    let d = a.gap_m();
    let re = omega_rad_s * a.inner_radius_m * d * density_kg_m3 / viscosity_pa_s;
    re * re * d / a.inner_radius_m
}

/// Taylor's critical number for the onset of vortices, narrow gap, inner
/// cylinder turning: 1708 (Chandrasekhar 1961, §72). Wider gaps (κ < 0.9)
/// raise it; using the narrow-gap value is on the safe side.
pub const CRITICAL_TAYLOR_NUMBER: f64 = 1708.0;

/// 20-point Gauss–Legendre nodes and weights on [−1, 1], computed once by
/// Newton's method on the Legendre polynomial (no table to mistype).
fn gauss_legendre_20() -> &'static ([f64; 20], [f64; 20]) {
    static RULE: std::sync::OnceLock<([f64; 20], [f64; 20])> = std::sync::OnceLock::new();
    RULE.get_or_init(|| {
        const N: usize = 20;
        let mut x = [0.0; N];
        let mut w = [0.0; N];
        for i in 0..N {
            let mut z = (PI * (i as f64 + 0.75) / (N as f64 + 0.5)).cos();
            let mut dp = 1.0;
            for _ in 0..100 {
                // P_N(z) and its derivative by the three-term recurrence.
                let (mut p0, mut p1) = (1.0, z);
                for k in 2..=N {
                    let k = k as f64;
                    let p2 = ((2.0 * k - 1.0) * z * p1 - (k - 1.0) * p0) / k;
                    p0 = p1;
                    p1 = p2;
                }
                dp = N as f64 * (z * p1 - p0) / (z * z - 1.0);
                let step = p1 / dp;
                z -= step;
                if step.abs() < 1e-15 {
                    break;
                }
            }
            x[i] = z;
            w[i] = 2.0 / ((1.0 - z * z) * dp * dp);
        }
        (x, w)
    })
}

/// `∫₀¹ f` by 20-point Gauss–Legendre (the integrands here are smooth
/// once their onset is taken out by the `s²` substitution: one panel
/// holds the tests' closed forms to 1e-10).
fn gauss_legendre_01(f: impl Fn(f64) -> f64) -> f64 {
    let (x, w) = gauss_legendre_20();
    let sum: f64 = x.iter().zip(w).map(|(xi, wi)| wi * f(0.5 + 0.5 * xi)).sum();
    sum * 0.5
}

#[cfg(test)]
mod tests {
    use super::*;

    fn annulus(kappa: f64) -> Annulus {
        Annulus {
            inner_radius_m: 0.02 * kappa,
            outer_radius_m: 0.02,
            torque_length_m: 0.1,
        }
    }

    #[test]
    fn the_newtonian_relations_are_eqs_2_9_and_2_10() {
        let a = annulus(0.8);
        let law = Law::newtonian(0.05);
        let torque = 0.01;
        let omega = omega_rad_s(&a, &law, torque);
        let mu = newtonian_viscosity_from_torque_pa_s(&a, torque, omega);
        assert!((mu / 0.05 - 1.0).abs() < 1e-12, "{mu}");
        let g = 2.0e4;
        let q = axial_flow_m3_s(&a, &law, g);
        let mu = newtonian_viscosity_from_flux_pa_s(&a, g, q);
        assert!((mu / 0.05 - 1.0).abs() < 1e-9, "{mu}");
    }

    #[test]
    fn the_bingham_couette_quadrature_matches_its_closed_form() {
        // Fully yielded gap: ω = (1/2μp)[(τ1 − τ2) − τy ln(τ1/τ2)]
        // (Reiner–Riwlin).
        let a = annulus(0.7);
        let law = Law {
            yield_stress_pa: 5.0,
            consistency_k_pa_sn: 0.02,
            flow_behaviour_n: 1.0,
        };
        let torque = a.torque_n_m(30.0);
        let (t1, t2): (f64, f64) = (30.0, 30.0 * 0.49);
        let exact = ((t1 - t2) - 5.0 * (t1 / t2).ln()) / (2.0 * 0.02);
        let got = omega_rad_s(&a, &law, torque);
        assert!((got / exact - 1.0).abs() < 1e-10, "{got} {exact}");
        // The inverse lands on the torque.
        let back = torque_n_m(&a, &law, got).unwrap();
        assert!((back / torque - 1.0).abs() < 1e-10);
    }

    #[test]
    fn a_power_law_annular_flux_in_a_narrow_gap_is_the_slots() {
        // κ → 1: the slot's Q = W h² (2n/(2n+1)) (G h / K)^(1/n) / 2^(...)
        // with W = 2π R̄, h = gap: Q = W (n/(2n+1)) (G/K)^(1/n) (h/2)^(2+1/n) · 2.
        let a = annulus(0.995);
        let (k, n) = (0.8, 0.5);
        let law = Law {
            yield_stress_pa: 0.0,
            consistency_k_pa_sn: k,
            flow_behaviour_n: n,
        };
        let g = 5.0e4;
        let h = a.gap_m();
        let w = PI * (a.inner_radius_m + a.outer_radius_m);
        let m = 1.0 / n;
        let slot = 2.0 * w * (n / (2.0 * n + 1.0)) * (g / k).powf(m) * (h / 2.0).powf(2.0 + m);
        let got = axial_flow_m3_s(&a, &law, g);
        assert!((got / slot - 1.0).abs() < 2e-3, "{got} {slot}");
        let back = axial_gradient_pa_m(&a, &law, got).unwrap();
        assert!((back / g - 1.0).abs() < 1e-9);
    }

    #[test]
    fn the_narrow_gap_approximation_fails_in_a_wide_gap() {
        let law = Law {
            yield_stress_pa: 0.0,
            consistency_k_pa_sn: 0.5,
            flow_behaviour_n: 0.4,
        };
        let err = |kappa: f64| {
            let a = annulus(kappa);
            let t = a.torque_n_m(10.0);
            narrow_gap_omega_rad_s(&a, &law, t) / omega_rad_s(&a, &law, t) - 1.0
        };
        assert!(err(0.99).abs() < 1e-3, "{}", err(0.99));
        assert!(err(0.5).abs() > 0.05, "{}", err(0.5));
    }

    #[test]
    fn the_coupling_estimates_have_the_signs_of_shear_thinning() {
        let a = annulus(0.8);
        let newtonian = Law::newtonian(0.05);
        let t = a.torque_n_m(5.0);
        assert!(coupled_speed_error(&a, &newtonian, t, 2.0e3).abs() < 1e-9);
        assert!(coupled_flow_error(&a, &newtonian, 2.0e3, t).abs() < 1e-9);
        let thinning = Law {
            yield_stress_pa: 2.0,
            consistency_k_pa_sn: 0.3,
            flow_behaviour_n: 0.6,
        };
        // An axial flow thins the mud the torque turns: more speed.
        assert!(coupled_speed_error(&a, &thinning, t, 2.0e3) > 0.0);
        // A rotation thins the mud the gradient drives: more flux.
        assert!(coupled_flow_error(&a, &thinning, 2.0e3, t) > 0.0);
        assert_eq!(coupled_speed_error(&a, &thinning, t, 0.0), 0.0);
    }

    #[test]
    fn an_inversion_of_a_degenerate_law_ends() {
        let a = annulus(0.8);
        let law = Law {
            yield_stress_pa: 0.0,
            consistency_k_pa_sn: 0.0,
            flow_behaviour_n: 1.0,
        };
        // No consistency: any gradient drives an infinite flux, so no
        // gradient gives this one; the search ends and says so (it used to
        // spin on a zero first guess).
        assert!(axial_gradient_pa_m(&a, &law, 1e-5).is_none());
        // A flux at the bottom of the doubles: an answer or none, never a
        // spin or a NaN.
        let tiny = axial_gradient_pa_m(&a, &Law::newtonian(0.05), 5e-324);
        assert!(tiny.is_none_or(|g| g.is_finite() && g > 0.0), "{tiny:?}");
        assert_eq!(omega_per_torque(&a, &law, 0.0), 0.0);
    }

    #[test]
    fn a_yield_stress_holds_the_mud_until_the_wall_stress_passes_it() {
        let a = annulus(0.8);
        let law = Law {
            yield_stress_pa: 8.0,
            consistency_k_pa_sn: 0.1,
            flow_behaviour_n: 0.7,
        };
        assert_eq!(omega_rad_s(&a, &law, a.torque_n_m(7.9)), 0.0);
        assert!(omega_rad_s(&a, &law, a.torque_n_m(8.1)) > 0.0);
        // Axially: the plug spans the gap below G = 2τy/(h)-ish.
        assert_eq!(axial_flow_m3_s(&a, &law, 1.0), 0.0);
        assert!(axial_flow_m3_s(&a, &law, 1.0e5) > 0.0);
    }
}
