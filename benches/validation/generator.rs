//! The validation set: tongue MR cases with a known answer, made from the `demo-tongue` atlas (the
//! ArtiSynth tongue mesh in `assets/tongue/` and the MR-like image synthesised around it) by a known
//! atlas → subject map, imaged by "another scanner".
//!
//! Every case is deterministic (its seed is part of its spec) and spans what real subjects bring:
//! - **geometry**: 0.45–1 mm in-plane, 2–5 mm slices; sagittal, coronal, axial and oblique
//!   acquisitions; 256² and 512² matrices; 25–160 slices;
//! - **truth** `S(y) = A(y + u(y))` (atlas point y → subject point): a large affine part `A`
//!   (rotations up to ~10°, per-axis scale 0.92–1.08, translation chosen so the mean node displacement
//!   is 8–12 mm) after a smooth non-rigid part `u`, a sum of Gaussian bumps — four wide ones (σ of
//!   12–25 mm) and, in most cases, six finer local ones (σ of 5–8 mm) — scaled so the mean node
//!   displacement of `u` is 2–2.5 mm and `min det(I + ∇u)` is about 0.6. A sum of Gaussians is not a
//!   B-spline on any control grid;
//! - **another scanner**: its own contrast per tissue (different levels and a non-linear response per
//!   tissue, so no global intensity map relates the two images), a smooth multiplicative bias field,
//!   Rician noise, and the partial volume of thick slices (each voxel averages samples across its
//!   slice thickness);
//! - **lesions** in some cases: a region inside the subject's tongue with no counterpart in the atlas.
//!
//! The subject is sampled from the atlas' *anatomy* (tongue fraction, muscle labels and the analytic
//! textures; see `atlasmorph::demo::AtlasAnatomy`), never from the atlas image, so the atlas image
//! and the subject differ by the scanner, not by interpolation of one another.
//!
//! This file is shared by the generator binary (`benches/validation/main.rs`) and the known-answer
//! tests (`tests/validation.rs`), which run [`CaseSpec::small`] versions of the same cases.

use atlasmorph::demo::{AtlasAnatomy, Contrast, DemoAtlas};
use atlasmorph::volume::{Geometry, Volume};
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

/// Margin (mm) of the validation atlas' image around the mesh: the atlas images the head around the
/// tongue (as a real atlas does), so most of a subject's field of view has a counterpart in it.
pub const ATLAS_MARGIN_MM: f64 = 60.0;

/// How the slices are cut (the slice normal, before any oblique tilt).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Orientation {
    /// Slices normal to z (superior).
    Axial,
    /// Slices normal to y (posterior).
    Coronal,
    /// Slices normal to x (left).
    Sagittal,
    /// A base orientation tilted by rotations about x, y, z (degrees).
    Oblique(Base, [f64; 3]),
}

/// The base of an oblique orientation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Base {
    /// Axial.
    Axial,
    /// Coronal.
    Coronal,
    /// Sagittal.
    Sagittal,
}

impl Orientation {
    /// Direction matrix (row-major, unit columns: the i, j, k axes in LPS), as DICOM scanners write
    /// them (rows, columns, slice normal).
    pub fn direction(&self) -> [[f64; 3]; 3] {
        let base = |b: Base| -> Matrix3<f64> {
            let (i, j) = match b {
                Base::Axial => (Vector3::new(1.0, 0.0, 0.0), Vector3::new(0.0, 1.0, 0.0)),
                Base::Coronal => (Vector3::new(1.0, 0.0, 0.0), Vector3::new(0.0, 0.0, -1.0)),
                Base::Sagittal => (Vector3::new(0.0, 1.0, 0.0), Vector3::new(0.0, 0.0, -1.0)),
            };
            Matrix3::from_columns(&[i, j, i.cross(&j)])
        };
        let m = match *self {
            Orientation::Axial => base(Base::Axial),
            Orientation::Coronal => base(Base::Coronal),
            Orientation::Sagittal => base(Base::Sagittal),
            Orientation::Oblique(b, deg) => rotation(deg) * base(b),
        };
        [0, 1, 2].map(|r| [0, 1, 2].map(|c| m[(r, c)]))
    }

