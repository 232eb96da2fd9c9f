//! Criterion benchmark: registration-assessment metrics (Dice, overlap, Hausdorff, mean surface
//! distance; paper Eqs. 13–18) of two 256³ masks, two spheres of radius 80 voxels whose centres are
//! 10 voxels apart, on a 1×1×1.5 mm grid. Run with `cargo bench --bench overlap`.

use std::hint::black_box;

use atlasmorph::mesh::overlap::{overlap, MaskRule};
use atlasmorph::volume::{Geometry, Volume};
use criterion::{criterion_group, criterion_main, Criterion};

fn sphere(g: &Geometry, c: [f64; 3], r: f64) -> Volume {
    Volume::from_fn(g.clone(), |i, j, k| {
        let d = [i as f64 - c[0], j as f64 - c[1], k as f64 - c[2]];
        ((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) < r * r) as u8 as f32
    })
}

fn bench(c: &mut Criterion) {
    let g = Geometry::new([256; 3], [1.0, 1.0, 1.5], [0.0; 3]).expect("valid grid");
    let a = sphere(&g, [128.0, 128.0, 128.0], 80.0);
    let b = sphere(&g, [134.0, 120.0, 128.0], 80.0);
    let mut group = c.benchmark_group("overlap");
    group.sample_size(10);
    group.bench_function("two_spheres_256^3", |bch| {
        bch.iter(|| overlap(black_box(&a), black_box(&b), MaskRule::Threshold).expect("same grid"))
    });
    group.finish();
    let r = overlap(&a, &b, MaskRule::Threshold).expect("same grid");
    println!("report: {}", serde_json::to_string(&r).unwrap_or_default());
}

criterion_group!(benches, bench);
criterion_main!(benches);
