//! `manidext export`: a generated folder's hands (and the object) in files other tools load.
//! `export/` may import [`crate::sample`] (generated folders, own meshes), [`crate::view`]
//! (the hands' MANO models with their templates), [`crate::data`], `pipeline` and `schemas`.
//!
//! Everything is in the world frame of the object trajectory (the stored object poses; for
//! data prepped in the object frame the hands are moved by them), in metres, one file (or
//! folder) per sequence and sample:
//!
//! - **npz** (`<id>-sample<k>.npz`): per hand `<side>_global_orient` (T, 3) and
//!   `<side>_hand_pose` (T, 45), axis-angle, absolute joint rotations (smplx's
//!   `flat_hand_mean=True`, `use_pca=False`), `<side>_betas` (T, 10), `<side>_transl`
//!   (T, 3), `<side>_present` (T,) (absent frames hold NaN), `<side>_v_template` (778, 3)
//!   when the hand has a personalised template; the object's `object_rotation` (T, 3, 3),
//!   `object_translation` (T, 3), `object_articulation` (T,), and its mesh
//!   (`object_vertices` in the part frames, `object_faces`, `object_part`, `object_axis`,
//!   `object_pivot`); `fps`, and `convention` (this text's rule in words). float64, written
//!   as numpy's `savez` does (a zip of `.npy` files). `smplx.create(model_path,
//!   model_type="mano", is_rhand=..., use_pca=False, flat_hand_mean=True)` called with them
//!   gives our vertices (tested against smplx's own, committed as a golden file).
//! - **ply** (`<id>-sample<k>/frame_NNNNN.ply`): one binary PLY a frame, the present hands
//!   and the object as one mesh with vertex colours (left blue, right red, object grey).
//! - **gltf** (`<id>-sample<k>.glb`): one binary glTF 2.0 whose hands are morph targets, one
//!   a frame, switched on frame by frame (weights, STEP), hidden (scale 0) while absent, and
//!   whose object is node animation (the base part's pose; the moving part a child turning
//!   about the hinge), at the sequence's fps.

use crate::data::objects::Object;
use crate::data::{PrepData, Values};
use crate::run::RunError;
use crate::sample::generated::{self, GeneratedManifest, GeneratedSequence};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use pipeline::hand::{ForwardOptions, ManoModel, Orient, Pose};
use pipeline::stages::canon::Frame;
use schemas::tables::frames;
use schemas::{HAND_BETAS, HAND_VECTOR};
use std::path::{Path, PathBuf};

pub type Result<T> = std::result::Result<T, RunError>;

fn bad(path: &Path, message: impl Into<String>) -> RunError {
    RunError::Bad { path: path.to_owned(), message: message.into() }
}

/// What `export` writes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    Npz,
    Ply,
    Gltf,
}

impl std::str::FromStr for Format {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Format, String> {
        match s {
            "npz" => Ok(Format::Npz),
            "ply" => Ok(Format::Ply),
            "gltf" | "glb" => Ok(Format::Gltf),
            other => Err(format!("--format {other:?}: expected npz, ply or gltf")),
        }
    }
}

/// The rule the npz's values follow, in words (its `convention` entry).
pub const CONVENTION: &str = "smplx MANO (model_type='mano', use_pca=False, flat_hand_mean=True): \
    hand_pose is the absolute axis-angle of joints 1-15, global_orient the root's, transl added \
    after skinning; world frame of the object trajectory, metres; NaN where a hand is absent; \
    left_shapedirs_fixed true: negate the left model's shapedirs[:, 0, :] in smplx first";

/// One hand of one sample: its MANO parameters per frame in the world, and its model (with
/// the sequence's template).
pub struct HandTrack {
    pub present: Vec<bool>,
    pub global_orient: Vec<[f64; 3]>,
    pub hand_pose: Vec<[f64; 45]>,
    pub betas: Vec<[f64; HAND_BETAS]>,
    pub transl: Vec<[f64; 3]>,
    /// Posed vertices in the world (None where absent).
    pub vertices: Vec<Option<Vec<[f64; 3]>>>,
}

