//! DICOM reader: series assembly against `dicom-series/series_expected.json` (SimpleITK/GDCM and
//! pydicom reference values), the DICOMDIR summary, stored-value decoding against
//! `dicom-transfer-syntaxes/expected_decode.json` (pydicom + pylibjpeg), zips, rejections built from
//! the real CT series, enhanced multi-frame, the `inspect --json` binary, and malformed input.

use std::collections::{BTreeMap, BTreeSet};
use std::io::Write;
use std::path::{Path, PathBuf};

use atlasmorph::io::dicom::{
    read_series, read_series_from_memory, read_series_from_memory_with, read_series_with, read_stored_values,
    stored_values_from_memory, DicomError, ScanLimits, SeriesCandidate,
};
use atlasmorph::io::LoadedImage;
use atlasmorph::io::{open_image, ImageSource};
use dicom_core::value::DataSetSequence;
use dicom_core::{DataElement, PrimitiveValue, Tag, VR};
use dicom_dictionary_std::tags;
use dicom_object::{DefaultDicomObject, InMemDicomObject, OpenFileOptions};
use serde_json::Value;
use sha2::{Digest, Sha256};

fn data(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data").join(rel)
}

fn json(rel: &str) -> Value {
    serde_json::from_str(&std::fs::read_to_string(data(rel)).unwrap()).unwrap()
}

/// |a − b| ≤ 1e-4 relative (with a 1e-6 floor for values at zero).
fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-4 * a.abs().max(b.abs()) + 1e-6
}

fn assert_close(what: &str, got: f64, want: f64) {
    assert!(close(got, want), "{what}: got {got}, want {want}");
}

fn floats(v: &Value) -> Vec<f64> {
    v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect()
}

fn file_name(p: &Path) -> String {
    p.file_name().unwrap().to_string_lossy().into_owned()
}

fn only(mut series: Vec<SeriesCandidate>) -> SeriesCandidate {
    assert_eq!(series.len(), 1, "expected one series, got {:?}", uids(&series));
    series.remove(0)
}

fn uids(series: &[SeriesCandidate]) -> Vec<String> {
    series.iter().map(|s| s.series_instance_uid.clone()).collect()
}

fn sorted_files(img: &LoadedImage) -> Vec<PathBuf> {
    match &img.source {
        ImageSource::Dicom { files, .. } => files.clone(),
        other => panic!("not DICOM: {other:?}"),
    }
}

const CT: &str = "dicom-series/ct_philips_neck_10sl";
const MR: &str = "dicom-series/mr_siemens_t1_sag_35sl";

// ---------------------------------------------------------------------------------------------
// Real series against series_expected.json
// ---------------------------------------------------------------------------------------------

