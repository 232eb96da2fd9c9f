//! Gmsh meshes (`.msh`): ASCII format 4.1 read and write, ASCII 2.2 (and 2.0/2.1) read.
//!
//! Cells are the linear 3-D elements: types 4 (tetra), 5 (hexahedron), 6 (prism = wedge), 7 (pyramid),
//! whose Gmsh node order equals VTK's (VTK 9 wedge orientation: the base 0-1-2 turns about the
//! normal pointing to 3-4-5). Higher-order 3-D elements are an [`MeshFormatError::Unsupported`] error
//! (or skipped with [`ReadOptions::skip_unsupported_cells`]). Lower-dimensional elements (points,
//! lines, faces) are not cells: they only carry physical groups. Nodes are ordered by node tag,
//! cells by element tag (so files written here read back in the same order).
//!
//! Sets ↔ physical groups: a physical group of dimension 3 is an element set (its elements), one of
//! dimension 0–2 a node set (the nodes of its elements); names come from `$PhysicalNames`, or are
//! `physical_DIM_TAG`. The writer makes one volume entity per distinct combination of element sets
//! (so overlapping sets, like the tongue muscles, survive) and one point entity with a point element
//! per node that is in a node set. Point and cell data are written as `$NodeData` / `$ElementData`
//! views (step 0, time 0) and read back from them (first view of each name; a view not covering every
//! node or cell is dropped with a warning). Not kept by Gmsh: the stored type of data (read back as
//! Float64), the direction flag, polylines. Binary `.msh` files are unsupported. In format 2 files an
//! element in several physical groups appears once per group; such copies (same type and nodes) are
//! merged into one cell.
//!
//! Checked with Gmsh 4.15.2 (Python API): it reads the written files with the same nodes, elements,
//! physical groups (element and node counts) and views, and finds every tetra, pyramid, wedge and
//! hexahedron of the mixed tongue mesh with positive volume. meshio 5.3.5 refuses files that have both
//! node sets (point elements) and element data, as it wants element data on every element.

use std::collections::{BTreeMap, HashMap};
use std::fmt::Write as _;
use std::path::Path;

use super::text::{clip, fmt_f64, Cursor, Pos};
use super::{check_writable, read_file, write_file, Location, MeshFormatError, ReadOptions};
use crate::mesh::{Cell, CellKind, DataArray, Mesh, ScalarType};

/// Read a Gmsh `.msh` file.
pub fn read_gmsh(path: &Path, opts: &ReadOptions) -> Result<Mesh, MeshFormatError> {
    read_gmsh_bytes(&read_file(path)?, &path.display().to_string(), opts)
}

/// Nodes per element and dimension of the Gmsh element types 1–19.
fn type_info(t: i64) -> Option<(usize, u8)> {
    Some(match t {
        1 => (2, 1),
        2 => (3, 2),
        3 => (4, 2),
        4 => (4, 3),
        5 => (8, 3),
        6 => (6, 3),
        7 => (5, 3),
        8 => (3, 1),
        9 => (6, 2),
        10 => (9, 2),
        11 => (10, 3),
        12 => (27, 3),
        13 => (18, 3),
        14 => (14, 3),
        15 => (1, 0),
        16 => (8, 2),
        17 => (20, 3),
        18 => (15, 3),
        19 => (13, 3),
        _ => return None,
    })
}

fn gmsh_kind(t: i64) -> Option<CellKind> {
    match t {
        4 => Some(CellKind::Tetra),
        5 => Some(CellKind::Hexahedron),
        6 => Some(CellKind::Wedge),
        7 => Some(CellKind::Pyramid),
        _ => None,
    }
}

fn gmsh_type(k: CellKind) -> u8 {
    match k {
        CellKind::Tetra => 4,
        CellKind::Hexahedron => 5,
        CellKind::Wedge => 6,
        CellKind::Pyramid => 7,
    }
}

struct Elem {
    tag: i64,
    gtype: i64,
    nodes: Vec<i64>,
    phys: Vec<i64>,
    pos: Pos,
}

struct View {
    name: String,
    comps: usize,
    values: Vec<(i64, Vec<f64>)>,
    pos: Pos,
}

