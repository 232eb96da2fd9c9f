#![no_main]
//! Fuzz target: arbitrary bytes (plain or gzip-wrapped NIfTI) into `read_nifti_bytes`, which must
//! return an error or an image and never panic, hang or allocate beyond the input's real content.
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(img) = atlasmorph::io::nifti::read_nifti_bytes(data) {
        // Whatever was accepted must be self-consistent.
        let frames: usize = img.shape.iter().skip(3).product();
        assert_eq!(img.frames.len(), frames);
        let _ = img.stats();
    }
    let _ = atlasmorph::io::nifti::read_nifti_header_bytes(data);
});
