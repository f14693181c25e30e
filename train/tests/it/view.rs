//! `view`: the MCAP file read back with the `mcap` crate (channels, schemas, times,
//! metadata, chunking), its hands against MANO posed from the shard by `pipeline::hand`,
//! its object and hands in the world against the positions numpy recorded when it wrote
//! the sample (data/sample_facts.json), generated hands on their own topics, the
//! refusals, and the still image.

use crate::common;

use foxglove::Decode;
use foxglove::messages::{FrameTransforms, PointCloud, SceneUpdate};
use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use pipeline::hand::{ForwardOptions, HandParams, Orient, Pose};
use schemas::tables::frames;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use train::data::{PrepData, Values};
use train::view::{Frame, Scene, ViewOptions, load_scene, write_mcap};

fn data() -> PrepData {
    PrepData::open(&common::prepared()).unwrap()
}

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("manidext-view-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn options(id: &str) -> ViewOptions {
    ViewOptions { sequence: id.into(), ..ViewOptions::default() }
}

fn id_of(data: &PrepData, prefix: &str) -> String {
    data.sequences.iter().find(|s| s.id.starts_with(prefix)).unwrap().id.clone()
}

/// The messages of one file: topic → (log time, publish time, bytes), in file order.
type Messages = BTreeMap<String, Vec<(u64, u64, Vec<u8>)>>;

fn messages(bytes: &[u8]) -> Messages {
    let mut out = Messages::new();
    for m in mcap::MessageStream::new(bytes).unwrap() {
        let m = m.unwrap();
        out.entry(m.channel.topic.clone()).or_default().push((m.log_time, m.publish_time, m.data.into_owned()));
    }
    out
}

fn decode<T: Decode>(bytes: &[u8]) -> T {
    T::decode(bytes).unwrap_or_else(|e| panic!("not a {}: {e}", std::any::type_name::<T>()))
}

/// The mesh of entity `id` in one SceneUpdate message.
fn mesh(bytes: &[u8], id: &str) -> Option<Vec<[f64; 3]>> {
    let update: SceneUpdate = decode(bytes);
    let e = update.entities.iter().find(|e| e.id == id)?;
    assert_eq!(e.frame_id, "object");
    assert_eq!(e.triangles.len(), 1);
    Some(e.triangles[0].points.iter().map(|p| [p.x, p.y, p.z]).collect())
}

/// world ← object of one /tf message (World mode).
fn world_pose(bytes: &[u8]) -> (UnitQuaternion<f64>, Vector3<f64>) {
    let tf: FrameTransforms = decode(bytes);
    assert_eq!(tf.transforms.len(), 1);
    let t = &tf.transforms[0];
    assert_eq!((t.parent_frame_id.as_str(), t.child_frame_id.as_str()), ("world", "object"));
    let (q, v) = (t.rotation.unwrap(), t.translation.unwrap());
    (UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q.w, q.x, q.y, q.z)), Vector3::new(v.x, v.y, v.z))
}

fn write(scene: &Scene, frame: Frame, name: &str) -> Vec<u8> {
    let path = temp(name).join("view.mcap");
    write_mcap(scene, frame, &path).unwrap();
    std::fs::read(&path).unwrap()
}

const TOPICS: [&str; 5] = ["/hands", "/hands/joints", "/object", "/object/points", "/tf"];

