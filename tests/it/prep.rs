//! `manidext prep` end to end on the embedded ARCTIC sample: outputs checked against the
//! facts the sample script recorded, byte-identical reruns, resume after a kill, and bad
//! input with and without --keep-going.

use crate::common;

use common::{KillOnDrop, block_last_object, copy_dir, journal_shards, replicated, repo, sample_root, wait_for};
use parquet::file::reader::{FileReader, SerializedFileReader};
use std::path::{Path, PathBuf};
use std::process::Command;

fn manidext() -> Command {
    Command::new(env!("CARGO_BIN_EXE_manidext"))
}

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("manidext-prep-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A config for `root` with a short embedding optimisation (the tests check prep, not
/// the embedding) and a given shard size.
fn config(dir: &Path, root: &Path, shard_mb: f64) -> PathBuf {
    let text = format!(
        "out = {out:?}\nhand_model = {hand:?}\nshard_target_mb = {shard_mb}\n[embedding_config]\ndim = 16\nsigma = 0.01\nlearning_rate = 0.01\nsteps = 150\nseed = 0\nbeta1 = 0.9\nbeta2 = 0.999\nepsilon = 1e-8\n[[dataset]]\nname = \"arctic\"\nroot = {root:?}\nbps_radius = 0.3\n",
        out = dir.join("out"),
        hand = repo().join("data/hand_model"),
    );
    let path = dir.join("prep.toml");
    std::fs::write(&path, text).unwrap();
    path
}

fn run(args: &[&str]) -> std::process::Output {
    let out = manidext().args(args).output().unwrap();
    eprintln!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    out
}

fn facts() -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(repo().join("data/sample_facts.json")).unwrap()).unwrap()
}

fn manifest(out: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(out.join("manifest.json")).unwrap()).unwrap()
}

fn sha256(path: &Path) -> String {
    use sha2::{Digest, Sha256};
    Sha256::digest(std::fs::read(path).unwrap()).iter().map(|b| format!("{b:02x}")).collect()
}

/// Every output file with its hash (manifest excluded: it records the output path).
fn snapshot(out: &Path) -> Vec<(String, String)> {
    let mut files = Vec::new();
    let mut stack = vec![out.to_owned()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else if !p.ends_with("manifest.json") && !p.ends_with(".prep-journal.json") {
                files.push((p.strip_prefix(out).unwrap().to_string_lossy().into_owned(), sha256(&p)));
            }
        }
    }
    files.sort();
    files
}

