//! The embedded sample (data/): every file loads with our readers, and our MANO forward
//! and object posing reproduce the positions data/make_sample.py computed with numpy.

use crate::common;

use common::{assert_close, data, f64s, sample_facts as facts, sample_hands as hands};
use nalgebra::Vector3;
use pipeline::formats::{self, mesh, npy, torch, trimesh};
use pipeline::hand::{ForwardOptions, HandModels, HandParams, MANO_PARENTS, ManoModel, Orient, Pose};
use pipeline::posing;
use serde_json::Value as Json;
use std::collections::{HashMap, HashSet};

const TOLERANCE: f64 = 1e-5; // metres, as the issue asks (observed agreement is ~1e-7)

fn model_for<'a>(hands: &'a HandModels, side: &str) -> &'a ManoModel {
    if side == "left" { &hands.left } else { &hands.right }
}

fn v3(v: &[f64]) -> [f64; 3] {
    [v[0], v[1], v[2]]
}

fn check_vertices(got: &[[f64; 3]], want: &Json, what: &str) {
    for (id, position) in want.as_object().unwrap() {
        let i: usize = id.parse().unwrap();
        assert_close(&got[i], &f64s(position), TOLERANCE, &format!("{what} vertex {i}"));
    }
}

#[test]
fn stand_in_hand_is_a_closed_oriented_surface_open_at_the_wrist() {
    let hands = hands();
    let facts = facts();
    for model in [&hands.left, &hands.right] {
        assert_eq!(model.num_vertices(), 778);
        assert_eq!(model.parents, MANO_PARENTS);
        // each directed edge once; each undirected edge in two faces except the wrist rim
        let mut directed = HashSet::new();
        for f in &model.faces {
            for k in 0..3 {
                assert!(
                    directed.insert((f[k], f[(k + 1) % 3])),
                    "edge used twice in one direction: inconsistent orientation"
                );
            }
        }
        let boundary: Vec<(u32, u32)> =
            directed.iter().copied().filter(|&(a, b)| !directed.contains(&(b, a))).collect();
        let rim: HashSet<u32> =
            facts["hand_model"]["wrist_ring"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as u32).collect();
        let on_boundary: HashSet<u32> = boundary.iter().map(|e| e.0).collect();
        assert_eq!(on_boundary, rim, "the only open edges are the wrist opening");
        assert_eq!(boundary.len(), rim.len(), "the wrist opening is one simple loop");
        // connected: union-find over edges
        let mut parent: Vec<usize> = (0..778).collect();
        fn find(p: &mut [usize], x: usize) -> usize {
            let mut r = x;
            while p[r] != r {
                r = p[r];
            }
            p[x] = r;
            r
        }
        for f in &model.faces {
            for k in 0..3 {
                let (a, b) = (find(&mut parent, f[k] as usize), find(&mut parent, f[(k + 1) % 3] as usize));
                parent[a] = b;
            }
        }
        let roots: HashSet<usize> = (0..778).map(|i| find(&mut parent, i)).collect();
        assert_eq!(roots.len(), 1, "one connected surface");
        // outward: closing the wrist with a fan to its centroid gives a positive volume
        let v = &model.v_template;
        let centre = rim.iter().fold(Vector3::zeros(), |acc, &i| acc + Vector3::from(v[i as usize])) / rim.len() as f64;
        let mut volume = 0.0;
        let tri = |a: Vector3<f64>, b: Vector3<f64>, c: Vector3<f64>| a.dot(&b.cross(&c)) / 6.0;
        for f in &model.faces {
            volume += tri(v[f[0] as usize].into(), v[f[1] as usize].into(), v[f[2] as usize].into());
        }
        for &(a, b) in &boundary {
            volume += tri(Vector3::from(v[b as usize]), Vector3::from(v[a as usize]), centre);
        }
        assert!(volume > 1e-4, "outward normals (volume {volume} m³)");
        // PCA rows orthonormal, non-trivial shape and pose blend shapes
        for i in 0..45 {
            for j in 0..45 {
                let d: f64 =
                    (0..45).map(|k| model.hands_components[i * 45 + k] * model.hands_components[j * 45 + k]).sum();
                assert!((d - f64::from(u8::from(i == j))).abs() < 1e-9);
            }
        }
        assert!(model.shapedirs.iter().any(|&x| x != 0.0) && model.posedirs.iter().any(|&x| x != 0.0));
        assert!(model.hands_mean.iter().any(|&x| x != 0.0));
    }
}

