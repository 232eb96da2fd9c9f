//! Parsing of VTK legacy files into points, cells and attribute arrays.

use super::{decode_name, vtk_type, NumKind, VtkType, I32};
use crate::io::mesh_formats::text::{clip, parse_real, Cursor, Pos};
use crate::io::mesh_formats::{arrays_to_sets, Location, MeshFormatError, ReadOptions};
use crate::mesh::{DataArray, Mesh, Polylines, ScalarType};

// ---------------------------------------------------------------------------------------------
// Reading

/// A cell list (classic or offsets layout) as offsets + connectivity.
struct CellList {
    offsets: Vec<usize>,
    conn: Vec<u32>,
    pos: Pos,
}

impl CellList {
    fn len(&self) -> usize {
        self.offsets.len().saturating_sub(1)
    }

    fn cell(&self, i: usize) -> &[u32] {
        &self.conn[self.offsets[i]..self.offsets[i + 1]]
    }
}

/// Everything read from a legacy file, before it becomes a mesh.
pub(super) struct Parsed {
    pub(super) dataset: String,
    points: Option<(Vec<[f64; 3]>, Pos)>,
    cells: Option<CellList>,
    cell_types: Option<(Vec<u8>, Pos)>,
    /// VERTICES, LINES, POLYGONS, TRIANGLE_STRIPS.
    poly: [Option<CellList>; 4],
    cell_data_n: Option<(usize, Pos)>,
    cell_data: Vec<DataArray>,
    point_data_n: Option<(usize, Pos)>,
    point_data: Vec<DataArray>,
}

/// Which attribute section arrays go to.
#[derive(Clone, Copy, PartialEq)]
enum Target {
    None,
    Cell(usize),
    Point(usize),
}

pub(super) fn parse(cur: &mut Cursor, opts: &ReadOptions) -> Result<Parsed, MeshFormatError> {
    let first = cur.line_rest();
    let first = String::from_utf8_lossy(first);
    if !first.trim_start().to_ascii_lowercase().starts_with("# vtk datafile") {
        return Err(cur.err_at(
            Pos { line: 1, byte: 0 },
            "not a VTK legacy file: line 1 must be '# vtk DataFile Version x.x'",
        ));
    }
    let _title = cur.line_rest();
    let (enc, p) = cur.expect_token("ASCII or BINARY")?;
    let binary = match enc.to_ascii_uppercase().as_str() {
        "ASCII" => false,
        "BINARY" => true,
        _ => return Err(cur.err_at(p, format!("line 3 must be ASCII or BINARY, found '{}'", clip(enc)))),
    };
    cur.line_rest();
    cur.report_bytes = binary;
    let (kw, p) = cur.expect_token("DATASET")?;
    if !kw.eq_ignore_ascii_case("DATASET") {
        return Err(cur.err_at(p, format!("expected DATASET, found '{}'", clip(kw))));
    }
    let (ds, _) = cur.expect_token("dataset type")?;
    let dataset = ds.to_ascii_uppercase();
    cur.line_rest();
    if dataset != "UNSTRUCTURED_GRID" && dataset != "POLYDATA" {
        return Ok(empty_parsed(dataset));
    }
    let mut out = empty_parsed(dataset);
    let mut target = Target::None;
    while let Some((kw, p)) = cur.token() {
        let kw_up = kw.to_ascii_uppercase();
        match kw_up.as_str() {
            "POINTS" => {
                if out.points.is_some() {
                    return Err(cur.err_at(p, "second POINTS section"));
                }
                let n = cur.count("number of points", cur.remaining())?;
                opts.check_nodes(cur.file, n)?;
                let ty = read_type(cur, "POINTS")?;
                cur.line_rest();
                let v = read_values(cur, binary, n * 3, ty, "POINTS", |_, v| {
                    if v.is_finite() {
                        Ok(())
                    } else {
                        Err(format!("coordinate {v} is not finite"))
                    }
                })?;
                let pts = v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
                out.points = Some((pts, p));
            }
            "CELLS" | "VERTICES" | "LINES" | "POLYGONS" | "TRIANGLE_STRIPS" => {
                let n_points = out.points.as_ref().map(|(v, _)| v.len());
                let list = read_cell_list(cur, binary, &kw_up, p, n_points, opts)?;
                let slot = match kw_up.as_str() {
                    "CELLS" => &mut out.cells,
                    "VERTICES" => &mut out.poly[0],
                    "LINES" => &mut out.poly[1],
                    "POLYGONS" => &mut out.poly[2],
                    _ => &mut out.poly[3],
                };
                if slot.is_some() {
                    return Err(cur.err_at(p, format!("second {kw_up} section")));
                }
                *slot = Some(list);
            }
            "CELL_TYPES" => {
                let n = cur.count("number of cell types", cur.remaining())?;
                cur.line_rest();
                let v = read_values(cur, binary, n, I32, "CELL_TYPES", |_, t| {
                    if (0.0..=255.0).contains(&t) {
                        Ok(())
                    } else {
                        Err(format!("cell type {t} does not exist"))
                    }
                })?;
                out.cell_types = Some((v.into_iter().map(|t| t as u8).collect(), p));
            }
            "CELL_DATA" | "POINT_DATA" => {
                let n = cur.count(&kw_up, cur.remaining())?;
                cur.line_rest();
                if kw_up == "CELL_DATA" {
                    out.cell_data_n = Some((n, p));
                    target = Target::Cell(n);
                } else {
                    out.point_data_n = Some((n, p));
                    target = Target::Point(n);
                }
            }
            "METADATA" => skip_metadata(cur),
            "FIELD" => {
                let arrays = read_field(cur, binary, target)?;
                push_arrays(cur, &mut out, target, arrays, p)?;
            }
            "SCALARS"
            | "VECTORS"
            | "NORMALS"
            | "TENSORS"
            | "TENSORS6"
            | "TEXTURE_COORDINATES"
            | "COLOR_SCALARS"
            | "GLOBAL_IDS"
            | "PEDIGREE_IDS"
            | "LOOKUP_TABLE" => {
                let array = read_attribute(cur, binary, &kw_up, target, p)?;
                if let Some(a) = array {
                    push_arrays(cur, &mut out, target, vec![a], p)?;
                }
            }
            _ => return Err(cur.err_at(p, format!("unknown keyword '{}'", clip(kw)))),
        }
    }
    Ok(out)
}

