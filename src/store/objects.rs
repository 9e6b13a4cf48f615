//! Blobs in an object store (S3 or anything that speaks its protocol), through the
//! `object_store` crate: the posted images and pictures of every replica in one place.
//!
//! A key `a/b/c` is the object `<prefix>/a/b/c` of the bucket `--blob-store` names.
//! An object store writes each object whole or not at all, and answers a PUT once
//! the object is durable, which is the [`BlobStore`] promise as it is.

use std::sync::Arc;

use async_trait::async_trait;
use bytes::Bytes;
use futures_util::{StreamExt, TryStreamExt};
use object_store::path::Path;
use object_store::{ObjectStore, ObjectStoreExt, PutPayload};

use super::blobs::{checked, BlobStore};

/// An object store that did not answer, or answered with an error other than
/// "not found": storage that cannot be used now (a `503` to a client, a retry for the
/// worker pool), as a full disk is for a folder.
#[derive(Debug, thiserror::Error)]
#[error("the object store failed: {0}")]
pub struct ObjectStoreFailed(String);

/// A request to the object store is tried 3 more times within 10 s: a post waits on
/// its batch's write, and an object store that is gone should be a prompt 503.
const RETRY: object_store::RetryConfig = object_store::RetryConfig {
    backoff: object_store::BackoffConfig {
        init_backoff: std::time::Duration::from_millis(100),
        max_backoff: std::time::Duration::from_secs(2),
        base: 2.0,
    },
    max_retries: 3,
    retry_timeout: std::time::Duration::from_secs(10),
};

/// Blobs as objects below a prefix of an object store.
pub struct ObjectBlobs {
    store: Arc<dyn ObjectStore>,
    root: Path,
}

impl ObjectBlobs {
    /// Blobs of `url` (`s3://bucket/prefix`): region, credentials and endpoint come from
    /// the usual `AWS_*` variables (`AWS_ENDPOINT` and `AWS_ALLOW_HTTP=true` for an
    /// S3-compatible server of one's own).
    pub fn open(url: &str) -> Result<ObjectBlobs, String> {
        let parsed = reqwest::Url::parse(url).map_err(|e| format!("--blob-store {url:?} is not a URL: {e}"))?;
        let store: Arc<dyn ObjectStore> = match parsed.scheme() {
            "s3" => Arc::new(
                object_store::aws::AmazonS3Builder::from_env()
                    .with_url(url)
                    .with_retry(RETRY)
                    .build()
                    .map_err(|e| format!("--blob-store {url:?}: {e}"))?,
            ),
            other => {
                return Err(format!(
                    "--blob-store {url:?}: the scheme {other}:// is not supported; give s3://bucket/prefix, \
                     or leave the flag out to keep blobs in --data-dir"
                ))
            }
        };
        let root = Path::parse(parsed.path().trim_matches('/'))
            .map_err(|e| format!("--blob-store {url:?}: the prefix is not a path: {e}"))?;
        Ok(ObjectBlobs { store, root })
    }

    fn location(&self, key: &str) -> std::io::Result<Path> {
        key.split('/')
            .try_fold(self.root.clone(), |path, part| Ok(path.join(checked(part, key)?)))
    }
}

/// An object store's error as the store's I/O error: "not found" stays itself.
fn io_error(error: object_store::Error) -> std::io::Error {
    match error {
        object_store::Error::NotFound { .. } => std::io::Error::new(std::io::ErrorKind::NotFound, error.to_string()),
        other => std::io::Error::other(ObjectStoreFailed(other.to_string())),
    }
}

#[async_trait]
impl BlobStore for ObjectBlobs {
    async fn put_all(&self, prefix: &str, files: Vec<(String, Bytes)>) -> std::io::Result<()> {
        let mut puts = Vec::with_capacity(files.len());
        for (name, bytes) in files {
            let location = self.location(&format!("{prefix}/{name}"))?;
            puts.push(async move { self.store.put(&location, PutPayload::from(bytes)).await });
        }
        futures_util::future::try_join_all(puts).await.map_err(io_error)?;
        Ok(())
    }

    async fn get(&self, key: &str) -> std::io::Result<Option<Bytes>> {
        let location = self.location(key)?;
        match self.store.get(&location).await {
            Ok(found) => Ok(Some(found.bytes().await.map_err(io_error)?)),
            Err(object_store::Error::NotFound { .. }) => Ok(None),
            Err(error) => Err(io_error(error)),
        }
    }

    async fn list(&self, prefix: &str) -> std::io::Result<Vec<String>> {
        let location = self.location(prefix)?;
        let listed = self
            .store
            .list_with_delimiter(Some(&location))
            .await
            .map_err(io_error)?;
        let below = listed.common_prefixes.iter().filter_map(|p| p.filename());
        let objects = listed.objects.iter().filter_map(|o| o.location.filename());
        Ok(below.chain(objects).map(str::to_string).collect())
    }

    async fn remove(&self, key: &str) -> std::io::Result<()> {
        match self.store.delete(&self.location(key)?).await {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(error) => Err(io_error(error)),
        }
    }

    async fn remove_prefix(&self, prefix: &str) -> std::io::Result<()> {
        let location = self.location(prefix)?;
        let objects = self.store.list(Some(&location)).map_ok(|meta| meta.location).boxed();
        self.store
            .delete_stream(objects)
            .try_for_each(|_| futures_util::future::ready(Ok(())))
            .await
            .or_else(|error| match error {
                object_store::Error::NotFound { .. } => Ok(()),
                other => Err(io_error(other)),
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_s3_urls_are_taken_and_bad_ones_are_named() {
        let refused = |url: &str| {
            ObjectBlobs::open(url)
                .err()
                .unwrap_or_else(|| panic!("{url} was taken"))
        };
        assert!(refused("gs://bucket/x").contains("gs:// is not supported"));
        assert!(refused("not a url").contains("is not a URL"));
        let blobs = ObjectBlobs::open("s3://fleet-blobs/seesay/eu").unwrap();
        assert_eq!(blobs.root.as_ref(), "seesay/eu");
        assert_eq!(
            blobs.location("runs/abc/inputs/frame-4").unwrap().as_ref(),
            "seesay/eu/runs/abc/inputs/frame-4"
        );
        assert!(blobs.location("runs/../x").is_err(), "a key stays below the prefix");
        assert_eq!(ObjectBlobs::open("s3://fleet-blobs").unwrap().root.as_ref(), "");
    }
}
