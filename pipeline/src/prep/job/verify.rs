//! `manidext verify`: a prep output checked against its raw inputs. Each chosen sequence is
//! read again from its raw files by the dataset's reader and its hands posed as the reader
//! delivers them (world frame, the reader's MANO parameters and model); the output's stored
//! hands are posed from the output alone (`hand_templates.parquet`, the per-frame betas, the
//! 99-vector's documented 6D layout), and the two are compared vertex by vertex, in the
//! output's frame: the raw world hands are mapped into the object's frame with the raw
//! file's object pose, or compared as they are for an output prepped with `--frame world`.
//! Both sides come from the same reader (`Source::load`, its resampling included) and the
//! same MANO forward pass, so what it checks is what prep does after the reader: the clip
//! (each stored frame's source frame), the canonical root about the shaped wrist, the 6D
//! encoding, the f32 storage, the stored templates and betas. A reader's own conventions are
//! checked elsewhere (against smplx, `tests/it/contract.rs`).

use super::Manifest;
use super::plan::Source;
use crate::formats::{Error, Result};
use crate::hand::{ForwardOptions, HandModels, HandParams, LoadOptions, Orient, Pose};
use crate::prep::config::PrepConfig;
use crate::stages::canon::Frame;
use arrow_array::{Array, BooleanArray, FixedSizeListArray, Float32Array, RecordBatch, StringArray, UInt32Array};
use nalgebra::{Matrix3, Vector3};
use parquet::arrow::ProjectionMask;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// One sequence compared.
#[derive(Clone, Debug, PartialEq)]
pub struct SequenceCheck {
    pub id: String,
    /// Output frames compared.
    pub frames: usize,
    /// Hand-frames compared (present hands).
    pub hands: usize,
    /// The largest vertex distance (m) and where: (output frame, hand 0 left / 1 right, vertex).
    pub worst: f64,
    pub worst_at: (usize, usize, usize),
}

fn bad(path: &Path, message: impl Into<String>) -> Error {
    Error::malformed("verify", format!("{}: {}", path.display(), message.into()))
}

fn read_batches(path: &Path, columns: Option<&[&str]>, row_group: Option<usize>) -> Result<Vec<RecordBatch>> {
    let file = std::fs::File::open(path).map_err(|e| bad(path, e.to_string()))?;
    let mut builder = ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| bad(path, e.to_string()))?;
    if let Some(columns) = columns {
        let schema = builder.parquet_schema();
        let indices: Vec<usize> = (0..schema.num_columns())
            .filter(|&i| columns.contains(&schema.column(i).path().parts()[0].as_str()))
            .collect();
        let mask = ProjectionMask::leaves(schema, indices);
        builder = builder.with_projection(mask);
    }
    if let Some(g) = row_group {
        if g >= builder.metadata().num_row_groups() {
            return Err(bad(path, format!("no row group {g}")));
        }
        builder = builder.with_row_groups(vec![g]);
    }
    let reader = builder.build().map_err(|e| bad(path, e.to_string()))?;
    reader.collect::<std::result::Result<Vec<_>, _>>().map_err(|e| bad(path, e.to_string()))
}

