//! The denoiser's post-norm transformer encoder: the computation of burn-nn's
//! `TransformerEncoder` (`norm_first = false`, GELU feed-forward, padding mask filled with
//! −10⁴ before the softmax, dropout on the attention weights, on both residual branches and
//! inside the feed-forward), with the same parameter names and initialisers, so that
//! checkpoints and `python/manidext_torch.py` read it unchanged. Written
//! here for two reasons the profile of a stage-1 step gave:
//!
//! - every Linear runs on the `[B·S, d]` rows as one matrix. burn-nn's keeps a 3-D input
//!   as a batched matmul against the weight broadcast over B when S fills its row tiles,
//!   and the backward then forms one weight gradient per batch element and sums them;
//! - the dropout masks come from [`DropoutMasks`] (counter streams filled on all threads,
//!   the same on every device) instead of the device's generator, one value at a time.
//!
//! Without masks (sampling, validation, evaluation) there is no dropout, as burn-nn's
//! `Dropout` has none off the autodiff device.

use crate::learn::noise::DropoutMasks;
use burn::module::Module;
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig};
use burn::tensor::activation::{gelu, softmax};
use burn::tensor::{Bool, Device, Tensor};

/// The fewest rows a Linear runs on ([`linear_rows`]).
pub const GENERAL_ROWS: usize = 65;

/// `linear` on the rows of `x` `[N, in]`, run on at least [`GENERAL_ROWS`] rows (zeros after
/// `x`'s, cut off again): gemm (0.19) takes its small-matrix path, whose blocks over the
/// `in` products differ from its general path's, when both sides are at most 64 wide, so
/// without this a row's bits would depend on how many rows (windows, sequences, samples)
/// run beside it. A no-op at the paper's sizes (L + 1 = 121 rows a window).
pub fn linear_rows(linear: &Linear, x: Tensor<2>) -> Tensor<2> {
    let [n, width] = x.dims();
    if n >= GENERAL_ROWS {
        return linear.forward(x);
    }
    let padded = Tensor::cat(vec![x.clone(), Tensor::zeros([GENERAL_ROWS - n, width], &x.device())], 0);
    linear.forward(padded).narrow(0, 0, n)
}

/// The value the padded keys' scores are filled with (burn-nn's `min_float`).
const MASKED: f32 = -1.0e4;

/// The encoder's layers.
#[derive(Module, Debug)]
pub struct Encoder {
    layers: Vec<EncoderLayer>,
}

#[derive(Module, Debug)]
struct EncoderLayer {
    mha: Attention,
    pwff: FeedForward,
    norm_1: LayerNorm,
    norm_2: LayerNorm,
}

#[derive(Module, Debug)]
struct Attention {
    query: Linear,
    key: Linear,
    value: Linear,
    output: Linear,
    heads: usize,
}

#[derive(Module, Debug)]
struct FeedForward {
    linear_inner: Linear,
    linear_outer: Linear,
}

impl Encoder {
    /// `layers` layers of width `latent`, `heads` heads and a feed-forward of `feed_forward`,
    /// with the initialisers of burn-nn's `TransformerEncoderConfig`.
    pub fn new(latent: usize, feed_forward: usize, heads: usize, layers: usize, device: &Device) -> Encoder {
        let initializer = Initializer::KaimingUniform { gain: 1.0 / 3.0f64.sqrt(), fan_out_only: false };
        let linear = |i, o| LinearConfig::new(i, o).with_initializer(initializer.clone()).init(device);
        let norm = || LayerNormConfig::new(latent).with_epsilon(1e-5).init(device);
        let layers = (0..layers)
            .map(|_| {
                // burn-nn's order: attention (query, key, value, output), the norms, the feed-forward
                let mha = Attention {
                    query: linear(latent, latent),
                    key: linear(latent, latent),
                    value: linear(latent, latent),
                    output: linear(latent, latent),
                    heads,
                };
                let (norm_1, norm_2) = (norm(), norm());
                let pwff = FeedForward {
                    linear_inner: linear(latent, feed_forward),
                    linear_outer: linear(feed_forward, latent),
                };
                EncoderLayer { mha, pwff, norm_1, norm_2 }
            })
            .collect();
        Encoder { layers }
    }

    /// The encoded `[B, S, d]` sequence; `padded` `[B, S]` is true at keys no query
    /// attends to; `dropout`: the masks of a training pass, None for none.
    pub fn forward(&self, x: Tensor<3>, padded: Tensor<2, Bool>, dropout: Option<&DropoutMasks>) -> Tensor<3> {
        let [b, s, d] = x.dims();
        let pass = Pass { sequences: [b, s], padded: padded.reshape([b, 1, 1, s]), dropout };
        let mut rows = x.reshape([b * s, d]);
        for layer in &self.layers {
            rows = layer.forward(rows, &pass);
        }
        rows.reshape([b, s, d])
    }
}

/// What every layer of one pass shares: B sequences of S rows, the padded keys
/// `[B, 1, 1, S]`, the dropout masks.
struct Pass<'a> {
    sequences: [usize; 2],
    padded: Tensor<4, Bool>,
    dropout: Option<&'a DropoutMasks>,
}

impl Pass<'_> {
    fn drop<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        DropoutMasks::apply_some(self.dropout, x)
    }
}

