//! Registration-assessment metrics (paper Eqs. 13–18), the exact anisotropic EDT, mesh rasterisation
//! and mesh morphing, against analytic answers and brute force.

use std::collections::BTreeMap;
use std::path::Path;

use atlasmorph::mesh::edt::{edt, squared_edt};
use atlasmorph::mesh::morph::{morph, FnMap, PointMap};
use atlasmorph::mesh::overlap::{overlap, overlap_masks, rasterize_mesh, surface, MaskRule, OverlapReport};
use atlasmorph::mesh::{Cell, CellKind, DataArray, Mesh, Polylines, ScalarType};
use atlasmorph::volume::{Geometry, Volume};

/// Small deterministic generator (xorshift64*), so tests need no extra crate.
struct Rng(u64);
impl Rng {
    fn next(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        (self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 / (1u64 << 53) as f64
    }
}

fn idx(shape: [usize; 3], o: usize) -> [usize; 3] {
    [o % shape[0], o / shape[0] % shape[1], o / (shape[0] * shape[1])]
}

fn dist_mm(shape: [usize; 3], s: [f64; 3], a: usize, b: usize) -> f64 {
    let (p, q) = (idx(shape, a), idx(shape, b));
    (0..3).map(|x| ((p[x] as f64 - q[x] as f64) * s[x]).powi(2)).sum::<f64>().sqrt()
}

fn block(shape: [usize; 3], lo: [usize; 3], size: [usize; 3]) -> Vec<bool> {
    (0..shape.iter().product())
        .map(|o| {
            let p = idx(shape, o);
            (0..3).all(|a| p[a] >= lo[a] && p[a] < lo[a] + size[a])
        })
        .collect()
}

/// Brute-force Hausdorff and mean surface distance (mm) from the module's surface definition.
fn brute_surface_distances(shape: [usize; 3], s: [f64; 3], a: &[bool], b: &[bool]) -> (f64, f64) {
    let sa: Vec<usize> = surface(shape, a).iter().enumerate().filter(|x| *x.1).map(|x| x.0).collect();
    let sb: Vec<usize> = surface(shape, b).iter().enumerate().filter(|x| *x.1).map(|x| x.0).collect();
    let directed = |from: &[usize], to: &[usize]| {
        let d: Vec<f64> = from
            .iter()
            .map(|&p| to.iter().map(|&q| dist_mm(shape, s, p, q)).fold(f64::INFINITY, f64::min))
            .collect();
        (d.iter().cloned().fold(0.0, f64::max), d.iter().sum::<f64>() / d.len() as f64)
    };
    let (h1, m1) = directed(&sa, &sb);
    let (h2, m2) = directed(&sb, &sa);
    (h1.max(h2), (m1 + m2) / 2.0)
}

#[test]
fn edt_equals_brute_force_on_random_anisotropic_masks() {
    let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
    let cases: [([usize; 3], [f64; 3], f64); 6] = [
        ([7, 9, 5], [0.7, 1.3, 2.9], 0.05),
        ([8, 6, 7], [1.0, 1.0, 5.0], 0.2),
        ([1, 6, 4], [0.5, 1.0, 2.0], 0.3),
        ([11, 1, 1], [0.9, 1.0, 1.0], 0.15),
        ([5, 5, 5], [3.0, 0.25, 1.0], 0.01),
        ([6, 7, 8], [1.1, 2.2, 0.6], 0.6),
    ];
    for (shape, s, density) in cases {
        let n: usize = shape.iter().product();
        let mut f: Vec<bool> = (0..n).map(|_| rng.next() < density).collect();
        if !f.iter().any(|&v| v) {
            f[n / 2] = true;
        }
        let d2 = squared_edt(shape, s, &f).unwrap();
        let d = edt(shape, s, &f).unwrap();
        for o in 0..n {
            let want = (0..n)
                .filter(|&q| f[q])
                .map(|q| dist_mm(shape, s, o, q).powi(2))
                .fold(f64::INFINITY, f64::min);
            assert!((d2[o] - want).abs() <= 1e-9, "{shape:?} voxel {o}: {} vs {want}", d2[o]);
            assert!((d[o] - want.sqrt()).abs() <= 1e-9);
        }
    }
}

#[test]
fn dice_and_overlap_of_offset_cubes_are_exact() {
    let shape = [24, 24, 24];
    let g = Geometry::new(shape, [0.8, 1.0, 2.5], [3.0, -4.0, 10.0]).unwrap();
    let a = block(shape, [2, 2, 2], [10, 10, 10]);
    let b = block(shape, [4, 5, 3], [10, 10, 10]); // offset (2, 3, 1) voxels
    let r = overlap_masks(&g, &a, &b).unwrap();
    let inter = 8.0 * 7.0 * 9.0;
    assert_eq!(r.dice, 2.0 * inter / 2000.0);
    assert_eq!(r.overlap, inter / (2000.0 - inter));
    assert!((r.volume_a_mm3 - 1000.0 * 0.8 * 2.5).abs() < 1e-9);
    assert!((r.volume_b_mm3 - 1000.0 * 0.8 * 2.5).abs() < 1e-9);
    // Identical masks: a perfect match.
    let same = overlap_masks(&g, &a, &a).unwrap();
    assert_eq!(
        (same.dice, same.overlap, same.hausdorff_mm, same.mean_surface_mm),
        (1.0, 1.0, Some(0.0), Some(0.0))
    );
}

#[test]
fn hausdorff_and_mean_surface_of_slice_shifted_cube_on_1x1x5_grid() {
    // A: 10×10 voxels × 4 slices; B: A shifted by 2 slices (10 mm) along k.
    let shape = [14, 14, 10];
    let s = [1.0, 1.0, 5.0];
    let g = Geometry::new(shape, s, [0.0; 3]).unwrap();
    let a = block(shape, [2, 2, 2], [10, 10, 4]);
    let b = block(shape, [2, 2, 4], [10, 10, 4]);
    let r = overlap_masks(&g, &a, &b).unwrap();
    assert_eq!(r.dice, 0.5);
    assert_eq!(r.overlap, 1.0 / 3.0);
    // Every voxel of A's bottom face is 10 mm from B's surface (B's bottom face right above it).
    assert!((r.hausdorff_mm.unwrap() - 10.0).abs() < 1e-12);
    // A's 272 surface voxels: bottom face 100 × 10 mm, first side ring 36 × 5 mm, second side ring
    // (on B's bottom face) 0 mm, top face Σ min(5, in-plane distance to the side) = 120 mm;
    // B → A is the mirror image.
    let m = 1300.0 / 272.0;
    assert!((r.mean_surface_mm.unwrap() - m).abs() < 1e-12, "{:?} vs {m}", r.mean_surface_mm);
    let (bh, bm) = brute_surface_distances(shape, s, &a, &b);
    assert!((bh - 10.0).abs() < 1e-12 && (bm - m).abs() < 1e-12);

    // Shift along i by 3 voxels (3 mm): Hausdorff is the shift.
    let c = block(shape, [1, 2, 2], [10, 10, 4]);
    let d = block(shape, [4, 2, 2], [10, 10, 4]);
    let r = overlap_masks(&g, &c, &d).unwrap();
    assert!((r.hausdorff_mm.unwrap() - 3.0).abs() < 1e-12);
    assert_eq!(r.dice, 0.7);
}

#[test]
fn surface_distances_equal_brute_force_on_random_blobs() {
    let mut rng = Rng(42);
    let shape = [12, 10, 7];
    let s = [0.9, 1.4, 3.0];
    let g = Geometry::new(shape, s, [1.0, 2.0, 3.0]).unwrap();
    for _ in 0..4 {
        let blob = |rng: &mut Rng| -> Vec<bool> {
            let c = [rng.next() * 12.0, rng.next() * 10.0, rng.next() * 7.0];
            let rad = 2.0 + 3.0 * rng.next();
            (0..shape.iter().product())
                .map(|o| {
                    let p = idx(shape, o);
                    let d2: f64 = (0..3).map(|x| ((p[x] as f64 - c[x]) * s[x]).powi(2)).sum();
                    d2 < (rad * 2.0).powi(2) * (0.7 + 0.6 * rng.next())
                })
                .collect()
        };
        let (a, b) = (blob(&mut rng), blob(&mut rng));
        if !a.iter().any(|&v| v) || !b.iter().any(|&v| v) {
            continue;
        }
        let r = overlap_masks(&g, &a, &b).unwrap();
        let (h, m) = brute_surface_distances(shape, s, &a, &b);
        assert!((r.hausdorff_mm.unwrap() - h).abs() < 1e-9, "{:?} vs {h}", r.hausdorff_mm);
        assert!((r.mean_surface_mm.unwrap() - m).abs() < 1e-9, "{:?} vs {m}", r.mean_surface_mm);
    }
}

#[test]
fn dice_of_offset_spheres_matches_lens_volume() {
    // Radius R = 12 mm, centres d = 6 mm apart on a 0.5 mm grid: lens volume π(4R+d)(2R−d)²/12.
    let (rad, d, h) = (12.0f64, 6.0f64, 0.5f64);
    let n = 80;
    let g = Geometry::new([n, n, n], [h; 3], [-20.0; 3]).unwrap();
    let sphere = |cx: f64| {
        Volume::from_fn(g.clone(), |i, j, k| {
            let p = g.index_to_world([i as f64, j as f64, k as f64]);
            ((p[0] - cx).powi(2) + p[1].powi(2) + p[2].powi(2) < rad * rad) as u8 as f32
        })
    };
    let r = overlap(&sphere(0.0), &sphere(d), MaskRule::Threshold).unwrap();
    let lens = std::f64::consts::PI * (4.0 * rad + d) * (2.0 * rad - d).powi(2) / 12.0;
    let ball = 4.0 / 3.0 * std::f64::consts::PI * rad.powi(3);
    assert!((r.dice - lens / ball).abs() < 0.01, "dice {} vs {}", r.dice, lens / ball);
    assert!((r.volume_a_mm3 - ball).abs() / ball < 0.01);
    // Hausdorff of two equal spheres shifted by d along x is d (the far poles), up to one voxel.
    assert!((r.hausdorff_mm.unwrap() - d).abs() <= h + 1e-9, "{:?}", r.hausdorff_mm);
}

#[test]
fn empty_masks_have_defined_values_and_null_distances() {
    let g = Geometry::new([6, 6, 6], [1.0, 1.0, 2.0], [0.0; 3]).unwrap();
    let empty = vec![false; 216];
    let some = block([6, 6, 6], [1, 1, 1], [2, 2, 2]);
    let both = overlap_masks(&g, &empty, &empty).unwrap();
    assert_eq!((both.dice, both.overlap, both.hausdorff_mm, both.mean_surface_mm), (1.0, 1.0, None, None));
    let one = overlap_masks(&g, &some, &empty).unwrap();
    assert_eq!((one.dice, one.overlap, one.hausdorff_mm, one.mean_surface_mm), (0.0, 0.0, None, None));
    assert_eq!(one.volume_a_mm3, 16.0);
    let json = serde_json::to_value(&one).unwrap();
    assert!(json["hausdorff_mm"].is_null() && json["mean_surface_mm"].is_null());
    let back: OverlapReport = serde_json::from_value(json).unwrap();
    assert_eq!(back, one);
}

#[test]
fn label_rule_and_oblique_grid() {
    // A label map with labels 1 and 2; comparing label 2 of each. An oblique (orthonormal) grid gives
    // the same mm distances as an axis-aligned one.
    let (a, b) = (30f64.to_radians(), 15f64.to_radians());
    let dir = [
        [a.cos(), -a.sin() * b.cos(), a.sin() * b.sin()],
        [a.sin(), a.cos() * b.cos(), -a.cos() * b.sin()],
        [0.0, b.sin(), b.cos()],
    ];
    let shape = [14, 14, 10];
    let g = Geometry::with_direction(shape, [1.0, 1.0, 5.0], [5.0, -3.0, 2.0], dir).unwrap();
    let a2 = block(shape, [2, 2, 2], [10, 10, 4]);
    let b2 = block(shape, [2, 2, 4], [10, 10, 4]);
    let labels = |m: &[bool]| {
        Volume::from_vec(
            g.clone(),
            m.iter().enumerate().map(|(o, &v)| if v { 2.0 } else { (o % 2) as f32 }).collect(),
        )
        .unwrap()
    };
    let r = overlap(&labels(&a2), &labels(&b2), MaskRule::Label(2)).unwrap();
    assert_eq!(r.dice, 0.5);
    assert!((r.hausdorff_mm.unwrap() - 10.0).abs() < 1e-12);
    assert!((r.mean_surface_mm.unwrap() - 1300.0 / 272.0).abs() < 1e-12);
    assert!((r.volume_a_mm3 - 400.0 * 5.0).abs() < 1e-6);
}

// ---------- rasterisation ----------

const CUBE: [[f64; 3]; 8] = [
    [0.0, 0.0, 0.0],
    [1.0, 0.0, 0.0],
    [1.0, 1.0, 0.0],
    [0.0, 1.0, 0.0],
    [0.0, 0.0, 1.0],
    [1.0, 0.0, 1.0],
    [1.0, 1.0, 1.0],
    [0.0, 1.0, 1.0],
];

fn mesh_of(points: Vec<[f64; 3]>, cells: &[(CellKind, &[u32])]) -> Mesh {
    Mesh {
        points,
        cells: cells.iter().map(|(k, n)| Cell::new(*k, n).unwrap()).collect(),
        ..Default::default()
    }
}

fn count(v: &Volume) -> usize {
    v.as_slice().iter().filter(|&&x| x == 1.0).count()
}

#[test]
fn unit_cube_rasterises_to_its_voxel_count_for_every_cell_kind() {
    // 0.05 mm voxels, centres at 0.025 + 0.05 n, grid reaching beyond the cube on every side.
    let g = Geometry::new([26, 26, 26], [0.05; 3], [-0.025; 3]).unwrap();
    let hex = mesh_of(CUBE.to_vec(), &[(CellKind::Hexahedron, &[0, 1, 2, 3, 4, 5, 6, 7])]);
    let wedges = mesh_of(
        CUBE.to_vec(),
        &[(CellKind::Wedge, &[0, 1, 3, 4, 5, 7]), (CellKind::Wedge, &[1, 2, 3, 5, 6, 7])],
    );
    // Six pyramids from the faces to the centre (node 8).
    let mut pts = CUBE.to_vec();
    pts.push([0.5; 3]);
    let pyramids = mesh_of(
        pts,
        &[
            (CellKind::Pyramid, &[0, 3, 2, 1, 8]),
            (CellKind::Pyramid, &[4, 5, 6, 7, 8]),
            (CellKind::Pyramid, &[0, 1, 5, 4, 8]),
            (CellKind::Pyramid, &[1, 2, 6, 5, 8]),
            (CellKind::Pyramid, &[2, 3, 7, 6, 8]),
            (CellKind::Pyramid, &[3, 0, 4, 7, 8]),
        ],
    );
    // Five tetrahedra.
    let tets = mesh_of(
        CUBE.to_vec(),
        &[
            (CellKind::Tetra, &[0, 1, 3, 4]),
            (CellKind::Tetra, &[1, 2, 3, 6]),
            (CellKind::Tetra, &[1, 4, 5, 6]),
            (CellKind::Tetra, &[3, 6, 7, 4]),
            (CellKind::Tetra, &[1, 3, 4, 6]),
        ],
    );
    for (name, m) in [("hex", &hex), ("wedges", &wedges), ("pyramids", &pyramids), ("tets", &tets)] {
        let v = rasterize_mesh(m, &g);
        assert_eq!(count(&v), 20 * 20 * 20, "{name}");
        assert_eq!(v.as_slice().iter().filter(|&&x| x != 0.0 && x != 1.0).count(), 0);
        assert_eq!(v.data[[0, 0, 0]], 0.0);
        assert_eq!(v.data[[1, 1, 1]], 1.0);
        assert_eq!(v.data[[20, 20, 20]], 1.0);
        assert_eq!(v.data[[21, 20, 20]], 0.0);
    }
}

#[test]
fn rasterising_on_an_oblique_grid_matches_a_direct_inside_test() {
    // A box 2 × 1 × 1.5 mm as one hexahedron, on a rotated anisotropic grid.
    let pts: Vec<[f64; 3]> = CUBE.iter().map(|p| [2.0 * p[0], p[1], 1.5 * p[2]]).collect();
    let m = mesh_of(pts, &[(CellKind::Hexahedron, &[0, 1, 2, 3, 4, 5, 6, 7])]);
    let a = 25f64.to_radians();
    let dir = [[a.cos(), -a.sin(), 0.0], [a.sin(), a.cos(), 0.0], [0.0, 0.0, 1.0]];
    let g = Geometry::with_direction([40, 40, 20], [0.1, 0.07, 0.13], [0.5, -1.3, -0.2], dir).unwrap();
    let v = rasterize_mesh(&m, &g);
    let mut want = 0;
    for k in 0..20 {
        for j in 0..40 {
            for i in 0..40 {
                let p = g.index_to_world([i as f64, j as f64, k as f64]);
                let inside =
                    (0.0..=2.0).contains(&p[0]) && (0.0..=1.0).contains(&p[1]) && (0.0..=1.5).contains(&p[2]);
                assert_eq!(v.data[[i, j, k]] == 1.0, inside, "voxel {i},{j},{k} at {p:?}");
                want += inside as usize;
            }
        }
    }
    assert!(want > 1000);
}

#[test]
fn rasterisation_skips_cells_with_missing_nodes() {
    let g = Geometry::new([4, 4, 4], [0.5; 3], [0.0; 3]).unwrap();
    let m = mesh_of(CUBE.to_vec(), &[(CellKind::Hexahedron, &[0, 1, 2, 3, 4, 5, 6, 99])]);
    assert_eq!(count(&rasterize_mesh(&m, &g)), 0);
}

#[test]
fn tongue_mesh_rasterised_at_1mm_has_the_mesh_volume() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/tongue-fe-mesh");
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("mesh_stats.json")).unwrap()).unwrap();
    let want = stats["volume_mm3_total"].as_f64().unwrap();
    let mesh = read_tongue(&root.join("tongue_hex.vtk"));
    let g = grid_around(&mesh, 1.0);
    let got = count(&rasterize_mesh(&mesh, &g)) as f64;
    eprintln!("tongue: rasterised {got} mm³ at 1 mm, mesh {want} mm³");
    assert!((got - want).abs() / want < 0.03, "rasterised {got} mm³ vs mesh {want} mm³");
}

