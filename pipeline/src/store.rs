//! Where outputs live: a local path, or an object in an S3-compatible store.
//!
//! A location is a [`Path`] whose text is either a local path or `s3://bucket/key` (the
//! CLI turns `file://` URLs into local paths with [`location`]). Every function here
//! takes such a path and does the local thing with `std::fs` exactly as before, or the
//! object-store thing through the `object_store` crate: credentials, region and endpoint
//! come from the usual `AWS_*` variables (`AWS_ACCESS_KEY_ID`, `AWS_SECRET_ACCESS_KEY`,
//! `AWS_SESSION_TOKEN`, `AWS_REGION`, `AWS_ENDPOINT_URL` or `AWS_ENDPOINT`, ...); an
//! `http://` endpoint is allowed when it is named explicitly.
//!
//! Atomicity in object-store terms: an object is put whole (a single PUT, or a multipart
//! upload that becomes visible only when completed), so a reader never sees half an
//! object; writers put their manifest last. Reads of Parquet shards go by range requests
//! ([`RemoteFile`]: the footer, then the column chunks a reader asks for, coalesced).

use crate::formats::{Error, Result};
use bytes::Bytes;
use object_store::aws::{AmazonS3, AmazonS3Builder};
use object_store::path::Path as Key;
use object_store::{BackoffConfig, ObjectStore, ObjectStoreExt, PutPayload, RetryConfig};
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::io::Read;
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Duration;

/// The URL scheme of object-store locations.
pub const S3: &str = "s3://";

/// Objects above this size are uploaded in parts (each part 16 MiB).
const MULTIPART_ABOVE: u64 = 64 << 20;

/// True for an `s3://` location.
pub fn is_remote(path: &Path) -> bool {
    path.to_str().is_some_and(|s| s.starts_with(S3))
}

/// A command-line location: `file:///x` → `/x`, `s3://b/k` kept (without a trailing
/// `/`), anything else a local path. A malformed URL is an error naming it.
pub fn location(arg: &Path) -> Result<PathBuf> {
    let Some(text) = arg.to_str() else { return Ok(arg.to_owned()) };
    if let Some(rest) = text.strip_prefix("file://") {
        if !rest.starts_with('/') {
            return Err(bad_url(text, "a file:// URL needs an absolute path (file:///data/out)"));
        }
        return Ok(PathBuf::from(rest));
    }
    if text.starts_with(S3) {
        let url = text.trim_end_matches('/');
        split(url).map_err(|m| bad_url(text, &m))?;
        return Ok(PathBuf::from(url));
    }
    if let Some((scheme, _)) = text.split_once("://")
        && !scheme.is_empty()
        && scheme.chars().all(|c| c.is_ascii_alphanumeric() || c == '+')
    {
        return Err(bad_url(text, &format!("{scheme}:// is not supported (use a local path, file:// or s3://)")));
    }
    Ok(arg.to_owned())
}

fn bad_url(text: &str, message: &str) -> Error {
    Error::Io { path: PathBuf::from(text), error: std::io::Error::new(std::io::ErrorKind::InvalidInput, message) }
}

/// `s3://bucket/key/parts` → ("bucket", "key/parts").
fn split(url: &str) -> std::result::Result<(&str, &str), String> {
    let rest = url.strip_prefix(S3).ok_or_else(|| "not an s3:// URL".to_owned())?;
    let (bucket, key) = rest.split_once('/').unwrap_or((rest, ""));
    if bucket.is_empty() {
        return Err("no bucket in the URL (s3://bucket/prefix)".into());
    }
    if key.split('/').any(|p| p == "." || p == "..") || key.contains("//") {
        return Err("the key has an empty, `.` or `..` segment".into());
    }
    Ok((bucket, key))
}

/// The Tokio runtime the object-store calls run on (two workers; created on first use).
fn runtime() -> &'static tokio::runtime::Runtime {
    static RUNTIME: OnceLock<tokio::runtime::Runtime> = OnceLock::new();
    RUNTIME.get_or_init(|| {
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("manidext-store")
            .enable_all()
            .build()
            .expect("a Tokio runtime for the object store")
    })
}

fn block_on<F: std::future::Future>(future: F) -> F::Output {
    runtime().block_on(future)
}