    /// A short name (`axial`, `oblique-sagittal`, …).
    pub fn name(&self) -> String {
        let b = |b: &Base| match b {
            Base::Axial => "axial",
            Base::Coronal => "coronal",
            Base::Sagittal => "sagittal",
        };
        match self {
            Orientation::Axial => "axial".into(),
            Orientation::Coronal => "coronal".into(),
            Orientation::Sagittal => "sagittal".into(),
            Orientation::Oblique(base, _) => format!("oblique-{}", b(base)),
        }
    }
}

/// Rotation `Rz · Ry · Rx` by angles in degrees.
pub fn rotation(deg: [f64; 3]) -> Matrix3<f64> {
    let [a, b, c] = deg.map(f64::to_radians);
    let rx = Matrix3::new(1.0, 0.0, 0.0, 0.0, a.cos(), -a.sin(), 0.0, a.sin(), a.cos());
    let ry = Matrix3::new(b.cos(), 0.0, b.sin(), 0.0, 1.0, 0.0, -b.sin(), 0.0, b.cos());
    let rz = Matrix3::new(c.cos(), -c.sin(), 0.0, c.sin(), c.cos(), 0.0, 0.0, 0.0, 1.0);
    rz * ry * rx
}

/// One validation case, fully determined by its fields.
#[derive(Debug, Clone, PartialEq)]
pub struct CaseSpec {
    /// Name (folder name).
    pub name: &'static str,
    /// Seed of every random choice.
    pub seed: u64,
    /// Subject matrix (voxels along i, j, k).
    pub shape: [usize; 3],
    /// Subject voxel size (mm).
    pub spacing: [f64; 3],
    /// Slice orientation.
    pub orientation: Orientation,
    /// A lesion inside the tongue.
    pub lesion: bool,
    /// Fine local detail in the non-rigid part (besides the wide bumps).
    pub fine_detail: bool,
    /// Largest rotation of the affine part about any axis (degrees).
    pub max_rotation_deg: f64,
}

impl CaseSpec {
    /// A reduced version for tests: the same case on a matrix about `factor`× smaller in-plane
    /// (and fewer slices where there are many), the same field of view and the same truth.
    pub fn small(&self, factor: usize) -> CaseSpec {
        let f = factor.max(1);
        let fz = if f > 1 && self.shape[2] > 48 { 2 } else { 1 };
        CaseSpec {
            shape: [self.shape[0] / f, self.shape[1] / f, self.shape[2] / fz],
            spacing: [self.spacing[0] * f as f64, self.spacing[1] * f as f64, self.spacing[2] * fz as f64],
            ..self.clone()
        }
    }
}

/// The tongue validation cases.
pub fn cases() -> Vec<CaseSpec> {
    use Orientation::*;
    vec![
        CaseSpec {
            name: "coronal-256x32-1x5",
            seed: 101,
            shape: [256, 256, 32],
            spacing: [1.0, 1.0, 5.0],
            orientation: Coronal,
            lesion: false,
            fine_detail: true,
            max_rotation_deg: 8.0,
        },
        CaseSpec {
            name: "oblique-512x72-0.45x2",
            seed: 202,
            shape: [512, 512, 72],
            spacing: [0.45, 0.45, 2.0],
            orientation: Oblique(Base::Sagittal, [12.0, 0.0, 15.0]),
            lesion: false,
            fine_detail: true,
            max_rotation_deg: 10.0,
        },
        CaseSpec {
            name: "sagittal-256x60-0.9x3-lesion",
            seed: 303,
            shape: [256, 256, 60],
            spacing: [0.9, 0.9, 3.0],
            orientation: Sagittal,
            lesion: true,
            fine_detail: true,
            max_rotation_deg: 6.0,
        },
        CaseSpec {
            name: "axial-512x29-0.5x5-lesion",
            seed: 404,
            shape: [512, 512, 29],
            spacing: [0.5, 0.5, 5.0],
            orientation: Axial,
            lesion: true,
            fine_detail: true,
            max_rotation_deg: 10.0,
        },
        CaseSpec {
            name: "sagittal-256x160-0.6x2",
            seed: 505,
            shape: [256, 256, 160],
            spacing: [0.6, 0.6, 2.0],
            orientation: Sagittal,
            lesion: false,
            fine_detail: false,
            max_rotation_deg: 7.0,
        },
        CaseSpec {
            name: "oblique-256x25-0.8x4-lesion",
            seed: 606,
            shape: [256, 256, 25],
            spacing: [0.8, 0.8, 4.0],
            orientation: Oblique(Base::Coronal, [-10.0, 14.0, 0.0]),
            lesion: true,
            fine_detail: true,
            max_rotation_deg: 9.0,
        },
        CaseSpec {
            name: "coronal-512x40-0.45x3",
            seed: 707,
            shape: [512, 512, 40],
            spacing: [0.45, 0.45, 3.0],
            orientation: Coronal,
            lesion: false,
            fine_detail: false,
            max_rotation_deg: 10.0,
        },
        CaseSpec {
            name: "oblique-256x48-1x3",
            seed: 808,
            shape: [256, 256, 48],
            spacing: [1.0, 1.0, 3.0],
            orientation: Oblique(Base::Axial, [18.0, -8.0, 0.0]),
            lesion: false,
            fine_detail: true,
            max_rotation_deg: 10.0,
        },
    ]
}