/// One sample of one generated sequence, in the world.
pub struct Track {
    pub sequence: GeneratedSequence,
    pub sample: u32,
    pub hands: [HandTrack; 2],
    pub models: [ManoModel; 2],
    pub personal: [bool; 2],
    /// The left model's shapedirs had their x negated (prep's `left_shapedirs_fix`): smplx
    /// must do the same to give these vertices.
    pub left_shapedirs_fixed: bool,
    pub object: Object,
    pub rotation: Vec<Matrix3<f64>>,
    pub translation: Vec<Vector3<f64>>,
    pub articulation: Vec<f64>,
}

/// Axis-angle of a rotation matrix (through its unit quaternion, w ≥ 0: robust at 0 and π).
pub fn axis_angle(r: &Matrix3<f64>) -> [f64; 3] {
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(*r));
    let (w, v) = (q.w, q.vector().into_owned());
    let (w, v) = if w < 0.0 { (-w, -v) } else { (w, v) };
    let s = v.norm();
    let scale = if s < 1e-12 { 2.0 / w.max(1e-300) } else { 2.0 * s.atan2(w) / s };
    (v * scale).into()
}

/// The sample tracks of `sequence` in `generated_dir` (all samples, or `sample`).
pub fn tracks(
    generated_dir: &Path,
    sequence: &GeneratedSequence,
    data: &PrepData,
    models: &pipeline::hand::HandModels,
    objects: &std::collections::BTreeMap<(String, String), Object>,
) -> Result<Vec<Track>> {
    let path = generated_dir.join(&sequence.shard);
    let shard = generated::read_shard(&path, sequence.frames)?;
    let object = crate::sample::generated::object_of(generated_dir, sequence, objects, &data.dir)?;
    let side_models = crate::view::side_models(models, data, &sequence.hand_template)?;
    let n = sequence.frames;
    let mut out = Vec::new();
    for (sample, _, columns) in shard.samples {
        let floats = |name: &str| -> Result<&[f32]> {
            match columns.get(name) {
                Some((_, Values::F32(v))) => Ok(v.as_slice()),
                _ => Err(bad(&path, format!("column {name} is missing or not f32"))),
            }
        };
        let (hand, betas) = (floats(frames::HAND)?, floats(frames::BETAS)?);
        let (r, t, a) =
            (floats(frames::OBJECT_ROTATION)?, floats(frames::OBJECT_TRANSLATION)?, floats(frames::ARTICULATION)?);
        let Some((_, Values::Bool(present))) = columns.get(frames::HAND_PRESENT) else {
            return Err(bad(&path, "column hand_present is missing or not bool"));
        };
        let rotation: Vec<Matrix3<f64>> =
            (0..n).map(|f| Matrix3::from_fn(|i, j| f64::from(r[9 * f + 3 * i + j]))).collect();
        let translation: Vec<Vector3<f64>> = (0..n).map(|f| Vector3::from_fn(|i, _| f64::from(t[3 * f + i]))).collect();
        let articulation: Vec<f64> = a[..n].iter().map(|&x| f64::from(x)).collect();
        let [left, right] = [0, 1].map(|s| -> Result<HandTrack> {
            let model = &side_models[s];
            let mut track = HandTrack {
                present: (0..n).map(|f| present[2 * f + s]).collect(),
                global_orient: vec![[f64::NAN; 3]; n],
                hand_pose: vec![[f64::NAN; 45]; n],
                betas: vec![[f64::NAN; HAND_BETAS]; n],
                transl: vec![[f64::NAN; 3]; n],
                vertices: vec![None; n],
            };
            let options = ForwardOptions { flat_hand_mean: true, ..ForwardOptions::default() };
            for f in 0..n {
                if !track.present[f] {
                    continue;
                }
                let at = (2 * f + s) * HAND_VECTOR;
                let b = (2 * f + s) * HAND_BETAS;
                // the 99-vector as view poses it: root and joints as matrices
                let mut params = crate::view::hand_params(&hand[at..at + HAND_VECTOR], &betas[b..b + HAND_BETAS]);
                let (Orient::Matrix(root), Pose::Matrices(joints)) = (&params.global_orient, &params.hand_pose) else {
                    unreachable!("hand_params gives matrices")
                };
                let (root, local) = (*root, Vector3::from(params.transl));
                let beta: [f64; HAND_BETAS] = std::array::from_fn(|k| params.betas[k]);
                // the root rotates about the rest root joint J0: in the world (R, D the
                // object's pose) R_w = R R_root and t_w = R (J0 + t) + D − J0
                let (root_w, transl_w) = match data.identity.frame {
                    Frame::World => (root, local),
                    Frame::Object => {
                        let j0 = match model.rest_joints(&beta) {
                            Ok(j) => Vector3::from(j[0]),
                            Err(e) => return Err(bad(&path, format!("sample {sample}, frame {f}: {e}"))),
                        };
                        (rotation[f] * root, rotation[f] * (j0 + local) + translation[f] - j0)
                    }
                };
                track.global_orient[f] = axis_angle(&root_w);
                for (j, r) in joints.iter().enumerate() {
                    track.hand_pose[f][3 * j..3 * j + 3].copy_from_slice(&axis_angle(r));
                }
                track.betas[f] = beta;
                track.transl[f] = transl_w.into();
                params.global_orient = Orient::Matrix(root_w);
                params.transl = transl_w.into();
                track.vertices[f] = model.forward(&params, &options).ok().map(|o| o.vertices);
            }
            Ok(track)
        });
        let hands = [left?, right?];
        if let Some((s, f)) = (0..2)
            .flat_map(|s| (0..n).map(move |f| (s, f)))
            .find(|&(s, f)| hands[s].present[f] && hands[s].vertices[f].is_none())
        {
            return Err(bad(
                &path,
                format!("sample {sample}, frame {f}: the {} hand does not pose", ["left", "right"][s]),
            ));
        }
        out.push(Track {
            sequence: sequence.clone(),
            sample,
            hands,
            models: side_models.clone(),
            personal: [0, 1].map(|s| sequence.hand_template[s].is_some()),
            left_shapedirs_fixed: data.manifest.config.left_shapedirs_fix,
            object: object.clone(),
            rotation,
            translation,
            articulation,
        });
    }
    Ok(out)
}