#[derive(Default)]
struct Raw {
    v2: bool,
    names: HashMap<(i64, i64), String>,
    entity_phys: HashMap<(i64, i64), Vec<i64>>,
    nodes: Vec<(i64, [f64; 3], Pos)>,
    elems: Vec<Elem>,
    node_data: Vec<View>,
    elem_data: Vec<View>,
}

/// Read a Gmsh `.msh` from memory; `name` labels errors.
pub fn read_gmsh_bytes(bytes: &[u8], name: &str, opts: &ReadOptions) -> Result<Mesh, MeshFormatError> {
    let mut cur = Cursor::new(name, bytes);
    let mut raw = Raw::default();
    let mut seen_format = false;
    while let Some((sec, p)) = cur.token() {
        let Some(sec) = sec.strip_prefix('$') else {
            return Err(cur.err_at(p, format!("expected a $Section, found '{}'", clip(sec))));
        };
        if !seen_format && sec != "MeshFormat" {
            return Err(cur.err_at(p, "a Gmsh file starts with $MeshFormat"));
        }
        match sec {
            "MeshFormat" => {
                let (v, vp) = cur.expect_token("format version")?;
                raw.v2 = match v {
                    "4.1" => false,
                    "2.2" | "2.1" | "2" | "2.0" => true,
                    _ => {
                        return Err(cur.unsupported_at(
                            vp,
                            format!("Gmsh format version {} (4.1 and 2.x are read)", clip(v)),
                        ))
                    }
                };
                let (ft, fp) = cur.int("file type")?;
                if ft != 0 {
                    return Err(cur.unsupported_at(fp, "binary .msh files (only ASCII)"));
                }
                cur.int("data size")?;
                seen_format = true;
            }
            "PhysicalNames" => {
                let n = cur.count("number of physical names", cur.remaining())?;
                for _ in 0..n {
                    let (dim, _) = cur.int("physical dimension")?;
                    let (tag, _) = cur.int("physical tag")?;
                    let (nm, _) = cur.quoted("physical name")?;
                    raw.names.insert((dim, tag), nm);
                }
            }
            "Entities" if !raw.v2 => read_entities(&mut cur, &mut raw)?,
            "Nodes" => read_nodes(&mut cur, &mut raw, opts)?,
            "Elements" => read_elements(&mut cur, &mut raw, opts)?,
            "NodeData" | "ElementData" => {
                let view = read_view(&mut cur)?;
                if sec == "NodeData" {
                    raw.node_data.push(view);
                } else {
                    raw.elem_data.push(view);
                }
            }
            _ => {}
        }
        skip_to_end(&mut cur, sec, p)?;
    }
    if !seen_format {
        return Err(MeshFormatError::malformed(name, Location::Line(1), "empty file: no $MeshFormat"));
    }
    assemble(&cur, raw, opts)
}

/// Skip to `$End<sec>` (checking nothing else is left in known sections).
fn skip_to_end(cur: &mut Cursor, sec: &str, p: Pos) -> Result<(), MeshFormatError> {
    let end = format!("$End{sec}");
    loop {
        match cur.token() {
            Some((t, _)) if t == end => return Ok(()),
            Some(_) => {}
            None => return Err(cur.err_at(p, format!("${sec} is not closed by {end}"))),
        }
    }
}

fn read_entities(cur: &mut Cursor, raw: &mut Raw) -> Result<(), MeshFormatError> {
    let max = cur.remaining();
    let counts = [
        cur.count("points", max)?,
        cur.count("curves", max)?,
        cur.count("surfaces", max)?,
        cur.count("volumes", max)?,
    ];
    for (dim, &n) in counts.iter().enumerate() {
        for _ in 0..n {
            let (tag, _) = cur.int("entity tag")?;
            for _ in 0..if dim == 0 { 3 } else { 6 } {
                cur.real("entity coordinate")?;
            }
            let np = cur.count("number of physical tags", max)?;
            let mut phys = Vec::with_capacity(np.min(64));
            for _ in 0..np {
                phys.push(cur.int("physical tag")?.0);
            }
            if dim > 0 {
                let nb = cur.count("number of bounding entities", max)?;
                for _ in 0..nb {
                    cur.int("bounding entity")?;
                }
            }
            raw.entity_phys.insert((dim as i64, tag), phys);
        }
    }
    Ok(())
}

