//! The prep output as a contract for training, checked end to end against values computed
//! without this code: `data/make_output_reference.py` (numpy, scipy, trimesh, pygeodesic)
//! posed the raw sample's world hands and mapped them and the objects into the object
//! frame, found each object's minimum enclosing sphere by its optimality criterion, and
//! recomputed the embedding's loss. This test runs prep on the sample and rebuilds, from
//! the output tables alone, the canonical hands (hand templates, per-frame betas, the
//! documented 6D layout), the object points `o_q = b_q + bps_center + bps_q`, and every
//! label column, and compares. The same again for a prep with `--frame world` (Tab. 3's
//! World Coord): the stored hands pose to the raw world hands themselves, the object
//! pose columns are the raw files' object-to-world poses, and the object points lie on the
//! object posed in the world (`data/output_reference_world.npz`, written by the same script).

use arrow_array::{
    Array, ArrayRef, BooleanArray, FixedSizeListArray, Float32Array, RecordBatch, StringArray, UInt16Array, UInt32Array,
};
use nalgebra::{Matrix3, Vector3};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use pipeline::formats::array::ArrayData;
use pipeline::hand::{ForwardOptions, HandParams, LoadOptions, ManoModel, Orient, Pose, Side};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Command;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// A Parquet file's record batches.
fn read_batches(path: &Path) -> Vec<RecordBatch> {
    let file = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let reader = ParquetRecordBatchReaderBuilder::try_new(file).unwrap().build().unwrap();
    reader.map(|b| b.unwrap()).collect()
}

/// A small table (one batch).
fn read_table(path: &Path) -> RecordBatch {
    let mut batches = read_batches(path);
    assert_eq!(batches.len(), 1, "{}: one batch", path.display());
    batches.remove(0)
}

fn column<'a>(batch: &'a RecordBatch, name: &str) -> &'a ArrayRef {
    batch.column_by_name(name).unwrap_or_else(|| panic!("column {name}"))
}

fn strings(batch: &RecordBatch, name: &str) -> Vec<String> {
    let a = column(batch, name).as_any().downcast_ref::<StringArray>().unwrap();
    (0..a.len()).map(|i| a.value(i).to_owned()).collect()
}

/// Row `row` of a fixed-size list column as f64 (f32 or u16 items).
fn list(batch: &RecordBatch, name: &str, row: usize) -> Vec<f64> {
    let a = column(batch, name).as_any().downcast_ref::<FixedSizeListArray>().unwrap();
    let values = a.value(row);
    if let Some(f) = values.as_any().downcast_ref::<Float32Array>() {
        f.values().iter().map(|&v| f64::from(v)).collect()
    } else if let Some(u) = values.as_any().downcast_ref::<UInt16Array>() {
        u.values().iter().map(|&v| f64::from(v)).collect()
    } else if let Some(b) = values.as_any().downcast_ref::<BooleanArray>() {
        (0..b.len()).map(|i| f64::from(u8::from(b.value(i)))).collect()
    } else {
        panic!("{name}: unexpected item type")
    }
}

/// The documented 6D decoding (`hand` field metadata): b1 = n(c0), b2 = n(c1 − (b1·c1) b1),
/// b3 = b1 × b2, the columns of R.
fn decode_6d(v: &[f64]) -> Matrix3<f64> {
    let c0 = Vector3::new(v[0], v[1], v[2]);
    let c1 = Vector3::new(v[3], v[4], v[5]);
    let b1 = c0.normalize();
    let b2 = (c1 - b1 * b1.dot(&c1)).normalize();
    let b3 = b1.cross(&b2);
    Matrix3::from_columns(&[b1, b2, b3])
}

struct Reference {
    /// (sequence id, source frame) → entry number
    index: Vec<(String, u32)>,
    arrays: HashMap<String, (Vec<usize>, Vec<f64>)>,
}

