//! Stage 1 on flex: one training step at the paper's sizes (batch 32, L 120, latent 512,
//! 4 layers, 4 heads, ff 1024, d 16) and the loader's windows/s against what the step
//! consumes. The step is `train::run::train_step`, the training loop's own step (batch
//! tensors with E_map gathered on the device, q_sample, forward, backward, gradient norm,
//! Adam), on real windows of a prep output.
//!
//! Run: `cargo run --release -- prep` once (the embedded sample), then
//! `RAYON_NUM_THREADS=N cargo bench -p train --bench step`; `scripts/bench_train.sh` runs it
//! at 1 and 2 threads next to the same model in PyTorch (`scripts/bench_train_step.py`).
//! Settings (environment): `MANIDEXT_BENCH_DATA` (default `out/sample` at the repository
//! root), `BENCH_STEPS` (timed steps, default 3; one warm-up step before them),
//! `BENCH_BATCH` (32), `BENCH_LATENT` (512), `BENCH_PARTS` (the config's `step_parts`, 2),
//! `BENCH_LOADER_EPOCHS` (20), `BENCH_STAGE` (1; 2: a stage-2 step of ManiDext's config,
//! with the time of one MANO pass over the batch's hands and of the penetration search),
//! `BENCH_KEEP_MEMORY` (1; 0: glibc's malloc defaults instead of
//! `train::run::keep_freed_memory`).

use burn::optim::AdamConfig;
use burn::tensor::{Device, Tensor};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;
use train::data::{self, Loader, LoaderOptions, PrepData, Window, WindowRef};
use train::learn::diffusion::Schedule;
use train::learn::mano::HAND;
use train::learn::stage1::{self, Stage1};
use train::learn::stage2::{self, Stage2};
use train::run::{Stage, TrainConfig, train_step};

fn setting(name: &str, default: usize) -> usize {
    std::env::var(name).ok().and_then(|v| v.parse().ok()).unwrap_or(default)
}

fn batches(config: &TrainConfig, data: &PrepData, chosen: &[usize], epochs: u64) -> Vec<Vec<WindowRef>> {
    let windows: Vec<WindowRef> = (0..epochs)
        .flat_map(|epoch| data::epoch_plan(config.seed, epoch, chosen, |s| data.sequences[s].frames, 1, config.window))
        .collect();
    windows.chunks_exact(config.batch_size).map(|c| c.to_vec()).collect()
}

fn main() {
    // as `manidext train` does; BENCH_KEEP_MEMORY=0 leaves glibc's defaults (for comparison)
    if std::env::var("BENCH_KEEP_MEMORY").as_deref() != Ok("0") {
        train::run::keep_freed_memory();
    }
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let dir = std::env::var_os("MANIDEXT_BENCH_DATA").map(PathBuf::from).unwrap_or(root.join("out/sample"));
    let data = match PrepData::open(&dir) {
        Ok(d) => Arc::new(d),
        Err(e) => {
            eprintln!("{e}\nthe benchmark reads a prep output: run `cargo run --release -- prep` first");
            std::process::exit(2);
        }
    };
    let threads = std::env::var("RAYON_NUM_THREADS").unwrap_or_else(|_| "all".into());
    let mut config = TrainConfig { batch_size: setting("BENCH_BATCH", 32), ..TrainConfig::default() };
    config.model.latent = setting("BENCH_LATENT", 512);
    config.step_parts = setting("BENCH_PARTS", config.step_parts);
    // every sequence of the prep output: the benchmark measures work, not a split
    let chosen: Vec<usize> = (0..data.sequences.len()).collect();
    // sequences × epochs windows, cut into full batches
    let epochs = setting("BENCH_LOADER_EPOCHS", 20) as u64;
    let columns: Vec<String> = stage1::COLUMNS.iter().map(|c| c.to_string()).collect();
    println!(
        "data {} ({} sequences, {} frames); threads {threads}",
        dir.display(),
        data.sequences.len(),
        data.sequences.iter().map(|s| s.frames).sum::<usize>()
    );

    // the loader alone: windows/s from parquet to `Window`s, cold (no cache) and warm
    let plan = batches(&config, &data, &chosen, epochs);
    for (workers, cache_mb) in [(1usize, 0usize), (2, 0), (1, 2048), (2, 2048)] {
        let options = LoaderOptions { length: config.window, workers, prefetch: 4, cache_bytes: cache_mb << 20 };
        let started = Instant::now();
        let mut windows = 0usize;
        for batch in Loader::new(data.clone(), columns.clone(), plan.clone(), &options) {
            windows += batch.expect("a batch").windows.len();
        }
        let seconds = started.elapsed().as_secs_f64();
        println!(
            "loader workers={workers} cache={}: {windows} windows in {seconds:.3} s = {:.0} windows/s",
            if cache_mb == 0 { "off" } else { "on" },
            windows as f64 / seconds
        );
    }

    let steps = setting("BENCH_STEPS", 3);
    match setting("BENCH_STAGE", 1) {
        1 => {
            let device = Device::flex().autodiff();
            let stage = Stage1::new(&data.embedding, data.embedding_dim, &device);
            bench_steps(&stage, &config, &data, &chosen, steps, &threads, &device);
        }
        _ => {
            // every term, penetration included (the paper's last 50k of 300k steps)
            config.stage2.pen_start = 0.0;
            config.hand_model.get_or_insert(root.join("data/hand_model"));
            let device = Device::flex().autodiff();
            let stage = Stage2::open(&data, &config, &device).expect("stage 2 opens on the data");
            stage2_parts(&config, &data, &chosen);
            bench_steps(&stage, &config, &data, &chosen, steps, &threads, &device);
        }
    }
}

