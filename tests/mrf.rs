//! MRF solvers against brute force on tiny grids, and their guarantees on larger random problems.

use atlasmorph::registration::labels::LabelSet;
use atlasmorph::registration::mrf::synthetic::{SplitMix, SyntheticProblem};
use atlasmorph::registration::mrf::{
    energy, grid_edges, Expansion, ExpansionParams, Pairwise, Problem, Solution, Solver, SolverKind, TreeDp,
    TreeDpParams, Trws, TrwsParams,
};
use atlasmorph::registration::pairwise::DisplacementPairwise;

/// The data of a random displacement problem (Eq. 10 pairwise term).
struct Random {
    shape: Option<[usize; 3]>,
    n: usize,
    l: usize,
    unary: Vec<f32>,
    edges: Vec<[u32; 2]>,
    pw: DisplacementPairwise,
}

impl Random {
    /// The problem, declared a grid when it is one (so that line sweeps run).
    fn problem(&self) -> Problem<'_, DisplacementPairwise> {
        let p = Problem::new(self.n, self.l, &self.unary, &self.edges, &self.pw).unwrap();
        match self.shape {
            Some(shape) => p.on_grid(shape).unwrap(),
            None => p,
        }
    }
}

/// `l` labels: the first `l` vectors of an axis-aligned set (zero, +x, −x, +y, …), random unaries
/// in [0, 10), offsets in [−r_max, r_max)³ mm, weight λ.
fn random_problem(edges: Vec<[u32; 2]>, n: usize, l: usize, lambda: f64, r_max: f64, seed: u64) -> Random {
    let mut rng = SplitMix(seed);
    let steps = (l - 1).div_ceil(6).max(1);
    let set = LabelSet::axis_aligned(steps, [4.0, 3.0, 2.0]).unwrap();
    let labels = &set.vectors()[..l];
    let unary: Vec<f32> = (0..n * l).map(|_| rng.range(0.0, 10.0) as f32).collect();
    let offsets: Vec<[f64; 3]> = edges
        .iter()
        .map(|_| [rng.range(-r_max, r_max), rng.range(-r_max, r_max), rng.range(-r_max, r_max)])
        .collect();
    let pw = DisplacementPairwise::new(lambda, labels, &offsets).unwrap();
    let shape = [[n, 1, 1], [2, 2, 1], [3, 2, 1], [2, 2, 2], [3, 2, 2], [4, 3, 1], [5, 4, 3], [10, 10, 6]]
        .into_iter()
        .find(|&sh| sh.iter().product::<usize>() == n && grid_edges(sh).as_deref() == Some(edges.as_slice()));
    Random { shape, n, l, unary, edges, pw }
}

/// Sequential energy (same terms as `energy`, without its parallel machinery).
fn energy_seq<P: Pairwise + ?Sized>(p: &Problem<'_, P>, lab: &[u16]) -> f64 {
    let l = p.n_labels();
    let u: f64 = lab.iter().enumerate().map(|(i, &x)| p.unary()[i * l + x as usize] as f64).sum();
    let e: f64 = p
        .edges()
        .iter()
        .enumerate()
        .map(|(e, &[a, b])| p.pairwise().cost(e, lab[a as usize] as usize, lab[b as usize] as usize) as f64)
        .sum();
    u + e
}

/// Minimum energy by enumeration of all `L^N` labellings.
fn brute_force<P: Pairwise + ?Sized>(p: &Problem<'_, P>) -> (f64, Vec<u16>) {
    let (n, l) = (p.n_nodes(), p.n_labels());
    let mut lab = vec![0u16; n];
    let mut best = (f64::INFINITY, lab.clone());
    loop {
        let e = energy_seq(p, &lab);
        if e < best.0 {
            best = (e, lab.clone());
        }
        let mut i = 0;
        loop {
            if i == n {
                return best;
            }
            lab[i] += 1;
            if (lab[i] as usize) < l {
                break;
            }
            lab[i] = 0;
            i += 1;
        }
    }
}

