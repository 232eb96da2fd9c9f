//! Regular-step gradient ascent (the method of ITK's `RegularStepGradientDescentOptimizer`), on
//! scaled parameters.
//!
//! Each parameter `p_j` is divided by a scale `s_j` (mm of point motion per unit of `p_j`), so the
//! step is a length in mm of point motion. Every iteration moves by the current step length along
//! the normalised scaled gradient; when the gradient direction turns by more than 90° from the
//! previous one (the last step overshot a ridge), the step is multiplied by `relaxation`. A step whose
//! evaluation fails (too few samples overlap the moving image) is undone and the step relaxed. It
//! stops when the step falls below `min_step`, the gradient vanishes, or after `max_iterations`
//! evaluations, and returns the best point seen.

use std::sync::atomic::{AtomicBool, Ordering};

use serde::{Deserialize, Serialize};

use super::AffineError;

/// Why an optimisation stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// The step length fell below the minimum step.
    StepTooSmall,
    /// The scaled gradient norm fell below the tolerance.
    GradientTooSmall,
    /// The iteration limit was reached.
    MaxIterations,
}

/// Settings of one optimisation run.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Settings {
    pub initial_step: f64,
    pub min_step: f64,
    pub relaxation: f64,
    pub max_iterations: usize,
    pub gradient_tolerance: f64,
}

/// Result of one optimisation run.
#[derive(Debug, Clone)]
pub(crate) struct Outcome {
    pub x: Vec<f64>,
    pub value: f64,
    pub initial_value: f64,
    pub iterations: usize,
    pub stop: StopReason,
}

/// Maximise `f` from `x0`. `f` returns `Ok(None)` when the point cannot be evaluated (too little
/// overlap), else the value and its gradient; `Ok(None)` is returned when `x0` itself cannot be. `on_iteration(iteration, value)` is called after every
/// accepted step; `cancel` is checked before every evaluation.
pub(crate) fn maximize(
    x0: &[f64],
    scales: &[f64],
    settings: &Settings,
    cancel: &AtomicBool,
    mut f: impl FnMut(&[f64]) -> Result<Option<(f64, Vec<f64>)>, AffineError>,
    mut on_iteration: impl FnMut(usize, f64),
) -> Result<Option<Outcome>, AffineError> {
    if cancel.load(Ordering::Relaxed) {
        return Err(AffineError::Cancelled);
    }
    let Some((mut value, mut grad)) = f(x0)? else {
        return Ok(None);
    };
    let initial_value = value;
    let mut x = x0.to_vec();
    let (mut best_x, mut best_value) = (x.clone(), value);
    let mut step = settings.initial_step;
    let mut prev_dir: Option<Vec<f64>> = None;
    let mut iterations = 0;
    let stop = loop {
        if iterations >= settings.max_iterations {
            break StopReason::MaxIterations;
        }
        if cancel.load(Ordering::Relaxed) {
            return Err(AffineError::Cancelled);
        }
        // Gradient with respect to the scaled parameters u_j = p_j · s_j.
        let g: Vec<f64> = grad.iter().zip(scales).map(|(g, s)| g / s).collect();
        let norm = g.iter().map(|v| v * v).sum::<f64>().sqrt();
        if !(norm > settings.gradient_tolerance) {
            break StopReason::GradientTooSmall;
        }
        let dir: Vec<f64> = g.iter().map(|v| v / norm).collect();
        if let Some(prev) = &prev_dir {
            if prev.iter().zip(&dir).map(|(a, b)| a * b).sum::<f64>() < 0.0 {
                step *= settings.relaxation;
            }
        }
        if step < settings.min_step {
            break StopReason::StepTooSmall;
        }
        let trial: Vec<f64> = x.iter().zip(&dir).zip(scales).map(|((p, d), s)| p + step * d / s).collect();
        iterations += 1;
        match f(&trial)? {
            Some((v, gr)) => {
                x = trial;
                value = v;
                grad = gr;
                prev_dir = Some(dir);
                if value > best_value {
                    best_value = value;
                    best_x.clone_from(&x);
                }
                on_iteration(iterations, value);
            }
            None => step *= settings.relaxation,
        }
    };
    Ok(Some(Outcome { x: best_x, value: best_value, initial_value, iterations, stop }))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings() -> Settings {
        Settings {
            initial_step: 1.0,
            min_step: 1e-6,
            relaxation: 0.5,
            max_iterations: 500,
            gradient_tolerance: 1e-12,
        }
    }

    #[test]
    fn finds_the_maximum_of_a_scaled_quadratic() {
        // f = −((x − 3)² + 100 (y + 0.2)²): y is "rotation-like", 10× more sensitive. With scales
        // (1, 10) the problem is isotropic in the scaled variables.
        let f = |p: &[f64]| {
            let v = -((p[0] - 3.0).powi(2) + 100.0 * (p[1] + 0.2).powi(2));
            Ok(Some((v, vec![-2.0 * (p[0] - 3.0), -200.0 * (p[1] + 0.2)])))
        };
        let cancel = AtomicBool::new(false);
        let out = maximize(&[0.0, 0.0], &[1.0, 10.0], &settings(), &cancel, f, |_, _| {}).unwrap().unwrap();
        assert!((out.x[0] - 3.0).abs() < 1e-5 && (out.x[1] + 0.2).abs() < 1e-6, "{:?}", out.x);
        assert_eq!(out.stop, StopReason::StepTooSmall);
        assert!(out.value >= out.initial_value);
    }

    #[test]
    fn cancel_and_failed_start() {
        let cancel = AtomicBool::new(true);
        let f = |_: &[f64]| Ok(Some((0.0, vec![1.0])));
        assert!(matches!(
            maximize(&[0.0], &[1.0], &settings(), &cancel, f, |_, _| {}),
            Err(AffineError::Cancelled)
        ));
        let cancel = AtomicBool::new(false);
        let none = |_: &[f64]| Ok(None);
        assert!(matches!(maximize(&[0.0], &[1.0], &settings(), &cancel, none, |_, _| {}), Ok(None)));
    }
}
