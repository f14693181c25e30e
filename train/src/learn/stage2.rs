//! Stage 2 (paper §5.3, eq. 9; METHOD.md §6; TRAINING.md, Stage 2): both hands' 99-vectors
//! `z = [left | right]` (198 per frame) diffused, conditioned on ψ, the contact information
//! I = (C, E_map) and the residual `r_i = w_i (h_i(z_t) − o_{j*(i)})` of the current noisy
//! hands (MANO of z_t in natural units, no gradient), each part switched by the config (the baselines of the
//! paper's Tab. 2 are configs of this one stage).
//!
//! Normalisation ([`crate::learn::normalise`]; [`Stage2::statistic_specs`]): z is diffused
//! standardised (0 for absent hands) and the network takes the condition standardised; the
//! residual is taken of the noisy hands in natural units (MANO of the denormalised z_t).
//!
//! Masking augmentation (drawn from the step's counter generator): with `mask_sample`
//! (0.2) a sample's contact information (C, E_map and the residual's weights) is zeroed,
//! otherwise each frame's with `mask_frame` (0.3). It masks the condition only; the losses
//! are always supervised by the ground truth.
//!
//! Losses over valid frames and present hands, in natural units (the network's output
//! denormalised, [`Stage2::output_loss`]), each weighted by its λ; each is computed and
//! logged also where its λ is 0 (it then adds nothing), but penetration, which is only
//! computed from `pen_start` and where its λ is > 0:
//! - data: `‖ẑ − z‖²`, the mean over the hands' values (MDM's masked L2);
//! - joints: `‖F(ẑ) − F(z)‖²` over the 21 MANO joints, mean over coordinates;
//! - velocity: the same of `F_{l+1} − F_l`, over pairs of valid frames;
//! - attraction: `Σ_i w_i ‖h_i(ẑ) − h_i(z)‖ / Σ_i w_i` (0 when no weight);
//! - consistency: `Σ_j C_j |‖h_{i*(j)}(ẑ) − o_j‖ − P2D(C_j)| / Σ_j C_j`, `P2D(C) =
//!   √(−2σ_c² ln max(C, 1e−6))`, σ_c the prep's contact σ. `i*(j) = argmin_i ‖E_i −
//!   E_map_j‖`: with the ground-truth maps E_map_j = E_{nearest_vertex(j)}, so i* is the
//!   shards' `nearest_vertex` (for an embedding with distinct rows, checked at start; the
//!   `parts` table's tied rows: [`distinct_rows`]);
//! - penetration (from `pen_start`): points of a dense sample of the object's surface
//!   (`surface_points`, 2 048, area-weighted, seeded by the object's id, parts posed per
//!   frame; [`Stage2::with_objects`]) inside the hand, by ray parity on the hand closed at
//!   the wrist (the solid Pen voxelises, [`inside_points`]; found without gradient on the
//!   CPU), contribute `‖o_j − h_nn‖` for their nearest hand vertex h_nn (an exact kd-tree
//!   search; gathered again with gradient): the mean over a hand's inside points, then over
//!   the batch's hands (0 for a hand with none), so that one deep hand does not outweigh
//!   the batch. The 512 BPS points lie 4–6 cm apart on ARCTIC objects: a finger sunk
//!   between two of them was free. METHOD.md and TRAINING.md name GraspTTA's test, the
//!   sign of the nearest vertex's normal `(h_nn − o_j)·n_nn > 0`; on two grasping hands of
//!   the sample it called 706 of 22 700 points outside the hand inside, 351 of them more
//!   than 1 cm from its surface and up to 3.5 cm (beyond the open wrist, whose rim normals
//!   point sideways), so the loss uses the metric's solid instead (`tests/stage2.rs` checks
//!   it against the winding number).

use crate::data::objects::{Object, SurfaceSample};
use crate::data::{Values, Window};
use crate::learn::mano::{HAND, JOINTS, Mano, Shaped};
use crate::learn::normalise::{Accumulator, Normalisers, Part, SegmentSpec, Statistics};
use crate::learn::reduce;
use burn::tensor::{Bool, Device, Int, Tensor, TensorData};
use pipeline::geometry::rng::SplitMix64;
use pipeline::geometry::solid::{Closure, Solid};
use pipeline::stages::canon::Frame;
use schemas::tables::frames;
use schemas::{BPS_POINTS, HAND_BETAS, HAND_VERTICES};
use serde::{Deserialize, Serialize};

/// The columns stage 2 reads from the shards (the object's pose: ψ and the penetration
/// term's object in the world frame).
pub const COLUMNS: [&str; 15] = [
    frames::BPS,
    frames::ANGULAR_VELOCITY,
    frames::LINEAR_VELOCITY,
    frames::ARTICULATION_VELOCITY,
    frames::BPS_CENTER,
    frames::CONTACT,
    frames::NEAREST_VERTEX,
    frames::HAND,
    frames::BETAS,
    frames::CORRESPONDENCE,
    frames::CORRESPONDENCE_WEIGHT,
    frames::HAND_PRESENT,
    frames::ARTICULATION,
    frames::OBJECT_ROTATION,
    frames::OBJECT_TRANSLATION,
];

/// The loss terms, in `metrics.parquet` order (`loss_<term>`).
pub const TERMS: [&str; 6] = ["data", "joints", "velocity", "attraction", "consistency", "penetration"];

/// Values per frame of the target: both hands.
pub const TARGET: usize = 2 * HAND;

/// Windows of the train split whose residuals give its σ (window `i·n/256` of the n in the
/// statistics' order, i < 256: spread over the whole split): each costs two MANO passes.
pub const RESIDUAL_STATISTICS_WINDOWS: usize = 256;

const POINTS: usize = 2 * BPS_POINTS;
const V: usize = HAND_VERTICES;

/// λ of the six terms (paper eq. 9, which gives no values). The defaults put each
/// weighted term within 10× of the data term at step 0 on the sample (METHOD.md §6): the
/// unweighted terms at step 0, over 16 batches of the tiny model and 6 of the paper's, are
/// data 0.16 / 0.17, joints 0.019 / 0.019 (m²), velocity 0.0050 / 0.0050 (m²), attraction
/// 0.14 / 0.10 (m), consistency 0.12 / 0.082 (m), penetration 0.0033 / 0.0041 (m), so
/// joints 10, velocity 20, penetration 20 and the rest 1 (`tests/normalise.rs` checks the
/// ratios on the sample).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Stage2Weights {
    pub data: f64,
    pub joints: f64,
    pub velocity: f64,
    pub attraction: f64,
    pub consistency: f64,
    pub penetration: f64,
}

