//! Looking at the data: `view/` may import [`crate::sample`] (generated folders, trajectory
//! poses), [`crate::run`], [`crate::data`], `pipeline` and `schemas`. This file gathers a
//! [`Scene`]; [`mcap`] writes it for Foxglove; [`render`] draws one frame as a PNG.
//!
//! `manidext view`: one sequence of a prep output, and optionally one sample of its
//! generated hands, as an MCAP file for Foxglove (and Rerun), or as a still image
//! ([`crate::view::render`]).
//!
//! A [`Scene`] gathers what is shown: the object posed per frame (its articulated part
//! included), both hands posed from the shard's `hand` columns through `pipeline::hand`
//! (the same MANO code prep used), their joints, and the 512 object points `o_q` with each
//! hand's contact probability C and distance. [`write_mcap`] logs it frame by frame:
//!
//! | topic | schema | content |
//! |---|---|---|
//! | `/tf` | `foxglove.FrameTransforms` | `world → object` (the stored world pose); `object → world` with [`Frame::Object`] |
//! | `/object` | `foxglove.SceneUpdate` | entity `object`: the mesh, coloured by C (the generated C with `--generated`) |
//! | `/object/points` | `foxglove.PointCloud` | the 512 `o_q` with `contact_left`, `contact_right`, `contact`, `distance_left`, `distance_right` |
//! | `/hands` | `foxglove.SceneUpdate` | entities `left_hand`, `right_hand`, coloured by the correspondence weight w |
//! | `/hands/joints` | `foxglove.PointCloud` | 21 joints a hand (16 MANO joints, 5 tips) with `side` and `joint` |
//! | `/generated/...` | the same three | the generated sample's hands, joints and points (its stage-1 C; distance to its hands) |
//!
//! Everything is in the frame `object` (the prep output's canonical frame), so `/tf`
//! alone places the scene in the world. Log time = publish time = each message's
//! `timestamp` = clip frame / fps: one message per frame per channel, monotonic.

pub mod mcap;
pub mod render;

pub use mcap::{
    CHUNK_BYTES, CONTACT_COLOUR, GENERATED_COLOUR, HAND_COLOUR, McapStats, OBJECT_COLOUR, Rgba, contact_colour,
    default_output, write_mcap,
};

use crate::data::objects::Object;
use crate::data::{self, Columns, PrepData, Values};
use crate::run::{RunError, TrainConfig};
use crate::sample::generated::{self, GeneratedManifest};
use nalgebra::{Matrix3, Vector3};
use pipeline::geometry::kdtree::KdTree;
use pipeline::geometry::rotation;
use pipeline::hand::{ForwardOptions, HandModels, HandParams, ManoModel, Orient, Pose as HandPose};
use pipeline::stages::canon::ObjectPose;
use schemas::tables::frames;
use schemas::{BPS_POINTS, HAND_BETAS, HAND_VECTOR, HAND_VERTICES};
use std::collections::BTreeMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

pub type Result<T> = std::result::Result<T, RunError>;

fn bad(path: &Path, message: impl Into<String>) -> RunError {
    RunError::Bad { path: path.to_owned(), message: message.into() }
}

/// The frame the scene is rooted in.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Frame {
    /// `/tf` holds `world → object`: the object moves through the world.
    World,
    /// `/tf` holds `object → world`: the object stays put (the canonical frame the
    /// models see) and the world moves around it.
    Object,
}

impl Frame {
    pub fn name(self) -> &'static str {
        match self {
            Frame::World => "world",
            Frame::Object => "object",
        }
    }
}

/// What to show.
#[derive(Clone, Debug, Default)]
pub struct ViewOptions {
    pub sequence: String,
    /// A generated folder (`manidext sample --out`) made from the same data.
    pub generated: Option<PathBuf>,
    /// Its sample to show (default: the first).
    pub sample: Option<u32>,
    /// Clip frames `a..b` (b None: to the end; default: all), as [`parse_frames`] gives.
    pub frames: Option<(usize, Option<usize>)>,
    /// The MANO folder (default: the one the data names).
    pub hand_model: Option<PathBuf>,
}