#[test]
fn the_file_has_one_message_per_frame_per_channel_at_frame_times_with_schemas_and_metadata() {
    let _device = common::device_lock();
    let data = data();
    let id = id_of(&data, "arctic/s10");
    let scene = load_scene(&data, &options(&id)).unwrap();
    let bytes = write(&scene, Frame::World, "layout");
    let summary = mcap::Summary::read(&bytes).unwrap().expect("an indexed file has a summary");
    // channels and schemas
    let mut topics: Vec<(String, String, String, String)> = summary
        .channels
        .values()
        .map(|c| {
            let s = c.schema.as_ref().expect("every channel has a schema");
            (c.topic.clone(), c.message_encoding.clone(), s.name.clone(), s.encoding.clone())
        })
        .collect();
    topics.sort();
    let want = |t: &str, s: &str| (t.to_owned(), "protobuf".to_owned(), format!("foxglove.{s}"), "protobuf".to_owned());
    assert_eq!(
        topics,
        vec![
            want("/hands", "SceneUpdate"),
            want("/hands/joints", "PointCloud"),
            want("/object", "SceneUpdate"),
            want("/object/points", "PointCloud"),
            want("/tf", "FrameTransforms"),
        ]
    );
    // chunked, zstd, every chunk at most 4 MiB, indexed
    assert!(!summary.chunk_indexes.is_empty());
    for c in &summary.chunk_indexes {
        assert_eq!(c.compression, "zstd");
        assert!(c.uncompressed_size <= 4 << 20, "chunk of {} bytes", c.uncompressed_size);
        assert!(!c.message_index_offsets.is_empty(), "message indexes");
    }
    let stats = summary.stats.as_ref().unwrap();
    assert_eq!(stats.message_count, (scene.frames * TOPICS.len()) as u64);
    // one message per frame per channel, log time = publish time = frame / fps = the
    // message's own timestamp
    let all = messages(&bytes);
    assert_eq!(all.keys().map(String::as_str).collect::<Vec<_>>(), TOPICS.to_vec());
    for (topic, list) in &all {
        assert_eq!(list.len(), scene.frames, "{topic}");
        for (f, (log, publish, payload)) in list.iter().enumerate() {
            let expected = (f as f64 / scene.fps * 1e9).round() as u64;
            assert_eq!((*log, *publish), (expected, expected), "{topic} frame {f}");
            let stamp = match topic.as_str() {
                "/tf" => decode::<FrameTransforms>(payload).transforms[0].timestamp,
                "/hands" | "/object" => decode::<SceneUpdate>(payload).entities[0].timestamp,
                _ => decode::<PointCloud>(payload).timestamp,
            }
            .unwrap();
            assert_eq!(u64::from(stamp.sec()) * 1_000_000_000 + u64::from(stamp.nsec()), expected, "{topic}");
        }
        assert!(list.windows(2).all(|w| w[0].0 < w[1].0), "{topic}: log times increase");
    }
    // the metadata record
    assert_eq!(summary.metadata_indexes.len(), 1);
    let meta = mcap::read::metadata(&bytes, &summary.metadata_indexes[0]).unwrap();
    assert_eq!(meta.name, "manidext");
    let m = &meta.metadata;
    assert_eq!(m["sequence_id"], id);
    assert_eq!(m["dataset"], "arctic");
    assert_eq!(m["schema_version"], schemas::SCHEMA_VERSION);
    assert_eq!(m["data_manifest_sha256"], data.identity.manifest_sha256);
    assert_eq!(m["data_config_hash"], data.manifest.config_hash);
    assert_eq!(m["frames"], format!("0..{}", scene.frames));
    // the point clouds: 512 object points with C and distance; 21 joints a present hand
    let points: PointCloud = decode(&all["/object/points"][0].2);
    let names: Vec<&str> = points.fields.iter().map(|f| f.name.as_str()).collect();
    assert_eq!(names, ["x", "y", "z", "contact_left", "contact_right", "contact", "distance_left", "distance_right"]);
    assert_eq!(points.data.len(), 512 * points.point_stride as usize);
    let joints: PointCloud = decode(&all["/hands/joints"][0].2);
    assert_eq!(joints.data.len(), 2 * 21 * joints.point_stride as usize);
    // the same input gives the same bytes
    assert_eq!(bytes, write(&scene, Frame::World, "again"));
}

/// The documented 6D decoding (docs/tables.md), written again here.
fn decode_6d(v: &[f32]) -> Matrix3<f64> {
    let c0 = Vector3::new(v[0], v[1], v[2]).map(f64::from);
    let c1 = Vector3::new(v[3], v[4], v[5]).map(f64::from);
    let b1 = c0.normalize();
    let b2 = (c1 - b1 * b1.dot(&c1)).normalize();
    Matrix3::from_columns(&[b1, b2, b1.cross(&b2)])
}

