//! `manidext export` (issue 39): the npz's MANO parameters against smplx's own vertices
//! (golden, made by scripts/export_smplx_golden.py from this test's npz files), the world
//! placement against the object-frame posing eval and view use, the glb read back by the
//! `gltf` crate and the ply by the mesh reader.

use crate::common;
use nalgebra::Vector3;
use schemas::tables::frames;
use std::path::{Path, PathBuf};
use train::data::PrepData;
use train::sample::SequenceInput;
use train::sample::generated::{self, GeneratedManifest};

/// The clips the exports are made of: frames of an ARCTIC box sequence (hinged, moving; the
/// data in the object frame) and of a GRAB sequence (a personalised hand template).
fn clips(data: &PrepData) -> Vec<SequenceInput> {
    let of = |dataset: &str| {
        let i = data.sequences.iter().position(|s| s.dataset == dataset).unwrap();
        SequenceInput::from_data(data, i).unwrap()
    };
    vec![of("arctic").clip(10, 3), of("grab").clip(4, 3)]
}

/// A generated folder whose one sample is the data's own hands of `inputs`.
fn truth_folder(data: &PrepData, inputs: &[SequenceInput], dir: &Path) -> GeneratedManifest {
    let _ = std::fs::remove_dir_all(dir);
    let sequences = inputs.iter().map(|input| common::truth_shard(input, dir)).collect();
    let manifest = common::generated_manifest(data, sequences, false);
    std::fs::write(dir.join(generated::MANIFEST), serde_json::to_vec(&manifest).unwrap()).unwrap();
    manifest
}

fn options(format: train::export::Format, ids: &[&str]) -> train::export::ExportOptions {
    train::export::ExportOptions { sequences: ids.iter().map(|s| s.to_string()).collect(), format, hand_model: None }
}

fn temp(tag: &str) -> PathBuf {
    std::env::temp_dir().join(format!("manidext-export-{tag}-{}", std::process::id()))
}

fn array(entries: &[(String, pipeline::formats::value::NdArray)], name: &str) -> (Vec<usize>, Vec<f64>) {
    let (_, a) = entries.iter().find(|(n, _)| n == name).unwrap_or_else(|| panic!("no {name}"));
    (
        a.shape.clone(),
        (0..a.data.len()).map(|i| a.data.get_f64(i).unwrap_or_else(|| panic!("{name}: not numbers"))).collect(),
    )
}

