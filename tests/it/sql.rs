//! `manidext sql` and `manidext stats` on a prep output of the whole embedded sample:
//! numbers checked against values computed here from the Parquet files (read with the
//! parquet crate directly) and from the sample script's facts.

use arrow_array::RecordBatch;
use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, UInt16Type};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn manidext() -> Command {
    Command::new(env!("CARGO_BIN_EXE_manidext"))
}

/// One prep of the whole sample for every test here.
fn output() -> &'static Path {
    static OUT: OnceLock<PathBuf> = OnceLock::new();
    OUT.get_or_init(|| {
        let dir = std::env::temp_dir().join(format!("manidext-sql-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let text = format!(
            "out = {out:?}\nhand_model = {hand:?}\n[embedding_config]\ndim = 16\nsigma = 0.01\nlearning_rate = 0.01\nsteps = 150\nseed = 0\nbeta1 = 0.9\nbeta2 = 0.999\nepsilon = 1e-8\n\
             [[dataset]]\nname = \"arctic\"\nroot = {arctic:?}\nbps_radius = 0.3\n\
             [[dataset]]\nname = \"grab\"\nroot = {grab:?}\nbps_radius = 0.1\n\
             [[dataset]]\nname = \"hoi4d\"\nroot = {hoi4d:?}\nbps_radius = 0.1\n",
            out = dir.join("out"),
            hand = repo().join("data/hand_model"),
            arctic = repo().join("data/sample/arctic_data/data"),
            grab = repo().join("data/sample/grab"),
            hoi4d = repo().join("data/sample/hoi4d"),
        );
        std::fs::write(dir.join("prep.toml"), text).unwrap();
        let out = manidext().args(["prep", "--config"]).arg(dir.join("prep.toml")).output().unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        dir.join("out")
    })
}

fn sql(query: &str, extra: &[&str]) -> std::process::Output {
    manidext().args(["sql", query, "--data"]).arg(output()).args(extra).output().unwrap()
}