#[test]
fn hand_meshes_are_mano_posed_from_the_shard_and_the_object_is_the_posed_template() {
    let _device = common::device_lock();
    let data = data();
    let id = id_of(&data, "grab/s10");
    let entry = data.sequences.iter().find(|s| s.id == id).unwrap().clone();
    let scene = load_scene(&data, &options(&id)).unwrap();
    let all = messages(&write(&scene, Frame::World, "hands"));
    let decoded = train::data::decode_sequence(&entry, &[frames::HAND, frames::BETAS, frames::ARTICULATION]).unwrap();
    let Values::F32(hand) = &decoded.columns[frames::HAND].1 else { panic!() };
    let Values::F32(betas) = &decoded.columns[frames::BETAS].1 else { panic!() };
    let Values::F32(angle) = &decoded.columns[frames::ARTICULATION].1 else { panic!() };
    let models = pipeline::hand::HandModels::load_dir(
        &data.manifest.config.hand_model,
        &pipeline::hand::LoadOptions { side: None, fix_left_shapedirs: data.manifest.config.left_shapedirs_fix },
    )
    .unwrap();
    let objects = train::data::objects::read_objects(&data.dir).unwrap();
    let object = &objects[&(entry.dataset.clone(), entry.object.clone())];
    for f in [3, scene.frames - 2] {
        for (s, name) in ["left_hand", "right_hand"].iter().enumerate() {
            let mut model = if s == 0 { models.left.clone() } else { models.right.clone() };
            let template = &data.templates[entry.hand_template[s].as_ref().expect("GRAB hands have templates")];
            model.v_template = template.chunks_exact(3).map(|p| [p[0], p[1], p[2]].map(f64::from)).collect();
            let v = &hand[(2 * f + s) * 99..(2 * f + s + 1) * 99];
            let params = HandParams {
                betas: betas[(2 * f + s) * 10..(2 * f + s + 1) * 10].iter().map(|&b| f64::from(b)).collect(),
                global_orient: Orient::Matrix(decode_6d(&v[3..9])),
                hand_pose: Pose::Matrices((0..15).map(|j| decode_6d(&v[9 + 6 * j..15 + 6 * j])).collect()),
                transl: [v[0], v[1], v[2]].map(f64::from),
            };
            let want = model.forward(&params, &ForwardOptions { flat_hand_mean: true, ..Default::default() }).unwrap();
            let got = mesh(&all["/hands"][f].2, name).unwrap();
            assert_eq!(got.len(), 778);
            let worst = got.iter().zip(&want.vertices).map(|(a, b)| dist(a, b)).fold(0.0, f64::max);
            assert!(worst < 1e-9, "frame {f} {name}: {worst:.2e} m from MANO posed from the shard");
            // the faces are the model's
            let update: SceneUpdate = decode(&all["/hands"][f].2);
            let e = update.entities.iter().find(|e| e.id == *name).unwrap();
            let faces: Vec<u32> = model.faces.iter().flatten().copied().collect();
            assert_eq!(e.triangles[0].indices, faces);
            assert_eq!(e.triangles[0].colors.len(), 778);
        }
        // the object mesh is the template posed at the frame's articulation, with its faces
        let got = mesh(&all["/object"][f].2, "object").unwrap();
        let want = object.posed(f64::from(angle[f]));
        assert_eq!(got.len(), want.len());
        assert!(got.iter().zip(&want).all(|(a, b)| dist(a, b) < 1e-12));
    }
}

fn dist(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt()
}

fn facts() -> serde_json::Value {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/sample_facts.json");
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

/// The sample_facts entry of a sequence id.
fn facts_of<'a>(facts: &'a serde_json::Value, dataset: &str, id: &str) -> Option<&'a serde_json::Value> {
    facts[dataset].as_array().unwrap().iter().find(|s| {
        let key = match dataset {
            "arctic" => s["file"].as_str().unwrap().trim_start_matches("raw_seqs/").to_owned(),
            "grab" => s["file"].as_str().unwrap().trim_start_matches("grab/").trim_end_matches(".npz").to_owned(),
            _ => s["video"].as_str().unwrap().trim_end_matches(".pt").to_owned(),
        };
        id.ends_with(&key)
    })
}

