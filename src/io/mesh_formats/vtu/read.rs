//! Parsing `.vtu` files: a small element tree from quick-xml, then the arrays it points to.

use std::io::Read;

use base64::engine::general_purpose::{GeneralPurpose, GeneralPurposeConfig};
use base64::engine::DecodePaddingMode;
use base64::Engine;

use super::xml_type;
use crate::io::mesh_formats::text::{clip, parse_real};
use crate::io::mesh_formats::vtk::{cells_from_vtk, keep_cells, NumKind, VtkType};
use crate::io::mesh_formats::xml::{parse_tree, Node};
use crate::io::mesh_formats::{arrays_to_sets, Location, MeshFormatError, ReadOptions};
use crate::mesh::{DataArray, Mesh};

/// Lenient base64: padding optional, as different writers differ.
const B64: GeneralPurpose = GeneralPurpose::new(
    &base64::alphabet::STANDARD,
    GeneralPurposeConfig::new().with_decode_padding_mode(DecodePaddingMode::Indifferent),
);

/// Where appended data is and how it is encoded.
struct Appended<'a> {
    raw: bool,
    /// The bytes after the `_` marker (for base64: up to `</AppendedData>`).
    data: &'a [u8],
    /// File offset of `data`.
    start: u64,
}

struct Ctx<'a> {
    file: &'a str,
    little: bool,
    header64: bool,
    compressed: bool,
    appended: Option<Appended<'a>>,
    /// Sorted offsets of appended arrays, to find where each base64 run ends.
    offsets: Vec<usize>,
}

impl Ctx<'_> {
    fn err(&self, pos: u64, msg: impl Into<String>) -> MeshFormatError {
        MeshFormatError::malformed(self.file, Location::Byte(pos), msg)
    }
}

