//! A bucket's folder and a local copy of it: the cache the copies live in, the index that
//! records what each file was when last fetched or put, [`mirror`] (bucket to local) and
//! [`sync_up`] (local to bucket).

use super::files::{list_files, remove, sha256, write_atomic};
use super::local::local_io;
use super::locations::{bad_url, split};
use super::s3::{download, list_objects, object, upload};
use crate::formats::{Error, Result};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// The local cache of objects mirrored by [`mirror`]: `MANIDEXT_CACHE`, else
/// `$XDG_CACHE_HOME/manidext`, else `~/.cache/manidext`.
pub fn cache_dir() -> PathBuf {
    if let Some(d) = std::env::var_os("MANIDEXT_CACHE") {
        return PathBuf::from(d);
    }
    if let Some(d) = std::env::var_os("XDG_CACHE_HOME") {
        return PathBuf::from(d).join("manidext");
    }
    match std::env::var_os("HOME") {
        Some(h) => PathBuf::from(h).join(".cache/manidext"),
        None => std::env::temp_dir().join("manidext-cache"),
    }
}

/// The folder of [`cache_dir`] that mirrors the `s3://` location `url`:
/// `<cache>/s3/<bucket>/<key>`.
pub fn mirror_dir(url: &Path) -> Result<PathBuf> {
    let text = url.to_str().unwrap_or_default().trim_end_matches('/');
    let (bucket, key) = split(text).map_err(|m| bad_url(text, &m))?;
    Ok(cache_dir().join("s3").join(bucket).join(key))
}

/// The index of a local copy of a bucket's folder (`.manidext-sync.json` in it): per file,
/// what the bucket held when the file was last fetched or put (size, ETag) and what the
/// file was then (modification time, SHA-256). A file whose size and time still match is
/// not hashed again; a file that differs from its entry was changed here.
const INDEX: &str = ".manidext-sync.json";

#[derive(Clone, Debug, Default, PartialEq, serde::Serialize, serde::Deserialize)]
struct Entry {
    size: u64,
    etag: String,
    mtime_ns: u128,
    sha256: String,
}

/// An ETag without its quotes (a PUT's header and a listing may differ in them).
fn etag(tag: Option<String>) -> String {
    tag.unwrap_or_default().trim_matches('"').to_owned()
}

fn read_index(local: &Path) -> std::collections::BTreeMap<String, Entry> {
    std::fs::read(local.join(INDEX)).ok().and_then(|b| serde_json::from_slice(&b).ok()).unwrap_or_default()
}

fn write_index(local: &Path, index: &std::collections::BTreeMap<String, Entry>) -> Result<()> {
    write_atomic(&local.join(INDEX), &serde_json::to_vec(index).expect("index serialises"))
}

fn mtime_ns(file: &Path) -> Result<(u64, u128)> {
    let m = std::fs::metadata(file).map_err(local_io(file))?;
    let t = m.modified().ok().and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok()).map_or(0, |d| d.as_nanos());
    Ok((m.len(), t))
}

/// The file's SHA-256, from the index when its size and time are those recorded.
fn current_sha256(file: &Path, entry: Option<&Entry>) -> Result<(u64, u128, String)> {
    let (size, t) = mtime_ns(file)?;
    if let Some(e) = entry
        && e.size == size
        && e.mtime_ns == t
    {
        return Ok((size, t, e.sha256.clone()));
    }
    Ok((size, t, sha256(file)?))
}

/// Every object below the `s3://` prefix `url`, copied into [`mirror_dir`] (a local
/// folder that readers needing files, such as the dataset readers, can open). An object
/// already there with the same size and ETag is not fetched again; each file is
/// streamed to a temporary name and renamed. Returns the folder and how many objects
/// were fetched; an empty prefix is an error.
pub fn mirror(url: &Path) -> Result<(PathBuf, usize)> {
    let local = mirror_dir(url)?;
    let (fetched, there) = mirror_into(url, &local, false)?;
    if there == 0 {
        return Err(Error::Io {
            path: url.to_owned(),
            error: std::io::Error::new(std::io::ErrorKind::NotFound, "no objects under this prefix"),
        });
    }
    Ok((local, fetched))
}

