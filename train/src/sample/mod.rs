//! Inference: `sample/` may import [`crate::run`] (to open a trained run), [`crate::learn`],
//! [`crate::data`], `pipeline` and `schemas`; metrics and viewing read what it writes.
//! This file holds the inputs and [`generate`], the loop over sequences; [`sampler`] the
//! two-stage [`Sampler`] with its windows and stitching; [`generated`] the folder it writes
//! (and `eval`, `view` and `sql` read); [`trajectory`] the trajectory files it also takes.
//!
//! Two-stage inference (paper §5.1; METHOD.md §6, Sampling): from an object trajectory
//! (ψ per frame), stage 1 samples the contact and embedding maps (C, E_map), METHOD.md §4
//! derives the correspondences j*, w from them, and stage 2 samples both hands with the
//! residual `w_i (h_i(z_t) − o_{j*(i)})` recomputed from the current noisy hands at every
//! denoising step. Nothing of the ground truth's hands or contact enters unless asked
//! (`gt_contact`: stage 2 takes the data's own C and E_map, the setting of V-MPVPE).
//!
//! **Long sequences** are generated in windows of the stage's L frames; consecutive
//! windows share `overlap` frames (default L/4; the last window is aligned to the end and
//! may share more). A window is sampled with the frames it shares with the previous one
//! *inpainted*: at every denoising step k those frames of x_k are replaced by the previous
//! window's result noised to step k (`q_sample`), so the new frames are generated seeing
//! them (the diffusion runs on standardised values, as in training: the stitched frames are
//! standardised before they are noised, and each window's result is denormalised before
//! it is stitched). The window's own values then take over along a linear crossfade over the shared
//! frames (weight (f+1)/(known+1) on the new window at shared frame f), so the stitched
//! sequence moves from the previous window's values to the new one's without a jump at
//! either end of the overlap. Both stages stitch this way (stage 1 its maps, stage 2 the
//! 6D and translation values; a crossfaded 6D is decoded by Gram–Schmidt as any other).
//!
//! **Randomness**: sample k of a sequence has seed `seed + k`; its noise at (stage, window,
//! step) comes from the device generator seeded with a counter hash of (that seed, the
//! sequence id, stage, window, step, purpose), drawn one sample at a time, so a sample does
//! not depend on what is drawn beside it: the same bits with other samples or other
//! sequences in the batch (every product runs on at least 65 rows,
//! [`crate::learn::encoder::linear_rows`]).
//!
//! **Batching**: [`generate`] runs the windows of `batch / samples` sequences through each
//! denoiser call together ([`Sampler::sample_many`], [`sampler::over_windows_many`]).

pub mod generated;
pub mod mesh;
pub mod sampler;
pub mod trajectory;

pub use sampler::{Predict, Sampler, denoise, ground_truth_maps, over_windows, stage2_inputs, stitch, window_plan};

use crate::data::{self, Columns, PrepData, Values, Window, WindowRef};
use crate::learn::stage2::{self};
use crate::run::{Result, RunError};
use schemas::tables::frames;
use schemas::{BPS_POINTS, HAND_VERTICES};
use std::collections::BTreeMap;
use std::path::Path;

const POINTS: usize = 2 * BPS_POINTS;
const V: usize = HAND_VERTICES;
const ABSENT: u16 = u16::MAX;

/// Sampling settings.
#[derive(Clone, Debug)]
pub struct SampleOptions {
    /// Respaced steps K of both stages; None: each run's `sample_steps`.
    pub steps: Option<usize>,
    pub samples: usize,
    /// Sample k is drawn with seed `seed + k`.
    pub seed: u64,
    /// Frames shared by consecutive windows; None: a quarter of each stage's window.
    pub overlap: Option<usize>,
    /// Stage 2 from the ground truth's C and E_map instead of stage 1's samples.
    pub gt_contact: bool,
    /// How each denoising step is drawn (both stages): DDPM's ancestral step or DDIM's.
    pub update: crate::learn::diffusion::Update,
    /// At most this many windows run through a denoiser call: the windows of several
    /// sequences (`batch / samples` of them) go together. The values do not depend on it.
    pub batch: usize,
}

/// [`SampleOptions::batch`]'s default.
pub const BATCH: usize = 32;

/// The most frames (× samples) [`generate`] samples in one group.
pub const GROUP_FRAMES: usize = 8192;