impl EncoderLayer {
    /// Post-norm: x = norm_1(x + drop(attention(x))); x = norm_2(x + drop(ff(x))), on rows.
    fn forward(&self, x: Tensor<2>, pass: &Pass) -> Tensor<2> {
        let attended = self.mha.forward(x.clone(), pass);
        let x = self.norm_1.forward(x + pass.drop(attended));
        let inner = pass.drop(gelu(linear_rows(&self.pwff.linear_inner, x.clone())));
        let fed = linear_rows(&self.pwff.linear_outer, inner);
        self.norm_2.forward(x + pass.drop(fed))
    }
}

impl Attention {
    /// Self-attention of the rows `[B·S, d]` of B sequences of S.
    fn forward(&self, x: Tensor<2>, pass: &Pass) -> Tensor<2> {
        let [b, s] = pass.sequences;
        let d = x.dims()[1];
        let (h, dk) = (self.heads, d / self.heads);
        let heads = |linear: &Linear| linear_rows(linear, x.clone()).reshape([b, s, h, dk]).swap_dims(1, 2);
        let (q, k, v) = (heads(&self.query), heads(&self.key), heads(&self.value));
        let scores = q.matmul(k.transpose()).div_scalar((dk as f32).sqrt()).mask_fill(pass.padded.clone(), MASKED);
        let weights = pass.drop(softmax(scores, 3));
        let context = weights.matmul(v).swap_dims(1, 2).reshape([b * s, d]);
        linear_rows(&self.output, context)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::model::DenoiserConfig;
    use burn::nn::transformer::{TransformerEncoderConfig, TransformerEncoderInput};
    use burn::tensor::{Distribution, TensorData};

    fn values<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    /// Sequences of 7, the second padded after 4.
    fn padded(device: &Device) -> Tensor<2, Bool> {
        let mask: Vec<bool> = (0..14).map(|i| i >= 7 + 4).collect();
        Tensor::from_data(TensorData::new(mask, [2, 7]), device)
    }

    #[test]
    fn it_computes_as_burn_nns_post_norm_encoder_with_its_weights() {
        use burn::store::{ModuleSnapshot, SafetensorsStore};
        let device = Device::flex();
        let (latent, ff, heads, layers) = (24, 40, 3, 2);
        device.seed(1);
        let x = Tensor::<3>::random([2, 7, latent], Distribution::Normal(0.0, 1.0), &device);
        let theirs = TransformerEncoderConfig::new(latent, ff, heads, layers)
            .with_dropout(0.1)
            .with_norm_first(false)
            .init(&device);
        let want = values(theirs.forward(TransformerEncoderInput::new(x.clone()).mask_pad(padded(&device))));
        // burn-nn's weights, by name, into this encoder (as a checkpoint of either is read)
        let mut store = SafetensorsStore::from_bytes(None);
        theirs.save_into(&mut store).unwrap();
        let bytes = store.get_bytes().unwrap();
        let mut ours = Encoder::new(latent, ff, heads, layers, &device);
        let applied = ours.load_from(&mut SafetensorsStore::from_bytes(Some(bytes))).unwrap();
        assert!(applied.missing.is_empty() && applied.unused.is_empty(), "{applied:?}");
        let got = values(ours.forward(x, padded(&device), None));
        let worst = want.iter().zip(&got).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(worst < 1e-5, "largest difference {worst}");
    }

    #[test]
    fn dropout_is_the_keys_and_only_in_training_on_the_autodiff_device() {
        let device = Device::flex().autodiff();
        device.seed(5);
        let model = DenoiserConfig::new(6, 3)
            .with_latent(16)
            .with_layers(2)
            .with_heads(2)
            .with_feed_forward(32)
            .with_positions(64)
            .with_dropout(0.3)
            .init(&device)
            .unwrap();
        let x = Tensor::<3>::random([2, 7, 6], Distribution::Normal(0.0, 1.0), &device);
        let c = Tensor::<3>::random([2, 7, 3], Distribution::Normal(0.0, 1.0), &device);
        let valid = padded(&device).bool_not();
        let run = |key: &[u64]| values(model.forward_train(x.clone(), &[3, 9], c.clone(), valid.clone(), key));
        let plain = values(model.forward(x.clone(), &[3, 9], c.clone(), valid.clone()));
        let a = run(&[1, 2]);
        assert_eq!(a, run(&[1, 2]), "the same key, the same masks");
        assert_ne!(a, run(&[1, 3]), "another key, other masks");
        assert_ne!(a, plain, "training drops");
        // the output in column blocks is the output, with the same masks
        let [left, right] =
            model.forward_train_columns(x.clone(), &[3, 9], c.clone(), valid.clone(), &[1, 2], [0..2, 2..6]);
        let joined = values(Tensor::cat(vec![left, right], 2));
        assert!(joined.iter().zip(&a).all(|(p, q)| (p - q).abs() < 1e-6), "{joined:?} vs {a:?}");
        // off the autodiff device (validation) forward_train has no dropout
        let inner = model.valid();
        let inner_device = device.clone().inner();
        let x = Tensor::<3>::from_data(x.into_data(), &inner_device);
        let c = Tensor::<3>::from_data(c.into_data(), &inner_device);
        let valid = padded(&inner_device).bool_not();
        let valid_out = values(inner.forward_train(x.clone(), &[3, 9], c.clone(), valid.clone(), &[1, 2]));
        assert_eq!(valid_out, values(inner.forward(x, &[3, 9], c, valid)));
        // (the autodiff device's kernels may round differently in the last bits)
        assert!(valid_out.iter().zip(&plain).all(|(a, b)| (a - b).abs() < 1e-5));
    }
}
