//! The PACS side against real DICOM peers (issue 11): dcmtk's `echoscu` and `storescu` as senders
//! to `atlasmorph serve`'s DIMSE listener, STOW-RS bodies over HTTP, and what they become (series,
//! volumes, routed jobs). With `CI=true` a missing dcmtk fails these tests instead of skipping them.

#[allow(dead_code)]
#[path = "../api/helpers.rs"]
mod helpers;

mod dimse;
mod orthanc;
mod stow;
mod support;
