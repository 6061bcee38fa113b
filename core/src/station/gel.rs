//! Gel strength from the measuring tube: the gel tests at the start of a
//! fill, sans-I/O like the station core that drives them.
//!
//! # What it measures
//!
//! API RP 13B-1 reads a mud's gel strength on a Fann 35: stir at 600 rpm,
//! rest 10 s (or 10 min), then the peak dial reading at 3 rpm. The tube can
//! do the same to the mud it holds: with valves 6 and 10 open and the tank
//! vented, control valve 7 first shears the tube's mud at a pressure that
//! moves it (`gel.shear_s` at `gel.shear_pa`, by default the cycle's highest
//! step: the tube's contents are replaced and broken down as the stir
//! does), then goes to zero. Once flow meter 9 reads the flow stopped the
//! rest is timed; after it control valve 7 ramps from zero at
//! `gel.ramp_pa_s`, and the Δp (gauge 8 − gauge 11, zero-corrected as the
//! fill's steps are) at which flow meter 9 first reads a flow clearly above
//! its noise is the breakthrough: `τ_gel = Δp d/(4 l)`.
//!
//! That is the **static yield stress at the wall after a rest in the tube**,
//! not a Fann 35 gel: the Fann's is a peak torque on a bob at 5.1 s⁻¹ after
//! a rest in its cup; the tube's is the stress that first moves the plug
//! after a rest in a 4 mm bore, in a sample the line's flow sheared before.
//! The two agree for a mud whose structure does not depend on the geometry
//! (a Herschel–Bulkley fluid's static yield stress is its τy, and both read
//! τy); a thixotropic mud's gel depends on its shear history, which the two
//! instruments give it differently, and a record says which it is.
//!
//! # Breakthrough and its uncertainty
//!
//! The flow near breakthrough grows like a power of the excess stress
//! (`Q ∝ (τ_w − τ_y)^m`, `m = 1 + 1/n` for a Herschel–Bulkley mud), so the
//! reading that crosses the threshold comes after the onset. The test keeps
//! ramping until the flow stands well above the threshold, fits
//! `Q^(1/m)` against time (m = 2), and takes its root as the onset; the
//! roots with m = 1.25 and 3.5 bound it (their spread over √12, as a uniform
//! distribution's, is its standard
//! uncertainty). The onset is moved back by flow meter 9's response time
//! (`gel.flow_delay_s`, half of it its uncertainty), and Δp there is read off
//! a line fitted to gauge 8's readings around it. σ combines that fit,
//! the zero of Δp, the onset time times the ramp rate, the gauges' gain
//! and the tube constant. A mud with no gel breaks through at once: ≈ 0,
//! within σ.
//!
//! Limits: the ramp must be slow against control valve 7's lag and flow
//! meter 9's response (their delay times the ramp is in σ; 500 Pa/s with
//! 0.3 s gives 0.04 Pa in the default tube); the mud must hold in the tube
//! at rest (a valve 7 that does not shut, or a tank draining back, shows
//! as a flow that never stops: flagged, no gel); and a gel above the ramp's
//! maximum is given as a lower bound, flagged.

use crate::config::GelConfig;
use crate::record::{CycleRecord, Flag};
use std::collections::VecDeque;
use std::time::Duration;

/// Which of the two gels a test is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum GelKind {
    /// The short rest (`gel_10s_*`).
    Short,
    /// The long rest (`gel_10min_*`).
    Long,
}

