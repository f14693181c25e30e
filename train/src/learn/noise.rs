//! The diffusion noise ε ~ N(0, I) of a training step, drawn on the CPU from a counter
//! generator: a pure function of its key, the same bits at any thread count and on every
//! device.
//!
//! burn-flex's `Tensor::random(.., Normal)` draws every value through a ChaCha generator on
//! one thread; a stage-1 step at the paper's sizes needs 67 M of them (x0 is
//! `[32, 120, 17 408]`), and the profile of that step put about a seventh of its time in
//! that generator (for the noise and the dropout masks). Here the values come in blocks of
//! [`BLOCK`]: block `b` is a SplitMix64
//! stream seeded by `counter_rng(key ++ [b])`, turned into normals by the ziggurat method
//! (Marsaglia and Tsang 2000, in Doornik's 2005 form with 128 layers: one 64-bit draw gives
//! the layer and a uniform in (−1, 1); about 98.8% of draws end at one comparison, the rest
//! in a wedge test or the tail beyond r = 3.4426), in f64, rounded to f32. Blocks are
//! independent, so rayon fills them in any order and the result does not change; a GPU
//! device gets the same noise as flex, which keeps loss curves comparable across devices.
//!
//! The dropout masks of a training step ([`DropoutMasks`]) come from the same kind of
//! streams, one per dropout site of the forward pass in order: burn-nn's `Dropout` drew
//! them through flex's ChaCha generator (about 0.5 s of a 7 s step on one thread).

use crate::data::counter_rng;
use burn::tensor::{Device, Tensor, TensorData};
use pipeline::geometry::rng::SplitMix64;
use rayon::prelude::*;

/// Values per independently seeded block.
pub const BLOCK: usize = 1 << 16;

/// Salt of the noise keys, apart from the other counter streams of a step.
const NOISE: u64 = 0x6e_6f69_7365; // "noise"

/// The ziggurat's layers: `x[i]` the right edges (x[0] = v / f(r), x[1] = r, ..., x[128] = 0)
/// and `ratio[i] = x[i + 1] / x[i]`, for f(x) = exp(−x²/2).
struct Ziggurat {
    x: [f64; LAYERS + 1],
    ratio: [f64; LAYERS],
}

const LAYERS: usize = 128;
/// The start of the tail and the area of each layer, for 128 layers.
const R: f64 = 3.442_619_855_899;
const V: f64 = 9.912_563_035_262_17e-3;

fn ziggurat() -> &'static Ziggurat {
    static TABLE: std::sync::OnceLock<Ziggurat> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        let f = |x: f64| (-0.5 * x * x).exp();
        let mut x = [0.0; LAYERS + 1];
        x[0] = V / f(R);
        x[1] = R;
        for i in 2..LAYERS {
            x[i] = (-2.0 * (V / x[i - 1] + f(x[i - 1])).ln()).sqrt();
        }
        x[LAYERS] = 0.0;
        let mut ratio = [0.0; LAYERS];
        for i in 0..LAYERS {
            ratio[i] = x[i + 1] / x[i];
        }
        Ziggurat { x, ratio }
    })
}

/// A uniform value in (0, 1) from the top 53 bits of a draw.
fn open_unit(rng: &mut SplitMix64) -> f64 {
    (rng.next_53() + 0.5) / (1u64 << 53) as f64
}

/// One standard normal value.
fn normal(table: &Ziggurat, rng: &mut SplitMix64) -> f64 {
    loop {
        let bits = rng.next_u64();
        let layer = (bits & (LAYERS as u64 - 1)) as usize;
        // uniform in [−1, 1) from the top 53 bits (the layer took the low 7)
        let u = (bits >> 11) as f64 / (1u64 << 52) as f64 - 1.0;
        if u.abs() < table.ratio[layer] {
            return u * table.x[layer];
        }
        if layer == 0 {
            // the tail beyond r (Marsaglia's method), on u's side
            loop {
                let x = -open_unit(rng).ln() / R;
                let y = -open_unit(rng).ln();
                if 2.0 * y > x * x {
                    return if u < 0.0 { -(R + x) } else { R + x };
                }
            }
        }
        // the wedge between the layer's rectangle and the curve
        let x = u * table.x[layer];
        let f0 = (-0.5 * (table.x[layer] * table.x[layer] - x * x)).exp();
        let f1 = (-0.5 * (table.x[layer + 1] * table.x[layer + 1] - x * x)).exp();
        if f1 + open_unit(rng) * (f0 - f1) < 1.0 {
            return x;
        }
    }
}

