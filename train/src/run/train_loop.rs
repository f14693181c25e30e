//! The loop: the epoch's batches, one optimiser step ([`train_step`]), validation at fixed
//! steps, checkpoints, resume and the metrics rows.

use super::checkpoint::{
    RunRecord, all_checkpoints, checkpoint_name, load_checkpoint, newest_checkpoint, prune, save_checkpoint,
};
use super::config::TrainConfig;
use super::metrics::{MetricRow, read_metrics};
use super::stage::{Stage, StepOutcome};
use super::{CHECKPOINTS, METRICS, RUN_JSON, Result, RunError, bad, io, statistics, write_atomic};
use crate::data::Window;
use crate::data::{self, Loader, LoaderOptions, PrepData, WindowRef};
use crate::learn::diffusion::Schedule;
use crate::learn::model::Denoiser;
use crate::learn::reduce;
use crate::learn::stage1::Stage1;
use crate::learn::stage2::Stage2;
use burn::module::Module;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Bytes, Device, Tensor};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

/// A training step's diffusion step ([`TrainConfig::timestep_power`]; p = 1: uniform, as
/// before the key existed, bit for bit).
pub fn training_step_t(rng: &mut pipeline::geometry::rng::SplitMix64, config: &TrainConfig) -> usize {
    let max = config.diffusion_steps - 1;
    if config.timestep_power == 1.0 {
        return data::uniform(rng, max);
    }
    let u = rng.next_53() / (1u64 << 53) as f64;
    ((u.powf(config.timestep_power) * (max + 1) as f64).floor() as usize).min(max)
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
    /// Stage 2: the step its penetration term counted from (`run.json`'s `pen_start_step`).
    pub pen_start_step: Option<u64>,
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
                let s = reduce::sum(g.powi_scalar(2)).into_data().try_to_vec::<f32>().map(|v| v[0]).unwrap_or(f32::NAN);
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

/// One optimiser step of stage `S` at global step `step` on `windows`: t (and any
/// augmentation) drawn on the CPU from the (seed, step) counter generator, the noise and
/// the dropout masks keyed by (seed, step) (`learn::noise`; the device is seeded by (seed,
/// step) too, for anything that draws from it), the loss, its gradient and Adam's update.
/// With `step_parts` > 1 a stage that splits ([`Stage::split`]) computes the loss and its
/// gradient as that many fixed parts at once ([`split_step`]; the dropout keys get the
/// part's index). A loss that is not finite leaves the model as it was and is an error
/// naming the term. The training loop and the step benchmark (`cargo bench -p train
/// --bench step`) both run exactly this.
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
    let t: Vec<usize> = (0..windows.len()).map(|_| training_step_t(&mut rng, config)).collect();
    let key = [config.seed, step];
    let parts = match config.step_parts {
        1 => None,
        parts => stage.split(windows, &t, &key, config, device, parts),
    };
    let (total, terms, grads) = match parts {
        None => backward(
            &model,
            stage.loss(&model, windows, data, schedule, &t, Some(&mut rng), step, &key, config, device),
        ),
        Some(parts) => split_step(&model, stage, schedule, &parts, device),
    };
    if !total.is_finite() {
        return (model, Err(RunError::NotFinite { step, term: "total", value: total }));
    }
    if let Some((k, &value)) = terms.iter().enumerate().find(|(_, v)| !v.is_finite()) {
        return (model, Err(RunError::NotFinite { step, term: S::TERMS[k], value }));
    }
    let grads = grads.expect("finite losses have gradients");
    let gradient_norm = gradient_norm(&model, &grads);
    let model = optimizer.step(config.learning_rate, model, grads);
    (model, Ok(StepOutcome { total, terms, gradient_norm }))
}

/// The parts of a split step ([`Stage::split`]), each on its own copy of the model's
/// parameters (the same values and ids, its own autodiff graph), forward and backward
/// concurrently on rayon's threads; their totals and terms summed and their gradients added
/// in part order, so that the sums do not depend on the thread count. No gradients where a
/// loss is not finite. The parts share no tracked tensor (the copies' parameters are new
/// leaves; the stage's constants are untracked), so their graphs stay apart: a shared
/// tracked tensor would merge them under one graph lock, which a thread holding it in a
/// backward pass and stealing the other part's job from rayon would take again (a deadlock),
/// and a draw from the device generator inside a part would depend on the scheduling.
fn split_step<S: Stage>(
    model: &Denoiser,
    stage: &S,
    schedule: &Schedule,
    parts: &[S::Part],
    device: &Device,
) -> (f64, Vec<f64>, Option<GradientsParams>) {
    use rayon::prelude::*;
    // (the training loop has drawn the weights already; a model that has not draws them
    // here in the module's order, not in the order the parts' forward passes reach them)
    model.materialise();
    let copies: Vec<Denoiser> = (1..parts.len()).map(|_| model.clone().fork(device)).collect();
    let results: Vec<(f64, Vec<f64>, Option<GradientsParams>)> = parts
        .par_iter()
        .enumerate()
        .map(|(k, part)| {
            let model = if k == 0 { model } else { &copies[k - 1] };
            backward(model, stage.part_loss(model, part, schedule))
        })
        .collect();
    let mut total = 0.0;
    let mut terms = vec![0.0; results[0].1.len()];
    let mut sum = Some(burn::optim::GradientsAccumulator::<Denoiser>::new());
    for (part_total, part_terms, grads) in results {
        total += part_total;
        terms.iter_mut().zip(part_terms).for_each(|(t, v)| *t += v);
        match (grads, sum.as_mut()) {
            (Some(grads), Some(acc)) => acc.accumulate(model, grads),
            _ => sum = None,
        }
    }
    (total, terms, sum.map(|mut acc| acc.grads()))
}

