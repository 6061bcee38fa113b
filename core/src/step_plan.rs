//! Where a Marsh cycle's pressure steps go: the configured ones, or steps
//! placed from what the previous cycle learned about the mud.
//!
//! Owns the plan arithmetic only: a pure function from the last cycle's model
//! to the next cycle's control-valve-7 setpoints. The station core keeps the
//! plan between cycles and says in each record where its steps came from; this
//! module does no I/O and knows nothing of phases.
//!
//! A yield-stress mud needs its lowest step above the yield (`τ_w ≳ 1.25 τy`,
//! below that the flow is a trickle and says little), and
//! its steps spread as wide as the laminar limit and the fill allow: the
//! yield stress and `n` are told apart by the curvature of the flow curve.
//! The plan:
//!
//! - **Survey**: the first cycle (and the first after a fault or restart)
//!   runs the configured `fill_steps_pa`.
//! - **Adapted**: after a cycle with a model, the lowest step goes to
//!   `1.25 τy` or where flow meter 9 reads 1 mL/s, whichever is
//!   higher (or stays where it was, for a mud without one), the highest to
//!   the lowest of: the configured line limit (with margin), the pressure
//!   where the model's Reynolds number reaches `reynolds_max`, and the
//!   pressure at which the steps would use up more than 70 % of the last
//!   fill's volume before the last one is measured. Steps are geometric in
//!   between; a mud with a yield stress gets at least five.
//! - **Steps that did not flow** (under 0.005 mL/s through flow meter 9)
//!   without a model: the plan moves up, the lowest flowing step (or 1.25
//!   times the highest stopped one) becomes the bottom, 25 % a step above it.
//! - **Fixed**: `step_plan = "fixed"` in the config pins `fill_steps_pa`.
//!
//! The station also raises the finish setpoint (after the last step) while
//! the mud does not flow at it, so a survey of a stiff mud still fills.

use crate::rheology::TubeGeometry;
use crate::tube_fit::apparent_rate_1_s;
use serde::{Deserialize, Serialize};

/// How a station chooses its steps (config `step_plan`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StepPlanMode {
    /// Survey with `fill_steps_pa`, then place the steps from the mud.
    #[default]
    Adaptive,
    /// Always `fill_steps_pa`.
    Fixed,
}

/// Where a cycle's steps came from (in its record).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(tag = "source", rename_all = "snake_case")]
pub enum StepSource {
    /// The configured steps, pinned (`step_plan = "fixed"`).
    Fixed,
    /// The configured steps, run to learn the mud.
    Survey,
    /// Still surveying: moved up past steps of an earlier cycle at which the
    /// mud did not flow (no model placed them yet).
    Raised {
        /// The cycle whose stopped steps moved them.
        from_cycle: u64,
    },
    /// Placed from the model of an earlier cycle.
    Adapted {
        /// The cycle whose model placed them.
        from_cycle: u64,
    },
}

/// A new plan and how it was made.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// Control-valve-7 setpoints, ascending, at least one.
    pub steps_pa: Vec<f64>,
    /// Placed from a model (`true`) or raised past stopped steps.
    pub from_model: bool,
}

/// What the last cycle learned, for the next plan.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Learned {
    /// Its model's `τy`, `K`, `n` (none: no model).
    pub law: Option<(f64, f64, f64)>,
    /// Highest Δp of a step that did not flow.
    pub no_flow_dp_pa: Option<f64>,
    /// Lowest Δp of a step that flowed.
    pub lowest_flowing_dp_pa: Option<f64>,
    /// Density (for the Reynolds number and the kinetic-energy loss).
    pub density_kg_m3: f64,
    /// The fill's volume, m³ (what the steps may use).
    pub fill_volume_m3: f64,
}

/// Limits the plan keeps to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanLimits {
    /// The tube.
    pub tube: TubeGeometry,
    /// Kinetic-energy coefficient.
    pub entrance_loss_k: f64,
    /// Highest setpoint: the line limit with a margin.
    pub max_pa: f64,
    /// Lowest setpoint.
    pub min_pa: f64,
    /// Reynolds number the fastest step may reach.
    pub reynolds_max: f64,
    /// Time one step takes from its setpoint to the end of its data (s).
    pub step_time_s: f64,
    /// Steps without a yield stress.
    pub steps: usize,
    /// The lowest step flows at least this (flow meter 9's resolution).
    pub flow_min_m3_s: f64,
}

/// Steps a yield-stress mud gets at least (its fit has three parameters).
pub const YIELD_STEPS_MIN: usize = 5;
/// Lowest step's wall stress over the yield stress.
pub const ABOVE_YIELD: f64 = 1.25;
/// Ratio between the steps of a plan moved up past steps that did not flow.
const SURVEY_RATIO: f64 = 1.25;
/// Share of the fill's volume the steps may use before the last one ends.
const VOLUME_SHARE: f64 = 0.7;

