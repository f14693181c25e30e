//! The metrics on constructed cases whose answers are known by hand (METHOD.md §7), the
//! wrist closing on the hand model, and eval of the ground truth against itself.

use crate::common;

use pipeline::datasets::Articulation;
use pipeline::stages::object::ObjectModel;
use std::path::PathBuf;
use train::data::objects::Object;
use train::eval::solid::{Closure, Solid, shared_voxels};
use train::eval::{EvalOptions, FrameHands, ObjectFrame, frame_score};

/// A box [lo, hi] as 8 vertices and 12 outward triangles.
fn cuboid(lo: [f64; 3], hi: [f64; 3]) -> (Vec<[f64; 3]>, Vec<[u32; 3]>) {
    let v: Vec<[f64; 3]> = (0..8)
        .map(|i| {
            [
                if i & 1 == 0 { lo[0] } else { hi[0] },
                if i & 2 == 0 { lo[1] } else { hi[1] },
                if i & 4 == 0 { lo[2] } else { hi[2] },
            ]
        })
        .collect();
    let f = vec![
        [0, 2, 1],
        [1, 2, 3], // z = lo
        [4, 5, 6],
        [5, 7, 6], // z = hi
        [0, 1, 4],
        [1, 5, 4], // y = lo
        [2, 6, 3],
        [3, 6, 7], // y = hi
        [0, 4, 2],
        [2, 4, 6], // x = lo
        [1, 3, 5],
        [3, 7, 5], // x = hi
    ];
    (v, f)
}

fn solid(lo: [f64; 3], hi: [f64; 3]) -> Solid {
    let (v, f) = cuboid(lo, hi);
    Solid::new(v, f, 0.005)
}

fn edges_have_two_faces(faces: &[[u32; 3]]) -> bool {
    let mut count = std::collections::HashMap::new();
    for f in faces {
        for k in 0..3 {
            let (a, b) = (f[k].min(f[(k + 1) % 3]), f[k].max(f[(k + 1) % 3]));
            *count.entry((a, b)).or_insert(0) += 1;
        }
    }
    count.values().all(|&c| c == 2)
}

#[test]
fn pen_of_two_overlapping_boxes_is_their_shared_volume_within_one_voxel_layer() {
    let h = 0.005;
    // off the grid on purpose: the shared box is 2.13 × 3.07 × 1.91 cm
    let a = solid([0.0013, 0.0021, 0.0007], [0.0413, 0.0421, 0.0407]);
    let b = solid([0.0200, 0.0114, 0.0216], [0.0600, 0.0614, 0.0616]);
    let (dx, dy, dz) = (0.0413 - 0.0200, 0.0421 - 0.0114, 0.0407 - 0.0216);
    let exact = dx * dy * dz;
    let measured = shared_voxels(&[&a], &[&b], h) as f64 * h * h * h;
    let layer = 2.0 * (dx * dy + dy * dz + dx * dz) * h; // one voxel layer over the shared box's surface
    assert!((measured - exact).abs() <= layer, "measured {measured:e} m³, exact {exact:e}, layer {layer:e}");
    assert!(measured > 0.0);
    // a box inside the other, on the grid's own planes: exact
    let inner = solid([0.010, 0.010, 0.010], [0.030, 0.025, 0.020]);
    let got = shared_voxels(&[&a], &[&inner], h);
    assert_eq!(got, 4 * 3 * 2, "2 × 1.5 × 1 cm is 24 voxels of 5 mm");
    // apart: 0
    let far = solid([0.1, 0.1, 0.1], [0.14, 0.14, 0.14]);
    assert_eq!(shared_voxels(&[&a], &[&far], h), 0);
    // touching faces share no volume
    let beside = solid([0.0413, 0.0021, 0.0007], [0.0813, 0.0421, 0.0407]);
    assert_eq!(shared_voxels(&[&a], &[&beside], h), 0);
}

#[test]
fn inside_tests_and_surface_distances_of_a_box() {
    let a = solid([0.0, 0.0, 0.0], [0.04, 0.04, 0.04]);
    assert!(a.contains(&[0.02, 0.02, 0.02]));
    assert!(a.contains(&[0.001, 0.039, 0.02]));
    assert!(!a.contains(&[0.05, 0.02, 0.02]));
    assert!(!a.contains(&[0.02, 0.02, -0.001]));
    assert!((a.surface_distance(&[0.02, 0.02, 0.02]) - 0.02).abs() < 1e-12);
    assert!((a.surface_distance(&[0.01, 0.03, 0.035]) - 0.005).abs() < 1e-12);
    assert!((a.surface_distance(&[0.05, 0.02, 0.02]) - 0.01).abs() < 1e-12);
    // a corner region: distance to the corner point
    assert!((a.surface_distance(&[0.043, 0.044, 0.04]) - 0.005).abs() < 1e-12);
}

/// `within(p, d)` is `surface_distance(p) ≤ d` (the brute force over every triangle), on the
/// stand-in hand's mesh and a box, for points around and inside them and several distances,
/// those beyond the bins' reach among them.
#[test]
fn the_binned_surface_test_agrees_with_the_brute_force_distance() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/hand_model");
    let models = pipeline::hand::HandModels::load_dir(&dir, &pipeline::hand::LoadOptions::default()).unwrap();
    let hand = Solid::new(models.right.v_template.clone(), models.right.faces.clone(), 0.005);
    let boxed = solid([0.0, 0.0, 0.0], [0.04, 0.04, 0.04]);
    let mut state = 12345u64;
    let mut next = || {
        state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    let (mut near, mut far) = (0, 0);
    for (mesh, lower, upper) in [(&hand, hand.lower, hand.upper), (&boxed, boxed.lower, boxed.upper)] {
        for _ in 0..3000 {
            let p: [f64; 3] = std::array::from_fn(|a| lower[a] - 0.02 + (upper[a] - lower[a] + 0.04) * next());
            let exact = mesh.surface_distance(&p);
            for d in [0.0005, 0.002, 0.005, 0.012] {
                assert_eq!(mesh.within(&p, d), exact <= d, "{p:?}: distance {exact}, d {d}");
                if exact <= d { near += 1 } else { far += 1 }
            }
        }
    }
    assert!(near > 1000 && far > 1000, "both outcomes tested: {near} near, {far} far");
}