fn read_tongue(path: &Path) -> Mesh {
    atlasmorph::io::mesh_formats::read_mesh(path, &Default::default()).unwrap()
}

fn grid_around(mesh: &Mesh, h: f64) -> Geometry {
    let (lo, hi) = mesh.bounds().unwrap();
    let origin = [lo[0].floor() - 2.0, lo[1].floor() - 2.0, lo[2].floor() - 2.0];
    let shape = std::array::from_fn(|a| ((hi[a] - origin[a]) / h).ceil() as usize + 3);
    Geometry::new(shape, [h; 3], origin).unwrap()
}

#[test]
fn affinely_morphed_tongue_rasterises_to_det_a_times_its_volume() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/tongue-fe-mesh");
    let mesh = read_tongue(&root.join("tongue_hex.vtk"));
    let a = [[1.1, 0.05, 0.0], [0.0, 0.95, 0.1], [-0.05, 0.0, 1.05]];
    let det = a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1])
        - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
        + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0]);
    let moved = morph(&mesh, &affine(a, [-20.0, 5.0, 3.0]));
    assert_eq!(moved.cells, mesh.cells);
    assert_eq!(moved.cell_data, mesh.cell_data); // scalars only in this file
    let before = count(&rasterize_mesh(&mesh, &grid_around(&mesh, 1.0))) as f64;
    let after = count(&rasterize_mesh(&moved, &grid_around(&moved, 1.0))) as f64;
    assert!((after / before - det).abs() < 0.01 * det, "volume ratio {} vs det {det}", after / before);
}

