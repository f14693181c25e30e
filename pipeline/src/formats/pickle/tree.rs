//! Turning the machine's node graph into a [`Value`] tree, within the depth limit and
//! expansion budget; torch tensors are rebuilt from their storages here.

use super::convert::{as_usize, brief, usize_tuple};
use super::globals::{Builtin, class_name, storage_dtype};
use super::interpret::interpret;
use super::machine::{Id, Node};
use super::{StorageSource, malformed};
use crate::formats::array::{NdArray, element_count, shape_str};
use crate::formats::error::Result;
use crate::formats::value::Value;

/// Turns the node graph into a value tree, interpreting the allowed constructors.
pub(super) struct Builder<'a> {
    pub(super) nodes: &'a [Node],
    pub(super) storages: Option<&'a dyn StorageSource>,
    pub(super) max_depth: usize,
    /// Remaining expansion budget, in approximate bytes.
    pub(super) budget: usize,
    pub(super) visiting: Vec<bool>,
}

impl Builder<'_> {
    fn spend(&mut self, value: &Value) -> Result<()> {
        let cost = value.approx_size();
        self.budget = self.budget.checked_sub(cost).ok_or_else(|| {
            malformed("the pickle expands far beyond its size (shared references repeated); refusing to materialise it")
        })?;
        Ok(())
    }

    pub(super) fn build(&mut self, id: Id, depth: usize) -> Result<Value> {
        if depth > self.max_depth {
            return Err(malformed(format!("nesting deeper than {} levels", self.max_depth)));
        }
        if self.visiting[id] {
            // A cycle (trimesh's helpers point back at their mesh): cut it with a marker.
            return Ok(Value::Recursive(self.node_label(id)));
        }
        self.visiting[id] = true;
        let result = self.build_node(id, depth);
        self.visiting[id] = false;
        let value = result?;
        self.spend(&value)?;
        Ok(value)
    }

    /// What a node is, for the marker that cuts a cycle.
    fn node_label(&self, id: Id) -> String {
        match &self.nodes[id] {
            Node::Call { func, .. } => match &self.nodes[*func] {
                Node::Global { module, name, .. } => class_name(module, name),
                _ => "object".into(),
            },
            Node::List(_) => "list".into(),
            Node::Dict(_) => "dict".into(),
            Node::Set(_) => "set".into(),
            Node::Tuple(_) => "tuple".into(),
            _ => "value".into(),
        }
    }

    fn build_all(&mut self, ids: &[Id], depth: usize) -> Result<Vec<Value>> {
        ids.iter().map(|&i| self.build(i, depth + 1)).collect()
    }

    fn build_node(&mut self, id: Id, depth: usize) -> Result<Value> {
        Ok(match &self.nodes[id] {
            Node::Leaf(v) => v.clone(),
            Node::Tuple(items) => Value::Tuple(self.build_all(items, depth)?),
            Node::List(items) => Value::List(self.build_all(items, depth)?),
            Node::Set(items) => Value::Set(self.build_all(items, depth)?),
            Node::Dict(pairs) => {
                let mut out = Vec::with_capacity(pairs.len());
                for &(k, v) in pairs {
                    out.push((self.build(k, depth + 1)?, self.build(v, depth + 1)?));
                }
                Value::Dict(out)
            }
            Node::Global { module, name, .. } => Value::Class(class_name(module, name)),
            Node::Persistent(pid) => {
                let pid = self.build(*pid, depth + 1)?;
                return Err(malformed(format!(
                    "persistent id {} outside a tensor (a storage reference with no tensor around it)",
                    brief(&pid)
                )));
            }
            Node::Call { func, args, state, list_items, dict_items } => {
                let (module, name, builtin) = match &self.nodes[*func] {
                    Node::Global { module, name, builtin } => (module.clone(), name.clone(), builtin.clone()),
                    _ => unreachable!("REDUCE/NEWOBJ checked their callable"),
                };
                let arg_ids = match &self.nodes[*args] {
                    Node::Tuple(items) => items.clone(),
                    _ => unreachable!("REDUCE/NEWOBJ checked their arguments"),
                };
                if builtin == Builtin::RebuildTensor {
                    return self.rebuild_tensor(&arg_ids, depth);
                }
                let args = self.build_all(&arg_ids, depth)?;
                let state = match state {
                    Some(s) => Some(self.build(*s, depth + 1)?),
                    None => None,
                };
                let list_items = self.build_all(list_items, depth)?;
                let mut dict_out = Vec::with_capacity(dict_items.len());
                for &(k, v) in dict_items {
                    dict_out.push((self.build(k, depth + 1)?, self.build(v, depth + 1)?));
                }
                interpret(&module, &name, builtin, args, state, list_items, dict_out)?
            }
        })
    }

    /// `_rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad, hooks, ...)`.
    fn rebuild_tensor(&mut self, arg_ids: &[Id], depth: usize) -> Result<Value> {
        let bad = |m: String| malformed(format!("torch tensor: {m}"));
        let (&storage_id, rest) = arg_ids.split_first().ok_or_else(|| bad("no arguments".into()))?;
        let Node::Persistent(pid) = &self.nodes[storage_id] else {
            return Err(bad("the storage is not a persistent id".into()));
        };
        let pid = self.build(*pid, depth + 1)?;
        let rest = self.build_all(rest, depth)?;
        let Value::Tuple(pid) = &pid else { return Err(bad(format!("persistent id {} is not a tuple", brief(&pid)))) };
        let (dtype, key, numel) = match pid.as_slice() {
            [Value::Str(tag), Value::Class(class), key, _location, numel, ..] if tag == "storage" => {
                let storage_name = class.rsplit('.').next().unwrap_or(class);
                let dtype = storage_dtype(storage_name).ok_or_else(|| bad(format!("unknown storage type {class}")))?;
                let key = match key {
                    Value::Str(s) => s.clone(),
                    Value::Int(i) => i.to_string(),
                    other => return Err(bad(format!("storage key {} is not a string", brief(other)))),
                };
                let numel = as_usize(numel).ok_or_else(|| bad("storage size is not a non-negative int".into()))?;
                (dtype, key, numel)
            }
            _ => return Err(bad("persistent id is not ('storage', type, key, location, numel)".into())),
        };
        let source = self
            .storages
            .ok_or_else(|| bad("storage reference in a pickle that is not inside a torch archive".into()))?;
        let bytes = source.storage(&key)?;
        let needed = numel.checked_mul(dtype.itemsize).ok_or_else(|| bad("storage size overflows".into()))?;
        if bytes.len() < needed {
            return Err(bad(format!(
                "storage {key} declares {numel} elements ({needed} bytes) but holds {} bytes",
                bytes.len()
            )));
        }
        let offset =
            rest.first().and_then(as_usize).ok_or_else(|| bad("storage offset is not a non-negative int".into()))?;
        let size = rest.get(1).and_then(usize_tuple).ok_or_else(|| bad("size is not a tuple of ints".into()))?;
        let stride = rest.get(2).and_then(usize_tuple).ok_or_else(|| bad("stride is not a tuple of ints".into()))?;
        if size.len() != stride.len() {
            return Err(bad(format!("size {} and stride {} differ in rank", shape_str(&size), shape_str(&stride))));
        }
        let count = element_count(&size)?;
        if count > 0 {
            // Highest element the view touches must lie inside the storage.
            let mut last = offset;
            for (&d, &s) in size.iter().zip(&stride) {
                last = (d - 1)
                    .checked_mul(s)
                    .and_then(|x| x.checked_add(last))
                    .ok_or_else(|| bad("view overflows".into()))?;
            }
            if last >= numel {
                return Err(bad(format!(
                    "view (offset {offset}, size {}, stride {}) reaches element {last} of a storage with {numel}",
                    shape_str(&size),
                    shape_str(&stride)
                )));
            }
        }
        let out_bytes = count.checked_mul(dtype.itemsize).ok_or_else(|| bad("tensor size overflows".into()))?;
        if out_bytes > self.budget {
            return Err(bad("tensor views expand far beyond the archive size".into()));
        }
        let mut raw = Vec::with_capacity(out_bytes);
        let mut index = vec![0usize; size.len()];
        for _ in 0..count {
            let element = offset + index.iter().zip(&stride).map(|(i, s)| i * s).sum::<usize>();
            let start = element * dtype.itemsize;
            raw.extend_from_slice(&bytes[start..start + dtype.itemsize]);
            for k in (0..size.len()).rev() {
                index[k] += 1;
                if index[k] < size[k] {
                    break;
                }
                index[k] = 0;
            }
        }
        Ok(Value::Array(NdArray::from_raw(dtype, size, false, &raw)?))
    }
}
