//! Fibre directions per element and the active strain of activated elements.
//!
//! The atlas' fibres are polylines through mesh nodes (`tongue_muscles.json`: point indices below the
//! first extra point are nodes). An element of muscle M takes the direction of the segment of M's
//! fibres — both ends mesh nodes — nearest to its centroid (point-to-segment distance; the first such
//! segment on ties). The segment is taken between the *current* node positions, so on a morphed mesh
//! the direction is the atlas direction pushed forward by the morph (to first order along the segment,
//! exactly for an affine morph) — no per-element array needs to travel with the mesh.
//!
//! The active stretch of an element with contraction `e` along fibre `f` is the isochoric
//! `U = (1 − e) f⊗f + (1 − e)^(−1/2) (I − f⊗f)` ([`super`]); with several activated muscles over one
//! element, the expansion tensors `U − I` add, and the sum's eigenvectors and eigenvalues are the
//! orientation and orthotropic coefficients written to the deck.

use std::collections::BTreeMap;

use nalgebra::{Matrix3, SymmetricEigen};

use super::{cell_centroid, dot, sub, unit, FeError, FeSpec};
use crate::io::mesh_formats::muscles::MuscleFile;
use crate::mesh::Mesh;

/// Distance (mm) from `p` to the segment `a`–`b`.
fn segment_distance(p: [f64; 3], a: [f64; 3], b: [f64; 3]) -> f64 {
    let ab = sub(b, a);
    let l2 = dot(ab, ab);
    let t = if l2 > 0.0 { (dot(sub(p, a), ab) / l2).clamp(0.0, 1.0) } else { 0.0 };
    let q = [a[0] + t * ab[0], a[1] + t * ab[1], a[2] + t * ab[2]];
    let d = sub(p, q);
    dot(d, d).sqrt()
}

/// The fibre direction (unit, sign arbitrary) of each cell of muscle `name`, from the fibres of `file`
/// (see the module documentation). The muscle's cells are the mesh's element set `name`.
pub fn muscle_fibre_directions(
    mesh: &Mesh,
    file: &MuscleFile,
    name: &str,
) -> Result<BTreeMap<u32, [f64; 3]>, FeError> {
    let nodes = mesh.points.len().min(file.first_extra_point);
    let segments: Vec<([f64; 3], [f64; 3])> = file
        .muscles
        .iter()
        .filter(|m| m.name == name)
        .flat_map(|m| m.fibres.iter())
        .flat_map(|f| f.windows(2))
        .filter(|w| (w[0] as usize) < nodes && (w[1] as usize) < nodes && w[0] != w[1])
        .map(|w| (mesh.points[w[0] as usize], mesh.points[w[1] as usize]))
        .collect();
    let cells = mesh.element_sets.get(name).map(Vec::as_slice).unwrap_or(&[]);
    let mut out = BTreeMap::new();
    for &c in cells {
        let centre = cell_centroid(mesh, &mesh.cells[c as usize]);
        // `min_by` keeps the first of equally near segments.
        let best = segments
            .iter()
            .map(|&(a, b)| (segment_distance(centre, a, b), a, b))
            .min_by(|x, y| x.0.total_cmp(&y.0));
        let dir = best.and_then(|(_, a, b)| unit(sub(b, a)));
        let dir = dir.ok_or_else(|| FeError::NoFibre { muscle: name.to_string(), cell: c })?;
        out.insert(c, dir);
    }
    Ok(out)
}

/// An activated element's expansion: orientation (rows: local axes 1, 2, 3, right-handed) and the
/// orthotropic expansion coefficients along them (`U = I + Σ αᵢ aᵢ⊗aᵢ`), ascending (axis 1 = the
/// most contracted direction, the fibre when one muscle acts).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActiveExpansion {
    /// Local axes (unit rows).
    pub axes: [[f64; 3]; 3],
    /// Expansion coefficients along the axes (dimensionless).
    pub alpha: [f64; 3],
}

/// The expansion tensor `U − I` of contraction `e` along unit fibre `f`.
pub fn contraction_tensor(f: [f64; 3], e: f64) -> Matrix3<f64> {
    let ff = Matrix3::from_fn(|r, c| f[r] * f[c]);
    let across = 1.0 / (1.0 - e).sqrt() - 1.0;
    ff * (-e) + (Matrix3::identity() - ff) * across
}

/// The activated elements of `spec` on `mesh` (cells of activated muscles, less the passive regions),
/// with their expansion.
pub fn active_expansions(
    mesh: &Mesh,
    file: &MuscleFile,
    spec: &FeSpec,
) -> Result<BTreeMap<u32, ActiveExpansion>, FeError> {
    let mut passive = std::collections::HashSet::new();
    for p in &spec.passive {
        passive.extend(p.cells(mesh, &spec.axes)?);
    }
    let mut sum: BTreeMap<u32, Matrix3<f64>> = BTreeMap::new();
    for a in &spec.activations {
        let cells = a.muscle.cells(mesh, &spec.axes)?;
        // Each cell takes the fibre of its own set(s) among those the selector names.
        let names = a.muscle.set_names(mesh)?;
        for name in names {
            let dirs = muscle_fibre_directions(mesh, file, &name)?;
            for (c, f) in dirs {
                if cells.binary_search(&c).is_ok() && !passive.contains(&c) {
                    *sum.entry(c).or_insert_with(Matrix3::zeros) += contraction_tensor(f, a.level);
                }
            }
        }
    }
    Ok(sum.into_iter().map(|(c, m)| (c, decompose(m))).collect())
}

fn decompose(m: Matrix3<f64>) -> ActiveExpansion {
    let eig = SymmetricEigen::new(m);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&i, &j| eig.eigenvalues[i].total_cmp(&eig.eigenvalues[j]));
    let col = |i: usize| [eig.eigenvectors[(0, i)], eig.eigenvectors[(1, i)], eig.eigenvectors[(2, i)]];
    let (a1, a2) = (col(order[0]), col(order[1]));
    let a3 = super::cross(a1, a2);
    ActiveExpansion {
        axes: [a1, a2, a3],
        alpha: [eig.eigenvalues[order[0]], eig.eigenvalues[order[1]], eig.eigenvalues[order[2]]],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_muscle_gives_the_fibre_and_the_isochoric_coefficients() {
        let f = unit([1.0, 2.0, 2.0]).unwrap();
        let x = decompose(contraction_tensor(f, 0.19));
        assert!((dot(x.axes[0], f).abs() - 1.0).abs() < 1e-12, "{:?}", x.axes[0]);
        assert!((x.alpha[0] + 0.19).abs() < 1e-12);
        // 1/√0.81 − 1 = 1/0.9 − 1.
        assert!((x.alpha[1] - (1.0 / 0.9 - 1.0)).abs() < 1e-12 && (x.alpha[2] - x.alpha[1]).abs() < 1e-12);
        let volume = (1.0 + x.alpha[0]) * (1.0 + x.alpha[1]) * (1.0 + x.alpha[2]);
        assert!((volume - 1.0).abs() < 1e-12, "{volume}");
        let det = dot(super::super::cross(x.axes[0], x.axes[1]), x.axes[2]);
        assert!((det - 1.0).abs() < 1e-12);
        assert!((segment_distance([0.0, 1.0, 0.0], [0.0; 3], [2.0, 0.0, 0.0]) - 1.0).abs() < 1e-15);
        assert!((segment_distance([3.0, 0.0, 0.0], [0.0; 3], [2.0, 0.0, 0.0]) - 1.0).abs() < 1e-15);
    }
}
