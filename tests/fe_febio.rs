//! The FEBio 4 model deck (`atlasmorph fe-model --solver febio`): FEBio is not installable here, so
//! the deck is checked against what FEBio 4 itself registers and reads, recorded from its source
//! (github.com/febiosoftware/FEBio at 65622b536bab6aab02a6121f771b05743f9a1584, files named below),
//! its element numbering against FEBio's own shape functions, and its mesh part read back.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use atlasmorph::demo::TONGUE_MUSCLES_JSON;
use atlasmorph::fe::boundary::{ensure_fixed_node_sets, BoundaryParams, BASE, MANDIBLE};
use atlasmorph::fe::febio::{febio_deck, isometric_fibre_stress_pa};
use atlasmorph::fe::fibres::muscle_fibre_directions;
use atlasmorph::fe::{Activation, Axes, FeSpec, MooneyRivlin, MuscleSelector};
use atlasmorph::io::mesh_formats::febio::read_febio_bytes;
use atlasmorph::io::mesh_formats::muscles::{attach_muscles_bytes, parse_muscle_file, MuscleFile};
use atlasmorph::io::mesh_formats::{read_mesh, ReadOptions};
use atlasmorph::mesh::{CellKind, Mesh};
use quick_xml::events::Event;

fn asset(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

/// An XML element of the deck, read with quick-xml directly (not our reader).
#[derive(Debug, Default)]
struct El {
    name: String,
    attrs: BTreeMap<String, String>,
    text: String,
    children: Vec<El>,
}

impl El {
    fn kids<'a>(&'a self, name: &'a str) -> impl Iterator<Item = &'a El> + 'a {
        self.children.iter().filter(move |c| c.name == name)
    }
    fn kid(&self, name: &str) -> &El {
        self.children
            .iter()
            .find(|c| c.name == name)
            .unwrap_or_else(|| panic!("<{}> has no <{name}>", self.name))
    }
    fn attr(&self, k: &str) -> &str {
        self.attrs.get(k).map(String::as_str).unwrap_or_else(|| panic!("<{}> has no {k}", self.name))
    }
    fn num(&self) -> f64 {
        self.text.trim().parse().unwrap_or_else(|_| panic!("<{}>{}", self.name, self.text))
    }
    fn vec(&self) -> Vec<f64> {
        self.text.split(',').map(|t| t.trim().parse().unwrap()).collect()
    }
}

fn parse(xml: &str) -> El {
    let mut r = quick_xml::Reader::from_str(xml);
    let mut stack = vec![El::default()];
    loop {
        match r.read_event().unwrap() {
            Event::Start(e) => stack.push(element(&e)),
            Event::Empty(e) => {
                let el = element(&e);
                stack.last_mut().unwrap().children.push(el);
            }
            Event::End(_) => {
                let el = stack.pop().unwrap();
                stack.last_mut().unwrap().children.push(el);
            }
            Event::Text(t) => stack.last_mut().unwrap().text.push_str(&t.decode().unwrap()),
            Event::Eof => break,
            _ => {}
        }
    }
    stack.pop().unwrap().children.pop().unwrap()
}

fn element(e: &quick_xml::events::BytesStart) -> El {
    El {
        name: String::from_utf8(e.name().as_ref().to_vec()).unwrap(),
        attrs: e
            .attributes()
            .map(|a| {
                let a = a.unwrap();
                (
                    String::from_utf8(a.key.as_ref().to_vec()).unwrap(),
                    a.unescape_value().unwrap().into_owned(),
                )
            })
            .collect(),
        ..El::default()
    }
}

