//! Sequential tree-reweighted message passing, TRW-S (V. Kolmogorov, "Convergent tree-reweighted
//! message passing for energy minimization", IEEE PAMI 28(10), 2006), written from the paper.
//!
//! Nodes are visited in index order (forward pass) and in reverse (backward pass). At node `s`,
//! with `θ̂_s = U_s + Σ_u M_us` and `γ_s = 1 / max(n_in(s), n_out(s))`, the message to each later
//! neighbour `t` (earlier in the backward pass) is
//! `M_st(j) = min_k (γ_s θ̂_s(k) − M_ts(k) + V_st(k, j))`, normalised to minimum 0.
//!
//! **Lower bound.** After a forward pass every edge `(s, t)` satisfies
//! `min_k (γ_s θ̂_s(k) + θ̂_st(k, j)) = δ_st` for all `j` (its normalisation constant), with the
//! reparametrised `θ̂_st = V_st − M_ts − M_st`. Since `E(x) = Σ_s θ̂_s(x_s) + Σ_st θ̂_st(x_s, x_t)`
//! for any messages, splitting `θ̂_s` into `γ_s θ̂_s` per outgoing edge and the rest gives
//! `E(x) ≥ Σ_s (1 − n_out(s) γ_s) min θ̂_s + Σ_st δ_st`, i.e. (with `θ̂_s` shifted to minimum 0
//! before the messages are computed) `Σ_s (min θ̂_s + Σ_t δ'_st)`. The backward pass gives the same
//! with `n_in`. Both are computed for free during the passes; the best one is reported. The messages
//! are `f32`, so the bound is exact up to `f32` rounding.
//!
//! **Labelling.** In each pass, node `s` takes the label minimising `U_s + Σ V` to the neighbours
//! already labelled in this pass `+ Σ M` from the others (Kolmogorov's rule); the best labelling
//! seen is kept and optionally polished by ICM.
//!
//! **Parallelism.** A node's update depends only on its neighbours before it in the pass order, so
//! the nodes of one wavefront level (`i + j + k` on a grid) are updated in parallel, with results
//! identical to the sequential order.

use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::graph::{bucket_by_level, wavefront_levels, Adjacency, LevelBuckets};
use super::{
    energy_unchecked, finish, initial_labels, polish, relative_gap, MrfError, Pairwise, Problem, Solution,
    Solver,
};

/// Parameters of [`Trws`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct TrwsParams {
    /// Maximum number of iterations (one forward and one backward pass each).
    pub max_iterations: usize,
    /// Stop when `(E_best − lower_bound) / |E_best|` is at most this.
    pub relative_gap: f64,
    /// Rounds of line sweeps ([`super::chains`]) on the final labelling, for problems declared
    /// with [`Problem::on_grid`] (0 = none).
    pub line_rounds: usize,
    /// ICM sweeps on the final labelling, after the line sweeps (0 = none).
    pub icm_sweeps: usize,
    /// Update the nodes of a wavefront in parallel (same result as sequential).
    pub parallel: bool,
}

impl Default for TrwsParams {
    fn default() -> Self {
        Self { max_iterations: 5, relative_gap: 1e-4, line_rounds: 1, icm_sweeps: 3, parallel: true }
    }
}

/// The TRW-S solver.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Trws {
    /// Its parameters.
    pub params: TrwsParams,
}

/// Below this many nodes in a wavefront, update it on one thread.
const PAR_MIN: usize = 64;

#[derive(Debug, Clone, Copy)]
struct Inc {
    edge: u32,
    /// Position (in pass order) of the other node.
    other: u32,
    /// Slot of the forward message (earlier → later node) of this edge.
    slot_f: u32,
    /// Slot of the backward message (later → earlier node).
    slot_b: u32,
    /// This node is `edges[edge][0]`.
    first: bool,
    /// The other node comes later in the order.
    later: bool,
}

/// Node order, wavefront levels and message slots.
struct Schedule {
    /// Node at each position.
    order: Vec<u32>,
    /// Position ranges of the levels.
    level_start: Vec<usize>,
    inc_start: Vec<usize>,
    incs: Vec<Inc>,
    /// Per position: first own forward slot (messages to later neighbours); `n + 1` entries.
    fwd_start: Vec<usize>,
    /// Per position: first own backward slot (messages to earlier neighbours).
    bwd_start: Vec<usize>,
    gamma: Vec<f32>,
}

