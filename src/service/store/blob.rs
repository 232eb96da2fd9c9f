//! [`BlobStore`] on a local folder: `DIR/blobs/{key}`, written by rename from `DIR/tmp` so a blob
//! is either absent or complete.
//!
//! Durability order of [`LocalBlobs::put_file`] (every blob: uploads, atlases, results):
//! 1. the source file's modification time is set to now (the start-up sweep,
//!    [`crate::service::sweep`], keeps blobs put after its cut-off even before their row commits)
//!    and its data is fsynced (`sync_all`) — step `{key}:synced`;
//! 2. it is renamed into place (or copied beside the target, fsynced, and renamed) —
//!    `{key}:renamed`;
//! 3. the target's folder is fsynced, and so is every folder up to `blobs/` that the put created,
//!    so the new names survive a power loss — `{key}:done`.
//!
//! Only then does `put_file` return, and only then do callers commit the row that points at the
//! blob (`insert_volume`, `upsert_atlas`, the conditional `succeeded` update of the job). For a
//! job's results ([`crate::service::jobs`]) the steps are: `results/{job}/a{n}:begin` (the
//! attempt's folder is cleared), each file's three steps above in
//! [`crate::service::jobs::RESULT_FILES`] order, `…:stored` (every file is in place), the
//! `succeeded` update (SQLite `synchronous = FULL`: durable at commit), `…:finished`. A crash at
//! any step leaves at most unreferenced files (removed by the next start-up sweep), never a row
//! pointing at a missing or short one; `tests/api/crash.rs` kills the process (`kill -9`) at each
//! named step through the `stall_at` failpoint ([`crate::service::failpoint`]).

use std::path::{Component, Path, PathBuf};

use async_trait::async_trait;

use super::{BlobEntry, BlobReader, BlobStore, StoreError};
use crate::service::failpoint::stall_at;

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

/// Flush a file's data and metadata to the device.
async fn sync_file(path: &Path) -> std::io::Result<()> {
    tokio::fs::File::open(path).await?.sync_all().await
}

/// Set a file's modification time to now, then flush its data and metadata to the device.
async fn stamp_and_sync(path: &Path) -> std::io::Result<()> {
    let path = path.to_path_buf();
    tokio::task::spawn_blocking(move || {
        let f = std::fs::OpenOptions::new().write(true).open(&path)?;
        f.set_modified(std::time::SystemTime::now())?;
        f.sync_all()
    })
    .await
    .map_err(std::io::Error::other)?
}

/// Remove the empty folders under `dir` (not `root` itself), deepest first, that were last changed
/// before `before` (a folder a put has just created is newer); how many.
fn prune(root: &Path, dir: &Path, before: std::time::SystemTime) -> std::io::Result<u64> {
    let mut removed = 0;
    for e in std::fs::read_dir(dir)? {
        let path = e?.path();
        if path.is_dir() {
            removed += prune(root, &path, before)?;
            let empty = std::fs::read_dir(&path)?.next().is_none();
            let old = std::fs::metadata(&path)?.modified()? < before;
            if empty && old && path != root && std::fs::remove_dir(&path).is_ok() {
                removed += 1;
            }
        }
    }
    Ok(removed)
}

/// Every file under `dir` as (key relative to `root`, length, modification time).
fn walk(root: &Path, dir: &Path, out: &mut Vec<BlobEntry>) -> std::io::Result<()> {
    for e in std::fs::read_dir(dir)? {
        let e = e?;
        let meta = e.metadata()?;
        let path = e.path();
        if meta.is_dir() {
            walk(root, &path, out)?;
        } else if let Ok(rel) = path.strip_prefix(root) {
            let key: Vec<String> =
                rel.components().map(|c| c.as_os_str().to_string_lossy().into_owned()).collect();
            out.push(BlobEntry { key: key.join("/"), len: meta.len(), modified: meta.modified()? });
        }
    }
    Ok(())
}

