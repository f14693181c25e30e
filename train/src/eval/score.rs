//! Scoring frames: Pen, V-Contact, V-MPVPE and the penetration rate of one frame's hands,
//! their totals over a sequence, the contact histograms of the AUC, and CAMS' physical
//! scores of a sequence.

use super::{EvalOptions, V};
use crate::data::objects::Object;
use crate::data::{Columns, Values};
use crate::learn::mano::{HAND, Mano};
use crate::run::{Result, RunError};
use burn::tensor::{Device, Tensor, TensorData};
use pipeline::geometry::solid::{Closure, Solid, shared_voxels};
use schemas::tables::frames;
use schemas::{BPS_POINTS, HAND_BETAS};

pub use super::histogram::Histogram;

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
    /// Vertices deeper than `depth`, and the vertices of present hands (of the measured frames).
    pub deep_vertices: u64,
    pub hand_vertices: u64,
    /// Stage 1's contact against the ground truth's label (C > 0.5) per object point of the
    /// present hands, and the same for the trivial predictor (the train split's mean C of
    /// that point): the contact-map quality on held-out sequences.
    pub stage1: Histogram,
    pub prior: Histogram,
    /// Per seed, Σ over sequences of the contact–movement and the articulation
    /// consistency ([`crate::eval::physics`]), and the sequences counted.
    pub physics: Vec<f64>,
    pub physics_sequences: u64,
    pub articulation: Vec<f64>,
    pub articulation_sequences: u64,
    /// Stage 1's maps scored as a generative model's ([`super::maps`]).
    pub maps: super::maps::MapScore,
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
        self.maps.add(&o.maps);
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

    /// Pen (cm³, mean per frame; every object is measured, open ones by their winding
    /// number: [`pipeline::geometry::solid`]).
    pub fn pen(&self) -> Option<f64> {
        Some(self.pen_cm3 / self.frames.max(1) as f64)
    }

    pub fn v_contact(&self) -> Option<f64> {
        (self.contact_pairs > 0).then(|| self.contact_hits as f64 / self.contact_pairs as f64)
    }

    pub fn v_mpvpe(&self) -> Option<f64> {
        (self.mpvpe_vertices > 0).then(|| self.mpvpe_cm / self.mpvpe_vertices as f64)
    }

    /// Share of the measured hand vertices deeper than `depth`; None as [`Score::pen`].
    pub fn penetration_rate(&self) -> Option<f64> {
        self.pen().map(|_| self.deep_vertices as f64 / self.hand_vertices.max(1) as f64)
    }
}

