//! The golden output behind `python/check_torch_golden.py`, the check that
//! `python/manidext_torch.py` loads a run's weights into PyTorch as burn computes them.
//!
//! `python/golden/stage{1,2}/` holds tiny runs (run.json and one checkpoint's state.json and
//! model.safetensors; burn's .bpk files are left out) and `golden.safetensors`: burn's output
//! for a fixed input (a formula both sides compute, below), and burn's sinusoid table. This
//! test checks that burn, loading the committed model.safetensors, still gives that output
//! (within 1e-5: flex's SIMD kernels differ in the last bits between CPU models), so the
//! PyTorch check compares against burn of today. Regenerate (new runs, new golden) with
//! `MANIDEXT_WRITE_GOLDEN=1 cargo test --release --workspace torch_golden`.

use crate::common;

use burn::module::Module;
use burn::nn::generate_sinusoids;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::{Bool, Device, Tensor, TensorData};
use safetensors::{Dtype, SafeTensors, tensor::TensorView};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use train::run::{self, RunRequest};

/// The fixed input: batch 2, 3 frames, the second sample's last frame padded.
const FRAMES: usize = 3;
const VALID: [usize; 2] = [3, 2];
const STEPS: [usize; 2] = [3, 977];
/// Every `STRIDE`-th value of the flattened output is kept (stage 1's output is 104k wide).
const STRIDE: usize = 7;

/// x_t[i] = sin(0.37 i + 0.1) and condition[i] = 0.5 cos(0.11 i + 0.3) over the flattened
/// `[2, 3, width]` tensors, in f64 and rounded to f32.
fn x_t(width: usize) -> Vec<f32> {
    (0..2 * FRAMES * width).map(|i| (0.37 * i as f64 + 0.1).sin() as f32).collect()
}
fn condition(width: usize) -> Vec<f32> {
    (0..2 * FRAMES * width).map(|i| (0.5 * (0.11 * i as f64 + 0.3).cos()) as f32).collect()
}

fn golden() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../python/golden")
}

fn checkpoint(run: &Path) -> PathBuf {
    let root = run.join("checkpoints");
    let mut steps: Vec<PathBuf> = std::fs::read_dir(&root).unwrap().map(|e| e.unwrap().path()).collect();
    steps.sort();
    steps.pop().unwrap_or_else(|| panic!("{} has no checkpoint", root.display()))
}

/// burn's output for the fixed input and its sinusoid table, from the run's
/// model.safetensors.
fn forward(run: &Path) -> (Vec<f32>, Vec<f32>, [usize; 3]) {
    let record = run::read_record(run).unwrap();
    let bytes = std::fs::read(checkpoint(run).join("model.safetensors")).unwrap();
    let tensors = SafeTensors::deserialize(&bytes).unwrap();
    let rows = |name: &str| tensors.tensor(name).unwrap().shape()[0];
    let (input, condition_width) = (rows("input.weight"), rows("condition_in.weight"));
    let device = Device::flex();
    let config = record.config.denoiser(input, condition_width);
    let mut model = config.init(&device).unwrap();
    model.load_from(&mut SafetensorsStore::from_bytes(Some(bytes.clone()))).unwrap();
    let model = model.valid();
    let x = Tensor::<3>::from_data(TensorData::new(x_t(input), [2, FRAMES, input]), &device);
    let c = Tensor::<3>::from_data(TensorData::new(condition(condition_width), [2, FRAMES, condition_width]), &device);
    let valid: Vec<bool> = VALID.iter().flat_map(|&v| (0..FRAMES).map(move |f| f < v)).collect();
    let valid = Tensor::<2, Bool>::from_data(TensorData::new(valid, [2, FRAMES]), &device);
    let out = model.forward(x, &STEPS, c, valid).into_data().try_to_vec::<f32>().unwrap();
    let table =
        generate_sinusoids(config.positions, config.latent, 10_000, &device).into_data().try_to_vec::<f32>().unwrap();
    (out.into_iter().step_by(STRIDE).collect(), table, [input, condition_width, config.latent])
}