/// Every field of series_expected.json that the reader exposes: headers, sorted files and instance
/// numbers, shape, spacing, origin, direction, normal, both affines, dtype and the rescaled range.
#[test]
fn real_series_match_reference_geometry() {
    let expected = json("dicom-series/series_expected.json");
    for (name, e) in expected.as_object().unwrap() {
        let cand =
            only(read_series(&data(&format!("dicom-series/{}", e["folder"].as_str().unwrap()))).unwrap());
        assert_eq!(cand.files.len() as u64, e["n_files"].as_u64().unwrap(), "{name}");
        assert_eq!(cand.modality, e["modality"].as_str().unwrap(), "{name}");
        assert!(cand.skipped.is_empty(), "{name}: {:?}", cand.skipped);
        for h in &cand.instances {
            assert_eq!(h.rows as u64, e["rows"].as_u64().unwrap());
            assert_eq!(h.columns as u64, e["columns"].as_u64().unwrap());
            assert_eq!(h.bits_allocated as u64, e["bits_allocated"].as_u64().unwrap());
            assert_eq!(h.bits_stored as u64, e["bits_stored"].as_u64().unwrap());
            assert_eq!(h.pixel_representation as u64, e["pixel_representation"].as_u64().unwrap());
            let ts = e["transfer_syntax"].as_str().unwrap().split(' ').next().unwrap();
            assert_eq!(h.transfer_syntax_uid, ts);
            let r = h.rescale.unwrap_or_default();
            assert_close("slope", r.slope, e["rescale_slope"].as_f64().unwrap());
            assert_close("intercept", r.intercept, e["rescale_intercept"].as_f64().unwrap());
            let ps = h.pixel_spacing.clone().unwrap();
            for (g, w) in ps.iter().zip(floats(&e["pixel_spacing_row_col_mm"])) {
                assert_close("pixel spacing", *g, w);
            }
            for (g, w) in
                h.image_orientation.clone().unwrap().iter().zip(floats(&e["image_orientation_patient"]))
            {
                assert_close("IOP", *g, w);
            }
            assert_close("thickness", h.slice_thickness.unwrap(), e["slice_thickness_mm"].as_f64().unwrap());
            assert_close(
                "SpacingBetweenSlices",
                h.spacing_between_slices.unwrap(),
                e["spacing_between_slices_tag_mm"].as_f64().unwrap(),
            );
        }

        let instance_of: BTreeMap<String, i64> =
            cand.instances.iter().map(|h| (file_name(&h.file), h.instance_number.unwrap())).collect();
        let uid = cand.series_instance_uid.clone();
        let img = cand.load().unwrap();

        let files: Vec<String> = sorted_files(&img).iter().map(|p| file_name(p)).collect();
        let want: Vec<String> = e["files_sorted_along_normal"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| f.as_str().unwrap().to_string())
            .collect();
        assert_eq!(files, want, "{name}: sorted files");
        let instances: Vec<i64> = files.iter().map(|f| instance_of[f]).collect();
        let want_instances: Vec<i64> = e["instance_numbers_sorted_along_normal"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_i64().unwrap())
            .collect();
        assert_eq!(instances, want_instances, "{name}: instance order");

        let shape: Vec<u64> = img.shape.iter().map(|&s| s as u64).collect();
        let want_shape: Vec<u64> =
            e["stacked_shape_ijk"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
        assert_eq!(shape, want_shape, "{name}: shape");
        assert_eq!(img.frames.len(), 1);
        assert_eq!(img.dtype, "uint16", "{name}: stored dtype");

        let g = &img.volume().geometry;
        let sitk = &e["simpleitk_gdcm_check"];
        let size: Vec<usize> =
            sitk["size"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
        assert_eq!(g.shape.to_vec(), size);
        for (a, (g, w)) in g.spacing.iter().zip(floats(&sitk["spacing"])).enumerate() {
            assert_close(&format!("{name} spacing[{a}]"), *g, w);
        }
        assert_close("slice spacing", g.spacing[2], e["slice_spacing_from_ipp_mm"].as_f64().unwrap());
        for (a, (g, w)) in g.origin.iter().zip(floats(&e["first_ipp_lps"])).enumerate() {
            assert_close(&format!("{name} origin[{a}]"), *g, w);
        }
        for (a, (g, w)) in g.origin.iter().zip(floats(&sitk["origin_lps"])).enumerate() {
            assert_close(&format!("{name} sitk origin[{a}]"), *g, w);
        }
        let dir = floats(&sitk["direction"]);
        for r in 0..3 {
            for c in 0..3 {
                assert_close(&format!("{name} direction[{r}][{c}]"), g.direction[r][c], dir[3 * r + c]);
            }
        }
        let normal = floats(&e["slice_normal_lps"]);
        for (row, n) in g.direction.iter().zip(&normal) {
            assert_close("normal", row[2], *n);
        }
        let last = g.index_to_world([0.0, 0.0, g.shape[2] as f64 - 1.0]);
        for (a, (g, w)) in last.iter().zip(floats(&e["last_ipp_lps"])).enumerate() {
            assert_close(&format!("{name} last IPP[{a}]"), *g, w);
        }
        for (key, affine) in
            [("affine_lps_ijk_to_xyz", g.affine_lps()), ("affine_ras_nifti_convention", g.affine_ras())]
        {
            let rows = e[key].as_array().unwrap();
            for (r, row) in rows.iter().enumerate() {
                for (c, w) in floats(row).into_iter().enumerate() {
                    // The reference rounds to 6 decimals.
                    assert!((affine[(r, c)] - w).abs() <= 1e-4 * w.abs().max(1.0), "{name} {key}[{r}][{c}]");
                }
            }
        }
        let (min, max, _) = img.stats();
        assert_eq!(min, sitk["stored_value_min"].as_f64().unwrap(), "{name}: rescaled min");
        assert_eq!(max, sitk["stored_value_max"].as_f64().unwrap(), "{name}: rescaled max");
        match &img.source {
            ImageSource::Dicom { series_instance_uid, modality, .. } => {
                assert_eq!(series_instance_uid, &uid);
                assert_eq!(modality, e["modality"].as_str().unwrap());
            }
            _ => unreachable!(),
        }
    }
}

/// Rescale is applied per slice: the CT's f32 values are stored − 1024 (HU), checked voxel by voxel
/// against the stored values of the same file.
#[test]
fn ct_values_are_rescaled_stored_values() {
    let img = only(read_series(&data(CT)).unwrap()).load().unwrap();
    let v = img.volume();
    let files = sorted_files(&img);
    for (k, f) in files.iter().enumerate().step_by(3) {
        let px = read_stored_values(f).unwrap();
        assert_eq!(px.shape, vec![512, 512]);
        for (row, col) in [(0usize, 0usize), (256, 256), (100, 400), (511, 3)] {
            let stored = px.values.get(row * 512 + col).unwrap();
            // i runs along columns, j along rows.
            assert_eq!(v.data[[col, row, k]] as f64, stored - 1024.0, "slice {k} ({row},{col})");
        }
    }
}

/// A single file is a 1-slice volume whose k spacing is SliceThickness (nothing else to measure).
#[test]
fn single_slice_uses_slice_thickness() {
    let f = data(CT).join("00-slice004.dcm");
    let img = only(read_series(&f).unwrap()).load().unwrap();
    assert_eq!(img.shape, vec![512, 512, 1]);
    let g = &img.volume().geometry;
    assert_eq!(g.spacing[2], 2.0);
    assert_eq!(g.origin, [-250.0, -164.0, 107.5]);
    assert_eq!(sorted_files(&img), vec![f]);
}

/// open_image (what `inspect` uses) picks the single series of a folder.
#[test]
fn open_image_reads_a_dicom_folder() {
    let img = open_image(&data(MR), None).unwrap();
    assert_eq!(img.shape, vec![256, 256, 35]);
}

// ---------------------------------------------------------------------------------------------
// DICOMDIR
// ---------------------------------------------------------------------------------------------

struct SummaryImage {
    folder: String,
    file: String,
    suffix: String,
    instance: i64,
    modality: String,
    ipp: Option<Vec<f64>>,
    iop: Option<Vec<f64>>,
    pixel_spacing: Option<Vec<f64>>,
}

fn summary() -> Vec<SummaryImage> {
    let s = json("dicom-series/header_only_dicomdir_summary.json");
    let mut out = Vec::new();
    for (folder, series) in s["series"].as_object().unwrap() {
        for im in series["images"].as_array().unwrap() {
            let opt = |k: &str| if im[k].is_null() { None } else { Some(floats(&im[k])) };
            out.push(SummaryImage {
                folder: folder.clone(),
                file: im["file"].as_str().unwrap().into(),
                suffix: im["series_uid_suffix"].as_str().unwrap().into(),
                instance: im["instance"].as_i64().unwrap(),
                modality: im["modality"].as_str().unwrap().into(),
                ipp: opt("ipp"),
                iop: opt("iop"),
                pixel_spacing: opt("pixel_spacing"),
            });
        }
    }
    out
}

const DICOMDIR_ROOT: &str = "dicom-series/header_only_dicomdir";

fn rel_key(root: &Path, p: &Path) -> String {
    p.strip_prefix(root).unwrap().to_string_lossy().replace('\\', "/")
}

fn check_listing(series: &[SeriesCandidate], root: &Path) {
    let images = summary();
    let suffixes: BTreeSet<&str> = images.iter().map(|i| i.suffix.as_str()).collect();
    assert_eq!(series.len(), suffixes.len(), "one candidate per SeriesInstanceUID: {:?}", uids(series));
    let by_key: BTreeMap<String, &SummaryImage> =
        images.iter().map(|i| (format!("{}/{}", i.folder, i.file), i)).collect();
    let mut seen = 0;
    for s in series {
        for h in &s.instances {
            let key = rel_key(root, &h.file);
            let want = by_key.get(&key).unwrap_or_else(|| panic!("unexpected file {key}"));
            assert!(
                s.series_instance_uid.ends_with(&want.suffix),
                "{key}: {} vs {}",
                s.series_instance_uid,
                want.suffix
            );
            assert_eq!(h.series_instance_uid, s.series_instance_uid);
            assert_eq!(h.instance_number, Some(want.instance), "{key}");
            assert_eq!(h.modality, want.modality, "{key}");
            for (got, want, what) in [
                (&h.image_position, &want.ipp, "ipp"),
                (&h.image_orientation, &want.iop, "iop"),
                (&h.pixel_spacing, &want.pixel_spacing, "pixel spacing"),
            ] {
                match (got, want) {
                    (None, None) => {}
                    (Some(g), Some(w)) => {
                        assert_eq!(g.len(), w.len(), "{key} {what}");
                        for (g, w) in g.iter().zip(w) {
                            assert_close(&format!("{key} {what}"), *g, *w);
                        }
                    }
                    _ => panic!("{key} {what}: got {got:?}, want {want:?}"),
                }
            }
            seen += 1;
        }
    }
    assert_eq!(seen, images.len(), "every summary image listed once");
}

fn by_folder<'a>(series: &'a [SeriesCandidate], root: &Path, folder: &str) -> Vec<&'a SeriesCandidate> {
    series
        .iter()
        .filter(|s| s.files.iter().all(|f| rel_key(root, f).starts_with(&format!("{folder}/"))))
        .collect()
}

