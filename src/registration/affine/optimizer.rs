//! Quasi-Newton (BFGS) gradient ascent on scaled parameters, with a step-length cap and
//! backtracking.
//!
//! Each parameter `p_j` is divided by a scale `s_j` (mm of point motion per unit of `p_j`), so a
//! step is a length in mm of point motion whatever the parameter. The first step goes along the
//! normalised gradient with length `initial_step`; later steps follow the BFGS direction `H·g` (`H`
//! the inverse-Hessian estimate of −metric, started from a scaled identity), capped at
//! `initial_step` mm (a trust length). A step that does not raise the metric by the Armijo fraction
//! (1e-4 of the predicted rise), or whose evaluation fails (too few samples overlap the moving
//! image), is shortened by `backtrack` and retried. The run stops when a step shorter than
//! `min_step` mm is taken or would be needed, when the gradient vanishes, or after `max_iterations`
//! accepted steps, and returns the best point seen.
//!
//! Why not ITK's regular-step gradient descent (halve the step whenever the gradient turns by more
//! than 90°): on the coupled rotation/translation and scale/shear valleys of an affine metric it
//! halves at nearly every step and stops after ~10 steps short of the optimum (measured: 1.15 mm
//! corner error on a noise-free rigid test that BFGS solves to < 0.2 mm).

use std::sync::atomic::{AtomicBool, Ordering};

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use super::AffineError;

/// Armijo sufficient-increase fraction.
const ARMIJO: f64 = 1e-4;

/// Why an optimisation stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StopReason {
    /// Converged: the last step (or the shortest useful one) was below the minimum step length.
    StepTooSmall,
    /// The scaled gradient norm fell below the tolerance.
    GradientTooSmall,
    /// The iteration limit was reached.
    MaxIterations,
}

/// Settings of one optimisation run (lengths in mm of point motion).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Settings {
    pub initial_step: f64,
    pub min_step: f64,
    pub backtrack: f64,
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
    pub evaluations: usize,
    pub stop: StopReason,
}