#[test]
fn the_closed_wrist_makes_the_hand_a_closed_surface() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/hand_model");
    let models = pipeline::hand::HandModels::load_dir(&dir, &pipeline::hand::LoadOptions::default()).unwrap();
    for model in [&models.left, &models.right] {
        assert!(!edges_have_two_faces(&model.faces), "the model's wrist is open");
        let closure = Closure::new(model.v_template.len(), &model.faces).unwrap();
        assert_eq!(closure.loops.len(), 1, "one boundary loop: the wrist");
        assert!(edges_have_two_faces(&closure.faces), "closed: every edge has two faces");
        // consistently oriented: every directed edge once
        let mut directed = std::collections::HashSet::new();
        for f in &closure.faces {
            for k in 0..3 {
                assert!(directed.insert((f[k], f[(k + 1) % 3])), "directed edge used twice");
            }
        }
        // the closed template encloses a positive volume (divergence theorem, outward normals)
        let v = closure.close(&model.v_template);
        let volume: f64 = closure
            .faces
            .iter()
            .map(|f| {
                let [a, b, c] = f.map(|i| v[i as usize]);
                (a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
                    + a[2] * (b[0] * c[1] - b[1] * c[0]))
                    / 6.0
            })
            .sum();
        assert!(volume > 1e-5, "a hand-sized volume: {volume:e} m³");
        // and its voxel count agrees with that volume within a voxel layer of its area
        let solid = Solid::new(v.clone(), closure.faces.clone(), 0.005);
        let everything = Solid::new(cuboid([-1.0; 3], [1.0; 3]).0, cuboid([-1.0; 3], [1.0; 3]).1, 0.5);
        let h = 0.002;
        let voxels = shared_voxels(&[&solid], &[&everything], h) as f64 * h * h * h;
        let area: f64 = closure
            .faces
            .iter()
            .map(|f| {
                let [a, b, c] = f.map(|i| v[i as usize]);
                let (u, w) = ([0, 1, 2].map(|k| b[k] - a[k]), [0, 1, 2].map(|k| c[k] - a[k]));
                let n = [u[1] * w[2] - u[2] * w[1], u[2] * w[0] - u[0] * w[2], u[0] * w[1] - u[1] * w[0]];
                0.5 * (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt()
            })
            .sum();
        assert!((voxels - volume).abs() <= area * h, "voxels {voxels:e}, volume {volume:e}");
    }
}

fn box_object() -> Object {
    // a 4 cm cube with vertices every 1 cm on its faces (the distance to it is to its vertices)
    let (mut v, f) = cuboid([0.0; 3], [0.04; 3]);
    for i in 0..=4 {
        for j in 0..=4 {
            let (x, y) = (i as f64 * 0.01, j as f64 * 0.01);
            v.push([x, y, 0.04]);
        }
    }
    let labels = vec![0u8; v.len()];
    Object { model: ObjectModel::new("cube", v, f, labels, None), articulation: Articulation::Rigid }
}

#[test]
fn v_contact_and_v_mpvpe_on_constructed_hands() {
    let object = box_object();
    let frame = ObjectFrame::new(&object, 0.0);
    // two "hands": small closed boxes (no boundary), one resting 3 mm above the top face at
    // a vertex of it, one 5 cm away
    let (near_v, faces) = cuboid([0.0, 0.0, 0.043], [0.01, 0.01, 0.053]);
    let (far_v, _) = cuboid([0.0, 0.0, 0.09], [0.01, 0.01, 0.10]);
    let closures = [Closure::new(8, &faces).unwrap(), Closure::new(8, &faces).unwrap()];
    assert!(closures[0].loops.is_empty());
    let options = EvalOptions::default();
    let sigma = 0.01;
    // both hands expected in contact (max C > 0.8): one is, one is not
    let hands = FrameHands { hands: [Some(&near_v), Some(&far_v)], max_contact: [0.9, 0.95], truth: [None, None] };
    let s = frame_score(&frame, &hands, &closures, sigma, &options);
    assert_eq!((s.contact_pairs, s.contact_hits), (2, 1));
    assert_eq!(s.v_contact(), Some(0.5));
    assert_eq!(s.pen(), Some(0.0), "no overlap");
    assert_eq!(s.v_mpvpe(), None, "no ground truth given");
    // max C at 0.8 or below: not counted
    let hands = FrameHands { hands: [Some(&near_v), Some(&far_v)], max_contact: [0.8, 0.1], truth: [None, None] };
    assert_eq!(frame_score(&frame, &hands, &closures, sigma, &options).contact_pairs, 0);
    // V-MPVPE: the generated hand is the truth moved by 1 cm along x. Vertices of the truth
    // within σ√(−2 ln 0.8) = 6.68 mm of an object vertex count: the four bottom corners of
    // the near box (3 mm above the cube's grid vertices); the top ones are 13 mm away.
    let moved: Vec<[f64; 3]> = near_v.iter().map(|p| [p[0] + 0.01, p[1], p[2]]).collect();
    let hands = FrameHands { hands: [Some(&moved), None], max_contact: [0.0, 0.0], truth: [Some(&near_v), None] };
    let s = frame_score(&frame, &hands, &closures, sigma, &options);
    assert_eq!(s.mpvpe_vertices, 4);
    assert!((s.v_mpvpe().unwrap() - 1.0).abs() < 1e-9, "{:?}", s.v_mpvpe());
    // a coarse mesh: a 10 cm triangle, and a hand whose nearest point is 3 mm above its
    // middle but 2.8 cm or more from each of its corners: in contact (to the surface), and
    // its truth counted in V-MPVPE (3 mm < 6.68 mm); 8 mm above it, neither
    let plate = Object {
        model: ObjectModel::new(
            "plate",
            vec![[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.0, -0.01]],
            vec![[0, 1, 2], [0, 3, 1], [1, 3, 2], [2, 3, 0]],
            vec![0; 4],
            None,
        ),
        articulation: Articulation::Rigid,
    };
    let plate_frame = ObjectFrame::new(&plate, 0.0);
    for (height, counts) in [(0.003, true), (0.008, false)] {
        let (above, _) = cuboid([0.03, 0.03, height], [0.035, 0.035, height + 0.005]);
        let hands = FrameHands { hands: [Some(&above), None], max_contact: [0.9, 0.0], truth: [Some(&above), None] };
        let s = frame_score(&plate_frame, &hands, &closures, sigma, &options);
        assert_eq!(s.contact_hits, u64::from(counts), "{height} m above the plate");
        assert_eq!(s.mpvpe_vertices, if counts { 4 } else { 0 }, "{height} m above the plate: its bottom corners");
    }
    // a hand sunk 1 cm into the cube: Pen = the shared volume, and vertices deeper than 5 mm
    let (sunk, _) = cuboid([0.010, 0.010, 0.020], [0.020, 0.020, 0.030]);
    let hands = FrameHands { hands: [Some(&sunk), None], max_contact: [0.9, 0.0], truth: [None, None] };
    let s = frame_score(&frame, &hands, &closures, sigma, &options);
    assert!((s.pen().unwrap() - 1.0).abs() < 1e-9, "1 cm³ inside, on the grid: {:?}", s.pen());
    assert_eq!((s.contact_pairs, s.contact_hits), (1, 1), "inside counts as contact");
    // corners 10 mm or more from every face: all 8 deeper than 5 mm
    assert_eq!((s.deep_vertices, s.hand_vertices), (8, 8));
}

