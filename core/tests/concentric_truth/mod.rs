//! Concentric-cylinder sweeps of known muds, made by the simulator's
//! coupled helical-flow solver (rheo-device-sim `concentric`, not the
//! station's decoupled relations), as the station's instruments read them:
//! 0.2 % speed noise, 0.5 % + 2 µN·m torque noise, 0.5 % gradient and 1 %
//! flow noise, each point's σ known. Shared by tests/concentric.rs and
//! benches/concentric.rs.

// Each target uses part of it.
#![allow(dead_code)]

use device_sim::concentric::{helical_flow, Gap};
use device_sim::fluid::{Fluid, Rheology};
use device_sim::rng::Rng;
use rheo_core::couette::Annulus;
use rheo_core::couette_fit::{AxialPoint, CouetteSetup, TorquePoint};

pub const R1_M: f64 = 0.016;
pub const R2_M: f64 = 0.020;
pub const L_M: f64 = 0.10;
pub const REFERENCE_RATE_1_S: f64 = 100.0;

pub fn annulus() -> Annulus {
    Annulus {
        inner_radius_m: R1_M,
        outer_radius_m: R2_M,
        torque_length_m: L_M,
    }
}

pub fn gap(slip: f64) -> Gap {
    Gap {
        inner_radius_m: R1_M,
        outer_radius_m: R2_M,
        torque_length_m: L_M,
        slip_m_per_pa_s: slip,
    }
}

pub fn setup(density: f64) -> CouetteSetup {
    CouetteSetup {
        annulus: annulus(),
        density_kg_m3: density,
        reference_shear_rate_1_s: REFERENCE_RATE_1_S,
        max_n_std: 0.1,
        // The sweeps here are drawn with no calibration error.
        torque_systematic_rel: 0.0,
        flow_systematic_rel: 0.0,
        gradient_systematic_rel: 0.0,
    }
}

/// A scene: the mud, its walls, the sweeps.
#[derive(Debug, Clone)]
pub struct Scene {
    pub name: &'static str,
    pub rheology: Rheology,
    pub slip: f64,
    pub speeds_rad_s: Vec<f64>,
    pub gradients_pa_m: Vec<f64>,
    /// The axial gradient held during the speed sweep (0: the valve shut,
    /// the station's default).
    pub low_gradient_pa_m: f64,
    /// The speed held during the flow sweep (0: the motor stopped).
    pub low_speed_rad_s: f64,
}

impl Scene {
    /// The same sweeps with `n` points each, over the same ranges.
    pub fn with_points(mut self, n: usize) -> Scene {
        let respace = |v: &[f64]| log_spaced(v[0], v[v.len() - 1], n);
        self.speeds_rad_s = respace(&self.speeds_rad_s);
        self.gradients_pa_m = respace(&self.gradients_pa_m);
        self
    }

    /// The truth's viscosity at the reference rate, Pa·s.
    pub fn truth_viscosity_pa_s(&self) -> f64 {
        // The sim's own law, with no suspension: the mud the plant flows.
        Fluid::new(self.rheology, 1300.0, None).apparent_viscosity_pa_s(REFERENCE_RATE_1_S)
    }
}

pub fn log_spaced(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    (0..n)
        .map(|i| lo * (hi / lo).powf(i as f64 / (n - 1) as f64))
        .collect()
}

pub fn scenes() -> Vec<Scene> {
    vec![
        Scene {
            name: "oil",
            rheology: Rheology::Newtonian {
                viscosity_pa_s: 0.05,
            },
            slip: 0.0,
            speeds_rad_s: log_spaced(2.0, 40.0, 8),
            gradients_pa_m: log_spaced(2.0e3, 4.0e4, 8),
            low_gradient_pa_m: 0.0,
            low_speed_rad_s: 0.0,
        },
        Scene {
            name: "power-law mud",
            rheology: Rheology::PowerLaw {
                consistency_k_pa_sn: 0.5,
                flow_behaviour_n: 0.55,
            },
            slip: 0.0,
            speeds_rad_s: log_spaced(2.0, 60.0, 8),
            gradients_pa_m: log_spaced(1.5e3, 8.0e3, 8),
            low_gradient_pa_m: 0.0,
            low_speed_rad_s: 0.0,
        },
        Scene {
            name: "yield-stress mud",
            rheology: Rheology::HerschelBulkley {
                yield_stress_pa: 6.0,
                consistency_k_pa_sn: 0.3,
                flow_behaviour_n: 0.7,
            },
            slip: 0.0,
            speeds_rad_s: log_spaced(4.0, 60.0, 8),
            gradients_pa_m: log_spaced(7.0e3, 2.0e4, 8),
            low_gradient_pa_m: 0.0,
            low_speed_rad_s: 0.0,
        },
        // Helical points: each sweep with the other flow on, weak.
        Scene {
            name: "power-law mud, helical points",
            rheology: Rheology::PowerLaw {
                consistency_k_pa_sn: 0.5,
                flow_behaviour_n: 0.55,
            },
            slip: 0.0,
            speeds_rad_s: log_spaced(2.0, 60.0, 8),
            gradients_pa_m: log_spaced(1.5e3, 8.0e3, 8),
            low_gradient_pa_m: 300.0,
            low_speed_rad_s: 1.0,
        },
        // The same with a yield stress, where the coupling is strongest
        // (the axial flow unplugs mud the rotation left at rest).
        Scene {
            name: "yield-stress mud, helical points",
            rheology: Rheology::HerschelBulkley {
                yield_stress_pa: 6.0,
                consistency_k_pa_sn: 0.3,
                flow_behaviour_n: 0.7,
            },
            slip: 0.0,
            speeds_rad_s: log_spaced(4.0, 60.0, 8),
            gradients_pa_m: log_spaced(7.0e3, 2.0e4, 8),
            low_gradient_pa_m: 600.0,
            low_speed_rad_s: 1.0,
        },
    ]
}

/// The sweeps as the instruments read them.
pub fn measure(scene: &Scene, seed: u64) -> (Vec<TorquePoint>, Vec<AxialPoint>) {
    let fluid = Fluid::new(scene.rheology, 1300.0, None);
    let g = gap(scene.slip);
    let mut rng = Rng::new(seed);
    let mut torque = Vec::new();
    for &w in &scene.speeds_rad_s {
        let f = helical_flow(&fluid, &g, w, scene.low_gradient_pa_m).unwrap();
        let t_std = 0.005 * f.torque_n_m + 2e-6;
        let w_std = 0.002 * w;
        torque.push(TorquePoint {
            omega_rad_s: w + w_std * rng.normal(),
            omega_std_rad_s: w_std,
            torque_n_m: f.torque_n_m + t_std * rng.normal(),
            torque_std_n_m: t_std,
            gradient_pa_m: scene.low_gradient_pa_m,
        });
    }
    let mut axial = Vec::new();
    for &grad in &scene.gradients_pa_m {
        let f = helical_flow(&fluid, &g, scene.low_speed_rad_s, grad).unwrap();
        let q_std = 0.01 * f.flow_m3_s;
        let g_std = 0.005 * grad;
        axial.push(AxialPoint {
            gradient_pa_m: grad + g_std * rng.normal(),
            gradient_std_pa_m: g_std,
            flow_m3_s: f.flow_m3_s + q_std * rng.normal(),
            flow_std_m3_s: q_std,
            omega_rad_s: scene.low_speed_rad_s,
        });
    }
    (torque, axial)
}