/// Maximise `f` from `x0`. `f` returns `Ok(None)` when a point cannot be evaluated (too little
/// overlap), else the value and its gradient; `Ok(None)` is returned when `x0` itself cannot be.
/// `on_iteration(iteration, value)` is called after every accepted step; `cancel` is checked before
/// every evaluation.
pub(crate) fn maximize(
    x0: &[f64],
    scales: &[f64],
    settings: &Settings,
    cancel: &AtomicBool,
    mut f: impl FnMut(&[f64]) -> Result<Option<(f64, Vec<f64>)>, AffineError>,
    mut on_iteration: impl FnMut(usize, f64),
) -> Result<Option<Outcome>, AffineError> {
    let n = x0.len();
    let check = || if cancel.load(Ordering::Relaxed) { Err(AffineError::Cancelled) } else { Ok(()) };
    let to_params = |u: &DVector<f64>| -> Vec<f64> { u.iter().zip(scales).map(|(u, s)| u / s).collect() };
    // Gradient with respect to the scaled parameters u_j = p_j · s_j.
    let scaled_grad = |g: &[f64]| DVector::from_iterator(n, g.iter().zip(scales).map(|(g, s)| g / s));

    check()?;
    let mut evaluations = 1;
    let Some((mut value, g0)) = f(x0)? else {
        return Ok(None);
    };
    let initial_value = value;
    let mut u = DVector::from_iterator(n, x0.iter().zip(scales).map(|(p, s)| p * s));
    let mut g = scaled_grad(&g0);
    let mut h: Option<DMatrix<f64>> = None;
    let mut iterations = 0;
    let max_evaluations = settings.max_iterations.saturating_mul(8).max(50);
    let stop = 'outer: loop {
        if iterations >= settings.max_iterations {
            break StopReason::MaxIterations;
        }
        let gnorm = g.norm();
        if gnorm.is_nan() || gnorm <= settings.gradient_tolerance {
            break StopReason::GradientTooSmall;
        }
        let mut d = match &h {
            Some(h) => h * &g,
            None => &g * (settings.initial_step / gnorm),
        };
        let ascent = d.dot(&g);
        if ascent.is_nan() || ascent <= 0.0 {
            // Not an ascent direction (a poor curvature estimate): restart from the gradient.
            h = None;
            d = &g * (settings.initial_step / gnorm);
        }
        let dnorm = d.norm();
        if dnorm > settings.initial_step {
            d *= settings.initial_step / dnorm;
        }
        let slope = d.dot(&g);
        let mut alpha = 1.0;
        let (s, v_new, g_new) = loop {
            if alpha * d.norm() < settings.min_step {
                break 'outer StopReason::StepTooSmall;
            }
            if evaluations >= max_evaluations {
                break 'outer StopReason::MaxIterations;
            }
            check()?;
            let trial = &u + &d * alpha;
            evaluations += 1;
            if let Some((v, gr)) = f(&to_params(&trial))? {
                if v >= value + ARMIJO * alpha * slope {
                    break (&d * alpha, v, scaled_grad(&gr));
                }
            }
            alpha *= settings.backtrack;
        };
        // BFGS update of the inverse Hessian of −f: y = ∇(−f)_new − ∇(−f)_old = g − g_new.
        let y = &g - &g_new;
        let sy = s.dot(&y);
        if sy > 1e-12 * s.norm() * y.norm() {
            let hm = h.get_or_insert_with(|| DMatrix::identity(n, n) * (sy / y.dot(&y)));
            let rho = 1.0 / sy;
            let i = DMatrix::<f64>::identity(n, n);
            let a = &i - &s * y.transpose() * rho;
            *hm = &a * &*hm * a.transpose() + &s * s.transpose() * rho;
        }
        u += &s;
        value = v_new;
        g = g_new;
        iterations += 1;
        on_iteration(iterations, value);
        if s.norm() < settings.min_step {
            break StopReason::StepTooSmall;
        }
    };
    Ok(Some(Outcome { x: to_params(&u), value, initial_value, iterations, evaluations, stop }))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings() -> Settings {
        Settings {
            initial_step: 1.0,
            min_step: 1e-7,
            backtrack: 0.5,
            max_iterations: 500,
            gradient_tolerance: 1e-14,
        }
    }

    #[test]
    fn finds_the_maximum_of_a_coupled_scaled_quadratic() {
        // f = −(q(x − 3, y + 0.2)) with a narrow, rotated valley (condition number 400) and y 10×
        // more sensitive than x. Regular-step descent crawls here; BFGS is exact in ≤ a few dozen
        // steps.
        let f = |p: &[f64]| {
            let (a, b) = (p[0] - 3.0, 10.0 * (p[1] + 0.2));
            let (r, t) = ((a + b) / 2f64.sqrt(), (a - b) / 2f64.sqrt());
            let v = -(r * r + 400.0 * t * t);
            let (dr, dt) = (-2.0 * r, -800.0 * t);
            let da = (dr + dt) / 2f64.sqrt();
            let db = (dr - dt) / 2f64.sqrt();
            Ok(Some((v, vec![da, 10.0 * db])))
        };
        let cancel = AtomicBool::new(false);
        let out = maximize(&[0.0, 0.0], &[1.0, 10.0], &settings(), &cancel, f, |_, _| {}).unwrap().unwrap();
        assert!((out.x[0] - 3.0).abs() < 1e-5 && (out.x[1] + 0.2).abs() < 1e-6, "{:?}", out.x);
        assert!(out.iterations < 60, "{} iterations", out.iterations);
        assert!(out.value >= out.initial_value);
    }

    #[test]
    fn never_steps_further_than_the_trust_length() {
        // Linear f: the gradient never vanishes; every step is capped at 1 mm.
        let mut seen = Vec::new();
        let f = |p: &[f64]| {
            seen.push(p[0]);
            Ok(Some((p[0], vec![1.0])))
        };
        let cancel = AtomicBool::new(false);
        let s = Settings { max_iterations: 5, ..settings() };
        let out = maximize(&[0.0], &[1.0], &s, &cancel, f, |_, _| {}).unwrap().unwrap();
        assert_eq!(out.stop, StopReason::MaxIterations);
        assert!((out.x[0] - 5.0).abs() < 1e-12, "{:?}", out.x);
        assert!(seen.windows(2).all(|w| (w[1] - w[0]).abs() <= 1.0 + 1e-12));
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
