//! SQL over a prep output directory (DataFusion). Tables: `frames` (the Hive-partitioned
//! shards, so `dataset` and `split` are columns and prune files), `sequences`,
//! `objects`, `hand_templates`, `hand_embedding`, `bps_basis`, and `skipped` (from the manifest);
//! over a training run folder, `metrics` (its `metrics.parquet`).
//!
//! Scalar functions for the fixed-size list columns (lists of any numeric or boolean
//! item; NaN items, which mark an absent hand, are ignored by the aggregates):
//!
//! | function | example | result |
//! |---|---|---|
//! | `list_max(l)`, `list_min(l)` | `list_max(contact)` | largest / smallest item (f64; null when none) |
//! | `list_mean(l)`, `list_sum(l)` | `list_mean(distance)` | mean / sum of the items (f64) |
//! | `count_above(l, t)` | `count_above(contact, 0.5)` | number of items > t (i64) |
//! | `list_argmin(l)`, `list_argmax(l)` | `list_argmin(distance)` | 0-based index of the smallest / largest item |
//! | `list_at(l, i)` | `list_at(in_contact, 1)` | item i (0-based; right hand of a pair), item type |
//! | `half(l, h)` | `list_max(half(contact, 0))` | the first (h = 0, left) or second (h = 1, right) half |

use crate::prep::job::{MANIFEST, Manifest};
use crate::store;
use arrow_array::cast::AsArray;
use arrow_array::types::{
    Float32Type, Float64Type, Int32Type, Int64Type, UInt8Type, UInt16Type, UInt32Type, UInt64Type,
};
use arrow_array::{Array, ArrayRef, Float64Array, Int64Array, RecordBatch, StringArray, UInt32Array};
use arrow_schema::{DataType, Field, Schema};
use datafusion::common::ScalarValue;
use datafusion::error::DataFusionError;
use datafusion::logical_expr::{ColumnarValue, ScalarFunctionArgs, ScalarUDF, ScalarUDFImpl, Signature, Volatility};
use datafusion::prelude::{ParquetReadOptions, SessionConfig, SessionContext};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::Arc;

type DfResult<T> = datafusion::error::Result<T>;

/// A failure, as DataFusion or the filesystem reported it.
#[derive(Debug, thiserror::Error)]
pub enum QueryError {
    #[error("{0}")]
    NoOutput(String),
    #[error("{message}")]
    DataFusion { message: String },
    #[error("{0}")]
    Io(String),
}

/// The manifest of a generated folder (`manidext sample`); its tables `generated` and
/// `eval` are registered beside its data's.
pub const GENERATED_MANIFEST: &str = "generated.json";

/// The prep output, registered for SQL.
pub struct Dataset {
    pub dir: PathBuf,
    ctx: SessionContext,
    runtime: tokio::runtime::Runtime,
}

/// One table's name and columns (for help and error messages).
#[derive(Clone, Debug)]
pub struct TableInfo {
    pub name: String,
    pub columns: Vec<(String, String)>,
}

fn df(e: DataFusionError) -> QueryError {
    QueryError::DataFusion { message: e.to_string() }
}

