//! Object posing conventions of each dataset (FORMATS.md), one function each. All
//! results are in metres with rotations acting on column vectors.

use crate::hand::rodrigues;
use nalgebra::{Matrix3, Vector3};

/// A rigid transform `p ↦ R p + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rigid {
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
}

impl Rigid {
    pub fn apply(&self, p: [f64; 3]) -> [f64; 3] {
        (self.rotation * Vector3::from(p) + self.translation).into()
    }

    pub fn apply_all(&self, points: &[[f64; 3]]) -> Vec<[f64; 3]> {
        points.iter().map(|&p| self.apply(p)).collect()
    }
}

/// ARCTIC: a `.object.npy` row `[angle, axis-angle (3), translation mm (3)]` applied to the
/// template (mm): `v = (R · (Rz(−angle) v if articulated else v) + t) / 1000`.
/// `articulated[i]` is true where `parts.json` holds 0 (as ARCTIC's code does).
pub fn arctic_object(template_mm: &[[f64; 3]], articulated: &[bool], row: &[f64; 7]) -> Vec<[f64; 3]> {
    let rotation = rodrigues([row[1], row[2], row[3]]);
    let translation = Vector3::new(row[4], row[5], row[6]);
    let lid = rodrigues([0.0, 0.0, -row[0]]);
    template_mm
        .iter()
        .zip(articulated)
        .map(|(&v, &art)| {
            let v = Vector3::from(v);
            let local = if art { lid * v } else { v };
            ((rotation * local + translation) / 1000.0).into()
        })
        .collect()
}

/// GRAB's row-vector convention: `v_world = R(global_orient)ᵀ v + transl`.
pub fn grab_object(global_orient: [f64; 3], transl: [f64; 3]) -> Rigid {
    Rigid { rotation: rodrigues(global_orient).transpose(), translation: Vector3::from(transl) }
}
