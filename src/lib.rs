//! # atlasmorph
//!
//! Patient-specific finite-element meshes from an MRI or CT, with no segmentation: an atlas image is
//! registered onto the patient's image (affine, then a multi-level B-spline free-form deformation
//! solved as discrete MRF labellings, after Bijar et al.) and the atlas FE mesh is moved through the
//! inverse transform into the patient's space, then its quality is measured.
//!
//! Units everywhere: millimetres in the LPS world frame (DICOM / ITK convention).
//!
//! The numerical core — [`volume`], [`io`], [`registration`], [`mesh`] — knows nothing of HTTP or
//! storage; it takes plain data, a progress sink and a cancel flag.

pub mod cli;
pub mod demo;
pub mod fe;
pub mod io;
pub mod mesh;
pub mod phantom;
pub mod preview;
pub mod registration;
pub mod service;
pub mod volume;
pub mod workflow;
