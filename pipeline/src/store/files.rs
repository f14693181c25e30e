//! The file operations, each on a local path or an object: read, size, write atomically,
//! publish, list, remove, copy and hash.

use super::local::{local_io, temp_beside, unique};
use super::locations::{bad_url, is_remote};
use super::s3::{block_on, download, for_each_chunk, list_objects, object, remote_error, upload};
use crate::formats::{Error, Result};
use crate::hex::hex;
use bytes::Bytes;
use object_store::{ObjectStoreExt, PutPayload};
use sha2::{Digest, Sha256};
use std::io::Read;
use std::path::Path;
use std::sync::Arc;

/// The whole object or file.
pub fn read(path: &Path) -> Result<Bytes> {
    if !is_remote(path) {
        return std::fs::read(path).map(Bytes::from).map_err(local_io(path));
    }
    let o = object(path)?;
    block_on(async { o.store.get(&o.key).await?.bytes().await }).map_err(|e| remote_error(&o.url, &e))
}

/// The whole object or file, or None when there is none.
pub fn read_if_exists(path: &Path) -> Result<Option<Bytes>> {
    match read(path) {
        Ok(b) => Ok(Some(b)),
        Err(Error::Io { error, .. }) if error.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(e),
    }
}

/// The size of a file or object; None when there is none (a local folder counts as none).
pub fn size(path: &Path) -> Result<Option<u64>> {
    if !is_remote(path) {
        return match std::fs::metadata(path) {
            Ok(m) if m.is_file() => Ok(Some(m.len())),
            Ok(_) => Ok(None),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
            Err(e) => Err(local_io(path)(e)),
        };
    }
    let o = object(path)?;
    match block_on(o.store.head(&o.key)) {
        Ok(meta) => Ok(Some(meta.size)),
        Err(object_store::Error::NotFound { .. }) => Ok(None),
        Err(e) => Err(remote_error(&o.url, &e)),
    }
}

/// True when a file (not a folder) or an object is there.
pub fn is_file(path: &Path) -> Result<bool> {
    size(path).map(|s| s.is_some())
}

/// Writes `bytes` atomically: locally a temporary file beside it, fsync, rename; in an
/// object store one PUT (an object is visible whole or not at all).
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    if !is_remote(path) {
        use std::io::Write;
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(local_io(dir))?;
        }
        let temp = temp_beside(path);
        let written = std::fs::File::create(&temp)
            .and_then(|mut f| f.write_all(bytes).and_then(|_| f.sync_all()))
            .and_then(|_| std::fs::rename(&temp, path));
        if written.is_err() {
            let _ = std::fs::remove_file(&temp);
        }
        return written.map_err(local_io(path));
    }
    let o = object(path)?;
    let payload = PutPayload::from_bytes(Bytes::copy_from_slice(bytes));
    block_on(o.store.put(&o.key, payload)).map(|_| ()).map_err(|e| remote_error(&o.url, &e))
}

/// Makes a finished local file `temp` visible as `path`: locally a rename; in an object
/// store an upload (whole, or in parts above 64 MiB, visible only when complete), after
/// which `temp` is removed. Returns the size.
pub fn publish(temp: &Path, path: &Path) -> Result<u64> {
    if !is_remote(path) {
        std::fs::rename(temp, path).map_err(local_io(path))?;
        return Ok(std::fs::metadata(path).map_err(local_io(path))?.len());
    }
    let (size, _) = upload(&object(path)?, temp)?;
    std::fs::remove_file(temp).map_err(local_io(temp))?;
    Ok(size)
}

/// Every file below `dir` (recursively), as paths relative to it with `/`, sorted; empty
/// when `dir` does not exist.
pub fn list_files(dir: &Path) -> Result<Vec<String>> {
    if !is_remote(dir) {
        let mut out = Vec::new();
        if !dir.is_dir() {
            return Ok(out);
        }
        let mut stack = vec![dir.to_owned()];
        while let Some(d) = stack.pop() {
            for entry in std::fs::read_dir(&d).map_err(local_io(&d))? {
                let p = entry.map_err(local_io(&d))?.path();
                if p.is_dir() {
                    stack.push(p);
                } else if let Ok(rel) = p.strip_prefix(dir) {
                    out.push(rel.to_string_lossy().replace('\\', "/"));
                }
            }
        }
        out.sort();
        return Ok(out);
    }
    let o = object(dir)?;
    let mut out: Vec<String> = list_objects(&o)?.into_iter().map(|(r, _)| r).collect();
    out.sort();
    Ok(out)
}

