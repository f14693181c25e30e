//! Trajectory files: an object motion that is in no dataset, for `manidext sample
//! --trajectory FILE`. A UTF-8 text file:
//!
//! ```text
//! # comments and blank lines are skipped
//! object = arctic/box          # dataset/object_id of the data's objects.parquet, or:
//! # mesh = my_mug.obj          # a mesh of one's own (OBJ or PLY, metres; relative to this file)
//! # part = lid.obj             # with mesh: the part that turns, about
//! # axis = 0 0 -1              #   this axis through
//! # pivot = 0 0 0              #   this point, both in the mesh's (the base part's) frame
//! # dataset = arctic           # with mesh: whose BPS basis (needed when the data has several)
//! fps = 30                     # optional (default 30)
//! hands = both                 # optional: both (default), left or right
//! id = my/box/lift             # optional: the sequence id of the output (default: the file name)
//! # then one line per frame, 13 numbers: the world rotation of the object's base part
//! # row-major (r00 r01 r02 r10 r11 r12 r20 r21 r22), its translation in metres
//! # (tx ty tz) and the articulation angle in radians (0 for rigid objects)
//! 1 0 0  0 1 0  0 0 1   0.0 0.0 0.5   0.0
//! ```
//!
//! The condition ψ of every frame is computed as prep computes it (METHOD.md §1, §3): the
//! relative motion `ω, v, α` from consecutive poses and the BPS of the object at the
//! frame's articulation against the dataset's basis (for data prepped in the world frame,
//! the BPS in world axes; ψ then takes the poses themselves). A rotation that is not orthonormal
//! with determinant 1 (within 1e-4), a value that is not a finite number, a row of another
//! length or an unknown object is refused with the line and the field; a bad mesh with the
//! mesh file and what is wrong ([`crate::sample::mesh`]).

use crate::data::objects::Object;
use crate::data::{Columns, DataError, PrepData, Values};
use crate::sample::mesh::{Hinge, OwnMesh};
use crate::sample::{SequenceInput, input_columns};
use nalgebra::{Matrix3, Vector3};
use pipeline::stages::bps::{self, Basis};
use pipeline::stages::canon::{self, Frame, ObjectPose};
use schemas::tables::frames;
use schemas::{BPS_POINTS, HAND_BETAS, HAND_VERTICES};
use std::collections::BTreeMap;
use std::path::Path;

const FIELDS: [&str; 13] =
    ["r00", "r01", "r02", "r10", "r11", "r12", "r20", "r21", "r22", "tx", "ty", "tz", "articulation"];
/// The most frames a file may hold (a bound on what it makes us allocate).
pub const MAX_FRAMES: usize = 1 << 20;

fn bad(path: &Path, line: usize, message: impl std::fmt::Display) -> DataError {
    DataError::Bad { path: path.to_owned(), message: format!("line {line}: {message}") }
}

/// A parsed trajectory file.
#[derive(Clone, Debug, PartialEq)]
pub struct Trajectory {
    /// The dataset whose basis ψ takes (for an own mesh without `dataset =`: empty, the
    /// data's one dataset).
    pub dataset: String,
    /// The data's object id, or an own mesh's name (its base file's stem).
    pub object: String,
    /// An own mesh (`mesh = ...`), its paths resolved against the file's folder.
    pub mesh: Option<OwnMesh>,
    pub fps: f64,
    pub hands: [bool; 2],
    pub id: String,
    pub poses: Vec<ObjectPose>,
}

