//! Station configuration: geometry, the fill's pressure steps, interlock
//! limits, timeouts and the instruments' stated accuracy. Every field has a
//! default that matches the reference rig of DEVICES.md §1 and the sim's
//! default scene; [`StationConfig::validate`] refuses what cannot work.
//!
//! It also owns the checks every station kind shares (the helical one's
//! config uses them too): the bounds of a duration key
//! ([`duration_problem`], [`DURATION_MIN_S`]..=[`DURATION_MAX_S`]), the
//! conversion of a duration key to a [`Duration`] that cannot panic
//! ([`duration_s`], [`saturating_duration_s`]) and what a station name may be
//! ([`name_problem`]).

use protocol::StationSlot;
use serde::{Deserialize, Serialize};
use std::time::Duration;

/// The longest duration any `*_s` key accepts: a day. A phase that has not
/// ended in a day has failed; a start delay of more than a day is a typo.
/// (It also keeps `now + timeout` far from [`Duration`]'s range.)
pub const DURATION_MAX_S: f64 = 86_400.0;

/// The shortest positive duration a `*_s` key accepts: a millisecond, the
/// loop's timer resolution (a shorter refresh or timeout would be a busy loop
/// or a trip on every frame).
pub const DURATION_MIN_S: f64 = 1e-3;

/// The longest station name: it goes into URL paths, log lines and WITS0.
pub const NAME_MAX_LEN: usize = 64;

/// Why a duration key's value cannot be a [`Duration`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{field}: {value} s is not a duration from 0 to {DURATION_MAX_S} s")]
pub struct DurationError {
    /// The key.
    pub field: &'static str,
    /// Its value, s.
    pub value: f64,
}

/// `value_s` of key `field` as a [`Duration`]: an error (never a panic) for
/// NaN, a negative or an infinite value, or one over [`DURATION_MAX_S`].
pub fn duration_s(field: &'static str, value_s: f64) -> Result<Duration, DurationError> {
    if !(0.0..=DURATION_MAX_S).contains(&value_s) {
        return Err(DurationError {
            field,
            value: value_s,
        });
    }
    Duration::try_from_secs_f64(value_s).map_err(|_| DurationError {
        field,
        value: value_s,
    })
}

/// `value_s` as a [`Duration`], clamped into `0..=DURATION_MAX_S` (NaN: 0).
/// The station cores convert their validated `*_s` keys with this, so a
/// value the validator should have refused can lengthen or shorten a timer
/// but never panic the daemon (`Duration::from_secs_f64` panics on 1e30).
pub fn saturating_duration_s(value_s: f64) -> Duration {
    let clamped = if value_s.is_nan() {
        0.0
    } else {
        value_s.clamp(0.0, DURATION_MAX_S)
    };
    Duration::try_from_secs_f64(clamped).unwrap_or(Duration::ZERO)
}

/// The problem of duration key `field` with value `value_s`, if any: it must
/// be a number of seconds in `DURATION_MIN_S..=DURATION_MAX_S`, or exactly 0
/// when `zero_ok` (a delay that may be none).
pub fn duration_problem(field: &'static str, value_s: f64, zero_ok: bool) -> Option<ConfigError> {
    let ok = value_s.is_finite()
        && ((zero_ok && value_s == 0.0) || (DURATION_MIN_S..=DURATION_MAX_S).contains(&value_s));
    (!ok).then(|| ConfigError {
        field,
        reason: format!(
            "must be {}a duration from {DURATION_MIN_S} s to {DURATION_MAX_S} s (a day), got {value_s:?}",
            if zero_ok { "0 or " } else { "" }
        ),
    })
}

/// The problem of a station name, if any: 1 to [`NAME_MAX_LEN`] characters
/// of ASCII letters, digits, `-`, `_` and `.` (not `.` or `..`), so that it is
/// one URL path segment (`/stations/{name}/stop`) and one token of a log line
/// as it stands.
pub fn name_problem(name: &str) -> Option<ConfigError> {
    let reason = if name.is_empty() {
        "must not be empty".to_string()
    } else if name.len() > NAME_MAX_LEN {
        format!(
            "must be at most {NAME_MAX_LEN} characters, got {}",
            name.len()
        )
    } else if name == "." || name == ".." {
        format!("{name:?} is not a URL path segment")
    } else if let Some(c) = name
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.')))
    {
        format!("{name:?} has {c:?}: use ASCII letters, digits, '-', '_' and '.' only")
    } else {
        return None;
    };
    Some(ConfigError {
        field: "name",
        reason,
    })
}

