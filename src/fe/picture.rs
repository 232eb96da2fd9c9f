//! A PNG of a displacement map: the mesh's nodes seen from the front (left: the subject's right on
//! the viewer's left, as facing the patient) and from the subject's right side (right panel, front to
//! the left), each node a dot coloured by its displacement magnitude, from dark blue (0) through green
//! to yellow (`scale_mm`, or the largest magnitude when `scale_mm` is `None`). Nodes nearer the viewer
//! are drawn last. 4 pixels per millimetre.

use image::{ImageBuffer, Rgb};

use super::{dot, Axes, FeError};
use crate::mesh::Mesh;

/// Pixels per millimetre.
const PX_PER_MM: f64 = 4.0;
/// Margin around each panel (px).
const MARGIN: u32 = 12;
/// Dot radius (px).
const DOT: i64 = 3;

/// A viridis-like colour ramp, `t` in [0, 1].
fn colour(t: f64) -> Rgb<u8> {
    const STOPS: [[f64; 3]; 5] = [
        [68.0, 1.0, 84.0],
        [59.0, 82.0, 139.0],
        [33.0, 145.0, 140.0],
        [94.0, 201.0, 98.0],
        [253.0, 231.0, 37.0],
    ];
    let x = t.clamp(0.0, 1.0) * (STOPS.len() - 1) as f64;
    let i = (x.floor() as usize).min(STOPS.len() - 2);
    let f = x - i as f64;
    Rgb([0, 1, 2].map(|c| (STOPS[i][c] + f * (STOPS[i + 1][c] - STOPS[i][c])).round() as u8))
}

/// The PNG bytes of the two views of displacement `u` (mm per node) on `mesh`.
pub fn displacement_png(
    mesh: &Mesh,
    u: &[[f64; 3]],
    axes: &Axes,
    scale_mm: Option<f64>,
) -> Result<Vec<u8>, FeError> {
    let right = axes.right();
    let mag: Vec<f64> = u.iter().map(|d| dot(*d, *d).sqrt()).collect();
    let scale = scale_mm.unwrap_or_else(|| mag.iter().copied().fold(0.0, f64::max)).max(1e-12);
    // (horizontal, vertical, depth towards the viewer) of each view.
    let views: [([f64; 3], [f64; 3]); 2] =
        [(right.map(|v| -v), axes.anterior), (axes.anterior.map(|v| -v), right)];
    let extent = |dir: [f64; 3]| {
        mesh.points.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), p| {
            let v = dot(*p, dir);
            (lo.min(v), hi.max(v))
        })
    };
    let (s_lo, s_hi) = extent(axes.superior);
    let height = ((s_hi - s_lo) * PX_PER_MM).ceil() as u32 + 2 * MARGIN;
    let widths: Vec<(f64, u32)> = views
        .iter()
        .map(|(h, _)| {
            let (lo, hi) = extent(*h);
            (lo, ((hi - lo) * PX_PER_MM).ceil() as u32 + 2 * MARGIN)
        })
        .collect();
    let width = widths.iter().map(|w| w.1).sum::<u32>();
    let mut img = ImageBuffer::from_pixel(width.max(1), height.max(1), Rgb([255u8, 255, 255]));
    let mut x0 = 0u32;
    for ((h, depth), (h_lo, w)) in views.iter().zip(&widths) {
        let mut order: Vec<usize> = (0..mesh.points.len()).collect();
        order.sort_by(|&a, &b| dot(mesh.points[a], *depth).total_cmp(&dot(mesh.points[b], *depth)));
        for n in order {
            let p = mesh.points[n];
            let cx = x0 as i64 + MARGIN as i64 + ((dot(p, *h) - h_lo) * PX_PER_MM).round() as i64;
            let cy =
                height as i64 - MARGIN as i64 - ((dot(p, axes.superior) - s_lo) * PX_PER_MM).round() as i64;
            let c = colour(mag.get(n).copied().unwrap_or(0.0) / scale);
            for dy in -DOT..=DOT {
                for dx in -DOT..=DOT {
                    let (x, y) = (cx + dx, cy + dy);
                    if dx * dx + dy * dy <= DOT * DOT
                        && x >= 0
                        && y >= 0
                        && (x as u32) < width
                        && (y as u32) < height
                    {
                        img.put_pixel(x as u32, y as u32, c);
                    }
                }
            }
        }
        x0 += w;
    }
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).map_err(|e| FeError::BadValue(format!("PNG: {e}")))?;
    Ok(out.into_inner())
}
