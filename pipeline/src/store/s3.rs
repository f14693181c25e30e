//! The object-store backend: the Tokio runtime its calls run on, one client per bucket
//! (from the `AWS_*` variables, with retries), its errors as I/O errors on the URL, and
//! the object primitives the file operations and the mirror build on (upload, streamed
//! download, listing).

use super::local::{local_io, temp_beside};
use super::locations::{S3, bad_url, split};
use crate::formats::{Error, Result};
use crate::hex::hex;
use object_store::aws::{AmazonS3, AmazonS3Builder};
use object_store::path::Path as Key;
use object_store::{BackoffConfig, ObjectStore, ObjectStoreExt, PutPayload, RetryConfig};
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Duration;

/// Objects above this size are uploaded in parts (each part 16 MiB).
const MULTIPART_ABOVE: u64 = 64 << 20;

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

pub(super) fn block_on<F: std::future::Future>(future: F) -> F::Output {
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
    install_tls_provider();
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

/// Makes ring the process's TLS provider, once, before a client is built: reqwest is built
/// with `rustls-no-provider` (no aws-lc in the build) and would refuse https otherwise. A
/// provider installed earlier by the embedding program is kept.
fn install_tls_provider() {
    static ONCE: OnceLock<()> = OnceLock::new();
    ONCE.get_or_init(|| {
        // Err only when a provider is already installed: that one stays. rustls marks ring's
        // provider deprecated because ring has no post-quantum key exchange; aws-lc has, and
        // costs a C library in every build. S3 endpoints negotiate X25519 or P-256 with it.
        #[allow(deprecated)]
        let provider = rustls::crypto::ring::default_provider();
        let _ = provider.install_default();
    });
}

/// An object-store error as an I/O error on the URL, with its whole chain of causes on one
/// line (the connection refused, the HTTP status, ...).
pub(super) fn remote_error(url: &str, e: &object_store::Error) -> Error {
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
pub(super) struct Object {
    pub(super) store: Arc<AmazonS3>,
    pub(super) key: Key,
    pub(super) url: String,
}

pub(super) fn object(path: &Path) -> Result<Object> {
    let url = path.to_str().unwrap_or_default().trim_end_matches('/').to_owned();
    let (bucket, key) = split(&url).map_err(|m| bad_url(&url, &m))?;
    let key = Key::parse(key).map_err(|e| bad_url(&url, &e.to_string()))?;
    Ok(Object { store: bucket_store(bucket)?, key, url })
}

/// Uploads the local `file` as object `o`: one PUT up to 64 MiB, else a multipart upload
/// in parts of 16 MiB (read from the file as they go), aborted on any error so that no
/// incomplete upload is left behind. Returns the size and the ETag.
pub(super) fn upload(o: &Object, file: &Path) -> Result<(u64, Option<String>)> {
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

/// Streams object `o` into the local file `file` (a temporary name beside it, renamed
/// when complete); returns its size and SHA-256.
/// Streams the object `key` of `o` through `each`, chunk by chunk (a local error of `each`
/// ends it, reported like the store's own).
pub(super) fn for_each_chunk(
    o: &Object,
    key: &Key,
    url: &str,
    mut each: impl FnMut(&[u8]) -> std::io::Result<()>,
) -> Result<()> {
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

pub(super) fn download(o: &Object, key: &Key, url: &str, file: &Path) -> Result<(u64, String)> {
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
        Ok((size, hex(&h.finalize())))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&temp);
    }
    result
}

pub(super) fn list_objects(o: &Object) -> Result<Vec<(String, object_store::ObjectMeta)>> {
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
