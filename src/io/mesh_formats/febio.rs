//! FEBio input files (`.feb`), written in **FEBio 4.0** format (`<febio_spec version="4.0">`); not read.
//!
//! What is written: `Module type="solid"`; a placeholder material `Material1` (neo-Hookean, E = 1,
//! v = 0.3, density 1: replace it before solving); `<Nodes>` (ids 1..n, coordinates in mm); one
//! `<Elements>` block (part) per element set and kind when the element sets partition the mesh (every
//! cell in exactly one set), otherwise one part per kind (`Part_hex8`, ...) with each element set also
//! written as an `<ElementSet>`; a `<NodeSet>` per node set (comma lists, the 4.0 syntax); one
//! `<SolidDomain>` per part in `<MeshDomains>`. Element types: `tet4`, `pyra5`, `penta6`, `hex8`,
//! whose node order is VTK's. Element ids are 1..m **in the order written** (part by part), not the
//! mesh's cell order. Point and cell data and polylines are not written.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use super::text::fmt_f64;
use super::{check_writable, write_file, MeshFormatError};
use crate::mesh::{CellKind, Mesh};

/// FEBio's name of an element kind.
pub fn febio_type(k: CellKind) -> &'static str {
    match k {
        CellKind::Tetra => "tet4",
        CellKind::Pyramid => "pyra5",
        CellKind::Wedge => "penta6",
        CellKind::Hexahedron => "hex8",
    }
}

/// Write a mesh as an FEBio 4.0 `.feb` file.
pub fn write_febio(path: &Path, mesh: &Mesh) -> Result<(), MeshFormatError> {
    write_file(path, &febio_bytes(mesh, &path.display().to_string())?)
}

/// The parts (name, cell indices) of the written file: see the module documentation.
pub fn febio_parts(mesh: &Mesh) -> Vec<(String, Vec<u32>)> {
    let mut owner: Vec<Option<&str>> = vec![None; mesh.cells.len()];
    let mut partition = !mesh.element_sets.is_empty();
    for (name, ids) in &mesh.element_sets {
        for &c in ids {
            match owner.get_mut(c as usize) {
                Some(o @ None) => *o = Some(name),
                _ => partition = false,
            }
        }
    }
    partition &= owner.iter().all(Option::is_some);
    let mut parts: BTreeMap<(String, CellKind), Vec<u32>> = BTreeMap::new();
    for (ci, c) in mesh.cells.iter().enumerate() {
        let key = match owner[ci] {
            Some(set) if partition => set.to_string(),
            _ => "Part".to_string(),
        };
        parts.entry((key, c.kind)).or_default().push(ci as u32);
    }
    let kinds_of = |name: &str| parts.keys().filter(|(n, _)| n == name).count();
    parts
        .iter()
        .map(|((name, kind), ids)| {
            let label = if !partition || kinds_of(name) > 1 {
                format!("{name}_{}", febio_type(*kind))
            } else {
                name.clone()
            };
            (label, ids.clone())
        })
        .collect()
}

fn esc(s: &str) -> String {
    quick_xml::escape::escape(s).into_owned()
}

/// The `.feb` text of a mesh; `name` labels errors.
pub fn febio_bytes(mesh: &Mesh, file: &str) -> Result<Vec<u8>, MeshFormatError> {
    check_writable(file, mesh)?;
    let parts = febio_parts(mesh);
    let partition = !mesh.element_sets.is_empty() && parts.iter().all(|(n, _)| !n.starts_with("Part_"));
    let mut s = String::from("<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<febio_spec version=\"4.0\">\n");
    s.push_str("  <Module type=\"solid\"/>\n");
    s.push_str("  <!-- Placeholder material written by atlasmorph: replace before solving. -->\n");
    s.push_str("  <Material>\n    <material id=\"1\" name=\"Material1\" type=\"neo-Hookean\">\n");
    s.push_str(
        "      <density>1</density>\n      <E>1</E>\n      <v>0.3</v>\n    </material>\n  </Material>\n",
    );
    s.push_str("  <Mesh>\n    <Nodes name=\"Object1\">\n");
    for (i, p) in mesh.points.iter().enumerate() {
        let _ = writeln!(
            s,
            "      <node id=\"{}\">{},{},{}</node>",
            i + 1,
            fmt_f64(p[0]),
            fmt_f64(p[1]),
            fmt_f64(p[2])
        );
    }
    s.push_str("    </Nodes>\n");
    let mut febio_id = vec![0usize; mesh.cells.len()];
    let mut next = 1;
    for (name, ids) in &parts {
        let kind = mesh.cells[ids[0] as usize].kind;
        let _ = writeln!(s, "    <Elements type=\"{}\" name=\"{}\">", febio_type(kind), esc(name));
        for &c in ids {
            febio_id[c as usize] = next;
            let nodes: Vec<String> =
                mesh.cells[c as usize].nodes().iter().map(|n| (n + 1).to_string()).collect();
            let _ = writeln!(s, "      <elem id=\"{next}\">{}</elem>", nodes.join(","));
            next += 1;
        }
        s.push_str("    </Elements>\n");
    }
    for (name, ids) in &mesh.node_sets {
        let l: Vec<String> = ids.iter().map(|n| (n + 1).to_string()).collect();
        let _ = writeln!(s, "    <NodeSet name=\"{}\">{}</NodeSet>", esc(name), l.join(","));
    }
    if !partition {
        for (name, ids) in &mesh.element_sets {
            let l: Vec<String> = ids.iter().map(|&c| febio_id[c as usize].to_string()).collect();
            let _ = writeln!(s, "    <ElementSet name=\"{}\">{}</ElementSet>", esc(name), l.join(","));
        }
    }
    s.push_str("  </Mesh>\n  <MeshDomains>\n");
    for (name, _) in &parts {
        let _ = writeln!(s, "    <SolidDomain name=\"{}\" mat=\"Material1\"/>", esc(name));
    }
    s.push_str("  </MeshDomains>\n</febio_spec>\n");
    Ok(s.into_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::Cell;

    #[test]
    fn partitioning_sets_become_parts() {
        let mut m = Mesh {
            points: vec![[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 1.0, 1.0]],
            cells: vec![
                Cell::new(CellKind::Tetra, &[0, 1, 2, 3]).unwrap(),
                Cell::new(CellKind::Tetra, &[1, 2, 3, 4]).unwrap(),
                Cell::new(CellKind::Pyramid, &[0, 1, 4, 2, 3]).unwrap(),
            ],
            ..Default::default()
        };
        m.element_sets.insert("a".into(), vec![0, 2]);
        m.element_sets.insert("b".into(), vec![1]);
        let names: Vec<String> = febio_parts(&m).into_iter().map(|p| p.0).collect();
        assert_eq!(names, ["a_tet4", "a_pyra5", "b"]);
        let text = String::from_utf8(febio_bytes(&m, "t").unwrap()).unwrap();
        assert!(!text.contains("<ElementSet"));
        assert!(text.contains("<SolidDomain name=\"b\" mat=\"Material1\"/>"));
        m.element_sets.insert("c".into(), vec![1]);
        let names: Vec<String> = febio_parts(&m).into_iter().map(|p| p.0).collect();
        assert_eq!(names, ["Part_tet4", "Part_pyra5"]);
    }
}
