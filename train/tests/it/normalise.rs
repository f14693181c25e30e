//! The normalisation statistics: taken over the train split only (checked against the
//! train split's shard files read here with the parquet crate), a sampler's output that is
//! the training target through standardise → denormalise (both stages, within 1e-6), the
//! statistics part of the run's identity (a resume with other statistics is refused), and
//! the weighted terms logged beside the unweighted ones.

use crate::common;

use burn::tensor::{Tensor, TensorData};
use common::prepared;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;
use train::data::PrepData;
use train::learn::diffusion::Schedule;
use train::learn::stage1::{self, Stage1};
use train::learn::stage2::{self, Stage2};
use train::run::{self, RunRequest, Stage, TrainConfig, statistics};

fn tiny() -> TrainConfig {
    let mut c = TrainConfig { steps: 4, batch_size: 2, windows_per_sequence: 1, ..TrainConfig::default() };
    c.validation_split = "test".into();
    c.checkpoint_every = 2;
    c.validate_every = 2;
    c.validation_windows = 2;
    c.model.latent = 16;
    c.model.layers = 1;
    c.model.heads = 2;
    c.model.feed_forward = 32;
    c
}

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("manidext-norm-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// Sum, sum of squares and count of each of the `width` values of a fixed-size-list column
/// over the rows of every shard file under `frames/dataset=*/split=<split>/`.
fn column_sums(data: &Path, split: Option<&str>, column: &str, width: usize) -> (Vec<f64>, Vec<f64>, u64) {
    use arrow_array::{Array, FixedSizeListArray, Float32Array};
    let mut sums = vec![0.0f64; width];
    let mut squares = vec![0.0f64; width];
    let mut rows = 0u64;
    for dataset in std::fs::read_dir(data.join("frames")).unwrap() {
        for part in std::fs::read_dir(dataset.unwrap().path()).unwrap() {
            let part = part.unwrap().path();
            let name = part.file_name().unwrap().to_string_lossy().into_owned();
            if split.is_some_and(|s| name != format!("split={s}")) {
                continue;
            }
            for file in std::fs::read_dir(&part).unwrap() {
                let file = std::fs::File::open(file.unwrap().path()).unwrap();
                let reader = parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file)
                    .unwrap()
                    .build()
                    .unwrap();
                for batch in reader {
                    let batch = batch.unwrap();
                    let list = batch.column_by_name(column).unwrap();
                    let list = list.as_any().downcast_ref::<FixedSizeListArray>().unwrap();
                    let values = list.values().as_any().downcast_ref::<Float32Array>().unwrap();
                    for r in 0..list.len() {
                        for k in 0..width {
                            let v = f64::from(values.value(r * width + k));
                            sums[k] += v;
                            squares[k] += v * v;
                        }
                    }
                    rows += list.len() as u64;
                }
            }
        }
    }
    (sums, squares, rows)
}

