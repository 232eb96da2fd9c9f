//! Discrete first-order MRF solvers (paper "MRF-Based Optimization", Eq. 7). They know nothing of
//! images: a [`Problem`] is a node × label table of unary costs, a list of edges and a [`Pairwise`]
//! cost per edge and label pair. The energy of a labelling `l` is
//!
//! ```text
//! E(l) = Σ_p U_p(l_p) + Σ_(p,q)∈edges V_pq(l_p, l_q)
//! ```
//!
//! with every edge counted once (the paper's Eq. 7 sums over ordered neighbour pairs, i.e. every edge
//! twice; that factor 2 is absorbed in λ, which the pairwise term carries).
//!
//! Solvers, behind the [`Solver`] trait:
//! - [`Expansion`]: α-expansion over our own Boykov–Kolmogorov max-flow ([`maxflow`]); non-submodular
//!   move terms are truncated (raised, so the move energy majorises the true one) and a move is
//!   accepted only if the true energy decreases.
//! - [`Trws`]: sequential tree-reweighted message passing (Kolmogorov 2006) giving a lower bound at
//!   every iteration; nodes of one wavefront are updated in parallel (exactly the sequential result).
//! - [`TreeDp`]: exact dynamic programming on a maximum spanning tree of the graph (deeds' approach),
//!   scored on the full graph.
//!
//! TRW-S and tree DP can polish their labelling with line sweeps ([`chains`]: exact DP along every grid
//! line given its surroundings; needs [`Problem::on_grid`]) and then ICM ([`icm`]), both monotone.
//! Their inner loop is the min-sum message of the Euclidean pairwise term, an `O(L²)` AVX2 kernel.
//!
//! Which solver: on registration-like problems (`tests/mrf.rs`, `solver_table`) TRW-S reaches
//! within ~0.05–0.1 % of its lower bound in 5 iterations, tree DP + one line round within ~0.4–0.6 %
//! at a fifth of the time, and α-expansion within ~0.7–0.9 % and is the slowest on large grids.
//! [`SolverKind::default`] is tree DP without line sweeps (the time budget of a registration cycle;
//! see [`TreeDpParams::default`] for why the sweeps are off).
//!
//! Every solver returns a labelling whose energy is at most that of the all-zero labelling (label 0
//! everywhere, i.e. "do not move"): if it found nothing better it returns all-zero.
//!
//! FastPD (the paper's solver) is patented (US 8131069) and is not used or ported here.
//!
//! ```
//! use atlasmorph::registration::mrf::{grid_edges, Problem, Solver, TablePairwise, Trws};
//! // A 2×1×1 grid, 2 labels: node 0 prefers label 1, node 1 prefers label 0, Potts coupling 0.5.
//! let unary = [1.0f32, 0.0, 0.0, 1.0];
//! let edges = grid_edges([2, 1, 1]).unwrap();
//! let potts = TablePairwise::potts(2, 0.5);
//! let problem = Problem::new(2, 2, &unary, &edges, &potts).unwrap();
//! let sol = Trws::default().solve(&problem, None).unwrap();
//! assert_eq!(sol.labels, vec![1, 0]);
//! assert!((sol.energy - 0.5).abs() < 1e-6);
//! ```

pub mod chains;
pub(crate) mod euclidean;
pub mod expansion;
mod graph;
pub mod icm;
pub mod maxflow;
mod problem;
pub mod synthetic;
pub mod tree;
pub mod trws;

use std::time::Instant;

use serde::{Deserialize, Serialize};

pub use expansion::{Expansion, ExpansionParams};
pub(crate) use problem::energy_unchecked;
pub use problem::{energy, grid_edges, MrfError, Pairwise, Problem, TablePairwise, MAX_LABELS};
pub use tree::{TreeDp, TreeDpParams};
pub use trws::{Trws, TrwsParams};

/// What a solver returns.
#[derive(Debug, Clone, PartialEq)]
pub struct Solution {
    /// The labelling, one label per node.
    pub labels: Vec<u16>,
    /// Its energy.
    pub energy: f64,
    /// Energy of the all-zero labelling (label 0 on every node: no displacement).
    pub initial_energy: f64,
    /// A lower bound on the minimum energy when the solver proves one (TRW-S). Computed from `f32`
    /// messages: valid up to `f32` rounding (relative ~1e-6).
    pub lower_bound: Option<f64>,
    /// Iterations (sweeps for expansion and ICM, passes for TRW-S) the solver ran.
    pub iterations: usize,
    /// Wall-clock time of the solve (s).
    pub seconds: f64,
    /// True when the solver's own labelling was worse than all-zero and all-zero was returned.
    pub fell_back_to_zero: bool,
}

impl Solution {
    /// Relative gap `(energy − lower_bound) / |energy|` when a bound is known (0 when energy is 0).
    pub fn relative_gap(&self) -> Option<f64> {
        self.lower_bound.map(|lb| relative_gap(self.energy, lb))
    }
}

/// `(e − lb) / |e|`, clamped at 0 (the bound can exceed `e` by `f32` rounding).
pub(crate) fn relative_gap(e: f64, lb: f64) -> f64 {
    let gap = (e - lb).max(0.0);
    if gap == 0.0 {
        0.0
    } else {
        gap / e.abs().max(f64::MIN_POSITIVE)
    }
}

/// A discrete MRF solver.
pub trait Solver {
    /// Short name for logs and tables.
    fn name(&self) -> &'static str;

