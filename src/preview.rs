//! PNG previews: a subject slice with the morphed mesh's outline and the warped atlas mask's
//! outline (like the paper's Fig. 7), readable at a glance.
//!
//! The slice is taken through the centre of the mesh along a voxel axis of the subject grid,
//! resampled (bilinear) to square pixels and to at least [`MIN_LONG_SIDE`] pixels on its long side
//! (thick slices are shown at their true size); the mesh outline is drawn in [`MESH_COLOUR`], the
//! warped atlas mask's in [`MASK_COLOUR`], with a scale bar and the plane's name.

use serde::{Deserialize, Serialize};

use crate::mesh::overlap::rasterize_mesh;
use crate::mesh::Mesh;
use crate::volume::Volume;

/// Fewest pixels on a preview's long side.
pub const MIN_LONG_SIDE: usize = 512;
/// Most pixels of a preview.
pub const MAX_PIXELS: usize = 16_000_000;
/// The morphed mesh's outline.
pub const MESH_COLOUR: [u8; 3] = [255, 60, 40];
/// The warped atlas mask's outline.
pub const MASK_COLOUR: [u8; 3] = [40, 220, 255];
/// The scale bar and the labels.
pub const LABEL_COLOUR: [u8; 3] = [255, 255, 255];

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

impl Plane {
    /// The name drawn on the preview.
    pub fn label(self) -> &'static str {
        match self {
            Plane::Sagittal => "SAGITTAL",
            Plane::Coronal => "CORONAL",
            Plane::Axial => "AXIAL",
        }
    }
}

/// A preview as RGB pixels, row by row.
#[derive(Debug, Clone, PartialEq)]
pub struct Picture {
    /// Width (pixels).
    pub width: usize,
    /// Height (pixels).
    pub height: usize,
    /// Millimetres per pixel.
    pub pixel_mm: f64,
    /// The scale bar's length (mm).
    pub bar_mm: f64,
    /// `width × height × 3` bytes.
    pub rgb: Vec<u8>,
}

/// Encode a preview of `image` with the outlines of `mesh` (LPS mm) and, when given, of the warped
/// atlas mask (on the subject grid) as PNG bytes.
pub fn preview_png(
    image: &Volume,
    mesh: &Mesh,
    warped_mask: Option<&Volume>,
    plane: Plane,
) -> Result<Vec<u8>, String> {
    let p = preview(image, mesh, warped_mask, plane)?;
    let mut out = Vec::new();
    let enc = image::codecs::png::PngEncoder::new(&mut out);
    image::ImageEncoder::write_image(
        enc,
        &p.rgb,
        p.width as u32,
        p.height as u32,
        image::ExtendedColorType::Rgb8,
    )
    .map_err(|e| e.to_string())?;
    Ok(out)
}

