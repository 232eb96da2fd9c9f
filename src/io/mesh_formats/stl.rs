//! Binary STL (the format of an Encapsulated STL DICOM object, PS3.3 A.85): an 80-byte header, a
//! triangle count, then per triangle its unit normal and three vertices as little-endian f32.

use crate::mesh::surface::Triangle;

/// Bytes of a binary STL file of `triangles` (`header` is cut or padded to 80 bytes).
pub fn stl_binary(triangles: &[Triangle], header: &str) -> Vec<u8> {
    let mut out = Vec::with_capacity(84 + 50 * triangles.len());
    let mut head = [0u8; 80];
    let h = header.as_bytes();
    head[..h.len().min(80)].copy_from_slice(&h[..h.len().min(80)]);
    out.extend_from_slice(&head);
    out.extend_from_slice(&(triangles.len() as u32).to_le_bytes());
    for t in triangles {
        let (u, v) = ([0, 1, 2].map(|r| t[1][r] - t[0][r]), [0, 1, 2].map(|r| t[2][r] - t[0][r]));
        let n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]];
        let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
        let n = if len > 0.0 { n.map(|x| x / len) } else { [0.0; 3] };
        for x in n.iter().chain(t.iter().flatten()) {
            out.extend_from_slice(&(*x as f32).to_le_bytes());
        }
        out.extend_from_slice(&[0, 0]);
    }
    out
}

/// The triangles of a binary STL file (for checks), or `None` when its length does not match its count.
pub fn read_stl_binary(bytes: &[u8]) -> Option<Vec<[[f32; 3]; 3]>> {
    let n = u32::from_le_bytes(bytes.get(80..84)?.try_into().ok()?) as usize;
    if bytes.len() != 84 + 50 * n {
        return None;
    }
    let f = |o: usize| f32::from_le_bytes(bytes[o..o + 4].try_into().unwrap_or([0; 4]));
    Some(
        (0..n)
            .map(|i| {
                let o = 84 + 50 * i + 12;
                [0, 1, 2].map(|v| [0, 1, 2].map(|r| f(o + 12 * v + 4 * r)))
            })
            .collect(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_triangle_round_trips_with_its_unit_normal() {
        let t = [[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 3.0, 0.0]];
        let bytes = stl_binary(&[t], "atlasmorph");
        assert_eq!(bytes.len(), 84 + 50);
        assert_eq!(&bytes[..10], b"atlasmorph");
        let normal_z = f32::from_le_bytes(bytes[92..96].try_into().unwrap());
        assert_eq!(normal_z, 1.0);
        let back = read_stl_binary(&bytes).unwrap();
        assert_eq!(back, vec![[[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 3.0, 0.0]]]);
        assert!(read_stl_binary(&bytes[..100]).is_none());
    }
}