#[test]
fn in_the_world_the_object_and_hands_are_where_numpy_posed_them_from_the_raw_files() {
    let _device = common::device_lock();
    // data/make_sample.py recorded, for a few source frames, object and hand vertices posed
    // in the world by numpy from the files it wrote (ARCTIC's object rows, GRAB's
    // row-vector convention, HOI4D's two parts, MANO); here the file's meshes (object
    // frame) go through its own /tf and must land on them
    let data = data();
    let facts = facts();
    let (mut object_checks, mut hand_checks) = (0, 0);
    for entry in &data.sequences {
        let Some(fact) = facts_of(&facts, &entry.dataset, &entry.id) else { panic!("no facts for {}", entry.id) };
        let source = source_frames(entry);
        let scene = load_scene(&data, &options(&entry.id)).unwrap();
        let all = messages(&write(&scene, Frame::World, "world"));
        for (k, want) in fact["check"].as_object().unwrap() {
            let k: u32 = k.parse().unwrap();
            let Some(f) = source.iter().position(|&s| s == k) else { continue };
            let (q, t) = world_pose(&all["/tf"][f].2);
            // the recorded vertices (id → position) of one mesh, in the world through /tf
            let check = |mesh: &[[f64; 3]], recorded: &serde_json::Value, what: &str| -> usize {
                let recorded = recorded.as_object().unwrap();
                for (i, v) in recorded {
                    let v: Vec<f64> = v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
                    let got = q * Vector3::from(mesh[i.parse::<usize>().unwrap()]) + t;
                    let d = (got - Vector3::new(v[0], v[1], v[2])).norm();
                    assert!(d < 2e-5, "{} source frame {k} {what} vertex {i}: {d:.2e} m off", entry.id);
                }
                recorded.len()
            };
            object_checks += check(&mesh(&all["/object"][f].2, "object").unwrap(), &want["object"], "object");
            for (side, name) in [("left", "left_hand"), ("right", "right_hand")] {
                let hand = mesh(&all["/hands"][f].2, name);
                let Some(recorded) = want.get(side) else {
                    assert!(hand.is_none(), "{}: a {side} hand the dataset does not have", entry.id);
                    continue;
                };
                hand_checks += check(&hand.unwrap(), &recorded["vertices"], side);
            }
        }
    }
    eprintln!("{object_checks} object and {hand_checks} hand vertices where numpy put them");
    assert!(object_checks >= 2 * 3 && hand_checks >= 2 * 3, "{object_checks} object, {hand_checks} hand vertices");
}

/// The sequence's `source_frame` column, read from its shard.
fn source_frames(entry: &train::data::SequenceEntry) -> Vec<u32> {
    use arrow_array::{Array, UInt32Array};
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    let file = std::fs::File::open(&entry.shard).unwrap();
    let reader = ParquetRecordBatchReaderBuilder::try_new(file).unwrap().build().unwrap();
    let mut out = Vec::new();
    for b in reader {
        let b = b.unwrap();
        let ids = b.column_by_name(frames::SEQUENCE_ID).unwrap();
        let ids = arrow_array::cast::AsArray::as_string_view_opt(ids.as_ref())
            .map(|a| (0..a.len()).map(|i| a.value(i).to_owned()).collect::<Vec<_>>())
            .or_else(|| {
                arrow_array::cast::AsArray::as_string_opt::<i32>(ids.as_ref())
                    .map(|a| (0..a.len()).map(|i| a.value(i).to_owned()).collect())
            })
            .unwrap();
        let source = b.column_by_name(frames::SOURCE_FRAME).unwrap().as_any().downcast_ref::<UInt32Array>().unwrap();
        for (r, id) in ids.iter().enumerate() {
            if *id == entry.id {
                out.push(source.value(r));
            }
        }
    }
    out
}

