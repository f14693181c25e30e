//! Stage 1 (paper §5.2; METHOD.md §6; TRAINING.md, Stage 1): the contact map C and the
//! embedding map E_map on the object's 512 points, per frame and hand, diffused as one
//! per-frame vector `[C_left | C_right | E_map_left | E_map_right]` (2·512·(1 + d) values),
//! conditioned on ψ = (BPS offsets 512×3, ω 6, v 3, α 1).
//!
//! E_map is gated by contact, everywhere (METHOD.md §6): `E_map_j = E[nearest_vertex_j]`
//! where `C_j > 0.5`, else 0, gathered on the device from the embedding E (778 × d, a
//! constant) by the shards' `nearest_vertex` (the u16 ids travel, not d floats per point).
//! The C part of the network's output is a logit ℓ; the loss is
//! `λ_c · mean BCE(ℓ, C) + λ_e · mean ‖Ê − E_map‖²`, the BCE in its soft form
//! `softplus(ℓ) − C·ℓ` (= −(C log σ(ℓ) + (1−C) log σ(−ℓ))) over the points of valid frames
//! and present hands, the E term over those of them with C > 0.5. In the sampler x̂0 is
//! gated the same way by its own prediction at every step ([`Stage1::to_sample`]): the C
//! part is σ(ℓ), the E part is kept where σ(ℓ) > 0.5 and zeroed elsewhere.
//!
//! Normalisation ([`crate::learn::normalise`]; [`Stage1::statistic_specs`]): x0 is diffused
//! standardised, C with one μ, σ over every point and hand, E_map with one per embedding
//! coordinate (gated zeros included: the values the network sees); ψ as [`psi_specs`]. The
//! network's C output stays a logit; its E output is standardised and is denormalised
//! before the loss, which is in natural units.

use crate::data::{Values, Window};
use crate::learn::normalise::{Accumulator, Normalisers, Part, SegmentSpec, Statistics};
use crate::learn::reduce;
use burn::config::Config;
use burn::tensor::activation::{sigmoid, softplus};
use burn::tensor::{Bool, Device, Int, Tensor, TensorData};
use pipeline::stages::canon::Frame;
use schemas::BPS_POINTS;
use schemas::tables::frames;

/// The columns stage 1 reads from the shards (the object's pose: ψ in the world frame).
pub const COLUMNS: [&str; 10] = [
    frames::BPS,
    frames::ANGULAR_VELOCITY,
    frames::LINEAR_VELOCITY,
    frames::ARTICULATION_VELOCITY,
    frames::OBJECT_ROTATION,
    frames::OBJECT_TRANSLATION,
    frames::ARTICULATION,
    frames::CONTACT,
    frames::NEAREST_VERTEX,
    frames::HAND_PRESENT,
];

/// Values per frame of ψ: BPS offsets, ω, v, α (the world frame: BPS offsets, 6D of R, D, a).
pub const CONDITION: usize = 3 * BPS_POINTS + 6 + 3 + 1;

/// Contact points per frame, both hands.
const POINTS: usize = 2 * BPS_POINTS;

/// Values per frame of the target for an embedding of width `dim`.
pub fn target_width(dim: usize) -> usize {
    POINTS * (1 + dim)
}

/// λ of the two terms (the config's `[loss]`; defaults there: contact 1, embedding 0.05).
#[derive(Config, Debug, PartialEq)]
pub struct Stage1Weights {
    #[config(default = 1.0)]
    pub contact: f64,
    #[config(default = 0.05)]
    pub embedding: f64,
}

/// A batch as stage 1 trains on it.
#[derive(Clone, Debug)]
pub struct Stage1Batch {
    /// x0 = `[C | E_map]`, `[B, L, target_width]`, zero on padded frames and absent hands,
    /// E_map zero where C ≤ 0.5.
    pub x0: Tensor<3>,
    /// ψ, `[B, L, CONDITION]`.
    pub condition: Tensor<3>,
    /// `[B, L]`, false on padded frames.
    pub valid: Tensor<2, Bool>,
    /// C, `[B, L, 1024]`.
    pub contact: Tensor<3>,
    /// The points in contact (used, C > 0.5) as indices into the `B·L·1024` points,
    /// and their rows of E `[touches, d]`: the embedding term's only points.
    pub touch_rows: Option<(Tensor<1, Int>, Tensor<2>)>,
    /// 1 on the points of valid frames and present hands, `[B, L, 1024]`, and its count.
    pub point_mask: Tensor<3>,
    pub points: f64,
    /// The count of the points in contact.
    pub touches: f64,
}