impl Default for Stage2Weights {
    fn default() -> Self {
        Stage2Weights { data: 1.0, joints: 10.0, velocity: 20.0, attraction: 1.0, consistency: 1.0, penetration: 20.0 }
    }
}

impl Stage2Weights {
    pub fn as_array(&self) -> [f64; 6] {
        [self.data, self.joints, self.velocity, self.attraction, self.consistency, self.penetration]
    }
}

/// Stage 2's settings (`[stage2]` of a training config). The defaults are ManiDext's.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Stage2Config {
    /// C in the condition.
    pub contact: bool,
    /// E_map in the condition.
    pub embedding: bool,
    /// The residual r_t in the condition.
    pub residual: bool,
    /// Probability that a sample's contact information is zeroed.
    pub mask_sample: f64,
    /// Otherwise, probability that a frame's is.
    pub mask_frame: f64,
    /// First step of the penetration loss: a fraction of the run's steps when ≤ 1 (paper:
    /// 250k of 300k), else a step. Resolved to a step when a run starts
    /// (`run.json`'s `pen_start_step`).
    pub pen_start: f64,
    /// Points on each object's surface the penetration term tests (area-weighted, seeded
    /// by the object's id, parts posed per frame; METHOD.md §6: 2 048).
    pub surface_points: usize,
    pub loss: Stage2Weights,
    /// The resolved first step, set by the training loop from `run.json` (never read from
    /// or written to a config file, not part of the config's hash).
    #[serde(skip)]
    pub pen_start_at: Option<u64>,
}

impl Default for Stage2Config {
    fn default() -> Self {
        Stage2Config {
            contact: true,
            embedding: true,
            residual: true,
            mask_sample: 0.2,
            mask_frame: 0.3,
            pen_start: 250.0 / 300.0,
            surface_points: 2048,
            loss: Stage2Weights::default(),
            pen_start_at: None,
        }
    }
}

impl Stage2Config {
    pub fn validate(&self) -> Result<(), String> {
        for (name, p) in [("mask_sample", self.mask_sample), ("mask_frame", self.mask_frame)] {
            if !(0.0..=1.0).contains(&p) {
                return Err(format!("stage2.{name} = {p} must lie in [0, 1]"));
            }
        }
        if !(self.pen_start.is_finite() && self.pen_start >= 0.0) {
            return Err(format!("stage2.pen_start = {} must be a fraction or a step", self.pen_start));
        }
        if let Some((i, w)) = self.loss.as_array().iter().enumerate().find(|(_, w)| !(w.is_finite() && **w >= 0.0)) {
            return Err(format!("stage2.loss.{} = {w} must be a non-negative number", TERMS[i]));
        }
        if self.surface_points == 0 {
            return Err("stage2.surface_points must be at least 1: the penetration term tests them".into());
        }
        if self.residual && !self.embedding {
            return Err("stage2.residual needs stage2.embedding: the residual's weights come from the maps".into());
        }
        Ok(())
    }

    /// Values per frame of the condition for an embedding of width `dim`.
    pub fn condition_width(&self, dim: usize) -> usize {
        crate::learn::stage1::CONDITION
            + if self.contact { POINTS } else { 0 }
            + if self.embedding { POINTS * dim } else { 0 }
            + if self.residual { 2 * V * 3 } else { 0 }
    }

    /// The step from which the penetration term counts, for a run of `steps`: the resolved
    /// step when the loop has set it, else `pen_start` of `steps`.
    pub fn pen_start_step(&self, steps: u64) -> u64 {
        if let Some(step) = self.pen_start_at {
            return step;
        }
        if self.pen_start <= 1.0 { (self.pen_start * steps as f64).round() as u64 } else { self.pen_start as u64 }
    }
}

/// The masking augmentation of one batch: per sample and frame, 1 where the contact
/// information stays, 0 where it is zeroed.
pub fn masking(rng: &mut SplitMix64, samples: usize, length: usize, p_sample: f64, p_frame: f64) -> Vec<f32> {
    let mut keep = Vec::with_capacity(samples * length);
    let mut u = || rng.next_53() / (1u64 << 53) as f64;
    for _ in 0..samples {
        let whole = u() < p_sample;
        for _ in 0..length {
            let frame = u() < p_frame;
            keep.push(if whole || frame { 0.0 } else { 1.0 });
        }
    }
    keep
}

/// `P2D(C) = √(−2σ² ln max(C, 1e−6))`: the distance at which the contact model gives C.
pub fn p2d(c: f32, sigma: f64) -> f32 {
    (-2.0 * sigma * sigma * f64::from(c).max(1e-6).ln()).max(0.0).sqrt() as f32
}

/// A batch as stage 2 trains on it (N = B·L hands per side).
#[derive(Clone, Debug)]
pub struct Stage2Batch {
    /// z, `[B, L, 198]`, zero for padded frames and absent hands.
    pub z: Tensor<3>,
    /// ψ, `[B, L, 1546]`.
    pub psi: Tensor<3>,
    /// C `[B, L, 1024]` and E_map `[B, L, 1024·d]`, zero where unused, E_map zero where
    /// C ≤ 0.5 (gated by contact, as stage 1's target and samples are).
    pub contact: Tensor<3>,
    pub embedding_map: Tensor<3>,
    /// Object points o_q in the object frame, `[B·L·512, 3]`.
    pub objects: Tensor<2>,
    /// Per side: j*(i) as rows of `objects`, `[N·778]`; w_i `[N, 778]` (0 where unused).
    pub correspondence: [Tensor<1, Int>; 2],
    pub weights: [Tensor<2>; 2],
    /// Per side: i*(j) = nearest_vertex as rows of the side's `[N·778, 3]` vertices, `[N·512]`.
    pub nearest: [Tensor<1, Int>; 2],
    /// Per side: C and P2D(C) per point `[N, 512]` (0 where unused).
    pub side_contact: [Tensor<2>; 2],
    pub p2d: [Tensor<2>; 2],
    /// Per side: 1 for valid frames with the hand present, `[N]`; the count.
    pub hand_mask: [Tensor<1>; 2],
    pub hands: f64,
    /// Per side: both frames l and l+1 used, `[B, L−1]`; the count.
    pub pair_mask: [Tensor<2>; 2],
    pub pairs: f64,
    /// Per side: the hands' shapes (template and betas of the shards).
    pub shaped: [Shaped; 2],
    /// `[B, L]`, false on padded frames.
    pub valid: Tensor<2, Bool>,
    /// Per frame (N): the object's surface sample (its index in the stage) and the frame's
    /// articulation angle; None without one.
    pub surface: Vec<Option<SurfaceAt>>,
}