/// Parses `A..B` (clip frames, B exclusive), `A..` (to the end) or `N` (one frame).
pub fn parse_frames(text: &str) -> std::result::Result<(usize, Option<usize>), String> {
    let number = |s: &str| s.trim().parse::<usize>().map_err(|_| format!("{s:?} is not a frame number"));
    match text.split_once("..") {
        Some((a, "")) => Ok((number(a)?, None)),
        Some((a, b)) => {
            let (a, b) = (number(a)?, number(b)?);
            if b <= a {
                return Err(format!("{text}: the range is empty (B must exceed A)"));
            }
            Ok((a, Some(b)))
        }
        None => {
            let n = number(text)?;
            Ok((n, Some(n + 1)))
        }
    }
}

/// One set of hands: the data's (ground truth) or a generated sample's.
#[derive(Clone, Debug)]
pub struct HandLayer {
    /// Per side, per scene frame: posed vertices (778, object frame), None where absent.
    pub vertices: [SideFrames; 2],
    /// Per side, per scene frame: 16 MANO joints then 5 fingertips.
    pub joints: [SideFrames; 2],
    /// frames × 1556: the correspondence weight w of each hand vertex.
    pub weight: Vec<f32>,
    /// frames × 1024: C of each object point, per hand.
    pub contact: Vec<f32>,
    /// frames × 1024: distance from each object point to the hand (NaN where absent).
    pub distance: Vec<f32>,
}

/// Everything one view shows.
#[derive(Clone, Debug)]
pub struct Scene {
    pub id: String,
    pub dataset: String,
    pub object_id: String,
    pub fps: f64,
    /// Clip frame of the scene's frame 0.
    pub first: usize,
    pub frames: usize,
    pub object: Object,
    /// Per scene frame: the object's world pose and articulation.
    pub poses: Vec<ObjectPose>,
    /// frames × 512: the object points o_q (object frame).
    pub points: Vec<[f64; 3]>,
    /// The data's hands (None for a sequence generated from a trajectory file).
    pub truth: Option<HandLayer>,
    /// (sample, seed, hands) of the generated folder.
    pub generated: Option<(u32, u64, HandLayer)>,
    pub hand_faces: [Vec<[u32; 3]>; 2],
    /// What the file's metadata record says.
    pub metadata: BTreeMap<String, String>,
}

impl Scene {
    /// The hands the object is coloured by: the generated ones when shown.
    pub fn primary(&self) -> &HandLayer {
        self.generated.as_ref().map(|g| &g.2).or(self.truth.as_ref()).expect("a scene has hands")
    }

    /// Nanoseconds of scene frame `f` (clip frame / fps).
    pub fn time_ns(&self, f: usize) -> u64 {
        ((self.first + f) as f64 * 1e9 / self.fps).round() as u64
    }

    /// The object's vertices in the object frame at scene frame `f`.
    pub fn object_vertices(&self, f: usize) -> Vec<[f64; 3]> {
        self.object.posed(self.poses[f].articulation)
    }

    /// Per object vertex at scene frame `f`: the larger hand's C at its nearest object
    /// point o_q (C lives on the 512 points; the mesh takes it from the nearest).
    pub fn object_contact(&self, f: usize, vertices: &[[f64; 3]]) -> Vec<f32> {
        let layer = self.primary();
        let points = &self.points[f * BPS_POINTS..(f + 1) * BPS_POINTS];
        let tree = KdTree::new(points);
        let c = &layer.contact[f * 2 * BPS_POINTS..(f + 1) * 2 * BPS_POINTS];
        vertices.iter().map(|v| tree.nearest(v).map_or(0.0, |(q, _)| c[q].max(c[BPS_POINTS + q]))).collect()
    }

    /// The scene frame with the largest summed correspondence weight of the primary hands
    /// (the frame where the hands touch the object most; the first on ties).
    pub fn contact_frame(&self) -> usize {
        let w = &self.primary().weight;
        let per = 2 * HAND_VERTICES;
        let sums: Vec<f64> =
            (0..self.frames).map(|f| w[f * per..(f + 1) * per].iter().map(|&x| f64::from(x)).sum()).collect();
        (0..self.frames).fold(0, |best, f| if sums[f] > sums[best] { f } else { best })
    }
}

fn floats<'a>(columns: &'a Columns, name: &str, path: &Path) -> Result<&'a [f32]> {
    match columns.get(name) {
        Some((_, Values::F32(v))) => Ok(v),
        _ => Err(bad(path, format!("column {name} is missing or not f32"))),
    }
}

