//! The prep configuration (TOML, `data/configs/*.toml`); CLI flags override it and the
//! resolved result goes into the manifest. Dataset roots and the hand-model folder are
//! relative to the config file; `out` is relative to the working directory.

use crate::embed::EmbedConfig;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetConfig {
    /// `arctic` (GRAB and HOI4D come with their issue).
    pub name: String,
    pub root: PathBuf,
    /// Subjects whose sequences form the test split.
    #[serde(default = "default_test_subjects")]
    pub test_subjects: Vec<String>,
    /// BPS ball radius in metres (ARCTIC 0.3, GRAB and HOI4D 0.1).
    pub bps_radius: f64,
}

fn default_test_subjects() -> Vec<String> {
    vec!["s10".into()]
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PrepConfig {
    pub out: PathBuf,
    pub hand_model: PathBuf,
    /// A precomputed `hand_embedding.parquet`; none: computed and cached in `out`.
    pub embedding: Option<PathBuf>,
    /// Worker threads (0: all cores). Does not change the output.
    pub jobs: usize,
    pub shard_target_mb: f64,
    pub row_group_mb: f64,
    /// Metres; a frame is in contact when either hand is closer.
    pub contact_threshold: f64,
    pub clip_margin: usize,
    /// σ_c of the contact probability, metres.
    pub contact_sigma: f64,
    pub bps_seed: u64,
    pub embedding_config: EmbedConfig,
    #[serde(rename = "dataset")]
    pub datasets: Vec<DatasetConfig>,
}

impl Default for PrepConfig {
    fn default() -> Self {
        PrepConfig {
            out: "out/sample".into(),
            hand_model: "../hand_model".into(),
            embedding: None,
            jobs: 0,
            shard_target_mb: 256.0,
            row_group_mb: 64.0,
            contact_threshold: 0.005,
            clip_margin: 0,
            contact_sigma: 0.01,
            bps_seed: 0,
            embedding_config: EmbedConfig::default(),
            datasets: Vec::new(),
        }
    }
}

impl PrepConfig {
    /// Reads a TOML file and resolves its relative paths against the file's folder.
    pub fn load(path: &Path) -> Result<PrepConfig, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let mut config: PrepConfig = toml::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
        let base = path.parent().unwrap_or(Path::new("."));
        let resolve = |p: &Path| if p.is_absolute() { p.to_owned() } else { base.join(p) };
        config.hand_model = resolve(&config.hand_model);
        config.embedding = config.embedding.as_deref().map(resolve);
        for d in &mut config.datasets {
            d.root = resolve(&d.root);
        }
        Ok(config)
    }

    /// Hash of everything that shapes the output (not `out`, `jobs`, nor paths).
    pub fn output_hash(&self) -> String {
        let mut shaping = self.clone();
        shaping.out = PathBuf::new();
        shaping.jobs = 0;
        shaping.hand_model = PathBuf::new();
        shaping.embedding = None;
        for d in &mut shaping.datasets {
            d.root = PathBuf::new();
        }
        let json = serde_json::to_string(&shaping).expect("config serialises");
        Sha256::digest(json.as_bytes()).iter().map(|b| format!("{b:02x}")).collect()
    }
}
