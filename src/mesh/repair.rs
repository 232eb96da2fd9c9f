//! TODO: filled by the mesh issue (#3).