/// The loss terms of one batch (scalars as tensors, so that the total has a gradient).
#[derive(Clone, Debug)]
pub struct Stage1Loss {
    pub total: Tensor<1>,
    pub contact: Tensor<1>,
    pub embedding: Tensor<1>,
}

/// Stage 1's constants: the embedding E on the device (with a row of zeros after its 778
/// rows: the row E_map takes where it is zero).
#[derive(Clone, Debug)]
pub struct Stage1 {
    embedding: Tensor<2>,
    dim: usize,
    /// The frame of ψ ([`push_condition`]; the data's, `PrepData::identity.frame`).
    frame: Frame,
    /// The standardisation of x0 and ψ (the identity until [`Stage1::set_statistics`]).
    norm: Normalisers,
    /// The standardised motion part of ψ (ω, v, α) is multiplied by this
    /// ([`crate::run::TrainConfig::motion_scale`]; 1: as standardised).
    motion_scale: f32,
}

fn floats<'a>(w: &'a Window, name: &str) -> &'a [f32] {
    match &w.columns[name].1 {
        Values::F32(v) => v,
        _ => panic!("{name} is read as f32"),
    }
}

/// How ψ is standardised, in both stages: μ per feature; one σ for all BPS offsets (they
/// vary with the object only, and some barely), one for ω's six values (near the identity's,
/// its information in 1e-2 differences), one per component of v, one for α. In the world
/// frame the same groups hold R's 6D, D and a. v's components get a σ each because one σ
/// for all three is the lift's: on the learning benchmark's motion set the vertical speed's
/// σ is several times the slide's, which is what decides the grasp, so a pooled σ left the
/// deciding signal at a fraction of one unit.
pub fn psi_specs(frame: Frame) -> Vec<SegmentSpec> {
    let names = match frame {
        Frame::Object => ["angular_velocity", "linear_velocity", "articulation_velocity"],
        Frame::World => ["rotation", "translation", "articulation"],
    };
    vec![
        SegmentSpec::pooled("bps", 3 * BPS_POINTS, 3 * BPS_POINTS),
        SegmentSpec::pooled(names[0], 6, 6),
        SegmentSpec::per_feature(names[1], 3),
        SegmentSpec::per_feature(names[2], 1),
    ]
}

/// Appends ψ of frame `l` of a window ([`CONDITION`] values), as both stages condition on
/// it: the BPS offsets, then in the object frame the relative motion ω, v, α (paper §4.3),
/// in the world frame the object's pose ψ_world = {R_l, D_l} and a_l (6D of R_l: its first
/// two columns, as the hands' 6D).
pub fn push_condition(w: &Window, l: usize, frame: Frame, out: &mut Vec<f32>) {
    let bps = floats(w, frames::BPS);
    out.extend_from_slice(&bps[l * 3 * BPS_POINTS..(l + 1) * 3 * BPS_POINTS]);
    match frame {
        Frame::Object => {
            let (omega, v, alpha) = (
                floats(w, frames::ANGULAR_VELOCITY),
                floats(w, frames::LINEAR_VELOCITY),
                floats(w, frames::ARTICULATION_VELOCITY),
            );
            out.extend_from_slice(&omega[l * 6..(l + 1) * 6]);
            out.extend_from_slice(&v[l * 3..(l + 1) * 3]);
            out.push(alpha[l]);
        }
        Frame::World => {
            let (r, d, a) = (
                floats(w, frames::OBJECT_ROTATION),
                floats(w, frames::OBJECT_TRANSLATION),
                floats(w, frames::ARTICULATION),
            );
            let r = &r[l * 9..(l + 1) * 9]; // row-major
            out.extend_from_slice(&[r[0], r[3], r[6], r[1], r[4], r[7]]);
            out.extend_from_slice(&d[l * 3..(l + 1) * 3]);
            out.push(a[l]);
        }
    }
}

impl Stage1 {
    /// `embedding`: 778 × `dim` values, row-major (`PrepData::embedding`).
    pub fn new(embedding: &[f32], dim: usize, device: &Device) -> Stage1 {
        let vertices = embedding.len() / dim;
        let mut padded = embedding.to_vec();
        padded.extend(std::iter::repeat_n(0.0f32, dim));
        Stage1 {
            embedding: Tensor::from_data(TensorData::new(padded, [vertices + 1, dim]), device),
            dim,
            frame: Frame::Object,
            norm: Normalisers::identity(target_width(dim), CONDITION, device),
            motion_scale: 1.0,
        }
    }

