//! One cycle's MRF, built from the registration's costs and handed to the chosen solver.
//!
//! Energy (Eq. 7): `E(l) = Σ_p V_p(l_p) + λ Σ_(p,q) |r_pq + d_lp − d_lq|`, `r_pq = R(p) − R(q)` (Eq. 10).

use super::params::{FfdStageParams, SolverKind};
use super::pipeline::Labelling;

/// Label the control grid of one cycle.
pub fn label(
    unary: &[f32],
    n_labels: usize,
    edges: &[[u32; 2]],
    edge_offsets: &[[f64; 3]],
    labels: &[[f64; 3]],
    stage: &FfdStageParams,
    _solver: SolverKind,
) -> Labelling {
    let lambda = stage.lambda;
    let n = unary.len() / n_labels.max(1);
    let pair = |e: usize, a: usize, b: usize| {
        let r = edge_offsets[e];
        let (da, db) = (labels[a], labels[b]);
        let v = [r[0] + da[0] - db[0], r[1] + da[1] - db[1], r[2] + da[2] - db[2]];
        lambda * (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
    };
    let energy = |l: &[u16]| {
        let u: f64 = (0..n).map(|p| unary[p * n_labels + l[p] as usize] as f64).sum();
        let pw: f64 = edges
            .iter()
            .enumerate()
            .map(|(e, &[a, b])| pair(e, l[a as usize] as usize, l[b as usize] as usize))
            .sum();
        u + pw
    };
    // Temporary solver until the MRF solvers land: ICM from all-zero (monotone).
    let mut adj: Vec<Vec<(usize, usize, bool)>> = vec![Vec::new(); n];
    for (e, &[a, b]) in edges.iter().enumerate() {
        adj[a as usize].push((e, b as usize, true));
        adj[b as usize].push((e, a as usize, false));
    }
    let mut l = vec![0u16; n];
    let e0 = energy(&l);
    for _ in 0..10 {
        let mut changed = false;
        for p in 0..n {
            let cost = |x: usize| {
                let mut c = unary[p * n_labels + x] as f64;
                for &(e, q, first) in &adj[p] {
                    let lq = l[q] as usize;
                    c += if first { pair(e, x, lq) } else { pair(e, lq, x) };
                }
                c
            };
            let cur = cost(l[p] as usize);
            let (best, bc) = (0..n_labels).map(|x| (x, cost(x))).fold((l[p] as usize, cur), |acc, v| {
                if v.1 < acc.1 - 1e-12 {
                    v
                } else {
                    acc
                }
            });
            if best != l[p] as usize && bc < cur {
                l[p] = best as u16;
                changed = true;
            }
        }
        if !changed {
            break;
        }
    }
    let e1 = energy(&l);
    Labelling { labels: l, energy_zero: e0, energy: e1, lower_bound: None, solver: "icm".into() }
}
