//! The sample's temperature over a measurement: what the tube-inlet
//! transmitter (TT26 on the Marsh station, HTT10 on the helical one) read
//! while the flow curve's points were taken, and how well that one number
//! stands for them. Pure: the caller owns the clock and the readings.
//!
//! Rheology is reported with its temperature (API RP 13B-1), and a mud's
//! viscosity moves 1–3 % per °C, so a record's temperature must say both
//! what the transmitter read and how far the sample drifted while it was
//! measured. The standard uncertainty combines three parts:
//!
//! - the transmitter's own accuracy (a configured standard uncertainty;
//!   a class-A Pt100 is ±(0.15 + 0.002 |t|) °C),
//! - the standard error of the mean of the readings,
//! - the drift across the measurement: the range the readings spanned,
//!   taken as a uniform spread (`range/√12`), since the points of the flow
//!   curve were measured at different moments within it.
//!
//! It does not model the lag between the fluid and the sensor in its well;
//! a flowline that swings faster than a few seconds is beyond it.
//!
//! [`ThermalHistory`] is the station's memory of how its mud's viscosity
//! moves with temperature: `β = d ln η/dT` fitted to its own recent records
//! (the issue-15 "coefficient the station learns from its own history").
//! With it the steps of one fill, measured at slightly different
//! temperatures while the flowline drifts, are brought to the fill's mean
//! temperature before the flow curve is fitted; without it such a fill is
//! flagged. It assumes the mud itself did not change over the history's
//! span, only its temperature; a mud treated mid-hour makes β wrong, which
//! its standard error (from the scatter about the line) shows.

/// Readings of one measurement's temperature.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TemperatureSpan {
    n: u64,
    sum_c: f64,
    sum_sq_c2: f64,
    min_c: f64,
    max_c: f64,
}

/// A measurement's temperature and its standard uncertainty.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Temperature {
    /// Mean of the readings, °C.
    pub temperature_c: f64,
    /// Standard uncertainty, °C.
    pub temperature_std_c: f64,
    /// Range the readings spanned (max − min), °C.
    pub range_c: f64,
}

impl TemperatureSpan {
    /// Add a reading (non-finite readings are not counted).
    pub fn push(&mut self, temperature_c: f64) {
        if !temperature_c.is_finite() {
            return;
        }
        if self.n == 0 {
            self.min_c = temperature_c;
            self.max_c = temperature_c;
        }
        self.n += 1;
        self.sum_c += temperature_c;
        self.sum_sq_c2 += temperature_c * temperature_c;
        self.min_c = self.min_c.min(temperature_c);
        self.max_c = self.max_c.max(temperature_c);
    }

    /// Number of readings.
    pub fn count(&self) -> u64 {
        self.n
    }

    /// The temperature of the span, with `accuracy_std_c` the
    /// transmitter's standard uncertainty; `None` with no reading.
    pub fn summary(&self, accuracy_std_c: f64) -> Option<Temperature> {
        if self.n == 0 {
            return None;
        }
        let n = self.n as f64;
        let mean = self.sum_c / n;
        let var = if self.n > 1 {
            ((self.sum_sq_c2 - n * mean * mean) / (n - 1.0)).max(0.0)
        } else {
            0.0
        };
        let range = self.max_c - self.min_c;
        let std = (accuracy_std_c.max(0.0).powi(2) + var / n + range * range / 12.0).sqrt();
        Some(Temperature {
            temperature_c: mean,
            temperature_std_c: std,
            range_c: range,
        })
    }
}

/// The flowline's temperature over a fill as a straight line in time:
/// each step's temperature read off it at the step's middle, so that a
/// step's few transmitter readings (their noise a few hundredths of a
/// degree) do not become noise in its correction.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct TemperatureTrend {
    n: f64,
    t0_s: Option<f64>,
    st: f64,
    sy: f64,
    stt: f64,
    sty: f64,
}

impl TemperatureTrend {
    /// Add a reading at `t_s` (non-finite readings are not counted).
    pub fn push(&mut self, t_s: f64, temperature_c: f64) {
        if !(t_s.is_finite() && temperature_c.is_finite()) {
            return;
        }
        let t0 = *self.t0_s.get_or_insert(t_s);
        let t = t_s - t0;
        self.n += 1.0;
        self.st += t;
        self.sy += temperature_c;
        self.stt += t * t;
        self.sty += t * temperature_c;
    }

