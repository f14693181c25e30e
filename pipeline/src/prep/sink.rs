//! Rolling Parquet shards, `frames/dataset=D/split=S/part-NNNNN.parquet`, whole sequences
//! per shard and per row group. A shard is written under a temporary name and renamed
//! when complete, with its SHA-256 taken from the bytes on disk.

use crate::formats::{Error, Result};
use arrow_array::RecordBatch;
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, Encoding, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;
use parquet::schema::types::ColumnPath;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// A finished shard, as the manifest lists it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ShardRecord {
    /// Relative to the output folder.
    pub path: String,
    pub rows: u64,
    pub bytes: u64,
    pub sha256: String,
    pub sequences: Vec<String>,
}

/// Where a sequence's rows are.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Location {
    pub shard: String,
    pub row_group: u32,
    pub first_row: u64,
}

pub fn io(path: &Path) -> impl Fn(std::io::Error) -> Error + '_ {
    move |error| Error::Io { path: path.to_owned(), error }
}

fn parquet_err(e: parquet::errors::ParquetError) -> Error {
    Error::malformed("parquet", e.to_string())
}

/// The writer settings of every frames shard: zstd, float lists BYTE_STREAM_SPLIT without
/// dictionary, statistics on scalars, provenance in the key-value metadata.
pub fn frames_properties(metadata: &[(String, String)]) -> WriterProperties {
    let mut b = WriterProperties::builder()
        .set_compression(Compression::ZSTD(ZstdLevel::try_new(3).expect("zstd level 3")))
        .set_created_by(format!("manidext {}", env!("CARGO_PKG_VERSION")))
        // row groups are closed by the sink, at sequence boundaries only
        .set_max_row_group_row_count(None)
        .set_max_row_group_bytes(None)
        .set_key_value_metadata(Some(metadata.iter().map(|(k, v)| KeyValue::new(k.clone(), v.clone())).collect()));
    for name in schemas::tables::frames::FLOAT_LISTS {
        let path = ColumnPath::from(vec![(*name).to_owned(), "list".into(), "item".into()]);
        b = b.set_column_dictionary_enabled(path.clone(), false).set_column_encoding(path, Encoding::BYTE_STREAM_SPLIT);
    }
    // vertex indices: a dictionary buys nothing over zstd on them and costs a hash lookup per value
    for name in [schemas::tables::frames::NEAREST_VERTEX, schemas::tables::frames::CORRESPONDENCE] {
        let path = ColumnPath::from(vec![(*name).to_owned(), "list".into(), "item".into()]);
        b = b.set_column_dictionary_enabled(path, false);
    }
    for name in [schemas::tables::frames::ARTICULATION, schemas::tables::frames::ARTICULATION_VELOCITY] {
        let path = ColumnPath::from(vec![name.to_owned()]);
        b = b.set_column_dictionary_enabled(path.clone(), false).set_column_encoding(path, Encoding::BYTE_STREAM_SPLIT);
    }
    b.build()
}

/// A file that hashes what is written to it (the shard's checksum without reading it back).
struct HashingFile {
    file: File,
    hash: Sha256,
}

impl Write for HashingFile {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let n = self.file.write(buf)?;
        self.hash.update(&buf[..n]);
        Ok(n)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }
}

struct OpenShard {
    relative: String,
    temp: PathBuf,
    writer: ArrowWriter<HashingFile>,
    rows: u64,
    sequences: Vec<String>,
    /// Arrow bytes written into the open row group (the writer buffers it until flushed).
    group_bytes: usize,
}

/// Finishes a shard: footer, fsync, then the rename (or, for an object store, the upload)
/// that makes it visible.
fn close_shard(out: &Path, shard: OpenShard) -> Result<ShardRecord> {
    let HashingFile { file, hash } = shard.writer.into_inner().map_err(parquet_err)?;
    file.sync_all().map_err(io(&shard.temp))?;
    drop(file);
    let path = out.join(&shard.relative);
    let bytes = crate::store::publish(&shard.temp, &path)?;
    Ok(ShardRecord {
        bytes,
        sha256: hash.finalize().iter().map(|b| format!("{b:02x}")).collect(),
        path: shard.relative,
        rows: shard.rows,
        sequences: shard.sequences,
    })
}

/// The shard writer of one prep run.
pub struct Sink {
    out: PathBuf,
    /// Where the shards are written until they are complete: `out` itself for a local
    /// output, a local folder for an object store.
    staging: PathBuf,
    target_bytes: u64,
    row_group_bytes: usize,
    metadata: Vec<(String, String)>,
    open: BTreeMap<(String, String), OpenShard>,
    next_index: BTreeMap<(String, String), u32>,
    pub finished: Vec<ShardRecord>,
}