impl Dataset {
    /// Registers the tables of the prep output at `dir`; `threads` 0 = all cores.
    /// `dir` may be an `s3://` prefix (`crate::store`): the tables are then read from the
    /// bucket by DataFusion, through the same object store.
    pub fn open(dir: &Path, threads: usize) -> Result<Dataset, QueryError> {
        let io = |e: crate::formats::Error| QueryError::Io(e.to_string());
        let is_file = |p: &Path| store::is_file(p).map_err(io);
        // a generated folder (`manidext sample`): its tables beside those of its data
        let generated_manifest = dir.join(GENERATED_MANIFEST);
        let (data_dir, generated) = if is_file(&generated_manifest)? {
            let text = store::read(&generated_manifest).map_err(io)?;
            let value: serde_json::Value = serde_json::from_slice(&text).map_err(|e| {
                QueryError::Io(format!("{}: not a generated manifest: {e}", generated_manifest.display()))
            })?;
            let data = value["data"]["dir"].as_str().map(PathBuf::from).ok_or_else(|| {
                QueryError::Io(format!("{}: names no data folder (data.dir)", generated_manifest.display()))
            })?;
            (data, Some(dir.to_owned()))
        } else {
            (dir.to_owned(), None)
        };
        let dir = data_dir.as_path();
        let manifest_path = dir.join(MANIFEST);
        // a training run (run.json, metrics.parquet) has no manifest: its tables only
        let is_run = is_file(&dir.join("run.json"))?;
        let manifest: Option<Manifest> = if is_file(&manifest_path)? {
            let text = store::read(&manifest_path).map_err(io)?;
            Some(
                serde_json::from_slice(&text)
                    .map_err(|e| QueryError::Io(format!("{}: not a prep manifest: {e}", manifest_path.display())))?,
            )
        } else if is_run {
            None
        } else {
            return Err(QueryError::NoOutput(format!(
                "no prep output at {} (no {MANIFEST}) and no training run (no run.json); run `manidext prep` first",
                dir.display()
            )));
        };
        let threads = if threads == 0 { std::thread::available_parallelism().map_or(1, |n| n.get()) } else { threads };
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(threads)
            .enable_all()
            .build()
            .map_err(|e| QueryError::Io(format!("tokio runtime: {e}")))?;
        // DataFusion's own options may be set through DATAFUSION_* variables
        // (DATAFUSION_EXECUTION_BATCH_SIZE=...); the thread count applies unless one is given
        let config = SessionConfig::from_env().map_err(df)?.with_information_schema(true);
        let config = if std::env::var_os("DATAFUSION_EXECUTION_TARGET_PARTITIONS").is_some() {
            config
        } else {
            config.with_target_partitions(threads)
        };
        let ctx = SessionContext::new_with_config(config);
        for udf in udfs() {
            ctx.register_udf(udf);
        }
        let dir = dir.to_owned();
        // every table's location, looked up before DataFusion's runtime runs
        let mut buckets = BTreeSet::new();
        for d in std::iter::once(&dir).chain(generated.iter()) {
            if store::is_remote(d) {
                let text = d.to_string_lossy();
                let bucket = text[store::S3.len()..].split('/').next().unwrap_or_default().to_owned();
                buckets.insert(bucket);
            }
        }
        for bucket in buckets {
            let url = url::Url::parse(&format!("{}{bucket}", store::S3))
                .map_err(|e| QueryError::Io(format!("s3://{bucket}: {e}")))?;
            // a store of its own: its connections live on DataFusion's runtime
            let s3 = store::new_bucket_store(&bucket).map_err(io)?;
            ctx.register_object_store(&url, s3);
        }
        let has_files = |d: &Path| -> Result<bool, QueryError> {
            if store::is_remote(d) { Ok(!store::list_files(d).map_err(io)?.is_empty()) } else { Ok(d.is_dir()) }
        };
        let frames_there = has_files(&dir.join("frames"))?;
        let mut tables = Vec::new();
        for name in ["sequences", "objects", "hand_templates", "hand_embedding", "bps_basis", "metrics"] {
            let path = dir.join(format!("{name}.parquet"));
            if is_file(&path)? {
                tables.push((name, path));
            }
        }
        let generated_there = match &generated {
            Some(g) => (has_files(&g.join("generated"))?, is_file(&g.join("eval.parquet"))?),
            None => (false, false),
        };
        runtime.block_on(async {
            let frames = dir.join("frames");
            if frames_there {
                let options = ParquetReadOptions::default().table_partition_cols(vec![
                    ("dataset".to_owned(), DataType::Utf8),
                    ("split".to_owned(), DataType::Utf8),
                ]);
                let url = format!("{}/", frames.display());
                ctx.register_parquet("frames", &url, options).await.map_err(df)?;
            }
            for (name, path) in &tables {
                ctx.register_parquet(*name, path.to_string_lossy().as_ref(), ParquetReadOptions::default())
                    .await
                    .map_err(df)?;
            }
            if let Some(g) = &generated {
                let shards = g.join("generated");
                if generated_there.0 {
                    let url = format!("{}/", shards.display());
                    ctx.register_parquet("generated", &url, ParquetReadOptions::default()).await.map_err(df)?;
                }
                let eval = g.join("eval.parquet");
                if generated_there.1 {
                    ctx.register_parquet("eval", eval.to_string_lossy().as_ref(), ParquetReadOptions::default())
                        .await
                        .map_err(df)?;
                }
            }
            Ok::<(), QueryError>(())
        })?;
        if let Some(manifest) = &manifest {
            ctx.register_batch("skipped", skipped_batch(manifest)).map_err(df)?;
        }
        Ok(Dataset { dir: generated.unwrap_or(dir), ctx, runtime })
    }

