//! The training loop (TRAINING.md, Decisions): a hand-written loop on burn primitives with
//! Adam, checkpoints written to a temporary folder and renamed (the last K and the best by
//! validation loss kept), `--resume` from the newest complete checkpoint, validation on a
//! fixed subset at fixed steps t, `metrics.parquet` and `run.json` in the run folder.
//!
//! Everything random is a function of (seed, step): the data order (the epoch plan), the
//! diffusion steps t (drawn on the CPU), and the noise and dropout (`device.seed(mix(seed,
//! step))` at the start of each step). A run stopped at step k and resumed therefore gives
//! the same steps from k on as the uninterrupted run.

use crate::data::Window;
use crate::data::{self, DataIdentity, Loader, LoaderOptions, PrepData, WindowRef};
use crate::diffusion::{DIFFUSION_STEPS, Schedule};
use crate::model::{Denoiser, DenoiserConfig};
use crate::stage1::{self, Stage1, Stage1Weights};
use crate::stage2::{self, Stage2, Stage2Config};
use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::store::{BurnpackStore, ModuleSnapshot, SafetensorsStore};
use burn::tensor::{Bytes, Device, Distribution, Tensor};
use pipeline::geometry::rng::SplitMix64;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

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

/// λ of stage 1's terms.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Stage1LossConfig {
    pub contact: f64,
    pub embedding: f64,
}

impl Default for Stage1LossConfig {
    fn default() -> Self {
        Stage1LossConfig { contact: 1.0, embedding: 1.0 }
    }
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
    pub loader_workers: usize,
    pub prefetch: usize,
    pub cache_mb: usize,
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
            sample_steps: DIFFUSION_STEPS,
            train_split: "train".into(),
            validation_split: "val".into(),
            checkpoint_every: 10_000,
            keep_checkpoints: 3,
            validate_every: 5_000,
            validation_windows: 64,
            validation_t: vec![10, 100, 500, 900],
            loader_workers: 2,
            prefetch: 4,
            cache_mb: 2048,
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
            if let Some(d) = slot.as_ref()
                && d.is_relative()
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

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// `run.json`: what the run is.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunRecord {
    pub stage: String,
    pub config: TrainConfig,
    pub config_hash: String,
    pub data: DataIdentity,
    pub seed: u64,
}

/// `state.json` of a checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckpointState {
    pub step: u64,
    pub epoch: u64,
    pub batch: u64,
    pub seed: u64,
    pub config_hash: String,
    pub manifest_sha256: String,
    pub validation_loss: Option<f64>,
    /// File name → sha256: a checkpoint whose files do not match is refused.
    pub files: Vec<(String, String)>,
}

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

/// Progress events for the CLI.
pub enum Progress<'a> {
    Start { from: u64, to: u64 },
    Step { step: u64, total: u64, loss: f64, steps_per_second: f64 },
    Validation { step: u64, loss: f64 },
    Checkpoint { step: u64, path: &'a Path },
    Note(&'a str),
}

/// What to run.
pub struct RunRequest<'a> {
    pub config: TrainConfig,
    pub data: PathBuf,
    pub run: PathBuf,
    pub resume: bool,
    pub device: Device,
    /// Set (by Ctrl-C): a checkpoint is written and the run returns.
    pub stop: &'a AtomicBool,
}

/// How the run ended.
#[derive(Clone, Debug, PartialEq)]
pub struct RunSummary {
    pub first_step: u64,
    pub last_step: u64,
    pub interrupted: bool,
    pub last_checkpoint: Option<PathBuf>,
}

const CHECKPOINTS: &str = "checkpoints";
const RUN_JSON: &str = "run.json";
const METRICS: &str = "metrics.parquet";

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    pipeline::prep::sink::write_atomic(path, bytes).map_err(|e| bad(path, e.to_string()))
}

fn sha256(bytes: &[u8]) -> String {
    hex(&Sha256::digest(bytes))
}

