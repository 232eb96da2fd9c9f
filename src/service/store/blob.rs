//! [`BlobStore`] on a local folder: `DIR/blobs/{key}`, written by rename from `DIR/tmp` so a blob
//! is either absent or complete.

use std::path::{Component, Path, PathBuf};

use async_trait::async_trait;

use super::{BlobReader, BlobStore, StoreError};

/// Blobs in a local folder.
pub struct LocalBlobs {
    root: PathBuf,
    scratch: PathBuf,
}

impl LocalBlobs {
    /// Blobs under `data_dir/blobs`, scratch space under `data_dir/tmp` (both created).
    pub fn open(data_dir: &Path) -> Result<Self, StoreError> {
        let root = data_dir.join("blobs");
        let scratch = data_dir.join("tmp");
        for d in [&root, &scratch] {
            std::fs::create_dir_all(d)
                .map_err(|source| StoreError::Blob { key: d.display().to_string(), source })?;
        }
        Ok(Self { root, scratch })
    }

    /// The path of a key; keys are relative paths of plain components only.
    fn path(&self, key: &str) -> Result<PathBuf, StoreError> {
        let rel = Path::new(key);
        if key.is_empty() || !rel.components().all(|c| matches!(c, Component::Normal(_))) {
            return Err(StoreError::BadKey(key.to_string()));
        }
        Ok(self.root.join(rel))
    }
}

/// A string made safe as one path component of a key (tenant names, ids).
pub fn key_safe(s: &str) -> String {
    let cleaned: String =
        s.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '_' }).collect();
    if cleaned.is_empty() {
        "_".into()
    } else {
        cleaned
    }
}

#[async_trait]
impl BlobStore for LocalBlobs {
    async fn put_file(&self, key: &str, src: &Path) -> Result<(), StoreError> {
        let dst = self.path(key)?;
        let err = |source| StoreError::Blob { key: key.to_string(), source };
        if let Some(parent) = dst.parent() {
            tokio::fs::create_dir_all(parent).await.map_err(err)?;
        }
        if tokio::fs::rename(src, &dst).await.is_err() {
            // Another file system: copy beside the target, then rename.
            let part = dst.with_extension("part");
            tokio::fs::copy(src, &part).await.map_err(err)?;
            tokio::fs::rename(&part, &dst).await.map_err(err)?;
            let _ = tokio::fs::remove_file(src).await;
        }
        Ok(())
    }

    async fn local_path(&self, key: &str) -> Result<Option<PathBuf>, StoreError> {
        let p = self.path(key)?;
        Ok(tokio::fs::try_exists(&p).await.unwrap_or(false).then_some(p))
    }

    async fn open(&self, key: &str) -> Result<Option<(u64, BlobReader)>, StoreError> {
        let p = self.path(key)?;
        match tokio::fs::File::open(&p).await {
            Ok(f) => {
                let len =
                    f.metadata().await.map_err(|source| StoreError::Blob { key: key.into(), source })?.len();
                Ok(Some((len, Box::pin(f))))
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(source) => Err(StoreError::Blob { key: key.into(), source }),
        }
    }

    async fn delete_prefix(&self, prefix: &str) -> Result<(), StoreError> {
        let p = self.path(prefix)?;
        match tokio::fs::remove_dir_all(&p).await {
            Ok(()) => Ok(()),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
            Err(source) => Err(StoreError::Blob { key: prefix.into(), source }),
        }
    }

    fn scratch(&self) -> PathBuf {
        self.scratch.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_cannot_leave_the_store() {
        let dir = std::env::temp_dir().join(format!("atlasmorph-blobs-{}", std::process::id()));
        let b = LocalBlobs::open(&dir).unwrap();
        assert!(b.path("volumes/x/image.nii").is_ok());
        for bad in ["", "../x", "/etc/passwd", "a/../../b", "./a"] {
            assert!(b.path(bad).is_err(), "{bad}");
        }
        assert_eq!(key_safe("../t en"), "___t_en");
        let _ = std::fs::remove_dir_all(dir);
    }
}