/// The values of a loss's total and terms, and the total's gradient where all are finite.
fn backward(model: &Denoiser, (total, terms): (Tensor<1>, Vec<Tensor<1>>)) -> (f64, Vec<f64>, Option<GradientsParams>) {
    let value = scalar(total.clone());
    let terms: Vec<f64> = terms.into_iter().map(scalar).collect();
    let grads = (value.is_finite() && terms.iter().all(|v| v.is_finite()))
        .then(|| GradientsParams::from_grads(total.backward(), model));
    (value, terms, grads)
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
    let RunRequest { mut config, data: data_dir, run, resume, device, stop } = request;
    config.validate()?;
    let data = Arc::new(PrepData::open(&data_dir)?);
    let mut record = RunRecord {
        stage: S::NAME.into(),
        config_hash: config.hash(),
        config: config.clone(),
        data: data.identity.clone(),
        seed: config.seed,
        pen_start_step: (S::NAME == "stage2").then(|| config.stage2.pen_start_step(config.steps)),
        statistics: None,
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
        // the penetration term starts where the first start put it, whatever --steps is now
        // (a run.json without the field was made with another config hash and is refused
        // above; the fallback only keeps the rule in one place)
        record.pen_start_step = old
            .pen_start_step
            .or_else(|| (S::NAME == "stage2").then(|| old.config.stage2.pen_start_step(old.config.steps)));
        record.statistics = old.statistics.clone();
        // what a kill inside an atomic write left (metrics, run.json) is not kept
        pipeline::store::remove_temporaries(&run).map_err(|e| bad(&run, e.to_string()))?;
        Some(newest_checkpoint(&run)?)
    } else {
        if run_json.exists() || run.join(CHECKPOINTS).exists() {
            return Err(bad(&run, "already holds a run: give --resume to continue it, or another --run"));
        }
        None
    };
    // a resume whose statistics file is not the one run.json names stops before any work
    let stored = match &resume_from {
        Some(_) => Some(statistics::read(&run, record.statistics.as_ref())?),
        None => None,
    };
    let resume_from = resume_from.flatten();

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
    let schedule = Schedule::shifted_cosine(config.diffusion_steps, config.noise_shift);
    config.stage2.pen_start_at = record.pen_start_step;
    let mut stage = S::open(&data, &config, &device)?;
    // the normalisation statistics of the train split: written before run.json names them;
    // on resume the stored ones, if the data still gives them
    progress(Progress::Note("taking the normalisation statistics of the train split"));
    let computed = statistics::compute(&mut stage, &data, &config, &schedule, &device)?;
    let stats = match stored {
        Some(stored) => {
            statistics::check_same(&run, &stored, &computed)?;
            stage.set_statistics(&stored, &device).map_err(RunError::Config)?;
            stored
        }
        None => {
            std::fs::create_dir_all(&run).map_err(io(&run))?;
            record.statistics = Some(statistics::write(&run, &computed)?);
            write_atomic(&run_json, &serde_json::to_vec_pretty(&record).expect("record serialises"))?;
            computed
        }
    };
    std::fs::create_dir_all(run.join(CHECKPOINTS)).map_err(io(&run))?;
    // what the stage itself will use
    let pen_start_step = stage.penetration_from(config.steps);
    if let Some(step) = pen_start_step {
        progress(Progress::Note(&format!("the penetration term counts from step {step}")));
    }
    let inner = device.clone().inner();
    let mut stage_valid = S::open(&data, &config, &inner)?;
    stage_valid.set_statistics(&stats, &inner).map_err(RunError::Config)?;
    let weights = S::weights(&config);
    let (input, condition) = stage.widths();
    // the initial weights come from the device generator, seeded here, drawn below in the
    // module's order (`Denoiser::materialise`; a resume loads them instead)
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
    model.materialise();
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
            let v = validate(&model, &stage_valid, &schedule, &config, &data, &validation_batches, &inner, &columns)?;
            validation_loss = Some(v);
            progress(Progress::Validation { step, loss: v });
        }
        metrics.push(MetricRow {
            step: step - 1,
            loss: total_loss as f32,
            terms: logged_terms(S::TERMS, &terms, &weights),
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
    Ok(RunSummary { first_step, last_step: step, interrupted, last_checkpoint, pen_start_step })
}

/// The terms as `metrics.parquet` logs them: each unweighted (`loss_<term>`), then each
/// times its λ (`loss_<term>_weighted`).
pub fn logged_terms(names: &[&str], terms: &[f64], weights: &[f64]) -> Vec<(String, f32)> {
    let plain = names.iter().zip(terms).map(|(n, v)| (n.to_string(), *v as f32));
    let weighted = names.iter().zip(terms).zip(weights).map(|((n, v), w)| (format!("{n}_weighted"), (v * w) as f32));
    plain.chain(weighted).collect()
}

/// The validation loss: the fixed windows at the fixed steps, fixed noise, no dropout and
/// no augmentation, with the terms of step 0 (stage 2: without the penetration term unless
/// it counts from step 0), so that the best checkpoint is chosen among like values.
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
        // taken as at step 0, so that every validation has the same terms: stage 2's
        // penetration term only when it counts from the start, and the best checkpoint
        // compares like with like before and after pen_start
        let noise_key = [config.seed, u64::MAX, position as u64];
        let (total, _) = stage.loss(&model, &batch.windows, data, schedule, &t, None, 0, &noise_key, config, device);
        sum += scalar(total) * batch.windows.len() as f64;
        count += batch.windows.len();
    }
    Ok(sum / count.max(1) as f64)
}
