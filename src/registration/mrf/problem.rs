//! The MRF problem: unary table, edges and the pairwise term behind the [`Pairwise`] trait; its
//! validation and its energy.

use rayon::prelude::*;

/// Largest label count (labels are `u16`).
pub const MAX_LABELS: usize = u16::MAX as usize + 1;

/// Errors of the MRF solvers: a malformed problem or initial labelling.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MrfError {
    /// The label count is 0 or does not fit `u16` labels.
    #[error("MRF: {0} labels; need 1 ..= {MAX_LABELS}")]
    LabelCount(usize),
    /// More nodes than `u32` indices (edges are `[u32; 2]`).
    #[error("MRF: {0} nodes; at most 4294967295 are supported")]
    NodeCount(usize),
    /// The unary table does not have `n_nodes × n_labels` entries.
    #[error("MRF: unary table has {got} values but {n_nodes} nodes × {n_labels} labels need {want:?}")]
    UnarySize {
        /// Number of nodes.
        n_nodes: usize,
        /// Number of labels.
        n_labels: usize,
        /// Required length (`None` when it overflows `usize`).
        want: Option<usize>,
        /// Length given.
        got: usize,
    },
    /// A unary cost is NaN or infinite.
    #[error("MRF: unary cost of node {node}, label {label} is {value}; it must be finite")]
    UnaryNotFinite {
        /// Node index.
        node: usize,
        /// Label index.
        label: usize,
        /// The value found.
        value: f32,
    },
    /// An edge names a node that does not exist.
    #[error("MRF: edge {edge} joins nodes {p} and {q} but there are only {n_nodes} nodes")]
    EdgeOutOfRange {
        /// Edge index.
        edge: usize,
        /// First node.
        p: u32,
        /// Second node.
        q: u32,
        /// Number of nodes.
        n_nodes: usize,
    },
    /// An edge joins a node to itself.
    #[error("MRF: edge {edge} joins node {node} to itself")]
    SelfLoop {
        /// Edge index.
        edge: usize,
        /// Node index.
        node: u32,
    },
    /// The pairwise term was built for another number of edges or labels.
    #[error("MRF: the pairwise term has {got} {what} but the problem has {want}")]
    PairwiseShape {
        /// `"edges"` or `"labels"`.
        what: &'static str,
        /// Count in the pairwise term.
        got: usize,
        /// Count in the problem.
        want: usize,
    },
    /// [`Problem::on_grid`] was given a shape that does not match the problem.
    #[error("MRF: the problem is not the {shape:?} grid: {reason}")]
    NotTheGrid {
        /// The shape given.
        shape: [usize; 3],
        /// What does not match.
        reason: &'static str,
    },
    /// An initial labelling has the wrong length.
    #[error("MRF: labelling has {got} labels but the problem has {want} nodes")]
    LabellingSize {
        /// Nodes in the problem.
        want: usize,
        /// Labels given.
        got: usize,
    },
    /// A label of an initial labelling is out of range.
    #[error("MRF: label {label} of node {node} is out of range (the problem has {n_labels} labels)")]
    LabelOutOfRange {
        /// Node index.
        node: usize,
        /// The label given.
        label: u16,
        /// Number of labels.
        n_labels: usize,
    },
}

/// A pairwise cost `V_e(l_p, l_q)` per edge `e = [p, q]`, already multiplied by its weight (λ).
///
/// `lp` is the label of the edge's first node `edges[e][0]`, `lq` that of its second node. Costs must
/// be finite. The message methods have generic `O(L²)` default implementations; a concrete term may
/// override them with something faster (they must return the same values up to `f32` rounding).
pub trait Pairwise: Sync {
    /// The cost of edge `edge` with labels `lp` (first node) and `lq` (second node).
    fn cost(&self, edge: usize, lp: usize, lq: usize) -> f32;

    /// Number of edges the term was built for, if it knows (checked by [`Problem::new`]).
    fn n_edges(&self) -> Option<usize> {
        None
    }

    /// Number of labels the term was built for, if it knows (checked by [`Problem::new`]).
    fn n_labels(&self) -> Option<usize> {
        None
    }

