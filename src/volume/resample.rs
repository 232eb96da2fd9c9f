//! Resampling a volume onto another grid (both in the LPS world frame, mm).

use rayon::prelude::*;

use super::{Geometry, Volume};

/// How values between voxel centres are computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Interpolation {
    /// Nearest voxel (labels and masks).
    Nearest,
    /// Trilinear (intensities).
    Linear,
}

/// Resample `src` onto `target` through a point map `world_map` (target LPS mm → source LPS mm).
/// Points that fall outside `src` get `background`. Parallel over slices.
pub fn resample<F>(
    src: &Volume,
    target: &Geometry,
    interp: Interpolation,
    background: f32,
    world_map: F,
) -> Volume
where
    F: Fn([f64; 3]) -> [f64; 3] + Sync,
{
    let mut out = Volume::zeros(target.clone());
    let [nx, ny, _] = target.shape;
    let to_src = src.geometry.world_to_index_map();
    out.as_mut_slice().par_chunks_mut(nx * ny).enumerate().for_each(|(k, slice)| {
        for j in 0..ny {
            for i in 0..nx {
                let p = world_map(target.index_to_world([i as f64, j as f64, k as f64]));
                let ijk = to_src.apply(p);
                let v = match interp {
                    Interpolation::Nearest => src.sample_nearest(ijk),
                    Interpolation::Linear => src.sample_linear(ijk),
                };
                slice[i + nx * j] = v.unwrap_or(background);
            }
        }
    });
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_resample_onto_finer_oblique_grid_keeps_linear_field() {
        let g = Geometry::new([8, 8, 4], [1.0, 1.0, 5.0], [0.0, 0.0, 0.0]).unwrap();
        // value = world x + 2 world y + 0.5 world z: linear, so trilinear is exact.
        let src = Volume::from_fn(g.clone(), |i, j, k| (i as f32) + 2.0 * j as f32 + 0.5 * 5.0 * k as f32);
        let a = 10f64.to_radians();
        let dir = [[a.cos(), 0.0, a.sin()], [0.0, 1.0, 0.0], [-a.sin(), 0.0, a.cos()]];
        let t = Geometry::with_direction([5, 5, 5], [0.7, 0.9, 1.3], [1.0, 1.0, 2.0], dir).unwrap();
        let out = resample(&src, &t, Interpolation::Linear, -1.0, |p| p);
        for k in 0..5 {
            for j in 0..5 {
                for i in 0..5 {
                    let w = t.index_to_world([i as f64, j as f64, k as f64]);
                    let want = if src.sample_linear_world(w).is_some() {
                        (w[0] + 2.0 * w[1] + 0.5 * w[2]) as f32
                    } else {
                        -1.0
                    };
                    assert!((out.data[[i, j, k]] - want).abs() < 1e-4);
                }
            }
        }
    }

    #[test]
    fn translation_map_shifts_content() {
        let g = Geometry::new([6, 6, 6], [2.0, 2.0, 2.0], [0.0, 0.0, 0.0]).unwrap();
        let src = Volume::from_fn(g.clone(), |i, _, _| i as f32);
        // target point x samples the source at x + 2 mm = one voxel along i.
        let out = resample(&src, &g, Interpolation::Nearest, 0.0, |p| [p[0] + 2.0, p[1], p[2]]);
        assert_eq!(out.data[[0, 3, 3]], 1.0);
        assert_eq!(out.data[[4, 0, 0]], 5.0);
    }
}