/// Removes a file or object (nothing when it is not there).
pub fn remove(path: &Path) -> Result<()> {
    if !is_remote(path) {
        return match std::fs::remove_file(path) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(local_io(path)(e)),
            _ => Ok(()),
        };
    }
    let o = object(path)?;
    match block_on(o.store.delete(&o.key)) {
        Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
        Err(e) => Err(remote_error(&o.url, &e)),
    }
}

/// Copies `from` to `to` atomically: two local paths by a hard link when they share a
/// file system, else a copy to a temporary file and a rename; two objects of one bucket
/// by a server-side copy; otherwise the bytes are read and put whole.
pub fn copy(from: &Path, to: &Path) -> Result<()> {
    match (is_remote(from), is_remote(to)) {
        (false, false) => {
            if let Some(dir) = to.parent() {
                std::fs::create_dir_all(dir).map_err(local_io(dir))?;
            }
            if let (Ok(a), Ok(b)) = (std::fs::canonicalize(from), std::fs::canonicalize(to))
                && a == b
            {
                return Err(Error::Io {
                    path: to.to_owned(),
                    error: std::io::Error::new(std::io::ErrorKind::InvalidInput, "is the file it would be copied from"),
                });
            }
            // a link or a copy under a temporary name, then the rename: `to` is replaced
            // whole, and `from` is never touched
            let temp = temp_beside(to);
            let made = std::fs::hard_link(from, &temp)
                .or_else(|_| std::fs::copy(from, &temp).and_then(|_| std::fs::File::open(&temp)?.sync_all()));
            let done = made.and_then(|_| std::fs::rename(&temp, to));
            if done.is_err() {
                let _ = std::fs::remove_file(&temp);
            }
            done.map_err(local_io(to))
        }
        (true, true) => {
            let (a, b) = (object(from)?, object(to)?);
            if a.url == b.url {
                return Err(bad_url(&b.url, "is the object it would be copied from"));
            }
            if Arc::ptr_eq(&a.store, &b.store) {
                block_on(a.store.copy(&a.key, &b.key)).map_err(|e| remote_error(&a.url, &e))
            } else {
                let temp = std::env::temp_dir().join(format!("manidext-copy-{}-{}", std::process::id(), unique()));
                download(&a, &a.key, &a.url, &temp)?;
                publish(&temp, to).inspect_err(|_| {
                    let _ = std::fs::remove_file(&temp);
                })?;
                Ok(())
            }
        }
        (true, false) => {
            let a = object(from)?;
            download(&a, &a.key, &a.url, to).map(|_| ())
        }
        (false, true) => upload(&object(to)?, from).map(|_| ()),
    }
}

/// SHA-256 of a file or object, hex.
pub fn sha256(path: &Path) -> Result<String> {
    let mut h = Sha256::new();
    if is_remote(path) {
        let o = object(path)?;
        for_each_chunk(&o, &o.key, &o.url, |chunk| {
            h.update(chunk);
            Ok(())
        })?;
    } else {
        let mut file = std::fs::File::open(path).map_err(local_io(path))?;
        let mut buf = vec![0u8; 1 << 16];
        loop {
            let n = file.read(&mut buf).map_err(local_io(path))?;
            if n == 0 {
                break;
            }
            h.update(&buf[..n]);
        }
    }
    Ok(hex(&h.finalize()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn local_files_round_trip_and_list() {
        let dir = std::env::temp_dir().join(format!("manidext-store-test-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        write_atomic(&dir.join("a/b.txt"), b"hello").unwrap();
        write_atomic(&dir.join("c.txt"), b"").unwrap();
        assert_eq!(list_files(&dir).unwrap(), vec!["a/b.txt".to_owned(), "c.txt".to_owned()]);
        assert_eq!(&read(&dir.join("a/b.txt")).unwrap()[..], b"hello");
        assert_eq!(size(&dir.join("a")).unwrap(), None);
        assert_eq!(read_if_exists(&dir.join("none")).unwrap(), None);
        // sha256("hello")
        assert_eq!(
            sha256(&dir.join("a/b.txt")).unwrap(),
            "2cf24dba5fb0a30e26e83b2ac5b9e29e1b161e5c1fa7425e73043362938b9824"
        );
        copy(&dir.join("a/b.txt"), &dir.join("d/e.txt")).unwrap();
        assert_eq!(&read(&dir.join("d/e.txt")).unwrap()[..], b"hello");
        remove(&dir.join("d/e.txt")).unwrap();
        remove(&dir.join("d/e.txt")).unwrap();
        assert!(!is_file(&dir.join("d/e.txt")).unwrap());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