/// Configuration of one Marsh-funnel station.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StationConfig {
    /// Station name in records and logs.
    pub name: String,
    /// Bus slot: node ids are `32 · slot + component number`.
    pub slot: u8,
    /// The CAN interface this station's instruments are on (`can1`); none:
    /// the file's top-level `interface`. A slot is unique per interface, so
    /// one daemon drives four stations' slots on each of several buses.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub interface: Option<String>,
    /// Measuring tube inner diameter `d`.
    pub tube_diameter_m: f64,
    /// Measuring tube length `l` between gauges 8 and 11.
    pub tube_length_m: f64,
    /// Entrance coefficient of the end loss subtracted from Δp,
    /// `(α(n′) + k_entrance) ρ v̄²/2`: the developing-entrance excess over the
    /// exit kinetic energy α of the developed profile, a rig constant (its
    /// inlet's shape). Default 0.3: the Hagenbach total of a rounded inlet,
    /// `K(∞) ≈ 1.2–1.3` of developing laminar flow from a uniform inlet
    /// (Shah & London 1978, Laminar Flow Forced Convection in Ducts; Chen
    /// 1973) plus the inlet's kinetic energy 1, is `k ≈ 2.2–2.3`, i.e. 0.2–0.3
    /// over α = 2, and `2m ≈ 2.2–2.4` of capillary viscometry (DEVICES.md
    /// §1). A calibration replaces it.
    pub k_entrance: f64,
    /// Standard uncertainty of `k_entrance`: 0.2 covers a rounded inlet
    /// (≈ 0.2) to a sharp-edged one (a vena contracta, ≈ 0.5).
    pub k_entrance_std: f64,
    /// Override: a fixed total end-loss coefficient `k` of `k ρ v̄²/2`
    /// instead of `α(n′) + k_entrance` (the key of earlier versions, which
    /// meant the total; unset by default).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub entrance_loss_k: Option<f64>,
    /// Standard uncertainty of the `entrance_loss_k` override.
    pub entrance_loss_k_std: f64,
    /// Calibration on a reference fluid (`rheod calibrate`).
    pub calibration: CalibrationConfig,
    /// Relative standard uncertainty of the tube constant `π d⁴/(128 l)`
    /// after calibration with water (0: calibrated exactly).
    pub tube_constant_rel_std: f64,
    /// Tank 15 cross-section (level → volume).
    pub tank_area_m2: f64,
    /// Relative standard uncertainty of the tank area.
    pub tank_area_rel_std: f64,
    /// Control-valve-7 setpoints of the fill's pressure steps (at least one).
    pub fill_steps_pa: Vec<f64>,
    /// `adaptive` (default): the first cycle runs `fill_steps_pa` to learn
    /// the mud, later cycles place their steps between its flow onset and
    /// the laminar, line and fill-volume ceilings (a yield-stress mud gets
    /// five or more from 1.25 τy). `fixed`: always `fill_steps_pa`.
    pub step_plan: crate::step_plan::StepPlanMode,
    /// Setpoint for the rest of the fill after the last step (default: last
    /// step; `fill_finish_fast` may go higher).
    pub fill_finish_pa: Option<f64>,
    /// Once the steps are measured, the rest of the fill (which measures
    /// nothing, only fills tank 15 to level sensor 17 for the density) runs
    /// at the highest setpoint whose flow, from the cycle's two highest
    /// steps, the inlet valves can still stop within half of the margin
    /// from LS17's last trip level to `level_high_high_m` in
    /// `valve_travel_allowance_s`: at most four times the top step, at most
    /// the plan's line ceiling, never below the finish without it
    /// (`fill_finish_pa` or the last step). Flow meter 9 watches it: a flow
    /// above that limit puts control valve 7 back to the finish without it.
    /// The first cycle, before LS17 has tripped once, finishes without it.
    /// Default on; off: the finish as before.
    pub fill_finish_fast: bool,
    /// Control-valve-4 (gas line) setpoint sent at start.
    pub gas_line_setpoint_pa: f64,
    /// Sliding window of the steadiness test.
    pub steady_window_s: f64,
    /// Steady data a step needs (window included) before it counts.
    pub step_steady_s: f64,
    /// A step that is not steady after this long is skipped and flagged.
    pub step_timeout_s: f64,
    /// Relative drift over the window that still counts as steady.
    pub steady_rel_tol: f64,
    /// Relative drift over the window that counts as settled for mass and
    /// level (weigh and rest), tighter than the steps' because density wants it.
    pub weigh_rel_tol: f64,
    /// After the mass settles, the level is watched this long for escaping gas.
    pub gas_check_s: f64,
    /// Minimum time at rest (baseline mass, level and zeroes).
    pub rest_min_s: f64,
    /// Tank pressure must exceed the line pressure (gauge 5) by this to return.
    pub return_margin_pa: f64,
    /// Gauge 20 below this counts as atmospheric at the end of the vent.
    pub vent_atmospheric_pa: f64,
    /// Level transmitter 14 high-high limit (overfill).
    pub level_high_high_m: f64,
    /// Level transmitter 14 low-low limit: a return still running below it
    /// means level sensor 18 failed to end it (the tank would blow air into
    /// the line). Below LS18's height.
    pub level_low_low_m: f64,
    /// Gauge 20 limit (tank overpressure).
    pub tank_pressure_max_pa: f64,
    /// Gauge 8 limit (line overpressure into the tube).
    pub line_pressure_max_pa: f64,
    /// Phase timeouts.
    pub rest_timeout_s: f64,
    /// Fill timeout: counts as overfill.
    pub fill_timeout_s: f64,
    /// Weigh timeout.
    pub weigh_timeout_s: f64,
    /// Pressurise timeout.
    pub pressurise_timeout_s: f64,
    /// Return timeout.
    pub return_timeout_s: f64,
    /// Vent timeout.
    pub vent_timeout_s: f64,
    /// Valve travel time plus margin before a position mismatch is a fault.
    pub valve_travel_allowance_s: f64,
    /// A required instrument with no data for this long is silent.
    pub data_timeout_s: f64,
    /// A required node with no heartbeat for this long is silent.
    pub heartbeat_timeout_s: f64,
    /// Actuator commands are sent again at this period (lost frames heal).
    pub command_refresh_s: f64,
    /// Delay from the operator's start to this station's first cycle (stagger).
    pub start_delay_s: f64,
    /// Cycle period: with a period `P` > 0 a fill starts only in a slot,
    /// the operator's start plus `start_delay_s` plus `k · P`, the rest
    /// waiting for it (a slot stays open `P/4`; a cycle that overruns it
    /// takes the next), so the station keeps its rhythm. Several stations on
    /// one rig with the same `P` and start delays `P/N` apart give a record
    /// every `P/N` ([`crate::StationSet::keep_rhythm`]). 0 (the default):
    /// each fill starts as soon as its rest is ready.
    pub cycle_period_s: f64,
    /// After the CAN bus returns from a loss that interrupted cycling, the
    /// next cycle starts after this long (instruments report in meanwhile).
    pub bus_resume_s: f64,
    /// After a transient fault (an instrument silent), the station re-arms
    /// itself once every required instrument has been heard for this long.
    pub rearm_after_s: f64,
    /// Re-arms allowed in any hour; past it a transient fault latches until
    /// the operator's start (0: every fault latches).
    pub rearm_max_per_hour: u32,
    /// Shear rate at which the apparent viscosity is reported (511 s⁻¹: Fann 300 rpm).
    pub reference_shear_rate_1_s: f64,
    /// Above this `n` standard uncertainty the steps are too close to tell `n`.
    pub max_n_std: f64,
    /// Laminar limit of Re (Newtonian and Metzner–Reed).
    pub laminar_reynolds_max: f64,
    /// Kinetic-energy correction above this fraction of Δp is flagged.
    pub kinetic_energy_flag_fraction: f64,
    /// Level volume and flow-meter volume may differ by this fraction.
    pub volume_mismatch_tolerance: f64,
    /// Densities outside `density_min_kg_m3..=density_max_kg_m3` are not a
    /// drilling fluid (a frozen level transmitter, a saturated strain
    /// gauge): the record gives none and is flagged `density_implausible`.
    pub density_min_kg_m3: f64,
    /// See `density_min_kg_m3`.
    pub density_max_kg_m3: f64,
    /// From one rest to the next, the tank's mass may change by the mud
    /// its level says it holds, within this (kg); more means strain gauge 19's
    /// zero moved: the record gives no density and is flagged `tare_moved`.
    pub tare_tolerance_kg: f64,
    /// Gauge gain standard uncertainty (relative), type B.
    pub pressure_gain_rel_std: f64,
    /// Flow meter 9 gain standard uncertainty (relative), type B.
    pub flow_gain_rel_std: f64,
    /// Level transmitter 14 gain standard uncertainty (relative), type B.
    pub level_gain_rel_std: f64,
    /// Strain gauge 19 gain standard uncertainty (relative), type B.
    pub mass_gain_rel_std: f64,
    /// Standard uncertainty of temperature transmitter TT26 at the tube
    /// inlet (°C); a record's temperature adds the drift across its fill
    /// (module `temperature`).
    pub temperature_accuracy_std_c: f64,
    /// A fill whose steps' temperatures span more than this (°C), before
    /// the station has learned its mud's temperature coefficient, is
    /// flagged `temperature_drift` (0.05 °C moves a mud by 0.05–0.15 %).
    pub temperature_drift_max_c: f64,
    /// Use gauge 11; without it the tank inlet is taken as atmospheric.
    pub use_gauge11: bool,
    /// Resolution of flow meter 9's transmitter: the step its readings
    /// are rounded to before they reach the bus (finer than the wire's count,
    /// 1e-10 m³/s). A mean's standard error keeps the rounding that the
    /// readings' noise does not dither (Widrow), at the coarser of the two.
    pub flow_resolution_m3_s: f64,
    /// Resolution of the gauges' transmitters, as `flow_resolution_m3_s`.
    pub pressure_resolution_pa: f64,
    /// `[marsh.gel]`: gel strength from the tube (module
    /// `station::gel`): the schedule of the 10-s and 10-min gels, the shear
    /// before them and the breakthrough ramp.
    pub gel: GelConfig,
}

