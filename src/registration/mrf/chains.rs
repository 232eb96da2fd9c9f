//! Block coordinate descent on grid lines ("line ICM"): every line of the grid along one axis is
//! relabelled jointly, optimally given the labels of the nodes around it, by dynamic programming
//! along the line (its off-line edges become unary terms). Much stronger than single-node ICM at
//! about the cost of one tree DP per axis, it is used to polish the labellings of the other solvers.
//!
//! Lines whose other two coordinates have the same parity share no edge and see each other only
//! through nothing, so each parity class of lines is processed in parallel with the sequential
//! result. A line takes its new labels only when its exact (`f64`) local energy strictly decreases,
//! so the total energy never increases.

use rayon::prelude::*;

use super::graph::Adjacency;
use super::{MrfError, Pairwise, Problem};

/// Scratch buffers of one line.
#[derive(Default)]
struct LineScratch {
    nodes: Vec<u32>,
    /// Edge to the next node on the line, and whether the node is its first node.
    next_edge: Vec<(u32, bool)>,
    cond: Vec<f32>,
    msg: Vec<f32>,
    arg: Vec<u16>,
    h: Vec<f32>,
    new: Vec<u16>,
}

/// Exact `f64` energy of the terms touching the line's nodes, with the line's labels `lab`.
fn line_energy<P: Pairwise + ?Sized>(
    problem: &Problem<'_, P>,
    adj: &Adjacency,
    labels: &[u16],
    s: &LineScratch,
    lab: &[u16],
) -> f64 {
    let pw = problem.pairwise();
    let mut e = 0.0;
    for (i, &p) in s.nodes.iter().enumerate() {
        let lp = lab[i] as usize;
        e += problem.unary_of(p as usize)[lp] as f64;
        for inc in adj.of(p as usize) {
            // Edges to the next node are counted once (there); to the previous one not at all.
            let o = inc.other as usize;
            let on_next = i + 1 < s.nodes.len() && o == s.nodes[i + 1] as usize;
            let on_prev = i > 0 && o == s.nodes[i - 1] as usize;
            if on_prev {
                continue;
            }
            let lo = if on_next { lab[i + 1] as usize } else { labels[o] as usize };
            let c = if inc.first {
                pw.cost(inc.edge as usize, lp, lo)
            } else {
                pw.cost(inc.edge as usize, lo, lp)
            };
            e += c as f64;
        }
    }
    e
}

/// Optimal labels of one line given the rest; `None` when they do not lower the energy.
fn solve_line<P: Pairwise + ?Sized>(
    problem: &Problem<'_, P>,
    adj: &Adjacency,
    labels: &[u16],
    start: usize,
    stride: usize,
    len: usize,
    s: &mut LineScratch,
) -> Option<Vec<u16>> {
    let l = problem.n_labels();
    let pw = problem.pairwise();
    s.nodes.clear();
    s.nodes.extend((0..len).map(|i| (start + i * stride) as u32));
    s.next_edge.clear();
    s.cond.clear();
    s.cond.resize(len * l, 0.0);
    for (i, &p) in s.nodes.iter().enumerate() {
        let row = &mut s.cond[i * l..(i + 1) * l];
        row.copy_from_slice(problem.unary_of(p as usize));
        let next = s.nodes.get(i + 1).copied();
        let prev = if i > 0 { Some(s.nodes[i - 1]) } else { None };
        for inc in adj.of(p as usize) {
            if Some(inc.other) == next {
                s.next_edge.push((inc.edge, inc.first));
            } else if Some(inc.other) != prev {
                pw.add_cost_row(inc.edge as usize, labels[inc.other as usize] as usize, inc.first, row);
            }
        }
    }
    if s.next_edge.len() + 1 != len {
        // Not a line of the grid (cannot happen for a problem checked by `on_grid`).
        return None;
    }
    // Forward min-sum along the line, then backtrack.
    s.msg.clear();
    s.msg.resize(len * l, 0.0);
    s.arg.clear();
    s.arg.resize(len * l, 0);
    s.h.resize(l, 0.0);
    for i in 0..len - 1 {
        for k in 0..l {
            s.h[k] = s.cond[i * l + k] + s.msg[i * l + k];
        }
        let (e, first) = s.next_edge[i];
        let (out, arg) = (&mut s.msg[(i + 1) * l..(i + 2) * l], &mut s.arg[(i + 1) * l..(i + 2) * l]);
        pw.min_sum_argmin(e as usize, &s.h, out, arg, first);
        let m = out.iter().copied().fold(f32::INFINITY, f32::min);
        for o in out.iter_mut() {
            *o -= m;
        }
    }
    s.new.clear();
    s.new.resize(len, 0);
    let last = len - 1;
    let mut best = 0;
    for k in 1..l {
        if s.cond[last * l + k] + s.msg[last * l + k] < s.cond[last * l + best] + s.msg[last * l + best] {
            best = k;
        }
    }
    s.new[last] = best as u16;
    for i in (0..last).rev() {
        s.new[i] = s.arg[(i + 1) * l + s.new[i + 1] as usize];
    }
    let old: Vec<u16> = s.nodes.iter().map(|&p| labels[p as usize]).collect();
    if old == s.new {
        return None;
    }
    let (e_old, e_new) =
        (line_energy(problem, adj, labels, s, &old), line_energy(problem, adj, labels, s, &s.new));
    (e_new < e_old).then(|| s.new.clone())
}

