//! Enhanced multi-frame instances (Enhanced CT / MR / PET ...): one file, many frames, each frame's
//! position and orientation in the Per-frame Functional Groups (5200,9230), with the Shared Functional
//! Groups (5200,9229) as fallback (PS3.3 C.7.6.16).
//!
//! Each frame becomes one slice of the stack; [`super::series`] then sorts and checks the slices exactly
//! as it does for a classic one-file-per-slice series.

use dicom_core::Tag;
use dicom_dictionary_std::tags;
use dicom_object::InMemDicomObject;

use super::header::{float, floats, rescale, FrameGeometry};

/// The first item of a sequence attribute.
fn first_item(obj: &InMemDicomObject, tag: Tag) -> Option<&InMemDicomObject> {
    obj.get(tag)?.items()?.first()
}

/// The geometry one functional-groups item (per-frame or shared) declares.
fn from_groups(groups: &InMemDicomObject) -> FrameGeometry {
    let position = first_item(groups, tags::PLANE_POSITION_SEQUENCE);
    let orientation = first_item(groups, tags::PLANE_ORIENTATION_SEQUENCE);
    let measures = first_item(groups, tags::PIXEL_MEASURES_SEQUENCE);
    let transform = first_item(groups, tags::PIXEL_VALUE_TRANSFORMATION_SEQUENCE);
    FrameGeometry {
        image_position: position.and_then(|p| floats(p, tags::IMAGE_POSITION_PATIENT)),
        image_orientation: orientation.and_then(|o| floats(o, tags::IMAGE_ORIENTATION_PATIENT)),
        pixel_spacing: measures.and_then(|m| floats(m, tags::PIXEL_SPACING)),
        slice_thickness: measures.and_then(|m| float(m, tags::SLICE_THICKNESS)),
        rescale: transform.and_then(rescale),
    }
}

/// Per-frame geometry of an enhanced multi-frame object, or None when it has no Per-frame Functional
/// Groups Sequence (a classic instance). A per-frame value wins over the shared one.
pub(crate) fn frame_geometries(obj: &InMemDicomObject) -> Option<Vec<FrameGeometry>> {
    let per_frame = obj.get(tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE)?.items()?;
    let shared =
        first_item(obj, tags::SHARED_FUNCTIONAL_GROUPS_SEQUENCE).map(from_groups).unwrap_or_default();
    Some(
        per_frame
            .iter()
            .map(|item| {
                let f = from_groups(item);
                FrameGeometry {
                    image_position: f.image_position.or_else(|| shared.image_position.clone()),
                    image_orientation: f.image_orientation.or_else(|| shared.image_orientation.clone()),
                    pixel_spacing: f.pixel_spacing.or_else(|| shared.pixel_spacing.clone()),
                    slice_thickness: f.slice_thickness.or(shared.slice_thickness),
                    rescale: f.rescale.or(shared.rescale),
                }
            })
            .collect(),
    )
}