// ---------- morphing ----------

fn tagged_mesh() -> Mesh {
    let mut m = mesh_of(CUBE.to_vec(), &[(CellKind::Hexahedron, &[0, 1, 2, 3, 4, 5, 6, 7])]);
    let fibres: Vec<f64> = (0..8).flat_map(|_| [1.0, 0.0, 0.0]).collect();
    m.point_data.push(DataArray {
        name: "fibre".into(),
        components: 3,
        values: fibres,
        stored: ScalarType::Float32,
        is_direction: true,
    });
    m.point_data.push(DataArray {
        name: "disp".into(),
        components: 3,
        values: (0..24).map(|v| v as f64).collect(),
        stored: ScalarType::Float64,
        is_direction: false,
    });
    m.cell_data.push(DataArray {
        name: "cell_fibre".into(),
        components: 3,
        values: vec![0.0, 0.6, 0.8],
        stored: ScalarType::Float64,
        is_direction: true,
    });
    m.cell_data.push(DataArray::scalars("muscle", vec![3.0], ScalarType::Int32));
    m.node_sets = BTreeMap::from([("base".to_string(), vec![0, 1, 2, 3])]);
    m.element_sets = BTreeMap::from([("GG".to_string(), vec![0])]);
    m.polylines = Some(Polylines {
        points: vec![[0.2, 0.2, 0.2], [0.8, 0.2, 0.2]],
        lines: vec![vec![0, 1]],
        line_data: vec![DataArray {
            name: "tangent".into(),
            components: 3,
            values: vec![1.0, 0.0, 0.0],
            stored: ScalarType::Float64,
            is_direction: true,
        }],
    });
    m
}

