//! Pose-corrective offsets (`posedirs` · pose feature), the hot loop of LBS, a chunk of
//! frames at a time as vector lanes (AVX2 where present), summed in a fixed order.

use super::POSE_BASIS;

/// Pose offsets of up to [`CHUNK`] frames, `offsets[f·R + r] = Σ_k posedirs[r][k] ·
/// features[f][k]` (R = V·3 rows): the hot loop of LBS. Every output is summed in k order,
/// one product and one addition at a time (no fused multiply-add), so it is the same bit
/// for bit whatever the chunk size, lane count or instruction set; the frames of a chunk
/// are the vector lanes, and each `posedirs` row is read once per chunk.
pub(super) fn pose_offsets(posedirs: &[f64], features: &[[f64; POSE_BASIS]], offsets: &mut [f64]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked just above).
        unsafe { pose_offsets_avx2(posedirs, features, offsets) };
        return;
    }
    pose_offsets_lanes(posedirs, features, offsets);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn pose_offsets_avx2(posedirs: &[f64], features: &[[f64; POSE_BASIS]], offsets: &mut [f64]) {
    pose_offsets_lanes(posedirs, features, offsets);
}

#[inline(always)]
fn pose_offsets_lanes(posedirs: &[f64], features: &[[f64; POSE_BASIS]], offsets: &mut [f64]) {
    if features.len() <= 4 {
        pose_offsets_n::<4>(posedirs, features, offsets)
    } else {
        pose_offsets_n::<CHUNK>(posedirs, features, offsets)
    }
}

#[inline(always)]
fn pose_offsets_n<const N: usize>(posedirs: &[f64], features: &[[f64; POSE_BASIS]], offsets: &mut [f64]) {
    let rows = posedirs.len() / POSE_BASIS;
    let frames = features.len();
    assert!(frames <= N && offsets.len() == frames * rows, "pose offsets: {frames} frames, {N} lanes");
    // features transposed, k-major with one lane per frame (missing frames are zero)
    let mut columns = vec![[0.0f64; N]; POSE_BASIS];
    for (f, feature) in features.iter().enumerate() {
        for (column, &x) in columns.iter_mut().zip(feature) {
            column[f] = x;
        }
    }
    for (row, dirs) in posedirs.chunks_exact(POSE_BASIS).enumerate() {
        let mut acc = [0.0f64; N];
        for (&d, column) in dirs.iter().zip(&columns) {
            for f in 0..N {
                acc[f] += d * column[f];
            }
        }
        for f in 0..frames {
            offsets[f * rows + row] = acc[f];
        }
    }
}

/// Frames per pose-corrective matrix product in [`ManoModel::forward_batch`](super::ManoModel::forward_batch).
pub(super) const CHUNK: usize = 32;

#[cfg(test)]
mod tests {
    use super::*;

    /// Each offset is the k-ordered sum of products, whatever the lane count and whether
    /// the CPU's vector unit (AVX2 where present) or the plain build computes it.
    #[test]
    fn pose_offsets_are_the_ordered_sums_on_every_path() {
        let rows = 7;
        let mut rng = crate::geometry::rng::SplitMix64::new(5);
        let mut next = || rng.next_53() / (1u64 << 53) as f64 - 0.5;
        let posedirs: Vec<f64> = (0..rows * POSE_BASIS).map(|_| next()).collect();
        for frames in [1, 3, 4, 5, 31, CHUNK] {
            let features: Vec<[f64; POSE_BASIS]> = (0..frames).map(|_| [0; POSE_BASIS].map(|_| next())).collect();
            let mut expected = vec![0.0; frames * rows];
            for (f, feature) in features.iter().enumerate() {
                for r in 0..rows {
                    let mut sum = 0.0;
                    for k in 0..POSE_BASIS {
                        sum += posedirs[r * POSE_BASIS + k] * feature[k];
                    }
                    expected[f * rows + r] = sum;
                }
            }
            let mut dispatched = vec![f64::NAN; frames * rows];
            pose_offsets(&posedirs, &features, &mut dispatched);
            let mut plain = vec![f64::NAN; frames * rows];
            pose_offsets_lanes(&posedirs, &features, &mut plain);
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&dispatched), bits(&expected), "{frames} frames, dispatched");
            assert_eq!(bits(&plain), bits(&expected), "{frames} frames, plain");
        }
    }
}
