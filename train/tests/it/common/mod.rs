//! Helpers shared by the modules: one prep of the embedded sample (data/configs/check.toml)
//! per test process, tiny runs on it, and the lock on the device generator.

use pipeline::prep::config::PrepConfig;
use pipeline::prep::job::{self, RunOptions};
use std::cell::Cell;
use std::path::PathBuf;
use std::sync::{Mutex, MutexGuard, OnceLock};

/// Held while a test draws from the device generator or depends on what it draws: burn-flex
/// keeps one seeded generator per process (`Backend::seed`), and a training run seeds it and
/// then draws its initial weights from it, so a test drawing beside it would change those
/// weights. Every test that seeds, draws, trains, samples or opens a model (and the other
/// device tests of those modules) holds it for its whole length, as its first statement.
/// Re-entrant on one thread, so helpers that train (`runs`, `train_tiny`) take it again
/// inside a test that holds it. Take it on the test's own thread only, never inside a rayon
/// pool (`pool.install`): a worker thread would wait for the test thread that holds it.
pub struct DeviceLock {
    _guard: Option<MutexGuard<'static, ()>>,
}

thread_local! {
    static DEVICE_HELD: Cell<usize> = const { Cell::new(0) };
}

pub fn device_lock() -> DeviceLock {
    static DEVICE: Mutex<()> = Mutex::new(());
    let held = DEVICE_HELD.get();
    // a test that panicked while holding it poisoned it; the generator is still usable
    let guard = (held == 0).then(|| DEVICE.lock().unwrap_or_else(|e| e.into_inner()));
    DEVICE_HELD.set(held + 1);
    DeviceLock { _guard: guard }
}

impl Drop for DeviceLock {
    fn drop(&mut self) {
        DEVICE_HELD.set(DEVICE_HELD.get() - 1);
    }
}

pub fn prepared() -> PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir =
            std::env::temp_dir().join(format!("manidext-train-{}-{}", env!("CARGO_CRATE_NAME"), std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let config_path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/configs/check.toml");
        let mut config = PrepConfig::load(&config_path).unwrap();
        config.out = dir.clone();
        job::run(&config, &RunOptions::default(), &mut |_| {}).unwrap();
        dir
    })
    .clone()
}

/// One batch of loader windows of `length` frames reading `columns`: for each pick, the first
/// sequence whose id starts with the prefix, from the given frame.
pub fn windows_of(
    data: &std::sync::Arc<train::data::PrepData>,
    picks: &[(&str, usize)],
    length: usize,
    columns: &[&str],
) -> Vec<train::data::Window> {
    use train::data::{Loader, LoaderOptions, WindowRef};
    let refs: Vec<WindowRef> = picks
        .iter()
        .map(|(prefix, start)| WindowRef {
            sequence: data.sequences.iter().position(|s| s.id.starts_with(prefix)).unwrap(),
            start: *start,
        })
        .collect();
    let options = LoaderOptions { length, workers: 1, prefetch: 1, cache_bytes: 0 };
    let columns = columns.iter().map(|c| c.to_string()).collect();
    Loader::new(data.clone(), columns, vec![refs], &options).next().unwrap().unwrap().windows
}

pub fn tiny(window: usize) -> train::run::TrainConfig {
    let mut c = train::run::TrainConfig {
        steps: 2,
        batch_size: 2,
        windows_per_sequence: 1,
        window,
        ..train::run::TrainConfig::default()
    };
    c.validation_split = "test".into();
    c.checkpoint_every = 2;
    c.validate_every = 2;
    c.validation_windows = 1;
    c.sample_steps = 4;
    c.model.latent = 16;
    c.model.layers = 1;
    c.model.heads = 2;
    c.model.feed_forward = 32;
    c
}

/// Tiny stage-1 and stage-2 runs of 16-frame windows on the prepared sample.
pub fn runs() -> &'static (PathBuf, PathBuf) {
    static RUNS: OnceLock<(PathBuf, PathBuf)> = OnceLock::new();
    // taken before the once-cell: the thread that fills it holds the lock, so no thread
    // can hold the lock while it waits for the cell
    let _device = device_lock();
    RUNS.get_or_init(|| {
        let base =
            std::env::temp_dir().join(format!("manidext-runs-{}-{}", env!("CARGO_CRATE_NAME"), std::process::id()));
        let _ = std::fs::remove_dir_all(&base);
        let stop = std::sync::atomic::AtomicBool::new(false);
        let dirs = (base.join("stage1"), base.join("stage2"));
        for (stage, dir) in [(1, &dirs.0), (2, &dirs.1)] {
            let request = train::run::RunRequest {
                config: tiny(16),
                data: prepared(),
                run: dir.clone(),
                resume: false,
                device: train::learn::device::open("flex").unwrap().autodiff(),
                stop: &stop,
            };
            if stage == 1 {
                train::run::train_stage1(request, &mut |_| {}).unwrap();
            } else {
                train::run::train_stage2(request, &mut |_| {}).unwrap();
            }
        }
        dirs
    })
}

