//! The registration loop: affine, then for every stage, level and cycle — warp the atlas through the
//! current transform, compute the unary potentials, project the current displacement (R), label the
//! control grid, and append the cycle's elementary B-spline transform (paper Eqs. 4, 7–12).
//!
//! The transform's truth is its list of parts ([`Transform`]); the dense displacement kept on each
//! level's working grid is only a cache, rebuilt exactly from the parts at the start of every level.

use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::affine::{register_affine, AffineError, AffineResult};
use super::ffd::{BSplineFfd, ControlGrid};
use super::labels::{LabelError, LabelSet};
use super::outliers;
use super::params::{FfdStageParams, RegistrationParams};
use super::refine::{refine_level, RefineCriterion, RefineInput};
use super::transform::{DenseTransform, Transform};
use super::unary::{unary_costs, Similarity, Tents, UnaryInput};
use crate::volume::normalize::{normalize_percentiles, NormalizeError, NormalizeParams};
use crate::volume::pyramid::downsample;
use crate::volume::{Geometry, Volume};

/// Which image of a run an error is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageRole {
    /// The subject (fixed image).
    Subject,
    /// The atlas (moving image).
    Atlas,
}

impl std::fmt::Display for ImageRole {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            ImageRole::Subject => "subject",
            ImageRole::Atlas => "atlas",
        })
    }
}

