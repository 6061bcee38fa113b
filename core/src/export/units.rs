//! The units mud engineers use (API RP 13B, DEVICES.md §5), from a station's
//! SI record: mud weight in ppg and SG, viscosity in cP, Fann 35 dial
//! readings θ at 600/300/200/100/6/3 rpm, PV, YP and the tube's 10-s and
//! 10-min gels in lbf/100 ft², and the Marsh-funnel-equivalent time in
//! s/quart. Pure arithmetic.
//!
//! The funnel time comes from Pitt's rule, `μ_e[cP] = ρ[g/cm³] (t − 25)`
//! (M. J. Pitt, "The Marsh funnel and drilling fluid viscosity: a new
//! equation for field use", SPE Drilling & Completion 15(1), 3–6, 2000),
//! with `μ_e` the apparent viscosity at the funnel's own shear rate: for the
//! funnel times of typical muds Pitt's simulation of the funnel puts it at
//! about 2000 s⁻¹ ([`PITT_SHEAR_RATE_1_S`]), not the 511 s⁻¹ of the record's
//! reference viscosity. A law measured below that rate gives no funnel time
//! (`marsh_funnel` in `extrapolated`): a power law read beyond its steps is a
//! guess.
//!
//! Measured and configured values are kept apart: a [`MudReport`]'s
//! `density_*` (and the funnel time, which needs a density) are measured
//! only — a Marsh cycle's mass and level. The helical station measures no
//! density; the one in its config (used for its Reynolds check) is carried
//! as [`MudReport::configured_density_kg_m3`], which `/metrics` and WITS0
//! never send as a measurement.

use crate::record::{ConcentricRecord, CycleRecord, IntervalRecord};
use crate::tube_fit::Model;
use serde::Serialize;

/// kg/m³ per ppg.
pub const KG_M3_PER_PPG: f64 = 119.826;
/// Pa per lbf/100 ft².
pub const PA_PER_LBF_100FT2: f64 = 0.4788;
/// Fann 35 shear rate per rpm (s⁻¹).
pub const SHEAR_RATE_PER_RPM: f64 = 1.703;
/// lbf/100 ft² per dial degree.
pub const LBF_100FT2_PER_DEGREE: f64 = 1.067;
/// The shear rate of the Marsh funnel's effective viscosity in Pitt's rule
/// (Pitt 2000, see the module docs), s⁻¹.
pub const PITT_SHEAR_RATE_1_S: f64 = 2000.0;
/// The Fann 35 speeds, as WITS items 2050–2055 order them.
pub const FANN_RPM: [f64; 6] = [3.0, 6.0, 100.0, 200.0, 300.0, 600.0];