/// `count` standard normal values for `key`.
pub fn standard_normal(key: &[u64], count: usize) -> Vec<f32> {
    let table = ziggurat();
    let mut out = vec![0.0f32; count];
    out.par_chunks_mut(BLOCK).enumerate().for_each(|(b, block)| {
        let mut words = Vec::with_capacity(key.len() + 2);
        words.push(NOISE);
        words.extend_from_slice(key);
        words.push(b as u64);
        let mut rng = counter_rng(&words);
        for v in block.iter_mut() {
            *v = normal(table, &mut rng) as f32;
        }
    });
    out
}

/// A `shape` tensor of standard normal values for `key`, on `device`.
pub fn standard_normal_tensor<const D: usize>(shape: [usize; D], key: &[u64], device: &Device) -> Tensor<D> {
    let count = shape.iter().product();
    Tensor::from_data(TensorData::new(standard_normal(key, count), shape), device)
}

/// Salt of the dropout keys.
const DROPOUT: u64 = 0x64_726f_706f_7574; // "dropout"

/// The dropout masks of one forward pass: site `k` (the k-th [`DropoutMasks::apply`] of
/// the pass) keeps each value with probability 1 − p, scaled by 1/(1 − p), from blocks of
/// [`BLOCK`] values, block `b` drawn from `counter_rng(["dropout", key.., k, b])` (two
/// 32-bit draws per 64-bit word, kept when at least ⌊p·2³²⌉). A pure function of the key
/// and the order of the sites: the same masks at any thread count and on every device.
pub struct DropoutMasks {
    key: Vec<u64>,
    p: f64,
    site: std::sync::atomic::AtomicU64,
}

impl DropoutMasks {
    /// Masks with drop probability `p` (in [0, 1)) for `key`.
    pub fn new(key: &[u64], p: f64) -> Self {
        assert!((0.0..1.0).contains(&p), "dropout probability {p} outside [0, 1)");
        DropoutMasks { key: key.to_vec(), p, site: std::sync::atomic::AtomicU64::new(0) }
    }

    /// The next site's mask of `count` values: 0 (dropped) or 1/(1 − p).
    pub fn next_mask(&self, count: usize) -> Vec<f32> {
        let site = self.site.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let threshold = (self.p * 4_294_967_296.0).round() as u64;
        let keep = (1.0 / (1.0 - self.p)) as f32;
        let key = &self.key;
        let mut out = vec![0.0f32; count];
        out.par_chunks_mut(BLOCK).enumerate().for_each(|(b, block)| {
            let mut words = Vec::with_capacity(key.len() + 3);
            words.push(DROPOUT);
            words.extend_from_slice(key);
            words.extend([site, b as u64]);
            let mut rng = counter_rng(&words);
            for pair in block.chunks_mut(2) {
                let bits = rng.next_u64();
                for (v, half) in pair.iter_mut().zip([bits & 0xffff_ffff, bits >> 32]) {
                    *v = if half >= threshold { keep } else { 0.0 };
                }
            }
        });
        out
    }

    /// `x` with the next site's mask of `masks` applied; `x` itself without masks.
    pub fn apply_some<const D: usize>(masks: Option<&DropoutMasks>, x: Tensor<D>) -> Tensor<D> {
        match masks {
            Some(masks) => masks.apply(x),
            None => x,
        }
    }

