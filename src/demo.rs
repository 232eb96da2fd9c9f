//! The demo: the whole job on the embedded default, with a known answer.
//!
//! The `demo-tongue` atlas is the ArtiSynth/ICP hexahedral tongue FE mesh carried in `assets/tongue/`
//! (with its licence and citations) and an MR-like atlas image synthesised around it: the mesh is
//! rasterised, its muscles get slightly different intensities and a smooth fibre-like texture, and
//! soft tissue surrounds it. A synthetic subject is made from the atlas by a known smooth
//! diffeomorphism plus a small affine motion, resampled onto 1×1×5 mm slices, with another scanner's
//! intensity scale, a bias field and noise. The pipeline then runs as for a real patient and the
//! morphed nodes are compared with where the known deformation put them.

use crate::io::mesh_formats::{read_mesh_bytes, MeshFormat, ReadOptions};
use crate::mesh::overlap::rasterize_mesh;
use crate::mesh::Mesh;
use crate::phantom::SmoothWarp;
use crate::volume::pyramid::gaussian_smooth;
use crate::volume::{Geometry, Volume};

/// The tongue FE mesh (VTK legacy, LPS mm) carried in the repository.
pub const TONGUE_MESH_VTK: &[u8] = include_bytes!("../assets/tongue/tongue_hex.vtk");
/// Its 21 muscles and fibres (see `assets/tongue/LICENSE-ArtiSynth-Models.md`).
pub const TONGUE_MUSCLES_JSON: &[u8] = include_bytes!("../assets/tongue/tongue_muscles.json");

/// The demo atlas: image and mesh in one LPS frame (mm).
pub struct DemoAtlas {
    /// MR-like atlas image.
    pub image: Volume,
    /// Binary tongue mask on the atlas grid.
    pub mask: Volume,
    /// The atlas FE mesh.
    pub mesh: Mesh,
}

/// The known atlas → subject map of the demo: a small affine motion after a smooth warp.
#[derive(Debug, Clone, Copy)]
pub struct DemoTruth {
    warp: SmoothWarp,
    centre: [f64; 3],
    /// Rotation about the LPS z axis (rad).
    pub rotation_rad: f64,
    /// Isotropic scale about the centre.
    pub scale: f64,
    /// Translation (mm).
    pub translation_mm: [f64; 3],
}

impl DemoTruth {
    /// Where an atlas point (mm) lies in the subject (mm).
    pub fn apply(&self, y: [f64; 3]) -> [f64; 3] {
        let w = self.warp.apply([y[0] - self.centre[0], y[1] - self.centre[1], y[2] - self.centre[2]]);
        let (c, s) = (self.rotation_rad.cos(), self.rotation_rad.sin());
        let r = [c * w[0] - s * w[1], s * w[0] + c * w[1], w[2]];
        [0, 1, 2].map(|a| self.centre[a] + self.scale * r[a] + self.translation_mm[a])
    }

    /// The inverse map (subject → atlas) by fixed-point iteration on the smooth part (mm).
    pub fn inverse(&self, x: [f64; 3]) -> [f64; 3] {
        let (c, s) = (self.rotation_rad.cos(), self.rotation_rad.sin());
        let q = [0, 1, 2].map(|a| (x[a] - self.centre[a] - self.translation_mm[a]) / self.scale);
        let w = [c * q[0] + s * q[1], -s * q[0] + c * q[1], q[2]];
        // Solve v + u(v) = w.
        let mut v = w;
        for _ in 0..100 {
            let u = self.warp.displacement(v);
            let next = [w[0] - u[0], w[1] - u[1], w[2] - u[2]];
            let d = (0..3).map(|a| (next[a] - v[a]).abs()).fold(0.0, f64::max);
            v = next;
            if d < 1e-10 {
                break;
            }
        }
        [v[0] + self.centre[0], v[1] + self.centre[1], v[2] + self.centre[2]]
    }
}

/// Errors of the demo set-up.
#[derive(Debug, thiserror::Error)]
pub enum DemoError {
    /// The embedded mesh did not parse (a build defect).
    #[error("embedded tongue mesh: {0}")]
    Mesh(String),
    /// Smoothing failed.
    #[error("demo image: {0}")]
    Image(String),
}

/// Read the embedded tongue mesh.
pub fn tongue_mesh() -> Result<Mesh, DemoError> {
    read_mesh_bytes(TONGUE_MESH_VTK, MeshFormat::Vtk, &ReadOptions::default())
        .map_err(|e| DemoError::Mesh(e.to_string()))
}

/// The atlas' anatomy: what its image is synthesised from, so that other "scanners" can image the same
/// anatomy with another contrast (the validation set's subjects do).
#[derive(Debug, Clone)]
pub struct AtlasAnatomy {
    /// Tongue fraction (the rasterised mesh, Gaussian-smoothed by 1.2 mm) on the atlas grid.
    pub soft: Volume,
    /// The primary muscle label of each atlas voxel (0 outside the tongue).
    pub muscle: Volume,
    /// Centre of the mesh's bounding box (LPS mm): the analytic textures are centred on it.
    pub centre: [f64; 3],
}