/// The batches of `epoch` (full batches only): global step s is batch s % per_epoch of
/// epoch s / per_epoch.
fn epoch_batches(config: &TrainConfig, data: &PrepData, chosen: &[usize], epoch: u64) -> Vec<Vec<WindowRef>> {
    let plan = data::epoch_plan(
        config.seed,
        epoch,
        chosen,
        |s| data.sequences[s].frames,
        config.windows_per_sequence,
        config.window,
    );
    plan.chunks_exact(config.batch_size).map(|c| c.to_vec()).collect()
}

/// The sum of squared gradients over every parameter, square-rooted (global L2 norm).
fn gradient_norm(model: &Denoiser, grads: &GradientsParams) -> f64 {
    struct Norm<'a> {
        grads: &'a GradientsParams,
        sum: f64,
    }
    impl burn::module::ModuleVisitor for Norm<'_> {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
            if let Some(g) = self.grads.get::<D>(param.id) {
                let s = g.powi_scalar(2).sum().into_data().try_to_vec::<f32>().map(|v| v[0]).unwrap_or(f32::NAN);
                self.sum += f64::from(s);
            }
        }
    }
    let mut visitor = Norm { grads, sum: 0.0 };
    model.visit(&mut visitor);
    visitor.sum.sqrt()
}

fn scalar(t: Tensor<1>) -> f64 {
    t.into_data().try_to_vec::<f32>().map(|v| f64::from(v[0])).unwrap_or(f64::NAN)
}

/// Mixes a seed with a step for the device generator.
pub fn mix(seed: u64, step: u64) -> u64 {
    data::counter_rng(&[seed, step, 0x5eed]).next_u64()
}

/// What one optimiser step measured.
#[derive(Clone, Debug)]
pub struct StepOutcome {
    pub total: f64,
    /// The stage's terms, in [`Stage::TERMS`] order.
    pub terms: Vec<f64>,
    pub gradient_norm: f64,
}

/// What the loop needs of a stage: its columns, its loss terms, its denoiser's widths and
/// its loss on a batch of windows.
pub trait Stage: Sized {
    const NAME: &'static str;
    const TERMS: &'static [&'static str];
    const COLUMNS: &'static [&'static str];
    /// The stage's constants on `device`, from the data and the config.
    fn open(data: &PrepData, config: &TrainConfig, device: &Device) -> Result<Self>;
    /// Values per frame of the diffused target and of the condition.
    fn widths(&self) -> (usize, usize);
    /// The total and the terms on `windows` at steps `t`, the noise drawn from the (seeded)
    /// device. `augment`: the step's counter generator for augmentation, None in validation.
    #[allow(clippy::too_many_arguments)]
    fn loss(
        &self,
        model: &Denoiser,
        windows: &[Window],
        data: &PrepData,
        schedule: &Schedule,
        t: &[usize],
        augment: Option<&mut SplitMix64>,
        step: u64,
        config: &TrainConfig,
        device: &Device,
    ) -> (Tensor<1>, Vec<Tensor<1>>);
}

impl Stage for Stage1 {
    const NAME: &'static str = "stage1";
    const TERMS: &'static [&'static str] = &["contact", "embedding"];
    const COLUMNS: &'static [&'static str] = &stage1::COLUMNS;

    fn open(data: &PrepData, _config: &TrainConfig, device: &Device) -> Result<Self> {
        Ok(Stage1::new(&data.embedding, data.embedding_dim, device))
    }

    fn widths(&self) -> (usize, usize) {
        (self.target_width(), stage1::CONDITION)
    }

    fn loss(
        &self,
        model: &Denoiser,
        windows: &[Window],
        _data: &PrepData,
        schedule: &Schedule,
        t: &[usize],
        _augment: Option<&mut SplitMix64>,
        _step: u64,
        config: &TrainConfig,
        device: &Device,
    ) -> (Tensor<1>, Vec<Tensor<1>>) {
        let weights = Stage1Weights::new().with_contact(config.loss.contact).with_embedding(config.loss.embedding);
        let tensors = self.batch(windows, device);
        let noise = Tensor::<3>::random(tensors.x0.dims(), Distribution::Normal(0.0, 1.0), device);
        let loss = stage1::training_loss(model, self, &tensors, schedule, t, noise, &weights);
        (loss.total, vec![loss.contact, loss.embedding])
    }
}

