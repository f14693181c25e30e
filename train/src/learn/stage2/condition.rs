//! The condition built for the denoiser: ψ, C and E_map (masked by the augmentation) and the
//! residual of the noisy hands, each as the config switches it.

use super::batch::Stage2Batch;
use super::{Stage2, V};
use burn::tensor::Tensor;

impl Stage2 {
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
}
