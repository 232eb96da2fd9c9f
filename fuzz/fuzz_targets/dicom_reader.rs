#![no_main]
//! Fuzz target: arbitrary bytes as an uploaded file → series listing, assembly and stored-value
//! decoding. Any panic is a bug (errors are fine). Seed the corpus with the files under
//! `../shared/data/dicom-transfer-syntaxes/` and `../shared/data/dicom-series/`.
use libfuzzer_sys::fuzz_target;

use atlasmorph::io::dicom::{read_series_from_memory, stored_values_from_memory};

fuzz_target!(|data: &[u8]| {
    if let Ok(series) = read_series_from_memory(vec![("fuzz.dcm".to_string(), data.to_vec())]) {
        for s in series {
            let _ = s.load();
        }
    }
    let _ = stored_values_from_memory("fuzz.dcm", data.to_vec());
});