/// Loads the hand model a prep output was made with: `config.hand_model`, else the path in
/// its manifest; refused unless its content hash (with the manifest's left-hand fix) is the
/// manifest's.
pub fn hand_model_of(data: &PrepData, config: &TrainConfig) -> Result<pipeline::hand::HandModels> {
    let dir = config.hand_model.clone().unwrap_or_else(|| data.manifest.config.hand_model.clone());
    let options =
        pipeline::hand::LoadOptions { side: None, fix_left_shapedirs: data.manifest.config.left_shapedirs_fix };
    let models = pipeline::hand::HandModels::load_dir(&dir, &options).map_err(|e| {
        bad(
            &dir,
            format!("{e} (stage 2 needs the hand model the data was prepared with: set hand_model in the config)"),
        )
    })?;
    let hash = models.content_hash();
    if hash != data.manifest.hand_model_hash {
        return Err(bad(
            &dir,
            format!(
                "hand model hash {hash}, but {} was prepared with {}: give the same MANO files (and left-hand fix)",
                data.dir.display(),
                data.manifest.hand_model_hash
            ),
        ));
    }
    Ok(models)
}

impl Stage for Stage2 {
    const NAME: &'static str = "stage2";
    const TERMS: &'static [&'static str] = &stage2::TERMS;
    const COLUMNS: &'static [&'static str] = &stage2::COLUMNS;

    fn open(data: &PrepData, config: &TrainConfig, device: &Device) -> Result<Self> {
        let models = hand_model_of(data, config)?;
        let mano = |m: &pipeline::hand::ManoModel| {
            crate::mano::Mano::new(m, pipeline::hand::SMPLX_FINGERTIPS, device).map_err(RunError::Config)
        };
        let mano = [mano(&models.left)?, mano(&models.right)?];
        Stage2::new(
            config.stage2.clone(),
            &data.embedding,
            data.embedding_dim,
            mano,
            data.manifest.config.contact_sigma,
            device,
        )
        .map_err(RunError::Config)
    }

    fn widths(&self) -> (usize, usize) {
        (stage2::TARGET, self.condition_width())
    }

    fn loss(
        &self,
        model: &Denoiser,
        windows: &[Window],
        data: &PrepData,
        schedule: &Schedule,
        t: &[usize],
        augment: Option<&mut SplitMix64>,
        step: u64,
        config: &TrainConfig,
        device: &Device,
    ) -> (Tensor<1>, Vec<Tensor<1>>) {
        let contexts = stage2::contexts(data, windows);
        let batch = self.batch(windows, &contexts, device);
        let [b, l, _] = batch.z.dims();
        let keep = match augment {
            Some(rng) => stage2::masking(rng, b, l, self.config.mask_sample, self.config.mask_frame),
            None => vec![1.0; b * l],
        };
        let keep = Tensor::<2>::from_data(burn::tensor::TensorData::new(keep, [b, l]), device);
        let noise = Tensor::<3>::random(batch.z.dims(), Distribution::Normal(0.0, 1.0), device);
        let frame_mask = batch.valid.clone().float().reshape([b, l, 1]).repeat_dim(2, stage2::TARGET);
        let z_t = schedule.q_sample(batch.z.clone(), t, noise) * frame_mask;
        let condition = self.condition(&z_t, &batch, &keep);
        let z_hat = model.forward(z_t, &schedule.timesteps_of(t), condition, batch.valid.clone());
        let penetration = step >= self.config.pen_start_step(config.steps);
        let loss = self.loss(z_hat, &batch, penetration);
        (loss.total, loss.terms)
    }
}