impl Reference {
    fn load(file: &str) -> Reference {
        let value = pipeline::formats::load(&repo().join("data").join(file)).unwrap();
        let at = value.at();
        let index = match &at.get("index").unwrap().array().unwrap().data {
            ArrayData::Str(v) => v
                .iter()
                .map(|s| {
                    let (id, frame) = s.rsplit_once('|').unwrap();
                    (id.to_owned(), frame.parse().unwrap())
                })
                .collect(),
            _ => panic!("index is a string array"),
        };
        let mut arrays = HashMap::new();
        for key in at.keys() {
            if key != "index" {
                let t = at.get(&key).unwrap().as_array_f64().unwrap();
                arrays.insert(key, (t.shape, t.data));
            }
        }
        Reference { index, arrays }
    }

    fn get(&self, what: &str, entry: usize) -> &(Vec<usize>, Vec<f64>) {
        &self.arrays[&format!("{what}_{entry}")]
    }
}

fn distance(a: &[f64], b: &[f64]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

#[test]
fn stored_columns_rebuild_from_the_output_alone_and_match_independent_values() {
    check_output("object");
}

#[test]
fn world_frame_shards_rebuild_the_raw_world_hands_from_the_output_alone() {
    check_output("world");
}

/// `v ↦ R v + t` with `pose` = R row-major then t.
fn to_world(pose: &[f64], v: &[f64]) -> Vec<f64> {
    (0..3).map(|i| pose[3 * i] * v[0] + pose[3 * i + 1] * v[1] + pose[3 * i + 2] * v[2] + pose[9 + i]).collect()
}

fn check_output(frame: &str) {
    let world = frame == "world";
    let dir = std::env::temp_dir().join(format!("manidext-contract-{frame}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let out_dir = dir.join("out");
    let run = Command::new(env!("CARGO_BIN_EXE_manidext"))
        .args(["prep", "--config", repo().join("data/configs/check.toml").to_str().unwrap()])
        .args(["--out", out_dir.to_str().unwrap(), "--frame", frame])
        .output()
        .unwrap();
    assert!(run.status.success(), "{}", String::from_utf8_lossy(&run.stderr));
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out_dir.join("manifest.json")).unwrap()).unwrap();
    // the manifest records the frame (and leaves the default out, so older hashes stay)
    assert_eq!(manifest["config"].get("frame").and_then(|f| f.as_str()), world.then_some("world"));

    // the tables
    let sequences = read_table(&out_dir.join("sequences.parquet"));
    let templates = read_table(&out_dir.join("hand_templates.parquet"));
    let basis_table = read_table(&out_dir.join("bps_basis.parquet"));
    let embedding_table = read_table(&out_dir.join("hand_embedding.parquet"));
    let shards: Vec<RecordBatch> = manifest["shards"]
        .as_array()
        .unwrap()
        .iter()
        .flat_map(|s| read_batches(&out_dir.join(s["path"].as_str().unwrap())))
        .collect();

    // hand templates: GRAB's, one per subject and side, their hashes in the manifest
    let template_ids = strings(&templates, "template_id");
    assert_eq!(template_ids, ["grab/s1/left", "grab/s1/right", "grab/s10/left", "grab/s10/right"]);
    for (row, id) in template_ids.iter().enumerate() {
        let sha = strings(&templates, "sha256")[row].clone();
        assert_eq!(manifest["hand_templates"][id].as_str(), Some(sha.as_str()), "{id}");
    }
    let template_vertices =
        |id: &str| -> Vec<f64> { list(&templates, "vertices", template_ids.iter().position(|t| t == id).unwrap()) };
    let seq_ids = strings(&sequences, "sequence_id");
    let seq_templates = column(&sequences, "hand_template").as_any().downcast_ref::<FixedSizeListArray>().unwrap();
    let template_of = |seq: &str, h: usize| -> Option<String> {
        let row = seq_ids.iter().position(|s| s == seq).unwrap();
        let items = seq_templates.value(row);
        let items = items.as_any().downcast_ref::<StringArray>().unwrap();
        items.is_valid(h).then(|| items.value(h).to_owned())
    };

    // the embedding
    let embedding: Vec<Vec<f64>> =
        (0..embedding_table.num_rows()).map(|r| list(&embedding_table, "embedding", r)).collect();
    let embedding_distance = |a: usize, b: usize| -> f32 {
        embedding[a].iter().zip(&embedding[b]).map(|(x, y)| (x - y) * (x - y)).sum::<f64>().sqrt() as f32
    };
    let sigma = 0.01;

    let models = [Side::Left, Side::Right].map(|side| {
        let name = if side == Side::Left { "MANO_LEFT.pkl" } else { "MANO_RIGHT.pkl" };
        ManoModel::load(
            &repo().join("data/hand_model").join(name),
            &LoadOptions { side: Some(side), ..LoadOptions::default() },
        )
        .unwrap()
    });

    let reference = Reference::load("output_reference.npz");
    let world_reference = world.then(|| Reference::load("output_reference_world.npz"));
    if let Some(w) = &world_reference {
        assert_eq!(w.index, reference.index, "the world reference holds the same frames");
    }
    let mut worst = [0.0f64; 4]; // hand vertices, sphere centre, o_q on the object, distance
    let mut ties_checked = 0usize;
    for (entry, (seq, source_frame)) in reference.index.iter().enumerate() {
        let dataset = seq.split('/').next().unwrap();
        // the frame row
        let (shard, row) = shards
            .iter()
            .find_map(|b| {
                let ids = strings(b, "sequence_id");
                let frames = column(b, "source_frame").as_any().downcast_ref::<UInt32Array>().unwrap();
                (0..b.num_rows()).find(|&r| ids[r] == *seq && frames.value(r) == *source_frame).map(|r| (b, r))
            })
            .unwrap_or_else(|| panic!("{seq} source frame {source_frame} is in the output"));
        let what = format!("{seq} source frame {source_frame}");
        let present = list(shard, "hand_present", row);
        let hand = list(shard, "hand", row);
        let betas = list(shard, "betas", row);
        let (_, ref_hands) = match &world_reference {
            Some(w) => w.get("hands", entry),
            None => reference.get("hands", entry),
        };
        // the object's world pose: the shard's columns are the raw files'
        let pose: Option<&[f64]> = world_reference.as_ref().map(|w| w.get("pose", entry).1.as_slice());
        if let Some(pose) = pose {
            let stored: Vec<f64> =
                list(shard, "object_rotation", row).into_iter().chain(list(shard, "object_translation", row)).collect();
            for (a, b) in stored.iter().zip(pose) {
                assert!((a - b).abs() < 1e-6, "{what}: object pose {stored:?} vs the raw file's {pose:?}");
            }
        }

        // 1. pose the stored hands (object or world frame) from the output alone
        let mut posed_hands: [Vec<[f64; 3]>; 2] = [Vec::new(), Vec::new()];
        for h in 0..2 {
            assert_eq!(present[h] == 1.0, !ref_hands[h * 778 * 3].is_nan(), "{what}: hand {h} presence");
            if present[h] == 0.0 {
                assert!(hand[h * 99..(h + 1) * 99].iter().all(|v| v.is_nan()) && betas[h * 10].is_nan());
                assert!(template_of(seq, h).is_none());
                continue;
            }
            let v = &hand[h * 99..(h + 1) * 99];
            let mut model = models[h].clone();
            if let Some(id) = template_of(seq, h) {
                let t = template_vertices(&id);
                model.v_template = t.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect();
            } else {
                assert_ne!(dataset, "grab", "{what}: GRAB hands have personalised templates");
            }
            let params = HandParams {
                betas: betas[h * 10..(h + 1) * 10].to_vec(),
                global_orient: Orient::Matrix(decode_6d(&v[3..9])),
                hand_pose: Pose::Matrices((0..15).map(|j| decode_6d(&v[9 + 6 * j..15 + 6 * j])).collect()),
                transl: [v[0], v[1], v[2]],
            };
            let posed =
                model.forward(&params, &ForwardOptions { flat_hand_mean: true, ..ForwardOptions::default() }).unwrap();
            for (i, p) in posed.vertices.iter().enumerate() {
                let r = &ref_hands[(h * 778 + i) * 3..(h * 778 + i) * 3 + 3];
                let d = distance(p, r);
                worst[0] = worst[0].max(d);
                assert!(d < 1e-6, "{what}: hand {h} vertex {i} {p:?} vs the raw hand {r:?} ({d:.2e} m)");
            }
            posed_hands[h] = posed.vertices;
        }

        // 2. the BPS centre is the minimum enclosing sphere's
        let center = list(shard, "bps_center", row);
        let (_, sphere) = reference.get("sphere", entry);
        let sphere_center = match pose {
            Some(pose) => to_world(pose, &sphere[..3]),
            None => sphere[..3].to_vec(),
        };
        let d = distance(&center, &sphere_center);
        worst[1] = worst[1].max(d);
        assert!(d < 1e-6, "{what}: bps_center {center:?} vs the enclosing sphere's {sphere_center:?}");

        // 3. o_q = b_q + bps_center + bps_q is the object vertex nearest to b_q + bps_center
        let basis_row = strings(&basis_table, "dataset").iter().position(|d| d == dataset).unwrap();
        let basis = list(&basis_table, "points", basis_row);
        let bps = list(shard, "bps", row);
        let (object_shape, object) = reference.get("object", entry);
        let object: Vec<Vec<f64>> = object
            .chunks_exact(3)
            .map(|v| match pose {
                Some(pose) => to_world(pose, v),
                None => v.to_vec(),
            })
            .collect();
        assert_eq!(object_shape[0], object.len());
        let mut points = Vec::with_capacity(512);
        for q in 0..512 {
            let p: Vec<f64> = (0..3).map(|c| basis[3 * q + c] + center[c]).collect();
            let o: Vec<f64> = (0..3).map(|c| p[c] + bps[3 * q + c]).collect();
            let on_object = object.iter().map(|v| distance(&o, v)).fold(f64::INFINITY, f64::min);
            let nearest = object.iter().map(|v| distance(&p, v)).fold(f64::INFINITY, f64::min);
            worst[2] = worst[2].max(on_object);
            assert!(on_object < 1e-6, "{what}: o_{q} is {on_object:.2e} m off the object");
            assert!(distance(&p, &o) <= nearest + 1e-6, "{what}: o_{q} is not the nearest vertex");
            points.push(o);
        }

        // 4. labels, recomputed by brute force from the hands posed above
        let contact = list(shard, "contact", row);
        let nearest_vertex = list(shard, "nearest_vertex", row);
        let distances = list(shard, "distance", row);
        let correspondence = list(shard, "correspondence", row);
        let weight = list(shard, "correspondence_weight", row);
        for h in 0..2 {
            if present[h] == 0.0 {
                assert!(nearest_vertex[h * 512..(h + 1) * 512].iter().all(|&v| v == 65535.0));
                assert!(contact[h * 512..(h + 1) * 512].iter().all(|&v| v == 0.0));
                continue;
            }
            let hand = &posed_hands[h];
            for (q, o) in points.iter().enumerate() {
                let mut by_distance: Vec<(f64, usize)> =
                    hand.iter().enumerate().map(|(i, v)| (distance(o, v), i)).collect();
                by_distance.sort_by(|a, b| a.0.total_cmp(&b.0));
                let stored = distances[h * 512 + q];
                worst[3] = worst[3].max((stored - by_distance[0].0).abs());
                assert!((stored - by_distance[0].0).abs() < 1e-6, "{what}: distance of point {q}");
                if by_distance[1].0 - by_distance[0].0 > 1e-6 {
                    assert_eq!(nearest_vertex[h * 512 + q] as usize, by_distance[0].1, "{what}: nearest of point {q}");
                }
                let c = (-stored * stored / (2.0 * sigma * sigma)).exp();
                assert!((contact[h * 512 + q] - c).abs() < 1e-6, "{what}: contact of point {q}");
            }
            // j*(i): nearest in the embedding among points with C > 0.5, ties to the largest C,
            // then the lowest index (METHOD.md §4); w = exp(−‖E_i − E_map[j*]‖) · C_j*
            let touching: Vec<usize> = (0..512).filter(|&j| contact[h * 512 + j] > 0.5).collect();
            for i in 0..778 {
                let (c_stored, w_stored) = (correspondence[h * 778 + i] as usize, weight[h * 778 + i]);
                if touching.is_empty() {
                    assert_eq!(w_stored, 0.0);
                    continue;
                }
                let key =
                    |j: usize| (embedding_distance(i, nearest_vertex[h * 512 + j] as usize), contact[h * 512 + j]);
                let best = touching
                    .iter()
                    .copied()
                    .min_by(|&a, &b| key(a).0.total_cmp(&key(b).0).then(key(b).1.total_cmp(&key(a).1)).then(a.cmp(&b)))
                    .unwrap();
                if touching.iter().filter(|&&j| key(j).0 == key(best).0).count() > 1 {
                    ties_checked += 1;
                }
                assert_eq!(c_stored, best, "{what}: correspondence of hand {h} vertex {i}");
                let w = (-f64::from(key(best).0)).exp() * key(best).1;
                assert!((w_stored - w).abs() < 1e-6, "{what}: weight of hand {h} vertex {i}");
            }
        }
    }
    // sequences.betas are the clip's first frame's frames.betas (ARCTIC s10 ships them per frame)
    for (row, seq) in seq_ids.iter().enumerate() {
        let first = shards
            .iter()
            .find_map(|b| {
                let ids = strings(b, "sequence_id");
                let frames = column(b, "frame").as_any().downcast_ref::<UInt32Array>().unwrap();
                (0..b.num_rows()).find(|&r| ids[r] == *seq && frames.value(r) == 0).map(|r| list(b, "betas", r))
            })
            .unwrap();
        let recorded = list(&sequences, "betas", row);
        for (a, b) in first.iter().zip(&recorded) {
            assert!(a == b || (a.is_nan() && *b == 0.0), "{seq}: sequences.betas {recorded:?} vs frame 0 {first:?}");
        }
    }
    println!(
        "worst: hand vertex {:.2e} m, sphere centre {:.2e} m, o_q off the object {:.2e} m, distance {:.2e} m; \
         {ties_checked} correspondences decided by the tie rule",
        worst[0], worst[1], worst[2], worst[3]
    );
    assert!(ties_checked > 0, "the sample has points sharing a nearest vertex");

    // 5. the embedding's loss: numpy's BCE over pygeodesic's exact geodesics
    let embedding_ref: serde_json::Value =
        serde_json::from_slice(&std::fs::read(repo().join("data/embedding_reference.json")).unwrap()).unwrap();
    let file = std::fs::File::open(out_dir.join("hand_embedding.parquet")).unwrap();
    let meta = ParquetRecordBatchReaderBuilder::try_new(file).unwrap().metadata().clone();
    let kv: HashMap<String, String> = meta
        .file_metadata()
        .key_value_metadata()
        .unwrap()
        .iter()
        .map(|k| (k.key.clone(), k.value.clone().unwrap_or_default()))
        .collect();
    // A change detector, not an independent fact: the reference hash is the one a Rust prep
    // recorded when data/make_output_reference.py last ran, so this fails when the embedding
    // changes at all (rerun the script then). The independent check is the BCE below.
    assert_eq!(
        kv["manidext.embedding_hash"],
        embedding_ref["embedding_hash"].as_str().unwrap(),
        "the embedding changed: rerun data/make_output_reference.py on a fresh prep of data/configs/check.toml"
    );
    let stored: f64 = kv["manidext.embedding.final_loss"].parse().unwrap();
    let numpy = embedding_ref["bce"].as_f64().unwrap();
    assert!(((stored - numpy) / numpy).abs() < 1e-6, "final_loss {stored} vs numpy's {numpy}");
    let _ = std::fs::remove_dir_all(&dir);
}
