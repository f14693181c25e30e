//! GRAB (`GRAB/`, FORMATS.md): `grab/sN/<object>_<intent>[_k].npz` with pickled dict
//! members; hands as 24-component PCA (MANO built with `flat_hand_mean=True`) plus the
//! decoded `fullpose`, personalised `vtemp` templates relative to the GRAB root (with
//! `*_betas.npy` beside them when shipped), the object's contact mesh (metres) posed in
//! the row-vector convention, and per-vertex object contact labels. 120 fps.

use super::{Articulation, RawSequence, SequenceInfo, finite};
use crate::formats::{self, At, Error, Result, mesh};
use crate::hand::{HandModels, HandParams, ManoModel, Orient, Pose};
use crate::posing::grab_object;
use crate::stages::canon::ObjectPose;
use crate::stages::object::ObjectModel;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// GRAB's own object-based split (its `grab_preprocessing.py`); the rest is train.
pub const OBJECT_SPLIT_TEST: &[&str] = &["mug", "wineglass", "camera", "binoculars", "fryingpan", "toothpaste"];
pub const OBJECT_SPLIT_VAL: &[&str] = &["apple", "toothbrush", "elephant", "hand"];

/// How sequences are assigned to splits.
#[derive(Clone, Debug, PartialEq)]
pub enum Split {
    /// These subjects are test, the others train (the method's split: s10).
    Subjects(Vec<String>),
    /// GRAB's object split: `test` and `val` objects, the others train.
    Objects { test: Vec<String>, val: Vec<String> },
}

/// Source settings (from the dataset's config entry).
#[derive(Clone, Debug)]
pub struct GrabOptions {
    pub split: Split,
    /// Target frame rate; must divide the source rate.
    pub fps: f64,
    /// Radians: largest |decoded PCA − fullpose| accepted.
    pub pose_tolerance: f64,
    /// Pose a hand whose personalised template is missing (and has no betas file) with
    /// MANO's mean shape instead of failing.
    pub allow_mean_shape: bool,
}

/// `shape_source` of a hand posed with MANO's mean shape (only with `allow_mean_shape`).
pub const MEAN_SHAPE: &str = "mean_shape";

/// The GRAB root: the folder holding `grab/` and `tools/`.
pub struct Grab {
    root: PathBuf,
    options: GrabOptions,
    sequences: Vec<SequenceInfo>,
    objects: Mutex<HashMap<String, Arc<ObjectModel>>>,
    templates: Mutex<HashMap<PathBuf, Arc<ManoModel>>>,
}

fn bad(path: &Path, message: String) -> Error {
    Error::malformed("grab", message).in_file(path)
}

fn read_dir(p: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(p).map_err(|error| Error::Io { path: p.to_owned(), error })? {
        out.push(entry.map_err(|error| Error::Io { path: p.to_owned(), error })?.path());
    }
    out.sort();
    Ok(out)
}

impl Grab {
    /// `root` may be the GRAB root or a folder above it named `GRAB`.
    pub fn open(root: &Path, options: GrabOptions) -> Result<Grab> {
        let candidates = [root.to_owned(), root.join("GRAB")];
        let root =
            candidates.iter().find(|c| c.join("grab").is_dir()).cloned().ok_or_else(|| {
                bad(root, "no grab/ folder here (expected GRAB's layout: grab/sN/*.npz, tools/)".into())
            })?;
        let mut sequences = Vec::new();
        for subject in read_dir(&root.join("grab"))? {
            let Some(subject_name) = subject.file_name().and_then(|n| n.to_str()).map(str::to_owned) else { continue };
            if !subject.is_dir() || !subject_name.starts_with('s') {
                continue;
            }
            for path in read_dir(&subject)? {
                let Some(stem) = path.file_name().and_then(|n| n.to_str()).and_then(|n| n.strip_suffix(".npz")) else {
                    continue;
                };
                // <object>_<intent>[_k]: GRAB object names have no underscore
                let Some((object, rest)) = stem.split_once('_') else {
                    return Err(bad(&path, format!("{stem}.npz: expected <object>_<intent>[_k].npz")));
                };
                let intent = rest.trim_end_matches(|c: char| c.is_ascii_digit()).trim_end_matches('_');
                let split = match &options.split {
                    Split::Subjects(test) if test.contains(&subject_name) => "test",
                    Split::Subjects(_) => "train",
                    Split::Objects { test, .. } if test.iter().any(|o| o == object) => "test",
                    Split::Objects { val, .. } if val.iter().any(|o| o == object) => "val",
                    Split::Objects { .. } => "train",
                };
                sequences.push(SequenceInfo {
                    id: format!("grab/{subject_name}/{stem}"),
                    dataset: "grab".into(),
                    subject: subject_name.clone(),
                    object: object.to_owned(),
                    action: if intent.is_empty() { rest.to_owned() } else { intent.to_owned() },
                    split: split.into(),
                    source_fps: 120.0,
                    source_files: vec![path.clone()],
                });
            }
        }
        sequences.sort_by(|a, b| a.id.cmp(&b.id));
        if sequences.is_empty() {
            return Err(bad(&root.join("grab"), "no sN/*.npz sequences found".into()));
        }
        Ok(Grab { root, options, sequences, objects: Mutex::default(), templates: Mutex::default() })
    }