    /// ψ in `frame` (default: the object's).
    pub fn with_frame(mut self, frame: Frame) -> Stage1 {
        self.frame = frame;
        self
    }

    /// The factor on ψ's standardised motion values (default 1).
    pub fn with_motion_scale(mut self, scale: f64) -> Stage1 {
        self.motion_scale = scale as f32;
        self
    }

    /// How x0 and ψ are standardised: x0 as C (one group) and E_map (a group per embedding
    /// coordinate), ψ as [`psi_specs`].
    pub fn statistic_specs(&self) -> (Vec<SegmentSpec>, Vec<SegmentSpec>) {
        (
            vec![
                SegmentSpec::grouped("contact", POINTS, 1),
                SegmentSpec::grouped("embedding_map", POINTS * self.dim, self.dim),
            ],
            psi_specs(self.frame),
        )
    }

    /// Adds a batch's x0 and ψ on its valid frames to `acc`.
    pub fn accumulate(&self, acc: &mut Accumulator, windows: &[Window], device: &Device) {
        let batch = self.batch(windows, device);
        let [b, l, width] = batch.x0.dims();
        let x0 = batch.x0.into_data().try_to_vec::<f32>().expect("f32");
        let condition = batch.condition.into_data().try_to_vec::<f32>().expect("f32");
        let valid = batch.valid.into_data().try_to_vec::<bool>().expect("bool");
        for k in 0..b * l {
            if valid[k] {
                acc.frames += 1;
                acc.add_row(Part::Target, &x0[k * width..(k + 1) * width]);
                acc.add_row(Part::Condition, &condition[k * CONDITION..(k + 1) * CONDITION]);
            }
        }
    }

    /// Standardises with `stats` from now on.
    pub fn set_statistics(&mut self, stats: &Statistics, device: &Device) -> Result<(), String> {
        let norm = Normalisers::new(stats, self.target_width(), CONDITION, device)?;
        // the training loss takes E back to natural units per coordinate: every point's d
        // values must share the first point's μ and σ (the statistic specs group them so)
        let (mean, std) = norm.target.values();
        let periodic = |v: &[f32]| v[POINTS..].chunks(self.dim).all(|c| c == &v[POINTS..POINTS + self.dim]);
        if !periodic(&mean) || !periodic(&std) {
            return Err("stage 1's statistics give E_map a μ or σ per point, not per embedding coordinate".into());
        }
        self.norm = norm;
        Ok(())
    }

    pub fn normalisers(&self) -> &Normalisers {
        &self.norm
    }

    /// x0 (natural units) standardised, as the diffusion sees it.
    pub fn diffused(&self, x0: Tensor<3>) -> Tensor<3> {
        self.norm.target.normalise(x0)
    }

    /// A diffused x0 in natural units.
    pub fn natural(&self, x: Tensor<3>) -> Tensor<3> {
        self.norm.target.denormalise(x)
    }

    /// ψ as the network takes it: standardised, its motion values (after the BPS offsets)
    /// times the motion scale.
    pub fn network_condition(&self, condition: Tensor<3>) -> Tensor<3> {
        let standardised = self.norm.condition.normalise(condition);
        if self.motion_scale == 1.0 {
            return standardised;
        }
        let [b, l, width] = standardised.dims();
        let bps = 3 * BPS_POINTS;
        let shape = standardised.clone().slice([0..b, 0..l, 0..bps]);
        let motion = standardised.slice([0..b, 0..l, bps..width]) * self.motion_scale;
        Tensor::cat(vec![shape, motion], 2)
    }

    /// The network's output with its E part in natural units (the C part stays a logit).
    pub fn from_network(&self, output: Tensor<3>) -> Tensor<3> {
        let [b, l, width] = output.dims();
        let e = self.norm.target.narrow(POINTS, width - POINTS).denormalise(output.clone().slice([
            0..b,
            0..l,
            POINTS..width,
        ]));
        Tensor::cat(vec![output.slice([0..b, 0..l, 0..POINTS]), e], 2)
    }

    pub fn target_width(&self) -> usize {
        target_width(self.dim)
    }

