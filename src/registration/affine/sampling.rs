//! Sample selection and image centres for the affine stage.

use rayon::prelude::*;

use super::metric::SampleSet;
use crate::volume::Volume;

/// SplitMix64 (Steele, Lea & Flood 2014): a tiny, well-mixed, reproducible generator.
#[derive(Debug, Clone)]
pub(crate) struct SplitMix64(u64);

impl SplitMix64 {
    pub fn new(seed: u64) -> Self {
        Self(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce5_e4b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform integer in `0..n` (n > 0), by 128-bit multiply (bias below 2⁻⁶⁴·n).
    pub fn below(&mut self, n: usize) -> usize {
        ((self.next_u64() as u128 * n as u128) >> 64) as usize
    }
}

/// A stratified random subset of the voxels of `fixed`: the i-fastest voxel order is cut into
/// `count` equal runs and one voxel is drawn in each, so samples are spread over the whole image,
/// never repeated, and come out in memory order. All voxels when the image has no more than
/// `count`. Voxels with a non-finite value are skipped. Positions are relative to `center` (LPS mm).
pub(crate) fn stratified_samples(fixed: &Volume, count: usize, seed: u64, center: [f64; 3]) -> SampleSet {
    let g = &fixed.geometry;
    let total = g.len();
    let mut rng = SplitMix64::new(seed);
    let indices: Vec<usize> = if total <= count {
        (0..total).collect()
    } else {
        (0..count)
            .map(|s| {
                let lo = s * total / count;
                let hi = (s + 1) * total / count;
                lo + rng.below(hi - lo)
            })
            .collect()
    };
    let data = fixed.as_slice();
    let (nx, nxy) = (g.shape[0], g.shape[0] * g.shape[1]);
    let mut rel = Vec::with_capacity(indices.len());
    let mut value = Vec::with_capacity(indices.len());
    for idx in indices {
        let v = data[idx];
        if !v.is_finite() {
            continue;
        }
        let (i, j, k) = (idx % nx, (idx % nxy) / nx, idx / nxy);
        let p = g.index_to_world([i as f64, j as f64, k as f64]);
        rel.push([p[0] - center[0], p[1] - center[1], p[2] - center[2]]);
        value.push(v as f64);
    }
    SampleSet { rel, value }
}

/// Intensity centre of mass (LPS mm) with weights `value − min` over finite voxels; `None` when every
/// weight is zero. Partial sums per k-slice, added in slice order (reproducible).
pub(crate) fn center_of_mass(v: &Volume) -> Option<[f64; 3]> {
    let g = &v.geometry;
    let (lo, _, _) = v.stats();
    let lo = lo as f64;
    let [nx, ny, _] = g.shape;
    let partial: Vec<[f64; 4]> = v
        .as_slice()
        .par_chunks(nx * ny)
        .enumerate()
        .map(|(k, slice)| {
            let mut s = [0.0; 4];
            for j in 0..ny {
                for i in 0..nx {
                    let x = slice[i + nx * j];
                    if !x.is_finite() {
                        continue;
                    }
                    let w = x as f64 - lo;
                    s[0] += w * i as f64;
                    s[1] += w * j as f64;
                    s[2] += w * k as f64;
                    s[3] += w;
                }
            }
            s
        })
        .collect();
    let mut t = [0.0; 4];
    for p in &partial {
        for (a, b) in t.iter_mut().zip(p) {
            *a += b;
        }
    }
    (t[3] > 0.0 && t[3].is_finite()).then(|| g.index_to_world([t[0] / t[3], t[1] / t[3], t[2] / t[3]]))
}

/// Finite (min, max) of a volume's values.
pub(crate) fn value_range(v: &Volume) -> (f64, f64) {
    let (lo, hi) = v
        .as_slice()
        .par_iter()
        .filter(|x| x.is_finite())
        .fold(|| (f32::INFINITY, f32::NEG_INFINITY), |(a, b), &x| (a.min(x), b.max(x)))
        .reduce(|| (f32::INFINITY, f32::NEG_INFINITY), |(a, b), (c, d)| (a.min(c), b.max(d)));
    if lo <= hi {
        (lo as f64, hi as f64)
    } else {
        (0.0, 0.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::Geometry;

    #[test]
    fn stratified_samples_are_distinct_reproducible_and_spread() {
        let g = Geometry::new([30, 20, 10], [1.0, 1.0, 2.0], [0.0; 3]).unwrap();
        let v = Volume::from_fn(g, |i, j, k| (i + 100 * j + 10_000 * k) as f32);
        let a = stratified_samples(&v, 600, 7, [0.0; 3]);
        let b = stratified_samples(&v, 600, 7, [0.0; 3]);
        let c = stratified_samples(&v, 600, 8, [0.0; 3]);
        assert_eq!(a.value, b.value);
        assert_ne!(a.value, c.value);
        assert_eq!(a.value.len(), 600);
        // Strictly increasing memory order ⇒ no repeats; one sample per run of 10 voxels.
        assert!(a.value.windows(2).all(|w| w[0] < w[1]));
        // Position matches the value's voxel: value = i + 100 j + 10000 k, z = 2k mm.
        for (r, val) in a.rel.iter().zip(&a.value) {
            assert_eq!(r[0] + 100.0 * r[1] + 10_000.0 * r[2] / 2.0, *val);
        }
        // Fewer voxels than asked: all of them.
        assert_eq!(stratified_samples(&v, 10_000, 1, [0.0; 3]).value.len(), 6000);
    }

    #[test]
    fn center_of_mass_of_a_shifted_block() {
        let g = Geometry::new([10, 10, 10], [1.0, 2.0, 3.0], [5.0, 0.0, 0.0]).unwrap();
        let v = Volume::from_fn(g, |i, j, k| if (2..4).contains(&i) && j == 5 && k < 2 { 3.0 } else { 1.0 });
        let c = center_of_mass(&v).unwrap();
        assert_eq!(c, [5.0 + 2.5, 10.0, 1.5]);
        assert_eq!(value_range(&v), (1.0, 3.0));
        let flat = Volume::from_fn(v.geometry.clone(), |_, _, _| 1.0);
        assert_eq!(center_of_mass(&flat), None);
    }
}
