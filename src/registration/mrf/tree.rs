//! Exact min-sum dynamic programming on a spanning tree of the graph (the approach of deeds:
//! M. P. Heinrich et al., "MRF-based deformable registration and ventilation estimation of lung CT",
//! IEEE TMI 32(7), 2013), then ICM on the full graph.
//!
//! The tree drops edges of the energy, so its labelling is optimal only for the tree; it is scored
//! (and polished) on the full graph. The tree is a maximum spanning tree for the weight
//! `w_e = V_e(a_p, a_q)`, the pairwise cost between the nodes' unary minimisers `a`: the edges
//! where the data alone would break smoothness most are the ones kept (a heuristic without image
//! information, in the spirit of deeds' minimum spanning tree on intensity differences).
//!
//! The upward pass visits depth levels from the leaves; nodes of one depth are independent and are
//! processed in parallel.

use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::graph::{bucket_by_level, Adjacency, LevelBuckets};
use super::{
    energy_unchecked, finish, initial_labels, polish, MrfError, Pairwise, Problem, Solution, Solver,
};

/// Parameters of [`TreeDp`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TreeDpParams {
    /// Rounds of line sweeps ([`super::chains`]) on the full graph after the tree solution, for
    /// problems declared with [`Problem::on_grid`] (0 = none).
    pub line_rounds: usize,
    /// ICM sweeps on the full graph after the line sweeps (0 = none).
    pub icm_sweeps: usize,
    /// Process the nodes of one depth level in parallel (same result).
    pub parallel: bool,
}

impl Default for TreeDpParams {
    /// Tree DP, one round of line sweeps, then 3 ICM sweeps. The spanning tree sees a third of the
    /// grid's edges; its labelling, scored on all of them, can be worse than labelling nothing, and
    /// ICM alone does not leave the all-zero labelling: on the validation set's axial 5 mm-slice case
    /// every cycle of the 20 mm level kept zero (node RMS stayed at the affine's 3.60 mm; 1.54 mm
    /// at the end). One round of line sweeps (exact DP along every grid line in turn) lowers the
    /// energy there and, with outlier weighting, brings the mean node RMS of the 8 cases from 1.040
    /// to 0.937 mm (axial 1.66 → 0.96 mm); two rounds were no better (0.960). Earlier, on the three
    /// known-answer cases of the time (the demo, a synthetic tongue-sized pair, the lung pair), line
    /// sweeps had not helped (demo node error 0.548 mm with one round, 0.506 mm without).
    fn default() -> Self {
        Self { line_rounds: 1, icm_sweeps: 3, parallel: true }
    }
}

/// Dynamic programming on a spanning tree.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TreeDp {
    /// Its parameters.
    pub params: TreeDpParams,
}

/// Below this many nodes in a depth level, process it on one thread.
const PAR_MIN: usize = 64;

fn find(parent: &mut [u32], mut x: u32) -> u32 {
    while parent[x as usize] != x {
        let p = parent[x as usize];
        parent[x as usize] = parent[p as usize];
        x = p;
    }
    x
}

/// A rooted spanning forest in breadth-first (depth-sorted) order.
struct Forest {
    /// Node at each position (depth-sorted).
    order: Vec<u32>,
    /// Position ranges of depth levels.
    level_start: Vec<usize>,
    /// Per position: parent position (`u32::MAX` for roots) and the edge to it.
    parent: Vec<u32>,
    parent_edge: Vec<u32>,
    /// The node is `edges[parent_edge][0]`.
    is_first: Vec<bool>,
    /// Children positions (CSR by position).
    child_start: Vec<usize>,
    children: Vec<u32>,
}

