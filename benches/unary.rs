//! Criterion benchmark of the hot loop: the unary potentials of one cycle (voxels × 31 labels) and
//! the R(p) projection, on the finest working grid of the tongue-sized case (256×256×32 voxels at
//! 1×1×5 mm, δ = 5 mm).

use criterion::{criterion_group, criterion_main, Criterion};

use atlasmorph::phantom::{head_phantom, sample, SmoothWarp};
use atlasmorph::registration::ffd::ControlGrid;
use atlasmorph::registration::unary::{unary_costs, Similarity, Tents, UnaryInput};
use atlasmorph::volume::Geometry;

fn bench(c: &mut Criterion) {
    let g = Geometry::new([256, 256, 32], [1.0, 1.0, 5.0], [-127.5, -127.5, -77.5]).unwrap();
    let fixed = sample(&g, head_phantom);
    let w = SmoothWarp { amplitude_mm: 3.0, wavelength_mm: 30.0 };
    let warped = sample(&g, |p| head_phantom(w.apply(p)));
    let grid = ControlGrid::covering(&g, 5.0);
    let tents = Tents::new(&g, &grid);
    let sums = tents.weight_sums();
    let mut labels = vec![[0.0; 3]];
    for a in 0..3 {
        for s in [1.0, -1.0] {
            for k in 1..=5 {
                let mut d = [0.0; 3];
                d[a] = s * 2.0 * k as f64 / 5.0;
                labels.push(d);
            }
        }
    }
    let mut group = c.benchmark_group("unary_256x256x32_31_labels");
    group.sample_size(10);
    for sim in [Similarity::Sad, Similarity::Ssd, Similarity::Ncc, Similarity::Mi] {
        group.bench_function(format!("{sim:?}"), |b| {
            b.iter(|| {
                unary_costs(&UnaryInput {
                    geometry: &g,
                    fixed: fixed.as_slice(),
                    warped: warped.as_slice(),
                    grid: &grid,
                    tents: &tents,
                    weight_sums: &sums,
                    labels: &labels,
                    similarity: sim,
                    weights: None,
                })
            })
        });
    }
    let field = vec![[0.5f32, -0.25, 1.0]; g.len()];
    group.bench_function("project_R", |b| b.iter(|| tents.project_displacement(&field, &sums)));
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
