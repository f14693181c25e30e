//! The MANO hand model and linear blend skinning, step for step as smplx's `lbs.py`:
//!
//! 1. `v_shaped = v_template + shapedirs · β`                      (blend_shapes)
//! 2. `J = J_regressor · v_shaped`                                 (vertices2joints)
//! 3. `R_j = rodrigues(θ_j)`; pose feature `(R_j − I)`, j = 1..15  → `posedirs`
//! 4. forward kinematics: `G_j = G_parent(j) · [R_j | J_j − J_parent(j)]`, the root
//!    rotating about J0 (the shaped wrist), not the origin     (batch_rigid_transform)
//! 5. skinning: `v = Σ_j w_vj (G_j · [v_posed − J_j; 1])`, then `transl` added last.
//!
//! Joints: the 16 of MANO's tree, then 5 fingertip vertices (smplx order: thumb, index,
//! middle, ring, pinky; default vertex ids 744, 320, 443, 554, 671). Units are the
//! model's (metres for MANO). Loading reads the original py2 pickle (chumpy values,
//! scipy csc `J_regressor`, Fortran-order `kintree_table`), chumpy-free conversions and
//! `.npz` files with the same keys.

// Index loops mirror the equations (joint j, vertex v, component c).
#![allow(clippy::needless_range_loop)]

use crate::formats::{self, At, Error, Result, Value};
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// Joints in MANO's kinematic tree.
pub const NUM_JOINTS: usize = 16;
/// Axis-angle finger pose length (15 joints × 3).
pub const POSE_DIM: usize = 45;
/// Pose-corrective basis size (15 joints × 9).
pub const POSE_BASIS: usize = 135;
/// smplx's MANO fingertip vertices: thumb, index, middle, ring, pinky.
pub const SMPLX_FINGERTIPS: [usize; 5] = [744, 320, 443, 554, 671];
/// MANO's parents (joint order: wrist; index, middle, pinky, ring, thumb chains of 3).
pub const MANO_PARENTS: [Option<usize>; NUM_JOINTS] = [
    None,
    Some(0),
    Some(1),
    Some(2),
    Some(0),
    Some(4),
    Some(5),
    Some(0),
    Some(7),
    Some(8),
    Some(0),
    Some(10),
    Some(11),
    Some(0),
    Some(13),
    Some(14),
];

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Side {
    Left,
    Right,
}

impl Side {
    /// Index in every two-hand axis of the project: left = 0, right = 1.
    pub fn index(self) -> usize {
        match self {
            Side::Left => 0,
            Side::Right => 1,
        }
    }

    /// `MANO_LEFT.pkl` / `MANO_RIGHT.pkl` and other names that say the side.
    pub fn from_file_name(path: &Path) -> Option<Side> {
        let name = path.file_name()?.to_str()?.to_ascii_lowercase();
        match (name.contains("left"), name.contains("right")) {
            (true, false) => Some(Side::Left),
            (false, true) => Some(Side::Right),
            _ => None,
        }
    }
}

/// How to load a model file.
#[derive(Clone, Debug, Default)]
pub struct LoadOptions {
    /// The hand side when the file name does not tell it.
    pub side: Option<Side>,
    /// Negate the x component of the left hand's `shapedirs` (the known MANO bug fix).
    /// Off by default: ARCTIC, GRAB and Text2HOI fitted their betas without it.
    pub fix_left_shapedirs: bool,
}

/// How to pose the model.
#[derive(Clone, Debug)]
pub struct ForwardOptions {
    /// `true`: finger poses are absolute; `false`: `hands_mean` is added (smplx default).
    pub flat_hand_mean: bool,
    /// Vertex ids of the five fingertip joints (thumb, index, middle, ring, pinky).
    pub fingertip_vertices: [usize; 5],
}

impl Default for ForwardOptions {
    fn default() -> Self {
        ForwardOptions { flat_hand_mean: false, fingertip_vertices: SMPLX_FINGERTIPS }
    }
}