#[test]
fn prep_sample_matches_the_recorded_contact_frames() {
    let dir = temp("sample");
    let cfg = config(&dir, &sample_root(), 256.0);
    let out = run(&["prep", "--config", cfg.to_str().unwrap()]);
    assert!(out.status.success());
    let out_dir = dir.join("out");
    let m = manifest(&out_dir);
    // each kept sequence is its first..last contact frame, as the sample script found them
    let facts = facts();
    let mut expected_frames = 0u64;
    for seq in facts["arctic"].as_array().unwrap() {
        expected_frames += seq["last_contact"].as_u64().unwrap() - seq["first_contact"].as_u64().unwrap() + 1;
    }
    assert_eq!(m["frames"].as_u64().unwrap(), expected_frames);
    assert_eq!(m["sequences"].as_u64().unwrap(), 3);
    let mut rows = 0;
    for shard in m["shards"].as_array().unwrap() {
        let path = out_dir.join(shard["path"].as_str().unwrap());
        assert_eq!(sha256(&path), shard["sha256"].as_str().unwrap(), "checksum of {}", path.display());
        let reader = SerializedFileReader::new(std::fs::File::open(&path).unwrap()).unwrap();
        let meta = reader.metadata();
        rows += meta.file_metadata().num_rows() as u64;
        let kv: Vec<String> =
            meta.file_metadata().key_value_metadata().unwrap().iter().map(|k| k.key.clone()).collect();
        for key in
            ["manidext.schema_version", "manidext.config_hash", "manidext.embedding_hash", "manidext.bps_basis_hash"]
        {
            assert!(kv.iter().any(|k| k == key), "{key} missing from {}", path.display());
        }
    }
    assert_eq!(rows, expected_frames);
    assert!(m["inputs"].as_array().unwrap().len() >= 6);
    assert!(
        out_dir.join("sequences.parquet").is_file()
            && out_dir.join("objects.parquet").is_file()
            && out_dir.join("bps_basis.parquet").is_file()
    );
    assert!(
        !out_dir.join("frames/dataset=arctic/split=test").read_dir().unwrap().any(|e| e
            .unwrap()
            .path()
            .extension()
            .unwrap()
            == "partial")
    );
    assert!(out_dir.join("frames/dataset=arctic/split=test/part-00000.parquet").is_file(), "s10 is the test split");

    // sequences.parquet points at each sequence's shard, row group and first row
    let reader = SerializedFileReader::new(std::fs::File::open(out_dir.join("sequences.parquet")).unwrap()).unwrap();
    let mut checked = 0;
    for row in reader.get_row_iter(None).unwrap() {
        let row = row.unwrap();
        let get =
            |name: &str| row.get_column_iter().find(|(n, _)| n.as_str() == name).map(|(_, f)| f.to_string()).unwrap();
        let id = get("sequence_id").trim_matches('"').to_owned();
        let shard = get("shard").trim_matches('"').to_owned();
        let row_group: usize = get("row_group").parse().unwrap();
        let first_row: u64 = get("first_row").parse().unwrap();
        let frames: u64 = get("frames").parse().unwrap();
        let clip_start: u64 = get("clip_start").parse().unwrap();
        let seq = facts["arctic"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| id.ends_with(s["file"].as_str().unwrap().trim_start_matches("raw_seqs/")))
            .unwrap();
        assert_eq!(clip_start, seq["first_contact"].as_u64().unwrap(), "{id}");
        let shard_reader = SerializedFileReader::new(std::fs::File::open(out_dir.join(&shard)).unwrap()).unwrap();
        let rows_before: i64 = (0..row_group).map(|g| shard_reader.metadata().row_group(g).num_rows()).sum();
        assert!(rows_before as u64 <= first_row, "{id}: row group starts before the sequence");
        let group = shard_reader.get_row_group(row_group).unwrap();
        let offset = (first_row - rows_before as u64) as usize;
        let mut rows = group.get_row_iter(None).unwrap().skip(offset);
        let first = rows.next().unwrap().unwrap();
        let first_id = first.get_column_iter().find(|(n, _)| n.as_str() == "sequence_id").unwrap().1.to_string();
        assert_eq!(first_id.trim_matches('"'), id);
        let source_frame = first.get_column_iter().find(|(n, _)| n.as_str() == "source_frame").unwrap().1.to_string();
        assert_eq!(source_frame.parse::<u64>().unwrap(), clip_start);
        assert!(frames > 0);
        checked += 1;
    }
    assert_eq!(checked, 3);
}

#[test]
fn output_is_byte_identical_across_runs_and_thread_counts() {
    let dir = temp("identical");
    let cfg = config(&dir, &sample_root(), 0.4);
    assert!(
        run(&["prep", "--config", cfg.to_str().unwrap(), "--jobs", "1", "--out", dir.join("a").to_str().unwrap()])
            .status
            .success()
    );
    assert!(
        run(&["prep", "--config", cfg.to_str().unwrap(), "--jobs", "2", "--out", dir.join("b").to_str().unwrap()])
            .status
            .success()
    );
    assert!(
        run(&["prep", "--config", cfg.to_str().unwrap(), "--jobs", "2", "--out", dir.join("c").to_str().unwrap()])
            .status
            .success()
    );
    let (a, b, c) = (snapshot(&dir.join("a")), snapshot(&dir.join("b")), snapshot(&dir.join("c")));
    assert!(a.len() >= 6, "{a:?}");
    assert_eq!(a, b, "--jobs 1 vs --jobs 2");
    assert_eq!(b, c, "two runs");
    assert_eq!(manifest(&dir.join("a"))["shards"], manifest(&dir.join("b"))["shards"]);
}