#[test]
fn the_statistics_are_the_train_splits_and_only_its() {
    let _device = common::device_lock();
    let dir = prepared();
    let data = Arc::new(PrepData::open(&dir).unwrap());
    let device = train::learn::device::open("flex").unwrap();
    let config = tiny();
    let schedule = Schedule::cosine(config.diffusion_steps);
    let mut stage = <Stage1 as Stage>::open(&data, &config, &device).unwrap();
    let stats = statistics::compute(&mut stage, &data, &config, &schedule, &device).unwrap();
    let train: Vec<usize> = data.split("train").unwrap();
    assert_eq!(stats.sequences, train.len());
    let frames: usize = train.iter().map(|&s| data.sequences[s].frames).sum();
    assert_eq!(stats.frames, frames as u64, "every frame of the train split once");
    // ψ = [BPS 1536 | ω 6 | v 3 | α 1]: the means of ω and v are those of the train split's
    // rows of the shards, and not those of all rows
    let names: Vec<&str> = stats.condition.iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["bps", "angular_velocity", "linear_velocity", "articulation_velocity"]);
    // ω: one σ pooled over its six values; v: one σ per component
    for (column, width, stds) in [("angular_velocity", 6, 1), ("linear_velocity", 3, 3)] {
        let segment = stats.condition.iter().find(|s| s.name == column).unwrap();
        assert_eq!((segment.width, segment.mean.len(), segment.std.len()), (width, width, stds), "{column}'s σ");
        let (sums, squares, rows) = column_sums(&dir, Some("train"), column, width);
        let (all, _, all_rows) = column_sums(&dir, None, column, width);
        // each σ pooled over its values (stride width / stds), around each value's own mean
        let n = rows as f64;
        let stride = width / stds;
        for (g, &mine) in segment.std.iter().enumerate() {
            let group = g * stride..(g + 1) * stride;
            let pooled = (group.map(|k| squares[k] - sums[k] * sums[k] / n).sum::<f64>() / (stride as f64 * n)).sqrt();
            let mine = f64::from(mine);
            assert!((mine - pooled).abs() <= 1e-5 * pooled, "{column}: σ {g} {mine} against {pooled}");
        }
        assert_eq!(rows, stats.frames);
        assert!(all_rows > rows, "the sample has other splits");
        let mut leaked = false;
        for k in 0..width {
            let (mine, truth, everything) =
                (f64::from(segment.mean[k]), sums[k] / rows as f64, all[k] / all_rows as f64);
            assert!((mine - truth).abs() <= 1e-6 * truth.abs().max(1e-3), "{column}[{k}]: {mine} against {truth}");
            leaked |= (mine - everything).abs() > 1e-6 * everything.abs().max(1e-3);
        }
        assert!(leaked, "{column}: the train split's mean differs from all rows' (else this test shows nothing)");
    }
    // C and E_map are grouped: one μ, σ for C, one per embedding coordinate for E_map
    assert_eq!(stats.target[0].mean.len(), 1);
    assert_eq!(stats.target[1].mean.len(), data.embedding_dim);
    assert!(stats.target.iter().chain(&stats.condition).all(|s| s.std.iter().all(|&x| x > 0.0)));
    // normalise = false: the identity, and the same counts
    let off = TrainConfig { normalise: false, ..tiny() };
    let mut plain = <Stage1 as Stage>::open(&data, &off, &device).unwrap();
    let identity = statistics::compute(&mut plain, &data, &off, &schedule, &device).unwrap();
    assert!(
        identity
            .target
            .iter()
            .chain(&identity.condition)
            .all(|s| s.mean.iter().all(|&m| m == 0.0) && s.std.iter().all(|&x| x == 1.0))
    );
    assert_eq!(identity.frames, stats.frames);
}

/// The values of `x` `[B, L, W]` through `(x − μ) / σ`, computed here in f64 from the
/// normaliser's μ and σ.
fn standardise_here(x: &[f32], normaliser: &train::learn::normalise::Normaliser) -> Vec<f64> {
    let (mean, std) = normaliser.values();
    let w = mean.len();
    x.iter().enumerate().map(|(i, &v)| (f64::from(v) - f64::from(mean[i % w])) / f64::from(std[i % w])).collect()
}

fn assert_close(what: &str, got: &[f32], want: &[f64], tolerance: f64, used: &dyn Fn(usize) -> bool) {
    let mut checked = 0;
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        if used(i) {
            assert!((f64::from(*g) - w).abs() <= tolerance * w.abs().max(1.0), "{what} value {i}: {g} against {w}");
            checked += 1;
        }
    }
    assert!(checked > 1000, "{what}: {checked} values checked");
}

/// What an oracle denoiser saw at the last step (k = 0): its x and its condition.
type Seen = std::cell::RefCell<Option<(Vec<f32>, Vec<f32>)>>;

