//! VTK XML unstructured grids (`.vtu`).
//!
//! Reading: `VTKFile type="UnstructuredGrid"` (version 0.1, 1.0, 2.x), one `Piece`, `byte_order`
//! LittleEndian or BigEndian, `header_type` UInt32 (the default) or UInt64, `compressor` none or
//! `vtkZLibDataCompressor`; every `DataArray` may be `format="ascii"`, `"binary"` (inline base64,
//! header and data encoded together or as two base64 runs, as VTK does) or `"appended"` (the
//! `AppendedData` section in `encoding="raw"` or `"base64"`). All numeric types (Int8 … Float64) are
//! read; each array keeps its type as [`crate::mesh::ScalarType`] does (see [`super::vtk`]). Cells as
//! in [`super::vtk`]: types 10/12/13/14 (11 = voxel becomes a hexahedron), others an error or skipped
//! with [`ReadOptions::skip_unsupported_cells`]. Polyhedra (`faces`/`faceoffsets`) are unsupported.
//!
//! Writing: version 1.0, little-endian, in the [`VtuWriteOptions`] encoding (default: inline binary,
//! zlib in 32 KiB blocks, UInt64 headers). Points are Float64; arrays keep their stored type; direction
//! fields carry the attribute `AtlasmorphDirection="1"` (other readers ignore it). Element and node
//! sets become `elset:NAME` / `nset:NAME` arrays (see [`super::sets_to_arrays`]).
//! [`crate::mesh::Mesh::polylines`] is not written.

mod read;
mod write;

use std::path::Path;

use super::{read_file, write_file, MeshFormatError, ReadOptions};
use crate::mesh::Mesh;

/// How data arrays are stored in a written `.vtu`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum VtuEncoding {
    /// Decimal text inside each `DataArray` (full `f64` precision).
    Ascii,
    /// Base64 inside each `DataArray`.
    #[default]
    Binary,
    /// One `AppendedData` section, base64.
    AppendedBase64,
    /// One `AppendedData` section, raw bytes (smallest; not valid XML text, as VTK's own files).
    AppendedRaw,
}

/// Options of the `.vtu` writer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct VtuWriteOptions {
    /// Array encoding.
    pub encoding: VtuEncoding,
    /// zlib compression (`vtkZLibDataCompressor`) of binary and appended arrays.
    pub compress: bool,
    /// UInt64 block headers (`header_type="UInt64"`) instead of UInt32.
    pub header64: bool,
}

impl Default for VtuWriteOptions {
    fn default() -> Self {
        Self { encoding: VtuEncoding::Binary, compress: true, header64: true }
    }
}

/// Read a `.vtu` file into a mesh (coordinates as stored, taken as LPS mm).
pub fn read_vtu(path: &Path, opts: &ReadOptions) -> Result<Mesh, MeshFormatError> {
    read_vtu_bytes(&read_file(path)?, &path.display().to_string(), opts)
}

/// Read a `.vtu` from memory; `name` labels errors (which give byte offsets).
pub fn read_vtu_bytes(bytes: &[u8], name: &str, opts: &ReadOptions) -> Result<Mesh, MeshFormatError> {
    read::read(bytes, name, opts)
}

/// Write a mesh as `.vtu` with the default options.
pub fn write_vtu(path: &Path, mesh: &Mesh) -> Result<(), MeshFormatError> {
    write_vtu_with(path, mesh, &VtuWriteOptions::default())
}

/// Write a mesh as `.vtu` with the given options.
pub fn write_vtu_with(path: &Path, mesh: &Mesh, opts: &VtuWriteOptions) -> Result<(), MeshFormatError> {
    write_file(path, &vtu_bytes(mesh, opts, &path.display().to_string())?)
}

/// The bytes of a `.vtu` file of `mesh`; `name` labels errors.
pub fn vtu_bytes(mesh: &Mesh, opts: &VtuWriteOptions, name: &str) -> Result<Vec<u8>, MeshFormatError> {
    write::write(mesh, opts, name)
}

