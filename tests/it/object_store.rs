//! Prep, merge, training and SQL against a real S3-compatible server: `s3s-fs` (an S3
//! server on a folder, from crates.io), started here on 127.0.0.1 with SigV4
//! authentication and stopped after. The CLI runs as a child process that finds the
//! server through the usual `AWS_*` variables; the bucket's objects are the files below
//! the server's folder, which the tests read directly.

use crate::common;
use crate::common::s3_server;

use common::{KillOnDrop, block_last_object, copy_dir, journal_shards, replicated, repo, sample_root, wait_for};
use s3_server::{BUCKET, KEY, SECRET, Server};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn temp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("manidext-s3-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The CLI with the server's endpoint and credentials (and nothing of the caller's AWS
/// setup).
fn manidext(endpoint: SocketAddr) -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_manidext"));
    for (k, _) in std::env::vars() {
        if k.starts_with("AWS_") {
            c.env_remove(k);
        }
    }
    c.env("AWS_ACCESS_KEY_ID", KEY)
        .env("AWS_SECRET_ACCESS_KEY", SECRET)
        .env("AWS_REGION", "us-east-1")
        .env("AWS_ENDPOINT_URL", format!("http://{endpoint}"))
        .env("MANIDEXT_S3_RETRIES", "2");
    c
}

