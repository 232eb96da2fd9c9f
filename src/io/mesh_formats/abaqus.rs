//! Abaqus input files (`.inp`): the mesh part — `*NODE`, `*ELEMENT`, `*NSET`, `*ELSET`.
//!
//! Reading: keywords and parameters are case-insensitive; `**` lines are comments; other keywords
//! (`*HEADING`, `*MATERIAL`, `*STEP`, ...) and their data lines are skipped. `*NODE` lines are
//! `label, x, y[, z]` (mm; a missing z is 0), `NSET=` on `*NODE` puts the nodes in that set.
//! `*ELEMENT, TYPE=...` reads C3D4* (tetra), C3D5* (pyramid), C3D6* (wedge), C3D8* (hexahedron),
//! any suffix letters (C3D8R, C3D4H, ...), data lines continued with a trailing comma; Abaqus node
//! order equals VTK's. Other element types are an [`MeshFormatError::Unsupported`] error, or skipped
//! with [`ReadOptions::skip_unsupported_cells`]. `ELSET=` on `*ELEMENT` puts the elements in that set.
//! `*NSET` / `*ELSET` data are labels or names of earlier sets; with `GENERATE`, `first, last[, step]`.
//! Nodes and cells keep the order of the file; labels are mapped to 0-based indices. `*PART` /
//! `*INSTANCE` structure is not interpreted (a flat, single-part file is assumed).
//!
//! Writing: `*NODE` (labels 1..n, full-precision coordinates), one `*ELEMENT` block per run of cells of
//! one kind (C3D4, C3D5, C3D6, C3D8), `*NSET` / `*ELSET` for every set (names with characters other than
//! letters, digits and `_` are double-quoted). Point and cell data and polylines have no place in
//! the mesh part of an input file and are not written. [`abaqus_text`] with [`AbaqusWriteOptions`]
//! also writes pyramids as collapsed `C3D8` (for CalculiX, which has no pyramid), another hexahedron
//! type, and the all-node / all-element sets `NALL` / `EALL`: the mesh part of the FE decks of
//! [`crate::fe::calculix`].

use std::collections::{BTreeMap, HashMap, HashSet};
use std::fmt::Write as _;
use std::path::Path;

use super::text::{clip, fmt_f64, parse_real};
use super::{check_writable, read_file, write_file, Location, MeshFormatError, ReadOptions};
use crate::mesh::quadratic::{collapsed_pyramid, QuadraticCells};
use crate::mesh::{Cell, CellKind, Mesh};

/// Read an Abaqus `.inp` file's mesh.
pub fn read_abaqus(path: &Path, opts: &ReadOptions) -> Result<Mesh, MeshFormatError> {
    read_abaqus_bytes(&read_file(path)?, &path.display().to_string(), opts)
}

fn abaqus_kind(t: &str) -> Option<CellKind> {
    let rest = t.strip_prefix("C3D")?;
    let digits: String = rest.chars().take_while(|c| c.is_ascii_digit()).collect();
    if !rest[digits.len()..].chars().all(|c| c.is_ascii_alphabetic()) {
        return None;
    }
    match digits.as_str() {
        "4" => Some(CellKind::Tetra),
        "5" => Some(CellKind::Pyramid),
        "6" => Some(CellKind::Wedge),
        "8" => Some(CellKind::Hexahedron),
        _ => None,
    }
}

fn abaqus_type(k: CellKind) -> &'static str {
    match k {
        CellKind::Tetra => "C3D4",
        CellKind::Pyramid => "C3D5",
        CellKind::Wedge => "C3D6",
        CellKind::Hexahedron => "C3D8",
    }
}

/// A keyword line: upper-cased name and parameters (upper-cased keys, values as written, unquoted).
fn keyword(line: &str) -> (String, Vec<(String, String)>) {
    let mut parts = split_commas(&line[1..]);
    let name = parts.first().map(|s| s.trim().to_ascii_uppercase()).unwrap_or_default();
    let params = parts
        .drain(..)
        .skip(1)
        .filter(|p| !p.trim().is_empty())
        .map(|p| match p.split_once('=') {
            Some((k, v)) => (k.trim().to_ascii_uppercase(), unquote(v.trim())),
            None => (p.trim().to_ascii_uppercase(), String::new()),
        })
        .collect();
    (name, params)
}

