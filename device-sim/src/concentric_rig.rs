//! The concentric-cylinder rig (report Fig. 2.2/2.3) around the flow of
//! [`crate::concentric`]: motor drive CM1 turning the inner cylinder,
//! torque transducer CT2 on its shaft, gauges CPG3 (lower tap) and CPG4
//! (upper tap), flow meter CFM5 and control valve CCV6 at the outlet.
//!
//! Owns the rig's state (motor speed, valve opening, the flow it settles
//! to) and its hydraulics; the instruments' noise, lags and faults are the
//! plant's ([`crate::plant`]), as for the other rigs.
//!
//! # Hydraulics
//!
//! The mud enters the gap from the line at its pressure `p_line` (CPG3 reads
//! it: the feed is short), climbs the gap between the taps (length
//! `tap_length_m`), and leaves through CCV6 to the pit at 0 gauge:
//!
//! `p_line = (ρ g + G) L_taps + R (Q/s)²`, with `Q = Q(ω, G)` the coupled
//! helical flow and `s` the valve's opening. CPG4 reads `p_line − (ρ g + G)
//! L_taps`. `G` is found by bisection on `ln G` (the drop rises with `G`).
//! With CCV6 shut there is no flow: `G = 0` and the gauges read the static
//! head. With CM1 stopped and no flow the torque is zero.
//!
//! # Dynamics, and what is left out
//!
//! The motor's speed follows its setpoint with a first-order lag; CCV6
//! strokes at a fixed speed. The flow is solved only for the state the
//! actuators are headed to, by a bisection on `G` that takes one step (one
//! coupled solve, a few ms) per 20-ms physics step, so the plant's bus is
//! never held up by a solve (a whole one at once, ~0.1 s natively, held a
//! slow VM's rig silent past the station's 1 s): torque, flux and gradient
//! relax towards the estimate with `settle_s`, which converges within
//! 48 steps (1 s). The transient between two steady
//! points is therefore not a solved flow, only a smooth one; the station
//! measures at steady points, waits for steadiness, and never reads a
//! transient as a point. The shaft's inertia, bearing friction and end
//! effects are not modelled (the torque acts over `torque_length_m`).
//!
//! # Faults
//!
//! - **Motor stall** (`motor_stall`): the rotor is blocked; CM1 reads 0
//!   whatever its setpoint, and CT2 reads the drive's current-limited
//!   torque `stall_torque_n_m` while it is told to turn.
//! - **Wall slip** (`wall_slip`, value `β` m/(Pa·s)): Mooney slip at both
//!   walls from the fault's start (a mud that coats the walls with a thin
//!   lubricating layer).
//! - **Torque drift**: the plant's generic `sensor_drift` on `CT2`.

use crate::concentric::{helical_flow, Gap};
use crate::fluid::{Fluid, G_M_S2};
use serde::Deserialize;

/// `[concentric]` in a scene.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConcentricSpec {
    /// Inner (rotating) cylinder's radius R1, m.
    pub inner_radius_m: f64,
    /// Outer (fixed) cylinder's radius R2, m.
    pub outer_radius_m: f64,
    /// Length the torque acts over (the wetted length of the inner
    /// cylinder with its end effects), m.
    pub torque_length_m: f64,
    /// Distance between the taps of CPG3 and CPG4, m.
    pub tap_length_m: f64,
    /// CCV6's resistance fully open: `Δp = R (Q/s)²`, Pa·s²/m⁶.
    #[serde(default = "default_valve_r")]
    pub valve_resistance_pa_s2_m6: f64,
    /// CCV6's stroke speed, %/s.
    #[serde(default = "default_valve_speed")]
    pub valve_speed_pct_s: f64,
    /// CM1's speed lag, s.
    #[serde(default = "default_motor_lag")]
    pub motor_lag_s: f64,
    /// How fast the flow settles to a new equilibrium, s.
    #[serde(default = "default_settle")]
    pub settle_s: f64,
    /// The torque CT2 reads with the rotor blocked and the drive at its
    /// current limit, N·m.
    #[serde(default = "default_stall_torque")]
    pub stall_torque_n_m: f64,
}

fn default_valve_r() -> f64 {
    1.3e12
}
fn default_valve_speed() -> f64 {
    25.0
}
fn default_motor_lag() -> f64 {
    0.3
}
fn default_settle() -> f64 {
    0.5
}
fn default_stall_torque() -> f64 {
    0.05
}

