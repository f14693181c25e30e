//! Opening an output for SQL: a prep output, a generated folder (with its data's tables)
//! or a training run, its tables registered with DataFusion (through the object store
//! for an `s3://` prefix).

use super::functions::udfs;
use super::{Dataset, GENERATED_MANIFEST, QueryError, df};
use crate::prep::job::{MANIFEST, Manifest};
use crate::store;
use arrow_array::{ArrayRef, RecordBatch, StringArray};
use arrow_schema::{DataType, Field, Schema};
use datafusion::prelude::{ParquetReadOptions, SessionConfig, SessionContext};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::Arc;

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