/// Split at commas outside double quotes.
fn split_commas(s: &str) -> Vec<String> {
    let mut out = vec![String::new()];
    let mut quoted = false;
    for c in s.chars() {
        match c {
            '"' => {
                quoted = !quoted;
                if let Some(l) = out.last_mut() {
                    l.push(c);
                }
            }
            ',' if !quoted => out.push(String::new()),
            _ => {
                if let Some(l) = out.last_mut() {
                    l.push(c);
                }
            }
        }
    }
    out
}

fn unquote(s: &str) -> String {
    s.strip_prefix('"').and_then(|x| x.strip_suffix('"')).unwrap_or(s).to_string()
}

enum Block {
    Node(Option<String>),
    Element { kind: Option<CellKind>, elset: Option<String>, pending: Vec<(i64, usize)> },
    Set { node: bool, name: String, generate: bool },
    Skip,
}

/// A set entry: a label, a generated range, or another set's name, with its line.
enum Entry {
    Label(i64),
    Range(i64, i64, i64),
    Set(String),
}

/// A set definition in file order: (is a node set, name, entries with their lines).
type SetDef = (bool, String, Vec<(Entry, usize)>);

/// Read an Abaqus `.inp` from memory; `name` labels errors.
pub fn read_abaqus_bytes(bytes: &[u8], name: &str, opts: &ReadOptions) -> Result<Mesh, MeshFormatError> {
    let err = |ln: usize, m: String| MeshFormatError::malformed(name, Location::Line(ln), m);
    let mut mesh = Mesh::default();
    let mut node_ix: HashMap<i64, u32> = HashMap::new();
    let mut elem_ix: HashMap<i64, u32> = HashMap::new();
    let mut skipped_elems: HashSet<i64> = HashSet::new();
    // Set definitions in file order: (is node set, name, entries with lines).
    let mut sets: Vec<SetDef> = Vec::new();
    let mut block = Block::Skip;
    let mut last_line = 0;
    let text = String::from_utf8_lossy(bytes);
    for (i, raw) in text.lines().enumerate() {
        let ln = i + 1;
        last_line = ln;
        let line = raw.trim();
        if line.is_empty() || line.starts_with("**") {
            continue;
        }
        if line.starts_with('*') {
            if let Block::Element { pending, .. } = &block {
                if let Some(&(_, l)) = pending.first() {
                    return Err(err(l, "element data line ends with a comma but is not continued".into()));
                }
            }
            let (kw, params) = keyword(line);
            let param = |k: &str| params.iter().find(|(p, _)| p == k).map(|(_, v)| v.clone());
            block = match kw.as_str() {
                "NODE" => Block::Node(param("NSET")),
                "ELEMENT" => {
                    let t = param("TYPE").ok_or_else(|| err(ln, "*ELEMENT without TYPE=".into()))?;
                    let kind = abaqus_kind(&t.to_ascii_uppercase());
                    if kind.is_none() && !opts.skip_unsupported_cells {
                        return Err(MeshFormatError::unsupported(
                            name,
                            Location::Line(ln),
                            format!(
                                "element type {} (C3D4, C3D5, C3D6, C3D8 and variants are read)",
                                clip(&t)
                            ),
                        ));
                    }
                    if kind.is_none() {
                        tracing::warn!(
                            file = name,
                            line = ln,
                            element_type = t,
                            "skipping elements of an unsupported type"
                        );
                    }
                    Block::Element { kind, elset: param("ELSET"), pending: Vec::new() }
                }
                "NSET" | "ELSET" => {
                    let node = kw == "NSET";
                    let n = param(&kw).ok_or_else(|| err(ln, format!("*{kw} without {kw}=")))?;
                    Block::Set { node, name: n, generate: param("GENERATE").is_some() }
                }
                _ => Block::Skip,
            };
            continue;
        }
        match &mut block {
            Block::Skip => {}
            Block::Node(nset) => {
                let f: Vec<&str> = line.split(',').map(str::trim).filter(|s| !s.is_empty()).collect();
                if !(3..=4).contains(&f.len()) {
                    return Err(err(
                        ln,
                        format!("node line needs 'label, x, y[, z]', has {} fields", f.len()),
                    ));
                }
                let label = f[0]
                    .parse::<i64>()
                    .map_err(|_| err(ln, format!("node label '{}' is not an integer", clip(f[0]))))?;
                let mut p = [0.0; 3];
                for (k, t) in f[1..].iter().enumerate() {
                    p[k] = parse_real(t)
                        .filter(|v| v.is_finite())
                        .ok_or_else(|| err(ln, format!("coordinate '{}' is not a finite number", clip(t))))?;
                }
                opts.check_nodes(name, mesh.points.len() + 1)?;
                if node_ix.insert(label, mesh.points.len() as u32).is_some() {
                    return Err(err(ln, format!("node {label} is defined twice")));
                }
                mesh.points.push(p);
                if let Some(s) = nset {
                    sets.push((true, s.clone(), vec![(Entry::Label(label), ln)]));
                }
            }
            Block::Element { kind, elset, pending } => {
                for t in line.split(',').map(str::trim) {
                    if t.is_empty() {
                        continue;
                    }
                    let v = t
                        .parse::<i64>()
                        .map_err(|_| err(ln, format!("'{}' is not an integer label", clip(t))))?;
                    pending.push((v, ln));
                }
                let need = kind.map_or(0, |k| k.num_nodes() + 1);
                if line.ends_with(',') && (need == 0 || pending.len() < need) {
                    continue;
                }
                let entries = std::mem::take(pending);
                let Some((label, _)) = entries.first().copied() else { continue };
                let Some(k) = *kind else {
                    skipped_elems.insert(label);
                    continue;
                };
                if entries.len() != need {
                    return Err(err(
                        ln,
                        format!(
                            "element {label} has {} nodes, {} needs {}",
                            entries.len() - 1,
                            abaqus_type(k),
                            need - 1
                        ),
                    ));
                }
                let mut ids = Vec::with_capacity(need - 1);
                for &(n, l) in &entries[1..] {
                    ids.push(
                        *node_ix
                            .get(&n)
                            .ok_or_else(|| err(l, format!("element {label} refers to undefined node {n}")))?,
                    );
                }
                opts.check_cells(name, mesh.cells.len() + 1)?;
                if elem_ix.insert(label, mesh.cells.len() as u32).is_some() {
                    return Err(err(ln, format!("element {label} is defined twice")));
                }
                mesh.cells.push(Cell::new(k, &ids).ok_or_else(|| err(ln, "node count".into()))?);
                if let Some(s) = elset {
                    sets.push((false, s.clone(), vec![(Entry::Label(label), ln)]));
                }
            }
            Block::Set { node, name: set, generate } => {
                let f: Vec<&str> = line.split(',').map(str::trim).filter(|s| !s.is_empty()).collect();
                let mut entries = Vec::new();
                if *generate {
                    let v: Option<Vec<i64>> = f.iter().map(|t| t.parse().ok()).collect();
                    match v.as_deref() {
                        Some([a, b]) if a <= b => entries.push((Entry::Range(*a, *b, 1), ln)),
                        Some([a, b, s]) if a <= b && *s > 0 => entries.push((Entry::Range(*a, *b, *s), ln)),
                        _ => {
                            return Err(err(
                                ln,
                                "GENERATE line must be 'first, last[, step]' with first <= last, step > 0"
                                    .into(),
                            ))
                        }
                    }
                } else {
                    for t in f {
                        entries.push((
                            t.parse::<i64>().map(Entry::Label).unwrap_or_else(|_| Entry::Set(unquote(t))),
                            ln,
                        ));
                    }
                }
                sets.push((*node, set.clone(), entries));
            }
        }
    }
    if let Block::Element { pending, .. } = &block {
        if !pending.is_empty() {
            return Err(err(last_line, "file ends inside an element's node list".into()));
        }
    }
    // Resolve sets in file order (a set may name sets defined before it).
    let mut node_sets: BTreeMap<String, Vec<u32>> = BTreeMap::new();
    let mut elem_sets: BTreeMap<String, Vec<u32>> = BTreeMap::new();
    for (is_node, set, entries) in sets {
        let (index, known) = if is_node { (&node_ix, &node_sets) } else { (&elem_ix, &elem_sets) };
        let what = if is_node { "node" } else { "element" };
        let mut ids = Vec::new();
        for (e, ln) in entries {
            match e {
                Entry::Label(l) => match index.get(&l) {
                    Some(&i) => ids.push(i),
                    None if !is_node && skipped_elems.contains(&l) => {}
                    None => return Err(err(ln, format!("set {set}: {what} {l} is not defined"))),
                },
                Entry::Range(a, b, s) => {
                    let count = b.checked_sub(a).and_then(|d| (d / s).checked_add(1));
                    if count.is_none_or(|c| c as u64 > index.len() as u64 + skipped_elems.len() as u64) {
                        return Err(err(
                            ln,
                            format!("set {set}: GENERATE {a}..{b} names more {what}s than exist"),
                        ));
                    }
                    let mut next = Some(a);
                    while let Some(l) = next.filter(|&l| l <= b) {
                        next = l.checked_add(s);
                        match index.get(&l) {
                            Some(&i) => ids.push(i),
                            None if !is_node && skipped_elems.contains(&l) => {}
                            None => return Err(err(ln, format!("set {set}: {what} {l} is not defined"))),
                        }
                    }
                }
                Entry::Set(other) => {
                    let o = known.iter().find(|(k, _)| k.eq_ignore_ascii_case(&other));
                    let o = o.ok_or_else(|| {
                        err(
                            ln,
                            format!("set {set}: '{}' is neither a label nor an earlier set", clip(&other)),
                        )
                    })?;
                    ids.extend_from_slice(o.1);
                }
            }
        }
        let target = if is_node { &mut node_sets } else { &mut elem_sets };
        let list = target.entry(set).or_default();
        list.extend(ids);
        list.sort_unstable();
        list.dedup();
    }
    mesh.node_sets = node_sets;
    mesh.element_sets = elem_sets;
    mesh.validate().map_err(|e| MeshFormatError::malformed(name, Location::Whole, e.to_string()))?;
    Ok(mesh)
}