/// A deterministic random stream (SplitMix64).
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    /// A stream from a seed.
    pub fn new(seed: u64) -> Self {
        Self(seed ^ 0x5851_f42d_4c95_7f2d)
    }

    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        mix(self.0)
    }

    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform in [a, b).
    pub fn range(&mut self, a: f64, b: f64) -> f64 {
        a + (b - a) * self.uniform()
    }

    /// A uniformly distributed unit vector.
    pub fn unit(&mut self) -> [f64; 3] {
        let z = self.range(-1.0, 1.0);
        let phi = self.range(0.0, std::f64::consts::TAU);
        let r = (1.0 - z * z).sqrt();
        [r * phi.cos(), r * phi.sin(), z]
    }
}

/// SplitMix64's finaliser: a well-mixed hash of a 64-bit value.
fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// A standard normal from a hash of (seed, index): the same value whatever the thread order.
fn normal_at(seed: u64, index: u64) -> f64 {
    let a = mix(seed ^ index.wrapping_mul(0xd1b5_4a32_d192_ed03));
    let b = mix(a ^ 0x2545_f491_4f6c_dd1d);
    let u1 = ((a >> 11) as f64 + 0.5) / (1u64 << 53) as f64;
    let u2 = (b >> 11) as f64 / (1u64 << 53) as f64;
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

/// One Gaussian bump of displacement: `u(y) = a · exp(−|y − c|² / (2σ²))`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bump {
    /// Centre (LPS mm, atlas space).
    pub centre: [f64; 3],
    /// σ (mm).
    pub sigma: f64,
    /// Displacement at the centre (mm).
    pub amplitude: [f64; 3],
}

/// The non-rigid part: a sum of Gaussian bumps (atlas space, mm).
#[derive(Debug, Clone, PartialEq)]
pub struct BumpField {
    /// The bumps.
    pub bumps: Vec<Bump>,
}

impl BumpField {
    /// `u(y)` and `∇u(y)` (row-major `∂u_r/∂y_c`).
    pub fn eval(&self, y: [f64; 3]) -> ([f64; 3], [[f64; 3]; 3]) {
        let mut u = [0.0; 3];
        let mut g = [[0.0; 3]; 3];
        for b in &self.bumps {
            let d = [y[0] - b.centre[0], y[1] - b.centre[1], y[2] - b.centre[2]];
            let s2 = b.sigma * b.sigma;
            let r2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
            if r2 > 36.0 * s2 {
                continue; // beyond 6σ: below 1.6e-8 of the amplitude
            }
            let e = (-0.5 * r2 / s2).exp();
            for r in 0..3 {
                u[r] += b.amplitude[r] * e;
                for c in 0..3 {
                    g[r][c] -= b.amplitude[r] * e * d[c] / s2;
                }
            }
        }
        (u, g)
    }

    /// `u(y)`.
    pub fn displacement(&self, y: [f64; 3]) -> [f64; 3] {
        self.eval(y).0
    }

    /// `det(I + ∇u(y))`.
    pub fn jacobian(&self, y: [f64; 3]) -> f64 {
        let (_, g) = self.eval(y);
        Matrix3::from_fn(|r, c| g[r][c] + if r == c { 1.0 } else { 0.0 }).determinant()
    }

    fn scaled(&self, s: f64) -> BumpField {
        BumpField {
            bumps: self.bumps.iter().map(|b| Bump { amplitude: b.amplitude.map(|a| a * s), ..*b }).collect(),
        }
    }

    fn plus(&self, other: &BumpField) -> BumpField {
        BumpField { bumps: self.bumps.iter().chain(&other.bumps).copied().collect() }
    }
}

