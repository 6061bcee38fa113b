//! Fluids and tube flow: what the measuring tube of Fig. 2.1 does with a fluid.
//!
//! Three rheologies (Newtonian, power law, Herschel–Bulkley), with Kitano's
//! suspension correction (report eq. 3.21) and a thixotropic structure
//! ([`Thixotropy`], Moore 1959) as switchable effects. Tube flow is laminar
//! Poiseuille / Rabinowitsch–Mooney flow plus the end losses below; Newtonian
//! and power-law fluids go turbulent above Metzner–Reed Re 2100 (Blasius
//! friction), so the station's laminar flag has something real to catch.
//! Herschel–Bulkley flow is modelled laminar only, its tube flux by
//! quadrature of the constitutive law (the station fits the closed form of
//! the same law: the two agree to 1e-9, which a test checks, so a slip in
//! either shows).
//!
//! # End losses: the sim's physics, not the station's
//!
//! Gauge 8 reads the fluid at rest upstream of the tube; the tube discharges
//! a developed jet into the tank, whose pressure gauge 11 reads. The
//! mechanical-energy balance between the two gives
//!
//! ```text
//! p8 − p11 = 4 l τ_w / d                                 developed friction
//!          + α ρ v̄²/2                                     kinetic energy of the exit jet
//!          + (α − 1)(K∞ − 1 + 38/Re) ρ v̄²/2               excess friction of the entrance region
//!          + K_inlet ρ v̄²/2                               the inlet's shape
//! ```
//!
//! - **Kinetic energy** `α ρ v̄²/2`: the fluid leaves at rest upstream and
//!   leaves the tube with the developed profile, whose kinetic-energy
//!   coefficient `α = ∫v³dA/(A v̄³)` is computed by quadrature of the fluid's
//!   own developed profile ([`Fluid::profile_alpha`]): 2 for a Newtonian
//!   fluid, `3(3n+1)²/((2n+1)(5n+3))` for a power law, and for a yield-stress
//!   fluid a value that falls to 1 as the plug fills the tube (`τy/τ_w → 1`).
//!   Skelland (1967), *Non-Newtonian Flow and Heat Transfer*, ch. 5; Chhabra &
//!   Richardson (2008), *Non-Newtonian Flow and Applied Rheology*, §3. The
//!   jet's energy is dissipated in the tank, after gauge 11.
//! - **Developing flow.** For a Newtonian fluid entering with a flat profile,
//!   the pressure drop of the entrance region beyond the developed friction
//!   is `K(Re) ρ v̄²/2` with Chen's (1973, Ind. Eng. Chem. Fundam. 12, 57)
//!   `K(Re) = 1.20 + 38/Re` (`K(∞)`: 1.20; Shah 1978 gives 1.25). Of `K`, the
//!   part `α − 1 = 1` is the kinetic energy gained as the flat profile
//!   becomes parabolic: counted once, in the `α` term above together with the
//!   `1` of the flat profile's own energy from rest. The rest,
//!   `K − (α − 1) = 0.20 + 38/Re`, is excess wall friction, the only part
//!   added here. So a Newtonian total is `2.20 + 38/Re` (Hagenbach's `m ρ v̄²`
//!   with `m ≈ 1.1`, DEVICES.md §1) plus the inlet's shape.
//! - **Non-Newtonian developing flow: an approximation, said plainly.** The
//!   excess friction is scaled with the profile's distance from a plug,
//!   `(α − 1)(0.20 + 38/Re)` with the generalised Reynolds number `Re = 8 ρ
//!   v̄²/τ_w` (Metzner–Reed for a power law). It is Chen's exactly at `n = 1`
//!   and vanishes where a flat inlet is already the developed profile (`n →
//!   0`, `τy/τ_w → 1`); it is of the size of the power-law entrance values of
//!   Collins & Schowalter (1963, AIChE J. 9, 804) and Boger's review (1982),
//!   not fitted to them.
//! - **Inlet shape** `K_inlet` (`[rig] inlet_loss_k`, default 0): the extra
//!   loss of the real inlet over the flat-profile entry the entrance results
//!   assume — 0 for a well-rounded entry; a square-edged entry loses more, up
//!   to the 0.5 that handbooks give for turbulent flow (Idelchik, *Handbook of
//!   Hydraulic Resistance*, diagram 3-1), an upper bound in laminar flow. A
//!   rig constant the station cannot derive: it must calibrate it.
//! - **Above Re 2100** the friction is Blasius's and the end losses keep the
//!   laminar form (the station flags such a flow as not laminar; keeping the
//!   form keeps `Δp(Q)` monotone and continuous except at the friction jump).
//!
//! Where the station differs (today): it subtracts `k ρ v̄²/2` with a
//! constant `k` (1.1 by default) for every fluid and flow. The sim's end loss
//! depends on `n` and `τy/τ_w` through `α`, on `Re`, and on the rig's inlet
//! coefficient, so the station's correction is now tested against physics it
//! does not share. (The station's planned default, α(n) from the measured
//! flow curve plus a calibrated entrance coefficient, still differs: no
//! `38/Re` term, no yield-stress α, and its own entrance coefficient.)
//!
//! # Thixotropy
//!
//! A [`Thixotropy`] fluid keeps its base Herschel–Bulkley law with the yield
//! stress raised by the structure, `τy0 + λ Δτy`; the plant holds `λ` of the
//! mud in the measuring tube (see `plant.rs`), and [`Fluid::at_structure`]
//! gives the plain fluid the tube flow sees at that structure.

use serde::Deserialize;

/// Standard gravity.
pub const G_M_S2: f64 = 9.80665;

/// The rheology of the carrier fluid.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(tag = "model", rename_all = "snake_case", deny_unknown_fields)]
pub enum Rheology {
    /// `τ = η γ̇`.
    Newtonian {
        /// Dynamic viscosity.
        viscosity_pa_s: f64,
    },
    /// `τ = K γ̇ⁿ`.
    PowerLaw {
        /// Consistency `K`.
        consistency_k_pa_sn: f64,
        /// Flow behaviour index `n`.
        flow_behaviour_n: f64,
    },
    /// `τ = τ_y + K γ̇ⁿ` above the yield stress, no flow below.
    HerschelBulkley {
        /// Yield stress `τ_y`.
        yield_stress_pa: f64,
        /// Consistency `K`.
        consistency_k_pa_sn: f64,
        /// Flow behaviour index `n`.
        flow_behaviour_n: f64,
    },
}

/// Solids suspended in the fluid (Kitano, report eq. 3.21).
///
/// Switch it on to see what cuttings or barite do to the readings: viscosity
/// rises as `(1 − c/A)⁻²` and density moves to `(1 − c) ρ_f + c ρ_p`.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Suspension {
    /// Solids volume fraction `c`.
    pub solids_fraction: f64,
    /// Particle density `ρ_p`.
    pub particle_density_kg_m3: f64,
    /// Maximum packing `A` (0.78 from the report's simulations).
    #[serde(default = "default_packing")]
    pub max_packing: f64,
}

fn default_packing() -> f64 {
    0.78
}