fn solvers() -> Vec<(&'static str, SolverKind)> {
    vec![
        ("expansion", SolverKind::Expansion(ExpansionParams::default())),
        (
            "trws",
            SolverKind::Trws(TrwsParams { max_iterations: 50, relative_gap: 1e-9, ..Default::default() }),
        ),
        (
            "trws-no-icm",
            SolverKind::Trws(TrwsParams { max_iterations: 3, icm_sweeps: 0, ..Default::default() }),
        ),
        ("tree_dp", SolverKind::TreeDp(TreeDpParams::default())),
        (
            "tree_dp-no-icm",
            SolverKind::TreeDp(TreeDpParams { line_rounds: 0, icm_sweeps: 0, parallel: true }),
        ),
    ]
}

/// Tolerance for comparing `f32`-message bounds with `f64` energies.
fn tol(e: f64) -> f64 {
    1e-4 * (1.0 + e.abs())
}

fn check_solution(p: &Problem<'_, DisplacementPairwise>, s: &Solution, name: &str) {
    let zeros = vec![0u16; p.n_nodes()];
    assert_eq!(s.initial_energy, energy(p, &zeros).unwrap(), "{name}");
    assert!((s.energy - energy(p, &s.labels).unwrap()).abs() <= 1e-9 * (1.0 + s.energy.abs()), "{name}");
    assert!(s.energy <= s.initial_energy, "{name}: {} > all-zero {}", s.energy, s.initial_energy);
}

#[test]
fn bound_below_brute_force_optimum_below_every_solver() {
    let cases: &[([usize; 3], &[usize])] =
        &[([2, 2, 1], &[3, 5, 7]), ([3, 2, 1], &[3, 4, 7]), ([2, 2, 2], &[3, 5, 6])];
    let mut seed = 1;
    let mut trws_optimal = 0;
    let mut total = 0;
    for &(shape, label_counts) in cases {
        let n = shape.iter().product();
        for &l in label_counts {
            for lambda in [0.3, 1.0, 3.0] {
                seed += 1;
                let rp = random_problem(grid_edges(shape).unwrap(), n, l, lambda, 3.0, seed);
                let p = rp.problem();
                let (opt, _) = brute_force(&p);
                total += 1;
                for (name, solver) in solvers() {
                    let s = solver.solve(&p, None).unwrap();
                    check_solution(&p, &s, name);
                    assert!(
                        opt <= s.energy + 1e-9,
                        "{name} {shape:?} L={l}: {} below optimum {opt}",
                        s.energy
                    );
                    if let Some(lb) = s.lower_bound {
                        assert!(
                            lb <= opt + tol(opt),
                            "{name} {shape:?} L={l} λ={lambda}: bound {lb} > optimum {opt}"
                        );
                    }
                    if name == "trws" && s.energy <= opt + 1e-9 {
                        trws_optimal += 1;
                    }
                }
            }
        }
    }
    // Not a guarantee (the grid has cycles), but TRW-S + ICM should find the optimum of most tiny
    // problems; a regression in the messages shows up here first.
    assert!(trws_optimal * 10 >= total * 7, "TRW-S optimal on only {trws_optimal}/{total}");
}

/// A random spanning tree of a grid (Kruskal on shuffled edges).
fn random_spanning_tree(shape: [usize; 3], rng: &mut SplitMix) -> Vec<[u32; 2]> {
    let mut edges = grid_edges(shape).unwrap();
    for i in (1..edges.len()).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        edges.swap(i, j);
    }
    let n: usize = shape.iter().product();
    let mut uf: Vec<usize> = (0..n).collect();
    fn find(uf: &mut [usize], mut x: usize) -> usize {
        while uf[x] != x {
            x = uf[x];
        }
        x
    }
    let mut tree = Vec::new();
    for [p, q] in edges {
        let (a, b) = (find(&mut uf, p as usize), find(&mut uf, q as usize));
        if a != b {
            uf[a] = b;
            // Random orientation too.
            tree.push(if rng.next_u64() % 2 == 0 { [p, q] } else { [q, p] });
        }
    }
    tree
}

