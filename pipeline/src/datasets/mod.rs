//! Dataset sources: each lists its sequences and loads one at a time into the common
//! [`RawSequence`] that the prep stages consume: ARCTIC, GRAB and HOI4D (CAMS release).

pub mod arctic;
pub mod grab;
pub mod hoi4d;

use crate::formats::{Error, Result};
use crate::hand::{HandParams, ManoModel};
use crate::posing::Rigid;
use crate::stages::canon::ObjectPose;
use crate::stages::object::ObjectModel;
use nalgebra::{Matrix3, Vector3};
use std::path::PathBuf;
use std::sync::Arc;

/// The file at a dataset root that says its sequences were made around the stand-in hand
/// of `data/hand_model` (the embedded sample, the synthetic sets of `data/make_synthetic.py`),
/// so that prep may pose them with it. Real captures have none, and prep refuses to pose
/// them with the stand-in (`HandModels::is_stand_in`).
pub const STAND_IN_MARKER: &str = "STAND_IN_HAND";

/// Whether the dataset at `root` says it was made around the stand-in hand ([`STAND_IN_MARKER`]).
pub fn made_with_stand_in(root: &std::path::Path) -> bool {
    root.join(STAND_IN_MARKER).is_file()
}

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
    /// `[left, right]`, one entry per frame each; empty for a hand the dataset does not
    /// have (HOI4D records the right hand only).
    pub hands: [Vec<HandParams>; 2],
    /// A hand's own model (GRAB's personalised template); `None`: the shared MANO model.
    pub models: [Option<Arc<ManoModel>>; 2],
    /// Betas a dataset ships beside a personalised template (GRAB `*_betas.npy`), kept for
    /// reference (`sequences.source_betas`); the hands are posed with their own `betas`.
    pub recorded_betas: [Option<Vec<f64>>; 2],
    /// Where the hand shape came from (`betas`, `vtemp+betas_file`, `vtemp`, ...).
    pub shape_source: String,
    /// The source file's frame index of each frame (after resampling).
    pub source_frames: Vec<u32>,
    /// Frames in the source file.
    pub source_frame_count: u32,
    /// Frame rate after resampling.
    pub fps: f64,
    /// Per frame: the dataset's own contact annotation (GRAB's object contact labels).
    pub dataset_contact: Option<Vec<bool>>,
    /// Radians: how far the articulated part's motion is from a rotation about one fixed
    /// axis (HOI4D, where the articulation is recovered from two rigid parts).
    pub articulation_residual: Option<f64>,
    /// Metres: the same for the pivot (translation not explained by the rotation).
    pub pivot_residual: Option<f64>,
}

impl RawSequence {
    /// A sequence at its source rate with the shared hand models.
    pub fn new(
        info: SequenceInfo,
        object: Arc<ObjectModel>,
        articulation: Articulation,
        object_poses: Vec<ObjectPose>,
        hands: [Vec<HandParams>; 2],
    ) -> RawSequence {
        let frames = object_poses.len() as u32;
        RawSequence {
            fps: info.source_fps,
            info,
            object,
            articulation,
            object_poses,
            hands,
            models: [None, None],
            recorded_betas: [None, None],
            shape_source: "betas".into(),
            source_frames: (0..frames).collect(),
            source_frame_count: frames,
            dataset_contact: None,
            articulation_residual: None,
            pivot_residual: None,
        }
    }

    pub fn frames(&self) -> usize {
        self.object_poses.len()
    }

    /// Whether the dataset has each hand.
    pub fn present(&self) -> [bool; 2] {
        [!self.hands[0].is_empty(), !self.hands[1].is_empty()]
    }

    /// Keeps every `source_fps / fps`-th frame from the first; `fps` must divide the
    /// source rate.
    pub fn resample(mut self, fps: f64) -> Result<RawSequence> {
        let ratio = self.fps / fps;
        let step = ratio.round();
        if fps.is_nan() || fps <= 0.0 || step < 1.0 || (ratio - step).abs() > 1e-9 {
            let file = self.info.source_files.first().cloned().unwrap_or_default();
            return Err(Error::malformed(
                "resample",
                format!("target rate {fps} fps does not divide the source rate {} fps", self.fps),
            )
            .in_file(&file));
        }
        let step = step as usize;
        if step == 1 {
            return Ok(self);
        }
        fn every<T: Clone>(v: &[T], step: usize) -> Vec<T> {
            v.iter().step_by(step).cloned().collect()
        }
        self.object_poses = every(&self.object_poses, step);
        for h in &mut self.hands {
            *h = every(h, step);
        }
        self.source_frames = every(&self.source_frames, step);
        self.dataset_contact = self.dataset_contact.as_deref().map(|c| every(c, step));
        self.fps = fps;
        Ok(self)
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