#[test]
fn resume_after_a_kill_gives_the_uninterrupted_output() {
    let dir = temp("resume");
    let root = replicated(&dir, 6);
    let cfg = config(&dir, &root, 0.5);
    let whole = dir.join("whole");
    assert!(
        run(&["prep", "--config", cfg.to_str().unwrap(), "--jobs", "1", "--out", whole.to_str().unwrap()])
            .status
            .success()
    );
    // the interrupted run: prep blocks on the last sequence's object file after it has
    // written the shards before it, and is killed while it waits
    let blocked = block_last_object(&root);
    // the same embedding, so that the interrupted run does not compute it again
    let killed = dir.join("killed");
    std::fs::create_dir_all(&killed).unwrap();
    std::fs::copy(whole.join("hand_embedding.parquet"), killed.join("hand_embedding.parquet")).unwrap();
    let mut child = KillOnDrop(
        manidext()
            .args(["prep", "--config", cfg.to_str().unwrap(), "--jobs", "1", "--out", killed.to_str().unwrap()])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    let journal = killed.join(".prep-journal.json");
    wait_for(&mut child, &|| journal_shards(&journal) > 0);
    // the journal is written after each shard; give prep time to block on the pipe
    std::thread::sleep(std::time::Duration::from_millis(500));
    assert!(child.0.try_wait().unwrap().is_none(), "prep is waiting on the pipe");
    drop(child);
    blocked.restore();
    assert!(!killed.join("manifest.json").exists(), "no manifest after a kill");
    // what a kill inside an atomic write leaves (whether this one did depends on timing)
    std::fs::write(killed.join("..prep-journal.json.4242-7.partial"), b"{\"shards\"").unwrap();
    std::fs::write(killed.join(".sequences.parquet.4242-8.partial"), b"PAR1").unwrap();
    let out =
        run(&["prep", "--config", cfg.to_str().unwrap(), "--jobs", "1", "--out", killed.to_str().unwrap(), "--resume"]);
    assert!(out.status.success());
    assert!(String::from_utf8_lossy(&out.stdout).contains("resumed with"), "resume kept the finished shards");
    assert_eq!(snapshot(&killed), snapshot(&whole));
}

#[test]
fn bad_sequences_stop_the_run_or_are_skipped_with_keep_going() {
    let dir = temp("bad");
    let root = dir.join("arctic");
    copy_dir(&sample_root(), &root);
    let raw = root.join("raw_seqs/s01");
    let original_mano = std::fs::read(raw.join("box_use_01.mano.npy")).unwrap();
    let original_object = std::fs::read(raw.join("box_use_01.object.npy")).unwrap();
    // truncated object file
    std::fs::write(raw.join("box_use_02.mano.npy"), &original_mano).unwrap();
    std::fs::write(raw.join("box_use_02.object.npy"), &original_object[..original_object.len() - 100]).unwrap();
    // NaN in the object trajectory (f32 payload: overwrite the last value)
    let mut nan = original_object.clone();
    let n = nan.len();
    nan[n - 4..].copy_from_slice(&f32::NAN.to_le_bytes());
    std::fs::write(raw.join("box_use_03.mano.npy"), &original_mano).unwrap();
    std::fs::write(raw.join("box_use_03.object.npy"), &nan).unwrap();
    // frame counts that disagree: another sequence's (90-frame) object file
    std::fs::write(raw.join("box_use_04.mano.npy"), &original_mano).unwrap();
    std::fs::copy(raw.join("ketchup_grab_01.object.npy"), raw.join("box_use_04.object.npy")).unwrap();
    // missing template
    std::fs::write(raw.join("teapot_use_01.mano.npy"), &original_mano).unwrap();
    std::fs::write(raw.join("teapot_use_01.object.npy"), &original_object).unwrap();
    // an unknown pickle global in the hand file (np.save writes protocol 4: the module
    // and name are SHORT_BINUNICODE strings before STACK_GLOBAL)
    let text = original_mano.clone();
    let needle = b"\x8c\x16numpy._core.multiarray\x94\x8c\x0c_reconstruct";
    let at = text.windows(needle.len()).position(|w| w == needle).expect("a STACK_GLOBAL of numpy");
    let mut evil = text[..at].to_vec();
    evil.extend_from_slice(b"\x8c\x16multiprocessing.shared\x94\x8c\x0ccheck_output");
    evil.extend_from_slice(&text[at + needle.len()..]);
    std::fs::write(raw.join("box_use_05.mano.npy"), &evil).unwrap();
    std::fs::write(raw.join("box_use_05.object.npy"), &original_object).unwrap();

    let cfg = config(&dir, &root, 256.0);
    let out_dir = dir.join("out");
    let stop = run(&["prep", "--config", cfg.to_str().unwrap()]);
    assert!(!stop.status.success());
    let err = String::from_utf8_lossy(&stop.stderr);
    // the run stops at the first bad sequence in id order (the writer reports in that order
    // whatever --jobs), the truncated box_use_02, never at the good box_use_01
    assert!(err.contains("box_use_02.object.npy"), "{err}");
    assert!(!err.contains("box_use_01."), "{err}");
    assert!(!out_dir.join("manifest.json").exists());
    let partials = walk(&out_dir).into_iter().filter(|p| p.extension().is_some_and(|e| e == "partial")).count();
    assert_eq!(partials, 0, "nothing half-written");

    let keep = run(&["prep", "--config", cfg.to_str().unwrap(), "--keep-going"]);
    assert_eq!(keep.status.code(), Some(3));
    let m = manifest(&out_dir);
    let skipped: Vec<(String, String)> = m["skipped"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| (s["id"].as_str().unwrap().to_owned(), s["reason"].as_str().unwrap().to_owned()))
        .collect();
    let reason = |id: &str| {
        skipped
            .iter()
            .find(|s| s.0 == id)
            .map(|s| s.1.clone())
            .unwrap_or_else(|| panic!("{id} not skipped: {skipped:?}"))
    };
    assert!(reason("arctic/s01/box_use_02").contains("box_use_02.object.npy"));
    assert!(reason("arctic/s01/box_use_03").contains("finite"));
    assert!(reason("arctic/s01/box_use_04").contains("frames"));
    assert!(reason("arctic/s01/teapot_use_01").contains("teapot"));
    assert!(reason("arctic/s01/box_use_05").contains("multiprocessing.shared.check_output"));
    assert_eq!(m["sequences"].as_u64().unwrap(), 3, "the good sequences completed");

    // an empty folder is an error that says what is missing
    let empty = dir.join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let cfg = config(&dir, &empty, 256.0);
    let out = run(&["prep", "--config", cfg.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("raw_seqs"));
}

fn walk(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_owned()];
    while let Some(d) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else { continue };
        for e in entries {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p);
            }
        }
    }
    out
}