/// Thixotropy by structural kinetics (`[fluid.thixotropy]`): Moore (1959),
/// Trans. Brit. Ceram. Soc. 58, 470; the form of Cheng & Evans (1965), Brit.
/// J. Appl. Phys. 16, 1599, and Mujumdar, Beris & Metzner (2002), J.
/// Non-Newt. Fluid Mech. 102, 157. A structure parameter `λ ∈ [0, 1]`
/// (1 fully built, 0 fully broken) follows
///
/// ```text
/// dλ/dt = a (1 − λ) − b γ̇ λ,    a = 1 / buildup_time_s,  b = breakdown_coefficient,
/// ```
///
/// and raises the Herschel–Bulkley yield stress of the base fluid:
/// `τ = τy0 + λ Δτy + K γ̇ⁿ` (Houska 1981's structural yield stress, with `K`
/// and `n` left alone). Only a Herschel–Bulkley base may carry it.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Thixotropy {
    /// Build-up time `1/a`: at rest the structure approaches 1 as
    /// `1 − (1 − λ0) e^(−t/buildup_time_s)`.
    pub buildup_time_s: f64,
    /// Breakdown coefficient `b` (dimensionless): under shear rate `γ̇` the
    /// structure breaks at the rate `b γ̇ λ`.
    pub breakdown_coefficient: f64,
    /// Yield stress a fully built structure adds, `Δτy`.
    pub delta_yield_stress_pa: f64,
}

/// The pre-shear that defines a "fully broken-down" structure for the gel
/// truth: 600 rpm of a Fann 35 (`1.703 × 600 = 1022 s⁻¹`), the stirring API RP
/// 13B-1 prescribes before a 10 s / 10 min gel reading.
pub const GEL_PRESHEAR_RATE_1_S: f64 = 1.703 * 600.0;

impl Thixotropy {
    fn rate_a_1_s(&self) -> f64 {
        1.0 / self.buildup_time_s
    }

    /// The structure in equilibrium with a steady shear rate:
    /// `λ_eq = a / (a + b γ̇)` (1 at rest).
    pub fn equilibrium_structure(&self, shear_rate_1_s: f64) -> f64 {
        let a = self.rate_a_1_s();
        a / (a + self.breakdown_coefficient * shear_rate_1_s.abs())
    }

    /// `λ` after `dt_s` at a constant shear rate, from `lambda`: the exact
    /// solution of the linear law, `λ_eq + (λ − λ_eq) e^(−(a + b γ̇) dt)`
    /// (stable for any step).
    pub fn evolve(&self, lambda: f64, shear_rate_1_s: f64, dt_s: f64) -> f64 {
        let a = self.rate_a_1_s();
        let rate = a + self.breakdown_coefficient * shear_rate_1_s.abs();
        let eq = a / rate;
        (eq + (lambda - eq) * (-rate * dt_s.max(0.0)).exp()).clamp(0.0, 1.0)
    }

    /// The structure of a fully broken-down sample:
    /// `λ_eq(GEL_PRESHEAR_RATE_1_S)`.
    pub fn broken_down_structure(&self) -> f64 {
        self.equilibrium_structure(GEL_PRESHEAR_RATE_1_S)
    }
}

/// A fluid as the rig sees it: effective rheology and density.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fluid {
    /// Effective rheology (suspension correction applied). With
    /// [`Fluid::thixotropy`], the fully broken-down base (`λ = 0`).
    pub rheology: Rheology,
    /// Effective density.
    pub density_kg_m3: f64,
    /// Structural kinetics of a thixotropic Herschel–Bulkley fluid (None: not
    /// thixotropic).
    pub thixotropy: Option<Thixotropy>,
}

impl Fluid {
    /// Carrier fluid plus optional suspended solids.
    pub fn new(rheology: Rheology, density_kg_m3: f64, suspension: Option<Suspension>) -> Self {
        let Some(s) = suspension else {
            return Fluid {
                rheology,
                density_kg_m3,
                thixotropy: None,
            };
        };
        let c = s.solids_fraction.clamp(0.0, 0.99 * s.max_packing);
        let factor = (1.0 - c / s.max_packing).powi(-2);
        let rheology = match rheology {
            Rheology::Newtonian { viscosity_pa_s } => Rheology::Newtonian {
                viscosity_pa_s: viscosity_pa_s * factor,
            },
            Rheology::PowerLaw {
                consistency_k_pa_sn,
                flow_behaviour_n,
            } => Rheology::PowerLaw {
                consistency_k_pa_sn: consistency_k_pa_sn * factor,
                flow_behaviour_n,
            },
            Rheology::HerschelBulkley {
                yield_stress_pa,
                consistency_k_pa_sn,
                flow_behaviour_n,
            } => Rheology::HerschelBulkley {
                yield_stress_pa: yield_stress_pa * factor,
                consistency_k_pa_sn: consistency_k_pa_sn * factor,
                flow_behaviour_n,
            },
        };
        Fluid {
            rheology,
            density_kg_m3: (1.0 - c) * density_kg_m3 + c * s.particle_density_kg_m3,
            thixotropy: None,
        }
    }

    /// The same fluid with structural kinetics; Kitano's factor of the
    /// suspension (already in the base yield stress) scales `Δτy` alike.
    /// `None` if the base is not Herschel–Bulkley.
    pub fn with_thixotropy(
        self,
        thixotropy: Thixotropy,
        suspension: Option<Suspension>,
    ) -> Option<Fluid> {
        if !matches!(self.rheology, Rheology::HerschelBulkley { .. }) {
            return None;
        }
        let factor = suspension.map_or(1.0, |s| {
            let c = s.solids_fraction.clamp(0.0, 0.99 * s.max_packing);
            (1.0 - c / s.max_packing).powi(-2)
        });
        Some(Fluid {
            thixotropy: Some(Thixotropy {
                delta_yield_stress_pa: thixotropy.delta_yield_stress_pa * factor,
                ..thixotropy
            }),
            ..self
        })
    }

    /// The fluid at structure `lambda`: a thixotropic fluid's yield stress
    /// `τy0 + λ Δτy` as a plain Herschel–Bulkley fluid (what the tube flow
    /// sees at that instant); any other fluid unchanged.
    pub fn at_structure(&self, lambda: f64) -> Fluid {
        match (self.thixotropy, self.rheology) {
            (
                Some(th),
                Rheology::HerschelBulkley {
                    yield_stress_pa,
                    consistency_k_pa_sn,
                    flow_behaviour_n,
                },
            ) => Fluid {
                rheology: Rheology::HerschelBulkley {
                    yield_stress_pa: yield_stress_pa
                        + lambda.clamp(0.0, 1.0) * th.delta_yield_stress_pa,
                    consistency_k_pa_sn,
                    flow_behaviour_n,
                },
                thixotropy: None,
                ..*self
            },
            _ => *self,
        }
    }

    /// The gel truth: the static yield stress after `rest_s` of rest from a
    /// fully broken-down structure, i.e. from `λ0 =
    /// λ_eq(GEL_PRESHEAR_RATE_1_S)`, the equilibrium under API RP 13B-1's
    /// 600 rpm pre-shear: `τy0 + Δτy (1 − (1 − λ0) e^(−rest_s/buildup_time_s))`.
    /// A Herschel–Bulkley fluid without thixotropy gives its yield stress
    /// for any rest; a fluid without a yield stress (Newtonian, power law)
    /// has no gel: `None`. This is the breakthrough stress `Δp d / (4 l)` of
    /// the tube when the ramp is fast against the build-up.
    pub fn gel_strength_pa(&self, rest_s: f64) -> Option<f64> {
        let Rheology::HerschelBulkley {
            yield_stress_pa, ..
        } = self.rheology
        else {
            return None;
        };
        let Some(th) = self.thixotropy else {
            return Some(yield_stress_pa);
        };
        let lambda = th.evolve(th.broken_down_structure(), 0.0, rest_s);
        Some(yield_stress_pa + lambda * th.delta_yield_stress_pa)
    }

