//! A pickle reader that executes nothing.
//!
//! The pickle virtual machine is run over an arena of nodes: containers hold node ids,
//! so shared and later-mutated objects behave as in Python (`memo` entries alias the
//! same node). Globals are checked against an allow-list the moment a pickle names
//! them; anything else is an error naming it. When the machine stops, the node graph
//! is turned into a [`Value`] tree and the allowed constructors are *interpreted*
//! (ndarray and dtype reconstruction, numpy scalars, `_codecs.encode`, sets,
//! `OrderedDict`, torch tensors from storages); other allowed classes stay
//! [`Object`]s with their arguments and state.
//!
//! Resource bounds: every opcode creates at most one node, so the arena is bounded by
//! the input length; the tree conversion has a depth limit and an expansion budget
//! (shared nodes are copied into the tree, so a "billion laughs" memo bomb is stopped);
//! length-prefixed payloads are checked against the remaining input before any
//! allocation.

mod convert;
mod globals;
mod interpret;
mod machine;
mod tree;

pub use globals::{DEFAULT_DATA_CLASSES, is_allowed};

use super::error::{Error, Result};
use super::value::Value;
use machine::Machine;
use std::collections::HashMap;
use tree::Builder;

// For the [`Object`] doc links here only: rustc reports an import used by docs alone as unused.
#[cfg(doc)]
use super::value::Object;

/// Supplies the raw bytes of storages referenced by persistent id (torch archives).
pub trait StorageSource {
    /// The bytes of storage `key` (the whole member `<prefix>/data/<key>`).
    fn storage(&self, key: &str) -> Result<&[u8]>;
    /// Total bytes of all storages (bounds how much tensor views may materialise).
    fn total_bytes(&self) -> usize;
}

/// Reader settings.
#[derive(Clone, Debug)]
pub struct PickleOptions {
    /// Extra classes (`module.qualname`) that may be instantiated as plain data objects.
    /// Nothing of them is executed: they become [`Object`] values.
    pub extra_classes: Vec<String>,
    /// Deepest nesting accepted in the resulting tree.
    pub max_depth: usize,
    /// Keep *every* global as a data object instead of refusing unknown ones. Still
    /// executes nothing; meant for `manidext inspect`, never for the dataset readers.
    pub permissive: bool,
}

impl Default for PickleOptions {
    fn default() -> Self {
        PickleOptions { extra_classes: Vec::new(), max_depth: 200, permissive: false }
    }
}

fn malformed(message: impl Into<String>) -> Error {
    Error::malformed("pickle", message)
}

/// Reads a pickle with the default allow-list and no storages.
pub fn parse(bytes: &[u8]) -> Result<Value> {
    parse_with(bytes, &PickleOptions::default(), None)
}

/// Reads a pickle. `storages` resolves torch persistent ids (see [`StorageSource`]).
pub fn parse_with(bytes: &[u8], options: &PickleOptions, storages: Option<&dyn StorageSource>) -> Result<Value> {
    let (value, _) = parse_prefix(bytes, options, storages)?;
    Ok(value)
}

/// Reads one pickle from the start of `bytes`; returns it and the number of bytes used.
pub fn parse_prefix(
    bytes: &[u8],
    options: &PickleOptions,
    storages: Option<&dyn StorageSource>,
) -> Result<(Value, usize)> {
    let mut machine = Machine {
        input: bytes,
        pos: 0,
        nodes: Vec::new(),
        stack: Vec::new(),
        marks: Vec::new(),
        memo: HashMap::new(),
        options,
    };
    let root = machine.run()?;
    let used = machine.pos;
    let storage_total = storages.map_or(0, |s| s.total_bytes());
    let mut builder = Builder {
        nodes: &machine.nodes,
        storages,
        max_depth: options.max_depth,
        // Output may exceed the input (shared dtypes, tensor views), but not by much.
        budget: bytes.len().saturating_add(storage_total).saturating_mul(16).saturating_add(64 << 20),
        visiting: vec![false; machine.nodes.len()],
    };
    let value = builder.build(root, 0)?;
    Ok((value, used))
}