/// The columns an input sequence carries (every frame): stage 2's, and the object's pose.
pub fn input_columns() -> Vec<&'static str> {
    let mut columns = stage2::COLUMNS.to_vec();
    for c in [frames::ARTICULATION, frames::OBJECT_ROTATION, frames::OBJECT_TRANSLATION] {
        if !columns.contains(&c) {
            columns.push(c);
        }
    }
    columns
}

/// A sequence to generate hands for: its object trajectory as per-frame columns (ψ, the
/// BPS centre, the object's pose), the hands' shapes and presence, and (from the data) the
/// ground truth's columns, which only `gt_contact` reads.
#[derive(Clone, Debug)]
pub struct SequenceInput {
    pub id: String,
    pub dataset: String,
    pub split: String,
    pub object: String,
    pub fps: f64,
    pub frames: usize,
    /// `data`, or `trajectory:<file>`.
    pub source: String,
    /// [`input_columns`] → (width, values), `frames` rows each.
    pub columns: Columns,
    /// The dataset's BPS basis (512 × 3).
    pub basis: Vec<f32>,
    pub hand_template: [Option<String>; 2],
    pub templates: [Option<Vec<f32>>; 2],
    /// A clip of a data sequence (`clip`): which sequence, from which frame.
    pub clip: Option<Clip>,
    /// A trajectory file's own mesh, with what is open about its surface (empty: closed).
    pub mesh: Option<(mesh::OwnMesh, Vec<String>)>,
}

/// Where a clip's frames come from: frames `start..start + frames` of the data sequence
/// `sequence` (its id is `sequence@start`).
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Clip {
    pub sequence: String,
    pub start: usize,
}

/// The first frames of the clips of `length` frames, `stride` apart, that fit in a sequence
/// of `frames` (the paper's test protocol: 120 and 60; the frames past the last whole clip
/// are in no clip); a sequence shorter than `length` is one clip of all its frames, an empty
/// one none.
pub fn clip_starts(frames: usize, length: usize, stride: usize) -> Vec<usize> {
    if frames == 0 {
        return Vec::new();
    }
    if frames <= length {
        return vec![0];
    }
    (0..=(frames - length) / stride.max(1)).map(|k| k * stride.max(1)).collect()
}

/// `wanted` of `all` spread evenly (the first, then every `all / wanted`-th), in order; all of
/// them when there are no more than `wanted`.
pub fn spread<T: Clone>(all: &[T], wanted: usize) -> Vec<T> {
    if wanted == 0 || all.len() <= wanted {
        return all.to_vec();
    }
    (0..wanted).map(|k| all[k * all.len() / wanted].clone()).collect()
}

impl SequenceInput {
    /// Sequence `index` of the data.
    pub fn from_data(data: &PrepData, index: usize) -> Result<SequenceInput> {
        let entry = &data.sequences[index];
        let decoded = data::decode_sequence(entry, &input_columns())?;
        Ok(SequenceInput {
            id: entry.id.clone(),
            dataset: entry.dataset.clone(),
            split: entry.split.clone(),
            object: entry.object.clone(),
            fps: entry.fps,
            frames: decoded.frames,
            source: "data".into(),
            columns: decoded.columns,
            basis: data.bases[&entry.dataset].clone(),
            hand_template: entry.hand_template.clone(),
            templates: [0, 1].map(|h| entry.hand_template[h].as_ref().map(|id| data.templates[id].clone())),
            clip: None,
            mesh: None,
        })
    }

    /// Frames `start..start + length` (cut at the end) of this whole sequence as a sequence of
    /// its own, `id@start`, that remembers where it came from.
    pub fn clip(&self, start: usize, length: usize) -> SequenceInput {
        assert!(self.clip.is_none(), "a clip of a clip");
        let start = start.min(self.frames);
        let frames = self.frames.saturating_sub(start).min(length);
        let columns = self
            .columns
            .iter()
            .map(|(name, (width, values))| (name.clone(), (*width, values.window(*width, start, frames, frames))))
            .collect();
        SequenceInput {
            id: format!("{}@{start}", self.id),
            frames,
            columns,
            clip: Some(Clip { sequence: self.id.clone(), start }),
            ..self.clone()
        }
    }

