//! ARCTIC (`arctic_data/data/`, FORMATS.md): `raw_seqs/sNN/<object>_<grab|use>_NN.mano.npy`
//! (pickled dict of both hands: `rot`, `pose` relative to `hands_mean`, `trans` in metres,
//! `shape` (10,) or (T,10)), `.object.npy` (T×7: angle, axis-angle, translation in mm), and
//! `meta/object_vtemplates/<object>/mesh.obj` (mm) with `parts.json` (0 = the part that
//! turns about −z through the template origin, as ARCTIC's code does).

use super::{Articulation, RawSequence, SequenceInfo, finite};
use crate::formats::{self, Error, Result, mesh};
use crate::hand::{HandModels, HandParams, ManoModel, Orient, Pose};
use crate::stages::canon::ObjectPose;
use crate::stages::object::ObjectModel;
use nalgebra::Vector3;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// ARCTIC's articulation: about −z through the template origin.
pub const ARTICULATION: Articulation = Articulation::Revolute { axis: [0.0, 0.0, -1.0], pivot: [0.0, 0.0, 0.0] };

/// A discovered sequence (not loaded yet).
#[derive(Clone, Debug, PartialEq)]
pub struct SequenceRef {
    pub info: SequenceInfo,
    pub mano: PathBuf,
    pub object: PathBuf,
}

/// The object and the action of a sequence's file stem `<object>_<grab|use>_NN`, with
/// ARCTIC's own suffixes `_retake` and `_retake2` on seven sequences
/// (`microwave_use_01_retake`): the first two `_` fields, as ARCTIC's code takes them
/// (object names have no underscore). `None` for a stem with fewer than three fields.
fn object_and_action(stem: &str) -> Option<(&str, &str)> {
    let mut fields = stem.split('_');
    let (object, action) = (fields.next()?, fields.next()?);
    fields.next()?;
    (!object.is_empty() && !action.is_empty()).then_some((object, action))
}

/// The ARCTIC root: the folder holding `raw_seqs/` and `meta/`.
pub struct Arctic {
    root: PathBuf,
    test_subjects: Vec<String>,
    objects: Mutex<HashMap<String, Arc<ObjectModel>>>,
}

fn bad(path: &Path, message: String) -> Error {
    Error::malformed("arctic", message).in_file(path)
}

impl Arctic {
    /// `root` may be `arctic_data/data` or a folder above it that holds `arctic_data/data`.
    pub fn new(root: &Path, test_subjects: &[String]) -> Result<Arctic> {
        let candidates = [root.to_owned(), root.join("data"), root.join("arctic_data/data")];
        let root =
            candidates.iter().find(|c| c.join("raw_seqs").is_dir()).cloned().ok_or_else(|| {
                bad(root, "no raw_seqs/ folder here (expected ARCTIC's arctic_data/data layout)".into())
            })?;
        Ok(Arctic { root, test_subjects: test_subjects.to_vec(), objects: Mutex::new(HashMap::new()) })
    }

    /// Every `<object>_<action>_NN[_retake[2]].mano.npy` under `raw_seqs/sNN/`, sorted by id.
    pub fn discover(&self) -> Result<Vec<SequenceRef>> {
        let raw = self.root.join("raw_seqs");
        let read_dir = |p: &Path| std::fs::read_dir(p).map_err(|error| Error::Io { path: p.to_owned(), error });
        let mut out = Vec::new();
        for subject in read_dir(&raw)? {
            let subject = subject.map_err(|error| Error::Io { path: raw.clone(), error })?.path();
            let Some(subject_name) = subject.file_name().and_then(|n| n.to_str()).map(str::to_owned) else { continue };
            if !subject.is_dir() || !subject_name.starts_with('s') {
                continue;
            }
            for entry in read_dir(&subject)? {
                let path = entry.map_err(|error| Error::Io { path: subject.clone(), error })?.path();
                let Some(name) = path.file_name().and_then(|n| n.to_str()) else { continue };
                let Some(stem) = name.strip_suffix(".mano.npy") else { continue };
                let Some((object, action)) = object_and_action(stem) else {
                    return Err(bad(&path, format!("{name}: expected <object>_<grab|use>_NN[_retake[2]].mano.npy")));
                };
                let split = if self.test_subjects.contains(&subject_name) { "test" } else { "train" };
                out.push(SequenceRef {
                    info: SequenceInfo {
                        id: format!("arctic/{subject_name}/{stem}"),
                        dataset: "arctic".into(),
                        subject: subject_name.clone(),
                        object: object.to_owned(),
                        action: action.to_owned(),
                        split: split.into(),
                        source_fps: 30.0,
                        source_files: vec![path.clone(), subject.join(format!("{stem}.object.npy"))],
                    },
                    object: subject.join(format!("{stem}.object.npy")),
                    mano: path,
                });
            }
        }
        out.sort_by(|a, b| a.info.id.cmp(&b.info.id));
        if out.is_empty() {
            return Err(bad(&raw, "no *.mano.npy sequences found".into()));
        }
        Ok(out)
    }

