//! The paper's metrics: `eval/` may import [`crate::sample`] (the generated folder),
//! [`crate::run`], [`crate::learn`], [`crate::data`], `pipeline` and `schemas`. This file
//! evaluates a folder and aggregates ([`evaluate`], [`summarise`], [`table`],
//! [`write_scores`]); [`score`] scores frames and sequences; [`solid`] (re-exported from
//! `pipeline::geometry`, where stage 2's penetration loss shares it) is the inside test and
//! voxelisation of Pen; [`physics`] CAMS' contact-movement and articulation scores.
//!
//! The paper's metrics (§6.3, Tab. 1–3; METHOD.md §7) on a generated folder, beside the
//! same metrics of the data's own hands (the ground-truth-versus-ground-truth sanity row).
//!
//! Per frame, in the object frame (articulation applied), for each present hand posed by
//! MANO (its shard's betas and template):
//! - **Pen** (cm³): the volume the hand shares with the object, both voxelised at 5 mm on
//!   one grid (voxel centres inside both solids, inside meaning a generalised winding
//!   number of at least ½ in magnitude, defined on open and self-intersecting meshes too;
//!   [`solid`]); MANO's open wrist is closed first by a fan around each boundary loop's
//!   centroid. An object of two parts is the union of its parts' solids, each face in the
//!   part of its first vertex (ARCTIC's parts are open at their seam). Summed over the hands,
//!   averaged over frames.
//! - **V-Contact**: among the (frame, hand) pairs whose stage-1 max contact probability
//!   exceeds 0.8, the share in contact: a hand vertex within 5 mm of the object's surface
//!   (the exact point–triangle distance, as GraspTTA and ContactGen measure; to the nearest
//!   vertex it undercounts on coarse meshes) or inside the object.
//! - **V-MPVPE** (cm): the mean distance between generated and ground-truth vertices over
//!   the vertices whose ground-truth contact probability `exp(−d²/(2σ_c²))` exceeds 0.8, i.e.
//!   within `σ_c√(−2 ln 0.8)` of the object's surface, for hands generated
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

pub mod histogram;
pub mod maps;
pub mod physics;
pub mod score;
pub mod summary;
pub use pipeline::geometry::solid;

use score::add_physics;
pub use score::{
    FrameHands, Hands, Histogram, ObjectFrame, PosedFrames, Score, SequenceScore, frame_score, into_object_frame,
    pose_columns, score_frames,
};