/// A measurement in oilfield units. Every value is absent when the record
/// has nothing to derive it from, and every value read off the flow curve is
/// absent when its shear rate lies outside the range the measurement spanned
/// (it is then named in `extrapolated` instead). Every value but
/// `configured_density_kg_m3` was measured.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct MudReport {
    /// Measured mud weight, ppg.
    pub density_ppg: Option<f64>,
    /// Measured specific gravity (water 1000 kg/m³).
    pub density_sg: Option<f64>,
    /// Measured density, kg/m³ (for the `si` WITS units).
    pub density_kg_m3: Option<f64>,
    /// The density a station was configured with, not measured (the
    /// helical station's `density_kg_m3`, for its Reynolds check), kg/m³.
    /// Shown as such; never a measurement.
    pub configured_density_kg_m3: Option<f64>,
    /// Apparent viscosity at `apparent_viscosity_shear_rate_1_s`, cP.
    pub apparent_viscosity_cp: Option<f64>,
    /// The shear rate of `apparent_viscosity_cp`, s⁻¹.
    pub apparent_viscosity_shear_rate_1_s: Option<f64>,
    /// Apparent viscosity at 511 s⁻¹ (Fann 300 rpm), cP.
    pub viscosity_511_cp: Option<f64>,
    /// API apparent viscosity `θ600/2`, cP.
    pub api_apparent_viscosity_cp: Option<f64>,
    /// Fann-equivalent dial readings at [`FANN_RPM`], degrees.
    pub fann_theta: [Option<f64>; 6],
    /// Plastic viscosity θ600 − θ300, cP.
    pub plastic_viscosity_cp: Option<f64>,
    /// Yield point θ300 − PV, lbf/100 ft².
    pub yield_point_lbf_100ft2: Option<f64>,
    /// Low-shear yield point 2θ3 − θ6, lbf/100 ft².
    pub low_shear_yield_point_lbf_100ft2: Option<f64>,
    /// The model's yield stress τy, lbf/100 ft².
    pub yield_stress_lbf_100ft2: Option<f64>,
    /// The model the values come from.
    pub model: Option<Model>,
    /// Flow behaviour index `n` of the model.
    pub flow_behaviour_n: Option<f64>,
    /// Consistency `K` of the model, Pa·sⁿ.
    pub consistency_k_pa_sn: Option<f64>,
    /// Marsh-funnel-equivalent time by Pitt's rule, s/quart: from the
    /// measured density only, and the law's apparent viscosity at
    /// [`PITT_SHEAR_RATE_1_S`] (withheld when the law was not measured there).
    pub marsh_funnel_s_qt: Option<f64>,
    /// The sample's measured temperature, °C (the record's
    /// `temperature_c`).
    pub temperature_c: Option<f64>,
    /// The 10-s gel from the tube (a Marsh cycle's `gel_10s_pa`), lbf/100 ft².
    pub gel_10s_lbf_100ft2: Option<f64>,
    /// The 10-min gel (`gel_10min_pa`), lbf/100 ft².
    pub gel_10min_lbf_100ft2: Option<f64>,
    /// Values withheld because their shear rate lies outside the measured
    /// range (`theta3` … `theta600`, `pv`, `yp`, `lsyp`, `av_api`,
    /// `viscosity_511`, `marsh_funnel`).
    pub extrapolated: Vec<&'static str>,
}

/// Dial reading θ of `τ = τy + K γ̇ⁿ` (Pa) at `rpm`.
pub fn fann_theta(yield_stress_pa: f64, k_pa_sn: f64, n: f64, rpm: f64) -> f64 {
    let tau_pa = yield_stress_pa + k_pa_sn * (SHEAR_RATE_PER_RPM * rpm).powf(n);
    tau_pa / PA_PER_LBF_100FT2 / LBF_100FT2_PER_DEGREE
}

/// A measured flow law: `τ = τy + K γ̇ⁿ` and where it was measured.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Law {
    /// Which model.
    pub model: Option<Model>,
    /// `τy`, Pa.
    pub yield_stress_pa: f64,
    /// `K`, Pa·sⁿ.
    pub k_pa_sn: f64,
    /// `n`.
    pub n: f64,
    /// Shear rates measured (s⁻¹); `None`: the law holds at every rate
    /// (a Newtonian fluid), or the range is unknown.
    pub range_1_s: Option<(f64, f64)>,
}

impl Law {
    /// Whether the law may be read at `rate` (2 % slack at the ends: the
    /// steps' own rates are estimates).
    fn holds_at(&self, rate_1_s: f64) -> bool {
        self.range_1_s
            .is_none_or(|(lo, hi)| rate_1_s >= 0.98 * lo && rate_1_s <= 1.02 * hi)
    }
}

const THETA_NAMES: [&str; 6] = [
    "theta3", "theta6", "theta100", "theta200", "theta300", "theta600",
];