    /// The data's ground truth for a generated sequence that came from the data (a whole
    /// sequence or a clip of one); None for a trajectory file's.
    pub fn truth_of(
        data: &PrepData,
        sequence: &crate::sample::generated::GeneratedSequence,
    ) -> Result<Option<SequenceInput>> {
        if sequence.source != "data" {
            return Ok(None);
        }
        let id = sequence.clip.as_ref().map_or(&sequence.id, |c| &c.sequence);
        let index = data
            .sequences
            .iter()
            .position(|s| &s.id == id)
            .ok_or_else(|| RunError::Config(format!("{id} is not in {}", data.dir.display())))?;
        let whole = SequenceInput::from_data(data, index)?;
        let input = match &sequence.clip {
            Some(c) => whole.clip(c.start, sequence.frames),
            None => whole,
        };
        if input.frames != sequence.frames {
            return Err(RunError::Config(format!(
                "{} has {} frames generated but {} in {}",
                sequence.id,
                sequence.frames,
                input.frames,
                data.dir.display()
            )));
        }
        Ok(Some(input))
    }

    pub fn floats(&self, name: &str) -> &[f32] {
        match &self.columns[name].1 {
            Values::F32(v) => v,
            _ => panic!("{name} is f32"),
        }
    }

    /// What a generated shard's rows carry of this input (keys, object pose, shapes).
    pub fn frame_keys(&self) -> generated::FrameKeys<'_> {
        generated::FrameKeys {
            id: &self.id,
            dataset: &self.dataset,
            split: &self.split,
            object: &self.object,
            frames: self.frames,
            articulation: self.floats(frames::ARTICULATION),
            rotation: self.floats(frames::OBJECT_ROTATION),
            translation: self.floats(frames::OBJECT_TRANSLATION),
            betas: self.floats(frames::BETAS),
            present: self.present(),
        }
    }

    pub fn present(&self) -> &[bool] {
        match &self.columns[frames::HAND_PRESENT].1 {
            Values::Bool(v) => v,
            _ => panic!("hand_present is bool"),
        }
    }

    /// `length` frames from `start` as a loader window (zero-padded past the end), with
    /// `replace`'s columns instead of the input's.
    pub fn window(&self, start: usize, length: usize, replace: &Columns) -> Window {
        let valid = self.frames.saturating_sub(start).min(length);
        let columns = self
            .columns
            .iter()
            .map(|(name, (width, values))| {
                let (width, values) = replace.get(name).map_or((*width, values), |(w, v)| (*w, v));
                (name.clone(), (width, values.window(width, start, valid, length)))
            })
            .collect();
        Window { at: WindowRef { sequence: 0, start }, valid: (0..length).map(|l| l < valid).collect(), columns }
    }
}

/// Edit distance (Levenshtein) of two strings, by characters.
pub fn edit_distance(a: &str, b: &str) -> usize {
    let (a, b): (Vec<char>, Vec<char>) = (a.chars().collect(), b.chars().collect());
    let mut row: Vec<usize> = (0..=b.len()).collect();
    for (i, ca) in a.iter().enumerate() {
        let mut diagonal = row[0];
        row[0] = i + 1;
        for (j, cb) in b.iter().enumerate() {
            let above = row[j + 1];
            row[j + 1] = (diagonal + usize::from(ca != cb)).min(row[j] + 1).min(above + 1);
            diagonal = above;
        }
    }
    row[b.len()]
}

/// Up to five of `have` nearest `wanted` (those containing it first, then by edit distance).
pub fn near_matches<'a>(wanted: &str, have: impl Iterator<Item = &'a str>) -> Vec<&'a str> {
    let mut scored: Vec<(usize, &str)> =
        have.map(|h| (if h.contains(wanted) { 0 } else { 1 + edit_distance(wanted, h) }, h)).collect();
    scored.sort();
    scored.into_iter().take(5).map(|(_, h)| h).collect()
}

/// The data sequences asked for: `ids` (each must exist; an unknown one is an error
/// listing near matches), else every sequence of `split`.
pub fn choose(data: &PrepData, ids: &[String], split: &str) -> Result<Vec<usize>> {
    if ids.is_empty() {
        return Ok(data.split(split)?);
    }
    ids.iter()
        .map(|id| {
            data.sequences.iter().position(|s| &s.id == id).ok_or_else(|| {
                let near = near_matches(id, data.sequences.iter().map(|s| s.id.as_str()));
                RunError::Config(format!(
                    "no sequence {id:?} in {}; near matches: {}",
                    data.dir.display(),
                    near.join(", ")
                ))
            })
        })
        .collect()
}