/// Line sweeps on a grid problem: `rounds` rounds over the three axes (fewer when a round changes
/// nothing). A line is solved again only when a label on it or next to it changed since it was
/// last solved. Returns the rounds run.
pub(crate) fn refine_lines_with<P: Pairwise + ?Sized>(
    problem: &Problem<'_, P>,
    adj: &Adjacency,
    shape: [usize; 3],
    labels: &mut [u16],
    rounds: usize,
    parallel: bool,
) -> usize {
    let strides = [1, shape[0], shape[0] * shape[1]];
    // Step (class processed) at which each node last changed, and each line was last solved
    // (0 = never).
    let mut changed_at = vec![0u64; labels.len()];
    let mut solved_at: [Vec<u64>; 3] =
        std::array::from_fn(|axis| vec![0u64; shape[(axis + 1) % 3] * shape[(axis + 2) % 3]]);
    let mut step = 0u64;
    for round in 0..rounds {
        let mut changed = 0usize;
        for axis in 0..3 {
            let len = shape[axis];
            if len < 2 {
                continue;
            }
            let (a, b) = ((axis + 1) % 3, (axis + 2) % 3);
            for parity in 0..2 {
                step += 1;
                let dirty = |start: usize, since: u64| {
                    since == 0
                        || (0..len).any(|i| {
                            let p = start + i * strides[axis];
                            changed_at[p] > since
                                || adj.of(p).iter().any(|inc| changed_at[inc.other as usize] > since)
                        })
                };
                let starts: Vec<(usize, usize)> = (0..shape[a] * shape[b])
                    .filter_map(|m| {
                        let (ca, cb) = (m % shape[a], m / shape[a]);
                        let start = ca * strides[a] + cb * strides[b];
                        ((ca + cb) % 2 == parity && dirty(start, solved_at[axis][m])).then_some((m, start))
                    })
                    .collect();
                for &(m, _) in &starts {
                    solved_at[axis][m] = step;
                }
                let lab: &[u16] = labels;
                let solve = |s: &mut LineScratch, &(_, start): &(usize, usize)| {
                    solve_line(problem, adj, lab, start, strides[axis], len, s).map(|new| (start, new))
                };
                let updates: Vec<(usize, Vec<u16>)> = if parallel && starts.len() >= 16 {
                    starts.par_iter().map_init(LineScratch::default, solve).flatten_iter().collect()
                } else {
                    let mut s = LineScratch::default();
                    starts.iter().filter_map(|st| solve(&mut s, st)).collect()
                };
                changed += updates.len();
                for (start, new) in updates {
                    for (i, &v) in new.iter().enumerate() {
                        let p = start + i * strides[axis];
                        if labels[p] != v {
                            labels[p] = v;
                            changed_at[p] = step;
                        }
                    }
                }
            }
        }
        if changed == 0 {
            return round + 1;
        }
    }
    rounds
}

