//! Criterion benchmark of the MRF solvers on registration-like problems of realistic sizes (tongue
//! control grids at δ = 20, 10, 5 mm), 31 labels (n = 5), unaries a noisy quadratic bowl around a
//! smooth random target displacement, λ of the order of the unary range.
//!
//! Before timing, each (solver, size) pair is solved once and its energies are printed:
//! all-zero energy, energy found, lower bound (TRW-S), gap to the best bound, seconds.
//!
//! Run: `cargo bench --bench mrf`.

use std::hint::black_box;
use std::time::Duration;

use atlasmorph::registration::mrf::synthetic::SyntheticProblem;
use atlasmorph::registration::mrf::{Expansion, Solver, SolverKind, TreeDp, Trws, TrwsParams};
use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};

const SIZES: [([usize; 3], f64); 3] = [([14, 14, 9], 20.0), ([27, 27, 17], 10.0), ([50, 50, 32], 5.0)];

fn solvers() -> Vec<(&'static str, SolverKind)> {
    let trws = |it| SolverKind::Trws(TrwsParams { max_iterations: it, ..Default::default() });
    vec![
        ("trws_5", trws(5)),
        ("trws_10", trws(10)),
        ("tree_dp", SolverKind::TreeDp(TreeDp::default().params)),
        ("expansion", SolverKind::Expansion(Expansion::default().params)),
    ]
}

fn bench(c: &mut Criterion) {
    println!("| solver | nodes | E(all-zero) | E | bound | gap % | s |");
    println!("|---|---|---|---|---|---|---|");
    for (shape, delta) in SIZES {
        let sp = SyntheticProblem::registration_like(shape, delta, 5, 1.0, 7).expect("valid parameters");
        let p = sp.problem().expect("consistent problem");
        let nodes = format!("{}x{}x{}", shape[0], shape[1], shape[2]);
        // The best bound of the problem, for the gap of solvers without their own.
        let reference = Trws { params: TrwsParams { max_iterations: 30, ..Default::default() } };
        let best_bound = reference.solve(&p, None).ok().and_then(|s| s.lower_bound).unwrap_or(f64::NAN);
        let mut group = c.benchmark_group(format!("mrf_{nodes}"));
        group.sample_size(10).measurement_time(Duration::from_secs(if shape[0] > 20 { 3 } else { 1 }));
        for (name, solver) in solvers() {
            let s = solver.solve(&p, None).expect("valid problem");
            let bound = s.lower_bound.unwrap_or(f64::NAN).max(best_bound);
            println!(
                "| {name} | {nodes} | {:.2} | {:.2} | {} | {:.3} | {:.4} |",
                s.initial_energy,
                s.energy,
                s.lower_bound.map_or("-".into(), |b| format!("{b:.2}")),
                100.0 * (s.energy - bound).max(0.0) / s.energy.abs(),
                s.seconds
            );
            group.bench_function(BenchmarkId::new(name, &nodes), |b| {
                b.iter(|| black_box(solver.solve(&p, None).expect("valid problem").energy))
            });
        }
        group.finish();
    }
    println!("gap % is against the best lower bound known for the problem (TRW-S, 30 iterations)");
}

criterion_group!(benches, bench);
criterion_main!(benches);
