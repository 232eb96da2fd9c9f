//! Mesh quality metrics (paper Tables 1–2). TODO: filled by the mesh issue (#3).
