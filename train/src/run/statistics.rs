//! The run's normalisation statistics (METHOD.md §6, Normalisation): taken over the train
//! split when a run starts, written to `norm_stats.json` before `run.json` names it with
//! its sha256, and part of the run's identity: a resume whose train split gives other
//! statistics (beyond [`RESUME_TOLERANCE`] of a σ), or whose file is not the one `run.json`
//! names, is refused; sampling loads the file after checking its hash.

use super::config::TrainConfig;
use super::stage::Stage;
use super::{Result, RunError, bad, io, sha256, write_atomic};
use crate::data::{Loader, LoaderOptions, PrepData, WindowRef};
use crate::learn::diffusion::Schedule;
use crate::learn::normalise::{Accumulator, Statistics};
use burn::tensor::Device;
use serde::{Deserialize, Serialize};
use std::path::Path;
use std::sync::Arc;

/// The statistics' file in a run folder.
pub const STATISTICS_FILE: &str = "norm_stats.json";

/// How far (a fraction of each σ) the statistics recomputed on resume may differ from the
/// stored ones: another backend's float rounding, never other data.
pub const RESUME_TOLERANCE: f64 = 1e-4;

/// What `run.json` records of the statistics.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct StatisticsRef {
    pub file: String,
    pub sha256: String,
}

/// The windows the statistics are taken over: each sequence of `chosen` cut from frame 0
/// into windows of `length` frames (the last one padded), in sequence order: every frame of
/// the split once.
pub fn statistics_windows(data: &PrepData, chosen: &[usize], length: usize) -> Vec<WindowRef> {
    chosen
        .iter()
        .flat_map(|&sequence| {
            (0..data.sequences[sequence].frames.max(1)).step_by(length).map(move |start| WindowRef { sequence, start })
        })
        .collect()
}

/// The statistics of stage `stage` over the train split of `config` (the stage is left
/// standardising with them).
pub fn compute<S: Stage>(
    stage: &mut S,
    data: &Arc<PrepData>,
    config: &TrainConfig,
    schedule: &Schedule,
    device: &Device,
) -> Result<Statistics> {
    let chosen = data.split(&config.train_split)?;
    let refs = statistics_windows(data, &chosen, config.window);
    let (target, condition) = stage.statistic_specs();
    let mut acc = Accumulator::new(target, condition);
    let columns: Vec<String> = S::COLUMNS.iter().map(|c| c.to_string()).collect();
    let options = LoaderOptions {
        length: config.window,
        workers: config.loader_workers,
        prefetch: config.prefetch,
        cache_bytes: config.cache_mb << 20,
    };
    let finish = |acc: &Accumulator| acc.finish(S::NAME, &config.train_split, chosen.len(), config.normalise);
    for (pass, &limit) in S::STATISTICS_PASSES.iter().enumerate() {
        // a pass over at most `limit` windows takes them evenly spread over the whole split
        let windows: Vec<WindowRef> = match limit {
            Some(n) if n < refs.len() => (0..n).map(|i| refs[i * refs.len() / n]).collect(),
            _ => refs.clone(),
        };
        let batches: Vec<Vec<WindowRef>> = windows.chunks(config.batch_size).map(|c| c.to_vec()).collect();
        let mut first = 0u64;
        for batch in Loader::new(data.clone(), columns.clone(), batches, &options) {
            let batch = batch?;
            stage.accumulate(pass, &mut acc, &batch.windows, data, schedule, first, device);
            first += batch.windows.len() as u64;
        }
        stage.set_statistics(&finish(&acc), device).map_err(RunError::Config)?;
    }
    Ok(finish(&acc))
}

/// The file's bytes (pretty JSON; the same statistics give the same bytes).
pub fn to_bytes(stats: &Statistics) -> Vec<u8> {
    serde_json::to_vec_pretty(stats).expect("statistics serialise")
}

/// Writes the statistics into `run` and returns what `run.json` records of them.
pub fn write(run: &Path, stats: &Statistics) -> Result<StatisticsRef> {
    let bytes = to_bytes(stats);
    write_atomic(&run.join(STATISTICS_FILE), &bytes)?;
    Ok(StatisticsRef { file: STATISTICS_FILE.into(), sha256: sha256(&bytes) })
}

/// Reads the statistics `run.json` names, refused when the file's sha256 is not the one
/// recorded (or the run has none).
pub fn read(run: &Path, reference: Option<&StatisticsRef>) -> Result<Statistics> {
    let reference = reference.ok_or_else(|| {
        bad(
            &run.join(super::RUN_JSON),
            "names no normalisation statistics (a run made before they were kept): train it again",
        )
    })?;
    let path = run.join(&reference.file);
    let bytes = std::fs::read(&path).map_err(io(&path))?;
    let hash = sha256(&bytes);
    if hash != reference.sha256 {
        return Err(bad(
            &path,
            format!(
                "sha256 {hash}, but run.json names statistics with sha256 {}: the run's statistics were changed; \
                 use another --run",
                reference.sha256
            ),
        ));
    }
    serde_json::from_slice(&bytes).map_err(|e| bad(&path, e.to_string()))
}

/// A resume's check: the statistics the data gives now against the stored ones.
pub fn check_same(run: &Path, stored: &Statistics, now: &Statistics) -> Result<()> {
    match stored.difference(now, RESUME_TOLERANCE) {
        None => Ok(()),
        Some(what) => Err(bad(
            &run.join(STATISTICS_FILE),
            format!(
                "the run was started with other normalisation statistics than the train split gives now ({what}); \
                 use another --run"
            ),
        )),
    }
}