    /// Shear stress at a shear rate.
    pub fn shear_stress_pa(&self, shear_rate_1_s: f64) -> f64 {
        let g = shear_rate_1_s.max(0.0);
        match self.rheology {
            Rheology::Newtonian { viscosity_pa_s } => viscosity_pa_s * g,
            Rheology::PowerLaw {
                consistency_k_pa_sn: k,
                flow_behaviour_n: n,
            } => k * g.powf(n),
            Rheology::HerschelBulkley {
                yield_stress_pa,
                consistency_k_pa_sn: k,
                flow_behaviour_n: n,
            } => yield_stress_pa + k * g.powf(n),
        }
    }

    /// Apparent viscosity `τ/γ̇` at a shear rate.
    pub fn apparent_viscosity_pa_s(&self, shear_rate_1_s: f64) -> f64 {
        self.shear_stress_pa(shear_rate_1_s) / shear_rate_1_s
    }

    /// Laminar tube flux for a wall shear stress (closed forms of DEVICES.md §1).
    pub fn laminar_flow_m3_s(&self, wall_stress_pa: f64, radius_m: f64) -> f64 {
        let tw = wall_stress_pa.max(0.0);
        let r3 = radius_m.powi(3);
        match self.rheology {
            Rheology::Newtonian { viscosity_pa_s } => {
                std::f64::consts::PI * r3 * tw / (4.0 * viscosity_pa_s)
            }
            Rheology::PowerLaw {
                consistency_k_pa_sn: k,
                flow_behaviour_n: n,
            } => std::f64::consts::PI * n / (3.0 * n + 1.0) * (tw / k).powf(1.0 / n) * r3,
            Rheology::HerschelBulkley {
                yield_stress_pa: ty,
                consistency_k_pa_sn: k,
                flow_behaviour_n: n,
            } => {
                if tw <= ty {
                    return 0.0;
                }
                // Not the closed form the station's fit is built on: the
                // Rabinowitsch–Mooney integral of the constitutive law
                // itself, Q = π R³/τ_w³ ∫ τ² γ̇(τ) dτ over the sheared
                // annulus τy..τ_w, by Gauss–Legendre quadrature, so an
                // algebra slip in either is caught by the other.
                std::f64::consts::PI * r3 / tw.powi(3) * sheared_integral(ty, tw, k, n)
            }
        }
    }
}

// Nodes and weights of 16-point Gauss–Legendre on [−1, 1] (half of them).
const GL16_X: [f64; 8] = [
    0.095_012_509_837_637_44,
    0.281_603_550_779_258_9,
    0.458_016_777_657_227_4,
    0.617_876_244_402_643_8,
    0.755_404_408_355_003,
    0.865_631_202_387_831_7,
    0.944_575_023_073_232_6,
    0.989_400_934_991_649_9,
];
const GL16_W: [f64; 8] = [
    0.189_450_610_455_068_5,
    0.182_603_415_044_923_6,
    0.169_156_519_395_002_5,
    0.149_595_988_816_576_7,
    0.124_628_971_255_533_9,
    0.095_158_511_682_492_78,
    0.062_253_523_938_647_89,
    0.027_152_459_411_754_09,
];

/// `∫_{ty}^{tw} τ² γ̇(τ) dτ` of the Herschel–Bulkley rate
/// `γ̇ = ((τ − ty)/k)^(1/n)`, which vanishes at the yield stress like a power
/// of `τ − ty`: substituting `τ = ty + (tw − ty) u²` smooths the root there,
/// then 16-point Gauss–Legendre on each of two panels (relative error under
/// 1e-9 for `n` from 0.2 to 1.6, see the tests). The rate at a node is
/// `((tw − ty)/k)^(1/n) · u^(2/n)`: the node's power depends on `n` alone and
/// is kept ([`node_powers`]), so one call costs one `powf`, not 32 (the tube's
/// flow solve calls this at every iteration of every physics step).
fn sheared_integral(ty: f64, tw: f64, k: f64, n: f64) -> f64 {
    const PANELS: usize = 2;
    let span = tw - ty;
    let scale = (span / k).powf(1.0 / n);
    node_powers(&FLUX_NODE_POWERS, PANELS, 2.0 / n, |u_pow| {
        let [integral] = gauss_legendre_01_each(
            |i, u| {
                let tau = ty + span * u * u;
                [tau * tau * scale * u_pow[i] * 2.0 * span * u]
            },
            PANELS,
        );
        integral
    })
}

/// The largest number of nodes [`node_powers`] keeps (four panels of 16).
const MAX_NODES: usize = 64;

/// `s^p` at every node of [`gauss_legendre_01_each`]'s rule on some panels,
/// in its order, for one exponent `p`: the key is the exponent's bits and
/// the number of panels.
type NodePowers = std::cell::RefCell<Option<((u64, usize), [f64; MAX_NODES])>>;

thread_local! {
    /// [`sheared_integral`]'s `u^(2/n)`.
    static FLUX_NODE_POWERS: NodePowers = const { std::cell::RefCell::new(None) };
    /// [`profile_moments`]'s `s^(1/n + 1)`.
    static PROFILE_NODE_POWERS: NodePowers = const { std::cell::RefCell::new(None) };
}

/// Runs `f` with `s_i^exponent` at the nodes of the rule on `panels`
/// panels, computed (by `powf`, so bit for bit what the integrand would
/// compute) only when the exponent or the panels differ from the last ones
/// this cache saw: a scene's temperature moves `n` between steps, never
/// within a solve. `f` must not use the same cache (it is borrowed).
fn node_powers<R>(
    cache: &'static std::thread::LocalKey<NodePowers>,
    panels: usize,
    exponent: f64,
    f: impl FnOnce(&[f64]) -> R,
) -> R {
    let count = 16 * panels;
    debug_assert!(count <= MAX_NODES);
    let key = (exponent.to_bits(), panels);
    cache.with(|cell| {
        let mut slot = cell.borrow_mut();
        let powers = match &mut *slot {
            Some((k, powers)) if *k == key => powers,
            other => {
                let mut powers = [0.0; MAX_NODES];
                gauss_legendre_01_each(
                    |i, s| {
                        powers[i] = s.powf(exponent);
                        [0.0]
                    },
                    panels,
                );
                &mut other.insert((key, powers)).1
            }
        };
        f(&powers[..count])
    })
}

/// Kinetic-energy coefficient `α = 3(3n+1)²/((2n+1)(5n+3))` of the developed
/// laminar power-law profile (2 at `n = 1`, towards 1 as `n → 0`): Skelland
/// (1967), *Non-Newtonian Flow and Heat Transfer*, ch. 5; Chhabra &
/// Richardson (2008), *Non-Newtonian Flow and Applied Rheology*, 2nd ed., §3.
/// The sim computes α by quadrature of the profile ([`Fluid::profile_alpha`]);
/// this closed form is what the quadrature is tested against.
pub fn power_law_alpha(n: f64) -> f64 {
    3.0 * (3.0 * n + 1.0).powi(2) / ((2.0 * n + 1.0) * (5.0 * n + 3.0))
}

