//! [`RemoteFile`]: a Parquet file in an object store, read by range requests.

use super::s3::{Object, block_on, object, remote_error};
use crate::formats::Result;
use bytes::Bytes;
use object_store::{ObjectStore, ObjectStoreExt};
use std::ops::Range;
use std::path::Path;
use std::sync::{Arc, Mutex};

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
