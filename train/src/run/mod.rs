//! The training loop around a [`Stage`] of [`crate::learn`]: `run/` may import
//! [`crate::learn`], [`crate::data`], `pipeline` and `schemas`. [`config`] is the TOML
//! config, [`stage`] what the loop needs of a stage (and its two implementations),
//! [`train_loop`] the loop and one optimiser step, [`checkpoint`] the run folder's
//! checkpoints and `run.json`, [`metrics`] `metrics.parquet`, [`statistics`] the
//! normalisation statistics (`norm_stats.json`).
//!
//! The training loop (TRAINING.md, Decisions): a hand-written loop on burn primitives with
//! Adam, checkpoints written to a temporary folder and renamed (the last K and the best by
//! validation loss kept), `--resume` from the newest complete checkpoint, validation on a
//! fixed subset at fixed steps t, `metrics.parquet` and `run.json` in the run folder.
//!
//! Everything random is a function of the seed and the step: the data order (the epoch
//! plan), the diffusion steps t (drawn on the CPU), the noise and the dropout masks (counter
//! streams keyed by (seed, step), and by the part of a split step, `learn::noise`, the same
//! on every device) and the initial weights (drawn before the first step in the module's
//! order, `Denoiser::materialise`, from the device generator seeded by the seed alone). A
//! step split into `step_parts` parts computes them at once on rayon's threads and adds
//! their gradients in part order, so the thread count changes no bit. A run stopped at step
//! k and resumed therefore gives the same steps from k on as the uninterrupted run.

pub mod allocator;
pub mod checkpoint;
pub mod config;
pub mod metrics;
pub mod stage;
pub mod statistics;
pub mod train_loop;

pub use allocator::keep_freed_memory;
pub use checkpoint::{CheckpointState, RunRecord, TrainedRun, open_trained, read_record};
pub use config::{ModelSizes, Stage1LossConfig, TrainConfig};
pub use metrics::{MetricRow, read_metrics};
pub use stage::{Stage, StepOutcome, hand_model_of};
pub use train_loop::{Progress, RunRequest, RunSummary, train, train_stage1, train_stage2, train_step};

use crate::data::{self};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

/// A training error: what and where.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error(transparent)]
    Data(#[from] data::DataError),
    #[error("{path}: {message}")]
    Bad { path: PathBuf, message: String },
    #[error("config: {0}")]
    Config(String),
    #[error("step {step}: the {term} loss is {value}; stopped (the newest checkpoint is the last good state)")]
    NotFinite { step: u64, term: &'static str, value: f64 },
}

pub type Result<T> = std::result::Result<T, RunError>;

fn bad(path: &Path, message: impl Into<String>) -> RunError {
    RunError::Bad { path: path.to_owned(), message: message.into() }
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> RunError + '_ {
    move |e| bad(path, e.to_string())
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

const CHECKPOINTS: &str = "checkpoints";
const RUN_JSON: &str = "run.json";
const METRICS: &str = "metrics.parquet";

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    pipeline::store::write_atomic(path, bytes).map_err(|e| bad(path, e.to_string()))
}

fn sha256(bytes: &[u8]) -> String {
    hex(&Sha256::digest(bytes))
}