    pub fn sequences(&self) -> &[SequenceInfo] {
        &self.sequences
    }

    /// The contact mesh `tools/object_meshes/contact_meshes/<name>.ply` (metres), loaded once.
    pub fn object(&self, name: &str) -> Result<Arc<ObjectModel>> {
        self.object_at(name, &self.root.join(format!("tools/object_meshes/contact_meshes/{name}.ply")))
    }

    fn object_at(&self, name: &str, path: &Path) -> Result<Arc<ObjectModel>> {
        if let Some(o) = self.objects.lock().expect("object cache").get(name) {
            return Ok(o.clone());
        }
        if !path.is_file() {
            return Err(bad(path, format!("object mesh for {name:?} is missing")));
        }
        let m = mesh::load(path)?;
        let count = m.vertices.len();
        let model = Arc::new(ObjectModel::new(name, m.vertices, m.faces, vec![0; count], None));
        self.objects.lock().expect("object cache").insert(name.to_owned(), model.clone());
        Ok(model)
    }

    /// MANO with the personalised template at `path` (778 vertices), made once per file.
    fn template(&self, shared: &ManoModel, path: &Path) -> Result<Arc<ManoModel>> {
        if let Some(m) = self.templates.lock().expect("template cache").get(path) {
            return Ok(m.clone());
        }
        let vtemp = mesh::load(path)?;
        if vtemp.vertices.len() != shared.num_vertices() {
            return Err(bad(
                path,
                format!(
                    "personalised template has {} vertices, the hand model {}",
                    vtemp.vertices.len(),
                    shared.num_vertices()
                ),
            ));
        }
        let coords: Vec<f64> = vtemp.vertices.iter().flatten().copied().collect();
        finite(&coords, path, "vertices")?;
        let mut model = shared.clone();
        model.v_template = vtemp.vertices;
        model.source = Some(path.to_owned());
        let model = Arc::new(model);
        self.templates.lock().expect("template cache").insert(path.to_owned(), model.clone());
        Ok(model)
    }

    /// Loads, validates and resamples one sequence.
    pub fn load(&self, info: &SequenceInfo, hands: &HandModels) -> Result<RawSequence> {
        let file = &info.source_files[0];
        let value = formats::load(file)?;
        let at = value.at();
        let in_file = |e: Error| e.in_file(file);
        let frames = at.get("n_frames").and_then(|a| a.as_i64()).map_err(in_file)?;
        let fps = at.get("framerate").and_then(|a| a.as_f64()).map_err(in_file)?;
        if frames <= 0 || !(fps > 0.0 && fps.is_finite()) {
            return Err(bad(file, format!("n_frames {frames} at framerate {fps}: expected positive values")));
        }
        let frames = frames as usize;
        if let Some(sbj) = at.opt("sbj_id").map(|a| a.as_str()).transpose().map_err(in_file)?
            && sbj != info.subject
        {
            return Err(bad(file, format!("sbj_id is {sbj:?} but the file lies under {}", info.subject)));
        }
        if let Some(name) = at.opt("obj_name").map(|a| a.as_str()).transpose().map_err(in_file)?
            && name != info.object
        {
            return Err(bad(file, format!("obj_name is {name:?} but the file name says {:?}", info.object)));
        }
        let intent = at.opt("motion_intent").map(|a| a.as_str()).transpose().map_err(in_file)?;
        let n_comps = at.get("n_comps").and_then(|a| a.as_i64()).map_err(in_file)?;
        if !(1..=45).contains(&n_comps) {
            return Err(bad(file, format!("n_comps {n_comps}: expected 1 to 45 PCA components")));
        }
        let rows = |a: &At<'_>, field: &str, spec: &str| -> Result<formats::access::Tensor<f64>> {
            let t = a.f64_array(spec).map_err(in_file)?;
            if t.shape[0] != frames {
                return Err(bad(file, format!("{}: {} frames, n_frames is {frames}", a.path(), t.shape[0])));
            }
            finite(&t.data, file, field)?;
            Ok(t)
        };