/// One optimiser step of stage `S` at global step `step` on `windows`: the device seeded by
/// (seed, step), t (and any augmentation) drawn on the CPU from the (seed, step) counter
/// generator, the noise from the device, the loss, its gradient and Adam's update. A loss
/// that is not finite leaves the model as it was and is an error naming the term. The
/// training loop and the step benchmark (`cargo bench -p train --bench step`) both run
/// exactly this.
#[allow(clippy::too_many_arguments)]
pub fn train_step<S: Stage>(
    model: Denoiser,
    optimizer: &mut ModuleOptimizer,
    stage: &S,
    schedule: &Schedule,
    config: &TrainConfig,
    step: u64,
    windows: &[Window],
    data: &PrepData,
    device: &Device,
) -> (Denoiser, Result<StepOutcome>) {
    device.seed(mix(config.seed, step));
    let mut rng = data::counter_rng(&[config.seed, step, 0x7]);
    let t: Vec<usize> = (0..windows.len()).map(|_| data::uniform(&mut rng, config.diffusion_steps - 1)).collect();
    let (total_tensor, term_tensors) =
        stage.loss(&model, windows, data, schedule, &t, Some(&mut rng), step, config, device);
    let total = scalar(total_tensor.clone());
    let terms: Vec<f64> = term_tensors.into_iter().map(scalar).collect();
    if !total.is_finite() {
        return (model, Err(RunError::NotFinite { step, term: "total", value: total }));
    }
    if let Some((k, &value)) = terms.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return (model, Err(RunError::NotFinite { step, term: S::TERMS[k], value }));
    }
    let grads = GradientsParams::from_grads(total_tensor.backward(), &model);
    let gradient_norm = gradient_norm(&model, &grads);
    let model = optimizer.step(config.learning_rate, model, grads);
    (model, Ok(StepOutcome { total, terms, gradient_norm }))
}

/// Trains stage 1 from `request`, reporting through `progress`.
pub fn train_stage1(request: RunRequest<'_>, progress: &mut dyn FnMut(Progress<'_>)) -> Result<RunSummary> {
    train::<Stage1>(request, progress)
}

/// Trains stage 2 from `request`, reporting through `progress`.
pub fn train_stage2(request: RunRequest<'_>, progress: &mut dyn FnMut(Progress<'_>)) -> Result<RunSummary> {
    train::<Stage2>(request, progress)
}