impl Track {
    /// The file stem of this sample: `<safe id>-<id hash>-sample<k>` (ids that differ only in
    /// unsafe characters get their own files, as the shards do).
    pub fn stem(&self) -> String {
        let shard = generated::shard_name(&self.sequence.id);
        format!("{}-sample{}", shard.trim_end_matches(".parquet"), self.sample)
    }

    /// The object's vertices in the world at frame `f`.
    pub fn object_vertices(&self, f: usize) -> Vec<[f64; 3]> {
        let (r, t) = (&self.rotation[f], &self.translation[f]);
        self.object.posed(self.articulation[f]).into_iter().map(|v| (r * Vector3::from(v) + t).into()).collect()
    }
}

// ---------------------------------------------------------------- npz

/// One `.npy` file's bytes (format 1.0): `descr` and `shape`, `data` little-endian.
fn npy(descr: &str, shape: &[usize], data: &[u8]) -> Vec<u8> {
    let dims = match shape.len() {
        0 => "()".to_owned(),
        1 => format!("({},)", shape[0]),
        _ => format!("({})", shape.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ")),
    };
    let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {dims}, }}");
    // magic (6) + version (2) + length (2) + header + '\n', a multiple of 64
    let total = (10 + header.len() + 1).div_ceil(64) * 64;
    header.push_str(&" ".repeat(total - 10 - header.len() - 1));
    header.push('\n');
    let mut out = Vec::with_capacity(total + data.len());
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(data);
    out
}

fn f64s(values: impl IntoIterator<Item = f64>) -> Vec<u8> {
    values.into_iter().flat_map(f64::to_le_bytes).collect()
}