    /// Tensors of a batch of loader windows (read with [`COLUMNS`]).
    pub fn batch(&self, windows: &[Window], device: &Device) -> Stage1Batch {
        let (batch, length) = (windows.len(), windows[0].valid.len());
        let vertices = (self.embedding.dims()[0] - 1) as u16;
        let zero_row = i64::from(vertices);
        let mut condition = Vec::with_capacity(batch * length * CONDITION);
        let mut contact = Vec::with_capacity(batch * length * POINTS);
        let mut ids = Vec::with_capacity(batch * length * POINTS);
        let mut point_mask = Vec::with_capacity(batch * length * POINTS);
        let (mut points, mut touches) = (0usize, 0usize);
        let (mut touch_index, mut touch_ids) = (Vec::new(), Vec::new());
        let mut valid = Vec::with_capacity(batch * length);
        for w in windows {
            let c = floats(w, frames::CONTACT);
            let Values::U16(nearest) = &w.columns[frames::NEAREST_VERTEX].1 else { panic!("nearest_vertex is u16") };
            let Values::Bool(present) = &w.columns[frames::HAND_PRESENT].1 else { panic!("hand_present is bool") };
            for l in 0..length {
                push_condition(w, l, self.frame, &mut condition);
                valid.push(w.valid[l]);
                for q in 0..POINTS {
                    let h = q / BPS_POINTS;
                    let used = w.valid[l] && present[2 * l + h];
                    let value = c[l * POINTS + q];
                    let touching = used && value > 0.5;
                    contact.push(if used { value } else { 0.0 });
                    point_mask.push(if used { 1.0f32 } else { 0.0 });
                    points += usize::from(used);
                    touches += usize::from(touching);
                    if touching {
                        touch_index.push(ids.len() as i64);
                        touch_ids.push(i64::from(nearest[l * POINTS + q].min(vertices - 1)));
                    }
                    // E_map is zero where the point is not used or not in contact: the zero
                    // row (absent hands carry 65535); an id past the embedding (a damaged
                    // shard) is clamped rather than read out of bounds
                    let id = nearest[l * POINTS + q].min(vertices - 1);
                    ids.push(if touching { i64::from(id) } else { zero_row });
                }
            }
        }
        let shape3 = |width: usize| [batch, length, width];
        let contact = Tensor::<3>::from_data(TensorData::new(contact, shape3(POINTS)), device);
        let ids = Tensor::<1, Int>::from_data(TensorData::new(ids, [batch * length * POINTS]), device);
        let point_mask = Tensor::<3>::from_data(TensorData::new(point_mask, shape3(POINTS)), device);
        let embedding_map = self.embedding.clone().select(0, ids).reshape(shape3(POINTS * self.dim));
        let touch_rows = (!touch_index.is_empty()).then(|| {
            let n = touch_index.len();
            let index = Tensor::<1, Int>::from_data(TensorData::new(touch_index, [n]), device);
            let rows = self.embedding.clone().select(0, Tensor::from_data(TensorData::new(touch_ids, [n]), device));
            (index, rows)
        });
        Stage1Batch {
            x0: Tensor::cat(vec![contact.clone(), embedding_map], 2),
            touch_rows,
            condition: Tensor::from_data(TensorData::new(condition, shape3(CONDITION)), device),
            valid: Tensor::from_data(TensorData::new(valid, [batch, length]), device),
            contact,
            point_mask,
            points: points as f64,
            touches: touches as f64,
        }
    }

    /// The loss of the network's `output` (C logits, E standardised): [`Stage1::loss`] of
    /// it in natural units.
    pub fn output_loss(&self, output: Tensor<3>, batch: &Stage1Batch, weights: &Stage1Weights) -> Stage1Loss {
        self.loss(self.from_network(output), batch, weights)
    }

    /// The loss of a prediction `x0_hat` (C part as logits) in natural units against the
    /// batch's target.
    pub fn loss(&self, x0_hat: Tensor<3>, batch: &Stage1Batch, weights: &Stage1Weights) -> Stage1Loss {
        let [b, l, width] = x0_hat.dims();
        let logits = x0_hat.clone().slice([0..b, 0..l, 0..POINTS]);
        let e_hat = x0_hat.slice([0..b, 0..l, POINTS..width]);
        let rows = self.touch_rows(e_hat, batch);
        self.loss_of_parts(logits, rows, batch, weights)
    }

    /// The rows `[touches, d]` of the points in contact of an E part `[B, L, 1024·d]`.
    fn touch_rows(&self, e: Tensor<3>, batch: &Stage1Batch) -> Option<Tensor<2>> {
        let [b, l, _] = e.dims();
        let (index, _) = batch.touch_rows.as_ref()?;
        Some(e.reshape([b * l * POINTS, self.dim]).select(0, index.clone()))
    }

