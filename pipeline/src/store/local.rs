//! The local side: I/O errors on a path, the temporary files written beside a target
//! (and those a killed writer left), and the staging folder of an output.

use super::locations::is_remote;
use crate::formats::{Error, Result};
use crate::hex::hex;
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

pub(super) fn local_io(path: &Path) -> impl Fn(std::io::Error) -> Error + '_ {
    move |error| Error::Io { path: path.to_owned(), error }
}

/// Deletes the temporary files that a process killed in `write_atomic` left in the local
/// folder `dir` (`.name.PID-N.partial`; only those, not below). A location in a bucket has
/// none: objects are put whole. For a resume, with one writer per folder.
pub fn remove_temporaries(dir: &Path) -> Result<()> {
    if is_remote(dir) {
        return Ok(());
    }
    let entries = match std::fs::read_dir(dir) {
        Ok(entries) => entries,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(local_io(dir)(e)),
    };
    for entry in entries {
        let entry = entry.map_err(local_io(dir))?;
        let name = entry.file_name().to_string_lossy().into_owned();
        if is_temporary(&name) && entry.file_type().map_err(local_io(dir))?.is_file() {
            let path = entry.path();
            std::fs::remove_file(&path).map_err(local_io(&path))?;
        }
    }
    Ok(())
}

/// Whether `name` is one of `temp_beside`'s names: `.`, a name, `.PID-N.partial`.
fn is_temporary(name: &str) -> bool {
    let Some(rest) = name.strip_prefix('.').and_then(|r| r.strip_suffix(".partial")) else { return false };
    let Some((stem, tag)) = rest.rsplit_once('.') else { return false };
    let Some((pid, n)) = tag.split_once('-') else { return false };
    let digits = |t: &str| !t.is_empty() && t.bytes().all(|b| b.is_ascii_digit());
    !stem.is_empty() && digits(pid) && digits(n)
}

/// A temporary name beside `path` for writing it (`.name.PID-N.partial`), unique to this
/// process and call, so that processes sharing a folder (array tasks sharing a cache)
/// never write the same temporary file.
pub(super) fn temp_beside(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".{name}.{}-{}.partial", std::process::id(), unique()))
}

pub(super) fn unique() -> u64 {
    use std::sync::atomic::{AtomicU64, Ordering};
    static NEXT: AtomicU64 = AtomicU64::new(0);
    NEXT.fetch_add(1, Ordering::Relaxed)
}

/// A local folder for the temporary files of an output at `out` (beside it when local;
/// for an object store a folder of the system's temporary folder named by the output's
/// URL, emptied when a run starts and removed by [`Staging`]'s drop).
pub struct Staging {
    pub dir: PathBuf,
    owned: bool,
}

impl Staging {
    pub fn for_output(out: &Path) -> Result<Staging> {
        if !is_remote(out) {
            return Ok(Staging { dir: out.to_owned(), owned: false });
        }
        // one folder per output: a killed run's leftovers are cleared by the next run there
        let digest = Sha256::digest(out.to_string_lossy().as_bytes());
        let name = hex(&digest[..8]);
        let dir = std::env::temp_dir().join(format!("manidext-stage-{name}"));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).map_err(local_io(&dir))?;
        Ok(Staging { dir, owned: true })
    }
}

impl Drop for Staging {
    fn drop(&mut self) {
        if self.owned {
            let _ = std::fs::remove_dir_all(&self.dir);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_killed_writers_temporaries_are_removed_and_nothing_else() {
        let dir = std::env::temp_dir().join(format!("manidext-store-temps-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(dir.join("sub")).unwrap();
        // what `temp_beside` names, as a killed process leaves them
        let temp = temp_beside(&dir.join(".prep-journal.json"));
        std::fs::write(&temp, b"{").unwrap();
        std::fs::write(dir.join(".sequences.parquet.12-3.partial"), b"x").unwrap();
        let kept = [".hidden", "a.partial", ".x.partial", ".x.12.partial", ".x.1-a.partial", "sub/.y.1-2.partial"];
        for name in kept {
            std::fs::write(dir.join(name), b"keep").unwrap();
        }
        remove_temporaries(&dir).unwrap();
        assert!(!temp.exists() && !dir.join(".sequences.parquet.12-3.partial").exists());
        for name in kept {
            assert!(dir.join(name).exists(), "{name}");
        }
        remove_temporaries(&dir.join("absent")).unwrap();
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