/// Parses a trajectory file's text (`path` names it in errors); `objects` are the known
/// (dataset, object id) pairs.
pub fn parse(path: &Path, text: &str, objects: &[(String, String)]) -> Result<Trajectory, DataError> {
    let mut object: Option<(String, String)> = None;
    let mut own: [Option<(usize, String)>; 5] = Default::default(); // mesh, part, axis, pivot, dataset
    let mut fps = 30.0;
    let mut hands = [true, true];
    let mut id = path.file_stem().map(|s| format!("trajectory/{}", s.to_string_lossy())).unwrap_or_default();
    let mut poses = Vec::new();
    for (k, raw) in text.lines().enumerate() {
        let line = k + 1;
        let content = raw.split('#').next().unwrap_or("").trim();
        if content.is_empty() {
            continue;
        }
        if let Some((key, value)) = content.split_once('=') {
            if !poses.is_empty() {
                return Err(bad(path, line, format!("{} = …: settings come before the frames", key.trim())));
            }
            let value = value.trim();
            match key.trim() {
                "object" => {
                    let (d, o) =
                        value.split_once('/').ok_or_else(|| bad(path, line, "object: expected dataset/object_id"))?;
                    if !objects.iter().any(|(a, b)| a == d && b == o) {
                        let names: Vec<String> = objects.iter().map(|(a, b)| format!("{a}/{b}")).collect();
                        let near = crate::sample::near_matches(value, names.iter().map(String::as_str));
                        return Err(bad(
                            path,
                            line,
                            format!("object: no {value} in objects.parquet; near: {}", near.join(", ")),
                        ));
                    }
                    object = Some((d.to_owned(), o.to_owned()));
                }
                "fps" => {
                    fps = value
                        .parse::<f64>()
                        .ok()
                        .filter(|f| f.is_finite() && *f > 0.0)
                        .ok_or_else(|| bad(path, line, format!("fps: {value:?} is not a positive number")))?
                }
                "hands" => {
                    hands = match value {
                        "both" => [true, true],
                        "left" => [true, false],
                        "right" => [false, true],
                        _ => return Err(bad(path, line, format!("hands: {value:?} is not both, left or right"))),
                    }
                }
                "id" if !value.is_empty() => id = value.to_owned(),
                key @ ("mesh" | "part" | "axis" | "pivot" | "dataset") if !value.is_empty() => {
                    let k =
                        ["mesh", "part", "axis", "pivot", "dataset"].iter().position(|&n| n == key).expect("listed");
                    own[k] = Some((line, value.to_owned()));
                }
                other => {
                    return Err(bad(
                        path,
                        line,
                        format!("unknown setting {other:?} (object, mesh, part, axis, pivot, dataset, fps, hands, id)"),
                    ));
                }
            }
            continue;
        }
        let values: Vec<&str> = content.split_whitespace().collect();
        if values.len() != FIELDS.len() {
            return Err(bad(path, line, format!("{} numbers; a frame has 13: {}", values.len(), FIELDS.join(" "))));
        }
        let mut x = [0f64; 13];
        for (f, v) in values.iter().enumerate() {
            x[f] = v.parse::<f64>().ok().filter(|x| x.is_finite()).ok_or_else(|| {
                bad(path, line, format!("field {} ({}): {v:?} is not a finite number", f + 1, FIELDS[f]))
            })?;
        }
        let r = Matrix3::new(x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7], x[8]);
        let error = (r.transpose() * r - Matrix3::identity()).abs().max();
        if error > 1e-4 || (r.determinant() - 1.0).abs() > 1e-4 {
            return Err(bad(
                path,
                line,
                format!(
                    "fields 1–9 (r00 … r22): not a rotation (max |RᵀR − I| = {error:.2e}, det = {:.6})",
                    r.determinant()
                ),
            ));
        }
        if poses.len() >= MAX_FRAMES {
            return Err(bad(path, line, format!("more than {MAX_FRAMES} frames")));
        }
        poses.push(ObjectPose { rotation: r, translation: Vector3::new(x[9], x[10], x[11]), articulation: x[12] });
    }
    let [mesh, part, axis, pivot, dataset] = own;
    let (dataset, object, mesh) = match (object, mesh) {
        (Some(_), Some((line, _))) => {
            return Err(bad(path, line, "mesh: give either `object = dataset/object_id` or `mesh = PATH`, not both"));
        }
        (None, None) => return Err(bad(path, 1, "no `object = dataset/object_id` or `mesh = PATH` line")),
        (Some((d, o)), None) => {
            if let Some((line, _)) = part.as_ref().or(axis.as_ref()).or(pivot.as_ref()).or(dataset.as_ref()) {
                return Err(bad(path, *line, "part, axis, pivot and dataset go with `mesh = PATH`, not with `object`"));
            }
            (d, o, None)
        }
        (None, Some((line, file))) => {
            let folder = path.parent().unwrap_or(Path::new(""));
            let mut files = vec![folder.join(&file)];
            let vector = |v: &Option<(usize, String)>, name: &str| -> Result<Option<[f64; 3]>, DataError> {
                let Some((line, text)) = v else { return Ok(None) };
                let x: Vec<f64> = text.split_whitespace().filter_map(|s| s.parse().ok()).collect();
                if x.len() != 3 || text.split_whitespace().count() != 3 || x.iter().any(|c| !c.is_finite()) {
                    return Err(bad(path, *line, format!("{name}: {text:?} is not three finite numbers")));
                }
                Ok(Some([x[0], x[1], x[2]]))
            };
            let (a, p) = (vector(&axis, "axis")?, vector(&pivot, "pivot")?);
            let hinge = match (&part, a, p) {
                (None, None, None) => None,
                (Some((_, second)), Some(axis), Some(pivot)) => {
                    files.push(folder.join(second));
                    Some(Hinge { axis, pivot })
                }
                (Some((l, _)), _, _) => {
                    return Err(bad(
                        path,
                        *l,
                        "part: a moving part needs its hinge, `axis = x y z` and `pivot = x y z`",
                    ));
                }
                (None, ..) => {
                    let l = axis.as_ref().or(pivot.as_ref()).map_or(line, |v| v.0);
                    return Err(bad(path, l, "axis and pivot are the hinge of a moving part: give `part = PATH` too"));
                }
            };
            let name = Path::new(&file).file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or(file.clone());
            (dataset.map(|d| d.1).unwrap_or_default(), name, Some(OwnMesh { files, hinge }))
        }
    };
    if poses.is_empty() {
        return Err(bad(path, text.lines().count().max(1), "no frames"));
    }
    Ok(Trajectory { dataset, object, mesh, fps, hands, id, poses })
}

