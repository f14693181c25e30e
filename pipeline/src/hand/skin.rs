//! Skinning: each vertex moved by its weighted blend of the joint transforms, frames as
//! vector lanes (AVX2 where present), the same bits whatever the lane count.

use super::NUM_JOINTS;
use nalgebra::{Matrix3, Vector3};

/// One frame's forward kinematics (see [`ManoModel::kinematics`](super::ManoModel::kinematics)).
pub(super) struct Kinematics {
    pub(super) world_rot: [Matrix3<f64>; NUM_JOINTS],
    pub(super) world_pos: [Vector3<f64>; NUM_JOINTS],
    pub(super) skin_t: [Vector3<f64>; NUM_JOINTS],
}

/// Frames skinned together, one per vector lane.
pub(super) const SKIN_LANES: usize = 16;

/// What skinning needs of up to [`SKIN_LANES`] frames (index f = frame f).
pub(super) struct SkinInput<'a> {
    pub(super) weights: &'a [[f64; NUM_JOINTS]],
    /// Each frame's shaped vertices.
    pub(super) shaped: &'a [&'a [[f64; 3]]],
    /// Each frame's pose offsets, V × 3 per frame.
    pub(super) offsets: &'a [f64],
    pub(super) kinematics: &'a [Kinematics],
    pub(super) transl: &'a [[f64; 3]],
}

/// Skinning of up to [`SKIN_LANES`] frames: `v = (Σ_j w_vj A_j) · [v_shaped + offset; 1]`
/// plus `transl`, the frames as vector lanes, appended to `out[f]`. Each lane does the
/// same operations in the same order whatever the number of frames or the instruction
/// set (AVX2 where present), so one frame posed alone is bit for bit the same as in a batch.
pub(super) fn skin(input: &SkinInput<'_>, out: &mut [Vec<[f64; 3]>]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked just above).
        unsafe { skin_avx2(input, out) };
        return;
    }
    skin_lanes(input, out);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn skin_avx2(input: &SkinInput<'_>, out: &mut [Vec<[f64; 3]>]) {
    skin_lanes(input, out);
}

#[inline(always)]
fn skin_lanes(input: &SkinInput<'_>, out: &mut [Vec<[f64; 3]>]) {
    if input.shaped.len() <= 4 { skin_n::<4>(input, out) } else { skin_n::<SKIN_LANES>(input, out) }
}

