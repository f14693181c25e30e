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
//!   frame; [`Stage2::with_objects`]) inside the hand, by its winding number on the hand closed at
//!   the wrist (the solid Pen voxelises, [`inside_points`]; found without gradient on the
//!   CPU), contribute `‖o_j − h_nn‖` for their nearest hand vertex h_nn (an exact kd-tree
//!   search; gathered again with gradient): the mean over a hand's inside points, then over
//!   the batch's hands (0 for a hand with none), so that one deep hand does not outweigh
//!   the batch. The 512 BPS points lie 4–6 cm apart on ARCTIC objects: a finger sunk
//!   between two of them was free. METHOD.md and TRAINING.md name GraspTTA's test, the
//!   sign of the nearest vertex's normal `(h_nn − o_j)·n_nn > 0`; on two grasping hands of
//!   the sample it called 706 of 22 700 points outside the hand inside, 351 of them more
//!   than 1 cm from its surface and up to 3.5 cm (beyond the open wrist, whose rim normals
//!   point sideways), so the loss uses the metric's solid instead (`tests/it/stage2.rs` checks
//!   it against the winding number).

mod batch;
mod condition;
mod config;
mod correspondence;
mod losses;
mod masking;
mod penetration;
mod statistics;

pub use batch::{Stage2Batch, WindowContext, contexts};
pub use config::{Stage2Config, Stage2Weights};
pub use correspondence::{correspondence_from_maps, distinct_rows, nearest_embedding, p2d};
pub use losses::Stage2Loss;
pub use masking::masking;
pub use penetration::{SurfaceAt, inside_points, vertex_normals};

use crate::data::objects::{Object, SurfaceSample};
use crate::learn::mano::{HAND, Mano};
use crate::learn::normalise::Normalisers;
use burn::tensor::{Device, Tensor, TensorData};
use pipeline::geometry::solid::Closure;
use pipeline::stages::canon::Frame;
use schemas::tables::frames;
use schemas::{BPS_POINTS, HAND_BETAS, HAND_VERTICES};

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

    pub fn mano(&self) -> &[Mano; 2] {
        &self.mano
    }

    /// One side's hands of `x` `[B, L, 198]` as `[N, 99]`.
    fn side(x: &Tensor<3>, s: usize) -> Tensor<2> {
        let [b, l, _] = x.dims();
        x.clone().narrow(2, s * HAND, HAND).reshape([b * l, HAND])
    }
}