fn sql_json(query: &str) -> Vec<serde_json::Value> {
    let out = sql(query, &["--format", "json"]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice::<serde_json::Value>(&out.stdout).unwrap().as_array().unwrap().clone()
}

/// Every frames shard of a dataset, read with the parquet crate.
fn frames_of(dataset: &str) -> Vec<RecordBatch> {
    let mut batches = Vec::new();
    let dir = output().join(format!("frames/dataset={dataset}"));
    for split in std::fs::read_dir(&dir).unwrap() {
        for file in std::fs::read_dir(split.unwrap().path()).unwrap() {
            let file = std::fs::File::open(file.unwrap().path()).unwrap();
            for b in ParquetRecordBatchReaderBuilder::try_new(file).unwrap().build().unwrap() {
                batches.push(b.unwrap());
            }
        }
    }
    batches
}

fn f32_rows(b: &RecordBatch, column: &str) -> Vec<Vec<f32>> {
    let list = b.column_by_name(column).unwrap().as_fixed_size_list();
    (0..b.num_rows()).map(|i| list.value(i).as_primitive::<Float32Type>().values().to_vec()).collect()
}

#[test]
fn frame_counts_per_dataset_match_the_shards() {
    let rows = sql_json("SELECT dataset, COUNT(*) AS n FROM frames GROUP BY dataset ORDER BY dataset");
    assert_eq!(rows.len(), 3);
    for row in rows {
        let dataset = row["dataset"].as_str().unwrap();
        let direct: usize = frames_of(dataset).iter().map(|b| b.num_rows()).sum();
        assert_eq!(row["n"].as_u64().unwrap() as usize, direct, "{dataset}");
    }
}

#[test]
fn list_functions_agree_with_the_columns() {
    let rows = sql_json(
        "SELECT sequence_id, frame, list_max(contact) AS mx, list_min(distance) AS mn, count_above(contact, 0.5) AS n, \
         list_argmin(distance) AS arg, list_mean(half(distance, 1)) AS mean_right, list_at(nearest_vertex, 3) AS nv \
         FROM frames WHERE dataset = 'hoi4d' ORDER BY sequence_id, frame",
    );
    // the same frames, in the same order, read directly
    // (sequence, frame, contact, distance, nearest_vertex[3])
    type Row = (String, u32, Vec<f32>, Vec<f32>, u16);
    let mut direct: Vec<Row> = Vec::new();
    for b in frames_of("hoi4d") {
        let ids = b.column_by_name("sequence_id").unwrap().as_string::<i32>().clone();
        let frame = b.column_by_name("frame").unwrap().as_primitive::<arrow_array::types::UInt32Type>().clone();
        let nearest = b.column_by_name("nearest_vertex").unwrap().as_fixed_size_list().clone();
        for (i, (c, d)) in f32_rows(&b, "contact").into_iter().zip(f32_rows(&b, "distance")).enumerate() {
            let nv = nearest.value(i).as_primitive::<UInt16Type>().value(3);
            direct.push((ids.value(i).to_owned(), frame.value(i), c, d, nv));
        }
    }
    direct.sort_by(|a, b| (&a.0, a.1).cmp(&(&b.0, b.1)));
    assert_eq!(rows.len(), direct.len());
    for (row, (id, frame, contact, distance, nv)) in rows.iter().zip(&direct) {
        assert_eq!(
            (row["sequence_id"].as_str().unwrap(), row["frame"].as_u64().unwrap() as u32),
            (id.as_str(), *frame)
        );
        let max = contact.iter().copied().fold(f32::MIN, f32::max);
        assert!((row["mx"].as_f64().unwrap() - f64::from(max)).abs() < 1e-7);
        // the left hand is absent in HOI4D: its distances are NaN and ignored
        let present: Vec<(usize, f32)> = distance.iter().copied().enumerate().filter(|(_, d)| !d.is_nan()).collect();
        assert_eq!(present.len(), 512, "only the right hand's 512 distances");
        let (arg, min) = present.iter().fold((0, f32::MAX), |m, &(i, d)| if d < m.1 { (i, d) } else { m });
        assert!((row["mn"].as_f64().unwrap() - f64::from(min)).abs() < 1e-7);
        assert_eq!(row["arg"].as_u64().unwrap() as usize, arg);
        assert_eq!(row["n"].as_u64().unwrap() as usize, contact.iter().filter(|&&c| c > 0.5).count());
        let mean: f64 = distance[512..].iter().map(|&d| f64::from(d)).sum::<f64>() / 512.0;
        assert!((row["mean_right"].as_f64().unwrap() - mean).abs() < 1e-6);
        assert_eq!(row["nv"].as_u64().unwrap() as u16, *nv);
        assert_eq!(*nv, u16::MAX, "object point 3 of the absent left hand");
    }
}

#[test]
fn explain_shows_partition_pruning() {
    let out = sql("SELECT sequence_id, list_max(contact) FROM frames WHERE dataset = 'grab'", &["--explain"]);
    assert!(out.status.success());
    let plan = String::from_utf8_lossy(&out.stdout);
    assert!(plan.contains("dataset=grab"), "{plan}");
    assert!(!plan.contains("dataset=arctic") && !plan.contains("dataset=hoi4d"), "other partitions pruned:\n{plan}");
}

#[test]
fn unknown_names_list_the_tables_and_columns() {
    let out = sql("SELECT nope FROM frames", &[]);
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("nope"), "{err}");
    assert!(err.contains("tables and columns:"), "{err}");
    assert!(err.contains("frames: sequence_id Utf8"), "{err}");
    assert!(err.contains("skipped: sequence_id"), "{err}");
}

#[test]
fn csv_and_parquet_outputs() {
    let out = sql(
        "SELECT dataset, split, COUNT(*) AS n FROM sequences GROUP BY dataset, split ORDER BY dataset, split",
        &["--format", "csv"],
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines[0], "dataset,split,n");
    assert!(
        lines.contains(&"grab,test,1") && lines.contains(&"grab,train,2") && lines.contains(&"hoi4d,test,1"),
        "{text}"
    );
    let file = std::env::temp_dir().join(format!("manidext-sql-out-{}.parquet", std::process::id()));
    let out =
        sql("SELECT sequence_id, frames FROM sequences", &["--format", "parquet", "--out", file.to_str().unwrap()]);
    assert!(out.status.success());
    let reader =
        ParquetRecordBatchReaderBuilder::try_new(std::fs::File::open(&file).unwrap()).unwrap().build().unwrap();
    assert_eq!(reader.map(|b| b.unwrap().num_rows()).sum::<usize>(), 9);
}

