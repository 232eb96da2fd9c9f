//! The FEBio 4 model deck (`model.feb`) of an FE model: the same model as the CalculiX deck
//! ([`super::calculix`]) in FEBio's terms. Units: mm, N, tonne, s (MPa).
//!
//! - **Passive material**: FEBio's `polynomial` hyperelastic material, the same strain energy as
//!   CalculiX's `*HYPERELASTIC, POLYNOMIAL, N=2`: `W = Σ cij (Ĩ1−3)^i (Ĩ2−3)^j + D1 (J−1)²`. Note
//!   FEBio's `D1` **multiplies** the volumetric term (`FEPolynomialHyperElastic::U`), where Abaqus'
//!   divides by it: FEBio `D1 = K/2`. FEBio's `Mooney-Rivlin` is not used: it has no C20 term, and
//!   the paper's material has C20 = 486 Pa.
//! - **Activation**: an *active fibre stress*, FEBio's `prescribed uniaxial active contraction`
//!   (Cauchy stress `T0/J (F a)⊗(F a)`, `a` the first material axis) in a `solid mixture` with the
//!   passive material, `T0` ramped over the step by load curve 1. This is the paper's own kind of
//!   model (a Hill-type active fibre stress). `T0` is the stress that the active strain of the
//!   CalculiX deck produces when the element is held at its length
//!   ([`isometric_fibre_stress_pa`]), so a `--activate MUSCLE=LEVEL` means the same in both decks. Where
//!   several activated muscles overlap, the fibre axis and contraction are those of the most contracted
//!   principal direction of the summed active strain ([`super::fibres`]).
//! - **Fibre directions**: per element, `<MeshData><ElementData type="mat_axis">` on each active
//!   part (`a` = fibre, `d` = the second axis).
//! - **Boundary conditions**: one `zero displacement` per fixed node set.
//! - **Gravity**: a `body force` of `+g` along `superior`: FEBio's body force enters the residual
//!   as `−ρ f` (`FEElasticSolidDomain::BodyForce`), so `f` is minus the acceleration.
//! - **Step**: static, 10 steps of 0.1 with automatic time stepping (`dtmax` 0.25), full-Newton-like
//!   BFGS; the plot file holds displacement, stress and Lagrange strain.
//!
//! FEBio is not installed here; the deck is checked against the class and parameter names that FEBio
//! registers and reads (see `tests/fe_febio.rs`), and its mesh part is read back by our reader.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use super::calculix::DeckSummary;
use super::fibres::active_expansions;
use super::{FeError, FeSpec, MooneyRivlin};
use crate::io::mesh_formats::febio::{
    esc, febio_type, write_element_sets, write_node_sets, write_nodes, write_part, FEBIO_HEAD,
};
use crate::io::mesh_formats::muscles::MuscleFile;
use crate::io::mesh_formats::MeshFormatError;
use crate::mesh::{CellKind, Mesh};

/// The deck's file name in a model folder.
pub const FEBIO_DECK_FILE: &str = "model.feb";
/// The passive material's name (and the prefix of its parts).
pub const PASSIVE_MATERIAL: &str = "PASSIVE";
/// Gravity (mm/s²).
const GRAVITY_MM_S2: f64 = super::calculix::GRAVITY_MM_S2;
/// The load curve that ramps activation and gravity over the step.
const RAMP_CURVE: u32 = 1;

/// A number as the deck writes it.
fn num(v: f64) -> String {
    format!("{v:.9e}")
}

/// The active fibre stress (Pa) equivalent to an active contraction `e` along the fibres: the Cauchy
/// stress difference `σ_ff − σ_⊥` that the active-strain model ([`super`]) produces in an element held
/// at its length. There the elastic part is the isochoric uniaxial stretch `λ = 1/(1 − e)` along the
/// fibre, whose stress difference for `W(Ĩ1, Ĩ2)` is `2 (λ² − 1/λ) (W1 + W2/λ)`; an active stress
/// `T0 a⊗a` gives `T0`. (Pressure is taken up by the volumetric term in both.)
pub fn isometric_fibre_stress_pa(m: &MooneyRivlin, e: f64) -> f64 {
    let l = 1.0 / (1.0 - e);
    let (i1, i2) = (l * l + 2.0 / l, 2.0 * l + 1.0 / (l * l));
    let (a, b) = (i1 - 3.0, i2 - 3.0);
    let w1 = m.c10_pa + 2.0 * m.c20_pa * a + m.c11_pa * b;
    let w2 = m.c01_pa + m.c11_pa * a + 2.0 * m.c02_pa * b;
    2.0 * (l * l - 1.0 / l) * (w1 + w2 / l)
}