    /// Runs one statement and collects its result.
    pub fn sql(&self, query: &str) -> Result<Vec<RecordBatch>, QueryError> {
        let result = self.runtime.block_on(async { self.ctx.sql(query).await?.collect().await });
        result.map_err(|e| self.explain_error(e))
    }

    /// The schema a statement would produce (planning only).
    pub fn schema(&self, query: &str) -> Result<Schema, QueryError> {
        let result = self.runtime.block_on(async { self.ctx.sql(query).await });
        Ok(result.map_err(|e| self.explain_error(e))?.schema().as_arrow().clone())
    }

    /// The logical and physical plans of a statement (EXPLAIN).
    pub fn explain(&self, query: &str) -> Result<String, QueryError> {
        let batches = self.sql(&format!("EXPLAIN {query}"))?;
        let mut out = String::new();
        for b in &batches {
            let (kind, plan) = (b.column(0).as_string::<i32>(), b.column(1).as_string::<i32>());
            for i in 0..b.num_rows() {
                out.push_str(&format!("{}:\n{}\n\n", kind.value(i), plan.value(i)));
            }
        }
        Ok(out)
    }

    /// The registered tables' names, sorted.
    pub fn table_names(&self) -> Vec<String> {
        let mut names: Vec<String> = self
            .ctx
            .catalog("datafusion")
            .and_then(|c| c.schema("public"))
            .map(|s| s.table_names())
            .unwrap_or_default();
        names.sort();
        names
    }

    /// Tables and their columns.
    pub fn tables(&self) -> Vec<TableInfo> {
        self.table_names()
            .into_iter()
            .filter_map(|name| {
                let query = format!("SELECT * FROM \"{name}\" LIMIT 0");
                let frame = self.runtime.block_on(async { self.ctx.sql(&query).await }).ok()?;
                let schema = frame.schema().as_arrow().clone();
                let columns = schema.fields().iter().map(|f| (f.name().clone(), short_type(f.data_type()))).collect();
                Some(TableInfo { name, columns })
            })
            .collect()
    }

    /// A readable listing of [`tables`](Self::tables).
    pub fn tables_text(&self) -> String {
        self.tables()
            .iter()
            .map(|t| {
                let cols: Vec<String> = t.columns.iter().map(|(n, ty)| format!("{n} {ty}")).collect();
                format!("  {}: {}", t.name, cols.join(", "))
            })
            .collect::<Vec<_>>()
            .join("\n")
    }

    /// DataFusion's error as it is; for an unknown name, the tables and columns after it.
    fn explain_error(&self, e: DataFusionError) -> QueryError {
        let message = e.to_string();
        let unknown =
            ["No field named", "not found", "Invalid function", "Unknown"].iter().any(|k| message.contains(k));
        if unknown {
            QueryError::DataFusion { message: format!("{message}\n\ntables and columns:\n{}", self.tables_text()) }
        } else {
            QueryError::DataFusion { message }
        }
    }
}

fn short_type(t: &DataType) -> String {
    match t {
        DataType::FixedSizeList(item, n) => format!("{}[{n}]", short_type(item.data_type())),
        DataType::List(item) | DataType::LargeList(item) => format!("{}[]", short_type(item.data_type())),
        DataType::Dictionary(_, v) => short_type(v),
        other => other.to_string(),
    }
}