    /// Min-sum message along edge `edge`. With `from_first`, `h` is over the first node's labels and
    /// `out[lq] = min_lp (h[lp] + cost(edge, lp, lq))`; otherwise `h` is over the second node's labels
    /// and `out[lp] = min_lq (cost(edge, lp, lq) + h[lq])`. `h` and `out` have `n_labels` entries.
    fn min_sum(&self, edge: usize, h: &[f32], out: &mut [f32], from_first: bool) {
        let n = h.len();
        for (a, o) in out.iter_mut().enumerate() {
            let mut best = f32::INFINITY;
            for (b, &hb) in h.iter().enumerate().take(n) {
                let v = hb + if from_first { self.cost(edge, b, a) } else { self.cost(edge, a, b) };
                if v < best {
                    best = v;
                }
            }
            *o = best;
        }
    }

    /// Add the costs of edge `edge` over this node's labels, the other node having label `other`:
    /// `out[k] += cost(edge, k, other)` when this node is the first, `cost(edge, other, k)` otherwise.
    fn add_cost_row(&self, edge: usize, other: usize, this_is_first: bool, out: &mut [f32]) {
        for (k, o) in out.iter_mut().enumerate() {
            *o += if this_is_first { self.cost(edge, k, other) } else { self.cost(edge, other, k) };
        }
    }

    /// [`Pairwise::min_sum`] that also returns, per output label, the minimising label of `h`
    /// (the smallest one on ties).
    fn min_sum_argmin(&self, edge: usize, h: &[f32], out: &mut [f32], arg: &mut [u16], from_first: bool) {
        for (a, (o, g)) in out.iter_mut().zip(arg.iter_mut()).enumerate() {
            let mut best = f32::INFINITY;
            let mut best_b = 0usize;
            for (b, &hb) in h.iter().enumerate() {
                let v = hb + if from_first { self.cost(edge, b, a) } else { self.cost(edge, a, b) };
                if v < best {
                    best = v;
                    best_b = b;
                }
            }
            *o = best;
            *g = best_b as u16;
        }
    }
}

impl<T: Pairwise + ?Sized> Pairwise for &T {
    fn cost(&self, edge: usize, lp: usize, lq: usize) -> f32 {
        (**self).cost(edge, lp, lq)
    }
    fn n_edges(&self) -> Option<usize> {
        (**self).n_edges()
    }
    fn n_labels(&self) -> Option<usize> {
        (**self).n_labels()
    }
    fn min_sum(&self, edge: usize, h: &[f32], out: &mut [f32], from_first: bool) {
        (**self).min_sum(edge, h, out, from_first)
    }
    fn min_sum_argmin(&self, edge: usize, h: &[f32], out: &mut [f32], arg: &mut [u16], from_first: bool) {
        (**self).min_sum_argmin(edge, h, out, arg, from_first)
    }
    fn add_cost_row(&self, edge: usize, other: usize, this_is_first: bool, out: &mut [f32]) {
        (**self).add_cost_row(edge, other, this_is_first, out)
    }
}

/// A pairwise term given by one `L × L` table (row = first node's label) shared by every edge and
/// multiplied by a per-edge weight. Mostly for tests and examples (Potts, truncated linear, …).
#[derive(Debug, Clone, PartialEq)]
pub struct TablePairwise {
    n_labels: usize,
    table: Vec<f32>,
    weights: Option<Vec<f32>>,
}

impl TablePairwise {
    /// A table `table[lp * n_labels + lq]` used on every edge; `None` when its size is not `L²` or a
    /// value is not finite.
    pub fn new(n_labels: usize, table: Vec<f32>) -> Option<Self> {
        let ok = n_labels.checked_mul(n_labels) == Some(table.len()) && table.iter().all(|v| v.is_finite());
        ok.then_some(Self { n_labels, table, weights: None })
    }

    /// The Potts term: `weight` when the labels differ, 0 when equal.
    pub fn potts(n_labels: usize, weight: f32) -> Self {
        let table = (0..n_labels * n_labels)
            .map(|i| if i / n_labels == i % n_labels { 0.0 } else { weight })
            .collect();
        Self { n_labels, table, weights: None }
    }