/// `[marsh.gel]`: the gel tests at the start of a fill (after a shear and a
/// timed rest, control valve 7 ramps from zero until flow meter 9 sees the
/// mud break through). The short test (API RP 13B-1's 10-s gel) runs every
/// fill by default and adds about 20–40 s to it; the long one (the 10-min
/// gel) once an hour, the first an hour after the station starts, and adds
/// the 10 minutes of its rest and its ramp to that cycle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GelConfig {
    /// Take the short gel (`gel_10s_pa`).
    pub short: bool,
    /// Its rest, s (API: 10 s).
    pub short_rest_s: f64,
    /// At most one short gel in this many seconds: a fill this long or more
    /// after the last one takes it (0: every fill).
    pub short_period_s: f64,
    /// Take the long gel (`gel_10min_pa`).
    pub long: bool,
    /// Its rest, s (API: 600 s).
    pub long_rest_s: f64,
    /// One long gel in this many seconds: the first fill this long after the
    /// last one (or `long_first_s` after the station's first fill) takes it.
    pub long_period_s: f64,
    /// The first long gel: the first fill this long after the station's
    /// first fill; none: `long_period_s`. Stations in one rhythm take theirs
    /// at different times ([`crate::StationSet::keep_rhythm`]), so the rig
    /// is never without records for the ten minutes of every station's gel.
    pub long_first_s: Option<f64>,
    /// Control valve 7's setpoint while the tube's mud is sheared before the
    /// rest (as a viscometer's 600 rpm stir); none: the highest step of the
    /// cycle's plan (a pressure known to move the mud).
    pub shear_pa: Option<f64>,
    /// How long the shear lasts, s.
    pub shear_s: f64,
    /// The ramp of control valve 7's setpoint from zero after the rest, Pa/s.
    /// Slow against control valve 7's lag and flow meter 9's response: the
    /// uncertainty of the breakthrough time, times this, is in σ.
    pub ramp_pa_s: f64,
    /// The ramp stops here: no breakthrough by then is reported as "gel at
    /// least" this wall stress (a flagged lower bound). Below
    /// `line_pressure_max_pa`.
    pub ramp_max_pa: f64,
    /// Flow meter 9 must read above this (and above 5 standard deviations
    /// of its noise at rest) for two readings in a row to count as
    /// breakthrough, m³/s.
    pub flow_threshold_m3_s: f64,
    /// Flow meter 9's response time (its lag), by which its readings trail
    /// the flow; the breakthrough time is moved back by it, with half of it
    /// as its standard uncertainty, s.
    pub flow_delay_s: f64,
}

