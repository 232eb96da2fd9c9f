//! The transfer syntaxes and SOP classes this reader takes in: what a DICOM listener accepts at
//! negotiation (anything else is refused there, so that the sender transcodes or sends elsewhere).

/// Transfer syntaxes whose pixel data [`super::pixels`] decodes: (UID, name).
pub const DECODED_TRANSFER_SYNTAXES: [(&str, &str); 13] = [
    ("1.2.840.10008.1.2.1", "Explicit VR Little Endian"),
    ("1.2.840.10008.1.2", "Implicit VR Little Endian"),
    ("1.2.840.10008.1.2.1.99", "Deflated Explicit VR Little Endian"),
    ("1.2.840.10008.1.2.5", "RLE Lossless"),
    ("1.2.840.10008.1.2.4.50", "JPEG Baseline (Process 1)"),
    ("1.2.840.10008.1.2.4.51", "JPEG Extended (Process 2 & 4)"),
    ("1.2.840.10008.1.2.4.57", "JPEG Lossless, Non-Hierarchical (Process 14)"),
    ("1.2.840.10008.1.2.4.70", "JPEG Lossless, First-Order Prediction (Process 14, SV1)"),
    ("1.2.840.10008.1.2.4.90", "JPEG 2000 Image Compression (Lossless Only)"),
    ("1.2.840.10008.1.2.4.91", "JPEG 2000 Image Compression"),
    ("1.2.840.10008.1.2.4.201", "High-Throughput JPEG 2000 (Lossless Only)"),
    ("1.2.840.10008.1.2.4.202", "High-Throughput JPEG 2000 with RPCL Options (Lossless Only)"),
    ("1.2.840.10008.1.2.4.203", "High-Throughput JPEG 2000"),
];

/// Image storage SOP classes whose series become volumes: (UID, name).
pub const IMAGE_STORAGE_SOP_CLASSES: [(&str, &str); 4] = [
    ("1.2.840.10008.5.1.4.1.1.4", "MR Image Storage"),
    ("1.2.840.10008.5.1.4.1.1.4.1", "Enhanced MR Image Storage"),
    ("1.2.840.10008.5.1.4.1.1.2", "CT Image Storage"),
    ("1.2.840.10008.5.1.4.1.1.2.1", "Enhanced CT Image Storage"),
];

/// The Verification SOP class (C-ECHO).
pub const VERIFICATION_SOP_CLASS: &str = "1.2.840.10008.1.1";

/// Whether instances of `sop_class_uid` are taken in.
pub fn is_image_storage(sop_class_uid: &str) -> bool {
    IMAGE_STORAGE_SOP_CLASSES.iter().any(|(u, _)| *u == sop_class_uid)
}

/// Whether `ts` is one of [`DECODED_TRANSFER_SYNTAXES`].
pub fn is_decoded(ts: &str) -> bool {
    DECODED_TRANSFER_SYNTAXES.iter().any(|(u, _)| *u == ts)
}

#[cfg(test)]
mod tests {
    use super::*;
    use dicom_transfer_syntax_registry::TransferSyntaxIndex;
    use dicom_transfer_syntax_registry::TransferSyntaxRegistry;

    #[test]
    fn every_listed_syntax_is_known_to_the_registry_by_that_name() {
        for (uid, name) in DECODED_TRANSFER_SYNTAXES {
            let ts = TransferSyntaxRegistry.get(uid).unwrap_or_else(|| panic!("{uid} unknown"));
            assert!(!ts.is_unsupported(), "{uid} {name}");
        }
        assert!(!is_decoded("1.2.840.10008.1.2.4.80"), "JPEG-LS has no decoder in this build");
        assert!(is_image_storage("1.2.840.10008.5.1.4.1.1.4") && !is_image_storage(VERIFICATION_SOP_CLASS));
    }
}