/// The npz of one track: `(name, npy bytes)` in order.
pub fn npz_entries(track: &Track) -> Vec<(String, Vec<u8>)> {
    let n = track.sequence.frames;
    let mut out: Vec<(String, Vec<u8>)> = Vec::new();
    let mut put = |name: &str, descr: &str, shape: &[usize], data: Vec<u8>| {
        out.push((format!("{name}.npy"), npy(descr, shape, &data)))
    };
    for (s, side) in ["left", "right"].iter().enumerate() {
        let h = &track.hands[s];
        put(&format!("{side}_global_orient"), "<f8", &[n, 3], f64s(h.global_orient.iter().flatten().copied()));
        put(&format!("{side}_hand_pose"), "<f8", &[n, 45], f64s(h.hand_pose.iter().flatten().copied()));
        put(&format!("{side}_betas"), "<f8", &[n, HAND_BETAS], f64s(h.betas.iter().flatten().copied()));
        put(&format!("{side}_transl"), "<f8", &[n, 3], f64s(h.transl.iter().flatten().copied()));
        put(&format!("{side}_present"), "|b1", &[n], h.present.iter().map(|&p| u8::from(p)).collect());
        if track.personal[s] {
            let t = &track.models[s].v_template;
            put(&format!("{side}_v_template"), "<f8", &[t.len(), 3], f64s(t.iter().flatten().copied()));
        }
    }
    put(
        "object_rotation",
        "<f8",
        &[n, 3, 3],
        f64s(track.rotation.iter().flat_map(|r| (0..9).map(move |k| r[(k / 3, k % 3)]))),
    );
    put("object_translation", "<f8", &[n, 3], f64s(track.translation.iter().flat_map(|t| t.iter().copied())));
    put("object_articulation", "<f8", &[n], f64s(track.articulation.iter().copied()));
    let m = &track.object.model;
    put("object_vertices", "<f8", &[m.vertices.len(), 3], f64s(m.vertices.iter().flatten().copied()));
    put("object_faces", "<u4", &[m.faces.len(), 3], m.faces.iter().flatten().flat_map(|i| i.to_le_bytes()).collect());
    put("object_part", "|u1", &[m.part_of_vertex.len()], m.part_of_vertex.clone());
    let (axis, pivot) = match track.object.articulation {
        pipeline::datasets::Articulation::Revolute { axis, pivot } => (axis, pivot),
        pipeline::datasets::Articulation::Rigid => ([f64::NAN; 3], [f64::NAN; 3]),
    };
    put("object_axis", "<f8", &[3], f64s(axis));
    put("object_pivot", "<f8", &[3], f64s(pivot));
    put("fps", "<f8", &[], f64s([track.sequence.fps]));
    put("left_shapedirs_fixed", "|b1", &[], vec![u8::from(track.left_shapedirs_fixed)]);
    // numpy's unicode: UCS-4 little-endian, one code point each
    let chars: Vec<char> = CONVENTION.chars().collect();
    put(
        "convention",
        &format!("<U{}", chars.len()),
        &[],
        chars.iter().flat_map(|&c| (c as u32).to_le_bytes()).collect(),
    );
    out
}

/// A zip of `entries` as numpy's `savez` writes it (stored, no compression).
pub fn zip_bytes(entries: &[(String, Vec<u8>)]) -> std::io::Result<Vec<u8>> {
    use std::io::Write;
    let mut zip = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let options = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Stored)
        .last_modified_time(zip::DateTime::default())
        .large_file(entries.iter().map(|e| e.1.len()).sum::<usize>() > u32::MAX as usize / 2);
    for (name, bytes) in entries {
        zip.start_file(name.as_str(), options).map_err(std::io::Error::other)?;
        zip.write_all(bytes)?;
    }
    Ok(zip.finish().map_err(std::io::Error::other)?.into_inner())
}

// ---------------------------------------------------------------- ply

/// Colours (sRGB bytes): left hand, right hand, object.
pub const COLOURS: [[u8; 3]; 3] = [[70, 120, 220], [220, 80, 70], [170, 170, 170]];

/// One mesh of a PLY frame: its vertices, faces and colour.
type PlyPart<'a> = (Vec<[f64; 3]>, &'a [[u32; 3]], [u8; 3]);