/// Readings of flow meter 9 above the threshold in a row that count as
/// breakthrough (one is a spike).
const DETECT_READINGS: u32 = 2;
/// The threshold is at least this many standard deviations of flow meter
/// 9's noise at rest.
const THRESHOLD_NOISE_SIGMAS: f64 = 5.0;
/// After breakthrough the ramp goes on until the flow is this many
/// thresholds (the rise the onset is fitted to) …
const RISE_THRESHOLDS: f64 = 8.0;
/// … or for this long at most, s.
const RISE_MAX_S: f64 = 5.0;
/// Control valve 7's setpoint is raised at this period during the ramp, s.
const RAMP_TICK_S: f64 = 0.1;
/// With control valve 7 at zero the flow must stop within this, s.
const STOP_TIMEOUT_S: f64 = 15.0;
/// At the ramp's maximum the test waits this long for gauge 8 to follow
/// before it gives a lower bound, s.
const HOLD_AT_MAX_S: f64 = 2.0;
/// Half-width of gauge 8's readings around the onset that the Δp line is
/// fitted to, s.
const DP_FIT_HALF_S: f64 = 1.0;

/// What a test needs from the station: its config, the tube, and the noise
/// and zero of the rest before the fill.
#[derive(Debug, Clone, Copy)]
pub(crate) struct GelSetup {
    /// Shear setpoint, Pa.
    pub shear_pa: f64,
    /// Shear time, s.
    pub shear_s: f64,
    /// Ramp rate, Pa/s.
    pub ramp_pa_s: f64,
    /// Ramp maximum, Pa.
    pub ramp_max_pa: f64,
    /// Breakthrough threshold, m³/s (noise floor applied).
    pub threshold_m3_s: f64,
    /// Standard deviation of flow meter 9's readings at rest, m³/s.
    pub flow_noise_m3_s: f64,
    /// Flow meter 9's response time, s.
    pub flow_delay_s: f64,
    /// Standard uncertainty of the Δp zero, Pa.
    pub dp_zero_std_pa: f64,
    /// Gauges' relative gain uncertainty.
    pub dp_gain_rel_std: f64,
    /// Relative uncertainty of the tube constant.
    pub tube_rel_std: f64,
    /// `d/(4 l)`: wall stress per Pa of Δp.
    pub stress_per_pa: f64,
    /// The shear ends early once flow meter 9 has counted this much, m³
    /// ([`SHEAR_TUBE_VOLUMES`] of the tube: its mud is replaced, and a thin
    /// mud does not spend the fill's volume on it).
    pub shear_volume_m3: f64,
}

/// The shear passes at most this many tube volumes.
const SHEAR_TUBE_VOLUMES: f64 = 2.0;

impl GelSetup {
    /// The setup of `cfg` for a cycle whose highest step is `top_step_pa`.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new(
        cfg: &GelConfig,
        top_step_pa: f64,
        flow_noise_m3_s: f64,
        dp_zero_std_pa: f64,
        dp_gain_rel_std: f64,
        tube_rel_std: f64,
        tube_diameter_m: f64,
        tube_length_m: f64,
    ) -> Self {
        GelSetup {
            shear_pa: cfg.shear_pa.unwrap_or(top_step_pa),
            shear_s: cfg.shear_s,
            ramp_pa_s: cfg.ramp_pa_s,
            ramp_max_pa: cfg.ramp_max_pa,
            threshold_m3_s: cfg
                .flow_threshold_m3_s
                .max(THRESHOLD_NOISE_SIGMAS * flow_noise_m3_s),
            flow_noise_m3_s,
            flow_delay_s: cfg.flow_delay_s,
            dp_zero_std_pa,
            dp_gain_rel_std,
            tube_rel_std,
            stress_per_pa: tube_diameter_m / (4.0 * tube_length_m),
            shear_volume_m3: SHEAR_TUBE_VOLUMES * std::f64::consts::PI * tube_diameter_m.powi(2)
                / 4.0
                * tube_length_m,
        }
    }
}

/// What one test gave.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) enum GelResult {
    /// Breakthrough.
    Measured {
        /// Gel strength, Pa.
        gel_pa: f64,
        /// Its standard uncertainty, Pa.
        std_pa: f64,
        /// Rest used, s.
        rest_s: f64,
        /// Measured Δp ramp, Pa/s.
        ramp_pa_s: f64,
    },
    /// No breakthrough up to the ramp's maximum.
    Above {
        /// The wall stress reached, Pa.
        floor_pa: f64,
        /// Rest used, s.
        rest_s: f64,
        /// Measured Δp ramp, Pa/s.
        ramp_pa_s: f64,
    },
    /// The flow never stopped for the rest.
    NoStop,
}