/// Δp of the law at wall stress `tw`, kinetic-energy loss included, and the
/// flow there.
fn dp_and_flow(l: &PlanLimits, law: (f64, f64, f64), rho: f64, tw: f64) -> (f64, f64) {
    let d = l.tube.diameter_m;
    let q = apparent_rate_1_s(tw, law.0, law.1, law.2) * std::f64::consts::PI * d.powi(3) / 32.0;
    let dp = 4.0 * l.tube.length_m * tw / d + l.tube.kinetic_energy_pa(l.entrance_loss_k, rho, q);
    (dp, q)
}

/// The next cycle's setpoints from what the last one learned and the steps
/// it ran; `None` keeps the current plan.
pub fn next_plan(current: &[f64], learned: &Learned, limits: &PlanLimits) -> Option<Plan> {
    let l = limits;
    let tube = l.tube;
    let rho = learned.density_kg_m3.max(1.0);
    let Some(law) = learned.law else {
        // No model. Steps that did not flow say the mud needs more: start at
        // the lowest flowing step, or above the stopped ones.
        // Gently: 25 % a step from just above the stopped ones, so a stiff,
        // thinning mud does not fill the tank before its fourth step.
        let stopped = learned.no_flow_dp_pa?;
        let lo = learned
            .lowest_flowing_dp_pa
            .unwrap_or(ABOVE_YIELD * stopped)
            .clamp(l.min_pa, l.max_pa);
        let count = l.steps.max(YIELD_STEPS_MIN);
        let hi = (lo * SURVEY_RATIO.powi(count as i32 - 1)).min(l.max_pa);
        return Some(Plan {
            steps_pa: geometric(lo, hi, count),
            from_model: false,
        });
    };
    // A step that did not flow bounds the yield stress from below.
    let floor = learned
        .no_flow_dp_pa
        .map_or(0.0, |dp| tube.wall_shear_stress_pa(dp));
    let ty = law.0.max(floor);
    let law = (ty, law.1, law.2);
    let has_yield = ty > 0.0;
    let count = if has_yield {
        l.steps.max(YIELD_STEPS_MIN)
    } else {
        l.steps
    };
    // Bottom: above the yield, or where the plan started.
    let dp_lo = if has_yield {
        // Above the yield, and where flow meter 9 reads more than a few counts.
        let (mut a, mut b) = (ty, tube.wall_shear_stress_pa(l.max_pa).max(2.0 * ty));
        for _ in 0..60 {
            let mid = 0.5 * (a + b);
            if dp_and_flow(l, law, rho, mid).1 < l.flow_min_m3_s {
                a = mid;
            } else {
                b = mid;
            }
        }
        dp_and_flow(l, law, rho, (ABOVE_YIELD * ty).max(b))
            .0
            .max(l.min_pa)
    } else {
        current.first().copied().unwrap_or(l.min_pa)
    };
    let within = |dp_top: f64| {
        if dp_top > l.max_pa * (1.0 + 1e-9) {
            return false;
        }
        let (q, tw) = flow_and_stress_at_dp(l, law, rho, dp_top);
        let visc = tw / tube.apparent_shear_rate_1_s(q).max(1e-12);
        if tube.reynolds(rho, q, visc) > l.reynolds_max {
            return false;
        }
        // The plan's volume, every step at its own flow for `step_time_s`.
        let volume: f64 = geometric(dp_lo, dp_top, count)
            .iter()
            .map(|&p| flow_and_stress_at_dp(l, law, rho, p).0 * l.step_time_s)
            .sum();
        volume <= VOLUME_SHARE * learned.fill_volume_m3
    };
    let current_top = current.last().copied().unwrap_or(l.min_pa);
    if !has_yield && within(current_top) {
        // A mud without a yield stress keeps its configured steps while they
        // stay laminar and within the fill.
        return None;
    }
    if !within(dp_lo * 1.5) {
        // Not even a 1.5× range fits: keep the plan.
        return None;
    }
    let (mut ok, mut bad) = (dp_lo * 1.5, l.max_pa);
    if within(bad) {
        ok = bad;
    } else {
        for _ in 0..40 {
            let mid = (ok * bad).sqrt();
            if within(mid) {
                ok = mid;
            } else {
                bad = mid;
            }
        }
    }
    // Round the top down, so it stays within what was found.
    let plan = geometric(dp_lo, (ok / 10.0).floor() * 10.0, count);
    (plan != current).then_some(Plan {
        steps_pa: plan,
        from_model: true,
    })
}