#[test]
fn flexing_every_finger_joint_60_degrees_closes_the_hand() {
    let hands = hands();
    let facts = facts();
    let palm_ids: Vec<usize> = facts["hand_model"]["palm_front_vertices"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as usize)
        .collect();
    let chain_of = |j: usize| {
        [
            "index", "index", "index", "middle", "middle", "middle", "pinky", "pinky", "pinky", "ring", "ring", "ring",
            "thumb", "thumb", "thumb",
        ][j]
    };
    for side in ["left", "right"] {
        let model = model_for(&hands, side);
        let axes = &facts["hand_model"]["flexion_axes"][side];
        let mut pose = Vec::new();
        for j in 0..15 {
            let axis = f64s(&axes[chain_of(j)]);
            pose.extend(axis.iter().map(|a| a * 60f64.to_radians()));
        }
        let options = ForwardOptions { flat_hand_mean: true, ..ForwardOptions::default() };
        let rest = model.forward(&HandParams::zero(), &options).unwrap();
        let flexed =
            model.forward(&HandParams { hand_pose: Pose::AxisAngle(pose), ..HandParams::zero() }, &options).unwrap();
        let palm = palm_ids.iter().fold(Vector3::zeros(), |acc, &i| acc + Vector3::from(rest.vertices[i]))
            / palm_ids.len() as f64;
        for tip in 16..21 {
            let before = (Vector3::from(rest.joints[tip]) - palm).norm();
            let after = (Vector3::from(flexed.joints[tip]) - palm).norm();
            assert!(after < 0.75 * before, "{side} fingertip {tip}: {before:.3} m → {after:.3} m");
        }
    }
}

#[test]
fn arctic_sample_matches_the_recorded_positions() {
    let hands = hands();
    let facts = facts();
    let root = data("sample/arctic_data/data");
    let mut objects = HashMap::new();
    for seq in facts["arctic"].as_array().unwrap() {
        let name = seq["object"].as_str().unwrap();
        let (template, articulated) = objects.entry(name.to_owned()).or_insert_with(|| {
            let dir = root.join("meta/object_vtemplates").join(name);
            let m = mesh::load(&dir.join("mesh.obj")).unwrap();
            let parts: Vec<u8> = serde_json::from_slice(&std::fs::read(dir.join("parts.json")).unwrap()).unwrap();
            assert_eq!(parts.len(), m.vertices.len());
            (m.vertices, parts.iter().map(|&p| p == 0).collect::<Vec<bool>>())
        });
        assert_eq!(template.len(), seq["object_vertices"].as_u64().unwrap() as usize);
        let file = seq["file"].as_str().unwrap();
        let value = formats::load(&root.join(format!("{file}.mano.npy"))).unwrap();
        let object = npy::read(&std::fs::read(root.join(format!("{file}.object.npy"))).unwrap()).unwrap();
        let frames = seq["frames"].as_u64().unwrap() as usize;
        assert_eq!(object.shape, [frames, 7]);
        let object = formats::Value::Array(object);
        let object = object.at().f64_array("T,7").unwrap();
        for (frame, want) in seq["check"].as_object().unwrap() {
            let k: usize = frame.parse().unwrap();
            for side in ["left", "right"] {
                let hand = value.at().get(side).unwrap();
                let rot = hand.get("rot").unwrap().f64_array("T,3").unwrap();
                let pose = hand.get("pose").unwrap().f64_array("T,45").unwrap();
                let trans = hand.get("trans").unwrap().f64_array("T,3").unwrap();
                let shape = hand.get("shape").unwrap().as_array_f64().unwrap();
                assert_eq!(rot.shape[0], frames);
                let betas = if shape.shape.len() == 1 { shape.data.clone() } else { shape.row(k).to_vec() };
                let params = HandParams {
                    betas,
                    global_orient: Orient::AxisAngle(v3(rot.row(k))),
                    hand_pose: Pose::AxisAngle(pose.row(k).to_vec()),
                    transl: v3(trans.row(k)),
                };
                // ARCTIC poses are relative to hands_mean
                let out = model_for(&hands, side).forward(&params, &ForwardOptions::default()).unwrap();
                check_vertices(&out.vertices, &want[side]["vertices"], &format!("{file} frame {k} {side}"));
            }
            let row: [f64; 7] = object.row(k).try_into().unwrap();
            let posed = posing::arctic_object(template, articulated, &row);
            check_vertices(&posed, &want["object"], &format!("{file} frame {k} object"));
        }
    }
}

