//! The training loop on a tiny model and the sample: the same config, seed and data give
//! bitwise the same loss columns (whatever the loader's worker count), a run stopped at a
//! checkpoint and resumed equals the uninterrupted run, and bad starts are refused with
//! nothing overwritten.

use crate::common;

use burn::tensor::Device;
use common::prepared;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use train::run::{self, RunRequest, TrainConfig};

fn tiny() -> TrainConfig {
    let mut c = TrainConfig { steps: 12, batch_size: 2, windows_per_sequence: 1, ..TrainConfig::default() };
    c.learning_rate = 1e-3;
    c.validation_split = "test".into();
    c.checkpoint_every = 4;
    c.validate_every = 4;
    c.validation_windows = 2;
    c.keep_checkpoints = 2;
    c.model.latent = 16;
    c.model.layers = 1;
    c.model.heads = 2;
    c.model.feed_forward = 32;
    c
}

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("manidext-run-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn train(config: TrainConfig, run_dir: &Path, resume: bool) -> run::Result<run::RunSummary> {
    train_stage(1, config, run_dir, resume)
}

fn train_stage(stage: u8, config: TrainConfig, run_dir: &Path, resume: bool) -> run::Result<run::RunSummary> {
    let stop = AtomicBool::new(false);
    let request = RunRequest {
        config,
        data: prepared(),
        run: run_dir.to_owned(),
        resume,
        device: Device::flex().autodiff(),
        stop: &stop,
    };
    if stage == 1 { run::train_stage1(request, &mut |_| {}) } else { run::train_stage2(request, &mut |_| {}) }
}

/// step, loss, its terms, validation loss
type Row = (u64, f32, Vec<(String, f32)>, Option<f32>);

fn losses(run_dir: &Path) -> Vec<Row> {
    run::read_metrics(&run_dir.join("metrics.parquet"))
        .unwrap()
        .into_iter()
        .map(|m| (m.step, m.loss, m.terms.clone(), m.validation_loss))
        .collect()
}