pub(super) fn read(bytes: &[u8], file: &str, opts: &ReadOptions) -> Result<Mesh, MeshFormatError> {
    let (xml_end, appended) = find_appended(bytes, file)?;
    let root = parse_tree(&bytes[..xml_end], xml_end < bytes.len(), file)?;
    let bad = |pos: u64, msg: String| MeshFormatError::malformed(file, Location::Byte(pos), msg);
    if root.name != "VTKFile" {
        return Err(bad(root.pos, format!("root element is <{}>, expected <VTKFile>", clip(&root.name))));
    }
    match root.attr("type") {
        Some("UnstructuredGrid") => {}
        other => {
            return Err(MeshFormatError::unsupported(
                file,
                Location::Byte(root.pos),
                format!("VTKFile type {:?}; only UnstructuredGrid is read as a mesh", other.unwrap_or("")),
            ))
        }
    }
    let little = match root.attr("byte_order").unwrap_or("LittleEndian") {
        "LittleEndian" => true,
        "BigEndian" => false,
        o => return Err(bad(root.pos, format!("byte_order '{}'", clip(o)))),
    };
    let header64 = match root.attr("header_type").unwrap_or("UInt32") {
        "UInt32" => false,
        "UInt64" => true,
        o => return Err(bad(root.pos, format!("header_type '{}' (UInt32 or UInt64)", clip(o)))),
    };
    let compressed = match root.attr("compressor") {
        None | Some("") => false,
        Some("vtkZLibDataCompressor") => true,
        Some(o) => {
            return Err(MeshFormatError::unsupported(
                file,
                Location::Byte(root.pos),
                format!("compressor '{}' (only vtkZLibDataCompressor)", clip(o)),
            ))
        }
    };
    let grid = root
        .child("UnstructuredGrid")
        .ok_or_else(|| bad(root.pos, "no <UnstructuredGrid> element".into()))?;
    let pieces: Vec<&Node> = grid.children.iter().filter(|c| c.name == "Piece").collect();
    let piece = match pieces.as_slice() {
        [p] => *p,
        [] => return Err(bad(grid.pos, "no <Piece> element".into())),
        [_, p, ..] => {
            return Err(MeshFormatError::unsupported(file, Location::Byte(p.pos), "more than one Piece"))
        }
    };
    let mut offsets = Vec::new();
    collect_offsets(&root, &mut offsets);
    offsets.sort_unstable();
    let ctx = Ctx { file, little, header64, compressed, appended, offsets };

    let limit = bytes.len().saturating_mul(1100).max(1 << 20);
    let count = |k: &str| -> Result<usize, MeshFormatError> {
        let v = piece.attr(k).ok_or_else(|| bad(piece.pos, format!("Piece has no {k}")))?;
        match v.trim().parse::<usize>() {
            Ok(n) if n <= limit => Ok(n),
            _ => Err(bad(piece.pos, format!("Piece {k}=\"{}\" is not a plausible count", clip(v)))),
        }
    };
    let n_points = count("NumberOfPoints")?;
    let n_cells = count("NumberOfCells")?;
    opts.check_nodes(file, n_points)?;
    opts.check_cells(file, n_cells)?;

    let pts_node = piece.child("Points").ok_or_else(|| bad(piece.pos, "Piece has no <Points>".into()))?;
    let pts_arr =
        pts_node.child("DataArray").ok_or_else(|| bad(pts_node.pos, "<Points> has no DataArray".into()))?;
    let (coords, _) = read_array(&ctx, pts_arr, n_points, Some(3))?;
    if let Some(i) = coords.iter().position(|v| !v.is_finite()) {
        return Err(ctx.err(pts_arr.pos, format!("point {} has a non-finite coordinate", i / 3)));
    }
    let points: Vec<[f64; 3]> = coords.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();

    let cells_node = piece.child("Cells").ok_or_else(|| bad(piece.pos, "Piece has no <Cells>".into()))?;
    let find = |name: &str| {
        cells_node
            .children
            .iter()
            .find(|c| c.name == "DataArray" && c.attr("Name") == Some(name))
            .ok_or_else(|| bad(cells_node.pos, format!("<Cells> has no DataArray Name=\"{name}\"")))
    };
    if let Some(f) = cells_node.children.iter().find(|c| c.attr("Name") == Some("faces")) {
        return Err(MeshFormatError::unsupported(file, Location::Byte(f.pos), "polyhedron cells (faces)"));
    }
    let types_node = find("types")?;
    let (types, _) = read_array(&ctx, types_node, n_cells, Some(1))?;
    let offs_node = find("offsets")?;
    let (ends, _) = read_array(&ctx, offs_node, n_cells, Some(1))?;
    let mut offsets = Vec::with_capacity(n_cells + 1);
    offsets.push(0usize);
    for (i, &e) in ends.iter().enumerate() {
        if e < offsets[i] as f64 || e > limit as f64 {
            return Err(ctx.err(offs_node.pos, format!("offset {i} ({e}) is smaller than the one before")));
        }
        offsets.push(e as usize);
    }
    let conn_node = find("connectivity")?;
    let n_conn = offsets[n_cells];
    let (conn, _) = read_array(&ctx, conn_node, n_conn, Some(1))?;
    if let Some(bad_i) = conn.iter().position(|&v| v < 0.0 || v >= n_points as f64) {
        return Err(ctx.err(
            conn_node.pos,
            format!("connectivity entry {bad_i} is node {}, the file has {n_points} points", conn[bad_i]),
        ));
    }
    let conn: Vec<u32> = conn.iter().map(|&v| v as u32).collect();
    let types_u8: Vec<u8> =
        types.iter().map(|&t| if (0.0..=255.0).contains(&t) { t as u8 } else { 0 }).collect();
    let (cells, keep) = cells_from_vtk(
        file,
        n_points,
        &types_u8,
        &offsets,
        &conn,
        opts,
        Location::Byte(conn_node.pos),
        Location::Byte(types_node.pos),
    )?;
    let mut mesh = Mesh { points, cells, ..Default::default() };
    if let Some(pd) = piece.child("PointData") {
        mesh.point_data = read_section(&ctx, pd, n_points)?;
    }
    if let Some(cd) = piece.child("CellData") {
        mesh.cell_data = keep_cells(read_section(&ctx, cd, n_cells)?, &keep);
    }
    arrays_to_sets(&mut mesh);
    mesh.validate().map_err(|e| MeshFormatError::malformed(file, Location::Whole, e.to_string()))?;
    Ok(mesh)
}

fn collect_offsets(n: &Node, out: &mut Vec<usize>) {
    if n.name == "DataArray" && n.attr("format") == Some("appended") {
        if let Some(o) = n.attr("offset").and_then(|o| o.trim().parse().ok()) {
            out.push(o);
        }
    }
    for c in &n.children {
        collect_offsets(c, out);
    }
}