#[test]
fn the_ground_truth_evaluated_against_itself_has_no_vertex_error_and_its_own_pen() {
    let _device = common::device_lock();
    use train::sample::SequenceInput;
    use train::sample::generated::{self, GeneratedManifest};
    let data = train::data::PrepData::open(&common::prepared()).unwrap();
    let dir = std::env::temp_dir().join(format!("manidext-eval-gt-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join(generated::SHARDS)).unwrap();
    let mut sequences = Vec::new();
    // every test sequence whole, a clip of each (frames 5..15, as `sample --clip` cuts them)
    // and one cut short at its end: eval must find each clip's own frames of the ground truth
    let inputs = data.split("test").unwrap().into_iter().flat_map(|index| {
        let whole = SequenceInput::from_data(&data, index).unwrap();
        let clip = whole.clip(5, 10);
        assert_eq!((clip.id.clone(), clip.frames), (format!("{}@5", whole.id), 10.min(whole.frames.saturating_sub(5))));
        let hand = schemas::tables::frames::HAND;
        let w = whole.columns[hand].0;
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        let own = &whole.floats(hand)[5 * w..(5 + clip.frames) * w];
        assert_eq!(bits(clip.floats(hand)), bits(own), "the clip's own frames (NaN where a hand is absent)");
        let tail = whole.clip(whole.frames.saturating_sub(3), 10);
        [whole, clip, tail]
    });
    for input in inputs {
        sequences.push(common::truth_shard(&input, &dir));
    }
    let manifest = common::generated_manifest(&data, Vec::new(), true);
    // first the whole sequences alone (the clips come after the checks of the whole ones)
    let (clips, wholes): (Vec<_>, Vec<_>) = sequences.into_iter().partition(|s| s.clip.is_some());
    let manifest = GeneratedManifest { sequences: wholes, ..manifest };
    std::fs::write(dir.join(generated::MANIFEST), serde_json::to_vec(&manifest).unwrap()).unwrap();
    let device = train::learn::device::open("flex").unwrap();
    let (_, rows) = train::eval::evaluate(&dir, &data, &device, &EvalOptions::default(), &mut |_, _, _| {}).unwrap();
    let summary = train::eval::summarise(&rows);
    assert!(!summary.is_empty());
    let mut datasets = 0;
    for pair in summary.chunks(2) {
        let [(d1, m1, _, truth), (d2, m2, _, generated)] = pair else { panic!("pairs: {summary:?}") };
        assert_eq!((d1, m1.as_str(), m2.as_str()), (d2, "ground truth", "generated"));
        // the same hands: no vertex error where there are contact vertices, none measured elsewhere
        let want = if generated.mpvpe_vertices > 0 { Some(0.0) } else { None };
        assert_eq!(generated.v_mpvpe(), want, "{d1}");
        assert_eq!(generated.pen(), truth.pen(), "{d1}: Pen of the data's own hands");
        assert_eq!(generated.v_contact(), truth.v_contact());
        assert_eq!(generated.penetration_rate(), truth.penetration_rate());
        assert_eq!(generated.contact_movement(), truth.contact_movement(), "seeded: the same scores");
        assert_eq!(generated.articulation_consistency(), truth.articulation_consistency());
        assert_eq!(generated.contact_movement().is_some(), d1 == "hoi4d", "the physics scores are HOI4D's");
        datasets += 1;
    }
    assert_eq!(datasets, 3, "arctic, grab, hoi4d");
    // the prior AUC of each dataset, computed here: the train split's mean C per (hand,
    // point) over the frames with the hand present, scored against the test split's labels
    // C > 0.5, binned as the histograms bin (1000 bins), by the rank-sum formula
    for (dataset, method, _, score) in &summary {
        let (mut sum, mut count) = (vec![0.0f64; 1024], vec![0.0f64; 1024]);
        let mut scored: Vec<(usize, bool)> = Vec::new();
        for entry in data.sequences.iter().filter(|e| &e.dataset == dataset) {
            let decoded = train::data::decode_sequence(entry, &["contact", "hand_present"]).unwrap();
            let (train::data::Values::F32(c), train::data::Values::Bool(present)) =
                (&decoded.columns["contact"].1, &decoded.columns["hand_present"].1)
            else {
                panic!()
            };
            for (k, &x) in c.iter().enumerate() {
                let (frame, q) = (k / 1024, k % 1024);
                if present[2 * frame + q / 512] {
                    if entry.split == "train" {
                        sum[q] += f64::from(x);
                        count[q] += 1.0;
                    } else if entry.split == "test" {
                        scored.push((q, x > 0.5));
                    }
                }
            }
        }
        let prior: Vec<f64> = sum.iter().zip(&count).map(|(s, n)| s / n.max(1.0)).collect();
        let bin = |p: f64| ((p as f32 as f64).clamp(0.0, 1.0) * 1000.0) as usize;
        let mut ranked: Vec<(usize, bool)> = scored.iter().map(|&(q, l)| (bin(prior[q]).min(999), l)).collect();
        ranked.sort_unstable();
        // midranks over equal bins, then U = Σ positive ranks − P(P+1)/2
        let (mut rank_sum, mut i) = (0.0f64, 0usize);
        while i < ranked.len() {
            let j = (i..ranked.len()).find(|&j| ranked[j].0 != ranked[i].0).unwrap_or(ranked.len());
            let midrank = (i + 1 + j) as f64 / 2.0;
            rank_sum += midrank * ranked[i..j].iter().filter(|r| r.1).count() as f64;
            i = j;
        }
        let p = ranked.iter().filter(|r| r.1).count() as f64;
        let n = ranked.len() as f64 - p;
        let want = (rank_sum - p * (p + 1.0) / 2.0) / (p * n);
        let got = score.prior.auc().unwrap();
        assert!((got - want).abs() < 1e-9, "{dataset} {method}: prior AUC {got} vs {want} computed here");
        // the data's own C against its label C > 0.5: only pairs that share bin 500 tie
        assert!(score.stage1.auc().unwrap() > 0.999, "{dataset} {method}");
    }
    assert!(summary.iter().any(|(_, _, _, s)| s.mpvpe_vertices > 0), "some vertices are in contact");
    // eval.parquet is written and read back
    train::eval::write_scores(&dir.join("eval.parquet"), &rows).unwrap();
    {
        use arrow_array::{Float64Array, StringArray, UInt64Array};
        let file = std::fs::File::open(dir.join("eval.parquet")).unwrap();
        let reader =
            parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder::try_new(file).unwrap().build().unwrap();
        let batches: Vec<_> = reader.map(|b| b.unwrap()).collect();
        let (mut ids, mut methods, mut frames, mut pen, mut mpvpe) = (vec![], vec![], vec![], vec![], vec![]);
        for batch in &batches {
            let col =
                |name: &str| batch.column_by_name(name).unwrap_or_else(|| panic!("eval.parquet has no {name}")).clone();
            let (i, m) = (col("sequence_id"), col("method"));
            let (i, m) =
                (i.as_any().downcast_ref::<StringArray>().unwrap(), m.as_any().downcast_ref::<StringArray>().unwrap());
            ids.extend(i.iter().map(|v| v.unwrap().to_owned()));
            methods.extend(m.iter().map(|v| v.unwrap().to_owned()));
            frames.extend(col("frames").as_any().downcast_ref::<UInt64Array>().unwrap().values().iter().copied());
            pen.extend(col("pen_cm3").as_any().downcast_ref::<Float64Array>().unwrap().values().iter().copied());
            let v = col("v_mpvpe_cm");
            mpvpe.extend(v.as_any().downcast_ref::<Float64Array>().unwrap().iter());
        }
        assert_eq!(ids.len(), rows.len());
        for (i, r) in rows.iter().enumerate() {
            assert_eq!((ids[i].as_str(), methods[i].as_str()), (r.sequence_id.as_str(), r.method.as_str()));
            assert_eq!(frames[i], r.score.frames);
            assert_eq!(Some(pen[i]), r.score.pen(), "{}", r.sequence_id);
            assert_eq!(mpvpe[i], r.score.v_mpvpe(), "{}: V-MPVPE, null where none was measured", r.sequence_id);
        }
    }
    // the clips: each generated clip is its own truth's frames (no vertex error, the same Pen)
    std::fs::write(
        dir.join(generated::MANIFEST),
        serde_json::to_vec(&GeneratedManifest { sequences: clips, ..manifest.clone() }).unwrap(),
    )
    .unwrap();
    let (_, rows) = train::eval::evaluate(&dir, &data, &device, &EvalOptions::default(), &mut |_, _, _| {}).unwrap();
    assert!(rows.iter().all(|r| r.sequence_id.contains('@')));
    for pair in rows.chunks(2) {
        let [truth, generated] = pair else { panic!("pairs") };
        assert_eq!((truth.method.as_str(), generated.method.as_str()), ("ground truth", "generated"));
        assert_eq!(truth.sequence_id, generated.sequence_id);
        assert_eq!(truth.score.frames, generated.score.frames);
        assert_eq!(generated.score.pen(), truth.score.pen(), "{}", truth.sequence_id);
        assert_eq!(generated.score.v_contact(), truth.score.v_contact(), "{}", truth.sequence_id);
        if generated.score.mpvpe_vertices > 0 {
            assert_eq!(generated.score.v_mpvpe(), Some(0.0), "{}", truth.sequence_id);
        }
    }
    assert!(rows.iter().any(|r| r.sequence_id.ends_with("@5") && r.score.mpvpe_vertices > 0));
    // a clip recorded one frame later than it was cut: its hands no longer match the truth's
    let at = |start: usize| {
        let mut m = GeneratedManifest::read(&dir).unwrap();
        for s in &mut m.sequences {
            if let Some(c) = &mut s.clip
                && s.id.ends_with("@5")
            {
                c.start = start;
            }
        }
        std::fs::write(dir.join(generated::MANIFEST), serde_json::to_vec(&m).unwrap()).unwrap();
    };
    at(6);
    let (_, shifted) = train::eval::evaluate(&dir, &data, &device, &EvalOptions::default(), &mut |_, _, _| {}).unwrap();
    let moved: Vec<_> = shifted
        .iter()
        .filter(|r| r.method == "generated" && r.sequence_id.ends_with("@5") && r.score.mpvpe_vertices > 0)
        .collect();
    assert!(!moved.is_empty());
    assert!(moved.iter().all(|r| r.score.v_mpvpe().unwrap() > 0.0), "scored against frames 6..16, not 5..15");
    // a clip that runs past its sequence's end is refused by name
    let mut m = GeneratedManifest::read(&dir).unwrap();
    let last = m.sequences.iter_mut().rev().find(|s| s.clip.is_some()).unwrap();
    last.clip.as_mut().unwrap().start += 1;
    let id = last.id.clone();
    std::fs::write(dir.join(generated::MANIFEST), serde_json::to_vec(&m).unwrap()).unwrap();
    let e = train::eval::evaluate(&dir, &data, &device, &EvalOptions::default(), &mut |_, _, _| {})
        .map(|_| ())
        .unwrap_err()
        .to_string();
    assert!(e.contains(&id) && e.contains("frames generated"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_contact_auc_is_the_share_of_correctly_ordered_pairs() {
    use train::eval::Histogram;
    let of = |pairs: &[(f32, bool)]| {
        let mut h = Histogram::default();
        for &(s, l) in pairs {
            h.push(s, l);
        }
        h.auc()
    };
    assert_eq!(of(&[(0.9, true), (0.8, true), (0.1, false), (0.2, false)]), Some(1.0));
    assert_eq!(of(&[(0.1, true), (0.9, false)]), Some(0.0));
    assert_eq!(of(&[(0.5, true), (0.5, false)]), Some(0.5), "a tie counts half");
    // 2 positives × 3 negatives: pairs ordered right 0.9>{0.3,0.6,0.7}: 3, 0.4>{0.3}: 1 → 4/6
    let auc = of(&[(0.9, true), (0.4, true), (0.3, false), (0.6, false), (0.7, false)]).unwrap();
    assert!((auc - 4.0 / 6.0).abs() < 1e-12, "{auc}");
    assert_eq!(of(&[(0.9, true)]), None, "no negatives");
    // pooled counts are the AUC of the pooled pairs
    let (mut a, mut b) = (Histogram::default(), Histogram::default());
    a.push(0.9, true);
    a.push(0.3, false);
    b.push(0.4, true);
    b.push(0.6, false);
    b.push(0.7, false);
    a.add(&b);
    assert!((a.auc().unwrap() - 4.0 / 6.0).abs() < 1e-12);
}

#[test]
fn a_dataset_pools_its_sequences_counts_and_spreads_the_physics_over_seeds() {
    use train::eval::{Score, SequenceScore};
    let row = |dataset: &str, method: &str, id: &str, score: Score| SequenceScore {
        sequence_id: id.into(),
        dataset: dataset.into(),
        object: "cube".into(),
        method: method.into(),
        sample: (method == "generated").then_some(0),
        score,
    };
    let s1 = Score {
        frames: 10,
        pen_cm3: 5.0,
        contact_pairs: 4,
        contact_hits: 1,
        mpvpe_cm: 2.0,
        mpvpe_vertices: 1,
        deep_vertices: 3,
        hand_vertices: 100,
        physics: vec![1.0, 0.4],
        physics_sequences: 1,
        ..Score::default()
    };
    let s2 = Score {
        frames: 30,
        pen_cm3: 55.0,
        mpvpe_cm: 10.0,
        mpvpe_vertices: 4,
        hand_vertices: 300,
        physics: vec![0.0, 0.8],
        physics_sequences: 1,
        ..Score::default()
    };
    let truth = Score { frames: 40, hand_vertices: 400, ..Score::default() };
    let rows = vec![
        row("b", "generated", "b/1", s1),
        row("b", "ground truth", "b/1", truth.clone()),
        row("b", "generated", "b/2", s2),
        row("a", "generated", "a/1", Score { frames: 5, pen_cm3: 1.0, ..Score::default() }),
    ];
    let summary = train::eval::summarise(&rows);
    let keys: Vec<(&str, &str, usize)> = summary.iter().map(|(d, m, n, _)| (d.as_str(), m.as_str(), *n)).collect();
    assert_eq!(
        keys,
        [("a", "generated", 1), ("b", "ground truth", 1), ("b", "generated", 2)],
        "datasets in order, the ground truth first"
    );
    let b = &summary[2].3;
    // pooled over frames, pairs and vertices, not the mean of the sequences' means
    assert_eq!(b.frames, 40);
    assert_eq!(b.pen(), Some(60.0 / 40.0), "(5 + 55) cm³ over 40 frames (the mean of means would be 1.17)");
    assert_eq!(b.v_contact(), Some(0.25), "1 of 4 pairs (b/2 has none)");
    assert_eq!(b.v_mpvpe(), Some(12.0 / 5.0), "12 cm over 5 vertices (the mean of means would be 2.25)");
    assert_eq!(b.penetration_rate(), Some(3.0 / 400.0));
    // physics: per seed the mean over sequences, [0.5, 0.6]; their mean and population std
    let (mean, std) = b.contact_movement().unwrap();
    assert!((mean - 0.55).abs() < 1e-12 && (std - 0.05).abs() < 1e-12, "{mean} ± {std}");
    assert_eq!(b.articulation_consistency(), None, "no sequence scored");
    assert_eq!(summary[1].3, truth);
    assert_eq!(summary[0].3.v_contact(), None);
    assert_eq!(summary[0].3.pen(), Some(0.2));
}

#[test]
fn hoi4d_pools_per_category_into_a_tab4_shaped_table() {
    use train::eval::{Score, SequenceScore, category, category_table, summarise_categories};
    assert_eq!(category("hoi4d", "pliers_N07"), "pliers");
    assert_eq!(category("hoi4d", "scissors_N15"), "scissors");
    assert_eq!(category("grab", "cube_small"), "cube_small", "only HOI4D's ids carry a category");
    let row = |object: &str, method: &str, deep: u64, physics: Vec<f64>| SequenceScore {
        sequence_id: format!("hoi4d/{object}"),
        dataset: "hoi4d".into(),
        object: object.into(),
        method: method.into(),
        sample: None,
        score: Score {
            frames: 10,
            deep_vertices: deep,
            hand_vertices: 1000,
            physics_sequences: u64::from(!physics.is_empty()),
            articulation: physics.clone(),
            articulation_sequences: u64::from(!physics.is_empty()),
            physics,
            ..Score::default()
        },
    };
    let rows = vec![
        row("scissors_N15", "generated", 2, vec![0.5, 0.7]),
        row("pliers_N07", "generated", 4, vec![0.9, 0.9]),
        row("pliers_N11", "generated", 0, vec![0.7, 0.7]),
        row("pliers_N07", "ground truth", 0, vec![1.0, 1.0]),
        // another dataset is not in Tab. 4
        SequenceScore { dataset: "grab".into(), ..row("cube", "generated", 9, Vec::new()) },
        // a HOI4D clip too short for the physics scores counts in Pen (%) only
        row("scissors_N24", "generated", 8, Vec::new()),
    ];
    let summary = summarise_categories(&rows, &["hoi4d".to_owned()]);
    let keys: Vec<(&str, &str, usize)> = summary.iter().map(|(_, c, m, n, _)| (c.as_str(), m.as_str(), *n)).collect();
    assert_eq!(keys, [("pliers", "ground truth", 1), ("pliers", "generated", 2), ("scissors", "generated", 2)]);
    let pliers = &summary[1].4;
    assert_eq!(100.0 * pliers.penetration_rate().unwrap(), 0.2, "4 of 2000 vertices: 0.2 %");
    let (mov, std) = pliers.contact_movement().unwrap();
    assert!((mov - 0.8).abs() < 1e-12 && std.abs() < 1e-12);
    let text = category_table(&summary);
    assert!(text.contains("Pen % ↓") && text.contains("Mov ↑") && text.contains("Art ↑"), "{text}");
    let line = text.lines().find(|l| l.contains("scissors")).unwrap();
    // Pen: (2 + 8) of 2000 vertices = 0.5 %; Mov over the one clip that has it
    assert!(line.contains("0.500") && line.contains("0.600±0.100"), "{line}");
    assert!(category_table(&[]).is_empty());
}

/// Stage 1's maps as a generative model's (`eval::maps`), on hand-made maps of one frame
/// whose values are derived by hand: grasp B on the right hand's points 0..10, grasp A on
/// 10..20 (the truth), the left hand absent; the train split saw one sequence of each.
mod generative_maps {
    use train::eval::maps::{MapScore, PriorBuilder, SLOTS, Truth};
    use train::eval::summary::{mode_summary, stage1_summary};
    use train::eval::{Score, SequenceScore};

    const B: std::ops::Range<usize> = 0..10;
    const A: std::ops::Range<usize> = 10..20;

    fn map(on: std::ops::Range<usize>, value: f32) -> Vec<f32> {
        let mut c = vec![0.0; SLOTS];
        c[on].fill(value);
        c
    }

    fn setting() -> (Vec<Option<bool>>, train::eval::ObjectPriors) {
        let present = [true, false];
        let mut priors = PriorBuilder::default();
        priors.push("grab", "cube", &map(A, 1.0), &present);
        priors.push("grab", "cube", &map(B, 1.0), &present);
        let labels = (0..SLOTS).map(|k| (k < 512).then_some(A.contains(&k))).collect();
        (labels, priors.finish())
    }

    fn close(a: Option<f64>, b: f64) -> bool {
        a.is_some_and(|a| (a - b).abs() < 1e-12)
    }

    #[test]
    fn a_perfect_sample_the_other_grasp_and_their_mean() {
        let (labels, priors) = setting();
        let prior = &priors[&("grab".to_owned(), "cube".to_owned())];
        assert_eq!(prior.modes.len(), 2, "two disjoint footprints are two modes");
        assert_eq!(prior.candidates.iter().filter(|&&c| c).count(), 20);
        let truth = Truth { labels: &labels, prior: Some(prior) };
        let present = [true, false];
        let perfect = map(A, 1.0);
        let other = map(B, 1.0);
        let truth_mode = train::eval::maps::mode_of(&prior.modes, &train::eval::maps::footprint(&perfect, &present));
        assert_eq!(truth_mode, Some(0));

        let p = truth.score(&perfect, &present, truth_mode);
        assert!(close(truth.histogram(&perfect).auc(), 1.0));
        assert!(close(p.candidates.auc(), 1.0));
        assert!(close(p.overlap[0].iou(), 1.0) && close(p.overlap[1].iou(), 1.0));
        assert_eq!((p.modes.clone(), p.mode_hits, p.mode_checked), (vec![1, 0], 1, 1));

        // the other grasp: A's 10 positives score 0, tied with 492 of the 502 negatives,
        // below B's 10: AUC = ½·492/502 over all points, 0 on the candidates, no overlap
        let o = truth.score(&other, &present, truth_mode);
        assert!(close(truth.histogram(&other).auc(), 0.5 * 492.0 / 502.0));
        assert!(close(o.candidates.auc(), 0.0));
        assert!(close(o.overlap[0].iou(), 0.0) && close(o.overlap[1].iou(), 0.0));
        assert_eq!((o.modes.clone(), o.mode_hits, o.mode_checked), (vec![0, 1], 0, 1));

        // their mean: 0.5 on A and B: A ties B and is above the 492 others
        let mut gt = MapScore::default();
        truth.aggregate(&mut gt, &[&perfect, &other]);
        assert!(close(gt.mean_of_samples[0].auc(), (492.0 + 0.5 * 10.0) / 502.0));
        assert!(close(gt.mean_of_samples[1].auc(), 0.5));
        assert!(close(gt.best_of_samples[0].auc(), 1.0) && close(gt.best_of_samples[1].auc(), 1.0));
        assert_eq!(gt.samples, 2);
        // the object prior is that same mean (one train sequence per grasp); its top 10
        // (n: the truth's count) are tied at 0.5 and go to the lower indices, B's: IoU 0
        assert!(close(gt.object_prior[0].auc(), (492.0 + 0.5 * 10.0) / 502.0));
        assert!(close(gt.object_prior[1].auc(), 0.5));
        assert!(close(gt.object_prior_overlap[0].iou(), 0.0));
        // half of A predicted: IoU 5 / 10
        let half = map(10..15, 0.9);
        assert!(close(truth.score(&half, &present, None).overlap[0].iou(), 0.5));
    }

    /// The prior's contact set is its top n points per frame and hand, n the truth's count
    /// there: here A's prior 2/5 and B's 1/5 (train: A twice, B once, two sequences without
    /// contact), so no point passes 0.5, yet frame 0 (truth A, n = 10) takes all of A and
    /// frame 1 (truth B's first 5 points, n = 5) A's first 5: IoU (10 + 0) / (10 + 10).
    #[test]
    fn the_priors_contact_set_is_its_top_n_points_per_frame() {
        let present = [true, false];
        let mut priors = PriorBuilder::default();
        for on in [A, A, B, 0..0, 0..0] {
            priors.push("grab", "cube", &map(on, 1.0), &present);
        }
        let priors = priors.finish();
        let prior = &priors[&("grab".to_owned(), "cube".to_owned())];
        assert!((prior.mean[A.start] - 0.4).abs() < 1e-6 && (prior.mean[B.start] - 0.2).abs() < 1e-6);
        let mut labels: Vec<Option<bool>> = Vec::new();
        for truth in [A, 0..5] {
            labels.extend((0..SLOTS).map(|k| (k < 512).then_some(truth.contains(&k))));
        }
        let truth = Truth { labels: &labels, prior: Some(prior) };
        let mut gt = MapScore::default();
        truth.aggregate(&mut gt, &[]);
        assert!(close(gt.object_prior_overlap[0].iou(), 0.5), "{:?}", gt.object_prior_overlap);
        assert!(close(gt.object_prior_overlap[1].iou(), 0.5), "the candidates hold A and B");
        // the same prior thresholded at 0.5 has no point in contact
        let tiled: Vec<f32> = (0..labels.len()).map(|k| prior.mean[k % SLOTS]).collect();
        assert!(close(truth.overlap(&tiled)[0].iou(), 0.0));
        // no sample: no mean or best of K
        assert_eq!((gt.samples, gt.mean_of_samples[0].auc()), (0, None));
    }

    #[test]
    fn the_summary_and_mode_coverage_pool_rows_by_hand() {
        let (labels, priors) = setting();
        let prior = &priors[&("grab".to_owned(), "cube".to_owned())];
        let present = [true, false];
        // two test sequences, truth A and truth B; each sampled twice, always A
        let mut rows = Vec::new();
        for (id, truth_on) in [("s/a", A), ("s/b", B)] {
            let labels: Vec<Option<bool>> =
                labels.iter().enumerate().map(|(k, l)| l.map(|_| truth_on.contains(&k))).collect();
            let truth = Truth { labels: &labels, prior: Some(prior) };
            let gt_map = map(truth_on.clone(), 1.0);
            let mode = train::eval::maps::mode_of(&prior.modes, &train::eval::maps::footprint(&gt_map, &present));
            let row = |method: &str, sample: Option<u32>, c: &[f32], m: Option<usize>| SequenceScore {
                sequence_id: id.into(),
                dataset: "grab".into(),
                object: "cube".into(),
                method: method.into(),
                sample,
                score: Score { stage1: truth.histogram(c), maps: truth.score(c, &present, m), ..Default::default() },
            };
            let sample = map(A, 1.0);
            let mut gt = row("ground truth", None, &gt_map, None);
            truth.aggregate(&mut gt.score.maps, &[&sample, &sample]);
            rows.push(gt);
            rows.push(row("generated", Some(0), &sample, mode));
            rows.push(row("generated", Some(1), &sample, mode));
        }
        let s = &stage1_summary(&rows)[0];
        assert_eq!((s.sequences, s.samples), (2, 2));
        let per_sample = &s.rows.iter().find(|r| r.0 == "stage 1, per sample").unwrap().1;
        // each sample index pools a right and a wrong map: IoU (10 + 0) / (10 + 20) = 1/3
        assert!(close(per_sample[2], 1.0 / 3.0), "{per_sample:?}");
        assert!(close(s.mode_accuracy, 0.5));
        let modes = mode_summary(&rows, &priors);
        assert_eq!(modes.len(), 1);
        assert_eq!(modes[0].train, vec![1, 1, 0]);
        assert_eq!(modes[0].test, vec![1, 1, 0]);
        assert_eq!(modes[0].sampled, vec![4, 0, 0]);
        // Σ min(test share, sampled share) = min(½, 1) + min(½, 0)
        assert!(close(modes[0].coverage, 0.5));
    }
}

/// The inside test is the generalised winding number (issue 47): equal to libigl's exact
/// `winding_number` (scripts/winding_golden.sh) on the sample's meshes and on real ARCTIC's
/// templates, ray parity's on closed meshes, and right where parity is not defined.
mod winding {
    use super::{cuboid, solid};
    use pipeline::datasets::arctic::{ARTICULATION, Arctic};
    use std::path::{Path, PathBuf};
    use train::data::objects::Object;
    use train::eval::ObjectFrame;
    use train::eval::solid::{Closure, Solid, shared_voxels};

    fn repo() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
    }

    fn golden(name: &str) -> serde_json::Value {
        let path = repo().join("train/tests/fixtures/winding").join(name);
        serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap()
    }

    /// The object of an ARCTIC root, one solid per part at `angle` (as eval builds them).
    fn arctic_solids(root: &Path, name: &str, angle: f64) -> (Vec<Solid>, Vec<[f64; 3]>) {
        let model = Arctic::new(root, &[]).unwrap().object(name).unwrap();
        let object = Object { model: (*model).clone(), articulation: ARTICULATION };
        let frame = ObjectFrame::new(&object, angle);
        (frame.solids, object.posed(angle))
    }

    fn hand() -> (Vec<[f64; 3]>, Vec<[u32; 3]>) {
        let dir = repo().join("data/hand_model");
        let models = pipeline::hand::HandModels::load_dir(&dir, &pipeline::hand::LoadOptions::default()).unwrap();
        (models.right.v_template.clone(), models.right.faces.clone())
    }

    /// The golden files' lattice (`lattice` in scripts/winding_golden.py, the same arithmetic).
    fn lattice(lower: [f64; 3], upper: [f64; 3], n: usize) -> Vec<[f64; 3]> {
        const GROW: f64 = 0.2;
        const OFFSET: f64 = 0.3819660112501051;
        let size: [f64; 3] = std::array::from_fn(|a| upper[a] - lower[a]);
        let lo: [f64; 3] = std::array::from_fn(|a| lower[a] - GROW * size[a]);
        let span: [f64; 3] = std::array::from_fn(|a| size[a] + 2.0 * GROW * size[a]);
        let t: Vec<f64> = (0..n).map(|i| (i as f64 + OFFSET) / n as f64).collect();
        let mut out = Vec::with_capacity(n * n * n);
        for i in 0..n {
            for j in 0..n {
                for k in 0..n {
                    out.push([lo[0] + span[0] * t[i], lo[1] + span[1] * t[j], lo[2] + span[2] * t[k]]);
                }
            }
        }
        out
    }

    #[test]
    fn the_winding_number_is_libigls_on_the_sample_meshes() {
        let cases = golden("sample.json");
        let root = repo().join("data/sample/arctic_data/data");
        let mut checked = (0, 0, 0);
        for case in cases["cases"].as_array().unwrap() {
            let name = case["name"].as_str().unwrap();
            let solid = if let Some(object) = case["arctic"].as_str() {
                let (solids, _) = arctic_solids(&root, object, case["angle"].as_f64().unwrap());
                solids[case["part"].as_u64().unwrap() as usize].clone()
            } else if let Some(ply) = case["ply"].as_str() {
                let mesh = pipeline::formats::mesh::load(&repo().join(ply)).unwrap();
                Solid::new(mesh.vertices, mesh.faces, 0.005)
            } else {
                let (v, f) = hand();
                if case["hand"] == "open" {
                    Solid::new(v, f, 0.005)
                } else {
                    let closure = Closure::new(v.len(), &f).unwrap();
                    Solid::new(closure.close(&v), closure.faces, 0.005)
                }
            };
            let points = case["points"].as_array().unwrap();
            let winding = case["winding"].as_array().unwrap();
            assert_eq!(points.len(), winding.len());
            let mut largest = 0.0f64;
            for (p, w) in points.iter().zip(winding) {
                let p: [f64; 3] = std::array::from_fn(|a| p[a].as_f64().unwrap());
                let want = w.as_f64().unwrap();
                let got = solid.winding_number(&p);
                largest = largest.max((got - want).abs());
                assert!((got - want).abs() < 1e-9, "{name} at {p:?}: {got} against libigl's {want}");
                if (want.abs() - 0.5).abs() > 1e-6 {
                    assert_eq!(solid.contains(&p), want.abs() >= 0.5, "{name} at {p:?}: w = {want}");
                    checked.0 += usize::from(want.abs() >= 0.5);
                    checked.1 += 1;
                }
            }
            checked.2 += usize::from(!solid.is_closed());
            eprintln!("{name}: {} points, largest difference from libigl {largest:.1e}", points.len());
        }
        // both outcomes, and an open mesh among the cases (the hand's wrist; the sample's
        // parts are closed, real ARCTIC's are not: the next test)
        assert!(checked.0 > 1000 && checked.1 - checked.0 > 1000 && checked.2 >= 1, "{checked:?}");
    }

    #[test]
    fn the_winding_number_is_libigls_on_the_real_arctic_templates() {
        let Some(arctic) = crate::common::real_data("arctic") else { return };
        let golden = golden("real.json");
        let n = golden["n"].as_u64().unwrap() as usize;
        let templates = golden["templates"].as_array().unwrap();
        assert_eq!(templates.len(), 44, "11 templates, 2 angles, 2 parts");
        let mut open = 0;
        for t in templates {
            let (object, angle, part) =
                (t["object"].as_str().unwrap(), t["angle"].as_f64().unwrap(), t["part"].as_u64().unwrap() as usize);
            let (solids, posed) = arctic_solids(&arctic, object, angle);
            let (lower, upper) = posed.iter().fold(([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]), |(lo, hi), p| {
                (std::array::from_fn(|k| lo[k].min(p[k])), std::array::from_fn(|k| hi[k].max(p[k])))
            });
            let solid = &solids[part];
            open += usize::from(!solid.is_closed());
            let (mut sum, mut inside, mut bits) = (0.0, 0u64, String::new());
            for p in lattice(lower, upper, n) {
                let w = solid.winding_number(&p);
                sum += w;
                inside += u64::from(w.abs() >= 0.5);
                if (w.abs() - 0.5).abs() > 1e-6 {
                    let contains = solid.contains(&p);
                    assert_eq!(contains, w.abs() >= 0.5, "{object}@{angle} part {part} at {p:?}: w = {w}");
                    bits.push(if contains { '1' } else { '0' });
                }
            }
            let what = format!("{object}@{angle} part {part}");
            // (points within 1e-6 of ½ counted by either side could differ: none in practice)
            assert!(inside.abs_diff(t["inside"].as_u64().unwrap()) <= 1, "{what}: {inside} points inside");
            assert_eq!(bits.len() as u64, t["decided"].as_u64().unwrap(), "{what}: points decided");
            assert!((sum - t["winding_sum"].as_f64().unwrap()).abs() < 1e-5, "{what}: Σw {sum}");
            let digest: String = {
                use sha2::{Digest, Sha256};
                Sha256::digest(bits.as_bytes()).iter().map(|b| format!("{b:02x}")).collect()
            };
            assert_eq!(digest, t["inside_sha256"].as_str().unwrap(), "{what}: the inside points are libigl's");
        }
        assert!(open >= 22, "the parts are open at their seam: {open} of 44 open");
    }

    /// Ray parity by brute force over every triangle (the inside test eval used before).
    fn parity(v: &[[f64; 3]], f: &[[u32; 3]], p: &[f64; 3]) -> bool {
        let (x, y) = (p[0] + 1.234_567e-9, p[1] + 2.718_281e-9);
        let mut crossings = 0;
        for t in f {
            let [a, b, c] = t.map(|i| v[i as usize]);
            let det = (b[1] - c[1]) * (a[0] - c[0]) + (c[0] - b[0]) * (a[1] - c[1]);
            if det == 0.0 {
                continue;
            }
            let l0 = ((b[1] - c[1]) * (x - c[0]) + (c[0] - b[0]) * (y - c[1])) / det;
            let l1 = ((c[1] - a[1]) * (x - c[0]) + (a[0] - c[0]) * (y - c[1])) / det;
            let l2 = 1.0 - l0 - l1;
            if l0 >= 0.0 && l1 >= 0.0 && l2 >= 0.0 && l0 * a[2] + l1 * b[2] + l2 * c[2] > p[2] {
                crossings += 1;
            }
        }
        crossings % 2 == 1
    }

    /// On closed meshes Pen's voxels are ray parity's wherever the surface does not fold onto
    /// itself: every voxel centre of the 5 mm and 2 mm grids over and around the mesh decides the same
    /// where the winding number is 0 or 1, and the count is the same. The stand-in hand's
    /// template does fold (two fingers overlap: w = 2 at 10 centres of the 2 mm grid, by
    /// libigl too); there the centres are inside, where parity says outside.
    #[test]
    fn on_closed_meshes_the_voxels_are_ray_paritys() {
        let (hv, hf) = hand();
        let closure = Closure::new(hv.len(), &hf).unwrap();
        let mut meshes = vec![("closed stand-in hand", closure.close(&hv), closure.faces.clone())];
        for obj in ["cubesmall", "cylindermedium"] {
            let path = repo().join(format!("data/sample/grab/tools/object_meshes/contact_meshes/{obj}.ply"));
            let mesh = pipeline::formats::mesh::load(&path).unwrap();
            meshes.push((obj, mesh.vertices, mesh.faces));
        }
        let (bv, bf) = cuboid([0.0013, 0.0021, 0.0007], [0.0413, 0.0421, 0.0407]);
        meshes.push(("box", bv, bf));
        let everything = solid([-1.0; 3], [1.0; 3]);
        for (name, v, f) in meshes {
            let s = Solid::new(v.clone(), f.clone(), 0.005);
            assert!(s.is_closed(), "{name} is closed");
            for h in [0.005, 0.002] {
                let (mut inside, mut count, mut folded) = (0u64, 0, 0);
                // the mesh's box and two voxels around it
                let range =
                    |a: usize| ((s.lower[a] / h - 0.5).ceil() as i64 - 2)..=((s.upper[a] / h - 0.5).floor() as i64 + 2);
                for i in range(0) {
                    for j in range(1) {
                        for k in range(2) {
                            let p = [(i as f64 + 0.5) * h, (j as f64 + 0.5) * h, (k as f64 + 0.5) * h];
                            let (odd, w) = (parity(&v, &f, &p), s.winding_number(&p));
                            if (w - 2.0).abs() < 1e-6 {
                                assert!(s.contains(&p) && !odd, "{name}, h {h}, at {p:?}: two layers");
                                folded += 1;
                            } else {
                                assert_eq!(s.contains(&p), odd, "{name}, h {h}, at {p:?}: w {w}");
                            }
                            inside += u64::from(s.contains(&p));
                            count += 1;
                        }
                    }
                }
                assert!(inside > 0 && inside < count, "{name}: both outcomes");
                assert_eq!(shared_voxels(&[&s], &[&everything], h), inside, "{name}, h {h}");
                if name == "closed stand-in hand" && h == 0.002 {
                    assert_eq!(folded, 10, "the hand's two overlapping fingers");
                } else if name != "closed stand-in hand" {
                    assert_eq!(folded, 0, "{name} does not fold");
                }
            }
        }
    }

    /// Where parity is wrong: two boxes in one mesh that overlap (w = 2 in the overlap: inside,
    /// where parity counts two crossings and says outside), and a box without its top face
    /// (w = 5/6 at its centre, the missing face being a sixth of the view; a point above the
    /// opening is outside), with Pen counting the overlap, and the open box's voxels those of
    /// the direct solid-angle sum over its faces.
    #[test]
    fn overlapping_folds_and_an_open_box_are_inside_by_their_winding_numbers() {
        let (mut v, mut f) = cuboid([0.0; 3], [0.02; 3]);
        let (v2, f2) = cuboid([0.01; 3], [0.03; 3]);
        f.extend(f2.iter().map(|t| t.map(|i| i + 8)));
        v.extend(v2);
        let folds = Solid::new(v.clone(), f.clone(), 0.005);
        let middle = [0.0151, 0.0152, 0.0153];
        assert!((folds.winding_number(&middle) - 2.0).abs() < 1e-9);
        assert!(folds.contains(&middle) && !parity(&v, &f, &middle));
        assert!(folds.contains(&[0.005, 0.005, 0.005]) && !folds.contains(&[0.025, 0.005, 0.005]));
        // the union: 2 cm cubes sharing a 1 cm cube, 15 cm³, on the 5 mm grid exactly
        let everything = solid([-1.0; 3], [1.0; 3]);
        assert_eq!(shared_voxels(&[&folds], &[&everything], 0.005), 2 * 64 - 8);
        let (v, mut f) = cuboid([0.0; 3], [0.04; 3]);
        f.retain(|t| !t.iter().all(|&i| i & 4 != 0)); // no z = hi face
        let open = Solid::new(v.clone(), f.clone(), 0.005);
        assert!(!open.is_closed());
        assert!((open.winding_number(&[0.02, 0.02, 0.02]) - 5.0 / 6.0).abs() < 1e-9);
        assert!(open.contains(&[0.02, 0.02, 0.02]) && open.contains(&[0.0201, 0.0199, 0.035]));
        // outside: beside it, and 5 mm above the opening (the 4 cm square seen as 4 asin(a²/(a² + d²))
        // = 4.904 sr, a = 2 cm, d = 5 mm: |w| = 0.3903)
        assert!(open.winding_number(&[0.05, 0.02, 0.02]).abs() < 0.1);
        let above = open.winding_number(&[0.02, 0.02, 0.045]);
        assert!((above.abs() - 0.3903).abs() < 1e-4 && !open.contains(&[0.02, 0.02, 0.045]), "{above}");
        // Pen's voxels of the open box are those where the direct sum over its faces is ≥ ½
        let direct = |p: &[f64; 3]| -> f64 {
            f.iter()
                .map(|t| {
                    let [a, b, c] = t.map(|i| [0, 1, 2].map(|k| v[i as usize][k] - p[k]));
                    let n = |u: [f64; 3]| (u[0] * u[0] + u[1] * u[1] + u[2] * u[2]).sqrt();
                    let d = |u: [f64; 3], w: [f64; 3]| u[0] * w[0] + u[1] * w[1] + u[2] * w[2];
                    let triple = a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
                        + a[2] * (b[0] * c[1] - b[1] * c[0]);
                    2.0 * triple.atan2(n(a) * n(b) * n(c) + d(a, b) * n(c) + d(b, c) * n(a) + d(c, a) * n(b))
                })
                .sum::<f64>()
                / (4.0 * std::f64::consts::PI)
        };
        let mut want = 0;
        for i in 0..8 {
            for j in 0..8 {
                for k in 0..8 {
                    let p = [(i as f64 + 0.5) * 0.005, (j as f64 + 0.5) * 0.005, (k as f64 + 0.5) * 0.005];
                    let w = direct(&p);
                    assert!((open.winding_number(&p) - w).abs() < 1e-9, "{p:?}");
                    want += u64::from(w.abs() >= 0.5);
                }
            }
        }
        let voxels = shared_voxels(&[&open], &[&everything], 0.005);
        assert_eq!(voxels, want);
        // the top layer's voxel centre nearest the middle, (17.5, 17.5, 37.5) mm, sees the
        // missing square as Σ atan(ab/(d√(a² + b² + d²))) over its four corner rectangles
        // (a, b ∈ {17.5, 22.5} mm, d = 2.5 mm) = 5.567 sr: w = 1 − 0.443 = 0.557 ≥ ½, and the
        // others see less of it: every voxel is in
        assert_eq!(want, 512, "the ½ level set closes the opening at its rim");
    }
}