#[test]
fn runs_are_reproducible_and_a_resumed_run_equals_the_uninterrupted_one() {
    let _device = common::device_lock();
    let whole = temp("whole");
    let summary = train(tiny(), &whole, false).unwrap();
    assert_eq!((summary.first_step, summary.last_step), (0, 12));
    let reference = losses(&whole);
    assert_eq!(reference.len(), 12);
    assert!(reference.iter().all(|r| r.1.is_finite()));
    assert_eq!(reference.iter().filter(|r| r.3.is_some()).count(), 3, "validation at steps 4, 8, 12");
    // the same again, with another loader worker count: bitwise the same losses
    let again = temp("again");
    train(TrainConfig { loader_workers: 3, prefetch: 1, ..tiny() }, &again, false).unwrap();
    assert_eq!(losses(&again), reference);
    // stopped at step 8, resumed to 12
    let parts = temp("parts");
    train(TrainConfig { steps: 8, ..tiny() }, &parts, false).unwrap();
    assert_eq!(losses(&parts), reference[..8]);
    // what a kill inside an atomic write leaves beside run.json and the metrics
    let leftovers = [parts.join(".metrics.parquet.4242-1.partial"), parts.join(".run.json.4242-2.partial")];
    for leftover in &leftovers {
        std::fs::write(leftover, b"half").unwrap();
    }
    let resumed = train(tiny(), &parts, true).unwrap();
    assert!(leftovers.iter().all(|l| !l.exists()), "the resume removed the temporaries");
    assert_eq!((resumed.first_step, resumed.last_step), (8, 12));
    assert_eq!(losses(&parts), reference, "resumed = uninterrupted, from step 8 on");
    // the checkpoints: the last two and the best by validation loss
    let kept: Vec<String> = std::fs::read_dir(parts.join("checkpoints"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(kept.contains(&"step-0000012".to_owned()) && kept.contains(&"step-0000008".to_owned()), "{kept:?}");
    assert!(kept.len() <= 3, "{kept:?}");
    for name in ["model.bpk", "optim.bpk", "model.safetensors", "state.json"] {
        assert!(parts.join("checkpoints/step-0000012").join(name).is_file(), "{name}");
    }
    for dir in [whole, again, parts] {
        let _ = std::fs::remove_dir_all(dir);
    }
}

#[test]
fn bad_starts_are_refused_and_nothing_is_overwritten() {
    let _device = common::device_lock();
    let dir = temp("bad");
    train(TrainConfig { steps: 4, ..tiny() }, &dir, false).unwrap();
    let metrics_before = std::fs::read(dir.join("metrics.parquet")).unwrap();
    // a fresh start over an existing run
    let text = train(tiny(), &dir, false).unwrap_err().to_string();
    assert!(text.contains("already holds a run"), "{text}");
    // a resume with another config
    let text = train(TrainConfig { seed: 9, ..tiny() }, &dir, true).unwrap_err().to_string();
    assert!(text.contains("another config"), "{text}");
    // a truncated checkpoint is detected, not loaded half
    let model = dir.join("checkpoints/step-0000004/model.bpk");
    let bytes = std::fs::read(&model).unwrap();
    std::fs::write(&model, &bytes[..bytes.len() / 2]).unwrap();
    let text = train(tiny(), &dir, true).unwrap_err().to_string();
    assert!(text.contains("corrupted") && text.contains("model.bpk"), "{text}");
    assert_eq!(std::fs::read(dir.join("metrics.parquet")).unwrap(), metrics_before);
    assert!(!dir.join("checkpoints/step-0000008").exists());
    // impossible sizes and unknown keys
    let mut heads = tiny();
    heads.model.heads = 3;
    let text = train(heads, &temp("heads"), false).unwrap_err().to_string();
    assert!(text.contains("does not divide"), "{text}");
    let config = temp("unknown").with_extension("toml");
    std::fs::write(&config, "steps = 3\nlearning_rat = 0.1\n").unwrap();
    let text = TrainConfig::load(&config).unwrap_err().to_string();
    assert!(text.contains("learning_rat"), "{text}");
    // a split with no sequences
    let text =
        train(TrainConfig { validation_split: "val".into(), ..tiny() }, &temp("split"), false).unwrap_err().to_string();
    assert!(text.contains("no sequence in split"), "{text}");
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn a_loss_that_is_not_finite_stops_the_run_with_its_step() {
    let _device = common::device_lock();
    let dir = temp("nan");
    let config = TrainConfig { learning_rate: 1e30, steps: 40, checkpoint_every: 1000, ..tiny() };
    let text = train(config, &dir, false).unwrap_err().to_string();
    assert!(text.contains("loss is") && text.contains("step "), "{text}");
    assert!(!dir.join("metrics.parquet").exists(), "nothing newer than the last good checkpoint (none)");
    let _ = std::fs::remove_dir_all(dir);
}

/// A tiny stage-2 run: penetration from step 3, masking as the paper's.
fn tiny2() -> TrainConfig {
    let mut c = TrainConfig { steps: 6, checkpoint_every: 3, validate_every: 3, ..tiny() };
    c.stage2.pen_start = 3.0;
    c
}

#[test]
fn stage2_runs_are_reproducible_and_resumable() {
    let _device = common::device_lock();
    let whole = temp("s2-whole");
    train_stage(2, tiny2(), &whole, false).unwrap();
    let reference = losses(&whole);
    assert_eq!(reference.len(), 6);
    let names: Vec<&str> = reference[0].2.iter().map(|(n, _)| n.as_str()).collect();
    let terms = train::learn::stage2::TERMS;
    assert_eq!(names[..6], terms, "the terms, then each times its λ");
    assert_eq!(names[6..], terms.map(|t| format!("{t}_weighted")));
    let penetration = |r: &Row| r.2[5].1;
    assert!(reference[..3].iter().all(|r| penetration(r) == 0.0), "no penetration term before pen_start");
    // (that it counts from pen_start on, where the predicted hands hold object points, is
    // `tests/it/stage2.rs`, the_stage_counts_penetration_from_its_start_step: a tiny model's
    // hands rarely hold one of the 512 points)
    assert!(reference.iter().all(|r| r.1.is_finite() && r.2.iter().all(|t| t.1.is_finite())));
    let again = temp("s2-again");
    train_stage(2, TrainConfig { loader_workers: 3, ..tiny2() }, &again, false).unwrap();
    assert_eq!(losses(&again), reference);
    let parts = temp("s2-parts");
    train_stage(2, TrainConfig { steps: 3, ..tiny2() }, &parts, false).unwrap();
    let resumed = train_stage(2, tiny2(), &parts, true).unwrap();
    assert_eq!((resumed.first_step, resumed.last_step), (3, 6));
    assert_eq!(losses(&parts), reference, "resumed = uninterrupted, from step 3 on");
    // a stage-1 run folder is not resumed as stage 2
    let text = train_stage(1, tiny2(), &parts, true).unwrap_err().to_string();
    assert!(text.contains("stage2") && text.contains("stage1"), "{text}");
    for dir in [whole, again, parts] {
        let _ = std::fs::remove_dir_all(dir);
    }
}

#[test]
fn pen_start_is_resolved_once_and_a_resume_with_more_steps_keeps_it() {
    let _device = common::device_lock();
    let dir = temp("s2-pen-start");
    let mut config = TrainConfig { steps: 4, ..tiny2() };
    config.stage2.pen_start = 0.75; // of 4 steps: step 3
    let first = train_stage(2, config.clone(), &dir, false).unwrap();
    assert_eq!(first.pen_start_step, Some(3));
    let recorded = |dir: &std::path::Path| -> serde_json::Value {
        serde_json::from_slice::<serde_json::Value>(&std::fs::read(dir.join("run.json")).unwrap()).unwrap()
            ["pen_start_step"]
            .clone()
    };
    assert_eq!(recorded(&dir), serde_json::json!(3));
    // resumed with three times the steps: 0.75 of 12 would be step 9; it stays at 3
    let resumed = train_stage(2, TrainConfig { steps: 12, ..config }, &dir, true).unwrap();
    assert_eq!((resumed.first_step, resumed.last_step), (4, 12));
    assert_eq!(resumed.pen_start_step, Some(3), "the resumed run's stage counts penetration from step 3");
    assert_eq!(recorded(&dir), serde_json::json!(3));
    let rows = losses(&dir);
    assert!(rows[..3].iter().all(|r| r.2[5].1 == 0.0), "no penetration before step 3");
    let _ = std::fs::remove_dir_all(dir);
}

#[test]
fn every_baseline_config_trains() {
    let _device = common::device_lock();
    let configs = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/configs");
    for name in ["stage2", "stage2_mdm", "stage2_cmap", "stage2_cemap", "stage2_cemap_star", "stage2_manidext"] {
        let mut config = TrainConfig::load(&configs.join(format!("{name}.toml"))).unwrap();
        // the file's stage-2 settings at a tiny size, a few steps, penetration included
        let small = tiny2();
        config.model = small.model.clone();
        config.batch_size = 2;
        config.validation_split = "test".into();
        config.validation_windows = 2;
        config.stage2.pen_start = 0.0;
        config.steps = 2;
        config.checkpoint_every = 2;
        config.validate_every = 2;
        let dir = temp(name);
        train_stage(2, config, &dir, false).unwrap_or_else(|e| panic!("{name}: {e}"));
        let rows = losses(&dir);
        assert_eq!(rows.len(), 2, "{name}");
        assert!(rows.iter().all(|r| r.1.is_finite()), "{name}: {rows:?}");
        let _ = std::fs::remove_dir_all(dir);
    }
}

/// With flex's `rayon` on, at sizes where it goes parallel: the input projections' GEMMs
/// (16 frames × 17 408 × 256 and 16 × 23 622 × 256 per sample, above flex's 192³ per
/// matrix) run on gemm's threads, and the gradient norm squares and sums gradients of 4.5 M
/// and 6.0 M elements, above the 4 Mi at which flex's own `sum()` would add its partials in
/// rayon's scheduling order (train::learn::reduce takes them). A 1-thread and a 2-thread
/// rayon pool give bitwise the same losses, gradient norms and weights, for both stages
/// (stage 2 with its penetration search from step 0, which runs on rayon too). Stage 1's
/// steps are split into two parts (of one and two windows), computed at once on two threads.
#[test]
fn one_and_two_rayon_threads_give_the_same_bits_where_flex_goes_parallel() {
    let _device = common::device_lock();
    for stage in [1u8, 2] {
        let mut config =
            TrainConfig { steps: 2, batch_size: 3, step_parts: 2, checkpoint_every: 2, validate_every: 2, ..tiny() };
        config.model.latent = 256;
        config.model.feed_forward = 64;
        config.stage2.pen_start = 0.0;
        let mut seen = Vec::new();
        for threads in [1, 2] {
            let dir = temp(&format!("rayon-{stage}-{threads}"));
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            pool.install(|| {
                assert_eq!(rayon::current_num_threads(), threads);
                train_stage(stage, config.clone(), &dir, false)
            })
            .unwrap();
            let metrics: Vec<(Row, f32)> = run::read_metrics(&dir.join("metrics.parquet"))
                .unwrap()
                .into_iter()
                .map(|m| ((m.step, m.loss, m.terms.clone(), m.validation_loss), m.gradient_norm))
                .collect();
            let weights = std::fs::read(dir.join("checkpoints/step-0000002/model.safetensors")).unwrap();
            seen.push((metrics, weights));
            let _ = std::fs::remove_dir_all(dir);
        }
        assert_eq!(seen[0].0.len(), 2);
        assert!(seen[0].0.iter().all(|(m, norm)| m.1.is_finite() && *norm > 0.0), "{:?}", seen[0].0);
        assert_eq!(seen[0].0, seen[1].0, "stage {stage}: metrics at one and two threads");
        assert!(seen[0].1 == seen[1].1, "stage {stage}: model.safetensors differs between one and two threads");
    }
}

/// A step split into fixed parts (`step_parts`) computes the whole batch's loss and
/// gradient: with dropout off (the only draw keyed by part), the same seed gives the same
/// losses, terms, gradient norms and validation losses (after the updates) as the step
/// computed whole, to float rounding. Three windows in two parts of one and two: the parts'
/// terms must be normalised by the whole batch's point and contact counts, not their own.
#[test]
fn a_step_split_into_parts_is_the_whole_batch_step() {
    let _device = common::device_lock();
    let mut config = TrainConfig { steps: 3, batch_size: 3, checkpoint_every: 3, validate_every: 3, ..tiny() };
    config.model.dropout = 0.0;
    let mut seen = Vec::new();
    for parts in [1, 2] {
        let dir = temp(&format!("parts-{parts}"));
        train(TrainConfig { step_parts: parts, ..config.clone() }, &dir, false).unwrap();
        seen.push(run::read_metrics(&dir.join("metrics.parquet")).unwrap());
        let _ = std::fs::remove_dir_all(dir);
    }
    let close = |a: f32, b: f32, what: &str| {
        assert!((a - b).abs() <= 1e-4 * a.abs().max(b.abs()).max(1e-3), "{what}: whole {a}, in parts {b}");
    };
    assert_eq!(seen[0].len(), 3);
    for (whole, split) in seen[0].iter().zip(&seen[1]) {
        close(whole.loss, split.loss, &format!("step {} loss", whole.step));
        close(whole.gradient_norm, split.gradient_norm, &format!("step {} gradient norm", whole.step));
        for ((name, a), (_, b)) in whole.terms.iter().zip(&split.terms) {
            close(*a, *b, &format!("step {} {name}", whole.step));
        }
        assert_eq!(whole.validation_loss.is_some(), split.validation_loss.is_some());
        if let (Some(a), Some(b)) = (whole.validation_loss, split.validation_loss) {
            close(a, b, "validation loss after the updates");
        }
    }
}

/// `timestep_power`: p = 1 is the uniform draw of before, bit for bit; p < 1 puts the share
/// 1 − 0.9^(1/p) of the steps at t ≥ 0.9 T; values outside (0, 1] are refused by name.
#[test]
fn the_timestep_power_skews_the_training_steps_as_documented() {
    use train::run::train_loop::training_step_t;
    let mut config = train::run::TrainConfig { diffusion_steps: 1000, ..Default::default() };
    let (mut a, mut b) = (train::data::counter_rng(&[7, 1]), train::data::counter_rng(&[7, 1]));
    for _ in 0..1000 {
        assert_eq!(training_step_t(&mut a, &config), train::data::uniform(&mut b, 999));
    }
    for p in [0.5, 0.1] {
        config.timestep_power = p;
        let mut rng = train::data::counter_rng(&[7, 2]);
        let draws: Vec<usize> = (0..20_000).map(|_| training_step_t(&mut rng, &config)).collect();
        assert!(draws.iter().all(|&t| t < 1000));
        let high = draws.iter().filter(|&&t| t >= 900).count() as f64 / draws.len() as f64;
        let expected = 1.0 - 0.9f64.powf(1.0 / p);
        assert!((high - expected).abs() < 0.015, "p = {p}: {high} of the steps at t ≥ 900, expected {expected}");
    }
    for bad in [0.0, -1.0, 1.5, f64::NAN] {
        config.timestep_power = bad;
        let err = config.validate().unwrap_err().to_string();
        assert!(err.contains("timestep_power"), "{err}");
    }
    config.timestep_power = 1.0;
    for bad in [0.0, -2.0, f64::INFINITY] {
        for key in ["noise_shift", "motion_scale"] {
            let mut c = config.clone();
            if key == "noise_shift" {
                c.noise_shift = bad
            } else {
                c.motion_scale = bad
            }
            let err = c.validate().unwrap_err().to_string();
            assert!(err.contains(key), "{err}");
        }
    }
}