/// The DICOMDIR's referenced files are listed as the summary says (UID, instance, IPP, IOP, spacing);
/// then each group loads or fails exactly as its geometry dictates.
#[test]
fn dicomdir_lists_and_loads_the_header_only_series() {
    let root = data(DICOMDIR_ROOT);
    let series = read_series(&root.join("DICOMDIR")).unwrap();
    check_listing(&series, &root);

    // Projection radiographs: no patient geometry.
    for cr in ["77654033/CR1", "77654033/CR2", "77654033/CR3"] {
        let s = by_folder(&series, &root, cr);
        assert_eq!(s.len(), 1);
        match s[0].clone().load() {
            Err(DicomError::MissingGeometry { file, tags }) => {
                assert!(file.contains(cr), "{file}");
                assert_eq!(tags.len(), 3, "{tags:?}");
            }
            other => panic!("{cr}: {other:?}"),
        }
    }
    // Instance 18 at z = -99.48, then 180..182 at 103.02..105.52 with 1.25 mm steps: a gap.
    let ct2 = by_folder(&series, &root, "77654033/CT2");
    match ct2[0].clone().load() {
        Err(DicomError::MissingSlices { before, after, step_mm, spacing_mm, missing }) => {
            assert!(before.ends_with("17106") && after.ends_with("17136"), "{before} {after}");
            assert_close("gap", step_mm, 202.5);
            assert_close("spacing", spacing_mm, 1.25);
            assert_eq!(missing, 161);
        }
        other => panic!("CT2: {other:?}"),
    }
    // Two scouts of one series with different orientations, and the radial MR700 stack.
    for folder in ["98892001/CT2N", "98892003/MR700"] {
        let s = by_folder(&series, &root, folder);
        assert_eq!(s.len(), 1, "{folder}");
        assert!(matches!(s[0].clone().load(), Err(DicomError::MixedOrientation { .. })), "{folder}");
    }
    // MR2: three localizer series; the two with three orientations each are not stacks.
    let mr2 = by_folder(&series, &root, "98892003/MR2");
    assert_eq!(mr2.len(), 3);
    let mut singles = 0;
    for s in mr2 {
        match s.clone().load() {
            Ok(img) => {
                assert_eq!(img.shape, vec![16, 16, 1]);
                singles += 1;
            }
            Err(DicomError::MixedOrientation { .. }) => assert_eq!(s.files.len(), 3),
            Err(e) => panic!("MR2: {e}"),
        }
    }
    assert_eq!(singles, 1);
    // MR1: three single-image series → 1-slice volumes, k spacing = SliceThickness (10 mm).
    for s in by_folder(&series, &root, "98892003/MR1") {
        let img = s.clone().load().unwrap();
        assert_eq!(img.shape, vec![16, 16, 1]);
        assert_eq!(img.volume().geometry.spacing[2], 10.0);
    }
    // CT5N: five axial slices, z descending with instance number; the sorted stack ascends in z.
    let ct5 = by_folder(&series, &root, "98892001/CT5N");
    let img = ct5[0].clone().load().unwrap();
    assert_eq!(img.shape, vec![16, 16, 5]);
    let names: Vec<String> = sorted_files(&img).iter().map(|f| file_name(f)).collect();
    assert_eq!(names, ["3353", "3023", "2693", "2392", "2062"]);
    let g = &img.volume().geometry;
    assert_close("CT5N dz", g.spacing[2], 2.5);
    assert_close("CT5N z0", g.origin[2], -1.2375);
    assert_close("CT5N dx", g.spacing[0], 0.488281);
}

/// Scanning the DICOMDIR's folder recursively finds the same series (the DICOMDIR itself skipped).
#[test]
fn folder_scan_of_dicomdir_tree_matches_dicomdir() {
    let root = data(DICOMDIR_ROOT);
    let series = read_series(&root).unwrap();
    check_listing(&series, &root);
    let skipped = &series[0].skipped;
    assert_eq!(skipped.len(), 1, "{skipped:?}");
    assert!(skipped[0].file.ends_with("DICOMDIR") && skipped[0].reason.contains("DICOMDIR"));
}

// ---------------------------------------------------------------------------------------------
// Stored values against expected_decode.json
// ---------------------------------------------------------------------------------------------

fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

