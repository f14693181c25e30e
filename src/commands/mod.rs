//! One file per subcommand (as cargo's `src/bin/cargo/commands/`): its flags (a `clap::Args`
//! struct) beside its glue (`run`), which calls the libraries and prints.

use std::path::{Path, PathBuf};

pub(crate) mod embed;
pub(crate) mod eval;
pub(crate) mod export;
pub(crate) mod inspect;
pub(crate) mod merge;
pub(crate) mod prep;
pub(crate) mod sample;
#[cfg(feature = "sql")]
pub(crate) mod sql;
#[cfg(feature = "sql")]
pub(crate) mod stats;
pub(crate) mod train;
pub(crate) mod verify;
pub(crate) mod view;

/// A command-line location: `file://` → a local path, `s3://` kept, bad URLs refused.
fn location(path: &Path) -> anyhow::Result<PathBuf> {
    Ok(pipeline::store::location(path)?)
}

/// A folder a command writes (a training run, a generated folder): a local folder, or
/// an `s3://` prefix worked on through a local copy in the cache (`pipeline::store::
/// mirror_dir`), filled from the bucket first and put back by [`Output::sync`] (files
/// named in `last` after the others, so that a reader that finds them finds the rest).
pub(crate) struct Output {
    /// Where the command reads and writes its files.
    pub local: PathBuf,
    remote: Option<PathBuf>,
    last: &'static [&'static str],
}

impl Output {
    /// `fresh`: the command starts the folder anew, so a bucket that already holds one is
    /// refused rather than overwritten (`--resume` continues it).
    pub fn open(path: &Path, fresh: bool, last: &'static [&'static str]) -> anyhow::Result<Output> {
        let path = location(path)?;
        if !pipeline::store::is_remote(&path) {
            return Ok(Output { local: path, remote: None, last });
        }
        let local = pipeline::store::mirror_dir(&path)?;
        if fresh {
            anyhow::ensure!(
                pipeline::store::list_files(&path)?.is_empty(),
                "{} already holds files; --resume continues the run there (nothing is overwritten)",
                path.display()
            );
            if local.exists() {
                std::fs::remove_dir_all(&local).map_err(|e| anyhow::anyhow!("{}: {e}", local.display()))?;
            }
        }
        // work done here that never reached the bucket (a failed put, a killed run) goes
        // there first; then the local copy becomes what the bucket holds
        if local.is_dir() {
            let put = pipeline::store::sync_up(&local, &path, last, false)?;
            if put > 0 {
                eprintln!("{}: {put} files of the local copy {} put back first", path.display(), local.display());
            }
        }
        let (fetched, _) = pipeline::store::mirror_into(&path, &local, true)?;
        if fetched > 0 {
            eprintln!("{}: {fetched} objects fetched into {}", path.display(), local.display());
        }
        Ok(Output { local, remote: Some(path), last })
    }

    /// Puts what changed locally into the bucket (nothing for a local folder).
    pub fn sync(&self) -> anyhow::Result<()> {
        if let Some(remote) = &self.remote {
            pipeline::store::sync_up(&self.local, remote, self.last, true)?;
        }
        Ok(())
    }
}

/// The embedded sample's files: relative to the working directory when run from the
/// repository, else next to the sources this binary was built from.
fn embedded(rel: &str) -> PathBuf {
    let local = Path::new(rel);
    if local.exists() { local.to_owned() } else { Path::new(env!("CARGO_MANIFEST_DIR")).join(rel) }
}
