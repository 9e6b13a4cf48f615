//! The bytes of runs (posted images, pictures) behind a small interface, so
//! that they may live elsewhere than the data folder (an object store, a
//! shared folder) while the rows stay in the database.
//!
//! Keys are `/`-separated strings such as `runs/<id>/inputs/frame-0`; what
//! they name is the store's layout ([`super`]), not this module's.

use std::io::Write;
use std::path::{Path, PathBuf};

use async_trait::async_trait;
use bytes::Bytes;

/// Where the store keeps bytes, by key. Errors are `std::io::Error`, which every
/// backing store can give (object stores convert to it) and which tells a full or
/// read-only disk from damage ([`super::StoreError::is_storage_unavailable`]).
#[async_trait]
pub trait BlobStore: Send + Sync {
    /// Stores each `(name, bytes)` at `prefix/name`. When it answers Ok every one is
    /// durable (it survives a power cut) and whole; a reader never sees part of one.
    async fn put_all(&self, prefix: &str, files: Vec<(String, Bytes)>) -> std::io::Result<()>;
    /// The bytes at `key`; None when nothing is stored there.
    async fn get(&self, key: &str) -> std::io::Result<Option<Bytes>>;
    /// The names one level below `prefix`, of blobs and of deeper prefixes alike (as
    /// a listing with a `/` delimiter gives them); none when nothing is under it.
    async fn list(&self, prefix: &str) -> std::io::Result<Vec<String>>;
    /// Removes the blob at `key`; nothing stored there is no error.
    async fn remove(&self, key: &str) -> std::io::Result<()>;
    /// Removes every blob under `prefix`; nothing stored there is no error.
    async fn remove_prefix(&self, prefix: &str) -> std::io::Result<()>;
}

/// Blobs as files below a folder: key `a/b/c` is the file `<root>/a/b/c`.
pub struct LocalBlobs {
    root: PathBuf,
}

impl LocalBlobs {
    /// Blobs below `root`; the folders of a key are made as its blob is written.
    pub fn new(root: &Path) -> LocalBlobs {
        LocalBlobs {
            root: root.to_path_buf(),
        }
    }

    /// The path of `key`. The store builds keys from parsed ids and fixed names, so
    /// nothing from a client reaches them; refusing `..` and empty parts keeps any key
    /// inside the root all the same.
    fn path(&self, key: &str) -> std::io::Result<PathBuf> {
        let mut path = self.root.clone();
        for part in key.split('/') {
            path.push(checked(part, key)?);
        }
        Ok(path)
    }
}

/// `part` of `key`, when it names a file or folder inside its parent.
pub(super) fn checked<'a>(part: &'a str, key: &str) -> std::io::Result<&'a str> {
    if matches!(part, "" | "." | "..") || part.contains('/') {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("{key:?} is not a blob key"),
        ));
    }
    Ok(part)
}

/// Not found is no error where nothing stored is the expected answer.
fn unless_not_found(outcome: std::io::Result<()>) -> std::io::Result<()> {
    match outcome {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        other => other,
    }
}

#[async_trait]
impl BlobStore for LocalBlobs {
    async fn put_all(&self, prefix: &str, files: Vec<(String, Bytes)>) -> std::io::Result<()> {
        let dir = self.path(prefix)?;
        for (name, _) in &files {
            checked(name, &format!("{prefix}/{name}"))?;
        }
        tokio::task::spawn_blocking(move || write_files_atomically(&dir, &files))
            .await
            .map_err(|e| std::io::Error::other(e.to_string()))?
    }

    async fn get(&self, key: &str) -> std::io::Result<Option<Bytes>> {
        match tokio::fs::read(self.path(key)?).await {
            Ok(bytes) => Ok(Some(Bytes::from(bytes))),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(e),
        }
    }

    async fn list(&self, prefix: &str) -> std::io::Result<Vec<String>> {
        let mut entries = match tokio::fs::read_dir(self.path(prefix)?).await {
            Ok(entries) => entries,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
            Err(e) => return Err(e),
        };
        let mut names = Vec::new();
        while let Some(entry) = entries.next_entry().await? {
            let name = entry.file_name().to_string_lossy().into_owned();
            // A temporary of a write under way (or cut off) is not a blob.
            if !(name.starts_with('.') && name.ends_with(".tmp")) {
                names.push(name);
            }
        }
        Ok(names)
    }