fn read_nodes(cur: &mut Cursor, raw: &mut Raw, opts: &ReadOptions) -> Result<(), MeshFormatError> {
    let max = cur.remaining();
    if raw.v2 {
        let n = cur.count("number of nodes", max)?;
        opts.check_nodes(cur.file, raw.nodes.len().saturating_add(n))?;
        for _ in 0..n {
            let (tag, p) = cur.int("node tag")?;
            let xyz = [cur.real("x")?.0, cur.real("y")?.0, cur.real("z")?.0];
            raw.nodes.push((tag, xyz, p));
        }
        return Ok(());
    }
    let blocks = cur.count("number of node blocks", max)?;
    let total = cur.count("number of nodes", max)?;
    opts.check_nodes(cur.file, raw.nodes.len().saturating_add(total))?;
    cur.int("min node tag")?;
    cur.int("max node tag")?;
    for _ in 0..blocks {
        let (dim, _) = cur.int("entity dimension")?;
        cur.int("entity tag")?;
        let (param, _) = cur.int("parametric flag")?;
        let n = cur.count("nodes in block", max)?;
        // Blocks may hold more than the header's total says: count what is really there.
        opts.check_nodes(cur.file, raw.nodes.len().saturating_add(n))?;
        let mut tags = Vec::with_capacity(n.min(max / 2 + 1));
        for _ in 0..n {
            tags.push(cur.int("node tag")?);
        }
        let extra = if param == 1 { dim.clamp(0, 3) as usize } else { 0 };
        for (tag, p) in tags {
            let xyz = [cur.real("x")?.0, cur.real("y")?.0, cur.real("z")?.0];
            for _ in 0..extra {
                cur.real("parametric coordinate")?;
            }
            raw.nodes.push((tag, xyz, p));
        }
    }
    Ok(())
}

fn read_elements(cur: &mut Cursor, raw: &mut Raw, opts: &ReadOptions) -> Result<(), MeshFormatError> {
    let max = cur.remaining();
    let read_one =
        |cur: &mut Cursor, gtype: i64, tag: i64, p: Pos, phys: Vec<i64>| -> Result<Elem, MeshFormatError> {
            let (k, _) = type_info(gtype)
                .ok_or_else(|| cur.unsupported_at(p, format!("Gmsh element type {gtype}")))?;
            let mut nodes = Vec::with_capacity(k);
            for _ in 0..k {
                nodes.push(cur.int("element node")?.0);
            }
            Ok(Elem { tag, gtype, nodes, phys, pos: p })
        };
    if raw.v2 {
        let n = cur.count("number of elements", max)?;
        opts.check_cells(cur.file, raw.elems.len().saturating_add(n))?;
        for _ in 0..n {
            let (tag, p) = cur.int("element tag")?;
            let (gtype, _) = cur.int("element type")?;
            let nt = cur.count("number of element tags", 64)?;
            let mut tags = Vec::with_capacity(nt);
            for _ in 0..nt {
                tags.push(cur.int("element tag value")?.0);
            }
            let phys = tags.first().copied().filter(|&t| t != 0).into_iter().collect();
            let e = read_one(cur, gtype, tag, p, phys)?;
            raw.elems.push(e);
        }
        return Ok(());
    }
    let blocks = cur.count("number of element blocks", max)?;
    let total = cur.count("number of elements", max)?;
    opts.check_cells(cur.file, raw.elems.len().saturating_add(total))?;
    cur.int("min element tag")?;
    cur.int("max element tag")?;
    for _ in 0..blocks {
        let (dim, _) = cur.int("entity dimension")?;
        let (etag, _) = cur.int("entity tag")?;
        let (gtype, tp) = cur.int("element type")?;
        let n = cur.count("elements in block", max)?;
        opts.check_cells(cur.file, raw.elems.len().saturating_add(n))?;
        match type_info(gtype) {
            Some((_, d)) if i64::from(d) == dim => {}
            Some((_, d)) => {
                return Err(cur.err_at(tp, format!("element type {gtype} has dimension {d}, its block {dim}")))
            }
            None => return Err(cur.unsupported_at(tp, format!("Gmsh element type {gtype}"))),
        }
        let phys = raw.entity_phys.get(&(dim, etag)).cloned().unwrap_or_default();
        for _ in 0..n {
            let (tag, p) = cur.int("element tag")?;
            let e = read_one(cur, gtype, tag, p, phys.clone())?;
            raw.elems.push(e);
        }
    }
    Ok(())
}

