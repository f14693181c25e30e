//! Results out: as an aligned table, CSV or JSON text, or a Parquet file.

use super::{QueryError, df};
use arrow_array::cast::AsArray;
use arrow_array::types::{
    Float32Type, Float64Type, Int32Type, Int64Type, UInt8Type, UInt16Type, UInt32Type, UInt64Type,
};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::{DataType, Schema};
use std::path::Path;
use std::sync::Arc;

/// How `manidext sql` prints a result.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    Table,
    Csv,
    Json,
}

/// A result as text: an aligned table, CSV (lists as `[a, b]`), or JSON (an array of
/// objects, lists as arrays, NaN and infinities as null).
pub fn render(batches: &[RecordBatch], format: Format) -> Result<String, QueryError> {
    match format {
        Format::Table => {
            let t = datafusion::arrow::util::pretty::pretty_format_batches(batches).map_err(|e| df(e.into()))?;
            Ok(t.to_string())
        }
        Format::Csv => {
            let mut out = String::new();
            let Some(first) = batches.first() else { return Ok(out) };
            let names: Vec<String> = first.schema().fields().iter().map(|f| csv_field(f.name())).collect();
            out.push_str(&names.join(","));
            out.push('\n');
            let options = datafusion::arrow::util::display::FormatOptions::default().with_null("");
            for b in batches {
                let formatters: Vec<_> = b
                    .columns()
                    .iter()
                    .map(|c| datafusion::arrow::util::display::ArrayFormatter::try_new(c.as_ref(), &options))
                    .collect::<Result<_, _>>()
                    .map_err(|e| df(e.into()))?;
                for row in 0..b.num_rows() {
                    let cells: Vec<String> = formatters.iter().map(|f| csv_field(&f.value(row).to_string())).collect();
                    out.push_str(&cells.join(","));
                    out.push('\n');
                }
            }
            Ok(out)
        }
        Format::Json => {
            let mut rows = Vec::new();
            for b in batches {
                let schema = b.schema();
                for row in 0..b.num_rows() {
                    let mut obj = serde_json::Map::new();
                    for (f, c) in schema.fields().iter().zip(b.columns()) {
                        obj.insert(f.name().clone(), json_value(c.as_ref(), row)?);
                    }
                    rows.push(serde_json::Value::Object(obj));
                }
            }
            Ok(serde_json::to_string_pretty(&rows).expect("json"))
        }
    }
}

/// Rows of a result as JSON values (what `--format json` prints).
pub fn to_json(batches: &[RecordBatch]) -> Result<serde_json::Value, QueryError> {
    Ok(serde_json::from_str(&render(batches, Format::Json)?).expect("own json"))
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n', '\r']) { format!("\"{}\"", s.replace('"', "\"\"")) } else { s.to_owned() }
}

fn json_value(a: &dyn Array, i: usize) -> Result<serde_json::Value, QueryError> {
    use serde_json::Value as J;
    if a.is_null(i) {
        return Ok(J::Null);
    }
    let num = |x: f64| serde_json::Number::from_f64(x).map_or(J::Null, J::Number);
    macro_rules! int {
        ($t:ty) => {
            J::from(a.as_primitive::<$t>().value(i))
        };
    }
    Ok(match a.data_type() {
        DataType::Boolean => J::Bool(a.as_boolean().value(i)),
        DataType::Int8 => int!(arrow_array::types::Int8Type),
        DataType::Int16 => int!(arrow_array::types::Int16Type),
        DataType::Int32 => int!(Int32Type),
        DataType::Int64 => int!(Int64Type),
        DataType::UInt8 => int!(UInt8Type),
        DataType::UInt16 => int!(UInt16Type),
        DataType::UInt32 => int!(UInt32Type),
        DataType::UInt64 => int!(UInt64Type),
        DataType::Float32 => num(f64::from(a.as_primitive::<Float32Type>().value(i))),
        DataType::Float64 => num(a.as_primitive::<Float64Type>().value(i)),
        DataType::Utf8 => J::String(a.as_string::<i32>().value(i).to_owned()),
        DataType::LargeUtf8 => J::String(a.as_string::<i64>().value(i).to_owned()),
        DataType::Utf8View => J::String(a.as_string_view().value(i).to_owned()),
        DataType::FixedSizeList(..) | DataType::List(_) | DataType::LargeList(_) => {
            let item: ArrayRef = match a.data_type() {
                DataType::FixedSizeList(..) => a.as_fixed_size_list().value(i),
                DataType::List(_) => a.as_list::<i32>().value(i),
                _ => a.as_list::<i64>().value(i),
            };
            J::Array((0..item.len()).map(|j| json_value(item.as_ref(), j)).collect::<Result<_, _>>()?)
        }
        DataType::Dictionary(..) => {
            let v = datafusion::arrow::compute::cast(a, &DataType::Utf8).map_err(|e| df(e.into()))?;
            J::String(v.as_string::<i32>().value(i).to_owned())
        }
        _ => {
            let options = datafusion::arrow::util::display::FormatOptions::default();
            let f = datafusion::arrow::util::display::ArrayFormatter::try_new(a, &options).map_err(|e| df(e.into()))?;
            J::String(f.value(i).to_string())
        }
    })
}

/// Writes a result to a Parquet file (atomically).
pub fn write_parquet(batches: &[RecordBatch], schema: Arc<Schema>, path: &Path) -> Result<(), QueryError> {
    let mut bytes = Vec::new();
    let mut w =
        parquet::arrow::ArrowWriter::try_new(&mut bytes, schema, None).map_err(|e| QueryError::Io(e.to_string()))?;
    for b in batches {
        w.write(b).map_err(|e| QueryError::Io(e.to_string()))?;
    }
    w.close().map_err(|e| QueryError::Io(e.to_string()))?;
    crate::store::write_atomic(path, &bytes).map_err(|e| QueryError::Io(e.to_string()))
}