/// VTK XML type names and their legacy equivalents.
fn xml_type(s: &str) -> Option<super::vtk::VtkType> {
    let legacy = match s {
        "Int8" | "Char" => "char",
        "UInt8" => "unsigned_char",
        "Int16" => "short",
        "UInt16" => "unsigned_short",
        "Int32" => "int",
        "UInt32" => "unsigned_int",
        "Int64" => "vtktypeint64",
        "UInt64" => "vtktypeuint64",
        "Float32" => "float",
        "Float64" => "double",
        _ => return None,
    };
    super::vtk::vtk_type(legacy)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mesh::{Cell, CellKind, DataArray, ScalarType};

    fn mesh() -> Mesh {
        let mut m = Mesh {
            points: vec![[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.1, 0.2, 1.0 / 3.0], [0.3, 0.3, -1.0]],
            cells: vec![
                Cell::new(CellKind::Tetra, &[0, 1, 2, 3]).unwrap(),
                Cell::new(CellKind::Tetra, &[0, 2, 1, 4]).unwrap(),
            ],
            ..Default::default()
        };
        m.cell_data.push(DataArray::scalars("id & <name>", vec![7.0, -3.0], ScalarType::Int64));
        m.cell_data.push(DataArray::scalars("f", vec![0.1f32 as f64, 2.5], ScalarType::Float32));
        m.point_data.push(DataArray::scalars("u8", vec![0.0, 1.0, 2.0, 255.0, 9.0], ScalarType::UInt8));
        m.element_sets.insert("second".into(), vec![1]);
        m
    }

    #[test]
    fn every_encoding_round_trips() {
        let m = mesh();
        for encoding in
            [VtuEncoding::Ascii, VtuEncoding::Binary, VtuEncoding::AppendedBase64, VtuEncoding::AppendedRaw]
        {
            for compress in [false, true] {
                for header64 in [false, true] {
                    let o = VtuWriteOptions { encoding, compress, header64 };
                    let b = vtu_bytes(&m, &o, "t").unwrap();
                    let r = read_vtu_bytes(&b, "t", &ReadOptions::default())
                        .unwrap_or_else(|e| panic!("{o:?}: {e}"));
                    assert_eq!(r, m, "{o:?}");
                }
            }
        }
    }

    #[test]
    fn reads_separately_encoded_header_and_big_endian() {
        use base64::Engine;
        let b64 = |b: &[u8]| base64::engine::general_purpose::STANDARD.encode(b);
        // Points as two base64 runs (header, then data), big-endian, UInt32 header.
        let pts: Vec<u8> = [0.0f32, 0., 0., 1., 0., 0., 0., 1., 0., 0., 0., 1.]
            .iter()
            .flat_map(|v| v.to_be_bytes())
            .collect();
        let arr = |v: &[i32]| -> String {
            let d: Vec<u8> = v.iter().flat_map(|x| x.to_be_bytes()).collect();
            format!("{}{}", b64(&(d.len() as u32).to_be_bytes()), b64(&d))
        };
        let xml = format!(
            r#"<?xml version="1.0"?><VTKFile type="UnstructuredGrid" version="0.1" byte_order="BigEndian">
<UnstructuredGrid><Piece NumberOfPoints="4" NumberOfCells="1"><Points>
<DataArray type="Float32" NumberOfComponents="3" format="binary">{}{}</DataArray></Points>
<Cells><DataArray type="Int32" Name="connectivity" format="binary">{}</DataArray>
<DataArray type="Int32" Name="offsets" format="binary">{}</DataArray>
<DataArray type="UInt8" Name="types" format="ascii">10</DataArray></Cells>
</Piece></UnstructuredGrid></VTKFile>"#,
            b64(&(pts.len() as u32).to_be_bytes()),
            b64(&pts),
            arr(&[0, 1, 2, 3]),
            arr(&[4]),
        );
        let m = read_vtu_bytes(xml.as_bytes(), "x.vtu", &ReadOptions::default()).unwrap();
        assert_eq!(m.points[3], [0.0, 0.0, 1.0]);
        assert_eq!(m.cells[0].nodes(), [0, 1, 2, 3]);
    }
}
