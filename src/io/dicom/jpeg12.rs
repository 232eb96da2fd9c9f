//! A sequential-DCT Huffman JPEG decoder (ITU-T T.81 processes 1, 2 and 4: SOF0 / SOF1), used for
//! 12-bit sample precision, which jpeg-decoder (dicom-rs's JPEG adapter) does not support. DICOM
//! "JPEG Extended (Process 2 & 4)" (1.2.840.10008.1.2.4.51) files are usually 12-bit grayscale.
//!
//! Every read is bounds-checked: malformed input is an error. Components are returned as stored (no
//! colour transform); subsampled components are upsampled by replication.

/// Natural (row-major) index of the k-th zig-zag coefficient.
const ZIGZAG: [usize; 64] = [
    0, 1, 8, 16, 9, 2, 3, 10, 17, 24, 32, 25, 18, 11, 4, 5, 12, 19, 26, 33, 40, 48, 41, 34, 27, 20, 13, 6, 7,
    14, 21, 28, 35, 42, 49, 56, 57, 50, 43, 36, 29, 22, 15, 23, 30, 37, 44, 51, 58, 59, 52, 45, 38, 31, 39,
    46, 53, 60, 61, 54, 47, 55, 62, 63,
];

type Res<T> = Result<T, String>;

#[derive(Clone, Default)]
struct Huffman {
    maxcode: [i32; 17],
    valptr: [i32; 17],
    mincode: [i32; 17],
    vals: Vec<u8>,
}

impl Huffman {
    fn new(counts: &[u8; 16], vals: Vec<u8>) -> Res<Self> {
        let total: usize = counts.iter().map(|&c| c as usize).sum();
        if total != vals.len() || total > 256 {
            return Err("bad Huffman table".into());
        }
        let mut h = Huffman { maxcode: [-1; 17], valptr: [0; 17], mincode: [0; 17], vals };
        let (mut code, mut k) = (0i32, 0i32);
        for l in 1..=16 {
            let n = counts[l - 1] as i32;
            if n > 0 {
                h.valptr[l] = k;
                h.mincode[l] = code;
                code += n;
                k += n;
                h.maxcode[l] = code - 1;
            }
            code <<= 1;
        }
        Ok(h)
    }
}

struct Bits<'a> {
    d: &'a [u8],
    pos: usize,
    acc: u32,
    n: u32,
    at_marker: bool,
}

impl Bits<'_> {
    fn fill(&mut self) {
        while self.n <= 24 {
            let b = if self.at_marker {
                0
            } else {
                match (self.d.get(self.pos), self.d.get(self.pos + 1)) {
                    (Some(0xFF), Some(0x00)) => {
                        self.pos += 2;
                        0xFF
                    }
                    (Some(0xFF), _) | (None, _) => {
                        self.at_marker = true;
                        0
                    }
                    (Some(&b), _) => {
                        self.pos += 1;
                        b
                    }
                }
            };
            self.acc |= u32::from(b) << (24 - self.n);
            self.n += 8;
        }
    }

    fn bits(&mut self, k: u32) -> u32 {
        if k == 0 {
            return 0;
        }
        self.fill();
        let v = self.acc >> (32 - k);
        self.acc <<= k;
        self.n -= k;
        v
    }

    fn decode(&mut self, h: &Huffman) -> Res<u8> {
        let mut code = 0i32;
        for l in 1..=16 {
            code = (code << 1) | self.bits(1) as i32;
            if code <= h.maxcode[l] {
                let i = (h.valptr[l] + code - h.mincode[l]) as usize;
                return h.vals.get(i).copied().ok_or_else(|| "bad Huffman code".into());
            }
        }
        Err("bad Huffman code".into())
    }

    /// Receive `s` bits and extend them to a signed value (T.81 F.2.2.1).
    fn receive_extend(&mut self, s: u32) -> Res<i32> {
        if s == 0 {
            return Ok(0);
        }
        if s > 16 {
            return Err(format!("coefficient magnitude category {s} > 16"));
        }
        let v = self.bits(s) as i32;
        Ok(if v < (1 << (s - 1)) { v - (1 << s) + 1 } else { v })
    }

    /// Skip to after the next RSTn marker and reset the bit buffer.
    fn restart(&mut self) -> Res<()> {
        self.acc = 0;
        self.n = 0;
        self.at_marker = false;
        while self.pos + 1 < self.d.len() {
            if self.d[self.pos] == 0xFF && (0xD0..=0xD7).contains(&self.d[self.pos + 1]) {
                self.pos += 2;
                return Ok(());
            }
            self.pos += 1;
        }
        Err("missing restart marker".into())
    }
}