/// A basis as the data stores it (512 × 3 f32) in prep's type.
fn stored_basis(points: &[f32]) -> Basis {
    Basis { radius: 0.0, seed: 0, points: points.chunks_exact(3).map(|p| [p[0], p[1], p[2]].map(f64::from)).collect() }
}

/// The BPS of every pose as prep computes it in `frame`: `basis` (512 × 3, as the data
/// stores it) about the minimum enclosing sphere of the object posed at each articulation
/// (the world frame: in world axes about the centre moved into the world,
/// `bps::world_frame`), each frame's search hinted by the previous frame's. Lazy: one
/// frame is held at a time.
pub fn bps_frames<'a>(
    object: &'a Object,
    basis: &[f32],
    poses: &'a [ObjectPose],
    frame: Frame,
) -> impl Iterator<Item = bps::BpsFrame> + 'a {
    let basis = stored_basis(basis);
    // the object-frame result of the previous frame: the next search's hint
    let mut previous: Option<bps::BpsFrame> = None;
    poses.iter().map(move |pose| {
        let parts = object.parts(pose.articulation);
        let (out, local) = match frame {
            Frame::Object => {
                let local = bps::frame_with_hint(&basis, &object.model, &parts, previous.as_ref());
                (local.clone(), local)
            }
            Frame::World => {
                bps::world_frame(&basis, &object.model, &parts, &pose.rotation, &pose.translation, previous.as_ref())
            }
        };
        previous = Some(local);
        out
    })
}

