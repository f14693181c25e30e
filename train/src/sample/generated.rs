//! What `manidext sample` writes, and how `eval` and `sql` read it back: a folder with
//! `generated/*.parquet` (one shard per sequence: one row per sample and frame, table
//! `generated`) and `generated.json`, the manifest, written last.
//!
//! A row carries the ground truth's keys (sequence id, frame; dataset, split, object), the
//! sample index and its seed, the object's pose (copied from the input, so a generated
//! sequence is self-contained), the generated hands in the prep's layout and the contact
//! information they were generated from: stage 1's C, `nearest_vertex` = i*(j) (the hand
//! vertex whose embedding is nearest the sampled E_map_j), and the correspondences j*(i)
//! with their weights as METHOD.md §4 derives them from those maps.

use crate::data::objects::Object;
use crate::data::{Columns, DataError, Result, Values};
use crate::sample::mesh;
use arrow_array::builder::{BooleanBuilder, FixedSizeListBuilder, PrimitiveBuilder};
use arrow_array::types::{ArrowPrimitiveType, Float32Type, UInt16Type};
use arrow_array::{
    Array, ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, RecordBatch, StringArray, UInt16Array,
    UInt32Array, UInt64Array,
};
use arrow_schema::{DataType, Field, Schema};
use schemas::tables::frames;
use schemas::{BPS_POINTS, HAND_BETAS, HAND_VERTICES};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The manifest of a generated folder.
/// (`pipeline::query::GENERATED_MANIFEST` names the same file for `sql`.)
pub const MANIFEST: &str = "generated.json";
/// The folder of its shards (table `generated`).
pub const SHARDS: &str = "generated";
/// Shard metadata key: the hash of everything the shard's rows depend on (a resume keeps
/// a shard only when it matches).
pub const META_KEY: &str = "manidext.generated_key";

pub const SAMPLE: &str = "sample";
pub const SEED: &str = "seed";
pub const DATASET: &str = "dataset";
pub const SPLIT: &str = "split";
pub const OBJECT: &str = "object";

const HAND: usize = crate::learn::mano::HAND;

/// One trained run a generated folder was made with.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunRef {
    pub dir: PathBuf,
    pub stage: String,
    pub config_hash: String,
    pub checkpoint_step: u64,
    pub model_sha256: String,
    /// Diffusion steps sampled (the base schedule respaced to this many).
    pub steps: usize,
    /// Frames per window and frames shared by consecutive windows.
    pub window: usize,
    pub overlap: usize,
}

/// The data a generated folder was made from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DataRef {
    pub dir: PathBuf,
    pub manifest_sha256: String,
    pub embedding_hash: String,
}

/// One generated sequence.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GeneratedSequence {
    pub id: String,
    pub dataset: String,
    pub split: String,
    pub object: String,
    pub frames: usize,
    pub fps: f64,
    /// `data` (a sequence of the data) or `trajectory:<file>`.
    pub source: String,
    /// The hands' template ids (`hand_templates.parquet`; null: the model's v_template).
    pub hand_template: [Option<String>; 2],
    /// A clip of a data sequence (`sample --clip`): its id is `sequence@start`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub clip: Option<crate::sample::Clip>,
    /// A trajectory file's own mesh (`mesh = PATH`): its copies in this folder.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mesh: Option<mesh::MeshRecord>,
    pub shard: String,
    pub sha256: String,
    pub samples: usize,
}

/// Seconds and frames of one `sample` call, per stage.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Speed {
    /// Frames generated (sequence frames × samples).
    pub frames: u64,
    pub stage1_seconds: f64,
    pub stage2_seconds: f64,
    /// The correspondences derived from stage 1's maps, between the stages.
    pub maps_seconds: f64,
    pub device: String,
}

impl Speed {
    pub fn fps(&self) -> [f64; 3] {
        let f = self.frames as f64;
        let total = self.stage1_seconds + self.stage2_seconds + self.maps_seconds;
        [f / self.stage1_seconds.max(1e-9), f / self.stage2_seconds.max(1e-9), f / total.max(1e-9)]
    }
}

