//! Volumes: voxel data on a grid with patient geometry in the LPS world frame (mm).
//!
//! The numerical core of atlasmorph works on [`Volume`]: `f32` voxels (already rescaled to their
//! physical meaning, e.g. Hounsfield units) stored i-fastest (Fortran order, as NIfTI stores them),
//! indexed `data[[i, j, k]]`, with a [`Geometry`] saying where every voxel is.
//!
//! ```
//! use atlasmorph::volume::{Geometry, Volume};
//! let g = Geometry::new([4, 4, 2], [1.0, 1.0, 5.0], [0.0, 0.0, 0.0]).unwrap();
//! let v = Volume::from_fn(g, |i, j, k| (i + j + k) as f32);
//! // Trilinear sampling at an LPS point half-way along i.
//! assert_eq!(v.sample_linear_world([1.5, 0.0, 0.0]), Some(1.5));
//! ```

mod geometry;
pub mod normalize;
pub mod pyramid;
mod resample;
mod sample;

pub use geometry::{matrix4_rows, ras_lps_flip, Geometry, GeometryError, WorldToIndex};
pub use resample::{resample, Interpolation};

use ndarray::{Array3, ShapeBuilder};

/// A 3-D scalar volume: `f32` voxels (i-fastest) plus LPS geometry.
#[derive(Debug, Clone)]
pub struct Volume {
    /// Where the voxels are (LPS mm).
    pub geometry: Geometry,
    /// Voxel values, shape `geometry.shape`, Fortran (i-fastest) memory order.
    pub data: Array3<f32>,
}

/// Errors of the volume model.
#[derive(Debug, thiserror::Error)]
pub enum VolumeError {
    /// The voxel buffer does not match the grid.
    #[error("voxel buffer has {got} values but the grid {shape:?} needs {want}")]
    SizeMismatch { shape: [usize; 3], want: usize, got: usize },
    /// Invalid geometry.
    #[error(transparent)]
    Geometry(#[from] GeometryError),
}

impl Volume {
    /// Wrap an i-fastest voxel buffer.
    pub fn from_vec(geometry: Geometry, values: Vec<f32>) -> Result<Self, VolumeError> {
        let [nx, ny, nz] = geometry.shape;
        let want = nx * ny * nz;
        if values.len() != want {
            return Err(VolumeError::SizeMismatch { shape: geometry.shape, want, got: values.len() });
        }
        let data = Array3::from_shape_vec((nx, ny, nz).f(), values)
            .map_err(|_| VolumeError::SizeMismatch { shape: geometry.shape, want, got: 0 })?;
        Ok(Self { geometry, data })
    }

    /// A volume filled by a function of the voxel index.
    pub fn from_fn(geometry: Geometry, f: impl Fn(usize, usize, usize) -> f32) -> Self {
        let [nx, ny, nz] = geometry.shape;
        let data = Array3::from_shape_fn((nx, ny, nz).f(), |(i, j, k)| f(i, j, k));
        Self { geometry, data }
    }

    /// A volume of zeros.
    pub fn zeros(geometry: Geometry) -> Self {
        let [nx, ny, nz] = geometry.shape;
        Self { data: Array3::zeros((nx, ny, nz).f()), geometry }
    }

    /// Voxel values in memory (i-fastest) order.
    pub fn as_slice(&self) -> &[f32] {
        self.data.as_slice_memory_order().expect("volume data is contiguous")
    }

    /// Mutable voxel values in memory (i-fastest) order.
    pub fn as_mut_slice(&mut self) -> &mut [f32] {
        self.data.as_slice_memory_order_mut().expect("volume data is contiguous")
    }

    /// Minimum, maximum and mean of the voxel values (mean accumulated in f64).
    pub fn stats(&self) -> (f32, f32, f64) {
        let s = self.as_slice();
        let (mut lo, mut hi, mut sum) = (f32::INFINITY, f32::NEG_INFINITY, 0.0f64);
        for &v in s {
            lo = lo.min(v);
            hi = hi.max(v);
            sum += v as f64;
        }
        (lo, hi, sum / s.len().max(1) as f64)
    }
}
