//! Prep stages on the embedded ARCTIC sample, against brute force and against the
//! per-frame distances the sample script computed with scipy.

use crate::common;

use common::f64s;
use nalgebra::{Matrix3, Vector3};
use pipeline::formats::{self, mesh};
use pipeline::geometry::kdtree::KdTree;
use pipeline::geometry::sphere::minimum_enclosing_sphere;
use pipeline::hand::{ForwardOptions, HandModels, HandParams, LoadOptions, Orient, Pose, rodrigues};
use pipeline::posing::Rigid;
use pipeline::stages::{bps, clip, labels, object::ObjectModel};
use std::path::PathBuf;

fn data(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data").join(rel)
}

struct Sequence {
    object: ObjectModel,
    /// per frame: (object rotation, translation m, angle)
    poses: Vec<(Matrix3<f64>, Vector3<f64>, f64)>,
    /// per frame, per hand [left, right]: world vertices
    hands: Vec<[Vec<[f64; 3]>; 2]>,
    facts: serde_json::Value,
}

fn box_use() -> Sequence {
    let root = data("sample/arctic_data/data");
    let dir = root.join("meta/object_vtemplates/box");
    let m = mesh::load(&dir.join("mesh.obj")).unwrap();
    let parts: Vec<u8> = serde_json::from_slice(&std::fs::read(dir.join("parts.json")).unwrap()).unwrap();
    // parts.json 0 = the articulated part → our part 1; vertices in metres
    let vertices: Vec<[f64; 3]> = m.vertices.iter().map(|v| v.map(|c| c / 1000.0)).collect();
    let object = ObjectModel::new(
        "box",
        vertices,
        m.faces,
        parts.iter().map(|&p| u8::from(p == 0)).collect(),
        Some([0.0, 0.0, -1.0]),
    );
    let value = formats::load(&root.join("raw_seqs/s01/box_use_01.mano.npy")).unwrap();
    let arr = formats::load(&root.join("raw_seqs/s01/box_use_01.object.npy")).unwrap();
    let arr = arr.at().f64_array("T,7").unwrap();
    let frames = arr.shape[0];
    let poses = (0..frames)
        .map(|k| {
            let r = arr.row(k);
            (rodrigues([r[1], r[2], r[3]]), Vector3::new(r[4], r[5], r[6]) / 1000.0, r[0])
        })
        .collect();
    let models = HandModels::load_dir(&data("hand_model"), &LoadOptions::default()).unwrap();
    let hands = (0..frames)
        .map(|k| {
            ["left", "right"].map(|side| {
                let h = value.at().get(side).unwrap();
                let get = |key: &str| h.get(key).unwrap().as_array_f64().unwrap();
                let (rot, pose, trans, shape) = (get("rot"), get("pose"), get("trans"), get("shape"));
                let model = if side == "left" { &models.left } else { &models.right };
                let params = HandParams {
                    betas: shape.data.clone(),
                    global_orient: Orient::AxisAngle(rot.row(k).try_into().unwrap()),
                    hand_pose: Pose::AxisAngle(pose.row(k).to_vec()),
                    transl: trans.row(k).try_into().unwrap(),
                };
                model.forward(&params, &ForwardOptions::default()).unwrap().vertices
            })
        })
        .collect();
    let facts: serde_json::Value = serde_json::from_slice(&std::fs::read(data("sample_facts.json")).unwrap()).unwrap();
    let facts =
        facts["arctic"].as_array().unwrap().iter().find(|s| s["file"] == "raw_seqs/s01/box_use_01").unwrap().clone();
    Sequence { object, poses, hands, facts }
}

fn parts_at(angle: f64) -> Vec<Rigid> {
    vec![
        Rigid { rotation: Matrix3::identity(), translation: Vector3::zeros() },
        Rigid { rotation: rodrigues([0.0, 0.0, -angle]), translation: Vector3::zeros() },
    ]
}

fn to_object(pose: &(Matrix3<f64>, Vector3<f64>, f64), world: &[[f64; 3]]) -> Vec<[f64; 3]> {
    world.iter().map(|w| (pose.0.transpose() * (Vector3::from(*w) - pose.1)).into()).collect()
}