    async fn remove(&self, key: &str) -> std::io::Result<()> {
        unless_not_found(tokio::fs::remove_file(self.path(key)?).await)
    }

    async fn remove_prefix(&self, prefix: &str) -> std::io::Result<()> {
        unless_not_found(tokio::fs::remove_dir_all(self.path(prefix)?).await)
    }
}

/// Writes each file as `.name.tmp`, syncs them and renames them into place, then syncs the folder.
fn write_files_atomically(dir: &Path, files: &[(String, Bytes)]) -> std::io::Result<()> {
    std::fs::create_dir_all(dir)?;
    let temporary = |name: &str| dir.join(format!(".{name}.tmp"));
    // All written before any is synced: the disk gets the batch in one go, not file by file.
    let mut scratch = Vec::new();
    let mut written = Vec::with_capacity(files.len());
    for (name, bytes) in files {
        written.push(write_uncached(&temporary(name), bytes, &mut scratch)?);
    }
    for file in written {
        file.sync_data()?;
    }
    for (name, _) in files {
        std::fs::rename(temporary(name), dir.join(name))?;
    }
    std::fs::File::open(dir)?.sync_all()?;
    Ok(())
}

/// The alignment O_DIRECT asks of buffers, lengths and offsets (4 KiB covers 512-byte
/// and 4 KiB sectors).
const DIRECT_ALIGN: usize = 4096;

/// Writes a new file around the page cache (O_DIRECT) where the file system allows it,
/// else through it. The bytes are written once to disk and read back rarely, so caching
/// them only costs: on the development machine a buffered 10 MiB batch took 10.6 ms of
/// CPU and 46 ms at p90 to write and sync, O_DIRECT 1.2 ms and 9 ms (docs/performance.md).
fn write_uncached(path: &Path, bytes: &[u8], scratch: &mut Vec<u8>) -> std::io::Result<std::fs::File> {
    #[cfg(target_os = "linux")]
    {
        use std::os::unix::fs::OpenOptionsExt;
        let direct = std::fs::OpenOptions::new()
            .write(true)
            .create(true)
            .truncate(true)
            .custom_flags(libc::O_DIRECT)
            .open(path);
        match direct {
            Ok(mut file) => {
                let padded = bytes.len().div_ceil(DIRECT_ALIGN) * DIRECT_ALIGN;
                scratch.clear();
                scratch.resize(padded + DIRECT_ALIGN, 0);
                let start = scratch.as_ptr().align_offset(DIRECT_ALIGN);
                let aligned = &mut scratch[start..start + padded];
                aligned[..bytes.len()].copy_from_slice(bytes);
                aligned[bytes.len()..].fill(0);
                match file.write_all(aligned) {
                    Ok(()) => {
                        // The padding goes: the file is exactly the bytes.
                        file.set_len(bytes.len() as u64)?;
                        return Ok(file);
                    }
                    // EINVAL: the device wants another alignment; write it the plain way.
                    Err(e) if e.raw_os_error() == Some(libc::EINVAL) => {}
                    Err(e) => return Err(e),
                }
            }
            // EINVAL: the file system has no O_DIRECT (tmpfs before Linux 6.6, ...).
            Err(e) if e.raw_os_error() == Some(libc::EINVAL) => {}
            Err(e) => return Err(e),
        }
    }
    let mut file = std::fs::File::create(path)?;
    file.write_all(bytes)?;
    Ok(file)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn files_of_any_length_are_written_exactly() {
        // Around the O_DIRECT alignment: the padding must never reach the file.
        let dir = tempfile::tempdir().unwrap();
        let lengths = [
            0,
            1,
            DIRECT_ALIGN - 1,
            DIRECT_ALIGN,
            DIRECT_ALIGN + 1,
            3 * DIRECT_ALIGN + 17,
            100_001,
        ];
        let files: Vec<(String, Bytes)> = lengths
            .iter()
            .map(|&n| {
                (
                    format!("f{n}"),
                    Bytes::from((0..n).map(|i| (i % 251) as u8 + 1).collect::<Vec<u8>>()),
                )
            })
            .collect();
        write_files_atomically(dir.path(), &files).unwrap();
        for (name, bytes) in &files {
            assert_eq!(&std::fs::read(dir.path().join(name)).unwrap(), bytes, "{name}");
        }
        let left: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".tmp"))
            .collect();
        assert!(left.is_empty(), "{left:?}");
    }
}
