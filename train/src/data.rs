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

use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::{ParquetRecordBatchReaderBuilder, RowSelection, RowSelector};
use pipeline::geometry::rng::SplitMix64;
use pipeline::prep::job::{MANIFEST, Manifest};
use schemas::tables::{bps_basis, frames, hand_templates, sequences};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::mpsc::{Receiver, SyncSender, sync_channel};
use std::sync::{Arc, Mutex};

use arrow_array::{
    Array, BooleanArray, FixedSizeListArray, Float32Array, RecordBatch, StringArray, UInt16Array, UInt32Array,
    UInt64Array,
};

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

/// What identifies the data a run trains on; stored in the run and compared on resume.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct DataIdentity {
    pub schema_version: String,
    /// sha256 of `manifest.json`'s bytes.
    pub manifest_sha256: String,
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

fn read_batches(path: &Path) -> Result<(Vec<RecordBatch>, HashMap<String, String>)> {
    let file = std::fs::File::open(path).map_err(|source| DataError::Io { path: path.to_owned(), source })?;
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
    /// Opens and cross-checks a prep output directory.
    pub fn open(dir: &Path) -> Result<PrepData> {
        use sha2::{Digest, Sha256};
        let manifest_path = dir.join(MANIFEST);
        if !manifest_path.is_file() {
            return Err(bad(dir, "not a prep output (no manifest.json): run `manidext prep` first"));
        }
        let bytes =
            std::fs::read(&manifest_path).map_err(|source| DataError::Io { path: manifest_path.clone(), source })?;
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

/// A window of `length` frames of sequence `sequence` (index into `PrepData::sequences`)
/// from frame `start`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct WindowRef {
    pub sequence: usize,
    pub start: usize,
}

/// A counter-based generator: SplitMix64 keyed by several words (each mixed in through one
/// generator step), so a draw depends on its keys only, never on what was drawn before.
pub fn counter_rng(words: &[u64]) -> SplitMix64 {
    let mut state = 0x6d61_6e69_6465_7874u64; // "manidext"
    for &w in words {
        state = SplitMix64::new(state ^ w).next_u64();
    }
    SplitMix64::new(state)
}

/// Uniform integer in `0..=max` (`max + 1` buckets of the 53-bit draw; bias < 2^-40 for the
/// sizes used here).
pub fn uniform(rng: &mut SplitMix64, max: usize) -> usize {
    ((rng.next_53() / (1u64 << 53) as f64) * (max + 1) as f64).floor().min(max as f64) as usize
}

/// The epoch's windows in training order: `per_sequence` windows of each sequence (`chosen`
/// indices, with their frame counts), starts uniform in `[0, max(0, n − length)]`, shuffled.
/// A pure function of its arguments.
pub fn epoch_plan(
    seed: u64,
    epoch: u64,
    chosen: &[usize],
    frames: impl Fn(usize) -> usize,
    per_sequence: usize,
    length: usize,
) -> Vec<WindowRef> {
    let mut plan = Vec::with_capacity(chosen.len() * per_sequence);
    for &sequence in chosen {
        let room = frames(sequence).saturating_sub(length);
        for k in 0..per_sequence {
            let mut rng = counter_rng(&[seed, epoch, sequence as u64, k as u64]);
            plan.push(WindowRef { sequence, start: uniform(&mut rng, room) });
        }
    }
    let mut rng = counter_rng(&[seed, epoch, u64::MAX]);
    for i in (1..plan.len()).rev() {
        plan.swap(i, uniform(&mut rng, i));
    }
    plan
}

/// A column as it is decoded: `width` values per frame.
#[derive(Clone, Debug, PartialEq)]
pub enum Values {
    F32(Vec<f32>),
    U16(Vec<u16>),
    Bool(Vec<bool>),
}

impl Values {
    pub fn len(&self) -> usize {
        match self {
            Values::F32(v) => v.len(),
            Values::U16(v) => v.len(),
            Values::Bool(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    fn bytes(&self) -> usize {
        match self {
            Values::F32(v) => 4 * v.len(),
            Values::U16(v) => 2 * v.len(),
            Values::Bool(v) => v.len(),
        }
    }

    /// Frames `start..start + valid` of a column of `width`, zero past the end, `length` frames.
    pub fn window(&self, width: usize, start: usize, valid: usize, length: usize) -> Values {
        fn cut<T: Copy + Default>(v: &[T], width: usize, start: usize, valid: usize, length: usize) -> Vec<T> {
            let mut out = vec![T::default(); width * length];
            out[..width * valid].copy_from_slice(&v[width * start..width * (start + valid)]);
            out
        }
        match self {
            Values::F32(v) => Values::F32(cut(v, width, start, valid, length)),
            Values::U16(v) => Values::U16(cut(v, width, start, valid, length)),
            Values::Bool(v) => Values::Bool(cut(v, width, start, valid, length)),
        }
    }
}

/// Decoded columns by name: (values per frame, values).
pub type Columns = BTreeMap<String, (usize, Values)>;

/// The decoded columns of one whole sequence.
#[derive(Debug)]
pub struct Decoded {
    pub frames: usize,
    /// name → (width, values)
    pub columns: BTreeMap<String, (usize, Values)>,
}

impl Decoded {
    fn bytes(&self) -> usize {
        self.columns.values().map(|(_, v)| v.bytes()).sum()
    }
}

/// Reads the projected `columns` of one sequence's rows.
pub fn decode_sequence(entry: &SequenceEntry, columns: &[&str]) -> Result<Decoded> {
    let path = &entry.shard;
    let file = std::fs::File::open(path).map_err(|source| DataError::Io { path: path.clone(), source })?;
    let builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| bad(path, e.to_string()))?;
    let metadata = builder.metadata().clone();
    if entry.row_group >= metadata.num_row_groups() {
        return Err(bad(path, format!("{}: row group {} of {}", entry.id, entry.row_group, metadata.num_row_groups())));
    }
    let before: u64 = (0..entry.row_group).map(|g| metadata.row_group(g).num_rows() as u64).sum();
    let in_group = metadata.row_group(entry.row_group).num_rows() as u64;
    let offset =
        entry.first_row.checked_sub(before).filter(|o| o + entry.frames as u64 <= in_group).ok_or_else(|| {
            bad(path, format!("{}: rows {}.. do not lie in row group {}", entry.id, entry.first_row, entry.row_group))
        })?;
    let schema = builder.schema().clone();
    let mut wanted: Vec<&str> = vec![frames::SEQUENCE_ID, frames::FRAME];
    wanted.extend(columns.iter().copied().filter(|c| *c != frames::SEQUENCE_ID && *c != frames::FRAME));
    let mut roots = Vec::new();
    for name in &wanted {
        roots.push(schema.index_of(name).map_err(|_| bad(path, format!("no column {name}")))?);
    }
    let mask = ProjectionMask::roots(builder.parquet_schema(), roots);
    let selection = RowSelection::from(vec![RowSelector::skip(offset as usize), RowSelector::select(entry.frames)]);
    let reader = builder
        .with_row_groups(vec![entry.row_group])
        .with_projection(mask)
        .with_row_selection(selection)
        .build()
        .map_err(|e| bad(path, e.to_string()))?;
    let mut out: BTreeMap<String, (usize, Values)> = BTreeMap::new();
    let mut rows = 0usize;
    for batch in reader {
        let batch = batch.map_err(|e| bad(path, e.to_string()))?;
        let ids = typed::<StringArray>(&batch, frames::SEQUENCE_ID, path)?;
        let frame = typed::<UInt32Array>(&batch, frames::FRAME, path)?;
        for r in 0..batch.num_rows() {
            if ids.value(r) != entry.id || frame.value(r) as usize != rows + r {
                return Err(bad(
                    path,
                    format!("{}: row {} holds {} frame {}", entry.id, rows + r, ids.value(r), frame.value(r)),
                ));
            }
        }
        rows += batch.num_rows();
        for name in columns {
            let column = batch.column_by_name(name).ok_or_else(|| bad(path, format!("no column {name}")))?;
            // fixed-size lists: `width` items per frame; scalar columns: one
            let (width, items) = match column.as_any().downcast_ref::<FixedSizeListArray>() {
                Some(list) => {
                    let width = list.value_length() as usize;
                    (width, list.values().slice(list.offset() * width, list.len() * width))
                }
                None => (1, column.clone()),
            };
            let slot = out.entry((*name).to_owned()).or_insert_with(|| {
                let empty = if items.as_any().is::<UInt16Array>() {
                    Values::U16(Vec::new())
                } else if items.as_any().is::<BooleanArray>() {
                    Values::Bool(Vec::new())
                } else {
                    Values::F32(Vec::new())
                };
                (width, empty)
            });
            match (&mut slot.1, items.as_any()) {
                (Values::F32(v), a) if a.is::<Float32Array>() => {
                    v.extend_from_slice(a.downcast_ref::<Float32Array>().expect("checked").values())
                }
                (Values::U16(v), a) if a.is::<UInt16Array>() => {
                    v.extend_from_slice(a.downcast_ref::<UInt16Array>().expect("checked").values())
                }
                (Values::Bool(v), a) if a.is::<BooleanArray>() => {
                    let b = a.downcast_ref::<BooleanArray>().expect("checked");
                    v.extend((0..b.len()).map(|i| b.value(i)));
                }
                _ => return Err(bad(path, format!("{name}: items are not f32, u16 or bool"))),
            }
        }
    }
    if rows != entry.frames {
        return Err(bad(path, format!("{}: {rows} rows read, {} expected", entry.id, entry.frames)));
    }
    for (name, (width, values)) in &out {
        debug_assert_eq!(values.len(), width * rows, "{name}");
    }
    Ok(Decoded { frames: rows, columns: out })
}

/// One window as the step consumes it: every column `length` frames long, zero past the
/// sequence's end; `valid[l]` says whether frame l is real.
#[derive(Clone, Debug, PartialEq)]
pub struct Window {
    pub at: WindowRef,
    pub valid: Vec<bool>,
    pub columns: BTreeMap<String, (usize, Values)>,
}

/// A batch and its index in the epoch.
#[derive(Clone, Debug, PartialEq)]
pub struct Batch {
    pub index: usize,
    pub windows: Vec<Window>,
}

/// Byte-budgeted cache of decoded sequences (least recently used goes first).
struct Cache {
    budget: usize,
    bytes: usize,
    clock: u64,
    entries: HashMap<usize, (Arc<Decoded>, u64)>,
}

impl Cache {
    fn get(&mut self, sequence: usize) -> Option<Arc<Decoded>> {
        self.clock += 1;
        let clock = self.clock;
        self.entries.get_mut(&sequence).map(|(d, used)| {
            *used = clock;
            d.clone()
        })
    }

    fn put(&mut self, sequence: usize, decoded: Arc<Decoded>) {
        let size = decoded.bytes();
        if size > self.budget || self.entries.contains_key(&sequence) {
            return;
        }
        while self.bytes + size > self.budget {
            let Some((&oldest, _)) = self.entries.iter().min_by_key(|(_, (_, used))| *used) else { break };
            let (gone, _) = self.entries.remove(&oldest).expect("present");
            self.bytes -= gone.bytes();
        }
        self.clock += 1;
        self.bytes += size;
        self.entries.insert(sequence, (decoded, self.clock));
    }
}

/// Loader settings.
#[derive(Clone, Debug)]
pub struct LoaderOptions {
    /// Frames per window (L).
    pub length: usize,
    /// Reader threads (at least 1).
    pub workers: usize,
    /// Batches decoded ahead of the consumer.
    pub prefetch: usize,
    /// Bytes of decoded sequences kept between batches.
    pub cache_bytes: usize,
}

/// Batches of an epoch, in index order whatever the number of workers.
pub struct Loader {
    results: Receiver<(usize, Result<Batch>)>,
    tickets: SyncSender<()>,
    pending: BTreeMap<usize, Result<Batch>>,
    next: usize,
    total: usize,
    workers: Vec<std::thread::JoinHandle<()>>,
}

impl Loader {
    /// Starts the workers over `batches` (from [`epoch_plan`], cut by the caller) reading `columns`.
    pub fn new(
        data: Arc<PrepData>,
        columns: Vec<String>,
        batches: Vec<Vec<WindowRef>>,
        options: &LoaderOptions,
    ) -> Loader {
        let total = batches.len();
        let prefetch = options.prefetch.max(1);
        let (ticket_tx, ticket_rx) = sync_channel::<()>(prefetch);
        for _ in 0..prefetch {
            ticket_tx.send(()).expect("fresh channel");
        }
        let (result_tx, results) = sync_channel(prefetch);
        let queue = Arc::new(Mutex::new((0usize, ticket_rx)));
        let batches = Arc::new(batches);
        let cache =
            Arc::new(Mutex::new(Cache { budget: options.cache_bytes, bytes: 0, clock: 0, entries: HashMap::new() }));
        let workers = (0..options.workers.max(1))
            .map(|_| {
                let (queue, batches, cache, data, columns, tx) =
                    (queue.clone(), batches.clone(), cache.clone(), data.clone(), columns.clone(), result_tx.clone());
                let length = options.length;
                std::thread::spawn(move || {
                    loop {
                        // take a ticket and the next batch index together
                        let index = {
                            let mut q = queue.lock().expect("queue");
                            if q.0 >= batches.len() || q.1.recv().is_err() {
                                return;
                            }
                            q.0 += 1;
                            q.0 - 1
                        };
                        let batch = assemble(&data, &columns, &batches[index], length, &cache)
                            .map(|windows| Batch { index, windows });
                        if tx.send((index, batch)).is_err() {
                            return;
                        }
                    }
                })
            })
            .collect();
        Loader { results, tickets: ticket_tx, pending: BTreeMap::new(), next: 0, total, workers }
    }
}

fn assemble(
    data: &PrepData,
    columns: &[String],
    refs: &[WindowRef],
    length: usize,
    cache: &Mutex<Cache>,
) -> Result<Vec<Window>> {
    let names: Vec<&str> = columns.iter().map(String::as_str).collect();
    refs.iter()
        .map(|&at| {
            let cached = cache.lock().expect("cache").get(at.sequence);
            let decoded = match cached {
                Some(d) => d,
                None => {
                    let d = Arc::new(decode_sequence(&data.sequences[at.sequence], &names)?);
                    cache.lock().expect("cache").put(at.sequence, d.clone());
                    d
                }
            };
            let valid_frames = decoded.frames.saturating_sub(at.start).min(length);
            let columns = decoded
                .columns
                .iter()
                .map(|(name, (width, values))| {
                    (name.clone(), (*width, values.window(*width, at.start, valid_frames, length)))
                })
                .collect();
            Ok(Window { at, valid: (0..length).map(|l| l < valid_frames).collect(), columns })
        })
        .collect()
}

impl Iterator for Loader {
    type Item = Result<Batch>;

    fn next(&mut self) -> Option<Result<Batch>> {
        if self.next >= self.total {
            return None;
        }
        while !self.pending.contains_key(&self.next) {
            match self.results.recv() {
                Ok((index, batch)) => {
                    self.pending.insert(index, batch);
                }
                Err(_) => return Some(Err(bad(Path::new("loader"), "the reader threads stopped"))),
            }
        }
        let batch = self.pending.remove(&self.next).expect("present");
        self.next += 1;
        let _ = self.tickets.send(());
        Some(batch)
    }
}

impl Drop for Loader {
    fn drop(&mut self) {
        // unblock the workers: no more tickets, no more receiver
        let (dead_tx, _) = sync_channel(1);
        drop(std::mem::replace(&mut self.tickets, dead_tx));
        let (_, dead_rx) = sync_channel(1);
        drop(std::mem::replace(&mut self.results, dead_rx));
        for w in self.workers.drain(..) {
            let _ = w.join();
        }
    }
}