/// The loss terms of one batch, in [`TERMS`] order, and their weighted total.
#[derive(Clone, Debug)]
pub struct Stage2Loss {
    pub total: Tensor<1>,
    pub terms: Vec<Tensor<1>>,
}

/// An object, its surface sample and, for a rigid one, the sample posed once.
type Surface = (Object, SurfaceSample, Option<Vec<[f64; 3]>>);

/// Stage 2's constants on one device.
#[derive(Clone, Debug)]
pub struct Stage2 {
    pub config: Stage2Config,
    embedding: Tensor<2>,
    dim: usize,
    mano: [Mano; 2],
    /// Per side: the model's v_template (778 × 3), for hands without a personal template.
    v_template: [Vec<f32>; 2],
    /// Per side: the fan that closes the mesh's wrist (the penetration term's solid).
    closures: [Closure; 2],
    /// The objects and their surface samples (the penetration term's points), by
    /// (dataset, object id), and their index in `surfaces`.
    surfaces: Vec<Surface>,
    surface_index: std::collections::BTreeMap<(String, String), usize>,
    sigma: f64,
    /// The frame of the hands and ψ (the data's, `PrepData::identity.frame`).
    frame: Frame,
    /// The standardisation of z and of the condition (the identity until
    /// [`Stage2::set_statistics`]).
    norm: Normalisers,
}

/// Where a frame's penetration points come from: surface sample `object` at articulation
/// `angle`, in the object frame, or (the world frame) moved into the world by the
/// frame's object pose `v ↦ R v + D`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SurfaceAt {
    pub object: usize,
    pub angle: f64,
    pub pose: Option<([f64; 9], [f64; 3])>,
}

fn floats<'a>(w: &'a Window, name: &str) -> &'a [f32] {
    match &w.columns[name].1 {
        Values::F32(v) => v,
        _ => panic!("{name} is read as f32"),
    }
}

fn u16s<'a>(w: &'a Window, name: &str) -> &'a [u16] {
    match &w.columns[name].1 {
        Values::U16(v) => v,
        _ => panic!("{name} is read as u16"),
    }
}

/// What a window needs besides its columns: its dataset's BPS basis and its hands' templates.
pub struct WindowContext<'a> {
    pub basis: &'a [f32],
    pub templates: [Option<&'a [f32]>; 2],
    /// The object's (dataset, id), for the penetration term's surface points (None: no
    /// penetration term for the window, as in sampling).
    pub object: Option<(&'a str, &'a str)>,
}

/// Stage 2's correspondences from maps that come from elsewhere (stage 1's samples), by
/// METHOD.md §4's rule: for each hand vertex i, `j*(i) = argmin_j ‖E_i − E_map_j‖` over the
/// object points with `C_j > 0.5` (equal distances to the largest `C_j`, then the lowest j),
/// `w_i = exp(−‖E_i − E_map_{j*}‖) · C_{j*}`; with no point above 0.5 every weight is 0
/// (and j* = 0). `embedding` is E (V × d), `contact` C (P), `embedding_map` E_map (P × d).
pub fn correspondence_from_maps(
    embedding: &[f32],
    dim: usize,
    contact: &[f32],
    embedding_map: &[f32],
) -> (Vec<u16>, Vec<f32>) {
    let v = embedding.len() / dim;
    let mut order: Vec<usize> = (0..contact.len()).filter(|&j| contact[j] > 0.5).collect();
    // tie-break order: a later candidate replaces only at a strictly smaller distance
    order.sort_by(|&a, &b| contact[b].total_cmp(&contact[a]).then(a.cmp(&b)));
    let mut correspondence = vec![0u16; v];
    let mut weight = vec![0f32; v];
    if order.is_empty() {
        return (correspondence, weight);
    }
    for i in 0..v {
        let e = &embedding[i * dim..(i + 1) * dim];
        let mut best = (usize::MAX, f32::INFINITY);
        for &j in &order {
            let m = &embedding_map[j * dim..(j + 1) * dim];
            // the distance rounded to f32 before it is compared, as prep's distance table
            // holds it (`pipeline::stages::labels`): the ground truth's maps give prep's j*
            // and w bit for bit
            let d = e.iter().zip(m).map(|(a, b)| (f64::from(*a) - f64::from(*b)).powi(2)).sum::<f64>().sqrt() as f32;
            if d < best.1 {
                best = (j, d);
            }
        }
        correspondence[i] = best.0 as u16;
        weight[i] = ((-f64::from(best.1)).exp() * f64::from(contact[best.0])) as f32;
    }
    (correspondence, weight)
}

/// `i*(j) = argmin_i ‖E_i − E_map_j‖` for each object point (ties to the lowest i): the
/// hand vertex the consistency loss measures from, for maps that come from elsewhere.
pub fn nearest_embedding(embedding: &[f32], dim: usize, embedding_map: &[f32]) -> Vec<u16> {
    let v = embedding.len() / dim;
    embedding_map
        .chunks_exact(dim)
        .map(|m| {
            let mut best = (0usize, f64::INFINITY);
            for i in 0..v {
                let d: f64 = embedding[i * dim..(i + 1) * dim]
                    .iter()
                    .zip(m)
                    .map(|(a, b)| (f64::from(*a) - f64::from(*b)).powi(2))
                    .sum();
                if d < best.1 {
                    best = (i, d);
                }
            }
            best.0 as u16
        })
        .collect()
}

/// The geodesic embedding's rows are distinct, so that `i*(j) = argmin_i ‖E_i − E_map_j‖`
/// of the ground-truth maps is the shards' `nearest_vertex` (checked when a stage opens
/// geodesic data). The `parts` table repeats a row over each part by definition: there the
/// argmin is the part's vertices, all with the same E, the shards' `nearest_vertex` is one
/// of them (training measures the consistency term from it), and sampling takes the lowest
/// index ([`nearest_embedding`]): the representation cannot say which vertex of the part.
pub fn distinct_rows(embedding: &[f32], dim: usize) -> Result<(), String> {
    let vertices = embedding.len() / dim.max(1);
    let mut rows: Vec<(&[f32], usize)> = (0..vertices).map(|i| (&embedding[i * dim..(i + 1) * dim], i)).collect();
    rows.sort_by(|a, b| {
        a.0.iter()
            .zip(b.0)
            .map(|(x, y)| x.total_cmp(y))
            .find(|o| o.is_ne())
            .unwrap_or(std::cmp::Ordering::Equal)
            .then(a.1.cmp(&b.1))
    });
    for pair in rows.windows(2) {
        if pair[0].0 == pair[1].0 {
            return Err(format!(
                "embedding rows {} and {} are equal: the correspondence is ambiguous",
                pair[0].1, pair[1].1
            ));
        }
    }
    Ok(())
}

