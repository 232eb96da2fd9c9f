//! Readers and writers: volumes (NIfTI, DICOM) and meshes (VTK, VTU, ANSYS, Gmsh, Abaqus, FEBio, JSON).
//!
//! Every reader turns untrusted bytes into validated model types ([`crate::volume::Volume`],
//! [`crate::mesh::Mesh`]) once, at the boundary; malformed input is an error, never a panic.
//! All geometry comes out in the LPS world frame, millimetres.

pub mod dicom;
pub mod image;
pub mod mesh_formats;
pub mod nifti;

pub use image::{open_image, ImageSource, LoadedImage, OpenError};