/// Write a mesh as an Abaqus `.inp` (mesh part only).
pub fn write_abaqus(path: &Path, mesh: &Mesh) -> Result<(), MeshFormatError> {
    write_file(path, &abaqus_bytes(mesh, &path.display().to_string())?)
}

/// A set name as Abaqus reads it (quoted when it has characters other than letters, digits and `_`).
pub(crate) fn set_name(file: &str, n: &str) -> Result<String, MeshFormatError> {
    if n.is_empty() || n.contains(['"', ',', '\n', '\r']) {
        return Err(MeshFormatError::unwritable(file, format!("set name {n:?} cannot be written to Abaqus")));
    }
    let plain = n.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
        && n.starts_with(|c: char| c.is_ascii_alphabetic());
    Ok(if plain { n.to_string() } else { format!("\"{n}\"") })
}

/// Write 0-based indices as 1-based labels, 16 a line.
pub(crate) fn write_labels(s: &mut String, ids: &[u32]) {
    for chunk in ids.chunks(16) {
        let l: Vec<String> = chunk.iter().map(|i| (i + 1).to_string()).collect();
        let _ = writeln!(s, "{}", l.join(", "));
    }
}

/// Options of the Abaqus writer beyond the plain mesh part.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct AbaqusWriteOptions {
    /// Write pyramids as collapsed 8-node hexahedra `C3D8` with nodes `0, 1, 2, 3, 4, 4, 4, 4` (apex
    /// repeated on the top face), for solvers without a 5-node pyramid, such as CalculiX. The reader
    /// then sees hexahedra with repeated nodes, not pyramids.
    pub collapsed_pyramids: bool,
    /// Put every node in the set `NALL` and every element in `ELSET=EALL` (for loads and sections).
    pub all_sets: bool,
    /// The element type written for hexahedra (e.g. CalculiX's `C3D8I`); `None`: `C3D8`. Linear
    /// output only.
    pub hexahedron_type: Option<&'static str>,
    /// Write every cell as its quadratic counterpart ([`crate::mesh::quadratic`]): `C3D10`, `C3D15`,
    /// `C3D20R` (reduced integration), pyramids as collapsed `C3D20R`; the midside nodes follow the
    /// mesh's nodes, and a node set takes the midside nodes of the edges it holds both ends of.
    pub quadratic: bool,
}