/// The preview's pixels.
pub fn preview(
    image: &Volume,
    mesh: &Mesh,
    warped_mask: Option<&Volume>,
    plane: Plane,
) -> Result<Picture, String> {
    let g = &image.geometry;
    if let Some(m) = warped_mask {
        if m.geometry.shape != g.shape {
            return Err("the warped atlas mask is not on the subject grid".into());
        }
    }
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
    let (extent_u, extent_v) = (g.shape[u] as f64 * g.spacing[u], g.shape[v] as f64 * g.spacing[v]);
    let native = g.spacing[u].min(g.spacing[v]);
    let pixel_mm = native.min(extent_u.max(extent_v) / MIN_LONG_SIDE as f64);
    let (w, h) =
        (((extent_u / pixel_mm).round() as usize).max(1), ((extent_v / pixel_mm).round() as usize).max(1));
    if w * h > MAX_PIXELS {
        return Err(format!("preview of {w}×{h} pixels is too large"));
    }
    // Output pixel (a, b) → continuous in-plane index (b counts up from the bottom row).
    let at_index = |a: usize, b: usize| {
        let x = ((a as f64 + 0.5) * pixel_mm / g.spacing[u] - 0.5).clamp(0.0, (g.shape[u] - 1) as f64);
        let y = ((b as f64 + 0.5) * pixel_mm / g.spacing[v] - 0.5).clamp(0.0, (g.shape[v] - 1) as f64);
        (x, y)
    };
    let voxel = |x: usize, y: usize| {
        let mut ijk = [0usize; 3];
        ijk[fixed] = at;
        ijk[u] = x;
        ijk[v] = y;
        ijk
    };
    let mut vals = Vec::with_capacity(w * h);
    let mut mesh_in = Vec::with_capacity(w * h);
    let mut mask_in = Vec::with_capacity(w * h);
    for b in (0..h).rev() {
        for a in 0..w {
            let (x, y) = at_index(a, b);
            let (x0, y0) = (x.floor() as usize, y.floor() as usize);
            let (x1, y1) = ((x0 + 1).min(g.shape[u] - 1), (y0 + 1).min(g.shape[v] - 1));
            let (fx, fy) = (x - x0 as f64, y - y0 as f64);
            let s = |xx, yy| {
                let [i, j, k] = voxel(xx, yy);
                f64::from(image.data[[i, j, k]])
            };
            let val = (1.0 - fy) * ((1.0 - fx) * s(x0, y0) + fx * s(x1, y0))
                + fy * ((1.0 - fx) * s(x0, y1) + fx * s(x1, y1));
            vals.push(val as f32);
            let [i, j, k] = voxel(x.round() as usize, y.round() as usize);
            mesh_in.push(inside.data[[i, j, k]] > 0.5);
            mask_in.push(warped_mask.is_some_and(|m| m.data[[i, j, k]] > 0.5));
        }
    }
    let mut sorted: Vec<f32> = vals.iter().copied().filter(|x| x.is_finite()).collect();
    sorted.sort_by(f32::total_cmp);
    let q = |p: f64| sorted.get(((sorted.len().max(1) - 1) as f64 * p) as usize).copied().unwrap_or(0.0);
    let (lo, hi) = (q(0.01), q(0.995));
    let scale = if hi > lo { 255.0 / (hi - lo) } else { 1.0 };
    let mut rgb = vec![0u8; w * h * 3];
    // Outlines 2 px wide on previews upsampled past their native pixels, else 1.
    let width = if pixel_mm < native * 0.75 { 2 } else { 1 };
    let edge = |m: &[bool], x: usize, y: usize| {
        m[y * w + x]
            && (1..=width as i64).any(|r| {
                [(0i64, r), (0, -r), (r, 0), (-r, 0)].iter().any(|(dx, dy)| {
                    let (xx, yy) = (x as i64 + dx, y as i64 + dy);
                    xx < 0 || yy < 0 || xx >= w as i64 || yy >= h as i64 || !m[yy as usize * w + xx as usize]
                })
            })
    };
    for y in 0..h {
        for x in 0..w {
            let o = y * w + x;
            let grey = ((vals[o] - lo) * scale).clamp(0.0, 255.0) as u8;
            let px = if edge(&mesh_in, x, y) {
                MESH_COLOUR
            } else if edge(&mask_in, x, y) {
                MASK_COLOUR
            } else {
                [grey, grey, grey]
            };
            rgb[3 * o..3 * o + 3].copy_from_slice(&px);
        }
    }
    let mut picture = Picture { width: w, height: h, pixel_mm, bar_mm: bar_mm(w as f64 * pixel_mm), rgb };
    annotate(&mut picture, plane);
    Ok(picture)
}

/// A round scale-bar length: about a fifth of the width.
fn bar_mm(width_mm: f64) -> f64 {
    let target = width_mm / 5.0;
    [1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 200.0].into_iter().rev().find(|&b| b <= target).unwrap_or(1.0)
}

/// The plane's name at the top left, the scale bar and its length at the bottom left.
fn annotate(p: &mut Picture, plane: Plane) {
    let glyph = (p.width / 170).clamp(1, 4);
    let margin = 4 * glyph;
    draw_text(p, plane.label(), margin, margin, glyph);
    let bar_px = (p.bar_mm / p.pixel_mm).round() as usize;
    let thick = 2 * glyph;
    let y0 = p.height.saturating_sub(margin + thick);
    for y in y0..(y0 + thick).min(p.height) {
        for x in margin..(margin + bar_px).min(p.width) {
            set(p, x, y, LABEL_COLOUR);
        }
    }
    let label = format!("{} MM", p.bar_mm as u32);
    draw_text(p, &label, margin, y0.saturating_sub(9 * glyph), glyph);
}

fn set(p: &mut Picture, x: usize, y: usize, c: [u8; 3]) {
    if x < p.width && y < p.height {
        let o = 3 * (y * p.width + x);
        p.rgb[o..o + 3].copy_from_slice(&c);
    }
}