fn empty_parsed(dataset: String) -> Parsed {
    Parsed {
        dataset,
        points: None,
        cells: None,
        cell_types: None,
        poly: [None, None, None, None],
        cell_data_n: None,
        cell_data: Vec::new(),
        point_data_n: None,
        point_data: Vec::new(),
    }
}

fn push_arrays(
    cur: &Cursor,
    out: &mut Parsed,
    target: Target,
    arrays: Vec<DataArray>,
    p: Pos,
) -> Result<(), MeshFormatError> {
    let list = match target {
        Target::Cell(_) => &mut out.cell_data,
        Target::Point(_) => &mut out.point_data,
        Target::None => return Ok(()), // dataset-level field data: not part of the mesh model
    };
    for a in arrays {
        if list.iter().any(|b| b.name == a.name) {
            return Err(cur.err_at(p, format!("a second array named '{}'", a.name)));
        }
        list.push(a);
    }
    Ok(())
}

fn read_type(cur: &mut Cursor, what: &str) -> Result<VtkType, MeshFormatError> {
    let (t, p) = cur.expect_token(&format!("{what} data type"))?;
    vtk_type(t).ok_or_else(|| cur.err_at(p, format!("{what}: unknown data type '{}'", clip(t))))
}

/// Read `n` numbers of type `ty`; `check(i, v)` may reject value `i`, the error then names its place.
fn read_values(
    cur: &mut Cursor,
    binary: bool,
    n: usize,
    ty: VtkType,
    what: &str,
    mut check: impl FnMut(usize, f64) -> Result<(), String>,
) -> Result<Vec<f64>, MeshFormatError> {
    if binary {
        let nbytes = if ty.kind == NumKind::Bit { n.div_ceil(8) } else { n.saturating_mul(ty.size) };
        let start = cur.pos();
        let raw = cur.bytes(nbytes, what)?;
        let mut out = Vec::with_capacity(n);
        for i in 0..n {
            let v = if ty.kind == NumKind::Bit {
                f64::from((raw[i / 8] >> (7 - i % 8)) & 1)
            } else {
                decode_be(&raw[i * ty.size..(i + 1) * ty.size], ty)
            };
            if let Err(m) = check(i, v) {
                let at = Pos {
                    line: start.line,
                    byte: start.byte + if ty.size > 0 { i * ty.size } else { i / 8 },
                };
                return Err(cur.err_at(at, format!("{what} value {i}: {m}")));
            }
            out.push(v);
        }
        return Ok(out);
    }
    // Each ASCII value takes at least two bytes (digit + separator): never reserve more than that, so a
    // lying count runs into the end of the file (and its error) instead of exhausting memory.
    let mut out = Vec::with_capacity(n.min(cur.remaining() / 2 + 1));
    let (lo, hi) = ty.range();
    for i in 0..n {
        let (t, p) = match cur.token() {
            Some(t) => t,
            None => return Err(cur.err(format!("file ends after {i} of {n} {what} values"))),
        };
        let v = if ty.kind == NumKind::Float {
            parse_real(t).map(|v| if ty.size == 4 { f64::from(v as f32) } else { v })
        } else {
            t.parse::<i64>().ok().map(|v| v as f64).filter(|v| (lo..=hi).contains(v))
        };
        let Some(v) = v else {
            return Err(cur.err_at(p, format!("{what} value {i}: '{}' is not a valid {}", clip(t), ty.name)));
        };
        if let Err(m) = check(i, v) {
            return Err(cur.err_at(p, format!("{what} value {i}: {m}")));
        }
        out.push(v);
    }
    Ok(out)
}

