//! The denoiser both stages share (MDM `model/mdm.py`; TRAINING.md, Denoiser): per-frame
//! input → Linear → latent; the per-frame condition through an MLP, added to the frame
//! tokens; the timestep as sinusoid `pe[t]` → Linear → SiLU → Linear, one token prepended;
//! sinusoidal positions over the whole sequence (token `pe[0]`, frame l `pe[l+1]`); a
//! post-norm transformer encoder with a key padding mask (the token is never masked);
//! an output Linear on the frames only. The network predicts x0.

use burn::config::Config;
use burn::module::Module;
use burn::nn::transformer::{TransformerEncoder, TransformerEncoderConfig, TransformerEncoderInput};
use burn::nn::{Dropout, DropoutConfig, Linear, LinearConfig, generate_sinusoids};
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
            encoder: TransformerEncoderConfig::new(self.latent, self.feed_forward, self.heads, self.layers)
                .with_dropout(self.dropout)
                .with_norm_first(false)
                .init(device),
            output: linear(self.latent, self.input),
            dropout: DropoutConfig::new(self.dropout).init(),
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
    encoder: TransformerEncoder,
    output: Linear,
    dropout: Dropout,
    sinusoids: Tensor<2>,
    positions: usize,
}

impl Denoiser {
    /// x̂0 `[B, L, input]` from x_t `[B, L, input]`, the base diffusion step of each sample,
    /// the condition `[B, L, condition]` and `valid` `[B, L]` (false = padded frame).
    pub fn forward(&self, x_t: Tensor<3>, t: &[usize], condition: Tensor<3>, valid: Tensor<2, Bool>) -> Tensor<3> {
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
        let token = self.time_out.forward(silu(self.time_in.forward(self.sinusoids.clone().select(0, steps))));
        // frame tokens: input projection + condition MLP
        let condition = self.condition_out.forward(silu(self.condition_in.forward(condition)));
        let frames_latent = self.input.forward(x_t) + condition;
        let sequence = Tensor::cat(vec![token.reshape([batch, 1, latent]), frames_latent], 1);
        let positions = self.sinusoids.clone().narrow(0, 0, frames + 1).reshape([1, frames + 1, latent]);
        let sequence = self.dropout.forward(sequence + positions);
        // key padding mask: true = padded; the timestep token is never masked
        let token_valid = Tensor::<2, Bool>::from_data(TensorData::new(vec![false; batch], [batch, 1]), &device);
        let mask = Tensor::cat(vec![token_valid, valid.bool_not()], 1);
        let encoded = self.encoder.forward(TransformerEncoderInput::new(sequence).mask_pad(mask));
        self.output.forward(encoded.slice([0..batch, 1..frames + 1, 0..latent]))
    }
}
