//! α-expansion (Y. Boykov, O. Veksler, R. Zabih, "Fast approximate energy minimization via graph
//! cuts", IEEE PAMI 23(11), 2001) over our own Boykov–Kolmogorov max-flow.
//!
//! An expansion move lets every node either keep its label or take label α; the best move is a
//! minimum cut when every edge term `(A, B, C, D) = (V(l_p,l_q), V(l_p,α), V(α,l_q), V(α,α))` is
//! submodular, `A + D ≤ B + C` (Kolmogorov & Zabih 2004). The registration's pairwise term
//! `λ|r + d_lp − d_lq|` is submodular for `r = 0` (then it is a metric) but not in general. A
//! non-submodular term is truncated as in Rother et al. ("Digital tapestry", CVPR 2005) by raising
//! `B` and `C` by half the excess each: the move energy then majorises the true one and agrees
//! with it on "keep everything", so the cut never increases the true energy in exact arithmetic;
//! besides, a move is accepted only when the exactly recomputed true energy decreases. The energy
//! is therefore monotone. Labels are swept in order until a sweep accepts no move, or
//! `max_sweeps`.

use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::graph::Adjacency;
use super::maxflow::Graph;
use super::{finish, initial_labels, MrfError, Pairwise, Problem, Solution, Solver};

/// Parameters of [`Expansion`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ExpansionParams {
    /// Maximum sweeps over all labels.
    pub max_sweeps: usize,
}

impl Default for ExpansionParams {
    fn default() -> Self {
        Self { max_sweeps: 5 }
    }
}

/// The α-expansion solver.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Expansion {
    /// Its parameters.
    pub params: ExpansionParams,
}

const FIXED: u32 = u32::MAX;

/// Reusable buffers of expansion moves.
struct MoveBuffers {
    graph: Graph,
    index: Vec<u32>,
    u0: Vec<f64>,
    u1: Vec<f64>,
    switched: Vec<bool>,
    moved: Vec<u32>,
    edge_caps: Vec<(u32, u32, f64)>,
}

/// Try the expansion move on `alpha`; apply it if it lowers the energy. Returns the energy change
/// (negative when applied, 0 when not).
fn expansion_move<P: Pairwise + ?Sized>(
    problem: &Problem<'_, P>,
    adj: &Adjacency,
    labels: &mut [u16],
    alpha: u16,
    buf: &mut MoveBuffers,
) -> f64 {
    let pw = problem.pairwise();
    let a = alpha as usize;
    let mut n_free = 0u32;
    for (p, &lp) in labels.iter().enumerate() {
        buf.index[p] = if lp == alpha {
            FIXED
        } else {
            n_free += 1;
            n_free - 1
        };
    }
    if n_free == 0 {
        return 0.0;
    }
    let nf = n_free as usize;
    buf.graph.reset(nf);
    buf.u0.clear();
    buf.u0.resize(nf, 0.0);
    buf.u1.clear();
    buf.u1.resize(nf, 0.0);
    for (p, &lp) in labels.iter().enumerate() {
        let i = buf.index[p];
        if i != FIXED {
            let u = problem.unary_of(p);
            buf.u0[i as usize] += u[lp as usize] as f64;
            buf.u1[i as usize] += u[a] as f64;
        }
    }
    let edge_caps = &mut buf.edge_caps;
    edge_caps.clear();
    for (e, &[p, q]) in problem.edges().iter().enumerate() {
        let (ip, iq) = (buf.index[p as usize], buf.index[q as usize]);
        let (lp, lq) = (labels[p as usize] as usize, labels[q as usize] as usize);
        match (ip != FIXED, iq != FIXED) {
            (true, true) => {
                let va = pw.cost(e, lp, lq) as f64;
                let mut vb = pw.cost(e, lp, a) as f64;
                let mut vc = pw.cost(e, a, lq) as f64;
                let vd = pw.cost(e, a, a) as f64;
                let excess = va + vd - vb - vc;
                if excess > 0.0 {
                    vb += 0.5 * excess;
                    vc += 0.5 * excess;
                }
                // E = A + (C − A) y_p + (D − C) y_q + (B + C − A − D)(1 − y_p) y_q
                buf.u1[ip as usize] += vc - va;
                buf.u1[iq as usize] += vd - vc;
                let cap = (vb + vc - va - vd).max(0.0);
                if cap > 0.0 {
                    edge_caps.push((ip, iq, cap));
                }
            }
            (true, false) => {
                buf.u0[ip as usize] += pw.cost(e, lp, a) as f64;
                buf.u1[ip as usize] += pw.cost(e, a, a) as f64;
            }
            (false, true) => {
                buf.u0[iq as usize] += pw.cost(e, a, lq) as f64;
                buf.u1[iq as usize] += pw.cost(e, a, a) as f64;
            }
            (false, false) => {}
        }
    }
    buf.graph.reserve_edges(edge_caps.len());
    for i in 0..nf {
        // On the sink side the node takes α (pays u1), on the source side it keeps its label (u0).
        let (u0, u1) = (buf.u0[i], buf.u1[i]);
        let m = u0.min(u1);
        // Inputs are finite (checked by `Problem::new`), so these cannot fail.
        let _ = buf.graph.add_tweights(i, u1 - m, u0 - m);
    }
    for &(i, j, cap) in buf.edge_caps.iter() {
        let _ = buf.graph.add_edge(i as usize, j as usize, cap, 0.0);
    }
    buf.graph.maxflow();

    // Exact energy change of the move.
    buf.moved.clear();
    for p in 0..labels.len() {
        let i = buf.index[p];
        let sw = i != FIXED && buf.graph.in_sink_segment(i as usize);
        buf.switched[p] = sw;
        if sw {
            buf.moved.push(p as u32);
        }
    }
    let mut delta = 0.0f64;
    for &p in &buf.moved {
        let p = p as usize;
        let u = problem.unary_of(p);
        let lp = labels[p] as usize;
        delta += u[a] as f64 - u[lp] as f64;
        for inc in adj.of(p) {
            let q = inc.other as usize;
            if buf.switched[q] && q < p {
                continue;
            }
            let lq = labels[q] as usize;
            let lq_new = if buf.switched[q] { a } else { lq };
            let e = inc.edge as usize;
            let (old, new) = if inc.first {
                (pw.cost(e, lp, lq), pw.cost(e, a, lq_new))
            } else {
                (pw.cost(e, lq, lp), pw.cost(e, lq_new, a))
            };
            delta += new as f64 - old as f64;
        }
    }
    for &p in &buf.moved {
        buf.switched[p as usize] = false;
    }
    if delta < 0.0 {
        for &p in &buf.moved {
            labels[p as usize] = alpha;
        }
        delta
    } else {
        0.0
    }
}