impl Default for GelConfig {
    fn default() -> Self {
        GelConfig {
            short: true,
            short_rest_s: 10.0,
            short_period_s: 0.0,
            long: true,
            long_rest_s: 600.0,
            long_period_s: 3600.0,
            long_first_s: None,
            shear_pa: None,
            shear_s: 5.0,
            ramp_pa_s: 500.0,
            ramp_max_pa: 100e3,
            flow_threshold_m3_s: 1e-8,
            flow_delay_s: 0.3,
        }
    }
}

impl GelConfig {
    /// Every key that cannot work, named `gel.KEY`.
    pub fn problems(&self, line_pressure_max_pa: f64) -> Vec<ConfigError> {
        let mut errs: Vec<ConfigError> = [
            ("gel.short_rest_s", self.short_rest_s, false),
            ("gel.short_period_s", self.short_period_s, true),
            ("gel.long_rest_s", self.long_rest_s, false),
            ("gel.long_period_s", self.long_period_s, true),
            ("gel.shear_s", self.shear_s, false),
            ("gel.flow_delay_s", self.flow_delay_s, true),
        ]
        .into_iter()
        .chain(self.long_first_s.map(|v| ("gel.long_first_s", v, true)))
        .filter_map(|(field, v, zero_ok)| duration_problem(field, v, zero_ok))
        .collect();
        for (field, v) in [
            ("gel.ramp_pa_s", self.ramp_pa_s),
            ("gel.flow_threshold_m3_s", self.flow_threshold_m3_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                errs.push(ConfigError {
                    field,
                    reason: format!("must be a positive number, got {v}"),
                });
            }
        }
        for (field, v) in [
            ("gel.ramp_max_pa", Some(self.ramp_max_pa)),
            ("gel.shear_pa", self.shear_pa),
        ] {
            match v {
                Some(p) if !(p.is_finite() && p > 0.0 && p < line_pressure_max_pa) => {
                    errs.push(ConfigError {
                        field,
                        reason: format!(
                            "{p} Pa must be positive and below line_pressure_max_pa ({line_pressure_max_pa} Pa)"
                        ),
                    })
                }
                _ => {}
            }
        }
        errs
    }
}

