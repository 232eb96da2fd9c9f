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
//! Linux); `COLOR_SCALARS` (how VTK itself writes `unsigned_char` scalars) become UInt8 arrays as
//! in VTK (ASCII text `v` → `round(255 v)`). Text values of `float` arrays are rounded to `f32`, as VTK holds them, so a file reads
//! the same in ASCII and BINARY. `NORMALS` arrays are marked as direction fields ([`DataArray::is_direction`]).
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

mod read;
mod write;

use super::text::Cursor;
use super::{read_file, write_file, Location, MeshFormatError, ReadOptions};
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
    let parsed = read::parse(&mut cur, opts)?;
    if parsed.dataset != "UNSTRUCTURED_GRID" {
        let hint =
            if parsed.dataset == "POLYDATA" { " (read polylines with vtk::read_polylines)" } else { "" };
        return Err(MeshFormatError::unsupported(
            name,
            Location::Line(4),
            format!("dataset {} is not a volume mesh; expected UNSTRUCTURED_GRID{hint}", parsed.dataset),
        ));
    }
    read::grid_to_mesh(&cur, parsed, opts)
}

/// Read a VTK legacy `POLYDATA` file's `LINES` (e.g. `tongue_fibres.vtk`) as polylines, with their
/// cell data as line data. Vertices, polygons and strips in the file are skipped with a warning.
pub fn read_polylines(path: &Path) -> Result<Polylines, MeshFormatError> {
    read_polylines_bytes(&read_file(path)?, &path.display().to_string())
}

/// [`read_polylines`] from memory; `name` labels errors.
pub fn read_polylines_bytes(bytes: &[u8], name: &str) -> Result<Polylines, MeshFormatError> {
    let mut cur = Cursor::new(name, bytes);
    let p = read::parse(&mut cur, &ReadOptions::default())?;
    read::polydata_to_polylines(&cur, p)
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
    write::grid_bytes(mesh, enc, name)
}

/// Write polylines as a VTK legacy `POLYDATA` file with `LINES` and their line data as cell data.
pub fn write_polylines(path: &Path, lines: &Polylines, enc: VtkEncoding) -> Result<(), MeshFormatError> {
    let name = path.display().to_string();
    write_file(path, &polylines_bytes(lines, enc, &name)?)
}

/// The bytes of a VTK legacy `POLYDATA` file of `lines`; `name` labels errors.
pub fn polylines_bytes(lines: &Polylines, enc: VtkEncoding, name: &str) -> Result<Vec<u8>, MeshFormatError> {
    write::polylines_bytes(lines, enc, name)
}

// ---------------------------------------------------------------------------------------------
// Types

/// A VTK legacy data type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct VtkType {
    pub(crate) name: &'static str,
    pub(crate) size: usize,
    pub(crate) kind: NumKind,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum NumKind {
    Bit,
    Unsigned,
    Signed,
    Float,
}

pub(crate) const I32: VtkType = VtkType { name: "int", size: 4, kind: NumKind::Signed };