    /// The line's temperature at `t_s`; the readings' mean when they span
    /// no time; `None` without readings.
    pub fn at(&self, t_s: f64) -> Option<f64> {
        let t0 = self.t0_s?;
        let n = self.n;
        let (tm, ym) = (self.st / n, self.sy / n);
        let var = self.stt / n - tm * tm;
        if n < 3.0 || var <= 1e-12 {
            return Some(ym);
        }
        let slope = (self.sty / n - tm * ym) / var;
        Some(ym + slope * (t_s - t0 - tm))
    }
}

/// How many records [`ThermalHistory`] remembers.
pub const HISTORY_RECORDS: usize = 12;
/// The span of temperature the history must cover before it names a
/// coefficient, °C: below it the records' scatter swamps the slope.
pub const HISTORY_MIN_SPAN_C: f64 = 1.5;
/// Records the history needs before it names a coefficient.
pub const HISTORY_MIN_RECORDS: usize = 4;

/// The station's recent `(temperature, ln η)` pairs and the coefficient
/// `β = d ln η/dT` they give.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ThermalHistory {
    /// `(temperature_c, ln viscosity, σ of ln viscosity)`, oldest first.
    points: std::collections::VecDeque<(f64, f64, f64)>,
}

/// A learned temperature coefficient.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Coefficient {
    /// `β = d ln η/dT`, 1/°C (negative: the mud thins as it warms).
    pub per_c: f64,
    /// Its standard error, 1/°C.
    pub std_per_c: f64,
}

impl ThermalHistory {
    /// Remember a record's viscosity at its temperature (both at the
    /// record's reference shear rate; non-positive or non-finite values are
    /// not remembered).
    pub fn push(&mut self, temperature_c: f64, viscosity_pa_s: f64, viscosity_std_pa_s: f64) {
        if !(temperature_c.is_finite() && viscosity_pa_s > 0.0 && viscosity_pa_s.is_finite()) {
            return;
        }
        let rel = (viscosity_std_pa_s / viscosity_pa_s).abs();
        let rel = if rel.is_finite() { rel.max(1e-4) } else { 1e-4 };
        if self.points.len() == HISTORY_RECORDS {
            self.points.pop_front();
        }
        self.points
            .push_back((temperature_c, viscosity_pa_s.ln(), rel));
    }