/// A MANO-layout hand model. Arrays are row-major with the shapes in the comments.
#[derive(Clone, Debug, PartialEq)]
pub struct ManoModel {
    pub side: Side,
    /// V × 3
    pub v_template: Vec<[f64; 3]>,
    /// F × 3
    pub faces: Vec<[u32; 3]>,
    /// V × 3 × B, flattened
    pub shapedirs: Vec<f64>,
    pub num_betas: usize,
    /// V × 3 × 135, flattened
    pub posedirs: Vec<f64>,
    /// 16 sparse rows of (vertex, weight)
    pub j_regressor: Vec<Vec<(usize, f64)>>,
    /// V × 16
    pub weights: Vec<[f64; NUM_JOINTS]>,
    pub parents: [Option<usize>; NUM_JOINTS],
    /// 45 × 45, rows are PCA components
    pub hands_components: Vec<f64>,
    /// 45
    pub hands_mean: Vec<f64>,
    /// Where it was loaded from (for messages and hashes).
    pub source: Option<PathBuf>,
}

/// Root orientation: axis-angle or a rotation matrix.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Orient {
    AxisAngle([f64; 3]),
    Matrix(Matrix3<f64>),
}

/// Finger pose of the 15 non-root joints.
#[derive(Clone, Debug, PartialEq)]
pub enum Pose {
    /// 45 axis-angle values (relative to `hands_mean` unless `flat_hand_mean`).
    AxisAngle(Vec<f64>),
    /// n ≤ 45 PCA coefficients: `pose = coeffs · hands_components[:n]`, then as AxisAngle.
    Pca(Vec<f64>),
    /// 15 rotation matrices, final (absolute) joint rotations; `hands_mean` is not added.
    Matrices(Vec<Matrix3<f64>>),
}

/// One frame's parameters for one hand.
#[derive(Clone, Debug, PartialEq)]
pub struct HandParams {
    /// Up to `num_betas` shape coefficients (missing ones are zero).
    pub betas: Vec<f64>,
    pub global_orient: Orient,
    pub hand_pose: Pose,
    pub transl: [f64; 3],
}

impl HandParams {
    /// Zero shape, identity pose, no translation.
    pub fn zero() -> Self {
        HandParams {
            betas: Vec::new(),
            global_orient: Orient::AxisAngle([0.0; 3]),
            hand_pose: Pose::AxisAngle(vec![0.0; POSE_DIM]),
            transl: [0.0; 3],
        }
    }
}

/// Posed hand.
#[derive(Clone, Debug, PartialEq)]
pub struct HandOutput {
    /// V × 3
    pub vertices: Vec<[f64; 3]>,
    /// 16 tree joints then 5 fingertips (21).
    pub joints: Vec<[f64; 3]>,
}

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