/// Errors of a registration run.
#[derive(Debug, thiserror::Error)]
pub enum RegistrationError {
    /// The parameters are invalid (the message names the field).
    #[error("invalid registration parameters: {0}")]
    Params(String),
    /// The run was cancelled through its cancel flag.
    #[error("registration cancelled")]
    Cancelled,
    /// The subject grid's axes are not orthogonal.
    #[error("the subject grid is sheared (non-orthogonal axes); resample it onto an orthogonal grid first")]
    ShearedSubject,
    /// An image has no intensity range to normalise.
    #[error("the {0} image {1}")]
    Intensities(ImageRole, Normalization),
    /// The affine stage failed.
    #[error("affine stage: {0}")]
    Affine(#[source] AffineError),
    /// A level's image pyramid could not be built.
    #[error("image pyramid: {0}")]
    Pyramid(#[from] crate::volume::pyramid::PyramidError),
    /// A cycle's label set could not be built.
    #[error(transparent)]
    Labels(#[from] LabelError),
    /// The control grid has more points than a labelling can index.
    #[error("control grid of {0:?} points is too large")]
    GridTooLarge([usize; 3]),
    /// The regulariser could not be built.
    #[error("MRF pairwise term: {0}")]
    Pairwise(#[from] super::pairwise::PairwiseError),
    /// The MRF problem or its solver rejected the cycle's costs.
    #[error("MRF: {0}")]
    Mrf(#[from] super::mrf::MrfError),
}

/// Why an image cannot be normalised.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum Normalization {
    /// Every voxel is NaN or infinite.
    #[error("has no finite voxel values")]
    NoFiniteValues,
    /// The robust percentiles coincide.
    #[error("is constant between its robust percentiles")]
    Constant,
}

/// Where a run is: reported to the progress sink.
#[derive(Debug, Clone, Serialize)]
pub struct ProgressStep {
    /// `normalize`, `affine` or `ffd`.
    pub stage: &'static str,
    /// Non-rigid stage index (0-based).
    pub ffd_stage: usize,
    /// Grid level within the stage (0-based).
    pub level: usize,
    /// Cycle within the level (0-based).
    pub cycle: usize,
    /// Overall fraction done, 0..1.
    pub fraction: f64,
}

/// What one cycle did (recorded in `registration.json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CycleReport {
    /// Non-rigid stage index.
    pub ffd_stage: usize,
    /// Level within the stage.
    pub level: usize,
    /// Cycle within the level.
    pub cycle: usize,
    /// Control spacing δ (mm).
    pub spacing_mm: f64,
    /// Maximum label displacement (mm).
    pub max_displacement_mm: f64,
    /// Control points labelled.
    pub control_points: usize,
    /// Working grid shape.
    pub working_shape: [usize; 3],
    /// MRF energy of the all-zero labelling.
    pub energy_zero: f64,
    /// MRF energy of the labelling found.
    pub energy: f64,
    /// Lower bound on the MRF energy, where the solver gives one.
    pub lower_bound: Option<f64>,
    /// Solver used.
    pub solver: String,
    /// Seconds spent on the unary potentials.
    pub unary_seconds: f64,
    /// Seconds spent labelling.
    pub solver_seconds: f64,
    /// Seconds for the whole cycle.
    pub seconds: f64,
    /// Mean per-voxel cost (SSD for SSD, else SAD, on normalised intensities) over the working grid
    /// before the cycle.
    pub similarity_before: f64,
    /// Fraction of the working grid's voxels left out of the data term as outliers
    /// ([`super::outliers`]); 0 when the level looks for none.
    #[serde(default)]
    pub outlier_fraction: f64,
}

/// The result of a run.
#[derive(Debug, Clone)]
pub struct Registration {
    /// Subject → atlas transform (LPS mm).
    pub transform: Transform,
    /// Per-cycle reports.
    pub cycles: Vec<CycleReport>,
    /// Seconds per stage (`normalize`, `affine`, `ffd`).
    pub timings: Vec<(String, f64)>,
    /// What the affine stage did, when it ran.
    pub affine: Option<AffineResult>,
}

impl Registration {
    /// `T` on every voxel of `g` from the exact transform (see [`super::dense`]), and the largest
    /// difference (mm) from the exact `T` at up to `checks` voxels spread over the grid.
    pub fn dense_on(&self, g: &Geometry, checks: usize) -> (DenseTransform, super::dense::DenseReport) {
        super::dense::dense_with_report(&self.transform, g, checks)
    }
}

/// Labelling of one cycle's MRF: the labels and the solver's figures.
pub struct Labelling {
    /// One label index per control point.
    pub labels: Vec<u16>,
    /// Energy of all-zero labels.
    pub energy_zero: f64,
    /// Energy found.
    pub energy: f64,
    /// Lower bound, if known.
    pub lower_bound: Option<f64>,
    /// Solver name.
    pub solver: String,
}

/// Run the whole registration of `atlas` (moving, J) onto `subject` (fixed, I).
pub fn register(
    subject: &Volume,
    atlas: &Volume,
    params: &RegistrationParams,
    progress: &(dyn Fn(&ProgressStep) + Sync),
    cancel: &AtomicBool,
) -> Result<Registration, RegistrationError> {
    register_region(subject, atlas, None, params, progress, cancel)
}

/// An axis-aligned box in the atlas' world frame (LPS mm): the atlas' region of interest, e.g. its
/// mesh's bounding box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AtlasRegion {
    /// Lower corner (mm).
    pub lo: [f64; 3],
    /// Upper corner (mm).
    pub hi: [f64; 3],
}

/// [`register`] with the atlas' region of interest: with `params.roi_margin_mm` set, the non-rigid
/// stages run on the part of the subject that `region`, widened by the margin, covers after the
/// affine stage.
pub fn register_region(
    subject: &Volume,
    atlas: &Volume,
    region: Option<AtlasRegion>,
    params: &RegistrationParams,
    progress: &(dyn Fn(&ProgressStep) + Sync),
    cancel: &AtomicBool,
) -> Result<Registration, RegistrationError> {
    params.validate().map_err(RegistrationError::Params)?;
    if !subject.geometry.is_orthonormal() {
        return Err(RegistrationError::ShearedSubject);
    }
    let mut timings = Vec::new();
    let t0 = Instant::now();
    progress(&ProgressStep { stage: "normalize", ffd_stage: 0, level: 0, cycle: 0, fraction: 0.0 });
    let fixed = normalized(subject, &params.normalization, ImageRole::Subject)?;
    let moving = normalized(atlas, &params.normalization, ImageRole::Atlas)?;
    timings.push(("normalize".to_string(), t0.elapsed().as_secs_f64()));

    let t1 = Instant::now();
    progress(&ProgressStep { stage: "affine", ffd_stage: 0, level: 0, cycle: 0, fraction: 0.02 });
    let mut transform = Transform::identity();
    let mut affine = None;
    if let Some(ap) = &params.affine {
        let report = |step: &str, f: f64| {
            let _ = step;
            progress(&ProgressStep {
                stage: "affine",
                ffd_stage: 0,
                level: 0,
                cycle: 0,
                fraction: 0.02 + 0.03 * f,
            });
        };
        let r = register_affine(subject, atlas, ap, &report, cancel).map_err(|e| match e {
            AffineError::Cancelled => RegistrationError::Cancelled,
            e => RegistrationError::Affine(e),
        })?;
        transform = Transform::from_affine(r.transform.matrix4());
        affine = Some(r);
    }
    timings.push(("affine".to_string(), t1.elapsed().as_secs_f64()));
    let fixed = match (region, params.roi_margin_mm) {
        (Some(r), Some(m)) => crop_to_region(fixed, &transform, r, m),
        _ => fixed,
    };

    let t2 = Instant::now();
    let total_cycles: usize = params.stages.iter().map(|s| s.levels * s.cycles).sum();
    let mut done = 0usize;
    let mut cycles = Vec::new();
    for (si, stage) in params.stages.iter().enumerate() {
        for level in 0..stage.levels {
            let delta = stage.spacing_at(level);
            // Both images smoothed and resampled to the level's working spacing (mm, per axis; axes
            // already coarser are kept), so every sample is anti-aliased at the level's scale.
            let target = (delta * stage.image_spacing_fraction).min(stage.max_image_spacing_mm);
            let level_images = |v: &Volume| downsample(v, [target; 3]);
            let (fixed_l, moving_l) = (level_images(&fixed)?, level_images(&moving)?);
            let work = fixed_l.geometry.clone();
            let grid = ControlGrid::covering(&fixed.geometry, delta);
            let tents = Tents::new(&work, &grid);
            let weight_sums = tents.weight_sums();
            // The 6-neighbour control grid in the solvers' canonical order (so they can sweep lines).
            let edges =
                super::mrf::grid_edges(grid.dims).ok_or(RegistrationError::GridTooLarge(grid.dims))?;
            let mut disp = level_cache(&transform, &work);
            // The atlas warped by the transform so far: the first cycle's, and what the outliers are
            // found from.
            let mut level_start = warp(&moving_l, &transform, &work, &disp);
            let outliers = stage
                .outliers
                .applies_at(level)
                .then(|| outliers::find(&work, fixed_l.as_slice(), &level_start, &stage.outliers));
            let outlier_fraction = outliers.as_ref().map_or(0.0, |o| o.fraction);
            let refine_iterations = stage.refine.iterations_at(level + 1 == stage.levels);
            // The atlas through the transform before the level's last cycle, kept for the refinement
            // of that cycle's transform (below).
            let mut before_last = Vec::new();
            for cycle in 0..stage.cycles {
                if cancel.load(Ordering::Relaxed) {
                    return Err(RegistrationError::Cancelled);
                }
                progress(&ProgressStep {
                    stage: "ffd",
                    ffd_stage: si,
                    level,
                    cycle,
                    fraction: 0.05 + 0.95 * done as f64 / total_cycles.max(1) as f64,
                });
                let tc = Instant::now();
                let max_d = stage.max_displacement(delta, cycle);
                let label_set = LabelSet::along_axes(stage.steps, max_d, work.direction)?;
                let labels = label_set.vectors();
                let warped = if cycle == 0 {
                    std::mem::take(&mut level_start)
                } else {
                    warp(&moving_l, &transform, &work, &disp)
                };
                let similarity_before = mean_cost(&fixed_l, &warped, stage);
                let tu = Instant::now();
                let unary = unary_costs(&UnaryInput {
                    geometry: &work,
                    fixed: fixed_l.as_slice(),
                    warped: &warped,
                    grid: &grid,
                    tents: &tents,
                    weight_sums: &weight_sums,
                    labels,
                    similarity: stage.similarity,
                    weights: outliers.as_ref().map(|o| o.weights.as_slice()),
                });
                let unary_seconds = tu.elapsed().as_secs_f64();
                let r = tents.project_displacement(&disp, &weight_sums);
                let edge_offsets: Vec<[f64; 3]> = edges
                    .iter()
                    .map(|e| {
                        let (a, b) = (r[e[0] as usize], r[e[1] as usize]);
                        [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
                    })
                    .collect();
                let ts = Instant::now();
                let lab = super::solve::label(
                    &unary,
                    &edges,
                    &edge_offsets,
                    labels,
                    stage.lambda_at(level),
                    grid.dims,
                    &params.solver,
                )?;
                let solver_seconds = ts.elapsed().as_secs_f64();
                let ffd = BSplineFfd {
                    grid: grid.clone(),
                    coefficients: lab.labels.iter().map(|&l| labels[l as usize]).collect(),
                };
                if refine_iterations > 0 && cycle + 1 == stage.cycles {
                    // Refined below, in place: no cache after it (the next level rebuilds its own
                    // from the parts).
                    before_last = warped;
                } else {
                    disp = compose_cache(&ffd, &work, &disp, &transform);
                }
                transform.elementary.push(ffd);
                cycles.push(CycleReport {
                    ffd_stage: si,
                    level,
                    cycle,
                    spacing_mm: delta,
                    max_displacement_mm: max_d,
                    control_points: grid.len(),
                    working_shape: work.shape,
                    energy_zero: lab.energy_zero,
                    energy: lab.energy,
                    lower_bound: lab.lower_bound,
                    solver: lab.solver,
                    unary_seconds,
                    solver_seconds,
                    seconds: tc.elapsed().as_secs_f64(),
                    similarity_before,
                    outlier_fraction,
                });
                done += 1;
            }
            // The level's last labelled transform refined in place (its control displacements the
            // starting point, see [`super::refine`]): one elementary transform fewer per level for
            // every later evaluation of the transform than a refinement of its own.
            let last = transform.elementary.last_mut().filter(|_| refine_iterations > 0);
            if let Some(last) = last {
                let tc = Instant::now();
                let criterion = match stage.similarity {
                    Similarity::Sad | Similarity::Ssd => RefineCriterion::Ssd,
                    Similarity::Ncc | Similarity::Mi => RefineCriterion::Lncc,
                };
                let input = RefineInput {
                    geometry: &work,
                    fixed: fixed_l.as_slice(),
                    warped: &before_last,
                    grid: &grid,
                    criterion,
                    start: &last.coefficients,
                };
                if let Some((ffd, rep)) = refine_level(&input, &stage.refine, refine_iterations) {
                    *last = ffd;
                    cycles.push(CycleReport {
                        ffd_stage: si,
                        level,
                        cycle: stage.cycles,
                        spacing_mm: delta,
                        max_displacement_mm: rep.max_displacement_mm,
                        control_points: grid.len(),
                        working_shape: work.shape,
                        energy_zero: rep.cost_before,
                        energy: rep.cost_after,
                        lower_bound: None,
                        solver: format!(
                            "continuous refinement of cycle {} ({} steps)",
                            stage.cycles - 1,
                            rep.accepted
                        ),
                        unary_seconds: 0.0,
                        solver_seconds: tc.elapsed().as_secs_f64(),
                        seconds: tc.elapsed().as_secs_f64(),
                        similarity_before: mean_cost(&fixed_l, &before_last, stage),
                        outlier_fraction,
                    });
                }
            }
        }
    }
    timings.push(("ffd".to_string(), t2.elapsed().as_secs_f64()));
    progress(&ProgressStep {
        stage: "ffd",
        ffd_stage: params.stages.len(),
        level: 0,
        cycle: 0,
        fraction: 1.0,
    });
    Ok(Registration { transform, cycles, timings, affine })
}

/// The part of `fixed` whose voxels map (through the affine `t`) into `region` widened by `margin`
/// mm: the subject-space bounding box of the widened region's corners, in whole voxels; the whole
/// image when the box misses it. Takes the image, so the whole one is freed once cropped.
fn crop_to_region(fixed: Volume, t: &Transform, region: AtlasRegion, margin: f64) -> Volume {
    let Some(inv) = t.affine_matrix().try_inverse() else {
        return fixed;
    };
    let g = &fixed.geometry;
    let to_idx = g.world_to_index_map();
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for c in 0..8 {
        let y =
            [0, 1, 2].map(|a| if c >> a & 1 == 0 { region.lo[a] - margin } else { region.hi[a] + margin });
        let x = inv * nalgebra::Vector4::new(y[0], y[1], y[2], 1.0);
        let q = to_idx.apply([x[0], x[1], x[2]]);
        for a in 0..3 {
            lo[a] = lo[a].min(q[a]);
            hi[a] = hi[a].max(q[a]);
        }
    }
    let mut start = [0usize; 3];
    let mut shape = [0usize; 3];
    for a in 0..3 {
        let n = g.shape[a] as f64;
        let (l, h) = (lo[a].floor().max(0.0), hi[a].ceil().min(n - 1.0));
        if l.partial_cmp(&h).is_none_or(|o| o == std::cmp::Ordering::Greater) {
            return fixed;
        }
        start[a] = l as usize;
        shape[a] = (h - l) as usize + 1;
    }
    if shape == g.shape {
        return fixed;
    }
    let origin = g.index_to_world([start[0] as f64, start[1] as f64, start[2] as f64]);
    let Ok(cg) = Geometry::with_direction(shape, g.spacing, origin, g.direction) else {
        return fixed;
    };
    Volume::from_fn(cg, |i, j, k| fixed.data[[start[0] + i, start[1] + j, start[2] + k]])
}

/// Both images on the normalised intensity scale of the non-rigid stages (non-finite voxels → 0).
fn normalized(v: &Volume, p: &NormalizeParams, role: ImageRole) -> Result<Volume, RegistrationError> {
    let (mut out, _) = normalize_percentiles(v, None, p).map_err(|e| {
        RegistrationError::Intensities(
            role,
            match e {
                NormalizeError::Flat { .. } => Normalization::Constant,
                _ => Normalization::NoFiniteValues,
            },
        )
    })?;
    out.as_mut_slice().par_iter_mut().for_each(|x| {
        if !x.is_finite() {
            *x = 0.0;
        }
    });
    Ok(out)
}

/// `N(x) − x` of the non-rigid part at every working voxel, exactly from the parts (through
/// [`super::packed`]). Not through the dense outputs' lattice: on the brain pair 60–99 % of its
/// cells would need the exact evaluation at the levels' working spacings.
fn level_cache(t: &Transform, g: &Geometry) -> Vec<[f32; 3]> {
    if t.elementary.is_empty() {
        return vec![[0f32; 3]; g.len()];
    }
    super::packed::PackedNonrigid::new(t).displacement_on(g)
}

/// New cache after appending `E`: `disp'(x) = D_E(x) + disp(x + D_E(x))` (trilinear in `disp`).
/// Where `x + D_E(x)` leaves the working grid the old part is evaluated exactly from `before` (the
/// transform before `E`), so the cache never extrapolates.
fn compose_cache(e: &BSplineFfd, g: &Geometry, disp: &[[f32; 3]], before: &Transform) -> Vec<[f32; 3]> {
    let de = e.dense(g);
    // Points that leave the grid are many on a whole-image registration (a slab at every face):
    // the packed evaluation, not the f64 one, for them.
    let before = super::packed::PackedNonrigid::new(before);
    let to_idx = g.world_to_index_map();
    let [nx, ny, nz] = g.shape;
    let mut out = vec![[0f32; 3]; nx * ny * nz];
    out.par_chunks_mut(nx * ny).enumerate().for_each(|(k, s)| {
        // The slice's points off the grid, evaluated together after the rest.
        let (mut off, mut off_at) = (Vec::new(), Vec::new());
        for j in 0..ny {
            for i in 0..nx {
                let o = i + nx * j;
                let d = de[o + nx * ny * k];
                let x = g.index_to_world([i as f64, j as f64, k as f64]);
                let y = [x[0] + d[0] as f64, x[1] + d[1] as f64, x[2] + d[2] as f64];
                let q = to_idx.apply(y);
                if inside(q, g.shape) {
                    let old = trilinear3(disp, g.shape, q);
                    s[o] = [d[0] + old[0], d[1] + old[1], d[2] + old[2]];
                } else {
                    s[o] = d;
                    off.push(y);
                    off_at.push(o);
                }
            }
        }
        let mut z = off.clone();
        before.apply_many(&mut z);
        for ((o, y), z) in off_at.into_iter().zip(&off).zip(&z) {
            let old = [(z[0] - y[0]) as f32, (z[1] - y[1]) as f32, (z[2] - y[2]) as f32];
            s[o] = [s[o][0] + old[0], s[o][1] + old[1], s[o][2] + old[2]];
        }
    });
    out
}

/// Whether a continuous index lies within the voxel centres of a grid.
#[inline]
fn inside(q: [f64; 3], shape: [usize; 3]) -> bool {
    (0..3).all(|a| q[a] >= 0.0 && q[a] <= (shape[a] - 1) as f64)
}

/// Trilinear interpolation of a vector field at a continuous index (clamped to the grid).
fn trilinear3(f: &[[f32; 3]], shape: [usize; 3], q: [f64; 3]) -> [f32; 3] {
    let mut lo = [0usize; 3];
    let mut hi = [0usize; 3];
    let mut t = [0f32; 3];
    for a in 0..3 {
        let n = shape[a];
        let b = if q[a].is_finite() { q[a].clamp(0.0, (n - 1) as f64) } else { 0.0 };
        // `b ≥ 0`: the cast truncates, the floor.
        lo[a] = b as usize;
        hi[a] = (lo[a] + 1).min(n - 1);
        t[a] = (b - lo[a] as f64) as f32;
    }
    let at = |i: usize, j: usize, k: usize| f[i + shape[0] * (j + shape[1] * k)];
    let mut out = [0f32; 3];
    for (c, o) in out.iter_mut().enumerate() {
        let l = |a: f32, b: f32, s: f32| a + s * (b - a);
        let c00 = l(at(lo[0], lo[1], lo[2])[c], at(hi[0], lo[1], lo[2])[c], t[0]);
        let c10 = l(at(lo[0], hi[1], lo[2])[c], at(hi[0], hi[1], lo[2])[c], t[0]);
        let c01 = l(at(lo[0], lo[1], hi[2])[c], at(hi[0], lo[1], hi[2])[c], t[0]);
        let c11 = l(at(lo[0], hi[1], hi[2])[c], at(hi[0], hi[1], hi[2])[c], t[0]);
        *o = l(l(c00, c10, t[1]), l(c01, c11, t[1]), t[2]);
    }
    out
}

/// The atlas sampled at `A(x + disp(x))` on the working grid (0 outside the atlas).
fn warp(moving: &Volume, t: &Transform, g: &Geometry, disp: &[[f32; 3]]) -> Vec<f32> {
    let to_m = moving.geometry.world_to_index_map();
    let [nx, ny, nz] = g.shape;
    let mut out = vec![0f32; nx * ny * nz];
    out.par_chunks_mut(nx * ny).enumerate().for_each(|(k, s)| {
        for j in 0..ny {
            for i in 0..nx {
                let o = i + nx * j + nx * ny * k;
                let x = g.index_to_world([i as f64, j as f64, k as f64]);
                let d = disp[o];
                let y = t.apply_affine([x[0] + d[0] as f64, x[1] + d[1] as f64, x[2] + d[2] as f64]);
                s[i + nx * j] = moving.sample_linear(to_m.apply(y)).unwrap_or(0.0);
            }
        }
    });
    out
}

/// Mean per-voxel cost (SAD/SSD; NCC and MI report SAD) between the fixed and warped images.
fn mean_cost(fixed: &Volume, warped: &[f32], stage: &FfdStageParams) -> f64 {
    let f = fixed.as_slice();
    let sum: f64 = f
        .par_iter()
        .zip(warped.par_iter())
        .map(|(a, b)| match stage.similarity {
            Similarity::Ssd => ((a - b) * (a - b)) as f64,
            _ => (a - b).abs() as f64,
        })
        .sum();
    sum / f.len().max(1) as f64
}