    /// Multiply the table by a per-edge weight; `None` when a weight is not finite.
    pub fn with_edge_weights(mut self, weights: Vec<f32>) -> Option<Self> {
        weights.iter().all(|w| w.is_finite()).then(|| {
            self.weights = Some(weights);
            self
        })
    }
}

impl Pairwise for TablePairwise {
    fn cost(&self, edge: usize, lp: usize, lq: usize) -> f32 {
        let t = self.table[lp * self.n_labels + lq];
        match &self.weights {
            Some(w) => w[edge] * t,
            None => t,
        }
    }
    fn n_edges(&self) -> Option<usize> {
        self.weights.as_ref().map(Vec::len)
    }
    fn n_labels(&self) -> Option<usize> {
        Some(self.n_labels)
    }
}

/// A checked MRF problem: `n_nodes` nodes, `n_labels` labels, unary costs (node-major:
/// `unary[p * n_labels + l]`), edges `[p, q]` and their pairwise term.
#[derive(Debug)]
pub struct Problem<'a, P: Pairwise + ?Sized> {
    n_nodes: usize,
    n_labels: usize,
    unary: &'a [f32],
    edges: &'a [[u32; 2]],
    pairwise: &'a P,
    grid: Option<[usize; 3]>,
}

impl<P: Pairwise + ?Sized> Clone for Problem<'_, P> {
    fn clone(&self) -> Self {
        *self
    }
}

impl<P: Pairwise + ?Sized> Copy for Problem<'_, P> {}

impl<'a, P: Pairwise + ?Sized> Problem<'a, P> {
    /// Check sizes, ranges and finiteness and wrap the problem.
    pub fn new(
        n_nodes: usize,
        n_labels: usize,
        unary: &'a [f32],
        edges: &'a [[u32; 2]],
        pairwise: &'a P,
    ) -> Result<Self, MrfError> {
        if n_labels == 0 || n_labels > MAX_LABELS {
            return Err(MrfError::LabelCount(n_labels));
        }
        if n_nodes > u32::MAX as usize {
            return Err(MrfError::NodeCount(n_nodes));
        }
        let want = n_nodes.checked_mul(n_labels);
        if want != Some(unary.len()) {
            return Err(MrfError::UnarySize { n_nodes, n_labels, want, got: unary.len() });
        }
        if let Some(i) = unary.iter().position(|u| !u.is_finite()) {
            return Err(MrfError::UnaryNotFinite {
                node: i / n_labels,
                label: i % n_labels,
                value: unary[i],
            });
        }
        for (edge, &[p, q]) in edges.iter().enumerate() {
            if p as usize >= n_nodes || q as usize >= n_nodes {
                return Err(MrfError::EdgeOutOfRange { edge, p, q, n_nodes });
            }
            if p == q {
                return Err(MrfError::SelfLoop { edge, node: p });
            }
        }
        if let Some(got) = pairwise.n_edges().filter(|&g| g != edges.len()) {
            return Err(MrfError::PairwiseShape { what: "edges", got, want: edges.len() });
        }
        if let Some(got) = pairwise.n_labels().filter(|&g| g != n_labels) {
            return Err(MrfError::PairwiseShape { what: "labels", got, want: n_labels });
        }
        Ok(Self { n_nodes, n_labels, unary, edges, pairwise, grid: None })
    }

    /// Declare that the problem is the `nx × ny × nz` grid whose edges are exactly
    /// [`grid_edges`]`(shape)` (checked). Solvers can then use grid lines (see [`super::chains`]).
    pub fn on_grid(mut self, shape: [usize; 3]) -> Result<Self, MrfError> {
        let nodes = shape.iter().try_fold(1usize, |a, &b| a.checked_mul(b));
        if nodes != Some(self.n_nodes) {
            return Err(MrfError::NotTheGrid { shape, reason: "the node count differs" });
        }
        match grid_edges(shape) {
            Some(e) if e.as_slice() == self.edges => {
                self.grid = Some(shape);
                Ok(self)
            }
            _ => Err(MrfError::NotTheGrid { shape, reason: "the edges are not grid_edges(shape)" }),
        }
    }

    /// The grid shape, when declared with [`Problem::on_grid`].
    pub fn grid(&self) -> Option<[usize; 3]> {
        self.grid
    }

