//! PNG previews: a subject slice with the morphed mesh's outline (like the paper's Fig. 7).
//!
//! The slice is taken through the centre of the mesh along a voxel axis of the subject grid and drawn
//! with square pixels of the finest in-plane spacing (thick slices are stretched to their true size).

use serde::{Deserialize, Serialize};

use crate::mesh::overlap::rasterize_mesh;
use crate::mesh::Mesh;
use crate::volume::Volume;

/// The plane of a preview, by the subject grid's voxel axes (i ≈ L–R, j ≈ P–A, k ≈ I–S for an
/// axial acquisition).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Plane {
    /// Fixed i: the j–k plane.
    Sagittal,
    /// Fixed j: the i–k plane.
    Coronal,
    /// Fixed k: the i–j plane.
    Axial,
}

/// Encode a preview of `image` with the outline of `mesh` (LPS mm) as PNG bytes.
pub fn preview_png(image: &Volume, mesh: &Mesh, plane: Plane) -> Result<Vec<u8>, String> {
    let g = &image.geometry;
    let inside = rasterize_mesh(mesh, g);
    // Slice through the mesh centre.
    let centre = mesh.bounds().map(|(lo, hi)| [0, 1, 2].map(|a| 0.5 * (lo[a] + hi[a]))).unwrap_or(g.center());
    let c = g.world_to_index(centre);
    let (fixed, u, v) = match plane {
        Plane::Sagittal => (0, 1, 2),
        Plane::Coronal => (1, 0, 2),
        Plane::Axial => (2, 0, 1),
    };
    let at = (c[fixed].round().max(0.0) as usize).min(g.shape[fixed] - 1);
    let px = g.spacing[u].min(g.spacing[v]);
    let (w, h) = (
        ((g.shape[u] as f64 * g.spacing[u] / px).round() as usize).max(1),
        ((g.shape[v] as f64 * g.spacing[v] / px).round() as usize).max(1),
    );
    if w * h > 16_000_000 {
        return Err(format!("preview of {w}×{h} pixels is too large"));
    }
    let idx = |a: usize, b: usize| {
        let mut ijk = [0usize; 3];
        ijk[fixed] = at;
        ijk[u] = ((a as f64 * px / g.spacing[u]) as usize).min(g.shape[u] - 1);
        ijk[v] = ((b as f64 * px / g.spacing[v]) as usize).min(g.shape[v] - 1);
        ijk
    };
    let mut vals = Vec::with_capacity(w * h);
    let mut mask = Vec::with_capacity(w * h);
    for b in (0..h).rev() {
        for a in 0..w {
            let [i, j, k] = idx(a, b);
            vals.push(image.data[[i, j, k]]);
            mask.push(inside.data[[i, j, k]] > 0.5);
        }
    }
    let mut sorted: Vec<f32> = vals.iter().copied().filter(|x| x.is_finite()).collect();
    sorted.sort_by(f32::total_cmp);
    let q = |p: f64| sorted.get(((sorted.len().max(1) - 1) as f64 * p) as usize).copied().unwrap_or(0.0);
    let (lo, hi) = (q(0.01), q(0.995));
    let scale = if hi > lo { 255.0 / (hi - lo) } else { 1.0 };
    let mut rgb = vec![0u8; w * h * 3];
    for y in 0..h {
        for x in 0..w {
            let o = y * w + x;
            let grey = ((vals[o] - lo) * scale).clamp(0.0, 255.0) as u8;
            let edge = mask[o]
                && [(0i64, 1i64), (0, -1), (1, 0), (-1, 0)].iter().any(|(dx, dy)| {
                    let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                    xx < 0
                        || yy < 0
                        || xx >= w as i64
                        || yy >= h as i64
                        || !mask[yy as usize * w + xx as usize]
                });
            let px = if edge { [255, 60, 40] } else { [grey, grey, grey] };
            rgb[3 * o..3 * o + 3].copy_from_slice(&px);
        }
    }
    let mut out = Vec::new();
    let enc = image::codecs::png::PngEncoder::new(&mut out);
    image::ImageEncoder::write_image(enc, &rgb, w as u32, h as u32, image::ExtendedColorType::Rgb8)
        .map_err(|e| e.to_string())?;
    Ok(out)
}