/// An MR contrast: how one scanner turns the anatomy's tissues into intensities. Each tissue has its
/// own response `scale · ref · (v / ref)^gamma`, so two contrasts differ by more than one global
/// intensity map.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Contrast {
    /// Intensity of air.
    pub background: f64,
    /// Soft tissue around the tongue: base level, and amplitudes of its two smooth textures.
    pub tissue: [f64; 3],
    /// Tongue: base level, fibre texture amplitude, step per muscle label, and the label modulus.
    pub tongue: [f64; 4],
    /// Response of soft tissue: `[scale, gamma]` about the tissue base level.
    pub tissue_response: [f64; 2],
    /// Response of the tongue: `[scale, gamma]` about the tongue base level.
    pub tongue_response: [f64; 2],
}

impl Contrast {
    /// The atlas' own contrast (linear responses).
    pub const ATLAS: Contrast = Contrast {
        background: 20.0,
        tissue: [140.0, 25.0, 15.0],
        tongue: [270.0, 60.0, 6.0, 7.0],
        tissue_response: [1.0, 1.0],
        tongue_response: [1.0, 1.0],
    };

    /// Intensity at offset `q` (mm) from the anatomy's centre, with tongue fraction `t` and muscle
    /// label `m`.
    pub fn value(&self, q: [f64; 3], t: f64, m: f64) -> f64 {
        let fibres = (q[0] / 5.0 + q[2] / 9.0).sin() * (q[1] / 6.5).cos();
        let [tb, ta, tc] = self.tissue;
        let tissue = tb + ta * (q[1] / 11.0).sin() * (q[2] / 9.0).cos() + tc * (q[0] / 13.0).cos();
        let head =
            1.0 / (1.0 + ((q[0] / 60.0).powi(2) + (q[1] / 58.0).powi(2) + (q[2] / 55.0).powi(2) - 1.0).exp());
        let [gb, gf, gs, gm] = self.tongue;
        let tongue = gb + gf * fibres + gs * (m % gm);
        let respond = |v: f64, base: f64, [scale, gamma]: [f64; 2]| {
            if gamma == 1.0 {
                scale * v
            } else {
                scale * base * (v.max(0.0) / base).powf(gamma)
            }
        };
        let tissue = respond(tissue, tb, self.tissue_response);
        let tongue = respond(tongue, gb, self.tongue_response);
        self.background + head * ((1.0 - t) * tissue + t * tongue)
    }
}

impl AtlasAnatomy {
    /// The intensity a scanner with contrast `c` records at an atlas point `y` (mm): the tongue
    /// fraction by trilinear and the muscle label by nearest-neighbour sampling (0 outside the atlas
    /// grid, where only the analytic head remains).
    pub fn intensity(&self, y: [f64; 3], c: &Contrast) -> f64 {
        let t = self.soft.sample_linear_world(y).unwrap_or(0.0) as f64;
        let m = self.muscle.sample_nearest_world(y).unwrap_or(0.0) as f64;
        c.value([y[0] - self.centre[0], y[1] - self.centre[1], y[2] - self.centre[2]], t, m)
    }
}

/// Build the demo atlas around the tongue mesh: a 1×1×2 mm grid covering the mesh with a 25 mm margin.
pub fn demo_atlas() -> Result<DemoAtlas, DemoError> {
    demo_atlas_with_anatomy().map(|(atlas, _)| atlas)
}

/// Margin (mm) of the demo atlas' image around the mesh.
pub const DEMO_ATLAS_MARGIN_MM: f64 = 25.0;

/// The demo atlas and the anatomy its image was synthesised from.
pub fn demo_atlas_with_anatomy() -> Result<(DemoAtlas, AtlasAnatomy), DemoError> {
    atlas_with_margin(DEMO_ATLAS_MARGIN_MM)
}

/// The demo atlas on a 1×1×2 mm grid covering the mesh with `margin` mm on every side (a wider one
/// images more of the analytic head around the tongue), and its anatomy.
pub fn atlas_with_margin(margin: f64) -> Result<(DemoAtlas, AtlasAnatomy), DemoError> {
    let mesh = tongue_mesh()?;
    let (lo, hi) = mesh.bounds().ok_or_else(|| DemoError::Mesh("empty mesh".into()))?;
    let spacing = [1.0, 1.0, 2.0];
    let origin = [0, 1, 2].map(|a| lo[a] - margin);
    let shape = [0, 1, 2].map(|a| ((hi[a] - lo[a] + 2.0 * margin) / spacing[a]).ceil() as usize + 1);
    let g = Geometry::new(shape, spacing, origin).map_err(|e| DemoError::Image(e.to_string()))?;
    let mask = rasterize_mesh(&mesh, &g);
    let soft = gaussian_smooth(&mask, [1.2, 1.2, 1.2]).map_err(|e| DemoError::Image(e.to_string()))?;
    // Per-muscle contrast: the primary muscle of the cell each voxel falls in (via a label raster).
    let muscle = muscle_raster(&mesh, &g);
    let centre = [0, 1, 2].map(|a| 0.5 * (lo[a] + hi[a]));
    let image = Volume::from_fn(g.clone(), |i, j, k| {
        let p = g.index_to_world([i as f64, j as f64, k as f64]);
        let q = [p[0] - centre[0], p[1] - centre[1], p[2] - centre[2]];
        let t = soft.data[[i, j, k]] as f64;
        let m = muscle.data[[i, j, k]] as f64;
        Contrast::ATLAS.value(q, t, m) as f32
    });
    Ok((DemoAtlas { image, mask, mesh }, AtlasAnatomy { soft, muscle, centre }))
}