/// `generated.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GeneratedManifest {
    pub kind: String,
    pub schema_version: String,
    pub data: DataRef,
    pub stage1: RunRef,
    pub stage2: RunRef,
    pub samples: usize,
    /// Sample k of a sequence is drawn with seed `seed + k`.
    pub seed: u64,
    /// Stage 2 was given the ground truth's contact information (`--gt-contact`), not
    /// stage 1's samples: the setting of V-MPVPE.
    pub gt_contact: bool,
    /// The denoising step both stages were sampled with (absent in folders made before
    /// there was a choice: DDPM).
    #[serde(default)]
    pub update: crate::learn::diffusion::Update,
    pub sequences: Vec<GeneratedSequence>,
    pub speed: Speed,
}

impl GeneratedManifest {
    pub fn read(dir: &Path) -> Result<GeneratedManifest> {
        let path = dir.join(MANIFEST);
        let bytes = std::fs::read(&path).map_err(|_| DataError::Bad {
            path: dir.to_owned(),
            message: format!("not a generated folder (no {MANIFEST}): run `manidext sample` first"),
        })?;
        serde_json::from_slice(&bytes).map_err(|e| DataError::Bad { path, message: e.to_string() })
    }
}

fn meta(layout: &str) -> HashMap<String, String> {
    HashMap::from([("layout".to_owned(), layout.to_owned())])
}

fn list(name: &str, item: DataType, width: usize, layout: &str) -> Field {
    Field::new(name, DataType::FixedSizeList(Arc::new(Field::new("item", item, false)), width as i32), false)
        .with_metadata(meta(layout))
}

/// The `generated` table's schema.
pub fn schema() -> Schema {
    let f32t = DataType::Float32;
    Schema::new(vec![
        Field::new(frames::SEQUENCE_ID, DataType::Utf8, false)
            .with_metadata(meta("the sequence generated for: a data sequence's id, or the trajectory file's id")),
        Field::new(DATASET, DataType::Utf8, false),
        Field::new(SPLIT, DataType::Utf8, false).with_metadata(meta("the data's split; `trajectory` for a file")),
        Field::new(OBJECT, DataType::Utf8, false).with_metadata(meta("objects.object_id")),
        Field::new(SAMPLE, DataType::UInt32, false).with_metadata(meta("sample index, 0 ..< --samples")),
        Field::new(SEED, DataType::UInt64, false)
            .with_metadata(meta("seed of this sample (--seed + sample); --seed it --samples 1 draws it again")),
        Field::new(frames::FRAME, DataType::UInt32, false),
        Field::new(frames::ARTICULATION, f32t.clone(), false).with_metadata(meta("rad, as the input")),
        list(frames::OBJECT_ROTATION, f32t.clone(), 9, "world rotation of the base part, as the input"),
        list(frames::OBJECT_TRANSLATION, f32t.clone(), 3, "m, world translation, as the input"),
        list(
            frames::HAND,
            f32t.clone(),
            2 * HAND,
            "generated hands, frames.hand's layout (the data's frame: object, or world when its config has \
             frame = world; 6D, flat-mean); NaN where absent",
        ),
        list(frames::BETAS, f32t.clone(), 2 * HAND_BETAS, "the betas the hands are posed with, as the input"),
        list(frames::HAND_PRESENT, DataType::Boolean, 2, "hand=[left,right]"),
        list(
            frames::CONTACT,
            f32t.clone(),
            2 * BPS_POINTS,
            "hand=[left,right]; stage 1's sampled C per object point (the ground truth's with gt_contact)",
        ),
        list(
            frames::NEAREST_VERTEX,
            DataType::UInt16,
            2 * BPS_POINTS,
            "hand=[left,right]; i*(j) = argmin_i |E_i - E_map_j| for stage 1's E_map; 65535 where absent",
        ),
        list(
            frames::CORRESPONDENCE,
            DataType::UInt16,
            2 * HAND_VERTICES,
            "hand=[left,right]; j*(i) from stage 1's maps (METHOD.md section 4); 65535 where absent",
        ),
        list(frames::CORRESPONDENCE_WEIGHT, f32t, 2 * HAND_VERTICES, "hand=[left,right]; w_i from stage 1's maps"),
    ])
}

/// One generated sample of a sequence, every frame.
#[derive(Clone, Debug, PartialEq)]
pub struct Sample {
    pub sample: u32,
    pub seed: u64,
    /// frames × 198 (NaN for absent hands).
    pub hand: Vec<f32>,
    /// frames × 1024.
    pub contact: Vec<f32>,
    /// frames × 1024.
    pub nearest_vertex: Vec<u16>,
    /// frames × 1556.
    pub correspondence: Vec<u16>,
    pub correspondence_weight: Vec<f32>,
}