#[inline(always)]
fn skin_n<const N: usize>(input: &SkinInput<'_>, out: &mut [Vec<[f64; 3]>]) {
    let SkinInput { weights, shaped, offsets, kinematics, transl } = *input;
    let (frames, v_count) = (shaped.len(), weights.len());
    assert!(frames <= N && kinematics.len() == frames && offsets.len() == frames * v_count * 3);
    // per joint: rotation (row-major) then translation, lane f = frame f (missing frames 0)
    let mut transforms = [[[0.0f64; N]; 12]; NUM_JOINTS];
    let mut shift = [[0.0f64; N]; 3];
    for (f, k) in kinematics.iter().enumerate() {
        for (j, lanes) in transforms.iter_mut().enumerate() {
            for r in 0..3 {
                for c in 0..3 {
                    lanes[r * 3 + c][f] = k.world_rot[j][(r, c)];
                }
                lanes[9 + r][f] = k.skin_t[j][r];
            }
        }
        for r in 0..3 {
            shift[r][f] = transl[f][r];
        }
    }
    for (vertex, w) in weights.iter().enumerate() {
        let mut blend = [[0.0f64; N]; 12];
        for (lanes, &w) in transforms.iter().zip(w) {
            if w != 0.0 {
                for (b, a) in blend.iter_mut().zip(lanes) {
                    for f in 0..N {
                        b[f] += a[f] * w;
                    }
                }
            }
        }
        let mut posed = [[0.0f64; N]; 3];
        for f in 0..frames {
            let o = &offsets[(f * v_count + vertex) * 3..(f * v_count + vertex) * 3 + 3];
            for c in 0..3 {
                posed[c][f] = shaped[f][vertex][c] + o[c];
            }
        }
        let mut v = [[0.0f64; N]; 3];
        for r in 0..3 {
            for f in 0..N {
                v[r][f] = blend[r * 3][f] * posed[0][f]
                    + blend[r * 3 + 1][f] * posed[1][f]
                    + blend[r * 3 + 2][f] * posed[2][f]
                    + blend[9 + r][f]
                    + shift[r][f];
            }
        }
        for (f, vertices) in out.iter_mut().enumerate().take(frames) {
            vertices.push([v[0][f], v[1][f], v[2][f]]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Skinning gives the same bits on the dispatched (AVX2 where present) and plain paths,
    /// and a frame's vertices do not depend on the frames beside it in the lanes.
    #[test]
    fn skinning_lanes_agree_on_every_path() {
        let mut rng = crate::geometry::rng::SplitMix64::new(9);
        let mut next = || rng.next_53() / (1u64 << 53) as f64 - 0.5;
        let vertices = 9;
        let weights: Vec<[f64; NUM_JOINTS]> =
            (0..vertices).map(|v| std::array::from_fn(|j| if (j + v) % 3 == 0 { next() + 0.5 } else { 0.0 })).collect();
        let frame = |next: &mut dyn FnMut() -> f64| Kinematics {
            world_rot: std::array::from_fn(|_| Matrix3::from_fn(|_, _| next())),
            world_pos: std::array::from_fn(|_| Vector3::from_fn(|_, _| next())),
            skin_t: std::array::from_fn(|_| Vector3::from_fn(|_, _| next())),
        };
        let shaped: Vec<[f64; 3]> = (0..vertices).map(|_| [next(), next(), next()]).collect();
        let kinematics: Vec<Kinematics> = (0..SKIN_LANES).map(|_| frame(&mut next)).collect();
        let transl: Vec<[f64; 3]> = (0..SKIN_LANES).map(|_| [next(), next(), next()]).collect();
        let offsets: Vec<f64> = (0..SKIN_LANES * vertices * 3).map(|_| next() * 0.01).collect();
        let run = |frames: std::ops::Range<usize>, plain: bool| {
            let shaped = vec![shaped.as_slice(); frames.len()];
            let mut out = vec![Vec::new(); frames.len()];
            let input = SkinInput {
                weights: &weights,
                shaped: &shaped,
                offsets: &offsets[frames.start * vertices * 3..frames.end * vertices * 3],
                kinematics: &kinematics[frames.clone()],
                transl: &transl[frames],
            };
            if plain {
                skin_lanes(&input, &mut out)
            } else {
                skin(&input, &mut out)
            }
            out
        };
        let all = run(0..SKIN_LANES, false);
        assert_eq!(all, run(0..SKIN_LANES, true));
        for f in [0, 4, 15] {
            assert_eq!(run(f..f + 1, false)[0], all[f], "frame {f} alone");
            assert_eq!(run(f..f + 1, true)[0], all[f], "frame {f} alone, plain");
        }
        assert_eq!(run(3..8, false), all[3..8].to_vec());
        // vertex 0 of frame 2 by hand: blend of the weighted transforms applied to the posed point
        let (k, w) = (&kinematics[2], &weights[0]);
        let p = Vector3::from(shaped[0])
            + Vector3::new(offsets[2 * vertices * 3], offsets[2 * vertices * 3 + 1], offsets[2 * vertices * 3 + 2]);
        let mut expected = Vector3::from(transl[2]);
        for j in 0..NUM_JOINTS {
            expected += (k.world_rot[j] * p + k.skin_t[j]) * w[j];
        }
        for c in 0..3 {
            assert!((all[2][0][c] - expected[c]).abs() < 1e-12, "vertex by hand");
        }
    }
}