/// The quadratic element type of a kind (see [`AbaqusWriteOptions::quadratic`]).
fn quadratic_type(k: CellKind) -> &'static str {
    match k {
        CellKind::Tetra => "C3D10",
        CellKind::Wedge => "C3D15",
        CellKind::Pyramid | CellKind::Hexahedron => "C3D20R",
    }
}

/// One element's data line(s): label and nodes (1-based), at most 16 entries on a line, a line that
/// continues ending in a comma.
fn write_element(s: &mut String, label: usize, nodes: &[u32]) {
    let entries: Vec<String> =
        std::iter::once(label.to_string()).chain(nodes.iter().map(|n| (n + 1).to_string())).collect();
    let lines: Vec<String> = entries.chunks(16).map(|l| l.join(", ")).collect();
    let _ = writeln!(s, "{}", lines.join(",\n"));
}

/// The `.inp` text of a mesh; `name` labels errors.
pub fn abaqus_bytes(mesh: &Mesh, file: &str) -> Result<Vec<u8>, MeshFormatError> {
    Ok(abaqus_text(mesh, file, &AbaqusWriteOptions::default())?.into_bytes())
}

/// The mesh part of an `.inp` (from `*HEADING` to the last `*ELSET`) with `opts`; `file` labels errors.
pub fn abaqus_text(mesh: &Mesh, file: &str, opts: &AbaqusWriteOptions) -> Result<String, MeshFormatError> {
    check_writable(file, mesh)?;
    let quadratic = opts.quadratic.then(|| QuadraticCells::of(mesh));
    let nall = if opts.all_sets { ", NSET=NALL" } else { "" };
    let mut s = format!("*HEADING\natlasmorph mesh, LPS mm\n*NODE{nall}\n");
    let midside = quadratic.as_ref().map(|q| q.midside_points(mesh)).unwrap_or_default();
    for (i, p) in mesh.points.iter().chain(&midside).enumerate() {
        let _ = writeln!(s, "{}, {}, {}, {}", i + 1, fmt_f64(p[0]), fmt_f64(p[1]), fmt_f64(p[2]));
    }
    let collapse = |k: CellKind| opts.collapsed_pyramids && k == CellKind::Pyramid;
    let mut kind = None;
    for (ci, c) in mesh.cells.iter().enumerate() {
        let written = match c.kind {
            k if quadratic.is_some() => quadratic_type(k),
            CellKind::Pyramid if collapse(c.kind) => "C3D8",
            CellKind::Hexahedron => opts.hexahedron_type.unwrap_or("C3D8"),
            k => abaqus_type(k),
        };
        if kind != Some(written) {
            let eall = if opts.all_sets { ", ELSET=EALL" } else { "" };
            let _ = writeln!(s, "*ELEMENT, TYPE={written}{eall}");
            kind = Some(written);
        }
        match &quadratic {
            Some(q) => write_element(&mut s, ci + 1, &q.cells[ci]),
            None if collapse(c.kind) => write_element(&mut s, ci + 1, &collapsed_pyramid(c.nodes())),
            None => write_element(&mut s, ci + 1, c.nodes()),
        }
    }
    for (n, ids) in &mesh.node_sets {
        let _ = writeln!(s, "*NSET, NSET={}", set_name(file, n)?);
        match &quadratic {
            Some(q) => write_labels(&mut s, &q.extend_node_set(mesh, ids)),
            None => write_labels(&mut s, ids),
        }
    }
    for (n, ids) in &mesh.element_sets {
        let _ = writeln!(s, "*ELSET, ELSET={}", set_name(file, n)?);
        write_labels(&mut s, ids);
    }
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_generate_continuations_and_set_references() {
        let src = "*Heading\n** comment\n*Node, nset=all\n1, 0., 0., 0.\n2, 1., 0., 0.\n3, 0., 1., 0.\n4, 0., 0., 1.\n\
                   5, 1., 1., 1.\n*Element, type=C3D4, elset=\"tets a\"\n1, 1, 2,\n 3, 4\n2, 2, 3, 4, 5\n\
                   *Element, type=S4R\n3, 1, 2, 3, 4\n*Nset, nset=base, generate\n1, 3, 1\n*Elset, elset=both\n\"tets a\"\n\
                   *Elset, elset=second, generate\n2, 2\n*Material, name=m\n*Elastic\n1., 0.3\n";
        let e = read_abaqus_bytes(src.as_bytes(), "t.inp", &ReadOptions::default()).unwrap_err();
        assert!(matches!(e, MeshFormatError::Unsupported { at: Location::Line(13), .. }), "{e}");
        let opts = ReadOptions { skip_unsupported_cells: true, ..Default::default() };
        let m = read_abaqus_bytes(src.as_bytes(), "t.inp", &opts).unwrap();
        assert_eq!(m.cells.len(), 2);
        assert_eq!(m.cells[0].nodes(), [0, 1, 2, 3]);
        assert_eq!(m.node_sets["base"], vec![0, 1, 2]);
        assert_eq!(m.node_sets["all"].len(), 5);
        assert_eq!(m.element_sets["tets a"], vec![0, 1]);
        assert_eq!(m.element_sets["both"], vec![0, 1]);
        assert_eq!(m.element_sets["second"], vec![1]);
        assert_eq!(abaqus_kind("C3D8R"), Some(CellKind::Hexahedron));
        assert_eq!(abaqus_kind("C3D10"), None);
        assert_eq!(abaqus_kind("C3D20R"), None);
    }
}
