//! VTK legacy files (`.vtk`): `UNSTRUCTURED_GRID` meshes and `POLYDATA` polylines (muscle fibres).
//!
//! Reading: ASCII and BINARY (big-endian) encodings; `POINTS` of any numeric type; `CELLS` +
//! `CELL_TYPES` in the classic layout (`n i0 .. in-1` per cell) and the VTK 5.1 layout (`OFFSETS` +
//! `CONNECTIVITY`); `CELL_DATA` / `POINT_DATA` with `SCALARS` (any type, 1–4 components, with their
//! `LOOKUP_TABLE` line), `VECTORS`, `NORMALS`, `TENSORS`, `TEXTURE_COORDINATES`, `COLOR_SCALARS`,
//! `GLOBAL_IDS`, `PEDIGREE_IDS` and `FIELD` arrays; `METADATA` blocks and lookup-table contents are
//! skipped. Every array keeps the type it had on disk ([`ScalarType`]: `float` → Float32, `double` →
//! Float64, `char`/`short`/`unsigned_short`/`int` → Int32, `unsigned_int`/`long`/`vtktypeint64`/
//! `vtkIdType` → Int64, `unsigned_char`/`bit` → UInt8; binary `long` is read as 8 bytes, as on 64-bit
//! Linux). `NORMALS` arrays are marked as direction fields ([`DataArray::is_direction`]).
//!
//! Cells: VTK types 10 (tetra), 12 (hexahedron), 13 (wedge), 14 (pyramid) map to [`CellKind`];
//! type 11 (voxel) becomes a hexahedron (nodes reordered `0 1 3 2 4 5 7 6`). Any other type is an
//! [`MeshFormatError::Unsupported`] error naming the cell, or, with
//! [`ReadOptions::skip_unsupported_cells`], is dropped (with its cell data) and logged as a warning.
//!
//! Writing: version 3.0 (classic `CELLS` layout, readable by every VTK since 4), ASCII by default with
//! the shortest decimal text that reads back as the same `f64` (so points round-trip exactly), or
//! BINARY. `POINTS` are written as `double`; arrays keep their stored type. 1-component arrays are
//! written as `SCALARS`, 3-component ones as `NORMALS` (direction fields) or `VECTORS`, others as
//! `FIELD` arrays. Element and node sets are written as `elset:NAME` / `nset:NAME` arrays (see
//! [`super::sets_to_arrays`]) and read back as sets. [`Mesh::polylines`] is not written into the
//! grid: use [`write_polylines`] for a separate `POLYDATA` file. Names with spaces or other special
//! characters are percent-encoded (`%20`), as VTK does.

use std::path::Path;

use super::text::{clip, fmt_f32, fmt_f64, Cursor, Pos};
use super::{arrays_to_sets, check_value, check_writable, read_file, sets_to_arrays, write_file};
use super::{Location, MeshFormatError, ReadOptions};
use crate::mesh::{Cell, CellKind, DataArray, Mesh, Polylines, ScalarType};

/// Encoding of a written VTK legacy file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum VtkEncoding {
    /// Human-readable text, full `f64` precision (the default).
    #[default]
    Ascii,
    /// Big-endian binary blocks.
    Binary,
}

/// Read a VTK legacy `UNSTRUCTURED_GRID` file into a mesh (coordinates as stored, taken as LPS mm).
pub fn read_vtk(path: &Path, opts: &ReadOptions) -> Result<Mesh, MeshFormatError> {
    read_vtk_bytes(&read_file(path)?, &path.display().to_string(), opts)
}