fn bools<'a>(columns: &'a Columns, name: &str, path: &Path) -> Result<&'a [bool]> {
    match columns.get(name) {
        Some((_, Values::Bool(v))) => Ok(v),
        _ => Err(bad(path, format!("column {name} is missing or not bool"))),
    }
}

/// The 99-vector of one hand as MANO parameters (flat-mean, absolute rotations).
pub fn hand_params(v: &[f32], betas: &[f32]) -> HandParams {
    let six = |k: usize| -> [f64; 6] { std::array::from_fn(|a| f64::from(v[k + a])) };
    HandParams {
        betas: betas.iter().map(|&b| f64::from(b)).collect(),
        global_orient: Orient::Matrix(rotation::decode(&six(3))),
        hand_pose: HandPose::Matrices((0..15).map(|j| rotation::decode(&six(9 + 6 * j))).collect()),
        transl: [0, 1, 2].map(|a| f64::from(v[a])),
    }
}

/// Per scene frame: a side's points (vertices or joints), None where it is absent.
pub type SideFrames = Vec<Option<Vec<[f64; 3]>>>;

/// Poses side `s` of `frames` (a range of rows of `hand` / `betas` / `present`):
/// vertices and joints.
fn pose_side(
    model: &ManoModel,
    s: usize,
    rows: Range<usize>,
    hand: &[f32],
    betas: &[f32],
    present: &[bool],
) -> Result<(SideFrames, SideFrames)> {
    let used: Vec<usize> = rows.clone().filter(|&f| present[2 * f + s]).collect();
    let params: Vec<HandParams> = used
        .iter()
        .map(|&f| {
            let at = (2 * f + s) * HAND_VECTOR;
            let b = (2 * f + s) * HAND_BETAS;
            hand_params(&hand[at..at + HAND_VECTOR], &betas[b..b + HAND_BETAS])
        })
        .collect();
    if let Some(bad_frame) = params.iter().zip(&used).find(|(p, _)| !p.transl.iter().all(|x| x.is_finite())) {
        return Err(RunError::Config(format!("frame {}: the hand's translation is not finite", bad_frame.1)));
    }
    let options = ForwardOptions { flat_hand_mean: true, ..ForwardOptions::default() };
    let posed = model.forward_batch(&params, &options).map_err(|e| RunError::Config(format!("posing hands: {e}")))?;
    let mut vertices = vec![None; rows.len()];
    let mut joints = vec![None; rows.len()];
    for (out, &f) in posed.into_iter().zip(&used) {
        vertices[f - rows.start] = Some(out.vertices);
        joints[f - rows.start] = Some(out.joints);
    }
    Ok((vertices, joints))
}

/// Both sides' MANO models with the sequence's templates.
pub fn side_models(models: &HandModels, data: &PrepData, templates: &[Option<String>; 2]) -> Result<[ManoModel; 2]> {
    let mut out = [models.left.clone(), models.right.clone()];
    for (s, model) in out.iter_mut().enumerate() {
        if let Some(id) = &templates[s] {
            let t = data
                .templates
                .get(id)
                .ok_or_else(|| bad(&data.dir, format!("hand template {id} is not in hand_templates.parquet")))?;
            model.v_template = t.chunks_exact(3).map(|p| [p[0], p[1], p[2]].map(f64::from)).collect();
        }
    }
    Ok(out)
}

