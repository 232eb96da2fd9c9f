//! Series assembly: slices sorted along the slice normal, spacing from positions, geometry checks,
//! pixels decoded and rescaled into an f32 [`Volume`] (LPS mm).
//!
//! Conventions (as SimpleITK/GDCM and dcm2niix, see `series_expected.json`): with ImageOrientationPatient
//! `[r; c]` (row direction r, column direction c) and normal `n = r × c`,
//! - voxel index i runs along r (the columns of the pixel matrix), step PixelSpacing\[1\];
//! - j runs along c (the rows), step PixelSpacing\[0\];
//! - k runs along n: slices sorted by `ImagePositionPatient · n` ascending, the origin is the first
//!   slice's ImagePositionPatient, and the k spacing is the mean step of those projections — never
//!   SliceThickness or SpacingBetweenSlices, which are often wrong (negative, or thickness ≠ spacing).
//!   When the slice origins also shift in-plane by the same amount each step (gantry tilt), the k axis
//!   is the mean step vector instead of n (a sheared grid), so every voxel stays where the scanner put it.
//! - A single-frame series of ONE slice has no positions to measure: its k spacing is SliceThickness,
//!   else |SpacingBetweenSlices|, else 1 mm.
//!
//! A series is rejected, with the files named, when slices are missing (a step of more than 1.5× the
//! median step), two share a position, the steps differ by more than `max(1e-3 × spacing, 0.01 mm)`,
//! the orientations differ by more than 1e-3 in any cosine, sizes, pixel formats or pixel spacings
//! differ, or a slice lacks ImagePositionPatient, ImageOrientationPatient or PixelSpacing.

use std::path::PathBuf;

use rayon::prelude::*;

use super::header::{names, InstanceHeader, Rescale};
use super::pixels::{decode_object, StoredPixels, MAX_SAMPLES};
use super::scan::parse_source;
use super::{DicomError, SeriesCandidate};
use crate::io::{ImageSource, LoadedImage};
use crate::volume::{Geometry, Volume};

/// Largest allowed difference of any direction cosine between slices of one stack.
pub const ORIENTATION_TOL: f64 = 1e-3;
/// Relative tolerance on slice steps (and on pixel spacing between slices).
pub const SPACING_REL_TOL: f64 = 1e-3;
/// Absolute tolerance on slice steps (mm): the floor under the relative tolerance.
pub const SPACING_ABS_TOL_MM: f64 = 0.01;
/// Slices closer than this along the normal (mm) are at the same position.
pub const DUPLICATE_TOL_MM: f64 = 1e-3;
/// A step larger than this many median steps is a gap (missing slices), not uneven spacing.
pub const GAP_RATIO: f64 = 1.5;

/// One 2-D slice of the stack: a classic instance, or one frame of an enhanced multi-frame instance.
struct Slice {
    inst: usize,
    frame: usize,
    label: String,
    position: [f64; 3],
    iop: [f64; 6],
    row: [f64; 3],
    col: [f64; 3],
    pixel_spacing: [f64; 2],
    thickness: Option<f64>,
    rescale: Rescale,
    proj: f64,
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn scale(a: [f64; 3], s: f64) -> [f64; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}

fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}

/// A slice's validated geometry: position (LPS mm), IOP as stored, unit row and column directions,
/// PixelSpacing (row spacing, column spacing; mm).
type PlaneGeometry = ([f64; 3], [f64; 6], [f64; 3], [f64; 3], [f64; 2]);

