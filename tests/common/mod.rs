//! Helpers shared by the CLI tests (`mod common;`).
#![allow(dead_code)]

use std::path::{Path, PathBuf};

pub fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The embedded ARCTIC sample's root.
pub fn sample_root() -> PathBuf {
    repo().join("data/sample/arctic_data/data")
}

/// The sample replicated `copies` times under new sequence names (symlinks).
pub fn replicated(dir: &Path, copies: usize) -> PathBuf {
    let root = dir.join("arctic");
    std::os::unix::fs::symlink(sample_root().join("meta"), root.join("meta"))
        .or_else(|_| {
            std::fs::create_dir_all(&root)?;
            std::os::unix::fs::symlink(sample_root().join("meta"), root.join("meta"))
        })
        .unwrap();
    for subject in ["s01", "s10"] {
        let target = root.join("raw_seqs").join(subject);
        std::fs::create_dir_all(&target).unwrap();
        for entry in std::fs::read_dir(sample_root().join("raw_seqs").join(subject)).unwrap() {
            let path = entry.unwrap().path();
            let name = path.file_name().unwrap().to_str().unwrap().to_owned();
            let (stem, rest) = name.split_once('.').unwrap();
            let (base, number) = stem.rsplit_once('_').unwrap();
            for k in 0..copies {
                let n: usize = number.parse::<usize>().unwrap() + 10 * k;
                std::os::unix::fs::symlink(&path, target.join(format!("{base}_{n:02}.{rest}"))).unwrap();
            }
        }
    }
    root
}

/// A folder copied file by file.
pub fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let p = e.unwrap().path();
        let target = to.join(p.file_name().unwrap());
        if p.is_dir() {
            copy_dir(&p, &target);
        } else {
            std::fs::copy(&p, &target).unwrap();
        }
    }
}