/// Where the XML part ends (the `<AppendedData` tag, or the end) and the appended block.
fn find_appended<'a>(bytes: &'a [u8], file: &str) -> Result<(usize, Option<Appended<'a>>), MeshFormatError> {
    let tag = b"<AppendedData";
    let Some(start) = bytes.windows(tag.len()).position(|w| w == tag) else {
        return Ok((bytes.len(), None));
    };
    let err = |at: usize, m: &str| MeshFormatError::malformed(file, Location::Byte(at as u64), m);
    let close = bytes[start..]
        .iter()
        .position(|&b| b == b'>')
        .ok_or_else(|| err(start, "unterminated <AppendedData> tag"))?;
    let head = String::from_utf8_lossy(&bytes[start..start + close]);
    let raw = if head.contains("encoding=\"raw\"") || head.contains("encoding='raw'") {
        true
    } else if head.contains("encoding=\"base64\"") || head.contains("encoding='base64'") {
        false
    } else {
        return Err(err(start, "<AppendedData> needs encoding=\"raw\" or \"base64\""));
    };
    let mut p = start + close + 1;
    while bytes.get(p).is_some_and(|b| b.is_ascii_whitespace()) {
        p += 1;
    }
    if bytes.get(p) != Some(&b'_') {
        return Err(err(p, "appended data must start with '_'"));
    }
    p += 1;
    let data = if raw {
        &bytes[p..]
    } else {
        let end = bytes[p..].iter().position(|&b| b == b'<').map_or(bytes.len(), |e| p + e);
        &bytes[p..end]
    };
    Ok((start, Some(Appended { raw, data, start: p as u64 })))
}

/// The arrays of a `PointData` / `CellData` element, each with `n` tuples.
fn read_section(ctx: &Ctx, sec: &Node, n: usize) -> Result<Vec<DataArray>, MeshFormatError> {
    let normals = sec.attr("Normals");
    let mut out: Vec<DataArray> = Vec::new();
    for a in sec.children.iter().filter(|c| c.name == "DataArray") {
        let name = a.attr("Name").ok_or_else(|| ctx.err(a.pos, "DataArray without Name"))?.to_string();
        if out.iter().any(|b| b.name == name) {
            return Err(ctx.err(a.pos, format!("a second array named '{}'", clip(&name))));
        }
        let (values, ty) = read_array(ctx, a, n, None)?;
        let components = values.len().checked_div(n).unwrap_or(1).max(1);
        let is_direction = a.attr("AtlasmorphDirection") == Some("1") || normals == Some(name.as_str());
        out.push(DataArray { name, components, values, stored: ty.stored(), is_direction });
    }
    Ok(out)
}

/// The values of one `DataArray` with `n` tuples (components from the attribute unless `comps` forces
/// them), and its type.
fn read_array(
    ctx: &Ctx,
    a: &Node,
    n: usize,
    comps: Option<usize>,
) -> Result<(Vec<f64>, VtkType), MeshFormatError> {
    let tname = a.attr("type").ok_or_else(|| ctx.err(a.pos, "DataArray without type"))?;
    let ty =
        xml_type(tname).ok_or_else(|| ctx.err(a.pos, format!("unknown DataArray type '{}'", clip(tname))))?;
    let c_attr = match a.attr("NumberOfComponents") {
        None => 1,
        Some(s) => match s.trim().parse::<usize>() {
            Ok(c @ 1..=65536) => c,
            _ => return Err(ctx.err(a.pos, format!("NumberOfComponents=\"{}\"", clip(s)))),
        },
    };
    let c = comps.unwrap_or(c_attr);
    if c != c_attr {
        return Err(ctx.err(a.pos, format!("{c_attr} components where {c} are required")));
    }
    let total = n.checked_mul(c).ok_or_else(|| ctx.err(a.pos, "array size overflows"))?;
    let name = a.attr("Name").unwrap_or("Points");
    let format = a.attr("format").unwrap_or("ascii");
    let values = match format {
        "ascii" => ascii_values(ctx, a, total, ty, name)?,
        "binary" => {
            let text: Vec<u8> = a.text.bytes().filter(|b| !b.is_ascii_whitespace()).collect();
            let raw = decode_b64_array(ctx, &text, total.saturating_mul(ty.size))
                .map_err(|m| ctx.err(a.pos, format!("'{name}': {m}")))?;
            binary_values(ctx, &raw, total, ty)
        }
        "appended" => {
            let app = ctx
                .appended
                .as_ref()
                .ok_or_else(|| ctx.err(a.pos, "format=\"appended\" but no AppendedData"))?;
            let off: usize = a
                .attr("offset")
                .and_then(|o| o.trim().parse().ok())
                .ok_or_else(|| ctx.err(a.pos, format!("'{name}': appended array without a valid offset")))?;
            if off > app.data.len() {
                return Err(ctx.err(a.pos, format!("'{name}': offset {off} is beyond the appended data")));
            }
            let at = app.start + off as u64;
            let raw = if app.raw {
                decode_raw_array(ctx, &app.data[off..], total.saturating_mul(ty.size))
            } else {
                let end =
                    ctx.offsets.iter().find(|&&o| o > off).map_or(app.data.len(), |&o| o.min(app.data.len()));
                let text: Vec<u8> =
                    app.data[off..end].iter().copied().filter(|b| !b.is_ascii_whitespace()).collect();
                decode_b64_array(ctx, &text, total.saturating_mul(ty.size))
            }
            .map_err(|m| ctx.err(at, format!("'{name}': {m}")))?;
            binary_values(ctx, &raw, total, ty)
        }
        o => return Err(ctx.err(a.pos, format!("'{name}': unknown format '{}'", clip(o)))),
    };
    Ok((values, ty))
}