/// The known atlas → subject map `S(y) = c + M (y + u(y) − c) + t`.
#[derive(Debug, Clone, PartialEq)]
pub struct Truth {
    /// The non-rigid part (atlas space).
    pub field: BumpField,
    /// Centre of the affine part (the atlas mesh's centre, mm).
    pub centre: [f64; 3],
    /// Linear part (rotation · scale).
    pub linear: Matrix3<f64>,
    /// Translation (mm).
    pub translation: [f64; 3],
}

impl Truth {
    /// The affine part `A(p)`.
    pub fn affine(&self, p: [f64; 3]) -> [f64; 3] {
        let q =
            self.linear * Vector3::new(p[0] - self.centre[0], p[1] - self.centre[1], p[2] - self.centre[2]);
        [0, 1, 2].map(|a| self.centre[a] + q[a] + self.translation[a])
    }

    /// `A⁻¹(x)`.
    pub fn affine_inverse(&self, x: [f64; 3]) -> [f64; 3] {
        let inv = self.linear.try_inverse().expect("the truth's linear part is invertible");
        let q = inv
            * Vector3::new(
                x[0] - self.centre[0] - self.translation[0],
                x[1] - self.centre[1] - self.translation[1],
                x[2] - self.centre[2] - self.translation[2],
            );
        [0, 1, 2].map(|a| self.centre[a] + q[a])
    }

    /// Where an atlas point lies in the subject: `S(y)` (exact).
    pub fn apply(&self, y: [f64; 3]) -> [f64; 3] {
        let u = self.field.displacement(y);
        self.affine([y[0] + u[0], y[1] + u[1], y[2] + u[2]])
    }

    /// `S⁻¹(x)` by Newton's method on `w + u(w) = A⁻¹(x)` (exact to 1e-9 mm).
    pub fn inverse(&self, x: [f64; 3]) -> [f64; 3] {
        let v = self.affine_inverse(x);
        let mut w = v;
        for _ in 0..20 {
            let (u, g) = self.field.eval(w);
            let r = Vector3::new(w[0] + u[0] - v[0], w[1] + u[1] - v[1], w[2] + u[2] - v[2]);
            if r.norm() < 1e-9 {
                break;
            }
            let j = Matrix3::from_fn(|a, b| g[a][b] + if a == b { 1.0 } else { 0.0 });
            let step = j.try_inverse().map_or(r, |ji| ji * r);
            w = [w[0] - step[0], w[1] - step[1], w[2] - step[2]];
        }
        w
    }
}

/// The other scanner of a case.
#[derive(Debug, Clone, PartialEq)]
pub struct Scanner {
    /// Its contrast per tissue.
    pub contrast: Contrast,
    /// Bias field: amplitude (fraction) and three wave vectors (rad/mm) with phases.
    pub bias: (f64, [[f64; 4]; 3]),
    /// Rician noise σ (intensity units).
    pub noise_sigma: f64,
}

impl Scanner {
    fn bias_at(&self, x: [f64; 3]) -> f64 {
        let (amp, waves) = &self.bias;
        let s: f64 = waves.iter().map(|w| (w[0] * x[0] + w[1] * x[1] + w[2] * x[2] + w[3]).sin()).sum();
        1.0 + amp * s / 3.0
    }
}

/// A lesion: an ellipsoid in subject space (mm) whose intensity has no counterpart in the atlas.
#[derive(Debug, Clone, PartialEq)]
pub struct Lesion {
    /// Centre (subject LPS mm).
    pub centre: [f64; 3],
    /// Semi-axes (mm), along the world axes.
    pub radii: [f64; 3],
    /// Intensity inside (replaces the tissue's).
    pub intensity: f64,
}

impl Lesion {
    /// Fraction (0–1) of lesion at a point, with a 1 mm soft edge.
    fn fraction(&self, x: [f64; 3]) -> f64 {
        let r = (0..3).map(|a| ((x[a] - self.centre[a]) / self.radii[a]).powi(2)).sum::<f64>().sqrt();
        let edge = 1.0 / self.radii.iter().copied().fold(f64::INFINITY, f64::min);
        (0.5 - (r - 1.0) / (2.0 * edge)).clamp(0.0, 1.0)
    }
}

