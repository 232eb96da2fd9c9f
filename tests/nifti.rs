//! NIfTI reading and writing, against nibabel's reference values for the edge-case corpus
//! (`../shared/data/nifti-edge-cases/expected.json`), writer round trips, header semantics on
//! synthetic variants, the CLI's `inspect --json`, and property tests of malformed input.

use std::collections::BTreeSet;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use atlasmorph::io::nifti::{
    displacement_to_nii_bytes, looks_like_nifti, read_displacement, read_nifti, read_nifti_bytes,
    read_nifti_header, read_nifti_header_bytes, volume_to_nii_bytes, write_displacement, write_volume,
    NiftiDtype, NiftiError, NiftiHeader,
};
use atlasmorph::io::{ImageSource, LoadedImage};
use atlasmorph::volume::{Geometry, Volume};
use nalgebra::{Matrix3, Matrix4, Rotation3, Vector3};
use proptest::prelude::*;
use serde_json::Value;

// ---------------------------------------------------------------------------------------------
// Helpers

fn data_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/nifti-edge-cases")
}

fn expected() -> &'static Value {
    static E: OnceLock<Value> = OnceLock::new();
    E.get_or_init(|| {
        let text = std::fs::read_to_string(data_dir().join("expected.json")).expect("expected.json");
        serde_json::from_str(&text).expect("expected.json parses")
    })
}

/// A fresh scratch directory for one test.
fn scratch(test: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("nifti-tests").join(test);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Relative tolerance 1e-4, with an absolute floor of 1e-5 for values near zero (the reference
/// affines are rounded to 6 decimals).
fn close(got: f64, want: f64) -> bool {
    (got - want).abs() <= 1e-4 * want.abs() + 1e-5
}

#[track_caller]
fn assert_close(what: &str, got: f64, want: f64) {
    assert!(close(got, want), "{what}: got {got}, nibabel says {want}");
}

#[track_caller]
fn assert_all_close(what: &str, got: &[f64], want: &Value) {
    let want: Vec<f64> = want.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    assert_eq!(got.len(), want.len(), "{what}: length");
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert!(close(*g, *w), "{what}[{i}]: got {g}, nibabel says {w} (all: {got:?} vs {want:?})");
    }
}

#[track_caller]
fn assert_matrix_close(what: &str, got: &Matrix4<f64>, want: &Value) {
    for r in 0..4 {
        let row: Vec<f64> = (0..4).map(|c| got[(r, c)]).collect();
        assert_all_close(&format!("{what} row {r}"), &row, &want[r]);
    }
}

fn int(v: &Value) -> i64 {
    v.as_i64().unwrap()
}

fn ints(v: &Value) -> Vec<i64> {
    v.as_array().unwrap().iter().map(int).collect()
}

fn gunzip(bytes: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    flate2::read::MultiGzDecoder::new(bytes).read_to_end(&mut out).unwrap();
    out
}

fn gzip(bytes: &[u8]) -> Vec<u8> {
    let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    enc.write_all(bytes).unwrap();
    enc.finish().unwrap()
}

/// The uncompressed bytes of an edge-case file.
fn raw_file(name: &str) -> Vec<u8> {
    let bytes = std::fs::read(data_dir().join(name)).unwrap();
    if bytes.starts_with(&[0x1f, 0x8b]) {
        gunzip(&bytes)
    } else {
        bytes
    }
}

/// nibabel's `aff2axcodes` for axis-dominant affines: the world axis each voxel axis points along.
fn axcodes(affine: &Matrix4<f64>) -> String {
    (0..3)
        .map(|c| {
            let col = [affine[(0, c)], affine[(1, c)], affine[(2, c)]];
            let r = (0..3).max_by(|&a, &b| col[a].abs().total_cmp(&col[b].abs())).unwrap();
            let pos = col[r] > 0.0;
            ["LR", "PA", "IS"][r].chars().nth(pos as usize).unwrap()
        })
        .collect()
}

/// The value at a NIfTI index (i, j, k[, t, ...]) of a loaded image.
fn value_at(img: &LoadedImage, index: &[usize]) -> f32 {
    let mut ijk = [0usize; 3];
    for (a, i) in ijk.iter_mut().zip(index) {
        *a = *i;
    }
    // Frame number: the higher indices in Fortran order over shape[3..].
    let (mut frame, mut stride) = (0usize, 1usize);
    for (i, n) in index.iter().zip(&img.shape).skip(3) {
        frame += i * stride;
        stride *= n;
    }
    img.frames[frame].data[ijk]
}

fn rotation(deg_z: f64, deg_x: f64) -> Matrix3<f64> {
    let rz = Rotation3::from_axis_angle(&Vector3::z_axis(), deg_z.to_radians());
    let rx = Rotation3::from_axis_angle(&Vector3::x_axis(), deg_x.to_radians());
    (rx * rz).into_inner()
}

fn rows(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    let mut out = [[0.0; 3]; 3];
    for (r, row) in out.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v = m[(r, c)];
        }
    }
    out
}

#[track_caller]
fn assert_same_geometry(got: &Geometry, want: &Geometry, tol: f64) {
    assert_eq!(got.shape, want.shape);
    let d = (got.affine_lps() - want.affine_lps()).abs().max();
    assert!(d <= tol, "affines differ by {d} mm:\n{}\nvs\n{}", got.affine_lps(), want.affine_lps());
    for a in 0..3 {
        assert!(
            (got.spacing[a] - want.spacing[a]).abs() <= tol,
            "spacing {:?} vs {:?}",
            got.spacing,
            want.spacing
        );
        assert!(
            (got.origin[a] - want.origin[a]).abs() <= tol,
            "origin {:?} vs {:?}",
            got.origin,
            want.origin
        );
    }
}

/// Overwrite `bytes[off..]` with `v`.
fn patch(bytes: &mut [u8], off: usize, v: &[u8]) {
    bytes[off..off + v.len()].copy_from_slice(v);
}

// ---------------------------------------------------------------------------------------------
// Every file of the edge-case corpus against nibabel