    /// Minimise the energy of `problem`, starting from `init` (all-zero when `None`, ignored by
    /// solvers that do not start from a labelling except as a candidate). The result never has
    /// higher energy than the all-zero labelling.
    fn solve<P: Pairwise + ?Sized>(
        &self,
        problem: &Problem<'_, P>,
        init: Option<&[u16]>,
    ) -> Result<Solution, MrfError>;
}

/// The solver to use, chosen by configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum SolverKind {
    /// α-expansion over Boykov–Kolmogorov max-flow.
    Expansion(ExpansionParams),
    /// Sequential tree-reweighted message passing (with a lower bound).
    Trws(TrwsParams),
    /// Exact dynamic programming on a spanning tree, then ICM on the full graph.
    TreeDp(TreeDpParams),
}

impl Default for SolverKind {
    fn default() -> Self {
        SolverKind::TreeDp(TreeDpParams::default())
    }
}

impl Solver for SolverKind {
    fn name(&self) -> &'static str {
        match self {
            SolverKind::Expansion(p) => Expansion { params: p.clone() }.name(),
            SolverKind::Trws(p) => Trws { params: p.clone() }.name(),
            SolverKind::TreeDp(p) => TreeDp { params: p.clone() }.name(),
        }
    }

    fn solve<P: Pairwise + ?Sized>(
        &self,
        problem: &Problem<'_, P>,
        init: Option<&[u16]>,
    ) -> Result<Solution, MrfError> {
        match self {
            SolverKind::Expansion(p) => Expansion { params: p.clone() }.solve(problem, init),
            SolverKind::Trws(p) => Trws { params: p.clone() }.solve(problem, init),
            SolverKind::TreeDp(p) => TreeDp { params: p.clone() }.solve(problem, init),
        }
    }
}

/// Initial labelling: `init` checked, or all-zero.
pub(crate) fn initial_labels<P: Pairwise + ?Sized>(
    problem: &Problem<'_, P>,
    init: Option<&[u16]>,
) -> Result<Vec<u16>, MrfError> {
    match init {
        Some(l) => {
            problem.check_labels(l)?;
            Ok(l.to_vec())
        }
        None => Ok(vec![0; problem.n_nodes()]),
    }
}

/// Polish a labelling: `line_rounds` rounds of line sweeps (grid problems only, see [`chains`]),
/// then up to `icm_sweeps` ICM sweeps. Returns the sweeps run (line rounds + ICM sweeps).
pub(crate) fn polish<P: Pairwise + ?Sized>(
    problem: &Problem<'_, P>,
    adj: &graph::Adjacency,
    labels: &mut [u16],
    line_rounds: usize,
    icm_sweeps: usize,
    parallel: bool,
) -> usize {
    let mut sweeps = 0;
    if let (Some(shape), true) = (problem.grid(), line_rounds > 0) {
        sweeps += chains::refine_lines_with(problem, adj, shape, labels, line_rounds, parallel);
    }
    if icm_sweeps > 0 {
        let classes = graph::colour_classes(adj);
        sweeps += icm::icm_with(problem, adj, &classes, labels, icm_sweeps);
    }
    sweeps
}

/// Score `labels` and enforce the guarantee: never worse than all-zero.
pub(crate) fn finish<P: Pairwise + ?Sized>(
    problem: &Problem<'_, P>,
    labels: Vec<u16>,
    lower_bound: Option<f64>,
    iterations: usize,
    start: Instant,
) -> Solution {
    let zeros = vec![0u16; problem.n_nodes()];
    let initial_energy = energy_unchecked(problem, &zeros);
    let e = energy_unchecked(problem, &labels);
    let (labels, energy, fell_back_to_zero) =
        if e <= initial_energy { (labels, e, false) } else { (zeros, initial_energy, true) };
    Solution {
        labels,
        energy,
        initial_energy,
        lower_bound,
        iterations,
        seconds: start.elapsed().as_secs_f64(),
        fell_back_to_zero,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn degenerate_problems_are_solved() {
        // No nodes; one node without edges; one label.
        let potts = TablePairwise::potts(3, 1.0);
        let empty = Problem::new(0, 3, &[], &[], &potts).unwrap();
        let one = Problem::new(1, 3, &[2.0, 1.0, 3.0], &[], &potts).unwrap();
        let single = TablePairwise::potts(1, 1.0);
        let u1 = [4.0f32, 5.0];
        let e1 = [[0u32, 1]];
        let one_label = Problem::new(2, 1, &u1, &e1, &single).unwrap().on_grid([2, 1, 1]).unwrap();
        let solvers = [
            SolverKind::Expansion(ExpansionParams::default()),
            SolverKind::Trws(TrwsParams::default()),
            SolverKind::TreeDp(TreeDpParams::default()),
        ];
        for s in &solvers {
            let a = s.solve(&empty, None).unwrap();
            assert!(a.labels.is_empty() && a.energy == 0.0);
            let b = s.solve(&one, None).unwrap();
            assert_eq!((b.labels, b.energy), (vec![1], 1.0), "{}", s.name());
            let c = s.solve(&one_label, None).unwrap();
            assert_eq!((c.labels, c.energy), (vec![0, 0], 9.0), "{}", s.name());
        }
        assert!(TablePairwise::new(2, vec![0.0, f32::INFINITY, 0.0, 0.0]).is_none());
        assert!(TablePairwise::potts(2, 1.0).with_edge_weights(vec![f32::NAN]).is_none());
    }
}