/// The polynomial material's parameters (MPa), indented by `pad`.
fn polynomial(s: &mut String, m: &MooneyRivlin, pad: &str) {
    let mpa = |pa: f64| num(pa * 1e-6);
    for (name, v) in
        [("c01", m.c01_pa), ("c02", m.c02_pa), ("c10", m.c10_pa), ("c11", m.c11_pa), ("c20", m.c20_pa)]
    {
        let _ = writeln!(s, "{pad}<{name}>{}</{name}>", mpa(v));
    }
    // FEBio: U = D1 (J − 1)², so D1 = K/2.
    let _ = writeln!(s, "{pad}<D1>{}</D1>", mpa(m.bulk_modulus_pa / 2.0));
}

/// The `<Control>` section: a static step with automatic time stepping.
const CONTROL: &str = "  <Control>
    <analysis>STATIC</analysis>
    <time_steps>10</time_steps>
    <step_size>0.1</step_size>
    <time_stepper type=\"default\">
      <max_retries>10</max_retries>
      <opt_iter>10</opt_iter>
      <dtmin>1e-06</dtmin>
      <dtmax>0.25</dtmax>
    </time_stepper>
    <solver type=\"solid\">
      <dtol>0.001</dtol>
      <etol>0.01</etol>
      <rtol>0</rtol>
      <lstol>0.9</lstol>
      <max_refs>25</max_refs>
      <qn_method type=\"BFGS\">
        <max_ups>10</max_ups>
      </qn_method>
    </solver>
  </Control>
";