fn mat_vec(a: &[[f64; 3]; 3], v: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|r| a[r][0] * v[0] + a[r][1] * v[1] + a[r][2] * v[2])
}

fn affine(a: [[f64; 3]; 3], t: [f64; 3]) -> FnMap<impl Fn([f64; 3]) -> [f64; 3] + Sync> {
    FnMap(move |p| {
        let q = mat_vec(&a, p);
        [q[0] + t[0], q[1] + t[1], q[2] + t[2]]
    })
}

fn assert_close(a: &[f64], b: &[f64], tol: f64) {
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(b) {
        assert!((x - y).abs() <= tol, "{a:?} vs {b:?}");
    }
}

#[test]
fn affine_morph_moves_nodes_exactly_and_keeps_everything_else() {
    let m = tagged_mesh();
    let a = [[1.2, 0.1, 0.0], [0.0, 0.9, 0.3], [0.05, 0.0, 1.1]];
    let t = [10.0, -5.0, 2.5];
    let map = affine(a, t);
    let out = morph(&m, &map);
    for (p, q) in m.points.iter().zip(&out.points) {
        let want = mat_vec(&a, *p);
        assert_eq!(*q, [want[0] + t[0], want[1] + t[1], want[2] + t[2]]);
    }
    assert_eq!(out.cells, m.cells);
    assert_eq!(out.node_sets, m.node_sets);
    assert_eq!(out.element_sets, m.element_sets);
    assert_eq!(out.point_data[1], m.point_data[1]); // not a direction: unchanged
    assert_eq!(out.cell_data[1], m.cell_data[1]);
    let pl = out.polylines.as_ref().unwrap();
    assert_eq!(pl.lines, vec![vec![0, 1]]);
    assert_close(&pl.points[1], &[1.2 * 0.8 + 0.02 + 10.0, 0.18 + 0.06 - 5.0, 0.04 + 0.22 + 2.5], 1e-12);
    // The default Jacobian of an affine map is its matrix.
    let f = map.jacobian([3.0, -7.0, 40.0]);
    assert_close(f.as_flattened(), a.as_flattened(), 1e-9);
    assert_eq!(out.validate(), Ok(()));
}