fn read_view(cur: &mut Cursor) -> Result<View, MeshFormatError> {
    let pos = cur.pos();
    let ns = cur.count("number of string tags", 64)?;
    let mut name = String::new();
    for i in 0..ns {
        let (s, _) = cur.quoted("string tag")?;
        if i == 0 {
            name = s;
        }
    }
    let nr = cur.count("number of real tags", 64)?;
    for _ in 0..nr {
        cur.real("real tag")?;
    }
    let ni = cur.count("number of integer tags", 64)?;
    let mut ints = Vec::with_capacity(ni);
    for _ in 0..ni {
        ints.push(cur.int("integer tag")?);
    }
    let (comps, count) = match ints.as_slice() {
        [_, (c, _), (n, _), ..] if (1..=65536).contains(c) && *n >= 0 => (*c as usize, *n as usize),
        _ => return Err(cur.err_at(pos, "data view needs integer tags: step, components (1..65536), count")),
    };
    if count > cur.remaining() {
        return Err(cur.err_at(pos, format!("data view claims {count} entries")));
    }
    let mut values = Vec::with_capacity(count.min(cur.remaining() / 4 + 1));
    for _ in 0..count {
        let (tag, _) = cur.int("entity tag")?;
        let mut v = Vec::with_capacity(comps.min(64));
        for _ in 0..comps {
            v.push(cur.real("data value")?.0);
        }
        values.push((tag, v));
    }
    Ok(View { name, comps, values, pos })
}