/// `∫₀¹ f_i` of each of the `N` integrands `f` gives at once, by 16-point
/// Gauss–Legendre on `panels` equal panels: integrands that share work take
/// it once per node. `f` is given the node's index in the order the rule
/// visits them (`0..16 * panels`, the same on every call) and the node.
fn gauss_legendre_01_each<const N: usize>(
    mut f: impl FnMut(usize, f64) -> [f64; N],
    panels: usize,
) -> [f64; N] {
    let h = 1.0 / panels as f64;
    let mut sum = [0.0; N];
    for p in 0..panels {
        let mid = (p as f64 + 0.5) * h;
        for (j, (x, w)) in GL16_X.iter().zip(GL16_W).enumerate() {
            let node = 16 * p + 2 * j;
            let a = f(node, mid - 0.5 * h * x);
            let b = f(node + 1, mid + 0.5 * h * x);
            for i in 0..N {
                sum[i] += w * (a[i] + b[i]);
            }
        }
    }
    sum.map(|s| s * 0.5 * h)
}

impl Fluid {
    /// Kinetic-energy coefficient `α = ∫v³ dA / (A v̄³)` of the developed
    /// laminar velocity profile at wall stress `wall_stress_pa`, by
    /// quadrature of the profile itself (not a closed form): Newtonian 2,
    /// power law [`power_law_alpha`], Herschel–Bulkley falling towards 1 (a
    /// flat plug) as `τy/τ_w → 1`.
    ///
    /// The profile (Skelland 1967, ch. 5; Chhabra & Richardson 2008, §3.2) in
    /// the stress coordinate `ξ = r/R = τ/τ_w`, plug edge `ξ_p = τy/τ_w`:
    /// `v ∝ (1 − ξ_p)^(m+1) − (ξ − ξ_p)^(m+1)` in the sheared annulus and
    /// its plug value inside, `m = 1/n`. With `ξ = ξ_p + (1 − ξ_p) s` the
    /// common factor drops out of α: `w(s) = 1 − s^(m+1)`, plug `w = 1`, and
    /// `I_k = ξ_p² + 2(1 − ξ_p) ∫₀¹ w(s)^k (ξ_p + (1 − ξ_p) s) ds`,
    /// `α = I_3 / I_1³`.
    pub fn profile_alpha(&self, wall_stress_pa: f64) -> f64 {
        let (ty, n) = match self.rheology {
            Rheology::Newtonian { .. } => (0.0, 1.0),
            Rheology::PowerLaw {
                flow_behaviour_n, ..
            } => (0.0, flow_behaviour_n),
            Rheology::HerschelBulkley {
                yield_stress_pa,
                flow_behaviour_n,
                ..
            } => (yield_stress_pa, flow_behaviour_n),
        };
        if ty <= 0.0 {
            return yield_free_profile_alpha(n);
        }
        let tw = wall_stress_pa.max(0.0);
        if tw <= ty {
            return 1.0;
        }
        let (i1, i3) = profile_moments(ty, n, tw);
        i3 / (i1 * i1 * i1)
    }
}

/// [`Fluid::profile_alpha`] without a yield stress: the profile's shape, and
/// so α, depends on `n` alone, not on the wall stress. The tube's flow solve
/// asks for α at every iteration of every physics step, and the quadrature
/// was most of the harness's time (12 power-law mud cycles took 2.5 s of CPU,
/// 0.36 s with this); the value for the last `n`
/// is kept per thread, bit for bit the quadrature's (a scene's temperature
/// moves `n`, so the key is `n` itself).
fn yield_free_profile_alpha(n: f64) -> f64 {
    use std::cell::Cell;
    thread_local! {
        static LAST: Cell<Option<(u64, f64)>> = const { Cell::new(None) };
    }
    LAST.with(|last| match last.get() {
        Some((bits, alpha)) if bits == n.to_bits() => alpha,
        _ => {
            // With ξ_p = 0 the moments do not depend on τ_w.
            let (i1, i3) = profile_moments(0.0, n, 1.0);
            let alpha = i3 / (i1 * i1 * i1);
            last.set(Some((n.to_bits(), alpha)));
            alpha
        }
    })
}

/// The moments `I_1`, `I_3` of [`Fluid::profile_alpha`]'s normalised
/// profile (`I_1` is `v̄` over the plug velocity), `τ_w > τy`.
fn profile_moments(ty: f64, n: f64, tw: f64) -> (f64, f64) {
    let xp = if ty > 0.0 { ty / tw } else { 0.0 };
    const PANELS: usize = 4;
    // Both moments in one pass over the nodes, with `s^p` kept per `n` (it
    // was the harness's hottest line on a yield-stress mud).
    let [g1, g3] = node_powers(&PROFILE_NODE_POWERS, PANELS, 1.0 / n + 1.0, |s_pow| {
        gauss_legendre_01_each(
            |i, s| {
                let shape = 1.0 - s_pow[i];
                let r = xp + (1.0 - xp) * s;
                [shape * r, shape.powi(3) * r]
            },
            PANELS,
        )
    });
    let moment = |integral: f64| xp * xp + 2.0 * (1.0 - xp) * integral;
    (moment(g1), moment(g3))
}

/// The measuring tube between gauges 8 and 11.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tube {
    /// Inner diameter `d`.
    pub diameter_m: f64,
    /// Length `l` between the pressure taps.
    pub length_m: f64,
    /// Loss of the inlet's shape `K_inlet ρ v̄²/2`, beyond the flat-inlet
    /// developing flow (`[rig] inlet_loss_k`; 0 for a well-rounded entry).
    pub inlet_loss_k: f64,
}

/// Chen (1973), Ind. Eng. Chem. Fundam. 12, 57: the laminar entrance
/// pressure-drop coefficient of a Newtonian tube from a flat inlet profile,
/// `K(Re) = 1.20 + 38/Re`. [`CHEN_K_INF`] is its `Re → ∞` value (Shah 1978
/// gives 1.25), [`CHEN_LOW_RE`] the coefficient of `1/Re`.
pub const CHEN_K_INF: f64 = 1.20;
/// See [`CHEN_K_INF`].
pub const CHEN_LOW_RE: f64 = 38.0;
/// Reynolds number above which the sim's tube friction is Blasius's.
pub const TURBULENT_RE: f64 = 2100.0;

/// The tube's end losses at one flow, by part: what the sim adds to the
/// developed friction `4 l τ_w / d` (module docs, "End losses").
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EndLoss {
    /// α of the developed laminar profile at this flow.
    pub alpha: f64,
    /// Generalised Reynolds number `8 ρ v̄² / τ_w` (Metzner–Reed for a power
    /// law, the Newtonian `Re` for `n = 1`).
    pub reynolds: f64,
    /// Kinetic energy: `α ρ v̄²/2`, from fluid at rest at gauge 8 to the
    /// developed jet that leaves the tube at gauge 11 (lost in the tank).
    pub kinetic_pa: f64,
    /// Excess wall friction of the developing region over the developed
    /// friction: `(α − 1)(K∞ − 1 + 38/Re) ρ v̄²/2`.
    pub developing_friction_pa: f64,
    /// The inlet's shape: `K_inlet ρ v̄²/2`.
    pub inlet_pa: f64,
}