        // object
        let object_at = at.get("object").map_err(in_file)?;
        let params = object_at.get("params").map_err(in_file)?;
        let orient = rows(&params.get("global_orient").map_err(in_file)?, "object.params.global_orient", "T,3")?;
        let transl = rows(&params.get("transl").map_err(in_file)?, "object.params.transl", "T,3")?;
        let mesh_rel = object_at.get("object_mesh").and_then(|a| a.as_str()).map_err(in_file)?;
        let mesh_path = self.root.join(&mesh_rel);
        if !mesh_path.is_file() {
            return Err(bad(file, format!("object.object_mesh: {} does not exist", mesh_path.display())));
        }
        let object = self.object_at(&info.object, &mesh_path)?;
        let object_poses: Vec<ObjectPose> = (0..frames)
            .map(|k| {
                let o = orient.row(k);
                let t = transl.row(k);
                let rigid = grab_object([o[0], o[1], o[2]], [t[0], t[1], t[2]]);
                ObjectPose { rotation: rigid.rotation, translation: rigid.translation, articulation: 0.0 }
            })
            .collect();

        // the dataset's contact labels: a frame is labelled when any object vertex is
        let contact =
            at.get("contact").and_then(|c| c.get("object")).and_then(|c| c.as_array_i64()).map_err(in_file)?;
        if contact.shape.len() != 2 || contact.shape[0] != frames || contact.shape[1] != object.vertices.len() {
            return Err(bad(
                file,
                format!(
                    "contact.object: shape {}, expected ({frames}, {}) for the {} mesh",
                    formats::array::shape_str(&contact.shape),
                    object.vertices.len(),
                    info.object
                ),
            ));
        }
        let width = contact.shape[1];
        let dataset_contact: Vec<bool> =
            (0..frames).map(|k| contact.data[k * width..(k + 1) * width].iter().any(|&l| l != 0)).collect();