/// What a shard repeats from the input per frame.
pub struct FrameKeys<'a> {
    pub id: &'a str,
    pub dataset: &'a str,
    pub split: &'a str,
    pub object: &'a str,
    pub frames: usize,
    pub articulation: &'a [f32],
    pub rotation: &'a [f32],
    pub translation: &'a [f32],
    pub betas: &'a [f32],
    pub present: &'a [bool],
}

/// A fixed-size list column of `width` items per row from a flat run of values.
fn list_of<T: ArrowPrimitiveType>(width: usize, rows: usize, values: impl Iterator<Item = T::Native>) -> ArrayRef {
    let mut b = FixedSizeListBuilder::with_capacity(PrimitiveBuilder::<T>::new(), width as i32, rows)
        .with_field(Arc::new(Field::new("item", T::DATA_TYPE, false)));
    for (count, v) in values.enumerate() {
        b.values().append_value(v);
        if (count + 1) % width == 0 {
            b.append(true);
        }
    }
    Arc::new(b.finish())
}

fn f32_list(width: usize, rows: usize, values: impl Iterator<Item = f32>) -> ArrayRef {
    list_of::<Float32Type>(width, rows, values)
}

fn u16_list(width: usize, rows: usize, values: impl Iterator<Item = u16>) -> ArrayRef {
    list_of::<UInt16Type>(width, rows, values)
}

/// The shard of one sequence's samples, as Parquet bytes (zstd), `key` in its metadata.
pub fn shard_bytes(keys: &FrameKeys<'_>, samples: &[Sample], key: &str) -> Result<Vec<u8>> {
    use parquet::arrow::ArrowWriter;
    use parquet::basic::{Compression, ZstdLevel};
    use parquet::file::metadata::KeyValue;
    use parquet::file::properties::WriterProperties;
    let n = keys.frames;
    let rows = n * samples.len();
    let schema = Arc::new(schema());
    let repeat_str = |s: &str| -> ArrayRef { Arc::new(StringArray::from_iter_values(std::iter::repeat_n(s, rows))) };
    let per_frame = |v: &[f32], width: usize| {
        f32_list(width, rows, samples.iter().flat_map(move |_| v[..n * width].iter().copied()))
    };
    let mut present = FixedSizeListBuilder::with_capacity(BooleanBuilder::new(), 2, rows)
        .with_field(Arc::new(Field::new("item", DataType::Boolean, false)));
    for _ in samples {
        for f in 0..n {
            present.values().append_slice(&keys.present[2 * f..2 * f + 2]);
            present.append(true);
        }
    }
    let columns: Vec<ArrayRef> = vec![
        repeat_str(keys.id),
        repeat_str(keys.dataset),
        repeat_str(keys.split),
        repeat_str(keys.object),
        Arc::new(UInt32Array::from_iter_values(samples.iter().flat_map(|s| std::iter::repeat_n(s.sample, n)))),
        Arc::new(UInt64Array::from_iter_values(samples.iter().flat_map(|s| std::iter::repeat_n(s.seed, n)))),
        Arc::new(UInt32Array::from_iter_values(samples.iter().flat_map(|_| 0..n as u32))),
        Arc::new(Float32Array::from_iter_values(samples.iter().flat_map(|_| keys.articulation[..n].iter().copied()))),
        per_frame(keys.rotation, 9),
        per_frame(keys.translation, 3),
        f32_list(2 * HAND, rows, samples.iter().flat_map(|s| s.hand.iter().copied())),
        per_frame(keys.betas, 2 * HAND_BETAS),
        Arc::new(present.finish()),
        f32_list(2 * BPS_POINTS, rows, samples.iter().flat_map(|s| s.contact.iter().copied())),
        u16_list(2 * BPS_POINTS, rows, samples.iter().flat_map(|s| s.nearest_vertex.iter().copied())),
        u16_list(2 * HAND_VERTICES, rows, samples.iter().flat_map(|s| s.correspondence.iter().copied())),
        f32_list(2 * HAND_VERTICES, rows, samples.iter().flat_map(|s| s.correspondence_weight.iter().copied())),
    ];
    let bad = |e: String| DataError::Bad { path: PathBuf::from(keys.id), message: e };
    let batch = RecordBatch::try_new(schema.clone(), columns).map_err(|e| bad(e.to_string()))?;
    let props = WriterProperties::builder()
        .set_compression(Compression::ZSTD(ZstdLevel::try_new(3).expect("level")))
        .set_created_by(format!("manidext {}", env!("CARGO_PKG_VERSION")))
        .set_key_value_metadata(Some(vec![KeyValue::new(META_KEY.to_owned(), key.to_owned())]))
        .build();
    let mut bytes = Vec::new();
    let mut writer = ArrowWriter::try_new(&mut bytes, schema, Some(props)).map_err(|e| bad(e.to_string()))?;
    writer.write(&batch).map_err(|e| bad(e.to_string()))?;
    writer.close().map_err(|e| bad(e.to_string()))?;
    Ok(bytes)
}