fn skipped_batch(m: &Manifest) -> RecordBatch {
    let schema = Schema::new(vec![
        Field::new("sequence_id", DataType::Utf8, false),
        Field::new("dataset", DataType::Utf8, false),
        Field::new("reason", DataType::Utf8, false),
    ]);
    let ids: Vec<&str> = m.skipped.iter().map(|s| s.id.as_str()).collect();
    let datasets: Vec<&str> = m.skipped.iter().map(|s| s.id.split('/').next().unwrap_or("")).collect();
    let reasons: Vec<&str> = m.skipped.iter().map(|s| s.reason.as_str()).collect();
    let columns: Vec<ArrayRef> = vec![
        Arc::new(StringArray::from(ids)),
        Arc::new(StringArray::from(datasets)),
        Arc::new(StringArray::from(reasons)),
    ];
    RecordBatch::try_new(Arc::new(schema), columns).expect("skipped schema")
}

// --- list functions -------------------------------------------------------------------

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
enum ListOp {
    Max,
    Min,
    Mean,
    Sum,
    CountAbove,
    ArgMin,
    ArgMax,
    At,
    Half,
}

#[derive(Debug, PartialEq, Eq, Hash)]
struct ListFn {
    op: ListOp,
    name: &'static str,
    signature: Signature,
}

/// Every list function, ready to register.
pub fn udfs() -> Vec<ScalarUDF> {
    [
        (ListOp::Max, "list_max", 1),
        (ListOp::Min, "list_min", 1),
        (ListOp::Mean, "list_mean", 1),
        (ListOp::Sum, "list_sum", 1),
        (ListOp::CountAbove, "count_above", 2),
        (ListOp::ArgMin, "list_argmin", 1),
        (ListOp::ArgMax, "list_argmax", 1),
        (ListOp::At, "list_at", 2),
        (ListOp::Half, "half", 2),
    ]
    .into_iter()
    .map(|(op, name, args)| {
        ScalarUDF::new_from_impl(ListFn { op, name, signature: Signature::any(args, Volatility::Immutable) })
    })
    .collect()
}

fn item_type(t: &DataType) -> Option<&DataType> {
    match t {
        DataType::FixedSizeList(f, _) | DataType::List(f) | DataType::LargeList(f) => Some(f.data_type()),
        _ => None,
    }
}

fn plan_err(m: String) -> DataFusionError {
    DataFusionError::Plan(m)
}

impl ScalarUDFImpl for ListFn {
    fn name(&self) -> &str {
        self.name
    }

    fn signature(&self) -> &Signature {
        &self.signature
    }

    fn return_type(&self, args: &[DataType]) -> DfResult<DataType> {
        let item = item_type(&args[0]).ok_or_else(|| {
            plan_err(format!("{}: the first argument must be a list column, got {}", self.name, args[0]))
        })?;
        let numeric = item.is_numeric() || *item == DataType::Boolean;
        if !numeric && !matches!(self.op, ListOp::At | ListOp::Half) {
            return Err(plan_err(format!("{}: list items must be numbers or booleans, got {item}", self.name)));
        }
        if args.len() == 2 && !args[1].is_numeric() {
            return Err(plan_err(format!("{}: the second argument must be a number, got {}", self.name, args[1])));
        }
        Ok(match self.op {
            ListOp::Max | ListOp::Min | ListOp::Mean | ListOp::Sum => DataType::Float64,
            ListOp::CountAbove | ListOp::ArgMin | ListOp::ArgMax => DataType::Int64,
            ListOp::At => item.clone(),
            ListOp::Half => match &args[0] {
                DataType::FixedSizeList(f, n) if n % 2 == 0 => DataType::FixedSizeList(f.clone(), n / 2),
                DataType::FixedSizeList(_, n) => {
                    return Err(plan_err(format!("half: the list has an odd width {n}")));
                }
                _ => return Err(plan_err("half: only fixed-size lists (the two-hand columns) split in halves".into())),
            },
        })
    }