/// The geometry tags of one slice, validated: position, normalised (row, column) cosines, spacing.
fn validate_geometry(
    label: &str,
    ipp: Option<&Vec<f64>>,
    iop: Option<&Vec<f64>>,
    ps: Option<&Vec<f64>>,
) -> Result<PlaneGeometry, DicomError> {
    let mut missing = Vec::new();
    if ipp.is_none() {
        missing.push(names::IPP);
    }
    if iop.is_none() {
        missing.push(names::IOP);
    }
    if ps.is_none() {
        missing.push(names::PIXEL_SPACING);
    }
    let (Some(ipp), Some(iop), Some(ps)) = (ipp, iop, ps) else {
        return Err(DicomError::MissingGeometry { file: label.to_string(), tags: missing });
    };
    let invalid = |tag, problem: String| DicomError::InvalidTag { file: label.to_string(), tag, problem };
    let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
    let position: [f64; 3] = match ipp.as_slice() {
        [x, y, z] if finite(ipp) => [*x, *y, *z],
        _ => return Err(invalid(names::IPP, format!("need 3 finite numbers, got {ipp:?}"))),
    };
    let stored: [f64; 6] = match iop.as_slice() {
        [a, b, c, d, e, f] if finite(iop) => [*a, *b, *c, *d, *e, *f],
        _ => return Err(invalid(names::IOP, format!("need 6 finite numbers, got {iop:?}"))),
    };
    let (r, c) = ([stored[0], stored[1], stored[2]], [stored[3], stored[4], stored[5]]);
    let (nr, nc) = (norm(r), norm(c));
    if !(0.9..=1.1).contains(&nr) || !(0.9..=1.1).contains(&nc) {
        return Err(invalid(names::IOP, format!("direction cosines are not unit vectors: {stored:?}")));
    }
    let (r, c) = (scale(r, 1.0 / nr), scale(c, 1.0 / nc));
    if dot(r, c).abs() > 1e-2 {
        return Err(invalid(names::IOP, format!("row and column directions are not orthogonal: {stored:?}")));
    }
    let spacing: [f64; 2] = match ps.as_slice() {
        [a, b, ..] if a.is_finite() && b.is_finite() && *a > 0.0 && *b > 0.0 => [*a, *b],
        _ => return Err(invalid(names::PIXEL_SPACING, format!("need 2 positive numbers, got {ps:?}"))),
    };
    Ok((position, stored, r, c, spacing))
}

/// The slices of a series (one per classic instance, one per frame of an enhanced instance).
fn slices(instances: &[InstanceHeader]) -> Result<Vec<Slice>, DicomError> {
    let mut out = Vec::new();
    for (inst, h) in instances.iter().enumerate() {
        let label = h.label();
        match &h.frames {
            Some(frames) => {
                if frames.len() != h.number_of_frames as usize {
                    return Err(DicomError::InvalidTag {
                        file: label,
                        tag: names::PER_FRAME,
                        problem: format!(
                            "{} items but NumberOfFrames is {}",
                            frames.len(),
                            h.number_of_frames
                        ),
                    });
                }
                for (frame, fg) in frames.iter().enumerate() {
                    let label = format!("{label} [frame {}]", frame + 1);
                    let (position, iop, row, col, pixel_spacing) = validate_geometry(
                        &label,
                        fg.image_position.as_ref().or(h.image_position.as_ref()),
                        fg.image_orientation.as_ref().or(h.image_orientation.as_ref()),
                        fg.pixel_spacing.as_ref().or(h.pixel_spacing.as_ref()),
                    )?;
                    let rescale = fg.rescale.or(h.rescale).unwrap_or_default();
                    let thickness = fg.slice_thickness.or(h.slice_thickness);
                    out.push(Slice {
                        inst,
                        frame,
                        label,
                        position,
                        iop,
                        row,
                        col,
                        pixel_spacing,
                        thickness,
                        rescale,
                        proj: 0.0,
                    });
                }
            }
            None => {
                if h.number_of_frames > 1 {
                    return Err(DicomError::MissingGeometry { file: label, tags: vec![names::PER_FRAME] });
                }
                let (position, iop, row, col, pixel_spacing) = validate_geometry(
                    &label,
                    h.image_position.as_ref(),
                    h.image_orientation.as_ref(),
                    h.pixel_spacing.as_ref(),
                )?;
                out.push(Slice {
                    inst,
                    frame: 0,
                    label,
                    position,
                    iop,
                    row,
                    col,
                    pixel_spacing,
                    thickness: h.slice_thickness.or(h.spacing_between_slices.map(f64::abs)),
                    rescale: h.rescale.unwrap_or_default(),
                    proj: 0.0,
                });
            }
        }
    }
    Ok(out)
}

