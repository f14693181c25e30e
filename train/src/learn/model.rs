//! The denoiser both stages share (MDM `model/mdm.py`; TRAINING.md, Denoiser): per-frame
//! input → Linear → latent; the per-frame condition through an MLP, added to the frame
//! tokens; the timestep as sinusoid `pe[t]` → Linear → SiLU → Linear, one token prepended;
//! sinusoidal positions over the whole sequence (token `pe[0]`, frame l `pe[l+1]`); a
//! post-norm transformer encoder with a key padding mask (the token is never masked;
//! [`crate::learn::encoder`]); an output Linear on the frames only. The network predicts
//! x0. Dropout (after the positions and inside the encoder) only in
//! [`Denoiser::forward_train`] on the autodiff device, with masks from
//! [`DropoutMasks`] of the step's key.

use crate::learn::encoder::{Encoder, linear_rows};
use crate::learn::noise::DropoutMasks;
use burn::config::Config;
use burn::module::Module;
use burn::nn::{Linear, LinearConfig, generate_sinusoids};
use burn::tensor::activation::silu;
use burn::tensor::{Bool, Device, Int, Tensor, TensorData};

/// Sizes of the denoiser (METHOD.md §6 defaults).
#[derive(Config, Debug, PartialEq)]
pub struct DenoiserConfig {
    /// Values per frame of x (the diffused target).
    pub input: usize,
    /// Values per frame of the condition.
    pub condition: usize,
    #[config(default = 512)]
    pub latent: usize,
    #[config(default = 4)]
    pub layers: usize,
    #[config(default = 4)]
    pub heads: usize,
    #[config(default = 1024)]
    pub feed_forward: usize,
    #[config(default = 0.1)]
    pub dropout: f64,
    /// Rows of the sinusoid table: covers the diffusion steps and window + 1 positions.
    #[config(default = 1024)]
    pub positions: usize,
}

impl DenoiserConfig {
    /// Refuses impossible sizes, naming them.
    pub fn validate(&self) -> Result<(), String> {
        let positive = [
            ("input", self.input),
            ("condition", self.condition),
            ("latent", self.latent),
            ("layers", self.layers),
            ("heads", self.heads),
            ("feed_forward", self.feed_forward),
        ];
        if let Some((name, _)) = positive.iter().find(|(_, v)| *v == 0) {
            return Err(format!("model.{name} must be positive"));
        }
        if !self.latent.is_multiple_of(self.heads) {
            return Err(format!("model.heads = {} does not divide model.latent = {}", self.heads, self.latent));
        }
        if !self.latent.is_multiple_of(2) {
            return Err(format!("model.latent = {} must be even (sinusoidal encodings)", self.latent));
        }
        if !(0.0..1.0).contains(&self.dropout) {
            return Err(format!("model.dropout = {} must lie in [0, 1)", self.dropout));
        }
        Ok(())
    }

    pub fn init(&self, device: &Device) -> Result<Denoiser, String> {
        self.validate()?;
        let linear = |i, o| LinearConfig::new(i, o).init(device);
        Ok(Denoiser {
            input: linear(self.input, self.latent),
            condition_in: linear(self.condition, self.latent),
            condition_out: linear(self.latent, self.latent),
            time_in: linear(self.latent, self.latent),
            time_out: linear(self.latent, self.latent),
            encoder: Encoder::new(self.latent, self.feed_forward, self.heads, self.layers, device),
            output: linear(self.latent, self.input),
            dropout: self.dropout,
            sinusoids: generate_sinusoids(self.positions, self.latent, 10_000, device),
            positions: self.positions,
        })
    }
}

/// The denoiser: parameters plus the sinusoid table (a constant: no grad, not saved).
#[derive(Module, Debug)]
pub struct Denoiser {
    input: Linear,
    condition_in: Linear,
    condition_out: Linear,
    time_in: Linear,
    time_out: Linear,
    encoder: Encoder,
    output: Linear,
    dropout: f64,
    sinusoids: Tensor<2>,
    positions: usize,
}

