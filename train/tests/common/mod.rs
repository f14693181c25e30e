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