/// Every file of expected_decode.json: shape, dtype, min/max/mean, and the sha256 of the decoded
/// little-endian stored values (exact for lossless; lossy files within a tolerance). JPEG-LS files have
/// no decoder in this build and must say so by UID.
#[test]
fn stored_values_match_pydicom() {
    let e = json("dicom-transfer-syntaxes/expected_decode.json");
    let mut checked = 0;
    for (name, f) in e["files"].as_object().unwrap() {
        let path = data(&format!("dicom-transfer-syntaxes/{name}"));
        let ts = f["transfer_syntax_uid"].as_str().unwrap();
        let result = read_stored_values(&path);
        if ts == "1.2.840.10008.1.2.4.80" || ts == "1.2.840.10008.1.2.4.81" {
            match result {
                Err(DicomError::UnsupportedTransferSyntax { uid, name: ts_name, .. }) => {
                    assert_eq!(uid, ts);
                    assert!(ts_name.contains("JPEG-LS"), "{ts_name}");
                    let msg = read_stored_values(&path).unwrap_err().to_string();
                    assert!(msg.contains(&format!("unsupported transfer syntax {ts} (JPEG-LS")), "{msg}");
                }
                other => panic!("{name}: expected the JPEG-LS error, got {other:?}"),
            }
            checked += 1;
            continue;
        }
        let px = result.unwrap_or_else(|err| panic!("{name}: {err}"));
        let shape: Vec<usize> =
            f["decoded_shape"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
        assert_eq!(px.shape, shape, "{name}: shape");
        assert_eq!(px.dtype, f["decoded_dtype"].as_str().unwrap(), "{name}: dtype");
        assert_eq!(px.transfer_syntax_uid, ts);
        let (min, max, mean) = px.stats();
        let sha = sha256_hex(&px.values.to_le_bytes());
        if f["lossy"].as_bool().unwrap() {
            // Lossy codecs may differ by a few units between decoders.
            assert!((min - f["min"].as_f64().unwrap()).abs() <= 2.0, "{name}: min {min}");
            assert!((max - f["max"].as_f64().unwrap()).abs() <= 2.0, "{name}: max {max}");
            // Our float-IDCT 12-bit decoder gives 14.369 for JPGExtended (pydicom/libjpeg: 14.383).
            assert!((mean - f["mean"].as_f64().unwrap()).abs() <= 0.05, "{name}: mean {mean}");
        } else {
            assert_eq!(sha, f["sha256_decoded_le"].as_str().unwrap(), "{name}: sha256 of stored values");
            assert_eq!(min, f["min"].as_f64().unwrap(), "{name}: min");
            assert_eq!(max, f["max"].as_f64().unwrap(), "{name}: max");
            assert!((mean - f["mean"].as_f64().unwrap()).abs() <= 1e-3, "{name}: mean {mean}");
        }
        checked += 1;
    }
    assert_eq!(checked, e["files"].as_object().unwrap().len());
}

/// Largest |ours − pydicom| of one stored value per lossy file, and the mean |difference|; measured
/// (max, mean): JPEG 2000 (0, 0), 12-bit JPEG extended (1, 0.0138), 8-bit baseline YBR→RGB
/// (1, 0.0100).
const LOSSY_MAX_ABS: [(&str, f64, f64); 3] = [
    ("pydicom_small/JPEG2000.dcm", 0.0, 0.0),
    ("pydicom_small/JPGExtended.dcm", 1.0, 0.02),
    ("pydicom_small/SC_rgb_jpeg_dcmtk.dcm", 1.0, 0.02),
];

/// Lossy decodes pixel by pixel against the arrays pydicom + pylibjpeg decode
/// (`tests/fixtures/dicom_lossy`, made by `make_dicom_lossy_refs.py`): a transposed, shifted or
/// mis-scaled decode fails even where min, max and mean agree.
#[test]
fn lossy_decodes_match_pydicom_pixel_by_pixel() {
    use std::io::Read;
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/dicom_lossy");
    let manifest: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("manifest.json")).unwrap()).unwrap();
    let files = manifest["files"].as_object().unwrap();
    assert_eq!(files.len(), LOSSY_MAX_ABS.len());
    for (name, max_bound, mean_bound) in LOSSY_MAX_ABS {
        let f = &files[name];
        let mut raw = Vec::new();
        flate2::read::GzDecoder::new(
            std::fs::File::open(dir.join(f["reference"].as_str().unwrap())).unwrap(),
        )
        .read_to_end(&mut raw)
        .unwrap();
        let want: Vec<f64> = match f["dtype"].as_str().unwrap() {
            "uint8" => raw.iter().map(|b| f64::from(*b)).collect(),
            "uint16" => raw.chunks(2).map(|b| f64::from(u16::from_le_bytes([b[0], b[1]]))).collect(),
            "int16" => raw.chunks(2).map(|b| f64::from(i16::from_le_bytes([b[0], b[1]]))).collect(),
            d => panic!("{name}: dtype {d}"),
        };
        let px = read_stored_values(&data(&format!("dicom-transfer-syntaxes/{name}"))).unwrap();
        let shape: Vec<usize> =
            f["shape"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
        assert_eq!(px.shape, shape, "{name}");
        assert_eq!(px.values.len(), want.len(), "{name}");
        let (mut max, mut sum) = (0.0f64, 0.0);
        for (n, w) in want.iter().enumerate() {
            let d = (px.values.get(n).unwrap() - w).abs();
            max = max.max(d);
            sum += d;
        }
        let mean = sum / want.len() as f64;
        eprintln!("{name}: max |ours − pydicom| {max}, mean {mean:.4}");
        assert!(max <= max_bound, "{name}: a value differs by {max} from pydicom's");
        assert!(mean <= mean_bound, "{name}: mean difference {mean}");
    }
}

/// The in-memory decoder gives the same values as the file decoder.
#[test]
fn stored_values_from_memory_match_file() {
    let path = data("dicom-transfer-syntaxes/pydicom_small/MR_small_RLE.dcm");
    let a = read_stored_values(&path).unwrap();
    let b = stored_values_from_memory("MR_small_RLE.dcm", std::fs::read(&path).unwrap()).unwrap();
    assert_eq!(a, b);
}

/// A mosaic file as a series is a 1-slice volume of the stored 384 × 384 tiles (not de-mosaiced).
#[test]
fn mosaic_loads_as_stored_frame() {
    let img =
        only(read_series(&data("dicom-transfer-syntaxes/siemens_mosaic_9ts/9.dcm")).unwrap()).load().unwrap();
    assert_eq!(img.shape, vec![384, 384, 1]);
    let (min, max, _) = img.stats();
    assert_eq!((min, max), (0.0, 2362.0));
}

// ---------------------------------------------------------------------------------------------
// Zips
// ---------------------------------------------------------------------------------------------

fn ct_files() -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<(String, Vec<u8>)> = std::fs::read_dir(data(CT))
        .unwrap()
        .map(|e| {
            let p = e.unwrap().path();
            (file_name(&p), std::fs::read(&p).unwrap())
        })
        .collect();
    v.sort();
    v
}

fn zip_bytes(entries: &[(String, Vec<u8>)]) -> Vec<u8> {
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Deflated);
    for (name, bytes) in entries {
        w.start_file(name.as_str(), opts).unwrap();
        w.write_all(bytes).unwrap();
    }
    w.finish().unwrap().into_inner()
}