/// Flush a folder's entries (names created or renamed in it) to the device.
async fn sync_dir(path: &Path) -> std::io::Result<()> {
    let path = path.to_path_buf();
    tokio::task::spawn_blocking(move || std::fs::File::open(&path)?.sync_all())
        .await
        .map_err(std::io::Error::other)?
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
        let parent = dst.parent().unwrap_or(&self.root).to_path_buf();
        // The first folder that does not exist yet: from it down, new names need their parent synced.
        let mut first_new = parent.clone();
        while !tokio::fs::try_exists(&first_new).await.unwrap_or(false) && first_new != self.root {
            match first_new.parent() {
                Some(p) => first_new = p.to_path_buf(),
                None => break,
            }
        }
        tokio::fs::create_dir_all(&parent).await.map_err(err)?;
        stamp_and_sync(src).await.map_err(err)?;
        stall_at(&format!("{key}:synced")).await;
        if tokio::fs::rename(src, &dst).await.is_err() {
            // Another file system: copy beside the target, sync it, then rename.
            let part = dst.with_extension("part");
            tokio::fs::copy(src, &part).await.map_err(err)?;
            sync_file(&part).await.map_err(err)?;
            tokio::fs::rename(&part, &dst).await.map_err(err)?;
            let _ = tokio::fs::remove_file(src).await;
        }
        stall_at(&format!("{key}:renamed")).await;
        // The target's folder, then each newly created folder's parent, up to the first that existed.
        let mut dir = parent.as_path();
        loop {
            sync_dir(dir).await.map_err(err)?;
            if dir == first_new || dir == self.root {
                break;
            }
            match dir.parent() {
                Some(p) => dir = p,
                None => break,
            }
        }
        stall_at(&format!("{key}:done")).await;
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

    async fn list(&self) -> Result<Vec<BlobEntry>, StoreError> {
        let root = self.root.clone();
        tokio::task::spawn_blocking(move || {
            let mut out = Vec::new();
            walk(&root, &root, &mut out).map(|()| out)
        })
        .await
        .map_err(|e| StoreError::Blob { key: String::new(), source: std::io::Error::other(e) })?
        .map_err(|source| StoreError::Blob { key: String::new(), source })
    }

    async fn delete(&self, key: &str) -> Result<(), StoreError> {
        let p = self.path(key)?;
        match tokio::fs::remove_file(&p).await {
            Ok(()) => {}
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
            Err(source) => return Err(StoreError::Blob { key: key.into(), source }),
        }
        // Folders left empty go too (a failing remove means not empty, or in use).
        let mut dir = p.parent();
        while let Some(d) = dir {
            if d == self.root || tokio::fs::remove_dir(d).await.is_err() {
                break;
            }
            dir = d.parent();
        }
        Ok(())
    }

    async fn prune_empty_folders(&self, before: std::time::SystemTime) -> Result<u64, StoreError> {
        let root = self.root.clone();
        tokio::task::spawn_blocking(move || prune(&root, &root, before))
            .await
            .map_err(|e| StoreError::Blob { key: String::new(), source: std::io::Error::other(e) })?
            .map_err(|source| StoreError::Blob { key: String::new(), source })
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

    /// Attempt-scoped result keys: a stale attempt that stores (and then removes) its results
    /// leaves the new attempt's files as they were.
    #[tokio::test]
    async fn a_stale_attempt_cannot_touch_the_new_attempts_results() {
        use crate::service::jobs::result_prefix;
        let dir = std::env::temp_dir().join(format!("atlasmorph-attempts-{}", uuid::Uuid::new_v4().simple()));
        let b = LocalBlobs::open(&dir).unwrap();
        let put = |attempt: u64, text: &'static str| {
            let (b, src) = (&b, dir.join(format!("src-{attempt}")));
            async move {
                std::fs::write(&src, text).unwrap();
                b.put_file(&format!("{}/mesh.vtk", result_prefix("job_1", attempt)), &src).await.unwrap();
            }
        };
        put(2, "attempt 2").await;
        // Attempt 1 lost its lease but carries on: it stores its results, then (its end refused)
        // removes them.
        put(1, "attempt 1").await;
        b.delete_prefix(&result_prefix("job_1", 1)).await.unwrap();
        let kept = b.local_path(&format!("{}/mesh.vtk", result_prefix("job_1", 2))).await.unwrap().unwrap();
        assert_eq!(std::fs::read_to_string(kept).unwrap(), "attempt 2");
        assert!(b.local_path(&format!("{}/mesh.vtk", result_prefix("job_1", 1))).await.unwrap().is_none());
        let _ = std::fs::remove_dir_all(dir);
    }
}