    /// Number of nodes.
    pub fn n_nodes(&self) -> usize {
        self.n_nodes
    }

    /// Number of labels.
    pub fn n_labels(&self) -> usize {
        self.n_labels
    }

    /// The unary table (node-major).
    pub fn unary(&self) -> &'a [f32] {
        self.unary
    }

    /// The unary costs of node `p` (all labels).
    pub fn unary_of(&self, p: usize) -> &'a [f32] {
        &self.unary[p * self.n_labels..(p + 1) * self.n_labels]
    }

    /// The edges `[p, q]`.
    pub fn edges(&self) -> &'a [[u32; 2]] {
        self.edges
    }

    /// The pairwise term.
    pub fn pairwise(&self) -> &'a P {
        self.pairwise
    }

    /// Check that `labels` is a labelling of this problem.
    pub fn check_labels(&self, labels: &[u16]) -> Result<(), MrfError> {
        if labels.len() != self.n_nodes {
            return Err(MrfError::LabellingSize { want: self.n_nodes, got: labels.len() });
        }
        if let Some(node) = labels.iter().position(|&l| l as usize >= self.n_labels) {
            return Err(MrfError::LabelOutOfRange { node, label: labels[node], n_labels: self.n_labels });
        }
        Ok(())
    }
}

/// Energy `Σ_p U_p(l_p) + Σ_e V_e(l_p, l_q)` of a labelling (summed in `f64`, deterministically).
pub fn energy<P: Pairwise + ?Sized>(problem: &Problem<'_, P>, labels: &[u16]) -> Result<f64, MrfError> {
    problem.check_labels(labels)?;
    Ok(energy_unchecked(problem, labels))
}

/// Fixed chunk size for parallel sums, so that the summation order (and the result) never depends on
/// the thread count.
const SUM_CHUNK: usize = 8192;

/// [`energy`] for a labelling known to be valid.
pub(crate) fn energy_unchecked<P: Pairwise + ?Sized>(problem: &Problem<'_, P>, labels: &[u16]) -> f64 {
    let l = problem.n_labels;
    let unary: Vec<f64> = labels
        .par_chunks(SUM_CHUNK)
        .enumerate()
        .map(|(c, chunk)| {
            let base = c * SUM_CHUNK;
            chunk
                .iter()
                .enumerate()
                .map(|(i, &lab)| problem.unary[(base + i) * l + lab as usize] as f64)
                .sum()
        })
        .collect();
    let pair: Vec<f64> = problem
        .edges
        .par_chunks(SUM_CHUNK)
        .enumerate()
        .map(|(c, chunk)| {
            let base = c * SUM_CHUNK;
            chunk
                .iter()
                .enumerate()
                .map(|(i, &[p, q])| {
                    let (lp, lq) = (labels[p as usize] as usize, labels[q as usize] as usize);
                    problem.pairwise.cost(base + i, lp, lq) as f64
                })
                .sum()
        })
        .collect();
    unary.iter().sum::<f64>() + pair.iter().sum::<f64>()
}