/// 5×7 glyphs (one byte per row, bit 4 the left column) of the characters previews write.
fn glyph_rows(c: char) -> [u8; 7] {
    match c {
        'A' => [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x19, 0x15, 0x13, 0x11, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        _ => [0; 7],
    }
}

/// Text in [`LABEL_COLOUR`] on a dark box, each glyph pixel `scale` × `scale` pixels.
fn draw_text(p: &mut Picture, text: &str, x0: usize, y0: usize, scale: usize) {
    let advance = 6 * scale;
    let (bw, bh) = (text.chars().count() * advance + 2 * scale, 9 * scale);
    for y in y0..y0 + bh {
        for x in x0..x0 + bw {
            if x < p.width && y < p.height {
                let o = 3 * (y * p.width + x);
                for c in &mut p.rgb[o..o + 3] {
                    *c /= 3;
                }
            }
        }
    }
    for (n, ch) in text.chars().enumerate() {
        for (row, bits) in glyph_rows(ch).iter().enumerate() {
            for col in 0..5 {
                if bits & (0x10 >> col) != 0 {
                    for dy in 0..scale {
                        for dx in 0..scale {
                            let x = x0 + scale + n * advance + col * scale + dx;
                            let y = y0 + scale + row * scale + dy;
                            set(p, x, y, LABEL_COLOUR);
                        }
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::{Cell, CellKind};
    use crate::volume::Geometry;

    /// A 64 × 64 × 16 grid of 1 × 1 × 4 mm, a cube mesh of 20 mm in its middle, a mask of 30 mm.
    fn scene() -> (Volume, Mesh, Volume) {
        let g = Geometry::new([64, 64, 16], [1.0, 1.0, 4.0], [0.0; 3]).unwrap();
        let image = Volume::from_fn(g.clone(), |i, j, _| ((i + j) % 7) as f32);
        let (lo, hi) = (22.0, 42.0);
        let mut points = Vec::new();
        for z in [12.0, 52.0] {
            for (x, y) in [(lo, lo), (hi, lo), (hi, hi), (lo, hi)] {
                points.push([x, y, z]);
            }
        }
        let mesh = Mesh {
            points,
            cells: vec![Cell::new(CellKind::Hexahedron, &[0, 1, 2, 3, 4, 5, 6, 7]).unwrap()],
            ..Default::default()
        };
        let mask = Volume::from_fn(
            g,
            |i, j, _| if (17..47).contains(&i) && (17..47).contains(&j) { 1.0 } else { 0.0 },
        );
        (image, mesh, mask)
    }

    #[test]
    fn previews_are_square_pixelled_at_least_512_wide_with_both_outlines_and_a_true_scale_bar() {
        let (image, mesh, mask) = scene();
        for plane in [Plane::Sagittal, Plane::Coronal, Plane::Axial] {
            let p = preview(&image, &mesh, Some(&mask), plane).unwrap();
            assert!(p.width.max(p.height) >= MIN_LONG_SIDE, "{plane:?}: {}×{}", p.width, p.height);
            // True proportions: 64 mm × 64 mm (axial) or 64 mm × 64 mm of 16 × 4 mm slices.
            assert!((p.width as f64 * p.pixel_mm - 64.0).abs() <= p.pixel_mm, "{plane:?}");
            assert!((p.height as f64 * p.pixel_mm - 64.0).abs() <= p.pixel_mm, "{plane:?}");
            let count = |c: [u8; 3]| p.rgb.chunks(3).filter(|px| *px == c).count();
            assert!(count(MESH_COLOUR) > 100, "{plane:?}: the mesh outline");
            if plane == Plane::Axial {
                assert!(count(MASK_COLOUR) > 100, "the mask outline");
            }
            // The scale bar: a row of label pixels as long as bar_mm in pixels.
            let bar_px = (p.bar_mm / p.pixel_mm).round() as usize;
            let longest = (0..p.height)
                .map(|y| {
                    let mut run = 0;
                    let mut best = 0;
                    for x in 0..p.width {
                        let o = 3 * (y * p.width + x);
                        if p.rgb[o..o + 3] == LABEL_COLOUR {
                            run += 1;
                            best = best.max(run);
                        } else {
                            run = 0;
                        }
                    }
                    best
                })
                .max()
                .unwrap();
            assert_eq!(longest, bar_px, "{plane:?}: a {} mm bar at {} mm/px", p.bar_mm, p.pixel_mm);
        }
        assert!(preview_png(&image, &mesh, None, Plane::Axial).unwrap().starts_with(b"\x89PNG"));
    }
}