/// Reads a trajectory file into a sampler input: ψ as prep computes it, the model's mean
/// shape (zero betas, its own template) for the hands.
pub fn read(path: &Path, data: &PrepData) -> Result<SequenceInput, DataError> {
    let text = std::fs::read(path).map_err(|source| DataError::Io { path: path.to_owned(), source })?;
    let text = String::from_utf8(text)
        .map_err(|e| DataError::Bad { path: path.to_owned(), message: format!("not UTF-8 text: {e}") })?;
    let objects = crate::data::objects::read_objects(&data.dir)?;
    let names: Vec<(String, String)> = objects.keys().cloned().collect();
    let mut t = parse(path, &text, &names)?;
    let own = match &t.mesh {
        Some(m) => {
            if t.dataset.is_empty() {
                let all: Vec<&String> = data.bases.keys().collect();
                let [one] = all.as_slice() else {
                    return Err(DataError::Bad {
                        path: path.to_owned(),
                        message: format!(
                            "the data has the BPS bases of {}: say whose with `dataset = NAME`",
                            all.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", ")
                        ),
                    });
                };
                t.dataset = (*one).clone();
            }
            Some(crate::sample::mesh::load(&t.object, m)?)
        }
        None => None,
    };
    let object = match &own {
        Some((o, _)) => o,
        None => &objects[&(t.dataset.clone(), t.object.clone())],
    };
    let basis_values = data.bases.get(&t.dataset).ok_or_else(|| DataError::Bad {
        path: path.to_owned(),
        message: format!(
            "the data has no BPS basis for {} (it has {})",
            t.dataset,
            data.bases.keys().cloned().collect::<Vec<_>>().join(", ")
        ),
    })?;
    if let (Some(Object { articulation: pipeline::datasets::Articulation::Rigid, .. }), Some(p)) =
        (own.as_ref().map(|o| &o.0), t.poses.iter().position(|p| p.articulation != 0.0))
    {
        return Err(DataError::Bad {
            path: path.to_owned(),
            message: format!(
                "frame {} has articulation {} but the mesh has one part: give `part`, `axis` and `pivot`, or 0",
                p + 1,
                t.poses[p].articulation
            ),
        });
    }
    let n = t.poses.len();
    let motion = canon::object_motion(&t.poses);
    let mut columns: Columns = BTreeMap::new();
    let mut put = |name: &str, width: usize, values: Values| {
        columns.insert(name.to_owned(), (width, values));
    };
    let mut bps_values = Vec::with_capacity(n * 3 * BPS_POINTS);
    let mut centres = Vec::with_capacity(n * 3);
    for frame in bps_frames(object, basis_values, &t.poses, data.identity.frame) {
        bps_values.extend(frame.deltas.iter().flatten().map(|&x| x as f32));
        centres.extend(frame.center.iter().map(|&x| x as f32));
    }
    let f32s = |v: Vec<f64>| Values::F32(v.into_iter().map(|x| x as f32).collect());
    put(frames::BPS, 3 * BPS_POINTS, Values::F32(bps_values));
    put(frames::BPS_CENTER, 3, Values::F32(centres));
    put(frames::ANGULAR_VELOCITY, 6, f32s(motion.iter().flat_map(|m| m.angular_velocity).collect()));
    put(frames::LINEAR_VELOCITY, 3, f32s(motion.iter().flat_map(|m| m.linear_velocity).collect()));
    put(frames::ARTICULATION_VELOCITY, 1, f32s(motion.iter().map(|m| m.articulation_velocity).collect()));
    put(frames::ARTICULATION, 1, f32s(t.poses.iter().map(|p| p.articulation).collect()));
    put(
        frames::OBJECT_ROTATION,
        9,
        f32s(t.poses.iter().flat_map(|p| (0..9).map(|k| p.rotation[(k / 3, k % 3)])).collect()),
    );
    put(frames::OBJECT_TRANSLATION, 3, f32s(t.poses.iter().flat_map(|p| p.translation.iter().copied()).collect()));
    put(frames::HAND_PRESENT, 2, Values::Bool((0..n).flat_map(|_| t.hands).collect()));
    put(frames::BETAS, 2 * HAND_BETAS, Values::F32(vec![0.0; n * 2 * HAND_BETAS]));
    // no ground truth: what the sampler never reads without gt_contact
    put(frames::HAND, 2 * crate::learn::mano::HAND, Values::F32(vec![0.0; n * 2 * crate::learn::mano::HAND]));
    put(frames::CONTACT, 2 * BPS_POINTS, Values::F32(vec![0.0; n * 2 * BPS_POINTS]));
    put(frames::NEAREST_VERTEX, 2 * BPS_POINTS, Values::U16(vec![u16::MAX; n * 2 * BPS_POINTS]));
    put(frames::CORRESPONDENCE, 2 * HAND_VERTICES, Values::U16(vec![u16::MAX; n * 2 * HAND_VERTICES]));
    put(frames::CORRESPONDENCE_WEIGHT, 2 * HAND_VERTICES, Values::F32(vec![0.0; n * 2 * HAND_VERTICES]));
    debug_assert!(input_columns().iter().all(|c| columns.contains_key(*c)));
    Ok(SequenceInput {
        id: t.id.clone(),
        dataset: t.dataset.clone(),
        split: "trajectory".into(),
        object: t.object.clone(),
        fps: t.fps,
        frames: n,
        source: format!("trajectory:{}", path.display()),
        columns,
        basis: basis_values.clone(),
        hand_template: [None, None],
        templates: [None, None],
        clip: None,
        mesh: t.mesh.clone().map(|m| (m, own.map(|o| o.1).unwrap_or_default())),
    })
}