use crate::data::{DataError, PrepData, Values};
use crate::run::{Result, RunError};
use crate::sample::SequenceInput;
use crate::sample::generated::{self, GeneratedManifest};
use burn::tensor::Device;
use schemas::tables::frames;
use schemas::{BPS_POINTS, HAND_VERTICES};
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
    let objects = crate::data::objects::read_objects(&data.dir)?;
    let sigma = data.manifest.config.contact_sigma;
    let (prior, object_priors) = contact_prior(data)?;
    let mut rows = Vec::new();
    for (k, sequence) in manifest.sequences.iter().enumerate() {
        progress(k, manifest.sequences.len(), &sequence.id);
        let object = &crate::sample::generated::object_of(generated_dir, sequence, &objects, &data.dir)?;
        let templates: [Option<&[f32]>; 2] =
            [0, 1].map(|h| sequence.hand_template[h].as_ref().and_then(|id| data.templates.get(id)).map(Vec::as_slice));
        // the ground truth, when the sequence is the data's
        let truth = if let Some(input) = SequenceInput::truth_of(data, sequence)? {
            let (posed, mut score) = truth_score(&hands, object, &input, templates, data, options);
            let labels = contact_labels(&input);
            let contact = input.floats(frames::CONTACT);
            let present = input.present().to_vec();
            score.stage1 = histogram(contact, &labels);
            score.prior = prior_histogram(prior.get(&sequence.dataset), &labels);
            let object_prior = object_priors.get(&(sequence.dataset.clone(), sequence.object.clone()));
            let maps = maps::Truth { labels: &labels, prior: object_prior };
            score.maps = maps.score(contact, &present, None);
            if let Some(p) = prior.get(&sequence.dataset) {
                let tiled: Vec<f32> = (0..labels.len()).map(|k| p[k % (2 * BPS_POINTS)]).collect();
                score.maps.prior_candidates = maps.candidate_histogram(&tiled);
            }
            let mode = object_prior.and_then(|p| maps::mode_of(&p.modes, &maps::footprint(contact, &present)));
            rows.push(SequenceScore {
                sequence_id: sequence.id.clone(),
                dataset: sequence.dataset.clone(),
                object: sequence.object.clone(),
                method: "ground truth".into(),
                sample: None,
                score,
            });
            Some((posed, labels, present, object_prior, mode, rows.len() - 1))
        } else {
            None
        };
        let path = generated_dir.join(&sequence.shard);
        let shard = generated::read_shard(&path, sequence.frames)?;
        let mut sampled: Vec<&[f32]> = Vec::new();
        for (sample, _, columns) in &shard.samples {
            let generated = pose_columns(&hands, columns, templates, data.identity.frame);
            let truth_posed = truth.as_ref().map(|t| &t.0).filter(|_| manifest.gt_contact);
            let mut score = score_frames(&hands, object, columns, &generated, truth_posed, sigma, options);
            if let Some((_, labels, present, object_prior, mode, _)) = &truth {
                let Values::F32(contact) = &columns[frames::CONTACT].1 else { panic!("contact is f32") };
                score.stage1 = histogram(contact, labels);
                score.prior = prior_histogram(prior.get(&sequence.dataset), labels);
                if contact.len() == labels.len() {
                    let maps = maps::Truth { labels, prior: *object_prior };
                    score.maps = maps.score(contact, present, *mode);
                    sampled.push(contact);
                }
            }
            if options.physics_datasets.contains(&sequence.dataset) {
                add_physics(&mut score, object, columns, &generated, options.seeds);
            }
            rows.push(SequenceScore {
                sequence_id: sequence.id.clone(),
                dataset: sequence.dataset.clone(),
                object: sequence.object.clone(),
                method: "generated".into(),
                sample: Some(*sample),
                score,
            });
        }
        if let Some((_, labels, _, object_prior, _, at)) = &truth {
            let maps = maps::Truth { labels, prior: *object_prior };
            maps.aggregate(&mut rows[*at].score.maps, &sampled);
        }
    }
    progress(manifest.sequences.len(), manifest.sequences.len(), "");
    Ok((manifest, rows))
}

/// The data's own hands of one sequence, posed, and their metrics against themselves (the
/// ground truth row's Pen, V-Contact, penetration rate, and the physical scores where the
/// dataset has them): what [`evaluate`] and [`evaluate_truth`] share.
fn truth_score(
    hands: &Hands,
    object: &crate::data::objects::Object,
    input: &SequenceInput,
    templates: [Option<&[f32]>; 2],
    data: &PrepData,
    options: &EvalOptions,
) -> ([PosedFrames; 2], Score) {
    let posed = pose_columns(hands, &input.columns, templates, data.identity.frame);
    let sigma = data.manifest.config.contact_sigma;
    let mut score = score_frames(hands, object, &input.columns, &posed, Some(&posed), sigma, options);
    if options.physics_datasets.contains(&input.dataset) {
        add_physics(&mut score, object, &input.columns, &posed, options.seeds);
    }
    (posed, score)
}