/// Trains stage `S` from `request`, reporting through `progress`.
pub fn train<S: Stage>(request: RunRequest<'_>, progress: &mut dyn FnMut(Progress<'_>)) -> Result<RunSummary> {
    let RunRequest { config, data: data_dir, run, resume, device, stop } = request;
    config.validate()?;
    let data = Arc::new(PrepData::open(&data_dir)?);
    let record = RunRecord {
        stage: S::NAME.into(),
        config_hash: config.hash(),
        config: config.clone(),
        data: data.identity.clone(),
        seed: config.seed,
    };
    // the run folder: a fresh one, or the same run resumed; nothing is overwritten otherwise
    let run_json = run.join(RUN_JSON);
    let resume_from = if resume {
        let text = std::fs::read(&run_json).map_err(|_| bad(&run, "no run to resume here (run.json is missing)"))?;
        let old: RunRecord = serde_json::from_slice(&text).map_err(|e| bad(&run_json, e.to_string()))?;
        if old.stage != record.stage {
            return Err(bad(
                &run_json,
                format!("the run trains {}, not {}; use another --run", old.stage, record.stage),
            ));
        }
        if old.config_hash != record.config_hash {
            return Err(bad(
                &run_json,
                "the run was started with another config (its hash differs); use another --run",
            ));
        }
        data.check_identity(&old.data)?;
        newest_checkpoint(&run)?
    } else {
        if run_json.exists() || run.join(CHECKPOINTS).exists() {
            return Err(bad(&run, "already holds a run: give --resume to continue it, or another --run"));
        }
        None
    };
    std::fs::create_dir_all(run.join(CHECKPOINTS)).map_err(io(&run))?;
    if resume_from.is_none() {
        write_atomic(&run_json, &serde_json::to_vec_pretty(&record).expect("record serialises"))?;
    }

    // the data order, the model, the optimiser
    let chosen = data.split(&config.train_split)?;
    let windows_per_epoch = (chosen.len() * config.windows_per_sequence) as u64;
    let per_epoch = windows_per_epoch / config.batch_size as u64;
    if per_epoch == 0 {
        return Err(RunError::Config(format!(
            "batch_size {} is more than the {windows_per_epoch} windows of an epoch ({} sequences × \
             windows_per_sequence {}): lower batch_size or raise windows_per_sequence",
            config.batch_size,
            chosen.len(),
            config.windows_per_sequence
        )));
    }
    let validation = data.split(&config.validation_split)?;
    let schedule = Schedule::cosine(config.diffusion_steps);
    let stage = S::open(&data, &config, &device)?;
    let inner = device.clone().inner();
    let stage_valid = S::open(&data, &config, &inner)?;
    let (input, condition) = stage.widths();
    // the initial weights come from the device generator: seeded first
    device.seed(mix(config.seed, u64::MAX - 1));
    let mut model = config.denoiser(input, condition).init(&device).map_err(RunError::Config)?;
    let mut optimizer = AdamConfig::new().with_epsilon(config.adam_epsilon as f32).init();
    let mut metrics: Vec<MetricRow> = Vec::new();
    let mut first_step = 0u64;
    let mut best: Option<f64> = None;
    if let Some(dir) = &resume_from {
        let (state, loaded, optim_bytes) = load_checkpoint(dir, &record, model)?;
        model = loaded;
        optimizer = optimizer
            .from_bytes(Bytes::from_bytes_vec(optim_bytes))
            .map_err(|e| bad(dir, format!("optim.bpk: {e:?}")))?;
        first_step = state.step;
        metrics = read_metrics(&run.join(METRICS))?.into_iter().filter(|m| m.step < first_step).collect();
        best = all_checkpoints(&run)?.iter().filter_map(|(_, s)| s.validation_loss).min_by(f64::total_cmp);
        progress(Progress::Note(&format!("resumed from {} (step {first_step})", dir.display())));
    }
    let total = config.steps;
    progress(Progress::Start { from: first_step, to: total });
    let loader_options = LoaderOptions {
        length: config.window,
        workers: config.loader_workers,
        prefetch: config.prefetch,
        cache_bytes: config.cache_mb << 20,
    };
    let columns: Vec<String> = S::COLUMNS.iter().map(|c| c.to_string()).collect();
    // the fixed validation subset and its fixed steps
    let validation_refs: Vec<WindowRef> = data::epoch_plan(
        config.seed ^ 0x7661_6c69_6461_7465,
        0,
        &validation,
        |s| data.sequences[s].frames,
        config.validation_windows.div_ceil(validation.len()),
        config.window,
    )
    .into_iter()
    .take(config.validation_windows)
    .collect();
    let validation_batches: Vec<Vec<WindowRef>> =
        validation_refs.chunks(config.batch_size).map(|c| c.to_vec()).collect();

    let started = Instant::now();
    let mut last_checkpoint = resume_from.clone();
    let mut step = first_step;
    let mut interrupted = false;
    let mut epoch = step / per_epoch;
    let mut loader = Loader::new(
        data.clone(),
        columns.clone(),
        epoch_batches(&config, &data, &chosen, epoch).split_off((step % per_epoch) as usize),
        &loader_options,
    );
    let mut validation_loss: Option<f64> = None;
    while step < total {
        if stop.load(Ordering::SeqCst) {
            interrupted = true;
            break;
        }
        let batch = match loader.next() {
            Some(b) => b?,
            None => {
                epoch += 1;
                loader = Loader::new(
                    data.clone(),
                    columns.clone(),
                    epoch_batches(&config, &data, &chosen, epoch),
                    &loader_options,
                );
                continue;
            }
        };
        let outcome;
        (model, outcome) =
            train_step(model, &mut optimizer, &stage, &schedule, &config, step, &batch.windows, &data, &device);
        let StepOutcome { total: total_loss, terms, gradient_norm: norm } = outcome?;
        step += 1;
        let done = step - first_step;
        let rate = done as f64 / started.elapsed().as_secs_f64().max(1e-9);
        if step.is_multiple_of(config.validate_every) || step == total {
            let v =
                validate(&model, &stage_valid, &schedule, &config, &data, &validation_batches, &inner, &columns, step)?;
            validation_loss = Some(v);
            progress(Progress::Validation { step, loss: v });
        }
        metrics.push(MetricRow {
            step: step - 1,
            loss: total_loss as f32,
            terms: S::TERMS.iter().zip(&terms).map(|(n, v)| (n.to_string(), *v as f32)).collect(),
            validation_loss: validation_loss.take().map(|v| v as f32),
            learning_rate: config.learning_rate as f32,
            gradient_norm: norm as f32,
            steps_per_second: rate as f32,
            wall_seconds: started.elapsed().as_secs_f32(),
        });
        progress(Progress::Step { step, total, loss: total_loss, steps_per_second: rate });
        if step.is_multiple_of(config.checkpoint_every) || step == total {
            let v = metrics.last().and_then(|m| m.validation_loss).map(f64::from);
            let dir = save_checkpoint(&run, &record, step, epoch, step % per_epoch, v, &model, &optimizer, &metrics)?;
            if let Some(v) = v {
                best = Some(best.map_or(v, |b| b.min(v)));
            }
            prune(&run, config.keep_checkpoints, best)?;
            progress(Progress::Checkpoint { step, path: &dir });
            last_checkpoint = Some(dir);
        }
    }
    if interrupted && last_checkpoint.as_ref().is_none_or(|c| !c.ends_with(checkpoint_name(step))) {
        let dir = save_checkpoint(&run, &record, step, epoch, step % per_epoch, None, &model, &optimizer, &metrics)?;
        prune(&run, config.keep_checkpoints, best)?;
        progress(Progress::Checkpoint { step, path: &dir });
        last_checkpoint = Some(dir);
    }
    Ok(RunSummary { first_step, last_step: step, interrupted, last_checkpoint })
}

