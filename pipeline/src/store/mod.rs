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

mod files;
mod local;
mod locations;
mod remote_file;
mod s3;
mod sync;

pub use files::{copy, is_file, list_files, publish, read, read_if_exists, remove, sha256, size, write_atomic};
pub use local::{Staging, remove_temporaries};
pub use locations::{S3, is_remote, location};
pub use remote_file::RemoteFile;
pub use s3::{bucket_store, endpoint, new_bucket_store};
pub use sync::{cache_dir, mirror, mirror_dir, mirror_into, sync_up};

// Only for the [`Path`] link in the docs here (an import used by docs alone is unused).
#[cfg(doc)]
use std::path::Path;