/// What `generate` writes, per sequence, as it goes.
pub enum SampleProgress<'a> {
    Sequence { index: usize, total: usize, id: &'a str, frames: usize, kept: bool, seconds: [f64; 3] },
}

/// Samples every input into `out` (see [`crate::sample::generated`]): one shard per sequence,
/// written atomically as soon as it is done, then `generated.json`. A shard already
/// there with the same key (the same runs, data, options and input) is kept, so an
/// interrupted call resumes with what is missing.
pub fn generate(
    sampler: &Sampler,
    data: &PrepData,
    inputs: &[SequenceInput],
    out: &Path,
    progress: &mut dyn FnMut(SampleProgress<'_>),
) -> Result<crate::sample::generated::GeneratedManifest> {
    use crate::sample::generated::{self as g, GeneratedManifest, GeneratedSequence};
    use sha2::{Digest, Sha256};
    let hex = |b: &[u8]| b.iter().map(|x| format!("{x:02x}")).collect::<String>();
    let io = |p: &Path| {
        let p = p.to_owned();
        move |e: std::io::Error| RunError::Bad { path: p.clone(), message: e.to_string() }
    };
    let shards = out.join(g::SHARDS);
    std::fs::create_dir_all(&shards).map_err(io(&shards))?;
    let [stage1, stage2] = sampler.run_refs();
    let options = &sampler.options;
    let mut sequences = Vec::new();
    let mut speed = g::Speed { device: format!("{:?}", sampler.device), ..Default::default() };
    // everything each shard's rows depend on, and whether it is there already
    let keys: Vec<String> = inputs
        .iter()
        .map(|input| {
            let mut key = Sha256::new();
            for part in
                [&stage1.model_sha256, &stage2.model_sha256, &data.identity.manifest_sha256, &input.id, &input.source]
            {
                key.update(part.as_bytes());
                key.update([0]);
            }
            key.update(
                format!(
                    "{:?} {:?} {} {} {} {} {}",
                    stage1,
                    stage2,
                    options.samples,
                    options.seed,
                    options.gt_contact,
                    input.frames,
                    g::META_KEY
                )
                .as_bytes(),
            );
            if options.update != crate::learn::diffusion::Update::Ddpm {
                // (DDPM's keys stay those of the folders made before there was a choice)
                key.update(format!("update {:?}", options.update).as_bytes());
            }
            for (name, (_, values)) in &input.columns {
                key.update(name.as_bytes());
                match values {
                    Values::F32(v) => v.iter().for_each(|x| key.update(x.to_le_bytes())),
                    Values::U16(v) => v.iter().for_each(|x| key.update(x.to_le_bytes())),
                    Values::Bool(v) => v.iter().for_each(|x| key.update([u8::from(*x)])),
                }
            }
            hex(&key.finalize())
        })
        .collect();
    let paths: Vec<std::path::PathBuf> = inputs.iter().map(|i| shards.join(g::shard_name(&i.id))).collect();
    let kept: Vec<bool> =
        paths.iter().zip(&keys).map(|(p, k)| g::shard_key(p).as_deref() == Some(k.as_str())).collect();
    // the sequences still to sample, in groups of consecutive ones that run together: at
    // most `batch` windows a denoiser call (each sequence gives `samples` a round), and at
    // most GROUP_FRAMES frames × samples held at once (stage 1's maps of a frame are
    // 1024 (1 + d) floats; a group's shards are written when it is done)
    let per_call = (options.batch / options.samples.max(1)).max(1);
    let mut index = 0;
    while index < inputs.len() {
        let mut group = Vec::new();
        let mut held = 0usize;
        let mut next = index;
        while next < inputs.len() && (kept[next] || group.len() < per_call) {
            if !kept[next] {
                let frames = inputs[next].frames * options.samples;
                if !group.is_empty() && held + frames > GROUP_FRAMES {
                    break;
                }
                held += frames;
                group.push(next);
            }
            next += 1;
            if group.len() == per_call {
                break;
            }
        }
        let members: Vec<&SequenceInput> = group.iter().map(|&i| &inputs[i]).collect();
        let mut drawn: BTreeMap<usize, [f64; 3]> = BTreeMap::new();
        if !members.is_empty() {
            for (&i, (samples, s)) in group.iter().zip(sampler.sample_many(&members)?) {
                let input = &inputs[i];
                speed.frames += (input.frames * samples.len()) as u64;
                speed.stage1_seconds += s[0];
                speed.maps_seconds += s[1];
                speed.stage2_seconds += s[2];
                let bytes = g::shard_bytes(&input.frame_keys(), &samples, &keys[i])?;
                pipeline::store::write_atomic(&paths[i], &bytes)
                    .map_err(|e| RunError::Bad { path: paths[i].clone(), message: e.to_string() })?;
                drawn.insert(i, s);
            }
        }
        for (index, input) in inputs.iter().enumerate().take(next).skip(index) {
            let (path, name) = (&paths[index], g::shard_name(&input.id));
            let seconds = drawn.get(&index).copied().unwrap_or([0.0; 3]);
            let kept = !drawn.contains_key(&index);
            let bytes = std::fs::read(path).map_err(io(path))?;
            let mesh = match &input.mesh {
                Some((own, problems)) => Some(mesh::record(out, own, problems)?),
                None => None,
            };
            sequences.push(GeneratedSequence {
                id: input.id.clone(),
                dataset: input.dataset.clone(),
                split: input.split.clone(),
                object: input.object.clone(),
                frames: input.frames,
                fps: input.fps,
                source: input.source.clone(),
                hand_template: input.hand_template.clone(),
                clip: input.clip.clone(),
                mesh,
                shard: format!("{}/{name}", g::SHARDS),
                sha256: hex(&Sha256::digest(&bytes)),
                samples: options.samples,
            });
            progress(SampleProgress::Sequence {
                index,
                total: inputs.len(),
                id: &input.id,
                frames: input.frames,
                kept,
                seconds,
            });
        }
        index = next;
    }
    let manifest = GeneratedManifest {
        kind: "generated".into(),
        schema_version: schemas::SCHEMA_VERSION.into(),
        data: g::DataRef {
            dir: if pipeline::store::is_remote(&data.dir) {
                data.dir.clone()
            } else {
                std::path::absolute(&data.dir).unwrap_or_else(|_| data.dir.clone())
            },
            manifest_sha256: data.identity.manifest_sha256.clone(),
            embedding_hash: data.identity.embedding_hash.clone(),
        },
        stage1,
        stage2,
        samples: options.samples,
        seed: options.seed,
        gt_contact: options.gt_contact,
        update: options.update,
        sequences,
        speed,
    };
    let path = out.join(g::MANIFEST);
    pipeline::store::write_atomic(&path, &serde_json::to_vec_pretty(&manifest).expect("manifest serialises"))
        .map_err(|e| RunError::Bad { path: path.clone(), message: e.to_string() })?;
    Ok(manifest)
}

#[cfg(test)]
mod tests {
    use super::{clip_starts, spread};

    #[test]
    fn clips_of_the_papers_protocol() {
        // 300 frames, 120 a clip, 60 apart: starts 0, 60, 120, 180 (180 + 120 = 300 fits)
        assert_eq!(clip_starts(300, 120, 60), vec![0, 60, 120, 180]);
        // one frame short of the next: 299 frames hold 0, 60, 120 only
        assert_eq!(clip_starts(299, 120, 60), vec![0, 60, 120]);
        assert_eq!(clip_starts(120, 120, 60), vec![0]);
        assert_eq!(clip_starts(50, 120, 60), vec![0], "a short sequence is one clip");
        assert_eq!(clip_starts(0, 120, 60), Vec::<usize>::new(), "an empty one none");
        // a stride longer than a clip skips frames; stride 1: every start
        assert_eq!(clip_starts(400, 120, 150), vec![0, 150]);
        assert_eq!(clip_starts(5, 3, 1), vec![0, 1, 2]);
        assert_eq!(spread(&[1, 2, 3, 4, 5], 1), vec![1]);
        assert_eq!(spread(&[1, 2, 3, 4, 5, 6, 7, 8, 9, 10], 4), vec![1, 3, 6, 8]);
        assert_eq!(spread(&[1, 2, 3], 4), vec![1, 2, 3]);
        assert_eq!(spread(&[1, 2, 3], 0), vec![1, 2, 3], "0: all");
    }
}