#[test]
fn shard_subsets_partition_the_sequences() {
    let dir = temp("shards");
    let cfg = config(&dir, &sample_root(), 256.0);
    let mut seen: Vec<String> = Vec::new();
    for i in 0..2 {
        let out = dir.join(format!("part{i}"));
        assert!(
            run(&[
                "prep",
                "--config",
                cfg.to_str().unwrap(),
                "--shard",
                &format!("{i}/2"),
                "--out",
                out.to_str().unwrap()
            ])
            .status
            .success()
        );
        let m = manifest(&out);
        assert_eq!(m["shard_of"], format!("{i}/2"));
        for s in m["shards"].as_array().unwrap() {
            seen.extend(s["sequences"].as_array().unwrap().iter().map(|x| x.as_str().unwrap().to_owned()));
        }
    }
    seen.sort();
    assert_eq!(
        seen,
        ["arctic/s01/box_use_01", "arctic/s01/ketchup_grab_01", "arctic/s10/box_grab_01"],
        "each sequence in exactly one subset"
    );
    assert!(!run(&["prep", "--config", cfg.to_str().unwrap(), "--shard", "2/2"]).status.success());
}

/// First..last in-contact frame (either hand closer than 5 mm) of the sample script's
/// per-frame distances, at every `step`-th frame.
fn expected_clip(seq: &serde_json::Value, step: usize) -> (usize, usize) {
    let hands: Vec<Vec<f64>> = seq["min_distance"]
        .as_object()
        .unwrap()
        .values()
        .map(|v| v.as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect())
        .collect();
    let frames = hands[0].len();
    let contact: Vec<usize> =
        (0..frames).step_by(step).filter(|&k| hands.iter().any(|h| h[k] < 0.005)).map(|k| k / step).collect();
    (contact[0], *contact.last().unwrap())
}