#[test]
fn fibres_rotate_with_a_rotation() {
    let m = tagged_mesh();
    let th = 40f64.to_radians();
    let rot = [[th.cos(), -th.sin(), 0.0], [th.sin(), th.cos(), 0.0], [0.0, 0.0, 1.0]];
    let out = morph(&m, &affine(rot, [1.0, 2.0, 3.0]));
    for v in out.point_data[0].values.chunks(3) {
        assert_close(v, &[th.cos(), th.sin(), 0.0], 1e-9);
    }
    let c = &out.cell_data[0].values;
    assert_close(c, &[-0.6 * th.sin(), 0.6 * th.cos(), 0.8], 1e-9);
    let tan = &out.polylines.as_ref().unwrap().line_data[0].values;
    assert_close(tan, &[th.cos(), th.sin(), 0.0], 1e-9);
}

#[test]
fn a_shear_turns_fibres_to_f_v_over_norm() {
    let m = tagged_mesh();
    let shear = [[1.0, 0.0, 0.7], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]; // x += 0.7 z
    let out = morph(&m, &affine(shear, [0.0; 3]));
    // (1,0,0) is along the shear direction: unchanged.
    for v in out.point_data[0].values.chunks(3) {
        assert_close(v, &[1.0, 0.0, 0.0], 1e-9);
    }
    // (0, 0.6, 0.8) ↦ (0.56, 0.6, 0.8) / |…|.
    let n = (0.56f64 * 0.56 + 0.36 + 0.64).sqrt();
    assert_close(&out.cell_data[0].values, &[0.56 / n, 0.6 / n, 0.8 / n], 1e-9);
}