#[derive(Debug, Clone)]
struct Ramp {
    stopped: Duration,
    start: Duration,
    next_tick: Duration,
    at_max: Option<Duration>,
    dp: Vec<(f64, f64)>,
    flow: Vec<(f64, f64)>,
    above: u32,
    /// Time of the first of the readings that counted as breakthrough.
    detected_s: Option<f64>,
}

#[derive(Debug, Clone)]
enum Stage {
    Shear {
        until: Duration,
        /// Volume flow meter 9 counted, m³, and its last reading (s, m³/s).
        volume_m3: f64,
        last: Option<(f64, f64)>,
    },
    Stop {
        since: Duration,
        quiet: u32,
    },
    Rest {
        stopped: Duration,
        until: Duration,
    },
    Ramp(Box<Ramp>),
}

/// One gel test in progress.
#[derive(Debug, Clone)]
pub(crate) struct GelTest {
    kind: GelKind,
    rest: Duration,
    setup: GelSetup,
    stage: Stage,
}

/// An input to a test.
#[derive(Debug, Clone, Copy)]
pub(crate) enum GelInput {
    /// Zero-corrected Δp, Pa, at a time (s).
    Dp(f64, f64),
    /// Zero-corrected flow, m³/s, at a time (s).
    Flow(f64, f64),
    /// A deadline came.
    Tick,
}

/// A test after an input: still running, or finished.
#[derive(Debug, Clone)]
pub(crate) enum GelStep {
    /// Running.
    Running(GelTest),
    /// Finished with this result.
    Done(GelKind, GelResult),
}

fn secs(d: Duration) -> f64 {
    d.as_secs_f64()
}

/// Control valve 7's setpoint in a ramp: the rate times the time of its
/// last tick, up to the maximum.
fn ramp_setpoint(r: &Ramp, s: &GelSetup) -> f64 {
    let t = secs(r.next_tick.saturating_sub(r.start)) - RAMP_TICK_S;
    (s.ramp_pa_s * t.max(0.0)).min(s.ramp_max_pa)
}

impl GelTest {
    /// A test of `kind` with a rest of `rest_s`, starting its shear at `now`.
    pub(crate) fn new(kind: GelKind, rest_s: f64, setup: GelSetup, now: Duration) -> Self {
        GelTest {
            kind,
            rest: crate::config::saturating_duration_s(rest_s),
            setup,
            stage: Stage::Shear {
                until: now + crate::config::saturating_duration_s(setup.shear_s),
                volume_m3: 0.0,
                last: None,
            },
        }
    }

    /// Control valve 7's setpoint now.
    pub(crate) fn cv7_pa(&self) -> f64 {
        match &self.stage {
            Stage::Shear { .. } => self.setup.shear_pa,
            Stage::Stop { .. } | Stage::Rest { .. } => 0.0,
            Stage::Ramp(r) => ramp_setpoint(r, &self.setup),
        }
    }

    /// When the test next needs [`GelInput::Tick`].
    pub(crate) fn deadline(&self) -> Duration {
        match &self.stage {
            Stage::Shear { until, .. } => *until,
            Stage::Stop { since, .. } => {
                *since + crate::config::saturating_duration_s(STOP_TIMEOUT_S)
            }
            Stage::Rest { until, .. } => *until,
            Stage::Ramp(r) => r.next_tick,
        }
    }

