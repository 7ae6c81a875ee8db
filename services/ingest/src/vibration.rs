//! Vertical vibration: the standard deviation of vertical acceleration over a sliding window,
//! the figure DESIGN.md section 2 uses to compare wheel configurations and floor surfaces.

use std::collections::VecDeque;

/// A window of vertical accelerations.
#[derive(Debug, Clone)]
pub struct VibrationMonitor {
    window_ns: u64,
    samples: VecDeque<(u64, f64)>,
}

/// The figures over the current window.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Vibration {
    pub samples: usize,
    pub mean_mps2: f64,
    /// Sample standard deviation (n - 1).
    pub std_mps2: f64,
}

impl VibrationMonitor {
    /// A window of `window_s` seconds (must be positive).
    pub fn new(window_s: f64) -> Self {
        Self {
            window_ns: (window_s.max(1e-3) * 1e9) as u64,
            samples: VecDeque::new(),
        }
    }

    /// Adds the vertical acceleration measured at `stamp_ns`; returns the window's figures once
    /// it holds two samples. A sample older than the newest is refused (`None`, not added).
    pub fn push(&mut self, stamp_ns: u64, vertical_mps2: f64) -> Option<Vibration> {
        if !vertical_mps2.is_finite() || self.samples.back().is_some_and(|(t, _)| stamp_ns < *t) {
            return None;
        }
        self.samples.push_back((stamp_ns, vertical_mps2));
        while self
            .samples
            .front()
            .is_some_and(|(t, _)| stamp_ns - t > self.window_ns)
        {
            self.samples.pop_front();
        }
        let n = self.samples.len();
        if n < 2 {
            return None;
        }
        let mean = self.samples.iter().map(|(_, a)| a).sum::<f64>() / n as f64;
        let variance = self
            .samples
            .iter()
            .map(|(_, a)| (a - mean).powi(2))
            .sum::<f64>()
            / (n - 1) as f64;
        Some(Vibration {
            samples: n,
            mean_mps2: mean,
            std_mps2: variance.sqrt(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sine_of_amplitude_a_has_standard_deviation_a_over_root_two() {
        let mut monitor = VibrationMonitor::new(2.0);
        let mut last = None;
        for i in 0..1000u64 {
            let t = i as f64 * 0.01;
            last = monitor.push(
                i * 10_000_000,
                9.81 + 0.5 * (2.0 * std::f64::consts::PI * 7.0 * t).sin(),
            );
        }
        let v = last.unwrap();
        assert_eq!(v.samples, 201);
        assert!((v.std_mps2 - 0.5 / 2f64.sqrt()).abs() < 0.005, "{v:?}");
        assert!((v.mean_mps2 - 9.81).abs() < 0.01);
    }

    #[test]
    fn out_of_order_and_nan_samples_are_refused() {
        let mut monitor = VibrationMonitor::new(1.0);
        monitor.push(10, 1.0);
        assert!(monitor.push(5, 1.0).is_none());
        assert!(monitor.push(20, f64::NAN).is_none());
        assert!(monitor.push(30, 3.0).is_some());
    }
}
