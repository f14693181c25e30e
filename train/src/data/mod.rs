//! Reading a prep output: `data/` may import `pipeline` and `schemas`, nothing else of this
//! crate. [`PrepData`] (this file) opens and checks it; [`decode`] reads one sequence's
//! columns; [`loader`] plans epochs and hands out batches of windows; [`objects`] reads
//! `objects.parquet` back.
//!
//! The shard loader (TRAINING.md, Decisions): windows of a prep output, in an order that is
//! a pure function of (seed, epoch, sorted sequence list), read by worker threads and
//! handed out in batch order, so that a batch never depends on the worker count.
//!
//! - [`PrepData::open`] reads `manifest.json`, `sequences.parquet` (each sequence's shard,
//!   row group and first row), `hand_embedding.parquet` and `bps_basis.parquet`, and checks
//!   them against each other; [`PrepData::check_identity`] refuses data that differs from
//!   what a run was started with (schema version, embedding, BPS bases, manifest).
//! - [`epoch_plan`]: `k` windows per sequence, start `~ U[0, max(0, n − L)]` drawn from a
//!   counter-based generator keyed (seed, epoch, sequence, k), the plan shuffled with
//!   (seed, epoch), then cut into batches.
//! - [`Loader`]: worker threads decode whole sequences (only the projected columns, only the
//!   sequence's rows of its row group) into a byte-budgeted cache, cut windows (zero-padded
//!   past a short sequence's end, with a validity mask) and send finished batches; the
//!   consumer reorders them by index. At most `prefetch` batches are in flight.

pub mod decode;
pub mod loader;
pub mod objects;

pub use decode::{Columns, Decoded, Values, decode_sequence};
pub use loader::{Batch, Loader, LoaderOptions, Window, WindowRef, counter_rng, epoch_plan, uniform};

use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use pipeline::prep::job::{MANIFEST, Manifest};
use schemas::tables::{bps_basis, hand_templates, sequences};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use arrow_array::{Array, FixedSizeListArray, Float32Array, RecordBatch, StringArray, UInt32Array, UInt64Array};

/// A loader error: what and where.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{path}: {message}")]
    Bad { path: PathBuf, message: String },
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
}

pub type Result<T> = std::result::Result<T, DataError>;

fn bad(path: &Path, message: impl Into<String>) -> DataError {
    DataError::Bad { path: path.to_owned(), message: message.into() }
}

/// An error of `pipeline::store` (a file or an object that could not be read).
pub(crate) fn store_error(path: &Path) -> impl Fn(pipeline::formats::Error) -> DataError + '_ {
    move |e| match e {
        pipeline::formats::Error::Io { path, error } => DataError::Io { path, source: error },
        other => bad(path, other.to_string()),
    }
}

/// What identifies the data a run trains on; stored in the run and compared on resume.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct DataIdentity {
    pub schema_version: String,
    /// sha256 of `manifest.json`'s bytes.
    pub manifest_sha256: String,
    /// The hand representation of E (`geodesic`, `parts`, `vertex`; runs made before the
    /// key existed trained on geodesic data).
    #[serde(default)]
    pub correspondence: pipeline::embed::Correspondence,
    /// The frame of the hands and ψ (`object`, `world`; runs made before the key existed
    /// trained on object-frame data).
    #[serde(default)]
    pub frame: pipeline::stages::canon::Frame,
    pub embedding_hash: String,
    /// Dataset → hash of its BPS basis.
    pub bps_basis: BTreeMap<String, String>,
}

/// One kept sequence and where its rows are.
#[derive(Clone, Debug, PartialEq)]
pub struct SequenceEntry {
    pub id: String,
    pub dataset: String,
    pub split: String,
    /// The object's id in `objects.parquet` (with `dataset`).
    pub object: String,
    pub fps: f64,
    pub frames: usize,
    pub shard: PathBuf,
    pub row_group: usize,
    /// Row of the sequence's first frame in the shard.
    pub first_row: u64,
    /// Per hand (left, right): the id in [`PrepData::templates`] of the personalised template
    /// the hand is posed with; None: the hand model's own `v_template`.
    pub hand_template: [Option<String>; 2],
}