/// Figures that describe a generated case.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct CaseStats {
    /// Mean |S(y) − y| over the mesh nodes (mm).
    pub mean_node_displacement_mm: f64,
    /// Mean |u(y)| over the mesh nodes: the non-rigid part alone (mm).
    pub mean_nonrigid_displacement_mm: f64,
    /// Largest |u(y)| over the mesh nodes (mm).
    pub max_nonrigid_displacement_mm: f64,
    /// Smallest det(I + ∇u) over a 1 mm lattice around the mesh.
    pub min_det_nonrigid: f64,
    /// Rotation angles of the affine part (degrees, about x, y, z).
    pub rotation_deg: [f64; 3],
    /// Per-axis scale of the affine part.
    pub scale: [f64; 3],
    /// Translation of the affine part (mm).
    pub translation_mm: [f64; 3],
    /// Number of wide and of fine bumps.
    pub bumps: [usize; 2],
    /// Noise σ as a fraction of the tongue's base intensity.
    pub noise_fraction: f64,
    /// Bias field amplitude (fraction).
    pub bias_amplitude: f64,
    /// Lesion semi-axes (mm), when there is one.
    pub lesion_radii_mm: Option<[f64; 3]>,
}

/// A generated case.
pub struct Case {
    /// The subject image.
    pub subject: Volume,
    /// The subject's tongue mask (the atlas mask carried by the truth).
    pub mask: Volume,
    /// Where every atlas mesh node truly lies in the subject (LPS mm, mesh order).
    pub truth_nodes: Vec<[f64; 3]>,
    /// Descriptive figures.
    pub stats: CaseStats,
}

/// Make one case from the atlas (its image is not used: the subject images the anatomy).
pub fn generate(spec: &CaseSpec, atlas: &DemoAtlas, anatomy: &AtlasAnatomy) -> Case {
    let mut rng = Rng::new(spec.seed);
    let nodes = &atlas.mesh.points;
    let (lo, hi) = atlas.mesh.bounds().expect("the atlas mesh has nodes");
    let centre = [0, 1, 2].map(|a| 0.5 * (lo[a] + hi[a]));
    let field = nonrigid_part(spec, &mut rng, nodes, lo, hi);
    let (linear, rotation_deg, scale) = affine_linear(spec, &mut rng);
    let mut truth = Truth { field, centre, linear, translation: [0.0; 3] };
    let target = rng.range(8.0, 12.0);
    let dir = rng.unit();
    truth.translation = solve_translation(&truth, nodes, dir, target);
    let scanner = scanner(&mut rng);
    let subject_geometry = subject_geometry(spec, &truth, &mut rng);
    let lesion = spec.lesion.then(|| lesion(&mut rng, &truth, nodes, &scanner));
    let subject = image_subject(&subject_geometry, &truth, anatomy, &scanner, lesion.as_ref(), spec.seed);
    let mask = Volume::from_fn(subject_geometry.clone(), |i, j, k| {
        let x = subject_geometry.index_to_world([i as f64, j as f64, k as f64]);
        atlas.mask.sample_nearest_world(truth.inverse(x)).unwrap_or(0.0)
    });
    let truth_nodes: Vec<[f64; 3]> = nodes.iter().map(|y| truth.apply(*y)).collect();
    let stats = CaseStats {
        mean_node_displacement_mm: mean(nodes.iter().zip(&truth_nodes).map(|(y, x)| dist(*x, *y))),
        mean_nonrigid_displacement_mm: mean(nodes.iter().map(|y| norm(truth.field.displacement(*y)))),
        max_nonrigid_displacement_mm: nodes
            .iter()
            .map(|y| norm(truth.field.displacement(*y)))
            .fold(0.0, f64::max),
        min_det_nonrigid: min_det(&truth.field, lo, hi),
        rotation_deg,
        scale,
        translation_mm: truth.translation,
        bumps: [
            truth.field.bumps.iter().filter(|b| b.sigma >= 12.0).count(),
            truth.field.bumps.iter().filter(|b| b.sigma < 12.0).count(),
        ],
        noise_fraction: scanner.noise_sigma / scanner.contrast.tongue[0],
        bias_amplitude: scanner.bias.0,
        lesion_radii_mm: lesion.as_ref().map(|l| l.radii),
    };
    Case { subject, mask, truth_nodes, stats }
}

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    norm([a[0] - b[0], a[1] - b[1], a[2] - b[2]])
}