impl Schedule {
    fn new(adj: &Adjacency, n_edges: usize) -> Self {
        let n = adj.n_nodes();
        let levels = wavefront_levels(adj);
        let LevelBuckets { level_start, order, pos_of } = bucket_by_level(&levels);
        let mut slot_f = vec![0u32; n_edges];
        let mut slot_b = vec![0u32; n_edges];
        let mut fwd_start = Vec::with_capacity(n + 1);
        let mut bwd_start = Vec::with_capacity(n + 1);
        let (mut nf, mut nb) = (0usize, 0usize);
        let mut gamma = Vec::with_capacity(n);
        for &v in &order {
            fwd_start.push(nf);
            bwd_start.push(nb);
            let (mut n_in, mut n_out) = (0usize, 0usize);
            for inc in adj.of(v as usize) {
                if inc.other > v {
                    slot_f[inc.edge as usize] = nf as u32;
                    nf += 1;
                    n_out += 1;
                } else {
                    slot_b[inc.edge as usize] = nb as u32;
                    nb += 1;
                    n_in += 1;
                }
            }
            gamma.push(1.0 / n_in.max(n_out).max(1) as f32);
        }
        fwd_start.push(nf);
        bwd_start.push(nb);
        let mut inc_start = Vec::with_capacity(n + 1);
        let mut incs = Vec::with_capacity(2 * n_edges);
        for &v in &order {
            inc_start.push(incs.len());
            for inc in adj.of(v as usize) {
                let e = inc.edge as usize;
                incs.push(Inc {
                    edge: inc.edge,
                    other: pos_of[inc.other as usize],
                    slot_f: slot_f[e],
                    slot_b: slot_b[e],
                    first: inc.first,
                    later: inc.other > v,
                });
            }
        }
        inc_start.push(incs.len());
        Self { order, level_start, inc_start, incs, fwd_start, bwd_start, gamma }
    }

    fn incs(&self, pos: usize) -> &[Inc] {
        &self.incs[self.inc_start[pos]..self.inc_start[pos + 1]]
    }
}

/// Read-only inputs of one node update.
struct PassCtx<'s, 'p, P: Pairwise + ?Sized> {
    problem: &'s Problem<'p, P>,
    sched: &'s Schedule,
    forward: bool,
    /// This pass's messages from nodes already done, starting at slot `done_offset`.
    done_msgs: &'s [f32],
    done_offset: usize,
    /// The other pass's messages (all slots).
    other_msgs: &'s [f32],
    /// Labels (by position) of nodes already done, starting at position `labels_offset`.
    done_labels: &'s [u16],
    labels_offset: usize,
}

struct Scratch {
    theta: Vec<f32>,
    h: Vec<f32>,
    cond: Vec<f32>,
}

impl Scratch {
    fn new(l: usize) -> Self {
        Self { theta: vec![0.0; l], h: vec![0.0; l], cond: vec![0.0; l] }
    }
}

impl<P: Pairwise + ?Sized> PassCtx<'_, '_, P> {
    /// Update node `pos`: write its messages to the pending neighbours into `own`, choose its label;
    /// returns its lower-bound contribution `min θ̂_s + Σ δ'`.
    fn update(&self, pos: usize, own: &mut [f32], label: &mut u16, s: &mut Scratch) -> f64 {
        let l = self.problem.n_labels();
        let v = self.sched.order[pos] as usize;
        let u = self.problem.unary_of(v);
        let pw = self.problem.pairwise();
        let incs = self.sched.incs(pos);
        let msg = |inc: &Inc, pending: bool| -> &[f32] {
            // Pending neighbours' messages come from the other pass; done ones from this pass.
            let (buf, slot, off) = match (self.forward, pending) {
                (true, true) => (self.other_msgs, inc.slot_b as usize, 0),
                (true, false) => (self.done_msgs, inc.slot_f as usize, self.done_offset),
                (false, true) => (self.other_msgs, inc.slot_f as usize, 0),
                (false, false) => (self.done_msgs, inc.slot_b as usize, self.done_offset),
            };
            &buf[(slot - off) * l..(slot - off + 1) * l]
        };

        for ((t, c), &x) in s.theta.iter_mut().zip(s.cond.iter_mut()).zip(u) {
            *t = x;
            *c = x;
        }
        for inc in incs {
            let pending = inc.later == self.forward;
            let m = msg(inc, pending);
            for (t, &mv) in s.theta.iter_mut().zip(m) {
                *t += mv;
            }
            if pending {
                for (c, &mv) in s.cond.iter_mut().zip(m) {
                    *c += mv;
                }
            } else {
                let lo = self.done_labels[inc.other as usize - self.labels_offset] as usize;
                pw.add_cost_row(inc.edge as usize, lo, inc.first, &mut s.cond);
            }
        }
        *label = argmin(&s.cond) as u16;

        let min_theta = s.theta.iter().copied().fold(f32::INFINITY, f32::min);
        let gamma = self.sched.gamma[pos];
        let mut contrib = min_theta as f64;
        let own_start = if self.forward { self.sched.fwd_start[pos] } else { self.sched.bwd_start[pos] };
        for inc in incs {
            if inc.later != self.forward {
                continue;
            }
            let back = msg(inc, true);
            for ((h, &t), &b) in s.h.iter_mut().zip(&s.theta).zip(back) {
                *h = gamma * (t - min_theta) - b;
            }
            let slot = if self.forward { inc.slot_f } else { inc.slot_b } as usize - own_start;
            let out = &mut own[slot * l..(slot + 1) * l];
            pw.min_sum(inc.edge as usize, &s.h, out, inc.first);
            let delta = out.iter().copied().fold(f32::INFINITY, f32::min);
            for o in out.iter_mut() {
                *o -= delta;
            }
            contrib += delta as f64;
        }
        contrib
    }
}