#[test]
fn the_samplers_windows_standardise_what_the_network_sees_and_give_the_target_back() {
    let _device = common::device_lock();
    let dir = prepared();
    let data = Arc::new(PrepData::open(&dir).unwrap());
    let device = train::learn::device::open("flex").unwrap();
    let config = tiny();
    let base = Schedule::cosine(config.diffusion_steps);
    let schedule = base.respaced(8).unwrap();
    let known_frames = 10;
    let (a0, s0) = (schedule.sqrt_alphas_cumprod[0], schedule.sqrt_one_minus_alphas_cumprod[0]);
    // the first `known_frames` frames of each window known (inpainted), the rest not
    let known_mask = |[b, l, w]: [usize; 3]| {
        let v: Vec<f32> = (0..b * l * w).map(|i| if (i / w) % l < known_frames { 1.0 } else { 0.0 }).collect();
        Tensor::<3>::from_data(TensorData::new(v, [b, l, w]), &device)
    };
    let is_known = |i: usize, l: usize, w: usize| (i / w) % l < known_frames;

    // stage 2: the oracle predicts the standardised target z̃; the sampler's window gives z
    let windows =
        common::windows_of(&data, &[("arctic/s01/box_use", 0), ("grab/s1/cylinder", 0)], 120, &stage2::COLUMNS);
    let mut second = <Stage2 as Stage>::open(&data, &config, &device).unwrap();
    let stats = statistics::compute(&mut second, &data, &config, &base, &device).unwrap();
    // each hand: μ per value, one σ per 3-vector (translation, each 6D column)
    assert!(stats.target.iter().all(|s| (s.mean.len(), s.std.len()) == (99, 33)));
    let residual = stats.condition.iter().find(|s| s.name == "residual").unwrap();
    assert!(residual.mean == [0.0; 3] && residual.std.iter().all(|&s| s > 1e-4 && s < 1.0), "{residual:?}");
    let batch = second.batch(&windows, &stage2::contexts(&data, &windows), &device);
    let (mean, std) = second.normalisers().target.values();
    assert!(mean.iter().any(|&m| m.abs() > 0.01) && std.iter().any(|&s| (s - 1.0).abs() > 0.01), "real statistics");
    let target = second.diffused(&batch);
    let shape = batch.z.dims();
    let seen: Seen = Default::default();
    let last = schedule.timesteps[0];
    let got = train::sample::sampler::stage2_window(
        &second,
        &|x, t, c| {
            if t[0] == last {
                *seen.borrow_mut() = Some((x.into_data().try_to_vec().unwrap(), c.into_data().try_to_vec().unwrap()));
            }
            target.clone()
        },
        &schedule,
        train::learn::diffusion::Update::Ddpm,
        &batch,
        Some((batch.z.clone(), known_mask(shape))),
        &|k, p| noise(k, p, shape, &device),
    );
    let z: Vec<f32> = batch.z.clone().into_data().try_to_vec().unwrap();
    let z64: Vec<f64> = z.iter().map(|&v| f64::from(v)).collect();
    let present: Vec<Vec<f32>> = batch.hand_mask.iter().map(|m| m.clone().into_data().try_to_vec().unwrap()).collect();
    let hand_used = |i: usize| present[(i % stage2::TARGET) / 99][i / stage2::TARGET] > 0.0;
    assert_close("stage 2's hands", &got, &z64, 1e-6, &hand_used);
    // the known frames reach the network standardised and noised to the step
    let (x, c) = seen.borrow_mut().take().expect("the last step was seen");
    let eps: Vec<f32> = noise(0, 1, shape, &device).into_data().try_to_vec().unwrap();
    let want: Vec<f64> = standardise_here(&z, &second.normalisers().target)
        .iter()
        .zip(&eps)
        .map(|(v, e)| a0 * v + s0 * f64::from(*e))
        .collect();
    assert_close("stage 2's inpainted frames", &x, &want, 1e-5, &|i| is_known(i, shape[1], stage2::TARGET));
    // and the condition standardised: its ψ part is (ψ − μ) / σ
    let width = second.condition_width();
    let psi: Vec<f32> = batch.psi.clone().into_data().try_to_vec().unwrap();
    let psi_norm = second.normalisers().condition.narrow(0, stage1::CONDITION);
    let want = standardise_here(&psi, &psi_norm);
    let c_psi: Vec<f32> =
        (0..shape[0] * shape[1]).flat_map(|k| c[k * width..k * width + stage1::CONDITION].iter().copied()).collect();
    assert_close("stage 2's ψ", &c_psi, &want, 1e-5, &|_| true);

    // stage 1: the oracle predicts the target as the network gives it (C as a logit, E_map
    // standardised); the sampler's window gives the maps
    let windows = common::windows_of(&data, &[("arctic/s01/box_use", 0), ("hoi4d/", 0)], 120, &stage1::COLUMNS);
    let mut first = <Stage1 as Stage>::open(&data, &config, &device).unwrap();
    statistics::compute(&mut first, &data, &config, &base, &device).unwrap();
    let batch = first.batch(&windows, &device);
    let [b, l, width] = batch.x0.dims();
    let x0: Vec<f32> = batch.x0.clone().into_data().try_to_vec().unwrap();
    let diffused: Vec<f32> = first.diffused(batch.x0.clone()).into_data().try_to_vec().unwrap();
    assert!(diffused.iter().zip(&x0).any(|(d, x)| (d - x).abs() > 0.1), "the diffused maps are standardised");
    let mut output = diffused.clone();
    for k in 0..b * l {
        for q in 0..1024 {
            let c = f64::from(x0[k * width + q]);
            output[k * width + q] = (c / (1.0 - c)).ln() as f32; // ±∞ at 0 and 1: σ gives them back
        }
    }
    let output = Tensor::<3>::from_data(TensorData::new(output, [b, l, width]), &device);
    let seen: Seen = Default::default();
    let got = train::sample::sampler::stage1_window(
        &first,
        &|x, t, c| {
            if t[0] == last {
                *seen.borrow_mut() = Some((x.into_data().try_to_vec().unwrap(), c.into_data().try_to_vec().unwrap()));
            }
            output.clone()
        },
        &schedule,
        train::learn::diffusion::Update::Ddpm,
        &batch,
        Some((batch.x0.clone(), known_mask([b, l, width]))),
        &|k, p| noise(k, p, [b, l, width], &device),
    );
    let valid: Vec<bool> = windows.iter().flat_map(|w| w.valid.clone()).collect();
    let x064: Vec<f64> = x0.iter().map(|&v| f64::from(v)).collect();
    assert_close("stage 1's maps", &got, &x064, 1e-6, &|i| valid[i / width]);
    let (x, c) = seen.borrow_mut().take().expect("the last step was seen");
    let eps: Vec<f32> = noise(0, 1, [b, l, width], &device).into_data().try_to_vec().unwrap();
    let want: Vec<f64> = standardise_here(&x0, &first.normalisers().target)
        .iter()
        .zip(&eps)
        .map(|(v, e)| a0 * v + s0 * f64::from(*e))
        .collect();
    assert_close("stage 1's inpainted frames", &x, &want, 1e-5, &|i| is_known(i, l, width));
    let psi: Vec<f32> = batch.condition.clone().into_data().try_to_vec().unwrap();
    assert_close("stage 1's ψ", &c, &standardise_here(&psi, &first.normalisers().condition), 1e-5, &|_| true);
}