#[test]
fn the_object_frame_mode_holds_the_inverse_transform() {
    let _device = common::device_lock();
    let data = data();
    let id = id_of(&data, "hoi4d");
    let scene = load_scene(&data, &options(&id)).unwrap();
    let world = messages(&write(&scene, Frame::World, "w"));
    let object = messages(&write(&scene, Frame::Object, "o"));
    for f in 0..scene.frames {
        let (q, t) = world_pose(&world["/tf"][f].2);
        let tf: FrameTransforms = decode(&object["/tf"][f].2);
        let i = &tf.transforms[0];
        assert_eq!((i.parent_frame_id.as_str(), i.child_frame_id.as_str()), ("object", "world"));
        let (r, v) = (i.rotation.unwrap(), i.translation.unwrap());
        let qi = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(r.w, r.x, r.y, r.z));
        let p = Vector3::new(0.1, -0.2, 0.3);
        let back = qi * (q * p + t) + Vector3::new(v.x, v.y, v.z);
        assert!((back - p).norm() < 1e-12, "frame {f}");
        // the stored rotation is what /tf carries
        let want = scene.poses[f].rotation;
        assert!((q.to_rotation_matrix().matrix() - want).abs().max() < 1e-6);
        assert_eq!(world["/object"][f], object["/object"][f], "meshes are in the object frame either way");
    }
}

/// A sampler of the test runs (`samples`, `seed`) and the first grab/s10 sequence: its id,
/// index and input.
fn grab_sampler(
    data: &PrepData,
    samples: usize,
    seed: u64,
) -> (train::sample::Sampler, String, usize, train::sample::SequenceInput) {
    let (r1, r2) = common::runs();
    let id = id_of(data, "grab/s10");
    let device = train::learn::device::open("flex").unwrap().autodiff();
    let options = train::sample::SampleOptions {
        steps: None,
        samples,
        seed,
        overlap: None,
        gt_contact: false,
        update: Default::default(),
        batch: 1,
    };
    let sampler = train::sample::Sampler::open(r1, r2, data, &device, options).unwrap();
    let index = data.sequences.iter().position(|s| s.id == id).unwrap();
    let input = train::sample::SequenceInput::from_data(data, index).unwrap();
    (sampler, id, index, input)
}