/// A hand layer from columns holding `hand`, `betas`, `hand_present`, `contact` and
/// `correspondence_weight`; `distance` is taken from the columns when they have it and
/// measured from the posed hands otherwise.
fn layer(
    models: &[ManoModel; 2],
    columns: &Columns,
    rows: Range<usize>,
    points: &[[f64; 3]],
    world: Option<&[ObjectPose]>,
    path: &Path,
) -> Result<HandLayer> {
    let hand = floats(columns, frames::HAND, path)?;
    let betas = floats(columns, frames::BETAS, path)?;
    let present = bools(columns, frames::HAND_PRESENT, path)?;
    let (mut left, mut right) = (
        pose_side(&models[0], 0, rows.clone(), hand, betas, present)?,
        pose_side(&models[1], 1, rows.clone(), hand, betas, present)?,
    );
    // hands stored in the world (frame = world): into the object frame the scene is in
    if let Some(poses) = world {
        for side in [&mut left.0, &mut left.1, &mut right.0, &mut right.1] {
            for (f, posed) in side.iter_mut().enumerate() {
                if let Some(points) = posed {
                    into_object_frame(points, &poses[f]);
                }
            }
        }
    }
    let cut = |v: &[f32], width: usize| v[rows.start * width..rows.end * width].to_vec();
    let weight = cut(floats(columns, frames::CORRESPONDENCE_WEIGHT, path)?, 2 * HAND_VERTICES);
    let contact = cut(floats(columns, frames::CONTACT, path)?, 2 * BPS_POINTS);
    let vertices = [left.0, right.0];
    let distance = match columns.get(frames::DISTANCE) {
        Some((_, Values::F32(d))) => cut(d, 2 * BPS_POINTS),
        _ => {
            let mut out = vec![f32::NAN; rows.len() * 2 * BPS_POINTS];
            for f in 0..rows.len() {
                for (s, side) in vertices.iter().enumerate() {
                    let Some(v) = &side[f] else { continue };
                    let tree = KdTree::new(v);
                    for q in 0..BPS_POINTS {
                        let d = tree.nearest(&points[f * BPS_POINTS + q]).map_or(f64::NAN, |(_, d2)| d2.sqrt());
                        out[(f * 2 + s) * BPS_POINTS + q] = d as f32;
                    }
                }
            }
            out
        }
    };
    Ok(HandLayer { vertices, joints: [left.1, right.1], weight, contact, distance })
}

/// World points of one frame into its object frame, `v ↦ Rᵀ (v − D)`.
fn into_object_frame(points: &mut [[f64; 3]], pose: &ObjectPose) {
    let rt = pose.rotation.transpose();
    for p in points.iter_mut() {
        *p = (rt * (Vector3::from(*p) - pose.translation)).into();
    }
}

fn poses_of(columns: &Columns, rows: Range<usize>, path: &Path) -> Result<Vec<ObjectPose>> {
    let r = floats(columns, frames::OBJECT_ROTATION, path)?;
    let t = floats(columns, frames::OBJECT_TRANSLATION, path)?;
    let a = floats(columns, frames::ARTICULATION, path)?;
    rows.map(|f| {
        let rotation = Matrix3::from_fn(|i, j| f64::from(r[9 * f + 3 * i + j]));
        let translation = Vector3::from_fn(|i, _| f64::from(t[3 * f + i]));
        let pose = ObjectPose { rotation, translation, articulation: f64::from(a[f]) };
        if !(rotation.iter().chain(translation.iter()).all(|x| x.is_finite()) && pose.articulation.is_finite()) {
            return Err(bad(path, format!("frame {f}: the object pose is not finite")));
        }
        Ok(pose)
    })
    .collect()
}

/// The object points o_q = b_q + c + X_q of stored BPS columns.
fn stored_points(columns: &Columns, basis: &[f32], rows: Range<usize>, path: &Path) -> Result<Vec<[f64; 3]>> {
    let (x, c) = (floats(columns, frames::BPS, path)?, floats(columns, frames::BPS_CENTER, path)?);
    let mut out = Vec::with_capacity(rows.len() * BPS_POINTS);
    for f in rows {
        for q in 0..BPS_POINTS {
            out.push(std::array::from_fn(|a| {
                f64::from(basis[3 * q + a]) + f64::from(c[3 * f + a]) + f64::from(x[(f * BPS_POINTS + q) * 3 + a])
            }));
        }
    }
    Ok(out)
}

fn unknown_sequence(id: &str, have: &[&str], place: &Path) -> RunError {
    let near = crate::sample::near_matches(id, have.iter().copied());
    let hint = if near.is_empty() { String::new() } else { format!("; did you mean {}?", near.join(", ")) };
    bad(place, format!("no sequence {id:?} ({} sequences){hint}", have.len()))
}

