//! The CalculiX input deck (`model.inp`) of an FE model: the mesh part from the Abaqus writer, the
//! Mooney–Rivlin material, one `*ORIENTATION` and section per activated element, the fixed node sets,
//! and one static step with nonlinear geometry. Units: mm, N, tonne, s (MPa).
//!
//! Element types ([`super::ElementOrder`]):
//! - **quadratic** (the default): `C3D10`, `C3D15`, `C3D20R`, and pyramids as collapsed `C3D20R`
//!   (CalculiX has no pyramid), midside nodes at the edge midpoints. No volumetric locking at the
//!   quasi-incompressible bulk modulus (2·10⁷ Pa): the 50 mm column under gravity sags as the
//!   analytic estimate (`tests/fe.rs`). About 15× slower to solve than linear.
//! - **linear**: tetrahedra `C3D4`, wedges `C3D6`, hexahedra `C3D8` (or `C3D8I`,
//!   [`super::HexElement`]), pyramids `C3D8` with nodes `0,1,2,3,4,4,4,4`. The fully integrated
//!   linear elements lock volumetrically: gravity displacements come out about ten times too small
//!   (the column: 0.17 mm for an analytic 2.07 mm). `C3D8I` does not lock there (1.82 mm) but does
//!   not converge on the atlas' GGp activation at that bulk modulus.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::Serialize;

use super::fibres::{active_expansions, ActiveExpansion};
use super::{ElementOrder, FeError, FeSpec};
use crate::io::mesh_formats::abaqus::{abaqus_text, write_labels, AbaqusWriteOptions};
use crate::io::mesh_formats::muscles::MuscleFile;
use crate::mesh::quadratic::QuadraticCells;
use crate::mesh::{CellKind, Mesh};

/// The deck's file name in a model folder.
pub const DECK_FILE: &str = "model.inp";
/// The element set of the passive elements in the deck.
pub const PASSIVE_SET: &str = "PASSIVE_ELEMENTS";
/// Gravity (mm/s²).
pub const GRAVITY_MM_S2: f64 = 9810.0;

/// What a deck contains, for the model's summary.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DeckSummary {
    /// Nodes.
    pub nodes: usize,
    /// Elements of each kind.
    pub elements: BTreeMap<CellKind, usize>,
    /// The element order of the deck.
    pub element_order: ElementOrder,
    /// Midside nodes added after the mesh's nodes (quadratic decks).
    pub midside_nodes: usize,
    /// Pyramids written as collapsed hexahedra (`C3D8` or `C3D20R`).
    pub pyramids_collapsed: usize,
    /// Elements with an active contraction.
    pub active_elements: usize,
    /// Distinct active materials (expansion coefficient triples).
    pub active_materials: usize,
    /// Nodes with at least one fixed component.
    pub fixed_nodes: usize,
    /// Whether gravity is applied.
    pub gravity: bool,
}

impl DeckSummary {
    /// The summary of a deck of `mesh` (no pyramids collapsed, linear).
    pub fn of(
        mesh: &Mesh,
        active_elements: usize,
        active_materials: usize,
        fixed_nodes: usize,
        gravity: bool,
    ) -> Self {
        Self {
            nodes: mesh.points.len(),
            elements: mesh.count_by_kind(),
            element_order: ElementOrder::Linear,
            midside_nodes: 0,
            pyramids_collapsed: 0,
            active_elements,
            active_materials,
            fixed_nodes,
            gravity,
        }
    }
}

/// A number as the deck writes it: 10 significant digits, exponent form (short enough for
/// CalculiX's 132-character lines).
fn num(v: f64) -> String {
    format!("{v:.9e}")
}

fn material(s: &mut String, name: &str, spec: &FeSpec, alpha: Option<[f64; 3]>) {
    let m = &spec.material;
    let mpa = |pa: f64| num(pa * 1e-6);
    let d1 = 2.0 / (m.bulk_modulus_pa * 1e-6);
    let _ = writeln!(s, "*MATERIAL, NAME={name}\n*HYPERELASTIC, POLYNOMIAL, N=2");
    let _ = writeln!(
        s,
        "{}, {}, {}, {}, {}, {}, 0.",
        mpa(m.c10_pa),
        mpa(m.c01_pa),
        mpa(m.c20_pa),
        mpa(m.c11_pa),
        mpa(m.c02_pa),
        num(d1)
    );
    // kg/m³ → tonne/mm³.
    let _ = writeln!(s, "*DENSITY\n{}", num(m.density_kg_m3 * 1e-12));
    if let Some(a) = alpha {
        let _ = writeln!(s, "*EXPANSION, TYPE=ORTHO, ZERO=0.\n{}, {}, {}", num(a[0]), num(a[1]), num(a[2]));
    }
}

