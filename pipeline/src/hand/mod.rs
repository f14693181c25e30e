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

mod forward;
mod load;
mod models;
mod offsets;
mod skin;

pub use forward::rodrigues;
pub use models::HandModels;

use nalgebra::Matrix3;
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