fn mean(it: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = it.fold((0.0, 0usize), |(s, n), v| (s + v, n + 1));
    s / n.max(1) as f64
}

/// Smallest `det(I + ∇u)` on a 1 mm lattice over the mesh's box with a 15 mm margin.
pub fn min_det(field: &BumpField, lo: [f64; 3], hi: [f64; 3]) -> f64 {
    let m = 15.0;
    let n = [0, 1, 2].map(|a| ((hi[a] - lo[a] + 2.0 * m) / 1.0).ceil() as usize + 1);
    (0..n[2])
        .into_par_iter()
        .map(|k| {
            let mut best = f64::INFINITY;
            for j in 0..n[1] {
                for i in 0..n[0] {
                    let y = [lo[0] - m + i as f64, lo[1] - m + j as f64, lo[2] - m + k as f64];
                    best = best.min(field.jacobian(y));
                }
            }
            best
        })
        .reduce(|| f64::INFINITY, f64::min)
}

/// Draw the bumps and scale them: mean node |u| of 2–2.5 mm, fine detail raised until
/// `min det(I + ∇u)` reaches 0.6 (or its largest share).
fn nonrigid_part(
    spec: &CaseSpec,
    rng: &mut Rng,
    nodes: &[[f64; 3]],
    lo: [f64; 3],
    hi: [f64; 3],
) -> BumpField {
    // Each bump is centred near a random mesh node, with an amplitude proportional to its σ (so every
    // bump strains the tissue alike: the largest strain of one bump is 0.61·|a|/σ).
    let mut draw = |count: usize, width: (f64, f64)| {
        let bumps = (0..count)
            .map(|_| {
                let n = nodes[(rng.next_u64() % nodes.len() as u64) as usize];
                let centre = [0, 1, 2].map(|a| n[a] + rng.range(-5.0, 5.0));
                let sigma = rng.range(width.0, width.1);
                let d = rng.unit();
                let a = sigma * rng.range(0.6, 1.0);
                Bump { centre, sigma, amplitude: d.map(|v| v * a) }
            })
            .collect();
        BumpField { bumps }
    };
    let wide = draw(4, (12.0, 25.0));
    let fine = if spec.fine_detail { draw(6, (5.0, 8.0)) } else { BumpField { bumps: vec![] } };
    let target = rng.range(2.0, 2.5);
    let mean_norm = |f: &BumpField| mean(nodes.iter().map(|y| norm(f.displacement(*y))));
    // `share` is the fine part's weight relative to the wide part's (both as drawn).
    let at = |share: f64| {
        let f = wide.plus(&fine.scaled(share));
        f.scaled(target / mean_norm(&f))
    };
    if fine.bumps.is_empty() {
        return at(0.0);
    }
    // min det falls as the fine share grows: bisect for 0.6 within [0, 4].
    let (mut a, mut b) = (0.0f64, 4.0f64);
    if min_det(&at(b), lo, hi) >= 0.6 {
        return at(b);
    }
    if min_det(&at(a), lo, hi) <= 0.6 {
        return at(a);
    }
    for _ in 0..10 {
        let m = 0.5 * (a + b);
        if min_det(&at(m), lo, hi) > 0.6 {
            a = m;
        } else {
            b = m;
        }
    }
    at(a)
}

/// Rotation (up to the spec's maximum about one axis, smaller about the others) times a per-axis scale.
fn affine_linear(spec: &CaseSpec, rng: &mut Rng) -> (Matrix3<f64>, [f64; 3], [f64; 3]) {
    let main = (rng.next_u64() % 3) as usize;
    let mut deg = [0.0; 3];
    for (a, d) in deg.iter_mut().enumerate() {
        let m = if a == main { spec.max_rotation_deg } else { 0.5 * spec.max_rotation_deg };
        let sign = if rng.uniform() < 0.5 { -1.0 } else { 1.0 };
        *d = sign * rng.range(0.6 * m, m);
    }
    let scale = [0, 1, 2].map(|_| rng.range(0.92, 1.08));
    (rotation(deg) * Matrix3::from_diagonal(&Vector3::from(scale)), deg, scale)
}

