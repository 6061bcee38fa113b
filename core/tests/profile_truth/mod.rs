//! Velocity profiles of known fluids, made without `profile_fit`'s closed
//! form: the shear rate `γ̇(s) = ((τ(s) − τy)/K)^(1/n)` with `τ = G s/c`
//! integrated from the wall inward by composite Gauss–Legendre quadrature,
//! so the fit is tested against the momentum balance (eq 3.3) and the law,
//! not against its own algebra. Then what a profiler does to it: noise, a
//! biased band at the walls, an offset origin, outliers. Shared by
//! tests/profile.rs and benches/profile.rs.

// Each target uses part of it.
#![allow(dead_code)]

use device_sim::rng::Rng;
use rheo_core::profile_fit::{Geometry, ProfilePoint, ProfileSetup};

/// A fluid and channel.
#[derive(Debug, Clone, Copy)]
pub struct Truth {
    /// Yield stress, Pa.
    pub yield_stress_pa: f64,
    /// Consistency, Pa·sⁿ.
    pub k_pa_sn: f64,
    /// Flow index.
    pub n: f64,
    /// Half-width (slot) or radius (pipe), m.
    pub h_m: f64,
    /// 1 for a slot, 2 for a pipe.
    pub c: f64,
    /// Driving gradient, Pa/m.
    pub g_pa_m: f64,
}

impl Truth {
    /// Shear rate at distance `s` from the centre.
    pub fn shear_rate(&self, s: f64) -> f64 {
        let tau = self.g_pa_m * s / self.c;
        if tau <= self.yield_stress_pa {
            0.0
        } else {
            ((tau - self.yield_stress_pa) / self.k_pa_sn).powf(1.0 / self.n)
        }
    }

    /// Velocity at distance `s`: `∫_s^h γ̇ ds'` on 400 panels of 5-point
    /// Gauss–Legendre, from the plug's edge where the rate starts (the
    /// integrand's only kink).
    pub fn velocity(&self, s: f64) -> f64 {
        let s0 = (self.c * self.yield_stress_pa / self.g_pa_m).min(self.h_m);
        let a = s.max(s0).min(self.h_m);
        let b = self.h_m;
        const X: [f64; 5] = [
            -0.906_179_845_938_664,
            -0.538_469_310_105_683,
            0.0,
            0.538_469_310_105_683,
            0.906_179_845_938_664,
        ];
        const W: [f64; 5] = [
            0.236_926_885_056_189,
            0.478_628_670_499_366,
            0.568_888_888_888_889,
            0.478_628_670_499_366,
            0.236_926_885_056_189,
        ];
        let panels = 400;
        let dx = (b - a) / panels as f64;
        let mut sum = 0.0;
        for p in 0..panels {
            let mid = a + (p as f64 + 0.5) * dx;
            for (x, w) in X.iter().zip(&W) {
                sum += w * self.shear_rate(mid + 0.5 * dx * x) * 0.5 * dx;
            }
        }
        sum
    }

    /// Wall shear stress, Pa.
    pub fn wall_stress_pa(&self) -> f64 {
        self.g_pa_m * self.h_m / self.c
    }

    /// Wall shear rate, 1/s.
    pub fn wall_rate_1_s(&self) -> f64 {
        self.shear_rate(self.h_m)
    }
}

/// A Newtonian fluid in a 10 mm slot.
pub fn newtonian_slot() -> Truth {
    Truth {
        yield_stress_pa: 0.0,
        k_pa_sn: 0.02,
        n: 1.0,
        h_m: 0.005,
        c: 1.0,
        g_pa_m: 1000.0,
    }
}

/// A power-law fluid (n 0.55) in a 25 mm pipe.
pub fn power_law_pipe() -> Truth {
    Truth {
        yield_stress_pa: 0.0,
        k_pa_sn: 0.3,
        n: 0.55,
        h_m: 0.0125,
        c: 2.0,
        g_pa_m: 1500.0,
    }
}

/// A Bingham fluid in a 10 mm slot, its yield stress 24 % of the wall's.
pub fn bingham_slot() -> Truth {
    Truth {
        yield_stress_pa: 1.2,
        k_pa_sn: 0.03,
        n: 1.0,
        h_m: 0.005,
        c: 1.0,
        g_pa_m: 1000.0,
    }
}

/// A Herschel–Bulkley fluid (τy 30 % of τw, n 0.6) in a 20 mm pipe.
pub fn herschel_bulkley_pipe() -> Truth {
    Truth {
        yield_stress_pa: 3.0,
        k_pa_sn: 0.5,
        n: 0.6,
        h_m: 0.01,
        c: 2.0,
        g_pa_m: 2000.0,
    }
}

/// The analysis' setup for `t`'s channel and gradient, with its defaults.
pub fn setup_for(t: &Truth) -> ProfileSetup {
    let geometry = if t.c == 1.0 {
        Geometry::Slot {
            width_m: 2.0 * t.h_m,
        }
    } else {
        Geometry::Pipe {
            diameter_m: 2.0 * t.h_m,
        }
    };
    ProfileSetup::new(geometry, t.g_pa_m)
}

/// What the profiler does to the truth.
#[derive(Debug, Clone, Copy)]
pub struct Profiler {
    /// Points from wall to wall, evenly spaced, the first and last half a
    /// spacing inside the walls.
    pub points: usize,
    /// Where the channel's centre is in the profiler's positions, m.
    pub centre_m: f64,
    /// Noise σ as a fraction of the centre velocity (known to the fit when
    /// `report_std`).
    pub noise_rel: f64,
    /// Whether each point carries its σ.
    pub report_std: bool,
    /// Points within this fraction of `h` of a wall read this much too high
    /// (relative): the measuring volume straddling the wall.
    pub wall_bias: (f64, f64),
    /// Every `k`-th point replaced by a fraction of its velocity (0: none).
    pub outlier_every: usize,
    /// Points on the side `y < centre` scaled by this (1: symmetric).
    pub left_scale: f64,
}

impl Default for Profiler {
    fn default() -> Self {
        Profiler {
            points: 64,
            centre_m: 0.0,
            noise_rel: 0.01,
            report_std: true,
            wall_bias: (0.0, 0.0),
            outlier_every: 0,
            left_scale: 1.0,
        }
    }
}

/// The measured profile of `truth` by `p`, with noise from `seed`.
pub fn measure(truth: &Truth, p: &Profiler, seed: u64) -> Vec<ProfilePoint> {
    let mut rng = Rng::new(seed);
    let h = truth.h_m;
    let v0 = truth.velocity(0.0);
    let sigma = p.noise_rel * v0;
    (0..p.points)
        .map(|i| {
            let y = -h + (i as f64 + 0.5) * 2.0 * h / p.points as f64;
            let s = y.abs();
            let mut v = truth.velocity(s);
            if y < 0.0 {
                v *= p.left_scale;
            }
            if h - s < p.wall_bias.0 * h {
                v += p.wall_bias.1 * v0;
            }
            v += sigma * rng.normal();
            if p.outlier_every > 0 && i % p.outlier_every == p.outlier_every / 2 {
                v *= 0.3;
            }
            ProfilePoint {
                position_m: y + p.centre_m,
                velocity_m_s: v,
                velocity_std_m_s: p.report_std.then_some(sigma),
            }
        })
        .collect()
}