impl Solver for Expansion {
    fn name(&self) -> &'static str {
        "expansion"
    }

    fn solve<P: Pairwise + ?Sized>(
        &self,
        problem: &Problem<'_, P>,
        init: Option<&[u16]>,
    ) -> Result<Solution, MrfError> {
        let start = Instant::now();
        let mut labels = initial_labels(problem, init)?;
        let n = problem.n_nodes();
        let adj = Adjacency::new(n, problem.edges());
        let mut buf = MoveBuffers {
            graph: Graph::new(0),
            index: vec![0; n],
            u0: Vec::new(),
            u1: Vec::new(),
            switched: vec![false; n],
            moved: Vec::new(),
            edge_caps: Vec::new(),
        };
        let mut sweeps = 0;
        for _ in 0..self.params.max_sweeps {
            sweeps += 1;
            let mut improved = false;
            for alpha in 0..problem.n_labels() {
                let d = expansion_move(problem, &adj, &mut labels, alpha as u16, &mut buf);
                improved |= d < 0.0;
            }
            if !improved {
                break;
            }
        }
        Ok(finish(problem, labels, None, sweeps, start))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::mrf::{energy, grid_edges, TablePairwise};

    #[test]
    fn binary_submodular_problem_is_solved_exactly_by_one_move() {
        // 2 labels, Potts: a single expansion on label 1 from all-zero is an exact graph cut.
        let edges = grid_edges([3, 2, 2]).unwrap();
        let n = 12;
        let unary: Vec<f32> = (0..2 * n).map(|i| ((i * 13 + 5) % 7) as f32).collect();
        let pw = TablePairwise::potts(2, 1.25);
        let p = Problem::new(n, 2, &unary, &edges, &pw).unwrap();
        let sol = Expansion::default().solve(&p, None).unwrap();
        let mut best = f64::INFINITY;
        for code in 0..(1usize << n) {
            let lab: Vec<u16> = (0..n).map(|i| ((code >> i) & 1) as u16).collect();
            best = best.min(energy(&p, &lab).unwrap());
        }
        assert!((sol.energy - best).abs() < 1e-9, "{} vs {best}", sol.energy);
    }
}
