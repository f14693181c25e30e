//! The side tables: `sequences.parquet`, `objects.parquet`, `hand_templates.parquet`,
//! `bps_basis.parquet`, each
//! written atomically in one row group.

use super::sink::Location;
use crate::formats::{Error, Result};
use crate::stages::bps::Basis;
use crate::stages::object::ObjectModel;
use crate::store::write_atomic;
use arrow_array::builder::{
    BooleanBuilder, FixedSizeListBuilder, Float32Builder, ListBuilder, StringBuilder, UInt8Builder, UInt32Builder,
};
use arrow_array::{ArrayRef, Float32Array, RecordBatch, StringArray, UInt32Array, UInt64Array};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::WriterProperties;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::Arc;

/// Writes one table's batch (zstd), atomically.
pub(crate) fn write_table(path: &Path, batch: RecordBatch) -> Result<()> {
    let props = WriterProperties::builder()
        .set_compression(Compression::ZSTD(ZstdLevel::try_new(3).expect("level")))
        .set_created_by(format!("manidext {}", env!("CARGO_PKG_VERSION")))
        .build();
    let mut bytes = Vec::new();
    let mut writer = ArrowWriter::try_new(&mut bytes, batch.schema(), Some(props))
        .map_err(|e| Error::malformed("parquet", e.to_string()))?;
    writer.write(&batch).map_err(|e| Error::malformed("parquet", e.to_string()))?;
    writer.close().map_err(|e| Error::malformed("parquet", e.to_string()))?;
    write_atomic(path, &bytes).map_err(|e| match e {
        Error::Io { .. } => e,
        other => other.in_file(path),
    })
}

fn field(name: &str, ty: arrow_schema::DataType) -> Arc<arrow_schema::Field> {
    Arc::new(arrow_schema::Field::new(name, ty, false))
}

fn fixed_f32(values: impl Iterator<Item = Vec<f64>>, width: usize, rows: usize) -> ArrayRef {
    let mut b = FixedSizeListBuilder::with_capacity(Float32Builder::new(), width as i32, rows)
        .with_field(field("item", arrow_schema::DataType::Float32));
    for row in values {
        for v in row {
            b.values().append_value(v as f32);
        }
        b.append(true);
    }
    Arc::new(b.finish())
}
/// A sequence's row in `sequences.parquet` (kept in the journal between runs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SequenceRecord {
    pub id: String,
    pub dataset: String,
    pub subject: String,
    pub object: String,
    pub action: String,
    pub split: String,
    pub fps: f64,
    pub source_fps: f64,
    pub raw_frames: u32,
    pub clip_start: u32,
    pub clip_end: u32,
    pub frames: u32,
    /// Betas the hands are posed with at the clip's first frame (with `hand_template_files`).
    pub betas: Vec<f64>,
    /// Betas the dataset ships beside a personalised template (GRAB `*_betas.npy`).
    #[serde(default)]
    pub source_betas: Option<Vec<f64>>,
    /// Per hand: the personalised template file the hand was posed with (`None`: the
    /// hand model's own `v_template`).
    #[serde(default)]
    pub hand_template_files: [Option<String>; 2],
    pub start_rotation: Vec<f64>,
    pub start_translation: Vec<f64>,
    pub start_articulation: f64,
    pub source_files: Vec<String>,
    #[serde(default)]
    pub shape_source: String,
    #[serde(default)]
    pub hands_present: [bool; 2],
    /// (frames agreeing, frames compared) of the dataset's contact labels.
    #[serde(default)]
    pub contact_agreement: Option<[u32; 2]>,
    #[serde(default)]
    pub articulation_residual: Option<f64>,
    #[serde(default)]
    pub pivot_residual: Option<f64>,
    pub location: Location,
}

/// The id under which `hand_templates.parquet` holds a sequence's template of `side`
/// (`dataset/subject/side`), if it has one.
pub fn template_id(s: &SequenceRecord, side: &str) -> Option<String> {
    let h = usize::from(side == "right");
    s.hand_template_files[h].as_ref().map(|_| format!("{}/{}/{side}", s.dataset, s.subject))
}