/// The FEBio 4 classes the deck uses and the parameters and properties each reads (the
/// `BEGIN_FECORE_CLASS` blocks and `REGISTER_FECORE_CLASS` names of the files named).
const CLASSES: [(&str, &str, &[&str]); 9] = [
    // FEBioMech/FEPolynomalHyperElastic.cpp, + `density` of FESolidMaterial.cpp.
    (
        "material",
        "polynomial",
        &["density", "c01", "c02", "c10", "c11", "c12", "c20", "c21", "c22", "D1", "D2"],
    ),
    // FEBioMech/FEElasticMixture.cpp ("solid mixture"), + `density`, `mat_axis` (FEMaterial.cpp).
    ("material", "solid mixture", &["density", "solid", "mat_axis"]),
    // FEBioMech/FEPrescribedActiveContractionUniaxial.cpp.
    ("solid", "prescribed uniaxial active contraction", &["T0", "mat_axis"]),
    ("solid", "polynomial", &["density", "c01", "c02", "c10", "c11", "c12", "c20", "c21", "c22", "D1", "D2"]),
    // FEBioMech/FEFixedDisplacement.cpp ("zero displacement").
    ("bc", "zero displacement", &["x_dof", "y_dof", "z_dof"]),
    // FEBioMech/FEGenericBodyForce.cpp ("body force").
    ("body_load", "body force", &["force"]),
    // FECore/FELoadCurve.cpp ("loadcurve").
    ("load_controller", "loadcurve", &["interpolate", "extend", "points"]),
    // FECore/FETimeStepController.cpp ("default").
    (
        "time_stepper",
        "default",
        &["max_retries", "opt_iter", "dtmin", "dtmax", "aggressiveness", "cutback", "dtforce", "must_points"],
    ),
    // FEBioMech/FESolidSolver2.cpp ("solid") and its base FECore/FENewtonSolver.cpp.
    (
        "solver",
        "solid",
        &[
            "dtol",
            "etol",
            "rtol",
            "rhoi",
            "alpha",
            "beta",
            "gamma",
            "logSolve",
            "arc_length",
            "arc_length_scale",
            "lstol",
            "lsmin",
            "lsiter",
            "max_refs",
            "check_zero_diagonal",
            "zero_diagonal_tol",
            "reform_each_time_step",
            "diverge_reform",
            "min_residual",
            "max_residual",
            "qn_method",
        ],
    ),
];
/// FECore/FEAnalysis.cpp: the `<Control>` parameters and properties.
const CONTROL: [&str; 13] = [
    "analysis",
    "time_steps",
    "step_size",
    "final_time",
    "plot_zero_state",
    "plot_range",
    "plot_level",
    "output_level",
    "plot_stride",
    "output_stride",
    "adaptor_re_solve",
    "time_stepper",
    "solver",
];
/// The top-level sections the deck writes, in FEBio's order (FEBioXML/FEBioImport.cpp, version 4).
const SECTIONS: [&str; 11] = [
    "Module",
    "Control",
    "Material",
    "Mesh",
    "MeshDomains",
    "MeshData",
    "Boundary",
    "Loads",
    "LoadData",
    "Output",
    "Step",
];
/// FEBioMech/FEBioMechModule.cpp: the plot variables written.
const PLOT_VARIABLES: [&str; 3] = ["displacement", "stress", "Lagrange strain"];

fn check_class(el: &El) {
    let ty = el.attr("type");
    let (_, _, params) = CLASSES
        .iter()
        .find(|(tag, t, _)| *tag == el.name && *t == ty)
        .unwrap_or_else(|| panic!("<{} type=\"{ty}\"> is not an FEBio 4 class the deck may use", el.name));
    for c in &el.children {
        assert!(
            params.contains(&c.name.as_str()),
            "<{} type=\"{ty}\"> has no parameter <{}>",
            el.name,
            c.name
        );
    }
}

/// The hexahedral atlas with its muscles and derived fixed sets.
fn hex_atlas() -> (Mesh, MuscleFile) {
    let mut m = read_mesh(&asset("assets/tongue/tongue_hex.vtk"), &ReadOptions::default()).unwrap();
    attach_muscles_bytes(&mut m, TONGUE_MUSCLES_JSON, "muscles", None).unwrap();
    ensure_fixed_node_sets(&mut m, &Axes::default(), &BoundaryParams::default());
    (m, parse_muscle_file(TONGUE_MUSCLES_JSON, "muscles").unwrap())
}

