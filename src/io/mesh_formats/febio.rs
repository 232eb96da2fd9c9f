//! FEBio input files (`.feb`), **FEBio 4.0** format (`<febio_spec version="4.0">`): the mesh part.
//!
//! Writing: `Module type="solid"`; a placeholder material `Material1` (neo-Hookean, E = 1, v = 0.3,
//! density 1: replace it before solving, or write a whole model with `atlasmorph fe-model --solver
//! febio`, [`crate::fe::febio`]); `<Nodes>` (ids 1..n, coordinates in mm); one `<Elements>` block
//! (part) per element set and kind when the element sets partition the mesh (every cell in exactly one
//! set), otherwise one part per kind (`Part_hex8`, ...) with each element set also written as an
//! `<ElementSet>`; a `<NodeSet>` per node set (comma lists, the 4.0 syntax); one `<SolidDomain>` per
//! part in `<MeshDomains>`. Element types: `tet4`, `pyra5`, `penta6`, `hex8`, whose node order is
//! VTK's (the FEBio Jacobian of FEBio's own shape functions is positive where VTK's is: tested on the
//! mixed-element atlas). Element ids are 1..m **in the order written** (part by part), not the mesh's
//! cell order. Point and cell data and polylines are not written.
//!
//! Reading ([`read_febio_bytes`]): the `<Mesh>` section only — every `<Nodes>` block (ids strictly
//! increasing, as FEBio requires), every `<Elements>` part (cells in file order; a named part is also
//! an element set of that name, as in FEBio), `<NodeSet>` and `<ElementSet>` (comma lists of ids).
//! Materials, boundary conditions and mesh data are FEBio's and are not interpreted.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use super::text::{clip, fmt_f64, parse_real};
use super::xml::{parse_tree, Node};
use super::{check_writable, read_file, write_file, Location, MeshFormatError, ReadOptions};
use crate::mesh::{Cell, CellKind, Mesh};

/// The FEBio element types of the kinds, one table for writing and reading.
const FEBIO_TYPES: [(CellKind, &str); 4] = [
    (CellKind::Tetra, "tet4"),
    (CellKind::Pyramid, "pyra5"),
    (CellKind::Wedge, "penta6"),
    (CellKind::Hexahedron, "hex8"),
];

/// FEBio's name of an element kind.
pub fn febio_type(k: CellKind) -> &'static str {
    FEBIO_TYPES.iter().find(|(c, _)| *c == k).map_or("", |(_, n)| n)
}