impl EndLoss {
    /// All three parts.
    pub fn total_pa(&self) -> f64 {
        self.kinetic_pa + self.developing_friction_pa + self.inlet_pa
    }
}

/// A solved tube flow.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TubeFlow {
    /// Volumetric flow (negative: backwards).
    pub flow_m3_s: f64,
    /// True wall shear rate of the developed flow (magnitude; the laminar
    /// profile's, also above Re 2100, where it is only indicative).
    pub wall_shear_rate_1_s: f64,
}

impl Tube {
    fn area_m2(&self) -> f64 {
        std::f64::consts::PI * self.diameter_m * self.diameter_m / 4.0
    }

    /// The end losses at `flow_m3_s ≥ 0` whose developed laminar wall stress
    /// is `wall_stress_pa`.
    pub fn end_loss(&self, fluid: &Fluid, flow_m3_s: f64, wall_stress_pa: f64) -> EndLoss {
        let v = flow_m3_s.max(0.0) / self.area_m2();
        let dynamic = fluid.density_kg_m3 * v * v / 2.0;
        let alpha = fluid.profile_alpha(wall_stress_pa);
        let reynolds = if wall_stress_pa > 0.0 {
            16.0 * dynamic / wall_stress_pa
        } else {
            0.0
        };
        // (α − 1)·38/Re · ρv̄²/2 = (α − 1)·(38/16)·τ_w: finite as Q → 0.
        let developing_friction_pa = (alpha - 1.0)
            * ((CHEN_K_INF - 1.0) * dynamic + CHEN_LOW_RE / 16.0 * wall_stress_pa.max(0.0));
        EndLoss {
            alpha,
            reynolds,
            kinetic_pa: alpha * dynamic,
            developing_friction_pa,
            inlet_pa: self.inlet_loss_k * dynamic,
        }
    }

    /// Metzner–Reed Reynolds number of a flow (Newtonian Re for `n = 1`).
    /// `None` for Herschel–Bulkley fluids.
    pub fn reynolds_mr(&self, fluid: &Fluid, flow_m3_s: f64) -> Option<f64> {
        let (k, n) = match fluid.rheology {
            Rheology::Newtonian { viscosity_pa_s } => (viscosity_pa_s, 1.0),
            Rheology::PowerLaw {
                consistency_k_pa_sn,
                flow_behaviour_n,
            } => (consistency_k_pa_sn, flow_behaviour_n),
            Rheology::HerschelBulkley { .. } => return None,
        };
        let v = flow_m3_s.abs() / self.area_m2();
        let kp = k * ((3.0 * n + 1.0) / (4.0 * n)).powf(n);
        Some(
            fluid.density_kg_m3 * v.powf(2.0 - n) * self.diameter_m.powf(n)
                / (kp * 8f64.powf(n - 1.0)),
        )
    }

    /// Laminar wall stress of a Newtonian or power-law flow:
    /// `K ((3n+1)/(4n) · 8v̄/d)ⁿ`, and the wall shear rate in it.
    fn power_law_wall(&self, fluid: &Fluid, flow_m3_s: f64) -> (f64, f64) {
        let (k, n) = match fluid.rheology {
            Rheology::Newtonian { viscosity_pa_s } => (viscosity_pa_s, 1.0),
            Rheology::PowerLaw {
                consistency_k_pa_sn,
                flow_behaviour_n,
            } => (consistency_k_pa_sn, flow_behaviour_n),
            Rheology::HerschelBulkley { .. } => return (0.0, 0.0),
        };
        let v = flow_m3_s.abs() / self.area_m2();
        let rate = (3.0 * n + 1.0) / (4.0 * n) * 8.0 * v / self.diameter_m;
        (k * rate.powf(n), rate)
    }

    /// Pressure drop `p8 − p11` that drives `flow_m3_s ≥ 0` (Newtonian and
    /// power law): developed friction (laminar, or Blasius above Re 2100)
    /// plus the end losses.
    fn dp_for_flow(&self, fluid: &Fluid, flow_m3_s: f64) -> f64 {
        let v = flow_m3_s / self.area_m2();
        let re = self.reynolds_mr(fluid, flow_m3_s).unwrap_or(0.0);
        if flow_m3_s <= 0.0 || re <= 0.0 {
            return 0.0;
        }
        let laminar = 64.0 / re;
        let f = if re > TURBULENT_RE {
            laminar.max(0.316 * re.powf(-0.25))
        } else {
            laminar
        };
        let (tw, _) = self.power_law_wall(fluid, flow_m3_s);
        f * self.length_m / self.diameter_m * fluid.density_kg_m3 * v * v / 2.0
            + self.end_loss(fluid, flow_m3_s, tw).total_pa()
    }

    /// Herschel–Bulkley: `Δp(τ_w) = 4 l τ_w / d + end losses`, rising in `τ_w`.
    fn hb_dp_for_wall_stress(&self, fluid: &Fluid, wall_stress_pa: f64) -> f64 {
        let q = fluid.laminar_flow_m3_s(wall_stress_pa, self.diameter_m / 2.0);
        4.0 * self.length_m * wall_stress_pa / self.diameter_m
            + self.end_loss(fluid, q, wall_stress_pa).total_pa()
    }

    /// Pressure drop `p8 − p11` that drives `flow_m3_s` (any rheology; the
    /// inverse of [`Tube::flow_m3_s`]). For a Herschel–Bulkley fluid, the
    /// smallest drop that moves the flow: `4 l τy / d` at zero flow.
    pub fn pressure_drop_pa(&self, fluid: &Fluid, flow_m3_s: f64) -> f64 {
        let q = flow_m3_s.abs();
        let dp = match fluid.rheology {
            Rheology::HerschelBulkley {
                yield_stress_pa, ..
            } => {
                let radius = self.diameter_m / 2.0;
                let mut hi = 2.0 * yield_stress_pa.max(1e-6);
                while fluid.laminar_flow_m3_s(hi, radius) < q && hi < 1e12 {
                    hi *= 2.0;
                }
                let tw = solve_increasing(
                    |tw| fluid.laminar_flow_m3_s(tw, radius) - q,
                    yield_stress_pa,
                    hi,
                    None,
                );
                self.hb_dp_for_wall_stress(fluid, tw)
            }
            _ => self.dp_for_flow(fluid, q),
        };
        flow_m3_s.signum() * dp
    }

    /// Flow for a pressure drop; negative drops drive flow backwards.
    pub fn flow_m3_s(&self, fluid: &Fluid, dp_pa: f64, hint_m3_s: f64) -> f64 {
        self.flow(fluid, dp_pa, hint_m3_s).flow_m3_s
    }