impl Forest {
    /// Maximum spanning forest for `weight` (Kruskal; ties by edge index), rooted at the smallest node
    /// of each component.
    fn max_spanning<P: Pairwise + ?Sized>(problem: &Problem<'_, P>, weight: &[f32]) -> Self {
        let n = problem.n_nodes();
        let edges = problem.edges();
        // Sort by decreasing weight, then increasing index: one u64 key per edge, the high half the
        // complemented order-preserving bits of the weight.
        let mut keys: Vec<u64> = weight
            .iter()
            .enumerate()
            .map(|(e, &w)| {
                let b = w.to_bits();
                let ordered = if b >> 31 == 1 { !b } else { b | 0x8000_0000 };
                (u64::from(!ordered) << 32) | e as u64
            })
            .collect();
        keys.sort_unstable();
        let idx: Vec<u32> = keys.iter().map(|&k| k as u32).collect();
        let mut uf: Vec<u32> = (0..n as u32).collect();
        let mut tree_edges: Vec<[u32; 2]> = Vec::with_capacity(n.saturating_sub(1));
        let mut tree_ids: Vec<u32> = Vec::with_capacity(n.saturating_sub(1));
        for &e in &idx {
            let [p, q] = edges[e as usize];
            let (rp, rq) = (find(&mut uf, p), find(&mut uf, q));
            if rp != rq {
                uf[rp as usize] = rq;
                tree_edges.push([p, q]);
                tree_ids.push(e);
            }
        }
        let adj = Adjacency::new(n, &tree_edges);
        // Breadth-first from each component's smallest node.
        let mut depth = vec![u32::MAX; n];
        let mut par_node = vec![u32::MAX; n];
        let mut par_edge = vec![u32::MAX; n];
        let mut first = vec![false; n];
        let mut queue = std::collections::VecDeque::new();
        for root in 0..n {
            if depth[root] != u32::MAX {
                continue;
            }
            depth[root] = 0;
            queue.push_back(root as u32);
            while let Some(v) = queue.pop_front() {
                for inc in adj.of(v as usize) {
                    let w = inc.other as usize;
                    if depth[w] == u32::MAX {
                        depth[w] = depth[v as usize] + 1;
                        par_node[w] = v;
                        par_edge[w] = tree_ids[inc.edge as usize];
                        // `w` is the first node of the problem edge when `v` is its second.
                        first[w] = !inc.first;
                        queue.push_back(w as u32);
                    }
                }
            }
        }
        let LevelBuckets { level_start, order, pos_of } = bucket_by_level(&depth);
        let parent: Vec<u32> = order
            .iter()
            .map(|&v| par_node[v as usize])
            .map(|p| if p == u32::MAX { p } else { pos_of[p as usize] })
            .collect();
        let parent_edge = order.iter().map(|&v| par_edge[v as usize]).collect();
        let is_first = order.iter().map(|&v| first[v as usize]).collect();
        let mut child_start = vec![0usize; n + 1];
        for &p in &parent {
            if p != u32::MAX {
                child_start[p as usize + 1] += 1;
            }
        }
        for i in 0..n {
            child_start[i + 1] += child_start[i];
        }
        let mut fillc = child_start.clone();
        let mut children = vec![0u32; child_start[n]];
        for (pos, &p) in parent.iter().enumerate() {
            if p != u32::MAX {
                children[fillc[p as usize]] = pos as u32;
                fillc[p as usize] += 1;
            }
        }
        Self { order, level_start, parent, parent_edge, is_first, child_start, children }
    }
}

impl TreeDp {
    /// Exact minimiser (by position) of the energy restricted to the forest's edges.
    fn solve_forest<P: Pairwise + ?Sized>(&self, problem: &Problem<'_, P>, f: &Forest) -> Vec<u16> {
        let n = problem.n_nodes();
        let l = problem.n_labels();
        let pw = problem.pairwise();
        let mut msg = vec![0.0f32; n * l];
        let mut arg = vec![0u16; n * l];
        let mut labels = vec![0u16; n];
        let n_levels = f.level_start.len() - 1;
        for lev in (0..n_levels).rev() {
            let (a, b) = (f.level_start[lev], f.level_start[lev + 1]);
            let (left, below) = msg.split_at_mut(b * l);
            let below: &[f32] = below;
            let own = &mut left[a * l..];
            let own_arg = &mut arg[a * l..b * l];
            let own_lab = &mut labels[a..b];
            let up = |pos: usize, out: &mut [f32], out_arg: &mut [u16], lab: &mut u16, h: &mut Vec<f32>| {
                h.clear();
                h.extend_from_slice(problem.unary_of(f.order[pos] as usize));
                for &c in &f.children[f.child_start[pos]..f.child_start[pos + 1]] {
                    let m = &below[(c as usize - b) * l..(c as usize - b + 1) * l];
                    for (x, &y) in h.iter_mut().zip(m) {
                        *x += y;
                    }
                }
                if f.parent[pos] == u32::MAX {
                    let mut best = 0;
                    for k in 1..l {
                        if h[k] < h[best] {
                            best = k;
                        }
                    }
                    *lab = best as u16;
                } else {
                    pw.min_sum_argmin(f.parent_edge[pos] as usize, h, out, out_arg, f.is_first[pos]);
                    let m = out.iter().copied().fold(f32::INFINITY, f32::min);
                    for o in out.iter_mut() {
                        *o -= m;
                    }
                }
            };
            if self.params.parallel && b - a >= PAR_MIN {
                own.par_chunks_mut(l)
                    .zip(own_arg.par_chunks_mut(l))
                    .zip(own_lab.par_iter_mut())
                    .enumerate()
                    .for_each_init(Vec::new, |h, (k, ((o, g), lab))| up(a + k, o, g, lab, h));
            } else {
                let mut h = Vec::with_capacity(l);
                for (k, ((o, g), lab)) in
                    own.chunks_mut(l).zip(own_arg.chunks_mut(l)).zip(own_lab).enumerate()
                {
                    up(a + k, o, g, lab, &mut h);
                }
            }
        }
        // Downward: parents come before children in the depth order.
        for pos in 0..n {
            let p = f.parent[pos];
            if p != u32::MAX {
                labels[pos] = arg[pos * l + labels[p as usize] as usize];
            }
        }
        labels
    }
}