/// Unit area-weighted vertex normals of a mesh (the sum of the adjacent faces' normals,
/// normalised), in f64 on the CPU.
pub fn vertex_normals(vertices: &[[f64; 3]], faces: &[[u32; 3]]) -> Vec<[f64; 3]> {
    let mut sums = vec![[0.0f64; 3]; vertices.len()];
    for f in faces {
        let [a, b, c] = f.map(|i| vertices[i as usize]);
        let (u, w) = ([0, 1, 2].map(|k| b[k] - a[k]), [0, 1, 2].map(|k| c[k] - a[k]));
        let normal = [u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2], u[0] * w[1] - u[1] * w[0]];
        for &i in f {
            for k in 0..3 {
                sums[i as usize][k] += normal[k];
            }
        }
    }
    sums.iter()
        .map(|s| {
            let norm = (s[0] * s[0] + s[1] * s[1] + s[2] * s[2]).sqrt().max(1e-30);
            s.map(|x| x / norm)
        })
        .collect()
}

/// The penetration loss's inside test of one hand (vertices `hand` of the mesh that
/// `closure` closes at the wrist): per point, the nearest hand vertex h_nn (an exact
/// kd-tree search, ties to the lower vertex id) when the point is inside the closed hand by
/// ray parity, the solid Pen voxelises ([`Solid::contains`]); else None.
/// Points outside the hand's bounding box are outside without building the solid.
pub fn inside_points(hand: &[[f64; 3]], closure: &Closure, points: &[[f64; 3]]) -> Vec<Option<usize>> {
    let (lower, upper) = hand.iter().fold(([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]), |(lo, hi), p| {
        (std::array::from_fn(|k| lo[k].min(p[k])), std::array::from_fn(|k| hi[k].max(p[k])))
    });
    let within = |p: &[f64; 3]| (0..3).all(|k| p[k] >= lower[k] && p[k] <= upper[k]);
    if !points.iter().any(within) {
        return vec![None; points.len()];
    }
    let solid = Solid::new(closure.close(hand), closure.faces.clone(), 0.005);
    let inside: Vec<bool> = points.iter().map(|o| within(o) && solid.contains(o)).collect();
    if !inside.contains(&true) {
        return vec![None; points.len()];
    }
    let tree = pipeline::geometry::kdtree::KdTree::new(hand);
    points
        .iter()
        .zip(inside)
        .map(|(o, inside)| inside.then(|| tree.nearest(o).expect("a hand has vertices").0))
        .collect()
}

/// The context of each window: its dataset's basis, its hands' templates.
pub fn contexts<'a>(data: &'a crate::data::PrepData, windows: &[Window]) -> Vec<WindowContext<'a>> {
    windows
        .iter()
        .map(|w| {
            let entry = &data.sequences[w.at.sequence];
            WindowContext {
                basis: &data.bases[&entry.dataset],
                templates: [0, 1].map(|h| entry.hand_template[h].as_ref().map(|id| data.templates[id].as_slice())),
                object: Some((entry.dataset.as_str(), entry.object.as_str())),
            }
        })
        .collect()
}

impl Stage2 {
    /// `embedding`: 778 × `dim` (`PrepData::embedding`); `mano`: left, right; `sigma`: the
    /// prep's contact σ.
    pub fn new(
        config: Stage2Config,
        embedding: &[f32],
        dim: usize,
        mano: [Mano; 2],
        sigma: f64,
        device: &Device,
    ) -> Result<Stage2, String> {
        config.validate()?;
        let vertices = embedding.len() / dim.max(1);
        for m in &mano {
            if m.num_vertices() != vertices || m.num_betas() != HAND_BETAS {
                return Err(format!(
                    "the {:?} hand model has {} vertices and {} betas; the embedding and the shards have {vertices} and {HAND_BETAS}",
                    m.side,
                    m.num_vertices(),
                    m.num_betas()
                ));
            }
        }
        let v_template = [0, 1].map(|s| {
            let t: Vec<f32> = mano[s].template().into_data().try_to_vec::<f32>().expect("f32 template");
            t
        });
        let closure = |m: &Mano| {
            Closure::new(m.num_vertices(), m.faces())
                .map_err(|e| format!("the {:?} hand model's mesh cannot be closed at the wrist: {e}", m.side))
        };
        let closures = [closure(&mano[0])?, closure(&mano[1])?];
        let norm = Normalisers::identity(TARGET, config.condition_width(dim), device);
        Ok(Stage2 {
            norm,
            config,
            closures,
            surfaces: Vec::new(),
            surface_index: Default::default(),
            embedding: Tensor::from_data(TensorData::new(embedding.to_vec(), [vertices, dim]), device),
            dim,
            mano,
            v_template,
            sigma,
            frame: Frame::Object,
        })
    }

    /// Hands and ψ in `frame` (default: the object's).
    pub fn with_frame(mut self, frame: Frame) -> Stage2 {
        self.frame = frame;
        self
    }

    pub fn condition_width(&self) -> usize {
        self.config.condition_width(self.dim)
    }

    /// How z and the condition are standardised: each hand's 99 values with μ per feature
    /// and one σ per 3-vector (its translation, each column of a joint's rotation), over
    /// present hands; ψ as stage 1's ([`crate::learn::stage1::psi_specs`]); C as one group and E_map as a group per embedding
    /// coordinate (as stage 1's x0); the residual per axis, not centred (its 0 means "no
    /// weight"), σ its root mean square over the vertices with a weight, at uniform random
    /// steps t of the noisy hands it is computed from ([`RESIDUAL_STATISTICS_WINDOWS`]).
    pub fn statistic_specs(&self) -> (Vec<SegmentSpec>, Vec<SegmentSpec>) {
        let target = vec![SegmentSpec::pooled("left_hand", HAND, 3), SegmentSpec::pooled("right_hand", HAND, 3)];
        let mut condition = crate::learn::stage1::psi_specs(self.frame);
        if self.config.contact {
            condition.push(SegmentSpec::grouped("contact", POINTS, 1));
        }
        if self.config.embedding {
            condition.push(SegmentSpec::grouped("embedding_map", POINTS * self.dim, self.dim));
        }
        if self.config.residual {
            condition.push(SegmentSpec { name: "residual", width: 2 * V * 3, period: 3, stride: 1, centred: false });
        }
        (target, condition)
    }

