//! Point sampling of a [`Volume`]: nearest neighbour and trilinear, in voxel or LPS world coordinates.
//!
//! A continuous index is inside the volume when every coordinate lies in `[-0.5, n - 0.5]` (the voxel
//! footprints, as ITK decides); such a point is interpolated with edge values repeated. Outside, the
//! samplers return `None` and the caller chooses the background.

use super::Volume;

impl Volume {
    /// Nearest-neighbour value at a continuous voxel index, `None` outside.
    #[inline]
    pub fn sample_nearest(&self, ijk: [f64; 3]) -> Option<f32> {
        let s = self.geometry.shape;
        let mut idx = [0usize; 3];
        for a in 0..3 {
            let x = ijk[a];
            if !(x >= -0.5 && x <= s[a] as f64 - 0.5) {
                return None;
            }
            idx[a] = (x.round().max(0.0) as usize).min(s[a] - 1);
        }
        Some(self.data[[idx[0], idx[1], idx[2]]])
    }

    /// Trilinear value at a continuous voxel index, `None` outside.
    #[inline]
    pub fn sample_linear(&self, ijk: [f64; 3]) -> Option<f32> {
        let s = self.geometry.shape;
        let mut i0 = [0usize; 3];
        let mut i1 = [0usize; 3];
        let mut f = [0f64; 3];
        for a in 0..3 {
            let x = ijk[a];
            let n = s[a];
            if !(x >= -0.5 && x <= n as f64 - 0.5) {
                return None;
            }
            let xc = x.clamp(0.0, (n - 1) as f64);
            // `xc ≥ 0`: the cast truncates, the floor (without a call to `floor`).
            let fl = (xc as usize) as f64;
            i0[a] = fl as usize;
            i1[a] = (i0[a] + 1).min(n - 1);
            f[a] = xc - fl;
        }
        let d = self.as_slice();
        let (nx, nxy) = (s[0], s[0] * s[1]);
        let at = |i: usize, j: usize, k: usize| d[i + nx * j + nxy * k] as f64;
        let c00 = at(i0[0], i0[1], i0[2]) * (1.0 - f[0]) + at(i1[0], i0[1], i0[2]) * f[0];
        let c10 = at(i0[0], i1[1], i0[2]) * (1.0 - f[0]) + at(i1[0], i1[1], i0[2]) * f[0];
        let c01 = at(i0[0], i0[1], i1[2]) * (1.0 - f[0]) + at(i1[0], i0[1], i1[2]) * f[0];
        let c11 = at(i0[0], i1[1], i1[2]) * (1.0 - f[0]) + at(i1[0], i1[1], i1[2]) * f[0];
        let c0 = c00 * (1.0 - f[1]) + c10 * f[1];
        let c1 = c01 * (1.0 - f[1]) + c11 * f[1];
        Some((c0 * (1.0 - f[2]) + c1 * f[2]) as f32)
    }

    /// Trilinear value at an LPS world point (mm), `None` outside.
    pub fn sample_linear_world(&self, p: [f64; 3]) -> Option<f32> {
        self.sample_linear(self.geometry.world_to_index(p))
    }

    /// Nearest-neighbour value at an LPS world point (mm), `None` outside.
    pub fn sample_nearest_world(&self, p: [f64; 3]) -> Option<f32> {
        self.sample_nearest(self.geometry.world_to_index(p))
    }
}

#[cfg(test)]
mod tests {
    use crate::volume::{Geometry, Volume};

    fn ramp() -> Volume {
        // Oblique, anisotropic: value = 2i + 3j + 5k is trilinear-exact.
        let a = 25f64.to_radians();
        let dir = [[a.cos(), -a.sin(), 0.0], [a.sin(), a.cos(), 0.0], [0.0, 0.0, 1.0]];
        let g = Geometry::with_direction([6, 5, 4], [1.0, 1.5, 5.0], [10.0, -3.0, 2.0], dir).unwrap();
        Volume::from_fn(g, |i, j, k| (2 * i + 3 * j + 5 * k) as f32)
    }

    #[test]
    fn trilinear_is_exact_on_linear_field() {
        let v = ramp();
        for ijk in [[0.0, 0.0, 0.0], [1.25, 2.5, 0.75], [5.0, 4.0, 3.0], [4.9, 0.1, 2.2]] {
            let w = v.geometry.index_to_world(ijk);
            let got = v.sample_linear_world(w).unwrap() as f64;
            let want = 2.0 * ijk[0] + 3.0 * ijk[1] + 5.0 * ijk[2];
            assert!((got - want).abs() < 1e-4, "{got} vs {want}");
        }
    }

    #[test]
    fn outside_is_none_and_edges_repeat() {
        let v = ramp();
        assert_eq!(v.sample_linear([-0.6, 0.0, 0.0]), None);
        assert_eq!(v.sample_linear([0.0, 0.0, 3.6]), None);
        assert_eq!(v.sample_linear([-0.4, 0.0, 0.0]), Some(0.0));
        assert_eq!(v.sample_nearest([5.4, 3.6, 0.2]), Some((10 + 12) as f32));
        assert_eq!(v.sample_nearest([f64::NAN, 0.0, 0.0]), None);
    }
}