fn decode_be(b: &[u8], ty: VtkType) -> f64 {
    let mut a = [0u8; 8];
    a[..b.len()].copy_from_slice(b);
    match (ty.kind, ty.size) {
        (NumKind::Unsigned, 1) => f64::from(b[0]),
        (NumKind::Signed, 1) => f64::from(b[0] as i8),
        (NumKind::Unsigned, 2) => f64::from(u16::from_be_bytes([a[0], a[1]])),
        (NumKind::Signed, 2) => f64::from(i16::from_be_bytes([a[0], a[1]])),
        (NumKind::Unsigned, 4) => f64::from(u32::from_be_bytes([a[0], a[1], a[2], a[3]])),
        (NumKind::Signed, 4) => f64::from(i32::from_be_bytes([a[0], a[1], a[2], a[3]])),
        (NumKind::Float, 4) => f64::from(f32::from_be_bytes([a[0], a[1], a[2], a[3]])),
        (NumKind::Unsigned, _) => u64::from_be_bytes(a) as f64,
        (NumKind::Signed, _) => i64::from_be_bytes(a) as f64,
        _ => f64::from_be_bytes(a),
    }
}

/// `CELLS`-like section (the keyword already read at `p`): classic or VTK 5.1 offsets layout.
fn read_cell_list(
    cur: &mut Cursor,
    binary: bool,
    kw: &str,
    p: Pos,
    n_points: Option<usize>,
    opts: &ReadOptions,
) -> Result<CellList, MeshFormatError> {
    let a = cur.count(&format!("{kw} count"), cur.remaining())?;
    let b = cur.count(&format!("{kw} size"), cur.remaining())?;
    cur.line_rest();
    let offsets_layout = cur.peek_token().is_some_and(|t| t.eq_ignore_ascii_case("OFFSETS"));
    // VTK 5.1 counts offsets (cells + 1); the classic layout counts cells.
    opts.check_cells(cur.file, if offsets_layout { a.saturating_sub(1) } else { a })?;
    let node_ok = |v: f64| match n_points {
        Some(n) if v >= n as f64 => Err(format!("node index {v} out of range (the file has {n} points)")),
        _ if v < 0.0 => Err(format!("node index {v} is negative")),
        _ => Ok(()),
    };
    if cur.peek_token().is_some_and(|t| t.eq_ignore_ascii_case("OFFSETS")) {
        // VTK 5.1: CELLS n_offsets n_connectivity, OFFSETS type, values, CONNECTIVITY type, values.
        cur.token();
        let ty = read_type(cur, "OFFSETS")?;
        cur.line_rest();
        let mut last = 0.0;
        let offs = read_values(cur, binary, a, ty, "OFFSETS", |i, v| {
            let ok = if i == 0 { v == 0.0 } else { v >= last && v <= b as f64 };
            last = v;
            if ok {
                Ok(())
            } else {
                Err(format!("offset {v} is not in order within 0 ..= {b}"))
            }
        })?;
        if offs.last().is_some_and(|&l| l != b as f64) {
            return Err(cur.err_at(
                p,
                format!("last offset {} differs from the connectivity size {b}", offs[offs.len() - 1]),
            ));
        }
        let (t, tp) = cur.expect_token("CONNECTIVITY")?;
        if !t.eq_ignore_ascii_case("CONNECTIVITY") {
            return Err(cur.err_at(tp, format!("expected CONNECTIVITY, found '{}'", clip(t))));
        }
        let ty = read_type(cur, "CONNECTIVITY")?;
        cur.line_rest();
        let conn = read_values(cur, binary, b, ty, "CONNECTIVITY", |_, v| node_ok(v))?;
        let offsets = if offs.is_empty() { vec![0] } else { offs.iter().map(|&o| o as usize).collect() };
        return Ok(CellList { offsets, conn: conn.into_iter().map(|v| v as u32).collect(), pos: p });
    }
    // Classic: `a` records of `k i0 .. ik-1`, `b` numbers in all.
    let mut left_in_record = 0usize;
    let mut records = 0usize;
    let raw = read_values(cur, binary, b, I32, kw, |i, v| {
        if left_in_record == 0 {
            records += 1;
            if records > a {
                return Err(format!("more than the {a} cells announced"));
            }
            if v < 1.0 || v > (b - i - 1) as f64 {
                return Err(format!("cell {} claims {v} nodes", records - 1));
            }
            left_in_record = v as usize;
            Ok(())
        } else {
            left_in_record -= 1;
            node_ok(v)
        }
    })?;
    if records != a {
        return Err(cur.err_at(p, format!("{kw} announces {a} cells but its {b} numbers hold {records}")));
    }
    let mut offsets = Vec::with_capacity(a + 1);
    let mut conn = Vec::with_capacity(b.saturating_sub(a));
    offsets.push(0);
    let mut i = 0;
    while i < raw.len() {
        let k = raw[i] as usize;
        conn.extend(raw[i + 1..i + 1 + k].iter().map(|&v| v as u32));
        offsets.push(conn.len());
        i += k + 1;
    }
    Ok(CellList { offsets, conn, pos: p })
}

