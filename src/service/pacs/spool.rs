//! The spool: received instances on this node's disk, one folder per series, one file per SOP
//! Instance UID (`DATA_DIR/dicom-spool/<tenant>/<SeriesInstanceUID>/<SOPInstanceUID>.dcm`; the
//! tenant folder is a digest of its name). Files arrive in `tmp/` and are renamed into place, so a
//! series folder only ever holds whole instances. The rows that say what is here are in the store
//! (`dicom_instances`, `dicom_series`), so a restart finds the same state.

use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use crate::io::dicom::identity::is_valid_uid;

/// Folder of the spool under the data folder.
pub const SPOOL_FOLDER: &str = "dicom-spool";
/// File holding this node's id under the data folder.
pub const NODE_ID_FILE: &str = "node-id";

/// The spool of this node.
#[derive(Debug, Clone)]
pub struct Spool {
    root: PathBuf,
}

/// Why the spool refused.
#[derive(Debug, thiserror::Error)]
pub enum SpoolError {
    /// A file operation failed.
    #[error("spool {path}: {source}")]
    Io {
        /// What.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// A UID that cannot name a file.
    #[error("'{0}' is not a DICOM UID (digits and dots, at most 64 characters)")]
    BadUid(String),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> SpoolError + '_ {
    move |source| SpoolError::Io { path: path.to_path_buf(), source }
}

impl Spool {
    /// The spool under `data_dir` (created).
    pub fn open(data_dir: &Path) -> Result<Self, SpoolError> {
        let root = data_dir.join(SPOOL_FOLDER);
        let tmp = root.join("tmp");
        std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
        Ok(Self { root })
    }

    /// A new file name for an arriving instance.
    pub fn incoming(&self) -> PathBuf {
        self.root.join("tmp").join(format!("{}.part", uuid::Uuid::new_v4().simple()))
    }

    /// The folder of a series.
    pub fn series_dir(&self, tenant: &str, series_uid: &str) -> Result<PathBuf, SpoolError> {
        if !is_valid_uid(series_uid) {
            return Err(SpoolError::BadUid(series_uid.to_string()));
        }
        let digest = Sha256::digest(tenant.as_bytes());
        let tenant_dir: String = digest.iter().take(8).map(|b| format!("{b:02x}")).collect();
        Ok(self.root.join(tenant_dir).join(series_uid))
    }

    /// Move an arrived file into its series folder (replacing an earlier file of the same
    /// instance); its final path.
    pub fn file_into(
        &self,
        from: &Path,
        tenant: &str,
        series_uid: &str,
        sop_uid: &str,
    ) -> Result<PathBuf, SpoolError> {
        if !is_valid_uid(sop_uid) {
            return Err(SpoolError::BadUid(sop_uid.to_string()));
        }
        let dir = self.series_dir(tenant, series_uid)?;
        std::fs::create_dir_all(&dir).map_err(io(&dir))?;
        let to = dir.join(format!("{sop_uid}.dcm"));
        std::fs::rename(from, &to).map_err(io(&to))?;
        Ok(to)
    }

    /// Remove a series folder.
    pub fn remove_series(&self, tenant: &str, series_uid: &str) -> Result<(), SpoolError> {
        let dir = self.series_dir(tenant, series_uid)?;
        match std::fs::remove_dir_all(&dir) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                Err(SpoolError::Io { path: dir, source: e })
            }
            _ => Ok(()),
        }
    }
}

/// This node's id: made once and kept in the data folder, so that a restart claims the series its
/// spool holds (and another node never claims them).
pub fn node_id(data_dir: &Path) -> Result<String, SpoolError> {
    let path = data_dir.join(NODE_ID_FILE);
    match std::fs::read_to_string(&path) {
        Ok(id) if !id.trim().is_empty() => Ok(id.trim().to_string()),
        _ => {
            let id = format!("node_{}", uuid::Uuid::new_v4().simple());
            let tmp = path.with_extension("tmp");
            std::fs::write(&tmp, &id).map_err(io(&tmp))?;
            std::fs::rename(&tmp, &path).map_err(io(&path))?;
            Ok(id)
        }
    }
}

/// Hex SHA-256 of a file, read in blocks.
pub fn sha256_file(path: &Path) -> Result<(String, u64), SpoolError> {
    use std::io::Read;
    let mut f = std::fs::File::open(path).map_err(io(path))?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 16];
    let mut n_total = 0u64;
    loop {
        let n = f.read(&mut buf).map_err(io(path))?;
        if n == 0 {
            break;
        }
        n_total += n as u64;
        hasher.update(&buf[..n]);
    }
    Ok((crate::service::auth::hex(&hasher.finalize()), n_total))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn files_land_in_their_series_folder_and_bad_uids_are_refused() {
        let dir = std::env::temp_dir().join(format!("spool-{}", uuid::Uuid::new_v4().simple()));
        let spool = Spool::open(&dir).unwrap();
        let f = spool.incoming();
        std::fs::write(&f, b"x").unwrap();
        let to = spool.file_into(&f, "t", "1.2.3", "1.2.3.4").unwrap();
        assert_eq!(to, spool.series_dir("t", "1.2.3").unwrap().join("1.2.3.4.dcm"));
        assert!(to.exists() && !f.exists());
        assert_ne!(spool.series_dir("t", "1.2.3").unwrap(), spool.series_dir("u", "1.2.3").unwrap());
        assert!(matches!(spool.series_dir("t", "../etc"), Err(SpoolError::BadUid(_))));
        assert!(matches!(spool.file_into(&to, "t", "1.2.3", "a/b"), Err(SpoolError::BadUid(_))));
        spool.remove_series("t", "1.2.3").unwrap();
        assert!(!to.exists());
        let id = node_id(&dir).unwrap();
        assert_eq!(node_id(&dir).unwrap(), id, "the node id is kept");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
