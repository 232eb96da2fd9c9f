//! Criterion benchmark: the quality summary (paper Tables 1–2) of a ~1-million-element mixed mesh.
//!
//! The mesh is a 66 × 64 × 64 grid of 1 mm cubes with jittered nodes; the cubes take turns being one
//! hexahedron, two wedges, six pyramids around a centre node, or six tetrahedra around the main
//! diagonal: 270 336 cubes → 1 013 760 elements (67 584 hexahedra, 135 168 wedges, 405 504 pyramids,
//! 405 504 tetrahedra). Run with `cargo bench --bench quality`.

use criterion::{criterion_group, criterion_main, Criterion};

use atlasmorph::mesh::quality::{summarize, tetra_jacobian};
use atlasmorph::mesh::{Cell, CellKind, Mesh};

const N: [usize; 3] = [66, 64, 64];

/// Deterministic jitter in [-0.15, 0.15] mm from an integer hash (no RNG dependency).
fn jitter(i: usize, axis: usize) -> f64 {
    let mut h =
        (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ (axis as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    h ^= h >> 29;
    h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    h ^= h >> 32;
    (h as f64 / u64::MAX as f64 - 0.5) * 0.3
}

fn mixed_mesh() -> Mesh {
    let [nx, ny, nz] = N;
    let id = |x: usize, y: usize, z: usize| ((z * (ny + 1) + y) * (nx + 1) + x) as u32;
    let mut points = Vec::with_capacity((nx + 1) * (ny + 1) * (nz + 1) + nx * ny * nz / 4 + 1);
    for z in 0..=nz {
        for y in 0..=ny {
            for x in 0..=nx {
                let i = points.len();
                points.push([x as f64 + jitter(i, 0), y as f64 + jitter(i, 1), z as f64 + jitter(i, 2)]);
            }
        }
    }
    let mut cells = Vec::with_capacity(1_014_000);
    let mut push = |kind: CellKind, nodes: &[u32]| cells.push(Cell::new(kind, nodes).expect("node count"));
    for z in 0..nz {
        for y in 0..ny {
            for x in 0..nx {
                // VTK hexahedron order of this cube.
                let h = [
                    id(x, y, z),
                    id(x + 1, y, z),
                    id(x + 1, y + 1, z),
                    id(x, y + 1, z),
                    id(x, y, z + 1),
                    id(x + 1, y, z + 1),
                    id(x + 1, y + 1, z + 1),
                    id(x, y + 1, z + 1),
                ];
                match (x + y + z) % 4 {
                    0 => push(CellKind::Hexahedron, &h),
                    1 => {
                        push(CellKind::Wedge, &[h[0], h[1], h[2], h[4], h[5], h[6]]);
                        push(CellKind::Wedge, &[h[0], h[2], h[3], h[4], h[6], h[7]]);
                    }
                    2 => {
                        let c = points.len() as u32;
                        let mut centre = [0.0; 3];
                        for &v in &h {
                            for a in 0..3 {
                                centre[a] += points[v as usize][a] / 8.0;
                            }
                        }
                        points.push(centre);
                        // Each face, ordered so its right-hand normal points to the centre.
                        for f in [
                            [0, 1, 2, 3],
                            [4, 7, 6, 5],
                            [0, 4, 5, 1],
                            [1, 5, 6, 2],
                            [2, 6, 7, 3],
                            [3, 7, 4, 0],
                        ] {
                            push(CellKind::Pyramid, &[h[f[0]], h[f[1]], h[f[2]], h[f[3]], c]);
                        }
                    }
                    _ => {
                        // Six tetrahedra around the diagonal 0-6 (Kuhn split).
                        for [a, b] in [[1, 2], [2, 3], [3, 7], [7, 4], [4, 5], [5, 1]] {
                            let t = [h[0], h[a], h[b], h[6]];
                            let p = t.map(|v| points[v as usize]);
                            let t = if tetra_jacobian(&p) > 0.0 { t } else { [t[0], t[2], t[1], t[3]] };
                            push(CellKind::Tetra, &t);
                        }
                    }
                }
            }
        }
    }
    Mesh { points, cells, ..Default::default() }
}

fn bench(c: &mut Criterion) {
    let mesh = mixed_mesh();
    let s = summarize(&mesh).expect("valid mesh");
    eprintln!(
        "mixed mesh: {} nodes, {} elements ({} tetra, {} pyramid, {} wedge, {} hexahedron), {} irregular, {} threads",
        mesh.points.len(),
        s.elements.total,
        s.elements.tetra,
        s.elements.pyramid,
        s.elements.wedge,
        s.elements.hexahedron,
        s.irregular,
        rayon::current_num_threads()
    );
    let mut g = c.benchmark_group("quality");
    g.sample_size(10);
    g.bench_function("summarize_1M_mixed", |b| {
        b.iter(|| summarize(std::hint::black_box(&mesh)).expect("valid"))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