#[derive(Clone)]
struct Component {
    id: u8,
    h: usize,
    v: usize,
    tq: usize,
    /// Blocks across / down in this component's padded plane.
    bw: usize,
    bh: usize,
    plane: Vec<i32>,
    pred: i32,
}

/// A decoded image: samples as stored, pixel-interleaved (`rows × columns × components`).
pub(crate) struct Image {
    pub(crate) components: usize,
    pub(crate) samples: Vec<u16>,
}

/// What the first SOF marker of a JPEG stream declares: (marker, precision, rows, columns, components).
pub(crate) fn sof_info(d: &[u8]) -> Option<(u8, u8, usize, usize, usize)> {
    let mut pos = 2;
    while pos + 4 < d.len() {
        if d[pos] != 0xFF {
            return None;
        }
        let m = d[pos + 1];
        if m == 0xFF {
            pos += 1;
            continue;
        }
        let len = u16::from_be_bytes([d[pos + 2], d[pos + 3]]) as usize;
        if (0xC0..=0xCF).contains(&m) && !matches!(m, 0xC4 | 0xC8 | 0xCC) {
            let s = d.get(pos + 4..pos + 10)?;
            let rows = u16::from_be_bytes([s[1], s[2]]) as usize;
            let columns = u16::from_be_bytes([s[3], s[4]]) as usize;
            return Some((m, s[0], rows, columns, s[5] as usize));
        }
        pos += 2 + len;
    }
    None
}

/// The sample precision of a sequential Huffman (SOF0 / SOF1) stream.
pub(crate) fn sof_precision(d: &[u8]) -> Option<u8> {
    sof_info(d).filter(|i| matches!(i.0, 0xC0 | 0xC1)).map(|i| i.1)
}

fn idct_table() -> [[f32; 8]; 8] {
    let mut t = [[0f32; 8]; 8];
    for (x, row) in t.iter_mut().enumerate() {
        for (u, c) in row.iter_mut().enumerate() {
            let cu = if u == 0 { std::f64::consts::FRAC_1_SQRT_2 } else { 1.0 };
            *c = (cu * ((2 * x + 1) as f64 * u as f64 * std::f64::consts::PI / 16.0).cos() / 2.0) as f32;
        }
    }
    t
}

/// Inverse DCT of one dequantised block (natural order) into `out` (level shifted, clamped).
fn idct(coef: &[f32; 64], t: &[[f32; 8]; 8], shift: i32, max: i32, out: &mut [i32; 64]) {
    let mut tmp = [0f32; 64];
    for y in 0..8 {
        for u in 0..8 {
            let mut s = 0.0;
            for v in 0..8 {
                s += t[y][v] * coef[v * 8 + u];
            }
            tmp[y * 8 + u] = s;
        }
    }
    for y in 0..8 {
        for x in 0..8 {
            let mut s = 0.0;
            for u in 0..8 {
                s += t[x][u] * tmp[y * 8 + u];
            }
            out[y * 8 + x] = ((s.round() as i32) + shift).clamp(0, max);
        }
    }
}