/// Each voxel of `g` inside the mesh labelled with the cell's `muscle_primary` (0 outside).
fn muscle_raster(mesh: &Mesh, g: &Geometry) -> Volume {
    let Some(a) = mesh.cell_data.iter().find(|a| a.name == "muscle_primary" && a.components == 1) else {
        return Volume::zeros(g.clone());
    };
    // Rasterise each primary muscle as its own sub-mesh and keep the label (muscles are few).
    let mut out = Volume::zeros(g.clone());
    let mut labels: Vec<i64> = a.values.iter().map(|v| *v as i64).collect();
    labels.sort_unstable();
    labels.dedup();
    for l in labels.into_iter().filter(|l| *l > 0) {
        let mut sub = mesh.clone();
        sub.cells =
            mesh.cells.iter().zip(&a.values).filter(|(_, v)| **v as i64 == l).map(|(c, _)| *c).collect();
        sub.cell_data.clear();
        sub.element_sets.clear();
        let r = rasterize_mesh(&sub, g);
        for (o, v) in out.as_mut_slice().iter_mut().zip(r.as_slice()) {
            if *v > 0.5 {
                *o = l as f32;
            }
        }
    }
    out
}

/// The demo's known deformation, centred on the atlas mesh.
pub fn demo_truth(atlas: &DemoAtlas) -> DemoTruth {
    let (lo, hi) = atlas.mesh.bounds().unwrap_or(([0.0; 3], [0.0; 3]));
    DemoTruth {
        warp: SmoothWarp { amplitude_mm: 3.0, wavelength_mm: 18.0 },
        centre: [0, 1, 2].map(|a| 0.5 * (lo[a] + hi[a])),
        rotation_rad: 4f64.to_radians(),
        scale: 1.04,
        translation_mm: [3.0, -2.0, 4.0],
    }
}

/// The synthetic subject: the atlas moved by `truth`, on 1×1×5 mm slices, from another "scanner"
/// (intensity ×0.8 + 35, a smooth ±8 % bias field, Gaussian-like noise of σ ≈ 4).
pub fn demo_subject(atlas: &DemoAtlas, truth: &DemoTruth) -> (Volume, Volume) {
    let ga = &atlas.image.geometry;
    let spacing = [1.0, 1.0, 5.0];
    let extent = [0, 1, 2].map(|a| (ga.shape[a] as f64 - 1.0) * ga.spacing[a]);
    let shape = [0, 1, 2].map(|a| (extent[a] / spacing[a]).round() as usize + 1);
    let g = Geometry::new(shape, spacing, ga.origin).expect("demo subject geometry is valid");
    let mut seed = 0x9e37_79b9_7f4a_7c15u64;
    let noise: Vec<f32> = (0..g.len())
        .map(|_| {
            // Sum of 4 uniforms: close to a Gaussian, σ = 4.
            let mut s = 0.0;
            for _ in 0..4 {
                seed ^= seed << 13;
                seed ^= seed >> 7;
                seed ^= seed << 17;
                s += (seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
            }
            (s * 4.0 * (12.0f64 / 4.0).sqrt()) as f32
        })
        .collect();
    let c = ga.center();
    let image = Volume::from_fn(g.clone(), |i, j, k| {
        let x = g.index_to_world([i as f64, j as f64, k as f64]);
        let y = truth.inverse(x);
        let v = atlas.image.sample_linear_world(y).unwrap_or(20.0) as f64;
        let bias = 1.0 + 0.08 * ((x[0] - c[0]) / 70.0).sin() * ((x[2] - c[2]) / 60.0).cos();
        (bias * (0.8 * v + 35.0)) as f32 + noise[g.offset(i, j, k)]
    });
    let mask = Volume::from_fn(g.clone(), |i, j, k| {
        let x = g.index_to_world([i as f64, j as f64, k as f64]);
        atlas.mask.sample_nearest_world(truth.inverse(x)).unwrap_or(0.0)
    });
    (image, mask)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn truth_inverse_round_trips() {
        let atlas = demo_atlas().unwrap();
        let t = demo_truth(&atlas);
        for p in atlas.mesh.points.iter().step_by(97) {
            let q = t.inverse(t.apply(*p));
            assert!((0..3).all(|a| (q[a] - p[a]).abs() < 1e-8));
        }
        // The rasterised tongue has the mesh's volume (102,292 mm³) within 3 %.
        let n = atlas.mask.as_slice().iter().filter(|v| **v > 0.5).count() as f64 * 2.0;
        assert!((n - 102_291.7).abs() < 0.03 * 102_291.7, "{n}");
    }
}