fn dist(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// Brute-force argmin with ties to the lower index.
fn brute_nearest(points: &[[f64; 3]], q: &[f64; 3]) -> (usize, f64) {
    points
        .iter()
        .enumerate()
        .map(|(k, p)| (k, dist(p, q)))
        .fold((usize::MAX, f64::INFINITY), |b, (k, d)| if d < b.1 { (k, d) } else { b })
}

#[test]
fn clipping_distances_match_the_sample_script() {
    let s = box_use();
    let recorded = [f64s(&s.facts["min_distance"]["left"]), f64s(&s.facts["min_distance"]["right"])];
    let mut per_frame = Vec::new();
    for (k, pose) in s.poses.iter().enumerate() {
        let parts = parts_at(pose.2);
        let mut pair = [0.0; 2];
        for h in 0..2 {
            pair[h] = clip::min_distance(&s.object, &parts, &to_object(pose, &s.hands[k][h]));
            assert!((pair[h] - recorded[h][k]).abs() < 1e-6, "frame {k} hand {h}: {} vs {}", pair[h], recorded[h][k]);
        }
        per_frame.push(pair);
    }
    let range = clip::clip_range(&per_frame, 0.005, 0).unwrap();
    assert_eq!(range.start as u64, s.facts["first_contact"].as_u64().unwrap());
    assert_eq!(range.end as u64 - 1, s.facts["last_contact"].as_u64().unwrap());
}

#[test]
fn bps_deltas_point_to_the_closest_vertex() {
    let s = box_use();
    let basis = bps::Basis::new(512, 0.3, 7);
    assert!(basis.points.iter().all(|p| (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt() <= 0.3));
    assert_eq!(basis, bps::Basis::new(512, 0.3, 7), "seeded");
    let last = s.poses.len() - 1;
    for k in [0, last] {
        let parts = parts_at(s.poses[k].2);
        let frame = bps::frame(&basis, &s.object, &parts);
        let posed = s.object.posed(&parts);
        let sphere = minimum_enclosing_sphere(&posed);
        assert_eq!(frame.center, <[f64; 3]>::from(sphere.center));
        for (q, b) in basis.points.iter().enumerate() {
            let p = [b[0] + frame.center[0], b[1] + frame.center[1], b[2] + frame.center[2]];
            let (i, _) = brute_nearest(&posed, &p);
            assert_eq!(frame.nearest[q] as usize, i, "basis point {q}");
            for c in 0..3 {
                assert!((frame.deltas[q][c] - (posed[i][c] - p[c])).abs() < 1e-12);
            }
        }
    }
    // the lid opened: articulated frames differ
    let (a, b) =
        (bps::frame(&basis, &s.object, &parts_at(0.0)), bps::frame(&basis, &s.object, &parts_at(s.poses[last].2)));
    assert_ne!(a.deltas, b.deltas);
}

#[test]
fn labels_match_brute_force() {
    let s = box_use();
    let k = s.facts["first_contact"].as_u64().unwrap() as usize + 10;
    let parts = parts_at(s.poses[k].2);
    let basis = bps::Basis::new(512, 0.3, 7);
    let frame = bps::frame(&basis, &s.object, &parts);
    // a stand-in embedding: positions on the template scaled (any fixed E works here)
    let models = HandModels::load_dir(&data("hand_model"), &LoadOptions::default()).unwrap();
    let values: Vec<f64> = models.right.v_template.iter().flat_map(|v| v.map(|c| c * 50.0)).collect();
    let emb = labels::embedding_distances(&values, 778, 3);
    let sigma = 0.01;
    let mut touched = 0;
    for h in 0..2 {
        let hand = to_object(&s.poses[k], &s.hands[k][h]);
        let l = labels::hand_labels(&frame.object_points, &hand, &emb, sigma);
        // as prep runs it: the tree of a frame 12 earlier refitted, the previous answer as hint
        let mut tree = KdTree::new(&to_object(&s.poses[k - 12], &s.hands[k - 12][h]));
        tree.refit(&hand);
        let earlier =
            labels::hand_labels(&frame.object_points, &to_object(&s.poses[k - 1], &s.hands[k - 1][h]), &emb, sigma);
        let hinted = labels::hand_labels_with_hint(
            &frame.object_points,
            &hand,
            &tree,
            &emb,
            sigma,
            Some(&earlier.nearest_vertex),
        );
        assert_eq!(hinted, l, "refitted tree with a hint, hand {h}");
        for (q, o) in frame.object_points.iter().enumerate() {
            let (i, d) = brute_nearest(&hand, o);
            assert_eq!(l.nearest_vertex[q] as usize, i);
            assert!((f64::from(l.distance[q]) - d).abs() < 1e-7);
            let c = (-d * d / (2.0 * sigma * sigma)).exp();
            assert!((f64::from(l.contact[q]) - c).abs() < 1e-6);
        }
        let touching: Vec<usize> = (0..512).filter(|&j| l.contact[j] > 0.5).collect();
        touched += touching.len();
        for i in 0..778 {
            if touching.is_empty() {
                assert_eq!(l.correspondence_weight[i], 0.0);
                continue;
            }
            let best = touching
                .iter()
                .copied()
                .min_by(|&a, &b| {
                    // nearest in the embedding, then the largest contact, then the lowest index
                    emb[i * 778 + l.nearest_vertex[a] as usize]
                        .total_cmp(&emb[i * 778 + l.nearest_vertex[b] as usize])
                        .then(l.contact[b].total_cmp(&l.contact[a]))
                        .then(a.cmp(&b))
                })
                .unwrap();
            assert_eq!(l.correspondence[i] as usize, best);
            let w = (-f64::from(emb[i * 778 + l.nearest_vertex[best] as usize])).exp() * f64::from(l.contact[best]);
            assert!((f64::from(l.correspondence_weight[i]) - w).abs() < 1e-6);
        }
    }
    assert!(touched > 0, "frame {k} should be in contact");
    // P2D inverts the probability
    for d in [0.0, 0.001, 0.01, 0.03] {
        assert!((labels::probability_to_distance(labels::contact_probability(d, sigma), sigma) - d).abs() < 1e-9);
    }
}
