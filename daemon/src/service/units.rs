//! The units mud engineers use (API RP 13B, DEVICES.md §5), from a station's
//! SI record: mud weight in ppg and SG, viscosity in cP, Fann 35 dial
//! readings θ at 600/300/200/100/6/3 rpm, PV, YP in lbf/100 ft², and the
//! Marsh-funnel-equivalent time in s/quart. Pure arithmetic.

use crate::record::{CycleRecord, IntervalRecord};
use serde::Serialize;

/// kg/m³ per ppg.
pub const KG_M3_PER_PPG: f64 = 119.826;
/// Pa per lbf/100 ft².
pub const PA_PER_LBF_100FT2: f64 = 0.4788;
/// Fann 35 shear rate per rpm (s⁻¹).
pub const SHEAR_RATE_PER_RPM: f64 = 1.703;
/// lbf/100 ft² per dial degree.
pub const LBF_100FT2_PER_DEGREE: f64 = 1.067;
/// The Fann 35 speeds, as WITS items 2050–2055 order them.
pub const FANN_RPM: [f64; 6] = [3.0, 6.0, 100.0, 200.0, 300.0, 600.0];

/// A measurement in oilfield units. Every value is absent when the record
/// has nothing to derive it from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct MudReport {
    /// Mud weight, ppg.
    pub density_ppg: Option<f64>,
    /// Specific gravity (water 1000 kg/m³).
    pub density_sg: Option<f64>,
    /// Density, kg/m³ (for the `si` WITS units).
    pub density_kg_m3: Option<f64>,
    /// Apparent viscosity at the record's reference shear rate, cP.
    pub apparent_viscosity_cp: Option<f64>,
    /// Fann-equivalent dial readings at [`FANN_RPM`], degrees.
    pub fann_theta: Option<[f64; 6]>,
    /// Plastic viscosity θ600 − θ300, cP.
    pub plastic_viscosity_cp: Option<f64>,
    /// Yield point θ300 − PV, lbf/100 ft².
    pub yield_point_lbf_100ft2: Option<f64>,
    /// Marsh-funnel-equivalent time by Pitt's rule, s/quart.
    pub marsh_funnel_s_qt: Option<f64>,
}

/// Dial reading θ of a power-law fluid (`τ = K γ̇ⁿ`, Pa) at `rpm`.
pub fn fann_theta(k_pa_sn: f64, n: f64, rpm: f64) -> f64 {
    let tau_pa = k_pa_sn * (SHEAR_RATE_PER_RPM * rpm).powf(n);
    tau_pa / PA_PER_LBF_100FT2 / LBF_100FT2_PER_DEGREE
}

fn report(
    density_kg_m3: Option<f64>,
    mu_app_pa_s: Option<f64>,
    law: Option<(f64, f64)>,
) -> MudReport {
    let theta = law.map(|(k, n)| FANN_RPM.map(|rpm| fann_theta(k, n, rpm)));
    let pv = theta.map(|t| t[5] - t[4]);
    let yp = theta.zip(pv).map(|(t, pv)| t[4] - pv);
    let funnel = density_kg_m3
        .zip(mu_app_pa_s)
        .filter(|(rho, _)| *rho > 0.0)
        // Pitt: μ_app[cP] ≈ ρ[g/cm³] (t − 25).
        .map(|(rho, mu)| 25.0 + mu * 1e3 / (rho / 1e3));
    MudReport {
        density_ppg: density_kg_m3.map(|d| d / KG_M3_PER_PPG),
        density_sg: density_kg_m3.map(|d| d / 1000.0),
        density_kg_m3,
        apparent_viscosity_cp: mu_app_pa_s.map(|m| m * 1e3),
        fann_theta: theta,
        plastic_viscosity_cp: pv,
        yield_point_lbf_100ft2: yp,
        marsh_funnel_s_qt: funnel,
    }
}

impl MudReport {
    /// From a Marsh-funnel cycle: its density, its apparent viscosity, and
    /// its power law (or, unresolved, its Newtonian viscosity).
    pub fn from_cycle(r: &CycleRecord) -> MudReport {
        let law = match (r.consistency_k_pa_sn, r.flow_behaviour_n) {
            (Some(k), Some(n)) => Some((k, n)),
            _ => r.viscosity_pa_s.map(|mu| (mu, 1.0)),
        };
        report(r.density_kg_m3, r.viscosity_pa_s, law)
    }

    /// From a helical interval: `n`, `M` and the apparent viscosity; density
    /// is the configured one the fit used (`density_kg_m3`).
    pub fn from_interval(r: &IntervalRecord, density_kg_m3: Option<f64>) -> MudReport {
        let law = r.consistency_m_pa_sn.zip(r.flow_behaviour_n);
        report(density_kg_m3, r.apparent_viscosity_pa_s, law)
    }

    /// From a stored measurement line (`cycle` or `interval`), as
    /// [`MudReport::from_cycle`] and [`MudReport::from_interval`] read the
    /// records: the last values after a restart. `None` for other kinds.
    pub fn from_stored(
        kind: &str,
        v: &serde_json::Value,
        density_kg_m3: Option<f64>,
    ) -> Option<MudReport> {
        let f = |k: &str| v[k].as_f64();
        match kind {
            "cycle" => {
                let law = match (f("consistency_k_pa_sn"), f("flow_behaviour_n")) {
                    (Some(k), Some(n)) => Some((k, n)),
                    _ => f("viscosity_pa_s").map(|mu| (mu, 1.0)),
                };
                Some(report(f("density_kg_m3"), f("viscosity_pa_s"), law))
            }
            "interval" => Some(report(
                density_kg_m3,
                f("apparent_viscosity_pa_s"),
                f("consistency_m_pa_sn").zip(f("flow_behaviour_n")),
            )),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn water_reads_like_water() {
        // 1 mPa·s, 1000 kg/m³: 8.35 ppg, SG 1, θ600 ≈ 2, PV 1 cP, YP 0,
        // and about 26 s/quart in the funnel (DEVICES.md §5).
        let r = report(Some(1000.0), Some(1e-3), Some((1e-3, 1.0)));
        assert!((r.density_ppg.unwrap() - 8.345).abs() < 0.01);
        assert_eq!(r.density_sg, Some(1.0));
        let t = r.fann_theta.unwrap();
        assert!((t[5] - 2.0).abs() < 0.01, "{t:?}");
        assert!((r.plastic_viscosity_cp.unwrap() - 1.0).abs() < 0.01);
        assert!(r.yield_point_lbf_100ft2.unwrap().abs() < 0.01);
        assert!((r.marsh_funnel_s_qt.unwrap() - 26.0).abs() < 1e-9);
    }

    #[test]
    fn a_shear_thinning_mud_has_a_yield_point() {
        // K 0.5 Pa·sⁿ, n 0.5: θ300 = 0.5·511^0.5/0.4788/1.067 ≈ 22.1,
        // θ600 ≈ 31.3, PV ≈ 9.2 cP, YP ≈ 12.9 lbf/100 ft².
        let r = report(Some(1200.0), None, Some((0.5, 0.5)));
        let t = r.fann_theta.unwrap();
        assert!((t[4] - 22.12).abs() < 0.05, "{t:?}");
        assert!((t[5] - 31.29).abs() < 0.05, "{t:?}");
        assert!(r.yield_point_lbf_100ft2.unwrap() > 12.0);
        assert_eq!(r.marsh_funnel_s_qt, None);
    }
}