impl ConcentricSpec {
    /// Every field that cannot work, by name.
    pub fn problems(&self) -> Vec<String> {
        let mut errs = Vec::new();
        for (k, v) in [
            ("inner_radius_m", self.inner_radius_m),
            ("outer_radius_m", self.outer_radius_m),
            ("torque_length_m", self.torque_length_m),
            ("tap_length_m", self.tap_length_m),
            ("valve_resistance_pa_s2_m6", self.valve_resistance_pa_s2_m6),
            ("valve_speed_pct_s", self.valve_speed_pct_s),
            ("motor_lag_s", self.motor_lag_s),
            ("settle_s", self.settle_s),
            ("stall_torque_n_m", self.stall_torque_n_m),
        ] {
            if !(v.is_finite() && v > 0.0) {
                errs.push(format!("[concentric] {k} must be a positive number"));
            }
        }
        if self.inner_radius_m >= self.outer_radius_m {
            errs.push("[concentric] inner_radius_m must be below outer_radius_m".into());
        }
        errs
    }

    fn gap(&self, slip_m_per_pa_s: f64) -> Gap {
        Gap {
            inner_radius_m: self.inner_radius_m,
            outer_radius_m: self.outer_radius_m,
            torque_length_m: self.torque_length_m,
            slip_m_per_pa_s,
        }
    }
}

/// The state the flow settles to for one set of actuator targets.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Equilibrium {
    torque_n_m: f64,
    flow_m3_s: f64,
    gradient_pa_m: f64,
}

/// What the equilibrium was solved for; solved again when any changes.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Key {
    omega_rad_s: f64,
    opening_pct: f64,
    slip_m_per_pa_s: f64,
    line_pa: f64,
    /// The fluid's apparent viscosity at 100 1/s, standing for the fluid
    /// (a temperature program moves it a little at every step).
    fluid_mark: f64,
}

impl Key {
    fn near(&self, o: &Key) -> bool {
        let rel = |a: f64, b: f64, tol: f64| (a - b).abs() <= tol * a.abs().max(b.abs());
        self.omega_rad_s == o.omega_rad_s
            && self.opening_pct == o.opening_pct
            && self.slip_m_per_pa_s == o.slip_m_per_pa_s
            && rel(self.line_pa, o.line_pa, 1e-3)
            && rel(self.fluid_mark, o.fluid_mark, 1e-3)
    }
}

/// Bisection steps of a solve: 2⁻⁴⁸ of the bracket in `ln G`.
const SOLVE_STEPS: u32 = 48;

/// A solve of the equilibrium in progress: its bracket on `G`, the steps
/// taken, the best estimate so far.
#[derive(Debug, Clone, Copy)]
struct Solve {
    key: Key,
    lo: f64,
    hi: f64,
    steps: u32,
    best: Equilibrium,
}

/// True state of the concentric rig.
#[derive(Debug, Clone)]
pub struct ConcentricRig {
    spec: ConcentricSpec,
    fluid: Fluid,
    /// CM1's setpoint, rad/s.
    pub speed_cmd_rad_s: f64,
    /// The inner cylinder's speed, rad/s.
    pub speed_rad_s: f64,
    /// CCV6's setpoint, %.
    pub opening_cmd_pct: f64,
    /// CCV6's opening, %.
    pub opening_pct: f64,
    /// Torque on the inner cylinder, N·m.
    pub torque_n_m: f64,
    /// Axial flow, m³/s.
    pub flow_m3_s: f64,
    /// Frictional axial gradient `G = −dp/dz − ρ g`, Pa/m.
    pub gradient_pa_m: f64,
    /// CPG3, gauge Pa.
    pub p3_pa: f64,
    /// CPG4, gauge Pa.
    pub p4_pa: f64,
    /// The rotor is blocked now (`motor_stall`).
    pub stalled: bool,
    /// The equilibrium being solved (or solved) for the actuators' targets.
    solve: Option<Solve>,
}

impl ConcentricRig {
    /// A rig at rest, CCV6 open (its safe state), full of `fluid`.
    pub fn new(spec: ConcentricSpec, fluid: &Fluid) -> ConcentricRig {
        ConcentricRig {
            spec,
            fluid: *fluid,
            speed_cmd_rad_s: 0.0,
            speed_rad_s: 0.0,
            opening_cmd_pct: 100.0,
            opening_pct: 100.0,
            torque_n_m: 0.0,
            flow_m3_s: 0.0,
            gradient_pa_m: 0.0,
            p3_pa: 0.0,
            p4_pa: 0.0,
            stalled: false,
            solve: None,
        }
    }