#[test]
fn nonlinear_map_uses_the_local_deformation_gradient() {
    // x' = x + 2 sin(y / 4) (a smooth warp on a ~25 mm wavelength, like a B-spline level):
    // F·(0,1,0) = (0.5 cos(y / 4), 1, 0). Central differences with step h = JACOBIAN_STEP_MM err by at
    // most h²/6 · |∂³x'/∂y³| = h²/6 · 2/64 ≈ 5e-5·h²/0.01 per entry, hence the tolerance.
    let mut m = tagged_mesh();
    m.point_data[0].values = (0..8).flat_map(|_| [0.0, 1.0, 0.0]).collect();
    let out = morph(&m, &FnMap(|p: [f64; 3]| [p[0] + 2.0 * (p[1] / 4.0).sin(), p[1], p[2]]));
    let h = atlasmorph::mesh::morph::JACOBIAN_STEP_MM;
    let tol = 2.0 * h * h / 6.0 * 2.0 / 64.0;
    for (node, v) in m.points.iter().zip(out.point_data[0].values.chunks(3)) {
        let w = [0.5 * (node[1] / 4.0).cos(), 1.0, 0.0];
        let n = (w[0] * w[0] + 1.0).sqrt();
        assert_close(v, &[w[0] / n, w[1] / n, 0.0], tol);
    }
    assert_close(&out.points[2], &[1.0 + 2.0 * 0.25f64.sin(), 1.0, 0.0], 1e-15);
}

