//! Readers for the containers the datasets ship, none of which executes anything:
//!
//! - [`npy`] and [`npz`]: numpy arrays (all plain dtypes, both byte orders, C and
//!   Fortran order, `|O` object arrays via the pickle reader);
//! - [`pickle`]: protocols 2–5 interpreted over an allow-list of globals;
//! - [`torch`]: `torch.save` zip archives;
//! - [`mesh`]: `.obj` and `.ply`;
//! - [`access`]: typed, path-reporting accessors over the resulting [`Value`] tree;
//! - [`inspect`]: a human-readable structure dump (`manidext inspect`).
//!
//! Every reader works on bytes in memory and never allocates more than the input
//! justifies: declared sizes are checked against what is actually there first.

pub mod access;
pub mod archive;
pub mod array;
pub mod error;
pub mod inspect;
pub mod mesh;
pub mod npy;
pub mod npz;
pub mod pickle;
pub mod torch;
pub mod trimesh;
pub mod value;

pub use access::{At, Csc, Tensor};
pub use array::{ArrayData, Dtype, Kind, NdArray};
pub use error::{Error, Result};
pub use pickle::PickleOptions;
pub use value::{Object, Value};

use std::path::Path;

/// The container a file turned out to be.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Container {
    Npy,
    Npz,
    Pickle,
    Torch,
}

impl Container {
    pub fn name(self) -> &'static str {
        match self {
            Container::Npy => "npy",
            Container::Npz => "npz",
            Container::Pickle => "pickle",
            Container::Torch => "torch archive",
        }
    }
}

/// Tells the container from the first bytes (and the member names of a zip).
pub fn detect(bytes: &[u8]) -> Result<Container> {
    if bytes.starts_with(npy::MAGIC) {
        return Ok(Container::Npy);
    }
    if bytes.starts_with(b"PK\x03\x04") || bytes.starts_with(b"PK\x05\x06") {
        let mut archive = archive::Archive::new(bytes, "zip")?;
        let names = archive.names_in_order()?;
        return Ok(if torch::is_torch_archive(&names) { Container::Torch } else { Container::Npz });
    }
    if bytes.first() == Some(&0x80) {
        return Ok(Container::Pickle);
    }
    Err(Error::malformed("file", "not a .npy, .npz, pickle or torch file (unrecognised first bytes)"))
}

/// Reads bytes of any supported container into a value tree: an `.npy` becomes an
/// array, an `.npz` a dict of arrays, a pickle or torch archive its object.
pub fn read(bytes: &[u8], options: &PickleOptions) -> Result<(Container, Value)> {
    let container = detect(bytes)?;
    let value = match container {
        Container::Npy => Value::Array(npy::read_with(bytes, options)?),
        Container::Npz => Value::Dict(
            npz::read_with(bytes, options)?.into_iter().map(|(k, a)| (Value::Str(k), Value::Array(a))).collect(),
        ),
        Container::Pickle => pickle::parse_with(bytes, options, None)?,
        Container::Torch => torch::read_with(bytes, options)?,
    };
    Ok((container, value))
}

/// Reads a file of any supported container; errors name the file.
pub fn load(path: &Path) -> Result<Value> {
    load_with(path, &PickleOptions::default()).map(|(_, v)| v)
}

pub fn load_with(path: &Path, options: &PickleOptions) -> Result<(Container, Value)> {
    let bytes = read_file(path)?;
    read_named(path, &bytes, options)
}

/// [`read`] for the bytes of the file at `path`: errors name the file, and a `.pkl` that
/// starts without a PROTO opcode (protocols 0 and 1 have none) is read as a pickle.
pub fn read_named(path: &Path, bytes: &[u8], options: &PickleOptions) -> Result<(Container, Value)> {
    let named_pickle = path.extension().and_then(|e| e.to_str()).is_some_and(|e| matches!(e, "pkl" | "pickle" | "pk"));
    if named_pickle && bytes.first() != Some(&0x80) {
        return pickle::parse_with(bytes, options, None).map(|v| (Container::Pickle, v)).map_err(|e| e.in_file(path));
    }
    read(bytes, options).map_err(|e| e.in_file(path))
}

/// `std::fs::read` with the path in the error.
pub fn read_file(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|error| Error::Io { path: path.to_owned(), error })
}