fn report(density_kg_m3: Option<f64>, mu_app: Option<(f64, f64)>, law: Option<Law>) -> MudReport {
    let mut extrapolated = Vec::new();
    let mut theta = [None; 6];
    if let Some(l) = law {
        for (i, rpm) in FANN_RPM.iter().enumerate() {
            if l.holds_at(SHEAR_RATE_PER_RPM * rpm) {
                theta[i] = Some(fann_theta(l.yield_stress_pa, l.k_pa_sn, l.n, *rpm));
            } else {
                extrapolated.push(THETA_NAMES[i]);
            }
        }
    }
    let pv = theta[5].zip(theta[4]).map(|(t600, t300)| t600 - t300);
    let yp = theta[4].zip(pv).map(|(t300, pv)| t300 - pv);
    let lsyp = theta[0].zip(theta[1]).map(|(t3, t6)| 2.0 * t3 - t6);
    let v511 = law.and_then(|l| {
        let g = SHEAR_RATE_PER_RPM * 300.0;
        l.holds_at(g)
            .then(|| (l.yield_stress_pa + l.k_pa_sn * g.powf(l.n)) / g * 1e3)
    });
    if law.is_some() {
        for (missing, name) in [
            (pv.is_none(), "pv"),
            (yp.is_none(), "yp"),
            (lsyp.is_none(), "lsyp"),
            (theta[5].is_none(), "av_api"),
            (v511.is_none(), "viscosity_511"),
        ] {
            if missing {
                extrapolated.push(name);
            }
        }
    }
    // Pitt: μ_e[cP] ≈ ρ[g/cm³] (t − 25), μ_e at the funnel's ~2000 s⁻¹.
    let mu_funnel = law.and_then(|l| {
        let g = PITT_SHEAR_RATE_1_S;
        l.holds_at(g)
            .then(|| (l.yield_stress_pa + l.k_pa_sn * g.powf(l.n)) / g)
    });
    if law.is_some() && mu_funnel.is_none() {
        extrapolated.push("marsh_funnel");
    }
    let funnel = density_kg_m3
        .zip(mu_funnel)
        .filter(|(rho, _)| *rho > 0.0)
        .map(|(rho, mu)| 25.0 + mu * 1e3 / (rho / 1e3));
    MudReport {
        density_ppg: density_kg_m3.map(|d| d / KG_M3_PER_PPG),
        density_sg: density_kg_m3.map(|d| d / 1000.0),
        density_kg_m3,
        configured_density_kg_m3: None,
        apparent_viscosity_cp: mu_app.map(|m| m.0 * 1e3),
        apparent_viscosity_shear_rate_1_s: mu_app.map(|m| m.1),
        viscosity_511_cp: v511,
        // API RP 13B: the 600 rpm dial reading in degrees, halved, is cP.
        api_apparent_viscosity_cp: theta[5].map(|t| t / 2.0),
        fann_theta: theta,
        plastic_viscosity_cp: pv,
        yield_point_lbf_100ft2: yp,
        low_shear_yield_point_lbf_100ft2: lsyp,
        yield_stress_lbf_100ft2: law.map(|l| l.yield_stress_pa / PA_PER_LBF_100FT2),
        model: law.and_then(|l| l.model),
        flow_behaviour_n: law.map(|l| l.n),
        consistency_k_pa_sn: law.map(|l| l.k_pa_sn),
        marsh_funnel_s_qt: funnel,
        temperature_c: None,
        gel_10s_lbf_100ft2: None,
        gel_10min_lbf_100ft2: None,
        extrapolated,
    }
}

/// A gel in Pa as lbf/100 ft².
fn gel_lbf(gel_pa: Option<f64>) -> Option<f64> {
    gel_pa.map(|g| g / PA_PER_LBF_100FT2)
}

/// The law of a Marsh record's fields: its model's `τy`, `K`, `n` and the
/// measured range (a Newtonian law holds at every rate).
fn cycle_law(
    model: Option<Model>,
    yield_stress_pa: Option<f64>,
    k: Option<f64>,
    n: Option<f64>,
    range: Option<(f64, f64)>,
) -> Option<Law> {
    let model = model?;
    Some(Law {
        model: Some(model),
        yield_stress_pa: yield_stress_pa.unwrap_or(0.0),
        k_pa_sn: k?,
        n: n?,
        range_1_s: if model == Model::Newtonian {
            None
        } else {
            range
        },
    })
}