/// Each track's hands, moved back into the object frame, are the hands eval and view pose
/// (the object-frame values of the data, through `pipeline::hand`): the world placement
/// (R_w = R R_root, t_w = R (J0 + t) + D − J0) is right, to 1e-7 m (the stored rotations are
/// f32, orthonormal to about 1e-7).
#[test]
fn exported_hands_are_the_datas_hands_moved_by_the_object_pose() {
    let data = PrepData::open(&common::prepared()).unwrap();
    let inputs = clips(&data);
    let dir = temp("world");
    let manifest = truth_folder(&data, &inputs, &dir);
    let models = train::run::hand_model_of(&data, &Default::default()).unwrap();
    let objects = train::data::objects::read_objects(&data.dir).unwrap();
    let mut turned = false;
    for (input, sequence) in inputs.iter().zip(&manifest.sequences) {
        let tracks = train::export::tracks(&dir, sequence, &data, &models, &objects).unwrap();
        let track = &tracks[0];
        let side = train::view::side_models(&models, &data, &input.hand_template).unwrap();
        let (hand, betas, present) = (input.floats(frames::HAND), input.floats(frames::BETAS), input.present());
        let options = pipeline::hand::ForwardOptions { flat_hand_mean: true, ..Default::default() };
        let mut checked = 0;
        for f in 0..input.frames {
            for s in 0..2 {
                assert_eq!(track.hands[s].present[f], present[2 * f + s]);
                let Some(world) = &track.hands[s].vertices[f] else { continue };
                let at = (2 * f + s) * schemas::HAND_VECTOR;
                let b = (2 * f + s) * schemas::HAND_BETAS;
                let params =
                    train::view::hand_params(&hand[at..at + schemas::HAND_VECTOR], &betas[b..b + schemas::HAND_BETAS]);
                let local = side[s].forward(&params, &options).unwrap().vertices;
                let (r, d) = (track.rotation[f], track.translation[f]);
                for (w, l) in world.iter().zip(&local) {
                    let back = r.transpose() * (Vector3::from(*w) - d);
                    assert!(
                        (back - Vector3::from(*l)).norm() < 1e-7,
                        "{} frame {f} side {s}: {back:?} against {l:?}",
                        input.id
                    );
                }
                checked += 1;
            }
        }
        assert!(checked > 0, "{}: hands present", input.id);
        turned |= track.rotation.iter().any(|r| (r - nalgebra::Matrix3::identity()).norm() > 0.1);
    }
    assert!(turned, "an object that turns is required: with the identity pose the test checks no rotation");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The npz: its layout, and smplx (`smplx.create(..., model_type="mano", use_pca=False,
/// flat_hand_mean=True)` in float64, on the stand-in hand model) posing its parameters into
/// our vertices, to 1e-6 m. The golden files hold the parameters smplx was given and its
/// vertices; the test checks both (an exporter that drifted would fail the first).
/// `MANIDEXT_EXPORT_NPZ_OUT=DIR` copies the npz files to DIR for the golden script.
#[test]
fn the_npz_poses_into_our_vertices_through_smplx() {
    let data = PrepData::open(&common::prepared()).unwrap();
    let inputs = clips(&data);
    let dir = temp("npz");
    let manifest = truth_folder(&data, &inputs, &dir);
    let out = dir.join("export");
    let written =
        train::export::export(&dir, &data, &options(train::export::Format::Npz, &[]), &out, &mut |_| {}).unwrap();
    assert_eq!(written.len(), inputs.len());
    if let Ok(copy) = std::env::var("MANIDEXT_EXPORT_NPZ_OUT") {
        std::fs::create_dir_all(&copy).unwrap();
        for w in &written {
            std::fs::copy(w, Path::new(&copy).join(w.file_name().unwrap())).unwrap();
        }
    }
    let models = train::run::hand_model_of(&data, &Default::default()).unwrap();
    let objects = train::data::objects::read_objects(&data.dir).unwrap();
    let golden_dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/export_smplx");
    for (sequence, file) in manifest.sequences.iter().zip(&written) {
        let entries = pipeline::formats::npz::read(&std::fs::read(file).unwrap()).unwrap();
        let n = sequence.frames;
        for side in ["left", "right"] {
            assert_eq!(array(&entries, &format!("{side}_global_orient")).0, vec![n, 3]);
            assert_eq!(array(&entries, &format!("{side}_hand_pose")).0, vec![n, 45]);
            assert_eq!(array(&entries, &format!("{side}_betas")).0, vec![n, 10]);
            assert_eq!(array(&entries, &format!("{side}_transl")).0, vec![n, 3]);
        }
        assert_eq!(entries.iter().any(|(k, _)| k == "right_v_template"), sequence.hand_template[1].is_some());
        assert_eq!(array(&entries, "object_rotation").0, vec![n, 3, 3]);
        let track = &train::export::tracks(&dir, sequence, &data, &models, &objects).unwrap()[0];
        let name = file.file_name().unwrap().to_string_lossy().into_owned();
        let golden = pipeline::formats::npz::read(
            &std::fs::read(golden_dir.join(&name))
                .unwrap_or_else(|e| panic!("{name}: {e} (scripts/export_smplx_golden.py makes it)")),
        )
        .unwrap();
        for side in ["left", "right"] {
            for key in ["global_orient", "hand_pose", "betas", "transl"] {
                let k = format!("{side}_{key}");
                let (mine, theirs) = (array(&entries, &k).1, array(&golden, &k).1);
                assert_eq!(mine.len(), theirs.len(), "{name} {k}");
                for (a, b) in mine.iter().zip(&theirs) {
                    // NaN exactly where the golden has NaN (absent frames), equal elsewhere
                    assert!(
                        a.is_nan() == b.is_nan() && (a.is_nan() || (a - b).abs() < 1e-12),
                        "{name} {k}: {a} against the golden's {b}: the exporter drifted"
                    );
                }
            }
        }
        for (s, side) in ["left", "right"].iter().enumerate() {
            let (shape, smplx) = array(&golden, &format!("{side}_vertices"));
            assert_eq!(shape, vec![n, 778, 3]);
            let mut worst: f64 = 0.0;
            for f in 0..n {
                let golden_frame = &smplx[f * 778 * 3..(f + 1) * 778 * 3];
                let Some(ours) = &track.hands[s].vertices[f] else {
                    assert!(
                        golden_frame.iter().all(|x| x.is_nan()),
                        "{name} {side} frame {f}: absent, NaN in the golden"
                    );
                    continue;
                };
                for (v, p) in ours.iter().enumerate() {
                    for k in 0..3 {
                        let d = (p[k] - golden_frame[v * 3 + k]).abs();
                        assert!(
                            d.is_finite(),
                            "{name} {side} frame {f} vertex {v}: {} against smplx's {}",
                            p[k],
                            golden_frame[v * 3 + k]
                        );
                        worst = worst.max(d);
                    }
                }
            }
            println!("{name} {side}: smplx against ours, max {worst:.2e} m");
            assert!(worst < 1e-6, "{name} {side}: smplx's vertices differ from ours by {worst} m");
        }
    }
    // an unknown sequence is refused with near matches
    let e = train::export::export(&dir, &data, &options(train::export::Format::Npz, &["nope"]), &out, &mut |_| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("no sequence \"nope\"") && e.contains("near matches"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The glb read back by the `gltf` crate: a mesh a hand with one morph target a frame whose
/// positions (base + target f) are the hands of frame f, weights switching them frame by
/// frame, the object's base node animated with the object's pose and its hinged part a child;
/// the ply files by the mesh reader, hands and object where the track has them.
#[test]
fn the_glb_and_ply_files_read_back_as_the_tracks() {
    let data = PrepData::open(&common::prepared()).unwrap();
    let inputs = clips(&data);
    let dir = temp("glb");
    let manifest = truth_folder(&data, &inputs, &dir);
    let models = train::run::hand_model_of(&data, &Default::default()).unwrap();
    let objects = train::data::objects::read_objects(&data.dir).unwrap();
    let out = dir.join("export");
    let glbs =
        train::export::export(&dir, &data, &options(train::export::Format::Gltf, &[]), &out, &mut |_| {}).unwrap();
    let plys =
        train::export::export(&dir, &data, &options(train::export::Format::Ply, &[]), &out, &mut |_| {}).unwrap();
    assert_eq!(plys.len(), manifest.sequences.iter().map(|s| s.frames).sum::<usize>());
    for (sequence, file) in manifest.sequences.iter().zip(&glbs) {
        let track = &train::export::tracks(&dir, sequence, &data, &models, &objects).unwrap()[0];
        let n = sequence.frames;
        let bytes = std::fs::read(file).unwrap();
        let gltf = gltf::Gltf::from_slice(&bytes).unwrap();
        let blob = gltf.blob.clone().expect("a BIN chunk");
        let buffers = [blob.as_slice()];
        let animations: Vec<_> = gltf.animations().collect();
        assert_eq!(animations.len(), 1);
        let channels: Vec<_> = animations[0].channels().collect();
        for (s, name) in ["left_hand", "right_hand"].iter().enumerate() {
            let node = gltf.nodes().find(|x| x.name() == Some(name));
            if track.hands[s].vertices.iter().all(Option::is_none) {
                assert!(node.is_none());
                continue;
            }
            let node = node.unwrap();
            let mesh = node.mesh().unwrap();
            let primitive = mesh.primitives().next().unwrap();
            let reader = primitive.reader(|b| Some(buffers[b.index()]));
            let base: Vec<[f32; 3]> = reader.read_positions().unwrap().collect();
            let targets: Vec<Vec<[f32; 3]>> =
                reader.read_morph_targets().map(|(p, _, _)| p.unwrap().collect()).collect();
            assert_eq!((base.len(), targets.len()), (778, n), "{name}: 778 vertices, a target a frame");
            for (f, target) in targets.iter().enumerate() {
                let Some(v) = &track.hands[s].vertices[f] else { continue };
                for (k, p) in v.iter().enumerate() {
                    for a in 0..3 {
                        let got = f64::from(base[k][a] + target[k][a]);
                        assert!((got - p[a]).abs() < 1e-5, "{name} frame {f} vertex {k}: {got} vs {}", p[a]);
                    }
                }
            }
            // weights: at frame f's time, target f alone at 1
            let weights = channels
                .iter()
                .find(|c| {
                    c.target().node().index() == node.index()
                        && c.target().property() == gltf::animation::Property::MorphTargetWeights
                })
                .unwrap();
            assert_eq!(weights.sampler().interpolation(), gltf::animation::Interpolation::Step);
            let r = weights.reader(|b| Some(buffers[b.index()]));
            let times: Vec<f32> = r.read_inputs().unwrap().collect();
            let gltf::animation::util::ReadOutputs::MorphTargetWeights(w) = r.read_outputs().unwrap() else { panic!() };
            let w: Vec<f32> = w.into_f32().collect();
            assert_eq!((times.len(), w.len()), (n, n * n));
            assert!((times[1] as f64 - 1.0 / sequence.fps).abs() < 1e-6);
            for f in 0..n {
                for t in 0..n {
                    assert_eq!(w[f * n + t], f32::from(u8::from(f == t)));
                }
            }
        }
        // the object: base node translation per frame is the object's
        let base = gltf.nodes().find(|x| x.name() == Some(sequence.object.as_str())).unwrap();
        let translation = channels
            .iter()
            .find(|c| {
                c.target().node().index() == base.index()
                    && c.target().property() == gltf::animation::Property::Translation
            })
            .unwrap();
        let gltf::animation::util::ReadOutputs::Translations(t) =
            translation.reader(|b| Some(buffers[b.index()])).read_outputs().unwrap()
        else {
            panic!()
        };
        for (f, t) in t.enumerate() {
            for (a, x) in t.iter().enumerate() {
                assert!((f64::from(*x) - track.translation[f][a]).abs() < 1e-6);
            }
        }
        let hinged = matches!(track.object.articulation, pipeline::datasets::Articulation::Revolute { .. });
        assert_eq!(base.children().count(), usize::from(hinged), "{}: the hinged part is a child", sequence.id);
        // the object's vertices through the node transforms at every frame: the base part by
        // the base node's animated pose, the moving part by base · hinge(t) · part
        let read = |node: &gltf::Node, property: gltf::animation::Property| -> Vec<Vec<f32>> {
            let c = channels
                .iter()
                .find(|c| c.target().node().index() == node.index() && c.target().property() == property)
                .unwrap();
            match c.reader(|b| Some(buffers[b.index()])).read_outputs().unwrap() {
                gltf::animation::util::ReadOutputs::Translations(t) => t.map(|v| v.to_vec()).collect(),
                gltf::animation::util::ReadOutputs::Rotations(r) => r.into_f32().map(|v| v.to_vec()).collect(),
                _ => panic!("not a pose"),
            }
        };
        let quat = |q: &[f32]| {
            nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[3], q[0], q[1], q[2]).cast::<f64>())
        };
        let vec3 = |v: &[f32]| Vector3::new(f64::from(v[0]), f64::from(v[1]), f64::from(v[2]));
        let (bt, br) =
            (read(&base, gltf::animation::Property::Translation), read(&base, gltf::animation::Property::Rotation));
        let model = &track.object.model;
        let mut parts: Vec<(gltf::Node, u8, Vec<gltf::Node>)> = vec![(base.clone(), 0, Vec::new())];
        if hinged {
            let hinge = base.children().next().unwrap();
            let part = hinge.children().next().unwrap();
            parts.push((part, 1, vec![hinge]));
        }
        for f in 0..n {
            let world = track.object_vertices(f);
            for (node, p, chain) in &parts {
                let positions: Vec<[f32; 3]> = node
                    .mesh()
                    .unwrap()
                    .primitives()
                    .next()
                    .unwrap()
                    .reader(|b| Some(buffers[b.index()]))
                    .read_positions()
                    .unwrap()
                    .collect();
                let ids: Vec<usize> = (0..model.vertices.len()).filter(|&v| model.part_of_vertex[v] == *p).collect();
                assert_eq!(positions.len(), ids.len());
                for (k, &v) in ids.iter().enumerate().step_by(97) {
                    let mut x = vec3(&positions[k]);
                    if let Some(hinge) = chain.first() {
                        let (gltf_t, _, _) = node.transform().decomposed();
                        x += vec3(&gltf_t);
                        let (ht, _, _) = hinge.transform().decomposed();
                        x = quat(&read(hinge, gltf::animation::Property::Rotation)[f]) * x + vec3(&ht);
                    }
                    let x = quat(&br[f]) * x + vec3(&bt[f]);
                    assert!(
                        (x - Vector3::from(world[v])).norm() < 1e-5,
                        "{} frame {f} part {p} vertex {v}",
                        sequence.id
                    );
                }
            }
        }
        // the ply of frame 0: the present hands and the object
        let stem = track.stem();
        let ply = pipeline::formats::mesh::read_ply(&std::fs::read(out.join(&stem).join("frame_00000.ply")).unwrap())
            .unwrap();
        let hands: Vec<&Vec<[f64; 3]>> = (0..2).filter_map(|s| track.hands[s].vertices[0].as_ref()).collect();
        let object = track.object_vertices(0);
        assert_eq!(ply.vertices.len(), hands.iter().map(|h| h.len()).sum::<usize>() + object.len());
        let all: Vec<[f64; 3]> = hands.into_iter().flatten().copied().chain(object).collect();
        for (p, q) in ply.vertices.iter().zip(&all) {
            assert!((0..3).all(|a| (p[a] - q[a]).abs() < 1e-6));
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}