fn argmin(v: &[f32]) -> usize {
    let mut best = 0;
    for (k, &x) in v.iter().enumerate() {
        if x < v[best] {
            best = k;
        }
    }
    best
}

/// The state of a TRW-S run.
struct State {
    fwd: Vec<f32>,
    bwd: Vec<f32>,
    labels: Vec<u16>,
    contrib: Vec<f64>,
}

impl Trws {
    /// One pass; leaves the labelling (by position) in `st.labels`; returns the lower bound.
    fn pass<P: Pairwise + ?Sized>(
        &self,
        problem: &Problem<'_, P>,
        sched: &Schedule,
        st: &mut State,
        forward: bool,
    ) -> f64 {
        let l = problem.n_labels();
        let n_levels = sched.level_start.len() - 1;
        for step in 0..n_levels {
            let lev = if forward { step } else { n_levels - 1 - step };
            let (a, b) = (sched.level_start[lev], sched.level_start[lev + 1]);
            let starts = if forward { &sched.fwd_start } else { &sched.bwd_start };
            let (this, other) = if forward { (&mut st.fwd, &st.bwd) } else { (&mut st.bwd, &st.fwd) };
            // Split this pass's messages into: done | own (this level) | pending, and the same for labels.
            let (lo, hi) = (starts[a] * l, starts[b] * l);
            let (left, right) = this.split_at_mut(hi);
            let (left, own) = left.split_at_mut(lo);
            let (lab_left, lab_right) = st.labels.split_at_mut(b);
            let (lab_left, lab_own) = lab_left.split_at_mut(a);
            let ctx = if forward {
                PassCtx {
                    problem,
                    sched,
                    forward,
                    done_msgs: left,
                    done_offset: 0,
                    other_msgs: other,
                    done_labels: lab_left,
                    labels_offset: 0,
                }
            } else {
                PassCtx {
                    problem,
                    sched,
                    forward,
                    done_msgs: right,
                    done_offset: starts[b],
                    other_msgs: other,
                    done_labels: lab_right,
                    labels_offset: b,
                }
            };
            let mut chunks: Vec<&mut [f32]> = Vec::with_capacity(b - a);
            let mut rest = own;
            for pos in a..b {
                let (c, r) = rest.split_at_mut((starts[pos + 1] - starts[pos]) * l);
                chunks.push(c);
                rest = r;
            }
            let contrib = &mut st.contrib[a..b];
            if self.params.parallel && b - a >= PAR_MIN {
                chunks
                    .into_par_iter()
                    .zip(lab_own.par_iter_mut())
                    .zip(contrib.par_iter_mut())
                    .enumerate()
                    .for_each_init(
                        || Scratch::new(l),
                        |s, (k, ((own, lab), c))| {
                            *c = ctx.update(a + k, own, lab, s);
                        },
                    );
            } else {
                let mut s = Scratch::new(l);
                for (k, ((own, lab), c)) in
                    chunks.into_iter().zip(lab_own.iter_mut()).zip(contrib).enumerate()
                {
                    *c = ctx.update(a + k, own, lab, &mut s);
                }
            }
        }
        st.contrib.iter().sum()
    }
}