    /// Adds a batch to `acc`: in pass 0 z, ψ and the maps; in pass 1 (after the target's
    /// statistics are set, so that the noisy hands are drawn as training draws them) the
    /// residual, at steps t and noise drawn on the CPU from `key` (the batch's first window's
    /// index in the statistics' order).
    pub fn accumulate(
        &self,
        pass: usize,
        acc: &mut Accumulator,
        batch: &Stage2Batch,
        schedule: &crate::learn::diffusion::Schedule,
        key: u64,
    ) {
        let [b, l, _] = batch.z.dims();
        let n = b * l;
        let vec = |t: Tensor<3>| t.into_data().try_to_vec::<f32>().expect("f32");
        let valid = batch.valid.clone().into_data().try_to_vec::<bool>().expect("bool");
        let present: Vec<Vec<f32>> =
            batch.hand_mask.iter().map(|m| m.clone().into_data().try_to_vec::<f32>().expect("f32")).collect();
        if pass == 0 {
            let z = vec(batch.z.clone());
            let psi = vec(batch.psi.clone());
            let width = crate::learn::stage1::CONDITION;
            let (contact, embedding_map) = (vec(batch.contact.clone()), vec(batch.embedding_map.clone()));
            for k in 0..n {
                if !valid[k] {
                    continue;
                }
                acc.frames += 1;
                for (h, side) in present.iter().enumerate() {
                    if side[k] > 0.0 {
                        acc.add(Part::Target, h, 0, &z[k * TARGET + h * HAND..k * TARGET + (h + 1) * HAND]);
                    }
                }
                acc.add_span(Part::Condition, 0, &psi[k * width..(k + 1) * width]);
                if let Some(c) = acc.segment(Part::Condition, "contact") {
                    acc.add(Part::Condition, c, 0, &contact[k * POINTS..(k + 1) * POINTS]);
                }
                if let Some(e) = acc.segment(Part::Condition, "embedding_map") {
                    let w = POINTS * self.dim;
                    acc.add(Part::Condition, e, 0, &embedding_map[k * w..(k + 1) * w]);
                }
            }
            return;
        }
        let Some(r) = acc.segment(Part::Condition, "residual") else { return };
        let mut rng = crate::data::counter_rng(&[key, 0x7265_7369_6475_616c]); // "residual"
        let t: Vec<usize> = (0..b).map(|_| crate::data::uniform(&mut rng, schedule.len() - 1)).collect();
        let noise: Vec<f32> = (0..n * TARGET).map(|_| crate::learn::normalise::standard_normal(&mut rng)).collect();
        let noise = Tensor::<3>::from_data(TensorData::new(noise, [b, l, TARGET]), &batch.z.device());
        let z_t = schedule.q_sample(self.diffused(batch), &t, noise);
        let keep = Tensor::<2>::ones([b, l], &batch.z.device());
        let residual = vec(self.residual(&self.natural(z_t), batch, &keep));
        for (h, side) in present.iter().enumerate() {
            let w = batch.weights[h].clone().into_data().try_to_vec::<f32>().expect("f32");
            for k in 0..n {
                if !valid[k] || side[k] == 0.0 {
                    continue;
                }
                for i in 0..V {
                    if w[k * V + i] > 0.0 {
                        let at = k * 2 * V * 3 + (h * V + i) * 3;
                        acc.add(Part::Condition, r, (h * V + i) * 3, &residual[at..at + 3]);
                    }
                }
            }
        }
    }

    /// Standardises with `stats` from now on.
    pub fn set_statistics(&mut self, stats: &Statistics, device: &Device) -> Result<(), String> {
        self.norm = Normalisers::new(stats, TARGET, self.condition_width(), device)?;
        Ok(())
    }

    pub fn normalisers(&self) -> &Normalisers {
        &self.norm
    }

    /// z as the diffusion sees it: standardised, 0 for absent hands and padded frames.
    pub fn diffused(&self, batch: &Stage2Batch) -> Tensor<3> {
        let [b, l, _] = batch.z.dims();
        let present: Vec<Tensor<3>> =
            batch.hand_mask.iter().map(|m| m.clone().reshape([b, l, 1]).repeat_dim(2, HAND)).collect();
        self.norm.target.normalise(batch.z.clone()) * Tensor::cat(present, 2)
    }

    /// Diffused hands (standardised) in natural units.
    pub fn natural(&self, z: Tensor<3>) -> Tensor<3> {
        self.norm.target.denormalise(z)
    }

    /// Natural hands standardised as the diffusion sees them (all hands, present or not).
    pub fn standardised(&self, z: Tensor<3>) -> Tensor<3> {
        self.norm.target.normalise(z)
    }

    /// The objects the penetration term tests hands against: each one's
    /// `surface_points` surface sample, seeded by its (dataset, id).
    pub fn with_objects(mut self, objects: std::collections::BTreeMap<(String, String), Object>) -> Stage2 {
        for ((dataset, id), object) in objects {
            // FNV-1a of "dataset/id": the same points in every run
            let seed = format!("{dataset}/{id}")
                .bytes()
                .fold(0xcbf2_9ce4_8422_2325u64, |h, b| (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3));
            let sample = object.surface_sample(self.config.surface_points, seed);
            // a rigid object's points are the same in every frame: posed once
            let rigid = matches!(object.articulation, pipeline::datasets::Articulation::Rigid)
                .then(|| sample.posed(&object.posed(0.0)));
            self.surface_index.insert((dataset, id), self.surfaces.len());
            self.surfaces.push((object, sample, rigid));
        }
        self
    }

    /// Whether the stage has object (`dataset`, `id`)'s surface points.
    pub fn has_object(&self, dataset: &str, id: &str) -> bool {
        self.surface_index.contains_key(&(dataset.to_owned(), id.to_owned()))
    }

    /// The penetration term's points of object (`dataset`, `id`) at articulation `angle`,
    /// in the object frame; None for an object the stage was not given.
    pub fn surface(&self, dataset: &str, id: &str, angle: f64) -> Option<Vec<[f64; 3]>> {
        let &i = self.surface_index.get(&(dataset.to_owned(), id.to_owned()))?;
        Some(self.surface_at(i, angle))
    }

    /// A frame's penetration points ([`SurfaceAt`]).
    pub fn surface_points(&self, at: &SurfaceAt) -> Vec<[f64; 3]> {
        let points = self.surface_at(at.object, at.angle);
        match at.pose {
            None => points,
            Some((r, d)) => points
                .iter()
                .map(|p| std::array::from_fn(|i| r[3 * i] * p[0] + r[3 * i + 1] * p[1] + r[3 * i + 2] * p[2] + d[i]))
                .collect(),
        }
    }