/// Same size and pixel format throughout.
fn check_formats(instances: &[InstanceHeader]) -> Result<(), DicomError> {
    let Some(first) = instances.first() else { return Ok(()) };
    for h in &instances[1..] {
        if (h.rows, h.columns) != (first.rows, first.columns) {
            return Err(DicomError::MixedSize {
                first: first.label(),
                first_size: [first.columns, first.rows],
                other: h.label(),
                other_size: [h.columns, h.rows],
            });
        }
        if (h.samples_per_pixel, h.bits_allocated, h.pixel_representation)
            != (first.samples_per_pixel, first.bits_allocated, first.pixel_representation)
        {
            return Err(DicomError::MixedPixelFormat {
                first: first.label(),
                first_format: first.format_text(),
                other: h.label(),
                other_format: h.format_text(),
            });
        }
    }
    Ok(())
}

/// The tolerance on a step of a series with spacing `nominal`, and which rule gave it.
pub fn step_tolerance(nominal: f64) -> (f64, &'static str) {
    let rel = SPACING_REL_TOL * nominal.abs();
    if rel >= SPACING_ABS_TOL_MM {
        (rel, "relative 1e-3 of the spacing")
    } else {
        (SPACING_ABS_TOL_MM, "absolute 0.01 mm")
    }
}

/// Sorted slices' k axis: (unit direction, spacing in mm). Checks duplicates, gaps, evenness, shear.
fn k_axis(sorted: &[Slice], normal: [f64; 3]) -> Result<([f64; 3], f64), DicomError> {
    if sorted.len() == 1 {
        let t = sorted[0].thickness.filter(|t| t.is_finite() && *t > 0.0).unwrap_or(1.0);
        return Ok((normal, t));
    }
    let pairs = || sorted.windows(2).filter_map(|w| Some((w.first()?, w.get(1)?)));
    for (a, b) in pairs() {
        if b.proj - a.proj < DUPLICATE_TOL_MM {
            return Err(DicomError::DuplicatePosition {
                first: a.label.clone(),
                second: b.label.clone(),
                position_mm: a.proj,
            });
        }
    }
    let mut steps: Vec<f64> = pairs().map(|(a, b)| b.proj - a.proj).collect();
    steps.sort_by(f64::total_cmp);
    let nominal = steps[steps.len() / 2];
    let (tol, rule) = step_tolerance(nominal);
    for (a, b) in pairs() {
        let step = b.proj - a.proj;
        if (step - nominal).abs() <= tol {
            continue;
        }
        if step > GAP_RATIO * nominal {
            return Err(DicomError::MissingSlices {
                before: a.label.clone(),
                after: b.label.clone(),
                step_mm: step,
                spacing_mm: nominal,
                missing: ((step / nominal).round() as usize).saturating_sub(1).max(1),
            });
        }
        return Err(DicomError::UnevenSpacing {
            before: a.label.clone(),
            after: b.label.clone(),
            step_mm: step,
            spacing_mm: nominal,
            tolerance_mm: tol,
            rule,
        });
    }
    let n = sorted.len() as f64 - 1.0;
    let (first, last) = (&sorted[0], &sorted[sorted.len() - 1]);
    let spacing = (last.proj - first.proj) / n;
    // In-plane shift per step (gantry tilt): must be the same for every step.
    let shift = |a: &Slice, b: &Slice| {
        let d = sub(b.position, a.position);
        sub(d, scale(normal, dot(d, normal)))
    };
    let mean_shift = scale(shift(first, last), 1.0 / n);
    for (a, b) in pairs() {
        let s = shift(a, b);
        if norm(sub(s, mean_shift)) > tol {
            return Err(DicomError::MisalignedSlices {
                before: a.label.clone(),
                after: b.label.clone(),
                shift_mm: norm(s),
                mean_shift_mm: norm(mean_shift),
                tolerance_mm: tol,
            });
        }
    }
    if norm(mean_shift) <= 1e-4 * spacing {
        return Ok((normal, spacing));
    }
    let step = scale(sub(last.position, first.position), 1.0 / n);
    let len = norm(step);
    Ok((scale(step, 1.0 / len), len))
}