/// Copies the objects below `url` into `local` (see [`mirror`]); with `exact`, local
/// files that are not in the store are removed (the store is the truth; call
/// [`sync_up`] first to keep local work). Returns (objects fetched, objects there).
pub fn mirror_into(url: &Path, local: &Path, exact: bool) -> Result<(usize, usize)> {
    let o = object(url)?;
    let objects = list_objects(&o)?;
    let mut index = read_index(local);
    let mut fetched = 0;
    for (rel, m) in &objects {
        let file = local.join(rel);
        let tag = etag(m.e_tag.clone());
        if let Some(e) = index.get(rel)
            && e.size == m.size
            && e.etag == tag
            && mtime_ns(&file).is_ok_and(|(size, t)| size == e.size && t == e.mtime_ns)
        {
            continue;
        }
        let (size, sha256) = download(&o, &m.location, &format!("{}/{rel}", o.url), &file)?;
        let (_, t) = mtime_ns(&file)?;
        index.insert(rel.clone(), Entry { size, etag: tag, mtime_ns: t, sha256 });
        fetched += 1;
    }
    if exact {
        let there: std::collections::HashSet<&str> = objects.iter().map(|(r, _)| r.as_str()).collect();
        for rel in list_files(local)? {
            if rel != INDEX && !there.contains(rel.as_str()) {
                remove(&local.join(&rel))?;
                index.remove(&rel);
            }
        }
    }
    if !objects.is_empty() || local.is_dir() {
        write_index(local, &index)?;
    }
    Ok((fetched, objects.len()))
}

/// Puts into the bucket at `url` what the local folder `local` holds: every file changed
/// here since it was last fetched or put (new, or another SHA-256 than its index entry;
/// a file whose size and time are unchanged is not hashed again), files named in `last`
/// after the others (a reader takes a checkpoint or a folder as complete when those are
/// there), each whole (multipart above 64 MiB). With `local_is_truth` (a command that
/// just wrote the folder), also files whose object is missing or not the one last seen,
/// and then objects whose file is gone (pruned checkpoints) are removed; without it
/// (before fetching a folder another machine may have moved on), only the work done here
/// is put. Dot-files and folders ending in `.tmp` are not put. Returns how many objects
/// were put.
pub fn sync_up(local: &Path, url: &Path, last: &[&str], local_is_truth: bool) -> Result<usize> {
    let o = object(url)?;
    // the bucket's side only matters when the folder here is the truth
    let remote: HashMap<String, (u64, String)> = if local_is_truth {
        list_objects(&o)?.into_iter().map(|(r, m)| (r, (m.size, etag(m.e_tag)))).collect()
    } else {
        HashMap::new()
    };
    let mut index = read_index(local);
    let files: Vec<String> = list_files(local)?
        .into_iter()
        .filter(|r| !r.split('/').any(|p| p.starts_with('.') || p.ends_with(".tmp") || p.ends_with(".partial")))
        .collect();
    let (mut late, mut early): (Vec<String>, Vec<String>) =
        files.iter().cloned().partition(|r| last.iter().any(|l| r.rsplit('/').next() == Some(*l)));
    early.append(&mut late);
    let mut put = 0;
    for rel in &early {
        let file = local.join(rel);
        let (size, t, hash) = current_sha256(&file, index.get(rel))?;
        let changed_here = index.get(rel).is_none_or(|e| e.sha256 != hash);
        let bucket_differs = index.get(rel).is_none_or(|e| remote.get(rel) != Some(&(e.size, e.etag.clone())));
        let wanted = changed_here || (local_is_truth && bucket_differs);
        if !wanted {
            if let Some(e) = index.get_mut(rel) {
                e.mtime_ns = t;
            }
            continue;
        }
        let target = object(&Path::new(&o.url).join(rel))?;
        let (_, etag) = upload(&target, &file)?;
        index.insert(rel.clone(), Entry { size, etag: self::etag(etag), mtime_ns: t, sha256: hash });
        put += 1;
        // the index after every object: a failure later loses nothing that was put
        write_index(local, &index)?;
    }
    if local_is_truth {
        let kept: std::collections::HashSet<&String> = files.iter().collect();
        for rel in remote.keys().filter(|r| !kept.contains(r)) {
            remove(&Path::new(&o.url).join(rel))?;
            index.remove(rel);
        }
    }
    write_index(local, &index)?;
    Ok(put)
}