fn skip_metadata(cur: &mut Cursor) {
    cur.line_rest();
    while cur.remaining() > 0 {
        if cur.line_rest().iter().all(|b| b.is_ascii_whitespace()) {
            break;
        }
    }
}

/// Percent-decoding of VTK array names (`%20` = space).
fn target_len(cur: &Cursor, target: Target, p: Pos) -> Result<usize, MeshFormatError> {
    match target {
        Target::Cell(n) | Target::Point(n) => Ok(n),
        Target::None => Err(cur.err_at(p, "attribute data before CELL_DATA or POINT_DATA")),
    }
}

/// One attribute array (keyword at `p` already read); `None` for lookup tables.
fn read_attribute(
    cur: &mut Cursor,
    binary: bool,
    kw: &str,
    target: Target,
    p: Pos,
) -> Result<Option<DataArray>, MeshFormatError> {
    let (name, _) = cur.expect_token(&format!("{kw} name"))?;
    let name = decode_name(name);
    if kw == "LOOKUP_TABLE" {
        let size = cur.count("lookup table size", cur.remaining())?;
        cur.line_rest();
        let ty = if binary { vtk_type("unsigned_char") } else { vtk_type("float") }.unwrap_or(I32);
        read_values(cur, binary, size.saturating_mul(4), ty, "LOOKUP_TABLE", |_, _| Ok(()))?;
        return Ok(None);
    }
    let n = target_len(cur, target, p)?;
    let (ty, comps) = match kw {
        "COLOR_SCALARS" => {
            let c = cur.count("COLOR_SCALARS components", 16)?;
            let ty = if binary { vtk_type("unsigned_char") } else { vtk_type("float") }.unwrap_or(I32);
            (ty, c)
        }
        "TEXTURE_COORDINATES" => {
            let c = cur.count("TEXTURE_COORDINATES dimension", 3)?;
            (read_type(cur, kw)?, c)
        }
        _ => {
            let ty = read_type(cur, kw)?;
            let c = match kw {
                "VECTORS" | "NORMALS" => 3,
                "TENSORS" => 9,
                "TENSORS6" => 6,
                _ => 1,
            };
            (ty, c)
        }
    };
    let rest = cur.line_rest();
    let mut comps = comps;
    if kw == "SCALARS" {
        let rest = String::from_utf8_lossy(rest);
        if let Some(t) = rest.split_whitespace().next() {
            comps = match t.parse::<usize>() {
                Ok(c @ 1..=4) => c,
                _ => {
                    return Err(
                        cur.err_at(p, format!("SCALARS '{name}': '{}' components (1 to 4 allowed)", clip(t)))
                    )
                }
            };
        }
        let (t, tp) = cur.expect_token("LOOKUP_TABLE")?;
        if !t.eq_ignore_ascii_case("LOOKUP_TABLE") {
            return Err(cur.err_at(
                tp,
                format!("SCALARS '{name}' must be followed by LOOKUP_TABLE, found '{}'", clip(t)),
            ));
        }
        cur.expect_token("lookup table name")?;
        cur.line_rest();
    }
    if comps == 0 {
        return Err(cur.err_at(p, format!("{kw} '{name}' has 0 components")));
    }
    let total = n.checked_mul(comps).ok_or_else(|| cur.err_at(p, "array size overflows"))?;
    let values = read_values(cur, binary, total, ty, &format!("{kw} '{name}'"), |_, _| Ok(()))?;
    // Colour scalars are unsigned chars, written by VTK as bytes (binary) or as value / 255 (ASCII);
    // VTK reads the text back as round(255 v).
    let stored = if kw == "COLOR_SCALARS" { ScalarType::UInt8 } else { ty.stored() };
    let values = if kw == "COLOR_SCALARS" && !binary {
        values.iter().map(|v| (v * 255.0).round().clamp(0.0, 255.0)).collect()
    } else {
        values
    };
    Ok(Some(DataArray { name, components: comps, values, stored, is_direction: kw == "NORMALS" }))
}