fn mixed_atlas() -> (Mesh, MuscleFile) {
    let path = asset("../shared/data/tongue-fe-mesh-mixed/tongue_mixed.vtk");
    let mut m = read_mesh(&path, &ReadOptions::default()).unwrap();
    attach_muscles_bytes(&mut m, TONGUE_MUSCLES_JSON, "muscles", Some("parent_hex")).unwrap();
    ensure_fixed_node_sets(&mut m, &Axes::default(), &BoundaryParams::default());
    (m, parse_muscle_file(TONGUE_MUSCLES_JSON, "muscles").unwrap())
}

/// The paper's experiment after surgery: GGp at 10 %, its right half passive, with gravity.
fn surgery_spec() -> FeSpec {
    FeSpec {
        activations: vec![Activation::parse("GGP=0.1").unwrap()],
        passive: vec![MuscleSelector::parse("GGP:right").unwrap()],
        gravity: true,
        ..FeSpec::default()
    }
}

#[test]
fn the_deck_uses_only_what_febio_4_reads_with_the_papers_values() {
    let (mesh, muscles) = hex_atlas();
    let spec = surgery_spec();
    let (text, summary) = febio_deck(&mesh, &muscles, &spec).unwrap();
    let root = parse(&text);
    assert_eq!((root.name.as_str(), root.attr("version")), ("febio_spec", "4.0"));
    // Sections: known, once each, in FEBio's order.
    let names: Vec<&str> = root.children.iter().map(|c| c.name.as_str()).collect();
    let order: Vec<usize> = names
        .iter()
        .map(|n| SECTIONS.iter().position(|s| s == n).unwrap_or_else(|| panic!("section {n}")))
        .collect();
    assert!(order.windows(2).all(|w| w[0] < w[1]), "sections {names:?}");
    assert_eq!(root.kid("Module").attr("type"), "solid");
    let control = root.kid("Control");
    for c in &control.children {
        assert!(CONTROL.contains(&c.name.as_str()), "<Control> has no <{}>", c.name);
    }
    assert_eq!(control.kid("analysis").text, "STATIC");
    check_class(control.kid("time_stepper"));
    let solver = control.kid("solver");
    check_class(solver);
    assert_eq!(solver.kid("qn_method").attr("type"), "BFGS");

    // Materials: the paper's Mooney–Rivlin in MPa; FEBio's D1 multiplies (J − 1)²: K/2 = 10 MPa.
    let m = MooneyRivlin::default();
    let mats: Vec<&El> = root.kid("Material").kids("material").collect();
    assert_eq!(mats.len(), 2, "one passive and one active material (one level)");
    for mat in &mats {
        check_class(mat);
        let poly = if mat.attr("type") == "polynomial" { *mat } else { mat.kids("solid").next().unwrap() };
        check_class(poly);
        assert!((poly.kid("c10").num() - 1.037e-3).abs() < 1e-15);
        assert!((poly.kid("c20").num() - 4.86e-4).abs() < 1e-15);
        assert!((poly.kid("D1").num() - 10.0).abs() < 1e-12);
        // 1050 kg/m³ in tonne/mm³.
        assert!((mat.kid("density").num() - 1.05e-9).abs() < 1e-20);
    }
    let active = mats[1];
    assert_eq!(active.attr("type"), "solid mixture");
    let contraction = active.kids("solid").nth(1).unwrap();
    check_class(contraction);
    let t0 = contraction.kid("T0");
    assert_eq!(t0.attr("lc"), "1");
    // 716.4 Pa for a 10 % contraction (the unit test derives it), in MPa.
    assert!((t0.num() - isometric_fibre_stress_pa(&m, 0.1) * 1e-6).abs() < 1e-12);
    assert!((t0.num() - 7.164e-4).abs() < 1e-7);

    // Mesh: parts name domains; domains name materials; sets name elements that exist.
    let mesh_el = root.kid("Mesh");
    let mut part_of: BTreeMap<u64, String> = BTreeMap::new();
    for part in mesh_el.kids("Elements") {
        assert!(["tet4", "pyra5", "penta6", "hex8"].contains(&part.attr("type")));
        for e in part.kids("elem") {
            part_of.insert(e.attr("id").parse().unwrap(), part.attr("name").to_string());
        }
    }
    assert_eq!(part_of.len(), mesh.cells.len());
    let material_names: BTreeSet<&str> = mats.iter().map(|m| m.attr("name")).collect();
    let part_names: BTreeSet<&str> = part_of.values().map(String::as_str).collect();
    let domains: Vec<&El> = root.kid("MeshDomains").kids("SolidDomain").collect();
    assert_eq!(domains.len(), part_names.len());
    for d in &domains {
        assert!(part_names.contains(d.attr("name")) && material_names.contains(d.attr("mat")), "{d:?}");
    }
    let node_sets: BTreeMap<&str, Vec<f64>> =
        mesh_el.kids("NodeSet").map(|s| (s.attr("name"), s.vec())).collect();
    for s in mesh_el.kids("ElementSet") {
        assert!(!part_names.contains(s.attr("name")), "an element set named like a part");
        assert!(s.vec().iter().all(|&id| part_of.contains_key(&(id as u64))));
    }

    // Fibres: one material axis per element of the active part, `a` along the GGp fibre there.
    let axes: Vec<&El> = root.kid("MeshData").kids("ElementData").collect();
    assert_eq!(axes.len(), 1);
    assert_eq!(axes[0].attr("type"), "mat_axis");
    let active_part = axes[0].attr("elem_set");
    let members: Vec<u64> =
        part_of.iter().filter(|(_, p)| p.as_str() == active_part).map(|(&id, _)| id).collect();
    let lids: Vec<&El> = axes[0].kids("elem").collect();
    assert_eq!(lids.len(), members.len());
    assert_eq!(lids.len(), summary.active_elements);
    // The left GGp only (the right half is passive): 49 of the atlas' elements.
    assert_eq!(summary.active_elements, 49);
    let left = muscle_fibre_directions(&mesh, &muscles, "GGP_L").unwrap();
    let mut febio_to_cell = vec![0u32; mesh.cells.len() + 1];
    // Element ids are given part by part in the order the parts are written.
    let mut next = 1;
    for part in mesh_el.kids("Elements") {
        for e in part.kids("elem") {
            let nodes: Vec<u32> = e.vec().iter().map(|&n| n as u32 - 1).collect();
            let c = mesh.cells.iter().position(|c| c.nodes() == nodes.as_slice()).unwrap();
            febio_to_cell[next] = c as u32;
            next += 1;
        }
    }
    for (i, e) in lids.iter().enumerate() {
        assert_eq!(e.attr("lid"), (i + 1).to_string());
        let a = e.kid("a").vec();
        let cell = febio_to_cell[members[i] as usize];
        let f = left[&cell];
        let cos = (a[0] * f[0] + a[1] * f[1] + a[2] * f[2]).abs();
        assert!((cos - 1.0).abs() < 1e-9, "element {cell}: axis {a:?}, fibre {f:?}");
        let d = e.kid("d").vec();
        assert!((a[0] * d[0] + a[1] * d[1] + a[2] * d[2]).abs() < 1e-9, "d ⟂ a");
    }

    // Boundary: the mandible and base fixed in x, y and z.
    let bcs: Vec<&El> = root.kid("Boundary").kids("bc").collect();
    let fixed: BTreeSet<&str> = bcs.iter().map(|b| b.attr("node_set")).collect();
    assert_eq!(fixed, BTreeSet::from([MANDIBLE, BASE]));
    for b in &bcs {
        check_class(b);
        assert!(node_sets.contains_key(b.attr("node_set")));
        assert_eq!(["x_dof", "y_dof", "z_dof"].map(|d| b.kid(d).text.as_str()), ["1", "1", "1"]);
    }
    // Gravity: FEBio's body force enters as −ρf, so f = +g along superior (+z here), mm/s².
    let load = root.kid("Loads").kid("body_load");
    check_class(load);
    assert_eq!(load.kid("force").vec(), [0.0, 0.0, 9810.0]);
    let curve = root.kid("LoadData").kid("load_controller");
    check_class(curve);
    assert_eq!(curve.attr("id"), "1");
    let pts: Vec<Vec<f64>> = curve.kid("points").kids("pt").map(El::vec).collect();
    assert_eq!(pts, [[0.0, 0.0], [1.0, 1.0]]);
    let plot = root.kid("Output").kid("plotfile");
    assert_eq!(plot.attr("type"), "febio");
    for v in plot.kids("var") {
        assert!(PLOT_VARIABLES.contains(&v.attr("type")), "{v:?}");
    }
}