fn loaded(config: &TrainConfig, data: &Arc<PrepData>, chosen: &[usize], columns: &[&str], steps: usize) -> Vec<Window> {
    let options = LoaderOptions { length: config.window, workers: 2, prefetch: 2, cache_bytes: 2048 << 20 };
    let plan = batches(config, data, chosen, (config.batch_size.div_ceil(chosen.len()) * (steps + 1)) as u64);
    let columns = columns.iter().map(|c| c.to_string()).collect();
    Loader::new(data.clone(), columns, plan, &options)
        .take(steps + 1)
        .flat_map(|b| b.expect("a batch").windows)
        .collect()
}

/// Stage 2's parts on one batch: a MANO pass over both sides' B·L hands (the step makes
/// three: z_t, ẑ and z) and the penetration's nearest-vertex search.
fn stage2_parts(config: &TrainConfig, data: &Arc<PrepData>, chosen: &[usize]) {
    let device = Device::flex();
    let plain = Stage2::open(data, config, &device).expect("stage 2 opens");
    let windows = loaded(config, data, chosen, &stage2::COLUMNS, 0);
    let batch = plain.batch(&windows, &stage2::contexts(data, &windows), &device);
    let [b, l, _] = batch.z.dims();
    let started = Instant::now();
    let posed: Vec<Tensor<3>> = (0..2)
        .map(|s| {
            let hands = batch.z.clone().narrow(2, s * HAND, HAND).reshape([b * l, HAND]);
            plain.mano()[s].forward(hands, &batch.shaped[s]).vertices
        })
        .collect();
    let _ = train::learn::reduce::sum(posed[1].clone()).into_data();
    let mano = started.elapsed().as_secs_f64();
    let started = Instant::now();
    let mask = Tensor::<1>::ones([b * l], &device);
    for (s, vertices) in posed.iter().enumerate() {
        let points = |k: usize| batch.surface[k].map_or_else(Vec::new, |at| plain.surface_points(&at));
        let (sum, _) = plain.penetration(vertices, &points, &mask, s);
        let _ = sum.into_data();
    }
    let pen = started.elapsed().as_secs_f64();
    println!(
        "stage 2 parts ({} hands per side): one MANO pass (both sides, no grad) {mano:.3} s; penetration search and loss (both sides) {pen:.3} s",
        b * l
    );
}

/// Timed optimiser steps of `stage` at the config's sizes on real windows.
fn bench_steps<S: Stage>(
    stage: &S,
    config: &TrainConfig,
    data: &Arc<PrepData>,
    chosen: &[usize],
    steps: usize,
    threads: &str,
    device: &Device,
) {
    let schedule = Schedule::cosine(config.diffusion_steps);
    let (input, condition) = stage.widths();
    let denoiser = config.denoiser(input, condition);
    device.seed(7);
    let mut model = denoiser.init(device).expect("paper sizes are valid");
    model.materialise(); // as the training loop draws them, whatever `step_parts`
    let mut optimizer = AdamConfig::new().with_epsilon(config.adam_epsilon as f32).init();
    let windows = loaded(config, data, chosen, S::COLUMNS, steps);
    println!(
        "{} step: batch {} × L {} × input {} (condition {}), latent {}, {} layers, {} heads, ff {}; step_parts {}",
        S::NAME,
        config.batch_size,
        config.window,
        denoiser.input,
        denoiser.condition,
        denoiser.latent,
        denoiser.layers,
        denoiser.heads,
        denoiser.feed_forward,
        if S::NAME == "stage1" { config.step_parts.to_string() } else { "1 (stage 2 computes its step whole)".into() }
    );
    let mut times = Vec::new();
    for (step, batch) in windows.chunks_exact(config.batch_size).enumerate() {
        let started = Instant::now();
        let outcome;
        (model, outcome) =
            train_step(model, &mut optimizer, stage, &schedule, config, step as u64, batch, data, device);
        let outcome = outcome.expect("a finite loss");
        let seconds = started.elapsed().as_secs_f64();
        println!(
            "  step {step}: {seconds:.3} s, loss {:.4}{}",
            outcome.total,
            if step == 0 { " (warm-up)" } else { "" }
        );
        if step > 0 {
            times.push(seconds);
        }
    }
    let mean = times.iter().sum::<f64>() / times.len().max(1) as f64;
    let min = times.iter().copied().fold(f64::INFINITY, f64::min);
    println!(
        "flex {} step threads={threads}: mean {mean:.3} s, min {min:.3} s over {} steps; consumes {:.1} windows/s",
        S::NAME,
        times.len(),
        config.batch_size as f64 / mean
    );
}