#[test]
fn generated_hands_are_shown_beside_the_data_on_their_own_topics_and_foreign_folders_are_refused() {
    let _device = common::device_lock();
    let data = data();
    let (sampler, id, index, input) = grab_sampler(&data, 2, 7);
    let dir = temp("generated").join("gen");
    let manifest = train::sample::generate(&sampler, &data, &[input], &dir, &mut |_| {}).unwrap();
    let view =
        ViewOptions { generated: Some(dir.clone()), sample: Some(1), frames: Some((2, Some(9))), ..options(&id) };
    let scene = load_scene(&data, &view).unwrap();
    assert_eq!((scene.first, scene.frames), (2, 7));
    let bytes = write(&scene, Frame::World, "gen-view");
    let all = messages(&bytes);
    let topics: Vec<&str> = all.keys().map(String::as_str).collect();
    assert_eq!(
        topics,
        [
            "/generated/hands",
            "/generated/hands/joints",
            "/generated/object/points",
            "/hands",
            "/hands/joints",
            "/object",
            "/object/points",
            "/tf"
        ]
    );
    // the generated hands are sample 1's, posed from its shard
    let shard =
        train::sample::generated::read_shard(&dir.join(&manifest.sequences[0].shard), manifest.sequences[0].frames)
            .unwrap();
    let (_, seed, columns) = shard.samples.iter().find(|s| s.0 == 1).unwrap();
    assert_eq!(*seed, 8);
    let Values::F32(hand) = &columns[frames::HAND].1 else { panic!() };
    let Values::F32(betas) = &columns[frames::BETAS].1 else { panic!() };
    let entry = &data.sequences[index];
    let mut model = data_models(&data).right.clone();
    model.v_template = data.templates[entry.hand_template[1].as_ref().unwrap()]
        .chunks_exact(3)
        .map(|p| [p[0], p[1], p[2]].map(f64::from))
        .collect();
    for (f, (log, _, payload)) in all["/generated/hands"].iter().enumerate() {
        assert_eq!(*log, ((f + 2) as f64 / scene.fps * 1e9).round() as u64, "clip frame times");
        let c = f + 2;
        let v = &hand[(2 * c + 1) * 99..(2 * c + 2) * 99];
        let params = HandParams {
            betas: betas[(2 * c + 1) * 10..(2 * c + 2) * 10].iter().map(|&b| f64::from(b)).collect(),
            global_orient: Orient::Matrix(decode_6d(&v[3..9])),
            hand_pose: Pose::Matrices((0..15).map(|j| decode_6d(&v[9 + 6 * j..15 + 6 * j])).collect()),
            transl: [v[0], v[1], v[2]].map(f64::from),
        };
        let want = model.forward(&params, &ForwardOptions { flat_hand_mean: true, ..Default::default() }).unwrap();
        let got = mesh(payload, "right_hand").unwrap();
        assert!(got.iter().zip(&want.vertices).all(|(a, b)| dist(a, b) < 1e-9), "generated frame {c}");
    }
    // every point's distance field is its distance to the nearest vertex of the hand in the
    // same file (measured for the generated hands, stored by prep for the data's)
    for prefix in ["", "/generated"] {
        for f in [0, scene.frames - 1] {
            let cloud: PointCloud = decode(&all[&format!("{prefix}/object/points")][f].2);
            let hand = mesh(&all[&format!("{prefix}/hands")][f].2, "right_hand").unwrap();
            let stride = cloud.point_stride as usize;
            let float = |p: usize, field: usize| {
                let at = p * stride + 4 * field;
                f64::from(f32::from_le_bytes(cloud.data[at..at + 4].try_into().unwrap()))
            };
            for q in 0..512 {
                let o = [float(q, 0), float(q, 1), float(q, 2)];
                let nearest = hand.iter().map(|v| dist(&o, v)).fold(f64::INFINITY, f64::min);
                assert!((float(q, 7) - nearest).abs() < 1e-5, "{prefix} frame {f} point {q}");
            }
        }
    }
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let meta = mcap::read::metadata(&bytes, &summary.metadata_indexes[0]).unwrap().metadata;
    assert_eq!((meta["generated_sample"].as_str(), meta["generated_seed"].as_str()), ("1", "8"));
    assert_eq!(meta["stage2_config_hash"], manifest.stage2.config_hash);
    assert_eq!(meta["frames"], "2..9");

    // no sample 5
    let e = load_scene(&data, &ViewOptions { sample: Some(5), ..view.clone() }).unwrap_err().to_string();
    assert!(e.contains("no sample 5"), "{e}");
    // a sequence that was not generated: near matches among the generated ones
    let other = id_of(&data, "grab/s1/cubesmall");
    let e = load_scene(&data, &ViewOptions { sequence: other, ..view.clone() }).unwrap_err().to_string();
    assert!(e.contains("did you mean") && e.contains(&id), "{e}");
    // a folder generated from other data
    let foreign = temp("foreign").join("gen");
    copy_dir(&dir, &foreign);
    let json = std::fs::read_to_string(foreign.join("generated.json")).unwrap();
    let json = json.replace(&data.identity.manifest_sha256, &"0".repeat(64));
    std::fs::write(foreign.join("generated.json"), json).unwrap();
    let e = load_scene(&data, &ViewOptions { generated: Some(foreign), ..view }).unwrap_err().to_string();
    assert!(e.contains(&"0".repeat(64)) && e.contains(&data.identity.manifest_sha256), "{e}");
}

