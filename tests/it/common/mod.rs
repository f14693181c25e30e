//! Helpers shared by the CLI tests.
pub mod s3_server;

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
    // made around the stand-in hand, as the sample says (pipeline::datasets::STAND_IN_MARKER)
    std::os::unix::fs::symlink(sample_root().join("STAND_IN_HAND"), root.join("STAND_IN_HAND")).unwrap();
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

/// A child process killed when dropped, so that a failed assertion leaves none behind.
pub struct KillOnDrop(pub std::process::Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Waits until `what` holds (the child still running), up to 300 s.
pub fn wait_for(child: &mut KillOnDrop, what: &dyn Fn() -> bool) {
    let start = std::time::Instant::now();
    while !what() {
        assert!(child.0.try_wait().unwrap().is_none(), "prep ended before the point the test waits for");
        assert!(start.elapsed().as_secs() < 300, "nothing after 300 s");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
}

/// The last s10 object file of a [`replicated`] root, made a named pipe nobody writes: a
/// prep blocks there after it has written the shards before it, so a test can kill it
/// while it waits (no race with its finishing). [`Blocked::restore`] puts the file back.
pub struct Blocked {
    last: PathBuf,
    target: PathBuf,
}

pub fn block_last_object(root: &Path) -> Blocked {
    let mut objects: Vec<PathBuf> = std::fs::read_dir(root.join("raw_seqs/s10"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.to_string_lossy().ends_with(".object.npy"))
        .collect();
    objects.sort();
    let last = objects.pop().unwrap();
    let target = std::fs::read_link(&last).unwrap();
    std::fs::remove_file(&last).unwrap();
    assert!(std::process::Command::new("mkfifo").arg(&last).status().unwrap().success(), "mkfifo");
    Blocked { last, target }
}

impl Blocked {
    pub fn restore(self) {
        std::fs::remove_file(&self.last).unwrap();
        std::os::unix::fs::symlink(&self.target, &self.last).unwrap();
    }
}

/// How many finished shards a prep's journal (`.prep-journal.json`) lists; 0 while it is
/// absent or half written.
pub fn journal_shards(journal: &Path) -> usize {
    let j: serde_json::Value =
        std::fs::read(journal).ok().and_then(|t| serde_json::from_slice(&t).ok()).unwrap_or_default();
    j["shards"].as_array().map_or(0, Vec::len)
}

/// A folder of the real research data in `../shared/data/` beside the repository
/// (`MANIDEXT_REAL_DATA` names another place), or `None` with a one-line message saying the
/// test is skipped. The data is licensed for research and never copied into the project.
pub fn real_data(name: &str) -> Option<PathBuf> {
    let base =
        std::env::var_os("MANIDEXT_REAL_DATA").map(PathBuf::from).unwrap_or_else(|| repo().join("../shared/data"));
    let dir = base.join(name);
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!("skipped: no real data at {} (set MANIDEXT_REAL_DATA)", dir.display());
        None
    }
}

/// An ARCTIC root of symlinks to `sequences` (`sNN/<name>`, both files each) of `arctic` and
/// its templates: a few real sequences without copying them.
pub fn arctic_subset(arctic: &Path, sequences: &[&str], into: &Path) -> PathBuf {
    let root = into.join("arctic");
    std::fs::create_dir_all(&root).unwrap();
    std::os::unix::fs::symlink(arctic.join("meta"), root.join("meta")).unwrap();
    for s in sequences {
        let (subject, name) = s.split_once('/').unwrap();
        let dir = root.join("raw_seqs").join(subject);
        std::fs::create_dir_all(&dir).unwrap();
        for ext in ["mano.npy", "object.npy"] {
            let file = format!("{name}.{ext}");
            std::os::unix::fs::symlink(arctic.join("raw_seqs").join(subject).join(&file), dir.join(&file)).unwrap();
        }
    }
    root
}