    fn invoke_with_args(&self, args: ScalarFunctionArgs) -> DfResult<ColumnarValue> {
        let rows = args.number_rows;
        let list = args.args[0].clone().into_array(rows)?;
        let scalar = match args.args.get(1) {
            None => None,
            Some(ColumnarValue::Scalar(s)) => Some(scalar_f64(s)?),
            Some(ColumnarValue::Array(_)) => {
                return Err(plan_err(format!("{}: the second argument must be a constant", self.name)));
            }
        };
        let out = evaluate(self.op, &list, scalar)?;
        Ok(ColumnarValue::Array(out))
    }
}

fn scalar_f64(s: &ScalarValue) -> DfResult<f64> {
    let v = s.cast_to(&DataType::Float64)?;
    match v {
        ScalarValue::Float64(Some(x)) => Ok(x),
        _ => Err(plan_err(format!("expected a number, got {s}"))),
    }
}

/// Each row's (start, len) in the values array; `None` for a null row.
type Spans = Vec<Option<(usize, usize)>>;

fn spans(list: &ArrayRef) -> DfResult<(ArrayRef, Spans)> {
    let n = list.len();
    let valid = |i: usize| list.is_valid(i);
    match list.data_type() {
        DataType::FixedSizeList(_, w) => {
            let a = list.as_fixed_size_list();
            let w = *w as usize;
            Ok((a.values().clone(), (0..n).map(|i| valid(i).then_some(((a.offset() + i) * w, w))).collect()))
        }
        DataType::List(_) => Ok(offset_spans(list.as_list::<i32>())),
        DataType::LargeList(_) => Ok(offset_spans(list.as_list::<i64>())),
        other => Err(plan_err(format!("expected a list, got {other}"))),
    }
}

fn offset_spans<O: arrow_array::OffsetSizeTrait>(a: &arrow_array::GenericListArray<O>) -> (ArrayRef, Spans) {
    let o = a.value_offsets();
    let spans = (0..a.len()).map(|i| a.is_valid(i).then(|| (o[i].as_usize(), (o[i + 1] - o[i]).as_usize()))).collect();
    (a.values().clone(), spans)
}

/// Runs `f` over the items as f64 without copying the values array.
fn with_items<R>(values: &ArrayRef, f: impl Fn(&dyn Fn(usize) -> f64) -> R) -> DfResult<R> {
    macro_rules! prim {
        ($t:ty) => {{
            let v = values.as_primitive::<$t>().values();
            Ok(f(&|i| v[i] as f64))
        }};
    }
    match values.data_type() {
        DataType::Float32 => prim!(Float32Type),
        DataType::Float64 => prim!(Float64Type),
        DataType::UInt8 => prim!(UInt8Type),
        DataType::UInt16 => prim!(UInt16Type),
        DataType::UInt32 => prim!(UInt32Type),
        DataType::UInt64 => prim!(UInt64Type),
        DataType::Int32 => prim!(Int32Type),
        DataType::Int64 => prim!(Int64Type),
        DataType::Boolean => {
            let b = values.as_boolean();
            Ok(f(&|i| if b.value(i) { 1.0 } else { 0.0 }))
        }
        other => Err(plan_err(format!("list items of type {other} are not supported"))),
    }
}