fn f32_view(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

fn write_golden(stage: u8) {
    let dir = golden().join(format!("stage{stage}"));
    let scratch = std::env::temp_dir().join(format!("manidext-golden-{stage}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&scratch);
    let mut config = common::tiny(16);
    config.steps = 1;
    config.checkpoint_every = 1;
    config.validate_every = 1;
    config.model.latent = 4;
    config.model.layers = 2;
    config.model.heads = 2;
    config.model.feed_forward = 8;
    let stop = AtomicBool::new(false);
    let request = RunRequest {
        config,
        data: common::prepared(),
        run: scratch.clone(),
        resume: false,
        device: Device::flex().autodiff(),
        stop: &stop,
    };
    if stage == 1 { run::train_stage1(request, &mut |_| {}) } else { run::train_stage2(request, &mut |_| {}) }.unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    let step = checkpoint(&scratch);
    let kept = dir.join("checkpoints").join(step.file_name().unwrap());
    std::fs::create_dir_all(&kept).unwrap();
    std::fs::copy(scratch.join("run.json"), dir.join("run.json")).unwrap();
    for file in ["state.json", "model.safetensors"] {
        std::fs::copy(step.join(file), kept.join(file)).unwrap();
    }
    let (out, table, [input, condition_width, latent]) = forward(&dir);
    let (out_bytes, table_bytes) = (f32_view(&out), f32_view(&table));
    let tensors = vec![
        ("output", TensorView::new(Dtype::F32, vec![out.len()], &out_bytes).unwrap()),
        ("sinusoids", TensorView::new(Dtype::F32, vec![table.len() / latent, latent], &table_bytes).unwrap()),
    ];
    let metadata: HashMap<String, String> = [
        ("input", input.to_string()),
        ("condition", condition_width.to_string()),
        ("frames", FRAMES.to_string()),
        ("valid", format!("{},{}", VALID[0], VALID[1])),
        ("t", format!("{},{}", STEPS[0], STEPS[1])),
        ("stride", STRIDE.to_string()),
        ("x_t", "sin(0.37 i + 0.1), i over the flattened [2, frames, input], f64 rounded to f32".into()),
        ("condition_values", "0.5 cos(0.11 i + 0.3), i over the flattened [2, frames, condition]".into()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_owned(), v))
    .collect();
    let bytes = safetensors::serialize(tensors, Some(metadata)).unwrap();
    std::fs::write(dir.join("golden.safetensors"), bytes).unwrap();
    let _ = std::fs::remove_dir_all(&scratch);
}

#[test]
fn burn_still_gives_the_committed_golden_output() {
    let _device = common::device_lock();
    for stage in [1u8, 2] {
        if std::env::var_os("MANIDEXT_WRITE_GOLDEN").is_some() {
            write_golden(stage);
        }
        let dir = golden().join(format!("stage{stage}"));
        let bytes = std::fs::read(dir.join("golden.safetensors")).unwrap();
        let golden = SafeTensors::deserialize(&bytes).unwrap();
        let floats = |name: &str| -> Vec<f32> {
            golden
                .tensor(name)
                .unwrap()
                .data()
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
                .collect()
        };
        let (out, table, _) = forward(&dir);
        let (want, want_table) = (floats("output"), floats("sinusoids"));
        assert_eq!(out.len(), want.len(), "stage {stage}: output length");
        assert_eq!(table, want_table, "stage {stage}: burn's sinusoid table");
        let worst = out.iter().zip(&want).map(|(a, b)| (a - b).abs() / b.abs().max(1.0)).fold(0.0f32, f32::max);
        assert!(worst <= 1e-5, "stage {stage}: burn's output moved from the golden by {worst:e}");
        // not an empty check: the output varies with the input and the padded frame
        let spread = want.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        assert!(spread > 1e-3, "stage {stage}: {spread}");
    }
}

#[test]
fn the_fixed_input_is_the_documented_formula() {
    // the formula python/check_torch_golden.py computes: two values by hand
    assert_eq!(x_t(1)[1], (0.47f64).sin() as f32);
    assert_eq!(condition(1)[2], (0.5 * (0.52f64).cos()) as f32);
}
