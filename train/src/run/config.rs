//! The training config (TOML; every key optional, the defaults METHOD.md §6's) and its hash.

use super::{Result, RunError, bad, hex, io};
use crate::learn::diffusion::DIFFUSION_STEPS;
use crate::learn::model::DenoiserConfig;
use crate::learn::stage2::Stage2Config;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

/// The denoiser's sizes (METHOD.md §6 defaults).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelSizes {
    pub latent: usize,
    pub layers: usize,
    pub heads: usize,
    pub feed_forward: usize,
    pub dropout: f64,
}

impl Default for ModelSizes {
    fn default() -> Self {
        ModelSizes { latent: 512, layers: 4, heads: 4, feed_forward: 1024, dropout: 0.1 }
    }
}

/// λ of stage 1's terms. The defaults put the two within 10× of each other at step 0 on
/// the sample (METHOD.md §6): unweighted, contact 0.73 and embedding 79.7 (the tiny model,
/// 12 batches; the paper's 0.73 and 79.1), so embedding 0.05.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Stage1LossConfig {
    pub contact: f64,
    pub embedding: f64,
}

impl Default for Stage1LossConfig {
    fn default() -> Self {
        Stage1LossConfig { contact: 1.0, embedding: 0.05 }
    }
}

/// Keys added after runs existed are left out of the serialised config at their default,
/// so that those runs' hashes (and resumes) stay as they were.
fn is_one(x: &f64) -> bool {
    *x == 1.0
}

/// A training config (TOML). Every key is optional; the defaults are METHOD.md §6's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// A prep output (relative to the config file); `--data` overrides it.
    pub data: Option<PathBuf>,
    pub seed: u64,
    /// Optimiser steps of the whole run (paper: 300 000 per stage); `--steps` overrides it.
    pub steps: u64,
    pub batch_size: usize,
    /// Frames per window (L).
    pub window: usize,
    /// Windows drawn from each training sequence per epoch.
    pub windows_per_sequence: usize,
    pub learning_rate: f64,
    pub adam_epsilon: f64,
    /// Diffusion steps of the base schedule (T).
    pub diffusion_steps: usize,
    /// The training step's diffusion step t is `⌊T · u^p⌋` for u uniform in [0, 1): p = 1
    /// (the default, MDM's) draws t uniformly; p < 1 draws the noisy steps more often
    /// (P(t ≥ 0.9 T) = 1 − 0.9^(1/p)). A high-dimensional target such as stage 1's maps is
    /// still legible in x_t at all but the noisiest steps, so with uniform t the network
    /// learns to read its condition ψ from few of its steps (docs/benchmarks.md, issue 37).
    #[serde(skip_serializing_if = "is_one")]
    pub timestep_power: f64,
    /// The noise schedule's SNR is divided by `noise_shift²` at every step
    /// ([`crate::learn::diffusion::Schedule::shifted_cosine`]), in training and in sampling
    /// (the run's value); 1 (the default) is MDM's cosine schedule.
    #[serde(skip_serializing_if = "is_one")]
    pub noise_shift: f64,
    /// Stage 1: ψ's standardised motion values (ω, v, α; in the world frame R, D, a) are
    /// multiplied by this before the network's condition layer, so that at initialisation
    /// the few motion values weigh in that layer as much as the 1 536 BPS offsets do
    /// (√(1536 / 10) ≈ 12.4 gives both groups the same summed variance); 1 (the default):
    /// as standardised.
    #[serde(skip_serializing_if = "is_one")]
    pub motion_scale: f64,
    /// Steps `manidext sample` takes by default (the base schedule respaced to K ≤ T;
    /// K = T samples with the base schedule itself); `--steps` overrides it.
    pub sample_steps: usize,
    pub train_split: String,
    pub validation_split: String,
    pub checkpoint_every: u64,
    /// Checkpoints kept besides the best by validation loss.
    pub keep_checkpoints: usize,
    pub validate_every: u64,
    /// Windows of the fixed validation subset.
    pub validation_windows: usize,
    /// The fixed diffusion steps the validation loss is taken at (cycled over the windows).
    pub validation_t: Vec<usize>,
    /// A training step computes its batch as this many fixed parts of consecutive windows
    /// (stage 1; stage 2 computes it whole), concurrently on the CPU's threads, their
    /// gradients added in part order: 2 lets both cores of a CPU work through the many ops
    /// that run on one thread. The bits depend on this number, not on the thread count; 1
    /// computes the batch whole (on a GPU, where one op fills the device, likely the faster:
    /// not measured). At most one part per window. It is part of the config's hash: a run
    /// resumes with the value it started with.
    pub step_parts: usize,
    pub loader_workers: usize,
    pub prefetch: usize,
    pub cache_mb: usize,
    /// Standardise the diffused variables and the conditions by the train split's
    /// statistics (METHOD.md §6; false: μ = 0, σ = 1, for comparison).
    pub normalise: bool,
    pub model: ModelSizes,
    /// Stage 1's λ.
    pub loss: Stage1LossConfig,
    /// Stage 2's condition, masking, penetration start and λ.
    pub stage2: Stage2Config,
    /// The MANO folder for stage 2 (relative to the config file); default: the one the prep
    /// output names in its manifest. Its content hash must be the manifest's.
    pub hand_model: Option<PathBuf>,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            data: None,
            seed: 0,
            steps: 300_000,
            batch_size: 32,
            window: 120,
            windows_per_sequence: 1,
            learning_rate: 1e-4,
            adam_epsilon: 1e-8,
            diffusion_steps: DIFFUSION_STEPS,
            timestep_power: 1.0,
            noise_shift: 1.0,
            motion_scale: 1.0,
            sample_steps: DIFFUSION_STEPS,
            train_split: "train".into(),
            validation_split: "val".into(),
            checkpoint_every: 10_000,
            keep_checkpoints: 3,
            validate_every: 5_000,
            validation_windows: 64,
            validation_t: vec![10, 100, 500, 900],
            step_parts: 2,
            loader_workers: 2,
            prefetch: 4,
            cache_mb: 2048,
            normalise: true,
            model: ModelSizes::default(),
            loss: Stage1LossConfig::default(),
            stage2: Stage2Config::default(),
            hand_model: None,
        }
    }
}