    /// Flow and wall shear rate for a pressure drop; negative drops drive
    /// flow backwards. Solved by regula falsi on a drop that rises
    /// monotonically with the flow (Herschel–Bulkley: with the wall stress).
    pub fn flow(&self, fluid: &Fluid, dp_pa: f64, hint_m3_s: f64) -> TubeFlow {
        if dp_pa == 0.0 || !dp_pa.is_finite() {
            return TubeFlow {
                flow_m3_s: 0.0,
                wall_shear_rate_1_s: 0.0,
            };
        }
        let sign = dp_pa.signum();
        let dp = dp_pa.abs();
        let radius = self.diameter_m / 2.0;
        let tw_max = dp * self.diameter_m / (4.0 * self.length_m);
        let (q, rate) = match fluid.rheology {
            Rheology::HerschelBulkley {
                yield_stress_pa: ty,
                consistency_k_pa_sn: k,
                flow_behaviour_n: n,
            } => {
                // Unknown: the wall stress. The end losses rise with it, so
                // at the root they are at most those at `tw_max`: the root
                // lies in a bracket as narrow as they are small.
                let dp_of = |tw: f64| self.hb_dp_for_wall_stress(fluid, tw) - dp;
                let end_max = dp_of(tw_max);
                let tw_lo =
                    (tw_max - end_max * self.diameter_m / (4.0 * self.length_m)).clamp(0.0, tw_max);
                let tw = solve_increasing(dp_of, tw_lo, tw_max, None);
                let rate = if tw > ty {
                    ((tw - ty) / k).powf(1.0 / n)
                } else {
                    0.0
                };
                (fluid.laminar_flow_m3_s(tw, radius), rate)
            }
            _ => {
                // Upper bracket: laminar friction alone, or the kinetic
                // energy alone (α ≥ 1, the other parts are ≥ 0).
                let q_lam = fluid.laminar_flow_m3_s(tw_max, radius);
                let k_min = fluid.profile_alpha(1.0) + self.inlet_loss_k;
                let q_ke = if k_min > 0.0 {
                    (2.0 * dp / (k_min * fluid.density_kg_m3)).sqrt() * self.area_m2()
                } else {
                    f64::INFINITY
                };
                let hi = q_lam.min(q_ke).max(1e-30);
                let hint =
                    (hint_m3_s.abs() > 0.0 && hint_m3_s.abs() < hi).then_some(hint_m3_s.abs());
                let q = solve_increasing(|q| self.dp_for_flow(fluid, q) - dp, 0.0, hi, hint);
                (q, self.power_law_wall(fluid, q).1)
            }
        };
        TubeFlow {
            flow_m3_s: sign * q,
            wall_shear_rate_1_s: rate,
        }
    }
}