/// Decode a sequential-DCT Huffman JPEG stream (SOF0/SOF1, 8 or 12 bits) whose frame must be
/// `rows × columns` (checked before anything is allocated).
pub(crate) fn decode(d: &[u8], rows: usize, columns: usize) -> Res<Image> {
    if d.get(0..2) != Some(&[0xFF, 0xD8]) {
        return Err("no JPEG SOI marker".into());
    }
    let mut qt = [[0u16; 64]; 4];
    let mut dc: [Huffman; 4] = Default::default();
    let mut ac: [Huffman; 4] = Default::default();
    let mut comps: Vec<Component> = Vec::new();
    let (mut width, mut height, mut precision) = (0usize, 0usize, 8u8);
    let (mut hmax, mut vmax) = (1usize, 1usize);
    let mut restart_interval = 0usize;
    let table = idct_table();
    let mut pos = 2;
    let seg = |pos: usize| -> Res<&[u8]> {
        let len = d.get(pos + 2..pos + 4).ok_or("truncated marker segment")?;
        let len = u16::from_be_bytes([len[0], len[1]]) as usize;
        if len < 2 {
            return Err("bad marker segment length".into());
        }
        d.get(pos + 4..pos + 2 + len).ok_or_else(|| "truncated marker segment".into())
    };
    loop {
        // Find the next marker.
        while d.get(pos) == Some(&0xFF) && d.get(pos + 1) == Some(&0xFF) {
            pos += 1;
        }
        let (Some(&0xFF), Some(&m)) = (d.get(pos), d.get(pos + 1)) else {
            return Err(format!("expected a marker at offset {pos}"));
        };
        match m {
            0xD9 => break,
            0xD0..=0xD7 | 0x01 => pos += 2,
            0xC0 | 0xC1 => {
                let s = seg(pos)?;
                if s.len() < 6 {
                    return Err("short SOF".into());
                }
                precision = s[0];
                if precision != 8 && precision != 12 {
                    return Err(format!("sample precision {precision}"));
                }
                height = u16::from_be_bytes([s[1], s[2]]) as usize;
                width = u16::from_be_bytes([s[3], s[4]]) as usize;
                let nf = s[5] as usize;
                if (height, width) != (rows, columns) {
                    return Err(format!(
                        "JPEG frame is {width} × {height} but the header says {columns} × {rows}"
                    ));
                }
                if !comps.is_empty() || !(1..=4).contains(&nf) || s.len() < 6 + 3 * nf {
                    return Err("bad SOF".into());
                }
                for c in 0..nf {
                    let b = &s[6 + 3 * c..9 + 3 * c];
                    let (h, v) = ((b[1] >> 4) as usize, (b[1] & 15) as usize);
                    if !(1..=4).contains(&h) || !(1..=4).contains(&v) || b[2] > 3 {
                        return Err("bad SOF component".into());
                    }
                    comps.push(Component {
                        id: b[0],
                        h,
                        v,
                        tq: b[2] as usize,
                        bw: 0,
                        bh: 0,
                        plane: Vec::new(),
                        pred: 0,
                    });
                }
                hmax = comps.iter().map(|c| c.h).max().unwrap_or(1);
                vmax = comps.iter().map(|c| c.v).max().unwrap_or(1);
                let (mcux, mcuy) = (width.div_ceil(8 * hmax), height.div_ceil(8 * vmax));
                for c in &mut comps {
                    c.bw = mcux * c.h;
                    c.bh = mcuy * c.v;
                    c.plane = vec![0; c.bw * 8 * c.bh * 8];
                }
                pos += 2 + 2 + s.len();
            }
            0xC2 | 0xC3 | 0xC5..=0xC7 | 0xC9..=0xCB | 0xCD..=0xCF => {
                return Err(format!("JPEG process with SOF marker FF{m:02X} is not supported here"))
            }
            0xC4 => {
                let s = seg(pos)?;
                let mut i = 0;
                while i < s.len() {
                    let tc_th = s[i];
                    let counts: [u8; 16] =
                        s.get(i + 1..i + 17).ok_or("short DHT")?.try_into().map_err(|_| "short DHT")?;
                    let n: usize = counts.iter().map(|&c| c as usize).sum();
                    let vals = s.get(i + 17..i + 17 + n).ok_or("short DHT")?.to_vec();
                    let h = Huffman::new(&counts, vals)?;
                    let th = (tc_th & 15) as usize;
                    if th > 3 {
                        return Err("bad DHT table id".into());
                    }
                    if tc_th >> 4 == 0 {
                        dc[th] = h;
                    } else {
                        ac[th] = h;
                    }
                    i += 17 + n;
                }
                pos += 4 + s.len();
            }
            0xDB => {
                let s = seg(pos)?;
                let mut i = 0;
                while i < s.len() {
                    let (pq, tq) = ((s[i] >> 4) as usize, (s[i] & 15) as usize);
                    if tq > 3 {
                        return Err("bad DQT table id".into());
                    }
                    let size = if pq == 0 { 64 } else { 128 };
                    let t = s.get(i + 1..i + 1 + size).ok_or("short DQT")?;
                    for k in 0..64 {
                        qt[tq][k] = if pq == 0 {
                            u16::from(t[k])
                        } else {
                            u16::from_be_bytes([t[2 * k], t[2 * k + 1]])
                        };
                    }
                    i += 1 + size;
                }
                pos += 4 + s.len();
            }
            0xDD => {
                let s = seg(pos)?;
                restart_interval =
                    u16::from_be_bytes([*s.first().ok_or("short DRI")?, *s.get(1).ok_or("short DRI")?])
                        as usize;
                pos += 4 + s.len();
            }
            0xDA => {
                let s = seg(pos)?;
                if comps.is_empty() {
                    return Err("SOS before SOF".into());
                }
                let ns = *s.first().ok_or("short SOS")? as usize;
                let mut scan = Vec::new();
                for k in 0..ns {
                    let b = s.get(1 + 2 * k..3 + 2 * k).ok_or("short SOS")?;
                    let ci =
                        comps.iter().position(|c| c.id == b[0]).ok_or("SOS names an unknown component")?;
                    scan.push((ci, (b[1] >> 4) as usize & 3, (b[1] & 15) as usize & 3));
                }
                if scan.is_empty() {
                    return Err("empty scan".into());
                }
                pos += 4 + s.len();
                let mut bits = Bits { d, pos, acc: 0, n: 0, at_marker: false };
                for c in &mut comps {
                    c.pred = 0;
                }
                let shift = 1i32 << (precision - 1);
                let max = (1i32 << precision) - 1;
                let (units, per_unit): (usize, Vec<(usize, usize, usize)>) = if scan.len() == 1 {
                    let c = &comps[scan[0].0];
                    let bw = (width * c.h).div_ceil(hmax).div_ceil(8);
                    let bh = (height * c.v).div_ceil(vmax).div_ceil(8);
                    (bw * bh, vec![(scan[0].0, bw, bh)])
                } else {
                    (
                        width.div_ceil(8 * hmax) * height.div_ceil(8 * vmax),
                        scan.iter().map(|s| (s.0, 0, 0)).collect(),
                    )
                };
                let mcux = width.div_ceil(8 * hmax);
                let mut coef = [0f32; 64];
                let mut block = [0i32; 64];
                for u in 0..units {
                    if restart_interval > 0 && u > 0 && u % restart_interval == 0 {
                        bits.restart()?;
                        for c in &mut comps {
                            c.pred = 0;
                        }
                    }
                    for (si, &(ci, bw, _)) in per_unit.iter().enumerate() {
                        let (_, td, ta) = scan[si];
                        let (h, v) = if scan.len() == 1 { (1, 1) } else { (comps[ci].h, comps[ci].v) };
                        for by in 0..v {
                            for bx in 0..h {
                                // Block position in the component's block grid.
                                let (gx, gy) = if scan.len() == 1 {
                                    (u % bw, u / bw)
                                } else {
                                    ((u % mcux) * h + bx, (u / mcux) * v + by)
                                };
                                coef.fill(0.0);
                                let q = &qt[comps[ci].tq];
                                let t = bits.decode(&dc[td])? as u32;
                                let diff = bits.receive_extend(t)?;
                                comps[ci].pred = comps[ci].pred.wrapping_add(diff);
                                coef[0] = comps[ci].pred as f32 * f32::from(q[0]);
                                let mut k = 1;
                                while k < 64 {
                                    let rs = bits.decode(&ac[ta])?;
                                    let (r, s) = ((rs >> 4) as usize, u32::from(rs & 15));
                                    if s == 0 {
                                        if r == 15 {
                                            k += 16;
                                            continue;
                                        }
                                        break;
                                    }
                                    k += r;
                                    if k > 63 {
                                        return Err("AC coefficient index past 63".into());
                                    }
                                    coef[ZIGZAG[k]] = bits.receive_extend(s)? as f32 * f32::from(q[k]);
                                    k += 1;
                                }
                                idct(&coef, &table, shift, max, &mut block);
                                let c = &mut comps[ci];
                                if gx < c.bw && gy < c.bh {
                                    let stride = c.bw * 8;
                                    for y in 0..8 {
                                        let row = (gy * 8 + y) * stride + gx * 8;
                                        c.plane[row..row + 8].copy_from_slice(&block[y * 8..y * 8 + 8]);
                                    }
                                }
                            }
                        }
                    }
                }
                // Continue at the marker that ends the scan.
                pos = bits.pos;
                while pos + 1 < d.len()
                    && !(d[pos] == 0xFF && d[pos + 1] != 0 && !(0xD0..=0xD7).contains(&d[pos + 1]))
                {
                    pos += 1;
                }
            }
            _ => {
                let s = seg(pos)?;
                pos += 4 + s.len();
            }
        }
    }
    if comps.is_empty() {
        return Err("no SOF marker".into());
    }
    let nc = comps.len();
    let mut samples = vec![0u16; width * height * nc];
    for (ci, c) in comps.iter().enumerate() {
        let stride = c.bw * 8;
        for y in 0..height {
            let sy = y * c.v / vmax;
            for x in 0..width {
                let sx = x * c.h / hmax;
                samples[(y * width + x) * nc + ci] = c.plane[sy * stride + sx] as u16;
            }
        }
    }
    Ok(Image { components: nc, samples })
}
