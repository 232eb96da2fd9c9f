//! Writing `.vtu` files.

use std::fmt::Write as _;
use std::io::Write as _;

use base64::engine::general_purpose::STANDARD;
use base64::Engine;

use super::{VtuEncoding, VtuWriteOptions};
use crate::io::mesh_formats::text::{fmt_f32, fmt_f64};
use crate::io::mesh_formats::{check_value, check_writable, sets_to_arrays, MeshFormatError};
use crate::mesh::{DataArray, Mesh, ScalarType};

/// Uncompressed block size of zlib-compressed arrays (VTK's default).
const BLOCK: usize = 32768;

struct W<'a> {
    xml: String,
    appended: Vec<u8>,
    opts: &'a VtuWriteOptions,
}

pub(super) fn write(mesh: &Mesh, opts: &VtuWriteOptions, file: &str) -> Result<Vec<u8>, MeshFormatError> {
    check_writable(file, mesh)?;
    let (cell_arrays, point_arrays) = sets_to_arrays(mesh);
    for a in cell_arrays.iter().chain(&point_arrays) {
        for &v in &a.values {
            check_value(file, &a.name, v, a.stored)?;
        }
    }
    let mut w = W { xml: String::new(), appended: Vec::new(), opts };
    let header = if opts.header64 { "UInt64" } else { "UInt32" };
    let comp = if opts.compress && opts.encoding != VtuEncoding::Ascii {
        " compressor=\"vtkZLibDataCompressor\""
    } else {
        ""
    };
    w.xml.push_str("<?xml version=\"1.0\"?>\n");
    let _ = writeln!(
        w.xml,
        "<VTKFile type=\"UnstructuredGrid\" version=\"1.0\" byte_order=\"LittleEndian\" header_type=\"{header}\"{comp}>"
    );
    w.xml.push_str("  <UnstructuredGrid>\n");
    let _ = writeln!(
        w.xml,
        "    <Piece NumberOfPoints=\"{}\" NumberOfCells=\"{}\">",
        mesh.points.len(),
        mesh.cells.len()
    );
    for (tag, arrays) in [("PointData", &point_arrays), ("CellData", &cell_arrays)] {
        if arrays.is_empty() {
            continue;
        }
        let _ = writeln!(w.xml, "      <{tag}>");
        for a in arrays {
            w.array(a)?;
        }
        let _ = writeln!(w.xml, "      </{tag}>");
    }
    w.xml.push_str("      <Points>\n");
    let coords: Vec<f64> = mesh.points.iter().flatten().copied().collect();
    w.array(&DataArray {
        name: "Points".into(),
        components: 3,
        values: coords,
        stored: ScalarType::Float64,
        is_direction: false,
    })?;
    w.xml.push_str("      </Points>\n      <Cells>\n");
    let conn: Vec<f64> = mesh.cells.iter().flat_map(|c| c.nodes().iter().map(|&n| f64::from(n))).collect();
    let mut end = 0usize;
    let offsets: Vec<f64> = mesh
        .cells
        .iter()
        .map(|c| {
            end += c.nodes().len();
            end as f64
        })
        .collect();
    let types: Vec<f64> = mesh.cells.iter().map(|c| f64::from(c.kind.vtk_type())).collect();
    for (name, values, stored) in [
        ("connectivity", conn, ScalarType::Int64),
        ("offsets", offsets, ScalarType::Int64),
        ("types", types, ScalarType::UInt8),
    ] {
        w.array(&DataArray { name: name.into(), components: 1, values, stored, is_direction: false })?;
    }
    w.xml.push_str("      </Cells>\n    </Piece>\n  </UnstructuredGrid>\n");
    let mut out = w.xml.into_bytes();
    match opts.encoding {
        VtuEncoding::AppendedRaw => {
            out.extend_from_slice(b"  <AppendedData encoding=\"raw\">\n   _");
            out.extend_from_slice(&w.appended);
            out.extend_from_slice(b"\n  </AppendedData>\n");
        }
        VtuEncoding::AppendedBase64 => {
            out.extend_from_slice(b"  <AppendedData encoding=\"base64\">\n   _");
            out.extend_from_slice(&w.appended);
            out.extend_from_slice(b"\n  </AppendedData>\n");
        }
        _ => {}
    }
    out.extend_from_slice(b"</VTKFile>\n");
    Ok(out)
}

