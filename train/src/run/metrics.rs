//! `metrics.parquet`: one row per logged step (loss, each term, validation loss, learning
//! rate, gradient norm, speed), written whole and atomically, read back on resume.

use super::{Result, bad, io, write_atomic};
use std::path::Path;
use std::sync::Arc;

/// One row of `metrics.parquet`.
#[derive(Clone, Debug, PartialEq)]
pub struct MetricRow {
    pub step: u64,
    pub loss: f32,
    /// The stage's loss terms: (name, value), written as `loss_<name>` columns.
    pub terms: Vec<(String, f32)>,
    pub validation_loss: Option<f32>,
    pub learning_rate: f32,
    pub gradient_norm: f32,
    pub steps_per_second: f32,
    pub wall_seconds: f32,
}

pub(super) fn write_metrics(path: &Path, rows: &[MetricRow]) -> Result<()> {
    use arrow_array::{ArrayRef, Float32Array, RecordBatch, UInt64Array};
    use arrow_schema::{DataType, Field, Schema};
    let f = |name: &str, nullable| Field::new(name, DataType::Float32, nullable);
    let names: Vec<String> = rows.first().map(|r| r.terms.iter().map(|(n, _)| n.clone()).collect()).unwrap_or_default();
    let mut fields = vec![Field::new("step", DataType::UInt64, false), f("loss", false)];
    fields.extend(names.iter().map(|n| f(&format!("loss_{n}"), false)));
    fields.extend([
        f("validation_loss", true),
        f("learning_rate", false),
        f("gradient_norm", false),
        f("steps_per_second", false),
        f("wall_seconds", false),
    ]);
    let schema = Arc::new(Schema::new(fields));
    let col =
        |g: &dyn Fn(&MetricRow) -> f32| -> ArrayRef { Arc::new(Float32Array::from_iter_values(rows.iter().map(g))) };
    let mut columns: Vec<ArrayRef> =
        vec![Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| r.step))), col(&|r| r.loss)];
    for k in 0..names.len() {
        columns.push(col(&|r| r.terms.get(k).map_or(f32::NAN, |t| t.1)));
    }
    columns.extend([
        Arc::new(Float32Array::from_iter(rows.iter().map(|r| r.validation_loss))) as ArrayRef,
        col(&|r| r.learning_rate),
        col(&|r| r.gradient_norm),
        col(&|r| r.steps_per_second),
        col(&|r| r.wall_seconds),
    ]);
    let batch = RecordBatch::try_new(schema.clone(), columns).map_err(|e| bad(path, e.to_string()))?;
    let mut bytes = Vec::new();
    let mut writer =
        parquet::arrow::ArrowWriter::try_new(&mut bytes, schema, None).map_err(|e| bad(path, e.to_string()))?;
    writer.write(&batch).map_err(|e| bad(path, e.to_string()))?;
    writer.close().map_err(|e| bad(path, e.to_string()))?;
    write_atomic(path, &bytes)
}

/// Reads `metrics.parquet` back (for a resume); the terms are its `loss_<name>` columns.
pub fn read_metrics(path: &Path) -> Result<Vec<MetricRow>> {
    use arrow_array::{Array, Float32Array, UInt64Array};
    if !path.is_file() {
        return Ok(Vec::new());
    }
    let file = std::fs::File::open(path).map_err(io(path))?;
    let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
        .and_then(|b| b.build())
        .map_err(|e| bad(path, e.to_string()))?;
    let mut rows = Vec::new();
    for batch in reader {
        let batch = batch.map_err(|e| bad(path, e.to_string()))?;
        let f = |name: &str| -> Result<Float32Array> {
            batch
                .column_by_name(name)
                .and_then(|c| c.as_any().downcast_ref::<Float32Array>().cloned())
                .ok_or_else(|| bad(path, format!("no f32 column {name}")))
        };
        let steps = batch
            .column_by_name("step")
            .and_then(|c| c.as_any().downcast_ref::<UInt64Array>().cloned())
            .ok_or_else(|| bad(path, "no step column"))?;
        let names: Vec<String> = batch
            .schema()
            .fields()
            .iter()
            .filter_map(|field| field.name().strip_prefix("loss_").map(str::to_owned))
            .collect();
        let terms: Vec<Float32Array> = names.iter().map(|n| f(&format!("loss_{n}"))).collect::<Result<_>>()?;
        let (loss, validation, lr, norm, rate, wall) = (
            f("loss")?,
            f("validation_loss")?,
            f("learning_rate")?,
            f("gradient_norm")?,
            f("steps_per_second")?,
            f("wall_seconds")?,
        );
        for r in 0..batch.num_rows() {
            rows.push(MetricRow {
                step: steps.value(r),
                loss: loss.value(r),
                terms: names.iter().zip(&terms).map(|(n, t)| (n.clone(), t.value(r))).collect(),
                validation_loss: validation.is_valid(r).then(|| validation.value(r)),
                learning_rate: lr.value(r),
                gradient_norm: norm.value(r),
                steps_per_second: rate.value(r),
                wall_seconds: wall.value(r),
            });
        }
    }
    Ok(rows)
}