/// The key stored in a shard's metadata (None when the file is not a readable shard).
pub fn shard_key(path: &Path) -> Option<String> {
    let file = std::fs::File::open(path).ok()?;
    let reader = parquet::file::serialized_reader::SerializedFileReader::new(file).ok()?;
    use parquet::file::reader::FileReader;
    reader
        .metadata()
        .file_metadata()
        .key_value_metadata()?
        .iter()
        .find(|kv| kv.key == META_KEY)
        .and_then(|kv| kv.value.clone())
}

/// A shard read back: per sample (in sample order), its columns by name, as `Values`.
pub struct ReadShard {
    pub frames: usize,
    pub samples: Vec<(u32, u64, Columns)>,
}

/// Reads one sequence's shard; every sample must have `frames` rows in frame order.
pub fn read_shard(path: &Path, frames: usize) -> Result<ReadShard> {
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    let bad = |m: String| DataError::Bad { path: path.to_owned(), message: m };
    let file = std::fs::File::open(path).map_err(|source| DataError::Io { path: path.to_owned(), source })?;
    let reader =
        ParquetRecordBatchReaderBuilder::try_new(file).and_then(|b| b.build()).map_err(|e| bad(e.to_string()))?;
    let mut samples: Vec<(u32, u64, Columns)> = Vec::new();
    let mut row_frame = 0usize;
    for batch in reader {
        let b = batch.map_err(|e| bad(e.to_string()))?;
        let get = |name: &str| b.column_by_name(name).ok_or_else(|| bad(format!("no column {name}")));
        let sample = get(SAMPLE)?.as_any().downcast_ref::<UInt32Array>().ok_or_else(|| bad("sample type".into()))?;
        let seed = get(SEED)?.as_any().downcast_ref::<UInt64Array>().ok_or_else(|| bad("seed type".into()))?;
        let frame =
            get(frames::FRAME)?.as_any().downcast_ref::<UInt32Array>().ok_or_else(|| bad("frame type".into()))?.clone();
        for r in 0..b.num_rows() {
            if row_frame == 0 {
                samples.push((sample.value(r), seed.value(r), BTreeMap::new()));
            }
            let current = samples.last().expect("pushed");
            if frame.value(r) as usize != row_frame || sample.value(r) != current.0 {
                return Err(bad(format!("row {r}: sample {} frame {} out of order", sample.value(r), frame.value(r))));
            }
            row_frame = (row_frame + 1) % frames.max(1);
        }
        // columns, cut per sample by row ranges
        for name in [
            frames::ARTICULATION,
            frames::OBJECT_ROTATION,
            frames::OBJECT_TRANSLATION,
            frames::HAND,
            frames::BETAS,
            frames::HAND_PRESENT,
            frames::CONTACT,
            frames::NEAREST_VERTEX,
            frames::CORRESPONDENCE,
            frames::CORRESPONDENCE_WEIGHT,
        ] {
            let column = get(name)?;
            let (width, items) = match column.as_any().downcast_ref::<FixedSizeListArray>() {
                Some(list) => {
                    let w = list.value_length() as usize;
                    (w, list.values().slice(list.offset() * w, list.len() * w))
                }
                None => (1, column.clone()),
            };
            let values = if let Some(a) = items.as_any().downcast_ref::<Float32Array>() {
                Values::F32(a.values().to_vec())
            } else if let Some(a) = items.as_any().downcast_ref::<UInt16Array>() {
                Values::U16(a.values().to_vec())
            } else if let Some(a) = items.as_any().downcast_ref::<BooleanArray>() {
                Values::Bool((0..a.len()).map(|i| a.value(i)).collect())
            } else {
                return Err(bad(format!("{name}: items are not f32, u16 or bool")));
            };
            // append this batch's rows to the samples they belong to
            let mut at = 0usize;
            for r in 0..b.num_rows() {
                let s = samples.iter().position(|x| x.0 == sample.value(r)).expect("sample seen");
                let slot = samples[s].2.entry(name.to_owned()).or_insert_with(|| {
                    (
                        width,
                        match &values {
                            Values::F32(_) => Values::F32(Vec::new()),
                            Values::U16(_) => Values::U16(Vec::new()),
                            Values::Bool(_) => Values::Bool(Vec::new()),
                        },
                    )
                });
                match (&mut slot.1, &values) {
                    (Values::F32(out), Values::F32(v)) => out.extend_from_slice(&v[at..at + width]),
                    (Values::U16(out), Values::U16(v)) => out.extend_from_slice(&v[at..at + width]),
                    (Values::Bool(out), Values::Bool(v)) => out.extend_from_slice(&v[at..at + width]),
                    _ => return Err(bad(format!("{name}: mixed types"))),
                }
                at += width;
            }
        }
    }
    // every column its table width, every sample its frames: readers index by them
    let widths = [
        (frames::HAND, 2 * HAND),
        (frames::BETAS, 2 * schemas::HAND_BETAS),
        (frames::HAND_PRESENT, 2),
        (frames::OBJECT_ROTATION, 9),
        (frames::OBJECT_TRANSLATION, 3),
        (frames::ARTICULATION, 1),
        (frames::CONTACT, 2 * schemas::BPS_POINTS),
        (frames::CORRESPONDENCE_WEIGHT, 2 * schemas::HAND_VERTICES),
    ];
    for (s, _, columns) in &samples {
        if columns.get(frames::HAND).is_none_or(|(w, v)| v.len() != w * frames) {
            return Err(bad(format!("sample {s} does not have {frames} frames")));
        }
        for (name, width) in widths {
            match columns.get(name) {
                Some((w, v)) if *w == width && v.len() == width * frames => {}
                Some((w, v)) => {
                    return Err(bad(format!(
                        "sample {s}: {name} has {} values of width {w}, expected {frames} frames of {width}",
                        v.len()
                    )));
                }
                None => return Err(bad(format!("sample {s}: no column {name}"))),
            }
        }
    }
    Ok(ReadShard { frames, samples })
}