/// The deck text of `mesh` with `spec`; the muscle file gives the fibres of activated muscles.
pub fn calculix_deck(
    mesh: &Mesh,
    muscles: &MuscleFile,
    spec: &FeSpec,
) -> Result<(String, DeckSummary), FeError> {
    let opts = AbaqusWriteOptions {
        collapsed_pyramids: true,
        all_sets: true,
        hexahedron_type: Some(spec.hex_element.calculix_type()),
        quadratic: spec.element_order == ElementOrder::Quadratic,
    };
    let mut s = abaqus_text(mesh, "model.inp", &opts)?;
    let fixed_nodes = spec.fixed_node_count(mesh)?;
    let active = active_expansions(mesh, muscles, spec)?;
    s.push_str("** Passive tissue: 5-parameter Mooney-Rivlin (C10, C01, C20, C11, C02 in MPa; D1 = 2/K).\n");
    material(&mut s, "PASSIVE", spec, None);
    // One material per distinct coefficient triple.
    let mut materials: BTreeMap<String, usize> = BTreeMap::new();
    let mut material_of: Vec<(u32, usize, ActiveExpansion)> = Vec::with_capacity(active.len());
    for (&c, x) in &active {
        let key = x.alpha.map(num).join(",");
        let next = materials.len();
        let k = *materials.entry(key).or_insert(next);
        if k == next {
            s.push_str("** Active: orthotropic expansion along the element orientation (1 = fibre).\n");
            material(&mut s, &format!("ACTIVE_{k}"), spec, Some(x.alpha));
        }
        material_of.push((c, k, *x));
    }
    let passive: Vec<u32> = (0..mesh.cells.len() as u32).filter(|c| !active.contains_key(c)).collect();
    if !passive.is_empty() {
        let _ = writeln!(s, "*ELSET, ELSET={PASSIVE_SET}");
        write_labels(&mut s, &passive);
        let _ = writeln!(s, "*SOLID SECTION, ELSET={PASSIVE_SET}, MATERIAL=PASSIVE");
    }
    for (c, k, x) in &material_of {
        let l = c + 1;
        let (a, b) = (x.axes[0], x.axes[1]);
        let _ = writeln!(s, "*ELSET, ELSET=ACT_{l}\n{l}");
        let _ = writeln!(s, "*ORIENTATION, NAME=OR_{l}, SYSTEM=RECTANGULAR");
        let _ = writeln!(
            s,
            "{}, {}, {}, {}, {}, {}",
            num(a[0]),
            num(a[1]),
            num(a[2]),
            num(b[0]),
            num(b[1]),
            num(b[2])
        );
        let _ = writeln!(s, "*SOLID SECTION, ELSET=ACT_{l}, MATERIAL=ACTIVE_{k}, ORIENTATION=OR_{l}");
    }
    s.push_str("*BOUNDARY\n");
    for f in &spec.fixed {
        for (d, _) in f.dofs.iter().enumerate().filter(|&(_, &on)| on) {
            let _ = writeln!(
                s,
                "{}, {}, {}",
                crate::io::mesh_formats::abaqus::set_name("model.inp", &f.set)?,
                d + 1,
                d + 1
            );
        }
    }
    s.push_str("*INITIAL CONDITIONS, TYPE=TEMPERATURE\nNALL, 0.\n");
    s.push_str("*STEP, NLGEOM, INC=1000\n*STATIC\n0.1, 1., 1e-6, 0.25\n");
    if !active.is_empty() {
        s.push_str("** Activation: unit temperature rise, expansion only in the active materials.\n*TEMPERATURE\nNALL, 1.\n");
    }
    if spec.gravity {
        let g = spec.axes.superior.map(|v| num(-v));
        let _ = writeln!(s, "*DLOAD\nEALL, GRAV, {}, {}, {}, {}", num(GRAVITY_MM_S2), g[0], g[1], g[2]);
    }
    s.push_str("*NODE FILE\nU\n*EL FILE\nE\n*END STEP\n");
    let mut summary = DeckSummary::of(mesh, active.len(), materials.len(), fixed_nodes, spec.gravity);
    summary.pyramids_collapsed = summary.elements.get(&CellKind::Pyramid).copied().unwrap_or(0);
    summary.element_order = spec.element_order;
    if spec.element_order == ElementOrder::Quadratic {
        summary.midside_nodes = QuadraticCells::of(mesh).midside.len();
    }
    Ok((s, summary))
}