#[test]
fn all_three_datasets_land_in_one_output() {
    use arrow_array::{Array, BooleanArray, FixedSizeListArray, Float32Array};
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    let dir = temp("three");
    let text = format!(
        "out = {out:?}\nhand_model = {hand:?}\n[embedding_config]\ndim = 16\nsigma = 0.01\nlearning_rate = 0.01\nsteps = 150\nseed = 0\nbeta1 = 0.9\nbeta2 = 0.999\nepsilon = 1e-8\n\
         [[dataset]]\nname = \"arctic\"\nroot = {arctic:?}\nbps_radius = 0.3\n\
         [[dataset]]\nname = \"grab\"\nroot = {grab:?}\nbps_radius = 0.1\nfps = 30\n\
         [[dataset]]\nname = \"hoi4d\"\nroot = {hoi4d:?}\nbps_radius = 0.1\n",
        out = dir.join("out"),
        hand = repo().join("data/hand_model"),
        arctic = sample_root(),
        grab = repo().join("data/sample/grab"),
        hoi4d = repo().join("data/sample/hoi4d"),
    );
    let cfg = dir.join("prep.toml");
    std::fs::write(&cfg, text).unwrap();
    let out = run(&["prep", "--config", cfg.to_str().unwrap()]);
    assert!(out.status.success());
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("grab: the dataset's contact labels agree with the geometric contact on"), "{stdout}");
    let out_dir = dir.join("out");
    let m = manifest(&out_dir);
    let facts = facts();
    let mut expected = 0;
    for (dataset, step) in [("arctic", 1), ("grab", 4), ("hoi4d", 1)] {
        for seq in facts[dataset].as_array().unwrap() {
            let (first, last) = expected_clip(seq, step);
            expected += last - first + 1;
        }
    }
    assert_eq!(m["sequences"].as_u64().unwrap(), 9);
    assert_eq!(m["frames"].as_u64().unwrap() as usize, expected);
    let bps: serde_json::Map<_, _> = m["bps_basis"].as_object().unwrap().clone();
    assert_eq!(bps.len(), 3, "one BPS basis per dataset");
    for part in
        ["dataset=arctic/split=test", "dataset=grab/split=train", "dataset=grab/split=test", "dataset=hoi4d/split=test"]
    {
        assert!(out_dir.join("frames").join(part).join("part-00000.parquet").is_file(), "{part}");
    }
    // per-frame columns of the new sources
    for (part, present, labels) in
        [("dataset=hoi4d/split=train", [false, true], false), ("dataset=grab/split=train", [true, true], true)]
    {
        let file = std::fs::File::open(out_dir.join("frames").join(part).join("part-00000.parquet")).unwrap();
        for batch in ParquetRecordBatchReaderBuilder::try_new(file).unwrap().build().unwrap() {
            let batch = batch.unwrap();
            let list = batch.column_by_name("hand_present").unwrap();
            let list = list.as_any().downcast_ref::<FixedSizeListArray>().unwrap();
            let bits = list.values().as_any().downcast_ref::<BooleanArray>().unwrap();
            let distance = batch.column_by_name("min_distance").unwrap();
            let distance = distance.as_any().downcast_ref::<FixedSizeListArray>().unwrap();
            let distance = distance.values().as_any().downcast_ref::<Float32Array>().unwrap();
            for row in 0..batch.num_rows() {
                assert_eq!([bits.value(2 * row), bits.value(2 * row + 1)], present, "{part} row {row}");
                for (h, &here) in present.iter().enumerate() {
                    assert_eq!(distance.value(2 * row + h).is_nan(), !here, "{part} row {row} hand {h}");
                }
            }
            let dc = batch.column_by_name("dataset_contact").unwrap();
            assert_eq!(dc.null_count(), if labels { 0 } else { batch.num_rows() }, "{part}: dataset_contact");
        }
    }
    // sequences: rates, shape sources, residuals
    let seqs = std::fs::File::open(out_dir.join("sequences.parquet")).unwrap();
    let reader = SerializedFileReader::new(seqs).unwrap();
    let mut grab = 0;
    for row in reader.get_row_iter(None).unwrap() {
        let row = row.unwrap();
        let get =
            |name: &str| row.get_column_iter().find(|(n, _)| n.as_str() == name).map(|(_, f)| f.to_string()).unwrap();
        let dataset = get("dataset").trim_matches('"').to_owned();
        match dataset.as_str() {
            "grab" => {
                grab += 1;
                assert_eq!((get("fps"), get("source_fps")), ("30.0".into(), "120.0".into()));
                assert!(get("shape_source").starts_with("\"vtemp"));
                let agreement: f64 = get("contact_agreement").parse().unwrap();
                assert!(agreement > 0.9 && agreement <= 1.0, "{agreement}");
            }
            "hoi4d" => {
                let residual: f64 = get("articulation_residual").parse().unwrap();
                assert!(residual < 1e-4, "{residual}");
            }
            _ => assert_eq!(get("contact_agreement"), "null"),
        }
    }
    assert_eq!(grab, 3);

    // --dataset keeps one source; the other datasets' shards do not linger
    let only = run(&["prep", "--config", cfg.to_str().unwrap(), "--dataset", "grab"]);
    assert!(only.status.success());
    assert!(!out_dir.join("frames/dataset=arctic").exists(), "stale shards removed");
    assert_eq!(manifest(&out_dir)["sequences"].as_u64().unwrap(), 3);
}

