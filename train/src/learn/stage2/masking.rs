//! The masking augmentation: which samples' and frames' contact information is zeroed.

use pipeline::geometry::rng::SplitMix64;

/// The masking augmentation of one batch: per sample and frame, 1 where the contact
/// information stays, 0 where it is zeroed.
pub fn masking(rng: &mut SplitMix64, samples: usize, length: usize, p_sample: f64, p_frame: f64) -> Vec<f32> {
    let mut keep = Vec::with_capacity(samples * length);
    let mut u = || rng.next_53() / (1u64 << 53) as f64;
    for _ in 0..samples {
        let whole = u() < p_sample;
        for _ in 0..length {
            let frame = u() < p_frame;
            keep.push(if whole || frame { 0.0 } else { 1.0 });
        }
    }
    keep
}