/// `FIELD name n` then `n` arrays `name components tuples type` (keyword already read).
fn read_field(cur: &mut Cursor, binary: bool, target: Target) -> Result<Vec<DataArray>, MeshFormatError> {
    cur.expect_token("FIELD name")?;
    let n = cur.count("number of FIELD arrays", cur.remaining())?;
    cur.line_rest();
    let mut out = Vec::new();
    for _ in 0..n {
        let (name, p) = cur.expect_token("FIELD array name")?;
        if name == "NULL_ARRAY" {
            cur.line_rest();
            continue;
        }
        let name = decode_name(name);
        let comps = cur.count(&format!("components of '{name}'"), 1 << 16)?;
        let tuples = cur.count(&format!("tuples of '{name}'"), cur.remaining())?;
        let ty = read_type(cur, &format!("FIELD array '{name}'"))?;
        cur.line_rest();
        if let Target::Cell(want) | Target::Point(want) = target {
            if tuples != want {
                return Err(
                    cur.err_at(p, format!("FIELD array '{name}' has {tuples} tuples, the section {want}"))
                );
            }
        }
        if comps == 0 {
            return Err(cur.err_at(p, format!("FIELD array '{name}' has 0 components")));
        }
        let total = comps.checked_mul(tuples).ok_or_else(|| cur.err_at(p, "array size overflows"))?;
        let values = read_values(cur, binary, total, ty, &format!("FIELD array '{name}'"), |_, _| Ok(()))?;
        out.push(DataArray { name, components: comps, values, stored: ty.stored(), is_direction: false });
        if cur.peek_token().is_some_and(|t| t.eq_ignore_ascii_case("METADATA")) {
            cur.token();
            skip_metadata(cur);
        }
    }
    Ok(out)
}