#[test]
fn broken_grab_and_hoi4d_sequences_are_skipped_with_keep_going() {
    let fixtures = repo().join("pipeline/tests/fixtures/bad_sources");
    let cases: serde_json::Value =
        serde_json::from_slice(&std::fs::read(fixtures.join("cases.json")).unwrap()).unwrap();
    for dataset in ["grab", "hoi4d"] {
        let dir = temp(&format!("bad-{dataset}"));
        let cfg = config(&dir, &sample_root(), 256.0);
        let input = fixtures.join(dataset);
        let args =
            ["prep", "--config", cfg.to_str().unwrap(), "--dataset", dataset, "--input", input.to_str().unwrap()];
        // without --keep-going the first bad sequence stops the run, nothing is written
        let stop = run(&args);
        assert!(!stop.status.success());
        assert!(!dir.join("out/manifest.json").exists());
        let keep = run(&[&args[..], &["--keep-going"]].concat());
        assert_eq!(keep.status.code(), Some(3), "{dataset}");
        let m = manifest(&dir.join("out"));
        let skipped = m["skipped"].as_array().unwrap();
        let expected: Vec<(&String, &serde_json::Value)> =
            cases.as_object().unwrap().iter().filter(|(id, _)| id.starts_with(dataset)).collect();
        assert_eq!(skipped.len(), expected.len(), "{dataset}: {skipped:?}");
        for (id, case) in expected {
            let s = skipped.iter().find(|s| s["id"] == id.as_str()).unwrap_or_else(|| panic!("{id} not skipped"));
            let reason = s["reason"].as_str().unwrap();
            assert!(reason.contains(case["field"].as_str().unwrap()), "{id}: {reason}");
        }
        assert_eq!(m["sequences"].as_u64().unwrap(), 0);
    }
}

