//! Discrete first-order MRF solvers. They know nothing of images: only unary and pairwise costs.
//! TODO: filled by the registration issue (#4).