/// The deck text of `mesh` with `spec`; the muscle file gives the fibres of activated muscles.
pub fn febio_deck(
    mesh: &Mesh,
    muscles: &MuscleFile,
    spec: &FeSpec,
) -> Result<(String, DeckSummary), FeError> {
    mesh.validate().map_err(|e| MeshFormatError::unwritable(FEBIO_DECK_FILE, e.to_string()))?;
    let fixed_nodes = spec.fixed_node_count(mesh)?;
    let active = active_expansions(mesh, muscles, spec)?;
    let m = &spec.material;
    // One active material per distinct fibre stress.
    let mut materials: BTreeMap<String, usize> = BTreeMap::new();
    let mut material_of = vec![0usize; mesh.cells.len()];
    for (&c, x) in &active {
        let t0 = num(isometric_fibre_stress_pa(m, -x.alpha[0]) * 1e-6);
        let next = materials.len() + 1;
        material_of[c as usize] = *materials.entry(t0).or_insert(next);
    }
    let material_name = |k: usize| if k == 0 { PASSIVE_MATERIAL.to_string() } else { format!("ACTIVE_{k}") };
    // Parts: material × element kind.
    let mut parts: BTreeMap<(usize, CellKind), Vec<u32>> = BTreeMap::new();
    for (c, cell) in mesh.cells.iter().enumerate() {
        parts.entry((material_of[c], cell.kind)).or_default().push(c as u32);
    }
    let part_name = |k: usize, kind: CellKind| format!("{}_{}", material_name(k), febio_type(kind));
    for (k, kind) in parts.keys() {
        let name = part_name(*k, *kind);
        if mesh.element_sets.contains_key(&name) {
            return Err(FeError::BadValue(format!(
                "the mesh has an element set '{name}', a name the deck uses"
            )));
        }
    }

    let mut s = String::from(FEBIO_HEAD);
    s.push_str(CONTROL);
    let density = num(m.density_kg_m3 * 1e-12);
    s.push_str("  <Material>\n");
    let _ = writeln!(s, "    <material id=\"1\" name=\"{PASSIVE_MATERIAL}\" type=\"polynomial\">");
    let _ = writeln!(s, "      <density>{density}</density>");
    polynomial(&mut s, m, "      ");
    s.push_str("    </material>\n");
    let mut by_index: Vec<(&String, &usize)> = materials.iter().collect();
    by_index.sort_by_key(|(_, &k)| k);
    for (t0, &k) in &by_index {
        let _ = writeln!(
            s,
            "    <material id=\"{}\" name=\"{}\" type=\"solid mixture\">",
            k + 1,
            material_name(k)
        );
        let _ = writeln!(s, "      <density>{density}</density>");
        s.push_str("      <solid type=\"polynomial\">\n");
        polynomial(&mut s, m, "        ");
        s.push_str("      </solid>\n      <solid type=\"prescribed uniaxial active contraction\">\n");
        let _ = writeln!(s, "        <T0 lc=\"{RAMP_CURVE}\">{t0}</T0>");
        s.push_str("      </solid>\n    </material>\n");
    }
    s.push_str("  </Material>\n  <Mesh>\n");
    write_nodes(&mut s, mesh);
    let mut febio_id = vec![0usize; mesh.cells.len()];
    let mut next = 1;
    for ((k, kind), ids) in &parts {
        write_part(&mut s, mesh, &part_name(*k, *kind), ids, &mut next, &mut febio_id);
    }
    write_node_sets(&mut s, mesh);
    write_element_sets(&mut s, mesh, &febio_id);
    s.push_str("  </Mesh>\n  <MeshDomains>\n");
    for (k, kind) in parts.keys() {
        let _ = writeln!(
            s,
            "    <SolidDomain name=\"{}\" mat=\"{}\"/>",
            esc(&part_name(*k, *kind)),
            material_name(*k)
        );
    }
    s.push_str("  </MeshDomains>\n");
    if !active.is_empty() {
        s.push_str("  <MeshData>\n");
        for ((k, kind), ids) in parts.iter().filter(|((k, _), _)| *k > 0) {
            let _ = writeln!(
                s,
                "    <ElementData type=\"mat_axis\" elem_set=\"{}\">",
                esc(&part_name(*k, *kind))
            );
            for (lid, c) in ids.iter().enumerate() {
                let [a, d, _] = active[c].axes;
                let _ = writeln!(
                    s,
                    "      <elem lid=\"{}\"><a>{},{},{}</a><d>{},{},{}</d></elem>",
                    lid + 1,
                    num(a[0]),
                    num(a[1]),
                    num(a[2]),
                    num(d[0]),
                    num(d[1]),
                    num(d[2])
                );
            }
            s.push_str("    </ElementData>\n");
        }
        s.push_str("  </MeshData>\n");
    }
    s.push_str("  <Boundary>\n");
    for f in &spec.fixed {
        let _ =
            writeln!(s, "    <bc name=\"fix_{0}\" type=\"zero displacement\" node_set=\"{0}\">", esc(&f.set));
        for (axis, on) in ["x", "y", "z"].iter().zip(f.dofs) {
            let _ = writeln!(s, "      <{axis}_dof>{}</{axis}_dof>", u8::from(on));
        }
        s.push_str("    </bc>\n");
    }
    s.push_str("  </Boundary>\n");
    if spec.gravity {
        let f = spec.axes.superior.map(|v| num(v * GRAVITY_MM_S2));
        let _ = writeln!(
            s,
            "  <Loads>\n    <body_load type=\"body force\">\n      <force lc=\"{RAMP_CURVE}\">{},{},{}</force>\n    </body_load>\n  </Loads>",
            f[0], f[1], f[2]
        );
    }
    let _ = writeln!(
        s,
        "  <LoadData>\n    <load_controller id=\"{RAMP_CURVE}\" type=\"loadcurve\">\n      <interpolate>LINEAR</interpolate>\n      <extend>CONSTANT</extend>\n      <points>\n        <pt>0,0</pt>\n        <pt>1,1</pt>\n      </points>\n    </load_controller>\n  </LoadData>"
    );
    s.push_str("  <Output>\n    <plotfile type=\"febio\">\n      <var type=\"displacement\"/>\n      <var type=\"stress\"/>\n      <var type=\"Lagrange strain\"/>\n    </plotfile>\n  </Output>\n</febio_spec>\n");
    Ok((s, DeckSummary::of(mesh, active.len(), materials.len(), fixed_nodes, spec.gravity)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_fibre_stress_is_the_isometric_stress_of_the_active_strain() {
        let m = MooneyRivlin::default();
        // Independently: for an isochoric uniaxial stretch λ, σ_ff − σ_⊥ = λ dW/dλ with
        // W(λ) = C10 (I1 − 3) + C20 (I1 − 3)², I1 = λ² + 2/λ (central differences).
        let w = |l: f64| {
            let a = l * l + 2.0 / l - 3.0;
            m.c10_pa * a + m.c20_pa * a * a
        };
        for e in [0.05, 0.1, 0.2, 0.4] {
            let l = 1.0 / (1.0 - e);
            let h = 1e-6;
            let want = l * (w(l + h) - w(l - h)) / (2.0 * h);
            let got = isometric_fibre_stress_pa(&m, e);
            assert!((got - want).abs() < 1e-6 * want, "e {e}: {got} vs {want}");
        }
        // e = 0.1 by hand: λ = 1/0.9, λ² − 1/λ = 1.234568 − 0.9 = 0.334568, Ĩ1 − 3 = 0.034568,
        // W1 = 1037 + 2·486·0.034568 = 1070.60 Pa: T0 = 2·0.334568·1070.60 = 716.4 Pa.
        assert!((isometric_fibre_stress_pa(&m, 0.1) - 716.4).abs() < 0.1);
        // Small contractions: the small-strain limit 3μ·ε (μ = 2 C10, ε = λ − 1 = e/(1 − e)).
        let small = 3.0 * m.shear_modulus_pa() * 0.001 / 0.999;
        assert!((isometric_fibre_stress_pa(&m, 0.001) / small - 1.0).abs() < 1e-3);
    }
}
