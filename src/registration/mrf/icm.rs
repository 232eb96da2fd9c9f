//! Iterated conditional modes (Besag 1986): each node takes the label minimising its own unary plus
//! its edges to the neighbours' current labels. Used to polish the labellings of the other solvers.
//!
//! The nodes of one colour class of a greedy colouring share no edge, so a class is updated in
//! parallel with exactly the result of updating its nodes one after the other. The energy never
//! increases: a node changes label only when that strictly lowers its local energy (in `f64`).

use rayon::prelude::*;

use super::graph::{colour_classes, Adjacency};
use super::{Pairwise, Problem};

/// Below this many nodes in a class, update it on one thread.
const PAR_MIN: usize = 2048;

/// Local energy of node `p` with label `k` (its unary and edges), in `f64`.
fn local_energy<P: Pairwise + ?Sized>(
    problem: &Problem<'_, P>,
    adj: &Adjacency,
    labels: &[u16],
    p: usize,
    k: usize,
) -> f64 {
    let pw = problem.pairwise();
    let mut e = problem.unary_of(p)[k] as f64;
    for inc in adj.of(p) {
        let lo = labels[inc.other as usize] as usize;
        let c = if inc.first { pw.cost(inc.edge as usize, k, lo) } else { pw.cost(inc.edge as usize, lo, k) };
        e += c as f64;
    }
    e
}

/// The label of node `p` that minimises its local energy given its neighbours' labels; keeps the
/// current label unless another one is strictly better. The search uses `f32` cost rows; the
/// winner is confirmed in `f64`, so a change always lowers the energy.
pub(crate) fn best_local_label<P: Pairwise + ?Sized>(
    problem: &Problem<'_, P>,
    adj: &Adjacency,
    labels: &[u16],
    p: usize,
    row: &mut Vec<f32>,
) -> u16 {
    row.clear();
    row.extend_from_slice(problem.unary_of(p));
    for inc in adj.of(p) {
        problem.pairwise().add_cost_row(
            inc.edge as usize,
            labels[inc.other as usize] as usize,
            inc.first,
            row,
        );
    }
    let cur = labels[p] as usize;
    let mut best = cur;
    for (k, &v) in row.iter().enumerate() {
        if v < row[best] {
            best = k;
        }
    }
    if best != cur && local_energy(problem, adj, labels, p, best) < local_energy(problem, adj, labels, p, cur)
    {
        best as u16
    } else {
        cur as u16
    }
}

/// Run ICM sweeps over the colour classes until no node changes or `max_sweeps` sweeps are done.
/// A node is evaluated again only when a neighbour changed since its last evaluation. Returns the
/// number of sweeps run.
pub(crate) fn icm_with<P: Pairwise + ?Sized>(
    problem: &Problem<'_, P>,
    adj: &Adjacency,
    classes: &[Vec<u32>],
    labels: &mut [u16],
    max_sweeps: usize,
) -> usize {
    let n = labels.len();
    // Step (class processed) at which each node last changed / was last evaluated (0 = never).
    let mut changed_at = vec![0u64; n];
    let mut seen_at = vec![0u64; n];
    let mut step = 0u64;
    let mut todo: Vec<u32> = Vec::new();
    let mut updates: Vec<(u32, u16)> = Vec::new();
    for sweep in 0..max_sweeps {
        let mut changed = 0usize;
        for class in classes {
            step += 1;
            todo.clear();
            todo.extend(class.iter().copied().filter(|&p| {
                let since = seen_at[p as usize];
                since == 0 || adj.of(p as usize).iter().any(|inc| changed_at[inc.other as usize] > since)
            }));
            for &p in &todo {
                seen_at[p as usize] = step;
            }
            updates.clear();
            let lab: &[u16] = labels;
            let f = |row: &mut Vec<f32>, &p: &u32| {
                let b = best_local_label(problem, adj, lab, p as usize, row);
                (b != lab[p as usize]).then_some((p, b))
            };
            if todo.len() >= PAR_MIN {
                updates.par_extend(todo.par_iter().map_init(Vec::new, f).flatten_iter());
            } else {
                let mut row = Vec::new();
                updates.extend(todo.iter().filter_map(|p| f(&mut row, p)));
            }
            changed += updates.len();
            for &(p, b) in &updates {
                labels[p as usize] = b;
                changed_at[p as usize] = step;
            }
        }
        if changed == 0 {
            return sweep + 1;
        }
    }
    max_sweeps
}

/// ICM on `labels` in place (at most `max_sweeps` sweeps); returns the sweeps run.
pub fn icm<P: Pairwise + ?Sized>(problem: &Problem<'_, P>, labels: &mut [u16], max_sweeps: usize) -> usize {
    let adj = Adjacency::new(problem.n_nodes(), problem.edges());
    let classes = colour_classes(&adj);
    icm_with(problem, &adj, &classes, labels, max_sweeps)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registration::mrf::{energy, grid_edges, TablePairwise};

    #[test]
    fn icm_reaches_a_local_minimum_and_never_increases_energy() {
        let shape = [5, 4, 3];
        let n = 60;
        let l = 4;
        let edges = grid_edges(shape).unwrap();
        let mut s = 11u64;
        let unary: Vec<f32> = (0..n * l)
            .map(|_| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1);
                ((s >> 40) % 100) as f32 / 10.0
            })
            .collect();
        let pw = TablePairwise::potts(l, 1.5);
        let p = Problem::new(n, l, &unary, &edges, &pw).unwrap();
        let mut labels = vec![0u16; n];
        let e0 = energy(&p, &labels).unwrap();
        icm(&p, &mut labels, 100);
        let e1 = energy(&p, &labels).unwrap();
        assert!(e1 < e0);
        // Local minimum: no single-node change improves.
        let adj = Adjacency::new(n, &edges);
        for q in 0..n {
            assert_eq!(best_local_label(&p, &adj, &labels, q, &mut Vec::new()), labels[q]);
        }
    }
}
