//! The paper's metrics (§6.3, Tab. 1–3; METHOD.md §7) on a generated folder, beside the
//! same metrics of the data's own hands (the ground-truth-versus-ground-truth sanity row).
//!
//! Per frame, in the object frame (articulation applied), for each present hand posed by
//! MANO (its shard's betas and template):
//! - **Pen** (cm³): the volume the hand shares with the object, both voxelised at 5 mm on
//!   one grid (voxel centres inside both solids; [`crate::solid`]); MANO's open wrist is
//!   closed first by a fan around each boundary loop's centroid. An object of two parts is
//!   the union of its parts' solids. Summed over the hands, averaged over frames.
//! - **V-Contact**: among the (frame, hand) pairs whose stage-1 max contact probability
//!   exceeds 0.8, the share in contact: a hand vertex within 5 mm of an object vertex (the
//!   prep's distance, `frames.min_distance`) or inside the object.
//! - **V-MPVPE** (cm): the mean distance between generated and ground-truth vertices over
//!   the vertices whose ground-truth contact probability `exp(−d²/(2σ_c²))` exceeds 0.8 (d:
//!   the ground-truth vertex's distance to the nearest object vertex), for hands generated
//!   from the ground truth's contact information (`sample --gt-contact`); absent otherwise.
//! - **Penetration rate** (the first of TRAINING.md's HOI4D scores, CAMS' `get_pen_depth`
//!   on MANO vertices): hand vertices more than 5 mm inside a part (inside it and farther
//!   than 5 mm from its surface; a vertex inside two parts counts twice), over T·778 per
//!   hand.
//!
//! - **Contact AUC**: stage 1's C of every object point of the present hands against the
//!   ground truth's label C > 0.5 (ROC AUC from 1000-bin histograms, so that it pools), and
//!   the same for a trivial predictor: the train split's mean C of that (hand, point).
//!
//! Totals are pooled over frames (Pen, penetration rate), pairs (V-Contact) and vertices
//! (V-MPVPE) of every sequence and sample of a dataset.

use crate::data::{Columns, DataError, PrepData, Values};
use crate::generated::{self, GeneratedManifest};
use crate::mano::{HAND, Mano};
use crate::objects::Object;
use crate::run::{Result, RunError};
use crate::sample::SequenceInput;
use crate::solid::{Closure, Solid, shared_voxels};
use burn::tensor::{Device, Tensor, TensorData};
use schemas::tables::frames;
use schemas::{BPS_POINTS, HAND_BETAS, HAND_VERTICES};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

const V: usize = HAND_VERTICES;

/// The metrics' settings (METHOD.md §7's values by default).
#[derive(Clone, Debug)]
pub struct EvalOptions {
    /// Voxel edge of Pen (m).
    pub voxel: f64,
    /// Stage-1 max contact above which a frame's hand is expected in contact (V-Contact),
    /// and ground-truth vertex contact above which a vertex counts in V-MPVPE.
    pub contact_probability: f64,
    /// In contact: a vertex within this distance of the object (m).
    pub contact_distance: f64,
    /// Penetration rate: vertices deeper than this inside the object (m).
    pub depth: f64,
    /// The hand model (default: the one the data names).
    pub hand_model: Option<PathBuf>,
    /// Seeds of the physical consistency scores' random directions (mean ± std over them).
    pub seeds: usize,
    /// Datasets the physical consistency scores are computed for (their world z is up).
    pub physics_datasets: Vec<String>,
}

impl Default for EvalOptions {
    fn default() -> Self {
        EvalOptions {
            voxel: 0.005,
            contact_probability: 0.8,
            contact_distance: 0.005,
            depth: 0.005,
            hand_model: None,
            seeds: 3,
            physics_datasets: vec!["hoi4d".into()],
        }
    }
}

/// Counts of contact scores in [0, 1] by bin (1000 bins) for labelled positives and
/// negatives: the ROC AUC, pooled over any number of sequences by adding the counts.
#[derive(Clone, Debug, PartialEq)]
pub struct Histogram {
    pub positive: Vec<u64>,
    pub negative: Vec<u64>,
}

impl Default for Histogram {
    fn default() -> Self {
        Histogram { positive: vec![0; Self::BINS], negative: vec![0; Self::BINS] }
    }
}

impl Histogram {
    pub const BINS: usize = 1000;