/// FEBio's shape functions (FECore/FESolidElementShape.cpp) of the element kinds.
fn shape(kind: CellKind, r: f64, s: f64, t: f64) -> Vec<f64> {
    match kind {
        CellKind::Tetra => vec![1.0 - r - s - t, r, s, t],
        CellKind::Wedge => {
            let (lo, hi) = (0.5 * (1.0 - t), 0.5 * (1.0 + t));
            vec![lo * (1.0 - r - s), lo * r, lo * s, hi * (1.0 - r - s), hi * r, hi * s]
        }
        CellKind::Pyramid | CellKind::Hexahedron => {
            let q = |a: f64, b: f64, c: f64| 0.125 * (1.0 + a * r) * (1.0 + b * s) * (1.0 + c * t);
            let mut h = vec![q(-1.0, -1.0, -1.0), q(1.0, -1.0, -1.0), q(1.0, 1.0, -1.0), q(-1.0, 1.0, -1.0)];
            if kind == CellKind::Pyramid {
                h.push(0.5 * (1.0 + t));
            } else {
                h.extend([q(-1.0, -1.0, 1.0), q(1.0, -1.0, 1.0), q(1.0, 1.0, 1.0), q(-1.0, 1.0, 1.0)]);
            }
            h
        }
    }
}