// ---------- command line ----------

fn run_cli(args: &[&std::ffi::OsStr]) -> (Option<i32>, String, String) {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_atlasmorph"))
        .arg("overlap")
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code(),
        String::from_utf8_lossy(&out.stdout).into(),
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

fn os<S: AsRef<std::ffi::OsStr> + ?Sized>(s: &S) -> &std::ffi::OsStr {
    s.as_ref()
}

#[test]
fn cli_overlap_reports_unreadable_input_as_a_usage_error() {
    let (code, _, err) = run_cli(&[os("/nonexistent/a.nii"), os("/nonexistent/b.nii"), os("--json")]);
    assert_eq!(code, Some(2), "{err}");
    assert!(err.contains("/nonexistent/a.nii"), "{err}");
}

#[test]
fn cli_overlap_json_of_slice_shifted_cubes_written_as_nifti() {
    use atlasmorph::io::nifti::{write_volume, NiftiDtype};
    let dir = std::env::temp_dir().join(format!("atlasmorph-overlap-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let shape = [14, 14, 10];
    let g = Geometry::new(shape, [1.0, 1.0, 5.0], [-7.0, 3.0, 20.0]).unwrap();
    let vol =
        |m: Vec<bool>| Volume::from_vec(g.clone(), m.into_iter().map(|v| v as u8 as f32).collect()).unwrap();
    let (pa, pb) = (dir.join("a.nii.gz"), dir.join("b.nii"));
    write_volume(&pa, &vol(block(shape, [2, 2, 2], [10, 10, 4])), NiftiDtype::UInt8).unwrap();
    write_volume(&pb, &vol(block(shape, [2, 2, 4], [10, 10, 4])), NiftiDtype::UInt8).unwrap();
    let (code, out, err) = run_cli(&[os(&pa), os(&pb), os("--json")]);
    std::fs::remove_dir_all(&dir).ok();
    assert_eq!(code, Some(0), "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    let keys: Vec<&str> = v.as_object().unwrap().keys().map(|k| k.as_str()).collect();
    assert_eq!(keys, ["dice", "hausdorff_mm", "mean_surface_mm", "overlap", "volume_a_mm3", "volume_b_mm3"]);
    assert_eq!(v["dice"], 0.5);
    assert!((v["overlap"].as_f64().unwrap() - 1.0 / 3.0).abs() < 1e-15);
    assert!((v["hausdorff_mm"].as_f64().unwrap() - 10.0).abs() < 1e-9);
    assert!((v["mean_surface_mm"].as_f64().unwrap() - 1300.0 / 272.0).abs() < 1e-9);
    assert!((v["volume_a_mm3"].as_f64().unwrap() - 2000.0).abs() < 1e-6);
}

#[test]
fn cli_overlap_on_real_masks() {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data");
    // Lung mask against itself: a perfect match; 721 043 lung voxels of 1.366 × 1.366 × 2.5 mm
    // (PROVENANCE.md).
    let lung = data.join("lung-ct-pair/lung_baseline_lungmask.nii.gz");
    let (code, out, err) = run_cli(&[os(&lung), os(&lung), os("--json")]);
    assert_eq!(code, Some(0), "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!((v["dice"].as_f64(), v["overlap"].as_f64()), (Some(1.0), Some(1.0)));
    assert_eq!((v["hausdorff_mm"].as_f64(), v["mean_surface_mm"].as_f64()), (Some(0.0), Some(0.0)));
    let want = 721_043.0 * 1.366 * 1.366 * 2.5;
    assert!((v["volume_a_mm3"].as_f64().unwrap() - want).abs() / want < 1e-4, "{v}");
    // Label 17 (left hippocampus) of the aseg: 6 115 voxels of 1 mm³ (labels.json).
    let aseg = data.join("brain-mri-pair/vxm_subject_aseg.nii.gz");
    let (code, out, err) = run_cli(&[os(&aseg), os(&aseg), os("--label"), os("17"), os("--json")]);
    assert_eq!(code, Some(0), "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert!((v["volume_b_mm3"].as_f64().unwrap() - 6115.0).abs() < 1e-6, "{v}");
    // Baseline and follow-up masks are on different grids: a usage error naming the problem.
    let follow = data.join("lung-ct-pair/lung_followup_lungmask.nii.gz");
    let (code, _, err) = run_cli(&[os(&lung), os(&follow)]);
    assert_eq!(code, Some(2));
    assert!(err.contains("different grids") && err.contains("shape"), "{err}");
    // Text output names every figure.
    let (code, out, _) = run_cli(&[os(&lung), os(&lung)]);
    assert_eq!(code, Some(0));
    for word in ["dice", "overlap", "hausdorff", "mean surface"] {
        assert!(out.contains(word), "{out}");
    }
}