/// Sort, check and measure the stack; decode and rescale its pixels.
pub(crate) fn assemble(candidate: &SeriesCandidate) -> Result<LoadedImage, DicomError> {
    let instances = &candidate.instances;
    let uid = &candidate.series_instance_uid;
    let first = instances.first().ok_or_else(|| DicomError::EmptySeries(uid.clone()))?;
    check_formats(instances)?;
    let mut slices = slices(instances)?;
    let s0 = slices.first().ok_or_else(|| DicomError::EmptySeries(uid.clone()))?;
    let (row, col, iop0, ps0, label0) = (s0.row, s0.col, s0.iop, s0.pixel_spacing, s0.label.clone());
    for s in &slices {
        let diff =
            (0..3).map(|a| (s.row[a] - row[a]).abs().max((s.col[a] - col[a]).abs())).fold(0.0, f64::max);
        if diff > ORIENTATION_TOL {
            return Err(DicomError::MixedOrientation {
                first: label0,
                first_iop: iop0.to_vec(),
                other: s.label.clone(),
                other_iop: s.iop.to_vec(),
            });
        }
        let rel = |a: f64, b: f64| (a - b).abs() / a.abs().max(b.abs());
        if rel(s.pixel_spacing[0], ps0[0]) > SPACING_REL_TOL
            || rel(s.pixel_spacing[1], ps0[1]) > SPACING_REL_TOL
        {
            return Err(DicomError::MixedPixelSpacing {
                first: label0,
                first_spacing: ps0,
                other: s.label.clone(),
                other_spacing: s.pixel_spacing,
            });
        }
    }
    let normal = cross(row, col);
    let normal = scale(normal, 1.0 / norm(normal));
    for s in &mut slices {
        s.proj = dot(s.position, normal);
    }
    slices.sort_by(|a, b| a.proj.total_cmp(&b.proj).then_with(|| a.label.cmp(&b.label)));
    let (kdir, kspacing) = k_axis(&slices, normal)?;

    let (cols, rows, nk) = (first.columns as usize, first.rows as usize, slices.len());
    let spp = first.samples_per_pixel.max(1) as usize;
    let direction = [[row[0], col[0], kdir[0]], [row[1], col[1], kdir[1]], [row[2], col[2], kdir[2]]];
    let geometry =
        Geometry::with_direction([cols, rows, nk], [ps0[1], ps0[0], kspacing], slices[0].position, direction)
            .map_err(|source| DicomError::Geometry { series: uid.clone(), source })?;

    let samples = (cols * rows * spp) as u64 * nk as u64;
    if samples > MAX_SAMPLES {
        return Err(DicomError::TooLarge {
            what: format!("series {uid}"),
            voxels: samples,
            limit: MAX_SAMPLES,
        });
    }
    let data = decode_stack(instances, &slices, rows * cols, spp)?;
    let frames = if spp == 1 {
        vec![volume(uid, geometry, data)?]
    } else {
        let plane = rows * cols;
        (0..spp)
            .map(|c| {
                let comp: Vec<f32> = data
                    .chunks_exact(plane * spp)
                    .flat_map(|k| &k[c * plane..(c + 1) * plane])
                    .copied()
                    .collect();
                volume(uid, geometry.clone(), comp)
            })
            .collect::<Result<_, _>>()?
    };
    let mut shape = vec![cols, rows, nk];
    if spp > 1 {
        shape.push(spp);
    }
    let mut files: Vec<PathBuf> = Vec::new();
    for s in &slices {
        let f = &instances[s.inst].file;
        if files.last() != Some(f) && !files.contains(f) {
            files.push(f.clone());
        }
    }
    Ok(LoadedImage {
        frames,
        shape,
        dtype: super::header::dtype_name(first.bits_allocated, first.pixel_representation),
        source: ImageSource::Dicom {
            series_instance_uid: uid.clone(),
            modality: candidate.modality.clone(),
            files,
        },
    })
}

