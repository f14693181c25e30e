//! The six loss terms of a prediction against the batch and their weighted total (the
//! penetration term's search is in `penetration.rs`).

use super::batch::Stage2Batch;
use super::{Stage2, V};
use crate::learn::mano::{HAND, JOINTS};
use crate::learn::reduce;
use burn::tensor::Tensor;
use schemas::BPS_POINTS;

/// The loss terms of one batch, in [`TERMS`](super::TERMS) order, and their weighted total.
#[derive(Clone, Debug)]
pub struct Stage2Loss {
    pub total: Tensor<1>,
    pub terms: Vec<Tensor<1>>,
}

impl Stage2 {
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
}