/// The translation along `dir` whose mean node displacement is `target` mm (bisection).
fn solve_translation(truth: &Truth, nodes: &[[f64; 3]], dir: [f64; 3], target: f64) -> [f64; 3] {
    let mean_at = |tau: f64| {
        let t = Truth { translation: dir.map(|d| d * tau), ..truth.clone() };
        mean(nodes.iter().map(|y| dist(t.apply(*y), *y)))
    };
    let (mut a, mut b) = (0.0, 40.0);
    if mean_at(a) >= target {
        return [0.0; 3];
    }
    for _ in 0..50 {
        let m = 0.5 * (a + b);
        if mean_at(m) < target {
            a = m;
        } else {
            b = m;
        }
    }
    dir.map(|d| d * 0.5 * (a + b))
}

/// Another scanner: other tissue levels with non-linear responses (soft tissue brightened by a
/// γ > 1 curve, the tongue compressed by γ < 1; the muscles keep their order, with another step),
/// a bias field and Rician noise.
fn scanner(rng: &mut Rng) -> Scanner {
    let contrast = Contrast {
        background: rng.range(5.0, 15.0),
        tissue: [rng.range(150.0, 220.0), rng.range(15.0, 35.0), rng.range(10.0, 25.0)],
        tongue: [rng.range(300.0, 380.0), rng.range(40.0, 80.0), rng.range(3.0, 9.0), 7.0],
        tissue_response: [1.0, rng.range(1.3, 1.8)],
        tongue_response: [1.0, rng.range(0.5, 0.8)],
    };
    let waves = [0, 1, 2].map(|_| {
        let d = rng.unit();
        let k = std::f64::consts::TAU / rng.range(150.0, 300.0);
        [d[0] * k, d[1] * k, d[2] * k, rng.range(0.0, std::f64::consts::TAU)]
    });
    let bias = (rng.range(0.1, 0.2), waves);
    let noise_sigma = rng.range(0.015, 0.035) * contrast.tongue[0];
    Scanner { contrast, bias, noise_sigma }
}

/// The subject's grid: centred near the subject's tongue (within ±10 mm), the spec's orientation.
fn subject_geometry(spec: &CaseSpec, truth: &Truth, rng: &mut Rng) -> Geometry {
    let dir = spec.orientation.direction();
    let c = truth.apply(truth.centre);
    let centre = [0, 1, 2].map(|a| c[a] + rng.range(-10.0, 10.0));
    let half = [0, 1, 2].map(|a| 0.5 * (spec.shape[a] as f64 - 1.0) * spec.spacing[a]);
    let origin = [0, 1, 2].map(|r| centre[r] - (0..3).map(|a| dir[r][a] * half[a]).sum::<f64>());
    Geometry::with_direction(spec.shape, spec.spacing, origin, dir).expect("a valid subject grid")
}

/// A lesion around a random interior node's true position: semi-axes 5–9 mm, darker or brighter.
fn lesion(rng: &mut Rng, truth: &Truth, nodes: &[[f64; 3]], scanner: &Scanner) -> Lesion {
    let c = mean_point(nodes);
    // Among nodes within 15 mm of the mesh centre (interior), pick one.
    let inner: Vec<&[f64; 3]> = nodes.iter().filter(|p| dist(**p, c) < 15.0).collect();
    let y = if inner.is_empty() { c } else { *inner[(rng.next_u64() % inner.len() as u64) as usize] };
    let radii = [0, 1, 2].map(|_| rng.range(5.0, 9.0));
    let base = scanner.contrast.tongue[0];
    let intensity = if rng.uniform() < 0.5 { 0.45 * base } else { 1.5 * base };
    Lesion { centre: truth.apply(y), radii, intensity }
}

fn mean_point(p: &[[f64; 3]]) -> [f64; 3] {
    let n = p.len().max(1) as f64;
    [0, 1, 2].map(|a| p.iter().map(|q| q[a]).sum::<f64>() / n)
}

