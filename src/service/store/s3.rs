//! [`BlobStore`] on S3 (or any S3-compatible server) through the `object_store` crate:
//! `blob_url = "s3://bucket/prefix"`, the endpoint, region and credentials from the usual `AWS_*`
//! variables (`AWS_ENDPOINT_URL` or `AWS_ENDPOINT`, `AWS_REGION` or `AWS_DEFAULT_REGION`,
//! `AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`, `AWS_SESSION_TOKEN`; `AWS_ALLOW_HTTP=true` for a
//! plain-http endpoint; path-style requests unless `AWS_VIRTUAL_HOSTED_STYLE_REQUEST=true`).
//!
//! A put streams the file as a multipart upload in [`PART_BYTES`] parts, [`UPLOAD_CONCURRENCY`] at
//! a time, so memory stays at a few parts whatever the file's size; S3 makes the object visible
//! only when the upload completes, so a blob is absent or complete, as on the local store (and a
//! crashed upload leaves no object, only parts that the bucket's lifecycle rule for incomplete
//! uploads removes). [`BlobStore::local_path`] downloads a blob once into `DATA_DIR/blob-cache`
//! (ranged requests of [`PART_BYTES`], [`DOWNLOAD_CONCURRENCY`] at a time), named by the key and
//! the object's ETag (so a replaced object is fetched again) and ending in the key's file name, and
//! keeps at most `blob_cache_bytes` of them (least recently used first out); scratch space stays on local disk.

use std::path::{Path as FsPath, PathBuf};
use std::sync::Arc;

use async_trait::async_trait;
use futures_util::{StreamExt, TryStreamExt};
use object_store::aws::AmazonS3Builder;
use object_store::path::Path;
use object_store::{ObjectStore, ObjectStoreExt, WriteMultipart};
use sha2::{Digest, Sha256};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

use super::{BlobEntry, BlobReader, BlobStore, StoreError};
use crate::service::auth::hex;
use crate::service::failpoint::stall_at;

/// Bytes of one multipart-upload part and of one ranged download request (S3's smallest part is
/// 5 MiB, except the last).
pub const PART_BYTES: usize = 8 << 20;

/// Parts of one upload in flight at once.
pub const UPLOAD_CONCURRENCY: usize = 4;

/// Ranged requests of one download in flight at once.
pub const DOWNLOAD_CONCURRENCY: usize = 4;

/// Why a `blob_url` cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum BlobUrlError {
    /// Not `s3://bucket[/prefix]`.
    #[error("blob_url '{0}' is not s3://BUCKET or s3://BUCKET/PREFIX")]
    Syntax(String),
    /// The S3 client could not be configured.
    #[error("blob_url '{url}': {source}")]
    Client { url: String, source: object_store::Error },
}

/// Where blobs live: the bucket and the key prefix of `s3://bucket/prefix`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct S3Location {
    /// Bucket name.
    pub bucket: String,
    /// Key prefix (no leading or trailing `/`; empty: the bucket's root).
    pub prefix: String,
}

impl S3Location {
    /// Parse `s3://bucket[/prefix]`.
    pub fn parse(url: &str) -> Result<Self, BlobUrlError> {
        let bad = || BlobUrlError::Syntax(url.to_string());
        let rest = url.strip_prefix("s3://").ok_or_else(bad)?;
        let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
        let bucket_ok = (3..=63).contains(&bucket.len())
            && bucket.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'-' || b == b'.');
        let prefix = prefix.trim_matches('/');
        if !bucket_ok
            || prefix.split('/').any(|s| s == "." || s == ".." || (s.is_empty() && !prefix.is_empty()))
        {
            return Err(bad());
        }
        Ok(Self { bucket: bucket.to_string(), prefix: prefix.to_string() })
    }
}

/// Blobs in an S3 bucket.
pub struct S3Blobs {
    store: Arc<dyn ObjectStore>,
    prefix: String,
    scratch: PathBuf,
    cache: PathBuf,
    cache_bytes: u64,
}

impl S3Blobs {
    /// The bucket of `url`, configured from the `AWS_*` variables; scratch space under
    /// `data_dir/tmp` and downloads under `data_dir/blob-cache` (both created).
    pub fn open(url: &str, data_dir: &FsPath, cache_bytes: u64) -> Result<Self, StoreError> {
        Self::open_with(url, data_dir, cache_bytes, &[])
    }

