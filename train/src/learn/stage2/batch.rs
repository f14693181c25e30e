//! Stage 2's batches: the tensors of a batch of loader windows ([`Stage2::batch`]) and what
//! each window needs besides its columns ([`WindowContext`], [`contexts`]).

use super::correspondence::p2d;
use super::penetration::SurfaceAt;
use super::{POINTS, Stage2, TARGET, V};
use crate::data::{Values, Window};
use crate::learn::mano::{HAND, Shaped};
use burn::tensor::{Bool, Device, Int, Tensor, TensorData};
use pipeline::stages::canon::Frame;
use schemas::tables::frames;
use schemas::{BPS_POINTS, HAND_BETAS};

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
    /// Tensors of a batch of loader windows (read with [`COLUMNS`](super::COLUMNS)).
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
}