    /// The longest a test of `rest_s` can take with `cfg`, s (the fill's
    /// timeout is lengthened by it).
    pub(crate) fn budget_s(cfg: &GelConfig, rest_s: f64) -> f64 {
        cfg.shear_s
            + STOP_TIMEOUT_S
            + rest_s
            + cfg.ramp_max_pa / cfg.ramp_pa_s.max(1e-9)
            + HOLD_AT_MAX_S
            + RISE_MAX_S
            + 2.0 * RAMP_TICK_S
    }

    /// Take `input` at `now`; the state goes in, the next comes out.
    pub(crate) fn handle(self, now: Duration, input: GelInput) -> GelStep {
        let GelTest {
            kind,
            rest,
            setup,
            stage,
        } = self;
        let next = |stage| {
            GelStep::Running(GelTest {
                kind,
                rest,
                setup,
                stage,
            })
        };
        match stage {
            Stage::Shear {
                until,
                mut volume_m3,
                mut last,
            } => {
                if let GelInput::Flow(t, q) = input {
                    if let Some((t0, q0)) = last {
                        volume_m3 += 0.5 * (q0 + q) * (t - t0).max(0.0);
                    }
                    last = Some((t, q));
                }
                if now >= until || volume_m3 >= setup.shear_volume_m3 {
                    next(Stage::Stop {
                        since: now,
                        quiet: 0,
                    })
                } else {
                    next(Stage::Shear {
                        until,
                        volume_m3,
                        last,
                    })
                }
            }
            Stage::Stop { since, quiet } => match input {
                GelInput::Flow(_, q) => {
                    let quiet = if q.abs() <= setup.threshold_m3_s {
                        quiet + 1
                    } else {
                        0
                    };
                    if quiet >= DETECT_READINGS {
                        next(Stage::Rest {
                            stopped: now,
                            until: now + rest,
                        })
                    } else {
                        next(Stage::Stop { since, quiet })
                    }
                }
                _ if secs(now.saturating_sub(since)) >= STOP_TIMEOUT_S => {
                    GelStep::Done(kind, GelResult::NoStop)
                }
                _ => next(Stage::Stop { since, quiet }),
            },
            Stage::Rest { stopped, until } => {
                if now >= until {
                    next(Stage::Ramp(Box::new(Ramp {
                        stopped,
                        start: now,
                        next_tick: now + Duration::from_secs_f64(RAMP_TICK_S),
                        at_max: None,
                        dp: Vec::new(),
                        flow: Vec::new(),
                        above: 0,
                        detected_s: None,
                    })))
                } else {
                    next(Stage::Rest { stopped, until })
                }
            }
            Stage::Ramp(mut r) => {
                match input {
                    GelInput::Dp(t, dp) => r.dp.push((t, dp)),
                    GelInput::Flow(t, q) => {
                        r.flow.push((t, q));
                        if r.detected_s.is_none() {
                            if q > setup.threshold_m3_s {
                                r.above += 1;
                                if r.above >= DETECT_READINGS {
                                    let first = r.flow.len() - DETECT_READINGS as usize;
                                    r.detected_s = Some(r.flow[first].0);
                                }
                            } else {
                                r.above = 0;
                            }
                        }
                    }
                    GelInput::Tick => {}
                }
                let t = secs(now);
                while r.next_tick <= now {
                    r.next_tick += Duration::from_secs_f64(RAMP_TICK_S);
                }
                let sp = ramp_setpoint(&r, &setup);
                if sp >= setup.ramp_max_pa && r.at_max.is_none() {
                    r.at_max = Some(now);
                }
                let rest_s = secs(r.start.saturating_sub(r.stopped));
                if let Some(td) = r.detected_s {
                    let risen = r
                        .flow
                        .last()
                        .is_some_and(|&(_, q)| q >= RISE_THRESHOLDS * setup.threshold_m3_s);
                    let rise_n = r.flow.iter().filter(|&&(tq, _)| tq >= td).count();
                    if (risen && rise_n >= 3) || t - td >= RISE_MAX_S || r.at_max.is_some() {
                        return GelStep::Done(kind, breakthrough(&r, td, rest_s, &setup));
                    }
                } else if r
                    .at_max
                    .is_some_and(|m| secs(now.saturating_sub(m)) >= HOLD_AT_MAX_S)
                {
                    let tail: Vec<f64> =
                        r.dp.iter()
                            .filter(|&&(tp, _)| tp >= t - 1.0)
                            .map(|&(_, v)| v)
                            .collect();
                    let dp_end = if tail.is_empty() {
                        0.0
                    } else {
                        tail.iter().sum::<f64>() / tail.len() as f64
                    };
                    return GelStep::Done(
                        kind,
                        GelResult::Above {
                            floor_pa: dp_end.max(0.0) * setup.stress_per_pa,
                            rest_s,
                            ramp_pa_s: ramp_rate(&r.dp, t - 3.0, t).0,
                        },
                    );
                }
                next(Stage::Ramp(r))
            }
        }
    }
}