fn same_volume(a: &LoadedImage, b: &LoadedImage) {
    assert_eq!(a.shape, b.shape);
    assert_eq!(a.dtype, b.dtype);
    assert_eq!(a.volume().geometry, b.volume().geometry);
    assert!(a.volume().as_slice() == b.volume().as_slice(), "voxel values differ");
}

/// A zip of the CT series (in a sub-folder, with a non-DICOM README) gives the same volume as the
/// folder, from a file on disk and from bytes in memory; the README is listed as skipped.
#[test]
fn zip_of_ct_series_gives_same_volume() {
    let folder = only(read_series(&data(CT)).unwrap()).load().unwrap();
    let mut entries: Vec<(String, Vec<u8>)> =
        ct_files().into_iter().map(|(n, b)| (format!("study/ct/{n}"), b)).collect();
    entries.push(("study/README.txt".into(), b"not an image".to_vec()));
    let bytes = zip_bytes(&entries);
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("dicom_zip_test");
    std::fs::create_dir_all(&dir).unwrap();
    let zpath = dir.join("ct.zip");
    std::fs::write(&zpath, &bytes).unwrap();

    let cand = only(read_series(&zpath).unwrap());
    assert_eq!(cand.skipped.len(), 1);
    assert!(cand.skipped[0].file.ends_with("README.txt"), "{:?}", cand.skipped);
    let zipped = cand.load().unwrap();
    same_volume(&folder, &zipped);
    let names: Vec<String> = sorted_files(&zipped).iter().map(|f| file_name(f)).collect();
    let want: Vec<String> = sorted_files(&folder).iter().map(|f| file_name(f)).collect();
    assert_eq!(names, want);
    assert!(sorted_files(&zipped)[0].starts_with(&zpath));

    let mem = only(read_series_from_memory(vec![("upload.zip".into(), bytes)]).unwrap()).load().unwrap();
    same_volume(&folder, &mem);
}

/// Zip bombs: a highly compressible entry larger than the byte budget, and too many entries.
#[test]
fn zip_limits_are_enforced() {
    let bomb = zip_bytes(&[("zeros.dcm".into(), vec![0u8; 8 << 20])]);
    assert!(bomb.len() < 100_000, "deflate should shrink zeros");
    let limits = ScanLimits { max_zip_entries: 100, max_zip_total_bytes: 1 << 20, ..Default::default() };
    match read_series_from_memory_with(vec![("bomb.zip".into(), bomb.clone())], &limits) {
        Err(DicomError::ZipTooLarge { entry, limit, .. }) => {
            assert_eq!(entry, "zeros.dcm");
            assert_eq!(limit, 1 << 20);
        }
        other => panic!("{other:?}"),
    }
    // Non-DICOM junk is sniffed, not decompressed: the same bomb without a DICOM head under a large
    // declared size still fails on the declared size before reading.
    let many: Vec<(String, Vec<u8>)> = (0..101).map(|i| (format!("f{i}"), vec![1u8])).collect();
    let path = Path::new(env!("CARGO_TARGET_TMPDIR")).join("many.zip");
    std::fs::write(&path, zip_bytes(&many)).unwrap();
    match read_series_with(&path, &limits) {
        Err(DicomError::ZipTooManyEntries { entries, limit, .. }) => assert_eq!((entries, limit), (101, 100)),
        other => panic!("{other:?}"),
    }
    // Within the limits the same budget reads a real file fine.
    let small = zip_bytes(&ct_files()[..1]);
    let ok = ScanLimits { max_zip_entries: 100, max_zip_total_bytes: 1 << 20, ..Default::default() };
    assert_eq!(read_series_from_memory_with(vec![("one.zip".into(), small)], &ok).unwrap().len(), 1);
}

// ---------------------------------------------------------------------------------------------
// Rejections built from the real CT series (in memory)
// ---------------------------------------------------------------------------------------------

fn parse(bytes: &[u8]) -> DefaultDicomObject {
    OpenFileOptions::new().from_reader(&bytes[128..]).unwrap()
}

fn write(obj: &DefaultDicomObject) -> Vec<u8> {
    let mut out = Vec::new();
    obj.write_all(&mut out).unwrap();
    out
}

fn ds(values: &[f64]) -> PrimitiveValue {
    PrimitiveValue::from(values.iter().map(|v| v.to_string()).collect::<Vec<_>>().join("\\"))
}

/// Modify one CT file's data set.
fn edit(bytes: &[u8], f: impl FnOnce(&mut DefaultDicomObject)) -> Vec<u8> {
    let mut obj = parse(bytes);
    f(&mut obj);
    write(&obj)
}

fn load_mem(files: Vec<(String, Vec<u8>)>) -> Result<LoadedImage, DicomError> {
    only(read_series_from_memory(files).unwrap()).load()
}

/// Index of a CT file by name in `ct_files()` (sorted by name: slice000 … slice009).
fn ct_index(files: &[(String, Vec<u8>)], name: &str) -> usize {
    files.iter().position(|(n, _)| n == name).unwrap()
}

#[test]
fn in_memory_ct_series_matches_folder() {
    let folder = only(read_series(&data(CT)).unwrap()).load().unwrap();
    same_volume(&folder, &load_mem(ct_files()).unwrap());
    // Rewriting with dicom-rs keeps the geometry and values.
    let rewritten: Vec<_> = ct_files().into_iter().map(|(n, b)| (n, edit(&b, |_| {}))).collect();
    same_volume(&folder, &load_mem(rewritten).unwrap());
}