#[test]
fn a_clip_is_sampled_as_its_own_sequence_and_shown_beside_its_own_frames_of_the_data() {
    let _device = common::device_lock();
    let data = data();
    let (sampler, id, _, whole) = grab_sampler(&data, 1, 3);
    assert!(whole.frames >= 12, "{id}: {} frames", whole.frames);
    let clip = whole.clip(3, 8);
    // the clip's columns are the whole sequence's frames 3..11, nothing else
    assert_eq!((clip.id.clone(), clip.frames), (format!("{id}@3"), 8));
    for (name, (width, values)) in &clip.columns {
        let (w, all) = &whole.columns[name];
        assert_eq!(width, w);
        assert_eq!(values, &all.window(*w, 3, 8, 8), "{name}");
        assert_eq!(values.len(), 8 * width, "{name}");
    }
    // one cut at the end: frames start.. only
    let tail = whole.clip(whole.frames - 2, 8);
    assert_eq!(tail.frames, 2);
    let dir = temp("clip").join("gen");
    let manifest = train::sample::generate(&sampler, &data, std::slice::from_ref(&clip), &dir, &mut |_| {}).unwrap();
    let g = &manifest.sequences[0];
    assert_eq!((g.id.as_str(), g.frames), (clip.id.as_str(), 8));
    assert_eq!(g.clip, Some(train::sample::Clip { sequence: id.clone(), start: 3 }));
    // a second call keeps the shard
    let mut kept = Vec::new();
    train::sample::generate(&sampler, &data, std::slice::from_ref(&clip), &dir, &mut |e| {
        let train::sample::SampleProgress::Sequence { kept: k, .. } = e;
        kept.push(k);
    })
    .unwrap();
    assert_eq!(kept, [true]);

    // the clip's view: the data's hands are those of its frames 3..11
    let scene = load_scene(&data, &ViewOptions { generated: Some(dir.clone()), ..options(&clip.id) }).unwrap();
    assert_eq!((scene.first, scene.frames), (0, 8));
    let clip_bytes = write(&scene, Frame::World, "clip-view");
    let whole_scene = load_scene(&data, &ViewOptions { frames: Some((3, Some(11))), ..options(&id) }).unwrap();
    let whole_bytes = write(&whole_scene, Frame::World, "clip-whole");
    let (a, b) = (messages(&clip_bytes), messages(&whole_bytes));
    // (the messages' own times differ: a clip's frame 0 is at time 0)
    assert_eq!((a["/hands"].len(), a["/tf"].len()), (8, 8));
    for f in 0..8 {
        for side in ["left_hand", "right_hand"] {
            let (x, y) = (mesh(&a["/hands"][f].2, side), mesh(&b["/hands"][f].2, side));
            assert!(x.is_some() || y.is_none(), "clip frame {f}: {side}");
            assert_eq!(x, y, "clip frame {f}'s {side} is the data's frame {}", f + 3);
        }
        assert_eq!(world_pose(&a["/tf"][f].2), world_pose(&b["/tf"][f].2), "clip frame {f}'s object pose");
    }
    assert!(mesh(&a["/hands"][0].2, "right_hand").is_some(), "a hand to compare");
    let summary = mcap::Summary::read(&clip_bytes).unwrap().unwrap();
    let meta = mcap::read::metadata(&clip_bytes, &summary.metadata_indexes[0]).unwrap().metadata;
    assert_eq!((meta["clip_sequence"].as_str(), meta["clip_start"].as_str()), (id.as_str(), "3"));

    // a clip that would run past the data's end is refused, by name
    let mut moved = train::sample::generated::GeneratedManifest::read(&dir).unwrap();
    moved.sequences[0].clip.as_mut().unwrap().start = whole.frames - 4;
    std::fs::write(dir.join("generated.json"), serde_json::to_vec(&moved).unwrap()).unwrap();
    let e = load_scene(&data, &ViewOptions { generated: Some(dir), ..options(&clip.id) }).unwrap_err().to_string();
    assert!(e.contains(&id) && e.contains(&format!("has {} in the data", whole.frames)), "{e}");
}