fn assemble(cur: &Cursor, raw: Raw, opts: &ReadOptions) -> Result<Mesh, MeshFormatError> {
    let mut nodes = raw.nodes;
    nodes.sort_by_key(|n| n.0);
    let mut index: HashMap<i64, u32> = HashMap::with_capacity(nodes.len());
    for (i, (tag, xyz, p)) in nodes.iter().enumerate() {
        if index.insert(*tag, i as u32).is_some() {
            return Err(cur.err_at(*p, format!("node tag {tag} appears twice")));
        }
        if xyz.iter().any(|v| !v.is_finite()) {
            return Err(cur.err_at(*p, format!("node {tag} has a non-finite coordinate")));
        }
    }
    let points: Vec<[f64; 3]> = nodes.iter().map(|n| n.1).collect();
    let mut elems = raw.elems;
    elems.sort_by_key(|e| e.tag);
    if raw.v2 {
        // Format 2 repeats an element once per physical group (with a new tag): merge the copies.
        let mut first: HashMap<(i64, Vec<i64>), usize> = HashMap::new();
        let mut merged: Vec<Elem> = Vec::with_capacity(elems.len());
        for e in elems {
            match first.get(&(e.gtype, e.nodes.clone())) {
                Some(&i) => merged[i].phys.extend(e.phys),
                None => {
                    first.insert((e.gtype, e.nodes.clone()), merged.len());
                    merged.push(e);
                }
            }
        }
        elems = merged;
    }
    let mut mesh = Mesh { points, ..Default::default() };
    let set_name =
        |dim: i64, tag: i64| raw.names.get(&(dim, tag)).cloned().unwrap_or(format!("physical_{dim}_{tag}"));
    for (&(dim, tag), name) in &raw.names {
        if dim == 3 {
            mesh.element_sets.insert(name.clone(), Vec::new());
        } else {
            let _ = tag;
            mesh.node_sets.insert(name.clone(), Vec::new());
        }
    }
    let mut cell_tags: HashMap<i64, usize> = HashMap::new();
    let mut prev_tag = None;
    for e in &elems {
        if prev_tag == Some(e.tag) {
            return Err(cur.err_at(e.pos, format!("element tag {} appears twice", e.tag)));
        }
        prev_tag = Some(e.tag);
        let mut ids = Vec::with_capacity(e.nodes.len());
        for &n in &e.nodes {
            let i = index
                .get(&n)
                .ok_or_else(|| cur.err_at(e.pos, format!("element {} refers to missing node {n}", e.tag)))?;
            ids.push(*i);
        }
        let dim = type_info(e.gtype).map_or(0, |t| t.1);
        if dim < 3 {
            for &ph in &e.phys {
                mesh.node_sets.entry(set_name(i64::from(dim), ph)).or_default().extend(&ids);
            }
            continue;
        }
        let Some(kind) = gmsh_kind(e.gtype) else {
            if opts.skip_unsupported_cells {
                tracing::warn!(
                    file = cur.file,
                    element = e.tag,
                    gmsh_type = e.gtype,
                    "skipping a higher-order element"
                );
                continue;
            }
            return Err(cur.unsupported_at(
                e.pos,
                format!("element {} has Gmsh type {} (only linear 4/5/6/7)", e.tag, e.gtype),
            ));
        };
        let ci = mesh.cells.len();
        mesh.cells.push(Cell::new(kind, &ids).ok_or_else(|| cur.err_at(e.pos, "node count"))?);
        cell_tags.insert(e.tag, ci);
        for &ph in &e.phys {
            mesh.element_sets.entry(set_name(3, ph)).or_default().push(ci as u32);
        }
    }
    for ids in mesh.node_sets.values_mut() {
        ids.sort_unstable();
        ids.dedup();
    }
    let take = |views: Vec<View>, map: &HashMap<i64, usize>, n: usize, what: &str| -> Vec<DataArray> {
        let mut out: Vec<DataArray> = Vec::new();
        for v in views {
            if out.iter().any(|a| a.name == v.name) {
                tracing::warn!(
                    file = cur.file,
                    view = v.name,
                    "keeping only the first {what} view of this name"
                );
                continue;
            }
            // Gmsh views have 1, 3 or 9 components; anything else is not a field we can hold (and
            // must not make us allocate n × components for nothing).
            if v.values.is_empty() || !matches!(v.comps, 1 | 3 | 9) {
                let at = cur.loc(v.pos);
                tracing::warn!(file = cur.file, view = v.name, %at, "dropping an empty or non-1/3/9-component {what} view");
                continue;
            }
            // Entities the view does not list have no value there (NaN), as Gmsh reads it.
            let mut values = vec![f64::NAN; n * v.comps];
            for (tag, vals) in &v.values {
                if let Some(&i) = map.get(tag) {
                    values[i * v.comps..(i + 1) * v.comps].copy_from_slice(vals);
                }
            }
            out.push(DataArray {
                name: v.name,
                components: v.comps,
                values,
                stored: ScalarType::Float64,
                is_direction: false,
            });
        }
        out
    };
    let node_map: HashMap<i64, usize> = index.iter().map(|(&t, &i)| (t, i as usize)).collect();
    mesh.point_data = take(raw.node_data, &node_map, mesh.points.len(), "node data");
    mesh.cell_data = take(raw.elem_data, &cell_tags, mesh.cells.len(), "element data");
    mesh.validate().map_err(|e| MeshFormatError::malformed(cur.file, Location::Whole, e.to_string()))?;
    Ok(mesh)
}

/// Write a mesh as Gmsh 4.1 ASCII.
pub fn write_gmsh(path: &Path, mesh: &Mesh) -> Result<(), MeshFormatError> {
    write_file(path, &gmsh_bytes(mesh, &path.display().to_string())?)
}

fn check_name(file: &str, n: &str) -> Result<(), MeshFormatError> {
    if n.contains(['"', '\n', '\r']) {
        return Err(MeshFormatError::unwritable(file, format!("name {n:?} holds a quote or line break")));
    }
    Ok(())
}