impl Default for StationConfig {
    fn default() -> Self {
        StationConfig {
            name: "marsh-1".into(),
            slot: 0,
            interface: None,
            tube_diameter_m: 0.004,
            tube_length_m: 2.0,
            k_entrance: 0.3,
            k_entrance_std: 0.2,
            entrance_loss_k: None,
            entrance_loss_k_std: 0.05,
            calibration: CalibrationConfig::default(),
            tube_constant_rel_std: 0.0,
            tank_area_m2: 5.0e-3,
            tank_area_rel_std: 0.0,
            // Four steps spaced geometrically, 3 s of steady data each: the
            // fastest setting of the sweep (docs/sweep-marsh.csv) that kept
            // every error within 80 % of its target for water, oil and two
            // muds when it was first made; in its 2026-12-18 rerun water's
            // viscosity p95 is 1.01 % against 1 % (README, "Measurement
            // period against accuracy").
            fill_steps_pa: vec![10e3, 16e3, 25e3, 40e3],
            step_plan: crate::step_plan::StepPlanMode::Adaptive,
            fill_finish_pa: None,
            fill_finish_fast: true,
            gas_line_setpoint_pa: 50e3,
            steady_window_s: 2.0,
            step_steady_s: 3.0,
            step_timeout_s: 30.0,
            steady_rel_tol: 2e-3,
            weigh_rel_tol: 2e-4,
            gas_check_s: 4.0,
            rest_min_s: 4.0,
            return_margin_pa: 50e3,
            vent_atmospheric_pa: 1e3,
            level_high_high_m: 0.14,
            level_low_low_m: 0.015,
            tank_pressure_max_pa: 600e3,
            line_pressure_max_pa: 250e3,
            rest_timeout_s: 60.0,
            fill_timeout_s: 600.0,
            weigh_timeout_s: 60.0,
            pressurise_timeout_s: 60.0,
            return_timeout_s: 120.0,
            vent_timeout_s: 60.0,
            valve_travel_allowance_s: 2.5,
            data_timeout_s: 1.0,
            heartbeat_timeout_s: 3.5,
            command_refresh_s: 1.0,
            start_delay_s: 0.0,
            cycle_period_s: 0.0,
            bus_resume_s: 5.0,
            rearm_after_s: 30.0,
            rearm_max_per_hour: 3,
            reference_shear_rate_1_s: 511.0,
            max_n_std: 0.05,
            laminar_reynolds_max: 2100.0,
            kinetic_energy_flag_fraction: 0.05,
            volume_mismatch_tolerance: 0.02,
            density_min_kg_m3: 500.0,
            density_max_kg_m3: 3000.0,
            tare_tolerance_kg: 0.005,
            pressure_gain_rel_std: 5e-4,
            flow_gain_rel_std: 2e-3,
            level_gain_rel_std: 1e-3,
            mass_gain_rel_std: 5e-4,
            // A class-A Pt100 at 50 °C: ±(0.15 + 0.002·50) = ±0.25 °C, as a
            // uniform bound 0.14 °C; 0.15 rounds it up.
            temperature_accuracy_std_c: 0.15,
            temperature_drift_max_c: 0.05,
            use_gauge11: true,
            flow_resolution_m3_s: 1e-9,
            pressure_resolution_pa: 1.0,
            gel: GelConfig::default(),
        }
    }
}

