//! CalculiX results: the nodal displacements of the last increment in the ASCII `.frd` file, and the
//! increments of the `.sta` file.
//!
//! `.frd` (CalculiX's CGX format, "short" records): each result block starts with a `100CL` line
//! whose third field is the step time, then ` -4  DISP` names the block, ` -5` lines its components,
//! ` -1` lines hold one node each — the node label in columns 4–13 and the values in 12-column fields
//! (`E12.5`, whose exponent letter Fortran drops for three-digit exponents: `1.00000-100`) — and
//! ` -3` ends it. CalculiX writes a block per increment; the last `DISP` block is the result.

use super::FeError;

/// The displacements of the last increment.
#[derive(Debug, Clone, PartialEq)]
pub struct FrdDisplacements {
    /// Step time of the block (1 at the end of a converged step with period 1).
    pub time: f64,
    /// Displacement (mm) per node label − 1; nodes absent from the block stay 0.
    pub displacement: Vec<[f64; 3]>,
}

/// A Fortran real: `1.5E-01`, `-2.0e+00`, or `1.00000-100` (exponent letter dropped).
pub fn parse_fortran_real(t: &str) -> Option<f64> {
    let t = t.trim();
    if let Ok(v) = t.parse::<f64>() {
        return Some(v);
    }
    let cut =
        t.char_indices().skip(1).find(|&(i, c)| (c == '-' || c == '+') && !t[..i].ends_with(['e', 'E']))?.0;
    format!("{}E{}", &t[..cut], &t[cut..]).parse().ok()
}

/// Read the last `DISP` block of an `.frd` text for a mesh of `n_nodes` nodes (labels 1..n); `file`
/// labels errors.
pub fn read_frd_displacements(text: &str, file: &str, n_nodes: usize) -> Result<FrdDisplacements, FeError> {
    let err = |line: usize, msg: String| FeError::Results { file: file.to_string(), line, msg };
    let mut time = f64::NAN;
    let mut block_time = f64::NAN;
    let mut current: Option<Vec<[f64; 3]>> = None;
    let mut last: Option<(f64, Vec<[f64; 3]>)> = None;
    for (i, line) in text.lines().enumerate() {
        let ln = i + 1;
        let t = line.trim_start();
        if t.starts_with("100CL") {
            let f: Vec<&str> = t.split_whitespace().collect();
            time = f
                .get(2)
                .and_then(|v| parse_fortran_real(v))
                .ok_or_else(|| err(ln, "100CL line without a time".into()))?;
        } else if t.starts_with("-4") {
            if t.split_whitespace().nth(1) == Some("DISP") {
                current = Some(vec![[0.0; 3]; n_nodes]);
                block_time = time;
            }
        } else if t.starts_with("-3") {
            if let Some(d) = current.take() {
                last = Some((block_time, d));
            }
        } else if let (Some(d), true) = (current.as_mut(), line.starts_with(" -1")) {
            let field = |a: usize, b: usize| line.get(a..b.min(line.len())).unwrap_or("");
            let label: usize = field(3, 13)
                .trim()
                .parse()
                .map_err(|_| err(ln, format!("node label '{}' is not an integer", field(3, 13).trim())))?;
            if label == 0 || label > n_nodes {
                return Err(err(ln, format!("node {label} is not in the mesh of {n_nodes} nodes")));
            }
            for (k, v) in d[label - 1].iter_mut().enumerate() {
                let s = field(13 + 12 * k, 25 + 12 * k);
                *v = parse_fortran_real(s)
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| err(ln, format!("displacement '{}' is not a number", s.trim())))?;
            }
        }
    }
    let (time, displacement) = last.ok_or_else(|| err(0, "no complete DISP block".into()))?;
    Ok(FrdDisplacements { time, displacement })
}

/// The increments of a `.sta` file: (number of converged increments, total time reached).
pub fn read_sta(text: &str) -> (usize, f64) {
    let mut count = 0;
    let mut time = 0.0;
    for line in text.lines() {
        let f: Vec<&str> = line.split_whitespace().collect();
        // STEP INC ATT ITRS TOT-TIME STEP-TIME INC-TIME; the ATT column ends in U for a cut-back.
        if f.len() >= 7
            && f[0].parse::<u32>().is_ok()
            && f[1].parse::<u32>().is_ok()
            && f[2].parse::<u32>().is_ok()
        {
            if let Some(t) = parse_fortran_real(f[4]) {
                count += 1;
                time = t;
            }
        }
    }
    (count, time)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_the_last_block_and_fortran_exponents() {
        let text = "    1PSTEP                         1           1           1\n\
  100CL  101 1.00000E-01         2                     0    1           1\n \
-4  DISP        4    1\n -5  D1          1    2    1    0\n \
-1         1 1.00000E-01 0.00000E+00 0.00000E+00\n -1         2 2.00000E-01 0.00000E+00 0.00000E+00\n -3\n\
  100CL  102 1.00000E+00         2                     0    2           1\n \
-4  DISP        4    1\n -1         2-1.50000E+00 2.50000-100 3.00000E+00\n -3\n \
-4  STRESS      6    1\n -1         1 9.00000E+00 9.00000E+00 9.00000E+00\n -3\n";
        let r = read_frd_displacements(text, "t.frd", 2).unwrap();
        assert_eq!(r.time, 1.0);
        assert_eq!(r.displacement, vec![[0.0; 3], [-1.5, 2.5e-100, 3.0]]);
        assert!(read_frd_displacements(text, "t.frd", 1).is_err());
        assert_eq!(parse_fortran_real("-1.00000-100"), Some(-1e-100));
        assert_eq!(parse_fortran_real("x"), None);
        let sta = "SUMMARY OF JOB INFORMATION\n  STEP      INC     ATT  ITRS     TOT TIME     STEP TIME      INC TIME\n\
     1          1     1     6  0.100000E+00  0.100000E+00  0.100000E+00\n\
     1          2     1     2  0.100000E+01  0.100000E+01  0.900000E+00\n";
        assert_eq!(read_sta(sta), (2, 1.0));
    }
}