/// A sequence id with every character but ASCII letters, digits, `-` and `.` as `_`.
pub fn safe_name(id: &str) -> String {
    id.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '.' { c } else { '_' }).collect()
}

/// A file name for a sequence id: its safe characters and a hash of the id.
pub fn shard_name(id: &str) -> String {
    format!("{}-{:08x}.parquet", safe_name(id), fnv(id.as_bytes()) as u32)
}

/// FNV-1a, 64 bits.
pub fn fnv(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3))
}

/// The object of a generated sequence: its own mesh from the generated folder's copies
/// (each checked against its recorded sha256), else the data's object (dataset, object).
pub fn object_of(
    generated_dir: &Path,
    sequence: &GeneratedSequence,
    objects: &BTreeMap<(String, String), Object>,
    data_dir: &Path,
) -> Result<Object> {
    if let Some(r) = &sequence.mesh
        && (r.files.is_empty() || r.files.len() > 2 || r.files.len() != r.sha256.len())
    {
        return Err(mesh::bad(
            &generated_dir.join(MANIFEST),
            format!(
                "{}: its mesh record names {} file(s) and {} sha256(s)",
                sequence.id,
                r.files.len(),
                r.sha256.len()
            ),
        ));
    }
    let Some(record) = &sequence.mesh else {
        return objects.get(&(sequence.dataset.clone(), sequence.object.clone())).cloned().ok_or_else(|| {
            mesh::bad(
                &data_dir.join("objects.parquet"),
                format!("no object {}/{} (of {})", sequence.dataset, sequence.object, sequence.id),
            )
        });
    };
    let mut files = Vec::new();
    for (file, want) in record.files.iter().zip(&record.sha256) {
        let path = generated_dir.join(file);
        let bytes = std::fs::read(&path).map_err(|source| DataError::Io { path: path.clone(), source })?;
        if &mesh::sha256_hex(&bytes) != want {
            return Err(mesh::bad(
                &path,
                format!("{}'s mesh copy changed since it was sampled (sha256 {want} recorded)", sequence.id),
            ));
        }
        files.push(path);
    }
    Ok(mesh::load(&sequence.object, &mesh::OwnMesh { files, hinge: record.hinge.clone() })?.0)
}
