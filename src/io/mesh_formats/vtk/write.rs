//! Writing VTK legacy files.

use super::{encode_name, NumKind, VtkEncoding, VtkType, I32};
use crate::io::mesh_formats::text::{fmt_f32, fmt_f64};
use crate::io::mesh_formats::{check_value, check_writable, sets_to_arrays, MeshFormatError};
use crate::mesh::{DataArray, Mesh, Polylines};

/// The bytes of a legacy `UNSTRUCTURED_GRID` file.
pub(super) fn grid_bytes(mesh: &Mesh, enc: VtkEncoding, name: &str) -> Result<Vec<u8>, MeshFormatError> {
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

/// The bytes of a legacy `POLYDATA` file.
pub(super) fn polylines_bytes(
    lines: &Polylines,
    enc: VtkEncoding,
    name: &str,
) -> Result<Vec<u8>, MeshFormatError> {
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
