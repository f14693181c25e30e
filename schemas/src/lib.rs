//! `schemas`: the contract between `prep` and training — Arrow schemas, column names,
//! shape constants, manifest and config types. Nothing heavy depends on it.
//!
//! The tables themselves arrive with the prep issue; the shape constants used across
//! crates live here from the start so that no crate types them twice.

/// Vertices of the MANO hand mesh.
pub const HAND_VERTICES: usize = 778;
/// Joints of the MANO kinematic tree (wrist + 15 finger joints).
pub const HAND_JOINTS: usize = 16;
/// Joints with the five fingertip vertices appended (smplx order).
pub const HAND_JOINTS_WITH_TIPS: usize = 21;
/// Hand vector: transl 3 | root 6D 6 | 15 × 6D.
pub const HAND_VECTOR: usize = 99;
/// BPS basis points.
pub const BPS_POINTS: usize = 512;
