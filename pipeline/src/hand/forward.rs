//! Posing: blend shapes, joint regression, joint rotations (Rodrigues), forward
//! kinematics, and the chunked, parallel forward pass over frames.

use super::offsets::{CHUNK, pose_offsets};
use super::skin::{Kinematics, SKIN_LANES, SkinInput, skin};
use super::{ForwardOptions, HandOutput, HandParams, ManoModel, NUM_JOINTS, Orient, POSE_BASIS, POSE_DIM, Pose};
use crate::formats::{Error, Result};
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;

/// Rotation matrix of an axis-angle vector (Rodrigues). smplx adds 1e-8 to the vector
/// before taking its norm; here small angles use the series instead, which differs
/// from smplx by less than 1e-8 rad and is exact at zero.
pub fn rodrigues(r: [f64; 3]) -> Matrix3<f64> {
    let v = Vector3::from(r);
    let angle = v.norm();
    let k = v.cross_matrix();
    if angle < 1e-6 {
        // sin θ/θ ≈ 1 − θ²/6, (1 − cos θ)/θ² ≈ 1/2 − θ²/24
        let a = 1.0 - angle * angle / 6.0;
        let b = 0.5 - angle * angle / 24.0;
        return Matrix3::identity() + k * a + k * k * b;
    }
    let axis = k / angle;
    Matrix3::identity() + axis * angle.sin() + axis * axis * (1.0 - angle.cos())
}

impl ManoModel {
    pub fn num_vertices(&self) -> usize {
        self.v_template.len()
    }

    /// Step 1: `v_template + shapedirs · β` (V × 3).
    pub fn blend_shapes(&self, betas: &[f64]) -> Result<Vec<[f64; 3]>> {
        if betas.len() > self.num_betas {
            return Err(Error::malformed(
                "mano",
                format!("{} betas given, the model has {}", betas.len(), self.num_betas),
            ));
        }
        let b = self.num_betas;
        Ok(self
            .v_template
            .iter()
            .enumerate()
            .map(|(vertex, t)| {
                let mut out = *t;
                for (c, slot) in out.iter_mut().enumerate() {
                    let dirs = &self.shapedirs[(vertex * 3 + c) * b..(vertex * 3 + c) * b + betas.len()];
                    *slot += dirs.iter().zip(betas).map(|(d, beta)| d * beta).sum::<f64>();
                }
                out
            })
            .collect())
    }

    /// Step 2: `J_regressor · v` (16 × 3).
    pub fn regress_joints(&self, vertices: &[[f64; 3]]) -> [[f64; 3]; NUM_JOINTS] {
        let mut joints = [[0.0; 3]; NUM_JOINTS];
        for (joint, row) in joints.iter_mut().zip(&self.j_regressor) {
            for &(i, w) in row {
                for c in 0..3 {
                    joint[c] += w * vertices[i][c];
                }
            }
        }
        joints
    }

    /// The shaped rest joints J(β); `J[0]` is the wrist MANO rotates the root about.
    pub fn rest_joints(&self, betas: &[f64]) -> Result<[[f64; 3]; NUM_JOINTS]> {
        Ok(self.regress_joints(&self.blend_shapes(betas)?))
    }

    /// The 45 axis-angle finger values a pose stands for (before `hands_mean`).
    pub fn decode_pca(&self, coeffs: &[f64]) -> Result<Vec<f64>> {
        if coeffs.len() > POSE_DIM {
            return Err(Error::malformed(
                "mano",
                format!("{} PCA coefficients given, at most {POSE_DIM}", coeffs.len()),
            ));
        }
        let mut pose = vec![0.0; POSE_DIM];
        for (k, c) in coeffs.iter().enumerate() {
            let component = &self.hands_components[k * POSE_DIM..(k + 1) * POSE_DIM];
            for (p, x) in pose.iter_mut().zip(component) {
                *p += c * x;
            }
        }
        Ok(pose)
    }

    /// The 16 joint rotations of `params` (root first).
    pub fn joint_rotations(&self, params: &HandParams, options: &ForwardOptions) -> Result<[Matrix3<f64>; NUM_JOINTS]> {
        let mut rotations = [Matrix3::identity(); NUM_JOINTS];
        rotations[0] = match params.global_orient {
            Orient::AxisAngle(r) => rodrigues(r),
            Orient::Matrix(m) => m,
        };
        let axis_angle = match &params.hand_pose {
            Pose::AxisAngle(p) if p.len() == POSE_DIM => Some(p.clone()),
            Pose::AxisAngle(p) => {
                return Err(Error::malformed("mano", format!("hand pose has {} values, expected {POSE_DIM}", p.len())));
            }
            Pose::Pca(c) => Some(self.decode_pca(c)?),
            Pose::Matrices(m) if m.len() == NUM_JOINTS - 1 => {
                rotations[1..].copy_from_slice(m);
                None
            }
            Pose::Matrices(m) => {
                return Err(Error::malformed(
                    "mano",
                    format!("{} pose matrices, expected {}", m.len(), NUM_JOINTS - 1),
                ));
            }
        };
        if let Some(mut pose) = axis_angle {
            if !options.flat_hand_mean {
                for (p, m) in pose.iter_mut().zip(&self.hands_mean) {
                    *p += m;
                }
            }
            for j in 1..NUM_JOINTS {
                let r = &pose[(j - 1) * 3..j * 3];
                rotations[j] = rodrigues([r[0], r[1], r[2]]);
            }
        }
        Ok(rotations)
    }