pub fn write_sequences(path: &Path, rows: &[SequenceRecord]) -> Result<()> {
    let n = rows.len();
    let s = |f: &dyn Fn(&SequenceRecord) -> &str| -> ArrayRef {
        Arc::new(StringArray::from_iter_values(rows.iter().map(f)))
    };
    let u = |f: &dyn Fn(&SequenceRecord) -> u32| -> ArrayRef {
        Arc::new(UInt32Array::from_iter_values(rows.iter().map(f)))
    };
    let fl = |f: &dyn Fn(&SequenceRecord) -> f64| -> ArrayRef {
        Arc::new(Float32Array::from_iter_values(rows.iter().map(|r| f(r) as f32)))
    };
    let mut files = ListBuilder::new(StringBuilder::new()).with_field(field("item", arrow_schema::DataType::Utf8));
    for r in rows {
        for f in &r.source_files {
            files.values().append_value(f);
        }
        files.append(true);
    }
    let columns: Vec<ArrayRef> = vec![
        s(&|r| &r.id),
        s(&|r| &r.dataset),
        s(&|r| &r.subject),
        s(&|r| &r.object),
        s(&|r| &r.action),
        s(&|r| &r.split),
        fl(&|r| r.fps),
        fl(&|r| r.source_fps),
        u(&|r| r.raw_frames),
        u(&|r| r.clip_start),
        u(&|r| r.clip_end),
        u(&|r| r.frames),
        fixed_f32(rows.iter().map(|r| r.betas.clone()), 2 * schemas::HAND_BETAS, n),
        {
            let mut b = FixedSizeListBuilder::with_capacity(Float32Builder::new(), 2 * schemas::HAND_BETAS as i32, n)
                .with_field(field("item", arrow_schema::DataType::Float32));
            for r in rows {
                match &r.source_betas {
                    Some(v) => b.values().append_slice(&v.iter().map(|&x| x as f32).collect::<Vec<_>>()),
                    None => b.values().append_slice(&[0.0; 2 * schemas::HAND_BETAS]),
                }
                b.append(r.source_betas.is_some());
            }
            Arc::new(b.finish())
        },
        {
            let mut b = FixedSizeListBuilder::with_capacity(StringBuilder::new(), 2, n)
                .with_field(Arc::new(arrow_schema::Field::new("item", arrow_schema::DataType::Utf8, true)));
            for r in rows {
                for side in ["left", "right"] {
                    b.values().append_option(template_id(r, side));
                }
                b.append(true);
            }
            Arc::new(b.finish())
        },
        fixed_f32(rows.iter().map(|r| r.start_rotation.clone()), 9, n),
        fixed_f32(rows.iter().map(|r| r.start_translation.clone()), 3, n),
        fl(&|r| r.start_articulation),
        Arc::new(files.finish()),
        s(&|r| &r.shape_source),
        {
            let mut b = FixedSizeListBuilder::with_capacity(BooleanBuilder::new(), 2, n)
                .with_field(field("item", arrow_schema::DataType::Boolean));
            for r in rows {
                b.values().append_slice(&r.hands_present);
                b.append(true);
            }
            Arc::new(b.finish())
        },
        Arc::new(Float32Array::from_iter(
            rows.iter().map(|r| r.contact_agreement.map(|[a, n]| if n == 0 { 0.0 } else { a as f32 / n as f32 })),
        )),
        Arc::new(Float32Array::from_iter(rows.iter().map(|r| r.articulation_residual.map(|v| v as f32)))),
        Arc::new(Float32Array::from_iter(rows.iter().map(|r| r.pivot_residual.map(|v| v as f32)))),
        s(&|r| &r.location.shard),
        u(&|r| r.location.row_group),
        Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| r.location.first_row))),
    ];
    let batch = RecordBatch::try_new(Arc::new(schemas::tables::sequences::schema()), columns)
        .map_err(|e| Error::malformed("sequences", e.to_string()))?;
    write_table(path, batch)
}