/// How many times a failed request is retried (`MANIDEXT_S3_RETRIES`, default 4) and for
/// how long at most (`MANIDEXT_S3_RETRY_SECONDS`, default 30).
fn retry_config() -> RetryConfig {
    let var = |name: &str, default: u64| std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default);
    RetryConfig {
        backoff: BackoffConfig {
            init_backoff: Duration::from_millis(100),
            max_backoff: Duration::from_secs(5),
            base: 2.0,
        },
        max_retries: var("MANIDEXT_S3_RETRIES", 4) as usize,
        retry_timeout: Duration::from_secs(var("MANIDEXT_S3_RETRY_SECONDS", 30)),
    }
}

/// The endpoint the `AWS_*` variables name, if any.
pub fn endpoint() -> Option<String> {
    ["AWS_ENDPOINT_URL_S3", "AWS_ENDPOINT_URL", "AWS_ENDPOINT"].iter().find_map(|v| std::env::var(v).ok())
}

/// The store of one bucket (built once per bucket and process, from the environment).
pub fn bucket_store(bucket: &str) -> Result<Arc<AmazonS3>> {
    static STORES: OnceLock<Mutex<HashMap<String, Arc<AmazonS3>>>> = OnceLock::new();
    let mut stores = STORES.get_or_init(Default::default).lock().unwrap_or_else(|p| p.into_inner());
    if let Some(s) = stores.get(bucket) {
        return Ok(s.clone());
    }
    let store = new_bucket_store(bucket)?;
    stores.insert(bucket.to_owned(), store.clone());
    Ok(store)
}

/// A store of one bucket, from the environment, not shared (for a caller that runs its
/// own Tokio runtime, such as DataFusion).
pub fn new_bucket_store(bucket: &str) -> Result<Arc<AmazonS3>> {
    let mut builder = AmazonS3Builder::from_env().with_bucket_name(bucket).with_retry(retry_config());
    if let Some(e) = endpoint() {
        // an endpoint named explicitly may be plain http (a server on the local network)
        builder = builder.with_endpoint(e.clone()).with_allow_http(e.starts_with("http://"));
    }
    if std::env::var("AWS_REGION").is_err() && std::env::var("AWS_DEFAULT_REGION").is_err() {
        builder = builder.with_region("us-east-1");
    }
    Ok(Arc::new(builder.build().map_err(|e| remote_error(&format!("{S3}{bucket}"), &e))?))
}

/// An object-store error as an I/O error on the URL, with its whole chain of causes on one
/// line (the connection refused, the HTTP status, ...).
fn remote_error(url: &str, e: &object_store::Error) -> Error {
    let kind = match e {
        object_store::Error::NotFound { .. } => std::io::ErrorKind::NotFound,
        _ => std::io::ErrorKind::Other,
    };
    let mut message = e.to_string();
    let mut source = std::error::Error::source(e);
    while let Some(s) = source {
        let text = s.to_string();
        if !message.contains(&text) {
            message.push_str(": ");
            message.push_str(&text);
        }
        source = s.source();
    }
    if let Some(endpoint) = endpoint() {
        message.push_str(&format!(" (endpoint {endpoint})"));
    }
    Error::Io { path: PathBuf::from(url), error: std::io::Error::new(kind, message) }
}

/// An object: its store, key and URL.
struct Object {
    store: Arc<AmazonS3>,
    key: Key,
    url: String,
}

fn object(path: &Path) -> Result<Object> {
    let url = path.to_str().unwrap_or_default().trim_end_matches('/').to_owned();
    let (bucket, key) = split(&url).map_err(|m| bad_url(&url, &m))?;
    let key = Key::parse(key).map_err(|e| bad_url(&url, &e.to_string()))?;
    Ok(Object { store: bucket_store(bucket)?, key, url })
}

fn local_io(path: &Path) -> impl Fn(std::io::Error) -> Error + '_ {
    move |error| Error::Io { path: path.to_owned(), error }
}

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

/// Deletes the temporary files that a process killed in `write_atomic` left in the local
/// folder `dir` (`.name.PID-N.partial`; only those, not below). A location in a bucket has
/// none: objects are put whole. For a resume, with one writer per folder.
pub fn remove_temporaries(dir: &Path) -> Result<()> {
    if is_remote(dir) {
        return Ok(());
    }
    let entries = match std::fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(local_io(dir)(e)),
    };
    for entry in entries {
        let entry = entry.map_err(local_io(dir))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if is_temporary(&name) && entry.file_type().map_err(local_io(dir))?.is_file() {
            let path = entry.path();
            std::fs::remove_file(&path).map_err(local_io(&path))?;
        }
    }
    Ok(())
}