/// The validation loss: the fixed windows at the fixed steps, fixed noise, no dropout and
/// no augmentation (stage 2's penetration term counts from its start step, as in training).
#[allow(clippy::too_many_arguments)]
fn validate<S: Stage>(
    model: &Denoiser,
    stage: &S,
    schedule: &Schedule,
    config: &TrainConfig,
    data: &Arc<PrepData>,
    batches: &[Vec<WindowRef>],
    device: &Device,
    columns: &[String],
    step: u64,
) -> Result<f64> {
    let model = model.valid();
    let options = LoaderOptions { length: config.window, workers: 1, prefetch: 1, cache_bytes: 0 };
    let mut sum = 0.0;
    let mut count = 0usize;
    device.seed(mix(config.seed, u64::MAX));
    let mut position = 0usize;
    for batch in Loader::new(data.clone(), columns.to_vec(), batches.to_vec(), &options) {
        let batch = batch?;
        let t: Vec<usize> =
            (0..batch.windows.len()).map(|i| config.validation_t[(position + i) % config.validation_t.len()]).collect();
        position += batch.windows.len();
        let (total, _) = stage.loss(&model, &batch.windows, data, schedule, &t, None, step, config, device);
        sum += scalar(total) * batch.windows.len() as f64;
        count += batch.windows.len();
    }
    Ok(sum / count.max(1) as f64)
}

fn checkpoint_name(step: u64) -> String {
    format!("step-{step:07}")
}

