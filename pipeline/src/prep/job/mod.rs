//! The prep job: discover → read (one thread) → compute (rayon) → write (in sequence
//! order), with at most `in_flight` sequences in memory, a journal after every finished
//! shard (for `--resume`), the side tables and finally the manifest.
//!
//! `plan` opens the sources and lists the work; `embedding` gets the hand embedding;
//! `resume` sets up the journal (and clears what earlier runs left); `execute` runs the
//! phases and the sequence loop; `outputs` writes the side tables and the manifest.

mod embedding;
mod execute;
mod outputs;
mod plan;
mod resume;
pub mod verify;

pub use execute::run;
pub use plan::id_hash;
pub(super) use resume::remove_stale_shards;

use super::config::PrepConfig;
use super::sink::ShardRecord;
use super::tables::SequenceRecord;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;

/// Options that are not part of the config (they do not change the output).
#[derive(Clone, Debug, Default)]
pub struct RunOptions {
    pub resume: bool,
    pub keep_going: bool,
    /// `(i, n)`: only sequences whose id hashes to i modulo n.
    pub shard: Option<(u64, u64)>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Skipped {
    pub id: String,
    pub reason: String,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct InputFile {
    pub path: String,
    pub bytes: u64,
    pub sha256: String,
}

/// What `--resume` needs: finished shards with their sequences.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
struct Journal {
    /// `PrepConfig::output_hash` of the run.
    config_hash: String,
    #[serde(default)]
    hand_model_hash: String,
    shards: Vec<ShardRecord>,
    sequences: Vec<SequenceRecord>,
    skipped: Vec<Skipped>,
    inputs: Vec<InputFile>,
}

const JOURNAL: &str = ".prep-journal.json";
const NO_CONTACT: &str = "no frame in contact";
pub const MANIFEST: &str = "manifest.json";

/// `manifest.json`, written last.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Manifest {
    pub schema_version: String,
    pub config: PrepConfig,
    /// Settings and hand model together: what a resume and a trainer compare.
    pub config_hash: String,
    pub embedding_hash: String,
    /// `HandModels::content_hash` of both hands (the left-hand fix applied when asked).
    pub hand_model_hash: String,
    /// `hand_templates.parquet`: template id → sha256 of its f32 vertices (absent in
    /// outputs before schema 0.3.0, which a reader then refuses by their version).
    #[serde(default)]
    pub hand_templates: BTreeMap<String, String>,
    pub bps_basis: BTreeMap<String, String>,
    pub shard_of: Option<String>,
    pub sequences: usize,
    pub frames: u64,
    pub inputs: Vec<InputFile>,
    pub shards: Vec<ShardRecord>,
    pub skipped: Vec<Skipped>,
    /// Findings worth a user's attention (articulation that is not one hinge, ...).
    pub notes: Vec<String>,
    /// Every sequence the sources list (before `--shard`): a merge checks its parts
    /// against it. None in outputs made before the key existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub planned: Option<Planned>,
    /// For the output of `manidext merge`: the parts it was merged from.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub merged_from: Vec<MergedPart>,
}

/// The sequences a prep's sources list, whatever `--shard` selects of them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Planned {
    pub sequences: usize,
    /// SHA-256 of the sorted ids, each followed by a newline.
    pub ids_sha256: String,
}

impl Planned {
    pub fn of<'a>(ids: impl Iterator<Item = &'a str>) -> Planned {
        let mut ids: Vec<&str> = ids.collect();
        ids.sort_unstable();
        let mut h = Sha256::new();
        for id in &ids {
            h.update(id.as_bytes());
            h.update(b"\n");
        }
        Planned { sequences: ids.len(), ids_sha256: crate::hex::hex(&h.finalize()) }
    }
}

/// One part of a merged output, as its manifest records it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MergedPart {
    /// The part's folder or `s3://` prefix when it was merged.
    pub path: String,
    pub shard_of: String,
    /// sha256 of the part's `manifest.json`.
    pub manifest_sha256: String,
}

/// What happened, for the summary.
#[derive(Clone, Debug, Default)]
pub struct Summary {
    pub sequences_total: usize,
    pub kept: usize,
    /// Kept sequences that lost frames to clipping.
    pub clipped: usize,
    pub skipped: Vec<Skipped>,
    pub frames_in: u64,
    pub frames_out: u64,
    pub bytes: u64,
    pub resumed_shards: usize,
    pub seconds: f64,
    /// Per dataset with contact labels: (frames agreeing, frames compared).
    pub contact_agreement: BTreeMap<String, [u64; 2]>,
    pub notes: Vec<String>,
}

/// Progress events for the CLI.
pub enum Progress<'a> {
    Start { sequences: usize, frames: u64 },
    Note(&'a str),
    Sequence { id: &'a str, frames: u64, kept: bool },
}