fn evaluate(op: ListOp, list: &ArrayRef, arg: Option<f64>) -> DfResult<ArrayRef> {
    let (values, spans) = spans(list)?;
    match op {
        ListOp::At | ListOp::Half => return take_items(op, list, &values, &spans, arg.unwrap_or(0.0)),
        _ => {}
    }
    let threshold = arg.unwrap_or(0.0);
    with_items(&values, |get| -> ArrayRef {
        match op {
            ListOp::Max | ListOp::Min | ListOp::Mean | ListOp::Sum => {
                let out: Float64Array = spans
                    .iter()
                    .map(|s| {
                        let (start, len) = (*s)?;
                        let (mut best, mut sum, mut count) = (f64::NAN, 0.0, 0usize);
                        for i in start..start + len {
                            let x = get(i);
                            if x.is_nan() {
                                continue;
                            }
                            count += 1;
                            sum += x;
                            best = match op {
                                ListOp::Max if best.is_nan() || x > best => x,
                                ListOp::Min if best.is_nan() || x < best => x,
                                _ => best,
                            };
                        }
                        match op {
                            ListOp::Max | ListOp::Min => (count > 0).then_some(best),
                            ListOp::Mean => (count > 0).then(|| sum / count as f64),
                            _ => Some(sum),
                        }
                    })
                    .collect();
                Arc::new(out)
            }
            ListOp::CountAbove => {
                let out: Int64Array = spans
                    .iter()
                    .map(|s| s.map(|(start, len)| (start..start + len).filter(|&i| get(i) > threshold).count() as i64))
                    .collect();
                Arc::new(out)
            }
            _ => {
                let out: Int64Array = spans
                    .iter()
                    .map(|s| {
                        let (start, len) = (*s)?;
                        let mut best: Option<(usize, f64)> = None;
                        for i in start..start + len {
                            let x = get(i);
                            if x.is_nan() {
                                continue;
                            }
                            let better = match best {
                                None => true,
                                Some((_, b)) => {
                                    if op == ListOp::ArgMin {
                                        x < b
                                    } else {
                                        x > b
                                    }
                                }
                            };
                            if better {
                                best = Some((i - start, x));
                            }
                        }
                        best.map(|(i, _)| i as i64)
                    })
                    .collect();
                Arc::new(out)
            }
        }
    })
}

fn take_items(
    op: ListOp,
    list: &ArrayRef,
    values: &ArrayRef,
    spans: &[Option<(usize, usize)>],
    arg: f64,
) -> DfResult<ArrayRef> {
    let k = arg as i64;
    if arg.fract() != 0.0 || k < 0 {
        return Err(plan_err(format!("the index must be a whole number >= 0, got {arg}")));
    }
    let k = k as usize;
    match op {
        ListOp::At => {
            let idx: UInt32Array =
                spans.iter().map(|s| s.and_then(|(start, len)| (k < len).then_some((start + k) as u32))).collect();
            Ok(datafusion::arrow::compute::take(values.as_ref(), &idx, None)?)
        }
        _ => {
            let DataType::FixedSizeList(field, width) = list.data_type() else {
                return Err(plan_err("half: needs a fixed-size list".into()));
            };
            if k > 1 {
                return Err(plan_err(format!("half: 0 (left) or 1 (right), got {k}")));
            }
            let half = (*width / 2) as usize;
            let mut idx: Vec<u32> = Vec::with_capacity(spans.len() * half);
            for s in spans {
                let (start, _) = s.unwrap_or((0, 0));
                idx.extend((0..half).map(|j| (start + k * half + j) as u32));
            }
            let items = datafusion::arrow::compute::take(values.as_ref(), &UInt32Array::from(idx), None)?;
            let nulls = list.nulls().cloned();
            let out = arrow_array::FixedSizeListArray::try_new(field.clone(), half as i32, items, nulls)?;
            Ok(Arc::new(out))
        }
    }
}

// --- output -----------------------------------------------------------------------------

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

// --- the stats report ------------------------------------------------------------------

/// One query of `manidext stats`: a name, what it answers, and its SQL.
#[derive(Clone, Debug)]
pub struct StatQuery {
    pub name: &'static str,
    pub title: &'static str,
    pub sql: &'static str,
    /// The table it reads (the query is left out when the output has none).
    pub table: &'static str,
}

