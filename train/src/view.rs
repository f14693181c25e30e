//! `manidext view`: one sequence of a prep output, and optionally one sample of its
//! generated hands, as an MCAP file for Foxglove (and Rerun), or as a still image
//! ([`crate::render`]).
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

use crate::data::{self, Columns, PrepData, Values};
use crate::generated::{self, GeneratedManifest};
use crate::objects::Object;
use crate::run::{RunError, TrainConfig};
use foxglove::messages::{
    Color, FrameTransform, FrameTransforms, PackedElementField, Point3, PointCloud, Pose, Quaternion, SceneEntity,
    SceneEntityDeletion, SceneUpdate, Timestamp, TriangleListPrimitive, Vector3 as FoxVector3,
    packed_element_field::NumericType, scene_entity_deletion,
};
use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use pipeline::geometry::kdtree::KdTree;
use pipeline::geometry::rotation;
use pipeline::hand::{ForwardOptions, HandModels, HandParams, ManoModel, Orient, Pose as HandPose};
use pipeline::stages::canon::ObjectPose;
use schemas::tables::frames;
use schemas::{BPS_POINTS, HAND_BETAS, HAND_JOINTS_WITH_TIPS, HAND_VECTOR, HAND_VERTICES};
use std::collections::BTreeMap;
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::ops::Range;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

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
fn side_models(models: &HandModels, data: &PrepData, templates: &[Option<String>; 2]) -> Result<[ManoModel; 2]> {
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
    path: &Path,
) -> Result<HandLayer> {
    let hand = floats(columns, frames::HAND, path)?;
    let betas = floats(columns, frames::BETAS, path)?;
    let present = bools(columns, frames::HAND_PRESENT, path)?;
    let (left, right) = (
        pose_side(&models[0], 0, rows.clone(), hand, betas, present)?,
        pose_side(&models[1], 1, rows.clone(), hand, betas, present)?,
    );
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
    let entry = data.sequences.iter().find(|s| s.id == id);
    if entry.is_none() && generated.as_ref().is_none_or(|g| g.2.source == "data") {
        let have: Vec<&str> = data.sequences.iter().map(|s| s.id.as_str()).collect();
        return Err(unknown_sequence(id, &have, &data.dir));
    }
    let config = TrainConfig { hand_model: options.hand_model.clone(), ..Default::default() };
    let models = crate::run::hand_model_of(data, &config)?;
    let objects = crate::objects::read_objects(&data.dir)?;
    let (dataset, object_id, fps, n, templates) = match (entry, &generated) {
        (Some(e), _) => (e.dataset.clone(), e.object.clone(), e.fps, e.frames, e.hand_template.clone()),
        (None, Some((_, _, g))) => (g.dataset.clone(), g.object.clone(), g.fps, g.frames, g.hand_template.clone()),
        (None, None) => unreachable!("refused above"),
    };
    if !(fps.is_finite() && fps > 0.0) {
        return Err(bad(&data.dir, format!("{id}: fps {fps} is not positive")));
    }
    let object = objects
        .get(&(dataset.clone(), object_id.clone()))
        .ok_or_else(|| bad(&data.dir.join("objects.parquet"), format!("no object {dataset}/{object_id} (of {id})")))?
        .clone();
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
            .columns,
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
    let (poses, points) = match (&truth_columns, &sample_columns) {
        (Some((path, c)), _) => (poses_of(c, rows.clone(), path)?, stored_points(c, basis, rows.clone(), path)?),
        (None, Some((path, _, _, c))) => {
            let poses = poses_of(c, rows.clone(), path)?;
            let points = crate::trajectory::bps_frames(&object, basis, &poses).flat_map(|f| f.object_points).collect();
            (poses, points)
        }
        (None, None) => unreachable!("refused above"),
    };
    let truth = match &truth_columns {
        Some((path, c)) => Some(layer(&sides, c, rows.clone(), &points, path)?),
        None => None,
    };
    let generated_layer = match &sample_columns {
        Some((path, sample, seed, c)) => Some((*sample, *seed, layer(&sides, c, rows.clone(), &points, path)?)),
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
    put("schema_version", data.identity.schema_version.clone());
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

/// An RGBA colour in 0..1.
pub type Rgba = [f64; 4];

/// The object's colour without contact.
pub const OBJECT_COLOUR: Rgba = [0.72, 0.74, 0.78, 1.0];
/// The data's hands without contact.
pub const HAND_COLOUR: Rgba = [0.93, 0.78, 0.66, 1.0];
/// Generated hands without contact.
pub const GENERATED_COLOUR: Rgba = [0.55, 0.72, 0.95, 1.0];
/// Full contact (C or w = 1).
pub const CONTACT_COLOUR: Rgba = [0.86, 0.08, 0.12, 1.0];

/// `base` blended towards [`CONTACT_COLOUR`] by `v` (clamped to 0..1; NaN counts as 0).
pub fn contact_colour(base: Rgba, v: f32) -> Rgba {
    let t = if v.is_finite() { f64::from(v).clamp(0.0, 1.0) } else { 0.0 };
    std::array::from_fn(|a| base[a] + (CONTACT_COLOUR[a] - base[a]) * t)
}

/// A `Write + Seek` that remembers its first error: foxglove's sink logs write errors
/// and goes on, so the caller asks this after closing.
struct Checked<W> {
    inner: W,
    error: Arc<Mutex<Option<std::io::Error>>>,
}

impl<W> Checked<W> {
    fn keep<T>(&self, r: std::io::Result<T>) -> std::io::Result<T> {
        if let Err(e) = &r {
            let mut slot = self.error.lock().expect("error slot");
            if slot.is_none() {
                *slot = Some(std::io::Error::new(e.kind(), e.to_string()));
            }
        }
        r
    }
}

impl<W: Write> Write for Checked<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let r = self.inner.write(buf);
        self.keep(r)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        let r = self.inner.flush();
        self.keep(r)
    }
}

