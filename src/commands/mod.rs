//! One file per subcommand (as cargo's `src/bin/cargo/commands/`): its flags (a `clap::Args`
//! struct) beside its glue (`run`), which calls the libraries and prints.

use std::path::{Path, PathBuf};

pub(crate) mod embed;
pub(crate) mod eval;
pub(crate) mod inspect;
pub(crate) mod prep;
pub(crate) mod sample;
#[cfg(feature = "sql")]
pub(crate) mod sql;
#[cfg(feature = "sql")]
pub(crate) mod stats;
pub(crate) mod train;
pub(crate) mod view;

/// The embedded sample's files: relative to the working directory when run from the
/// repository, else next to the sources this binary was built from.
fn embedded(rel: &str) -> PathBuf {
    let local = Path::new(rel);
    if local.exists() { local.to_owned() } else { Path::new(env!("CARGO_MANIFEST_DIR")).join(rel) }
}