#[test]
fn tree_structured_problems_are_solved_exactly_by_trws_and_tree_dp() {
    let mut rng = SplitMix(99);
    for (case, shape) in [[2, 2, 2], [3, 2, 1], [3, 3, 1], [2, 2, 2]].into_iter().enumerate() {
        for l in [3, 5] {
            let n: usize = shape.iter().product();
            let tree = random_spanning_tree(shape, &mut rng);
            let rp = random_problem(tree, n, l, 1.5, 3.0, 1000 + case as u64 * 10 + l as u64);
            let p = rp.problem();
            let (opt, _) = brute_force(&p);
            let trws = Trws {
                params: TrwsParams {
                    max_iterations: 200,
                    relative_gap: 1e-7,
                    line_rounds: 0,
                    icm_sweeps: 0,
                    parallel: true,
                },
            };
            let s = trws.solve(&p, None).unwrap();
            assert!(
                (s.energy - opt).abs() <= 1e-9 * (1.0 + opt),
                "TRW-S {shape:?} L={l}: {} vs {opt}",
                s.energy
            );
            let lb = s.lower_bound.unwrap();
            assert!((lb - opt).abs() <= tol(opt), "TRW-S bound {lb} vs optimum {opt}");
            let s = TreeDp { params: TreeDpParams { line_rounds: 0, icm_sweeps: 0, parallel: true } }
                .solve(&p, None)
                .unwrap();
            assert!(
                (s.energy - opt).abs() <= 1e-9 * (1.0 + opt),
                "tree DP {shape:?} L={l}: {} vs {opt}",
                s.energy
            );
        }
    }
}

#[test]
fn lambda_zero_gives_the_per_node_argmin() {
    let shape = [10, 10, 6];
    let n = 600;
    let rp = random_problem(grid_edges(shape).unwrap(), n, 31, 0.0, 3.0, 5);
    let p = rp.problem();
    let want: Vec<u16> = (0..n)
        .map(|i| {
            let u = p.unary_of(i);
            (0..31).fold(0, |b, k| if u[k] < u[b] { k } else { b }) as u16
        })
        .collect();
    for (name, solver) in solvers() {
        let s = solver.solve(&p, None).unwrap();
        assert_eq!(s.labels, want, "{name}");
        if let Some(lb) = s.lower_bound {
            assert!((lb - s.energy).abs() <= tol(s.energy), "{name}: bound {lb} vs {}", s.energy);
        }
    }
}

#[test]
fn expansion_is_exact_on_binary_problems_for_any_offsets() {
    // Two labels {0, d}: A + D = 2λ|r| ≤ λ|r − d| + λ|r + d| = B + C, so the one move from
    // all-zero is an exact graph cut whatever the offsets r.
    for (i, shape) in [[2, 2, 2], [3, 2, 2], [4, 3, 1]].into_iter().enumerate() {
        for seed in 0..4 {
            let n: usize = shape.iter().product();
            let rp = random_problem(
                grid_edges(shape).unwrap(),
                n,
                2,
                1.0 + seed as f64,
                4.0,
                300 + 10 * i as u64 + seed,
            );
            let p = rp.problem();
            let (opt, _) = brute_force(&p);
            let s = Expansion::default().solve(&p, None).unwrap();
            assert!((s.energy - opt).abs() <= 1e-9 * (1.0 + opt), "{shape:?}: {} vs {opt}", s.energy);
        }
    }
}