    /// [`open`](Self::open) with settings over the environment's: `(key, value)` with the keys of
    /// the variables in lower case (`aws_endpoint_url`, `aws_allow_http`, …).
    pub fn open_with(
        url: &str,
        data_dir: &FsPath,
        cache_bytes: u64,
        settings: &[(&str, &str)],
    ) -> Result<Self, StoreError> {
        let loc = S3Location::parse(url).map_err(|e| StoreError::Config(e.to_string()))?;
        // reqwest's rustls takes the process's crypto provider (ring): it must be installed first.
        crate::service::jobs::callback_tls::install_crypto_provider();
        // Every AWS_* variable object_store knows (AWS_ENDPOINT_URL, AWS_REGION, AWS_ALLOW_HTTP, …).
        let mut builder = AmazonS3Builder::from_env().with_bucket_name(&loc.bucket);
        for (k, v) in settings {
            let key = k.parse().map_err(|e: object_store::Error| StoreError::Config(e.to_string()))?;
            builder = builder.with_config(key, *v);
        }
        let store = builder.build().map_err(|source| {
            StoreError::Config(BlobUrlError::Client { url: url.to_string(), source }.to_string())
        })?;
        let (scratch, cache) = (data_dir.join("tmp"), data_dir.join("blob-cache"));
        for d in [&scratch, &cache] {
            std::fs::create_dir_all(d)
                .map_err(|source| StoreError::Blob { key: d.display().to_string(), source })?;
        }
        Ok(Self { store: Arc::new(store), prefix: loc.prefix, scratch, cache, cache_bytes })
    }

    /// The object path of a key; keys are relative paths of plain components only.
    fn path(&self, key: &str) -> Result<Path, StoreError> {
        let plain = |s: &str| !s.is_empty() && s != "." && s != ".." && !s.contains('\\');
        if !key.split('/').all(plain) {
            return Err(StoreError::BadKey(key.to_string()));
        }
        let full = if self.prefix.is_empty() { key.to_string() } else { format!("{}/{key}", self.prefix) };
        Path::parse(&full).map_err(|_| StoreError::BadKey(key.to_string()))
    }

    /// The key of an object path under the prefix.
    fn key_of(&self, path: &Path) -> Option<String> {
        let s = path.as_ref();
        if self.prefix.is_empty() {
            Some(s.to_string())
        } else {
            s.strip_prefix(&self.prefix)?.strip_prefix('/').map(str::to_string)
        }
    }

    /// Download `path` (of `size` bytes) into `dst` by ranged requests, a few at a time, in order.
    async fn download(&self, key: &str, path: &Path, size: u64, dst: &FsPath) -> Result<(), StoreError> {
        let err = |source| StoreError::Blob { key: key.to_string(), source };
        let part = dst.with_extension("part");
        let mut file = tokio::fs::File::create(&part).await.map_err(err)?;
        let ranges: Vec<std::ops::Range<u64>> =
            (0..size).step_by(PART_BYTES).map(|start| start..(start + PART_BYTES as u64).min(size)).collect();
        let store = self.store.clone();
        let mut chunks = futures_util::stream::iter(ranges)
            .map(|r| {
                let (store, path) = (store.clone(), path.clone());
                async move { store.get_range(&path, r).await }
            })
            .buffered(DOWNLOAD_CONCURRENCY);
        while let Some(chunk) = chunks.next().await {
            file.write_all(&chunk.map_err(|e| err(e.into()))?).await.map_err(err)?;
        }
        file.sync_all().await.map_err(err)?;
        drop(file);
        tokio::fs::rename(&part, dst).await.map_err(err)
    }

    /// Every object under `prefix` (a key prefix; empty: all).
    async fn objects(&self, prefix: Option<&Path>) -> Result<Vec<object_store::ObjectMeta>, StoreError> {
        self.store.list(prefix).try_collect().await.map_err(|e| StoreError::Blob {
            key: prefix.map(|p| p.to_string()).unwrap_or_default(),
            source: e.into(),
        })
    }
}

#[async_trait]
impl BlobStore for S3Blobs {
    async fn put_file(&self, key: &str, src: &FsPath) -> Result<(), StoreError> {
        let path = self.path(key)?;
        let err = |source| StoreError::Blob { key: key.to_string(), source };
        let mut file = tokio::fs::File::open(src).await.map_err(err)?;
        let upload = self.store.put_multipart(&path).await.map_err(|e| err(e.into()))?;
        let mut writer = WriteMultipart::new_with_chunk_size(upload, PART_BYTES);
        let mut buf = vec![0u8; PART_BYTES];
        let sent: Result<(), StoreError> = async {
            loop {
                writer.wait_for_capacity(UPLOAD_CONCURRENCY).await.map_err(|e| err(e.into()))?;
                let n = file.read(&mut buf).await.map_err(err)?;
                if n == 0 {
                    return Ok(());
                }
                writer.write(&buf[..n]);
            }
        }
        .await;
        if let Err(e) = sent {
            let _ = writer.abort().await;
            return Err(e);
        }
        writer.finish().await.map_err(|e| err(e.into()))?;
        stall_at(&format!("{key}:done")).await;
        // The store took the file (as the local store's rename does).
        let _ = tokio::fs::remove_file(src).await;
        Ok(())
    }