/// Root of an increasing function on `[lo, hi]` (Illinois regula falsi with a
/// bisection guard), to a relative tolerance of about 1e-12. `hint` narrows the
/// first bracket when the root is near the previous one (the flow changes little
/// between physics steps).
fn solve_increasing(f: impl Fn(f64) -> f64, mut lo: f64, mut hi: f64, hint: Option<f64>) -> f64 {
    if let Some(h) = hint {
        let (a, b) = (h * 0.999, (h * 1.001).min(hi));
        if f(a) <= 0.0 && f(b) >= 0.0 {
            lo = a;
            hi = b;
        }
    }
    let mut flo = f(lo);
    let mut fhi = f(hi);
    if flo >= 0.0 {
        return lo;
    }
    if fhi <= 0.0 {
        return hi;
    }
    let mut side = 0i8;
    for i in 0..200 {
        let x = if i % 4 == 3 {
            0.5 * (lo + hi)
        } else {
            (lo * fhi - hi * flo) / (fhi - flo)
        };
        let fx = f(x);
        if (hi - lo) <= 1e-12 * hi.abs() || fx == 0.0 {
            return x;
        }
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
    }
    0.5 * (lo + hi)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    const TUBE: Tube = Tube {
        diameter_m: 0.004,
        length_m: 2.0,
        inlet_loss_k: 0.0,
    };

    /// The end losses of a Newtonian fluid, written out by hand from the
    /// module docs: `(2 + 0.20 + 38/Re + K_inlet) ρ v̄²/2`.
    fn newtonian_end_pa(tube: &Tube, mu: f64, rho: f64, q: f64) -> f64 {
        let v = q / (PI * tube.diameter_m.powi(2) / 4.0);
        let re = rho * v * tube.diameter_m / mu;
        (2.0 + 0.20 + 38.0 / re + tube.inlet_loss_k) * rho * v * v / 2.0
    }

    #[test]
    fn newtonian_is_poiseuille() {
        let f = Fluid::new(
            Rheology::Newtonian {
                viscosity_pa_s: 0.02,
            },
            870.0,
            None,
        );
        let dp = 20e3;
        let q = TUBE.flow_m3_s(&f, dp, 0.0);
        let visc = 128.0 * 0.02 * 2.0 * q / (PI * 0.004f64.powi(4));
        let end = newtonian_end_pa(&TUBE, 0.02, 870.0, q);
        assert!(
            (visc + end - dp).abs() < 1e-9 * dp,
            "{visc} + {end} vs {dp}"
        );
        let poiseuille = PI * 0.004f64.powi(4) * dp / (128.0 * 0.02 * 2.0);
        assert!(q < poiseuille && q > 0.99 * poiseuille);
        assert!((TUBE.flow_m3_s(&f, -dp, 0.0) + q).abs() < 1e-15);
        // A square-edged inlet costs more flow.
        let sharp = Tube {
            inlet_loss_k: 0.5,
            ..TUBE
        };
        let q2 = sharp.flow_m3_s(&f, dp, q);
        let visc2 = 128.0 * 0.02 * 2.0 * q2 / (PI * 0.004f64.powi(4));
        assert!(q2 < q);
        assert!((visc2 + newtonian_end_pa(&sharp, 0.02, 870.0, q2) - dp).abs() < 1e-9 * dp);
    }

    #[test]
    fn power_law_flow_is_the_closed_form_plus_its_own_end_losses() {
        let (k, n, rho) = (0.5, 0.5, 1200.0);
        let f = Fluid::new(
            Rheology::PowerLaw {
                consistency_k_pa_sn: k,
                flow_behaviour_n: n,
            },
            rho,
            None,
        );
        let dp = 30e3;
        let r: f64 = 0.002;
        let closed_q = |tw: f64| PI * n / (3.0 * n + 1.0) * (tw / k).powf(1.0 / n) * r.powi(3);
        let q = TUBE.flow_m3_s(&f, dp, 0.0);
        assert!(q < closed_q(dp * r / (2.0 * 2.0)));
        // Δp = 4 l τ_w/d + [α + (α − 1)(0.20 + 38/Re)] ρ v̄²/2, Re = 8ρv̄²/τ_w,
        // with τ_w from the closed form's inverse.
        let tw = k * (q * (3.0 * n + 1.0) / (PI * n * r.powi(3))).powf(n);
        let v = q / (PI * r * r);
        let alpha = power_law_alpha(n);
        let re = 8.0 * rho * v * v / tw;
        let end = (alpha + (alpha - 1.0) * (0.20 + 38.0 / re)) * rho * v * v / 2.0;
        let dev = 4.0 * 2.0 * tw / 0.004;
        assert!((dev + end - dp).abs() < 1e-8 * dp, "{dev} + {end} vs {dp}");
        let mr = TUBE.reynolds_mr(&f, q).unwrap();
        assert!((mr / re - 1.0).abs() < 1e-9, "Metzner–Reed {mr} vs {re}");
    }

    #[test]
    fn herschel_bulkley_quadrature_matches_the_closed_form() {
        // DEVICES.md §1's closed form, written out here only to check the
        // sim's quadrature of the constitutive law.
        for &(ty, k, n) in &[
            (5.0, 0.3, 0.6),
            (20.0, 1.0, 0.4),
            (8.0, 0.025, 1.0),
            (2.0, 0.05, 1.6),
            (3.0, 0.5, 0.2),
        ] {
            let f = Fluid::new(
                Rheology::HerschelBulkley {
                    yield_stress_pa: ty,
                    consistency_k_pa_sn: k,
                    flow_behaviour_n: n,
                },
                1300.0,
                None,
            );
            for tw in [1.01 * ty, 1.25 * ty, 2.0 * ty, 5.0 * ty] {
                let (r, m, d) = (0.002f64, 1.0 / n, tw - ty);
                let closed = PI * r.powi(3) * d.powf(1.0 + m) / (k.powf(m) * tw.powi(3))
                    * (d * d / (3.0 + m) + 2.0 * ty * d / (2.0 + m) + ty * ty / (1.0 + m));
                let q = f.laminar_flow_m3_s(tw, r);
                assert!(
                    (q / closed - 1.0).abs() < 1e-9,
                    "τy {ty} n {n} τw {tw}: {q} vs {closed}"
                );
            }
        }
    }

    #[test]
    fn herschel_bulkley_reduces_to_power_law_and_yields() {
        let hb = Fluid::new(
            Rheology::HerschelBulkley {
                yield_stress_pa: 1e-9,
                consistency_k_pa_sn: 0.3,
                flow_behaviour_n: 0.6,
            },
            1300.0,
            None,
        );
        let pl = Fluid::new(
            Rheology::PowerLaw {
                consistency_k_pa_sn: 0.3,
                flow_behaviour_n: 0.6,
            },
            1300.0,
            None,
        );
        let (a, b) = (
            hb.laminar_flow_m3_s(20.0, 0.002),
            pl.laminar_flow_m3_s(20.0, 0.002),
        );
        assert!((a / b - 1.0).abs() < 1e-6);
        let hb5 = Fluid::new(
            Rheology::HerschelBulkley {
                yield_stress_pa: 5.0,
                consistency_k_pa_sn: 0.3,
                flow_behaviour_n: 0.6,
            },
            1300.0,
            None,
        );
        assert_eq!(hb5.laminar_flow_m3_s(4.9, 0.002), 0.0);
        assert!(hb5.laminar_flow_m3_s(20.0, 0.002) < b);
        // Below the yield stress there is no flow at all.
        let dp_yield = 5.0 * 4.0 * 2.0 / 0.004;
        assert_eq!(TUBE.flow_m3_s(&hb5, 0.9 * dp_yield, 0.0), 0.0);
    }

    #[test]
    fn kitano_raises_viscosity() {
        let s = Suspension {
            solids_fraction: 0.2,
            particle_density_kg_m3: 2650.0,
            max_packing: 0.78,
        };
        let f = Fluid::new(
            Rheology::Newtonian {
                viscosity_pa_s: 0.01,
            },
            1000.0,
            Some(s),
        );
        let Rheology::Newtonian { viscosity_pa_s } = f.rheology else {
            panic!()
        };
        assert!((viscosity_pa_s - 0.01 / (1.0 - 0.2 / 0.78f64).powi(2)).abs() < 1e-12);
        assert!((f.density_kg_m3 - (0.8 * 1000.0 + 0.2 * 2650.0)).abs() < 1e-9);
    }

    #[test]
    fn turbulence_above_2100() {
        let water = Fluid::new(
            Rheology::Newtonian {
                viscosity_pa_s: 1e-3,
            },
            998.0,
            None,
        );
        let dp = 20e3;
        let q = TUBE.flow_m3_s(&water, dp, 0.0);
        let lam = PI * 0.004f64.powi(4) * dp / (128.0 * 1e-3 * 2.0);
        assert!(TUBE.reynolds_mr(&water, q).unwrap() > 2100.0);
        assert!(
            q < 0.8 * lam,
            "turbulent flow is well below the laminar law"
        );
    }

    #[test]
    fn alpha_by_quadrature_matches_the_closed_forms_and_the_plug_limit() {
        let newt = Fluid::new(
            Rheology::Newtonian {
                viscosity_pa_s: 1e-3,
            },
            998.0,
            None,
        );
        assert!((newt.profile_alpha(3.0) - 2.0).abs() < 1e-12);
        assert!((power_law_alpha(1.0) - 2.0).abs() < 1e-15);
        for n in [0.2, 0.3, 0.5, 0.6, 0.8, 1.0, 1.3, 1.6, 2.0] {
            let pl = Fluid::new(
                Rheology::PowerLaw {
                    consistency_k_pa_sn: 0.4,
                    flow_behaviour_n: n,
                },
                1200.0,
                None,
            );
            let (q, c) = (pl.profile_alpha(10.0), power_law_alpha(n));
            assert!((q / c - 1.0).abs() < 1e-7, "n {n}: quadrature {q} vs {c}");
            // A Herschel–Bulkley fluid with a vanishing yield stress is the power law.
            let hb = Fluid::new(
                Rheology::HerschelBulkley {
                    yield_stress_pa: 1e-9,
                    consistency_k_pa_sn: 0.4,
                    flow_behaviour_n: n,
                },
                1200.0,
                None,
            );
            assert!((hb.profile_alpha(10.0) / c - 1.0).abs() < 1e-6, "n {n}");
        }
        // The plug: α falls monotonically to 1 as τy/τ_w → 1.
        for n in [0.4, 1.0, 1.5] {
            let hb = Fluid::new(
                Rheology::HerschelBulkley {
                    yield_stress_pa: 10.0,
                    consistency_k_pa_sn: 0.3,
                    flow_behaviour_n: n,
                },
                1300.0,
                None,
            );
            let mut last = power_law_alpha(n) + 1e-9;
            let mut row = Vec::new();
            for ratio in [0.01, 0.1, 0.3, 0.5, 0.7, 0.9, 0.99, 0.999_9] {
                let a = hb.profile_alpha(10.0 / ratio);
                row.push(format!("{ratio}: {a:.4}"));
                assert!(a < last && a > 1.0, "n {n} τy/τw {ratio}: {a} after {last}");
                last = a;
            }
            assert!(last - 1.0 < 1e-3, "n {n}: α {last} at τy/τw 0.9999");
            assert_eq!(hb.profile_alpha(9.0), 1.0);
            eprintln!("n {n}: α(τy/τw) {}", row.join(", "));
        }
    }

    #[test]
    fn the_profile_behind_alpha_carries_the_tube_flux() {
        // v̄ from the profile that α integrates against the flux quadrature
        // (itself checked against the closed form above).
        let (ty, k, n, r) = (5.0, 0.3, 0.6, 0.002f64);
        let f = Fluid::new(
            Rheology::HerschelBulkley {
                yield_stress_pa: ty,
                consistency_k_pa_sn: k,
                flow_behaviour_n: n,
            },
            1300.0,
            None,
        );
        for tw in [5.5, 8.0, 20.0] {
            let (i1, _) = profile_moments(ty, n, tw);
            let m = 1.0 / n;
            let v_plug = r / tw * n / (n + 1.0) * k.powf(-m) * (tw - ty).powf(m + 1.0);
            let q = PI * r * r * v_plug * i1;
            let want = f.laminar_flow_m3_s(tw, r);
            assert!((q / want - 1.0).abs() < 1e-8, "τw {tw}: {q} vs {want}");
        }
    }

    #[test]
    fn water_end_losses_at_the_scene_steps() {
        let scene = crate::scene::Scene::load("water").unwrap();
        let tube = scene.rig.tube();
        let water = scene.fluid;
        let mut shares = Vec::new();
        for &dp in scene
            .station
            .fill_steps_pa
            .iter()
            .chain(scene.station.fill_finish_pa.iter())
        {
            let q = tube.flow_m3_s(&water, dp, 0.0);
            let re = tube.reynolds_mr(&water, q).unwrap();
            let (tw, _) = tube.power_law_wall(&water, q);
            let end = tube.end_loss(&water, q, tw);
            let share = end.total_pa() / dp;
            eprintln!(
                "water Δp {dp} Pa: Q {:.3e} m³/s, Re {re:.0}, end loss {:.1} Pa = {:.2} % \
                 (kinetic {:.1}, entrance friction {:.1}, inlet {:.1}; total k {:.3})",
                q,
                end.total_pa(),
                100.0 * share,
                end.kinetic_pa,
                end.developing_friction_pa,
                end.inlet_pa,
                end.total_pa() / (end.kinetic_pa / end.alpha),
            );
            shares.push((dp, re, share));
        }
        // The laminar steps: a share that grows with the flow, of a few per
        // cent, and a total coefficient inside Hagenbach's 2.2–2.4 plus 38/Re.
        let laminar: Vec<_> = shares.iter().filter(|s| s.1 < TURBULENT_RE).collect();
        assert!(laminar.len() >= 3, "{shares:?}");
        for w in laminar.windows(2) {
            assert!(w[1].2 > w[0].2, "{shares:?}");
        }
        assert!(
            laminar[0].2 > 0.01 && laminar.last().unwrap().2 < 0.15,
            "{shares:?}"
        );
    }

    #[test]
    fn flow_solve_is_monotone_and_inverts_the_pressure_drop() {
        let fluids = [
            Fluid::new(
                Rheology::Newtonian {
                    viscosity_pa_s: 1.002e-3,
                },
                998.2,
                None,
            ),
            Fluid::new(
                Rheology::Newtonian {
                    viscosity_pa_s: 0.02,
                },
                870.0,
                None,
            ),
            Fluid::new(
                Rheology::PowerLaw {
                    consistency_k_pa_sn: 0.5,
                    flow_behaviour_n: 0.5,
                },
                1200.0,
                None,
            ),
            Fluid::new(
                Rheology::HerschelBulkley {
                    yield_stress_pa: 5.0,
                    consistency_k_pa_sn: 0.3,
                    flow_behaviour_n: 0.6,
                },
                1300.0,
                None,
            ),
        ];
        let sharp = Tube {
            inlet_loss_k: 0.5,
            ..TUBE
        };
        // The lowest a random draw goes (scene.rs, `inlet_loss_k_std`).
        let low = Tube {
            inlet_loss_k: -0.5,
            ..TUBE
        };
        for tube in [TUBE, sharp, low] {
            for f in &fluids {
                let mut last = 0.0;
                let mut hint = 0.0;
                for i in 1..=400 {
                    let dp = 50.0 * 1.02f64.powi(i);
                    let q = tube.flow_m3_s(f, dp, hint);
                    // Monotone to the solver's tolerance (1e-12 relative).
                    assert!(q >= last * (1.0 - 1e-11), "{f:?} Δp {dp}: {q} after {last}");
                    let cold = tube.flow_m3_s(f, dp, 0.0);
                    assert!((q - cold).abs() <= 1e-9 * q, "hinted {q} vs cold {cold}");
                    if q > 0.0 {
                        let back = tube.pressure_drop_pa(f, q);
                        // The Blasius jump at Re 2100 leaves a gap of Δp
                        // that no flow has: the solve returns the jump's flow.
                        let at_jump = tube
                            .reynolds_mr(f, q)
                            .is_some_and(|re| (re / TURBULENT_RE - 1.0).abs() < 1e-6);
                        assert!(
                            at_jump || (back / dp - 1.0).abs() < 1e-8,
                            "{f:?} Δp {dp}: back {back}"
                        );
                    }
                    last = q;
                    hint = q;
                }
            }
        }
    }

    #[test]
    fn structure_builds_at_rest_and_breaks_under_shear_by_the_law() {
        let th = Thixotropy {
            buildup_time_s: 120.0,
            breakdown_coefficient: 0.5,
            delta_yield_stress_pa: 9.0,
        };
        // The exact step against a fine explicit integration of
        // dλ/dt = a(1 − λ) − bγ̇λ.
        for (lambda0, rate, t) in [(0.0, 0.0, 600.0), (1.0, 20.0, 0.5), (0.3, 0.01, 60.0)] {
            let (a, b) = (1.0 / 120.0, 0.5);
            let mut l: f64 = lambda0;
            let steps = 200_000;
            let dt = t / steps as f64;
            for _ in 0..steps {
                l += dt * (a * (1.0 - l) - b * rate * l);
            }
            let exact = th.evolve(lambda0, rate, t);
            assert!(
                (exact - l).abs() < 1e-4,
                "λ0 {lambda0} γ̇ {rate}: {exact} vs {l}"
            );
        }
        // At rest: 1 − e^(−t/120) from 0.
        assert!((th.evolve(0.0, 0.0, 120.0) - (1.0 - (-1.0f64).exp())).abs() < 1e-12);
        // Under shear: towards λ_eq = a/(a + bγ̇), and many small steps are one big one.
        let eq = th.equilibrium_structure(100.0);
        assert!((eq - 1.0 / (1.0 + 0.5 * 120.0 * 100.0)).abs() < 1e-15);
        assert!((th.evolve(1.0, 100.0, 10.0) - eq).abs() < 1e-9);
        let mut l = 1.0;
        for _ in 0..50 {
            l = th.evolve(l, 100.0, 0.002);
        }
        assert!((l - th.evolve(1.0, 100.0, 0.1)).abs() < 1e-12);
        assert!(th.broken_down_structure() < 1e-4);
    }

    #[test]
    fn gel_truth_is_the_yield_stress_of_the_rested_structure() {
        let base = Fluid::new(
            Rheology::HerschelBulkley {
                yield_stress_pa: 3.5,
                consistency_k_pa_sn: 0.3,
                flow_behaviour_n: 0.6,
            },
            1250.0,
            None,
        );
        let th = Thixotropy {
            buildup_time_s: 120.0,
            breakdown_coefficient: 0.5,
            delta_yield_stress_pa: 9.0,
        };
        assert_eq!(base.gel_strength_pa(600.0), Some(3.5));
        let newt = Fluid::new(
            Rheology::Newtonian {
                viscosity_pa_s: 0.02,
            },
            870.0,
            None,
        );
        assert_eq!(newt.gel_strength_pa(10.0), None);
        assert!(newt.with_thixotropy(th, None).is_none());
        let mud = base.with_thixotropy(th, None).unwrap();
        let l0 = th.broken_down_structure();
        for rest in [0.0, 10.0, 600.0, 1e5] {
            let lambda = 1.0 - (1.0 - l0) * (-rest / 120.0f64).exp();
            let want = 3.5 + 9.0 * lambda;
            let got = mud.gel_strength_pa(rest).unwrap();
            assert!((got - want).abs() < 1e-12, "rest {rest}: {got} vs {want}");
            // The fluid at that structure yields exactly there.
            let at = mud.at_structure(lambda);
            assert_eq!(at.laminar_flow_m3_s(0.999_999 * want, 0.002), 0.0);
            assert!(at.laminar_flow_m3_s(1.000_001 * want, 0.002) > 0.0);
        }
    }
}