/// The object of one frame as the metrics query it.
pub struct ObjectFrame<'a> {
    pub object: &'a Object,
    pub parts: Vec<pipeline::posing::Rigid>,
    /// One solid per part.
    pub solids: Vec<Solid>,
    /// The mesh's longest edge: a point within d of the surface is within d + this of a
    /// vertex.
    longest_edge: f64,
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
        let length = |a: [f64; 3], b: [f64; 3]| (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt();
        let longest_edge = object
            .model
            .faces
            .iter()
            .flat_map(|f| (0..3).map(move |k| (f[k], f[(k + 1) % 3])))
            .map(|(a, b)| length(posed[a as usize], posed[b as usize]))
            .fold(0.0f64, f64::max);
        ObjectFrame { object, parts, solids, longest_edge }
    }

    /// Whether `p` lies within `distance` of the object's surface (the exact point–triangle
    /// distance; its nearest vertex decides first when it is close enough or too far).
    pub fn near_surface(&self, p: &[f64; 3], distance: f64) -> bool {
        let vertex = self.object.model.nearest(&self.parts, p).1.sqrt();
        if vertex <= distance {
            return true;
        }
        if vertex > distance + self.longest_edge {
            return false;
        }
        self.solids.iter().any(|s| s.within(p, distance))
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
        // inside vertices: |w| ≥ ½ in some part (open parts included)
        let inside: Vec<bool> = vertices.iter().map(|v| object.inside(v)).collect();
        score.hand_vertices += vertices.len() as u64;
        // Pen: the closed hand against the object's parts
        let closed = Solid::new(closure.close(vertices), closure.faces.clone(), 0.005);
        let any: Vec<&Solid> = object.solids.iter().collect();
        let voxels = shared_voxels(&[&closed], &any, options.voxel);
        score.pen_cm3 += voxels as f64 * (options.voxel * 100.0).powi(3);
        // per part (as CAMS counts), the inside vertices deeper than `depth` in it
        for (v, _) in vertices.iter().zip(&inside).filter(|(_, i)| **i) {
            for part in &object.solids {
                if part.contains(v) && !part.within(v, options.depth) {
                    score.deep_vertices += 1;
                }
            }
        }
        // V-Contact: a vertex within `contact_distance` of the object's surface, or inside
        if hands.max_contact[h] > options.contact_probability {
            score.contact_pairs += 1;
            if inside.iter().any(|&x| x) || vertices.iter().any(|v| object.near_surface(v, options.contact_distance)) {
                score.contact_hits += 1;
            }
        }
        // V-MPVPE on the ground truth's contact regions: exp(−d²/2σ²) > p for the distance d
        // to the surface, i.e. d < σ√(−2 ln p)
        if let Some(truth) = hands.truth[h] {
            let within = sigma * (-2.0 * options.contact_probability.ln()).sqrt();
            for (g, t) in vertices.iter().zip(truth) {
                if object.near_surface(t, within) {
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
    /// The object's id in `objects.parquet` (HOI4D: `<category>_<instance>`).
    pub object: String,
    /// `generated` or `ground truth`.
    pub method: String,
    /// The sample index (None for the ground truth).
    pub sample: Option<u32>,
    pub score: Score,
}

/// Both sides of a sequence's hands posed from its columns (`hand`, `betas`,
/// `hand_present`) and templates.
pub fn pose_columns(
    hands: &Hands,
    columns: &Columns,
    templates: [Option<&[f32]>; 2],
    frame: pipeline::stages::canon::Frame,
) -> [PosedFrames; 2] {
    let floats = |name: &str| match &columns[name].1 {
        Values::F32(v) => v.as_slice(),
        _ => panic!("{name} is f32"),
    };
    let Values::Bool(present) = &columns[frames::HAND_PRESENT].1 else { panic!("hand_present is bool") };
    let mut posed = [0, 1].map(|s| hands.pose(s, floats(frames::HAND), floats(frames::BETAS), templates[s], present));
    if frame == pipeline::stages::canon::Frame::World {
        into_object_frame(&mut posed, floats(frames::OBJECT_ROTATION), floats(frames::OBJECT_TRANSLATION));
    }
    posed
}

/// Hands posed in the world (data prepped with `frame = world`) moved into each frame's
/// object frame, `v ↦ R_lᵀ (v − D_l)` with the object's pose (`rotation` row-major, 9 per
/// frame; `translation`, 3), where the metrics are taken.
pub fn into_object_frame(posed: &mut [PosedFrames; 2], rotation: &[f32], translation: &[f32]) {
    for side in posed.iter_mut() {
        for (f, frame) in side.iter_mut().enumerate() {
            let Some(vertices) = frame else { continue };
            let r: [f64; 9] = std::array::from_fn(|k| f64::from(rotation[f * 9 + k]));
            let d: [f64; 3] = std::array::from_fn(|k| f64::from(translation[f * 3 + k]));
            for v in vertices.iter_mut() {
                let u = [v[0] - d[0], v[1] - d[1], v[2] - d[2]];
                *v = std::array::from_fn(|i| r[i] * u[0] + r[3 + i] * u[1] + r[6 + i] * u[2]);
            }
        }
    }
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

/// The physical consistency scores of one sequence's frames ([`crate::eval::physics`]) for each
/// of `seeds` seeds, added into `score`.
pub(super) fn add_physics(
    score: &mut Score,
    object: &Object,
    columns: &Columns,
    posed: &[PosedFrames; 2],
    seeds: usize,
) {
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
        physics.push(crate::eval::physics::contact_movement(object, &world, &angles, &hands, seed));
        articulation.push(crate::eval::physics::articulation(object, &world, &angles, &hands, seed));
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