    async fn local_path(&self, key: &str) -> Result<Option<PathBuf>, StoreError> {
        let path = self.path(key)?;
        let meta = match self.store.head(&path).await {
            Ok(m) => m,
            Err(object_store::Error::NotFound { .. }) => return Ok(None),
            Err(e) => return Err(StoreError::Blob { key: key.to_string(), source: e.into() }),
        };
        // The readers go by the file name's extension (`.nii.gz`, `.vtk`): it ends the cache name.
        let digest =
            hex(&Sha256::digest(format!("{key}\n{}", meta.e_tag.as_deref().unwrap_or("")).as_bytes()));
        let base = key.rsplit('/').next().unwrap_or(key);
        let dst = self.cache.join(format!("{}-{base}", &digest[..32]));
        let cached = tokio::fs::metadata(&dst).await.map(|m| m.len() == meta.size).unwrap_or(false);
        if cached {
            // Recently used: the last to be evicted.
            let _ = std::fs::File::options()
                .write(true)
                .open(&dst)
                .and_then(|f| f.set_modified(std::time::SystemTime::now()));
        } else {
            self.download(key, &path, meta.size, &dst).await?;
            let (cache, limit, keep) = (self.cache.clone(), self.cache_bytes, dst.clone());
            let _ = tokio::task::spawn_blocking(move || evict(&cache, limit, &keep)).await;
        }
        Ok(Some(dst))
    }

    async fn open(&self, key: &str) -> Result<Option<(u64, BlobReader)>, StoreError> {
        let path = self.path(key)?;
        match self.store.get(&path).await {
            Ok(got) => {
                let len = got.meta.size;
                let stream = got.into_stream().map_err(std::io::Error::from);
                Ok(Some((len, Box::pin(tokio_util::io::StreamReader::new(stream)))))
            }
            Err(object_store::Error::NotFound { .. }) => Ok(None),
            Err(e) => Err(StoreError::Blob { key: key.to_string(), source: e.into() }),
        }
    }

    async fn delete_prefix(&self, prefix: &str) -> Result<(), StoreError> {
        let path = self.path(prefix)?;
        let doomed: Vec<Path> = self.objects(Some(&path)).await?.into_iter().map(|m| m.location).collect();
        let locations = futures_util::stream::iter(doomed.into_iter().map(Ok)).boxed();
        self.store
            .delete_stream(locations)
            .try_collect::<Vec<Path>>()
            .await
            .map_err(|e| StoreError::Blob { key: prefix.to_string(), source: e.into() })?;
        Ok(())
    }

    async fn list(&self) -> Result<Vec<BlobEntry>, StoreError> {
        let root = (!self.prefix.is_empty()).then(|| Path::from(self.prefix.as_str()));
        let objects = self.objects(root.as_ref()).await?;
        Ok(objects
            .into_iter()
            .filter_map(|m| {
                let key = self.key_of(&m.location)?;
                let ms = m.last_modified.timestamp_millis().max(0) as u64;
                let modified = std::time::UNIX_EPOCH + std::time::Duration::from_millis(ms);
                Some(BlobEntry { key, len: m.size, modified })
            })
            .collect())
    }

    async fn delete(&self, key: &str) -> Result<(), StoreError> {
        let path = self.path(key)?;
        match self.store.delete(&path).await {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(StoreError::Blob { key: key.to_string(), source: e.into() }),
        }
    }

    fn scratch(&self) -> PathBuf {
        self.scratch.clone()
    }
}

/// Seconds a cached download is kept whatever the cache's size: a job reads its inputs right after
/// asking for their paths, well within this.
const CACHE_MIN_AGE_SECONDS: u64 = 3600;

/// Remove the least recently used downloads until the cache holds at most `limit` bytes, sparing
/// `keep` and those used within [`CACHE_MIN_AGE_SECONDS`].
fn evict(cache: &FsPath, limit: u64, keep: &FsPath) -> std::io::Result<u64> {
    let mut files = Vec::new();
    for e in std::fs::read_dir(cache)? {
        let e = e?;
        let m = e.metadata()?;
        if m.is_file() {
            files.push((m.modified()?, m.len(), e.path()));
        }
    }
    let mut total: u64 = files.iter().map(|f| f.1).sum();
    files.sort();
    let young = std::time::SystemTime::now() - std::time::Duration::from_secs(CACHE_MIN_AGE_SECONDS);
    let mut removed = 0;
    for (modified, len, path) in files {
        if total <= limit {
            break;
        }
        if path == keep || modified > young {
            continue;
        }
        if std::fs::remove_file(&path).is_ok() {
            total -= len;
            removed += 1;
        }
    }
    Ok(removed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blob_urls_name_a_bucket_and_a_clean_prefix() {
        let at = |u: &str| S3Location::parse(u).map(|l| (l.bucket, l.prefix)).ok();
        assert_eq!(at("s3://atlas-blobs"), Some(("atlas-blobs".into(), String::new())));
        assert_eq!(at("s3://atlas-blobs/"), Some(("atlas-blobs".into(), String::new())));
        assert_eq!(at("s3://atlas.blobs/site/a/"), Some(("atlas.blobs".into(), "site/a".into())));
        for bad in [
            "",
            "atlas-blobs",
            "s3://",
            "s3://ab",
            "s3://Upper/x",
            "s3://b_b/x",
            "s3://bucket/a//b",
            "s3://bucket/../x",
            "https://bucket/x",
        ] {
            assert!(S3Location::parse(bad).is_err(), "{bad}");
        }
    }
}