/// Least-squares line `(a, b)` of `y = a + b t` through points, with the
/// residual standard deviation; `None` with fewer than two distinct times.
fn line(points: &[(f64, f64)]) -> Option<(f64, f64, f64, f64, f64)> {
    let n = points.len() as f64;
    if points.len() < 2 {
        return None;
    }
    let tm = points.iter().map(|p| p.0).sum::<f64>() / n;
    let ym = points.iter().map(|p| p.1).sum::<f64>() / n;
    let stt: f64 = points.iter().map(|p| (p.0 - tm).powi(2)).sum();
    if stt <= 0.0 {
        return None;
    }
    let b = points.iter().map(|p| (p.0 - tm) * (p.1 - ym)).sum::<f64>() / stt;
    let a = ym - b * tm;
    let sse: f64 = points.iter().map(|p| (p.1 - a - b * p.0).powi(2)).sum();
    let s = if points.len() > 2 {
        (sse / (n - 2.0)).sqrt()
    } else {
        0.0
    };
    Some((a, b, s, tm, stt))
}

/// Slope of gauge 8's Δp between `from_s` and `to_s`, Pa/s, and the count.
fn ramp_rate(dp: &[(f64, f64)], from_s: f64, to_s: f64) -> (f64, usize) {
    let pts: Vec<(f64, f64)> = dp
        .iter()
        .copied()
        .filter(|&(t, _)| t >= from_s && t <= to_s)
        .collect();
    (line(&pts).map_or(0.0, |l| l.1), pts.len())
}

/// The onset of the flow from its rise: the root of `q^(1/m)` against time.
fn onset_root(rise: &[(f64, f64)], m: f64) -> Option<f64> {
    let pts: Vec<(f64, f64)> = rise
        .iter()
        .map(|&(t, q)| (t, q.max(0.0).powf(1.0 / m)))
        .collect();
    let (a, b, ..) = line(&pts)?;
    (b > 0.0).then(|| -a / b)
}