#[test]
fn grab_sample_matches_the_recorded_positions() {
    let hands = hands();
    let facts = facts();
    let root = data("sample/grab");
    for seq in facts["grab"].as_array().unwrap() {
        let file = seq["file"].as_str().unwrap();
        let value = formats::load(&root.join(file)).unwrap();
        let at = value.at();
        let frames = seq["frames"].as_u64().unwrap() as usize;
        assert_eq!(at.get("n_frames").unwrap().as_i64().unwrap() as usize, frames);
        assert_eq!(at.get("framerate").unwrap().as_f64().unwrap(), 120.0);
        assert_eq!(at.get("obj_name").unwrap().as_str().unwrap(), seq["object"].as_str().unwrap());
        assert_eq!(at.get("sbj_id").unwrap().as_str().unwrap(), seq["subject"].as_str().unwrap());
        let n_comps = at.get("n_comps").unwrap().as_i64().unwrap() as usize;
        let object = at.get("object").unwrap();
        let mesh_path = object.get("object_mesh").unwrap().as_str().unwrap();
        let object_mesh = mesh::load(&root.join(mesh_path)).unwrap();
        assert_eq!(object_mesh.vertices.len(), seq["object_vertices"].as_u64().unwrap() as usize);
        let orient = object.get("params").unwrap().get("global_orient").unwrap().f64_array("T,3").unwrap();
        let transl = object.get("params").unwrap().get("transl").unwrap().f64_array("T,3").unwrap();
        let contact = at.get("contact").unwrap().get("object").unwrap().as_array_i64().unwrap();
        assert_eq!(contact.shape, [frames, object_mesh.vertices.len()]);
        for (frame, want) in seq["check"].as_object().unwrap() {
            let k: usize = frame.parse().unwrap();
            for (key, side) in [("rhand", "right"), ("lhand", "left")] {
                let hand = at.get(key).unwrap();
                let params = hand.get("params").unwrap();
                let fullpose = params.get("fullpose").unwrap().f64_array("T,45").unwrap();
                let pca = params.get("hand_pose").unwrap().f64_array(&format!("T,{n_comps}")).unwrap();
                let vtemp_path = root.join(hand.get("vtemp").unwrap().as_str().unwrap());
                let vtemp = mesh::load(&vtemp_path).unwrap();
                let mut model = model_for(&hands, side).clone();
                // where the subject's betas ship beside the template, they shape the
                // standard template into it
                let betas_path = vtemp_path
                    .with_file_name(format!("{}_betas.npy", vtemp_path.file_stem().unwrap().to_str().unwrap()));
                assert_eq!(betas_path.exists(), seq["betas_file"].as_bool().unwrap());
                if betas_path.exists() {
                    let betas = formats::load(&betas_path).unwrap().at().f64_array("10").unwrap().data;
                    let shaped = model.blend_shapes(&betas).unwrap();
                    for (a, b) in shaped.iter().zip(&vtemp.vertices) {
                        assert_close(a, b, 1e-6, "vtemp = template + shapedirs · betas");
                    }
                }
                model.v_template = vtemp.vertices;
                // PCA coefficients decode to fullpose (GRAB's MANO: flat_hand_mean = true)
                let decoded = model.decode_pca(pca.row(k)).unwrap();
                assert_close(&decoded, fullpose.row(k), 1e-5, "PCA vs fullpose");
                let go = params.get("global_orient").unwrap().f64_array("T,3").unwrap();
                let tr = params.get("transl").unwrap().f64_array("T,3").unwrap();
                let hp = HandParams {
                    betas: Vec::new(),
                    global_orient: Orient::AxisAngle(v3(go.row(k))),
                    hand_pose: Pose::AxisAngle(fullpose.row(k).to_vec()),
                    transl: v3(tr.row(k)),
                };
                let out =
                    model.forward(&hp, &ForwardOptions { flat_hand_mean: true, ..ForwardOptions::default() }).unwrap();
                check_vertices(&out.vertices, &want[side]["vertices"], &format!("{file} frame {k} {side}"));
            }
            let pose = posing::grab_object(v3(orient.row(k)), v3(transl.row(k)));
            check_vertices(
                &pose.apply_all(&object_mesh.vertices),
                &want["object"],
                &format!("{file} frame {k} object"),
            );
        }
    }
}