/// Image the anatomy: every voxel averages samples across its slice thickness (partial volume), then
/// the bias field and Rician noise.
fn image_subject(
    g: &Geometry,
    truth: &Truth,
    anatomy: &AtlasAnatomy,
    scanner: &Scanner,
    lesion: Option<&Lesion>,
    seed: u64,
) -> Volume {
    let [nx, ny, _] = g.shape;
    // Samples across the slice: one per mm of thickness, 1–5.
    let pv = (g.spacing[2].round() as usize).clamp(1, 5);
    let inv = InverseLattice::new(truth, g);
    let mut out = Volume::zeros(g.clone());
    out.as_mut_slice().par_chunks_mut(nx * ny).enumerate().for_each(|(k, s)| {
        for j in 0..ny {
            for i in 0..nx {
                let mut v = 0.0;
                for t in 0..pv {
                    let dk = (t as f64 + 0.5) / pv as f64 - 0.5;
                    let x = g.index_to_world([i as f64, j as f64, k as f64 + dk]);
                    let mut a = anatomy.intensity(inv.inverse(x), &scanner.contrast);
                    if let Some(l) = lesion {
                        let f = l.fraction(x);
                        a = (1.0 - f) * a + f * l.intensity;
                    }
                    v += a;
                }
                let x = g.index_to_world([i as f64, j as f64, k as f64]);
                let clean = v / pv as f64 * scanner.bias_at(x);
                let o = (i + nx * (j + ny * k)) as u64;
                let n1 = scanner.noise_sigma * normal_at(seed, 2 * o);
                let n2 = scanner.noise_sigma * normal_at(seed, 2 * o + 1);
                s[i + nx * j] = ((clean + n1).powi(2) + n2 * n2).sqrt() as f32;
            }
        }
    });
    out
}

/// `S⁻¹` tabulated on a 1 mm lattice in the affine-undone space (where `u` lives) covering the
/// subject's field of view, trilinear in between (an interpolation error below 0.01 mm for these
/// bumps: σ ≥ 5 mm).
struct InverseLattice<'a> {
    truth: &'a Truth,
    origin: [f64; 3],
    shape: [usize; 3],
    /// `w(v) − v` per lattice point.
    offsets: Vec<[f32; 3]>,
}

impl<'a> InverseLattice<'a> {
    const STEP_MM: f64 = 1.0;

    fn new(truth: &'a Truth, subject: &Geometry) -> Self {
        // The subject's corners (and a slice-thickness margin) mapped back by A⁻¹.
        let pre: Vec<[f64; 3]> = subject.corners().iter().map(|c| truth.affine_inverse(*c)).collect();
        let pad = subject.spacing.iter().copied().fold(0.0, f64::max) + 2.0;
        let lo = [0, 1, 2].map(|a| pre.iter().map(|c| c[a]).fold(f64::INFINITY, f64::min) - pad);
        let hi = [0, 1, 2].map(|a| pre.iter().map(|c| c[a]).fold(f64::NEG_INFINITY, f64::max) + pad);
        let shape = [0, 1, 2].map(|a| ((hi[a] - lo[a]) / Self::STEP_MM).ceil() as usize + 1);
        let [nx, ny, nz] = shape;
        let mut offsets = vec![[0f32; 3]; nx * ny * nz];
        offsets.par_chunks_mut(nx * ny).enumerate().for_each(|(k, s)| {
            for j in 0..ny {
                for i in 0..nx {
                    let v = [lo[0] + i as f64, lo[1] + j as f64, lo[2] + k as f64];
                    let w = truth.inverse(truth.affine(v));
                    s[i + nx * j] = [(w[0] - v[0]) as f32, (w[1] - v[1]) as f32, (w[2] - v[2]) as f32];
                }
            }
        });
        Self { truth, origin: lo, shape, offsets }
    }

    fn inverse(&self, x: [f64; 3]) -> [f64; 3] {
        let v = self.truth.affine_inverse(x);
        let q = [0, 1, 2].map(|a| (v[a] - self.origin[a]) / Self::STEP_MM);
        if (0..3).any(|a| !(q[a] >= 0.0 && q[a] < (self.shape[a] - 1) as f64)) {
            return self.truth.inverse(x); // not reached for subject voxels: the lattice covers them
        }
        let i0 = q.map(|c| c.floor() as usize);
        let t = [0, 1, 2].map(|a| q[a] - i0[a] as f64);
        let [nx, ny, _] = self.shape;
        let mut d = [0.0f64; 3];
        for c in 0..2 {
            for b in 0..2 {
                for a in 0..2 {
                    let w = (if a == 1 { t[0] } else { 1.0 - t[0] })
                        * (if b == 1 { t[1] } else { 1.0 - t[1] })
                        * (if c == 1 { t[2] } else { 1.0 - t[2] });
                    let o = &self.offsets[(i0[0] + a) + nx * ((i0[1] + b) + ny * (i0[2] + c))];
                    for r in 0..3 {
                        d[r] += w * o[r] as f64;
                    }
                }
            }
        }
        [v[0] + d[0], v[1] + d[1], v[2] + d[2]]
    }
}