impl Solver for Trws {
    fn name(&self) -> &'static str {
        "trws"
    }

    fn solve<P: Pairwise + ?Sized>(
        &self,
        problem: &Problem<'_, P>,
        init: Option<&[u16]>,
    ) -> Result<Solution, MrfError> {
        let start = Instant::now();
        let mut best = initial_labels(problem, init)?;
        let mut best_e = energy_unchecked(problem, &best);
        let n = problem.n_nodes();
        let l = problem.n_labels();
        let adj = Adjacency::new(n, problem.edges());
        let sched = Schedule::new(&adj, problem.edges().len());
        let n_msgs = problem.edges().len() * l;
        let mut st = State {
            fwd: vec![0.0; n_msgs],
            bwd: vec![0.0; n_msgs],
            labels: vec![0; n],
            contrib: vec![0.0; n],
        };
        let mut lower = f64::NEG_INFINITY;
        let mut iterations = 0;
        let mut by_node = vec![0u16; n];
        for _ in 0..self.params.max_iterations {
            iterations += 1;
            for forward in [true, false] {
                let bound = self.pass(problem, &sched, &mut st, forward);
                lower = lower.max(bound);
                for (pos, &v) in sched.order.iter().enumerate() {
                    by_node[v as usize] = st.labels[pos];
                }
                let e = energy_unchecked(problem, &by_node);
                if e < best_e {
                    best_e = e;
                    best.copy_from_slice(&by_node);
                }
            }
            tracing::debug!(iteration = iterations, energy = best_e, lower_bound = lower, "TRW-S iteration");
            if relative_gap(best_e, lower) <= self.params.relative_gap {
                break;
            }
        }
        let p = &self.params;
        polish(problem, &adj, &mut best, p.line_rounds, p.icm_sweeps, p.parallel);
        let bound = (iterations > 0).then_some(lower);
        Ok(finish(problem, best, bound, iterations, start))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::mrf::{energy, grid_edges, TablePairwise};

    #[test]
    fn chain_is_solved_exactly_in_one_iteration() {
        // A 6-node chain with 3 labels: TRW-S is exact on a chain (bound = optimum).
        let edges = grid_edges([6, 1, 1]).unwrap();
        let unary: Vec<f32> = (0..18).map(|i| ((i * 7) % 5) as f32).collect();
        let pw = TablePairwise::new(3, vec![0.0, 1.0, 3.0, 1.0, 0.0, 1.0, 3.0, 1.0, 0.0]).unwrap();
        let p = Problem::new(6, 3, &unary, &edges, &pw).unwrap();
        let trws = Trws {
            params: TrwsParams { max_iterations: 1, icm_sweeps: 0, line_rounds: 0, ..Default::default() },
        };
        let sol = trws.solve(&p, None).unwrap();
        // Brute force over 3^6 labellings.
        let mut best = f64::INFINITY;
        for code in 0..729usize {
            let lab: Vec<u16> = (0..6).map(|i| ((code / 3usize.pow(i)) % 3) as u16).collect();
            best = best.min(energy(&p, &lab).unwrap());
        }
        assert!((sol.energy - best).abs() < 1e-9);
        assert!((sol.lower_bound.unwrap() - best).abs() < 1e-4);
    }

    #[test]
    fn parallel_and_sequential_passes_agree_exactly() {
        // Wavefronts of up to ~130 nodes: the larger ones go parallel.
        let shape = [30, 30, 4];
        let n = 3600;
        let l = 5;
        let edges = grid_edges(shape).unwrap();
        let unary: Vec<f32> = (0..n * l).map(|i| ((i * 37 + 11) % 23) as f32 / 3.0).collect();
        let table: Vec<f32> = (0..l * l).map(|i| ((i / l) as f32 - (i % l) as f32).abs().min(2.0)).collect();
        let pw = TablePairwise::new(l, table).unwrap();
        let p = Problem::new(n, l, &unary, &edges, &pw).unwrap();
        let run = |parallel| {
            let params =
                TrwsParams { max_iterations: 4, relative_gap: 0.0, line_rounds: 0, icm_sweeps: 0, parallel };
            Trws { params }.solve(&p, None).unwrap()
        };
        let (a, b) = (run(true), run(false));
        assert_eq!(a.labels, b.labels);
        assert_eq!(a.lower_bound, b.lower_bound);
    }
}