#[test]
fn resume_with_another_hand_model_redoes_every_shard() {
    let dir = temp("hand-model");
    let cfg = config(&dir, &sample_root(), 256.0);
    let out = dir.join("out");
    assert!(run(&["prep", "--config", cfg.to_str().unwrap()]).status.success());
    let before = manifest(&out);
    // the left-hand shapedirs fix changes the model's content: nothing of the first run is kept
    let resumed = run(&["prep", "--config", cfg.to_str().unwrap(), "--resume", "--hand-model-fix"]);
    assert!(resumed.status.success());
    let said = format!("{}{}", String::from_utf8_lossy(&resumed.stdout), String::from_utf8_lossy(&resumed.stderr));
    assert!(said.contains("every sequence is redone"), "{said}");
    assert!(!said.contains("resumed with"), "{said}");
    let after = manifest(&out);
    assert_ne!(before["hand_model_hash"], after["hand_model_hash"]);
    assert_ne!(before["config_hash"], after["config_hash"]);
    assert!(after["config"]["left_shapedirs_fix"].as_bool().unwrap());
    // the same as a fresh run with the fixed model
    let fresh = dir.join("fresh");
    assert!(
        run(&["prep", "--config", cfg.to_str().unwrap(), "--hand-model-fix", "--out", fresh.to_str().unwrap()])
            .status
            .success()
    );
    assert_eq!(snapshot(&out), snapshot(&fresh));
    let shards = |m: &serde_json::Value| -> Vec<String> {
        m["shards"].as_array().unwrap().iter().map(|s| s["sha256"].as_str().unwrap().to_owned()).collect()
    };
    assert!(shards(&before).iter().zip(shards(&after)).all(|(a, b)| *a != b), "every shard was rewritten");
}