    /// The rig's geometry.
    pub fn spec(&self) -> &ConcentricSpec {
        &self.spec
    }

    /// The fluid in the gap now (the flowline temperature moved it).
    pub fn set_fluid(&mut self, fluid: &Fluid) {
        self.fluid = *fluid;
    }

    /// CM1's setpoint (negative or not finite: stop).
    pub fn set_speed(&mut self, speed_rad_s: f64) {
        self.speed_cmd_rad_s = if speed_rad_s.is_finite() {
            speed_rad_s.max(0.0)
        } else {
            0.0
        };
    }

    /// CCV6's setpoint, clamped to 0–100 %.
    pub fn set_opening(&mut self, pct: f64) {
        self.opening_cmd_pct = if pct.is_finite() {
            pct.clamp(0.0, 100.0)
        } else {
            100.0
        };
    }

    /// Start solving the flow's equilibrium for a speed, an opening and
    /// the walls' slip: at once when nothing flows (one solve of the
    /// rotation), else a bisection on `ln G` that [`ConcentricRig::advance`]
    /// takes one step of per physics step.
    fn start(&self, key: Key) -> Solve {
        let gap = self.spec.gap(key.slip_m_per_pa_s);
        let still = Equilibrium {
            torque_n_m: helical_flow(&self.fluid, &gap, key.omega_rad_s, 0.0)
                .map_or(0.0, |f| f.torque_n_m),
            flow_m3_s: 0.0,
            gradient_pa_m: 0.0,
        };
        let drive_pa = self.drive_pa(&key);
        let flows = key.opening_pct > 0.0 && drive_pa > 0.0;
        Solve {
            key,
            lo: 1e-3,
            hi: drive_pa / self.spec.tap_length_m,
            steps: if flows { 0 } else { SOLVE_STEPS },
            best: still,
        }
    }

    /// The line's pressure less the static head between the taps, Pa.
    fn drive_pa(&self, key: &Key) -> f64 {
        key.line_pa - self.fluid.density_kg_m3 * G_M_S2 * self.spec.tap_length_m
    }

    /// One bisection step of `solve`: the gradient where the gap's drop
    /// and CCV6's, `G L + R (Q/s)²`, meet the drive.
    fn advance(&self, solve: &mut Solve) {
        if solve.steps >= SOLVE_STEPS {
            return;
        }
        let key = solve.key;
        let gap = self.spec.gap(key.slip_m_per_pa_s);
        let s = key.opening_pct / 100.0;
        let mid = (solve.lo * solve.hi).sqrt();
        match helical_flow(&self.fluid, &gap, key.omega_rad_s, mid) {
            Some(f) => {
                let valve = self.spec.valve_resistance_pa_s2_m6 * (f.flow_m3_s / s).powi(2);
                if mid * self.spec.tap_length_m + valve < self.drive_pa(&key) {
                    solve.lo = mid;
                } else {
                    solve.hi = mid;
                }
                solve.best = Equilibrium {
                    torque_n_m: f.torque_n_m,
                    flow_m3_s: f.flow_m3_s,
                    gradient_pa_m: mid,
                };
                solve.steps += 1;
                if solve.hi / solve.lo - 1.0 < 1e-9 {
                    solve.steps = SOLVE_STEPS;
                }
            }
            None => solve.steps = SOLVE_STEPS,
        }
    }

