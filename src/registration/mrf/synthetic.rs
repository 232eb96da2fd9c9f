//! Synthetic registration-like MRF problems, for tests, benchmarks and solver comparisons.
//!
//! A control grid of spacing `δ` (mm) with the paper's first-cycle labels (`6n + 1` axis-aligned
//! displacements up to `0.4·δ`), unaries shaped like a matching criterion — a quadratic bowl
//! around a smooth random target displacement plus noise — and the Eq. 10 pairwise term with the
//! per-edge offsets `r_pq = R(p) − R(q)` of a smooth random "previous" displacement field `R`.

use crate::registration::labels::LabelSet;
use crate::registration::pairwise::DisplacementPairwise;

use super::{grid_edges, MrfError, Problem};

/// A small deterministic generator (SplitMix64).
#[derive(Debug, Clone)]
pub struct SplitMix(pub u64);

impl SplitMix {
    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[0, 1)`.
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in `[lo, hi)`.
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }
}

/// The data of a synthetic problem; [`SyntheticProblem::problem`] wraps it.
#[derive(Debug, Clone)]
pub struct SyntheticProblem {
    /// Grid shape (nodes per axis).
    pub shape: [usize; 3],
    /// The labels (mm).
    pub labels: LabelSet,
    /// Unary costs, node-major.
    pub unary: Vec<f32>,
    /// Grid edges.
    pub edges: Vec<[u32; 2]>,
    /// The pairwise term.
    pub pairwise: DisplacementPairwise,
}

impl SyntheticProblem {
    /// Registration-like problem on an `shape` control grid of spacing `spacing_mm`, `n_steps`
    /// steps per direction, regularisation weight `lambda_scale / (0.4·δ)` per mm (so that a
    /// difference of one maximum displacement costs `lambda_scale`), deterministic in `seed`.
    /// Unaries are `|d_l − t_p|² / (0.4·δ)²` plus uniform noise in `[0, 0.5)`. `None` when the
    /// parameters are invalid (no steps, non-finite or negative spacing or λ, too many nodes).
    pub fn registration_like(
        shape: [usize; 3],
        spacing_mm: f64,
        n_steps: usize,
        lambda_scale: f64,
        seed: u64,
    ) -> Option<Self> {
        let mut rng = SplitMix(seed);
        let max = 0.4 * spacing_mm;
        let labels = LabelSet::axis_aligned(n_steps, max).ok()?;
        let edges = grid_edges(shape)?;
        let [nx, ny, nz] = shape;
        let n = nx * ny * nz;
        // Smooth fields: a few random plane waves per component (wavelengths of several nodes).
        let wave = |rng: &mut SplitMix, amp: f64| -> Vec<[f64; 5]> {
            (0..4)
                .map(|_| {
                    [
                        rng.range(-1.0, 1.0) * amp,
                        rng.range(-0.6, 0.6),
                        rng.range(-0.6, 0.6),
                        rng.range(-0.6, 0.6),
                        rng.range(0.0, std::f64::consts::TAU),
                    ]
                })
                .collect()
        };
        let field = |w: &[[f64; 5]], i: usize, j: usize, k: usize| -> f64 {
            w.iter().map(|c| c[0] * (c[1] * i as f64 + c[2] * j as f64 + c[3] * k as f64 + c[4]).sin()).sum()
        };
        let target: Vec<Vec<[f64; 5]>> = (0..3).map(|_| wave(&mut rng, 0.35 * max)).collect();
        let prev: Vec<Vec<[f64; 5]>> = (0..3).map(|_| wave(&mut rng, 0.5 * spacing_mm)).collect();
        let mut unary = Vec::with_capacity(n * labels.len());
        let mut r_field = Vec::with_capacity(n);
        for k in 0..nz {
            for j in 0..ny {
                for i in 0..nx {
                    let t: Vec<f64> =
                        (0..3).map(|c| field(&target[c], i, j, k) + rng.range(-0.2, 0.2) * max).collect();
                    for d in labels.vectors() {
                        let dist2: f64 = (0..3).map(|c| (d[c] - t[c]).powi(2)).sum();
                        unary.push((dist2 / (max * max) + rng.range(0.0, 0.5)) as f32);
                    }
                    r_field.push([
                        field(&prev[0], i, j, k),
                        field(&prev[1], i, j, k),
                        field(&prev[2], i, j, k),
                    ]);
                }
            }
        }
        let offsets: Vec<[f64; 3]> = edges
            .iter()
            .map(|&[p, q]| {
                let (a, b) = (r_field[p as usize], r_field[q as usize]);
                [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
            })
            .collect();
        let pairwise = DisplacementPairwise::from_label_set(lambda_scale / max, &labels, &offsets).ok()?;
        Some(Self { shape, labels, unary, edges, pairwise })
    }

    /// The checked problem, declared a grid.
    pub fn problem(&self) -> Result<Problem<'_, DisplacementPairwise>, MrfError> {
        let n = self.shape.iter().product();
        Problem::new(n, self.labels.len(), &self.unary, &self.edges, &self.pairwise)?.on_grid(self.shape)
    }
}