/// det ∂x/∂(r, s, t) of a cell at natural coordinates `p` (central differences of FEBio's shape
/// functions).
fn febio_jacobian(mesh: &Mesh, c: usize, p: [f64; 3]) -> f64 {
    let cell = &mesh.cells[c];
    let h = 1e-6;
    let mut j = [[0.0; 3]; 3];
    for k in 0..3 {
        let mut a = p;
        let mut b = p;
        a[k] += h;
        b[k] -= h;
        let (ha, hb) = (shape(cell.kind, a[0], a[1], a[2]), shape(cell.kind, b[0], b[1], b[2]));
        for (i, &n) in cell.nodes().iter().enumerate() {
            let x = mesh.points[n as usize];
            for d in 0..3 {
                j[d][k] += x[d] * (ha[i] - hb[i]) / (2.0 * h);
            }
        }
    }
    j[0][0] * (j[1][1] * j[2][2] - j[1][2] * j[2][1]) - j[0][1] * (j[1][0] * j[2][2] - j[1][2] * j[2][0])
        + j[0][2] * (j[1][0] * j[2][1] - j[1][1] * j[2][0])
}

/// Interior sample points of each kind's natural domain (its Gauss points' neighbourhood).
fn samples(kind: CellKind) -> Vec<[f64; 3]> {
    let g = 1.0 / 3f64.sqrt();
    match kind {
        CellKind::Tetra => vec![[0.25, 0.25, 0.25]],
        CellKind::Wedge => [[1.0 / 6.0, 1.0 / 6.0], [2.0 / 3.0, 1.0 / 6.0], [1.0 / 6.0, 2.0 / 3.0]]
            .iter()
            .flat_map(|&[r, s]| [[r, s, -g], [r, s, g]])
            .collect(),
        CellKind::Pyramid | CellKind::Hexahedron => {
            let mut v = Vec::new();
            for r in [-g, g] {
                for s in [-g, g] {
                    for t in [-g, g] {
                        v.push([r, s, t]);
                    }
                }
            }
            v
        }
    }
}