/// Pose offsets of up to [`CHUNK`] frames, `offsets[f·R + r] = Σ_k posedirs[r][k] ·
/// features[f][k]` (R = V·3 rows): the hot loop of LBS. Every output is summed in k order,
/// one product and one addition at a time (no fused multiply-add), so it is the same bit
/// for bit whatever the chunk size, lane count or instruction set; the frames of a chunk
/// are the vector lanes, and each `posedirs` row is read once per chunk.
fn pose_offsets(posedirs: &[f64], features: &[[f64; POSE_BASIS]], offsets: &mut [f64]) {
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

fn bad_model(at: &At<'_>, what: impl Into<String>, found: impl Into<String>) -> Error {
    Error::Unexpected { path: at.path().to_owned(), expected: what.into(), found: found.into() }
}

impl ManoModel {
    /// Loads `MANO_{LEFT,RIGHT}.pkl` (original or chumpy-free) or an `.npz` with the same keys.
    pub fn load(path: &Path, options: &LoadOptions) -> Result<ManoModel> {
        let side = Side::from_file_name(path).or(options.side).ok_or_else(|| {
            Error::malformed(
                "mano",
                "cannot tell the hand side from the file name; name it MANO_LEFT/MANO_RIGHT or give the side",
            )
            .in_file(path)
        })?;
        let value = formats::load(path)?;
        let mut model = ManoModel::from_value(&value, side, options).map_err(|e| e.in_file(path))?;
        model.source = Some(path.to_owned());
        Ok(model)
    }

    /// Builds the model from a loaded value tree (any of the three layouts).
    pub fn from_value(value: &Value, side: Side, options: &LoadOptions) -> Result<ManoModel> {
        let root = value.at();
        let v_template = root.get("v_template")?.f64_array("V,3")?;
        let v = v_template.shape[0];
        let faces = root.get("f")?.i64_array("F,3")?;
        let shapedirs = root.get("shapedirs")?.f64_array(&format!("{v},3,B"))?;
        let posedirs = root.get("posedirs")?.f64_array(&format!("{v},3,{POSE_BASIS}"))?;
        let weights = root.get("weights")?.f64_array(&format!("{v},{NUM_JOINTS}"))?;
        let hands_components = root.get("hands_components")?.f64_array(&format!("{POSE_DIM},{POSE_DIM}"))?;
        let hands_mean = root.get("hands_mean")?.f64_array(&format!("{POSE_DIM}"))?;

        let j_at = root.get("J_regressor")?;
        let j_regressor: Vec<Vec<(usize, f64)>> = match j_at.as_csc() {
            Ok(csc) => {
                if (csc.rows, csc.cols) != (NUM_JOINTS, v) {
                    return Err(bad_model(
                        &j_at,
                        format!("sparse ({NUM_JOINTS}, {v})"),
                        format!("({}, {})", csc.rows, csc.cols),
                    ));
                }
                let mut rows = vec![Vec::new(); NUM_JOINTS];
                for col in 0..csc.cols {
                    for p in csc.indptr[col]..csc.indptr[col + 1] {
                        rows[csc.indices[p]].push((col, csc.data[p]));
                    }
                }
                rows
            }
            Err(_) => {
                let dense = j_at.f64_array(&format!("{NUM_JOINTS},{v}"))?;
                (0..NUM_JOINTS)
                    .map(|j| {
                        dense.row(j).iter().enumerate().filter(|(_, w)| **w != 0.0).map(|(i, w)| (i, *w)).collect()
                    })
                    .collect()
            }
        };

        let kt_at = root.get("kintree_table")?;
        let kintree = kt_at.i64_array(&format!("2,{NUM_JOINTS}"))?;
        let mut parents = [None; NUM_JOINTS];
        for j in 0..NUM_JOINTS {
            let (parent, id) = (kintree.data[j], kintree.data[NUM_JOINTS + j]);
            if id != j as i64 {
                return Err(bad_model(
                    &kt_at,
                    format!("joint ids 0..{NUM_JOINTS} in order"),
                    format!("id {id} at column {j}"),
                ));
            }
            parents[j] = match parent {
                4294967295 | -1 if j == 0 => None,
                p if j > 0 && (0..j as i64).contains(&p) => Some(p as usize),
                p => {
                    return Err(bad_model(
                        &kt_at,
                        "a parent before each joint (root: 4294967295)",
                        format!("parent {p} of joint {j}"),
                    ));
                }
            };
        }

        let mut faces_out = Vec::with_capacity(faces.shape[0]);
        for f in faces.data.chunks_exact(3) {
            let mut tri = [0u32; 3];
            for (slot, &i) in tri.iter_mut().zip(f) {
                *slot = u32::try_from(i)
                    .ok()
                    .filter(|&i| (i as usize) < v)
                    .ok_or_else(|| bad_model(&root, format!("face indices below {v}"), format!("f holds {i}")))?;
            }
            faces_out.push(tri);
        }

        let num_betas = shapedirs.shape[2];
        let mut shapedirs = shapedirs.data;
        if side == Side::Left && options.fix_left_shapedirs {
            for vertex in 0..v {
                for b in 0..num_betas {
                    shapedirs[vertex * 3 * num_betas + b] *= -1.0;
                }
            }
        }
        let model = ManoModel {
            side,
            v_template: v_template.data.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
            faces: faces_out,
            shapedirs,
            num_betas,
            posedirs: posedirs.data,
            j_regressor,
            weights: weights.data.chunks_exact(NUM_JOINTS).map(|c| c.try_into().expect("16 weights")).collect(),
            parents,
            hands_components: hands_components.data,
            hands_mean: hands_mean.data,
            source: None,
        };
        let all_finite =
            model.shapedirs.iter().chain(&model.posedirs).chain(&model.hands_components).all(|x| x.is_finite())
                && model.v_template.iter().flatten().all(|x| x.is_finite());
        if !all_finite {
            return Err(bad_model(&root, "finite model arrays", "NaN or Inf"));
        }
        Ok(model)
    }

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

/// One frame's forward kinematics (see [`ManoModel::kinematics`]).
struct Kinematics {
    world_rot: [Matrix3<f64>; NUM_JOINTS],
    world_pos: [Vector3<f64>; NUM_JOINTS],
    skin_t: [Vector3<f64>; NUM_JOINTS],
}

/// Frames skinned together, one per vector lane.
const SKIN_LANES: usize = 16;

/// What skinning needs of up to [`SKIN_LANES`] frames (index f = frame f).
struct SkinInput<'a> {
    weights: &'a [[f64; NUM_JOINTS]],
    /// Each frame's shaped vertices.
    shaped: &'a [&'a [[f64; 3]]],
    /// Each frame's pose offsets, V × 3 per frame.
    offsets: &'a [f64],
    kinematics: &'a [Kinematics],
    transl: &'a [[f64; 3]],
}

