//! `torch.save` archives: a zip holding `<prefix>/data.pkl` (a protocol-2 pickle whose
//! tensors are `_rebuild_tensor_v2` calls on storages given by persistent id) and the
//! storage bytes in `<prefix>/data/<key>` (little-endian).

use super::archive::Archive;
use super::error::{Error, Result};
use super::pickle::{self, PickleOptions, StorageSource};
use super::value::Value;
use std::collections::HashMap;

struct Storages {
    members: HashMap<String, Vec<u8>>,
    total: usize,
}

impl StorageSource for Storages {
    fn storage(&self, key: &str) -> Result<&[u8]> {
        self.members.get(key).map(Vec::as_slice).ok_or_else(|| {
            Error::malformed("torch", format!("storage {key:?} is referenced but the archive has no data/{key} member"))
        })
    }

    fn total_bytes(&self) -> usize {
        self.total
    }
}

/// True when the zip looks like a torch archive (has a `*/data.pkl` member).
pub fn is_torch_archive(names: &[String]) -> bool {
    names.iter().any(|n| n == "data.pkl" || n.ends_with("/data.pkl"))
}

/// Reads a torch archive into a value tree, tensors as arrays.
pub fn read(bytes: &[u8]) -> Result<Value> {
    read_with(bytes, &PickleOptions::default())
}

pub fn read_with(bytes: &[u8], options: &PickleOptions) -> Result<Value> {
    let mut archive = Archive::new(bytes, "torch")?;
    let names = archive.names_in_order()?;
    let pkl = names
        .iter()
        .find(|n| n.as_str() == "data.pkl" || n.ends_with("/data.pkl"))
        .ok_or_else(|| Error::malformed("torch", "no */data.pkl member: not a torch.save archive"))?
        .clone();
    let prefix = &pkl[..pkl.len() - "data.pkl".len()];
    let data_dir = format!("{prefix}data/");
    let mut members = HashMap::new();
    let mut total = 0usize;
    for name in &names {
        if let Some(key) = name.strip_prefix(&data_dir) {
            if key.is_empty() || key.contains('/') {
                continue;
            }
            let bytes = archive.read(name)?;
            total += bytes.len();
            members.insert(key.to_owned(), bytes);
        }
    }
    let pickle_bytes = archive.read(&pkl)?;
    let storages = Storages { members, total };
    pickle::parse_with(&pickle_bytes, options, Some(&storages))
        .map_err(|e| Error::malformed("torch", format!("{pkl}: {e}")))
}