/// One frame as a binary little-endian PLY: the present hands and the object, one mesh.
pub fn ply_frame(track: &Track, f: usize) -> Vec<u8> {
    let mut parts: Vec<PlyPart<'_>> = Vec::new();
    for ((hand, model), colour) in track.hands.iter().zip(&track.models).zip(COLOURS) {
        if let Some(v) = &hand.vertices[f] {
            parts.push((v.clone(), model.faces.as_slice(), colour));
        }
    }
    parts.push((track.object_vertices(f), track.object.model.faces.as_slice(), COLOURS[2]));
    let vertices: usize = parts.iter().map(|p| p.0.len()).sum();
    let faces: usize = parts.iter().map(|p| p.1.len()).sum();
    let mut out = format!(
        "ply\nformat binary_little_endian 1.0\ncomment manidext export: {} sample {} frame {f}, world frame, metres\n\
         element vertex {vertices}\nproperty float x\nproperty float y\nproperty float z\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\n\
         element face {faces}\nproperty list uchar int vertex_indices\nend_header\n",
        track.sequence.id, track.sample
    )
    .into_bytes();
    for (v, _, colour) in &parts {
        for p in v {
            for c in p {
                out.extend_from_slice(&(*c as f32).to_le_bytes());
            }
            out.extend_from_slice(colour);
        }
    }
    let mut offset = 0u32;
    for (v, faces, _) in &parts {
        for face in faces.iter() {
            out.push(3);
            for i in face {
                out.extend_from_slice(&((i + offset) as i32).to_le_bytes());
            }
        }
        offset += v.len() as u32;
    }
    out
}

// ---------------------------------------------------------------- glTF

/// A glTF binary buffer under construction: views appended 4-byte aligned.
struct Bin {
    bytes: Vec<u8>,
    views: Vec<serde_json::Value>,
    accessors: Vec<serde_json::Value>,
}

impl Bin {
    fn view(&mut self, data: &[u8], target: Option<u32>) -> usize {
        while !self.bytes.len().is_multiple_of(4) {
            self.bytes.push(0);
        }
        let mut view = serde_json::json!({ "buffer": 0, "byteOffset": self.bytes.len(), "byteLength": data.len() });
        if let Some(t) = target {
            view["target"] = t.into();
        }
        self.bytes.extend_from_slice(data);
        self.views.push(view);
        self.views.len() - 1
    }

    /// A float accessor of `count` elements of `kind` (SCALAR, VEC3, VEC4), with min/max.
    fn floats(&mut self, values: &[f32], kind: &str, width: usize, target: Option<u32>) -> usize {
        let data: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        let view = self.view(&data, target);
        let mut min = vec![f32::INFINITY; width];
        let mut max = vec![f32::NEG_INFINITY; width];
        for row in values.chunks_exact(width) {
            for k in 0..width {
                min[k] = min[k].min(row[k]);
                max[k] = max[k].max(row[k]);
            }
        }
        self.accessors.push(serde_json::json!({
            "bufferView": view, "componentType": 5126, "count": values.len() / width, "type": kind,
            "min": min, "max": max,
        }));
        self.accessors.len() - 1
    }

    fn indices(&mut self, faces: &[[u32; 3]]) -> usize {
        let data: Vec<u8> = faces.iter().flatten().flat_map(|i| i.to_le_bytes()).collect();
        let view = self.view(&data, Some(34963));
        self.accessors.push(serde_json::json!({
            "bufferView": view, "componentType": 5125, "count": faces.len() * 3, "type": "SCALAR",
        }));
        self.accessors.len() - 1
    }
}

/// Unit quaternions `[x, y, z, w]` of `rotations`, each in the hemisphere of the one before
/// (so that LINEAR, a slerp, takes the short way between frames).
fn quaternions(rotations: impl Iterator<Item = Matrix3<f64>>) -> Vec<f32> {
    let mut out = Vec::new();
    let mut last: Option<UnitQuaternion<f64>> = None;
    for r in rotations {
        let mut q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
        if last.is_some_and(|p| p.coords.dot(&q.coords) < 0.0) {
            q = UnitQuaternion::new_unchecked(-q.into_inner());
        }
        last = Some(q);
        out.extend([q.i, q.j, q.k, q.w].map(|x| x as f32));
    }
    out
}

/// The most morph targets (frames) one hand mesh of a `.glb` holds: a longer sequence gets a
/// mesh a chunk of frames, each shown (scale 1) only over its own frames, so that viewers
/// with a bound on morph targets (three.js keeps one uniform a weight) take it.
pub const GLTF_CHUNK: usize = 120;

