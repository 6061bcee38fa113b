//! Steadiness: telling the steady part of a signal from a transient, and the
//! statistics of the steady part. Pure; time is the caller's.
//!
//! A [`SteadyWindow`] holds the last `W` seconds of one signal and fits a line
//! to them. The window is steady when the drift the line makes across it is
//! within `rel_tol · |mean| + abs_tol`, or within twice its own standard
//! error (so noise alone never reads as a transient). A setpoint change or a
//! valve move shows as a drift and is excluded however long it lasts, which a
//! fixed delay could not promise.

use std::collections::VecDeque;

/// Running mean and variance of samples, with the lag-1 autocorrelation used to
/// turn the sample count into an effective count for the standard error.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Stats {
    n: u64,
    mean: f64,
    m2: f64,
    prev: Option<f64>,
    lag_sum: f64,
    first: f64,
}

impl Stats {
    /// Add a sample.
    pub fn push(&mut self, x: f64) {
        if self.n == 0 {
            self.first = x;
        }
        self.n += 1;
        let d = x - self.mean;
        self.mean += d / self.n as f64;
        self.m2 += d * (x - self.mean);
        // Lag-1 products, centred on the first sample to keep them small.
        if let Some(p) = self.prev {
            self.lag_sum += (p - self.first) * (x - self.first);
        }
        self.prev = Some(x);
    }

    /// Number of samples.
    pub fn count(&self) -> u64 {
        self.n
    }

    /// Mean (0 with no samples).
    pub fn mean(&self) -> f64 {
        self.mean
    }

    /// Sample standard deviation.
    pub fn std(&self) -> f64 {
        if self.n < 2 {
            0.0
        } else {
            (self.m2 / (self.n - 1) as f64).sqrt()
        }
    }

    /// Lag-1 autocorrelation estimate, clamped to `[0, 0.95]` (negative values
    /// are taken as white noise).
    pub fn lag1(&self) -> f64 {
        if self.n < 3 || self.m2 <= 0.0 {
            return 0.0;
        }
        let n = self.n as f64;
        // With y = x − first and c = mean − first: Σ (y_i − c)(y_{i+1} − c)
        //   = Σ y_i y_{i+1} − c (2 n c − y_n) + (n − 1) c², since y_1 = 0.
        let c = self.mean - self.first;
        let y_last = self.prev.unwrap_or(self.first) - self.first;
        let cov = self.lag_sum - c * (2.0 * n * c - y_last) + (n - 1.0) * c * c;
        let r = cov / self.m2;
        if r.is_finite() {
            r.clamp(0.0, 0.95)
        } else {
            0.0
        }
    }

    /// Standard error of the mean of a signal quantised to `resolution`:
    /// [`Stats::std_of_mean`] plus the rounding error that averaging cannot
    /// remove when the noise is too small to dither it (a reading that never
    /// leaves one count is off by up to half a count, `resolution/√12`
    /// standard), fading out as the sample scatter dithers it.
    pub fn std_of_mean_quantised(&self, resolution: f64) -> f64 {
        let sem = self.std_of_mean();
        if resolution.is_nan() || resolution <= 0.0 {
            return sem;
        }
        // Widrow: Gaussian noise of standard deviation σ leaves a rounding
        // bias of the mean of order Δ·exp(−2π²σ²/Δ²) (the first term of the
        // quantiser's characteristic function): Δ/√12 undithered, 0.2 % of
        // Δ at σ = Δ/2.
        let x = self.std() / resolution;
        let bias = resolution / 12f64.sqrt() * (-2.0 * std::f64::consts::PI.powi(2) * x * x).exp();
        (sem * sem + bias * bias).sqrt()
    }

    /// Standard error of the mean, with the effective sample count
    /// `N (1 − r)/(1 + r)` for correlated samples.
    pub fn std_of_mean(&self) -> f64 {
        if self.n < 2 {
            return 0.0;
        }
        let r = self.lag1();
        let n_eff = (self.n as f64 * (1.0 - r) / (1.0 + r)).max(1.0);
        self.std() / n_eff.sqrt()
    }
}

/// Sliding window over one signal with a line fit.
#[derive(Debug, Clone)]
pub struct SteadyWindow {
    window_s: f64,
    samples: VecDeque<(f64, f64)>,
}

impl SteadyWindow {
    /// A window `window_s` long.
    pub fn new(window_s: f64) -> Self {
        SteadyWindow {
            window_s,
            samples: VecDeque::with_capacity(64),
        }
    }

    /// Add a sample at time `t_s` (seconds, any epoch, non-decreasing).
    pub fn push(&mut self, t_s: f64, value: f64) {
        if let Some(&(last, _)) = self.samples.back() {
            if t_s < last {
                // Out-of-order sample: the window restarts rather than lie.
                self.samples.clear();
            }
        }
        self.samples.push_back((t_s, value));
        while let Some(&(t0, _)) = self.samples.front() {
            if t_s - t0 > self.window_s {
                self.samples.pop_front();
            } else {
                break;
            }
        }
    }

