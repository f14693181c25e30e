//! The run folder: `run.json` (what the run is), checkpoints written through a `.tmp`
//! folder and renamed, pruned to the last K and the best, checked file by file on load, and
//! a trained run opened for sampling.

use super::config::TrainConfig;
use super::metrics::{MetricRow, write_metrics};
use super::stage::Stage;
use super::{CHECKPOINTS, METRICS, RUN_JSON, Result, RunError, bad, io, sha256, write_atomic};
use crate::data::{DataIdentity, PrepData};
use crate::learn::model::Denoiser;
use burn::module::Module;
use burn::store::{BurnpackStore, ModuleSnapshot, SafetensorsStore};
use burn::tensor::{Bytes, Device};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// `run.json`: what the run is.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunRecord {
    pub stage: String,
    pub config: TrainConfig,
    pub config_hash: String,
    pub data: DataIdentity,
    pub seed: u64,
    /// Stage 2: the step from which the penetration term counts, resolved from `pen_start`
    /// and the steps of the run's first start, so that a resume with more `--steps` keeps
    /// it (absent in stage-1 runs and in runs recorded before it was written down).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pen_start_step: Option<u64>,
    /// The normalisation statistics of the train split: the file in the run folder and its
    /// sha256 (absent in runs recorded before they were kept, which are refused).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub statistics: Option<super::statistics::StatisticsRef>,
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
    /// sha256 of the normalisation statistics the weights were trained with (`run.json`'s
    /// `statistics`): a checkpoint is loaded only beside those.
    #[serde(default)]
    pub statistics_sha256: Option<String>,
    /// File name → sha256: a checkpoint whose files do not match is refused.
    pub files: Vec<(String, String)>,
}

pub(super) fn checkpoint_name(step: u64) -> String {
    format!("step-{step:07}")
}

/// Writes `checkpoints/step-NNNNNNN/` through a `.tmp` folder, and `metrics.parquet`.
#[allow(clippy::too_many_arguments)]
pub(super) fn save_checkpoint(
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
    let safetensor_bytes =
        canonical_safetensors(&safetensor_bytes).map_err(|e| bad(&tmp, format!("model.safetensors: {e}")))?;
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
        statistics_sha256: record.statistics.as_ref().map(|s| s.sha256.clone()),
        files,
    };
    write_atomic(&tmp.join("state.json"), &serde_json::to_vec_pretty(&state).expect("state serialises"))?;
    let _ = std::fs::remove_dir_all(&final_dir);
    std::fs::rename(&tmp, &final_dir).map_err(io(&final_dir))?;
    write_metrics(&run.join(METRICS), metrics)?;
    Ok(final_dir)
}

/// A safetensors file with its JSON header written in one order: burn fills
/// `__metadata__` from a `HashMap`, so the same weights came out as different bytes in
/// different processes. The header's keys are sorted (tensor entries keep their offsets, so
/// the data section is untouched) and padded with spaces to a multiple of 8 bytes, as the
/// safetensors crate writes it. Same weights, same bytes: `model.safetensors`'s sha256 is
/// the checkpoint's [`TrainedRun::model_sha256`].
pub fn canonical_safetensors(bytes: &[u8]) -> std::result::Result<Vec<u8>, String> {
    use std::collections::BTreeMap;
    let n = bytes.get(..8).map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes"))).ok_or("no header length")?;
    let end = usize::try_from(n)
        .ok()
        .and_then(|n| n.checked_add(8))
        .filter(|&e| e <= bytes.len())
        .ok_or("header length past the end")?;
    let mut header: BTreeMap<String, serde_json::Value> =
        serde_json::from_slice(&bytes[8..end]).map_err(|e| format!("header: {e}"))?;
    if let Some(metadata) = header.get_mut("__metadata__") {
        let sorted: BTreeMap<String, serde_json::Value> =
            serde_json::from_value(metadata.take()).map_err(|e| format!("__metadata__: {e}"))?;
        *metadata = serde_json::to_value(sorted).expect("a map of JSON values serialises");
    }
    let mut text = serde_json::to_vec(&header).expect("a map of JSON values serialises");
    text.resize(text.len().div_ceil(8) * 8, b' ');
    let mut out = Vec::with_capacity(8 + text.len() + bytes.len() - end);
    out.extend_from_slice(&(text.len() as u64).to_le_bytes());
    out.extend_from_slice(&text);
    out.extend_from_slice(&bytes[end..]);
    Ok(out)
}

