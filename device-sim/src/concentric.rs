//! The concentric-cylinder helical rheometer's flow (report Fig. 2.3), as
//! the plant has it: the coupled helical flow of a generalised Newtonian
//! fluid, solved by shooting, with slip at the walls.
//!
//! Owns the sim's answer to "at this speed and this axial gradient, what
//! torque does the transducer feel and what flux does the meter see".
//! Pure; no state, no I/O.
//!
//! # The sim's physics, not the station's
//!
//! The station (`rheo-core`'s `couette`) treats the rotation and the axial
//! flow as independent and bounds the error. The plant does not: the mud's
//! viscosity is set by the total shear rate, so the two flows are coupled
//! (Bird, Armstrong & Hassager 1987, *Dynamics of Polymeric Liquids* vol. 1,
//! §4.2, helical flow; Coleman & Noll 1959 for the viscometric flows).
//!
//! - In steady, fully developed flow with `v = (0, v_φ(r), v_z(r))` the
//!   momentum balance fixes the two stress components for any rheology:
//!   `τ_rφ = C/r²` (`C = T/(2π L)`, the torque per length) and `τ_rz =
//!   (G/2)(λ²/r − r)` (`G = −dp/dz`, `λ` unknown).
//! - The fluid's law gives the rate from the stress magnitude `τ =
//!   √(τ_rφ² + τ_rz²)`, and the rate is split in proportion to the stress
//!   components (a generalised Newtonian fluid is isotropic): `γ̇_φ = γ̇(τ)
//!   τ_rφ/τ`, `γ̇_z = γ̇(τ) τ_rz/τ`. Below the yield stress the mud moves as
//!   a rigid body.
//! - The two unknowns `C` and `λ` are found by shooting: for a trial `C`,
//!   `λ` by bisection so the axial velocity integrated out from the inner
//!   wall meets the outer wall's; then `C` by bisection so the angular
//!   velocity integrated across the gap is the motor's `ω1`.
//! - **Slip** (Mooney 1931): the mud slides along each wall at `β τ_w` in
//!   the direction of the wall's traction, `β` in m/(Pa·s). It adds to the
//!   speed the torque buys and to the flux the gradient buys, by different
//!   amounts: the two fits then disagree, which is what the station must
//!   catch.
//! - The velocity profiles are integrated on a graded grid by the
//!   trapezoid rule and the flux by `2π ∫ v_z r dr` directly (the station
//!   integrates by parts, with Gauss–Legendre: different numerics, so a
//!   slip in either shows as a disagreement beyond 1e-4).
//!
//! Left out, as the station does: centrifugal pressure, Taylor vortices,
//! end faces (the plant's torque acts over `torque_length_m`).

use crate::fluid::{Fluid, Rheology};
use std::f64::consts::PI;

/// The gap and its walls.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gap {
    /// Inner (rotating) cylinder's radius, m.
    pub inner_radius_m: f64,
    /// Outer (fixed) cylinder's radius, m.
    pub outer_radius_m: f64,
    /// Length the torque acts over, m.
    pub torque_length_m: f64,
    /// Mooney slip coefficient at both walls, m/(Pa·s) (0: no slip).
    pub slip_m_per_pa_s: f64,
}

/// What the plant's instruments see of the flow.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HelicalFlow {
    /// Torque on the inner cylinder, N·m.
    pub torque_n_m: f64,
    /// Axial volume flux, m³/s.
    pub flow_m3_s: f64,
    /// The radius where the axial stress vanishes, m (the outer radius
    /// with no axial flow).
    pub lambda_m: f64,
}

/// Grid cells across the gap. Graded towards both walls, where the rates
/// are largest; 600 cells put a Herschel–Bulkley mud's flux within 1e-4
/// and its torque within 1e-5 of 2400 cells' (a test, `n` 0.6).
const CELLS: usize = 600;

/// The sim's inverse of the fluid's law: the shear rate at a stress.
pub fn shear_rate_1_s(fluid: &Fluid, stress_pa: f64) -> f64 {
    let s = stress_pa.max(0.0);
    match fluid.rheology {
        Rheology::Newtonian { viscosity_pa_s } => s / viscosity_pa_s,
        Rheology::PowerLaw {
            consistency_k_pa_sn: k,
            flow_behaviour_n: n,
        } => (s / k).powf(1.0 / n),
        Rheology::HerschelBulkley {
            yield_stress_pa,
            consistency_k_pa_sn: k,
            flow_behaviour_n: n,
        } => {
            if s <= yield_stress_pa {
                0.0
            } else {
                ((s - yield_stress_pa) / k).powf(1.0 / n)
            }
        }
    }
}