/// Read a VTK legacy `UNSTRUCTURED_GRID` from memory; `name` labels errors.
pub fn read_vtk_bytes(bytes: &[u8], name: &str, opts: &ReadOptions) -> Result<Mesh, MeshFormatError> {
    let mut cur = Cursor::new(name, bytes);
    let parsed = parse(&mut cur)?;
    if parsed.dataset != "UNSTRUCTURED_GRID" {
        let hint =
            if parsed.dataset == "POLYDATA" { " (read polylines with vtk::read_polylines)" } else { "" };
        return Err(MeshFormatError::unsupported(
            name,
            Location::Line(4),
            format!("dataset {} is not a volume mesh; expected UNSTRUCTURED_GRID{hint}", parsed.dataset),
        ));
    }
    grid_to_mesh(&cur, parsed, opts)
}

/// Read a VTK legacy `POLYDATA` file's `LINES` (e.g. `tongue_fibres.vtk`) as polylines, with their
/// cell data as line data. Vertices, polygons and strips in the file are skipped with a warning.
pub fn read_polylines(path: &Path) -> Result<Polylines, MeshFormatError> {
    read_polylines_bytes(&read_file(path)?, &path.display().to_string())
}

/// [`read_polylines`] from memory; `name` labels errors.
pub fn read_polylines_bytes(bytes: &[u8], name: &str) -> Result<Polylines, MeshFormatError> {
    let mut cur = Cursor::new(name, bytes);
    let p = parse(&mut cur)?;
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

/// Read a fibre file (VTK `POLYDATA` lines) and attach it to `mesh` as [`Mesh::polylines`].
pub fn read_fibres(path: &Path, mesh: &mut Mesh) -> Result<(), MeshFormatError> {
    mesh.polylines = Some(read_polylines(path)?);
    Ok(())
}

/// Write a mesh as a VTK legacy ASCII `UNSTRUCTURED_GRID` (full precision).
pub fn write_vtk(path: &Path, mesh: &Mesh) -> Result<(), MeshFormatError> {
    write_vtk_with(path, mesh, VtkEncoding::Ascii)
}

/// Write a mesh as a VTK legacy `UNSTRUCTURED_GRID` in the given encoding.
pub fn write_vtk_with(path: &Path, mesh: &Mesh, enc: VtkEncoding) -> Result<(), MeshFormatError> {
    write_file(path, &vtk_bytes(mesh, enc, &path.display().to_string())?)
}

/// The bytes of a VTK legacy `UNSTRUCTURED_GRID` file of `mesh`; `name` labels errors.
pub fn vtk_bytes(mesh: &Mesh, enc: VtkEncoding, name: &str) -> Result<Vec<u8>, MeshFormatError> {
    check_writable(name, mesh)?;
    let mut w = Writer { out: Vec::new(), binary: enc == VtkEncoding::Binary, file: name };
    w.header("atlasmorph mesh, LPS mm", "UNSTRUCTURED_GRID");
    w.points(&mesh.points);
    let size: usize = mesh.cells.iter().map(|c| c.nodes().len() + 1).sum();
    w.line(&format!("CELLS {} {size}", mesh.cells.len()));
    let conn: Vec<f64> = mesh
        .cells
        .iter()
        .flat_map(|c| std::iter::once(c.nodes().len() as u32).chain(c.nodes().iter().copied()))
        .map(f64::from)
        .collect();
    let per_cell: Vec<usize> = mesh.cells.iter().map(|c| c.nodes().len() + 1).collect();
    w.ints_rows(&conn, &per_cell, I32)?;
    w.line(&format!("CELL_TYPES {}", mesh.cells.len()));
    let types: Vec<f64> = mesh.cells.iter().map(|c| f64::from(c.kind.vtk_type())).collect();
    w.values(&types, I32, 1, "CELL_TYPES")?;
    let (cell_arrays, point_arrays) = sets_to_arrays(mesh);
    w.attributes("CELL_DATA", mesh.cells.len(), &cell_arrays)?;
    w.attributes("POINT_DATA", mesh.points.len(), &point_arrays)?;
    Ok(w.out)
}

/// Write polylines as a VTK legacy `POLYDATA` file with `LINES` and their line data as cell data.
pub fn write_polylines(path: &Path, lines: &Polylines, enc: VtkEncoding) -> Result<(), MeshFormatError> {
    let name = path.display().to_string();
    write_file(path, &polylines_bytes(lines, enc, &name)?)
}

/// The bytes of a VTK legacy `POLYDATA` file of `lines`; `name` labels errors.
pub fn polylines_bytes(lines: &Polylines, enc: VtkEncoding, name: &str) -> Result<Vec<u8>, MeshFormatError> {
    if let Some((i, _)) =
        lines.lines.iter().enumerate().find(|(_, l)| l.iter().any(|&n| n as usize >= lines.points.len()))
    {
        return Err(MeshFormatError::unwritable(name, format!("polyline {i} refers to a missing point")));
    }
    let mut w = Writer { out: Vec::new(), binary: enc == VtkEncoding::Binary, file: name };
    w.header("atlasmorph polylines, LPS mm", "POLYDATA");
    w.points(&lines.points);
    let size: usize = lines.lines.iter().map(|l| l.len() + 1).sum();
    w.line(&format!("LINES {} {size}", lines.lines.len()));
    let conn: Vec<f64> = lines
        .lines
        .iter()
        .flat_map(|l| std::iter::once(l.len() as u32).chain(l.iter().copied()))
        .map(f64::from)
        .collect();
    let per: Vec<usize> = lines.lines.iter().map(|l| l.len() + 1).collect();
    w.ints_rows(&conn, &per, I32)?;
    w.attributes("CELL_DATA", lines.lines.len(), &lines.line_data)?;
    Ok(w.out)
}

// ---------------------------------------------------------------------------------------------
// Types

/// A VTK legacy data type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct VtkType {
    name: &'static str,
    size: usize,
    kind: NumKind,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum NumKind {
    Bit,
    Unsigned,
    Signed,
    Float,
}

const I32: VtkType = VtkType { name: "int", size: 4, kind: NumKind::Signed };

fn vtk_type(s: &str) -> Option<VtkType> {
    use NumKind::*;
    let (name, size, kind) = match s.to_ascii_lowercase().as_str() {
        "bit" => ("bit", 0, Bit),
        "unsigned_char" => ("unsigned_char", 1, Unsigned),
        "char" | "signed_char" => ("char", 1, Signed),
        "unsigned_short" => ("unsigned_short", 2, Unsigned),
        "short" => ("short", 2, Signed),
        "unsigned_int" => ("unsigned_int", 4, Unsigned),
        "int" => ("int", 4, Signed),
        "unsigned_long" | "vtktypeuint64" => ("vtktypeuint64", 8, Unsigned),
        "long" | "vtktypeint64" | "vtkidtype" => ("vtktypeint64", 8, Signed),
        "vtktypeint32" => ("int", 4, Signed),
        "vtktypeuint32" => ("unsigned_int", 4, Unsigned),
        "float" => ("float", 4, Float),
        "double" => ("double", 8, Float),
        _ => return None,
    };
    Some(VtkType { name, size, kind })
}

impl VtkType {
    fn stored(self) -> ScalarType {
        match (self.kind, self.size) {
            (NumKind::Bit, _) | (NumKind::Unsigned, 1) => ScalarType::UInt8,
            (NumKind::Float, 4) => ScalarType::Float32,
            (NumKind::Float, _) => ScalarType::Float64,
            (NumKind::Signed, 1..=4) | (NumKind::Unsigned, 2) => ScalarType::Int32,
            _ => ScalarType::Int64,
        }
    }

    fn of(stored: ScalarType) -> Self {
        let name = match stored {
            ScalarType::Float32 => "float",
            ScalarType::Float64 => "double",
            ScalarType::Int32 => "int",
            ScalarType::Int64 => "vtktypeint64",
            ScalarType::UInt8 => "unsigned_char",
        };
        vtk_type(name).unwrap_or(I32)
    }

    /// Range of an integer type (as f64; the 64-bit bounds are rounded inward).
    fn range(self) -> (f64, f64) {
        match (self.kind, self.size) {
            (NumKind::Bit, _) => (0.0, 1.0),
            (NumKind::Unsigned, 1) => (0.0, 255.0),
            (NumKind::Signed, 1) => (-128.0, 127.0),
            (NumKind::Unsigned, 2) => (0.0, 65535.0),
            (NumKind::Signed, 2) => (-32768.0, 32767.0),
            (NumKind::Unsigned, 4) => (0.0, 4294967295.0),
            (NumKind::Signed, 4) => (-2147483648.0, 2147483647.0),
            (NumKind::Unsigned, _) => (0.0, 1.8446744073709550e19),
            _ => (-9.223372036854775e18, 9.223372036854775e18),
        }
    }
}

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
struct Parsed {
    dataset: String,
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

fn parse(cur: &mut Cursor) -> Result<Parsed, MeshFormatError> {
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
                let list = read_cell_list(cur, binary, &kw_up, p, n_points)?;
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
        let nbytes = if ty.kind == NumKind::Bit {
            n.div_ceil(8)
        } else {
            n.checked_mul(ty.size).unwrap_or(usize::MAX)
        };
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
            super::text::parse_real(t)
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
) -> Result<CellList, MeshFormatError> {
    let a = cur.count(&format!("{kw} count"), cur.remaining())?;
    let b = cur.count(&format!("{kw} size"), cur.remaining())?;
    cur.line_rest();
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
fn decode_name(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'%' && i + 2 < b.len() {
            let hex = |c: u8| (c as char).to_digit(16);
            if let (Some(h), Some(l)) = (hex(b[i + 1]), hex(b[i + 2])) {
                out.push((h * 16 + l) as u8);
                i += 3;
                continue;
            }
        }
        out.push(b[i]);
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

fn encode_name(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for &b in s.as_bytes() {
        if b <= b' ' || b > b'~' || b == b'%' {
            out.push_str(&format!("%{b:02X}"));
        } else {
            out.push(b as char);
        }
    }
    if out.is_empty() {
        out.push_str("unnamed");
    }
    out
}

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
    let stored = if kw == "COLOR_SCALARS" { ScalarType::Float32 } else { ty.stored() };
    let values =
        if kw == "COLOR_SCALARS" && binary { values.iter().map(|v| v / 255.0).collect() } else { values };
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
fn grid_to_mesh(cur: &Cursor, p: Parsed, opts: &ReadOptions) -> Result<Mesh, MeshFormatError> {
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
    let mut cells = Vec::with_capacity(types.len());
    let mut keep = Vec::with_capacity(types.len());
    for (i, &t) in types.iter().enumerate() {
        let nodes = list.cell(i);
        if let Some(&bad) = nodes.iter().find(|&&n| n as usize >= n_points) {
            return Err(cur
                .err_at(list.pos, format!("cell {i} refers to node {bad}, the file has {n_points} points")));
        }
        let cell = match (t, CellKind::from_vtk_type(t)) {
            (11, _) if nodes.len() == 8 => {
                let v = [nodes[0], nodes[1], nodes[3], nodes[2], nodes[4], nodes[5], nodes[7], nodes[6]];
                Cell::new(CellKind::Hexahedron, &v)
            }
            (_, Some(kind)) => Cell::new(kind, nodes),
            (_, None) if opts.skip_unsupported_cells => {
                tracing::warn!(file = cur.file, cell = i, vtk_type = t, "skipping a cell of unsupported type");
                keep.push(false);
                continue;
            }
            (_, None) => {
                return Err(cur.unsupported_at(
                    tpos,
                    format!("cell {i} has VTK type {t}; only 10 (tetra), 12 (hexahedron), 13 (wedge), 14 (pyramid) and 11 (voxel) are handled"),
                ))
            }
        };
        let Some(cell) = cell else {
            return Err(cur.err_at(tpos, format!("cell {i} of VTK type {t} has {} nodes", nodes.len())));
        };
        cells.push(cell);
        keep.push(true);
    }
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
    let dropped = keep.iter().any(|k| !k);
    for a in p.cell_data {
        let a = if dropped {
            let c = a.components;
            let values = a
                .values
                .chunks_exact(c)
                .zip(&keep)
                .filter(|(_, &k)| k)
                .flat_map(|(v, _)| v.iter().copied())
                .collect();
            DataArray { values, ..a }
        } else {
            a
        };
        mesh.cell_data.push(a);
    }
    mesh.point_data = p.point_data;
    arrays_to_sets(&mut mesh);
    mesh.validate().map_err(|e| whole(e.to_string()))?;
    Ok(mesh)
}

// ---------------------------------------------------------------------------------------------
// Writing

struct Writer<'a> {
    out: Vec<u8>,
    binary: bool,
    file: &'a str,
}

impl Writer<'_> {
    fn line(&mut self, s: &str) {
        self.out.extend_from_slice(s.as_bytes());
        self.out.push(b'\n');
    }

    fn header(&mut self, title: &str, dataset: &str) {
        self.line("# vtk DataFile Version 3.0");
        self.line(title);
        self.line(if self.binary { "BINARY" } else { "ASCII" });
        self.line(&format!("DATASET {dataset}"));
    }

    fn points(&mut self, pts: &[[f64; 3]]) {
        self.line(&format!("POINTS {} double", pts.len()));
        if self.binary {
            for p in pts {
                for v in p {
                    self.out.extend_from_slice(&v.to_be_bytes());
                }
            }
            self.out.push(b'\n');
        } else {
            for p in pts {
                let s = format!("{} {} {}", fmt_f64(p[0]), fmt_f64(p[1]), fmt_f64(p[2]));
                self.line(&s);
            }
        }
    }

    /// Integer rows of the given lengths (cell connectivity); binary as one block.
    fn ints_rows(&mut self, v: &[f64], rows: &[usize], ty: VtkType) -> Result<(), MeshFormatError> {
        if self.binary {
            return self.values(v, ty, 1, "cells");
        }
        let mut i = 0;
        for &r in rows {
            let row: Vec<String> = v[i..i + r].iter().map(|x| format!("{}", *x as i64)).collect();
            self.line(&row.join(" "));
            i += r;
        }
        Ok(())
    }

    /// Values of type `ty`, `per_line` to a line in ASCII.
    fn values(&mut self, v: &[f64], ty: VtkType, per_line: usize, name: &str) -> Result<(), MeshFormatError> {
        let (lo, hi) = ty.range();
        if ty.kind != NumKind::Float {
            if let Some(&bad) = v.iter().find(|x| x.fract() != 0.0 || !(lo..=hi).contains(*x)) {
                return Err(MeshFormatError::unwritable(
                    self.file,
                    format!("'{name}': value {bad} is not a {}", ty.name),
                ));
            }
        }
        if self.binary {
            for &x in v {
                match (ty.kind, ty.size) {
                    (NumKind::Float, 4) => self.out.extend_from_slice(&(x as f32).to_be_bytes()),
                    (NumKind::Float, _) => self.out.extend_from_slice(&x.to_be_bytes()),
                    (_, 1) => self.out.push(x as i64 as u8),
                    (_, 2) => self.out.extend_from_slice(&(x as i64 as u16).to_be_bytes()),
                    (_, 4) => self.out.extend_from_slice(&(x as i64 as u32).to_be_bytes()),
                    _ => self.out.extend_from_slice(&(x as i64).to_be_bytes()),
                }
            }
            self.out.push(b'\n');
            return Ok(());
        }
        for chunk in v.chunks(per_line.max(1)) {
            let row: Vec<String> = chunk
                .iter()
                .map(|&x| match (ty.kind, ty.size) {
                    (NumKind::Float, 4) => fmt_f32(x),
                    (NumKind::Float, _) => fmt_f64(x),
                    _ => format!("{}", x as i64),
                })
                .collect();
            self.line(&row.join(" "));
        }
        Ok(())
    }

    fn attributes(&mut self, section: &str, n: usize, arrays: &[DataArray]) -> Result<(), MeshFormatError> {
        if arrays.is_empty() {
            return Ok(());
        }
        self.line(&format!("{section} {n}"));
        let mut field = Vec::new();
        for a in arrays {
            for &v in &a.values {
                check_value(self.file, &a.name, v, a.stored)?;
            }
            let ty = VtkType::of(a.stored);
            let name = encode_name(&a.name);
            match a.components {
                1..=4 if a.components != 3 => {
                    self.line(&format!("SCALARS {name} {} {}", ty.name, a.components));
                    self.line("LOOKUP_TABLE default");
                }
                3 if a.is_direction => self.line(&format!("NORMALS {name} {}", ty.name)),
                3 => self.line(&format!("VECTORS {name} {}", ty.name)),
                _ => {
                    field.push(a);
                    continue;
                }
            }
            let per = if a.components == 1 { 9 } else { a.components };
            self.values(&a.values, ty, per, &a.name)?;
        }
        if !field.is_empty() {
            self.line(&format!("FIELD FieldData {}", field.len()));
            for a in field {
                let ty = VtkType::of(a.stored);
                self.line(&format!("{} {} {} {}", encode_name(&a.name), a.components, a.len(), ty.name));
                self.values(&a.values, ty, a.components, &a.name)?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tet_mesh() -> Mesh {
        Mesh {
            points: vec![[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.1, 0.2, 1.0 / 3.0]],
            cells: vec![Cell::new(CellKind::Tetra, &[0, 1, 2, 3]).unwrap()],
            ..Default::default()
        }
    }

    #[test]
    fn names_percent_round_trip() {
        assert_eq!(encode_name("a b%c"), "a%20b%25c");
        assert_eq!(decode_name("a%20b%25c"), "a b%c");
        assert_eq!(decode_name("100%"), "100%");
    }

    #[test]
    fn ascii_and_binary_round_trip_a_tet() {
        let mut m = tet_mesh();
        m.cell_data.push(DataArray::scalars("id", vec![7.0], ScalarType::Int32));
        m.point_data.push(DataArray {
            name: "dir".into(),
            components: 3,
            values: vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.6, 0.8, 0.0],
            stored: ScalarType::Float64,
            is_direction: true,
        });
        m.element_sets.insert("all cells".into(), vec![0]);
        for enc in [VtkEncoding::Ascii, VtkEncoding::Binary] {
            let b = vtk_bytes(&m, enc, "t").unwrap();
            let r = read_vtk_bytes(&b, "t", &ReadOptions::default()).unwrap();
            assert_eq!(r, m, "{enc:?}");
        }
    }

    #[test]
    fn unsupported_cell_is_error_or_skipped() {
        let src = "# vtk DataFile Version 3.0\nt\nASCII\nDATASET UNSTRUCTURED_GRID\nPOINTS 4 float\n\
                   0 0 0 1 0 0 0 1 0 0 0 1\nCELLS 2 9\n4 0 1 2 3\n3 0 1 2\nCELL_TYPES 2\n10\n5\n\
                   CELL_DATA 2\nSCALARS s int\nLOOKUP_TABLE default\n4 5\n";
        let e = read_vtk_bytes(src.as_bytes(), "x.vtk", &ReadOptions::default()).unwrap_err();
        assert!(matches!(e, MeshFormatError::Unsupported { at: Location::Line(10), .. }), "{e}");
        let opts = ReadOptions { skip_unsupported_cells: true, ..Default::default() };
        let m = read_vtk_bytes(src.as_bytes(), "x.vtk", &opts).unwrap();
        assert_eq!(m.cells.len(), 1);
        assert_eq!(m.cell_data[0].values, vec![4.0]);
        assert_eq!(m.cell_data[0].stored, ScalarType::Int32);
    }
}