fn ascii_values(
    ctx: &Ctx,
    a: &Node,
    total: usize,
    ty: VtkType,
    name: &str,
) -> Result<Vec<f64>, MeshFormatError> {
    let (lo, hi) = ty.range();
    let mut out = Vec::with_capacity(total.min(a.text.len() / 2 + 1));
    for (i, t) in a.text.split_ascii_whitespace().enumerate() {
        if i >= total {
            return Err(ctx.err(a.pos, format!("'{name}' has more than the {total} values expected")));
        }
        let v = if ty.kind == NumKind::Float {
            parse_real(t).map(|v| if ty.size == 4 { f64::from(v as f32) } else { v })
        } else {
            t.parse::<i64>().ok().map(|v| v as f64).filter(|v| (lo..=hi).contains(v))
        };
        let v = v.ok_or_else(|| {
            ctx.err(a.pos, format!("'{name}' value {i}: '{}' is not a valid {}", clip(t), ty.name))
        })?;
        out.push(v);
    }
    if out.len() != total {
        return Err(ctx.err(a.pos, format!("'{name}' has {} values, expected {total}", out.len())));
    }
    Ok(out)
}

fn binary_values(ctx: &Ctx, raw: &[u8], total: usize, ty: VtkType) -> Vec<f64> {
    raw.chunks_exact(ty.size.max(1)).take(total).map(|b| decode(b, ty, ctx.little)).collect()
}

fn decode(b: &[u8], ty: VtkType, little: bool) -> f64 {
    let mut a = [0u8; 8];
    a[..b.len()].copy_from_slice(b);
    if !little {
        a[..b.len()].reverse();
    }
    match (ty.kind, ty.size) {
        (NumKind::Signed, 1) => f64::from(a[0] as i8),
        (_, 1) => f64::from(a[0]),
        (NumKind::Unsigned, 2) => f64::from(u16::from_le_bytes([a[0], a[1]])),
        (NumKind::Signed, 2) => f64::from(i16::from_le_bytes([a[0], a[1]])),
        (NumKind::Unsigned, 4) => f64::from(u32::from_le_bytes([a[0], a[1], a[2], a[3]])),
        (NumKind::Signed, 4) => f64::from(i32::from_le_bytes([a[0], a[1], a[2], a[3]])),
        (NumKind::Float, 4) => f64::from(f32::from_le_bytes([a[0], a[1], a[2], a[3]])),
        (NumKind::Unsigned, _) => u64::from_le_bytes(a) as f64,
        (NumKind::Signed, _) => i64::from_le_bytes(a) as f64,
        _ => f64::from_le_bytes(a),
    }
}

impl Ctx<'_> {
    fn hs(&self) -> usize {
        if self.header64 {
            8
        } else {
            4
        }
    }

    /// Header word `i` of `h`.
    fn word(&self, h: &[u8], i: usize) -> Result<usize, String> {
        let hs = self.hs();
        let b = h.get(i * hs..(i + 1) * hs).ok_or("header cut short")?;
        let mut a = [0u8; 8];
        a[..hs].copy_from_slice(b);
        if !self.little {
            a[..hs].reverse();
        }
        usize::try_from(u64::from_le_bytes(a)).map_err(|_| "header value too large".to_string())
    }
}