    /// Poses one hand.
    pub fn forward(&self, params: &HandParams, options: &ForwardOptions) -> Result<HandOutput> {
        let mut out = self.forward_chunk(std::slice::from_ref(params), options)?;
        Ok(out.pop().expect("one frame in, one out"))
    }

    /// Poses many frames in parallel (rayon); results in input order. Frames go in
    /// chunks whose pose correctives are one matrix product, so `posedirs` (the largest
    /// array, 2.5 MB for MANO) is streamed once per chunk instead of once per frame.
    pub fn forward_batch(&self, params: &[HandParams], options: &ForwardOptions) -> Result<Vec<HandOutput>> {
        let chunks: Vec<Vec<HandOutput>> =
            params.par_chunks(CHUNK).map(|chunk| self.forward_chunk(chunk, options)).collect::<Result<_>>()?;
        Ok(chunks.into_iter().flatten().collect())
    }

    fn forward_chunk(&self, params: &[HandParams], options: &ForwardOptions) -> Result<Vec<HandOutput>> {
        let v_count = self.num_vertices();
        if let Some(&tip) = options.fingertip_vertices.iter().find(|&&t| t >= v_count) {
            return Err(Error::malformed("mano", format!("fingertip vertex {tip} outside the {v_count}-vertex mesh")));
        }
        let mut shaped: Vec<Shaped> = Vec::with_capacity(params.len());
        let mut features = Vec::with_capacity(params.len());
        for (f, p) in params.iter().enumerate() {
            // consecutive frames usually share their betas: shape once
            let (v_shaped, rest) = match shaped.last() {
                Some((v, r, _)) if params[f - 1].betas == p.betas => (v.clone(), *r),
                _ => {
                    let v = self.blend_shapes(&p.betas)?;
                    let r = self.regress_joints(&v);
                    (std::sync::Arc::new(v), r)
                }
            };
            let rotations = self.joint_rotations(p, options)?;
            // Pose feature (R_j − I), j = 1..15, row-major: 135 values.
            let mut pose_feature = [0.0; POSE_BASIS];
            for j in 1..NUM_JOINTS {
                let delta = rotations[j] - Matrix3::identity();
                for r in 0..3 {
                    for c in 0..3 {
                        pose_feature[(j - 1) * 9 + r * 3 + c] = delta[(r, c)];
                    }
                }
            }
            shaped.push((v_shaped, rest, rotations));
            features.push(pose_feature);
        }
        // Pose offsets for the whole chunk: each posedirs row once, against every frame.
        let mut offsets = vec![0.0; params.len() * v_count * 3];
        pose_offsets(&self.posedirs, &features, &mut offsets);
        let kinematics: Vec<Kinematics> =
            shaped.iter().map(|(_, rest, rotations)| self.kinematics(rest, rotations)).collect();
        let transl: Vec<[f64; 3]> = params.iter().map(|p| p.transl).collect();
        let shaped_vertices: Vec<&[[f64; 3]]> = shaped.iter().map(|s| s.0.as_slice()).collect();
        let mut vertices = vec![Vec::with_capacity(v_count); params.len()];
        // lanes of 16 frames keep the 16 joints' lane-wise transforms (24 KB) in L1
        for start in (0..params.len()).step_by(SKIN_LANES) {
            let end = (start + SKIN_LANES).min(params.len());
            let input = SkinInput {
                weights: &self.weights,
                shaped: &shaped_vertices[start..end],
                offsets: &offsets[start * v_count * 3..end * v_count * 3],
                kinematics: &kinematics[start..end],
                transl: &transl[start..end],
            };
            skin(&input, &mut vertices[start..end]);
        }
        Ok(vertices
            .into_iter()
            .zip(kinematics.iter().zip(&transl))
            .map(|(vertices, (k, t))| {
                let t = Vector3::from(*t);
                let mut joints: Vec<[f64; 3]> = k.world_pos.iter().map(|p| (p + t).into()).collect();
                joints.extend(options.fingertip_vertices.iter().map(|&tip| vertices[tip]));
                HandOutput { vertices, joints }
            })
            .collect())
    }

    /// Forward kinematics of one frame: each joint frame's world rotation and position,
    /// and the skinning transforms `A_j = [G_R | G_t − G_R · J_j]`.
    fn kinematics(&self, rest: &[[f64; 3]; NUM_JOINTS], rotations: &[Matrix3<f64>; NUM_JOINTS]) -> Kinematics {
        let mut world_rot = [Matrix3::identity(); NUM_JOINTS];
        let mut world_pos = [Vector3::zeros(); NUM_JOINTS];
        for j in 0..NUM_JOINTS {
            let joint = Vector3::from(rest[j]);
            match self.parents[j] {
                None => {
                    world_rot[j] = rotations[j];
                    world_pos[j] = joint;
                }
                Some(p) => {
                    world_rot[j] = world_rot[p] * rotations[j];
                    world_pos[j] = world_rot[p] * (joint - Vector3::from(rest[p])) + world_pos[p];
                }
            }
        }
        let skin_t = std::array::from_fn(|j| world_pos[j] - world_rot[j] * Vector3::from(rest[j]));
        Kinematics { world_rot, world_pos, skin_t }
    }
}

/// A frame before posing: shaped vertices (shared between frames with equal betas),
/// rest joints and joint rotations.
type Shaped = (std::sync::Arc<Vec<[f64; 3]>>, [[f64; 3]; NUM_JOINTS], [Matrix3<f64>; NUM_JOINTS]);