impl<W: Seek> Seek for Checked<W> {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        let r = self.inner.seek(pos);
        self.keep(r)
    }
}

/// Removes a temporary file unless disarmed.
struct Partial(Option<PathBuf>);

impl Drop for Partial {
    fn drop(&mut self) {
        if let Some(p) = self.0.take() {
            let _ = std::fs::remove_file(p);
        }
    }
}

/// What [`write_mcap`] wrote.
#[derive(Clone, Debug, PartialEq)]
pub struct McapStats {
    pub bytes: u64,
    pub messages: u64,
    pub frames: usize,
}

/// Largest uncompressed chunk the writer opens (a chunk closes after the message that
/// crosses it; one frame's largest message is well under 1 MiB, so chunks stay ≤ 4 MiB).
pub const CHUNK_BYTES: u64 = 2 << 20;

fn timestamp(ns: u64) -> Timestamp {
    Timestamp::new((ns / 1_000_000_000) as u32, (ns % 1_000_000_000) as u32)
}

fn colour(c: Rgba) -> Color {
    Color { r: c[0], g: c[1], b: c[2], a: c[3] }
}

fn identity_pose() -> Pose {
    Pose {
        position: Some(FoxVector3 { x: 0.0, y: 0.0, z: 0.0 }),
        orientation: Some(Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 }),
    }
}

fn mesh_entity(id: &str, ns: u64, vertices: &[[f64; 3]], colours: Vec<Color>, faces: &[[u32; 3]]) -> SceneEntity {
    SceneEntity {
        timestamp: Some(timestamp(ns)),
        frame_id: "object".into(),
        id: id.into(),
        frame_locked: true,
        triangles: vec![TriangleListPrimitive {
            pose: Some(identity_pose()),
            points: vertices.iter().map(|p| Point3 { x: p[0], y: p[1], z: p[2] }).collect(),
            color: None,
            colors: colours,
            indices: faces.iter().flatten().copied().collect(),
        }],
        ..Default::default()
    }
}

