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

mod functions;
mod output;
mod register;
mod session;
mod stats;

pub use functions::udfs;
pub use output::{Format, render, to_json, write_parquet};
pub use stats::{STATS, StatQuery, StatResult};

use datafusion::error::DataFusionError;
use datafusion::prelude::SessionContext;
use std::path::PathBuf;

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