#[test]
fn stats_report_matches_the_files() {
    let out = manidext().args(["stats", "--format", "json", "--data"]).arg(output()).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(output().join("manifest.json")).unwrap()).unwrap();
    // counts: all frames, 3 sequences per dataset
    let counts = report["counts"]["rows"].as_array().unwrap();
    let frames: u64 = counts.iter().map(|r| r["frames"].as_u64().unwrap()).sum();
    assert_eq!(frames, manifest["frames"].as_u64().unwrap());
    let mut per_dataset: BTreeMap<String, u64> = BTreeMap::new();
    for r in counts {
        *per_dataset.entry(r["dataset"].as_str().unwrap().to_owned()).or_default() += r["sequences"].as_u64().unwrap();
    }
    assert_eq!(per_dataset.values().copied().collect::<Vec<_>>(), [3, 3, 3]);
    // contact share per hand, computed here from in_contact / hand_present
    for row in report["contact_share"]["rows"].as_array().unwrap() {
        let (dataset, split) = (row["dataset"].as_str().unwrap(), row["split"].as_str().unwrap());
        let (mut contact, mut present) = ([0u64; 2], [0u64; 2]);
        for b in frames_of(dataset) {
            let ids = b.column_by_name("sequence_id").unwrap().as_string::<i32>().clone();
            let c = b.column_by_name("in_contact").unwrap().as_fixed_size_list().clone();
            let p = b.column_by_name("hand_present").unwrap().as_fixed_size_list().clone();
            for i in 0..b.num_rows() {
                let seq_split =
                    if ids.value(i).contains("/s10/") || ids.value(i).contains("_N07_") { "test" } else { "train" };
                if seq_split != split {
                    continue;
                }
                for h in 0..2 {
                    contact[h] += u64::from(c.value(i).as_boolean().value(h));
                    present[h] += u64::from(p.value(i).as_boolean().value(h));
                }
            }
        }
        for (h, key) in [(0, "left_share"), (1, "right_share")] {
            if present[h] == 0 {
                assert!(row[key].is_null(), "{dataset}/{split} {key}");
            } else {
                let want = contact[h] as f64 / present[h] as f64;
                assert!((row[key].as_f64().unwrap() - want).abs() < 1e-12, "{dataset}/{split} {key}");
            }
        }
    }
    // clip lengths: the longest ARCTIC clip is the sample script's longest contact span
    let facts: serde_json::Value =
        serde_json::from_slice(&std::fs::read(repo().join("data/sample_facts.json")).unwrap()).unwrap();
    let longest = facts["arctic"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["last_contact"].as_u64().unwrap() - s["first_contact"].as_u64().unwrap() + 1)
        .max()
        .unwrap();
    let arctic = report["clip_lengths"]["rows"].as_array().unwrap().iter().find(|r| r["dataset"] == "arctic").unwrap();
    assert_eq!(arctic["max_frames"].as_u64().unwrap(), longest);
    // percentiles are ordered; GRAB's label agreement is reported
    for r in report["contact_distance"]["rows"].as_array().unwrap() {
        let p = |k: &str| r[k].as_f64().unwrap();
        assert!(p("p10") <= p("p50") && p("p50") <= p("p90") && p("p90") <= p("max"));
    }
    assert!(report["label_agreement"]["rows"].as_array().unwrap().iter().any(|r| r["dataset"] == "grab"));
    assert!(report["counts"]["sql"].as_str().unwrap().contains("FROM sequences"));
}

#[test]
fn without_data_the_sample_output_is_needed() {
    let empty = std::env::temp_dir().join(format!("manidext-sql-empty-{}", std::process::id()));
    std::fs::create_dir_all(&empty).unwrap();
    let out = manidext().args(["stats"]).current_dir(&empty).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("run `manidext prep` first"));
}

#[test]
fn a_reader_that_goes_away_is_not_a_crash() {
    use std::process::Stdio;
    let mut child = manidext()
        .args(["sql", "SELECT * FROM frames", "--format", "csv", "--data"])
        .arg(output())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take()); // like `| head -0`
    let out = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!err.contains("panicked"), "{err}");
    assert!(out.status.success(), "{err}");
}