#[test]
fn expansion_with_zero_offsets_is_expansion_optimal_and_finds_tiny_optima() {
    // r = 0 makes λ|d_a − d_b| a metric: every move is submodular and the result must be a local
    // minimum for all expansion moves — checked by enumerating every move of every label.
    let shape = [2, 2, 2];
    let n = 8;
    let mut optimal = 0;
    let cases: Vec<(u64, usize)> = (0..10).map(|i| (i, 3 + (i as usize % 5))).collect();
    for &(seed, l) in &cases {
        let rp = random_problem(grid_edges(shape).unwrap(), n, l, 2.0, 0.0, 700 + seed);
        let p = rp.problem();
        let s = Expansion { params: ExpansionParams { max_sweeps: 20 } }.solve(&p, None).unwrap();
        let (opt, _) = brute_force(&p);
        assert!(opt <= s.energy + 1e-9);
        // Expansion is a 2-approximation for metrics, not exact: report how often it is optimal.
        optimal += usize::from(s.energy <= opt + 1e-9);
        for alpha in 0..l as u16 {
            for mask in 0..(1u32 << n) {
                let moved: Vec<u16> =
                    (0..n).map(|i| if mask >> i & 1 == 1 { alpha } else { s.labels[i] }).collect();
                let e = energy_seq(&p, &moved);
                assert!(
                    e >= s.energy - 1e-9,
                    "seed {seed}: move α={alpha} mask {mask:b} gives {e} < {}",
                    s.energy
                );
            }
        }
    }
    // Not a theorem (expansion is a 2-approximation for metrics), but on problems this small it finds
    // the optimum every time (10 of 10 when written); a failure points at the move construction.
    assert_eq!(optimal, cases.len(), "expansion (r = 0) optimal on {optimal} of {} problems", cases.len());
}

#[test]
fn no_solver_is_worse_than_all_zero_on_larger_problems() {
    for (seed, r_max, lambda) in [(1u64, 0.0, 1.0), (2, 3.0, 1.0), (3, 8.0, 5.0), (4, 20.0, 20.0)] {
        let rp = random_problem(grid_edges([10, 10, 6]).unwrap(), 600, 31, lambda, r_max, seed);
        let p = rp.problem();
        for (name, solver) in solvers() {
            let s = solver.solve(&p, None).unwrap();
            check_solution(&p, &s, name);
        }
        // Starting from a bad labelling must not matter either.
        let mut rng = SplitMix(seed);
        let bad: Vec<u16> = (0..600).map(|_| (rng.next_u64() % 31) as u16).collect();
        let s = Expansion::default().solve(&p, Some(&bad)).unwrap();
        check_solution(&p, &s, "expansion from random");
    }
    // Registration-like problems too.
    let sp = SyntheticProblem::registration_like([10, 10, 6], 10.0, 5, 1.0, 3).unwrap();
    let p = sp.problem().unwrap();
    for (name, solver) in solvers() {
        check_solution(&p, &solver.solve(&p, None).unwrap(), name);
    }
}

#[test]
fn a_labelling_worse_than_all_zero_falls_back_to_all_zero() {
    let rp = random_problem(grid_edges([5, 4, 3]).unwrap(), 60, 7, 2.0, 1.0, 42);
    let p = rp.problem();
    // The all-zero labelling's energy is beaten by nothing if label 0 costs nothing everywhere and
    // the start is a labelling with every other node displaced.
    let bad: Vec<u16> = (0..60).map(|i| if i % 2 == 0 { 3 } else { 0 }).collect();
    let e_bad = energy(&p, &bad).unwrap();
    let e0 = energy(&p, &[0; 60]).unwrap();
    assert!(e_bad > e0, "the test needs a start worse than all-zero");
    // No sweeps / iterations: the solvers would return the start.
    let s = Expansion { params: ExpansionParams { max_sweeps: 0 } }.solve(&p, Some(&bad)).unwrap();
    assert!(s.fell_back_to_zero);
    assert_eq!(s.labels, vec![0; 60]);
    assert_eq!(s.energy, e0);
    let trws = Trws { params: TrwsParams { max_iterations: 0, icm_sweeps: 0, ..Default::default() } };
    let s = trws.solve(&p, Some(&bad)).unwrap();
    assert!(s.fell_back_to_zero);
    assert_eq!(s.energy, e0);
    assert_eq!(s.lower_bound, None);
}