#[test]
fn a_missing_input_fails_before_any_expensive_work() {
    let dir = temp("missing-input");
    let cfg = config(&dir, &sample_root(), 256.0);
    let out = dir.join("never");
    let result = run(&[
        "prep",
        "--config",
        cfg.to_str().unwrap(),
        "--dataset",
        "arctic",
        "--input",
        "/nonexistent/arctic",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!result.status.success());
    assert!(String::from_utf8_lossy(&result.stderr).contains("/nonexistent/arctic"));
    // sources are checked before the hand embedding is computed: nothing was written
    assert!(!out.exists(), "no output folder, no embedding");
}

#[test]
fn grab_without_templates_stops_or_with_allow_mean_shape_says_so() {
    let dir = temp("mean-shape");
    let root = dir.join("grab");
    copy_dir(&repo().join("data/sample/grab"), &root);
    std::fs::remove_dir_all(root.join("tools/subject_meshes")).unwrap();
    let write = |allow: bool| {
        let text = format!(
            "out = {out:?}\nhand_model = {hand:?}\n[embedding_config]\ndim = 16\nsigma = 0.01\nlearning_rate = 0.01\nsteps = 150\nseed = 0\nbeta1 = 0.9\nbeta2 = 0.999\nepsilon = 1e-8\n[[dataset]]\nname = \"grab\"\nroot = {root:?}\nbps_radius = 0.1\nallow_mean_shape = {allow}\n",
            out = dir.join("out"),
            hand = repo().join("data/hand_model"),
        );
        let path = dir.join(format!("grab-{allow}.toml"));
        std::fs::write(&path, text).unwrap();
        path
    };
    let refused = run(&["prep", "--config", write(false).to_str().unwrap()]);
    assert!(!refused.status.success());
    let text = String::from_utf8_lossy(&refused.stderr);
    assert!(text.contains("subject_meshes") && text.contains("allow_mean_shape"), "{text}");
    let allowed = run(&["prep", "--config", write(true).to_str().unwrap()]);
    assert!(allowed.status.success());
    let said = String::from_utf8_lossy(&allowed.stdout);
    assert_eq!(said.matches("MANO's mean shape").count(), 3, "the summary names each sequence: {said}");
    let m = manifest(&dir.join("out"));
    let notes: Vec<&str> = m["notes"].as_array().unwrap().iter().map(|n| n.as_str().unwrap()).collect();
    assert_eq!(notes.iter().filter(|n| n.contains("MANO's mean shape")).count(), 3, "{notes:?}");
    assert!(m["hand_templates"].as_object().unwrap().is_empty());
}

/// Real captures meet the stand-in hand: prep refuses in one line that names --hand-model,
/// before any work. The sample's own roots say they were made with it (STAND_IN_HAND) and stay
/// allowed; a copy of the sample without that file is refused like real data. With the real
/// ARCTIC and MANO present, the same for a real sequence, which the real MANO then preps.
#[test]
fn the_stand_in_hand_is_refused_on_real_inputs() {
    let dir = temp("stand-in");
    let cfg = config(&dir, &sample_root(), 256.0);
    let unmarked = dir.join("unmarked");
    copy_dir(&sample_root(), &unmarked);
    std::fs::remove_file(unmarked.join("STAND_IN_HAND")).unwrap();
    let refused = |input: &Path, extra: &[&str]| {
        let out = dir.join("never");
        let args =
            ["prep", "--config", cfg.to_str().unwrap(), "--dataset", "arctic", "--input", input.to_str().unwrap()];
        let result = run(&[&args[..], &["--out", out.to_str().unwrap()], extra].concat());
        assert!(!result.status.success());
        let said = String::from_utf8_lossy(&result.stderr).into_owned();
        let line = said.lines().find(|l| l.contains("stand-in")).unwrap_or_else(|| panic!("{said}"));
        assert!(line.contains("--hand-model") && line.contains(input.to_str().unwrap()), "{line}");
        assert!(!out.exists(), "refused before any work");
    };
    refused(&unmarked, &[]);
    // the sample itself, with its marker: prepped with the stand-in
    let ok = run(&["prep", "--config", cfg.to_str().unwrap(), "--dataset", "arctic"]);
    assert!(ok.status.success());
    let (Some(arctic), Some(mano)) = (common::real_data("arctic"), common::real_data("mano")) else { return };
    let real = common::arctic_subset(&arctic, &["s01/box_grab_01"], &dir.join("real"));
    refused(&real, &[]);
    let out = dir.join("real-out");
    let prepped = run(&[
        "prep",
        "--config",
        cfg.to_str().unwrap(),
        "--dataset",
        "arctic",
        "--input",
        real.to_str().unwrap(),
        "--hand-model",
        mano.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(prepped.status.success());
    assert_eq!(manifest(&out)["sequences"].as_u64().unwrap(), 1, "the real sequence kept with the real MANO");
}

/// data/configs/arctic_real.toml takes its root and hand model from ARCTIC_ROOT and
/// MANO_DIR; unset, prep names the variable and the flag that replaces it.
#[test]
fn the_real_arctic_config_reads_its_paths_from_the_environment() {
    let dir = temp("env");
    let cfg = repo().join("data/configs/arctic_real.toml");
    let go = |env: &[(&str, &Path)], extra: &[&str]| {
        let mut command = manidext();
        command.env_remove("ARCTIC_ROOT").env_remove("MANO_DIR");
        for (k, v) in env {
            command.env(k, v);
        }
        let out = dir.join("never");
        let args = ["prep", "--config", cfg.to_str().unwrap(), "--out", out.to_str().unwrap()];
        let result = command.args([&args[..], extra].concat()).output().unwrap();
        assert!(!result.status.success());
        assert!(!out.exists());
        String::from_utf8_lossy(&result.stderr).into_owned()
    };
    let said = go(&[], &[]);
    assert!(
        said.contains("${MANO_DIR}") && said.contains("MANO_DIR is not set") && said.contains("--hand-model"),
        "{said}"
    );
    let hand = repo().join("data/hand_model");
    let said = go(&[("MANO_DIR", &hand)], &[]);
    assert!(said.contains("ARCTIC_ROOT is not set") && said.contains("--input"), "{said}");
    // a flag replaces the unset variable; a set one is used as the root
    let missing = Path::new("/nonexistent/arctic-from-env");
    let said = go(&[], &["--hand-model", hand.to_str().unwrap(), "--input", missing.to_str().unwrap()]);
    assert!(said.contains("/nonexistent/arctic-from-env"), "{said}");
    let said = go(&[("MANO_DIR", &hand), ("ARCTIC_ROOT", missing)], &[]);
    assert!(said.contains("/nonexistent/arctic-from-env") && !said.contains("not set"), "{said}");
}