/// Every complete checkpoint (a `state.json` that parses), by step.
pub(super) fn all_checkpoints(run: &Path) -> Result<Vec<(PathBuf, CheckpointState)>> {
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

pub(super) fn newest_checkpoint(run: &Path) -> Result<Option<PathBuf>> {
    Ok(all_checkpoints(run)?.pop().map(|(p, _)| p))
}

/// Keeps the newest `keep` checkpoints and the best by validation loss.
pub(super) fn prune(run: &Path, keep: usize, best: Option<f64>) -> Result<()> {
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
pub(super) fn load_checkpoint(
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
    let statistics = record.statistics.as_ref().map(|s| &s.sha256);
    if state.statistics_sha256.is_none() {
        return Err(bad(
            &state_path,
            "the checkpoint names no normalisation statistics (written before checkpoints were bound to them): \
             train the run again",
        ));
    }
    if state.statistics_sha256.as_ref() != statistics {
        return Err(bad(
            &state_path,
            format!(
                "the checkpoint was trained with normalisation statistics of sha256 {}, but run.json names {}",
                state.statistics_sha256.as_deref().unwrap_or("(none)"),
                statistics.map_or("(none)", |s| s.as_str())
            ),
        ));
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
    /// sha256 of the checkpoint's `model.safetensors`: the weights, the same for the same
    /// weights in every process ([`canonical_safetensors`]; `model.bpk` also holds burn's
    /// parameter ids, which are drawn at random per process).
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
    let mut stage = S::open(data, &record.config, &inner)?;
    let stats = super::statistics::read(dir, record.statistics.as_ref())?;
    stage.set_statistics(&stats, &inner).map_err(|e| bad(&dir.join(super::statistics::STATISTICS_FILE), e))?;
    let (input, condition) = stage.widths();
    let model = record.config.denoiser(input, condition).init(device).map_err(RunError::Config)?;
    let (state, model, _) = load_checkpoint(&checkpoint, &record, model)?;
    let model_sha256 =
        state.files.iter().find(|(n, _)| n == "model.safetensors").map(|(_, h)| h.clone()).unwrap_or_default();
    Ok((
        TrainedRun { dir: dir.to_owned(), record, checkpoint, step: state.step, model_sha256, model: model.valid() },
        stage,
    ))
}

#[cfg(test)]
mod tests {
    use super::canonical_safetensors;

    fn file(header: &str, data: &[u8]) -> Vec<u8> {
        let mut out = (header.len() as u64).to_le_bytes().to_vec();
        out.extend_from_slice(header.as_bytes());
        out.extend_from_slice(data);
        out
    }

    #[test]
    fn the_same_header_in_any_key_order_gives_the_same_bytes() {
        let data = [1u8, 2, 3, 4, 5, 6, 7, 8];
        let tensor = r#""w":{"dtype":"F32","shape":[2],"data_offsets":[0,8]}"#;
        let a = file(
            &format!(r#"{{"__metadata__":{{"format":"safetensors","version":"0.22.1","producer":"burn"}},{tensor}}}"#),
            &data,
        );
        let b = file(
            &format!(r#"{{{tensor},"__metadata__":{{"producer":"burn","format":"safetensors","version":"0.22.1"}}}}"#),
            &data,
        );
        assert_ne!(a, b);
        let (ca, cb) = (canonical_safetensors(&a).unwrap(), canonical_safetensors(&b).unwrap());
        assert_eq!(ca, cb);
        // the header is padded to 8 bytes and still says where the data is
        let n = u64::from_le_bytes(ca[..8].try_into().unwrap()) as usize;
        assert_eq!(n % 8, 0);
        assert_eq!(&ca[8 + n..], &data);
        let header: serde_json::Value = serde_json::from_slice(&ca[8..8 + n]).unwrap();
        assert_eq!(header["w"]["data_offsets"], serde_json::json!([0, 8]));
        assert_eq!(header["__metadata__"]["producer"], "burn");
        // a canonical file is its own canonical form
        assert_eq!(canonical_safetensors(&ca).unwrap(), ca);
    }

    #[test]
    fn a_damaged_header_is_an_error() {
        assert!(canonical_safetensors(b"\x01").is_err());
        assert!(canonical_safetensors(&file("{not json", b"")).is_err());
        let mut long = file("{}", b"");
        long[..8].copy_from_slice(&u64::MAX.to_le_bytes());
        assert!(canonical_safetensors(&long).is_err());
    }
}
