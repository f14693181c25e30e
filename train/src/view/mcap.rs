//! Writing a [`Scene`] as an indexed, chunked, zstd MCAP file (foxglove's schemas), through
//! a partial file that is renamed when complete.

use super::{Frame, HandLayer, Result, Scene, bad};
use crate::sample::generated::{self};
use foxglove::messages::{
    Color, FrameTransform, FrameTransforms, PackedElementField, Point3, PointCloud, Pose, Quaternion, SceneEntity,
    SceneEntityDeletion, SceneUpdate, Timestamp, TriangleListPrimitive, Vector3 as FoxVector3,
    packed_element_field::NumericType, scene_entity_deletion,
};
use nalgebra::UnitQuaternion;
use schemas::{BPS_POINTS, HAND_JOINTS_WITH_TIPS, HAND_VERTICES};
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// An RGBA colour in 0..1.
pub type Rgba = [f64; 4];

/// The object's colour without contact.
pub const OBJECT_COLOUR: Rgba = [0.72, 0.74, 0.78, 1.0];
/// The data's hands without contact.
pub const HAND_COLOUR: Rgba = [0.93, 0.78, 0.66, 1.0];
/// Generated hands without contact.
pub const GENERATED_COLOUR: Rgba = [0.55, 0.72, 0.95, 1.0];
/// Full contact (C or w = 1).
pub const CONTACT_COLOUR: Rgba = [0.86, 0.08, 0.12, 1.0];

/// `base` blended towards [`CONTACT_COLOUR`] by `v` (clamped to 0..1; NaN counts as 0).
pub fn contact_colour(base: Rgba, v: f32) -> Rgba {
    let t = if v.is_finite() { f64::from(v).clamp(0.0, 1.0) } else { 0.0 };
    std::array::from_fn(|a| base[a] + (CONTACT_COLOUR[a] - base[a]) * t)
}

/// A `Write + Seek` that remembers its first error: foxglove's sink logs write errors
/// and goes on, so the caller asks this after closing.
struct Checked<W> {
    inner: W,
    error: Arc<Mutex<Option<std::io::Error>>>,
}

impl<W> Checked<W> {
    fn keep<T>(&self, r: std::io::Result<T>) -> std::io::Result<T> {
        if let Err(e) = &r {
            let mut slot = self.error.lock().expect("error slot");
            if slot.is_none() {
                *slot = Some(std::io::Error::new(e.kind(), e.to_string()));
            }
        }
        r
    }
}

impl<W: Write> Write for Checked<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let r = self.inner.write(buf);
        self.keep(r)
    }
    fn flush(&mut self) -> std::io::Result<()> {
        let r = self.inner.flush();
        self.keep(r)
    }
}

impl<W: Seek> Seek for Checked<W> {
    fn seek(&mut self, pos: SeekFrom) -> std::io::Result<u64> {
        let r = self.inner.seek(pos);
        self.keep(r)
    }
}

/// Removes a temporary file unless disarmed.
struct Partial(Option<PathBuf>);

impl Drop for Partial {
    fn drop(&mut self) {
        if let Some(p) = self.0.take() {
            let _ = std::fs::remove_file(p);
        }
    }
}

/// What [`write_mcap`] wrote.
#[derive(Clone, Debug, PartialEq)]
pub struct McapStats {
    pub bytes: u64,
    pub messages: u64,
    pub frames: usize,
}

/// Largest uncompressed chunk the writer opens (a chunk closes after the message that
/// crosses it; one frame's largest message is well under 1 MiB, so chunks stay ≤ 4 MiB).
pub const CHUNK_BYTES: u64 = 2 << 20;

fn timestamp(ns: u64) -> Timestamp {
    Timestamp::new((ns / 1_000_000_000) as u32, (ns % 1_000_000_000) as u32)
}

fn colour(c: Rgba) -> Color {
    Color { r: c[0], g: c[1], b: c[2], a: c[3] }
}

fn identity_pose() -> Pose {
    Pose {
        position: Some(FoxVector3 { x: 0.0, y: 0.0, z: 0.0 }),
        orientation: Some(Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 }),
    }
}

fn mesh_entity(id: &str, ns: u64, vertices: &[[f64; 3]], colours: Vec<Color>, faces: &[[u32; 3]]) -> SceneEntity {
    SceneEntity {
        timestamp: Some(timestamp(ns)),
        frame_id: "object".into(),
        id: id.into(),
        frame_locked: true,
        triangles: vec![TriangleListPrimitive {
            pose: Some(identity_pose()),
            points: vertices.iter().map(|p| Point3 { x: p[0], y: p[1], z: p[2] }).collect(),
            color: None,
            colors: colours,
            indices: faces.iter().flatten().copied().collect(),
        }],
        ..Default::default()
    }
}