impl Solver for TreeDp {
    fn name(&self) -> &'static str {
        "tree_dp"
    }

    fn solve<P: Pairwise + ?Sized>(
        &self,
        problem: &Problem<'_, P>,
        init: Option<&[u16]>,
    ) -> Result<Solution, MrfError> {
        let start = Instant::now();
        let start_labels = init.map(|_| initial_labels(problem, init)).transpose()?;
        let n = problem.n_nodes();
        let l = problem.n_labels();
        let amin: Vec<usize> = (0..n)
            .map(|p| {
                let u = problem.unary_of(p);
                (0..l).fold(0, |b, k| if u[k] < u[b] { k } else { b })
            })
            .collect();
        let weight: Vec<f32> = problem
            .edges()
            .iter()
            .enumerate()
            .map(|(e, &[p, q])| problem.pairwise().cost(e, amin[p as usize], amin[q as usize]))
            .collect();
        let forest = Forest::max_spanning(problem, &weight);
        let by_pos = self.solve_forest(problem, &forest);
        let mut labels = vec![0u16; n];
        for (pos, &v) in forest.order.iter().enumerate() {
            labels[v as usize] = by_pos[pos];
        }
        let adj = Adjacency::new(n, problem.edges());
        let p = &self.params;
        let sweeps = polish(problem, &adj, &mut labels, p.line_rounds, p.icm_sweeps, p.parallel);
        // A given start labelling is a candidate too: never return something worse than it.
        if let Some(s) = start_labels {
            if energy_unchecked(problem, &s) < energy_unchecked(problem, &labels) {
                labels = s;
            }
        }
        Ok(finish(problem, labels, None, 1 + sweeps, start))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::mrf::{energy, TablePairwise};

    #[test]
    fn star_tree_is_solved_exactly() {
        // Node 0 joined to 1, 2, 3 (edges in both orientations): a tree; 3 labels.
        let edges = [[0u32, 1], [2, 0], [0, 3]];
        let unary = [0.0f32, 2.0, 2.0, 3.0, 0.0, 3.0, 3.0, 0.0, 3.0, 2.0, 2.0, 0.0];
        let table = vec![0.0, 1.0, 2.5, 1.5, 0.0, 1.0, 2.0, 1.0, 0.0];
        let pw = TablePairwise::new(3, table).unwrap();
        let p = Problem::new(4, 3, &unary, &edges, &pw).unwrap();
        let sol = TreeDp { params: TreeDpParams { line_rounds: 0, icm_sweeps: 0, parallel: true } }
            .solve(&p, None)
            .unwrap();
        let mut best = f64::INFINITY;
        for code in 0..81usize {
            let lab: Vec<u16> = (0..4).map(|i| ((code / 3usize.pow(i)) % 3) as u16).collect();
            best = best.min(energy(&p, &lab).unwrap());
        }
        assert!((sol.energy - best).abs() < 1e-9, "{} vs {best}", sol.energy);
    }
}