/// A configuration that cannot work.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("station config {field}: {reason}")]
pub struct ConfigError {
    /// The offending field.
    pub field: &'static str,
    /// Why.
    pub reason: String,
}

impl StationConfig {
    /// The bus slot.
    pub fn station_slot(&self) -> Result<StationSlot, ConfigError> {
        StationSlot::new(self.slot).ok_or(ConfigError {
            field: "slot",
            reason: format!("{} not in 0..4", self.slot),
        })
    }

    /// Every duration key: its name, its value in seconds, and whether 0 is
    /// allowed (a delay); each is bounded by [`duration_problem`].
    pub fn durations(&self) -> [(&'static str, f64, bool); 19] {
        [
            ("steady_window_s", self.steady_window_s, false),
            ("step_steady_s", self.step_steady_s, false),
            ("step_timeout_s", self.step_timeout_s, false),
            ("gas_check_s", self.gas_check_s, false),
            ("rest_min_s", self.rest_min_s, false),
            ("rest_timeout_s", self.rest_timeout_s, false),
            ("fill_timeout_s", self.fill_timeout_s, false),
            ("weigh_timeout_s", self.weigh_timeout_s, false),
            ("pressurise_timeout_s", self.pressurise_timeout_s, false),
            ("return_timeout_s", self.return_timeout_s, false),
            ("vent_timeout_s", self.vent_timeout_s, false),
            (
                "valve_travel_allowance_s",
                self.valve_travel_allowance_s,
                false,
            ),
            ("data_timeout_s", self.data_timeout_s, false),
            ("heartbeat_timeout_s", self.heartbeat_timeout_s, false),
            ("command_refresh_s", self.command_refresh_s, false),
            ("start_delay_s", self.start_delay_s, true),
            ("cycle_period_s", self.cycle_period_s, true),
            ("bus_resume_s", self.bus_resume_s, true),
            ("rearm_after_s", self.rearm_after_s, true),
        ]
    }

    /// The end-loss coefficient the flow curve subtracts: the
    /// `entrance_loss_k` override when set, else `α(n′) + k_entrance`.
    pub fn end_loss(&self) -> crate::rheology::EndLoss {
        match self.entrance_loss_k {
            Some(k) => crate::rheology::EndLoss::Total {
                k,
                k_std: self.entrance_loss_k_std,
            },
            None => crate::rheology::EndLoss::Developed {
                k_entrance: self.k_entrance,
                k_entrance_std: self.k_entrance_std,
            },
        }
    }

    /// Total end-loss coefficient for planning (α of a Newtonian profile, 2,
    /// where the flow curve is not known yet).
    pub fn end_loss_k_nominal(&self) -> f64 {
        self.entrance_loss_k.unwrap_or(2.0 + self.k_entrance)
    }

    /// Check every field; the station refuses to start on an error.
    pub fn validate(&self) -> Result<(), ConfigError> {
        match self.problems().into_iter().next() {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    /// Every field that cannot work, each with the reason (for
    /// `rheod check-config`, which reports them all at once).
    pub fn problems(&self) -> Vec<ConfigError> {
        let mut errs = Vec::new();
        if let Err(e) = self.station_slot() {
            errs.push(e);
        }
        if let Some(e) = name_problem(&self.name) {
            errs.push(e);
        }
        let positive = [
            ("tube_diameter_m", self.tube_diameter_m),
            ("tube_length_m", self.tube_length_m),
            ("tank_area_m2", self.tank_area_m2),
            ("steady_rel_tol", self.steady_rel_tol),
            ("weigh_rel_tol", self.weigh_rel_tol),
            ("level_high_high_m", self.level_high_high_m),
            ("level_low_low_m", self.level_low_low_m),
            ("tank_pressure_max_pa", self.tank_pressure_max_pa),
            ("line_pressure_max_pa", self.line_pressure_max_pa),
            ("reference_shear_rate_1_s", self.reference_shear_rate_1_s),
            ("max_n_std", self.max_n_std),
            ("laminar_reynolds_max", self.laminar_reynolds_max),
            ("vent_atmospheric_pa", self.vent_atmospheric_pa),
        ];
        for (field, v) in positive {
            if !(v.is_finite() && v > 0.0) {
                errs.push(ConfigError {
                    field,
                    reason: format!("must be a positive number, got {v}"),
                });
            }
        }
        errs.extend(
            self.durations()
                .into_iter()
                .filter_map(|(field, v, zero_ok)| duration_problem(field, v, zero_ok)),
        );
        if !self.density_max_kg_m3.is_finite() || self.density_max_kg_m3 <= self.density_min_kg_m3 {
            errs.push(ConfigError {
                field: "density_max_kg_m3",
                reason: format!(
                    "must be above density_min_kg_m3 ({} kg/m³), got {}",
                    self.density_min_kg_m3, self.density_max_kg_m3
                ),
            });
        }
        if self.level_low_low_m >= self.level_high_high_m {
            errs.push(ConfigError {
                field: "level_low_low_m",
                reason: format!(
                    "must be below level_high_high_m ({} m), got {}",
                    self.level_high_high_m, self.level_low_low_m
                ),
            });
        }
        let non_negative = [
            ("entrance_loss_k", self.entrance_loss_k.unwrap_or(0.0)),
            ("entrance_loss_k_std", self.entrance_loss_k_std),
            ("k_entrance_std", self.k_entrance_std),
            ("tube_constant_rel_std", self.tube_constant_rel_std),
            ("tank_area_rel_std", self.tank_area_rel_std),
            ("return_margin_pa", self.return_margin_pa),
            ("gas_line_setpoint_pa", self.gas_line_setpoint_pa),
            ("pressure_gain_rel_std", self.pressure_gain_rel_std),
            ("flow_gain_rel_std", self.flow_gain_rel_std),
            ("level_gain_rel_std", self.level_gain_rel_std),
            ("mass_gain_rel_std", self.mass_gain_rel_std),
            (
                "temperature_accuracy_std_c",
                self.temperature_accuracy_std_c,
            ),
            ("temperature_drift_max_c", self.temperature_drift_max_c),
            ("flow_resolution_m3_s", self.flow_resolution_m3_s),
            ("pressure_resolution_pa", self.pressure_resolution_pa),
            (
                "kinetic_energy_flag_fraction",
                self.kinetic_energy_flag_fraction,
            ),
            ("volume_mismatch_tolerance", self.volume_mismatch_tolerance),
            ("density_min_kg_m3", self.density_min_kg_m3),
            ("tare_tolerance_kg", self.tare_tolerance_kg),
        ];
        for (field, v) in non_negative {
            if !(v.is_finite() && v >= 0.0) {
                errs.push(ConfigError {
                    field,
                    reason: format!("must be a non-negative number, got {v}"),
                });
            }
        }
        if !self.k_entrance.is_finite() {
            errs.push(ConfigError {
                field: "k_entrance",
                reason: format!("must be a number, got {}", self.k_entrance),
            });
        }
        errs.extend(self.calibration.problems());
        if self.fill_steps_pa.is_empty() {
            errs.push(ConfigError {
                field: "fill_steps_pa",
                reason: "needs at least one pressure step".into(),
            });
        }
        for &p in self.fill_steps_pa.iter().chain(self.fill_finish_pa.iter()) {
            if !(p.is_finite() && p > 0.0 && p < self.line_pressure_max_pa) {
                errs.push(ConfigError {
                    field: "fill_steps_pa",
                    reason: format!("step {p} Pa must be positive and below line_pressure_max_pa"),
                });
            }
        }
        if self.step_steady_s < self.steady_window_s {
            errs.push(ConfigError {
                field: "step_steady_s",
                reason: "must be at least steady_window_s".into(),
            });
        }
        errs.extend(self.gel.problems(self.line_pressure_max_pa));
        errs
    }
}

/// Which reference fluid a calibration runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum ReferenceFluid {
    /// Water, its viscosity from [`water_viscosity_pa_s`] at the measured
    /// (or configured) temperature.
    #[default]
    Water,
    /// A certified viscosity oil: `oil_viscosity_pa_s` at
    /// `oil_reference_temperature_c`, with its temperature coefficient.
    Oil,
}

impl ReferenceFluid {
    /// Its name in files and records.
    pub fn name(self) -> &'static str {
        match self {
            ReferenceFluid::Water => "water",
            ReferenceFluid::Oil => "oil",
        }
    }

    /// Parse `water` or `oil`.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "water" => Some(ReferenceFluid::Water),
            "oil" => Some(ReferenceFluid::Oil),
            _ => None,
        }
    }
}