fn volume(uid: &str, geometry: Geometry, data: Vec<f32>) -> Result<Volume, DicomError> {
    Volume::from_vec(geometry, data).map_err(|e| match e {
        crate::volume::VolumeError::Geometry(source) => {
            DicomError::Geometry { series: uid.to_string(), source }
        }
        other => DicomError::Decode { file: format!("series {uid}"), message: other.to_string() },
    })
}

/// Decode every instance once (in parallel) and write each slice's rescaled samples into its k plane.
/// Layout of the result: `[k][sample][j][i]`, i fastest.
///
/// The volume is sized from the headers, which can claim any Rows × Columns; the first slice's instance
/// is therefore decoded before the volume is allocated, so that a header whose pixel data does not hold
/// the image it claims fails without allocating it (up to [`MAX_SAMPLES`] f32).
fn decode_stack(
    instances: &[InstanceHeader],
    sorted: &[Slice],
    plane: usize,
    spp: usize,
) -> Result<Vec<f32>, DicomError> {
    let Some(first) = sorted.first().map(|s| s.inst) else { return Ok(Vec::new()) };
    let first_px = decode_instance(&instances[first], plane, spp)?;
    let mut data = vec![0f32; plane * spp * sorted.len()];
    // Group the k planes by instance so that a multi-frame file is decoded once.
    let mut groups: Vec<Vec<(usize, Rescale, &mut [f32])>> =
        (0..instances.len()).map(|_| Vec::new()).collect();
    for (chunk, s) in data.chunks_mut(plane * spp).zip(sorted) {
        groups[s.inst].push((s.frame, s.rescale, chunk));
    }
    fill(&first_px, &instances[first].label(), std::mem::take(&mut groups[first]), plane, spp)?;
    drop(first_px);
    groups.into_par_iter().enumerate().filter(|(_, g)| !g.is_empty()).try_for_each(|(inst, group)| {
        let px = decode_instance(&instances[inst], plane, spp)?;
        fill(&px, &instances[inst].label(), group, plane, spp)
    })?;
    Ok(data)
}

/// Parse and decode one instance; its size and samples per pixel must be the series'.
fn decode_instance(h: &InstanceHeader, plane: usize, spp: usize) -> Result<StoredPixels, DicomError> {
    let label = h.label();
    let obj = parse_source(&h.file, &h.source, false, h.max_inflated_bytes())?.ok_or_else(|| {
        DicomError::Parse { file: h.file.clone(), message: "DICM magic no longer present".into() }
    })?;
    let px = decode_object(&obj, &label)?;
    if (px.rows, px.columns, px.samples_per_pixel) != (h.rows as usize, h.columns as usize, spp) {
        return Err(DicomError::PixelDataSize {
            file: label,
            expected: (plane * spp) as u64,
            got: px.frame_len() as u64,
        });
    }
    Ok(px)
}

/// Write the rescaled samples of the given frames of one decoded instance into their k planes.
fn fill(
    px: &StoredPixels,
    label: &str,
    group: Vec<(usize, Rescale, &mut [f32])>,
    plane: usize,
    spp: usize,
) -> Result<(), DicomError> {
    let frame_len = plane * spp;
    for (frame, rescale, chunk) in group {
        if frame >= px.frames {
            return Err(DicomError::PixelDataSize {
                file: label.to_string(),
                expected: ((frame + 1) * frame_len) as u64,
                got: px.values.len() as u64,
            });
        }
        let base = frame * frame_len;
        for p in 0..plane {
            for c in 0..spp {
                let v = px.values.get(base + p * spp + c).unwrap_or(0.0);
                chunk[c * plane + p] = (rescale.slope * v + rescale.intercept) as f32;
            }
        }
    }
    Ok(())
}