    /// [`Stage1::loss`] of the C logits `[B, L, 1024]` and the rows of Ê (natural units)
    /// at the batch's points in contact (`touch_rows`; None when there are none). The
    /// embedding term is Σ over those points of ‖Ê − E‖², as the masked sum over all
    /// points, at the cost of the points in contact only.
    pub fn loss_of_parts(
        &self,
        logits: Tensor<3>,
        e_hat_rows: Option<Tensor<2>>,
        batch: &Stage1Batch,
        weights: &Stage1Weights,
    ) -> Stage1Loss {
        let bce = softplus(logits.clone(), 1.0) - batch.contact.clone() * logits.clone();
        let contact = reduce::sum(bce * batch.point_mask.clone()) / batch.points.max(1.0);
        let embedding = match (e_hat_rows, &batch.touch_rows) {
            (Some(rows), Some((_, target))) => {
                reduce::sum((rows - target.clone()).powi_scalar(2)) / batch.touches.max(1.0)
            }
            _ => Tensor::<1>::zeros([1], &logits.device()),
        };
        let total = contact.clone() * weights.contact + embedding.clone() * weights.embedding;
        Stage1Loss { total, contact, embedding }
    }

    /// A per-point `[B, L, 1024]` tensor repeated over the embedding's d coordinates,
    /// `[B, L, 1024·d]` in E_map's layout.
    fn per_coordinate(&self, points: Tensor<3>) -> Tensor<3> {
        let [b, l, _] = points.dims();
        points.reshape([b, l, POINTS, 1]).repeat_dim(3, self.dim).reshape([b, l, POINTS * self.dim])
    }

    /// The network's output as the sampler's x̂0, in natural units and gated as the target
    /// is (the C part as probabilities σ(ℓ), the E part where σ(ℓ) > 0.5 and 0 elsewhere),
    /// then standardised as the diffusion sees x0 ([`Stage1::diffused`]).
    pub fn to_sample(&self, output: Tensor<3>) -> Tensor<3> {
        self.diffused(self.gate(self.from_network(output)))
    }

    /// [C logits | E] in natural units → [σ(ℓ) | E gated by σ(ℓ) > 0.5].
    pub fn gate(&self, x0_hat: Tensor<3>) -> Tensor<3> {
        let [b, l, width] = x0_hat.dims();
        let c = sigmoid(x0_hat.clone().slice([0..b, 0..l, 0..POINTS]));
        let off = self.per_coordinate(c.clone().lower_equal_elem(0.5).float()).greater_elem(0.5);
        Tensor::cat(vec![c, x0_hat.slice([0..b, 0..l, POINTS..width]).mask_fill(off, 0.0)], 2)
    }
}

/// The training loss at steps `t`: x_t = q_sample(x̃0, t, noise) of the standardised x0
/// (zero on padded frames), the denoiser's output on the standardised ψ (dropout from the
/// masks of `dropout_key` on the autodiff device), its E part in natural units, then
/// [`Stage1::loss`].
#[allow(clippy::too_many_arguments)]
pub fn training_loss(
    model: &crate::learn::model::Denoiser,
    stage: &Stage1,
    batch: &Stage1Batch,
    schedule: &crate::learn::diffusion::Schedule,
    t: &[usize],
    noise: Tensor<3>,
    dropout_key: &[u64],
    weights: &Stage1Weights,
) -> Stage1Loss {
    let [b, l, _] = batch.x0.dims();
    // [B, L, 1], broadcast over the frame's values (a repeated mask would be a 67 M-value copy)
    let frame_mask = batch.valid.clone().float().reshape([b, l, 1]);
    let x_t = schedule.q_sample(stage.diffused(batch.x0.clone()), t, noise) * frame_mask;
    let condition = stage.network_condition(batch.condition.clone());
    // the output as C logits and standardised E, from the output layer's column blocks
    let width = stage.target_width();
    let [logits, e] = model.forward_train_columns(
        x_t,
        &schedule.timesteps_of(t),
        condition,
        batch.valid.clone(),
        dropout_key,
        [0..POINTS, POINTS..width],
    );
    // E standardised with one μ, σ per embedding coordinate (checked by set_statistics):
    // only the rows of the points in contact are taken back to natural units
    let per_coordinate = stage.norm.target.narrow(POINTS, stage.dim);
    let rows = stage.touch_rows(e, batch).map(|r| {
        let n = r.dims()[0];
        per_coordinate.denormalise(r.reshape([1, n, stage.dim])).reshape([n, stage.dim])
    });
    stage.loss_of_parts(logits, rows, batch, weights)
}
