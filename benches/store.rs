//! Object-storage figures: prep frames/s into a bucket against into a local folder, the
//! merge of three shard parts in the bucket, and the loader's windows/s from the bucket
//! against from the local folder (cache off: every window decoded from its shard; cache
//! on: a second pass). The bucket is `s3s-fs` on 127.0.0.1 in this process (as in
//! `tests/it/object_store.rs`), so the figures measure the request path and the object
//! store's overheads, not a network.
//!
//! `cargo bench --bench store` (the embedded sample, all three datasets; its embedding is
//! taken from `out/sample/hand_embedding.parquet` when there, else computed once).
//! `BENCH_LOADER_EPOCHS` (default 20) sets the loader's plan length.

#[path = "../tests/it/common/s3_server.rs"]
mod s3_server;

use pipeline::prep::config::PrepConfig;
use pipeline::prep::job::{self, RunOptions};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;
use train::data::{self, Loader, LoaderOptions, PrepData};

fn prep(config: &PrepConfig, out: &str, shard: Option<(u64, u64)>) -> (u64, f64) {
    let mut config = config.clone();
    config.out = PathBuf::from(out);
    let options = RunOptions { shard, ..RunOptions::default() };
    let summary = job::run(&config, &options, &mut |_| {}).expect("prep");
    (summary.frames_out, summary.seconds)
}

fn loader(dir: &Path, epochs: u64) {
    let data = Arc::new(PrepData::open(dir).expect("the prep output opens"));
    let chosen: Vec<usize> = (0..data.sequences.len()).collect();
    let windows: Vec<_> =
        (0..epochs).flat_map(|e| data::epoch_plan(0, e, &chosen, |s| data.sequences[s].frames, 1, 120)).collect();
    let plan: Vec<Vec<_>> = windows.chunks_exact(32).map(|c| c.to_vec()).collect();
    let columns: Vec<String> = train::learn::stage1::COLUMNS.iter().map(|c| c.to_string()).collect();
    for cache_mb in [0usize, 2048] {
        let options = LoaderOptions { length: 120, workers: 2, prefetch: 4, cache_bytes: cache_mb << 20 };
        let started = Instant::now();
        let mut n = 0usize;
        for batch in Loader::new(data.clone(), columns.clone(), plan.clone(), &options) {
            n += batch.expect("a batch").windows.len();
        }
        let s = started.elapsed().as_secs_f64();
        println!(
            "loader {} cache {}: {n} windows in {s:.3} s = {:.0} windows/s",
            dir.display(),
            if cache_mb == 0 { "off (every window from its shard)" } else { "on" },
            n as f64 / s
        );
    }
}

fn main() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let dir = std::env::temp_dir().join(format!("manidext-bench-store-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let server = s3_server::Server::start(&dir.join("server"));
    let addr = server.addr;
    // SAFETY: set before any other thread of this process reads the environment
    unsafe {
        std::env::set_var("AWS_ACCESS_KEY_ID", s3_server::KEY);
        std::env::set_var("AWS_SECRET_ACCESS_KEY", s3_server::SECRET);
        std::env::set_var("AWS_REGION", "us-east-1");
        std::env::set_var("AWS_ENDPOINT_URL", format!("http://{addr}"));
    }
    let mut config = PrepConfig::load(&root.join("data/configs/sample.toml")).expect("the sample config");
    let cached = root.join("out/sample/hand_embedding.parquet");
    if cached.is_file() {
        config.embedding = Some(cached);
    }
    let local = dir.join("local");
    let (frames, seconds) = prep(&config, local.to_str().unwrap(), None);
    println!("prep → local folder: {frames} frames in {seconds:.2} s = {:.0} frames/s", frames as f64 / seconds);
    config.embedding = Some(local.join("hand_embedding.parquet"));
    let (frames, seconds) = prep(&config, local.to_str().unwrap(), None);
    println!(
        "prep → local folder (again): {frames} frames in {seconds:.2} s = {:.0} frames/s",
        frames as f64 / seconds
    );
    let (frames, seconds) = prep(&config, "s3://data/prep", None);
    println!("prep → s3://data/prep: {frames} frames in {seconds:.2} s = {:.0} frames/s", frames as f64 / seconds);
    let mut parts = Vec::new();
    for i in 0..3 {
        let out = format!("s3://data/parts/{i}");
        prep(&config, &out, Some((i, 3)));
        parts.push(PathBuf::from(out));
    }
    let started = Instant::now();
    let summary = pipeline::prep::merge::merge(&parts, Path::new("s3://data/merged"), &mut |_| {}).expect("merge");
    println!(
        "merge of 3 parts in the bucket: {} shards, {:.1} MB, {} sequences in {:.3} s",
        summary.shards,
        summary.bytes as f64 / 1e6,
        summary.sequences,
        started.elapsed().as_secs_f64()
    );
    let started = Instant::now();
    pipeline::prep::merge::merge(&parts, &dir.join("merged-local"), &mut |_| {}).expect("merge");
    println!("merge of the 3 bucket parts into a local folder: {:.3} s", started.elapsed().as_secs_f64());
    let epochs = std::env::var("BENCH_LOADER_EPOCHS").ok().and_then(|v| v.parse().ok()).unwrap_or(20);
    loader(&local, epochs);
    loader(Path::new("s3://data/prep"), epochs);
    let _ = std::fs::remove_dir_all(&dir);
}