fn run(endpoint: SocketAddr, args: &[&str]) -> Output {
    let out = manidext(endpoint).args(args).output().unwrap();
    eprintln!(
        "$ manidext {}\n{}{}",
        args.join(" "),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

fn ok(endpoint: SocketAddr, args: &[&str]) -> String {
    let out = run(endpoint, args);
    assert!(out.status.success(), "manidext {} failed", args.join(" "));
    String::from_utf8(out.stdout).unwrap()
}

/// A prep config for `root` (ARCTIC) with a short embedding optimisation.
fn config(dir: &Path, root: &Path, shard_mb: f64) -> PathBuf {
    let text = format!(
        "out = {out:?}\nhand_model = {hand:?}\nshard_target_mb = {shard_mb}\n[embedding_config]\ndim = 16\nsigma = 0.01\nlearning_rate = 0.01\nsteps = 150\nseed = 0\nbeta1 = 0.9\nbeta2 = 0.999\nepsilon = 1e-8\n[[dataset]]\nname = \"arctic\"\nroot = {root:?}\nbps_radius = 0.3\n",
        out = dir.join("unused"),
        hand = repo().join("data/hand_model"),
    );
    let path = dir.join("prep.toml");
    std::fs::write(&path, text).unwrap();
    path
}

fn sha256(bytes: &[u8]) -> String {
    use sha2::{Digest, Sha256};
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

/// Every file below `dir` with its hash; the manifest without `config.out` (it names
/// where the output went); the journal, a log of how the run went, only with `journal`.
fn snapshot_with(dir: &Path, journal: bool) -> Vec<(String, String)> {
    let mut files = Vec::new();
    let mut stack = vec![dir.to_owned()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
                continue;
            }
            let rel = p.strip_prefix(dir).unwrap().to_string_lossy().into_owned();
            if rel == ".prep-journal.json" && !journal {
                continue;
            }
            let bytes = std::fs::read(&p).unwrap();
            let hash = if rel == "manifest.json" {
                let mut m: serde_json::Value = serde_json::from_slice(&bytes).unwrap();
                m["config"]["out"] = serde_json::Value::Null;
                sha256(m.to_string().as_bytes())
            } else {
                sha256(&bytes)
            };
            files.push((rel, hash));
        }
    }
    files.sort();
    files
}

fn snapshot(dir: &Path) -> Vec<(String, String)> {
    snapshot_with(dir, true)
}

/// `stats --format json` without its timings.
fn stats(endpoint: SocketAddr, data: &str) -> serde_json::Value {
    fn strip(v: &mut serde_json::Value) {
        if let Some(o) = v.as_object_mut() {
            o.remove("seconds");
            o.remove("total_seconds");
            o.values_mut().for_each(strip);
        }
    }
    let mut v: serde_json::Value =
        serde_json::from_str(&ok(endpoint, &["stats", "--data", data, "--format", "json"])).unwrap();
    strip(&mut v);
    v
}

/// The rows of a Parquet file, as JSON lines, without the named columns.
fn rows_without(path: &Path, drop: &[&str]) -> Vec<String> {
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
    let file = std::fs::File::open(path).unwrap();
    let mut lines = Vec::new();
    for batch in ParquetRecordBatchReaderBuilder::try_new(file).unwrap().build().unwrap() {
        let batch = batch.unwrap();
        let keep: Vec<usize> =
            (0..batch.num_columns()).filter(|&i| !drop.contains(&batch.schema().field(i).name().as_str())).collect();
        let batch = batch.project(&keep).unwrap();
        for r in 0..batch.num_rows() {
            let row: Vec<String> = (0..batch.num_columns())
                .map(|c| {
                    let options = arrow_cast::display::FormatOptions::default();
                    let f = arrow_cast::display::ArrayFormatter::try_new(batch.column(c).as_ref(), &options).unwrap();
                    format!("{}={}", batch.schema().field(c).name(), f.value(r))
                })
                .collect();
            lines.push(row.join(" "));
        }
    }
    lines
}

/// `train stage1` (the tiny sample config) for `steps` steps on `data` into `run`, with
/// `MANIDEXT_CACHE=cache` (the local copies of folders in the bucket).
fn train(endpoint: SocketAddr, data: &str, run: &str, steps: u64, resume: bool, cache: &Path) -> Output {
    let config = repo().join("data/configs/stage1.toml");
    let steps = steps.to_string();
    let mut args = vec!["train", "stage1", "--config", config.to_str().unwrap(), "--data", data, "--run", run];
    args.extend(["--steps", &steps]);
    if resume {
        args.push("--resume");
    }
    let out = manidext(endpoint).env("MANIDEXT_CACHE", cache).args(&args).output().unwrap();
    eprintln!(
        "$ manidext {}\n{}{}",
        args.join(" "),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Trains stage 1 for two steps on `data` into the local `run`; returns the weights' bytes.
fn train_weights(endpoint: SocketAddr, data: &str, run: &Path) -> Vec<u8> {
    let out = train(endpoint, data, run.to_str().unwrap(), 2, false, &run.with_extension("cache"));
    assert!(out.status.success());
    std::fs::read(run.join("checkpoints/step-0000002/model.safetensors")).unwrap()
}

#[test]
fn a_prep_to_the_bucket_is_the_local_prep_byte_for_byte_and_trains_and_queries_the_same() {
    let dir = temp("prep");
    let server = Server::start(&dir.join("server"));
    let cfg = config(&dir, &sample_root(), 256.0);
    let local = dir.join("local");
    ok(server.addr, &["prep", "--config", cfg.to_str().unwrap(), "--out", local.to_str().unwrap()]);
    let url = server.url("prep");
    ok(server.addr, &["prep", "--config", cfg.to_str().unwrap(), "--out", &url]);
    assert_eq!(snapshot(&server.objects("prep")), snapshot(&local), "the bucket holds the local prep's bytes");
    assert!(server.objects("prep/manifest.json").is_file());

    // SQL and the stats report read the same tables from the bucket
    assert_eq!(stats(server.addr, &url), stats(server.addr, local.to_str().unwrap()));
    let query = "SELECT dataset, split, COUNT(*) AS n, SUM(count_above(contact, 0.5)) AS c FROM frames GROUP BY dataset, split ORDER BY dataset, split";
    let sql = |data: &str| ok(server.addr, &["sql", query, "--data", data, "--format", "csv"]);
    assert_eq!(sql(&url), sql(local.to_str().unwrap()));

    // training from the bucket: bit for bit the training from the local copy
    let remote = train_weights(server.addr, &url, &dir.join("run-bucket"));
    let copied = train_weights(server.addr, local.to_str().unwrap(), &dir.join("run-local"));
    assert!(remote == copied, "the weights trained from the bucket differ from those trained from the local copy");

    // a run in the bucket: trained into it on one machine, continued from it on another
    // (another cache), bitwise the run trained locally without a break
    let run_url = server.url("runs/stage1");
    assert!(train(server.addr, &url, &run_url, 2, false, &dir.join("cache-a")).status.success());
    let first = server.objects("runs/stage1/checkpoints/step-0000002");
    assert!(first.join("state.json").is_file() && first.join("model.safetensors").is_file());
    assert!(
        server.objects("runs/stage1/run.json").is_file() && server.objects("runs/stage1/metrics.parquet").is_file()
    );
    let again = train(server.addr, &url, &run_url, 2, false, &dir.join("cache-b"));
    assert!(!again.status.success() && String::from_utf8_lossy(&again.stderr).contains("already holds files"));
    assert!(train(server.addr, &url, &run_url, 3, true, &dir.join("cache-b")).status.success());
    let whole = dir.join("run-whole");
    assert!(train(server.addr, &url, whole.to_str().unwrap(), 3, false, &dir.join("cache-c")).status.success());
    let resumed = std::fs::read(server.objects("runs/stage1/checkpoints/step-0000003/model.safetensors")).unwrap();
    assert!(resumed == std::fs::read(whole.join("checkpoints/step-0000003/model.safetensors")).unwrap());
    // its metrics read from the bucket are the object's, as read from the server's folder
    let metrics = |run: &str| ok(server.addr, &["train", "metrics", "--run", run]);
    let from_bucket = metrics(&run_url);
    assert_eq!(from_bucket.lines().count(), 4, "a header and three steps: {from_bucket}");
    assert_eq!(from_bucket, metrics(server.objects("runs/stage1").to_str().unwrap()));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn three_shard_parts_in_the_bucket_merge_into_the_unsharded_prep() {
    let dir = temp("merge");
    let server = Server::start(&dir.join("server"));
    let root = replicated(&dir, 2);
    // small shards: several per part and split, renumbered through the parts
    let cfg = config(&dir, &root, 0.5);
    let whole = dir.join("whole");
    ok(server.addr, &["prep", "--config", cfg.to_str().unwrap(), "--out", whole.to_str().unwrap()]);
    for i in 0..3 {
        let out = server.url(&format!("parts/{i}"));
        ok(server.addr, &["prep", "--config", cfg.to_str().unwrap(), "--shard", &format!("{i}/3"), "--out", &out]);
    }
    let part = |i: usize| server.url(&format!("parts/{i}"));
    let merged = server.url("merged");
    let said = ok(server.addr, &["merge", &part(2), &part(0), &part(1), "--out", &merged]);
    assert!(said.contains("merge: 3 parts"), "{said}");
    let objects = server.objects("merged");
    assert!(objects.join("manifest.json").is_file());

    // the same sequences rows (where they are aside), the same side tables' rows
    let location = ["shard", "row_group", "first_row"];
    assert_eq!(
        rows_without(&objects.join("sequences.parquet"), &location),
        rows_without(&whole.join("sequences.parquet"), &location)
    );
    for table in ["objects.parquet", "hand_templates.parquet", "bps_basis.parquet", "hand_embedding.parquet"] {
        assert_eq!(rows_without(&objects.join(table), &[]), rows_without(&whole.join(table), &[]), "{table}");
    }
    // every frame row once, in shards that the merged manifest lists with their hashes
    let m: serde_json::Value = serde_json::from_slice(&std::fs::read(objects.join("manifest.json")).unwrap()).unwrap();
    let w: serde_json::Value = serde_json::from_slice(&std::fs::read(whole.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(m["sequences"], w["sequences"]);
    assert_eq!(m["frames"], w["frames"]);
    assert_eq!(m["config_hash"], w["config_hash"]);
    assert_eq!(m["merged_from"].as_array().unwrap().len(), 3);
    for s in m["shards"].as_array().unwrap() {
        let bytes = std::fs::read(objects.join(s["path"].as_str().unwrap())).unwrap();
        assert_eq!(sha256(&bytes), s["sha256"].as_str().unwrap());
    }
    // the same stats and the same training batches (same seed: the same weights)
    assert_eq!(stats(server.addr, &merged), stats(server.addr, whole.to_str().unwrap()));
    let from_merged = train_weights(server.addr, &merged, &dir.join("run-merged"));
    let from_whole = train_weights(server.addr, whole.to_str().unwrap(), &dir.join("run-whole"));
    assert!(from_merged == from_whole, "training on the merged parts differs from training on the unsharded prep");

    // a local merge of the bucket's parts: the same rows
    let local = dir.join("merged-local");
    ok(server.addr, &["merge", &part(0), &part(1), &part(2), "--out", local.to_str().unwrap()]);
    assert_eq!(
        rows_without(&local.join("sequences.parquet"), &[]),
        rows_without(&objects.join("sequences.parquet"), &[])
    );

    // refused, naming the first difference
    let fails = |args: &[&str], wanted: &str| {
        let out = run(server.addr, args);
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(wanted), "{wanted:?} not in {err}");
        assert!(!server.objects("refused/manifest.json").exists());
    };
    let refused = server.url("refused");
    fails(&["merge", &part(0), &part(2), "--out", &refused], "shard 1/3 missing");
    fails(&["merge", &part(0), &part(0), &part(1), &part(2), "--out", &refused], "are both shard 0/3");
    fails(&["merge", whole.to_str().unwrap(), &part(0), "--out", &refused], "made without --shard");
    fails(&["merge", &part(0), &part(1), &part(2), "--out", &part(1)], "is, holds or lies inside the part");
    fails(&["merge", &part(0), &part(1), &part(2), "--out", &server.url("parts")], "is, holds or lies inside the part");
    assert!(server.objects("parts/1/manifest.json").is_file(), "a refused merge leaves its parts alone");
    // parts that together miss a sequence their sources list (their manifests say one more)
    let copies: Vec<PathBuf> = (0..3).map(|i| dir.join(format!("copy{i}"))).collect();
    for (i, c) in copies.iter().enumerate() {
        copy_dir(&server.objects(&format!("parts/{i}")), c);
        let path = c.join("manifest.json");
        let mut m: serde_json::Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
        m["planned"]["sequences"] = serde_json::json!(m["planned"]["sequences"].as_u64().unwrap() + 1);
        m["planned"]["ids_sha256"] = serde_json::json!("0".repeat(64));
        std::fs::write(&path, serde_json::to_vec_pretty(&m).unwrap()).unwrap();
    }
    let c: Vec<&str> = copies.iter().map(|p| p.to_str().unwrap()).collect();
    fails(&["merge", c[0], c[1], c[2], "--out", &refused], "but their sources list 7: a part is incomplete");
    // a part made with another setting (its manifest edited on the server's disk)
    let edited = server.objects("parts/1/manifest.json");
    let mut m: serde_json::Value = serde_json::from_slice(&std::fs::read(&edited).unwrap()).unwrap();
    m["config"]["contact_threshold"] = serde_json::json!(0.0075);
    std::fs::write(&edited, serde_json::to_vec_pretty(&m).unwrap()).unwrap();
    fails(&["merge", &part(0), &part(1), &part(2), "--out", &refused], "config contact_threshold: 0.005 vs 0.0075");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_prep_killed_mid_run_resumes_against_the_bucket_to_the_same_objects() {
    let dir = temp("resume");
    let server = Server::start(&dir.join("server"));
    let root = replicated(&dir, 6);
    let cfg = config(&dir, &root, 0.5);
    let whole = dir.join("whole");
    ok(server.addr, &["prep", "--config", cfg.to_str().unwrap(), "--jobs", "1", "--out", whole.to_str().unwrap()]);
    // prep blocks on the last sequence's object file and is killed while it waits
    let blocked = block_last_object(&root);
    let url = server.url("killed");
    let mut child = KillOnDrop(
        manidext(server.addr)
            .args(["prep", "--config", cfg.to_str().unwrap(), "--jobs", "1", "--out", &url])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap(),
    );
    let journal = server.objects("killed/.prep-journal.json");
    wait_for(&mut child, &|| journal_shards(&journal) > 0);
    std::thread::sleep(std::time::Duration::from_millis(500));
    assert!(child.0.try_wait().unwrap().is_none(), "prep is waiting on the pipe");
    drop(child);
    blocked.restore();
    assert!(!server.objects("killed/manifest.json").exists(), "no manifest after a kill");
    let said = ok(server.addr, &["prep", "--config", cfg.to_str().unwrap(), "--jobs", "1", "--out", &url, "--resume"]);
    assert!(said.contains("resumed with"), "resume kept the finished shards: {said}");
    assert_eq!(snapshot_with(&server.objects("killed"), false), snapshot_with(&whole, false));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_server_stopped_mid_write_gives_a_clear_error_and_no_manifest() {
    let dir = temp("stopped");
    let mut server = Server::start(&dir.join("server"));
    let root = replicated(&dir, 6);
    let cfg = config(&dir, &root, 0.5);
    let url = server.url("stopped");
    let mut child = KillOnDrop(
        manidext(server.addr)
            .args(["prep", "--config", cfg.to_str().unwrap(), "--jobs", "1", "--out", &url])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let frames = server.objects("stopped/frames");
    let a_shard_is_there = || {
        let mut stack = vec![frames.clone()];
        while let Some(d) = stack.pop() {
            for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
                let p = e.path();
                if p.is_dir() {
                    stack.push(p);
                } else if p.extension().is_some_and(|x| x == "parquet") {
                    return true;
                }
            }
        }
        false
    };
    wait_for(&mut child, &a_shard_is_there);
    server.stop();
    let out = std::mem::replace(&mut child.0, Command::new("true").spawn().unwrap()).wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    eprintln!("{stderr}");
    assert!(!out.status.success(), "prep went on without its server");
    let errors: Vec<&str> = stderr.lines().filter(|l| l.starts_with("error:")).collect();
    assert_eq!(errors.len(), 1, "{stderr}");
    assert!(errors[0].contains("s3://data/stopped/"), "the error names the object: {}", errors[0]);
    assert!(errors[0].contains(&server.addr.to_string()), "the error names the endpoint: {}", errors[0]);
    assert!(!server.objects("stopped/manifest.json").exists(), "no manifest");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_server_that_is_not_running_gives_one_clear_error_line() {
    let dir = temp("absent");
    // a port that nothing listens on
    let addr = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap();
    let cfg = config(&dir, &sample_root(), 256.0);
    let url = format!("s3://{BUCKET}/absent");
    let stage1 = repo().join("data/configs/stage1.toml");
    for args in [
        vec!["prep", "--config", cfg.to_str().unwrap(), "--out", &url],
        vec!["train", "stage1", "--config", stage1.to_str().unwrap(), "--data", &url, "--run", "/nonexistent/run"],
        vec!["stats", "--data", &url],
        vec!["merge", &url, "--out", "/nonexistent/merged"],
    ] {
        let out = run(addr, &args);
        assert!(!out.status.success());
        let stderr = String::from_utf8_lossy(&out.stderr);
        let errors: Vec<&str> = stderr.lines().filter(|l| l.starts_with("error:")).collect();
        assert_eq!(errors.len(), 1, "{stderr}");
        assert!(!errors[0].contains("panicked"), "{stderr}");
        assert!(errors[0].contains("s3://data/absent"), "names the location: {}", errors[0]);
        assert!(errors[0].contains(&format!("http://{addr}")), "names the endpoint: {}", errors[0]);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

/// An `https://` endpoint goes through rustls (on ring, the process's provider): a server
/// that answers plain HTTP fails the TLS handshake, as one error line naming the endpoint,
/// not a panic for want of a crypto provider.
#[test]
fn an_https_endpoint_speaks_tls_and_a_plain_server_is_one_clear_error() {
    use std::io::{Read, Write};
    let dir = temp("https");
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap();
    // what the server was sent first: a TLS ClientHello starts with the handshake record
    // type 0x16 and version 3.x
    let (sent, got) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for stream in listener.incoming().take(16) {
            let Ok(mut s) = stream else { continue };
            let mut first = [0u8; 2];
            if s.read_exact(&mut first).is_ok() {
                let _ = sent.send(first);
            }
            let _ = s.write_all(b"HTTP/1.1 400 Bad Request\r\ncontent-length: 0\r\n\r\n");
        }
    });
    let url = format!("s3://{BUCKET}/tls");
    let out = manidext(addr)
        .env("AWS_ENDPOINT_URL", format!("https://{addr}"))
        .args(["stats", "--data", &url])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    eprintln!("{stderr}");
    assert!(!out.status.success());
    let errors: Vec<&str> = stderr.lines().filter(|l| l.starts_with("error:")).collect();
    assert_eq!(errors.len(), 1, "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert!(errors[0].contains(&format!("https://{addr}")), "names the endpoint: {}", errors[0]);
    let first = got.recv_timeout(std::time::Duration::from_secs(30)).expect("the client connected");
    assert_eq!(first, [0x16, 0x03], "a TLS handshake record, not plain HTTP");
    let _ = std::fs::remove_dir_all(&dir);
}