const EDGE_FILES: [&str; 11] = [
    "S0_10slices.nii.gz",
    "anatomical.nii",
    "aniso_vox.nii.gz",
    "derived_anatomical_pair.hdr",
    "derived_anatomical_qform_only.nii.gz",
    "example4d.nii.gz",
    "example_nifti2.nii.gz",
    "functional.nii",
    "reoriented_anat_moved.nii",
    "small_64D.nii",
    "standard.nii.gz",
];

#[test]
fn every_file_of_expected_json_is_checked() {
    let listed: BTreeSet<&str> =
        expected()["files"].as_object().unwrap().keys().map(|k| k.as_str()).collect();
    let checked: BTreeSet<&str> = EDGE_FILES.into_iter().collect();
    assert_eq!(listed, checked, "expected.json and EDGE_FILES must list the same files");
}

/// Raw header fields as nibabel's `Header.from_fileobj` reports them.
fn check_header(name: &str, h: &NiftiHeader, e: &Value) {
    assert_eq!(h.magic, e["magic"].as_str().unwrap(), "{name} magic");
    assert_eq!(h.endianness.as_str(), e["endianness"].as_str().unwrap(), "{name} endianness");
    assert_eq!(h.sizeof_hdr as i64, int(&e["sizeof_hdr"]), "{name} sizeof_hdr");
    assert_eq!(h.version, if e["nibabel_class"].as_str().unwrap().starts_with("Nifti2") { 2 } else { 1 });
    assert_close(&format!("{name} vox_offset"), h.vox_offset, e["vox_offset"].as_f64().unwrap());
    assert_eq!(h.dim.to_vec(), ints(&e["dim"]), "{name} dim");
    assert_all_close(&format!("{name} pixdim"), &h.pixdim, &e["pixdim"]);
    assert_eq!(h.datatype as i64, int(&e["datatype_code"]), "{name} datatype");
    assert_eq!(h.bitpix as i64, int(&e["bitpix"]), "{name} bitpix");
    assert_eq!(h.dtype().unwrap().numpy_name(), e["on_disk_dtype"].as_str().unwrap(), "{name} dtype");
    assert_close(&format!("{name} scl_slope"), h.scl_slope, e["scl_slope_raw"].as_f64().unwrap());
    assert_close(&format!("{name} scl_inter"), h.scl_inter, e["scl_inter_raw"].as_f64().unwrap());
    assert_eq!(h.qform_code as i64, int(&e["qform_code"]), "{name} qform_code");
    assert_eq!(h.sform_code as i64, int(&e["sform_code"]), "{name} sform_code");
    assert_all_close(&format!("{name} quatern_bcd"), &h.quatern, &e["quatern_bcd"]);
    assert_all_close(&format!("{name} qoffset"), &h.qoffset, &e["qoffset_xyz"]);
    assert_close(&format!("{name} qfac"), h.qfac(), e["qfac"].as_f64().unwrap());
    assert_all_close(&format!("{name} srow_x"), &h.srow_x, &e["srow_x"]);
    assert_all_close(&format!("{name} srow_y"), &h.srow_y, &e["srow_y"]);
    assert_all_close(&format!("{name} srow_z"), &h.srow_z, &e["srow_z"]);
    assert_eq!(h.xyzt_units as i64, int(&e["xyzt_units"]), "{name} xyzt_units");
    assert_eq!(h.intent_code as i64, int(&e["intent_code"]), "{name} intent_code");
    assert_eq!(h.descrip, e["descrip"].as_str().unwrap(), "{name} descrip");
    // Transforms, regardless of codes (get_qform / get_sform), and the one nibabel picks.
    assert_matrix_close(&format!("{name} qform"), &h.qform_affine().unwrap(), &e["qform_affine"]);
    assert_matrix_close(&format!("{name} sform"), &h.sform_affine(), &e["sform_affine"]);
    assert_matrix_close(&format!("{name} best affine"), &h.best_affine().unwrap().0, &e["affine"]);
    // The scaling nibabel applies.
    let applied: Vec<f64> =
        e["nibabel_slope_inter_applied"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
    let (slope, inter) = h.scaling().unwrap_or((1.0, 0.0));
    assert_close(&format!("{name} slope applied"), slope, applied[0]);
    assert_close(&format!("{name} inter applied"), inter, applied[1]);
}

/// What `nibabel.load` reports: shape, affine, dtype, values, statistics.
fn check_image(name: &str, img: &LoadedImage, e: &Value) {
    let shape: Vec<usize> = ints(&e["shape"]).into_iter().map(|v| v as usize).collect();
    assert_eq!(img.shape, shape, "{name} shape");
    assert_eq!(img.dtype, e["on_disk_dtype"].as_str().unwrap(), "{name} dtype");
    assert_eq!(img.frames.len(), shape.iter().skip(3).product::<usize>(), "{name} frame count");
    let g = &img.volume().geometry;
    assert!(img.frames.iter().all(|f| f.geometry == *g), "{name}: frames share one geometry");
    assert_matrix_close(&format!("{name} affine (RAS)"), &g.affine_ras(), &e["affine"]);
    assert_eq!(axcodes(&g.affine_ras()), e["axcodes"].as_str().unwrap(), "{name} axis codes");
    let zooms: Vec<f64> =
        e["zooms"].as_array().unwrap().iter().take(3).map(|v| v.as_f64().unwrap()).collect();
    assert_all_close(&format!("{name} spacing"), &g.spacing, &Value::from(zooms));
    for s in e["sample_values"].as_array().unwrap() {
        let index: Vec<usize> = ints(&s["index"]).into_iter().map(|v| v as usize).collect();
        let got = value_at(img, &index) as f64;
        assert_close(&format!("{name} value at {index:?}"), got, s["value"].as_f64().unwrap());
    }
    let (min, max, mean) = img.stats();
    assert_close(&format!("{name} min"), min, e["min"].as_f64().unwrap());
    assert_close(&format!("{name} max"), max, e["max"].as_f64().unwrap());
    assert_close(&format!("{name} mean"), mean, e["mean"].as_f64().unwrap());
    let ImageSource::Nifti { version, files } = &img.source else { panic!("{name}: not a NIfTI source") };
    assert_eq!(*version, if e["nibabel_class"].as_str().unwrap().starts_with("Nifti2") { 2 } else { 1 });
    let names: Vec<String> =
        files.iter().map(|f| f.file_name().unwrap().to_string_lossy().into_owned()).collect();
    let on_disk: Vec<String> =
        e["on_disk_files"].as_array().unwrap().iter().map(|v| v.as_str().unwrap().to_string()).collect();
    assert_eq!(names, on_disk, "{name} files");
}

fn check_edge_file(name: &str) {
    let e = &expected()["files"][name];
    let path = data_dir().join(name);
    assert!(looks_like_nifti(&path).unwrap(), "{name} looks like NIfTI");
    check_header(name, &read_nifti_header(&path).unwrap(), e);
    check_image(name, &read_nifti(&path).unwrap(), e);
    // The in-memory reader agrees for single files.
    if e["on_disk_files"].as_array().unwrap().len() == 1 {
        let bytes = std::fs::read(&path).unwrap();
        check_header(name, &read_nifti_header_bytes(&bytes).unwrap(), e);
        let mut img = read_nifti_bytes(&bytes).unwrap();
        img.source = ImageSource::Nifti { version: img_version(&img), files: vec![path.clone()] };
        check_image(name, &img, e);
    }
}

fn img_version(img: &LoadedImage) -> u8 {
    match img.source {
        ImageSource::Nifti { version, .. } => version,
        _ => 0,
    }
}

macro_rules! edge_case_tests {
    ($($test:ident => $file:literal,)*) => {
        $(
            #[test]
            fn $test() {
                check_edge_file($file);
            }
        )*
    };
}

edge_case_tests! {
    nibabel_s0_10slices_uint16_sheared_sform_trailing_singleton => "S0_10slices.nii.gz",
    nibabel_anatomical_big_endian_int16 => "anatomical.nii",
    nibabel_aniso_vox_oblique_4x4x5 => "aniso_vox.nii.gz",
    nibabel_derived_pair_hdr_img => "derived_anatomical_pair.hdr",
    nibabel_derived_qform_only_big_endian => "derived_anatomical_qform_only.nii.gz",
    nibabel_example4d_oblique_fsl => "example4d.nii.gz",
    nibabel_example_nifti2 => "example_nifti2.nii.gz",
    nibabel_functional_scaled_4d => "functional.nii",
    nibabel_reoriented_big_endian_float32 => "reoriented_anat_moved.nii",
    nibabel_small_64d_permuted_sform_differs_from_qform => "small_64D.nii",
    nibabel_standard_uint8_sform_only => "standard.nii.gz",
}

#[test]
fn pair_read_through_its_img_file_and_gzipped() {
    let e = &expected()["files"]["derived_anatomical_pair.hdr"];
    let img = read_nifti(&data_dir().join("derived_anatomical_pair.img")).unwrap();
    check_image("pair via .img", &img, e);

    // The same pair, each file gzipped: .hdr.gz + .img.gz.
    let dir = scratch("pair_gz");
    for ext in ["hdr", "img"] {
        let bytes = std::fs::read(data_dir().join(format!("derived_anatomical_pair.{ext}"))).unwrap();
        std::fs::write(dir.join(format!("derived_anatomical_pair.{ext}.gz")), gzip(&bytes)).unwrap();
    }
    for ext in ["hdr.gz", "img.gz"] {
        let path = dir.join(format!("derived_anatomical_pair.{ext}"));
        assert!(looks_like_nifti(&path).unwrap());
        let img = read_nifti(&path).unwrap();
        let ImageSource::Nifti { files, .. } = &img.source else { panic!() };
        assert_eq!(files.len(), 2);
        assert!(
            files[0].to_string_lossy().ends_with(".hdr.gz")
                && files[1].to_string_lossy().ends_with(".img.gz")
        );
        let mut renamed = img.clone();
        renamed.source = ImageSource::Nifti {
            version: 1,
            files: vec!["derived_anatomical_pair.hdr".into(), "derived_anatomical_pair.img".into()],
        };
        check_image(&format!("pair .{ext}"), &renamed, e);
    }
}

#[test]
fn pair_without_its_img_is_a_clear_error() {
    let dir = scratch("pair_missing");
    let hdr = dir.join("lonely.hdr");
    std::fs::copy(data_dir().join("derived_anatomical_pair.hdr"), &hdr).unwrap();
    let err = read_nifti(&hdr).unwrap_err();
    let msg = err.to_string();
    assert!(msg.contains("lonely.img") && msg.contains("missing"), "{msg}");
    // In memory, a pair header cannot be read either.
    let bytes = std::fs::read(&hdr).unwrap();
    assert!(matches!(read_nifti_bytes(&bytes), Err(NiftiError::PairInMemory { magic }) if magic == "ni1"));
}

#[test]
fn gzip_is_detected_by_magic_not_by_name() {
    let dir = scratch("gzip_magic");
    let gz = std::fs::read(data_dir().join("standard.nii.gz")).unwrap();
    let plain = gunzip(&gz);
    let e = &expected()["files"]["standard.nii.gz"];
    // gzip content under a plain name, plain content under a .gz name, and neutral names.
    for (name, bytes) in [("a.nii", &gz), ("b.nii.gz", &plain), ("blob.bin", &gz), ("blob.dat", &plain)] {
        let p = dir.join(name);
        std::fs::write(&p, bytes).unwrap();
        assert!(looks_like_nifti(&p).unwrap(), "{name}");
        let mut img = read_nifti(&p).unwrap();
        img.source = ImageSource::Nifti { version: 1, files: vec!["standard.nii.gz".into()] };
        check_image(name, &img, e);
    }
}

#[test]
fn other_files_do_not_look_like_nifti() {
    let dir = scratch("not_nifti");
    let text_gz = dir.join("notes.txt.gz");
    std::fs::write(&text_gz, gzip(b"just some text, not a header")).unwrap();
    let zeros = dir.join("zeros.bin");
    std::fs::write(&zeros, [0u8; 600]).unwrap();
    let short = dir.join("short.bin");
    std::fs::write(&short, [0x5c, 0x01]).unwrap();
    for p in [data_dir().join("PROVENANCE.md"), data_dir().join("expected.json"), text_gz, zeros, short] {
        assert!(!looks_like_nifti(&p).unwrap(), "{}", p.display());
    }
}

// ---------------------------------------------------------------------------------------------
// The CLI

#[test]
fn inspect_json_agrees_with_nibabel_for_every_edge_file() {
    let paths: Vec<PathBuf> = EDGE_FILES.iter().map(|f| data_dir().join(f)).collect();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_atlasmorph"))
        .arg("inspect")
        .arg("--json")
        .args(&paths)
        .output()
        .unwrap();
    assert!(out.status.success(), "inspect failed: {}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<&str> = stdout.lines().collect();
    assert_eq!(lines.len(), EDGE_FILES.len());
    for (name, line) in EDGE_FILES.iter().zip(lines) {
        let r: Value = serde_json::from_str(line).unwrap();
        let e = &expected()["files"][name];
        assert_eq!(r["shape"], e["shape"], "{name} shape");
        assert_eq!(r["dtype"], e["on_disk_dtype"], "{name} dtype");
        assert_eq!(r["source"], "nifti");
        assert_eq!(r["files"].as_array().unwrap().len(), e["on_disk_files"].as_array().unwrap().len());
        for row in 0..4 {
            let got: Vec<f64> =
                r["affine_ras"][row].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
            assert_all_close(&format!("{name} affine_ras row {row}"), &got, &e["affine"][row]);
            // affine_lps is the RAS affine with x and y negated.
            for c in 0..4 {
                let sign = if row < 2 { -1.0 } else { 1.0 };
                assert_close("affine_lps", r["affine_lps"][row][c].as_f64().unwrap(), sign * got[c]);
            }
        }
        let spacing: Vec<f64> =
            r["spacing"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        assert_all_close(
            &format!("{name} spacing"),
            &spacing,
            &Value::from(e["zooms"].as_array().unwrap()[..3].to_vec()),
        );
        for k in ["min", "max", "mean"] {
            assert_close(&format!("{name} {k}"), r[k].as_f64().unwrap(), e[k].as_f64().unwrap());
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Writer round trips

/// Oblique (30° about z, 20° about x), 1 × 1 × 5 mm, origin exactly representable in f32.
fn oblique_grid(shape: [usize; 3]) -> Geometry {
    Geometry::with_direction(shape, [1.0, 1.0, 5.0], [-20.0, 35.5, 7.25], rows(&rotation(30.0, 20.0)))
        .unwrap()
}

/// Read only through the qform: the same file with `sform_code` set to 0.
fn qform_only(mut nii: Vec<u8>) -> LoadedImage {
    patch(&mut nii, 254, &0i16.to_le_bytes());
    read_nifti_bytes(&nii).unwrap()
}

#[test]
fn float32_round_trip_oblique_anisotropic() {
    let g = oblique_grid([9, 7, 5]);
    let v =
        Volume::from_fn(g.clone(), |i, j, k| i as f32 * 0.5 - (j * k) as f32 + 1e-3 * (i * j) as f32 - 7.0);
    let path = scratch("float32").join("oblique.nii.gz");
    write_volume(&path, &v, NiftiDtype::Float32).unwrap();
    assert!(std::fs::read(&path).unwrap().starts_with(&[0x1f, 0x8b]), "a .nii.gz is gzip");

    let back = read_nifti(&path).unwrap();
    assert_eq!(back.shape, vec![9, 7, 5]);
    assert_eq!(back.dtype, "float32");
    assert_same_geometry(&back.volume().geometry, &g, 1e-6);
    assert_eq!(back.volume().as_slice(), v.as_slice());

    let h = read_nifti_header(&path).unwrap();
    assert_eq!((h.version, h.magic.as_str(), h.vox_offset), (1, "n+1", 352.0));
    assert_eq!((h.datatype, h.bitpix), (16, 32));
    assert_eq!(h.dim, [3, 9, 7, 5, 1, 1, 1, 1]);
    assert_eq!((h.qform_code, h.sform_code), (1, 1));
    assert_eq!(h.xyzt_units & 7, 2, "spatial unit mm");
    assert_eq!((h.scl_slope, h.scl_inter), (1.0, 0.0));
    assert_eq!(&h.pixdim[1..4], &[1.0, 1.0, 5.0]);
    assert_eq!(h.qfac(), 1.0, "a rotation is right-handed");
    // For an orthonormal grid the qform says the same as the sform.
    assert!((h.qform_affine().unwrap() - h.sform_affine()).abs().max() < 1e-5);
    let via_qform = qform_only(volume_to_nii_bytes(&v, NiftiDtype::Float32).unwrap());
    assert_same_geometry(&via_qform.volume().geometry, &g, 1e-5);
}

#[test]
fn left_handed_grid_gets_qfac_minus_one() {
    // LPS direction with the k axis reversed: determinant -1 (also in RAS).
    let mut d = rotation(-15.0, 40.0);
    let c2 = -d.column(2);
    d.set_column(2, &c2);
    let g = Geometry::with_direction([4, 5, 6], [0.5, 0.75, 3.0], [10.0, -2.5, 100.0], rows(&d)).unwrap();
    let v = Volume::from_fn(g.clone(), |i, j, k| (i + 10 * j + 100 * k) as f32);
    let nii = volume_to_nii_bytes(&v, NiftiDtype::Float32).unwrap();
    let h = read_nifti_header_bytes(&nii).unwrap();
    assert_eq!(h.pixdim[0], -1.0);
    assert!((h.qform_affine().unwrap() - h.sform_affine()).abs().max() < 1e-5);
    assert_same_geometry(&read_nifti_bytes(&nii).unwrap().volume().geometry, &g, 1e-6);
    assert_same_geometry(&qform_only(nii).volume().geometry, &g, 1e-5);
}

#[test]
fn sheared_grid_keeps_its_sform_and_an_orthogonal_qform() {
    let dir = [[1.0, 0.0, 0.3], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let g = Geometry::with_direction([3, 4, 5], [2.0, 2.0, 4.0], [1.0, 2.0, 3.0], dir).unwrap();
    assert!(!g.is_orthonormal());
    let v = Volume::from_fn(g.clone(), |i, j, k| (i * j * k) as f32);
    let nii = volume_to_nii_bytes(&v, NiftiDtype::Float32).unwrap();
    assert_same_geometry(&read_nifti_bytes(&nii).unwrap().volume().geometry, &g, 1e-6);
    let q = qform_only(nii).volume().geometry.clone();
    assert!(q.is_orthonormal(), "a qform has no shear");
    for a in 0..3 {
        assert!((q.spacing[a] - g.spacing[a]).abs() < 1e-6, "pixdim holds the column lengths");
    }
    assert_eq!(q.origin, g.origin);
}

#[test]
fn uint8_mask_round_trip() {
    let g = Geometry::new([6, 5, 4], [1.0, 1.0, 5.0], [0.0, -12.0, 40.0]).unwrap();
    let mask = Volume::from_fn(g.clone(), |i, j, k| if (i + j + k) % 3 == 0 { 1.0 } else { 0.0 });
    let path = scratch("uint8").join("mask.nii.gz");
    write_volume(&path, &mask, NiftiDtype::UInt8).unwrap();
    let back = read_nifti(&path).unwrap();
    assert_eq!(back.dtype, "uint8");
    assert_eq!(back.volume().as_slice(), mask.as_slice());
    assert_same_geometry(&back.volume().geometry, &g, 1e-6);
    let h = read_nifti_header(&path).unwrap();
    assert_eq!((h.datatype, h.bitpix), (2, 8));
    // Values outside 0..=255 clamp, fractions round.
    let odd = Volume::from_vec(
        Geometry::new([4, 1, 1], [1.0; 3], [0.0; 3]).unwrap(),
        vec![-3.0, 0.6, 254.5, 999.0],
    )
    .unwrap();
    let img = read_nifti_bytes(&volume_to_nii_bytes(&odd, NiftiDtype::UInt8).unwrap()).unwrap();
    assert_eq!(img.volume().as_slice(), &[0.0, 1.0, 255.0, 255.0]);
}

#[test]
fn plain_nii_is_written_when_the_name_has_no_gz() {
    let g = Geometry::new([2, 3, 4], [1.0, 2.0, 3.0], [5.0, 6.0, 7.0]).unwrap();
    let v = Volume::from_fn(g.clone(), |i, j, k| (i + j + k) as f32 - 0.5);
    let path = scratch("plain").join("v.nii");
    write_volume(&path, &v, NiftiDtype::Int16).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    assert_eq!(bytes.len(), 352 + 24 * 2);
    assert_eq!(&bytes[..4], &348i32.to_le_bytes());
    let back = read_nifti(&path).unwrap();
    assert_eq!(back.dtype, "int16");
    // round(x - 0.5) rounds half away from zero: -0.5 → -1, 0.5 → 1, 1.5 → 2 ...
    let want: Vec<f32> = v.as_slice().iter().map(|x| x.round()).collect();
    assert_eq!(back.volume().as_slice(), want.as_slice());
}

#[test]
fn displacement_field_has_the_itk_layout_and_round_trips() {
    let g = oblique_grid([4, 3, 2]);
    let field: Vec<[f32; 3]> = (0..g.len())
        .map(|n| {
            let (i, j, k) = (n % 4, (n / 4) % 3, n / 12);
            [i as f32 * 0.5, -(j as f32), k as f32 * 2.0 + 0.25]
        })
        .collect();
    let dir = scratch("displacement");
    let path = dir.join("warp.nii.gz");
    write_displacement(&path, &g, &field).unwrap();

    let h = read_nifti_header(&path).unwrap();
    assert_eq!(h.dim, [5, 4, 3, 2, 1, 3, 1, 1]);
    assert_eq!(h.intent_code, 1007, "NIFTI_INTENT_VECTOR, as ITK writes vector images");
    assert_eq!((h.datatype, h.bitpix), (16, 32));
    assert_eq!((h.qform_code, h.sform_code), (1, 1));
    assert_eq!(h.xyzt_units & 7, 2);
    assert_eq!(&h.pixdim[1..4], &[1.0, 1.0, 5.0]);

    // As an image: shape [nx, ny, nz, 1, 3], one frame per component (LPS, unchanged).
    let img = read_nifti(&path).unwrap();
    assert_eq!(img.shape, vec![4, 3, 2, 1, 3]);
    assert_eq!(img.frames.len(), 3);
    for c in 0..3 {
        let want: Vec<f32> = field.iter().map(|v| v[c]).collect();
        assert_eq!(img.frames[c].as_slice(), want.as_slice(), "component {c}");
    }
    let (g2, back) = read_displacement(&path).unwrap();
    assert_same_geometry(&g2, &g, 1e-6);
    assert_eq!(back, field);

    // A DISPVECT (1006) file holds RAS components: x and y come back negated.
    let mut nii = displacement_to_nii_bytes(&g, &field).unwrap();
    patch(&mut nii, 68, &1006i16.to_le_bytes());
    let ras = dir.join("dispvect.nii");
    std::fs::write(&ras, &nii).unwrap();
    let (_, lps) = read_displacement(&ras).unwrap();
    let flipped: Vec<[f32; 3]> = field.iter().map(|v| [-v[0], -v[1], v[2]]).collect();
    assert_eq!(lps, flipped);

    // Wrong length and non-fields are errors.
    assert!(matches!(
        write_displacement(&dir.join("bad.nii"), &g, &field[1..]),
        Err(NiftiError::FieldSize { want: 24, got: 23, .. })
    ));
    assert!(read_displacement(&data_dir().join("functional.nii")).is_err());
}

// ---------------------------------------------------------------------------------------------
// Header semantics on synthetic variants of real files

/// standard.nii.gz uncompressed: 4×5×7 uint8, sform only (diag(1, 3, 2)), little-endian.
fn standard() -> Vec<u8> {
    raw_file("standard.nii.gz")
}

#[test]
fn no_codes_gives_nibabels_pixdim_fallback() {
    let mut b = standard();
    patch(&mut b, 254, &0i16.to_le_bytes()); // sform_code 0 (qform_code is already 0)
    let g = read_nifti_bytes(&b).unwrap().volume().geometry.clone();
    // nibabel get_base_affine: diag(-1, 3, 2), origin -(shape - 1) / 2 · zooms.
    let want =
        Matrix4::new(-1.0, 0.0, 0.0, 1.5, 0.0, 3.0, 0.0, -6.0, 0.0, 0.0, 2.0, -6.0, 0.0, 0.0, 0.0, 1.0);
    assert!((g.affine_ras() - want).abs().max() < 1e-12, "{}", g.affine_ras());
    // A zero pixdim counts as 1 (nibabel's load-time fix), a negative one as its absolute value.
    patch(&mut b, 80, &0f32.to_le_bytes());
    patch(&mut b, 84, &(-3f32).to_le_bytes());
    let g = read_nifti_bytes(&b).unwrap().volume().geometry.clone();
    assert!((g.affine_ras() - want).abs().max() < 1e-12, "{}", g.affine_ras());
    // An invalid sform code is ignored like 0.
    let mut c = standard();
    patch(&mut c, 254, &99i16.to_le_bytes());
    let g = read_nifti_bytes(&c).unwrap().volume().geometry.clone();
    assert!((g.affine_ras() - want).abs().max() < 1e-12);
}

#[test]
fn qform_is_used_when_sform_code_is_zero_and_qfac_zero_means_one() {
    let mut b = standard();
    patch(&mut b, 254, &0i16.to_le_bytes());
    patch(&mut b, 252, &1i16.to_le_bytes());
    // 90° about z: quaternion (a, b, c, d) = (cos 45°, 0, 0, sin 45°).
    let s = std::f32::consts::FRAC_1_SQRT_2;
    patch(&mut b, 264, &s.to_le_bytes());
    patch(&mut b, 268, &[10f32.to_le_bytes(), 20f32.to_le_bytes(), 30f32.to_le_bytes()].concat());
    patch(&mut b, 76, &0f32.to_le_bytes()); // qfac 0 → 1
    let g = read_nifti_bytes(&b).unwrap().volume().geometry.clone();
    // R · diag(1, 3, 2): i → +y (1 mm), j → -x (3 mm), k → +z (2 mm); RAS offset (10, 20, 30).
    let want =
        Matrix4::new(0.0, -3.0, 0.0, 10.0, 1.0, 0.0, 0.0, 20.0, 0.0, 0.0, 2.0, 30.0, 0.0, 0.0, 0.0, 1.0);
    assert!((g.affine_ras() - want).abs().max() < 1e-6, "{}", g.affine_ras());
    // qfac -1 flips k.
    patch(&mut b, 76, &(-1f32).to_le_bytes());
    let g = read_nifti_bytes(&b).unwrap().volume().geometry.clone();
    assert!((g.affine_ras()[(2, 2)] + 2.0).abs() < 1e-6);
}

#[test]
fn invalid_quaternion_or_singular_sform_falls_back_to_the_next_transform() {
    let mut b = standard();
    patch(&mut b, 254, &0i16.to_le_bytes());
    patch(&mut b, 252, &1i16.to_le_bytes());
    patch(&mut b, 256, &[0.9f32.to_le_bytes(), 0.9f32.to_le_bytes(), 0f32.to_le_bytes()].concat());
    let h = read_nifti_header_bytes(&b).unwrap();
    assert!(matches!(h.qform_affine(), Err(NiftiError::BadQuaternion(_))));
    let g = read_nifti_bytes(&b).unwrap().volume().geometry.clone();
    assert_eq!(g.affine_ras()[(0, 0)], -1.0, "pixdim fallback");
    // An all-zero sform (code 2) cannot describe a grid: the pixdim fallback is used.
    let mut c = standard();
    for off in [280, 300, 320] {
        patch(&mut c, off, &0f32.to_le_bytes());
    }
    let g = read_nifti_bytes(&c).unwrap().volume().geometry.clone();
    assert_eq!(g.affine_ras()[(0, 0)], -1.0);
}

#[test]
fn scaling_follows_nibabel() {
    let base = read_nifti_bytes(&standard()).unwrap();
    let scaled = |slope: f32, inter: f32| {
        let mut b = standard();
        patch(&mut b, 112, &slope.to_le_bytes());
        patch(&mut b, 116, &inter.to_le_bytes());
        read_nifti_bytes(&b).unwrap().volume().as_slice().to_vec()
    };
    let orig = base.volume().as_slice();
    assert_eq!(scaled(0.0, 10.0), orig, "slope 0: no scaling");
    assert_eq!(scaled(f32::NAN, 10.0), orig, "slope NaN: no scaling");
    assert_eq!(scaled(f32::INFINITY, 10.0), orig, "slope inf: no scaling");
    let twice: Vec<f32> = orig.iter().map(|v| v * 2.0).collect();
    assert_eq!(scaled(2.0, f32::INFINITY), twice, "non-finite intercept counts as 0");
    let affine: Vec<f32> = orig.iter().map(|v| v * -0.5 + 10.0).collect();
    assert_eq!(scaled(-0.5, 10.0), affine);
}

#[test]
fn unsupported_datatypes_are_named() {
    for (code, name) in
        [(128i16, "rgb24"), (32, "complex64"), (1, "binary"), (1536, "float128"), (77, "unknown")]
    {
        let mut b = standard();
        patch(&mut b, 70, &code.to_le_bytes());
        let err = read_nifti_bytes(&b).unwrap_err();
        assert!(matches!(err, NiftiError::UnsupportedDatatype { code: c, .. } if c == code));
        let msg = err.to_string();
        assert!(msg.contains("unsupported datatype") && msg.contains(name), "{msg}");
    }
}

#[test]
fn every_integer_and_float_type_decodes() {
    // 2×1×1 images of each type, both byte orders, built by hand.
    let cases: [(i16, Vec<u8>, [f32; 2]); 10] = [
        (2, vec![7, 250], [7.0, 250.0]),
        (256, vec![0xff, 0x7f], [-1.0, 127.0]),
        (4, [(-300i16).to_le_bytes(), 300i16.to_le_bytes()].concat(), [-300.0, 300.0]),
        (512, [65535u16.to_le_bytes(), 1u16.to_le_bytes()].concat(), [65535.0, 1.0]),
        (8, [(-70000i32).to_le_bytes(), 5i32.to_le_bytes()].concat(), [-70000.0, 5.0]),
        (768, [4_000_000_000u32.to_le_bytes(), 0u32.to_le_bytes()].concat(), [4e9, 0.0]),
        (1024, [(-1i64 << 40).to_le_bytes(), 3i64.to_le_bytes()].concat(), [-(2f32.powi(40)), 3.0]),
        (1280, [(1u64 << 50).to_le_bytes(), 9u64.to_le_bytes()].concat(), [2f32.powi(50), 9.0]),
        (16, [1.25f32.to_le_bytes(), (-0.5f32).to_le_bytes()].concat(), [1.25, -0.5]),
        (64, [1e10f64.to_le_bytes(), (-2.5f64).to_le_bytes()].concat(), [1e10, -2.5]),
    ];
    for (code, data, want) in cases {
        let size = data.len() / 2;
        let mut le = standard()[..352].to_vec();
        patch(&mut le, 40, &[3i16, 2, 1, 1, 1, 1, 1, 1].map(i16::to_le_bytes).concat());
        patch(&mut le, 70, &code.to_le_bytes());
        patch(&mut le, 72, &((size * 8) as i16).to_le_bytes());
        le.extend_from_slice(&data);
        let img = read_nifti_bytes(&le).unwrap();
        assert_eq!(img.volume().as_slice(), &want, "code {code} little-endian");
        assert_eq!(img.dtype, atlasmorph::io::nifti::datatype_name(code));
        let be = byteswap_nifti1(&le, size);
        let img = read_nifti_bytes(&be).unwrap();
        assert_eq!(read_nifti_header_bytes(&be).unwrap().endianness.as_str(), "big");
        assert_eq!(img.volume().as_slice(), &want, "code {code} big-endian");
    }
}

/// Field sizes of the NIfTI-1 header in order (bytes), for byte-swapping; 0 = a byte string.
const NIFTI1_FIELDS: &[(usize, usize)] = &[
    (4, 1),
    (0, 10),
    (0, 18),
    (4, 1),
    (2, 1),
    (0, 1),
    (0, 1),
    (2, 8),
    (4, 3),
    (2, 4),
    (4, 8),
    (4, 3),
    (2, 1),
    (0, 1),
    (0, 1),
    (4, 4),
    (4, 2),
    (0, 80),
    (0, 24),
    (2, 2),
    (4, 18),
    (0, 16),
    (0, 4),
];
/// The same for NIfTI-2.
const NIFTI2_FIELDS: &[(usize, usize)] = &[
    (4, 1),
    (0, 8),
    (2, 2),
    (8, 8),
    (8, 3),
    (8, 8),
    (8, 1),
    (8, 6),
    (8, 2),
    (0, 80),
    (0, 24),
    (4, 2),
    (8, 18),
    (4, 3),
    (0, 16),
    (0, 1),
    (0, 15),
];

fn byteswap(header: &[u8], fields: &[(usize, usize)], data: &[u8], elem: usize) -> Vec<u8> {
    let mut out = header.to_vec();
    let mut off = 0;
    for &(size, count) in fields {
        if size == 0 {
            off += count;
            continue;
        }
        for _ in 0..count {
            out[off..off + size].reverse();
            off += size;
        }
    }
    assert_eq!(off, if fields.len() == NIFTI1_FIELDS.len() { 348 } else { 540 });
    for chunk in data.chunks_exact(elem) {
        out.extend(chunk.iter().rev());
    }
    out
}

fn byteswap_nifti1(nii: &[u8], elem: usize) -> Vec<u8> {
    byteswap(&nii[..352], NIFTI1_FIELDS, &nii[352..], elem)
}

#[test]
fn big_endian_nifti2_reads_like_little_endian() {
    let le = raw_file("example_nifti2.nii.gz");
    let vox = 608;
    // Bytes 540..608 (extension flag and extensions) are copied as they are: the reader skips them.
    let be = byteswap(&le[..vox], NIFTI2_FIELDS, &le[vox..], 2);
    let (a, b) = (read_nifti_bytes(&le).unwrap(), read_nifti_bytes(&gzip(&be)).unwrap());
    assert_eq!(read_nifti_header_bytes(&be).unwrap().endianness.as_str(), "big");
    assert_eq!(a.shape, b.shape);
    assert_same_geometry(&a.volume().geometry, &b.volume().geometry, 0.0);
    for (fa, fb) in a.frames.iter().zip(&b.frames) {
        assert_eq!(fa.as_slice(), fb.as_slice());
    }
}

#[test]
fn bad_offsets_and_short_data_are_errors() {
    let mut b = standard();
    patch(&mut b, 108, &348f32.to_le_bytes());
    assert!(matches!(read_nifti_bytes(&b), Err(NiftiError::BadVoxOffset { .. })));
    patch(&mut b, 108, &f32::NAN.to_le_bytes());
    assert!(matches!(read_nifti_bytes(&b), Err(NiftiError::BadVoxOffset { .. })));
    // The header claims 4×5×8 = 160 voxels; 140 are there.
    let mut c = standard();
    patch(&mut c, 46, &8i16.to_le_bytes());
    match read_nifti_bytes(&c) {
        Err(NiftiError::DataTruncated { offset: 352, need: 160, got: 140 }) => {}
        other => panic!("{other:?}"),
    }
    // Same through gzip.
    assert!(matches!(
        read_nifti_bytes(&gzip(&c)),
        Err(NiftiError::DataTruncated { need: 160, got: 140, .. })
    ));
    // dim[0] out of range, a zero or negative length.
    for (off, v) in [(40, 0i16), (40, 8), (44, 0), (44, -5)] {
        let mut d = standard();
        patch(&mut d, off, &v.to_le_bytes());
        assert!(matches!(read_nifti_bytes(&d), Err(NiftiError::BadDim { .. })), "dim at {off} = {v}");
    }
    // Error messages name the file.
    let dir = scratch("errors");
    let p = dir.join("short.nii");
    std::fs::write(&p, &c).unwrap();
    let msg = read_nifti(&p).unwrap_err().to_string();
    assert!(msg.contains("short.nii") && msg.contains("shorter than the header claims"), "{msg}");
}

#[test]
fn analyze_and_garbage_are_refused_with_reasons() {
    let mut b = standard();
    patch(&mut b, 344, b"\0\0\0\0");
    assert!(matches!(read_nifti_bytes(&b), Err(NiftiError::Analyze { .. })));
    assert!(matches!(read_nifti_bytes(b"hello"), Err(NiftiError::NotNifti { .. })));
    assert!(matches!(read_nifti_bytes(&[]), Err(NiftiError::ShortHeader { got: 0, .. })));
    assert!(matches!(
        read_nifti_bytes(&standard()[..200]),
        Err(NiftiError::ShortHeader { got: 200, need: 348 })
    ));
    let v2 = raw_file("example_nifti2.nii.gz");
    let mut bad = v2.clone();
    patch(&mut bad, 4, b"xyz");
    assert!(matches!(read_nifti_bytes(&bad), Err(NiftiError::BadMagic { version: 2, offset: 4, .. })));
    assert!(matches!(read_nifti_bytes(&[0x1f, 0x8b, 8, 0, 1, 2]), Err(NiftiError::Gzip { .. })));
}

// ---------------------------------------------------------------------------------------------
// Property tests: malformed input is an error, never a panic

/// A tiny float32 file from our writer (oblique grid), uncompressed.
fn small_float_nii() -> Vec<u8> {
    let g = oblique_grid([3, 2, 2]);
    volume_to_nii_bytes(&Volume::from_fn(g, |i, j, k| (i + j * k) as f32 * 0.25), NiftiDtype::Float32)
        .unwrap()
}

/// Whatever `read_nifti_bytes` accepts is self-consistent.
fn consistent(img: &LoadedImage) {
    assert_eq!(img.frames.len(), img.shape.iter().skip(3).product::<usize>());
    let g = &img.volume().geometry;
    assert_eq!(g.len(), img.shape.iter().take(3).product::<usize>());
    assert!(g.affine_lps().iter().all(|v| v.is_finite()));
    assert!(img.frames.iter().all(|f| f.as_slice().len() == g.len()));
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]

    #[test]
    fn truncated_files_are_errors(cut_frac in 0.0f64..1.0, which in 0usize..3) {
        let full = match which { 0 => standard(), 1 => small_float_nii(), _ => raw_file("anatomical.nii") };
        let cut = (cut_frac * full.len() as f64) as usize;
        prop_assert!(read_nifti_bytes(&full[..cut]).is_err());
    }

    #[test]
    fn truncated_gzip_is_an_error_or_the_full_image(cut_frac in 0.0f64..1.0) {
        let gz = std::fs::read(data_dir().join("aniso_vox.nii.gz")).unwrap();
        let cut = (cut_frac * gz.len() as f64) as usize;
        // Only the last bytes (gzip trailer) can go missing without losing voxels.
        if let Ok(img) = read_nifti_bytes(&gz[..cut]) {
            let full = read_nifti_bytes(&gz).unwrap();
            prop_assert_eq!(img.volume().as_slice(), full.volume().as_slice());
        }
    }

    #[test]
    fn mutated_header_bytes_never_panic(
        muts in proptest::collection::vec((0usize..352, any::<u8>()), 1..24),
        which in 0usize..2,
        gz in any::<bool>(),
    ) {
        let mut b = if which == 0 { standard() } else { small_float_nii() };
        for (off, v) in muts {
            b[off] = v;
        }
        let input = if gz { gzip(&b) } else { b };
        if let Ok(img) = read_nifti_bytes(&input) {
            consistent(&img);
        }
        let _ = read_nifti_header_bytes(&input);
    }

    #[test]
    fn random_header_fields_never_panic(
        dim in proptest::array::uniform8(any::<i16>()),
        small_dim in proptest::array::uniform8(0i16..6),
        use_small in any::<bool>(),
        datatype in prop_oneof![Just(2i16), Just(4), Just(16), Just(64), Just(256), Just(1280), Just(128), any::<i16>()],
        floats in proptest::collection::vec(any::<u32>(), 22),
        codes in (any::<i16>(), any::<i16>(), -1i16..6, -1i16..6),
        big in any::<bool>(),
    ) {
        let mut b = standard()[..352].to_vec();
        let dims = if use_small { small_dim } else { dim };
        patch(&mut b, 40, &dims.map(i16::to_le_bytes).concat());
        patch(&mut b, 70, &datatype.to_le_bytes());
        // pixdim (8), vox_offset, slope, inter, quatern (3), qoffset (3), srow_x (4), srow_y (2) from bits.
        let f: Vec<f32> = floats.iter().map(|&u| f32::from_bits(u)).collect();
        patch(&mut b, 76, &f[..8].iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<_>>());
        if !use_small {
            patch(&mut b, 108, &f[8].to_le_bytes());
        }
        patch(&mut b, 112, &[f[9].to_le_bytes(), f[10].to_le_bytes()].concat());
        patch(&mut b, 256, &f[11..17].iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<_>>());
        patch(&mut b, 280, &f[17..22].iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<_>>());
        let (q, s) = if use_small { (codes.2, codes.3) } else { (codes.0, codes.1) };
        patch(&mut b, 252, &[q.to_le_bytes(), s.to_le_bytes()].concat());
        b.extend(std::iter::repeat_n(0x41u8, 600));
        let input = if big { byteswap_nifti1(&b, 1) } else { b };
        if let Ok(img) = read_nifti_bytes(&input) {
            consistent(&img);
        }
    }

    #[test]
    fn arbitrary_bytes_after_a_valid_prefix_never_panic(
        tail in proptest::collection::vec(any::<u8>(), 0..800),
        keep in 0usize..352,
    ) {
        let mut b = standard()[..keep].to_vec();
        b.extend(tail);
        if let Ok(img) = read_nifti_bytes(&b) {
            consistent(&img);
        }
        let _ = read_nifti_bytes(&gzip(&b));
    }
}