#[test]
fn bad_initial_labelling_is_an_error() {
    let rp = random_problem(grid_edges([2, 2, 1]).unwrap(), 4, 3, 1.0, 1.0, 1);
    let p = rp.problem();
    assert!(Expansion::default().solve(&p, Some(&[0, 0, 0])).is_err());
    assert!(Trws::default().solve(&p, Some(&[0, 0, 0, 3])).is_err());
    assert!(TreeDp::default().solve(&p, Some(&[0, 0, 0, 9])).is_err());
}

/// CPU time of this process, all threads (s), from /proc (Linux; 0 elsewhere). 10 ms resolution.
fn process_cpu() -> f64 {
    let s = std::fs::read_to_string("/proc/self/stat").unwrap_or_default();
    let after = s.rsplit(')').next().unwrap_or("");
    let f: Vec<&str> = after.split_whitespace().collect();
    let tick = |i: usize| f.get(i).and_then(|v| v.parse::<f64>().ok()).unwrap_or(0.0);
    (tick(11) + tick(12)) / 100.0
}

/// Solver comparison on registration-like problems of realistic sizes; prints a table with the
/// wall-clock and CPU (all threads) time of each solve.
/// Run: `cargo test --test mrf -- --ignored --nocapture solver_table` (the test profile is
/// optimised).
#[test]
#[ignore]
fn solver_table() {
    let sizes: [([usize; 3], f64); 3] = [([14, 14, 9], 20.0), ([27, 27, 17], 10.0), ([50, 50, 32], 5.0)];
    println!("| solver | nodes | E(all-zero) | E | bound | gap % | wall s | CPU s |");
    println!("|---|---|---|---|---|---|---|---|");
    for (shape, delta) in sizes {
        let sp = SyntheticProblem::registration_like(shape, delta, 5, 1.0, 7).unwrap();
        let p = sp.problem().unwrap();
        let trws = |it, line_rounds, parallel| {
            SolverKind::Trws(TrwsParams { max_iterations: it, line_rounds, parallel, ..Default::default() })
        };
        let tree = |line_rounds, parallel| {
            SolverKind::TreeDp(TreeDpParams { line_rounds, parallel, ..Default::default() })
        };
        let kinds: Vec<(&str, SolverKind)> = vec![
            ("trws 2 it + lines + icm", trws(2, 2, true)),
            ("trws 5 it + lines + icm", trws(5, 2, true)),
            ("trws 5 it + lines + icm, 1 thread", trws(5, 2, false)),
            ("trws 5 it + icm", trws(5, 0, true)),
            ("trws 10 it + lines + icm", trws(10, 2, true)),
            ("trws 30 it + lines + icm", trws(30, 2, true)),
            ("tree_dp + icm", tree(0, true)),
            ("tree_dp + 1 line round + icm", tree(1, true)),
            ("tree_dp + 2 line rounds + icm", tree(2, true)),
            ("tree_dp + 2 line rounds + icm, 1 thread", tree(2, false)),
            ("tree_dp + 5 line rounds + icm", tree(5, true)),
            ("expansion", SolverKind::Expansion(ExpansionParams::default())),
        ];
        let runs: Vec<(&str, Solution, f64)> = kinds
            .into_iter()
            .map(|(name, k)| {
                let cpu = process_cpu();
                let s = k.solve(&p, None).unwrap();
                (name, s, process_cpu() - cpu)
            })
            .collect();
        let best_bound = runs.iter().filter_map(|(_, s, _)| s.lower_bound).fold(f64::NEG_INFINITY, f64::max);
        for (name, s, cpu) in &runs {
            let gap = 100.0 * (s.energy - best_bound).max(0.0) / s.energy.abs();
            let bound = s.lower_bound.map_or("—".to_string(), |b| format!("{b:.2}"));
            println!(
                "| {name} | {}×{}×{} | {:.2} | {:.2} | {bound} | {gap:.3} | {:.3} | {cpu:.2} |",
                shape[0], shape[1], shape[2], s.initial_energy, s.energy, s.seconds
            );
        }
    }
    println!("gap % is against the best TRW-S bound of the same problem");
}