/// The breakthrough of a ramp whose flow was detected at `td`.
fn breakthrough(r: &Ramp, td: f64, rest_s: f64, s: &GelSetup) -> GelResult {
    let start_s = secs(r.start);
    // The rise: readings from the last one still within two noise
    // deviations of zero before the detection, to the end.
    let quiet_s = r
        .flow
        .iter()
        .filter(|&&(t, q)| t < td && q <= 2.0 * s.flow_noise_m3_s)
        .map(|&(t, _)| t)
        .fold(start_s, f64::max);
    let rise: Vec<(f64, f64)> = r
        .flow
        .iter()
        .copied()
        .filter(|&(t, q)| t > quiet_s && q > 2.0 * s.flow_noise_m3_s)
        .collect();
    let central = onset_root(&rise, 2.0);
    let (t_onset, t_std) = match central {
        Some(t2) => {
            // The roots for m = 1.25 and 3.5 bound it: the bound's width
            // over √12 (a uniform distribution) is its standard uncertainty.
            let bounds: Vec<f64> = [1.25, 3.5]
                .iter()
                .filter_map(|&m| onset_root(&rise, m))
                .chain([t2])
                .collect();
            let lo = bounds.iter().copied().fold(f64::INFINITY, f64::min);
            let hi = bounds.iter().copied().fold(f64::NEG_INFINITY, f64::max);
            let spread = (hi - lo) / 12f64.sqrt();
            // Never after the detection nor before the last quiet reading's
            // predecessor in a way the data cannot support: the root lies
            // within the ramp.
            (t2.min(td), spread)
        }
        // Too few readings to fit: between the last quiet reading and the
        // detection, uniformly.
        None => (0.5 * (quiet_s + td), (td - quiet_s).max(0.0) / 12f64.sqrt()),
    };
    let delay = s.flow_delay_s;
    let t_b = (t_onset - delay).max(start_s);
    let t_std = (t_std.powi(2) + (0.5 * delay).powi(2)).sqrt();
    let (rate, _) = ramp_rate(&r.dp, td - 3.0, td);
    // Δp at the onset, off a line through gauge 8's readings around it
    // (before the detection: after it a regulator may sag under the flow).
    let near: Vec<(f64, f64)> =
        r.dp.iter()
            .copied()
            .filter(|&(t, _)| (t - t_b).abs() <= DP_FIT_HALF_S && t <= td)
            .collect();
    let (dp_pa, fit_std) = match line(&near) {
        Some((a, b, sd, tm, stt)) => {
            let n = near.len() as f64;
            (
                a + b * t_b,
                sd * (1.0 / n + (t_b - tm).powi(2) / stt).sqrt(),
            )
        }
        None => (
            r.dp.iter()
                .min_by(|x, y| (x.0 - t_b).abs().total_cmp(&(y.0 - t_b).abs()))
                .map_or(0.0, |p| p.1),
            0.0,
        ),
    };
    let dp_std = (fit_std.powi(2)
        + s.dp_zero_std_pa.powi(2)
        + (rate.abs() * t_std).powi(2)
        + (s.dp_gain_rel_std * dp_pa).powi(2))
    .sqrt();
    let gel = dp_pa * s.stress_per_pa;
    let std = ((dp_std * s.stress_per_pa).powi(2) + (s.tube_rel_std * gel).powi(2)).sqrt();
    GelResult::Measured {
        gel_pa: gel.max(0.0),
        std_pa: std,
        rest_s,
        ramp_pa_s: rate,
    }
}

/// The gel tests of one fill: the one running, those still to run, and the
/// results so far.
#[derive(Debug, Clone, Default)]
pub(crate) struct GelRun {
    current: Option<GelTest>,
    queued: VecDeque<(GelKind, f64)>,
    /// Results, in the order taken.
    pub done: Vec<(GelKind, GelResult)>,
    setup: Option<GelSetup>,
}

impl GelRun {
    /// The tests `plan` (kind, rest) with `setup`, the first starting now.
    pub(crate) fn new(plan: Vec<(GelKind, f64)>, setup: GelSetup, now: Duration) -> Self {
        let mut run = GelRun {
            current: None,
            queued: plan.into(),
            done: Vec::new(),
            setup: Some(setup),
        };
        run.start_next(now);
        run
    }

    fn start_next(&mut self, now: Duration) {
        if let (Some((kind, rest_s)), Some(setup)) = (self.queued.pop_front(), self.setup) {
            self.current = Some(GelTest::new(kind, rest_s, setup, now));
        }
    }

    /// Whether a test is running (the fill's steps wait).
    pub(crate) fn active(&self) -> bool {
        self.current.is_some()
    }

    /// Control valve 7's setpoint while a test runs.
    pub(crate) fn cv7_pa(&self) -> Option<f64> {
        self.current.as_ref().map(GelTest::cv7_pa)
    }