    pub fn push(&mut self, score: f32, label: bool) {
        let bin = ((f64::from(score).clamp(0.0, 1.0) * Self::BINS as f64) as usize).min(Self::BINS - 1);
        if label {
            self.positive[bin] += 1;
        } else {
            self.negative[bin] += 1;
        }
    }

    pub fn add(&mut self, o: &Histogram) {
        for (a, b) in self.positive.iter_mut().zip(&o.positive) {
            *a += b;
        }
        for (a, b) in self.negative.iter_mut().zip(&o.negative) {
            *a += b;
        }
    }

    /// P(a positive scores above a negative) + ½ P(the same bin); None without both kinds.
    pub fn auc(&self) -> Option<f64> {
        let (p, n): (u64, u64) = (self.positive.iter().sum(), self.negative.iter().sum());
        if p == 0 || n == 0 {
            return None;
        }
        let mut above = 0u64; // positives in higher bins
        let mut sum = 0.0f64;
        for b in (0..Self::BINS).rev() {
            sum += self.negative[b] as f64 * (above as f64 + 0.5 * self.positive[b] as f64);
            above += self.positive[b];
        }
        Some(sum / (p as f64 * n as f64))
    }
}

/// Sums of one sequence's frames (one sample, or the ground truth).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Score {
    pub frames: u64,
    /// Σ over frames of the shared volume of every present hand with the object (cm³).
    pub pen_cm3: f64,
    /// (frame, hand) pairs with max C > 0.8, and those of them in contact.
    pub contact_pairs: u64,
    pub contact_hits: u64,
    /// Σ of the vertex errors (cm) and the vertices counted (V-MPVPE).
    pub mpvpe_cm: f64,
    pub mpvpe_vertices: u64,
    /// Vertices deeper than `depth`, and the vertices of present hands.
    pub deep_vertices: u64,
    pub hand_vertices: u64,
    /// Stage 1's contact against the ground truth's label (C > 0.5) per object point of the
    /// present hands, and the same for the trivial predictor (the train split's mean C of
    /// that point): the contact-map quality on held-out sequences.
    pub stage1: Histogram,
    pub prior: Histogram,
    /// Per seed, Σ over sequences of the contact–movement and the articulation
    /// consistency ([`crate::physics`]), and the sequences counted.
    pub physics: Vec<f64>,
    pub physics_sequences: u64,
    pub articulation: Vec<f64>,
    pub articulation_sequences: u64,
}

impl Score {
    pub fn add(&mut self, o: &Score) {
        self.frames += o.frames;
        self.pen_cm3 += o.pen_cm3;
        self.contact_pairs += o.contact_pairs;
        self.contact_hits += o.contact_hits;
        self.mpvpe_cm += o.mpvpe_cm;
        self.mpvpe_vertices += o.mpvpe_vertices;
        self.deep_vertices += o.deep_vertices;
        self.hand_vertices += o.hand_vertices;
        self.stage1.add(&o.stage1);
        self.prior.add(&o.prior);
        for (sum, other) in [(&mut self.physics, &o.physics), (&mut self.articulation, &o.articulation)] {
            if sum.len() < other.len() {
                sum.resize(other.len(), 0.0);
            }
            for (a, b) in sum.iter_mut().zip(other) {
                *a += b;
            }
        }
        self.physics_sequences += o.physics_sequences;
        self.articulation_sequences += o.articulation_sequences;
    }

    /// Mean and standard deviation over the seeds of the per-sequence mean score.
    fn over_seeds(sums: &[f64], count: u64) -> Option<(f64, f64)> {
        if count == 0 || sums.is_empty() {
            return None;
        }
        let means: Vec<f64> = sums.iter().map(|s| s / count as f64).collect();
        let mean = means.iter().sum::<f64>() / means.len() as f64;
        let var = means.iter().map(|m| (m - mean).powi(2)).sum::<f64>() / means.len() as f64;
        Some((mean, var.sqrt()))
    }

    /// Contact–movement consistency: mean ± std over the seeds.
    pub fn contact_movement(&self) -> Option<(f64, f64)> {
        Self::over_seeds(&self.physics, self.physics_sequences)
    }

    /// Articulation consistency: mean ± std over the seeds.
    pub fn articulation_consistency(&self) -> Option<(f64, f64)> {
        Self::over_seeds(&self.articulation, self.articulation_sequences)
    }