impl TrainConfig {
    /// Reads a TOML file (unknown keys are errors); `data` is resolved against its folder.
    pub fn load(path: &Path) -> Result<TrainConfig> {
        let text = std::fs::read_to_string(path).map_err(io(path))?;
        let mut config: TrainConfig = toml::from_str(&text).map_err(|e| bad(path, e.to_string()))?;
        let folder = path.parent().unwrap_or(Path::new("."));
        for slot in [&mut config.data, &mut config.hand_model] {
            // `file:///x` → `/x`; `s3://` kept as it is
            if let Some(d) = slot.as_ref() {
                *slot = Some(pipeline::store::location(d).map_err(|e| bad(path, e.to_string()))?);
            }
            if let Some(d) = slot.as_ref()
                && d.is_relative()
                && !pipeline::store::is_remote(d)
            {
                *slot = Some(folder.join(d));
            }
        }
        Ok(config)
    }

    /// Refuses impossible settings, naming the key.
    pub fn validate(&self) -> Result<()> {
        let fail = |m: String| Err(RunError::Config(m));
        for (name, value) in [
            ("batch_size", self.batch_size),
            ("window", self.window),
            ("windows_per_sequence", self.windows_per_sequence),
            ("keep_checkpoints", self.keep_checkpoints),
            ("validation_windows", self.validation_windows),
            ("step_parts", self.step_parts),
        ] {
            if value == 0 {
                return fail(format!("{name} must be positive"));
            }
        }
        if self.checkpoint_every == 0 || self.validate_every == 0 {
            return fail("checkpoint_every and validate_every must be positive".into());
        }
        if self.diffusion_steps < 2 {
            return fail("diffusion_steps must be at least 2".into());
        }
        if self.sample_steps < 2 || self.sample_steps > self.diffusion_steps {
            return fail(format!(
                "sample_steps is {}: expected 2 to diffusion_steps ({})",
                self.sample_steps, self.diffusion_steps
            ));
        }
        if let Some(t) = self.validation_t.iter().find(|&&t| t >= self.diffusion_steps) {
            return fail(format!("validation_t holds {t}, beyond diffusion_steps = {}", self.diffusion_steps));
        }
        if self.validation_t.is_empty() {
            return fail("validation_t must name at least one step".into());
        }
        let positive = |v: f64| v.is_finite() && v > 0.0;
        if !positive(self.timestep_power) || self.timestep_power > 1.0 {
            return fail(format!("timestep_power is {}: expected above 0 and at most 1", self.timestep_power));
        }
        if !positive(self.motion_scale) {
            return fail(format!("motion_scale is {}: expected a positive number", self.motion_scale));
        }
        if !positive(self.noise_shift) {
            return fail(format!("noise_shift is {}: expected a positive number", self.noise_shift));
        }
        if !positive(self.learning_rate) || !positive(self.adam_epsilon) {
            return fail("learning_rate and adam_epsilon must be positive".into());
        }
        self.stage2.validate().map_err(RunError::Config)?;
        self.denoiser(1, 1).validate().map_err(RunError::Config)
    }

    /// A denoiser of `input` and `condition` values per frame, sized by this config.
    pub fn denoiser(&self, input: usize, condition: usize) -> DenoiserConfig {
        DenoiserConfig::new(input, condition)
            .with_latent(self.model.latent)
            .with_layers(self.model.layers)
            .with_heads(self.model.heads)
            .with_feed_forward(self.model.feed_forward)
            .with_dropout(self.model.dropout)
            .with_positions(self.diffusion_steps.max(self.window + 1) + 1)
    }

    /// Hash of what shapes the run (not `data`, `steps`, or the loader's threads and cache).
    pub fn hash(&self) -> String {
        let mut shaping = self.clone();
        shaping.data = None;
        shaping.steps = 0;
        shaping.loader_workers = 0;
        shaping.prefetch = 0;
        shaping.cache_mb = 0;
        shaping.sample_steps = 0; // sampling only
        shaping.hand_model = None; // the model itself is checked by its content hash
        hex(&Sha256::digest(serde_json::to_vec(&shaping).expect("config serialises")))
    }
}