impl MudReport {
    /// From a Marsh-funnel cycle: its density, its apparent viscosity, and
    /// its model read inside the shear range its steps spanned.
    pub fn from_cycle(r: &CycleRecord) -> MudReport {
        let law = cycle_law(
            r.model,
            r.yield_stress_pa,
            r.consistency_k_pa_sn,
            r.flow_behaviour_n,
            r.shear_rate_range_1_s,
        );
        // A density no rest confirmed (module `station`: the station stopped
        // before its next rest) stays in the record, flagged; the exports
        // carry only what the instruments vouch for.
        let density = r
            .density_kg_m3
            .filter(|_| !r.flags.contains(&crate::record::Flag::DensityUnconfirmed));
        MudReport {
            temperature_c: r.temperature_c,
            gel_10s_lbf_100ft2: gel_lbf(r.gel_10s_pa),
            gel_10min_lbf_100ft2: gel_lbf(r.gel_10min_pa),
            ..report(
                density,
                r.viscosity_pa_s.map(|v| (v, r.reference_shear_rate_1_s)),
                law,
            )
        }
    }

    /// From a helical interval: its model's `τy`, `n`, `M` and the apparent
    /// viscosity. The station measures no density: the one its fit used
    /// (`configured_density_kg_m3`, from its config) is kept as configured,
    /// and neither a density nor the funnel time (Pitt's rule needs one) is
    /// given. The interval carries no shear-rate range yet, so its law is
    /// read at every rate.
    pub fn from_interval(r: &IntervalRecord, configured_density_kg_m3: Option<f64>) -> MudReport {
        let law = r
            .consistency_m_pa_sn
            .zip(r.flow_behaviour_n)
            .map(|(m, n)| Law {
                model: r.model,
                yield_stress_pa: r.yield_stress_pa.unwrap_or(0.0),
                k_pa_sn: m,
                n,
                range_1_s: None,
            });
        MudReport {
            configured_density_kg_m3,
            temperature_c: r.temperature_c,
            ..report(
                None,
                r.apparent_viscosity_pa_s
                    .map(|v| (v, r.reference_shear_rate_1_s)),
                law,
            )
        }
    }

    /// From a concentric interval: the combined law and its viscosity at
    /// the reference rate, read inside the shear range both sweeps spanned.
    /// Nothing when the two methods disagree or one is missing (the record
    /// keeps each side's fit; the rig's feeds carry only the checked
    /// value). The station measures no density.
    pub fn from_concentric(r: &ConcentricRecord) -> MudReport {
        let law = r.combined_fit.as_ref().map(|f| Law {
            model: Some(f.model),
            yield_stress_pa: f.yield_stress_pa,
            k_pa_sn: f.consistency_k_pa_sn,
            n: f.flow_behaviour_n,
            range_1_s: Some(f.shear_rate_range_1_s),
        });
        report(
            None,
            r.viscosity_pa_s.map(|v| (v, r.reference_shear_rate_1_s)),
            law,
        )
    }