/// The report's queries, in order. Each is plain SQL over the registered tables, so users
/// can copy and adapt it (`manidext stats --show-sql`).
pub const STATS: &[StatQuery] = &[
    StatQuery {
        name: "counts",
        title: "sequences and frames per dataset, split and object",
        sql: "SELECT dataset, split, object, COUNT(*) AS sequences, SUM(frames) AS frames\n\
              FROM sequences\n\
              GROUP BY dataset, split, object\n\
              ORDER BY dataset, split, object",
        table: "sequences",
    },
    StatQuery {
        name: "clip_lengths",
        title: "clip lengths (kept frames per sequence)",
        sql: "SELECT dataset, COUNT(*) AS sequences,\n\
              \x20      MIN(frames) AS min_frames,\n\
              \x20      median(CAST(frames AS DOUBLE)) AS median_frames,\n\
              \x20      MAX(frames) AS max_frames,\n\
              \x20      MIN(frames / fps) AS min_seconds, MAX(frames / fps) AS max_seconds\n\
              FROM sequences\n\
              GROUP BY dataset\n\
              ORDER BY dataset",
        table: "sequences",
    },
    StatQuery {
        name: "contact_share",
        title: "share of frames in contact, per hand (frames where the hand exists)",
        sql: "SELECT dataset, split, COUNT(*) AS frames,\n\
              \x20      SUM(CASE WHEN list_at(in_contact, 0) THEN 1 ELSE 0 END) * 1.0\n\
              \x20        / NULLIF(SUM(CASE WHEN list_at(hand_present, 0) THEN 1 ELSE 0 END), 0) AS left_share,\n\
              \x20      SUM(CASE WHEN list_at(in_contact, 1) THEN 1 ELSE 0 END) * 1.0\n\
              \x20        / NULLIF(SUM(CASE WHEN list_at(hand_present, 1) THEN 1 ELSE 0 END), 0) AS right_share\n\
              FROM frames\n\
              GROUP BY dataset, split\n\
              ORDER BY dataset, split",
        table: "frames",
    },
    StatQuery {
        name: "contact_distance",
        title: "hand-object distance per frame (min_distance, metres): percentiles per hand",
        sql: "SELECT dataset, hand, COUNT(*) AS frames,\n\
              \x20      percentile_cont(0.1) WITHIN GROUP (ORDER BY d) AS p10,\n\
              \x20      percentile_cont(0.5) WITHIN GROUP (ORDER BY d) AS p50,\n\
              \x20      percentile_cont(0.9) WITHIN GROUP (ORDER BY d) AS p90,\n\
              \x20      MAX(d) AS max\n\
              FROM (SELECT dataset, 'left' AS hand, list_at(min_distance, 0) AS d FROM frames\n\
              \x20     WHERE list_at(hand_present, 0)\n\
              \x20     UNION ALL\n\
              \x20     SELECT dataset, 'right' AS hand, list_at(min_distance, 1) AS d FROM frames\n\
              \x20     WHERE list_at(hand_present, 1))\n\
              GROUP BY dataset, hand\n\
              ORDER BY dataset, hand",
        table: "frames",
    },
    StatQuery {
        name: "label_agreement",
        title: "agreement of the dataset's own contact labels with the geometric contact",
        sql: "SELECT dataset, COUNT(*) AS sequences, AVG(contact_agreement) AS mean_agreement,\n\
              \x20      MIN(contact_agreement) AS min_agreement\n\
              FROM sequences\n\
              WHERE contact_agreement IS NOT NULL\n\
              GROUP BY dataset\n\
              ORDER BY dataset",
        table: "sequences",
    },
    StatQuery {
        name: "skipped",
        title: "skipped sequences and why",
        sql: "SELECT sequence_id, reason FROM skipped ORDER BY sequence_id",
        table: "skipped",
    },
];

/// One answered query of the report.
pub struct StatResult {
    pub query: &'static StatQuery,
    pub batches: Vec<RecordBatch>,
    pub seconds: f64,
}

impl Dataset {
    /// Runs every report query (a query whose table is absent, say `frames` of an output
    /// without kept frames, is skipped).
    pub fn stats(&self) -> Result<Vec<StatResult>, QueryError> {
        self.stats_repeated(1)
    }

    /// [`stats`](Self::stats) with each query run `repeat` times; `seconds` is the best
    /// (for benchmarks: later runs find the file metadata cached).
    pub fn stats_repeated(&self, repeat: usize) -> Result<Vec<StatResult>, QueryError> {
        let tables = self.table_names();
        let mut out = Vec::new();
        for q in STATS {
            if !tables.iter().any(|t| t == q.table) {
                continue;
            }
            let mut best = f64::INFINITY;
            let mut batches = Vec::new();
            for _ in 0..repeat.max(1) {
                let started = std::time::Instant::now();
                batches = self.sql(q.sql)?;
                best = best.min(started.elapsed().as_secs_f64());
            }
            out.push(StatResult { query: q, batches, seconds: best });
        }
        Ok(out)
    }
}