    /// Pen (cm³, mean per frame).
    pub fn pen(&self) -> f64 {
        self.pen_cm3 / self.frames.max(1) as f64
    }

    pub fn v_contact(&self) -> Option<f64> {
        (self.contact_pairs > 0).then(|| self.contact_hits as f64 / self.contact_pairs as f64)
    }

    pub fn v_mpvpe(&self) -> Option<f64> {
        (self.mpvpe_vertices > 0).then(|| self.mpvpe_cm / self.mpvpe_vertices as f64)
    }

    pub fn penetration_rate(&self) -> f64 {
        self.deep_vertices as f64 / self.hand_vertices.max(1) as f64
    }
}

/// The object of one frame as the metrics query it.
pub struct ObjectFrame<'a> {
    pub object: &'a Object,
    pub parts: Vec<pipeline::posing::Rigid>,
    /// One solid per part.
    pub solids: Vec<Solid>,
}

impl<'a> ObjectFrame<'a> {
    /// `object` at articulation `angle`; faces go to the part of their first vertex.
    pub fn new(object: &'a Object, angle: f64) -> ObjectFrame<'a> {
        let parts = object.parts(angle);
        let posed = object.model.posed(&parts);
        let count = object.model.parts.len();
        let solids = (0..count)
            .map(|p| {
                let faces: Vec<[u32; 3]> = object
                    .model
                    .faces
                    .iter()
                    .filter(|f| object.model.part_of_vertex[f[0] as usize] as usize == p)
                    .copied()
                    .collect();
                Solid::new(posed.clone(), faces, 0.005)
            })
            .collect();
        ObjectFrame { object, parts, solids }
    }

    fn inside(&self, p: &[f64; 3]) -> bool {
        self.solids.iter().any(|s| s.contains(p))
    }
}

/// One frame's hands: per side, the posed vertices (None: absent), the stage-1 max
/// contact, and the ground truth's vertices (for V-MPVPE).
pub struct FrameHands<'a> {
    pub hands: [Option<&'a [[f64; 3]]>; 2],
    pub max_contact: [f64; 2],
    pub truth: [Option<&'a [[f64; 3]]>; 2],
}

/// The metrics of one frame.
pub fn frame_score(
    object: &ObjectFrame<'_>,
    hands: &FrameHands<'_>,
    closures: &[Closure; 2],
    sigma: f64,
    options: &EvalOptions,
) -> Score {
    let mut score = Score { frames: 1, ..Default::default() };
    for (h, closure) in closures.iter().enumerate() {
        let Some(vertices) = hands.hands[h] else { continue };
        score.hand_vertices += vertices.len() as u64;
        // Pen: the closed hand against the object's parts
        let closed = Solid::new(closure.close(vertices), closure.faces.clone(), 0.005);
        let any: Vec<&Solid> = object.solids.iter().collect();
        let voxels = shared_voxels(&[&closed], &any, options.voxel);
        score.pen_cm3 += voxels as f64 * (options.voxel * 100.0).powi(3);
        // inside vertices; per part (as CAMS counts), those deeper than `depth` in it
        let inside: Vec<bool> = vertices.iter().map(|v| object.inside(v)).collect();
        for (v, _) in vertices.iter().zip(&inside).filter(|(_, i)| **i) {
            for part in &object.solids {
                if part.contains(v) && part.surface_distance(v) > options.depth {
                    score.deep_vertices += 1;
                }
            }
        }
        // V-Contact
        if hands.max_contact[h] > options.contact_probability {
            score.contact_pairs += 1;
            let near = object.object.model.min_distance2(&object.parts, vertices).sqrt() <= options.contact_distance;
            if near || inside.iter().any(|&x| x) {
                score.contact_hits += 1;
            }
        }
        // V-MPVPE on the ground truth's contact regions
        if let Some(truth) = hands.truth[h] {
            for (g, t) in vertices.iter().zip(truth) {
                let (_, d2) = object.object.model.nearest(&object.parts, t);
                if (-d2 / (2.0 * sigma * sigma)).exp() > options.contact_probability {
                    let e: f64 = (0..3).map(|a| (g[a] - t[a]).powi(2)).sum::<f64>().sqrt();
                    score.mpvpe_cm += e * 100.0;
                    score.mpvpe_vertices += 1;
                }
            }
        }
    }
    score
}

/// MANO of both sides on one device, for posing the shards' hands.
pub struct Hands {
    pub mano: [Mano; 2],
    pub closures: [Closure; 2],
    device: Device,
}

impl Hands {
    pub fn new(models: &pipeline::hand::HandModels, device: &Device) -> Result<Hands> {
        let mano = |m: &pipeline::hand::ManoModel| {
            Mano::new(m, pipeline::hand::SMPLX_FINGERTIPS, device).map_err(RunError::Config)
        };
        let closure = |m: &pipeline::hand::ManoModel| {
            Closure::new(m.v_template.len(), &m.faces).map_err(|e| RunError::Config(format!("hand mesh: {e}")))
        };
        Ok(Hands {
            mano: [mano(&models.left)?, mano(&models.right)?],
            closures: [closure(&models.left)?, closure(&models.right)?],
            device: device.clone(),
        })
    }

    /// Posed vertices of side `s` for every frame (frames × 778), from `hand` (frames × 198),
    /// `betas` (frames × 20) and the side's template; absent hands give None.
    pub fn pose(
        &self,
        s: usize,
        hand: &[f32],
        betas: &[f32],
        template: Option<&[f32]>,
        present: &[bool],
    ) -> PosedFrames {
        let n = present.len() / 2;
        let mut out = vec![None; n];
        const CHUNK: usize = 256;
        for start in (0..n).step_by(CHUNK) {
            let end = (start + CHUNK).min(n);
            let m = end - start;
            let mut h = Vec::with_capacity(m * HAND);
            let mut b = Vec::with_capacity(m * HAND_BETAS);
            for f in start..end {
                let used = present[2 * f + s];
                let at = (2 * f + s) * HAND;
                if used {
                    h.extend_from_slice(&hand[at..at + HAND]);
                    b.extend_from_slice(&betas[(2 * f + s) * HAND_BETAS..(2 * f + s + 1) * HAND_BETAS]);
                } else {
                    h.extend(std::iter::repeat_n(0.0, HAND));
                    b.extend(std::iter::repeat_n(0.0, HAND_BETAS));
                }
            }
            let template = template.map(|t| {
                let all: Vec<f32> = (0..m).flat_map(|_| t.iter().copied()).collect();
                Tensor::<3>::from_data(TensorData::new(all, [m, V, 3]), &self.device)
            });
            let shaped =
                self.mano[s].shape(template, Tensor::from_data(TensorData::new(b, [m, HAND_BETAS]), &self.device));
            let posed = self.mano[s].forward(Tensor::from_data(TensorData::new(h, [m, HAND]), &self.device), &shaped);
            let v: Vec<f32> = posed.vertices.into_data().try_to_vec::<f32>().expect("f32");
            for f in start..end {
                if present[2 * f + s] {
                    let k = f - start;
                    out[f] = Some((0..V).map(|i| [0, 1, 2].map(|a| f64::from(v[(k * V + i) * 3 + a]))).collect());
                }
            }
        }
        out
    }
}

/// Per frame, a side's posed vertices (None: absent).
pub type PosedFrames = Vec<Option<Vec<[f64; 3]>>>;

/// One row of `eval.parquet`.
#[derive(Clone, Debug, PartialEq)]
pub struct SequenceScore {
    pub sequence_id: String,
    pub dataset: String,
    /// `generated` or `ground truth`.
    pub method: String,
    /// The sample index (None for the ground truth).
    pub sample: Option<u32>,
    pub score: Score,
}

/// Both sides of a sequence's hands posed from its columns (`hand`, `betas`,
/// `hand_present`) and templates.
pub fn pose_columns(hands: &Hands, columns: &Columns, templates: [Option<&[f32]>; 2]) -> [PosedFrames; 2] {
    let floats = |name: &str| match &columns[name].1 {
        Values::F32(v) => v.as_slice(),
        _ => panic!("{name} is f32"),
    };
    let Values::Bool(present) = &columns[frames::HAND_PRESENT].1 else { panic!("hand_present is bool") };
    [0, 1].map(|s| hands.pose(s, floats(frames::HAND), floats(frames::BETAS), templates[s], present))
}

/// Scores one sequence's frames: its hands `posed` ([`pose_columns`]), the per-frame
/// stage-1 contact `contact` (frames × 1024) and the articulation of `columns`, and
/// optionally the ground truth's posed hands.
pub fn score_frames(
    hands: &Hands,
    object: &Object,
    columns: &Columns,
    posed: &[PosedFrames; 2],
    truth: Option<&[PosedFrames; 2]>,
    sigma: f64,
    options: &EvalOptions,
) -> Score {
    use rayon::prelude::*;
    let floats = |name: &str| match &columns[name].1 {
        Values::F32(v) => v.as_slice(),
        _ => panic!("{name} is f32"),
    };
    let (contact, angle) = (floats(frames::CONTACT), floats(frames::ARTICULATION));
    let n = angle.len();
    let rigid = matches!(object.articulation, pipeline::datasets::Articulation::Rigid);
    let fixed = rigid.then(|| ObjectFrame::new(object, 0.0));
    let scores: Vec<Score> = (0..n)
        .into_par_iter()
        .map(|f| {
            let own;
            let frame = match &fixed {
                Some(o) => o,
                None => {
                    own = ObjectFrame::new(object, f64::from(angle[f]));
                    &own
                }
            };
            let max_contact = [0, 1].map(|h| {
                contact[f * 2 * BPS_POINTS + h * BPS_POINTS..f * 2 * BPS_POINTS + (h + 1) * BPS_POINTS]
                    .iter()
                    .fold(0.0f64, |m, &c| m.max(f64::from(c)))
            });
            let input = FrameHands {
                hands: [0, 1].map(|h| posed[h][f].as_deref()),
                max_contact,
                truth: [0, 1].map(|h| truth.and_then(|t| t[h][f].as_deref())),
            };
            frame_score(frame, &input, &hands.closures, sigma, options)
        })
        .collect();
    let mut total = Score::default();
    for s in &scores {
        total.add(s);
    }
    total
}

/// The physical consistency scores of one sequence's frames ([`crate::physics`]) for each
/// of `seeds` seeds, added into `score`.
fn add_physics(score: &mut Score, object: &Object, columns: &Columns, posed: &[PosedFrames; 2], seeds: usize) {
    let floats = |name: &str| match &columns[name].1 {
        Values::F32(v) => v.as_slice(),
        _ => panic!("{name} is f32"),
    };
    let (rotation, translation, angle) =
        (floats(frames::OBJECT_ROTATION), floats(frames::OBJECT_TRANSLATION), floats(frames::ARTICULATION));
    let n = angle.len();
    let world: Vec<pipeline::posing::Rigid> = (0..n)
        .map(|f| pipeline::posing::Rigid {
            rotation: nalgebra::Matrix3::from_fn(|r, c| f64::from(rotation[f * 9 + r * 3 + c])),
            translation: nalgebra::Vector3::from_fn(|r, _| f64::from(translation[f * 3 + r])),
        })
        .collect();
    let angles: Vec<f64> = angle.iter().map(|&a| f64::from(a)).collect();
    let hands: Vec<Vec<[f64; 3]>> =
        (0..n).map(|f| posed.iter().filter_map(|side| side[f].as_ref()).flatten().copied().collect()).collect();
    let (mut physics, mut articulation) = (Vec::new(), Vec::new());
    for seed in 0..seeds as u64 {
        physics.push(crate::physics::contact_movement(object, &world, &angles, &hands, seed));
        articulation.push(crate::physics::articulation(object, &world, &angles, &hands, seed));
    }
    if !physics.is_empty() && physics.iter().all(Option::is_some) {
        score.physics = physics.into_iter().flatten().collect();
        score.physics_sequences = 1;
    }
    if !articulation.is_empty() && articulation.iter().all(Option::is_some) {
        score.articulation = articulation.into_iter().flatten().collect();
        score.articulation_sequences = 1;
    }
}

/// Evaluates a generated folder against its data: per sequence and sample, and the data's
/// own hands (the ground truth row) for the sequences that come from the data.
pub fn evaluate(
    generated_dir: &Path,
    data: &PrepData,
    device: &Device,
    options: &EvalOptions,
    progress: &mut dyn FnMut(usize, usize, &str),
) -> Result<(GeneratedManifest, Vec<SequenceScore>)> {
    let manifest = GeneratedManifest::read(generated_dir)?;
    if manifest.data.manifest_sha256 != data.identity.manifest_sha256 {
        return Err(RunError::Config(format!(
            "{} was generated from data with manifest sha256 {}, but {} has {}",
            generated_dir.display(),
            manifest.data.manifest_sha256,
            data.dir.display(),
            data.identity.manifest_sha256
        )));
    }
    let config = crate::run::TrainConfig { hand_model: options.hand_model.clone(), ..Default::default() };
    let models = crate::run::hand_model_of(data, &config)?;
    let hands = Hands::new(&models, device)?;
    let objects = crate::objects::read_objects(&data.dir)?;
    let sigma = data.manifest.config.contact_sigma;
    let prior = contact_prior(data)?;
    let mut rows = Vec::new();
    for (k, sequence) in manifest.sequences.iter().enumerate() {
        progress(k, manifest.sequences.len(), &sequence.id);
        let object =
            objects.get(&(sequence.dataset.clone(), sequence.object.clone())).ok_or_else(|| DataError::Bad {
                path: data.dir.join("objects.parquet"),
                message: format!("no object {}/{} (of {})", sequence.dataset, sequence.object, sequence.id),
            })?;
        let templates: [Option<&[f32]>; 2] =
            [0, 1].map(|h| sequence.hand_template[h].as_ref().and_then(|id| data.templates.get(id)).map(Vec::as_slice));
        // the ground truth, when the sequence is the data's
        let truth = if sequence.source == "data" {
            let index = data
                .sequences
                .iter()
                .position(|s| s.id == sequence.id)
                .ok_or_else(|| RunError::Config(format!("{} is not in {}", sequence.id, data.dir.display())))?;
            let input = SequenceInput::from_data(data, index)?;
            let posed = pose_columns(&hands, &input.columns, templates);
            let mut score = score_frames(&hands, object, &input.columns, &posed, Some(&posed), sigma, options);
            let labels = contact_labels(&input);
            score.stage1 = histogram(input.floats(frames::CONTACT), &labels);
            score.prior = prior_histogram(prior.get(&sequence.dataset), &labels);
            if options.physics_datasets.contains(&sequence.dataset) {
                add_physics(&mut score, object, &input.columns, &posed, options.seeds);
            }
            rows.push(SequenceScore {
                sequence_id: sequence.id.clone(),
                dataset: sequence.dataset.clone(),
                method: "ground truth".into(),
                sample: None,
                score,
            });
            Some((posed, labels))
        } else {
            None
        };
        let path = generated_dir.join(&sequence.shard);
        let shard = generated::read_shard(&path, sequence.frames)?;
        for (sample, _, columns) in &shard.samples {
            let generated = pose_columns(&hands, columns, templates);
            let truth_posed = truth.as_ref().map(|t| &t.0).filter(|_| manifest.gt_contact);
            let mut score = score_frames(&hands, object, columns, &generated, truth_posed, sigma, options);
            if let Some((_, labels)) = &truth {
                let Values::F32(contact) = &columns[frames::CONTACT].1 else { panic!("contact is f32") };
                score.stage1 = histogram(contact, labels);
                score.prior = prior_histogram(prior.get(&sequence.dataset), labels);
            }
            if options.physics_datasets.contains(&sequence.dataset) {
                add_physics(&mut score, object, columns, &generated, options.seeds);
            }
            rows.push(SequenceScore {
                sequence_id: sequence.id.clone(),
                dataset: sequence.dataset.clone(),
                method: "generated".into(),
                sample: Some(*sample),
                score,
            });
        }
    }
    progress(manifest.sequences.len(), manifest.sequences.len(), "");
    Ok((manifest, rows))
}

/// Per object point of every frame (frames × 1024): Some(C > 0.5) where the hand is
/// present, None where it is absent.
fn contact_labels(input: &SequenceInput) -> Vec<Option<bool>> {
    let (contact, present) = (input.floats(frames::CONTACT), input.present());
    contact
        .iter()
        .enumerate()
        .map(|(k, &c)| present[2 * (k / (2 * BPS_POINTS)) + (k / BPS_POINTS) % 2].then_some(c > 0.5))
        .collect()
}

fn histogram(scores: &[f32], labels: &[Option<bool>]) -> Histogram {
    let mut h = Histogram::default();
    for (&s, l) in scores.iter().zip(labels) {
        if let Some(l) = l {
            h.push(s, *l);
        }
    }
    h
}

fn prior_histogram(prior: Option<&Vec<f32>>, labels: &[Option<bool>]) -> Histogram {
    let mut h = Histogram::default();
    if let Some(prior) = prior {
        for (k, l) in labels.iter().enumerate() {
            if let Some(l) = l {
                h.push(prior[k % (2 * BPS_POINTS)], *l);
            }
        }
    }
    h
}

/// The trivial contact predictor: per dataset, the train split's mean C of each (hand,
/// object point), over the frames where the hand is present.
fn contact_prior(data: &PrepData) -> Result<BTreeMap<String, Vec<f32>>> {
    let mut sums: BTreeMap<String, (Vec<f64>, Vec<f64>)> = BTreeMap::new();
    for entry in data.sequences.iter().filter(|s| s.split == "train") {
        let decoded = crate::data::decode_sequence(entry, &[frames::CONTACT, frames::HAND_PRESENT])?;
        let (Values::F32(c), Values::Bool(present)) =
            (&decoded.columns[frames::CONTACT].1, &decoded.columns[frames::HAND_PRESENT].1)
        else {
            panic!("contact is f32, hand_present bool")
        };
        let (sum, count) =
            sums.entry(entry.dataset.clone()).or_insert_with(|| (vec![0.0; 2 * BPS_POINTS], vec![0.0; 2 * BPS_POINTS]));
        for (k, &x) in c.iter().enumerate() {
            if present[2 * (k / (2 * BPS_POINTS)) + (k / BPS_POINTS) % 2] {
                sum[k % (2 * BPS_POINTS)] += f64::from(x);
                count[k % (2 * BPS_POINTS)] += 1.0;
            }
        }
    }
    Ok(sums
        .into_iter()
        .map(|(d, (sum, count))| (d, sum.iter().zip(&count).map(|(s, c)| (s / c.max(1.0)) as f32).collect()))
        .collect())
}

/// Pooled per (dataset, method), in dataset order, the ground truth first.
pub fn summarise(rows: &[SequenceScore]) -> Vec<(String, String, usize, Score)> {
    let mut pooled: BTreeMap<(String, u8, String), (usize, Score)> = BTreeMap::new();
    for r in rows {
        let order = u8::from(r.method != "ground truth");
        let slot = pooled.entry((r.dataset.clone(), order, r.method.clone())).or_default();
        slot.0 += 1;
        slot.1.add(&r.score);
    }
    pooled.into_iter().map(|((d, _, m), (count, s))| (d, m, count, s)).collect()
}

/// The summary as a table shaped like the paper's Tab. 2.
pub fn table(summary: &[(String, String, usize, Score)], gt_contact: bool) -> String {
    let cell = |v: Option<f64>, digits: usize| v.map_or("-".to_owned(), |x| format!("{x:.digits$}"));
    let spread = |v: Option<(f64, f64)>| v.map_or("-".to_owned(), |(m, s)| format!("{m:.3}±{s:.3}"));
    let line = |c: [&str; 12]| {
        format!(
            "{:<10} {:<13} {:>5} {:>8} {:>10} {:>11} {:>14} {:>10} {:>9} {:>9} {:>13} {:>13}\n",
            c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7], c[8], c[9], c[10], c[11]
        )
    };
    let mut out = line([
        "dataset",
        "method",
        "rows",
        "frames",
        "Pen cm3 ↓",
        "V-Contact ↑",
        "V-MPVPE cm ↓",
        "PenRate ↓",
        "C AUC ↑",
        "prior AUC",
        "Phys ↑",
        "Art ↑",
    ]);
    for (dataset, method, count, s) in summary {
        out.push_str(&line([
            dataset,
            method,
            &count.to_string(),
            &s.frames.to_string(),
            &format!("{:.3}", s.pen()),
            &cell(s.v_contact(), 3),
            &cell(s.v_mpvpe(), 3),
            &format!("{:.4}", s.penetration_rate()),
            &cell(s.stage1.auc(), 3),
            &cell(s.prior.auc(), 3),
            &spread(s.contact_movement()),
            &spread(s.articulation_consistency()),
        ]));
    }
    out.push_str(
        "C AUC: stage 1's contact against the ground truth's C > 0.5; prior AUC: the train split's mean C per point\n",
    );
    out.push_str("Phys, Art: CAMS' contact-movement and articulation consistency (HOI4D), mean ± std over seeds\n");
    if !gt_contact {
        out.push_str("V-MPVPE needs hands generated from the ground truth's contact: `manidext sample --gt-contact`\n");
    }
    out
}

/// `eval.parquet`: one row per sequence and method/sample, the sums and the metrics.
pub fn write_scores(path: &Path, rows: &[SequenceScore]) -> Result<()> {
    use arrow_array::{ArrayRef, Float64Array, RecordBatch, StringArray, UInt32Array, UInt64Array};
    use arrow_schema::{DataType, Field, Schema};
    let f = |name: &str, ty: DataType, nullable: bool| Field::new(name, ty, nullable);
    let schema = std::sync::Arc::new(Schema::new(vec![
        f("sequence_id", DataType::Utf8, false),
        f("dataset", DataType::Utf8, false),
        f("method", DataType::Utf8, false),
        f("sample", DataType::UInt32, true),
        f("frames", DataType::UInt64, false),
        f("pen_cm3", DataType::Float64, false),
        f("v_contact", DataType::Float64, true),
        f("v_mpvpe_cm", DataType::Float64, true),
        f("penetration_rate", DataType::Float64, false),
        f("contact_pairs", DataType::UInt64, false),
        f("contact_hits", DataType::UInt64, false),
        f("mpvpe_vertices", DataType::UInt64, false),
        f("deep_vertices", DataType::UInt64, false),
        f("hand_vertices", DataType::UInt64, false),
        f("contact_auc", DataType::Float64, true),
        f("prior_auc", DataType::Float64, true),
        f("contact_movement", DataType::Float64, true),
        f("contact_movement_std", DataType::Float64, true),
        f("articulation_consistency", DataType::Float64, true),
        f("articulation_consistency_std", DataType::Float64, true),
    ]));
    let s = |g: &dyn Fn(&SequenceScore) -> String| -> ArrayRef {
        std::sync::Arc::new(StringArray::from_iter_values(rows.iter().map(g)))
    };
    let u = |g: &dyn Fn(&Score) -> u64| -> ArrayRef {
        std::sync::Arc::new(UInt64Array::from_iter_values(rows.iter().map(|r| g(&r.score))))
    };
    let x = |g: &dyn Fn(&Score) -> Option<f64>| -> ArrayRef {
        std::sync::Arc::new(Float64Array::from_iter(rows.iter().map(|r| g(&r.score))))
    };
    let columns: Vec<ArrayRef> = vec![
        s(&|r| r.sequence_id.clone()),
        s(&|r| r.dataset.clone()),
        s(&|r| r.method.clone()),
        std::sync::Arc::new(UInt32Array::from_iter(rows.iter().map(|r| r.sample))),
        u(&|s| s.frames),
        x(&|s| Some(s.pen())),
        x(&Score::v_contact),
        x(&Score::v_mpvpe),
        x(&|s| Some(s.penetration_rate())),
        u(&|s| s.contact_pairs),
        u(&|s| s.contact_hits),
        u(&|s| s.mpvpe_vertices),
        u(&|s| s.deep_vertices),
        u(&|s| s.hand_vertices),
        x(&|s| s.stage1.auc()),
        x(&|s| s.prior.auc()),
        x(&|s| s.contact_movement().map(|v| v.0)),
        x(&|s| s.contact_movement().map(|v| v.1)),
        x(&|s| s.articulation_consistency().map(|v| v.0)),
        x(&|s| s.articulation_consistency().map(|v| v.1)),
    ];
    let bad = |e: String| RunError::Bad { path: path.to_owned(), message: e };
    let batch = RecordBatch::try_new(schema.clone(), columns).map_err(|e| bad(e.to_string()))?;
    let mut bytes = Vec::new();
    let mut writer = parquet::arrow::ArrowWriter::try_new(&mut bytes, schema, None).map_err(|e| bad(e.to_string()))?;
    writer.write(&batch).map_err(|e| bad(e.to_string()))?;
    writer.close().map_err(|e| bad(e.to_string()))?;
    pipeline::prep::sink::write_atomic(path, &bytes).map_err(|e| bad(e.to_string()))
}
