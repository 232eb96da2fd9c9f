//! One cycle's MRF, built from the registration's costs and handed to the chosen solver.
//!
//! Energy (Eq. 7): `E(l) = Σ_p V_p(l_p) + λ Σ_(p,q) |r_pq + d_lp − d_lq|`, `r_pq = R(p) − R(q)` (Eq. 10).

use super::mrf::{Problem, Solver, SolverKind};
use super::pairwise::DisplacementPairwise;
use super::pipeline::{Labelling, RegistrationError};

/// Label the control grid of one cycle with `solver`.
pub fn label(
    unary: &[f32],
    edges: &[[u32; 2]],
    edge_offsets: &[[f64; 3]],
    labels: &[[f64; 3]],
    lambda: f64,
    grid_shape: [usize; 3],
    solver: &SolverKind,
) -> Result<Labelling, RegistrationError> {
    let n_labels = labels.len();
    let pairwise = DisplacementPairwise::new(lambda, labels, edge_offsets)?;
    let problem = Problem::new(unary.len() / n_labels.max(1), n_labels, unary, edges, &pairwise)
        .and_then(|p| p.on_grid(grid_shape))?;
    let s = solver.solve(&problem, None)?;
    Ok(Labelling {
        labels: s.labels,
        energy_zero: s.initial_energy,
        energy: s.energy,
        lower_bound: s.lower_bound,
        solver: solver.name().to_string(),
    })
}