    /// The coefficient, once the history spans [`HISTORY_MIN_SPAN_C`] with
    /// [`HISTORY_MIN_RECORDS`] records: weighted least squares of `ln η` on
    /// `T`, its standard error the larger of the stated one and the one the
    /// scatter about the line gives.
    pub fn coefficient(&self) -> Option<Coefficient> {
        let n = self.points.len();
        if n < HISTORY_MIN_RECORDS {
            return None;
        }
        let (lo, hi) = self
            .points
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
                (lo.min(p.0), hi.max(p.0))
            });
        if hi - lo < HISTORY_MIN_SPAN_C {
            return None;
        }
        let (mut sw, mut st, mut sy) = (0.0, 0.0, 0.0);
        for &(t, y, s) in &self.points {
            let w = 1.0 / (s * s);
            sw += w;
            st += w * t;
            sy += w * y;
        }
        let (tm, ym) = (st / sw, sy / sw);
        let (mut stt, mut sty) = (0.0, 0.0);
        for &(t, y, s) in &self.points {
            let w = 1.0 / (s * s);
            stt += w * (t - tm) * (t - tm);
            sty += w * (t - tm) * (y - ym);
        }
        if stt <= 0.0 {
            return None;
        }
        let beta = sty / stt;
        let chi2: f64 = self
            .points
            .iter()
            .map(|&(t, y, s)| ((y - ym - beta * (t - tm)) / s).powi(2))
            .sum();
        let scale = (chi2 / (n - 2) as f64).max(1.0);
        let std = (scale / stt).sqrt();
        (beta.is_finite() && std.is_finite()).then_some(Coefficient {
            per_c: beta,
            std_per_c: std,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_trend_reads_a_drift_through_its_noise() {
        let mut tr = TemperatureTrend::default();
        assert_eq!(tr.at(0.0), None);
        // 0.0056 °C/s (20 °C an hour) with ±0.05 °C alternating noise.
        for i in 0..120 {
            let t = 100.0 + 0.5 * i as f64;
            let noise = if i % 2 == 0 { 0.05 } else { -0.05 };
            tr.push(t, 30.0 + 0.0056 * (t - 100.0) + noise);
        }
        for t in [110.0, 130.0, 155.0] {
            let want = 30.0 + 0.0056 * (t - 100.0);
            assert!((tr.at(t).unwrap() - want).abs() < 0.005, "{t}");
        }
        let mut one = TemperatureTrend::default();
        one.push(5.0, 41.0);
        assert_eq!(one.at(99.0), Some(41.0));
    }

    #[test]
    fn the_history_learns_an_arrhenius_slope_and_no_slope_from_a_steady_flowline() {
        // ln η falls 3 %/°C from 30 to 36 °C, each value ±0.2 %.
        let mut h = ThermalHistory::default();
        for i in 0..3 {
            h.push(30.0 + i as f64, 0.02 * (-0.03 * i as f64).exp(), 4e-5);
        }
        assert_eq!(h.coefficient(), None, "three records are too few");
        for i in 3..7 {
            h.push(30.0 + i as f64, 0.02 * (-0.03 * i as f64).exp(), 4e-5);
        }
        let c = h.coefficient().unwrap();
        assert!((c.per_c + 0.03).abs() < 1e-9 && c.std_per_c < 1e-3, "{c:?}");
        // A steady flowline gives no coefficient: its span is nothing.
        let mut h = ThermalHistory::default();
        for i in 0..10 {
            h.push(40.0 + 0.01 * i as f64, 0.02, 4e-5);
        }
        assert_eq!(h.coefficient(), None);
        // Scatter about the line widens the standard error.
        let mut h = ThermalHistory::default();
        for i in 0..8 {
            let wobble = if i % 2 == 0 { 1.01 } else { 0.99 };
            h.push(30.0 + i as f64, 0.02 * wobble, 4e-5);
        }
        let c = h.coefficient().unwrap();
        assert!(c.std_per_c > 1e-3, "{c:?}");
        // It forgets: only the last HISTORY_RECORDS count.
        for i in 0..HISTORY_RECORDS {
            h.push(50.0 + i as f64, 0.01, 1e-5);
        }
        assert!(h.coefficient().unwrap().per_c.abs() < 1e-9);
    }

    #[test]
    fn no_reading_gives_no_temperature() {
        assert_eq!(TemperatureSpan::default().summary(0.15), None);
    }

    #[test]
    fn a_steady_sample_is_as_good_as_its_transmitter() {
        let mut s = TemperatureSpan::default();
        for _ in 0..100 {
            s.push(49.0);
        }
        let t = s.summary(0.15).unwrap();
        assert_eq!(t.temperature_c, 49.0);
        assert!((t.temperature_std_c - 0.15).abs() < 1e-9);
        assert_eq!(t.range_c, 0.0);
    }

    #[test]
    fn a_drift_widens_the_uncertainty_to_cover_it() {
        // 30.0 → 31.0 °C in even steps: the mean is 30.5, and the drift
        // (1 °C, uniform) adds 1/√12 = 0.29 °C.
        let mut s = TemperatureSpan::default();
        for i in 0..=100 {
            s.push(30.0 + i as f64 / 100.0);
        }
        s.push(f64::NAN);
        let t = s.summary(0.1).unwrap();
        assert_eq!(s.count(), 101);
        assert!((t.temperature_c - 30.5).abs() < 1e-9);
        assert!((t.range_c - 1.0).abs() < 1e-12);
        let sem2 = (1.0f64 / 12.0) * (102.0 / 100.0) / 101.0;
        let want = (0.01 + sem2 + 1.0 / 12.0).sqrt();
        assert!((t.temperature_std_c - want).abs() < 2e-3, "{t:?}");
        // Every reading lies within 2σ of the mean.
        assert!(0.5 <= 2.0 * t.temperature_std_c);
    }
}