/// A station's calibration settings (`[stations.calibration]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CalibrationConfig {
    /// Reference fluid: `water` or `oil`.
    pub fluid: ReferenceFluid,
    /// Cycles a calibration runs.
    pub cycles: u32,
    /// Temperature of the reference fluid when the records carry none.
    pub temperature_c: f64,
    /// Its standard uncertainty.
    pub temperature_std_c: f64,
    /// The certified oil's viscosity at `oil_reference_temperature_c`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub oil_viscosity_pa_s: Option<f64>,
    /// Relative standard uncertainty of the certified viscosity.
    pub oil_viscosity_rel_std: f64,
    /// Temperature of the certificate's viscosity.
    pub oil_reference_temperature_c: f64,
    /// The oil's temperature coefficient `b` of `η(T) = η_ref e^(−b (T − T_ref))`
    /// (per °C; about 0.02–0.06 for mineral oils).
    pub oil_temperature_coeff_1_c: f64,
    /// Start the station in calibration mode (as `POST
    /// /stations/{name}/calibrate` does) rather than measuring.
    pub at_start: bool,
}

impl Default for CalibrationConfig {
    fn default() -> Self {
        CalibrationConfig {
            fluid: ReferenceFluid::Water,
            cycles: 5,
            temperature_c: 20.0,
            temperature_std_c: 0.5,
            oil_viscosity_pa_s: None,
            oil_viscosity_rel_std: 2e-3,
            oil_reference_temperature_c: 25.0,
            oil_temperature_coeff_1_c: 0.0,
            at_start: false,
        }
    }
}