#[test]
fn the_losses_are_taken_in_natural_units() {
    let _device = common::device_lock();
    let dir = prepared();
    let data = Arc::new(PrepData::open(&dir).unwrap());
    let device = train::learn::device::open("flex").unwrap();
    let config = tiny();
    let base = Schedule::cosine(config.diffusion_steps);
    let scalar = |t: &Tensor<1>| f64::from(t.clone().into_data().try_to_vec::<f32>().unwrap()[0]);
    // stage 2: the network's output z̃ is the standardised target: data, joints, velocity
    // and attraction 0, consistency the ground truth's own
    let windows =
        common::windows_of(&data, &[("arctic/s01/box_use", 0), ("grab/s1/cylinder", 0)], 120, &stage2::COLUMNS);
    let mut second = <Stage2 as Stage>::open(&data, &config, &device).unwrap();
    statistics::compute(&mut second, &data, &config, &base, &device).unwrap();
    let batch = second.batch(&windows, &stage2::contexts(&data, &windows), &device);
    let loss = second.output_loss(second.diffused(&batch), &batch, false);
    let truth = second.loss(batch.z.clone(), &batch, false);
    // (the distances carry √(d² + 1e−12): 1e−6 at d = 0)
    for k in 0..4 {
        assert!(scalar(&loss.terms[k]) < 2e-6, "{}: {}", stage2::TERMS[k], scalar(&loss.terms[k]));
    }
    assert!((scalar(&loss.terms[4]) - scalar(&truth.terms[4])).abs() < 1e-6);
    // (taken on the standardised values the data term would not be 0)
    let raw = second.loss(second.diffused(&batch), &batch, false);
    assert!(scalar(&raw.terms[0]) > 1e-2, "the statistics matter here: {}", scalar(&raw.terms[0]));
    // stage 1: the output [C logits | Ẽ]: the embedding term 0, the contact term C's entropy
    let windows = common::windows_of(&data, &[("arctic/s01/box_use", 0), ("hoi4d/", 0)], 120, &stage1::COLUMNS);
    let mut first = <Stage1 as Stage>::open(&data, &config, &device).unwrap();
    statistics::compute(&mut first, &data, &config, &base, &device).unwrap();
    let batch = first.batch(&windows, &device);
    let [b, l, width] = batch.x0.dims();
    let mut output: Vec<f32> = first.diffused(batch.x0.clone()).into_data().try_to_vec().unwrap();
    let x0: Vec<f32> = batch.x0.clone().into_data().try_to_vec().unwrap();
    let mask: Vec<f32> = batch.point_mask.clone().into_data().try_to_vec().unwrap();
    let mut entropy = 0.0f64;
    for k in 0..b * l {
        for q in 0..1024 {
            let c = f64::from(x0[k * width + q]).clamp(1e-6, 1.0 - 1e-6);
            output[k * width + q] = (c / (1.0 - c)).ln() as f32;
            if mask[k * 1024 + q] > 0.0 {
                entropy += -(c * c.ln() + (1.0 - c) * (1.0 - c).ln());
            }
        }
    }
    let output = Tensor::<3>::from_data(TensorData::new(output, [b, l, width]), &device);
    let weights = stage1::Stage1Weights::new();
    let loss = first.output_loss(output, &batch, &weights);
    assert!(scalar(&loss.embedding) < 1e-9, "embedding {}", scalar(&loss.embedding));
    let entropy = entropy / batch.points;
    assert!(
        (scalar(&loss.contact) - entropy).abs() < 1e-4 * entropy.max(1e-3),
        "{} against {entropy}",
        scalar(&loss.contact)
    );
    // the training loss (the output in column blocks, E back to natural units per
    // coordinate on the points in contact only) is the loss of the whole output
    let model = train::learn::model::DenoiserConfig::new(width, stage1::CONDITION)
        .with_latent(16)
        .with_layers(1)
        .with_heads(2)
        .with_feed_forward(32)
        .init(&device)
        .unwrap();
    let schedule = Schedule::cosine(1000);
    let t = [17, 400];
    let noise = noise(0, 9, [b, l, width], &device);
    let trained = stage1::training_loss(&model, &first, &batch, &schedule, &t, noise.clone(), &[1], &weights);
    let frame_mask = batch.valid.clone().float().reshape([b, l, 1]);
    let x_t = schedule.q_sample(first.diffused(batch.x0.clone()), &t, noise) * frame_mask;
    let condition = first.network_condition(batch.condition.clone());
    let whole = model.forward(x_t, &schedule.timesteps_of(&t), condition, batch.valid.clone());
    let want = first.output_loss(whole, &batch, &weights);
    for (got, want) in [(&trained.contact, &want.contact), (&trained.embedding, &want.embedding)] {
        let (got, want) = (scalar(got), scalar(want));
        assert!(want > 1e-3 && (got - want).abs() < 1e-5 * want, "{got} against {want}");
    }
}