/// Skinning of up to [`SKIN_LANES`] frames: `v = (Σ_j w_vj A_j) · [v_shaped + offset; 1]`
/// plus `transl`, the frames as vector lanes, appended to `out[f]`. Each lane does the
/// same operations in the same order whatever the number of frames or the instruction
/// set (AVX2 where present), so one frame posed alone is bit for bit the same as in a batch.
fn skin(input: &SkinInput<'_>, out: &mut [Vec<[f64; 3]>]) {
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

/// A frame before posing: shaped vertices (shared between frames with equal betas),
/// rest joints and joint rotations.
type Shaped = (std::sync::Arc<Vec<[f64; 3]>>, [[f64; 3]; NUM_JOINTS], [Matrix3<f64>; NUM_JOINTS]);

/// Frames per pose-corrective matrix product in [`ManoModel::forward_batch`].
const CHUNK: usize = 32;

/// Both hands of a model folder.
#[derive(Clone, Debug)]
pub struct HandModels {
    pub left: ManoModel,
    pub right: ManoModel,
}

impl HandModels {
    /// Loads `MANO_LEFT` and `MANO_RIGHT` (`.pkl` or `.npz`) from a folder.
    pub fn load_dir(dir: &Path, options: &LoadOptions) -> Result<HandModels> {
        let find =
            |stem: &str| -> Result<PathBuf> {
                ["pkl", "npz"].iter().map(|ext| dir.join(format!("{stem}.{ext}"))).find(|p| p.is_file()).ok_or_else(
                    || Error::malformed("mano", format!("no {stem}.pkl or {stem}.npz in {}", dir.display())),
                )
            };
        let (left_path, right_path) = (find("MANO_LEFT")?, find("MANO_RIGHT")?);
        // the two files parse side by side (tens of milliseconds each, before any work can start)
        let (left, right) = std::thread::scope(|scope| {
            let left =
                scope.spawn(|| ManoModel::load(&left_path, &LoadOptions { side: Some(Side::Left), ..options.clone() }));
            let right = ManoModel::load(&right_path, &LoadOptions { side: Some(Side::Right), ..options.clone() });
            (left.join().unwrap_or_else(|panic| std::panic::resume_unwind(panic)), right)
        });
        Ok(HandModels { left: left?, right: right? })
    }

    /// SHA-256 of everything in both models that shapes a posed hand (templates, faces,
    /// blend shapes, regressor, weights, tree, PCA basis and mean), so that an output made
    /// with another MANO, or with the left-hand shapedirs fix, never passes for this one.
    pub fn content_hash(&self) -> String {
        use sha2::{Digest, Sha256};
        let mut hasher = Sha256::new();
        let mut floats = |values: &mut dyn Iterator<Item = f64>| {
            for v in values {
                hasher.update(v.to_le_bytes());
            }
        };
        for model in [&self.left, &self.right] {
            floats(&mut model.v_template.iter().flatten().copied());
            floats(&mut model.shapedirs.iter().copied());
            floats(&mut model.posedirs.iter().copied());
            floats(&mut model.weights.iter().flatten().copied());
            floats(&mut model.hands_components.iter().copied());
            floats(&mut model.hands_mean.iter().copied());
            for row in &model.j_regressor {
                floats(&mut row.iter().flat_map(|&(i, w)| [i as f64, w]));
                floats(&mut std::iter::once(f64::NAN)); // row separator
            }
            floats(&mut model.faces.iter().flatten().map(|&i| f64::from(i)));
            floats(&mut model.parents.iter().map(|p| p.map_or(-1.0, |p| p as f64)));
            floats(&mut [model.num_betas as f64, model.side.index() as f64].into_iter());
        }
        hasher.finalize().iter().map(|b| format!("{b:02x}")).collect()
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