    /// Forget everything.
    pub fn clear(&mut self) {
        self.samples.clear();
    }

    /// The samples in the window.
    pub fn samples(&self) -> impl Iterator<Item = &(f64, f64)> {
        self.samples.iter()
    }

    /// Time of the oldest sample.
    pub fn start_s(&self) -> Option<f64> {
        self.samples.front().map(|s| s.0)
    }

    /// Line fit of the window: `(mean, slope per second, standard error of the
    /// slope, span in seconds)`; `None` with fewer than five samples.
    pub fn trend(&self) -> Option<(f64, f64, f64, f64)> {
        let n = self.samples.len();
        if n < 5 {
            return None;
        }
        let (t0, t1) = (self.samples[0].0, self.samples[n - 1].0);
        let nf = n as f64;
        let (mut st, mut sv) = (0.0, 0.0);
        for &(t, v) in &self.samples {
            st += t - t0;
            sv += v;
        }
        let (tm, vm) = (st / nf, sv / nf);
        let (mut stt, mut stv) = (0.0, 0.0);
        for &(t, v) in &self.samples {
            let dt = t - t0 - tm;
            stt += dt * dt;
            stv += dt * (v - vm);
        }
        if stt <= 0.0 {
            return None;
        }
        let slope = stv / stt;
        let mut sse = 0.0;
        for &(t, v) in &self.samples {
            let r = v - vm - slope * (t - t0 - tm);
            sse += r * r;
        }
        let sigma = (sse / (nf - 2.0)).sqrt();
        Some((vm, slope, sigma / stt.sqrt(), t1 - t0))
    }

    /// Whether the window is full and its drift is within tolerance.
    pub fn is_steady(&self, rel_tol: f64, abs_tol: f64) -> bool {
        let Some((mean, slope, slope_se, span)) = self.trend() else {
            return false;
        };
        // Full enough: the span covers 90 % of the window.
        if span < 0.9 * self.window_s {
            return false;
        }
        let drift = (slope * span).abs();
        drift <= rel_tol * mean.abs() + abs_tol || drift <= 2.0 * slope_se * span
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_reading_stuck_on_one_count_keeps_its_rounding_error() {
        let mut st = Stats::default();
        for _ in 0..100 {
            st.push(1e-8);
        }
        assert_eq!(st.std_of_mean(), 0.0);
        let q = st.std_of_mean_quantised(1e-8);
        assert!((q - 1e-8 / 12f64.sqrt()).abs() < 1e-15, "{q}");
        // Noise of several counts dithers the rounding away.
        let mut noisy = Stats::default();
        for i in 0..100 {
            noisy.push(1e-8 * (i % 7) as f64);
        }
        let q = noisy.std_of_mean_quantised(1e-8);
        assert!(q / noisy.std_of_mean() - 1.0 < 1e-12, "{q}");
    }

    #[test]
    fn stats_match_closed_forms() {
        let mut s = Stats::default();
        for x in [1.0, 2.0, 3.0, 4.0] {
            s.push(x);
        }
        assert_eq!(s.count(), 4);
        assert!((s.mean() - 2.5).abs() < 1e-12);
        assert!((s.std() - (5.0f64 / 3.0).sqrt()).abs() < 1e-12);
    }

    #[test]
    fn correlated_samples_widen_the_standard_error() {
        let (mut white, mut red) = (Stats::default(), Stats::default());
        let mut y = 0.0;
        let mut state = 1u64;
        for _ in 0..5000 {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let u = (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
            white.push(u);
            y = 0.9 * y + u;
            red.push(y);
        }
        assert!(white.lag1() < 0.05);
        assert!(red.lag1() > 0.8);
        // For an AR(1) with r = 0.9 the effective count is ~19x smaller.
        let ratio = red.std_of_mean() / (red.std() / (5000f64).sqrt());
        assert!(ratio > 3.5 && ratio < 5.5, "{ratio}");
    }

    #[test]
    fn a_ramp_is_not_steady_and_noise_is() {
        let mut w = SteadyWindow::new(2.0);
        for i in 0..=20 {
            w.push(i as f64 * 0.1, 1000.0 + i as f64 * 1.0);
        }
        assert!(
            !w.is_steady(2e-3, 0.0),
            "20 Pa over 2 s on 1000 Pa is a transient"
        );
        let mut w = SteadyWindow::new(2.0);
        for i in 0..=20 {
            w.push(i as f64 * 0.1, 1000.0 + if i % 2 == 0 { 5.0 } else { -5.0 });
        }
        assert!(w.is_steady(2e-3, 0.0));
        // An exponential settling: steady only once the tail is small.
        let mut w = SteadyWindow::new(2.0);
        let mut first_steady = None;
        for i in 0..200 {
            let t = i as f64 * 0.1;
            w.push(t, 40_000.0 - 20_000.0 * (-t / 0.5).exp());
            if first_steady.is_none() && w.is_steady(2e-3, 0.0) {
                first_steady = Some(t);
            }
        }
        let t = first_steady.expect("settles");
        assert!(t > 3.0 && t < 6.0, "{t}");
    }
}