/// Standard normal noise of `shape`, a function of (step, purpose).
fn noise(k: usize, purpose: u64, shape: [usize; 3], device: &burn::tensor::Device) -> Tensor<3> {
    let mut rng = pipeline::geometry::rng::SplitMix64::new(k as u64 * 8 + purpose);
    let v: Vec<f32> = (0..shape.iter().product()).map(|_| train::learn::normalise::standard_normal(&mut rng)).collect();
    Tensor::<3>::from_data(TensorData::new(v, shape), device)
}

fn train_run(config: TrainConfig, dir: &Path, resume: bool) -> run::Result<run::RunSummary> {
    let stop = AtomicBool::new(false);
    let request = RunRequest {
        config,
        data: prepared(),
        run: dir.to_owned(),
        resume,
        device: train::learn::device::open("flex").unwrap().autodiff(),
        stop: &stop,
    };
    run::train_stage1(request, &mut |_| {})
}

#[test]
fn the_statistics_are_part_of_the_runs_identity_and_the_weighted_terms_are_logged() {
    let _device = common::device_lock();
    let dir = temp("identity");
    let mut config = tiny();
    config.loss.embedding = 2.5;
    train_run(config.clone(), &dir, false).unwrap();
    let record = run::read_record(&dir).unwrap();
    let reference = record.statistics.clone().expect("run.json names the statistics");
    assert_eq!(reference.file, "norm_stats.json");
    let path = dir.join(&reference.file);
    let original = std::fs::read(&path).unwrap();
    // the weighted terms beside the unweighted ones
    for row in run::read_metrics(&dir.join("metrics.parquet")).unwrap() {
        let term = |n: &str| row.terms.iter().find(|t| t.0 == n).unwrap().1;
        assert_eq!(term("contact_weighted"), term("contact"));
        assert!((term("embedding_weighted") - 2.5 * term("embedding")).abs() <= 1e-6 * term("embedding_weighted"));
        assert!((term("contact_weighted") + term("embedding_weighted") - row.loss).abs() <= 1e-5 * row.loss);
    }
    // another file than run.json names: refused before any work
    let mut stats: train::learn::normalise::Statistics = serde_json::from_slice(&original).unwrap();
    let omega = stats.condition.iter_mut().find(|s| s.name == "angular_velocity").unwrap();
    omega.mean[4] += 0.5 * omega.std[0];
    let tampered = serde_json::to_vec_pretty(&stats).unwrap();
    std::fs::write(&path, &tampered).unwrap();
    let e = train_run(TrainConfig { steps: 6, ..config.clone() }, &dir, true).unwrap_err().to_string();
    assert!(e.contains("norm_stats.json") && e.contains("sha256"), "{e}");
    // and run.json naming the changed file: the train split gives other statistics
    let text = std::fs::read_to_string(dir.join("run.json")).unwrap();
    let changed = text.replace(&reference.sha256, &sha256_hex(&tampered));
    std::fs::write(dir.join("run.json"), changed).unwrap();
    let e = train_run(TrainConfig { steps: 6, ..config.clone() }, &dir, true).unwrap_err().to_string();
    assert!(e.contains("other normalisation statistics") && e.contains("angular_velocity value 4"), "{e}");
    // sampling refuses the checkpoint: its weights were trained with the first statistics
    let data = PrepData::open(&prepared()).unwrap();
    let device = train::learn::device::open("flex").unwrap();
    let e = run::open_trained::<Stage1>(&dir, &data, &device).err().unwrap().to_string();
    assert!(e.contains("trained with normalisation statistics"), "{e}");
    // nothing was trained by the refused resumes; with the run's own statistics it goes on
    assert_eq!(run::read_metrics(&dir.join("metrics.parquet")).unwrap().len(), 4);
    std::fs::write(&path, &original).unwrap();
    std::fs::write(dir.join("run.json"), text).unwrap();
    let summary = train_run(TrainConfig { steps: 6, ..config }, &dir, true).unwrap();
    assert_eq!((summary.first_step, summary.last_step), (4, 6));
    let _ = std::fs::remove_dir_all(&dir);
}

fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

/// One window from frame 0 of each train sequence, read with `columns`.
fn train_windows(data: &Arc<PrepData>, columns: &[&str], length: usize) -> Vec<train::data::Window> {
    use train::data::{Loader, LoaderOptions, WindowRef};
    let refs: Vec<WindowRef> =
        data.split("train").unwrap().into_iter().map(|sequence| WindowRef { sequence, start: 0 }).collect();
    let options = LoaderOptions { length, workers: 1, prefetch: 1, cache_bytes: 0 };
    let columns = columns.iter().map(|c| c.to_string()).collect();
    Loader::new(data.clone(), columns, vec![refs], &options).next().unwrap().unwrap().windows
}

/// Stage `S`'s λ-weighted terms of `model` over `windows`, summed over the diffusion steps
/// `steps` (each step's noise keyed by it).
fn weighted_terms<S: Stage>(
    stage: &S,
    model: &train::learn::model::Denoiser,
    windows: &[train::data::Window],
    data: &PrepData,
    config: &TrainConfig,
    steps: &[usize],
    device: &burn::tensor::Device,
) -> Vec<f64> {
    let schedule = Schedule::cosine(config.diffusion_steps);
    let lambda = S::weights(config);
    let mut sums = vec![0.0f64; lambda.len()];
    for &step in steps {
        let t = vec![step; windows.len()];
        let (_, terms) = stage.loss(model, windows, data, &schedule, &t, None, 0, &[11, step as u64], config, device);
        for (k, term) in terms.into_iter().enumerate() {
            sums[k] += f64::from(term.into_data().try_to_vec::<f32>().unwrap()[0]) * lambda[k];
        }
    }
    sums
}

