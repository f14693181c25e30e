//! `.npz` files: zip archives of `.npy` members, stored or deflated.

use super::archive::Archive;
use super::array::NdArray;
use super::error::{Error, Result};
use super::npy;
use super::pickle::PickleOptions;

/// Reads every member, in archive order, keyed by name without the `.npy` suffix.
pub fn read(bytes: &[u8]) -> Result<Vec<(String, NdArray)>> {
    read_with(bytes, &PickleOptions::default())
}

pub fn read_with(bytes: &[u8], options: &PickleOptions) -> Result<Vec<(String, NdArray)>> {
    let mut archive = Archive::new(bytes, "npz")?;
    let mut members = Vec::new();
    for name in archive.names_in_order()? {
        if name.ends_with('/') {
            continue;
        }
        let data = archive.read(&name)?;
        let array =
            npy::read_with(&data, options).map_err(|e| Error::malformed("npz", format!("member {name}: {e}")))?;
        let key = name.strip_suffix(".npy").unwrap_or(&name).to_owned();
        members.push((key, array));
    }
    Ok(members)
}
