//! One prep of the embedded sample (data/configs/check.toml) per test binary.
#![allow(dead_code)]

use pipeline::prep::config::PrepConfig;
use pipeline::prep::job::{self, RunOptions};
use std::path::PathBuf;
use std::sync::OnceLock;

pub fn prepared() -> PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let dir =
            std::env::temp_dir().join(format!("manidext-train-{}-{}", env!("CARGO_CRATE_NAME"), std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let config_path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data/configs/check.toml");
        let mut config = PrepConfig::load(&config_path).unwrap();
        config.out = dir.clone();
        job::run(&config, &RunOptions::default(), &mut |_| {}).unwrap();
        dir
    })
    .clone()
}

/// One batch of loader windows of `length` frames reading `columns`: for each pick, the first
/// sequence whose id starts with the prefix, from the given frame.
pub fn windows_of(
    data: &std::sync::Arc<train::data::PrepData>,
    picks: &[(&str, usize)],
    length: usize,
    columns: &[&str],
) -> Vec<train::data::Window> {
    use train::data::{Loader, LoaderOptions, WindowRef};
    let refs: Vec<WindowRef> = picks
        .iter()
        .map(|(prefix, start)| WindowRef {
            sequence: data.sequences.iter().position(|s| s.id.starts_with(prefix)).unwrap(),
            start: *start,
        })
        .collect();
    let options = LoaderOptions { length, workers: 1, prefetch: 1, cache_bytes: 0 };
    let columns = columns.iter().map(|c| c.to_string()).collect();
    Loader::new(data.clone(), columns, vec![refs], &options).next().unwrap().unwrap().windows
}
