//! Mesh file formats. TODO: filled by the mesh issue (#3).