fn data_models(data: &PrepData) -> pipeline::hand::HandModels {
    pipeline::hand::HandModels::load_dir(
        &data.manifest.config.hand_model,
        &pipeline::hand::LoadOptions { side: None, fix_left_shapedirs: data.manifest.config.left_shapedirs_fix },
    )
    .unwrap()
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &to.join(e.file_name()));
        } else {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

#[test]
fn bad_input_is_refused_by_name_and_a_failed_write_leaves_nothing() {
    let _device = common::device_lock();
    let data = data();
    // an unknown id lists near matches
    let id = id_of(&data, "arctic/s10");
    let typo = id.replace("grab", "garb");
    let e = load_scene(&data, &options(&typo)).unwrap_err().to_string();
    assert!(e.contains("did you mean") && e.contains(&id), "{e}");
    // frames outside the clip
    let e =
        load_scene(&data, &ViewOptions { frames: Some((10, Some(10_000))), ..options(&id) }).unwrap_err().to_string();
    assert!(e.contains("10..10000") && e.contains("has frames 0.."), "{e}");
    assert!(train::view::parse_frames("5..5").is_err() && train::view::parse_frames("a..3").is_err());
    assert_eq!(train::view::parse_frames("4..").unwrap(), (4, None));
    assert_eq!(train::view::parse_frames("7").unwrap(), (7, Some(8)));

    let scene = load_scene(&data, &ViewOptions { frames: Some((0, Some(3))), ..options(&id) }).unwrap();
    // a missing output folder is created
    let base = temp("bad");
    let deep = base.join("a/b/view.mcap");
    write_mcap(&scene, Frame::World, &deep).unwrap();
    assert!(deep.is_file());
    // a parent that is a file is named in the error
    std::fs::write(base.join("file"), b"x").unwrap();
    let e = write_mcap(&scene, Frame::World, &base.join("file/view.mcap")).unwrap_err().to_string();
    assert!(e.contains("file") && e.contains("output folder"), "{e}");
    // a failed final step (a folder in the way of the name) leaves no file and no partial
    let blocked = base.join("blocked.mcap");
    std::fs::create_dir_all(blocked.join("inside")).unwrap();
    let e = write_mcap(&scene, Frame::World, &blocked).unwrap_err().to_string();
    assert!(e.contains("blocked.mcap"), "{e}");
    assert!(blocked.is_dir());
    let left: Vec<String> = std::fs::read_dir(&base)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("partial"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

#[test]
fn the_still_shows_hands_in_contact_colours_around_the_object() {
    let _device = common::device_lock();
    let data = data();
    let id = id_of(&data, "grab/s10");
    let scene = load_scene(&data, &options(&id)).unwrap();
    let f = scene.contact_frame();
    let weight = &scene.truth.as_ref().unwrap().weight[f * 1556..(f + 1) * 1556];
    assert!(weight.iter().any(|&w| w > 0.5), "the contact frame has touching vertices");
    let options = train::view::render::StillOptions { width: 320, height: 240, ..Default::default() };
    let (png, drawn) = train::view::render::still(&scene, &options).unwrap();
    assert_eq!(drawn, f);
    let image = tiny_skia::Pixmap::decode_png(&png).unwrap();
    assert_eq!((image.width(), image.height()), (320, 240));
    let px: Vec<[u8; 4]> = image.data().chunks_exact(4).map(|c| [c[0], c[1], c[2], c[3]]).collect();
    let background = px.iter().filter(|p| p[..3] == [250, 250, 252]).count();
    assert!(background > px.len() / 10 && background < px.len() * 9 / 10, "{background} of {} background", px.len());
    // contact red (r well above g and b) and the hand's skin (r > g > b, bright) both appear
    let red = px.iter().filter(|p| p[0] > 100 && u16::from(p[0]) > 2 * u16::from(p[1]).max(u16::from(p[2]))).count();
    let skin =
        px.iter().filter(|p| p[0] > p[1] && p[1] > p[2] && p[2] > 60 && u16::from(p[0]) < 2 * u16::from(p[1])).count();
    assert!(red > 20 && skin > 200, "{red} red, {skin} skin pixels");
    // frames out of range are refused
    let e = train::view::render::still(&scene, &train::view::render::StillOptions { frame: Some(10_000), ..options })
        .unwrap_err();
    assert!(e.to_string().contains("10000"));
}