/// The data's own hands scored as [`evaluate`] scores the ground truth row (Pen, penetration
/// rate, V-Contact from the data's own C, the physical scores for `physics_datasets`), for
/// the sequences `indices` of `data`, without a generated folder: how far real captures are
/// from penetration-free (`manidext verify`).
pub fn evaluate_truth(
    data: &PrepData,
    indices: &[usize],
    device: &Device,
    options: &EvalOptions,
    progress: &mut dyn FnMut(usize, usize, &str),
) -> Result<Vec<SequenceScore>> {
    let config = crate::run::TrainConfig { hand_model: options.hand_model.clone(), ..Default::default() };
    let models = crate::run::hand_model_of(data, &config)?;
    let hands = Hands::new(&models, device)?;
    let objects = crate::data::objects::read_objects(&data.dir)?;
    let mut rows = Vec::new();
    for (k, &index) in indices.iter().enumerate() {
        let entry = &data.sequences[index];
        progress(k, indices.len(), &entry.id);
        let object = objects.get(&(entry.dataset.clone(), entry.object.clone())).ok_or_else(|| DataError::Bad {
            path: data.dir.join("objects.parquet"),
            message: format!("no object {}/{} (of {})", entry.dataset, entry.object, entry.id),
        })?;
        let input = SequenceInput::from_data(data, index)?;
        let templates: [Option<&[f32]>; 2] = [0, 1].map(|h| input.templates[h].as_deref());
        let (_, score) = truth_score(&hands, object, &input, templates, data, options);
        rows.push(SequenceScore {
            sequence_id: entry.id.clone(),
            dataset: entry.dataset.clone(),
            object: entry.object.clone(),
            method: "ground truth".into(),
            sample: None,
            score,
        });
    }
    progress(indices.len(), indices.len(), "");
    Ok(rows)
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

/// The trivial contact predictors: per dataset, the train split's mean C of each (hand,
/// object point), over the frames where the hand is present; and per object the same with
/// its candidate points and modes ([`maps::PriorBuilder`]).
pub type ObjectPriors = BTreeMap<(String, String), maps::ObjectPrior>;

pub fn contact_prior(data: &PrepData) -> Result<(BTreeMap<String, Vec<f32>>, ObjectPriors)> {
    let mut sums: BTreeMap<String, (Vec<f64>, Vec<f64>)> = BTreeMap::new();
    let mut objects = maps::PriorBuilder::default();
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
        objects.push(&entry.dataset, &entry.object, c, present);
    }
    let datasets = sums
        .into_iter()
        .map(|(d, (sum, count))| (d, sum.iter().zip(&count).map(|(s, c)| (s / c.max(1.0)) as f32).collect()))
        .collect();
    Ok((datasets, objects.finish()))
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

/// The category of a sequence's object: HOI4D's object ids are `<category>_<instance>`
/// (`pliers_N07`); other datasets' objects are their own category.
pub fn category(dataset: &str, object: &str) -> String {
    match (dataset, object.rsplit_once('_')) {
        ("hoi4d", Some((category, _))) => category.to_owned(),
        _ => object.to_owned(),
    }
}

/// Pooled per (dataset, category, method) over `datasets` (those with the physical
/// consistency scores, `EvalOptions::physics_datasets`: HOI4D), the ground truth first: the
/// rows of the paper's Tab. 4. Every sequence counts in Pen (%); Mov and Art over those that
/// have them (a clip under 3 frames has none).
pub fn summarise_categories(
    rows: &[SequenceScore],
    datasets: &[String],
) -> Vec<(String, String, String, usize, Score)> {
    let mut pooled: BTreeMap<(String, String, u8, String), (usize, Score)> = BTreeMap::new();
    for r in rows.iter().filter(|r| datasets.contains(&r.dataset)) {
        let order = u8::from(r.method != "ground truth");
        let key = (r.dataset.clone(), category(&r.dataset, &r.object), order, r.method.clone());
        let slot = pooled.entry(key).or_default();
        slot.0 += 1;
        slot.1.add(&r.score);
    }
    pooled.into_iter().map(|((d, c, _, m), (count, s))| (d, c, m, count, s)).collect()
}

/// The per-category summary shaped like the paper's Tab. 4: Pen (%) = 100 × the
/// penetration rate (CAMS' vertices deeper than 5 mm), Mov (contact–movement consistency)
/// and Art (articulation consistency), mean ± std over the seeds. Empty without such rows.
pub fn category_table(summary: &[(String, String, String, usize, Score)]) -> String {
    if summary.is_empty() {
        return String::new();
    }
    let spread = |v: Option<(f64, f64)>| v.map_or("-".to_owned(), |(m, s)| format!("{m:.3}±{s:.3}"));
    let line = |c: [&str; 7]| {
        format!("{:<10} {:<12} {:<13} {:>5} {:>9} {:>13} {:>13}\n", c[0], c[1], c[2], c[3], c[4], c[5], c[6])
    };
    let mut out = String::from("\nper category (the paper's Tab. 4; CAMS' metrics)\n");
    out.push_str(&line(["dataset", "category", "method", "rows", "Pen % ↓", "Mov ↑", "Art ↑"]));
    for (dataset, category, method, count, s) in summary {
        out.push_str(&line([
            dataset,
            category,
            method,
            &count.to_string(),
            &s.penetration_rate().map_or("-".to_owned(), |r| format!("{:.3}", 100.0 * r)),
            &spread(s.contact_movement()),
            &spread(s.articulation_consistency()),
        ]));
    }
    out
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
            &cell(s.pen(), 3),
            &cell(s.v_contact(), 3),
            &cell(s.v_mpvpe(), 3),
            &cell(s.penetration_rate(), 4),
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

/// `eval.parquet`: one row per sequence and method/sample, the sums and the metrics. Stage
/// 1's map scores ([`maps`]): every row has its own C's AUC and IoU on the candidate points
/// and its footprint's `mode`; the ground-truth row of a sequence also holds the priors' and
/// its samples' aggregates (`samples_mean_auc*`: the mean of its K samples' C,
/// `samples_best_auc*`: its best sample).
pub fn write_scores(path: &Path, rows: &[SequenceScore]) -> Result<()> {
    use arrow_array::{ArrayRef, Float64Array, RecordBatch, StringArray, UInt32Array, UInt64Array};
    use arrow_schema::{DataType, Field, Schema};
    let f = |name: &str, ty: DataType, nullable: bool| Field::new(name, ty, nullable);
    let schema = std::sync::Arc::new(Schema::new(vec![
        f("sequence_id", DataType::Utf8, false),
        f("dataset", DataType::Utf8, false),
        f("object", DataType::Utf8, false),
        f("method", DataType::Utf8, false),
        f("sample", DataType::UInt32, true),
        f("frames", DataType::UInt64, false),
        f("pen_cm3", DataType::Float64, true),
        f("v_contact", DataType::Float64, true),
        f("v_mpvpe_cm", DataType::Float64, true),
        f("penetration_rate", DataType::Float64, true),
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
        f("contact_auc_candidates", DataType::Float64, true),
        f("contact_iou", DataType::Float64, true),
        f("contact_iou_candidates", DataType::Float64, true),
        f("prior_auc_candidates", DataType::Float64, true),
        f("object_prior_auc", DataType::Float64, true),
        f("object_prior_auc_candidates", DataType::Float64, true),
        f("object_prior_iou", DataType::Float64, true),
        f("object_prior_iou_candidates", DataType::Float64, true),
        f("samples_mean_auc", DataType::Float64, true),
        f("samples_mean_auc_candidates", DataType::Float64, true),
        f("samples_best_auc", DataType::Float64, true),
        f("samples_best_auc_candidates", DataType::Float64, true),
        f("mode", DataType::UInt32, true),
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
        s(&|r| r.object.clone()),
        s(&|r| r.method.clone()),
        std::sync::Arc::new(UInt32Array::from_iter(rows.iter().map(|r| r.sample))),
        u(&|s| s.frames),
        x(&Score::pen),
        x(&Score::v_contact),
        x(&Score::v_mpvpe),
        x(&Score::penetration_rate),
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
        x(&|s| s.maps.candidates.auc()),
        x(&|s| s.maps.overlap[0].iou()),
        x(&|s| s.maps.overlap[1].iou()),
        x(&|s| s.maps.prior_candidates.auc()),
        x(&|s| s.maps.object_prior[0].auc()),
        x(&|s| s.maps.object_prior[1].auc()),
        x(&|s| s.maps.object_prior_overlap[0].iou()),
        x(&|s| s.maps.object_prior_overlap[1].iou()),
        x(&|s| s.maps.mean_of_samples[0].auc()),
        x(&|s| s.maps.mean_of_samples[1].auc()),
        x(&|s| s.maps.best_of_samples[0].auc()),
        x(&|s| s.maps.best_of_samples[1].auc()),
        std::sync::Arc::new(UInt32Array::from_iter(
            rows.iter().map(|r| r.score.maps.modes.iter().position(|&c| c > 0).map(|m| m as u32)),
        )),
    ];
    let bad = |e: String| RunError::Bad { path: path.to_owned(), message: e };
    let batch = RecordBatch::try_new(schema.clone(), columns).map_err(|e| bad(e.to_string()))?;
    let mut bytes = Vec::new();
    let mut writer = parquet::arrow::ArrowWriter::try_new(&mut bytes, schema, None).map_err(|e| bad(e.to_string()))?;
    writer.write(&batch).map_err(|e| bad(e.to_string()))?;
    writer.close().map_err(|e| bad(e.to_string()))?;
    pipeline::store::write_atomic(path, &bytes).map_err(|e| bad(e.to_string()))
}