/// Writes `checkpoints/step-NNNNNNN/` through a `.tmp` folder, and `metrics.parquet`.
#[allow(clippy::too_many_arguments)]
fn save_checkpoint(
    run: &Path,
    record: &RunRecord,
    step: u64,
    epoch: u64,
    batch: u64,
    validation_loss: Option<f64>,
    model: &Denoiser,
    optimizer: &burn::optim::ModuleOptimizer,
    metrics: &[MetricRow],
) -> Result<PathBuf> {
    let final_dir = run.join(CHECKPOINTS).join(checkpoint_name(step));
    let tmp = run.join(CHECKPOINTS).join(format!("{}.tmp", checkpoint_name(step)));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    let mut pack = BurnpackStore::from_bytes(None);
    model.save_into(&mut pack).map_err(|e| bad(&tmp, format!("model.bpk: {e:?}")))?;
    let model_bytes: Vec<u8> = pack.get_bytes().map_err(|e| bad(&tmp, format!("model.bpk: {e:?}")))?.to_vec();
    let optim_bytes: Vec<u8> = optimizer.into_bytes().map_err(|e| bad(&tmp, format!("optim.bpk: {e:?}")))?.to_vec();
    let mut safetensors = SafetensorsStore::from_bytes(None);
    model.save_into(&mut safetensors).map_err(|e| bad(&tmp, format!("model.safetensors: {e:?}")))?;
    let safetensor_bytes = safetensors.get_bytes().map_err(|e| bad(&tmp, format!("model.safetensors: {e:?}")))?;
    let mut files = Vec::new();
    for (name, bytes) in
        [("model.bpk", &model_bytes), ("optim.bpk", &optim_bytes), ("model.safetensors", &safetensor_bytes)]
    {
        write_atomic(&tmp.join(name), bytes)?;
        files.push((name.to_owned(), sha256(bytes)));
    }
    let state = CheckpointState {
        step,
        epoch,
        batch,
        seed: record.seed,
        config_hash: record.config_hash.clone(),
        manifest_sha256: record.data.manifest_sha256.clone(),
        validation_loss,
        files,
    };
    write_atomic(&tmp.join("state.json"), &serde_json::to_vec_pretty(&state).expect("state serialises"))?;
    let _ = std::fs::remove_dir_all(&final_dir);
    std::fs::rename(&tmp, &final_dir).map_err(io(&final_dir))?;
    write_metrics(&run.join(METRICS), metrics)?;
    Ok(final_dir)
}

/// Every complete checkpoint (a `state.json` that parses), by step.
fn all_checkpoints(run: &Path) -> Result<Vec<(PathBuf, CheckpointState)>> {
    let dir = run.join(CHECKPOINTS);
    let mut found = Vec::new();
    if !dir.is_dir() {
        return Ok(found);
    }
    for entry in std::fs::read_dir(&dir).map_err(io(&dir))? {
        let path = entry.map_err(io(&dir))?.path();
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_owned();
        if !name.starts_with("step-") || name.ends_with(".tmp") {
            continue;
        }
        if let Ok(text) = std::fs::read(path.join("state.json"))
            && let Ok(state) = serde_json::from_slice::<CheckpointState>(&text)
        {
            found.push((path, state));
        }
    }
    found.sort_by_key(|(_, s)| s.step);
    Ok(found)
}

fn newest_checkpoint(run: &Path) -> Result<Option<PathBuf>> {
    Ok(all_checkpoints(run)?.pop().map(|(p, _)| p))
}

/// Keeps the newest `keep` checkpoints and the best by validation loss.
fn prune(run: &Path, keep: usize, best: Option<f64>) -> Result<()> {
    let all = all_checkpoints(run)?;
    let best_step = all
        .iter()
        .filter(|(_, s)| s.validation_loss.is_some() && s.validation_loss == best)
        .map(|(_, s)| s.step)
        .next();
    let cut = all.len().saturating_sub(keep);
    for (path, state) in &all[..cut] {
        if Some(state.step) != best_step {
            std::fs::remove_dir_all(path).map_err(io(path))?;
        }
    }
    Ok(())
}