    /// From a stored measurement line (`cycle` or `interval`), as
    /// [`MudReport::from_cycle`] and [`MudReport::from_interval`] read the
    /// records: the last values after a restart; `configured_density_kg_m3`
    /// is a helical station's (a stored cycle carries its own measured one).
    /// `None` for other kinds.
    pub fn from_stored(
        kind: &str,
        v: &serde_json::Value,
        configured_density_kg_m3: Option<f64>,
    ) -> Option<MudReport> {
        let f = |k: &str| v[k].as_f64();
        let pair = |k: &str| Some((v[k][0].as_f64()?, v[k][1].as_f64()?));
        let rate = f("reference_shear_rate_1_s").unwrap_or(511.0);
        match kind {
            "cycle" => {
                let model = serde_json::from_value::<Model>(v["model"].clone()).ok();
                let law = cycle_law(
                    model,
                    f("yield_stress_pa"),
                    f("consistency_k_pa_sn"),
                    f("flow_behaviour_n"),
                    pair("shear_rate_range_1_s"),
                );
                let unconfirmed = v["flags"]
                    .as_array()
                    .is_some_and(|a| a.iter().any(|f| f == "density_unconfirmed"));
                Some(MudReport {
                    temperature_c: f("temperature_c"),
                    gel_10s_lbf_100ft2: gel_lbf(f("gel_10s_pa")),
                    gel_10min_lbf_100ft2: gel_lbf(f("gel_10min_pa")),
                    ..report(
                        f("density_kg_m3").filter(|_| !unconfirmed),
                        f("viscosity_pa_s").map(|m| (m, rate)),
                        law,
                    )
                })
            }
            "concentric" => {
                let c = &v["combined_fit"];
                let g = |k: &str| c[k].as_f64();
                let law = g("consistency_k_pa_sn")
                    .zip(g("flow_behaviour_n"))
                    .map(|(k, n)| Law {
                        model: serde_json::from_value::<Model>(c["model"].clone()).ok(),
                        yield_stress_pa: g("yield_stress_pa").unwrap_or(0.0),
                        k_pa_sn: k,
                        n,
                        range_1_s: c["shear_rate_range_1_s"][0]
                            .as_f64()
                            .zip(c["shear_rate_range_1_s"][1].as_f64()),
                    });
                Some(report(None, f("viscosity_pa_s").map(|m| (m, rate)), law))
            }
            "interval" => Some(MudReport {
                configured_density_kg_m3,
                temperature_c: f("temperature_c"),
                ..report(
                    None,
                    f("apparent_viscosity_pa_s").map(|m| (m, rate)),
                    f("consistency_m_pa_sn")
                        .zip(f("flow_behaviour_n"))
                        .map(|(m, n)| Law {
                            model: serde_json::from_value::<Model>(v["model"].clone()).ok(),
                            yield_stress_pa: f("yield_stress_pa").unwrap_or(0.0),
                            k_pa_sn: m,
                            n,
                            range_1_s: None,
                        }),
                )
            }),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn newtonian(mu: f64) -> Law {
        Law {
            model: Some(Model::Newtonian),
            yield_stress_pa: 0.0,
            k_pa_sn: mu,
            n: 1.0,
            range_1_s: None,
        }
    }

    #[test]
    fn water_reads_like_water() {
        // 1 mPa·s, 1000 kg/m³: 8.35 ppg, SG 1, θ600 ≈ 2, PV 1 cP, YP 0,
        // and about 26 s/quart in the funnel (DEVICES.md §5).
        let r = report(Some(1000.0), Some((1e-3, 511.0)), Some(newtonian(1e-3)));
        assert!((r.density_ppg.unwrap() - 8.345).abs() < 0.01);
        assert_eq!(r.density_sg, Some(1.0));
        let t = r.fann_theta;
        assert!((t[5].unwrap() - 2.0).abs() < 0.01, "{t:?}");
        assert!((r.plastic_viscosity_cp.unwrap() - 1.0).abs() < 0.01);
        assert!(r.yield_point_lbf_100ft2.unwrap().abs() < 0.01);
        assert!((r.marsh_funnel_s_qt.unwrap() - 26.0).abs() < 1e-9);
        assert!(r.extrapolated.is_empty());
    }

    #[test]
    fn a_shear_thinning_mud_has_a_yield_point() {
        // K 0.5 Pa·sⁿ, n 0.5: θ300 = 0.5·511^0.5/0.4788/1.067 ≈ 22.1,
        // θ600 ≈ 31.3, PV ≈ 9.2 cP, YP ≈ 12.9 lbf/100 ft².
        let law = Law {
            model: Some(Model::PowerLaw),
            yield_stress_pa: 0.0,
            k_pa_sn: 0.5,
            n: 0.5,
            range_1_s: Some((100.0, 2000.0)),
        };
        let r = report(Some(1200.0), None, Some(law));
        let t = r.fann_theta;
        assert!((t[4].unwrap() - 22.12).abs() < 0.05, "{t:?}");
        assert!((t[5].unwrap() - 31.29).abs() < 0.05, "{t:?}");
        assert!(r.yield_point_lbf_100ft2.unwrap() > 12.0);
        // Pitt's rule at 2000 s⁻¹, inside the measured range: μ_e =
        // 0.5·2000^−0.5 = 11.18 mPa·s, t = 25 + 11.18/1.2 = 34.3 s/qt
        // (at 511 s⁻¹ it would have read 43.4 s/qt).
        let t_funnel = r.marsh_funnel_s_qt.unwrap();
        assert!((t_funnel - (25.0 + 0.5 * 2000f64.powf(-0.5) * 1e3 / 1.2)).abs() < 1e-9);
        // θ3 and θ6 (5 and 10 s⁻¹) were not measured: withheld, and named.
        assert_eq!((t[0], t[1]), (None, None));
        assert_eq!(r.low_shear_yield_point_lbf_100ft2, None);
        assert_eq!(r.extrapolated, vec!["theta3", "theta6", "lsyp"]);
    }

    #[test]
    fn a_herschel_bulkley_mud_reads_its_yield_stress_at_low_shear() {
        // τy 5 Pa, K 0.3, n 0.6 measured from 3 to 1100 s⁻¹: LSYP 2θ3 − θ6
        // is close to τy (10.4 lbf/100 ft²), the power law's was ~3.
        let law = Law {
            model: Some(Model::HerschelBulkley),
            yield_stress_pa: 5.0,
            k_pa_sn: 0.3,
            n: 0.6,
            range_1_s: Some((3.0, 1100.0)),
        };
        let r = report(Some(1300.0), Some((0.0345, 511.0)), Some(law));
        let ty = 5.0 / PA_PER_LBF_100FT2;
        assert!((r.yield_stress_lbf_100ft2.unwrap() - ty).abs() < 1e-9);
        // θ3 = 11.35, θ6 = 12.16 dial degrees: LSYP 10.54, within 1 % of τy.
        let lsyp = r.low_shear_yield_point_lbf_100ft2.unwrap();
        assert!(
            (lsyp - 10.54).abs() < 0.02 && (lsyp / ty - 1.0).abs() < 0.01,
            "{lsyp}"
        );
        let v511 = r.viscosity_511_cp.unwrap();
        assert!((v511 - (5.0 + 0.3 * 511.0f64.powf(0.6)) / 511.0 * 1e3).abs() < 0.5);
        assert!(
            (r.api_apparent_viscosity_cp.unwrap() - r.fann_theta[5].unwrap() / 2.0).abs() < 1e-12
        );
        // Measured up to 1100 s⁻¹ only: no funnel time at Pitt's 2000 s⁻¹.
        assert_eq!(r.marsh_funnel_s_qt, None);
        assert_eq!(r.extrapolated, vec!["marsh_funnel"]);
    }

    fn interval() -> IntervalRecord {
        IntervalRecord {
            station: "helical-1".into(),
            interval: 1,
            started_s: 0.0,
            finished_s: 30.0,
            sweep_plan: crate::record::SweepPlan::Default,
            model: Some(Model::PowerLaw),
            flow_behaviour_n: Some(0.6),
            flow_behaviour_n_std: None,
            flow_behaviour_n_ci95: None,
            yield_stress_pa: Some(0.0),
            yield_stress_std_pa: None,
            yield_stress_ci95: None,
            consistency_m_pa_sn: Some(0.3),
            consistency_m_std_pa_sn: None,
            consistency_m_ci95: None,
            apparent_viscosity_pa_s: Some(0.025),
            reference_shear_rate_1_s: 511.0,
            end_loss_pa: None,
            residual_std: None,
            converged: true,
            reynolds_max: None,
            points: Vec::new(),
            outliers: Vec::new(),
            flags: Vec::new(),
            error: None,
            lost_frames: 0,
            temperature_c: None,
            temperature_std_c: None,
        }
    }

    #[test]
    fn a_helical_interval_measures_no_density() {
        // Issue 14: the helical station's configured 1200 kg/m³ went out as
        // a measured mud weight and, through Pitt's rule, a funnel time.
        let r = MudReport::from_interval(&interval(), Some(1200.0));
        assert_eq!(
            (r.density_kg_m3, r.density_ppg, r.density_sg),
            (None, None, None)
        );
        assert_eq!(
            r.marsh_funnel_s_qt, None,
            "Pitt's rule needs a measured density"
        );
        assert_eq!(r.configured_density_kg_m3, Some(1200.0));
        // What it does measure is all there.
        assert!((r.apparent_viscosity_cp.unwrap() - 25.0).abs() < 1e-9);
        assert!(r.fann_theta.iter().all(Option::is_some), "{r:?}");
        assert!(r.plastic_viscosity_cp.is_some() && r.yield_point_lbf_100ft2.is_some());

        // The same after a restart, from the stored line.
        let v = serde_json::json!({
            "model": "power_law", "flow_behaviour_n": 0.6, "consistency_m_pa_sn": 0.3,
            "yield_stress_pa": 0.0, "apparent_viscosity_pa_s": 0.025,
            "reference_shear_rate_1_s": 511.0,
        });
        let s = MudReport::from_stored("interval", &v, Some(1200.0)).unwrap();
        assert_eq!(s, r);
    }

    /// A cycle's gels in lbf/100 ft² (0.4788 Pa), from the stored line as
    /// from the record; none where the cycle took none.
    #[test]
    fn a_cycle_gel_reads_in_lbf_per_100_ft2() {
        let v = serde_json::json!({
            "model": "newtonian", "flow_behaviour_n": 1.0, "consistency_k_pa_sn": 0.02,
            "viscosity_pa_s": 0.02, "gel_10s_pa": 4.788, "gel_10min_pa": null,
        });
        let r = MudReport::from_stored("cycle", &v, None).unwrap();
        assert!((r.gel_10s_lbf_100ft2.unwrap() - 10.0).abs() < 1e-9);
        assert_eq!(r.gel_10min_lbf_100ft2, None);
        let r = MudReport::from_stored("interval", &v, None).unwrap();
        assert_eq!(r.gel_10s_lbf_100ft2, None);
    }

    #[test]
    fn a_marsh_cycle_density_is_measured_and_the_argument_is_not_used() {
        let v = serde_json::json!({
            "model": "newtonian", "flow_behaviour_n": 1.0, "consistency_k_pa_sn": 0.02,
            "viscosity_pa_s": 0.02, "density_kg_m3": 870.0, "reference_shear_rate_1_s": 511.0,
        });
        let r = MudReport::from_stored("cycle", &v, Some(1200.0)).unwrap();
        assert_eq!(r.density_kg_m3, Some(870.0));
        assert_eq!(r.configured_density_kg_m3, None);
        assert!(r.marsh_funnel_s_qt.is_some());
        // A cycle that gave no density (implausible, tare moved) has none.
        let mut v = v;
        v["density_kg_m3"] = serde_json::Value::Null;
        let r = MudReport::from_stored("cycle", &v, None).unwrap();
        assert_eq!((r.density_kg_m3, r.marsh_funnel_s_qt), (None, None));
        // A density no rest confirmed stays in the record, not in the exports.
        v["density_kg_m3"] = serde_json::json!(870.0);
        v["flags"] = serde_json::json!(["density_unconfirmed"]);
        let r = MudReport::from_stored("cycle", &v, None).unwrap();
        assert_eq!(r.density_kg_m3, None);
    }
}