/// The most frames a `.glb` takes (55 minutes at 30 fps; ~19 kB a frame, under the 4 GiB a
/// `.glb` can hold).
pub const MAX_GLTF_FRAMES: usize = 100_000;

/// One track as a `.glb` (glTF 2.0 binary).
pub fn glb(track: &Track) -> Vec<u8> {
    use serde_json::json;
    let n = track.sequence.frames;
    let fps = if track.sequence.fps > 0.0 { track.sequence.fps } else { 30.0 };
    let mut bin = Bin { bytes: Vec::new(), views: Vec::new(), accessors: Vec::new() };
    let times: Vec<f32> = (0..n).map(|f| (f as f64 / fps) as f32).collect();
    let time = bin.floats(&times, "SCALAR", 1, None);
    let (mut nodes, mut meshes, mut channels, mut samplers, mut scene) =
        (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let mut animate = |samplers: &mut Vec<serde_json::Value>, node: usize, path: &str, output: usize, how: &str| {
        samplers.push(json!({ "input": time, "output": output, "interpolation": how }));
        channels.push(json!({ "sampler": samplers.len() - 1, "target": { "node": node, "path": path } }));
    };
    let materials = json!(COLOURS.map(|c| json!({
        "pbrMetallicRoughness": { "baseColorFactor": [c[0] as f32 / 255.0, c[1] as f32 / 255.0, c[2] as f32 / 255.0, 1.0],
                                   "metallicFactor": 0.0, "roughnessFactor": 0.8 },
        "doubleSided": true,
    })));
    for (s, name) in ["left_hand", "right_hand"].iter().enumerate() {
        let hand = &track.hands[s];
        for (c, start) in (0..n).step_by(GLTF_CHUNK).enumerate() {
            let frames = start..(start + GLTF_CHUNK).min(n);
            let m = frames.len();
            let Some(base) = hand.vertices[frames.clone()].iter().flatten().next().cloned() else { continue };
            let position: Vec<f32> = base.iter().flatten().map(|&x| x as f32).collect();
            let position = bin.floats(&position, "VEC3", 3, Some(34962));
            let indices = bin.indices(&track.models[s].faces);
            // a morph target a frame of the chunk: its displacement from the base (zero where absent)
            let targets: Vec<serde_json::Value> = frames
                .clone()
                .map(|f| {
                    let d: Vec<f32> = match &hand.vertices[f] {
                        Some(v) => {
                            v.iter().zip(&base).flat_map(|(p, b)| (0..3).map(move |k| (p[k] - b[k]) as f32)).collect()
                        }
                        None => vec![0.0; base.len() * 3],
                    };
                    json!({ "POSITION": bin.floats(&d, "VEC3", 3, Some(34962)) })
                })
                .collect();
            let label = if n > GLTF_CHUNK { format!("{name}_{c}") } else { (*name).to_owned() };
            meshes.push(json!({
                "name": label,
                "primitives": [{ "attributes": { "POSITION": position }, "indices": indices, "material": s, "targets": targets }],
                "weights": vec![0.0; m],
            }));
            nodes.push(json!({ "name": label, "mesh": meshes.len() - 1 }));
            let node = nodes.len() - 1;
            scene.push(node);
            // weights: at frame f its own target at 1, all else 0 (STEP): a sparse accessor
            // of n × m values, one 1 a frame of the chunk
            let at: Vec<u8> = frames.clone().flat_map(|f| ((f * m + f - start) as u32).to_le_bytes()).collect();
            let ones: Vec<u8> = frames.clone().flat_map(|_| 1f32.to_le_bytes()).collect();
            let (at, ones) = (bin.view(&at, None), bin.view(&ones, None));
            bin.accessors.push(json!({
                "componentType": 5126, "count": n * m, "type": "SCALAR",
                "sparse": { "count": m, "indices": { "bufferView": at, "componentType": 5125 }, "values": { "bufferView": ones } },
            }));
            animate(&mut samplers, node, "weights", bin.accessors.len() - 1, "STEP");
            // shown over its own frames where the hand is present
            let shown = |f: usize| frames.contains(&f) && hand.present[f];
            if (0..n).any(|f| !shown(f)) {
                let scale: Vec<f32> = (0..n).flat_map(|f| [f32::from(u8::from(shown(f))); 3]).collect();
                let output = bin.floats(&scale, "VEC3", 3, None);
                animate(&mut samplers, node, "scale", output, "STEP");
            }
        }
    }
    // the object: the base part's node moves with the object; the moving part hangs from a
    // hinge node at the pivot that turns about the axis, offset back by the pivot
    let model = &track.object.model;
    let part_mesh = |bin: &mut Bin, meshes: &mut Vec<serde_json::Value>, p: u8| -> Option<usize> {
        let ids: Vec<usize> = (0..model.vertices.len()).filter(|&v| model.part_of_vertex[v] == p).collect();
        let mut local = vec![u32::MAX; model.vertices.len()];
        for (k, &v) in ids.iter().enumerate() {
            local[v] = k as u32;
        }
        let faces: Vec<[u32; 3]> = model
            .faces
            .iter()
            .filter(|f| f.iter().all(|&i| local[i as usize] != u32::MAX))
            .map(|f| f.map(|i| local[i as usize]))
            .collect();
        if faces.is_empty() {
            return None;
        }
        let positions: Vec<f32> = ids.iter().flat_map(|&v| model.vertices[v].map(|x| x as f32)).collect();
        let position = bin.floats(&positions, "VEC3", 3, Some(34962));
        let indices = bin.indices(&faces);
        meshes.push(json!({
            "name": format!("object_part{p}"),
            "primitives": [{ "attributes": { "POSITION": position }, "indices": indices, "material": 2 }],
        }));
        Some(meshes.len() - 1)
    };
    let base_mesh = part_mesh(&mut bin, &mut meshes, 0);
    let moving_mesh = part_mesh(&mut bin, &mut meshes, 1);
    let mut base = json!({ "name": track.sequence.object });
    if let Some(m) = base_mesh {
        base["mesh"] = m.into();
    }
    nodes.push(base);
    let base_node = nodes.len() - 1;
    scene.push(base_node);
    let translations: Vec<f32> = track.translation.iter().flat_map(|t| [t.x, t.y, t.z].map(|x| x as f32)).collect();
    let output = bin.floats(&translations, "VEC3", 3, None);
    animate(&mut samplers, base_node, "translation", output, "LINEAR");
    let output = bin.floats(&quaternions(track.rotation.iter().copied()), "VEC4", 4, None);
    animate(&mut samplers, base_node, "rotation", output, "LINEAR");
    if let (Some(m), pipeline::datasets::Articulation::Revolute { axis, pivot }) =
        (moving_mesh, &track.object.articulation)
    {
        let p = pivot.map(|x| x as f32);
        nodes.push(json!({ "name": format!("{}_part", track.sequence.object), "mesh": m, "translation": [-p[0], -p[1], -p[2]] }));
        let part = nodes.len() - 1;
        nodes.push(json!({ "name": format!("{}_hinge", track.sequence.object), "translation": p, "children": [part] }));
        let hinge = nodes.len() - 1;
        nodes[base_node]["children"] = json!([hinge]);
        let axis = Vector3::from(*axis);
        let turns = track.articulation.iter().map(|&a| *Rotation3::from_scaled_axis(axis * a).matrix());
        let output = bin.floats(&quaternions(turns), "VEC4", 4, None);
        animate(&mut samplers, hinge, "rotation", output, "LINEAR");
    }
    while !bin.bytes.len().is_multiple_of(4) {
        bin.bytes.push(0);
    }
    let json = json!({
        "asset": { "version": "2.0", "generator": format!("manidext {}", env!("CARGO_PKG_VERSION")) },
        "extras": { "sequence": track.sequence.id, "sample": track.sample, "fps": fps, "frame": "world, metres" },
        "scene": 0,
        "scenes": [{ "nodes": scene }],
        "nodes": nodes,
        "meshes": meshes,
        "materials": materials,
        "animations": [{ "name": "generated", "channels": channels, "samplers": samplers }],
        "accessors": bin.accessors,
        "bufferViews": bin.views,
        "buffers": [{ "byteLength": bin.bytes.len() }],
    });
    let mut text = serde_json::to_vec(&json).expect("json");
    while !text.len().is_multiple_of(4) {
        text.push(b' ');
    }
    let total = 12 + 8 + text.len() + 8 + bin.bytes.len();
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(text.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(&text);
    out.extend_from_slice(&(bin.bytes.len() as u32).to_le_bytes());
    out.extend_from_slice(b"BIN\0");
    out.extend_from_slice(&bin.bytes);
    out
}

/// What [`export`] reports as it goes.
pub enum ExportProgress<'a> {
    Written { sequence: &'a str, sample: u32, path: &'a Path, bytes: u64 },
}

/// Exports `sequences` (all when empty) of a generated folder into `out` in `format`;
/// returns the files written (each atomically).
/// What to export and how.
#[derive(Clone, Debug)]
pub struct ExportOptions {
    /// Sequence ids (all when empty).
    pub sequences: Vec<String>,
    pub format: Format,
    /// The MANO folder (default: the one the data names).
    pub hand_model: Option<PathBuf>,
}

pub fn export(
    generated_dir: &Path,
    data: &PrepData,
    options: &ExportOptions,
    out: &Path,
    progress: &mut dyn FnMut(ExportProgress<'_>),
) -> Result<Vec<PathBuf>> {
    let (ids, format) = (&options.sequences, options.format);
    let manifest = GeneratedManifest::read(generated_dir)?;
    if manifest.data.manifest_sha256 != data.identity.manifest_sha256 {
        return Err(bad(
            generated_dir,
            format!(
                "generated from data with manifest sha256 {}, but {} has {}: give that data with --data",
                manifest.data.manifest_sha256,
                data.dir.display(),
                data.identity.manifest_sha256
            ),
        ));
    }
    for id in ids {
        if !manifest.sequences.iter().any(|s| &s.id == id) {
            let near = crate::sample::near_matches(id, manifest.sequences.iter().map(|s| s.id.as_str()));
            return Err(bad(generated_dir, format!("no sequence {id:?}; near matches: {}", near.join(", "))));
        }
    }
    let config = crate::run::TrainConfig { hand_model: options.hand_model.clone(), ..Default::default() };
    let models = crate::run::hand_model_of(data, &config)?;
    let objects = crate::data::objects::read_objects(&data.dir)?;
    std::fs::create_dir_all(out).map_err(|e| bad(out, e.to_string()))?;
    let write =
        |path: &Path, bytes: &[u8]| pipeline::store::write_atomic(path, bytes).map_err(|e| bad(path, e.to_string()));
    let mut written = Vec::new();
    for sequence in manifest.sequences.iter().filter(|s| ids.is_empty() || ids.contains(&s.id)) {
        if format == Format::Gltf && sequence.frames > MAX_GLTF_FRAMES {
            return Err(bad(
                generated_dir,
                format!(
                    "{} has {} frames; a .glb takes at most {MAX_GLTF_FRAMES} (a .glb is at most 4 GiB): \
                     sample it in clips (sample --clip) or export npz or ply",
                    sequence.id, sequence.frames
                ),
            ));
        }
        for track in tracks(generated_dir, sequence, data, &models, &objects)? {
            let stem = track.stem();
            let mut files: Vec<(PathBuf, Vec<u8>)> = Vec::new();
            match format {
                Format::Npz => {
                    let bytes = zip_bytes(&npz_entries(&track)).map_err(|e| bad(out, e.to_string()))?;
                    files.push((out.join(format!("{stem}.npz")), bytes));
                }
                Format::Gltf => files.push((out.join(format!("{stem}.glb")), glb(&track))),
                Format::Ply => {
                    let dir = out.join(&stem);
                    std::fs::create_dir_all(&dir).map_err(|e| bad(&dir, e.to_string()))?;
                    for f in 0..sequence.frames {
                        files.push((dir.join(format!("frame_{f:05}.ply")), ply_frame(&track, f)));
                    }
                }
            }
            for (path, bytes) in files {
                write(&path, &bytes)?;
                progress(ExportProgress::Written {
                    sequence: &sequence.id,
                    sample: track.sample,
                    path: &path,
                    bytes: bytes.len() as u64,
                });
                written.push(path);
            }
        }
    }
    Ok(written)
}
