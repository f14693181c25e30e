//! The normalisation statistics: taken over the train split only (checked against the
//! train split's shard files read here with the parquet crate), a sampler's output that is
//! the training target through standardise → denormalise (both stages, within 1e-6), the
//! statistics part of the run's identity (a resume with other statistics is refused), and
//! the weighted terms logged beside the unweighted ones.

mod common;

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

/// Sum and count of each of the `width` values of a fixed-size-list column over the rows of
/// every shard file under `frames/dataset=*/split=<split>/`.
fn column_sums(data: &Path, split: Option<&str>, column: &str, width: usize) -> (Vec<f64>, u64) {
    use arrow_array::{Array, FixedSizeListArray, Float32Array};
    let mut sums = vec![0.0f64; width];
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
                            sums[k] += f64::from(values.value(r * width + k));
                        }
                    }
                    rows += list.len() as u64;
                }
            }
        }
    }
    (sums, rows)
}

#[test]
fn the_statistics_are_the_train_splits_and_only_its() {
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
    let psi = &stats.condition[0];
    assert_eq!((psi.name.as_str(), psi.width, psi.mean.len()), ("psi", stage1::CONDITION, stage1::CONDITION));
    for (column, at, width) in [("angular_velocity", 1536, 6), ("linear_velocity", 1542, 3)] {
        let (sums, rows) = column_sums(&dir, Some("train"), column, width);
        let (all, all_rows) = column_sums(&dir, None, column, width);
        assert_eq!(rows, stats.frames);
        assert!(all_rows > rows, "the sample has other splits");
        let mut leaked = false;
        for k in 0..width {
            let (mine, truth, everything) =
                (f64::from(psi.mean[at + k]), sums[k] / rows as f64, all[k] / all_rows as f64);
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

#[test]
fn a_sampler_whose_prediction_is_the_target_gives_the_target_back_through_the_statistics() {
    let dir = prepared();
    let data = Arc::new(PrepData::open(&dir).unwrap());
    let device = train::learn::device::open("flex").unwrap();
    let config = tiny();
    let base = Schedule::cosine(config.diffusion_steps);
    let schedule = base.respaced(8).unwrap();
    let windows =
        common::windows_of(&data, &[("arctic/s01/box_use", 0), ("grab/s1/cylinder", 0)], 120, &stage2::COLUMNS);
    let valid_of = |w: &[train::data::Window]| -> Vec<bool> { w.iter().flat_map(|w| w.valid.clone()).collect() };
    let close = |what: &str, got: &[f32], want: &[f32], used: &dyn Fn(usize) -> bool| {
        let mut checked = 0;
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            if used(i) {
                assert!((g - w).abs() <= 1e-6 * w.abs().max(1.0), "{what} value {i}: {g} against {w}");
                checked += 1;
            }
        }
        assert!(checked > 1000, "{what}: {checked} values checked");
    };

    // stage 2: the prediction is the standardised target z̃ itself
    let mut second = <Stage2 as Stage>::open(&data, &config, &device).unwrap();
    statistics::compute(&mut second, &data, &config, &base, &device).unwrap();
    let batch = second.batch(&windows, &stage2::contexts(&data, &windows), &device);
    let (mean, std) = second.normalisers().target.values();
    assert!(mean.iter().any(|&m| m.abs() > 0.01) && std.iter().any(|&s| (s - 1.0).abs() > 0.01), "real statistics");
    let target = second.diffused(&batch);
    let shape = batch.z.dims();
    let keep = Tensor::<2>::ones([shape[0], shape[1]], &device);
    let out = train::sample::sampler::denoise(
        &|_, _, _| target.clone(),
        &schedule,
        shape,
        &batch.valid,
        None,
        &mut |x_t| second.condition(x_t, &batch, &keep),
        &|x0| x0,
        &|k, p| noise(k, p, shape, &device),
    );
    let got: Vec<f32> = second.natural(out).into_data().try_to_vec().unwrap();
    let want: Vec<f32> = batch.z.clone().into_data().try_to_vec().unwrap();
    let present: Vec<Vec<f32>> = batch.hand_mask.iter().map(|m| m.clone().into_data().try_to_vec().unwrap()).collect();
    close("stage 2's hands", &got, &want, &|i| present[(i % stage2::TARGET) / 99][i / stage2::TARGET] > 0.0);

    // stage 1: the prediction is the target as the network gives it: C as a logit, E_map
    // standardised
    let windows = common::windows_of(&data, &[("arctic/s01/box_use", 0), ("hoi4d/", 0)], 120, &stage1::COLUMNS);
    let mut first = <Stage1 as Stage>::open(&data, &config, &device).unwrap();
    statistics::compute(&mut first, &data, &config, &base, &device).unwrap();
    let batch = first.batch(&windows, &device);
    let [b, l, width] = batch.x0.dims();
    let x0: Vec<f32> = batch.x0.clone().into_data().try_to_vec().unwrap();
    let diffused: Vec<f32> = first.diffused(batch.x0.clone()).into_data().try_to_vec().unwrap();
    let mut output = diffused.clone();
    for k in 0..b * l {
        for q in 0..1024 {
            let c = f64::from(x0[k * width + q]);
            output[k * width + q] = (c / (1.0 - c)).ln() as f32; // ±∞ at 0 and 1: σ gives them back
        }
    }
    let output = Tensor::<3>::from_data(TensorData::new(output, [b, l, width]), &device);
    let condition = first.network_condition(batch.condition.clone());
    let out = train::sample::sampler::denoise(
        &|_, _, _| output.clone(),
        &schedule,
        [b, l, width],
        &batch.valid,
        None,
        &mut |_| condition.clone(),
        &|x| first.to_sample(x),
        &|k, p| noise(k, p, [b, l, width], &device),
    );
    let got: Vec<f32> = first.natural(out).into_data().try_to_vec().unwrap();
    let valid = valid_of(&windows);
    close("stage 1's maps", &got, &x0, &|i| valid[i / width]);
    assert!(diffused.iter().zip(&x0).any(|(d, x)| (d - x).abs() > 0.1), "the diffused maps are standardised");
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
    stats.condition[0].std[1540] *= 1.5;
    let tampered = serde_json::to_vec_pretty(&stats).unwrap();
    std::fs::write(&path, &tampered).unwrap();
    let e = train_run(TrainConfig { steps: 6, ..config.clone() }, &dir, true).unwrap_err().to_string();
    assert!(e.contains("norm_stats.json") && e.contains("sha256"), "{e}");
    // and run.json naming the changed file: the train split gives other statistics
    let text = std::fs::read_to_string(dir.join("run.json")).unwrap();
    let changed = text.replace(&reference.sha256, &sha256_hex(&tampered));
    std::fs::write(dir.join("run.json"), changed).unwrap();
    let e = train_run(TrainConfig { steps: 6, ..config.clone() }, &dir, true).unwrap_err().to_string();
    assert!(e.contains("other normalisation statistics") && e.contains("value 1540"), "{e}");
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