    /// Surface sample `i` at articulation `angle`.
    fn surface_at(&self, i: usize, angle: f64) -> Vec<[f64; 3]> {
        let (object, sample, rigid) = &self.surfaces[i];
        match rigid {
            Some(points) => points.clone(),
            None => sample.posed(&object.posed(angle)),
        }
    }

    pub fn mano(&self) -> &[Mano; 2] {
        &self.mano
    }

    /// Tensors of a batch of loader windows (read with [`COLUMNS`]).
    pub fn batch(&self, windows: &[Window], contexts: &[WindowContext<'_>], device: &Device) -> Stage2Batch {
        let (b, l) = (windows.len(), windows[0].valid.len());
        let n = b * l;
        let mut z = Vec::with_capacity(n * TARGET);
        let mut psi = Vec::with_capacity(n * crate::learn::stage1::CONDITION);
        let mut contact = Vec::with_capacity(n * POINTS);
        let mut ids = Vec::with_capacity(n * POINTS);
        let mut objects = Vec::with_capacity(n * BPS_POINTS * 3);
        let mut valid = Vec::with_capacity(n);
        let mut corr: [Vec<i64>; 2] = [Vec::with_capacity(n * V), Vec::with_capacity(n * V)];
        let mut weights: [Vec<f32>; 2] = [Vec::with_capacity(n * V), Vec::with_capacity(n * V)];
        let mut nearest: [Vec<i64>; 2] = [Vec::with_capacity(n * BPS_POINTS), Vec::with_capacity(n * BPS_POINTS)];
        let mut side_contact: [Vec<f32>; 2] = [Vec::new(), Vec::new()];
        let mut side_p2d: [Vec<f32>; 2] = [Vec::new(), Vec::new()];
        let mut hand_mask: [Vec<f32>; 2] = [Vec::with_capacity(n), Vec::with_capacity(n)];
        let mut templates: [Vec<f32>; 2] = [Vec::with_capacity(n * V * 3), Vec::with_capacity(n * V * 3)];
        let mut betas: [Vec<f32>; 2] = [Vec::with_capacity(n * HAND_BETAS), Vec::with_capacity(n * HAND_BETAS)];
        let mut surface = Vec::with_capacity(n);
        for (w, context) in windows.iter().zip(contexts) {
            let (bps, center) = (floats(w, frames::BPS), floats(w, frames::BPS_CENTER));
            let sample = context.object.and_then(|(d, o)| self.surface_index.get(&(d.to_owned(), o.to_owned())));
            let angles = match w.columns.get(frames::ARTICULATION) {
                Some((_, Values::F32(a))) => Some(a),
                _ => None,
            };
            let (c, hand, beta) = (floats(w, frames::CONTACT), floats(w, frames::HAND), floats(w, frames::BETAS));
            let (rotation, translation) = (floats(w, frames::OBJECT_ROTATION), floats(w, frames::OBJECT_TRANSLATION));
            let weight = floats(w, frames::CORRESPONDENCE_WEIGHT);
            let (near, cor) = (u16s(w, frames::NEAREST_VERTEX), u16s(w, frames::CORRESPONDENCE));
            let Values::Bool(present) = &w.columns[frames::HAND_PRESENT].1 else { panic!("hand_present is bool") };
            for f in 0..l {
                let frame = objects.len() / (BPS_POINTS * 3); // this frame's index in the batch
                crate::learn::stage1::push_condition(w, f, self.frame, &mut psi);
                valid.push(w.valid[f]);
                let pose = (self.frame == Frame::World).then(|| {
                    (
                        std::array::from_fn(|k| f64::from(rotation[f * 9 + k])),
                        std::array::from_fn(|k| f64::from(translation[f * 3 + k])),
                    )
                });
                surface.push(sample.zip(angles).filter(|_| w.valid[f]).map(|(&object, a)| SurfaceAt {
                    object,
                    angle: f64::from(a[f]),
                    pose,
                }));
                for q in 0..BPS_POINTS {
                    for k in 0..3 {
                        let at = q * 3 + k;
                        objects.push(context.basis[at] + center[f * 3 + k] + bps[f * 3 * BPS_POINTS + at]);
                    }
                }
                for h in 0..2 {
                    let used = w.valid[f] && present[2 * f + h];
                    hand_mask[h].push(if used { 1.0 } else { 0.0 });
                    let vector = &hand[(2 * f + h) * HAND..(2 * f + h + 1) * HAND];
                    if used {
                        z.extend_from_slice(vector);
                        betas[h].extend_from_slice(&beta[(2 * f + h) * HAND_BETAS..(2 * f + h + 1) * HAND_BETAS]);
                    } else {
                        z.extend(std::iter::repeat_n(0.0, HAND));
                        betas[h].extend(std::iter::repeat_n(0.0, HAND_BETAS));
                    }
                    let template = context.templates[h].filter(|_| used).unwrap_or(&self.v_template[h]);
                    templates[h].extend_from_slice(template);
                    for q in 0..BPS_POINTS {
                        let at = (2 * f + h) * BPS_POINTS + q;
                        let value = if used { c[at] } else { 0.0 };
                        contact.push(value);
                        // ids past the hand (a damaged shard) are clamped, never read out of bounds
                        let near_at = near[at].min(V as u16 - 1);
                        ids.push(if used { i64::from(near_at) } else { 0 });
                        side_contact[h].push(value);
                        side_p2d[h].push(if used { p2d(value, self.sigma) } else { 0.0 });
                        let vertex = if used { near_at as usize } else { 0 };
                        nearest[h].push((frame * V + vertex) as i64);
                    }
                    for i in 0..V {
                        let at = (2 * f + h) * V + i;
                        let wi = if used { weight[at] } else { 0.0 };
                        weights[h].push(wi);
                        let j = if used && wi > 0.0 { cor[at] as usize } else { 0 };
                        corr[h].push((frame * BPS_POINTS + j.min(BPS_POINTS - 1)) as i64);
                    }
                }
            }
        }
        let hands: f64 = hand_mask.iter().flatten().map(|&x| f64::from(x)).sum();
        let mut pair_mask: [Vec<f32>; 2] = [Vec::with_capacity(b * (l - 1)), Vec::with_capacity(b * (l - 1))];
        for (h, pairs) in pair_mask.iter_mut().enumerate() {
            for s in 0..b {
                for f in 0..l.saturating_sub(1) {
                    pairs.push(hand_mask[h][s * l + f] * hand_mask[h][s * l + f + 1]);
                }
            }
        }
        let pairs: f64 = pair_mask.iter().flatten().map(|&x| f64::from(x)).sum();
        let t3 = |v: Vec<f32>, w: usize| Tensor::<3>::from_data(TensorData::new(v, [b, l, w]), device);
        let t2 = |v: Vec<f32>, shape: [usize; 2]| Tensor::<2>::from_data(TensorData::new(v, shape), device);
        let t1 = |v: Vec<f32>| {
            let len = v.len();
            Tensor::<1>::from_data(TensorData::new(v, [len]), device)
        };
        let int = |v: Vec<i64>| {
            let len = v.len();
            Tensor::<1, Int>::from_data(TensorData::new(v, [len]), device)
        };
        let contact_values = contact.clone();
        let contact = t3(contact, POINTS);
        let ids = int(ids);
        // E_map gated by contact, as stage 1 diffuses it: E[i*] where the point is used and
        // C > 0.5, else 0
        let touch: Vec<f32> = contact_values.iter().map(|&c| if c > 0.5 { 1.0 } else { 0.0 }).collect();
        // (filled with +0, so that the zeros do not carry the signs of the rows gathered)
        let off = t3(touch, POINTS)
            .reshape([b, l, POINTS, 1])
            .repeat_dim(3, self.dim)
            .reshape([b, l, POINTS * self.dim])
            .lower_elem(0.5);
        let embedding_map =
            self.embedding.clone().select(0, ids).reshape([b, l, POINTS * self.dim]).mask_fill(off, 0.0);
        let [t_left, t_right] = templates;
        let [b_left, b_right] = betas;
        let shape = |s: usize, t: Vec<f32>, beta: Vec<f32>| {
            self.mano[s]
                .shape(Some(Tensor::from_data(TensorData::new(t, [n, V, 3]), device)), t2(beta, [n, HAND_BETAS]))
        };
        let shaped = [shape(0, t_left, b_left), shape(1, t_right, b_right)];
        let [c0, c1] = corr;
        let [w0, w1] = weights;
        let [n0, n1] = nearest;
        let [s0, s1] = side_contact;
        let [p0, p1] = side_p2d;
        let [m0, m1] = hand_mask;
        let [q0, q1] = pair_mask;
        Stage2Batch {
            z: t3(z, TARGET),
            psi: t3(psi, crate::learn::stage1::CONDITION),
            contact,
            embedding_map,
            objects: t2(objects, [n * BPS_POINTS, 3]),
            correspondence: [int(c0), int(c1)],
            weights: [t2(w0, [n, V]), t2(w1, [n, V])],
            nearest: [int(n0), int(n1)],
            side_contact: [t2(s0, [n, BPS_POINTS]), t2(s1, [n, BPS_POINTS])],
            p2d: [t2(p0, [n, BPS_POINTS]), t2(p1, [n, BPS_POINTS])],
            hand_mask: [t1(m0), t1(m1)],
            hands,
            pair_mask: [t2(q0, [b, l.saturating_sub(1)]), t2(q1, [b, l.saturating_sub(1)])],
            pairs,
            shaped,
            valid: Tensor::from_data(TensorData::new(valid, [b, l]), device),
            surface,
        }
    }

    /// One side's hands of `x` `[B, L, 198]` as `[N, 99]`.
    fn side(x: &Tensor<3>, s: usize) -> Tensor<2> {
        let [b, l, _] = x.dims();
        x.clone().narrow(2, s * HAND, HAND).reshape([b * l, HAND])
    }

    /// The residual `r_i = w_i (h_i(z_t) − o_{j*(i)})` of both sides, `[B, L, 2·778·3]`,
    /// with `keep` `[B, L]` (the masking augmentation) applied to the weights. No gradient.
    pub fn residual(&self, z_t: &Tensor<3>, batch: &Stage2Batch, keep: &Tensor<2>) -> Tensor<3> {
        let [b, l, _] = z_t.dims();
        let n = b * l;
        let keep = keep.clone().reshape([n, 1]);
        let sides: Vec<Tensor<3>> = (0..2)
            .map(|s| {
                let hands = self.mano[s].forward(Self::side(&z_t.clone().detach(), s), &batch.shaped[s]).vertices;
                let targets = batch.objects.clone().select(0, batch.correspondence[s].clone()).reshape([n, V, 3]);
                let w = (batch.weights[s].clone() * keep.clone()).reshape([n, V, 1]);
                ((hands - targets) * w).reshape([b, l, V * 3])
            })
            .collect();
        Tensor::cat(sides, 2).detach()
    }

    /// The condition `[B, L, condition_width]` as the network takes it (standardised) for
    /// noisy hands `z_t` as the diffusion sees them (standardised: the residual is taken
    /// of their natural values). Masked contact information is 0 in natural units.
    pub fn condition(&self, z_t: &Tensor<3>, batch: &Stage2Batch, keep: &Tensor<2>) -> Tensor<3> {
        self.norm.condition.normalise(self.natural_condition(&self.natural(z_t.clone()), batch, keep))
    }

    /// The condition in natural units for noisy hands `z_t` in natural units.
    pub fn natural_condition(&self, z_t: &Tensor<3>, batch: &Stage2Batch, keep: &Tensor<2>) -> Tensor<3> {
        let [b, l, _] = z_t.dims();
        let mut parts = vec![batch.psi.clone()];
        let frame_keep = keep.clone().reshape([b, l, 1]);
        if self.config.contact {
            parts.push(batch.contact.clone() * frame_keep.clone());
        }
        if self.config.embedding {
            parts.push(batch.embedding_map.clone() * frame_keep);
        }
        if self.config.residual {
            parts.push(self.residual(z_t, batch, keep));
        }
        Tensor::cat(parts, 2)
    }

    /// The loss of the network's standardised `output`: [`Stage2::loss`] of it in natural
    /// units.
    pub fn output_loss(&self, output: Tensor<3>, batch: &Stage2Batch, penetration: bool) -> Stage2Loss {
        self.loss(self.natural(output), batch, penetration)
    }

    /// The six terms for a prediction `z_hat` in natural units against the batch, and their total; the
    /// penetration term is computed only when `penetration` is true (else 0).
    pub fn loss(&self, z_hat: Tensor<3>, batch: &Stage2Batch, penetration: bool) -> Stage2Loss {
        let [b, l, _] = z_hat.dims();
        let n = b * l;
        let device = z_hat.device();
        let zero = || Tensor::<1>::zeros([1], &device);
        let weights = self.config.loss.as_array();
        let hands = batch.hands.max(1.0);
        let mut data = zero();
        let mut joints = zero();
        let mut velocity = zero();
        let mut attraction_sum = zero();
        let mut weight_sum = 0.0f64;
        let mut consistency_sum = zero();
        let mut contact_sum = zero();
        let mut depth = zero();
        for s in 0..2 {
            let mask = batch.hand_mask[s].clone();
            let predicted = Self::side(&z_hat, s);
            let target = Self::side(&batch.z, s);
            data = data
                + reduce::sum(
                    (predicted.clone() - target.clone()).powi_scalar(2).sum_dim(1).reshape([n]) * mask.clone(),
                );
            let posed = self.mano[s].forward(predicted, &batch.shaped[s]);
            let truth = self.mano[s].forward(target, &batch.shaped[s]);
            let (truth_vertices, truth_joints) = (truth.vertices.detach(), truth.joints.detach());
            let joint_error = (posed.joints.clone() - truth_joints.clone()).powi_scalar(2);
            joints = joints + reduce::sum(joint_error.sum_dim(2).sum_dim(1).reshape([n]) * mask.clone());
            if l > 1 {
                let step = |j: Tensor<3>| {
                    let j = j.reshape([b, l, JOINTS * 3]);
                    j.clone().narrow(1, 1, l - 1) - j.narrow(1, 0, l - 1)
                };
                let error = (step(posed.joints.clone()) - step(truth_joints)).powi_scalar(2).sum_dim(2);
                velocity = velocity + reduce::sum(error.reshape([b, l - 1]) * batch.pair_mask[s].clone());
            }
            let distance =
                ((posed.vertices.clone() - truth_vertices).powi_scalar(2).sum_dim(2) + 1e-12).sqrt().reshape([n, V]);
            let w = batch.weights[s].clone();
            weight_sum += f64::from(reduce::sum(w.clone()).into_data().try_to_vec::<f32>().expect("f32")[0]);
            attraction_sum = attraction_sum + reduce::sum(distance * w);
            let flat = posed.vertices.clone().reshape([n * V, 3]);
            let at = flat.select(0, batch.nearest[s].clone());
            let objects = batch.objects.clone();
            let distance = ((at - objects).powi_scalar(2).sum_dim(1) + 1e-12).sqrt().reshape([n, BPS_POINTS]);
            let c = batch.side_contact[s].clone();
            consistency_sum = consistency_sum + reduce::sum((distance - batch.p2d[s].clone()).abs() * c.clone());
            contact_sum = contact_sum + reduce::sum(c);
            if penetration && weights[5] > 0.0 {
                let points = |k: usize| batch.surface[k].map_or_else(Vec::new, |at| self.surface_points(&at));
                depth = depth + self.penetration(&posed.vertices, &points, &mask, s).0;
            }
        }
        let data = data / (hands * HAND as f64);
        let joints = joints / (hands * (JOINTS * 3) as f64);
        let velocity = velocity / (batch.pairs.max(1.0) * (JOINTS * 3) as f64);
        let attraction = if weight_sum > 0.0 { attraction_sum / weight_sum } else { zero() };
        let consistency = consistency_sum / contact_sum.clamp_min(1e-12);
        let penetration = depth / hands;
        let terms = vec![data, joints, velocity, attraction, consistency, penetration];
        let total = terms.iter().zip(weights).fold(zero(), |t, (term, w)| t + term.clone() * w);
        Stage2Loss { total, terms }
    }

    /// The penetration of one side's hands `vertices` `[N, 778, 3]` with the object points
    /// `points(k)` of hand k: Σ over the hands of the mean over their inside points
    /// ([`inside_points`]) of `‖o_j − h_nn‖`, and the number of hands with points inside.
    /// The inside tests run on the CPU without gradient, per hand in parallel and in a
    /// fixed order (deterministic); the sum has a gradient through the chosen vertices,
    /// gathered again on the device. Hands with `mask` 0 are skipped.
    pub fn penetration(
        &self,
        vertices: &Tensor<3>,
        points: &(dyn Fn(usize) -> Vec<[f64; 3]> + Sync),
        mask: &Tensor<1>,
        s: usize,
    ) -> (Tensor<1>, usize) {
        use rayon::prelude::*;
        let [n, v, _] = vertices.dims();
        let device = vertices.device();
        let fixed = vertices.clone().detach().reshape([n * v, 3]).into_data().try_to_vec::<f32>().expect("f32");
        let used = mask.clone().into_data().try_to_vec::<f32>().expect("f32");
        let closure = &self.closures[s];
        // per hand: (vertex rows, the inside points, 1/their count)
        let found: Vec<(Vec<i64>, Vec<f32>, f32)> = (0..n)
            .into_par_iter()
            .map(|k| {
                if used[k] == 0.0 {
                    return (Vec::new(), Vec::new(), 0.0);
                }
                let hand: Vec<[f64; 3]> =
                    (0..v).map(|i| [0, 1, 2].map(|c| f64::from(fixed[(k * v + i) * 3 + c]))).collect();
                let frame = points(k);
                let (mut rows, mut inside) = (Vec::new(), Vec::new());
                for (o, nearest) in frame.iter().zip(inside_points(&hand, closure, &frame)) {
                    if let Some(i) = nearest {
                        rows.push((k * v + i) as i64);
                        inside.extend(o.map(|x| x as f32));
                    }
                }
                let share = if rows.is_empty() { 0.0 } else { 1.0 / rows.len() as f32 };
                (rows, inside, share)
            })
            .collect();
        let rows: Vec<i64> = found.iter().flat_map(|f| f.0.iter().copied()).collect();
        let count = rows.len();
        let hands = found.iter().filter(|f| !f.0.is_empty()).count();
        if count == 0 {
            return (Tensor::zeros([1], &device), 0);
        }
        let o: Vec<f32> = found.iter().flat_map(|f| f.1.iter().copied()).collect();
        let shares: Vec<f32> = found.iter().flat_map(|f| std::iter::repeat_n(f.2, f.0.len())).collect();
        let h_nn = vertices
            .clone()
            .reshape([n * v, 3])
            .select(0, Tensor::<1, Int>::from_data(TensorData::new(rows, [count]), &device));
        let o = Tensor::<2>::from_data(TensorData::new(o, [count, 3]), &device);
        let share = Tensor::<1>::from_data(TensorData::new(shares, [count]), &device);
        let distance = ((o - h_nn).powi_scalar(2).sum_dim(1) + 1e-12).sqrt().reshape([count]);
        (reduce::sum(distance * share), hands)
    }
}
