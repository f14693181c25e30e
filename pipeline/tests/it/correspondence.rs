//! Tab. 3's hand representations (`correspondence = "parts" | "vertex"`): the tables are
//! what their definitions say, checked against numpy's reading of the released pickle
//! (data/make_correspondence_reference.py), and a prep with them labels the frames through
//! the same code path as the geodesic embedding.

use crate::common;

use arrow_array::{Array, FixedSizeListArray, Float32Array, UInt16Array};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use pipeline::embed::{self, Correspondence};
use pipeline::prep::config::PrepConfig;
use pipeline::prep::job::{self, RunOptions};
use schemas::tables::frames as col;
use std::path::{Path, PathBuf};

fn reference() -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(common::data("correspondence_reference.json")).unwrap()).unwrap()
}

fn labels(reference: &serde_json::Value) -> Vec<u8> {
    reference["part_labels"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as u8).collect()
}

#[test]
fn part_labels_are_numpys_argmax_of_the_skinning_weights_and_one_hot() {
    let reference = reference();
    let hands = common::sample_hands();
    let want = labels(&reference);
    assert_eq!(embed::part_labels(&hands.right.weights), want);
    // the stand-in hand has vertices with two equal largest weights: the lowest joint wins
    let tied: Vec<usize> =
        reference["tied_vertices"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap() as usize).collect();
    assert!(!tied.is_empty());
    for &i in &tied {
        let w = &hands.right.weights[i];
        let max = w.iter().cloned().fold(f64::MIN, f64::max);
        assert_eq!(usize::from(want[i]), w.iter().position(|&x| x == max).unwrap(), "vertex {i}");
    }
    let table = embed::parts(&hands.right.weights);
    assert_eq!((table.vertices, table.dim), (778, 16));
    for i in 0..778 {
        let row = table.row(i);
        assert_eq!(row.iter().sum::<f64>(), 1.0);
        assert_eq!(row[usize::from(want[i])], 1.0, "vertex {i}");
    }
    // a fixed code per part: distance 0 within a part, √2 across parts
    for (i, j) in [(0, 1), (5, 600), (300, 301), (744, 320)] {
        let expected = if want[i] == want[j] { 0.0 } else { 2f64.sqrt() };
        assert!((table.distance(i, j) - expected).abs() < 1e-12, "({i}, {j})");
    }
    let counts: Vec<u64> = reference["part_counts"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
    assert_eq!(counts.len(), 16);
    assert!(counts.iter().all(|&c| c > 0), "every part holds vertices: {counts:?}");
}

#[test]
fn vertex_coordinates_are_the_centred_template_in_centimetres() {
    let reference = reference();
    assert_eq!(reference["vertex_unit_m"].as_f64().unwrap(), embed::VERTEX_UNIT);
    let hands = common::sample_hands();
    let table = embed::vertex_coordinates(&hands.right.v_template);
    assert_eq!((table.vertices, table.dim), (778, 3));
    let picks = reference["vertex_picks"].as_array().unwrap();
    let want = common::rows3(&reference["vertex_coordinates"]);
    for (p, w) in picks.iter().zip(&want) {
        let i = p.as_u64().unwrap() as usize;
        for (a, (got, want)) in table.row(i).iter().zip(w).enumerate() {
            assert!((got - want).abs() < 1e-9, "vertex {i} axis {a}: {got} vs {want}");
        }
    }
    // distances are Euclidean rest-pose distances in cm
    let (a, b) = (hands.right.v_template[744], hands.right.v_template[320]);
    let metres = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
    assert!((table.distance(744, 320) - metres / 0.01).abs() < 1e-9);
}

#[test]
fn the_representation_names_parse_and_geodesic_stays_out_of_the_config_hash() {
    for c in Correspondence::ALL {
        assert_eq!(Correspondence::parse(c.name()).unwrap(), c);
    }
    let error = Correspondence::parse("labels").unwrap_err();
    assert!(error.contains("geodesic") && error.contains("parts") && error.contains("vertex"), "{error}");
    let mut config = PrepConfig::default();
    let json = serde_json::to_value(&config).unwrap();
    assert!(json.get("correspondence").is_none(), "the default is not serialised: hashes of earlier outputs hold");
    let geodesic = config.settings_hash();
    config.correspondence = Correspondence::Parts;
    assert_eq!(serde_json::to_value(&config).unwrap()["correspondence"], "parts");
    assert_ne!(config.settings_hash(), geodesic);
    let parsed: PrepConfig = toml::from_str("correspondence = \"vertex\"\n").unwrap();
    assert_eq!(parsed.correspondence, Correspondence::Vertex);
    assert!(toml::from_str::<PrepConfig>("correspondence = \"part\"\n").is_err());
}

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("manidext-corr-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// The HOI4D sample (three short sequences) prepped with `correspondence`.
fn prep(correspondence: Correspondence, out: &Path) -> job::Manifest {
    let mut config = PrepConfig::load(&common::data("configs/check.toml")).unwrap();
    config.datasets.retain(|d| d.name == "hoi4d");
    config.correspondence = correspondence;
    config.out = out.to_owned();
    job::run(&config, &RunOptions::default(), &mut |_| {}).unwrap();
    serde_json::from_slice(&std::fs::read(out.join("manifest.json")).unwrap()).unwrap()
}

fn f32s(list: &FixedSizeListArray, row: usize) -> Vec<f32> {
    list.value(row).as_any().downcast_ref::<Float32Array>().unwrap().values().to_vec()
}

fn u16s(list: &FixedSizeListArray, row: usize) -> Vec<u16> {
    list.value(row).as_any().downcast_ref::<UInt16Array>().unwrap().values().to_vec()
}

#[test]
fn a_parts_prep_labels_every_vertex_with_its_own_part_where_one_is_in_contact() {
    let out = temp("parts");
    let manifest = prep(Correspondence::Parts, &out);
    assert_eq!(manifest.config.correspondence, Correspondence::Parts);
    let stored = embed::read_parquet(&out.join("hand_embedding.parquet")).unwrap();
    assert_eq!(stored.correspondence, Correspondence::Parts);
    assert!(stored.config.is_none(), "no optimisation settings for a table read off the template");
    assert_eq!(embed::embedding_hash(&stored.embedding), manifest.embedding_hash);
    let part = labels(&reference());
    for (i, &p) in part.iter().enumerate() {
        assert_eq!(stored.embedding.row(i)[usize::from(p)], 1.0);
    }
    let e_sqrt2 = (-(2f64.sqrt())).exp();
    let (mut same, mut other) = (0usize, 0usize);
    for shard in &manifest.shards {
        let file = std::fs::File::open(out.join(&shard.path)).unwrap();
        for batch in ParquetRecordBatchReaderBuilder::try_new(file).unwrap().build().unwrap() {
            let batch = batch.unwrap();
            let list = |name: &str| {
                batch.column_by_name(name).unwrap().as_any().downcast_ref::<FixedSizeListArray>().unwrap().clone()
            };
            let (contact, nearest, corr, weight) = (
                list(col::CONTACT),
                list(col::NEAREST_VERTEX),
                list(col::CORRESPONDENCE),
                list(col::CORRESPONDENCE_WEIGHT),
            );
            for r in 0..batch.num_rows() {
                let (c, n, j, w) = (f32s(&contact, r), u16s(&nearest, r), u16s(&corr, r), f32s(&weight, r));
                for h in 0..2 {
                    let points = c.len() / 2;
                    let in_contact: Vec<usize> = (0..points).filter(|&q| c[h * points + q] > 0.5).collect();
                    let touched: std::collections::BTreeSet<u8> =
                        in_contact.iter().map(|&q| part[usize::from(n[h * points + q])]).collect();
                    for i in 0..778 {
                        let wi = f64::from(w[h * 778 + i]);
                        if in_contact.is_empty() {
                            assert_eq!(wi, 0.0);
                            continue;
                        }
                        let q = usize::from(j[h * 778 + i]);
                        let cq = f64::from(c[h * points + q]);
                        assert!(cq > 0.5, "j* is a point in contact");
                        let ratio = wi / cq;
                        if touched.contains(&part[i]) {
                            // some point in contact carries vertex i's part: distance 0
                            assert_eq!(part[usize::from(n[h * points + q])], part[i]);
                            assert!((ratio - 1.0).abs() < 1e-5, "ratio {ratio}");
                            same += 1;
                        } else {
                            assert!((ratio - e_sqrt2).abs() < 1e-5, "ratio {ratio}");
                            other += 1;
                        }
                    }
                }
            }
        }
    }
    assert!(same > 0 && other > 0, "both cases seen: {same} same-part, {other} other-part");
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn a_vertex_prep_stores_the_coordinates_and_a_precomputed_table_of_another_kind_is_refused() {
    let out = temp("vertex");
    let manifest = prep(Correspondence::Vertex, &out);
    let stored = embed::read_parquet(&out.join("hand_embedding.parquet")).unwrap();
    assert_eq!((stored.correspondence, stored.embedding.dim), (Correspondence::Vertex, 3));
    let hands = common::sample_hands();
    let want = embed::vertex_coordinates(&hands.right.v_template);
    for (a, b) in stored.embedding.values.iter().zip(&want.values) {
        assert_eq!(*a, f64::from(*b as f32));
    }
    assert_eq!(embed::embedding_hash(&stored.embedding), manifest.embedding_hash);
    // the vertex table given as the precomputed embedding of a geodesic prep
    let mut config = PrepConfig::load(&common::data("configs/check.toml")).unwrap();
    config.datasets.retain(|d| d.name == "hoi4d");
    config.embedding = Some(out.join("hand_embedding.parquet"));
    config.out = temp("refused");
    let error = job::run(&config, &RunOptions::default(), &mut |_| {}).unwrap_err().to_string();
    assert!(error.contains("vertex") && error.contains("geodesic"), "{error}");
    assert!(!config.out.join("manifest.json").exists());
    let _ = std::fs::remove_dir_all(&out);
    let _ = std::fs::remove_dir_all(&config.out);
}