#[test]
fn hoi4d_sample_matches_the_recorded_positions() {
    let hands = hands();
    let facts = facts();
    let path = data("sample/hoi4d/pliers_meta.torch");
    let bytes = std::fs::read(&path).unwrap();
    // trimesh objects are refused unless asked for
    assert!(torch::read(&bytes).unwrap_err().to_string().contains("trimesh.base.Trimesh"));
    let value = torch::read_with(&bytes, &trimesh::pickle_options()).unwrap();
    let tests: Vec<String> = std::fs::read_to_string(data("sample/hoi4d/list/pliers_list_test.txt"))
        .unwrap()
        .lines()
        .map(str::to_owned)
        .collect();
    for seq in facts["hoi4d"].as_array().unwrap() {
        let video = seq["video"].as_str().unwrap();
        assert_eq!(tests.iter().any(|t| t == video), seq["instance"] == "N07", "{video} split list");
        let d = value.at().get(video).unwrap().get("data").unwrap();
        let frames = d.get("length").unwrap().as_i64().unwrap() as usize;
        assert_eq!(frames as u64, seq["frames"].as_u64().unwrap());
        let theta = d.get("hand_theta").unwrap().f64_array("T,48").unwrap();
        let wrist = d.get("hand_trans").unwrap().f64_array("T,3").unwrap();
        let betas = d.get("beta_mano").unwrap().f64_array("10").unwrap().data;
        assert!(d.opt_some("global_rot").is_none());
        let model = &hands.right;
        let j0 = model.rest_joints(&betas).unwrap()[0];
        for (frame, want) in seq["check"].as_object().unwrap() {
            let k: usize = frame.parse().unwrap();
            let t = theta.row(k);
            let transl: Vec<f64> = wrist.row(k).iter().zip(j0).map(|(w, j)| w - j).collect();
            let hp = HandParams {
                betas: betas.clone(),
                global_orient: Orient::AxisAngle(v3(&t[..3])),
                hand_pose: Pose::AxisAngle(t[3..].to_vec()),
                transl: v3(&transl),
            };
            let out =
                model.forward(&hp, &ForwardOptions { flat_hand_mean: true, ..ForwardOptions::default() }).unwrap();
            check_vertices(&out.vertices, &want["right"]["vertices"], &format!("{video} frame {k}"));
            // hand_trans is the wrist joint: the posed J0 lands on it
            assert_close(&out.joints[0], wrist.row(k), 1e-6, "wrist");
            // both parts: world = R v + t, vertices in archive order (part 0 then part 1)
            let mut world = Vec::new();
            for part in [0, 1] {
                let p = d.get("obj").unwrap().get_int_key(part).unwrap();
                let m = trimesh::mesh(&p.get("obj_mesh").unwrap()).unwrap();
                assert_eq!(m.vertices.len() as u64, seq["part_vertices"][part as usize].as_u64().unwrap());
                let r = p.get("obj_rot").unwrap().f64_array("T,3,3").unwrap();
                let tr = p.get("obj_trans").unwrap().f64_array("T,3").unwrap();
                let rot = nalgebra::Matrix3::from_row_slice(&r.data[k * 9..k * 9 + 9]);
                let rigid = posing::Rigid { rotation: rot, translation: Vector3::from(v3(tr.row(k))) };
                world.extend(rigid.apply_all(&m.vertices));
            }
            check_vertices(&world, &want["object"], &format!("{video} frame {k} object"));
        }
    }
}

/// Prep's clipping rule (`stages::clip`, METHOD.md §2) on the sample script's own distances
/// (scipy's cKDTree, hand vertices to object vertices, per frame and hand) gives the contact
/// range the script found, for every sequence of the three datasets; each sequence has
/// silent frames at both ends, so a clip that kept everything would fail. (The end-to-end
/// clip of a prep run is checked against the same facts in the root package's
/// `tests/it/prep.rs`.)
#[test]
fn prep_clips_every_sample_sequence_to_the_contact_the_script_found() {
    use pipeline::stages::clip::clip_range;
    let facts = facts();
    let mut checked = 0;
    for dataset in ["arctic", "grab", "hoi4d"] {
        for seq in facts[dataset].as_array().unwrap() {
            let frames = seq["frames"].as_u64().unwrap() as usize;
            let (first, last) =
                (seq["first_contact"].as_u64().unwrap() as usize, seq["last_contact"].as_u64().unwrap() as usize);
            assert!(
                first > 0 && last + 1 < frames,
                "{dataset}: contact {first}..={last} of {frames} leaves no silent end"
            );
            let side = |name: &str| -> Vec<f64> {
                seq["min_distance"].get(name).map_or_else(|| vec![f64::INFINITY; frames], f64s)
            };
            let (left, right) = (side("left"), side("right"));
            assert_eq!((left.len(), right.len()), (frames, frames), "{dataset}");
            let distances: Vec<[f64; 2]> = left.iter().zip(&right).map(|(&l, &r)| [l, r]).collect();
            assert_eq!(clip_range(&distances, 0.005, 0), Some(first..last + 1), "{dataset} {}", seq["object"]);
            assert_eq!(clip_range(&distances, 0.005, 2), Some(first - 2..(last + 3).min(frames)), "{dataset} margin");
            let in_contact = distances.iter().filter(|d| d[0] < 0.005 || d[1] < 0.005).count();
            assert_eq!(in_contact as u64, seq["contact_frames"].as_u64().unwrap(), "{dataset}");
            checked += 1;
        }
    }
    assert_eq!(checked, 9);
}