#[test]
fn missing_middle_slice_is_a_gap() {
    let mut files = ct_files();
    files.remove(ct_index(&files, "00-slice004.dcm")); // z = 107.5
    match load_mem(files) {
        Err(DicomError::MissingSlices { before, after, step_mm, spacing_mm, missing }) => {
            assert_eq!((before.as_str(), after.as_str()), ("00-slice005.dcm", "00-slice003.dcm"));
            assert_eq!((step_mm, spacing_mm, missing), (4.0, 2.0, 1));
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn duplicated_file_is_a_duplicate_position() {
    let mut files = ct_files();
    let copy = files[ct_index(&files, "00-slice007.dcm")].1.clone();
    files.push(("copy-of-007.dcm".into(), copy));
    match load_mem(files) {
        Err(DicomError::DuplicatePosition { first, second, position_mm }) => {
            let mut pair = [first, second];
            pair.sort();
            assert_eq!(pair, ["00-slice007.dcm".to_string(), "copy-of-007.dcm".to_string()]);
            assert_eq!(position_mm, 101.5);
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn uneven_spacing_is_rejected_beyond_tolerance_only() {
    let shift = |dz: f64| {
        let mut files = ct_files();
        let i = ct_index(&files, "00-slice006.dcm"); // z = 103.5
        files[i].1 = edit(&files[i].1, |o| {
            o.put(DataElement::new(tags::IMAGE_POSITION_PATIENT, VR::DS, ds(&[-250.0, -164.0, 103.5 + dz])));
        });
        load_mem(files)
    };
    // 2 mm spacing: the tolerance is the 0.01 mm floor (1e-3 × 2 mm = 0.002 mm is smaller).
    assert!(shift(0.005).is_ok());
    match shift(0.3) {
        Err(DicomError::UnevenSpacing { before, after, step_mm, spacing_mm, tolerance_mm, rule }) => {
            assert_eq!((before.as_str(), after.as_str()), ("00-slice007.dcm", "00-slice006.dcm"));
            assert_close("step", step_mm, 2.3);
            assert_eq!(spacing_mm, 2.0);
            assert_eq!(tolerance_mm, 0.01);
            assert_eq!(rule, "absolute 0.01 mm");
        }
        other => panic!("{other:?}"),
    }
}

/// Gantry tilt: every slice origin shifts by the same in-plane step, so the k axis is the mean step
/// vector (a sheared grid) and the last voxel sits exactly at the last slice's position; a shift that
/// varies from slice to slice is rejected.
#[test]
fn sheared_stack_keeps_positions_and_inconsistent_shift_is_rejected() {
    let tilt = |dx: &dyn Fn(usize) -> f64| {
        let files: Vec<_> = ct_files()
            .into_iter()
            .enumerate()
            .map(|(i, (n, b))| {
                let m = 9 - i; // position along the normal (slice009 is lowest)
                let z = 115.5 - 2.0 * i as f64;
                let b = edit(&b, |o| {
                    o.put(DataElement::new(
                        tags::IMAGE_POSITION_PATIENT,
                        VR::DS,
                        ds(&[-250.0 + dx(m), -164.0, z]),
                    ));
                });
                (n, b)
            })
            .collect();
        load_mem(files)
    };
    let img = tilt(&|m| 0.5 * m as f64).unwrap();
    let g = &img.volume().geometry;
    assert_close("k spacing", g.spacing[2], (0.25f64 + 4.0).sqrt());
    let last = g.index_to_world([0.0, 0.0, 9.0]);
    for (a, w) in [(0, -250.0 + 4.5), (1, -164.0), (2, 115.5)] {
        assert_close(&format!("last[{a}]"), last[a], w);
    }
    match tilt(&|m| if m == 4 { 0.5 } else { 0.0 }) {
        Err(DicomError::MisalignedSlices { shift_mm, .. }) => assert_close("shift", shift_mm, 0.5),
        other => panic!("{other:?}"),
    }
}

#[test]
fn mixed_orientation_is_rejected() {
    let mut files = ct_files();
    let i = ct_index(&files, "00-slice002.dcm");
    let (c, s) = (0.1f64.cos(), 0.1f64.sin());
    files[i].1 = edit(&files[i].1, |o| {
        o.put(DataElement::new(tags::IMAGE_ORIENTATION_PATIENT, VR::DS, ds(&[c, s, 0.0, -s, c, 0.0])));
    });
    match load_mem(files) {
        Err(DicomError::MixedOrientation { other, other_iop, .. }) => {
            assert_eq!(other, "00-slice002.dcm");
            assert_close("iop", other_iop[1], s);
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn mixed_size_is_rejected() {
    let mut files = ct_files();
    let i = ct_index(&files, "00-slice008.dcm");
    files[i].1 = edit(&files[i].1, |o| {
        o.put(DataElement::new(tags::ROWS, VR::US, PrimitiveValue::from(256u16)));
    });
    match load_mem(files) {
        Err(DicomError::MixedSize { first_size, other, other_size, .. }) => {
            assert_eq!(other, "00-slice008.dcm");
            assert_eq!((first_size, other_size), ([512, 512], [512, 256]));
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn missing_geometry_tag_is_rejected_by_name() {
    let mut files = ct_files();
    let i = ct_index(&files, "00-slice003.dcm");
    files[i].1 = edit(&files[i].1, |o| {
        o.remove_element(tags::IMAGE_POSITION_PATIENT);
    });
    match load_mem(files) {
        Err(e @ DicomError::MissingGeometry { .. }) => {
            let msg = e.to_string();
            assert!(
                msg.contains("00-slice003.dcm") && msg.contains("ImagePositionPatient (0020,0032)"),
                "{msg}"
            );
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn header_only_instance_says_no_pixel_data() {
    let files = ct_files();
    let bytes = edit(&files[0].1, |o| {
        o.remove_element(tags::PIXEL_DATA);
    });
    let cand = only(read_series_from_memory(vec![("header-only.dcm".into(), bytes)]).unwrap());
    assert_eq!(cand.instances[0].rows, 512, "headers are listed without pixels");
    match cand.load() {
        Err(e @ DicomError::NoPixelData { .. }) => {
            assert!(e.to_string().contains("header-only.dcm: no pixel data"), "{e}");
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn truncated_pixel_data_is_an_error() {
    let mut files = ct_files();
    let i = ct_index(&files, "00-slice001.dcm");
    let n = files[i].1.len();
    files[i].1.truncate(n - 1000);
    let err = load_mem(files).unwrap_err();
    assert!(err.to_string().contains("00-slice001.dcm"), "{err}");
}

/// A header claiming far more pixels than its Pixel Data holds (Rows × Columns edited to 16384 × 16384,
/// 2^28 samples, under the 2^30 limit): an error naming the file, found by decoding the instance before
/// the 1 GiB f32 volume is allocated.
#[test]
fn header_claiming_a_huge_image_is_an_error() {
    let files = ct_files();
    let bytes = edit(&files[0].1, |o| {
        o.put(DataElement::new(tags::ROWS, VR::US, PrimitiveValue::from(16384u16)));
        o.put(DataElement::new(tags::COLUMNS, VR::US, PrimitiveValue::from(16384u16)));
    });
    match load_mem(vec![("huge.dcm".into(), bytes.clone())]) {
        Err(e @ DicomError::PixelDataSize { expected, got, .. }) => {
            assert_eq!((expected, got), (16384 * 16384 * 2, 512 * 512 * 2));
            assert!(e.to_string().starts_with("huge.dcm: "), "{e}");
        }
        other => panic!("{other:?}"),
    }
    assert!(matches!(
        stored_values_from_memory("huge.dcm", bytes),
        Err(DicomError::PixelDataSize { expected: 536870912, .. })
    ));
}

#[test]
fn non_dicom_only_input_is_an_error_and_mixed_input_skips() {
    match read_series_from_memory(vec![("a.txt".into(), b"hello".to_vec())]) {
        Err(DicomError::NoDicomFiles { skipped, .. }) => assert_eq!(skipped, 1),
        other => panic!("{other:?}"),
    }
    let mut files = ct_files();
    files.push(("notes.txt".into(), b"hello".to_vec()));
    let cand = only(read_series_from_memory(files).unwrap());
    assert_eq!(cand.skipped.len(), 1);
    assert_eq!(cand.skipped[0].file, Path::new("notes.txt"));
    assert!(cand.load().is_ok());
    // A single non-DICOM path is NotDicom.
    let p = data("dicom-series/PROVENANCE.md");
    assert!(matches!(read_series(&p), Err(DicomError::NotDicom { .. })));
}

/// Two series in one upload are two candidates; the CT and MR load independently.
#[test]
fn two_series_in_one_upload() {
    let mut files = ct_files();
    let mr = std::fs::read_dir(data(MR)).unwrap().next().unwrap().unwrap().path();
    files.push(("mr.dcm".into(), std::fs::read(mr).unwrap()));
    let series = read_series_from_memory(files).unwrap();
    assert_eq!(series.len(), 2);
    let mut n: Vec<usize> = series.iter().map(|s| s.files.len()).collect();
    n.sort();
    assert_eq!(n, [1, 10]);
}

// ---------------------------------------------------------------------------------------------
// Enhanced multi-frame
// ---------------------------------------------------------------------------------------------

fn item(elements: Vec<DataElement<InMemDicomObject>>) -> InMemDicomObject {
    InMemDicomObject::from_element_iter(elements)
}

fn seq(tag: Tag, items: Vec<InMemDicomObject>) -> DataElement<InMemDicomObject> {
    DataElement::new(tag, VR::SQ, DataSetSequence::from(items))
}

/// The ten CT slices packed as one Enhanced CT multi-frame file, frames in the order `order` (indices
/// into `ct_files()`), per-frame PlanePositionSequence (frame `same_as.0` given frame `same_as.1`'s
/// position), shared orientation / measures / rescale.
fn enhanced_ct(order: [usize; 10], same_as: Option<(usize, usize)>) -> Vec<u8> {
    let files = ct_files();
    let mut pixels = Vec::new();
    let mut per_frame = Vec::new();
    for (frame, &i) in order.iter().enumerate() {
        let obj = parse(&files[i].1);
        pixels.extend_from_slice(&obj.element(tags::PIXEL_DATA).unwrap().to_bytes().unwrap());
        let src = match same_as {
            Some((f, other)) if f == frame => parse(&files[order[other]].1),
            _ => obj,
        };
        let ipp = src.element(tags::IMAGE_POSITION_PATIENT).unwrap().to_multi_float64().unwrap();
        per_frame.push(item(vec![seq(
            tags::PLANE_POSITION_SEQUENCE,
            vec![item(vec![DataElement::new(tags::IMAGE_POSITION_PATIENT, VR::DS, ds(&ipp))])],
        )]));
    }
    let shared = item(vec![
        seq(
            tags::PLANE_ORIENTATION_SEQUENCE,
            vec![item(vec![DataElement::new(
                tags::IMAGE_ORIENTATION_PATIENT,
                VR::DS,
                ds(&[1.0, 0.0, 0.0, 0.0, 1.0, 0.0]),
            )])],
        ),
        seq(
            tags::PIXEL_MEASURES_SEQUENCE,
            vec![item(vec![
                DataElement::new(tags::PIXEL_SPACING, VR::DS, ds(&[0.9765625, 0.9765625])),
                DataElement::new(tags::SLICE_THICKNESS, VR::DS, ds(&[2.0])),
            ])],
        ),
        seq(
            tags::PIXEL_VALUE_TRANSFORMATION_SEQUENCE,
            vec![item(vec![
                DataElement::new(tags::RESCALE_INTERCEPT, VR::DS, ds(&[-1024.0])),
                DataElement::new(tags::RESCALE_SLOPE, VR::DS, ds(&[1.0])),
            ])],
        ),
    ]);
    edit(&files[0].1, |o| {
        for t in [
            tags::IMAGE_POSITION_PATIENT,
            tags::IMAGE_ORIENTATION_PATIENT,
            tags::PIXEL_SPACING,
            tags::RESCALE_INTERCEPT,
            tags::RESCALE_SLOPE,
        ] {
            o.remove_element(t);
        }
        o.put(DataElement::new(
            tags::SOP_CLASS_UID,
            VR::UI,
            PrimitiveValue::from("1.2.840.10008.5.1.4.1.1.2.1"),
        ));
        o.put(DataElement::new(tags::NUMBER_OF_FRAMES, VR::IS, PrimitiveValue::from("10")));
        o.put(seq(tags::SHARED_FUNCTIONAL_GROUPS_SEQUENCE, vec![shared]));
        o.put(seq(tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE, per_frame));
        o.put(DataElement::new(tags::PIXEL_DATA, VR::OW, PrimitiveValue::from(pixels)));
    })
}

/// An Enhanced CT of the ten CT slices in a scrambled frame order loads to exactly the classic
/// series' volume; a frame given another frame's position is a duplicate naming both frames.
#[test]
fn enhanced_multiframe_equals_classic_series() {
    let classic = only(read_series(&data(CT)).unwrap()).load().unwrap();
    let bytes = enhanced_ct([3, 9, 0, 6, 1, 8, 4, 2, 7, 5], None);
    let cand = only(read_series_from_memory(vec![("enhanced.dcm".into(), bytes.clone())]).unwrap());
    assert_eq!(cand.instances[0].frames.as_ref().unwrap().len(), 10);
    let img = cand.load().unwrap();
    same_volume(&classic, &img);
    assert_eq!(sorted_files(&img), vec![PathBuf::from("enhanced.dcm")]);
    let px = stored_values_from_memory("enhanced.dcm", bytes).unwrap();
    assert_eq!(px.shape, vec![10, 512, 512]);

    let dup = enhanced_ct([3, 9, 0, 6, 1, 8, 4, 2, 7, 5], Some((4, 2)));
    match load_mem(vec![("enhanced.dcm".into(), dup)]) {
        Err(DicomError::DuplicatePosition { first, second, .. }) => {
            let mut pair = [first, second];
            pair.sort();
            assert_eq!(pair, ["enhanced.dcm [frame 3]".to_string(), "enhanced.dcm [frame 5]".to_string()]);
        }
        other => panic!("{other:?}"),
    }
}

// ---------------------------------------------------------------------------------------------
// The binary
// ---------------------------------------------------------------------------------------------

/// `atlasmorph inspect --json CT MR` prints one object per series that agrees with the reference.
#[test]
fn inspect_json_on_both_series() {
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_atlasmorph"))
        .args(["inspect", "--json"])
        .arg(data(CT))
        .arg(data(MR))
        .output()
        .unwrap();
    assert!(out.status.success(), "stderr: {}", String::from_utf8_lossy(&out.stderr));
    let expected = json("dicom-series/series_expected.json");
    let lines: Vec<Value> =
        String::from_utf8(out.stdout).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 2);
    for (v, key) in lines.iter().zip(["ct_philips_neck_10sl", "mr_siemens_t1_sag_35sl"]) {
        let e = &expected[key];
        assert_eq!(v["source"], "dicom");
        assert_eq!(v["modality"], e["modality"]);
        assert_eq!(v["dtype"], "uint16");
        assert_eq!(v["shape"], e["stacked_shape_ijk"]);
        assert!(v["series_instance_uid"].as_str().unwrap().starts_with("1."));
        for (g, w) in floats(&v["spacing"]).iter().zip(floats(&e["simpleitk_gdcm_check"]["spacing"])) {
            assert_close("spacing", *g, w);
        }
        for (k, ek) in
            [("affine_lps", "affine_lps_ijk_to_xyz"), ("affine_ras", "affine_ras_nifti_convention")]
        {
            for (grow, wrow) in v[k].as_array().unwrap().iter().zip(e[ek].as_array().unwrap()) {
                for (g, w) in floats(grow).iter().zip(floats(wrow)) {
                    assert!((g - w).abs() <= 1e-4 * w.abs().max(1.0), "{key} {k}: {g} vs {w}");
                }
            }
        }
        assert_eq!(
            v["min"].as_f64().unwrap(),
            e["simpleitk_gdcm_check"]["stored_value_min"].as_f64().unwrap()
        );
        assert_eq!(
            v["max"].as_f64().unwrap(),
            e["simpleitk_gdcm_check"]["stored_value_max"].as_f64().unwrap()
        );
        let files: Vec<String> = v["files"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| file_name(Path::new(f.as_str().unwrap())))
            .collect();
        let want: Vec<String> = e["files_sorted_along_normal"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| f.as_str().unwrap().into())
            .collect();
        assert_eq!(files, want);
    }
}

// ---------------------------------------------------------------------------------------------
// Malformed input never panics
// ---------------------------------------------------------------------------------------------

mod malformed {
    use super::*;
    use proptest::prelude::*;

    fn samples() -> Vec<Vec<u8>> {
        [
            "dicom-transfer-syntaxes/pydicom_small/MR_small.dcm",
            "dicom-transfer-syntaxes/pydicom_small/MR_small_implicit.dcm",
            "dicom-transfer-syntaxes/pydicom_small/MR_small_bigendian.dcm",
            "dicom-transfer-syntaxes/pydicom_small/MR_small_RLE.dcm",
            "dicom-transfer-syntaxes/pydicom_small/MR_small_jp2klossless.dcm",
            "dicom-transfer-syntaxes/pydicom_small/JPGExtended.dcm",
            "dicom-transfer-syntaxes/pydicom_small/SC_rgb_jpeg_dcmtk.dcm",
            "dicom-transfer-syntaxes/pydicom_small/image_dfl.dcm",
            "dicom-transfer-syntaxes/pydicom_small/JPEG2000.dcm",
        ]
        .iter()
        .map(|p| std::fs::read(data(p)).unwrap())
        .collect()
    }

    /// Everything a malformed upload can reach: listing, loading, stored-value decoding. A panic fails
    /// the test; so does a panic caught at the codec boundary (LibraryPanic): the inputs tried here must
    /// be rejected by our own checks.
    fn exercise(bytes: Vec<u8>) {
        let no_library_panic = |r: &Result<_, DicomError>| {
            if let Err(e @ DicomError::LibraryPanic { .. }) = r {
                panic!("a codec panicked: {e}");
            }
        };
        match read_series_from_memory(vec![("fuzz.dcm".into(), bytes.clone())]) {
            Ok(series) => {
                for s in series {
                    no_library_panic(&s.load().map(|_| ()));
                }
            }
            Err(e) => no_library_panic(&Err::<(), _>(e)),
        }
        no_library_panic(&stored_values_from_memory("fuzz.dcm", bytes).map(|_| ()));
    }

    proptest! {
        // 96 cases by default; PROPTEST_CASES=N for a longer search.
        #![proptest_config(ProptestConfig {
            cases: std::env::var("PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(96),
            failure_persistence: None,
            ..ProptestConfig::default()
        })]

        #[test]
        fn truncated_files_give_errors_not_panics(which in 0usize..9, cut in 0.0f64..1.0) {
            let mut b = samples().swap_remove(which);
            let n = (b.len() as f64 * cut) as usize;
            b.truncate(n);
            exercise(b);
        }

        #[test]
        fn byte_flipped_files_give_errors_not_panics(
            which in 0usize..9,
            flips in proptest::collection::vec((0.0f64..1.0, any::<u8>()), 1..8),
        ) {
            let mut b = samples().swap_remove(which);
            let n = b.len();
            for (at, v) in flips {
                let i = ((n as f64 * at) as usize).min(n - 1);
                b[i] ^= v | 1;
            }
            exercise(b);
        }
    }

    /// The header region (meta + first elements) is where flips change lengths and VRs; hammer it.
    #[test]
    fn header_region_flips_give_errors_not_panics() {
        let files = samples();
        for b in &files {
            for i in (128..b.len().min(640)).step_by(5) {
                for v in [0x04u8, 0xFF] {
                    let mut c = b.clone();
                    c[i] ^= v;
                    exercise(c);
                }
            }
        }
    }
}