impl CalibrationConfig {
    /// Every field that cannot work.
    pub fn problems(&self) -> Vec<ConfigError> {
        let mut errs = Vec::new();
        let mut bad =
            |field: &'static str, reason: String| errs.push(ConfigError { field, reason });
        if self.cycles == 0 {
            bad("calibration.cycles", "must be at least 1".into());
        }
        if !(self.temperature_c.is_finite() && (0.0..=100.0).contains(&self.temperature_c)) {
            bad(
                "calibration.temperature_c",
                format!("must be 0–100 °C, got {}", self.temperature_c),
            );
        }
        for (field, v) in [
            ("calibration.temperature_std_c", self.temperature_std_c),
            (
                "calibration.oil_viscosity_rel_std",
                self.oil_viscosity_rel_std,
            ),
            (
                "calibration.oil_temperature_coeff_1_c",
                self.oil_temperature_coeff_1_c,
            ),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                bad(field, format!("must be a non-negative number, got {v}"));
            }
        }
        if !self.oil_reference_temperature_c.is_finite() {
            bad(
                "calibration.oil_reference_temperature_c",
                format!("must be a number, got {}", self.oil_reference_temperature_c),
            );
        }
        match self.oil_viscosity_pa_s {
            Some(v) if !(v.is_finite() && v > 0.0) => bad(
                "calibration.oil_viscosity_pa_s",
                format!("must be a positive number, got {v}"),
            ),
            None if self.fluid == ReferenceFluid::Oil => bad(
                "calibration.oil_viscosity_pa_s",
                "calibration on oil needs the certified viscosity".into(),
            ),
            _ => {}
        }
        errs
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The cores' conversion never panics, whatever it is given; the typed
    /// one names the key.
    #[test]
    fn duration_conversions_cannot_panic() {
        let day = Duration::from_secs(86_400);
        for (v, want) in [
            (1e30, day),
            (f64::INFINITY, day),
            (f64::MAX, day),
            (f64::NAN, Duration::ZERO),
            (-1.0, Duration::ZERO),
            (f64::NEG_INFINITY, Duration::ZERO),
            (2.5, Duration::from_millis(2500)),
        ] {
            assert_eq!(saturating_duration_s(v), want, "{v}");
        }
        let e = duration_s("fill_timeout_s", 1e30).unwrap_err();
        assert!(e.to_string().starts_with("fill_timeout_s: "), "{e}");
        assert!(duration_s("x", f64::NAN).is_err());
        assert_eq!(duration_s("x", 0.25), Ok(Duration::from_millis(250)));
    }

    /// The transmitters' resolutions may be 0 (no rounding) but not
    /// negative or NaN, and a bad one is named (the helical station's:
    /// tests/helical_station.rs).
    #[test]
    fn transmitter_resolutions_are_checked_by_name() {
        let ok = StationConfig {
            flow_resolution_m3_s: 0.0,
            ..StationConfig::default()
        };
        assert!(ok.problems().is_empty(), "{:?}", ok.problems());
        for (cfg, field) in [
            (
                StationConfig {
                    flow_resolution_m3_s: -1e-9,
                    ..StationConfig::default()
                },
                "flow_resolution_m3_s",
            ),
            (
                StationConfig {
                    pressure_resolution_pa: f64::NAN,
                    ..StationConfig::default()
                },
                "pressure_resolution_pa",
            ),
        ] {
            assert!(cfg.problems().iter().any(|e| e.field == field), "{field}");
        }
    }
}