pub fn write_objects(path: &Path, objects: &BTreeMap<(String, String), Arc<ObjectModel>>) -> Result<()> {
    let mut ids = StringBuilder::new();
    let mut datasets = StringBuilder::new();
    let mut vertices =
        ListBuilder::new(Float32Builder::new()).with_field(field("item", arrow_schema::DataType::Float32));
    let mut faces = ListBuilder::new(UInt32Builder::new()).with_field(field("item", arrow_schema::DataType::UInt32));
    let mut labels = ListBuilder::new(UInt8Builder::new()).with_field(field("item", arrow_schema::DataType::UInt8));
    let mut axis =
        FixedSizeListBuilder::new(Float32Builder::new(), 3).with_field(field("item", arrow_schema::DataType::Float32));
    let mut pivot =
        FixedSizeListBuilder::new(Float32Builder::new(), 3).with_field(field("item", arrow_schema::DataType::Float32));
    for ((dataset, name), o) in objects {
        ids.append_value(name);
        datasets.append_value(dataset);
        for v in o.vertices.iter().flatten() {
            vertices.values().append_value(*v as f32);
        }
        vertices.append(true);
        for f in o.faces.iter().flatten() {
            faces.values().append_value(*f);
        }
        faces.append(true);
        labels.values().append_slice(&o.part_of_vertex);
        labels.append(true);
        for (builder, value) in [(&mut axis, o.axis), (&mut pivot, o.pivot)] {
            for c in value.unwrap_or([0.0; 3]) {
                builder.values().append_value(c as f32);
            }
            builder.append(value.is_some());
        }
    }
    let columns: Vec<ArrayRef> = vec![
        Arc::new(ids.finish()),
        Arc::new(datasets.finish()),
        Arc::new(vertices.finish()),
        Arc::new(faces.finish()),
        Arc::new(labels.finish()),
        Arc::new(axis.finish()),
        Arc::new(pivot.finish()),
    ];
    let batch = RecordBatch::try_new(Arc::new(schemas::tables::objects::schema()), columns)
        .map_err(|e| Error::malformed("objects", e.to_string()))?;
    write_table(path, batch)
}

/// A personalised hand template as `hand_templates.parquet` stores it.
#[derive(Clone, Debug, PartialEq)]
pub struct HandTemplate {
    pub dataset: String,
    pub subject: String,
    pub side: String,
    pub source: String,
    /// 778 × 3, metres, as f32 (what the table stores).
    pub vertices: Vec<f32>,
    /// sha256 of `vertices` as little-endian f32.
    pub sha256: String,
}

impl HandTemplate {
    /// Reads the template mesh `file` (the one prep posed the hand with).
    pub fn load(dataset: &str, subject: &str, side: &str, file: &Path) -> Result<HandTemplate> {
        use sha2::{Digest, Sha256};
        let mesh = crate::formats::mesh::load(file)?;
        if mesh.vertices.len() != schemas::HAND_VERTICES {
            return Err(Error::malformed(
                "hand template",
                format!("{} vertices, expected {}", mesh.vertices.len(), schemas::HAND_VERTICES),
            )
            .in_file(file));
        }
        let vertices: Vec<f32> = mesh.vertices.iter().flatten().map(|&v| v as f32).collect();
        let mut hasher = Sha256::new();
        for v in &vertices {
            hasher.update(v.to_le_bytes());
        }
        Ok(HandTemplate {
            dataset: dataset.into(),
            subject: subject.into(),
            side: side.into(),
            source: file.to_string_lossy().into_owned(),
            vertices,
            sha256: crate::hex::hex(&hasher.finalize()),
        })
    }
}

/// `hand_templates.parquet`, one row per template id (sorted).
pub fn write_hand_templates(path: &Path, templates: &BTreeMap<String, HandTemplate>) -> Result<()> {
    let strings = |f: &dyn Fn(&HandTemplate) -> &str| -> ArrayRef {
        Arc::new(StringArray::from_iter_values(templates.values().map(f)))
    };
    let columns: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(templates.keys())),
        strings(&|t| &t.dataset),
        strings(&|t| &t.subject),
        strings(&|t| &t.side),
        strings(&|t| &t.source),
        strings(&|t| &t.sha256),
        fixed_f32(
            templates.values().map(|t| t.vertices.iter().map(|&v| f64::from(v)).collect()),
            3 * schemas::HAND_VERTICES,
            templates.len(),
        ),
    ];
    let batch = RecordBatch::try_new(Arc::new(schemas::tables::hand_templates::schema()), columns)
        .map_err(|e| Error::malformed("hand_templates", e.to_string()))?;
    write_table(path, batch)
}

pub fn write_bps(path: &Path, bases: &[(String, Basis)]) -> Result<()> {
    let columns: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from_iter_values(bases.iter().map(|(d, _)| d.as_str()))),
        Arc::new(Float32Array::from_iter_values(bases.iter().map(|(_, b)| b.radius as f32))),
        Arc::new(UInt64Array::from_iter_values(bases.iter().map(|(_, b)| b.seed))),
        Arc::new(StringArray::from_iter_values(bases.iter().map(|(_, b)| b.hash()))),
        fixed_f32(
            bases.iter().map(|(_, b)| b.points.iter().flatten().copied().collect()),
            3 * schemas::BPS_POINTS,
            bases.len(),
        ),
    ];
    let batch = RecordBatch::try_new(Arc::new(schemas::tables::bps_basis::schema()), columns)
        .map_err(|e| Error::malformed("bps_basis", e.to_string()))?;
    write_table(path, batch)
}