fn field(name: &str, offset: u32, kind: NumericType) -> PackedElementField {
    PackedElementField { name: name.into(), offset, r#type: kind as i32 }
}

/// The 512 object points of scene frame `f` with both hands' C and distance.
fn points_cloud(scene: &Scene, layer: &HandLayer, f: usize, ns: u64) -> PointCloud {
    const STRIDE: usize = 32;
    let mut data = Vec::with_capacity(BPS_POINTS * STRIDE);
    for q in 0..BPS_POINTS {
        let p = scene.points[f * BPS_POINTS + q];
        let c = [0, 1].map(|s| layer.contact[(f * 2 + s) * BPS_POINTS + q]);
        let d = [0, 1].map(|s| layer.distance[(f * 2 + s) * BPS_POINTS + q]);
        for x in [p[0] as f32, p[1] as f32, p[2] as f32, c[0], c[1], c[0].max(c[1]), d[0], d[1]] {
            data.extend_from_slice(&x.to_le_bytes());
        }
    }
    PointCloud {
        timestamp: Some(timestamp(ns)),
        frame_id: "object".into(),
        pose: Some(identity_pose()),
        point_stride: STRIDE as u32,
        fields: ["x", "y", "z", "contact_left", "contact_right", "contact", "distance_left", "distance_right"]
            .iter()
            .enumerate()
            .map(|(k, name)| field(name, 4 * k as u32, NumericType::Float32))
            .collect(),
        data: data.into(),
    }
}

/// Both hands' joints of scene frame `f` (absent hands left out).
fn joints_cloud(layer: &HandLayer, f: usize, ns: u64) -> PointCloud {
    const STRIDE: usize = 16;
    let mut data = Vec::with_capacity(2 * HAND_JOINTS_WITH_TIPS * STRIDE);
    for (s, side) in layer.joints.iter().enumerate() {
        let Some(joints) = &side[f] else { continue };
        for (j, p) in joints.iter().enumerate() {
            for x in [p[0] as f32, p[1] as f32, p[2] as f32] {
                data.extend_from_slice(&x.to_le_bytes());
            }
            data.extend_from_slice(&[s as u8, j as u8, 0, 0]);
        }
    }
    PointCloud {
        timestamp: Some(timestamp(ns)),
        frame_id: "object".into(),
        pose: Some(identity_pose()),
        point_stride: STRIDE as u32,
        fields: vec![
            field("x", 0, NumericType::Float32),
            field("y", 4, NumericType::Float32),
            field("z", 8, NumericType::Float32),
            field("side", 12, NumericType::Uint8),
            field("joint", 13, NumericType::Uint8),
        ],
        data: data.into(),
    }
}

/// Both hands of scene frame `f`, coloured by their correspondence weight; an absent hand
/// is deleted (so a viewer never keeps showing an old one).
fn hands_update(scene: &Scene, layer: &HandLayer, base: Rgba, f: usize, ns: u64) -> SceneUpdate {
    let mut update = SceneUpdate::default();
    for (s, name) in ["left_hand", "right_hand"].iter().enumerate() {
        match &layer.vertices[s][f] {
            Some(v) => {
                let w = &layer.weight[(f * 2 + s) * HAND_VERTICES..(f * 2 + s + 1) * HAND_VERTICES];
                let colours = w.iter().map(|&x| colour(contact_colour(base, x))).collect();
                update.entities.push(mesh_entity(name, ns, v, colours, &scene.hand_faces[s]));
            }
            None => update.deletions.push(SceneEntityDeletion {
                timestamp: Some(timestamp(ns)),
                r#type: scene_entity_deletion::Type::MatchingId as i32,
                id: (*name).into(),
            }),
        }
    }
    update
}

fn transform(scene: &Scene, frame: Frame, f: usize, ns: u64) -> FrameTransforms {
    let pose = &scene.poses[f];
    let (parent, child, q, t) = match frame {
        // the stored rotation is f32, so nearly orthonormal: from_matrix takes the nearest
        Frame::World => ("world", "object", UnitQuaternion::from_matrix(&pose.rotation), pose.translation),
        Frame::Object => {
            let q = UnitQuaternion::from_matrix(&pose.rotation).inverse();
            ("object", "world", q, -(q * pose.translation))
        }
    };
    FrameTransforms {
        transforms: vec![FrameTransform {
            timestamp: Some(timestamp(ns)),
            parent_frame_id: parent.into(),
            child_frame_id: child.into(),
            translation: Some(FoxVector3 { x: t.x, y: t.y, z: t.z }),
            rotation: Some(Quaternion { x: q.i, y: q.j, z: q.k, w: q.w }),
        }],
    }
}

/// Writes `scene` to `path` as an indexed, chunked, zstd MCAP. The file appears whole or
/// not at all: it is written next to `path` under a temporary name, synced and renamed.
/// A missing parent folder is created.
pub fn write_mcap(scene: &Scene, frame: Frame, path: &Path) -> Result<McapStats> {
    let name = path.file_name().ok_or_else(|| bad(path, "not a file name"))?.to_string_lossy().into_owned();
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_owned(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&dir).map_err(|e| bad(&dir, format!("cannot create the output folder: {e}")))?;
    let temp = dir.join(format!(".{name}.partial"));
    let file = std::fs::File::create(&temp).map_err(|e| bad(&temp, format!("cannot create: {e}")))?;
    let mut partial = Partial(Some(temp.clone()));
    let error = Arc::new(Mutex::new(None));
    let writer = Checked { inner: BufWriter::with_capacity(1 << 20, file), error: error.clone() };

    let context = foxglove::Context::new();
    let options = foxglove::McapWriteOptions::new()
        .compression(Some(foxglove::McapCompression::Zstd))
        .chunk_size(Some(CHUNK_BYTES))
        // single-threaded compression: the same bytes on every machine
        .compression_threads(0)
        .profile("");
    let handle = context
        .mcap_writer_with_options(options)
        .create(writer)
        .map_err(|e| bad(&temp, format!("cannot start the MCAP file: {e}")))?;
    let fail = |e: foxglove::FoxgloveError| bad(&temp, e.to_string());
    handle.write_metadata("manidext", scene.metadata.clone()).map_err(fail)?;

    let tf = context.channel_builder("/tf").build::<FrameTransforms>();
    let object = context.channel_builder("/object").build::<SceneUpdate>();
    struct Topics {
        hands: foxglove::Channel<SceneUpdate>,
        joints: foxglove::Channel<PointCloud>,
        points: foxglove::Channel<PointCloud>,
    }
    let topics = |prefix: &str| Topics {
        hands: context.channel_builder(format!("{prefix}/hands")).build(),
        joints: context.channel_builder(format!("{prefix}/hands/joints")).build(),
        points: context.channel_builder(format!("{prefix}/object/points")).build(),
    };
    let layers: Vec<(&HandLayer, Rgba, Topics)> = scene
        .truth
        .iter()
        .map(|l| (l, HAND_COLOUR, topics("")))
        .chain(scene.generated.iter().map(|g| (&g.2, GENERATED_COLOUR, topics("/generated"))))
        .collect();
    let mut messages = 0u64;
    for f in 0..scene.frames {
        let ns = scene.time_ns(f);
        tf.log_with_time(&transform(scene, frame, f, ns), ns);
        let vertices = scene.object_vertices(f);
        let colours =
            scene.object_contact(f, &vertices).iter().map(|&c| colour(contact_colour(OBJECT_COLOUR, c))).collect();
        let mesh = mesh_entity("object", ns, &vertices, colours, &scene.object.model.faces);
        object.log_with_time(&SceneUpdate { deletions: vec![], entities: vec![mesh] }, ns);
        messages += 2;
        for (layer, base, t) in &layers {
            t.hands.log_with_time(&hands_update(scene, layer, *base, f, ns), ns);
            t.joints.log_with_time(&joints_cloud(layer, f, ns), ns);
            t.points.log_with_time(&points_cloud(scene, layer, f, ns), ns);
            messages += 3;
        }
        if let Some(e) = error.lock().expect("error slot").take() {
            return Err(bad(&temp, format!("write failed at frame {}: {e}", scene.first + f)));
        }
    }
    let writer = handle.close().map_err(fail)?;
    if let Some(e) = error.lock().expect("error slot").take() {
        return Err(bad(&temp, format!("write failed: {e}")));
    }
    let file = writer.inner.into_inner().map_err(|e| bad(&temp, e.error().to_string()))?;
    file.sync_all().map_err(|e| bad(&temp, e.to_string()))?;
    let bytes = file.metadata().map_err(|e| bad(&temp, e.to_string()))?.len();
    drop(file);
    std::fs::rename(&temp, path).map_err(|e| bad(path, format!("cannot move the finished file here: {e}")))?;
    partial.0 = None;
    Ok(McapStats { bytes, messages, frames: scene.frames })
}

/// The default output of a view: `out/view/<id>.<extension>`, the id's unsafe characters
/// replaced ([`generated::safe_name`]).
pub fn default_output(id: &str, extension: &str) -> PathBuf {
    PathBuf::from("out/view").join(format!("{}.{extension}", generated::safe_name(id)))
}