    /// The running test's next deadline.
    pub(crate) fn deadline(&self) -> Option<Duration> {
        self.current.as_ref().map(GelTest::deadline)
    }

    /// Feed the running test; returns a result when one finished (the next
    /// queued test then starts at `now`).
    pub(crate) fn handle(
        &mut self,
        now: Duration,
        input: GelInput,
    ) -> Option<(GelKind, GelResult)> {
        let test = self.current.take()?;
        match test.handle(now, input) {
            GelStep::Running(t) => {
                self.current = Some(t);
                None
            }
            GelStep::Done(kind, result) => {
                self.done.push((kind, result));
                self.start_next(now);
                Some((kind, result))
            }
        }
    }

    /// Put the results into `record` (its flags included).
    pub(crate) fn fill_record(&self, record: &mut CycleRecord) {
        for &(kind, result) in &self.done {
            let (value, std, floor, rest, ramp, flag) = match kind {
                GelKind::Short => (
                    &mut record.gel_10s_pa,
                    &mut record.gel_10s_std_pa,
                    &mut record.gel_10s_floor_pa,
                    &mut record.gel_10s_rest_s,
                    &mut record.gel_10s_ramp_pa_s,
                    Flag::Gel10sAboveRange,
                ),
                GelKind::Long => (
                    &mut record.gel_10min_pa,
                    &mut record.gel_10min_std_pa,
                    &mut record.gel_10min_floor_pa,
                    &mut record.gel_10min_rest_s,
                    &mut record.gel_10min_ramp_pa_s,
                    Flag::Gel10minAboveRange,
                ),
            };
            match result {
                GelResult::Measured {
                    gel_pa,
                    std_pa,
                    rest_s,
                    ramp_pa_s,
                } => {
                    *value = Some(gel_pa);
                    *std = Some(std_pa);
                    *rest = Some(rest_s);
                    *ramp = Some(ramp_pa_s);
                }
                GelResult::Above {
                    floor_pa,
                    rest_s,
                    ramp_pa_s,
                } => {
                    *floor = Some(floor_pa);
                    *rest = Some(rest_s);
                    *ramp = Some(ramp_pa_s);
                    record.flags.push(flag);
                }
                GelResult::NoStop => record.flags.push(Flag::GelFlowDidNotStop),
            }
        }
    }
}

/// When the gels were last taken, and which the next fill is due.
#[derive(Debug, Clone, Copy, Default)]
pub(crate) struct GelSchedule {
    first_fill: Option<Duration>,
    last_short: Option<Duration>,
    last_long: Option<Duration>,
}

impl GelSchedule {
    /// The tests a fill starting at `now` takes, in order (short first, as
    /// API's 10-s gel is read before the 10-min one).
    pub(crate) fn due(&mut self, cfg: &GelConfig, now: Duration) -> Vec<(GelKind, f64)> {
        let first = *self.first_fill.get_or_insert(now);
        let since =
            |last: Option<Duration>, from: Duration| secs(now.saturating_sub(last.unwrap_or(from)));
        let mut plan = Vec::new();
        if cfg.short
            && (self.last_short.is_none() || since(self.last_short, now) >= cfg.short_period_s)
        {
            plan.push((GelKind::Short, cfg.short_rest_s));
        }
        let long_after_s = match self.last_long {
            Some(_) => cfg.long_period_s,
            None => cfg.long_first_s.unwrap_or(cfg.long_period_s),
        };
        if cfg.long && since(self.last_long, first) >= long_after_s {
            plan.push((GelKind::Long, cfg.long_rest_s));
        }
        plan
    }

    /// A test of `kind` finished at `now` (with a value or a bound: a test
    /// a trip cut short stays due).
    pub(crate) fn taken(&mut self, kind: GelKind, now: Duration) {
        match kind {
            GelKind::Short => self.last_short = Some(now),
            GelKind::Long => self.last_long = Some(now),
        }
    }
}