/// Line sweeps (see the module doc) on `labels` in place; the problem must have been declared a
/// grid with [`Problem::on_grid`]. Returns the rounds run.
pub fn refine_lines<P: Pairwise + ?Sized>(
    problem: &Problem<'_, P>,
    labels: &mut [u16],
    rounds: usize,
) -> Result<usize, MrfError> {
    problem.check_labels(labels)?;
    let shape = problem.grid().ok_or(MrfError::NotTheGrid { shape: [0; 3], reason: "no grid declared" })?;
    let adj = Adjacency::new(problem.n_nodes(), problem.edges());
    Ok(refine_lines_with(problem, &adj, shape, labels, rounds, true))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::mrf::{energy, grid_edges, TablePairwise};

    #[test]
    fn a_single_line_is_solved_exactly_and_lines_never_increase_energy() {
        // A 5×1×1 grid is one line: one sweep gives the optimum.
        let edges = grid_edges([5, 1, 1]).unwrap();
        let unary: Vec<f32> = (0..15).map(|i| ((i * 11 + 3) % 7) as f32).collect();
        let pw = TablePairwise::new(3, vec![0.0, 2.0, 4.0, 2.0, 0.0, 2.0, 4.0, 2.0, 0.0]).unwrap();
        let p = Problem::new(5, 3, &unary, &edges, &pw).unwrap().on_grid([5, 1, 1]).unwrap();
        let mut lab = vec![0u16; 5];
        refine_lines(&p, &mut lab, 3).unwrap();
        let mut best = f64::INFINITY;
        for code in 0..243usize {
            let l: Vec<u16> = (0..5).map(|i| ((code / 3usize.pow(i)) % 3) as u16).collect();
            best = best.min(energy(&p, &l).unwrap());
        }
        assert!((energy(&p, &lab).unwrap() - best).abs() < 1e-9);

        // On a 3-D grid: energy never increases and a fixed point has no improving line.
        let shape = [6, 5, 4];
        let edges = grid_edges(shape).unwrap();
        let n = 120;
        let unary: Vec<f32> = (0..n * 3).map(|i| ((i * 37 + 5) % 13) as f32 / 2.0).collect();
        let p = Problem::new(n, 3, &unary, &edges, &pw).unwrap().on_grid(shape).unwrap();
        let mut lab = vec![0u16; n];
        let mut e = energy(&p, &lab).unwrap();
        for _ in 0..10 {
            refine_lines(&p, &mut lab, 1).unwrap();
            let e1 = energy(&p, &lab).unwrap();
            assert!(e1 <= e);
            e = e1;
        }
        let before = lab.clone();
        assert_eq!(refine_lines(&p, &mut lab, 5).unwrap(), 1);
        assert_eq!(lab, before);
    }

    #[test]
    fn on_grid_checks_the_edges() {
        let pw = TablePairwise::potts(2, 1.0);
        let u = [0.0f32; 8];
        let e = grid_edges([2, 2, 1]).unwrap();
        let p = Problem::new(4, 2, &u, &e, &pw).unwrap();
        assert!(p.on_grid([2, 2, 1]).is_ok());
        assert!(matches!(p.on_grid([4, 1, 1]), Err(MrfError::NotTheGrid { .. })));
        assert!(matches!(p.on_grid([2, 2, 2]), Err(MrfError::NotTheGrid { .. })));
        let mut lab = vec![0u16; 4];
        assert!(refine_lines(&p, &mut lab, 1).is_err());
    }
}
