//! One error type for every reader: it names the file, the place in the file (byte
//! offset or a path of keys) and what was expected.

use std::path::PathBuf;

/// Errors from the format readers and the typed accessors.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// The file could not be read at all.
    #[error("{}: {error}", path.display())]
    Io { path: PathBuf, error: std::io::Error },

    /// The bytes are not a valid instance of the container format.
    #[error("{format}: {message}")]
    Malformed { format: &'static str, message: String },

    /// A pickle referenced a global outside the allow-list. Nothing was executed.
    #[error(
        "pickle: global `{module}.{name}` is not on the allow-list (nothing was executed; \
         allow it explicitly only if it is plain data)"
    )]
    UnknownGlobal { module: String, name: String },

    /// A value exists but is not what the caller needs (`right.pose: expected ..., found ...`).
    #[error("{path}: expected {expected}, found {found}")]
    Unexpected { path: String, expected: String, found: String },

    /// A key is missing from a dict or an index is out of range.
    #[error("{path}: no {key} (has {available})")]
    Missing { path: String, key: String, available: String },

    /// Any of the above, inside a named file.
    #[error("{}: {inner}", file.display())]
    InFile { file: PathBuf, inner: Box<Error> },
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub fn malformed(format: &'static str, message: impl Into<String>) -> Self {
        Error::Malformed { format, message: message.into() }
    }

    /// Wraps the error with the file it came from (once: an error that already names a
    /// file is returned unchanged).
    pub fn in_file(self, file: impl Into<PathBuf>) -> Self {
        match self {
            e @ (Error::InFile { .. } | Error::Io { .. }) => e,
            e => Error::InFile { file: file.into(), inner: Box::new(e) },
        }
    }
}