#[test]
fn the_default_weights_put_each_term_within_ten_times_of_the_data_term_at_step_0() {
    let _device = common::device_lock();
    let data = Arc::new(PrepData::open(&prepared()).unwrap());
    let device = train::learn::device::open("flex").unwrap();
    let mut config = TrainConfig { diffusion_steps: 1000, ..TrainConfig::default() };
    config.model = tiny().model;
    config.stage2.pen_start = 0.0; // the penetration term counts at step 0
    let schedule = Schedule::cosine(config.diffusion_steps);
    let steps = [50usize, 250, 450, 650, 850];
    // stage 2: the weighted terms of a fresh model over the train windows at spread steps t
    let windows = train_windows(&data, &stage2::COLUMNS, 120);
    let mut second = <Stage2 as Stage>::open(&data, &config, &device).unwrap();
    statistics::compute(&mut second, &data, &config, &schedule, &device).unwrap();
    let (input, condition) = second.widths();
    device.seed(11);
    let model = config.denoiser(input, condition).init(&device).unwrap();
    let sums = weighted_terms(&second, &model, &windows, &data, &config, &steps, &device);
    for k in 1..6 {
        let ratio = sums[k] / sums[0];
        assert!((0.1..=10.0).contains(&ratio), "λ·{} / λ·data = {ratio} ({sums:?})", stage2::TERMS[k]);
    }
    // stage 1: λ_e·embedding against λ_c·contact
    let windows = train_windows(&data, &stage1::COLUMNS, 120);
    let mut first = <Stage1 as Stage>::open(&data, &config, &device).unwrap();
    statistics::compute(&mut first, &data, &config, &schedule, &device).unwrap();
    let (input, condition) = first.widths();
    let model = config.denoiser(input, condition).init(&device).unwrap();
    let sums = weighted_terms(&first, &model, &windows, &data, &config, &steps, &device);
    let ratio = sums[1] / sums[0];
    assert!((0.1..=10.0).contains(&ratio), "λ·embedding / λ·contact = {ratio} ({sums:?})");
}