/// A tiny run (`tiny(16)`, 2 steps) of stage 1 or 2 on `data` into `run` (`resume`: on).
pub fn train_tiny(
    stage: u8,
    data: &std::path::Path,
    run: &std::path::Path,
    resume: bool,
) -> Result<(), train::run::RunError> {
    let _device = device_lock();
    let stop = std::sync::atomic::AtomicBool::new(false);
    let request = train::run::RunRequest {
        config: tiny(16),
        data: data.to_owned(),
        run: run.to_owned(),
        resume,
        device: train::learn::device::open("flex").unwrap().autodiff(),
        stop: &stop,
    };
    if stage == 1 {
        train::run::train_stage1(request, &mut |_| {}).map(|_| ())
    } else {
        train::run::train_stage2(request, &mut |_| {}).map(|_| ())
    }
}

/// A `sample --trajectory` file of a sequence's own object poses.
pub fn trajectory_of(input: &train::sample::SequenceInput) -> String {
    let (r, t, a) = (
        input.floats(schemas::tables::frames::OBJECT_ROTATION),
        input.floats(schemas::tables::frames::OBJECT_TRANSLATION),
        input.floats(schemas::tables::frames::ARTICULATION),
    );
    let mut text = format!("# {}\nobject = {}/{}\nfps = {}\n", input.id, input.dataset, input.object, input.fps);
    for f in 0..input.frames {
        let row: Vec<String> = r[f * 9..f * 9 + 9]
            .iter()
            .chain(&t[f * 3..f * 3 + 3])
            .chain(&a[f..f + 1])
            .map(|x| format!("{x:e}"))
            .collect();
        text.push_str(&row.join(" "));
        text.push('\n');
    }
    text
}

/// Writes into `dir`'s shard folder a generated shard whose one sample is the data's own
/// hands (and maps) of `input`; returns its manifest entry.
pub fn truth_shard(
    input: &train::sample::SequenceInput,
    dir: &std::path::Path,
) -> train::sample::generated::GeneratedSequence {
    use schemas::tables::frames;
    use train::sample::generated::{self, GeneratedSequence, Sample};
    let u16s = |name: &str| match &input.columns[name].1 {
        train::data::Values::U16(v) => v.clone(),
        _ => unreachable!("{name} is u16"),
    };
    let sample = Sample {
        sample: 0,
        seed: 0,
        hand: input.floats(frames::HAND).to_vec(),
        contact: input.floats(frames::CONTACT).to_vec(),
        nearest_vertex: u16s(frames::NEAREST_VERTEX),
        correspondence: u16s(frames::CORRESPONDENCE),
        correspondence_weight: input.floats(frames::CORRESPONDENCE_WEIGHT).to_vec(),
    };
    let name = generated::shard_name(&input.id);
    std::fs::create_dir_all(dir.join(generated::SHARDS)).unwrap();
    std::fs::write(
        dir.join(generated::SHARDS).join(&name),
        generated::shard_bytes(&input.frame_keys(), &[sample], "k").unwrap(),
    )
    .unwrap();
    GeneratedSequence {
        id: input.id.clone(),
        dataset: input.dataset.clone(),
        split: input.split.clone(),
        object: input.object.clone(),
        frames: input.frames,
        fps: input.fps,
        source: "data".into(),
        hand_template: input.hand_template.clone(),
        clip: input.clip.clone(),
        mesh: None,
        shard: format!("{}/{name}", generated::SHARDS),
        sha256: String::new(),
        samples: 1,
    }
}

/// A generated folder's manifest over `sequences` of `data`, its runs left blank.
pub fn generated_manifest(
    data: &train::data::PrepData,
    sequences: Vec<train::sample::generated::GeneratedSequence>,
    gt_contact: bool,
) -> train::sample::generated::GeneratedManifest {
    use train::sample::generated::{self, GeneratedManifest};
    let run = |stage: &str| generated::RunRef {
        dir: PathBuf::new(),
        stage: stage.into(),
        config_hash: String::new(),
        checkpoint_step: 0,
        model_sha256: String::new(),
        steps: 0,
        window: 0,
        overlap: 0,
    };
    GeneratedManifest {
        kind: "generated".into(),
        schema_version: schemas::SCHEMA_VERSION.into(),
        data: generated::DataRef {
            dir: data.dir.clone(),
            manifest_sha256: data.identity.manifest_sha256.clone(),
            embedding_hash: data.identity.embedding_hash.clone(),
        },
        stage1: run("stage1"),
        stage2: run("stage2"),
        samples: 1,
        seed: 0,
        gt_contact,
        update: Default::default(),
        sequences,
        speed: Default::default(),
    }
}

/// `../shared/data/<name>` (or `$MANIDEXT_REAL_DATA/<name>`) when present: real ARCTIC and MANO,
/// research-licensed, used where they are; None with a line saying the test is skipped.
pub fn real_data(name: &str) -> Option<std::path::PathBuf> {
    let base = std::env::var_os("MANIDEXT_REAL_DATA")
        .map(std::path::PathBuf::from)
        .unwrap_or_else(|| std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared/data"));
    let dir = base.join(name);
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!("skipped: no real data at {} (set MANIDEXT_REAL_DATA)", dir.display());
        None
    }
}
