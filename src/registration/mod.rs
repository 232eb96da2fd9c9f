//! Atlas → subject registration (paper "Volume Image Registration" and "MRF-Based Optimization"):
//! affine, then multi-level cubic B-spline FFD whose every cycle is a discrete MRF labelling.
//!
//! Fixed image I = subject, moving image J = atlas; a transform maps a subject point (LPS mm) to an
//! atlas point (LPS mm), so `J ∘ T` is the atlas resampled on the subject grid.

pub mod affine;
mod box_filter;
pub mod dense;
pub mod ffd;
pub mod histogram;
pub mod labels;
pub mod mrf;
pub mod outliers;
pub mod packed;
pub mod pairwise;
pub mod params;
pub mod pipeline;
pub mod refine;
mod solve;
pub mod transform;
pub mod unary;