impl Sink {
    /// `next_index`: shard numbers already used per (dataset, split) (resume); `staging`:
    /// the local folder of the unfinished shards (`out` when it is local).
    pub fn new(
        out: &Path,
        staging: &Path,
        target_bytes: u64,
        row_group_bytes: usize,
        metadata: Vec<(String, String)>,
        next_index: BTreeMap<(String, String), u32>,
    ) -> Sink {
        Sink {
            out: out.to_owned(),
            staging: staging.to_owned(),
            target_bytes,
            row_group_bytes,
            metadata,
            open: BTreeMap::new(),
            next_index,
            finished: Vec::new(),
        }
    }

    /// Appends a whole sequence; returns where its rows are and, when the shard filled
    /// up, the finished shard.
    pub fn write(
        &mut self,
        dataset: &str,
        split: &str,
        sequence: &str,
        batch: &RecordBatch,
    ) -> Result<(Location, Option<ShardRecord>)> {
        let key = (dataset.to_owned(), split.to_owned());
        if !self.open.contains_key(&key) {
            let index = self.next_index.entry(key.clone()).or_insert(0);
            let relative = format!("frames/dataset={dataset}/split={split}/part-{index:05}.parquet");
            *index += 1;
            let temp = self.staging.join(&relative).with_extension("parquet.partial");
            let dir = temp.parent().expect("shard has a folder");
            std::fs::create_dir_all(dir).map_err(io(dir))?;
            let file = HashingFile { file: File::create(&temp).map_err(io(&temp))?, hash: Sha256::new() };
            let props = frames_properties(&self.metadata);
            let writer = ArrowWriter::try_new(file, Arc::new(schemas::tables::frames::schema()), Some(props))
                .map_err(parquet_err)?;
            self.open.insert(
                key.clone(),
                OpenShard { relative, temp, writer, rows: 0, sequences: Vec::new(), group_bytes: 0 },
            );
        }
        let shard = self.open.get_mut(&key).expect("opened above");
        // a sequence never spans row groups: close the group first if it would overflow.
        // Counted in Arrow bytes, which bounds the writer's buffer (its own encoded-size
        // estimate is several times smaller than the memory it holds).
        let size = batch.get_array_memory_size();
        if shard.group_bytes > 0 && shard.group_bytes + size > self.row_group_bytes {
            shard.writer.flush().map_err(parquet_err)?;
            shard.group_bytes = 0;
        }
        let location = Location {
            shard: shard.relative.clone(),
            row_group: shard.writer.flushed_row_groups().len() as u32,
            first_row: shard.rows,
        };
        shard.writer.write(batch).map_err(parquet_err)?;
        shard.group_bytes += size;
        shard.rows += batch.num_rows() as u64;
        shard.sequences.push(sequence.to_owned());
        let full = shard.writer.bytes_written() as u64 + shard.writer.in_progress_size() as u64 >= self.target_bytes;
        let done = if full { Some(self.close(&key)?) } else { None };
        Ok((location, done))
    }

    fn close(&mut self, key: &(String, String)) -> Result<ShardRecord> {
        let shard = self.open.remove(key).expect("open shard");
        let record = close_shard(&self.out, shard)?;
        self.finished.push(record.clone());
        Ok(record)
    }

    /// Closes every open shard: side by side (each encodes its last row group), recorded
    /// in a fixed order.
    pub fn finish(&mut self) -> Result<Vec<ShardRecord>> {
        let open: Vec<OpenShard> = std::mem::take(&mut self.open).into_values().collect();
        let out = &self.out;
        let closed: Vec<Result<ShardRecord>> = std::thread::scope(|scope| {
            let handles: Vec<_> = open.into_iter().map(|shard| scope.spawn(move || close_shard(out, shard))).collect();
            handles.into_iter().map(|h| h.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic))).collect()
        });
        let records = closed.into_iter().collect::<Result<Vec<_>>>()?;
        self.finished.extend(records.iter().cloned());
        Ok(records)
    }

    /// Removes the temporary files of unfinished shards (after an error).
    pub fn abandon(&mut self) {
        for (_, shard) in std::mem::take(&mut self.open) {
            drop(shard.writer);
            let _ = std::fs::remove_file(&shard.temp);
        }
    }
}
