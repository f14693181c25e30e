//! Dataset sources: each lists its sequences and loads one at a time into the common
//! [`RawSequence`] that the prep stages consume. Only ARCTIC is implemented so far.

pub mod arctic;

use crate::formats::{Error, Result};
use crate::hand::HandParams;
use crate::posing::Rigid;
use crate::stages::canon::ObjectPose;
use crate::stages::object::ObjectModel;
use nalgebra::{Matrix3, Vector3};
use std::path::PathBuf;
use std::sync::Arc;

/// What identifies a sequence and where it came from.
#[derive(Clone, Debug, PartialEq)]
pub struct SequenceInfo {
    /// `dataset/subject/name`, unique in an output.
    pub id: String,
    pub dataset: String,
    pub subject: String,
    pub object: String,
    pub action: String,
    pub split: String,
    pub source_fps: f64,
    pub source_files: Vec<PathBuf>,
}

/// How an object's second part moves with the articulation angle (object frame).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Articulation {
    Rigid,
    /// Rotation by the angle about `axis` through `pivot`.
    Revolute {
        axis: [f64; 3],
        pivot: [f64; 3],
    },
}

impl Articulation {
    /// Part transforms (object frame ← part frame) at `angle`: base first.
    pub fn parts(&self, angle: f64) -> Vec<Rigid> {
        let identity = Rigid { rotation: Matrix3::identity(), translation: Vector3::zeros() };
        match *self {
            Articulation::Rigid => vec![identity],
            Articulation::Revolute { axis, pivot } => {
                let r = crate::hand::rodrigues(axis.map(|a| a * angle));
                let p = Vector3::from(pivot);
                vec![identity, Rigid { rotation: r, translation: p - r * p }]
            }
        }
    }
}

/// One sequence as every source delivers it: world object poses and both hands' MANO
/// parameters per frame (flat-mean axis-angle), in metres.
#[derive(Clone, Debug)]
pub struct RawSequence {
    pub info: SequenceInfo,
    pub object: Arc<ObjectModel>,
    pub articulation: Articulation,
    pub object_poses: Vec<ObjectPose>,
    /// `[left, right]`, one entry per frame each.
    pub hands: [Vec<HandParams>; 2],
}

impl RawSequence {
    pub fn frames(&self) -> usize {
        self.object_poses.len()
    }
}

/// Checks that every value is finite; the error names the file and field.
pub(crate) fn finite(values: &[f64], file: &std::path::Path, field: &str) -> Result<()> {
    match values.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(Error::Unexpected {
            path: field.to_owned(),
            expected: "finite values".into(),
            found: format!("{} at element {i}", values[i]),
        }
        .in_file(file)),
    }
}
