//! Stage 2's standardisation: the statistics' segments and their accumulation, setting them,
//! and the hands between standardised and natural units.

use super::batch::Stage2Batch;
use super::{POINTS, Stage2, TARGET, V};
use crate::learn::mano::HAND;
use crate::learn::normalise::{Accumulator, Normalisers, Part, SegmentSpec, Statistics};
use burn::tensor::{Device, Tensor, TensorData};

impl Stage2 {
    /// How z and the condition are standardised: each hand's 99 values with μ per feature
    /// and one σ per 3-vector (its translation, each column of a joint's rotation), over
    /// present hands; ψ as stage 1's ([`crate::learn::stage1::psi_specs`]); C as one group and E_map as a group per embedding
    /// coordinate (as stage 1's x0); the residual per axis, not centred (its 0 means "no
    /// weight"), σ its root mean square over the vertices with a weight, at uniform random
    /// steps t of the noisy hands it is computed from
    /// ([`RESIDUAL_STATISTICS_WINDOWS`](super::RESIDUAL_STATISTICS_WINDOWS)).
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
}