/// The grid's radii: cosine-spaced (dense at both walls).
fn grid(g: &Gap, cells: usize) -> Vec<f64> {
    let (r1, r2) = (g.inner_radius_m, g.outer_radius_m);
    (0..=cells)
        .map(|i| {
            let t = i as f64 / cells as f64;
            r1 + (r2 - r1) * 0.5 * (1.0 - (PI * t).cos())
        })
        .collect()
}

/// One shot: the angular speed difference across the gap, the axial
/// velocity mismatch at the outer wall, and (when asked) the flux, for a
/// trial `C` and `λ`.
struct Shot {
    omega_rad_s: f64,
    mismatch_m_s: f64,
    flow_m3_s: f64,
}

fn shoot(
    fluid: &Fluid,
    g: &Gap,
    r: &[f64],
    c: f64,
    grad: f64,
    lambda: f64,
    want_flow: bool,
) -> Shot {
    let rates = |x: f64| {
        let t_phi = c / (x * x);
        let t_z = 0.5 * grad * (lambda * lambda / x - x);
        let t = t_phi.hypot(t_z);
        if t <= 0.0 {
            return (0.0, 0.0, t_phi, t_z);
        }
        let rate = shear_rate_1_s(fluid, t);
        (rate * t_phi / t, rate * t_z / t, t_phi, t_z)
    };
    let (r1, r2) = (g.inner_radius_m, g.outer_radius_m);
    let (_, _, tp1, tz1) = rates(r1);
    let (_, _, tp2, tz2) = rates(r2);
    let beta = g.slip_m_per_pa_s;
    // Slip: the mud lags the inner cylinder by β τ_rφ(R1) and runs ahead of
    // the outer by β τ_rφ(R2); axially it slides forward by β |τ_rz| at both.
    let mut omega = beta * tp1 / r1 + beta * tp2 / r2;
    let vz0 = beta * tz1;
    let mut vz = vz0;
    let mut flow = 0.0;
    let mut prev = rates(r[0]);
    for w in r.windows(2) {
        let (a, b) = (w[0], w[1]);
        let next = rates(b);
        let h = b - a;
        omega += 0.5 * h * (prev.0 / a + next.0 / b);
        let vz_next = vz + 0.5 * h * (prev.1 + next.1);
        if want_flow {
            flow += 0.5 * h * (vz * a + vz_next * b);
        }
        vz = vz_next;
        prev = next;
    }
    // At the outer wall the mud must slide at β |τ_rz(R2)| forward, where
    // τ_rz(R2) < 0 for any flow forward.
    let mismatch = vz - beta * (-tz2);
    Shot {
        omega_rad_s: omega,
        mismatch_m_s: mismatch,
        flow_m3_s: 2.0 * PI * flow,
    }
}

/// The helical flow at a motor speed and an axial gradient: torque and
/// flux. `None` for inputs that are negative or not finite.
pub fn helical_flow(
    fluid: &Fluid,
    g: &Gap,
    omega_rad_s: f64,
    gradient_pa_m: f64,
) -> Option<HelicalFlow> {
    helical_flow_on(fluid, g, omega_rad_s, gradient_pa_m, CELLS)
}