/// The mixed-element atlas' deck read back by our reader: the same nodes, every cell with its node
/// order (so FEBio's Jacobian is positive in every tetrahedron, pyramid, wedge and hexahedron), the
/// muscle and node sets.
#[test]
fn the_mixed_atlas_deck_reads_back_with_positive_febio_jacobians() {
    let (mesh, muscles) = mixed_atlas();
    let (text, summary) = febio_deck(&mesh, &muscles, &surgery_spec()).unwrap();
    let counts = mesh.count_by_kind();
    assert_eq!(
        [CellKind::Tetra, CellKind::Pyramid, CellKind::Wedge, CellKind::Hexahedron].map(|k| counts[&k]),
        [800, 764, 440, 1194]
    );
    assert_eq!(summary.elements, counts);
    let back = read_febio_bytes(text.as_bytes(), "model.feb", &ReadOptions::default()).unwrap();
    assert_eq!(back.points, mesh.points, "node coordinates exact");
    // Cells come back in part order: compare as the sets of node lists, per muscle set too.
    let key = |m: &Mesh, ids: &mut dyn Iterator<Item = u32>| -> BTreeSet<Vec<u32>> {
        ids.map(|c| m.cells[c as usize].nodes().to_vec()).collect()
    };
    assert_eq!(key(&back, &mut (0..back.cells.len() as u32)), key(&mesh, &mut (0..mesh.cells.len() as u32)));
    for (name, ids) in &mesh.element_sets {
        assert_eq!(
            key(&back, &mut back.element_sets[name].iter().copied()),
            key(&mesh, &mut ids.iter().copied()),
            "{name}"
        );
    }
    assert_eq!(back.node_sets, mesh.node_sets);
    for c in 0..back.cells.len() {
        for p in samples(back.cells[c].kind) {
            let j = febio_jacobian(&back, c, p);
            assert!(j > 0.0, "cell {c} ({:?}) at {p:?}: FEBio Jacobian {j}", back.cells[c].kind);
        }
    }
    // The deck's parts are the element kinds × {passive, active}, and are element sets when read.
    assert_eq!(
        back.element_sets["PASSIVE_tet4"].len() + back.element_sets.get("ACTIVE_1_tet4").map_or(0, Vec::len),
        800
    );
}

fn atlasmorph(args: &[&str]) -> std::process::Output {
    // A stand-in solver: `simulate` must refuse the FEBio deck before running anything.
    std::process::Command::new(env!("CARGO_BIN_EXE_atlasmorph"))
        .args(args)
        .env("ATLASMORPH_CCX", "/bin/false")
        .output()
        .unwrap()
}

/// The command writes the folder, and `simulate` says in one line that it runs CalculiX decks.
#[test]
fn fe_model_writes_an_febio_folder() {
    let dir = std::env::temp_dir().join(format!("atlasmorph-febio-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mesh = asset("assets/tongue/tongue_hex.vtk");
    let out = atlasmorph(&[
        "fe-model",
        mesh.to_str().unwrap(),
        "--solver",
        "febio",
        "--out",
        dir.to_str().unwrap(),
        "--activate",
        "GGP=0.1",
    ]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let said = String::from_utf8_lossy(&out.stdout);
    assert!(said.contains("FEBio 4 deck model.feb, 946 nodes, 740 elements, 98 active"), "{said}");
    let model: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("fe_model.json")).unwrap()).unwrap();
    assert_eq!((model["solver"].as_str(), model["deck"].as_str()), (Some("febio"), Some("model.feb")));
    let back = read_mesh(&dir.join("model.feb"), &ReadOptions::default()).unwrap();
    assert_eq!((back.points.len(), back.cells.len()), (946, 740));
    let sim = atlasmorph(&["simulate", dir.to_str().unwrap()]);
    let err = String::from_utf8_lossy(&sim.stderr);
    assert!(!sim.status.success() && err.trim().lines().count() == 1, "{err}");
    assert!(err.contains("runs CalculiX decks"), "{err}");
    let _ = std::fs::remove_dir_all(&dir);
}