        // hands
        let mut tracks: [Vec<HandParams>; 2] = [Vec::new(), Vec::new()];
        let mut models: [Option<Arc<ManoModel>>; 2] = [None, None];
        let mut recorded: [Option<Vec<f64>>; 2] = [None, None];
        let mut sources = [String::new(), String::new()];
        let mut source_files = info.source_files.clone();
        source_files.push(self.root.join(&mesh_rel));
        for (h, (key, shared)) in [("lhand", &hands.left), ("rhand", &hands.right)].into_iter().enumerate() {
            let hand = at.get(key).map_err(in_file)?;
            let p = hand.get("params").map_err(in_file)?;
            let go = rows(&p.get("global_orient").map_err(in_file)?, &format!("{key}.params.global_orient"), "T,3")?;
            let tr = rows(&p.get("transl").map_err(in_file)?, &format!("{key}.params.transl"), "T,3")?;
            let pca = rows(
                &p.get("hand_pose").map_err(in_file)?,
                &format!("{key}.params.hand_pose"),
                &format!("T,{n_comps}"),
            )?;
            let full = rows(&p.get("fullpose").map_err(in_file)?, &format!("{key}.params.fullpose"), "T,45")?;
            // the shape: the personalised template when it ships, betas beside it when they do
            let vtemp = hand.opt_some("vtemp").map(|a| a.as_str()).transpose().map_err(in_file)?;
            let vtemp_path = vtemp.as_ref().map(|v| self.root.join(v)).filter(|p| p.is_file());
            let betas_path = vtemp.as_ref().map(|v| {
                let p = self.root.join(v);
                let stem = p.file_stem().and_then(|s| s.to_str()).unwrap_or_default().to_owned();
                p.with_file_name(format!("{stem}_betas.npy"))
            });
            let betas = match betas_path.as_ref().filter(|p| p.is_file()) {
                Some(bp) => {
                    let b = formats::load(bp)?.at().as_array_f64().map_err(|e| e.in_file(bp))?;
                    if b.data.len() > shared.num_betas || b.data.is_empty() {
                        return Err(bad(
                            bp,
                            format!("{} betas, the hand model has {}", b.data.len(), shared.num_betas),
                        ));
                    }
                    finite(&b.data, bp, "betas")?;
                    source_files.push(bp.clone());
                    Some(b.data)
                }
                None => None,
            };
            // no template and no betas: the mean hand, which is wrong for every subject, so
            // only when the config asks for it
            if vtemp_path.is_none() && betas.is_none() && !self.options.allow_mean_shape {
                let missing = match &vtemp {
                    Some(v) => format!("{key}.vtemp names {}, which does not exist", self.root.join(v).display()),
                    None => format!("{key} has no vtemp (personalised template)"),
                };
                return Err(bad(
                    file,
                    format!(
                        "{missing}: the hand would be posed with MANO's mean shape; install GRAB's \
                         tools/subject_meshes, or set allow_mean_shape = true for this dataset"
                    ),
                ));
            }
            sources[h] = match (&vtemp_path, &betas) {
                (Some(_), Some(_)) => "vtemp+betas_file",
                (Some(_), None) => "vtemp",
                (None, Some(_)) => "betas_file",
                (None, None) => MEAN_SHAPE,
            }
            .into();
            let model: &ManoModel = match &vtemp_path {
                Some(vp) => {
                    let m = self.template(shared, vp)?;
                    source_files.push(vp.clone());
                    models[h] = Some(m);
                    models[h].as_deref().expect("just set")
                }
                None => shared,
            };
            // with the personalised template the shape is in the template already
            let pose_betas = match (&vtemp_path, &betas) {
                (None, Some(b)) => b.clone(),
                _ => Vec::new(),
            };
            recorded[h] = betas.filter(|_| vtemp_path.is_some());
            let mut track = Vec::with_capacity(frames);
            for k in 0..frames {
                let pose = model.decode_pca(pca.row(k)).map_err(in_file)?;
                let (worst, at_joint) = pose
                    .iter()
                    .zip(full.row(k))
                    .map(|(a, b)| (a - b).abs())
                    .enumerate()
                    .fold((0.0f64, 0usize), |m, (i, d)| if d > m.0 { (d, i) } else { m });
                if worst > self.options.pose_tolerance {
                    return Err(bad(
                        file,
                        format!(
                            "{key}.params.hand_pose and fullpose disagree at frame {k}: the {n_comps} PCA \
                             coefficients decode to a pose {worst:.3e} rad away from fullpose (value {at_joint}); \
                             tolerance {:.1e}",
                            self.options.pose_tolerance
                        ),
                    ));
                }
                let (g, t) = (go.row(k), tr.row(k));
                track.push(HandParams {
                    betas: pose_betas.clone(),
                    global_orient: Orient::AxisAngle([g[0], g[1], g[2]]),
                    hand_pose: Pose::AxisAngle(pose),
                    transl: [t[0], t[1], t[2]],
                });
            }
            tracks[h] = track;
        }
        let mut info = info.clone();
        info.source_fps = fps;
        if let Some(intent) = intent.filter(|i| !i.is_empty()) {
            info.action = intent;
        }
        info.source_files = source_files;
        let mut raw = RawSequence::new(info, object, Articulation::Rigid, object_poses, tracks);
        raw.models = models;
        raw.recorded_betas = recorded;
        raw.shape_source = if sources[0] == sources[1] {
            sources[0].clone()
        } else {
            format!("left={};right={}", sources[0], sources[1])
        };
        raw.dataset_contact = Some(dataset_contact);
        raw.resample(self.options.fps)
    }
}