fn helical_flow_on(
    fluid: &Fluid,
    g: &Gap,
    omega_rad_s: f64,
    grad: f64,
    cells: usize,
) -> Option<HelicalFlow> {
    if !(omega_rad_s.is_finite() && grad.is_finite() && omega_rad_s >= 0.0 && grad >= 0.0) {
        return None;
    }
    let r = grid(g, cells);
    let (r1, r2) = (g.inner_radius_m, g.outer_radius_m);
    // λ for a trial C: the axial mismatch rises with λ (a larger λ puts
    // more of the gap under forward stress).
    let lambda_for = |c: f64| -> f64 {
        if grad == 0.0 {
            return r2;
        }
        let (mut lo, mut hi) = (r1, r2);
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if shoot(fluid, g, &r, c, grad, mid, false).mismatch_m_s < 0.0 {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        0.5 * (lo + hi)
    };
    let c = if omega_rad_s == 0.0 {
        0.0
    } else {
        // The angular speed rises with C: bracket, then bisect on ln C.
        let omega_at = |c: f64| shoot(fluid, g, &r, c, grad, lambda_for(c), false).omega_rad_s;
        let mut hi = 1e-6 * r1 * r1;
        while omega_at(hi) < omega_rad_s {
            hi *= 8.0;
            if hi > 1e12 {
                return None;
            }
        }
        let mut lo = hi / 8.0;
        while lo > 1e-30 && omega_at(lo) > omega_rad_s {
            lo /= 8.0;
        }
        for _ in 0..60 {
            let mid = (lo * hi).sqrt();
            if omega_at(mid) < omega_rad_s {
                lo = mid;
            } else {
                hi = mid;
            }
            if hi / lo - 1.0 < 1e-10 {
                break;
            }
        }
        (lo * hi).sqrt()
    };
    let lambda = lambda_for(c);
    let shot = shoot(fluid, g, &r, c, grad, lambda, true);
    Some(HelicalFlow {
        torque_n_m: 2.0 * PI * g.torque_length_m * c,
        flow_m3_s: shot.flow_m3_s.max(0.0),
        lambda_m: lambda,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gap(slip: f64) -> Gap {
        Gap {
            inner_radius_m: 0.016,
            outer_radius_m: 0.02,
            torque_length_m: 0.1,
            slip_m_per_pa_s: slip,
        }
    }

    fn fluid(rheology: Rheology) -> Fluid {
        Fluid::new(rheology, 1200.0, None)
    }

    #[test]
    fn a_newtonian_helical_flow_superposes_as_eq_2_8_says() {
        let mu = 0.04;
        let f = fluid(Rheology::Newtonian { viscosity_pa_s: mu });
        let g = gap(0.0);
        let (r1, r2) = (g.inner_radius_m, g.outer_radius_m);
        let (omega, grad) = (20.0, 3.0e4);
        let flow = helical_flow(&f, &g, omega, grad).unwrap();
        // Eq 2.9: τ(R1) = 2 μ ω R2²/(R2² − R1²).
        let tau = 2.0 * mu * omega * r2 * r2 / (r2 * r2 - r1 * r1);
        let torque = tau * 2.0 * PI * g.torque_length_m * r1 * r1;
        assert!(
            (flow.torque_n_m / torque - 1.0).abs() < 1e-6,
            "{} {torque}",
            flow.torque_n_m
        );
        // Eq 2.10 (volume flux).
        let shape = r2.powi(4) - r1.powi(4) - (r2 * r2 - r1 * r1).powi(2) / (r2 / r1).ln();
        let q = PI * grad * shape / (8.0 * mu);
        assert!(
            (flow.flow_m3_s / q - 1.0).abs() < 1e-5,
            "{} {q}",
            flow.flow_m3_s
        );
    }

    #[test]
    fn a_shear_thinning_mud_couples_the_two_flows() {
        let f = fluid(Rheology::PowerLaw {
            consistency_k_pa_sn: 0.6,
            flow_behaviour_n: 0.5,
        });
        let g = gap(0.0);
        let still = helical_flow(&f, &g, 0.0, 2.0e3).unwrap();
        let turning = helical_flow(&f, &g, 20.0, 2.0e3).unwrap();
        // The rotation thins the mud: more axial flux at the same gradient.
        assert!(
            turning.flow_m3_s > 1.05 * still.flow_m3_s,
            "{} {}",
            turning.flow_m3_s,
            still.flow_m3_s
        );
        let alone = helical_flow(&f, &g, 20.0, 0.0).unwrap();
        assert!(turning.torque_n_m < alone.torque_n_m);
    }

    #[test]
    fn the_grid_is_converged() {
        let f = fluid(Rheology::HerschelBulkley {
            yield_stress_pa: 6.0,
            consistency_k_pa_sn: 0.3,
            flow_behaviour_n: 0.6,
        });
        let g = gap(0.0);
        let coarse = helical_flow_on(&f, &g, 15.0, 2.0e4, CELLS).unwrap();
        let fine = helical_flow_on(&f, &g, 15.0, 2.0e4, 4 * CELLS).unwrap();
        assert!((coarse.flow_m3_s / fine.flow_m3_s - 1.0).abs() < 1e-4);
        assert!((coarse.torque_n_m / fine.torque_n_m - 1.0).abs() < 1e-5);
    }

    #[test]
    fn slip_buys_more_speed_and_more_flux() {
        let f = fluid(Rheology::Newtonian {
            viscosity_pa_s: 0.04,
        });
        let plain = helical_flow(&f, &gap(0.0), 20.0, 3.0e4).unwrap();
        let slipping = helical_flow(&f, &gap(2e-4), 20.0, 3.0e4).unwrap();
        assert!(slipping.torque_n_m < plain.torque_n_m);
        assert!(slipping.flow_m3_s > plain.flow_m3_s);
        assert!(helical_flow(&f, &gap(0.0), -1.0, 0.0).is_none());
    }
}