/// Flow and viscous wall stress of the law at a Δp (bisection on the wall
/// stress).
fn flow_and_stress_at_dp(l: &PlanLimits, law: (f64, f64, f64), rho: f64, dp_pa: f64) -> (f64, f64) {
    let (mut lo, mut hi) = (0.0, l.tube.wall_shear_stress_pa(dp_pa));
    for _ in 0..60 {
        let mid = 0.5 * (lo + hi);
        if dp_and_flow(l, law, rho, mid).0 > dp_pa {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    (dp_and_flow(l, law, rho, lo).1, lo)
}

/// `count` setpoints from `lo` to `hi`, geometric, rounded to 10 Pa.
fn geometric(lo: f64, hi: f64, count: usize) -> Vec<f64> {
    let count = count.max(1);
    let hi = hi.max(lo);
    (0..count)
        .map(|i| {
            let f = if count == 1 {
                0.0
            } else {
                i as f64 / (count - 1) as f64
            };
            let p = lo * (hi / lo).powf(f);
            // Ends exact, steps between rounded to 10 Pa.
            if i == 0 || i + 1 == count {
                p
            } else {
                (p / 10.0).round() * 10.0
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn limits() -> PlanLimits {
        PlanLimits {
            tube: TubeGeometry {
                diameter_m: 0.004,
                length_m: 2.0,
            },
            entrance_loss_k: 1.1,
            max_pa: 200e3,
            min_pa: 10e3,
            reynolds_max: 1000.0,
            step_time_s: 6.0,
            steps: 4,
            flow_min_m3_s: 1e-6,
        }
    }

    fn learned(law: (f64, f64, f64)) -> Learned {
        Learned {
            law: Some(law),
            no_flow_dp_pa: None,
            lowest_flowing_dp_pa: Some(10e3),
            density_kg_m3: 1300.0,
            fill_volume_m3: 4.8e-4,
        }
    }

    #[test]
    fn a_yield_stress_mud_gets_five_steps_from_above_its_yield() {
        let l = limits();
        let plan = next_plan(&[10e3, 16e3, 25e3, 40e3], &learned((20.0, 1.0, 0.4)), &l)
            .unwrap()
            .steps_pa;
        assert_eq!(plan.len(), 5);
        // 1.25 τy = 25 Pa wall stress = 50 kPa, but n = 0.4 flows a hundred
        // counts (1e-6 m³/s) only at 1.58 τy: 63 kPa.
        assert!(plan[0] >= 62e3 && plan[0] < 64e3, "{plan:?}");
        let law = (20.0, 1.0, 0.4);
        assert!(flow_and_stress_at_dp(&l, law, 1300.0, plan[0]).0 >= 0.99e-6);
        assert!(plan[1..].iter().all(|p| p % 10.0 == 0.0 || *p == plan[4]));
        assert!(plan.windows(2).all(|w| w[1] > w[0]));
        assert!(*plan.last().unwrap() <= l.max_pa);
        assert!(
            plan.last().unwrap() / plan[0] > 1.8,
            "as wide as the fill allows: {plan:?}"
        );
    }

    #[test]
    fn a_thin_fluid_is_kept_laminar_and_within_the_fill() {
        let l = limits();
        let current = [1e3, 4e3, 10e3, 20e3];
        let plan = next_plan(&current, &learned((0.0, 0.002, 1.0)), &l)
            .unwrap()
            .steps_pa;
        assert_eq!(plan[0], 1e3, "the bottom stays");
        assert!(plan[3] < 20e3, "the top comes down: {plan:?}");
        let top = *plan.last().unwrap();
        let q = flow_and_stress_at_dp(&l, (0.0, 0.002, 1.0), 1300.0, top).0;
        let re = l.tube.reynolds(1300.0, q, 0.002);
        assert!(re <= 1000.0 * 1.01, "Re {re} at {top}");
        let vol: f64 = plan
            .iter()
            .map(|&p| flow_and_stress_at_dp(&l, (0.0, 0.002, 1.0), 1300.0, p).0 * l.step_time_s)
            .sum();
        assert!(vol <= 0.7 * 4.8e-4 * 1.01, "{vol}");
    }

    #[test]
    fn steps_that_did_not_flow_move_the_plan_up() {
        let l = limits();
        let mut s = learned((0.0, 1.0, 1.0));
        s.law = None;
        s.no_flow_dp_pa = Some(40e3);
        s.lowest_flowing_dp_pa = None;
        let raised = next_plan(&[10e3, 20e3, 40e3], &s, &l).unwrap();
        assert!(!raised.from_model);
        let plan = raised.steps_pa;
        assert_eq!(plan[0], 50e3);
        assert!(
            (plan[4] / plan[0] - SURVEY_RATIO.powi(4)).abs() < 1e-3,
            "{plan:?}"
        );
        s.no_flow_dp_pa = None;
        assert_eq!(
            next_plan(&plan, &s, &l),
            None,
            "nothing learned, nothing moved"
        );
        // An oil that fits its steps keeps them.
        let oil = learned((0.0, 0.02, 1.0));
        assert_eq!(next_plan(&[10e3, 16e3, 25e3, 40e3], &oil, &l), None);
    }
}