/// The 6-neighbour edges of an `nx × ny × nz` grid whose node `(i, j, k)` has index
/// `i + nx·(j + ny·k)`; each edge is `[p, q]` with `q` the `+x`, `+y` or `+z` neighbour of `p`
/// (listed in that order per node, nodes in index order). `None` when the node count overflows `u32`.
pub fn grid_edges(shape: [usize; 3]) -> Option<Vec<[u32; 2]>> {
    let [nx, ny, nz] = shape;
    let n = nx.checked_mul(ny)?.checked_mul(nz)?;
    if n > u32::MAX as usize {
        return None;
    }
    let mut edges = Vec::with_capacity(3 * n);
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let p = (i + nx * (j + ny * k)) as u32;
                if i + 1 < nx {
                    edges.push([p, p + 1]);
                }
                if j + 1 < ny {
                    edges.push([p, p + nx as u32]);
                }
                if k + 1 < nz {
                    edges.push([p, p + (nx * ny) as u32]);
                }
            }
        }
    }
    Some(edges)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_edges_count_and_orientation() {
        let e = grid_edges([3, 2, 2]).unwrap();
        // x-edges 2·2·2, y-edges 3·1·2, z-edges 3·2·1
        assert_eq!(e.len(), 8 + 6 + 6);
        for &[p, q] in &e {
            let d = q - p;
            assert!(d == 1 || d == 3 || d == 6, "edge {p}-{q}");
        }
        assert_eq!(&e[..3], &[[0, 1], [0, 3], [0, 6]]);
        assert_eq!(grid_edges([1, 1, 1]).unwrap().len(), 0);
        assert!(grid_edges([1 << 20, 1 << 20, 1 << 20]).is_none());
    }

    #[test]
    fn problem_rejects_malformed_input() {
        let potts = TablePairwise::potts(2, 1.0);
        let u = [0.0f32; 4];
        let e = [[0u32, 1]];
        assert!(Problem::new(2, 2, &u, &e, &potts).is_ok());
        assert!(matches!(Problem::new(2, 2, &u[..3], &e, &potts), Err(MrfError::UnarySize { .. })));
        assert_eq!(Problem::new(2, 0, &u[..0], &e, &potts).unwrap_err(), MrfError::LabelCount(0));
        assert!(matches!(Problem::new(2, 2, &u, &[[0, 2]], &potts), Err(MrfError::EdgeOutOfRange { .. })));
        assert!(matches!(Problem::new(2, 2, &u, &[[1, 1]], &potts), Err(MrfError::SelfLoop { .. })));
        let bad = [0.0, f32::NAN, 0.0, 0.0];
        assert_eq!(
            Problem::new(2, 2, &bad, &e, &potts).unwrap_err().to_string(),
            "MRF: unary cost of node 0, label 1 is NaN; it must be finite"
        );
        let three = TablePairwise::potts(3, 1.0);
        assert!(matches!(Problem::new(2, 2, &u, &e, &three), Err(MrfError::PairwiseShape { .. })));
        let weighted = TablePairwise::potts(2, 1.0).with_edge_weights(vec![1.0, 2.0]).unwrap();
        assert!(matches!(Problem::new(2, 2, &u, &e, &weighted), Err(MrfError::PairwiseShape { .. })));
        let p = Problem::new(2, 2, &u, &e, &potts).unwrap();
        assert_eq!(energy(&p, &[0]), Err(MrfError::LabellingSize { want: 2, got: 1 }));
        assert_eq!(energy(&p, &[0, 2]), Err(MrfError::LabelOutOfRange { node: 1, label: 2, n_labels: 2 }));
    }

    #[test]
    fn energy_sums_unary_and_pairwise() {
        // 3 nodes in a chain, 2 labels
        let u = [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0];
        let e = [[0u32, 1], [1, 2]];
        let t = TablePairwise::new(2, vec![0.0, 10.0, 20.0, 0.0])
            .unwrap()
            .with_edge_weights(vec![1.0, 0.5])
            .unwrap();
        let p = Problem::new(3, 2, &u, &e, &t).unwrap();
        assert_eq!(energy(&p, &[0, 0, 0]).unwrap(), 1.0 + 3.0 + 5.0);
        // labels 0,1,0: unary 1+4+5, edge0 (0,1)=10, edge1 (1,0)=0.5*20
        assert_eq!(energy(&p, &[0, 1, 0]).unwrap(), 10.0 + 10.0 + 10.0);
    }

    #[test]
    fn default_min_sum_matches_definition() {
        let t = TablePairwise::new(3, vec![0.0, 1.0, 5.0, 2.0, 0.0, 1.0, 7.0, 3.0, 0.0]).unwrap();
        let h = [0.5f32, 0.0, 4.0];
        let mut out = [0.0f32; 3];
        let mut arg = [0u16; 3];
        t.min_sum_argmin(0, &h, &mut out, &mut arg, true);
        // out[lq] = min_lp h[lp] + T[lp][lq]
        assert_eq!(out, [0.5, 0.0, 1.0]);
        assert_eq!(arg, [0, 1, 1]);
        t.min_sum(0, &h, &mut out, false);
        // out[lp] = min_lq T[lp][lq] + h[lq]
        assert_eq!(out, [0.5, 0.0, 3.0]);
    }
}