/// Loads a checkpoint after checking every file against `state.json`'s checksums.
fn load_checkpoint(
    dir: &Path,
    record: &RunRecord,
    mut model: Denoiser,
) -> Result<(CheckpointState, Denoiser, Vec<u8>)> {
    let state_path = dir.join("state.json");
    let text = std::fs::read(&state_path).map_err(io(&state_path))?;
    let state: CheckpointState = serde_json::from_slice(&text).map_err(|e| bad(&state_path, e.to_string()))?;
    if state.config_hash != record.config_hash || state.manifest_sha256 != record.data.manifest_sha256 {
        return Err(bad(&state_path, "the checkpoint belongs to another config or data"));
    }
    let mut contents = std::collections::BTreeMap::new();
    for (name, hash) in &state.files {
        let path = dir.join(name);
        let bytes = std::fs::read(&path).map_err(io(&path))?;
        if sha256(&bytes) != *hash {
            return Err(bad(&path, "corrupted or truncated (its sha256 differs from state.json's); not loaded"));
        }
        contents.insert(name.clone(), bytes);
    }
    let (Some(model_bytes), Some(optim_bytes)) = (contents.remove("model.bpk"), contents.remove("optim.bpk")) else {
        return Err(bad(dir, "model.bpk or optim.bpk is missing"));
    };
    let mut pack = BurnpackStore::from_bytes(Some(Bytes::from_bytes_vec(model_bytes)));
    model.load_from(&mut pack).map_err(|e| bad(&dir.join("model.bpk"), format!("{e:?}")))?;
    Ok((state, model, optim_bytes))
}

/// `run.json` of a run folder.
pub fn read_record(run: &Path) -> Result<RunRecord> {
    let path = run.join(RUN_JSON);
    let text = std::fs::read(&path).map_err(|_| bad(run, "not a training run (run.json is missing)"))?;
    serde_json::from_slice(&text).map_err(|e| bad(&path, e.to_string()))
}

/// A trained run opened for sampling: the newest complete checkpoint's model, without
/// autodiff (no dropout).
pub struct TrainedRun {
    pub dir: PathBuf,
    pub record: RunRecord,
    pub checkpoint: PathBuf,
    pub step: u64,
    /// sha256 of the checkpoint's `model.bpk`.
    pub model_sha256: String,
    pub model: Denoiser,
}

/// Opens the run at `dir` as stage `S` on `data`: refused when it trains the other stage,
/// was trained on other data (naming what differs) or has no complete checkpoint. The
/// stage's constants and the model live on `device`'s inner (non-autodiff) backend.
pub fn open_trained<S: Stage>(dir: &Path, data: &PrepData, device: &Device) -> Result<(TrainedRun, S)> {
    let record = read_record(dir)?;
    if record.stage != S::NAME {
        return Err(bad(dir, format!("the run trains {}, but {} is asked for here", record.stage, S::NAME)));
    }
    data.check_identity(&record.data)?;
    let checkpoint =
        newest_checkpoint(dir)?.ok_or_else(|| bad(dir, "the run has no complete checkpoint yet (train it first)"))?;
    let inner = device.clone().inner();
    let stage = S::open(data, &record.config, &inner)?;
    let (input, condition) = stage.widths();
    let model = record.config.denoiser(input, condition).init(device).map_err(RunError::Config)?;
    let (state, model, _) = load_checkpoint(&checkpoint, &record, model)?;
    let model_sha256 = state.files.iter().find(|(n, _)| n == "model.bpk").map(|(_, h)| h.clone()).unwrap_or_default();
    Ok((
        TrainedRun { dir: dir.to_owned(), record, checkpoint, step: state.step, model_sha256, model: model.valid() },
        stage,
    ))
}

fn write_metrics(path: &Path, rows: &[MetricRow]) -> Result<()> {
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