/// The kind of an FEBio element type name.
fn febio_kind(name: &str) -> Option<CellKind> {
    FEBIO_TYPES.iter().find(|(_, n)| *n == name).map(|(c, _)| *c)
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

pub(crate) fn esc(s: &str) -> String {
    quick_xml::escape::escape(s).into_owned()
}

/// The `<?xml ...?>` line and the `<febio_spec>` and `<Module>` tags.
pub(crate) const FEBIO_HEAD: &str =
    "<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n<febio_spec version=\"4.0\">\n  <Module type=\"solid\"/>\n";

/// Write `<Nodes>`: ids 1..n.
pub(crate) fn write_nodes(s: &mut String, mesh: &Mesh) {
    s.push_str("    <Nodes name=\"Object1\">\n");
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
}

/// Write one `<Elements>` part of cells `ids` (all of one kind), numbering them from `*next`;
/// `febio_id[c]` receives each cell's id.
pub(crate) fn write_part(
    s: &mut String,
    mesh: &Mesh,
    name: &str,
    ids: &[u32],
    next: &mut usize,
    febio_id: &mut [usize],
) {
    let kind = mesh.cells[ids[0] as usize].kind;
    let _ = writeln!(s, "    <Elements type=\"{}\" name=\"{}\">", febio_type(kind), esc(name));
    for &c in ids {
        febio_id[c as usize] = *next;
        let nodes: Vec<String> = mesh.cells[c as usize].nodes().iter().map(|n| (n + 1).to_string()).collect();
        let _ = writeln!(s, "      <elem id=\"{next}\">{}</elem>", nodes.join(","));
        *next += 1;
    }
    s.push_str("    </Elements>\n");
}

/// Write a `<NodeSet>` per node set of the mesh.
pub(crate) fn write_node_sets(s: &mut String, mesh: &Mesh) {
    for (name, ids) in &mesh.node_sets {
        let l: Vec<String> = ids.iter().map(|n| (n + 1).to_string()).collect();
        let _ = writeln!(s, "    <NodeSet name=\"{}\">{}</NodeSet>", esc(name), l.join(","));
    }
}

/// Write an `<ElementSet>` per element set of the mesh, by the ids `febio_id` gave the cells.
pub(crate) fn write_element_sets(s: &mut String, mesh: &Mesh, febio_id: &[usize]) {
    for (name, ids) in &mesh.element_sets {
        let l: Vec<String> = ids.iter().map(|&c| febio_id[c as usize].to_string()).collect();
        let _ = writeln!(s, "    <ElementSet name=\"{}\">{}</ElementSet>", esc(name), l.join(","));
    }
}

/// The `.feb` text of a mesh; `name` labels errors.
pub fn febio_bytes(mesh: &Mesh, file: &str) -> Result<Vec<u8>, MeshFormatError> {
    check_writable(file, mesh)?;
    let parts = febio_parts(mesh);
    let partition = !mesh.element_sets.is_empty() && parts.iter().all(|(n, _)| !n.starts_with("Part_"));
    let mut s = String::from(FEBIO_HEAD);
    s.push_str("  <!-- Placeholder material written by atlasmorph: replace before solving. -->\n");
    s.push_str("  <Material>\n    <material id=\"1\" name=\"Material1\" type=\"neo-Hookean\">\n");
    s.push_str(
        "      <density>1</density>\n      <E>1</E>\n      <v>0.3</v>\n    </material>\n  </Material>\n",
    );
    s.push_str("  <Mesh>\n");
    write_nodes(&mut s, mesh);
    let mut febio_id = vec![0usize; mesh.cells.len()];
    let mut next = 1;
    for (name, ids) in &parts {
        write_part(&mut s, mesh, name, ids, &mut next, &mut febio_id);
    }
    write_node_sets(&mut s, mesh);
    if !partition {
        write_element_sets(&mut s, mesh, &febio_id);
    }
    s.push_str("  </Mesh>\n  <MeshDomains>\n");
    for (name, _) in &parts {
        let _ = writeln!(s, "    <SolidDomain name=\"{}\" mat=\"Material1\"/>", esc(name));
    }
    s.push_str("  </MeshDomains>\n</febio_spec>\n");
    Ok(s.into_bytes())
}

/// Read the mesh part of an FEBio 4.0 file (see the module documentation).
pub fn read_febio(path: &Path, opts: &ReadOptions) -> Result<Mesh, MeshFormatError> {
    read_febio_bytes(&read_file(path)?, &path.display().to_string(), opts)
}

/// The comma- or space-separated integers of an element's text.
fn id_list(n: &Node, file: &str) -> Result<Vec<u64>, MeshFormatError> {
    n.text
        .split([',', ' ', '\n', '\r', '\t'])
        .filter(|t| !t.is_empty())
        .map(|t| {
            t.parse::<u64>().map_err(|_| {
                MeshFormatError::malformed(file, Location::Byte(n.pos), format!("'{}' is not an id", clip(t)))
            })
        })
        .collect()
}

/// Read the mesh part of FEBio 4.0 text in memory; `file` labels errors.
pub fn read_febio_bytes(bytes: &[u8], file: &str, opts: &ReadOptions) -> Result<Mesh, MeshFormatError> {
    let root = parse_tree(bytes, false, file)?;
    let err = |pos: u64, m: String| MeshFormatError::malformed(file, Location::Byte(pos), m);
    if root.name != "febio_spec" {
        return Err(err(root.pos, format!("the root element is <{}>, not <febio_spec>", clip(&root.name))));
    }
    if root.attr("version") != Some("4.0") {
        let v = root.attr("version").unwrap_or("none");
        return Err(MeshFormatError::unsupported(
            file,
            Location::Byte(root.pos),
            format!("febio_spec version '{}' (only 4.0 is read)", clip(v)),
        ));
    }
    let mesh_node = root.child("Mesh").ok_or_else(|| err(root.pos, "no <Mesh> section".into()))?;
    let sections = |name: &'static str| mesh_node.children.iter().filter(move |c| c.name == name);
    let node_count: usize = sections("Nodes").map(|n| n.children.len()).sum();
    opts.check_nodes(file, node_count)?;
    let cell_count: usize = sections("Elements").map(|n| n.children.len()).sum();
    opts.check_cells(file, cell_count)?;
    let mut mesh = Mesh::default();
    let mut node_index: std::collections::HashMap<u64, u32> = std::collections::HashMap::new();
    let mut last_id = 0u64;
    for n in sections("Nodes").flat_map(|b| b.children.iter()).filter(|c| c.name == "node") {
        let id: u64 = n
            .attr("id")
            .and_then(|v| v.trim().parse().ok())
            .ok_or_else(|| err(n.pos, "<node> without a numeric id".into()))?;
        if id <= last_id {
            return Err(err(n.pos, format!("node id {id} after {last_id}: ids must increase")));
        }
        last_id = id;
        let v: Vec<f64> =
            n.text.split(',').map(|t| parse_real(t.trim())).collect::<Option<_>>().unwrap_or_default();
        if v.len() != 3 || v.iter().any(|x| !x.is_finite()) {
            return Err(err(
                n.pos,
                format!("node {id}: '{}' is not three finite numbers", clip(n.text.trim())),
            ));
        }
        node_index.insert(id, mesh.points.len() as u32);
        mesh.points.push([v[0], v[1], v[2]]);
    }
    let mut cell_index: std::collections::HashMap<u64, u32> = std::collections::HashMap::new();
    // Ids of elements in skipped parts, left out of the element sets.
    let mut skipped: std::collections::HashSet<u64> = std::collections::HashSet::new();
    for part in sections("Elements") {
        let ty = part.attr("type").unwrap_or("");
        let Some(kind) = febio_kind(ty) else {
            if opts.skip_unsupported_cells {
                tracing::warn!(file, element_type = %clip(ty), "skipping an <Elements> part of an unsupported type");
                skipped.extend(part.children.iter().filter_map(|e| e.attr("id")?.trim().parse::<u64>().ok()));
                continue;
            }
            return Err(MeshFormatError::unsupported(
                file,
                Location::Byte(part.pos),
                format!("element type '{}' (read: tet4, pyra5, penta6, hex8)", clip(ty)),
            ));
        };
        let mut members = Vec::with_capacity(part.children.len());
        for e in part.children.iter().filter(|c| c.name == "elem") {
            let id: u64 = e
                .attr("id")
                .and_then(|v| v.trim().parse().ok())
                .ok_or_else(|| err(e.pos, "<elem> without a numeric id".into()))?;
            let nodes: Vec<u32> = id_list(e, file)?
                .iter()
                .map(|n| {
                    node_index.get(n).copied().ok_or_else(|| err(e.pos, format!("element {id}: no node {n}")))
                })
                .collect::<Result<_, _>>()?;
            let cell = Cell::new(kind, &nodes).ok_or_else(|| {
                err(
                    e.pos,
                    format!("element {id}: {} nodes for a {ty} (needs {})", nodes.len(), kind.num_nodes()),
                )
            })?;
            let index = mesh.cells.len() as u32;
            if cell_index.insert(id, index).is_some() {
                return Err(err(e.pos, format!("a second element with id {id}")));
            }
            mesh.cells.push(cell);
            members.push(index);
        }
        if let Some(name) = part.attr("name").filter(|n| !n.is_empty()) {
            mesh.element_sets.entry(name.to_string()).or_default().extend(members);
        }
    }
    for set in sections("NodeSet") {
        let name = set.attr("name").ok_or_else(|| err(set.pos, "<NodeSet> without a name".into()))?;
        let ids: Vec<u32> = id_list(set, file)?
            .iter()
            .map(|n| {
                node_index
                    .get(n)
                    .copied()
                    .ok_or_else(|| err(set.pos, format!("node set {}: no node {n}", clip(name))))
            })
            .collect::<Result<_, _>>()?;
        mesh.node_sets.insert(name.to_string(), ids);
    }
    for set in sections("ElementSet") {
        let name = set.attr("name").ok_or_else(|| err(set.pos, "<ElementSet> without a name".into()))?;
        let ids: Vec<u32> = id_list(set, file)?
            .iter()
            .filter(|n| !skipped.contains(n))
            .map(|n| {
                cell_index
                    .get(n)
                    .copied()
                    .ok_or_else(|| err(set.pos, format!("element set {}: no element {n}", clip(name))))
            })
            .collect::<Result<_, _>>()?;
        if mesh.element_sets.insert(name.to_string(), ids).is_some() {
            return Err(err(set.pos, format!("a second element set named '{}'", clip(name))));
        }
    }
    mesh.validate().map_err(|e| err(mesh_node.pos, e.to_string()))?;
    Ok(mesh)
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
        // Read back: the same nodes, the cells in written order, the sets (and the parts as sets).
        let back = read_febio_bytes(&febio_bytes(&m, "t").unwrap(), "t", &ReadOptions::default()).unwrap();
        assert_eq!(back.points, m.points);
        assert_eq!(back.cells, m.cells, "written part by part: the tetrahedra, then the pyramid");
        assert_eq!(back.element_sets["a"], [0, 2]);
        assert_eq!(back.element_sets["c"], [1]);
        assert_eq!(back.element_sets["Part_pyra5"], [2]);
    }

    #[test]
    fn bad_files_are_clear_errors() {
        let o = ReadOptions::default();
        let wrap = |mesh: &str| format!("<febio_spec version=\"4.0\"><Mesh>{mesh}</Mesh></febio_spec>");
        let nodes = "<Nodes><node id=\"1\">0,0,0</node><node id=\"2\">1,0,0</node><node id=\"3\">0,1,0</node><node id=\"4\">0,0,1</node></Nodes>";
        for (text, want) in [
            ("<febio_spec version=\"2.5\"><Mesh/></febio_spec>".to_string(), "version '2.5'"),
            ("<VTKFile/>".to_string(), "not <febio_spec>"),
            (
                wrap("<Nodes><node id=\"2\">0,0,0</node><node id=\"1\">0,0,0</node></Nodes>"),
                "ids must increase",
            ),
            (wrap("<Nodes><node id=\"1\">0,0</node></Nodes>"), "three finite numbers"),
            (
                wrap(&format!(
                    "{nodes}<Elements type=\"tet4\" name=\"p\"><elem id=\"1\">1,2,3,9</elem></Elements>"
                )),
                "no node 9",
            ),
            (
                wrap(&format!(
                    "{nodes}<Elements type=\"tet4\" name=\"p\"><elem id=\"1\">1,2,3</elem></Elements>"
                )),
                "3 nodes for a tet4",
            ),
            (
                wrap(&format!(
                    "{nodes}<Elements type=\"tet10\" name=\"p\"><elem id=\"1\">1</elem></Elements>"
                )),
                "element type 'tet10'",
            ),
            (wrap(&format!("{nodes}<ElementSet name=\"s\">4</ElementSet>")), "no element 4"),
            (wrap(&format!("{nodes}<NodeSet name=\"s\">1,x</NodeSet>")), "'x' is not an id"),
        ] {
            let e = read_febio_bytes(text.as_bytes(), "t.feb", &o).unwrap_err().to_string();
            assert!(e.contains(want), "{text}: {e}");
        }
        let small = ReadOptions { max_nodes: 3, ..ReadOptions::default() };
        let e = read_febio_bytes(wrap(nodes).as_bytes(), "t.feb", &small).unwrap_err().to_string();
        assert!(e.contains("4 nodes, more than the limit of 3"), "{e}");
    }
}