    /// Advance by `dt_s` at line pressure `line_pa`, with the walls'
    /// slip `slip_m_per_pa_s` and the rotor blocked or not.
    pub fn step(&mut self, dt_s: f64, line_pa: f64, slip_m_per_pa_s: f64, stalled: bool) {
        self.stalled = stalled;
        let stroke = self.spec.valve_speed_pct_s * dt_s;
        let d = self.opening_cmd_pct - self.opening_pct;
        self.opening_pct += d.clamp(-stroke, stroke);
        let target_speed = if stalled { 0.0 } else { self.speed_cmd_rad_s };
        let a_motor = 1.0 - (-dt_s / self.spec.motor_lag_s).exp();
        self.speed_rad_s += a_motor * (target_speed - self.speed_rad_s);
        if stalled {
            self.speed_rad_s = 0.0;
        }
        let key = Key {
            omega_rad_s: target_speed,
            opening_pct: self.opening_cmd_pct,
            slip_m_per_pa_s,
            line_pa,
            fluid_mark: self.fluid.apparent_viscosity_pa_s(100.0),
        };
        // A new target starts a solve; each step takes one bisection step
        // of it (a few ms), so the plant never stalls its bus for a solve.
        let mut solve = match self.solve.take() {
            Some(sv) if sv.key.near(&key) => sv,
            _ => self.start(key),
        };
        self.advance(&mut solve);
        let eq = solve.best;
        self.solve = Some(solve);
        let a = 1.0 - (-dt_s / self.spec.settle_s).exp();
        self.flow_m3_s += a * (eq.flow_m3_s - self.flow_m3_s);
        self.gradient_pa_m += a * (eq.gradient_pa_m - self.gradient_pa_m);
        self.torque_n_m = if stalled && self.speed_cmd_rad_s > 0.0 {
            self.spec.stall_torque_n_m
        } else {
            self.torque_n_m + a * (eq.torque_n_m - self.torque_n_m)
        };
        let rho_g = self.fluid.density_kg_m3 * G_M_S2;
        self.p3_pa = line_pa;
        self.p4_pa = line_pa - (rho_g + self.gradient_pa_m) * self.spec.tap_length_m;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fluid::Rheology;

    fn spec() -> ConcentricSpec {
        ConcentricSpec {
            inner_radius_m: 0.016,
            outer_radius_m: 0.02,
            torque_length_m: 0.1,
            tap_length_m: 0.1,
            valve_resistance_pa_s2_m6: default_valve_r(),
            valve_speed_pct_s: default_valve_speed(),
            motor_lag_s: default_motor_lag(),
            settle_s: default_settle(),
            stall_torque_n_m: default_stall_torque(),
        }
    }

    fn oil() -> Fluid {
        Fluid::new(
            Rheology::Newtonian {
                viscosity_pa_s: 0.05,
            },
            900.0,
            None,
        )
    }

    fn run(rig: &mut ConcentricRig, s: f64, slip: f64, stalled: bool) {
        for _ in 0..(s / 0.02) as usize {
            rig.step(0.02, 300e3, slip, stalled);
        }
    }

    /// The flow the rig settles to balances the line: gap plus valve.
    #[test]
    fn the_flow_balances_the_line_pressure() {
        let oil = oil();
        let mut rig = ConcentricRig::new(spec(), &oil);
        rig.set_opening(50.0);
        run(&mut rig, 10.0, 0.0, false);
        let l = rig.spec.tap_length_m;
        let valve = rig.spec.valve_resistance_pa_s2_m6 * (rig.flow_m3_s / 0.5).powi(2);
        let total = (900.0 * G_M_S2 + rig.gradient_pa_m) * l + valve;
        assert!((total / 300e3 - 1.0).abs() < 1e-4, "{total}");
        assert!((rig.p3_pa - rig.p4_pa - total + valve).abs() < 1e-6);
        // Shut: no flow, the static head between the taps.
        rig.set_opening(0.0);
        run(&mut rig, 20.0, 0.0, false);
        assert!(rig.flow_m3_s.abs() < 1e-9, "{}", rig.flow_m3_s);
        assert!((rig.p3_pa - rig.p4_pa - 900.0 * G_M_S2 * l).abs() < 0.01);
        assert!(rig.torque_n_m.abs() < 1e-12);
    }

    /// A blocked rotor reads no speed and the drive's limit torque; the
    /// turning rotor reads the fluid's torque.
    #[test]
    fn a_stalled_motor_reads_no_speed_and_its_limit_torque() {
        let oil = oil();
        let mut rig = ConcentricRig::new(spec(), &oil);
        rig.set_opening(0.0);
        rig.set_speed(20.0);
        run(&mut rig, 5.0, 0.0, false);
        assert!((rig.speed_rad_s - 20.0).abs() < 1e-3);
        let free = helical_flow(&oil, &spec().gap(0.0), 20.0, 0.0).unwrap();
        assert!((rig.torque_n_m / free.torque_n_m - 1.0).abs() < 1e-3);
        run(&mut rig, 1.0, 0.0, true);
        assert_eq!(rig.speed_rad_s, 0.0);
        assert_eq!(rig.torque_n_m, spec().stall_torque_n_m);
    }
}