/// The first `n` bytes encoded at the start of `text`, how many characters held them, and whether
/// that run was padded (a separately encoded header).
fn b64_prefix(text: &[u8], n: usize) -> Result<(Vec<u8>, usize, bool), String> {
    let chars = n.div_ceil(3) * 4;
    let run = text.get(..chars).ok_or("base64 data cut short")?;
    let bytes = B64.decode(run).map_err(|e| format!("base64: {e}"))?;
    if bytes.len() < n {
        return Err("base64 header cut short".into());
    }
    Ok((bytes, chars, run.contains(&b'=')))
}

/// Decode an inline or appended-base64 array: header (+ compression header) and data, either one
/// base64 run or header and data encoded separately. Returns exactly `want` bytes.
fn decode_b64_array(ctx: &Ctx, text: &[u8], want: usize) -> Result<Vec<u8>, String> {
    let hs = ctx.hs();
    let header_len = if ctx.compressed {
        let (h, _, _) = b64_prefix(text, hs)?;
        let nb = ctx.word(&h, 0)?;
        if nb > text.len() {
            return Err(format!("{nb} compressed blocks cannot fit"));
        }
        (3 + nb) * hs
    } else {
        hs
    };
    let (h, chars, separate) = b64_prefix(text, header_len)?;
    let body = if separate {
        B64.decode(&text[chars..]).map_err(|e| format!("base64: {e}"))?
    } else {
        let all = B64.decode(text).map_err(|e| format!("base64: {e}"))?;
        all.get(header_len..).ok_or("base64 data cut short")?.to_vec()
    };
    if ctx.compressed {
        inflate(ctx, &h, &body, want)
    } else {
        let n = ctx.word(&h, 0)?;
        if n != want || body.len() < n {
            return Err(format!("holds {n} bytes ({} present), {want} expected", body.len()));
        }
        Ok(body[..n].to_vec())
    }
}

/// Decode a raw appended array starting at `data`.
fn decode_raw_array(ctx: &Ctx, data: &[u8], want: usize) -> Result<Vec<u8>, String> {
    let hs = ctx.hs();
    if ctx.compressed {
        let nb = ctx.word(data, 0)?;
        let hl = nb.checked_add(3).and_then(|x| x.checked_mul(hs)).filter(|&l| l <= data.len());
        let hl = hl.ok_or_else(|| format!("{nb} compressed blocks cannot fit"))?;
        inflate(ctx, &data[..hl], &data[hl..], want)
    } else {
        let n = ctx.word(data, 0)?;
        if n != want {
            return Err(format!("holds {n} bytes, {want} expected"));
        }
        data.get(hs..hs.saturating_add(n))
            .map(<[u8]>::to_vec)
            .ok_or_else(|| format!("file ends inside the array ({n} bytes)"))
    }
}

/// zlib blocks described by header `h` (`nblocks, blocksize, lastsize, csize...`) taken from `body`.
fn inflate(ctx: &Ctx, h: &[u8], body: &[u8], want: usize) -> Result<Vec<u8>, String> {
    let nb = ctx.word(h, 0)?;
    let bs = ctx.word(h, 1)?;
    let last = ctx.word(h, 2)?;
    let total = match nb {
        0 => Some(0),
        _ if last == 0 => nb.checked_mul(bs),
        _ => (nb - 1).checked_mul(bs).and_then(|x| x.checked_add(last)),
    }
    .ok_or("block sizes overflow")?;
    if total != want {
        return Err(format!("compressed blocks hold {total} bytes, {want} expected"));
    }
    // zlib cannot expand more than ~1032:1; a header promising more is lying (and must not allocate).
    if want > body.len().saturating_mul(1100).saturating_add(1 << 16) {
        return Err(format!("{want} bytes cannot come from {} compressed bytes", body.len()));
    }
    let mut out = Vec::with_capacity(want);
    let mut at = 0usize;
    for i in 0..nb {
        let c = ctx.word(h, 3 + i)?;
        let block =
            body.get(at..at.saturating_add(c)).ok_or_else(|| format!("compressed block {i} is cut short"))?;
        at += c;
        let size = if i + 1 == nb && last != 0 { last } else { bs };
        let before = out.len();
        flate2::read::ZlibDecoder::new(block)
            .take(size as u64 + 1)
            .read_to_end(&mut out)
            .map_err(|e| format!("zlib block {i}: {e}"))?;
        if out.len() - before != size {
            return Err(format!("zlib block {i} inflates to {} bytes, {size} expected", out.len() - before));
        }
    }
    Ok(out)
}