/// Whether `name` is one of `temp_beside`'s names: `.`, a name, `.PID-N.partial`.
fn is_temporary(name: &str) -> bool {
    let Some(rest) = name.strip_prefix('.').and_then(|r| r.strip_suffix(".partial")) else { return false };
    let Some((stem, tag)) = rest.rsplit_once('.') else { return false };
    let Some((pid, n)) = tag.split_once('-') else { return false };
    let digits = |t: &str| !t.is_empty() && t.bytes().all(|b| b.is_ascii_digit());
    !stem.is_empty() && digits(pid) && digits(n)
}

/// A temporary name beside `path` for writing it (`.name.PID-N.partial`), unique to this
/// process and call, so that processes sharing a folder (array tasks sharing a cache)
/// never write the same temporary file.
fn temp_beside(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".{name}.{}-{}.partial", std::process::id(), unique()))
}

/// Uploads the local `file` as object `o`: one PUT up to 64 MiB, else a multipart upload
/// in parts of 16 MiB (read from the file as they go), aborted on any error so that no
/// incomplete upload is left behind. Returns the size and the ETag.
fn upload(o: &Object, file: &Path) -> Result<(u64, Option<String>)> {
    let size = std::fs::metadata(file).map_err(local_io(file))?.len();
    if size <= MULTIPART_ABOVE {
        let bytes = std::fs::read(file).map_err(local_io(file))?;
        let put = block_on(o.store.put(&o.key, PutPayload::from(bytes))).map_err(|e| remote_error(&o.url, &e))?;
        return Ok((size, put.e_tag));
    }
    let mut reader = std::fs::File::open(file).map_err(local_io(file))?;
    let put = block_on(async {
        let mut upload = o.store.put_multipart(&o.key).await?;
        let parts = async {
            let mut buffer = vec![0u8; 16 << 20];
            loop {
                let mut filled = 0;
                while filled < buffer.len() {
                    let n = reader
                        .read(&mut buffer[filled..])
                        .map_err(|e| object_store::Error::Generic { store: "local", source: Box::new(e) })?;
                    if n == 0 {
                        break;
                    }
                    filled += n;
                }
                if filled == 0 {
                    return Ok::<(), object_store::Error>(());
                }
                upload.put_part(PutPayload::from(buffer[..filled].to_vec())).await?;
            }
        }
        .await;
        let done = match parts {
            Ok(()) => upload.complete().await,
            Err(e) => Err(e),
        };
        if done.is_err() {
            let _ = upload.abort().await;
        }
        done
    })
    .map_err(|e| remote_error(&o.url, &e))?;
    Ok((size, put.e_tag))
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

/// Streams object `o` into the local file `file` (a temporary name beside it, renamed
/// when complete); returns its size and SHA-256.
/// Streams the object `key` of `o` through `each`, chunk by chunk (a local error of `each`
/// ends it, reported like the store's own).
fn for_each_chunk(o: &Object, key: &Key, url: &str, mut each: impl FnMut(&[u8]) -> std::io::Result<()>) -> Result<()> {
    use futures_util::StreamExt;
    block_on(async {
        let mut stream = o.store.get(key).await?.into_stream();
        while let Some(chunk) = stream.next().await {
            each(&chunk?).map_err(|e| object_store::Error::Generic { store: "local", source: Box::new(e) })?;
        }
        Ok::<(), object_store::Error>(())
    })
    .map_err(|e| remote_error(url, &e))
}

fn download(o: &Object, key: &Key, url: &str, file: &Path) -> Result<(u64, String)> {
    use std::io::Write;
    if let Some(dir) = file.parent() {
        std::fs::create_dir_all(dir).map_err(local_io(dir))?;
    }
    let temp = temp_beside(file);
    let result = (|| {
        let mut out = std::fs::File::create(&temp).map_err(local_io(&temp))?;
        let mut h = Sha256::new();
        let mut size = 0u64;
        for_each_chunk(o, key, url, |chunk| {
            h.update(chunk);
            size += chunk.len() as u64;
            out.write_all(chunk)
        })?;
        out.sync_all().map_err(local_io(&temp))?;
        std::fs::rename(&temp, file).map_err(local_io(file))?;
        Ok((size, crate::embed::hex(&h.finalize())))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&temp);
    }
    result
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

fn unique() -> u64 {
    use std::sync::atomic::{AtomicU64, Ordering};
    static NEXT: AtomicU64 = AtomicU64::new(0);
    NEXT.fetch_add(1, Ordering::Relaxed)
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
    Ok(crate::embed::hex(&h.finalize()))
}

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

fn list_objects(o: &Object) -> Result<Vec<(String, object_store::ObjectMeta)>> {
    use futures_util::TryStreamExt;
    let prefix = if o.key.as_ref().is_empty() { None } else { Some(&o.key) };
    let metas: Vec<object_store::ObjectMeta> =
        block_on(o.store.list(prefix).try_collect()).map_err(|e| remote_error(&o.url, &e))?;
    let strip = if o.key.as_ref().is_empty() { String::new() } else { format!("{}/", o.key.as_ref()) };
    Ok(metas
        .into_iter()
        .filter_map(|m| m.location.as_ref().strip_prefix(strip.as_str()).map(|r| (r.to_owned(), m.clone())))
        .collect())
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

/// A local folder for the temporary files of an output at `out` (beside it when local;
/// for an object store a folder of the system's temporary folder named by the output's
/// URL, emptied when a run starts and removed by [`Staging`]'s drop).
pub struct Staging {
    pub dir: PathBuf,
    owned: bool,
}

impl Staging {
    pub fn for_output(out: &Path) -> Result<Staging> {
        if !is_remote(out) {
            return Ok(Staging { dir: out.to_owned(), owned: false });
        }
        // one folder per output: a killed run's leftovers are cleared by the next run there
        let digest = Sha256::digest(out.to_string_lossy().as_bytes());
        let name = crate::embed::hex(&digest[..8]);
        let dir = std::env::temp_dir().join(format!("manidext-stage-{name}"));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).map_err(local_io(&dir))?;
        Ok(Staging { dir, owned: true })
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if self.owned {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

/// A Parquet file in an object store, read by range requests: the last 64 KiB on open
/// (the footer, and usually the whole metadata), then what [`RemoteFile::prefetch`] is
/// given (coalesced into few requests) and, for anything else, one request per read.
pub struct RemoteFile {
    object: Arc<Object>,
    len: u64,
    chunks: Mutex<Vec<(u64, Bytes)>>,
}

impl RemoteFile {
    pub fn open(path: &Path) -> Result<RemoteFile> {
        let object = Arc::new(object(path)?);
        let len = block_on(object.store.head(&object.key)).map_err(|e| remote_error(&object.url, &e))?.size;
        let tail = len.saturating_sub(64 << 10);
        let bytes =
            block_on(object.store.get_range(&object.key, tail..len)).map_err(|e| remote_error(&object.url, &e))?;
        Ok(RemoteFile { object, len, chunks: Mutex::new(vec![(tail, bytes)]) })
    }

    /// A file whose size is known (its footer read before): no request until a read.
    pub fn with_len(path: &Path, len: u64) -> Result<RemoteFile> {
        Ok(RemoteFile { object: Arc::new(object(path)?), len, chunks: Mutex::new(Vec::new()) })
    }

    /// Fetches `ranges` (byte ranges of the file) in as few requests as the store's
    /// coalescing allows and keeps them for the reads that follow.
    pub fn prefetch(&self, ranges: &[Range<u64>]) -> Result<()> {
        let missing: Vec<Range<u64>> = ranges.iter().filter(|r| self.find(r.start, r.end).is_none()).cloned().collect();
        if missing.is_empty() {
            return Ok(());
        }
        let o = &self.object;
        let got = block_on(o.store.get_ranges(&o.key, &missing)).map_err(|e| remote_error(&o.url, &e))?;
        let mut chunks = self.chunks.lock().unwrap_or_else(|p| p.into_inner());
        chunks.extend(missing.iter().map(|r| r.start).zip(got));
        Ok(())
    }

    fn find(&self, start: u64, end: u64) -> Option<Bytes> {
        let chunks = self.chunks.lock().unwrap_or_else(|p| p.into_inner());
        chunks.iter().find(|(s, b)| *s <= start && end <= s + b.len() as u64).map(|(s, b)| {
            let from = (start - s) as usize;
            b.slice(from..from + (end - start) as usize)
        })
    }

    /// From `start` to the end of the kept chunk that holds it (for page headers).
    fn rest_from(&self, start: u64) -> Option<Bytes> {
        let chunks = self.chunks.lock().unwrap_or_else(|p| p.into_inner());
        chunks
            .iter()
            .find(|(s, b)| *s <= start && start < s + b.len() as u64)
            .map(|(s, b)| b.slice((start - s) as usize..))
    }

    fn fetch(&self, range: Range<u64>) -> parquet::errors::Result<Bytes> {
        let o = &self.object;
        block_on(o.store.get_range(&o.key, range))
            .map_err(|e| parquet::errors::ParquetError::External(Box::new(remote_error(&o.url, &e))))
    }
}

impl parquet::file::reader::Length for RemoteFile {
    fn len(&self) -> u64 {
        self.len
    }
}

impl parquet::file::reader::ChunkReader for RemoteFile {
    type T = std::io::Cursor<Bytes>;

    fn get_read(&self, start: u64) -> parquet::errors::Result<Self::T> {
        if let Some(b) = self.rest_from(start) {
            return Ok(std::io::Cursor::new(b));
        }
        // outside the prefetched chunks: read on in blocks of 1 MiB
        let end = (start + (1 << 20)).min(self.len);
        Ok(std::io::Cursor::new(self.fetch(start..end)?))
    }

    fn get_bytes(&self, start: u64, length: usize) -> parquet::errors::Result<Bytes> {
        let end = start + length as u64;
        if let Some(b) = self.find(start, end) {
            return Ok(b);
        }
        self.fetch(start..end)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn locations_parse_and_bad_urls_are_named() {
        assert_eq!(location(Path::new("file:///tmp/x")).unwrap(), PathBuf::from("/tmp/x"));
        assert_eq!(location(Path::new("s3://b/p/q/")).unwrap(), PathBuf::from("s3://b/p/q"));
        assert_eq!(location(Path::new("out/sample")).unwrap(), PathBuf::from("out/sample"));
        assert!(is_remote(Path::new("s3://b")));
        assert!(!is_remote(Path::new("/s3://b")));
        for bad in ["file://relative", "s3:///key", "s3://b/a//c", "s3://b/../c", "gs://b/x"] {
            let e = location(Path::new(bad)).unwrap_err().to_string();
            assert!(e.starts_with(bad), "{e}");
        }
        assert_eq!(split("s3://bucket").unwrap(), ("bucket", ""));
        assert_eq!(split("s3://bucket/a/b").unwrap(), ("bucket", "a/b"));
    }

    #[test]
    fn a_killed_writers_temporaries_are_removed_and_nothing_else() {
        let dir = std::env::temp_dir().join(format!("manidext-store-temps-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(dir.join("sub")).unwrap();
        // what `temp_beside` names, as a killed process leaves them
        let temp = temp_beside(&dir.join(".prep-journal.json"));
        std::fs::write(&temp, b"{").unwrap();
        std::fs::write(dir.join(".sequences.parquet.12-3.partial"), b"x").unwrap();
        let kept = [".hidden", "a.partial", ".x.partial", ".x.12.partial", ".x.1-a.partial", "sub/.y.1-2.partial"];
        for name in kept {
            std::fs::write(dir.join(name), b"keep").unwrap();
        }
        remove_temporaries(&dir).unwrap();
        assert!(!temp.exists() && !dir.join(".sequences.parquet.12-3.partial").exists());
        for name in kept {
            assert!(dir.join(name).exists(), "{name}");
        }
        remove_temporaries(&dir.join("absent")).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn joined_paths_keep_the_url() {
        let p = Path::new("s3://bucket/prefix").join("frames/dataset=grab/x.parquet");
        assert_eq!(p.to_str().unwrap(), "s3://bucket/prefix/frames/dataset=grab/x.parquet");
        assert!(is_remote(&p));
        assert_eq!(p.parent().unwrap().to_str().unwrap(), "s3://bucket/prefix/frames/dataset=grab");
    }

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