/// A prep output opened for training.
#[derive(Debug)]
pub struct PrepData {
    pub dir: PathBuf,
    pub identity: DataIdentity,
    /// Sorted by id.
    pub sequences: Vec<SequenceEntry>,
    /// 778 × dim, row-major (f32 as stored).
    pub embedding: Vec<f32>,
    pub embedding_dim: usize,
    /// Dataset → 512 × 3 basis points.
    pub bases: BTreeMap<String, Vec<f32>>,
    /// `hand_templates.parquet`: template id → 778 × 3 vertices (checked against the
    /// manifest's hashes).
    pub templates: BTreeMap<String, Vec<f32>>,
    /// The manifest as written by prep (its config: contact σ, hand model, ...).
    pub manifest: Manifest,
}

/// A whole small table (a local file or an object), decoded.
fn read_batches(path: &Path) -> Result<(Vec<RecordBatch>, HashMap<String, String>)> {
    let file = pipeline::store::read(path).map_err(store_error(path))?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| bad(path, e.to_string()))?;
    let kv = builder
        .metadata()
        .file_metadata()
        .key_value_metadata()
        .map(|kv| kv.iter().map(|k| (k.key.clone(), k.value.clone().unwrap_or_default())).collect())
        .unwrap_or_default();
    let reader = builder.build().map_err(|e| bad(path, e.to_string()))?;
    let batches = reader.collect::<std::result::Result<Vec<_>, _>>().map_err(|e| bad(path, e.to_string()))?;
    Ok((batches, kv))
}