fn field(name: &str, offset: u32, kind: NumericType) -> PackedElementField {
    PackedElementField { name: name.into(), offset, r#type: kind as i32 }
}

/// The 512 object points of scene frame `f` with both hands' C and distance.
fn points_cloud(scene: &Scene, layer: &HandLayer, f: usize, ns: u64) -> PointCloud {
    const STRIDE: usize = 32;
    let mut data = Vec::with_capacity(BPS_POINTS * STRIDE);
    for q in 0..BPS_POINTS {
        let p = scene.points[f * BPS_POINTS + q];
        let c = [0, 1].map(|s| layer.contact[(f * 2 + s) * BPS_POINTS + q]);
        let d = [0, 1].map(|s| layer.distance[(f * 2 + s) * BPS_POINTS + q]);
        for x in [p[0] as f32, p[1] as f32, p[2] as f32, c[0], c[1], c[0].max(c[1]), d[0], d[1]] {
            data.extend_from_slice(&x.to_le_bytes());
        }
    }
    PointCloud {
        timestamp: Some(timestamp(ns)),
        frame_id: "object".into(),
        pose: Some(identity_pose()),
        point_stride: STRIDE as u32,
        fields: ["x", "y", "z", "contact_left", "contact_right", "contact", "distance_left", "distance_right"]
            .iter()
            .enumerate()
            .map(|(k, name)| field(name, 4 * k as u32, NumericType::Float32))
            .collect(),
        data: data.into(),
    }
}

/// Both hands' joints of scene frame `f` (absent hands left out).
fn joints_cloud(layer: &HandLayer, f: usize, ns: u64) -> PointCloud {
    const STRIDE: usize = 16;
    let mut data = Vec::with_capacity(2 * HAND_JOINTS_WITH_TIPS * STRIDE);
    for (s, side) in layer.joints.iter().enumerate() {
        let Some(joints) = &side[f] else { continue };
        for (j, p) in joints.iter().enumerate() {
            for x in [p[0] as f32, p[1] as f32, p[2] as f32] {
                data.extend_from_slice(&x.to_le_bytes());
            }
            data.extend_from_slice(&[s as u8, j as u8, 0, 0]);
        }
    }
    PointCloud {
        timestamp: Some(timestamp(ns)),
        frame_id: "object".into(),
        pose: Some(identity_pose()),
        point_stride: STRIDE as u32,
        fields: vec![
            field("x", 0, NumericType::Float32),
            field("y", 4, NumericType::Float32),
            field("z", 8, NumericType::Float32),
            field("side", 12, NumericType::Uint8),
            field("joint", 13, NumericType::Uint8),
        ],
        data: data.into(),
    }
}

/// Both hands of scene frame `f`, coloured by their correspondence weight; an absent hand
/// is deleted (so a viewer never keeps showing an old one).
fn hands_update(scene: &Scene, layer: &HandLayer, base: Rgba, f: usize, ns: u64) -> SceneUpdate {
    let mut update = SceneUpdate::default();
    for (s, name) in ["left_hand", "right_hand"].iter().enumerate() {
        match &layer.vertices[s][f] {
            Some(v) => {
                let w = &layer.weight[(f * 2 + s) * HAND_VERTICES..(f * 2 + s + 1) * HAND_VERTICES];
                let colours = w.iter().map(|&x| colour(contact_colour(base, x))).collect();
                update.entities.push(mesh_entity(name, ns, v, colours, &scene.hand_faces[s]));
            }
            None => update.deletions.push(SceneEntityDeletion {
                timestamp: Some(timestamp(ns)),
                r#type: scene_entity_deletion::Type::MatchingId as i32,
                id: (*name).into(),
            }),
        }
    }
    update
}

fn transform(scene: &Scene, frame: Frame, f: usize, ns: u64) -> FrameTransforms {
    let pose = &scene.poses[f];
    let (parent, child, q, t) = match frame {
        // the stored rotation is f32, so nearly orthonormal: from_matrix takes the nearest
        Frame::World => ("world", "object", UnitQuaternion::from_matrix(&pose.rotation), pose.translation),
        Frame::Object => {
            let q = UnitQuaternion::from_matrix(&pose.rotation).inverse();
            ("object", "world", q, -(q * pose.translation))
        }
    };
    FrameTransforms {
        transforms: vec![FrameTransform {
            timestamp: Some(timestamp(ns)),
            parent_frame_id: parent.into(),
            child_frame_id: child.into(),
            translation: Some(FoxVector3 { x: t.x, y: t.y, z: t.z }),
            rotation: Some(Quaternion { x: q.i, y: q.j, z: q.k, w: q.w }),
        }],
    }
}

/// Writes `scene` to `path` as an indexed, chunked, zstd MCAP. The file appears whole or
/// not at all: it is written next to `path` under a temporary name, synced and renamed.
/// A missing parent folder is created.
pub fn write_mcap(scene: &Scene, frame: Frame, path: &Path) -> Result<McapStats> {
    let name = path.file_name().ok_or_else(|| bad(path, "not a file name"))?.to_string_lossy().into_owned();
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d.to_owned(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&dir).map_err(|e| bad(&dir, format!("cannot create the output folder: {e}")))?;
    let temp = dir.join(format!(".{name}.partial"));
    let file = std::fs::File::create(&temp).map_err(|e| bad(&temp, format!("cannot create: {e}")))?;
    let mut partial = Partial(Some(temp.clone()));
    let error = Arc::new(Mutex::new(None));
    let writer = Checked { inner: BufWriter::with_capacity(1 << 20, file), error: error.clone() };

    let context = foxglove::Context::new();
    let options = foxglove::McapWriteOptions::new()
        .compression(Some(foxglove::McapCompression::Zstd))
        .chunk_size(Some(CHUNK_BYTES))
        // single-threaded compression: the same bytes on every machine
        .compression_threads(0)
        .profile("");
    let handle = context
        .mcap_writer_with_options(options)
        .create(writer)
        .map_err(|e| bad(&temp, format!("cannot start the MCAP file: {e}")))?;
    let fail = |e: foxglove::FoxgloveError| bad(&temp, e.to_string());
    handle.write_metadata("manidext", scene.metadata.clone()).map_err(fail)?;

    let tf = context.channel_builder("/tf").build::<FrameTransforms>();
    let object = context.channel_builder("/object").build::<SceneUpdate>();
    struct Topics {
        hands: foxglove::Channel<SceneUpdate>,
        joints: foxglove::Channel<PointCloud>,
        points: foxglove::Channel<PointCloud>,
    }
    let topics = |prefix: &str| Topics {
        hands: context.channel_builder(format!("{prefix}/hands")).build(),
        joints: context.channel_builder(format!("{prefix}/hands/joints")).build(),
        points: context.channel_builder(format!("{prefix}/object/points")).build(),
    };
    let layers: Vec<(&HandLayer, Rgba, Topics)> = scene
        .truth
        .iter()
        .map(|l| (l, HAND_COLOUR, topics("")))
        .chain(scene.generated.iter().map(|g| (&g.2, GENERATED_COLOUR, topics("/generated"))))
        .collect();
    let mut messages = 0u64;
    for f in 0..scene.frames {
        let ns = scene.time_ns(f);
        tf.log_with_time(&transform(scene, frame, f, ns), ns);
        let vertices = scene.object_vertices(f);
        let colours =
            scene.object_contact(f, &vertices).iter().map(|&c| colour(contact_colour(OBJECT_COLOUR, c))).collect();
        let mesh = mesh_entity("object", ns, &vertices, colours, &scene.object.model.faces);
        object.log_with_time(&SceneUpdate { deletions: vec![], entities: vec![mesh] }, ns);
        messages += 2;
        for (layer, base, t) in &layers {
            t.hands.log_with_time(&hands_update(scene, layer, *base, f, ns), ns);
            t.joints.log_with_time(&joints_cloud(layer, f, ns), ns);
            t.points.log_with_time(&points_cloud(scene, layer, f, ns), ns);
            messages += 3;
        }
        if let Some(e) = error.lock().expect("error slot").take() {
            return Err(bad(&temp, format!("write failed at frame {}: {e}", scene.first + f)));
        }
    }
    let writer = handle.close().map_err(fail)?;
    if let Some(e) = error.lock().expect("error slot").take() {
        return Err(bad(&temp, format!("write failed: {e}")));
    }
    let file = writer.inner.into_inner().map_err(|e| bad(&temp, e.error().to_string()))?;
    file.sync_all().map_err(|e| bad(&temp, e.to_string()))?;
    let bytes = file.metadata().map_err(|e| bad(&temp, e.to_string()))?.len();
    drop(file);
    std::fs::rename(&temp, path).map_err(|e| bad(path, format!("cannot move the finished file here: {e}")))?;
    partial.0 = None;
    Ok(McapStats { bytes, messages, frames: scene.frames })
}

/// The default output of a view: `out/view/<id>.<extension>`, the id's unsafe characters
/// replaced ([`generated::safe_name`]).
pub fn default_output(id: &str, extension: &str) -> PathBuf {
    PathBuf::from("out/view").join(format!("{}.{extension}", generated::safe_name(id)))
}