/// Gathers a scene from a prep output and optionally a generated folder.
pub fn load_scene(data: &PrepData, options: &ViewOptions) -> Result<Scene> {
    let id = options.sequence.as_str();
    let generated = match &options.generated {
        Some(dir) => {
            let manifest = GeneratedManifest::read(dir)?;
            if manifest.data.manifest_sha256 != data.identity.manifest_sha256 {
                return Err(bad(
                    dir,
                    format!(
                        "generated from data with manifest sha256 {}, but {} has {}: give that data with --data",
                        manifest.data.manifest_sha256,
                        data.dir.display(),
                        data.identity.manifest_sha256
                    ),
                ));
            }
            let Some(sequence) = manifest.sequences.iter().find(|s| s.id == id) else {
                let have: Vec<&str> = manifest.sequences.iter().map(|s| s.id.as_str()).collect();
                return Err(unknown_sequence(id, &have, dir));
            };
            Some((dir.clone(), manifest.clone(), sequence.clone()))
        }
        None => None,
    };
    // a clip (`sample --clip`): the data sequence it was cut from, from its first frame
    let clip = generated.as_ref().and_then(|g| g.2.clip.clone());
    let data_id = clip.as_ref().map_or(id, |c| c.sequence.as_str());
    let entry = data.sequences.iter().find(|s| s.id == data_id);
    if entry.is_none() && generated.as_ref().is_none_or(|g| g.2.source == "data") {
        let have: Vec<&str> = data.sequences.iter().map(|s| s.id.as_str()).collect();
        return Err(unknown_sequence(id, &have, &data.dir));
    }
    if let (Some(e), Some(c), Some((dir, _, g))) = (entry, &clip, &generated)
        && e.frames < c.start + g.frames
    {
        return Err(bad(
            dir,
            format!("{id}: frames {}..{} of {}, which has {} in the data", c.start, c.start + g.frames, e.id, e.frames),
        ));
    }
    let config = TrainConfig { hand_model: options.hand_model.clone(), ..Default::default() };
    let models = crate::run::hand_model_of(data, &config)?;
    let objects = crate::data::objects::read_objects(&data.dir)?;
    let (dataset, object_id, fps, n, templates) = match (entry, &generated) {
        (Some(e), Some((_, _, g))) if clip.is_some() => {
            (e.dataset.clone(), e.object.clone(), e.fps, g.frames, e.hand_template.clone())
        }
        (Some(e), _) => (e.dataset.clone(), e.object.clone(), e.fps, e.frames, e.hand_template.clone()),
        (None, Some((_, _, g))) => (g.dataset.clone(), g.object.clone(), g.fps, g.frames, g.hand_template.clone()),
        (None, None) => unreachable!("refused above"),
    };
    if !(fps.is_finite() && fps > 0.0) {
        return Err(bad(&data.dir, format!("{id}: fps {fps} is not positive")));
    }
    let object = match &generated {
        // a trajectory file's own mesh, from the generated folder's copy
        Some((dir, _, g)) if g.mesh.is_some() => crate::sample::generated::object_of(dir, g, &objects, &data.dir)?,
        _ => objects
            .get(&(dataset.clone(), object_id.clone()))
            .ok_or_else(|| {
                bad(&data.dir.join("objects.parquet"), format!("no object {dataset}/{object_id} (of {id})"))
            })?
            .clone(),
    };
    let rows = match options.frames {
        None => 0..n,
        Some((a, b)) => {
            let b = b.unwrap_or(n);
            if a >= b || b > n {
                return Err(RunError::Config(format!("--frames {a}..{b}: {id} has frames 0..{n}")));
            }
            a..b
        }
    };
    let basis = data.bases.get(&dataset).ok_or_else(|| bad(&data.dir, format!("no BPS basis for {dataset}")))?;
    let sides = side_models(&models, data, &templates)?;

    // the data's own hands and object
    let truth_columns = match entry {
        Some(e) => Some((
            e.shard.clone(),
            data::decode_sequence(
                e,
                &[
                    frames::HAND,
                    frames::BETAS,
                    frames::HAND_PRESENT,
                    frames::CONTACT,
                    frames::DISTANCE,
                    frames::CORRESPONDENCE_WEIGHT,
                    frames::BPS,
                    frames::BPS_CENTER,
                    frames::OBJECT_ROTATION,
                    frames::OBJECT_TRANSLATION,
                    frames::ARTICULATION,
                ],
            )?
            .columns
            .into_iter()
            .map(|(name, (width, values))| match &clip {
                // the clip's own frames (one past the data's end is refused above)
                Some(c) => (name, (width, values.window(width, c.start, n, n))),
                None => (name, (width, values)),
            })
            .collect(),
        )),
        None => None,
    };
    // the generated sample
    let sample_columns = match &generated {
        Some((dir, _, sequence)) => {
            let path = dir.join(&sequence.shard);
            let shard = generated::read_shard(&path, sequence.frames)?;
            if sequence.frames != n {
                return Err(bad(&path, format!("{} frames, but {id} has {n} in the data", sequence.frames)));
            }
            let wanted = options.sample.unwrap_or_else(|| shard.samples.first().map_or(0, |s| s.0));
            let Some((sample, seed, columns)) = shard.samples.into_iter().find(|s| s.0 == wanted) else {
                return Err(bad(
                    &path,
                    format!("no sample {wanted} of {id} (the folder has {} per sequence)", sequence.samples),
                ));
            };
            Some((path, sample, seed, columns))
        }
        None => None,
    };
    let world = data.identity.frame == pipeline::stages::canon::Frame::World;
    let (poses, points) = match (&truth_columns, &sample_columns) {
        (Some((path, c)), _) => {
            let poses = poses_of(c, rows.clone(), path)?;
            let mut points = stored_points(c, basis, rows.clone(), path)?;
            if world {
                for (f, pose) in poses.iter().enumerate() {
                    into_object_frame(&mut points[f * BPS_POINTS..(f + 1) * BPS_POINTS], pose);
                }
            }
            (poses, points)
        }
        (None, Some((path, _, _, c))) => {
            let poses = poses_of(c, rows.clone(), path)?;
            // the BPS the sample was conditioned on: its points in the scene's object frame
            let points = crate::sample::trajectory::bps_frames(&object, basis, &poses, data.identity.frame)
                .zip(&poses)
                .flat_map(|(f, pose)| {
                    let mut points = f.object_points;
                    if world {
                        into_object_frame(&mut points, pose);
                    }
                    points
                })
                .collect();
            (poses, points)
        }
        (None, None) => unreachable!("refused above"),
    };
    let truth = match &truth_columns {
        Some((path, c)) => Some(layer(&sides, c, rows.clone(), &points, world.then_some(&poses[..]), path)?),
        None => None,
    };
    let generated_layer = match &sample_columns {
        Some((path, sample, seed, c)) => {
            Some((*sample, *seed, layer(&sides, c, rows.clone(), &points, world.then_some(&poses[..]), path)?))
        }
        None => None,
    };

    let mut metadata = BTreeMap::new();
    let mut put = |k: &str, v: String| {
        metadata.insert(k.to_owned(), v);
    };
    put("sequence_id", id.to_owned());
    put("dataset", dataset.clone());
    put("object", object_id.clone());
    put("fps", format!("{fps}"));
    put("frames", format!("{}..{}", rows.start, rows.end));
    if let Some(c) = &clip {
        // a clip's frames count from its first frame in the data sequence
        put("clip_sequence", c.sequence.clone());
        put("clip_start", c.start.to_string());
    }
    put("schema_version", data.identity.schema_version.clone());
    put("data_frame", data.identity.frame.to_string());
    put("data_dir", data.dir.display().to_string());
    put("data_manifest_sha256", data.identity.manifest_sha256.clone());
    put("data_config_hash", data.manifest.config_hash.clone());
    put("hand_model_hash", data.manifest.hand_model_hash.clone());
    put("embedding_hash", data.identity.embedding_hash.clone());
    put("manidext_version", env!("CARGO_PKG_VERSION").to_owned());
    put("coordinates", "metres; meshes, points and joints in the frame `object`; /tf gives its world pose".into());
    if let (Some((dir, manifest, sequence)), Some((_, sample, seed, _))) = (&generated, &sample_columns) {
        put("generated_dir", dir.display().to_string());
        put("generated_source", sequence.source.clone());
        put("generated_sample", sample.to_string());
        put("generated_seed", seed.to_string());
        put("generated_shard_sha256", sequence.sha256.clone());
        put("generated_gt_contact", manifest.gt_contact.to_string());
        for (stage, run) in [("stage1", &manifest.stage1), ("stage2", &manifest.stage2)] {
            put(&format!("{stage}_config_hash"), run.config_hash.clone());
            put(&format!("{stage}_model_sha256"), run.model_sha256.clone());
            put(&format!("{stage}_checkpoint_step"), run.checkpoint_step.to_string());
            put(&format!("{stage}_steps"), run.steps.to_string());
        }
    }
    Ok(Scene {
        id: id.to_owned(),
        dataset,
        object_id,
        fps,
        first: rows.start,
        frames: rows.len(),
        object,
        poses,
        points,
        truth,
        generated: generated_layer,
        hand_faces: [models.left.faces.clone(), models.right.faces.clone()],
        metadata,
    })
}