impl Denoiser {
    /// Draws every parameter that is still lazy (burn initialises a parameter from the
    /// device generator when it is first used), now and in the module's order, so that the
    /// initial weights do not depend on which ops first use them (a step computed whole or
    /// in parts, [`crate::run::TrainConfig::step_parts`]).
    pub fn materialise(&self) {
        struct Draw;
        impl burn::module::ModuleVisitor for Draw {
            fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
                let _ = param.val();
            }
        }
        self.visit(&mut Draw);
    }

    /// x̂0 `[B, L, input]` from x_t `[B, L, input]`, the base diffusion step of each sample,
    /// the condition `[B, L, condition]` and `valid` `[B, L]` (false = padded frame); no
    /// dropout (sampling, validation, evaluation).
    pub fn forward(&self, x_t: Tensor<3>, t: &[usize], condition: Tensor<3>, valid: Tensor<2, Bool>) -> Tensor<3> {
        rows(&self.output, self.encode(x_t, t, condition, valid, None))
    }

    /// [`Denoiser::forward`] of a training pass: with dropout from the masks of `key` when
    /// the input is on the autodiff device (none elsewhere, as in validation).
    pub fn forward_train(
        &self,
        x_t: Tensor<3>,
        t: &[usize],
        condition: Tensor<3>,
        valid: Tensor<2, Bool>,
        key: &[u64],
    ) -> Tensor<3> {
        let masks = self.training_masks(&x_t, key);
        rows(&self.output, self.encode(x_t, t, condition, valid, masks.as_ref()))
    }

    /// [`Denoiser::forward_train`]'s output columns in `ranges`, each computed on its own
    /// from the output layer's weight columns: a loss that takes the output in parts then
    /// slices no `[B, L, input]` tensor (whose backward writes a zero tensor of the whole
    /// output per slice).
    pub fn forward_train_columns<const N: usize>(
        &self,
        x_t: Tensor<3>,
        t: &[usize],
        condition: Tensor<3>,
        valid: Tensor<2, Bool>,
        key: &[u64],
        ranges: [std::ops::Range<usize>; N],
    ) -> [Tensor<3>; N] {
        let masks = self.training_masks(&x_t, key);
        let encoded = self.encode(x_t, t, condition, valid, masks.as_ref());
        let [b, l, latent] = encoded.dims();
        let encoded = encoded.reshape([b * l, latent]);
        let weight = self.output.weight.val();
        let bias = self.output.bias.as_ref().map(|p| p.val());
        ranges.map(|range| {
            let n = range.len();
            let mut y = encoded.clone().matmul(weight.clone().slice([0..latent, range.clone()]));
            if let Some(bias) = &bias {
                y = y + bias.clone().slice([range]).reshape([1, n]);
            }
            y.reshape([b, l, n])
        })
    }

    /// A training pass's dropout masks for `key`: on the autodiff device and p > 0 only.
    fn training_masks(&self, x_t: &Tensor<3>, key: &[u64]) -> Option<DropoutMasks> {
        (x_t.device().is_autodiff() && self.dropout > 0.0).then(|| DropoutMasks::new(key, self.dropout))
    }

    /// The encoded frames `[B, L, latent]` (the timestep token left out), before the output
    /// layer.
    fn encode(
        &self,
        x_t: Tensor<3>,
        t: &[usize],
        condition: Tensor<3>,
        valid: Tensor<2, Bool>,
        dropout: Option<&DropoutMasks>,
    ) -> Tensor<3> {
        let [batch, frames, _] = x_t.dims();
        let device = x_t.device();
        assert_eq!(t.len(), batch, "one diffusion step per sample");
        assert!(
            frames < self.positions && t.iter().all(|&s| s < self.positions),
            "window {frames} and steps below {} (model.positions)",
            self.positions
        );
        let latent = self.sinusoids.dims()[1];
        // timestep token: pe[t] → Linear → SiLU → Linear
        let steps: Vec<i64> = t.iter().map(|&s| s as i64).collect();
        let steps = Tensor::<1, Int>::from_data(TensorData::new(steps, [batch]), &device);
        let token =
            linear_rows(&self.time_out, silu(linear_rows(&self.time_in, self.sinusoids.clone().select(0, steps))));
        // frame tokens: input projection + condition MLP
        let condition = rows(&self.condition_out, silu(rows(&self.condition_in, condition)));
        let frames_latent = rows(&self.input, x_t) + condition;
        let sequence = Tensor::cat(vec![token.reshape([batch, 1, latent]), frames_latent], 1);
        let positions = self.sinusoids.clone().narrow(0, 0, frames + 1).reshape([1, frames + 1, latent]);
        let sequence = DropoutMasks::apply_some(dropout, sequence + positions);
        // key padding mask: true = padded; the timestep token is never masked
        let token_valid = Tensor::<2, Bool>::from_data(TensorData::new(vec![false; batch], [batch, 1]), &device);
        let mask = Tensor::cat(vec![token_valid, valid.bool_not()], 1);
        let encoded = self.encoder.forward(sequence, mask, dropout);
        encoded.slice([0..batch, 1..frames + 1, 0..latent])
    }
}

/// `linear` applied to the rows of `x` `[B, L, in]` as one `[B·L, in]` matrix. burn's
/// `Linear` keeps a 3-D input as a batched matmul against the weight broadcast over B
/// when L already fills its row tiles, and its backward then forms a weight gradient per
/// batch (`[B, in, out]`: 1.1 GB for the stage-1 input projection) and sums them; as one
/// matrix the gradient is one `[in, out]` product.
pub fn rows(linear: &Linear, x: Tensor<3>) -> Tensor<3> {
    let [b, l, width] = x.dims();
    let y = linear_rows(linear, x.reshape([b * l, width]));
    let out = y.dims()[1];
    y.reshape([b, l, out])
}