pub(crate) fn vtk_type(s: &str) -> Option<VtkType> {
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
    pub(crate) fn stored(self) -> ScalarType {
        match (self.kind, self.size) {
            (NumKind::Bit, _) | (NumKind::Unsigned, 1) => ScalarType::UInt8,
            (NumKind::Float, 4) => ScalarType::Float32,
            (NumKind::Float, _) => ScalarType::Float64,
            (NumKind::Signed, 1..=4) | (NumKind::Unsigned, 2) => ScalarType::Int32,
            _ => ScalarType::Int64,
        }
    }

    pub(crate) fn of(stored: ScalarType) -> Self {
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
    pub(crate) fn range(self) -> (f64, f64) {
        match (self.kind, self.size) {
            (NumKind::Bit, _) => (0.0, 1.0),
            (NumKind::Unsigned, 1) => (0.0, 255.0),
            (NumKind::Signed, 1) => (-128.0, 127.0),
            (NumKind::Unsigned, 2) => (0.0, 65535.0),
            (NumKind::Signed, 2) => (-32768.0, 32767.0),
            (NumKind::Unsigned, 4) => (0.0, 4294967295.0),
            (NumKind::Signed, 4) => (-2147483648.0, 2147483647.0),
            (NumKind::Unsigned, _) => (0.0, u64::MAX as f64),
            _ => (i64::MIN as f64, i64::MAX as f64),
        }
    }
}

pub(crate) fn decode_name(s: &str) -> String {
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

pub(crate) fn encode_name(s: &str) -> String {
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

/// Cells from VTK cell types and connectivity (`offsets` has one entry more than `types`), checked
/// against `n_points`; also which input cells were kept (all, unless unsupported ones are skipped).
/// `cells_at` / `types_at` locate the connectivity and the types in the file for errors.
#[allow(clippy::too_many_arguments)]
pub(crate) fn cells_from_vtk(
    file: &str,
    n_points: usize,
    types: &[u8],
    offsets: &[usize],
    conn: &[u32],
    opts: &ReadOptions,
    cells_at: Location,
    types_at: Location,
) -> Result<(Vec<Cell>, Vec<bool>), MeshFormatError> {
    if offsets.len() != types.len() + 1 {
        return Err(MeshFormatError::malformed(
            file,
            types_at,
            format!("{} cell types for {} cells", types.len(), offsets.len().saturating_sub(1)),
        ));
    }
    let mut cells = Vec::with_capacity(types.len());
    let mut keep = Vec::with_capacity(types.len());
    for (i, &t) in types.iter().enumerate() {
        let nodes = match conn.get(offsets[i]..offsets[i + 1]) {
            Some(n) => n,
            None => {
                return Err(MeshFormatError::malformed(
                    file,
                    cells_at,
                    format!("cell {i}: offsets out of order or beyond the connectivity"),
                ))
            }
        };
        if let Some(&bad) = nodes.iter().find(|&&n| n as usize >= n_points) {
            return Err(MeshFormatError::malformed(
                file,
                cells_at,
                format!("cell {i} refers to node {bad}, the file has {n_points} points"),
            ));
        }
        let cell = match (t, CellKind::from_vtk_type(t)) {
            (11, _) if nodes.len() == 8 => {
                let v = [nodes[0], nodes[1], nodes[3], nodes[2], nodes[4], nodes[5], nodes[7], nodes[6]];
                Cell::new(CellKind::Hexahedron, &v)
            }
            (_, Some(kind)) => Cell::new(kind, nodes),
            (_, None) if opts.skip_unsupported_cells => {
                tracing::warn!(file, cell = i, vtk_type = t, "skipping a cell of unsupported type");
                keep.push(false);
                continue;
            }
            (_, None) => {
                return Err(MeshFormatError::unsupported(
                    file,
                    types_at,
                    format!(
                        "cell {i} has VTK type {t}; only 10 (tetra), 12 (hexahedron), 13 (wedge), \
                         14 (pyramid) and 11 (voxel) are handled"
                    ),
                ))
            }
        };
        let Some(cell) = cell else {
            return Err(MeshFormatError::malformed(
                file,
                types_at,
                format!("cell {i} of VTK type {t} has {} nodes", nodes.len()),
            ));
        };
        cells.push(cell);
        keep.push(true);
    }
    Ok((cells, keep))
}

/// Cell-data arrays restricted to the kept cells.
pub(crate) fn keep_cells(arrays: Vec<DataArray>, keep: &[bool]) -> Vec<DataArray> {
    if keep.iter().all(|&k| k) {
        return arrays;
    }
    arrays
        .into_iter()
        .map(|a| {
            let c = a.components.max(1);
            let values = a
                .values
                .chunks_exact(c)
                .zip(keep)
                .filter(|(_, &k)| k)
                .flat_map(|(v, _)| v.iter().copied())
                .collect();
            DataArray { values, ..a }
        })
        .collect()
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

    #[test]
    fn reads_vtk_5_1_offsets_layout_with_field_and_metadata() {
        let src = "# vtk DataFile Version 5.1\nt\nASCII\nDATASET UNSTRUCTURED_GRID\nFIELD FieldData 1\n\
                   TIME 1 1 double\n0.5\nPOINTS 5 float\n0 0 0 1 0 0 1 1 0 0 1 0 0.5 0.5 1\n\
                   METADATA\nINFORMATION 0\n\n\
                   CELLS 3 9\nOFFSETS vtktypeint64\n0 5 9\nCONNECTIVITY vtktypeint64\n0 1 2 3 4 0 1 2 4\n\
                   CELL_TYPES 2\n14\n10\nPOINT_DATA 5\nNORMALS n%20x float\n\
                   0 0 1 0 0 1 0 0 1 0 0 1 0 0 1\nFIELD FieldData 1\nw 2 5 short\n1 2 3 4 5 6 7 8 9 10\n";
        let m = read_vtk_bytes(src.as_bytes(), "t", &ReadOptions::default()).unwrap();
        assert_eq!(m.cells[0].kind, CellKind::Pyramid);
        assert_eq!(m.cells[1].nodes(), [0, 1, 2, 4]);
        assert_eq!(m.point_data[0].name, "n x");
        assert!(m.point_data[0].is_direction);
        assert_eq!(m.point_data[1].components, 2);
        assert_eq!(m.point_data[1].stored, ScalarType::Int32);
        assert_eq!(m.points[4], [0.5, 0.5, 1.0]);
    }

    #[test]
    fn reads_binary_vtk_5_1_as_vtk_9_writes_it() {
        let mut b: Vec<u8> = b"# vtk DataFile Version 5.1\nvtk output\nBINARY\nDATASET UNSTRUCTURED_GRID\n\
                               POINTS 4 float\n"
            .to_vec();
        for v in [0.0f32, 0., 0., 1., 0., 0., 0., 1., 0., 0., 0., 1.] {
            b.extend_from_slice(&v.to_be_bytes());
        }
        b.extend_from_slice(b"\nCELLS 2 4\nOFFSETS vtktypeint64\n");
        for v in [0i64, 4] {
            b.extend_from_slice(&v.to_be_bytes());
        }
        b.extend_from_slice(b"\nCONNECTIVITY vtktypeint64\n");
        for v in [0i64, 1, 2, 3] {
            b.extend_from_slice(&v.to_be_bytes());
        }
        b.extend_from_slice(b"\nCELL_TYPES 1\n");
        b.extend_from_slice(&10i32.to_be_bytes());
        b.extend_from_slice(b"\nCELL_DATA 1\nFIELD FieldData 1\nid 1 1 vtktypeint64\n");
        b.extend_from_slice(&42i64.to_be_bytes());
        b.extend_from_slice(b"\nMETADATA\nINFORMATION 0\n\n");
        let m = read_vtk_bytes(&b, "t", &ReadOptions::default()).unwrap();
        assert_eq!(m.cells[0].nodes(), [0, 1, 2, 3]);
        assert_eq!(m.points[2], [0.0, 1.0, 0.0]);
        assert_eq!(m.cell_data[0].values, vec![42.0]);
        assert_eq!(m.cell_data[0].stored, ScalarType::Int64);
        // A connectivity entry past the points: error at the byte of that entry.
        let at = b.windows(12).position(|w| w == b"CONNECTIVITY").unwrap() + 26 + 3 * 8;
        b[at + 7] = 9;
        let e = read_vtk_bytes(&b, "t", &ReadOptions::default()).unwrap_err();
        assert!(
            matches!(e, MeshFormatError::Malformed { at: Location::Byte(x), .. } if x == at as u64),
            "{e}"
        );
    }
}