fn type_name(s: ScalarType) -> &'static str {
    match s {
        ScalarType::Float32 => "Float32",
        ScalarType::Float64 => "Float64",
        ScalarType::Int32 => "Int32",
        ScalarType::Int64 => "Int64",
        ScalarType::UInt8 => "UInt8",
    }
}

fn le_bytes(a: &DataArray) -> Vec<u8> {
    let mut out = Vec::with_capacity(a.values.len() * 8);
    for &v in &a.values {
        match a.stored {
            ScalarType::Float32 => out.extend_from_slice(&(v as f32).to_le_bytes()),
            ScalarType::Float64 => out.extend_from_slice(&v.to_le_bytes()),
            ScalarType::Int32 => out.extend_from_slice(&(v as i32).to_le_bytes()),
            ScalarType::Int64 => out.extend_from_slice(&(v as i64).to_le_bytes()),
            ScalarType::UInt8 => out.push(v as u8),
        }
    }
    out
}

impl W<'_> {
    fn word(&self, out: &mut Vec<u8>, v: usize) {
        if self.opts.header64 {
            out.extend_from_slice(&(v as u64).to_le_bytes());
        } else {
            out.extend_from_slice(&(v as u32).to_le_bytes());
        }
    }

    /// Header and data of one binary array: `(header, data)`, compressed if asked.
    fn block(&self, data: &[u8]) -> (Vec<u8>, Vec<u8>) {
        let mut h = Vec::new();
        if !self.opts.compress {
            self.word(&mut h, data.len());
            return (h, data.to_vec());
        }
        let chunks: Vec<&[u8]> = data.chunks(BLOCK).collect();
        let compressed: Vec<Vec<u8>> = chunks
            .iter()
            .map(|c| {
                let mut e = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
                // Writing into a Vec cannot fail.
                let _ = e.write_all(c);
                e.finish().unwrap_or_default()
            })
            .collect();
        self.word(&mut h, chunks.len());
        self.word(&mut h, BLOCK);
        self.word(&mut h, if data.len() % BLOCK == 0 { 0 } else { data.len() % BLOCK });
        for c in &compressed {
            self.word(&mut h, c.len());
        }
        (h, compressed.concat())
    }

    fn array(&mut self, a: &DataArray) -> Result<(), MeshFormatError> {
        let name = quick_xml::escape::escape(a.name.as_str());
        let dir = if a.is_direction { " AtlasmorphDirection=\"1\"" } else { "" };
        let head = format!(
            "        <DataArray type=\"{}\" Name=\"{name}\" NumberOfComponents=\"{}\"{dir}",
            type_name(a.stored),
            a.components
        );
        match self.opts.encoding {
            VtuEncoding::Ascii => {
                let _ = writeln!(self.xml, "{head} format=\"ascii\">");
                for row in a.values.chunks(if a.components == 1 { 9 } else { a.components }) {
                    let t: Vec<String> = row
                        .iter()
                        .map(|&v| match a.stored {
                            ScalarType::Float32 => fmt_f32(v),
                            ScalarType::Float64 => fmt_f64(v),
                            _ => format!("{}", v as i64),
                        })
                        .collect();
                    let _ = writeln!(self.xml, "          {}", t.join(" "));
                }
                self.xml.push_str("        </DataArray>\n");
            }
            VtuEncoding::Binary => {
                let (h, d) = self.block(&le_bytes(a));
                // VTK encodes a compressed header and its data as two base64 runs; the uncompressed
                // header and data as one.
                let text = if self.opts.compress {
                    format!("{}{}", STANDARD.encode(h), STANDARD.encode(d))
                } else {
                    STANDARD.encode([h, d].concat())
                };
                let _ =
                    writeln!(self.xml, "{head} format=\"binary\">\n          {text}\n        </DataArray>");
            }
            VtuEncoding::AppendedRaw | VtuEncoding::AppendedBase64 => {
                let offset = self.appended.len();
                let _ = writeln!(self.xml, "{head} format=\"appended\" offset=\"{offset}\"/>");
                let (h, d) = self.block(&le_bytes(a));
                if self.opts.encoding == VtuEncoding::AppendedRaw {
                    self.appended.extend_from_slice(&h);
                    self.appended.extend_from_slice(&d);
                } else {
                    let text = format!("{}{}", STANDARD.encode(h), STANDARD.encode(d));
                    self.appended.extend_from_slice(text.as_bytes());
                }
            }
        }
        Ok(())
    }
}