    /// The object template (metres; part 1 = parts.json value 0), loaded once.
    pub fn object(&self, name: &str) -> Result<Arc<ObjectModel>> {
        if let Some(o) = self.objects.lock().expect("object cache").get(name) {
            return Ok(o.clone());
        }
        let dir = self.root.join("meta/object_vtemplates").join(name);
        let obj = dir.join("mesh.obj");
        if !obj.is_file() {
            return Err(bad(&obj, format!("object template for {name:?} is missing")));
        }
        let m = mesh::load(&obj)?;
        let parts_path = dir.join("parts.json");
        let text = std::fs::read(&parts_path).map_err(|error| Error::Io { path: parts_path.clone(), error })?;
        let parts: Vec<u8> =
            serde_json::from_slice(&text).map_err(|e| bad(&parts_path, format!("not a list of 0/1: {e}")))?;
        if parts.len() != m.vertices.len() || parts.iter().any(|&p| p > 1) {
            return Err(bad(
                &parts_path,
                format!("{} labels for {} vertices (expected one 0/1 per vertex)", parts.len(), m.vertices.len()),
            ));
        }
        let vertices = m.vertices.iter().map(|v| v.map(|c| c / 1000.0)).collect();
        let model = Arc::new(ObjectModel::new(
            name,
            vertices,
            m.faces,
            parts.iter().map(|&p| u8::from(p == 0)).collect(),
            Some([0.0, 0.0, -1.0]),
        ));
        self.objects.lock().expect("object cache").insert(name.to_owned(), model.clone());
        Ok(model)
    }

    /// Loads and validates one sequence.
    pub fn load(&self, seq: &SequenceRef, hands: &HandModels) -> Result<RawSequence> {
        let object = self.object(&seq.info.object)?;
        let arr = formats::load(&seq.object)?;
        let arr = arr.at().f64_array("T,7").map_err(|e| e.in_file(&seq.object))?;
        let frames = arr.shape[0];
        finite(&arr.data, &seq.object, "object")?;
        let object_poses = (0..frames)
            .map(|k| {
                let r = arr.row(k);
                ObjectPose {
                    rotation: crate::hand::rodrigues([r[1], r[2], r[3]]),
                    translation: Vector3::new(r[4], r[5], r[6]) / 1000.0,
                    articulation: r[0],
                }
            })
            .collect();
        let value = formats::load(&seq.mano)?;
        let in_file = |e: Error| e.in_file(&seq.mano);
        let mut tracks: [Vec<HandParams>; 2] = [Vec::new(), Vec::new()];
        for (h, (side, model)) in [("left", &hands.left), ("right", &hands.right)].into_iter().enumerate() {
            let hand = value.at().get(side).map_err(in_file)?;
            let rot = hand.get("rot").and_then(|a| a.f64_array("T,3")).map_err(in_file)?;
            let pose = hand.get("pose").and_then(|a| a.f64_array("T,45")).map_err(in_file)?;
            let trans = hand.get("trans").and_then(|a| a.f64_array("T,3")).map_err(in_file)?;
            let shape = hand.get("shape").and_then(|a| a.as_array_f64()).map_err(in_file)?;
            for (field, t) in [("rot", &rot), ("pose", &pose), ("trans", &trans)] {
                if t.shape[0] != frames {
                    return Err(bad(
                        &seq.mano,
                        format!("{side}.{field} has {} frames, {} has {frames}", t.shape[0], seq.object.display()),
                    ));
                }
                finite(&t.data, &seq.mano, &format!("{side}.{field}"))?;
            }
            let per_frame = match shape.shape.as_slice() {
                [10] => false,
                [t, 10] if *t == frames => true,
                other => {
                    return Err(Error::Unexpected {
                        path: format!("{side}.shape"),
                        expected: format!("float array of shape (10,) or ({frames},10)"),
                        found: formats::array::shape_str(other),
                    }
                    .in_file(&seq.mano));
                }
            };
            finite(&shape.data, &seq.mano, &format!("{side}.shape"))?;
            tracks[h] = (0..frames)
                .map(|k| {
                    to_flat_mean(
                        model,
                        rot.row(k),
                        pose.row(k),
                        trans.row(k),
                        if per_frame { shape.row(k) } else { &shape.data },
                    )
                })
                .collect();
        }
        Ok(RawSequence::new(seq.info.clone(), object, ARTICULATION, object_poses, tracks))
    }
}

/// ARCTIC's pose is relative to hands_mean: store it flat-mean (absolute).
fn to_flat_mean(model: &ManoModel, rot: &[f64], pose: &[f64], trans: &[f64], betas: &[f64]) -> HandParams {
    HandParams {
        betas: betas.to_vec(),
        global_orient: Orient::AxisAngle([rot[0], rot[1], rot[2]]),
        hand_pose: Pose::AxisAngle(pose.iter().zip(&model.hands_mean).map(|(p, m)| p + m).collect()),
        transl: [trans[0], trans[1], trans[2]],
    }
}

#[cfg(test)]
mod tests {
    use super::object_and_action;

    #[test]
    fn the_object_is_the_first_field_and_the_action_the_second_retakes_included() {
        // the names ARCTIC ships (bash/assets/checksum.json), the seven retakes among them
        for (stem, object, action) in [
            ("box_grab_01", "box", "grab"),
            ("capsulemachine_use_04", "capsulemachine", "use"),
            ("microwave_use_01_retake", "microwave", "use"),
            ("espressomachine_use_01_retake", "espressomachine", "use"),
            ("ketchup_grab_01_retake2", "ketchup", "grab"),
            ("laptop_use_02_retake", "laptop", "use"),
            ("waffleiron_grab_01_retake", "waffleiron", "grab"),
        ] {
            assert_eq!(object_and_action(stem), Some((object, action)), "{stem}");
        }
        for stem in ["box", "box_grab", "_grab_01", "box__01", ""] {
            assert_eq!(object_and_action(stem), None, "{stem:?}");
        }
    }
}