    /// `x` with the next site's mask applied (`x` itself when p = 0).
    pub fn apply<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        if self.p == 0.0 {
            return x;
        }
        let shape: [usize; D] = x.dims();
        let mask = self.next_mask(shape.iter().product());
        let mask = Tensor::<D>::from_data(TensorData::new(mask, shape), &x.device());
        x * mask
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dropout_masks_keep_one_minus_p_scaled_and_depend_on_key_and_site_only() {
        let n = 2 * BLOCK + 101;
        let masks = DropoutMasks::new(&[3, 4], 0.1);
        let first = masks.next_mask(n);
        let second = masks.next_mask(n);
        assert_ne!(first, second, "each site has its own mask");
        // another pass with the same key gives the same masks, at any thread count
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        let again = DropoutMasks::new(&[3, 4], 0.1);
        assert_eq!(one.install(|| again.next_mask(n)), first);
        assert_eq!(one.install(|| again.next_mask(n)), second);
        let scale = (1.0f64 / 0.9) as f32;
        assert!(first.iter().all(|&v| v == 0.0 || v == scale));
        // kept fraction within 5 sigma of 0.9
        let kept = first.iter().filter(|&&v| v != 0.0).count() as f64 / n as f64;
        let sigma = (0.9f64 * 0.1 / n as f64).sqrt();
        assert!((kept - 0.9).abs() < 5.0 * sigma, "kept {kept}");
        // neighbouring values are independent: P(both dropped) near p²
        let both = first.windows(2).filter(|w| w[0] == 0.0 && w[1] == 0.0).count() as f64 / (n - 1) as f64;
        assert!((both - 0.01).abs() < 0.002, "both dropped {both}");
        let other = DropoutMasks::new(&[3, 5], 0.1).next_mask(n);
        assert_ne!(other, first);
        // p = 0 keeps everything as it is
        assert!(DropoutMasks::new(&[1], 0.0).next_mask(10).iter().all(|&v| v == 1.0));
    }

    #[test]
    fn the_noise_is_a_function_of_its_key_alone() {
        let n = 3 * BLOCK + 17;
        let a = standard_normal(&[1, 2], n);
        let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
        let b = one.install(|| standard_normal(&[1, 2], n));
        assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()), "threads change the noise");
        // a shorter draw is a prefix of a longer one; another key is other noise
        assert_eq!(standard_normal(&[1, 2], 1000), a[..1000]);
        let c = standard_normal(&[1, 3], 1000);
        assert!(c.iter().zip(&a).filter(|(x, y)| x == y).count() < 5);
    }

    #[test]
    fn the_noise_is_standard_normal() {
        let n = 1 << 21;
        let x = standard_normal(&[7], n);
        let m = x.iter().map(|&v| f64::from(v)).sum::<f64>() / n as f64;
        let var = x.iter().map(|&v| (f64::from(v) - m).powi(2)).sum::<f64>() / n as f64;
        let skew = x.iter().map(|&v| (f64::from(v) - m).powi(3)).sum::<f64>() / n as f64 / var.powf(1.5);
        let kurt = x.iter().map(|&v| (f64::from(v) - m).powi(4)).sum::<f64>() / n as f64 / var.powi(2);
        // standard errors at n = 2^21: mean 7e-4, variance 1e-3, skewness 1.7e-3, kurtosis 3.4e-3
        assert!(m.abs() < 4e-3 && (var - 1.0).abs() < 6e-3, "mean {m}, variance {var}");
        assert!(skew.abs() < 1e-2 && (kurt - 3.0).abs() < 2e-2, "skewness {skew}, kurtosis {kurt}");
        // the normal CDF at a few points (Φ(−1) = 0.158655, Φ(0) = 0.5, Φ(2) = 0.977250,
        // Φ(±3) = 0.00135 and 0.99865), in the layers, the wedges and past the tail's start
        for (z, phi) in [(-1.0f32, 0.158_655), (0.0, 0.5), (2.0, 0.977_250), (-3.0, 0.001_350), (3.0, 0.998_650)] {
            let p = x.iter().filter(|&&v| v <= z).count() as f64 / n as f64;
            let se = (phi * (1.0 - phi) / n as f64).sqrt();
            assert!((p - phi).abs() < 5.0 * se, "P(x <= {z}) = {p}, Φ = {phi} (standard error {se:.1e})");
        }
        // the tail beyond the ziggurat's r on both sides: P(|x| > 3.5) = 4.653e-4, about 976
        // values here (standard error 31)
        let tail = x.iter().filter(|v| v.abs() > 3.5).count() as f64;
        assert!((tail - 4.653e-4 * n as f64).abs() < 150.0, "{tail} values beyond 3.5");
        assert!(x.iter().any(|&v| v < -3.5) && x.iter().any(|&v| v > 3.5));
        // consecutive values are uncorrelated
        for lag in [1usize, 2] {
            let r = x.iter().zip(&x[lag..]).map(|(&a, &b)| f64::from(a) * f64::from(b)).sum::<f64>() / n as f64;
            assert!(r.abs() < 4e-3, "lag-{lag} correlation {r}");
        }
    }
}