fn typed<'a, T: 'static>(batch: &'a RecordBatch, name: &str, path: &Path) -> Result<&'a T> {
    batch
        .column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<T>())
        .ok_or_else(|| bad(path, format!("column {name} is missing or has another type")))
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

impl PrepData {
    /// Opens and cross-checks a prep output: a local folder or an `s3://` prefix
    /// (`pipeline::store`).
    pub fn open(dir: &Path) -> Result<PrepData> {
        use sha2::{Digest, Sha256};
        let manifest_path = dir.join(MANIFEST);
        let Some(bytes) = pipeline::store::read_if_exists(&manifest_path).map_err(store_error(&manifest_path))? else {
            return Err(bad(dir, "not a prep output (no manifest.json): run `manidext prep` first"));
        };
        let manifest: Manifest = serde_json::from_slice(&bytes).map_err(|e| bad(&manifest_path, e.to_string()))?;
        if manifest.schema_version != schemas::SCHEMA_VERSION {
            return Err(bad(
                &manifest_path,
                format!(
                    "schema version {} but this build reads {}: prep the data again with this version",
                    manifest.schema_version,
                    schemas::SCHEMA_VERSION
                ),
            ));
        }

        // the embedding, checked against the manifest
        let path = dir.join("hand_embedding.parquet");
        let (batches, kv) = read_batches(&path)?;
        let stored_hash = kv.get(schemas::hand_embedding::META_EMBEDDING_HASH).cloned().unwrap_or_default();
        if stored_hash != manifest.embedding_hash {
            return Err(bad(
                &path,
                format!("embedding hash {stored_hash} but the manifest says {}", manifest.embedding_hash),
            ));
        }
        let stored_correspondence = match kv.get(schemas::hand_embedding::META_CORRESPONDENCE) {
            Some(name) => pipeline::embed::Correspondence::parse(name).map_err(|m| bad(&path, m))?,
            None => pipeline::embed::Correspondence::Geodesic,
        };
        if stored_correspondence != manifest.config.correspondence {
            return Err(bad(
                &path,
                format!(
                    "holds the {stored_correspondence} representation but the manifest says {}",
                    manifest.config.correspondence
                ),
            ));
        }
        let mut embedding = Vec::new();
        let mut embedding_dim = 0;
        for b in &batches {
            let list = typed::<FixedSizeListArray>(b, schemas::hand_embedding::EMBEDDING, &path)?;
            embedding_dim = list.value_length() as usize;
            let values = list
                .values()
                .as_any()
                .downcast_ref::<Float32Array>()
                .ok_or_else(|| bad(&path, "embedding is not f32"))?;
            embedding.extend_from_slice(
                &values.values()[list.offset() * embedding_dim..(list.offset() + list.len()) * embedding_dim],
            );
        }
        if embedding.len() != schemas::HAND_VERTICES * embedding_dim || embedding_dim == 0 {
            return Err(bad(
                &path,
                format!("{} values: expected {} vertices × d", embedding.len(), schemas::HAND_VERTICES),
            ));
        }

        // the BPS bases, checked against the manifest
        let path = dir.join("bps_basis.parquet");
        let (batches, _) = read_batches(&path)?;
        let mut bases = BTreeMap::new();
        for b in &batches {
            let names = typed::<StringArray>(b, bps_basis::DATASET, &path)?;
            let hashes = typed::<StringArray>(b, bps_basis::HASH, &path)?;
            let points = typed::<FixedSizeListArray>(b, bps_basis::POINTS, &path)?;
            for r in 0..b.num_rows() {
                let (name, hash) = (names.value(r), hashes.value(r));
                if manifest.bps_basis.get(name).map(String::as_str) != Some(hash) {
                    return Err(bad(&path, format!("basis of {name} has hash {hash}, not the manifest's")));
                }
                let row = points.value(r);
                let values =
                    row.as_any().downcast_ref::<Float32Array>().ok_or_else(|| bad(&path, "points are not f32"))?;
                bases.insert(name.to_owned(), values.values().to_vec());
            }
        }

        // the personalised hand templates, checked against the manifest
        let path = dir.join("hand_templates.parquet");
        let (batches, _) = read_batches(&path)?;
        let mut templates = BTreeMap::new();
        for b in &batches {
            let ids = typed::<StringArray>(b, hand_templates::TEMPLATE_ID, &path)?;
            let vertices = typed::<FixedSizeListArray>(b, hand_templates::VERTICES, &path)?;
            for r in 0..b.num_rows() {
                let row = vertices.value(r);
                let values =
                    row.as_any().downcast_ref::<Float32Array>().ok_or_else(|| bad(&path, "vertices are not f32"))?;
                let bytes: Vec<u8> = values.values().iter().flat_map(|x| x.to_le_bytes()).collect();
                let hash = hex(&Sha256::digest(&bytes));
                if manifest.hand_templates.get(ids.value(r)) != Some(&hash) {
                    return Err(bad(&path, format!("template {} has hash {hash}, not the manifest's", ids.value(r))));
                }
                templates.insert(ids.value(r).to_owned(), values.values().to_vec());
            }
        }

        // the sequences and where their rows are
        let path = dir.join("sequences.parquet");
        let (batches, _) = read_batches(&path)?;
        let mut entries = Vec::new();
        for b in &batches {
            let ids = typed::<StringArray>(b, sequences::SEQUENCE_ID, &path)?;
            let datasets = typed::<StringArray>(b, sequences::DATASET, &path)?;
            let splits = typed::<StringArray>(b, sequences::SPLIT, &path)?;
            let objects = typed::<StringArray>(b, sequences::OBJECT, &path)?;
            let fps = typed::<Float32Array>(b, sequences::FPS, &path)?;
            let counts = typed::<UInt32Array>(b, sequences::FRAMES, &path)?;
            let shards = typed::<StringArray>(b, sequences::SHARD, &path)?;
            let groups = typed::<UInt32Array>(b, sequences::ROW_GROUP, &path)?;
            let rows = typed::<UInt64Array>(b, sequences::FIRST_ROW, &path)?;
            let template_list = typed::<FixedSizeListArray>(b, sequences::HAND_TEMPLATE, &path)?;
            let template_ids = template_list
                .values()
                .as_any()
                .downcast_ref::<StringArray>()
                .ok_or_else(|| bad(&path, "hand_template items are not strings"))?;
            for r in 0..b.num_rows() {
                let mut hand_template: [Option<String>; 2] = [None, None];
                for (h, slot) in hand_template.iter_mut().enumerate() {
                    let at = (template_list.offset() + r) * 2 + h;
                    if template_ids.is_valid(at) {
                        let id = template_ids.value(at);
                        if !templates.contains_key(id) {
                            return Err(bad(
                                &path,
                                format!("{}: hand template {id} is not in hand_templates.parquet", ids.value(r)),
                            ));
                        }
                        *slot = Some(id.to_owned());
                    }
                }
                let shard = dir.join(shards.value(r));
                if !bases.contains_key(datasets.value(r)) {
                    return Err(bad(
                        &path,
                        format!("{}: no BPS basis for dataset {}", ids.value(r), datasets.value(r)),
                    ));
                }
                entries.push(SequenceEntry {
                    id: ids.value(r).to_owned(),
                    dataset: datasets.value(r).to_owned(),
                    split: splits.value(r).to_owned(),
                    object: objects.value(r).to_owned(),
                    fps: f64::from(fps.value(r)),
                    frames: counts.value(r) as usize,
                    shard,
                    row_group: groups.value(r) as usize,
                    first_row: rows.value(r),
                    hand_template,
                });
            }
        }
        entries.sort_by(|a, b| a.id.cmp(&b.id));
        let identity = DataIdentity {
            schema_version: manifest.schema_version.clone(),
            manifest_sha256: hex(&Sha256::digest(&bytes)),
            correspondence: manifest.config.correspondence,
            frame: manifest.config.frame,
            embedding_hash: manifest.embedding_hash.clone(),
            bps_basis: manifest.bps_basis.clone(),
        };
        Ok(PrepData {
            dir: dir.to_owned(),
            identity,
            sequences: entries,
            embedding,
            embedding_dim,
            bases,
            templates,
            manifest,
        })
    }

    /// Refuses data that is not what a run was started with, naming what differs.
    pub fn check_identity(&self, expected: &DataIdentity) -> Result<()> {
        let path = self.dir.join(MANIFEST);
        let differ = |what: &str, have: &dyn std::fmt::Debug, want: &dyn std::fmt::Debug| {
            Err(bad(&path, format!("{what} is {have:?}, but the run was started with {want:?}")))
        };
        if self.identity.schema_version != expected.schema_version {
            return differ("the schema version", &self.identity.schema_version, &expected.schema_version);
        }
        if self.identity.frame != expected.frame {
            return Err(bad(
                &path,
                format!(
                    "the data's frame is {}, but the run was trained in the {} frame: prep with frame = \"{}\" \
                     or start a new run",
                    self.identity.frame, expected.frame, expected.frame
                ),
            ));
        }
        if self.identity.correspondence != expected.correspondence {
            return Err(bad(
                &path,
                format!(
                    "the data's correspondence representation is {}, but the run was trained on {}: prep with \
                     correspondence = \"{}\" or start a new run",
                    self.identity.correspondence, expected.correspondence, expected.correspondence
                ),
            ));
        }
        if self.identity.embedding_hash != expected.embedding_hash {
            return differ("the embedding hash", &self.identity.embedding_hash, &expected.embedding_hash);
        }
        if self.identity.bps_basis != expected.bps_basis {
            return differ("the BPS basis hashes", &self.identity.bps_basis, &expected.bps_basis);
        }
        if self.identity.manifest_sha256 != expected.manifest_sha256 {
            return differ("the manifest's sha256", &self.identity.manifest_sha256, &expected.manifest_sha256);
        }
        Ok(())
    }

    /// Indices (into `sequences`) of a split's sequences, sorted by id.
    pub fn split(&self, split: &str) -> Result<Vec<usize>> {
        let chosen: Vec<usize> = (0..self.sequences.len()).filter(|&i| self.sequences[i].split == split).collect();
        if chosen.is_empty() {
            let mut have: Vec<&str> = self.sequences.iter().map(|s| s.split.as_str()).collect();
            have.sort_unstable();
            have.dedup();
            return Err(bad(&self.dir, format!("no sequence in split {split:?} (the data has {have:?})")));
        }
        Ok(chosen)
    }
}