/// Turn a parsed `UNSTRUCTURED_GRID` into a validated mesh.
pub(super) fn grid_to_mesh(cur: &Cursor, p: Parsed, opts: &ReadOptions) -> Result<Mesh, MeshFormatError> {
    let whole = |msg: String| MeshFormatError::malformed(cur.file, Location::Whole, msg);
    let (points, _) = p.points.ok_or_else(|| whole("no POINTS section".into()))?;
    let (list, (types, tpos)) = match (p.cells, p.cell_types) {
        (Some(c), Some(t)) => (c, t),
        (None, None) => (
            CellList { offsets: vec![0], conn: Vec::new(), pos: Pos { line: 0, byte: 0 } },
            (Vec::new(), Pos { line: 0, byte: 0 }),
        ),
        (Some(_), None) => return Err(whole("CELLS without CELL_TYPES".into())),
        (None, Some((_, tp))) => return Err(cur.err_at(tp, "CELL_TYPES without CELLS")),
    };
    if types.len() != list.len() {
        return Err(cur.err_at(tpos, format!("CELL_TYPES has {} entries, CELLS {}", types.len(), list.len())));
    }
    let n_points = points.len();
    let (cells, keep) = super::cells_from_vtk(
        cur.file,
        n_points,
        &types,
        &list.offsets,
        &list.conn,
        opts,
        cur.loc(list.pos),
        cur.loc(tpos),
    )?;
    let mut mesh = Mesh { points, cells, ..Default::default() };
    if let Some((n, pos)) = p.cell_data_n {
        if n != types.len() {
            return Err(cur.err_at(pos, format!("CELL_DATA {n} but the file has {} cells", types.len())));
        }
    }
    if let Some((n, pos)) = p.point_data_n {
        if n != n_points {
            return Err(cur.err_at(pos, format!("POINT_DATA {n} but the file has {n_points} points")));
        }
    }
    mesh.cell_data = super::keep_cells(p.cell_data, &keep);
    mesh.point_data = p.point_data;
    arrays_to_sets(&mut mesh);
    mesh.validate().map_err(|e| whole(e.to_string()))?;
    Ok(mesh)
}

/// Turn a parsed `POLYDATA` into polylines (its `LINES` and their cell data).
pub(super) fn polydata_to_polylines(cur: &Cursor, p: Parsed) -> Result<Polylines, MeshFormatError> {
    let name = cur.file;
    if p.dataset != "POLYDATA" {
        return Err(MeshFormatError::unsupported(
            name,
            Location::Line(4),
            format!("dataset {} holds no polylines; expected POLYDATA", p.dataset),
        ));
    }
    let points = p.points.map(|(pts, _)| pts).unwrap_or_default();
    let counts: Vec<usize> = p.poly.iter().map(|c| c.as_ref().map_or(0, |c| c.len())).collect();
    for (i, what) in [(0, "VERTICES"), (2, "POLYGONS"), (3, "TRIANGLE_STRIPS")] {
        if counts[i] > 0 {
            tracing::warn!(
                file = name,
                "skipping {} {what} cells: only LINES are read as polylines",
                counts[i]
            );
        }
    }
    let mut lines = Vec::new();
    if let Some(list) = &p.poly[1] {
        for i in 0..list.len() {
            let nodes = list.cell(i);
            if let Some(&bad) = nodes.iter().find(|&&n| n as usize >= points.len()) {
                return Err(cur.err_at(
                    list.pos,
                    format!("line {i} refers to point {bad}, the file has {}", points.len()),
                ));
            }
            lines.push(nodes.to_vec());
        }
    }
    let total: usize = counts.iter().sum();
    let mut line_data = Vec::new();
    if let Some((n, pos)) = p.cell_data_n {
        if n != total {
            return Err(cur.err_at(pos, format!("CELL_DATA {n} but the file has {total} cells")));
        }
        for a in p.cell_data {
            let c = a.components;
            let values = a.values[counts[0] * c..(counts[0] + counts[1]) * c].to_vec();
            line_data.push(DataArray { values, ..a });
        }
    }
    Ok(Polylines { points, lines, line_data })
}