/// The Gmsh 4.1 ASCII text of a mesh; `name` labels errors.
pub fn gmsh_bytes(mesh: &Mesh, file: &str) -> Result<Vec<u8>, MeshFormatError> {
    check_writable(file, mesh)?;
    for n in mesh.element_sets.keys().chain(mesh.node_sets.keys()) {
        check_name(file, n)?;
    }
    for a in mesh.point_data.iter().chain(&mesh.cell_data) {
        check_name(file, &a.name)?;
    }
    let mut s = String::from("$MeshFormat\n4.1 0 8\n$EndMeshFormat\n");
    let n_phys = mesh.element_sets.len() + mesh.node_sets.len();
    if n_phys > 0 {
        let _ = writeln!(s, "$PhysicalNames\n{n_phys}");
        for (i, name) in mesh.element_sets.keys().enumerate() {
            let _ = writeln!(s, "3 {} \"{name}\"", i + 1);
        }
        for (i, name) in mesh.node_sets.keys().enumerate() {
            let _ = writeln!(s, "0 {} \"{name}\"", i + 1);
        }
        s.push_str("$EndPhysicalNames\n");
    }
    // Volume entities: one per combination of element sets (physical tags), the first for "none".
    let mut cell_key: Vec<Vec<usize>> = vec![Vec::new(); mesh.cells.len()];
    for (si, ids) in mesh.element_sets.values().enumerate() {
        for &c in ids {
            if cell_key[c as usize].last() != Some(&(si + 1)) {
                cell_key[c as usize].push(si + 1);
            }
        }
    }
    let mut volumes: BTreeMap<Vec<usize>, usize> = BTreeMap::new();
    volumes.insert(Vec::new(), 1);
    for k in &cell_key {
        let next = volumes.len() + 1;
        volumes.entry(k.clone()).or_insert(next);
    }
    let mut node_key: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for (si, ids) in mesh.node_sets.values().enumerate() {
        for &n in ids {
            let k = node_key.entry(n as usize).or_default();
            if k.last() != Some(&(si + 1)) {
                k.push(si + 1);
            }
        }
    }
    let (lo, hi) = mesh.bounds().unwrap_or(([0.0; 3], [0.0; 3]));
    let _ = writeln!(s, "$Entities\n{} 0 0 {}", node_key.len(), volumes.len());
    for (pi, (&n, phys)) in node_key.iter().enumerate() {
        let p = mesh.points[n];
        let _ = write!(s, "{} {} {} {} {}", pi + 1, fmt_f64(p[0]), fmt_f64(p[1]), fmt_f64(p[2]), phys.len());
        for t in phys {
            let _ = write!(s, " {t}");
        }
        s.push('\n');
    }
    let mut by_tag: Vec<(&Vec<usize>, usize)> = volumes.iter().map(|(k, &t)| (k, t)).collect();
    by_tag.sort_by_key(|v| v.1);
    for (phys, tag) in &by_tag {
        let b: Vec<String> = lo.iter().chain(&hi).map(|&v| fmt_f64(v)).collect();
        let _ = write!(s, "{tag} {} {}", b.join(" "), phys.len());
        for t in *phys {
            let _ = write!(s, " {t}");
        }
        s.push_str(" 0\n");
    }
    s.push_str("$EndEntities\n");
    // Nodes: those in node sets on their point entity, the rest on volume 1. Tags = index + 1.
    let n = mesh.points.len();
    let rest: Vec<usize> = (0..n).filter(|i| !node_key.contains_key(i)).collect();
    let blocks = node_key.len() + usize::from(!rest.is_empty());
    let _ = writeln!(s, "$Nodes\n{blocks} {n} 1 {n}");
    let coords = |s: &mut String, i: usize| {
        let p = mesh.points[i];
        let _ = writeln!(s, "{} {} {}", fmt_f64(p[0]), fmt_f64(p[1]), fmt_f64(p[2]));
    };
    for (pi, &i) in node_key.keys().enumerate() {
        let _ = writeln!(s, "0 {} 0 1\n{}", pi + 1, i + 1);
        coords(&mut s, i);
    }
    if !rest.is_empty() {
        let _ = writeln!(s, "3 1 0 {}", rest.len());
        for &i in &rest {
            let _ = writeln!(s, "{}", i + 1);
        }
        for &i in &rest {
            coords(&mut s, i);
        }
    }
    s.push_str("$EndNodes\n");
    // Elements: blocks per (volume entity, kind) plus one point element per point entity.
    let mut groups: BTreeMap<(usize, u8), Vec<usize>> = BTreeMap::new();
    for (ci, c) in mesh.cells.iter().enumerate() {
        groups.entry((volumes[&cell_key[ci]], gmsh_type(c.kind))).or_default().push(ci);
    }
    let n_el = mesh.cells.len() + node_key.len();
    let _ = writeln!(s, "$Elements\n{} {n_el} 1 {n_el}", groups.len() + node_key.len());
    for ((vol, t), cells) in &groups {
        let _ = writeln!(s, "3 {vol} {t} {}", cells.len());
        for &ci in cells {
            let _ = write!(s, "{}", ci + 1);
            for &v in mesh.cells[ci].nodes() {
                let _ = write!(s, " {}", v + 1);
            }
            s.push('\n');
        }
    }
    for (pi, &i) in node_key.keys().enumerate() {
        let _ = writeln!(s, "0 {} 15 1\n{} {}", pi + 1, mesh.cells.len() + pi + 1, i + 1);
    }
    s.push_str("$EndElements\n");
    for (sec, arrays) in [("NodeData", &mesh.point_data), ("ElementData", &mesh.cell_data)] {
        for a in arrays {
            // Gmsh data sections list (tag, values) pairs: entries that are not defined (NaN, e.g.
            // `tetra_q` of a hexahedron) are left out, which Gmsh reads as "no value".
            let tuples = a.values.chunks_exact(a.components.max(1));
            let defined = tuples.clone().filter(|t| t.iter().all(|v| v.is_finite())).count();
            if defined == 0 {
                continue;
            }
            let _ = writeln!(s, "${sec}\n1\n\"{}\"\n1\n0\n3\n0\n{}\n{}", a.name, a.components, defined);
            for (i, t) in tuples.enumerate() {
                if !t.iter().all(|v| v.is_finite()) {
                    continue;
                }
                let _ = write!(s, "{}", i + 1);
                for &v in t {
                    let _ = write!(s, " {}", fmt_f64(v));
                }
                s.push('\n');
            }
            let _ = writeln!(s, "$End{sec}");
        }
    }
    Ok(s.into_bytes())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_gmsh_2_2_with_physical_groups_and_surface_elements() {
        let src =
            "$MeshFormat\n2.2 0 8\n$EndMeshFormat\n$PhysicalNames\n2\n2 7 \"base face\"\n3 9 \"body\"\n\
                   $EndPhysicalNames\n$Nodes\n5\n1 0 0 0\n2 1 0 0\n3 0 1 0\n4 0 0 1\n5 1 1 1\n$EndNodes\n\
                   $Elements\n3\n1 2 2 7 1 1 2 3\n2 4 2 9 1 1 2 3 4\n3 4 2 0 1 2 3 4 5\n$EndElements\n";
        let m = read_gmsh_bytes(src.as_bytes(), "t.msh", &ReadOptions::default()).unwrap();
        assert_eq!(m.cells.len(), 2);
        assert_eq!(m.element_sets["body"], vec![0]);
        assert_eq!(m.node_sets["base face"], vec![0, 1, 2]);
        let bad = src.replace("2 4 2 9 1 1 2 3 4", "2 4 2 9 1 1 2 3 8");
        let e = read_gmsh_bytes(bad.as_bytes(), "t.msh", &ReadOptions::default()).unwrap_err();
        assert!(matches!(e, MeshFormatError::Malformed { at: Location::Line(20), .. }), "{e}");
        let hi = src.replace("3 4 2 0 1 2 3 4 5", "3 11 2 0 1 2 3 4 5 1 2 3 4 5 1");
        let e = read_gmsh_bytes(hi.as_bytes(), "t.msh", &ReadOptions::default()).unwrap_err();
        assert!(matches!(e, MeshFormatError::Unsupported { .. }), "{e}");
        let opts = ReadOptions { skip_unsupported_cells: true, ..Default::default() };
        assert_eq!(read_gmsh_bytes(hi.as_bytes(), "t.msh", &opts).unwrap().cells.len(), 1);
        // Gmsh 2 writes an element once per physical group: the copies become one cell in both sets.
        let dup = src
            .replace("$Elements\n3\n", "$Elements\n4\n")
            .replace("$EndElements", "4 4 2 7 1 1 2 3 4\n$EndElements");
        let m = read_gmsh_bytes(dup.as_bytes(), "t.msh", &ReadOptions::default()).unwrap();
        assert_eq!(m.cells.len(), 2);
        assert_eq!(m.element_sets["body"], vec![0]);
        assert_eq!(m.node_sets["base face"], vec![0, 1, 2]);
        assert_eq!(m.element_sets["physical_3_7"], vec![0]);
    }
}