fn column<'a, T: 'static>(batch: &'a RecordBatch, name: &str, path: &Path) -> Result<&'a T> {
    batch
        .column_by_name(name)
        .and_then(|c| c.as_any().downcast_ref::<T>())
        .ok_or_else(|| bad(path, format!("column {name} is missing or has another type")))
}

/// Row `row` of a fixed-size list column as f64 (f32 or bool items).
fn list(batch: &RecordBatch, name: &str, row: usize, path: &Path) -> Result<Vec<f64>> {
    let a = column::<FixedSizeListArray>(batch, name, path)?;
    let values = a.value(row);
    if let Some(f) = values.as_any().downcast_ref::<Float32Array>() {
        Ok(f.iter().map(|v| v.map_or(f64::NAN, f64::from)).collect())
    } else if let Some(b) = values.as_any().downcast_ref::<BooleanArray>() {
        Ok((0..b.len()).map(|i| f64::from(u8::from(b.value(i)))).collect())
    } else {
        Err(bad(path, format!("column {name}: unexpected item type")))
    }
}

/// Where a sequence's rows are and its templates, from `sequences.parquet`.
struct Entry {
    dataset: String,
    shard: PathBuf,
    row_group: usize,
    frames: usize,
    templates: [Option<String>; 2],
}

fn entries(out: &Path) -> Result<BTreeMap<String, Entry>> {
    let path = out.join("sequences.parquet");
    let mut map = BTreeMap::new();
    for b in read_batches(&path, None, None)? {
        let ids = column::<StringArray>(&b, "sequence_id", &path)?;
        let datasets = column::<StringArray>(&b, "dataset", &path)?;
        let shards = column::<StringArray>(&b, "shard", &path)?;
        let groups = column::<UInt32Array>(&b, "row_group", &path)?;
        let frames = column::<UInt32Array>(&b, "frames", &path)?;
        let templates = column::<FixedSizeListArray>(&b, "hand_template", &path)?;
        for r in 0..b.num_rows() {
            let t = templates.value(r);
            let t = t.as_any().downcast_ref::<StringArray>().ok_or_else(|| bad(&path, "hand_template"))?;
            if t.len() != 2 {
                return Err(bad(&path, format!("row {r}: hand_template holds {} entries, not 2", t.len())));
            }
            let template = |h: usize| t.is_valid(h).then(|| t.value(h).to_owned());
            map.insert(
                ids.value(r).to_owned(),
                Entry {
                    dataset: datasets.value(r).to_owned(),
                    shard: out.join(shards.value(r)),
                    row_group: groups.value(r) as usize,
                    frames: frames.value(r) as usize,
                    templates: [template(0), template(1)],
                },
            );
        }
    }
    Ok(map)
}

fn templates(out: &Path) -> Result<BTreeMap<String, Vec<[f64; 3]>>> {
    let path = out.join("hand_templates.parquet");
    let mut map = BTreeMap::new();
    if !path.exists() {
        return Ok(map);
    }
    for b in read_batches(&path, None, None)? {
        let ids = column::<StringArray>(&b, "template_id", &path)?;
        for r in 0..b.num_rows() {
            let v = list(&b, "vertices", r, &path)?;
            map.insert(ids.value(r).to_owned(), v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect());
        }
    }
    Ok(map)
}

fn decode_6d(v: &[f64]) -> Matrix3<f64> {
    crate::geometry::rotation::decode(&[v[0], v[1], v[2], v[3], v[4], v[5]])
}

/// The sequences of a prep output, sorted by id.
pub fn sequence_ids(out: &Path) -> Result<Vec<String>> {
    Ok(entries(out)?.into_keys().collect())
}

/// Compares the stored hands of `ids` in the prep output `out` with the raw hands their
/// reader poses. `config` is the output's (the manifest's) with the caller's replacements of
/// dataset roots and the hand model; `progress(k, n, id)` before each sequence.
pub fn verify(
    out: &Path,
    config: &PrepConfig,
    ids: &[String],
    progress: &mut dyn FnMut(usize, usize, &str),
) -> Result<Vec<SequenceCheck>> {
    let manifest: Manifest = {
        let path = out.join("manifest.json");
        let bytes = std::fs::read(&path).map_err(|e| bad(&path, e.to_string()))?;
        serde_json::from_slice(&bytes).map_err(|e| bad(&path, e.to_string()))?
    };
    let load = LoadOptions { fix_left_shapedirs: config.left_shapedirs_fix, ..LoadOptions::default() };
    let hands = HandModels::load_dir(&config.hand_model, &load)?;
    if hands.content_hash() != manifest.hand_model_hash {
        return Err(Error::malformed(
            "verify",
            format!(
                "{} is not the hand model {} was made with (content hash {} against the manifest's {})",
                config.hand_model.display(),
                out.display(),
                hands.content_hash(),
                manifest.hand_model_hash
            ),
        ));
    }
    let entries = entries(out)?;
    let stored_templates = templates(out)?;
    let mut sources: BTreeMap<String, Source> = BTreeMap::new();
    let world = config.frame == Frame::World;
    let options = ForwardOptions { flat_hand_mean: true, ..ForwardOptions::default() };
    let mut checks = Vec::new();
    for (k, id) in ids.iter().enumerate() {
        progress(k, ids.len(), id);
        let entry = entries.get(id).ok_or_else(|| bad(out, format!("no sequence {id}")))?;
        if !sources.contains_key(&entry.dataset) {
            let d = config.dataset(&entry.dataset).ok_or_else(|| bad(out, format!("no dataset {}", entry.dataset)))?;
            sources.insert(entry.dataset.clone(), Source::open(d)?);
        }
        let source = &sources[&entry.dataset];
        let index = source
            .sequences()
            .iter()
            .position(|s| &s.id == id)
            .ok_or_else(|| bad(out, format!("{id} is not in its dataset's raw files any more")))?;
        let raw = source.load(index, &hands)?;
        // the output's rows of the sequence
        let columns = ["sequence_id", "source_frame", "hand", "betas", "hand_present"];
        let batches = read_batches(&entry.shard, Some(&columns), Some(entry.row_group))?;
        let mut rows: Vec<(RecordBatch, usize)> = Vec::new();
        for b in &batches {
            let ids = column::<StringArray>(b, "sequence_id", &entry.shard)?;
            for r in 0..b.num_rows() {
                if ids.value(r) == id {
                    rows.push((b.clone(), r));
                }
            }
        }
        if rows.len() != entry.frames {
            return Err(bad(
                &entry.shard,
                format!("{id}: {} rows, sequences.parquet says {}", rows.len(), entry.frames),
            ));
        }
        // the stored hands' models: the output's template where the sequence has one
        let mut stored_models = [hands.left.clone(), hands.right.clone()];
        for (h, model) in stored_models.iter_mut().enumerate() {
            if let Some(t) = &entry.templates[h] {
                let vertices = stored_templates
                    .get(t)
                    .ok_or_else(|| bad(out, format!("{id}: template {t} is not in hand_templates.parquet")))?;
                if vertices.len() != model.v_template.len() {
                    return Err(bad(
                        out,
                        format!(
                            "{id}: template {t} has {} vertices, the model {}",
                            vertices.len(),
                            model.v_template.len()
                        ),
                    ));
                }
                model.v_template = vertices.clone();
            }
        }
        let mut check = SequenceCheck { id: id.clone(), frames: rows.len(), hands: 0, worst: 0.0, worst_at: (0, 0, 0) };
        for (f, (b, r)) in rows.iter().enumerate() {
            let source_frame = column::<UInt32Array>(b, "source_frame", &entry.shard)?.value(*r);
            let at = raw.source_frames.iter().position(|&s| s == source_frame).ok_or_else(|| {
                bad(&entry.shard, format!("{id}: source frame {source_frame} is not one the reader delivers"))
            })?;
            let hand = list(b, "hand", *r, &entry.shard)?;
            let betas = list(b, "betas", *r, &entry.shard)?;
            let present = list(b, "hand_present", *r, &entry.shard)?;
            if hand.len() != 2 * schemas::HAND_VECTOR || betas.len() != 2 * schemas::HAND_BETAS || present.len() != 2 {
                return Err(bad(&entry.shard, format!("{id} frame {f}: hand, betas or hand_present of another width")));
            }
            let pose = &raw.object_poses[at];
            for h in 0..2 {
                let raw_present = raw.present()[h];
                if (present[h] == 1.0) != raw_present {
                    return Err(bad(
                        &entry.shard,
                        format!("{id} frame {f}: hand {h} presence differs from the raw file"),
                    ));
                }
                if !raw_present {
                    continue;
                }
                // the raw hand, posed by the reader (world), in the output's frame
                let model = raw.models[h].as_deref().unwrap_or(if h == 0 { &hands.left } else { &hands.right });
                let world_hand = model.forward(&raw.hands[h][at], &options)?;
                let expected: Vec<Vector3<f64>> = world_hand
                    .vertices
                    .iter()
                    .map(|p| {
                        let p = Vector3::from(*p);
                        if world { p } else { pose.rotation.transpose() * (p - pose.translation) }
                    })
                    .collect();
                // the stored hand, posed from the output alone
                let v = &hand[h * 99..(h + 1) * 99];
                let stored = &stored_models[h];
                let params = HandParams {
                    betas: betas[h * 10..(h + 1) * 10].to_vec(),
                    global_orient: Orient::Matrix(decode_6d(&v[3..9])),
                    hand_pose: Pose::Matrices((0..15).map(|j| decode_6d(&v[9 + 6 * j..15 + 6 * j])).collect()),
                    transl: [v[0], v[1], v[2]],
                };
                let posed = stored.forward(&params, &options)?;
                for (i, (p, e)) in posed.vertices.iter().zip(&expected).enumerate() {
                    let d = (Vector3::from(*p) - e).norm();
                    if d > check.worst || d.is_nan() {
                        check.worst = if d.is_nan() { f64::INFINITY } else { d };
                        check.worst_at = (f, h, i);
                    }
                }
                check.hands += 1;
            }
        }
        checks.push(check);
    }
    progress(ids.len(), ids.len(), "");
    Ok(checks)
}
