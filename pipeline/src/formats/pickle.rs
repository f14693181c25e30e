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

use super::array::{Dtype, Kind, NdArray, element_count, shape_str};
use super::error::{Error, Result};
use super::value::{BigInt, Object, Value};
use std::collections::HashMap;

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

/// Classes kept as data objects by default: the ones the hand-model and dataset files use.
pub const DEFAULT_DATA_CLASSES: &[&str] =
    &["scipy.sparse.csc.csc_matrix", "scipy.sparse._csc.csc_matrix", "chumpy.ch.Ch", "chumpy.reordering.Select"];

/// What an allowed global is, to the interpreter.
#[derive(Clone, Debug, PartialEq)]
enum Builtin {
    /// `numpy.core.multiarray._reconstruct(cls, shape, typecode)` + BUILD state.
    Reconstruct,
    /// `numpy.core.multiarray.scalar(dtype, raw)`.
    Scalar,
    /// `numpy.core.numeric._frombuffer(buffer, dtype, shape, order)` (protocol 5).
    FromBuffer,
    /// `numpy.dtype(descr, align, copy)` + BUILD state.
    DtypeCtor,
    /// `_codecs.encode(str, encoding)`.
    CodecsEncode,
    /// `copyreg._reconstructor(cls, base, state)`.
    Reconstructor,
    OrderedDict,
    Set,
    FrozenSet,
    /// `torch._utils._rebuild_tensor_v2(storage, offset, size, stride, ...)`.
    RebuildTensor,
    /// `torch._utils._rebuild_parameter(data, requires_grad, hooks)`.
    RebuildParameter,
    /// A class that may appear as data: `numpy.ndarray`, `builtins.object`, torch
    /// storage types, and the data classes above.
    Class,
}

fn lookup_global(module: &str, name: &str, options: &PickleOptions) -> Option<Builtin> {
    let numpy_core = matches!(module, "numpy.core.multiarray" | "numpy._core.multiarray");
    let numpy_numeric = matches!(module, "numpy.core.numeric" | "numpy._core.numeric");
    Some(match (module, name) {
        (_, "_reconstruct") if numpy_core => Builtin::Reconstruct,
        (_, "scalar") if numpy_core => Builtin::Scalar,
        (_, "_frombuffer") if numpy_numeric => Builtin::FromBuffer,
        ("numpy", "dtype") => Builtin::DtypeCtor,
        ("numpy", "ndarray") => Builtin::Class,
        ("_codecs", "encode") => Builtin::CodecsEncode,
        ("copy_reg" | "copyreg", "_reconstructor") => Builtin::Reconstructor,
        ("collections", "OrderedDict") => Builtin::OrderedDict,
        ("__builtin__" | "builtins", "set") => Builtin::Set,
        ("__builtin__" | "builtins", "frozenset") => Builtin::FrozenSet,
        ("__builtin__" | "builtins", "object") => Builtin::Class,
        ("torch._utils", "_rebuild_tensor_v2") => Builtin::RebuildTensor,
        ("torch._utils", "_rebuild_parameter") => Builtin::RebuildParameter,
        ("torch", storage) if storage_dtype(storage).is_some() => Builtin::Class,
        _ => {
            let full = format!("{module}.{name}");
            if DEFAULT_DATA_CLASSES.contains(&full.as_str()) || options.extra_classes.contains(&full) {
                Builtin::Class
            } else {
                return None;
            }
        }
    })
}

/// True when `module.name` is on the default allow-list (or in `options.extra_classes`).
pub fn is_allowed(class: &str, options: &PickleOptions) -> bool {
    let (module, name) = class.rsplit_once('.').unwrap_or(("", class));
    lookup_global(module, name, options).is_some()
}

/// The element dtype of a torch storage class (`FloatStorage` → float32).
fn storage_dtype(name: &str) -> Option<Dtype> {
    let (kind, itemsize) = match name {
        "FloatStorage" => (Kind::Float, 4),
        "DoubleStorage" => (Kind::Float, 8),
        "HalfStorage" => (Kind::Float, 2),
        "LongStorage" => (Kind::Int, 8),
        "IntStorage" => (Kind::Int, 4),
        "ShortStorage" => (Kind::Int, 2),
        "CharStorage" => (Kind::Int, 1),
        "ByteStorage" | "UntypedStorage" => (Kind::UInt, 1),
        "BoolStorage" => (Kind::Bool, 1),
        _ => return None,
    };
    Some(Dtype { kind, itemsize, big_endian: false })
}

type Id = usize;

#[derive(Debug)]
enum Node {
    Leaf(Value),
    Tuple(Vec<Id>),
    List(Vec<Id>),
    Dict(Vec<(Id, Id)>),
    Set(Vec<Id>),
    Global {
        module: String,
        name: String,
        builtin: Builtin,
    },
    /// `func(*args)` (REDUCE) or `cls.__new__(cls, *args)` (NEWOBJ), then BUILD/items.
    Call {
        func: Id,
        args: Id,
        state: Option<Id>,
        list_items: Vec<Id>,
        dict_items: Vec<(Id, Id)>,
    },
    Persistent(Id),
}

struct Machine<'a> {
    input: &'a [u8],
    pos: usize,
    nodes: Vec<Node>,
    stack: Vec<Id>,
    marks: Vec<usize>,
    memo: HashMap<u64, Id>,
    options: &'a PickleOptions,
}

fn malformed(message: impl Into<String>) -> Error {
    Error::malformed("pickle", message)
}

impl<'a> Machine<'a> {
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8]> {
        let remaining = self.input.len() - self.pos;
        if n > remaining {
            return Err(malformed(format!(
                "truncated: {what} at byte {} needs {n} bytes, only {remaining} left",
                self.pos
            )));
        }
        let slice = &self.input[self.pos..self.pos + n];
        self.pos += n;
        Ok(slice)
    }

    fn u8(&mut self, what: &str) -> Result<u8> {
        Ok(self.take(1, what)?[0])
    }

    fn le_u16(&mut self, what: &str) -> Result<u16> {
        Ok(u16::from_le_bytes(self.take(2, what)?.try_into().expect("2 bytes")))
    }

    fn le_u32(&mut self, what: &str) -> Result<u32> {
        Ok(u32::from_le_bytes(self.take(4, what)?.try_into().expect("4 bytes")))
    }

    fn le_u64(&mut self, what: &str) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take(8, what)?.try_into().expect("8 bytes")))
    }

    /// A length prefix as usize (bounded later by `take`).
    fn len_u64(&mut self, what: &str) -> Result<usize> {
        let n = self.le_u64(what)?;
        usize::try_from(n).map_err(|_| malformed(format!("{what} length {n} does not fit in memory")))
    }

    fn line(&mut self, what: &str) -> Result<&'a [u8]> {
        let rest = &self.input[self.pos..];
        let end = rest
            .iter()
            .position(|&b| b == b'\n')
            .ok_or_else(|| malformed(format!("truncated: {what} at byte {} has no end of line", self.pos)))?;
        self.pos += end + 1;
        Ok(&rest[..end])
    }

    fn push_node(&mut self, node: Node) -> Id {
        self.nodes.push(node);
        let id = self.nodes.len() - 1;
        self.stack.push(id);
        id
    }

    fn leaf(&mut self, value: Value) {
        self.push_node(Node::Leaf(value));
    }

    fn pop(&mut self, opcode: &str) -> Result<Id> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err(malformed(format!("{opcode} at byte {} on an empty stack", self.pos)));
        }
        Ok(self.stack.pop().expect("checked non-empty"))
    }

    fn top(&self, opcode: &str) -> Result<Id> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err(malformed(format!("{opcode} at byte {} on an empty stack", self.pos)));
        }
        Ok(*self.stack.last().expect("checked non-empty"))
    }

    fn pop_mark(&mut self, opcode: &str) -> Result<Vec<Id>> {
        let mark = self.marks.pop().ok_or_else(|| malformed(format!("{opcode} at byte {} without MARK", self.pos)))?;
        Ok(self.stack.split_off(mark))
    }

    fn str_node(&self, id: Id, what: &str) -> Result<String> {
        match &self.nodes[id] {
            Node::Leaf(Value::Str(s)) => Ok(s.clone()),
            _ => Err(malformed(format!("{what} at byte {} is not a string", self.pos))),
        }
    }

    fn global(&mut self, module: String, name: String) -> Result<()> {
        let found = lookup_global(&module, &name, self.options).or(self.options.permissive.then_some(Builtin::Class));
        match found {
            Some(builtin) => {
                self.push_node(Node::Global { module, name, builtin });
                Ok(())
            }
            None => Err(Error::UnknownGlobal { module, name }),
        }
    }

    fn utf8(&self, bytes: &[u8], start: usize) -> Result<String> {
        String::from_utf8(bytes.to_vec())
            .map_err(|e| malformed(format!("string at byte {start} is not valid UTF-8 ({e})")))
    }

    fn set_items(&mut self, target: Id, pairs: Vec<Id>, opcode: &str) -> Result<()> {
        let pairs: Vec<(Id, Id)> = pairs.chunks_exact(2).map(|p| (p[0], p[1])).collect();
        match &mut self.nodes[target] {
            Node::Dict(items) => items.extend(pairs),
            Node::Call { dict_items, .. } => dict_items.extend(pairs),
            _ => return Err(malformed(format!("{opcode} at byte {} on something that is not a dict", self.pos))),
        }
        Ok(())
    }

    fn append_items(&mut self, target: Id, items: Vec<Id>, opcode: &str) -> Result<()> {
        match &mut self.nodes[target] {
            Node::List(list) => list.extend(items),
            Node::Call { list_items, .. } => list_items.extend(items),
            _ => return Err(malformed(format!("{opcode} at byte {} on something that is not a list", self.pos))),
        }
        Ok(())
    }

    fn memo_get(&mut self, key: u64) -> Result<()> {
        let id = *self
            .memo
            .get(&key)
            .ok_or_else(|| malformed(format!("memo key {key} at byte {} was never stored", self.pos)))?;
        self.stack.push(id);
        Ok(())
    }

    fn memo_put(&mut self, key: u64) -> Result<()> {
        let id = self.top("PUT")?;
        self.memo.insert(key, id);
        Ok(())
    }

    fn call(&mut self, func: Id, args: Id) {
        self.push_node(Node::Call { func, args, state: None, list_items: Vec::new(), dict_items: Vec::new() });
    }

    /// Runs the machine to STOP and returns the root node.
    fn run(&mut self) -> Result<Id> {
        loop {
            let at = self.pos;
            let op = self.u8("opcode")?;
            match op {
                0x80 => {
                    let proto = self.u8("PROTO")?;
                    if proto > 5 {
                        return Err(malformed(format!("unsupported protocol {proto}")));
                    }
                }
                0x95 => {
                    let n = self.len_u64("FRAME")?;
                    if n > self.input.len() - self.pos {
                        return Err(malformed(format!("truncated: FRAME at byte {at} declares {n} bytes")));
                    }
                }
                b'.' => {
                    let root = self.pop("STOP")?;
                    return Ok(root);
                }
                b'(' => self.marks.push(self.stack.len()),
                b'0' => {
                    if self.marks.last() == Some(&self.stack.len()) {
                        self.marks.pop();
                    } else {
                        self.pop("POP")?;
                    }
                }
                b'1' => {
                    self.pop_mark("POP_MARK")?;
                }
                b'2' => {
                    let id = self.top("DUP")?;
                    self.stack.push(id);
                }
                b'N' => self.leaf(Value::None),
                0x88 => self.leaf(Value::Bool(true)),
                0x89 => self.leaf(Value::Bool(false)),
                b'J' => {
                    let v = i32::from_le_bytes(self.take(4, "BININT")?.try_into().expect("4"));
                    self.leaf(Value::Int(i64::from(v)));
                }
                b'K' => {
                    let v = self.u8("BININT1")?;
                    self.leaf(Value::Int(i64::from(v)));
                }
                b'M' => {
                    let v = self.le_u16("BININT2")?;
                    self.leaf(Value::Int(i64::from(v)));
                }
                0x8a | 0x8b => {
                    let n = if op == 0x8a { usize::from(self.u8("LONG1")?) } else { self.le_u32("LONG4")? as usize };
                    let bytes = self.take(n, "LONG")?.to_vec();
                    let big = BigInt { bytes };
                    self.leaf(match big.to_i64() {
                        Some(v) => Value::Int(v),
                        None => Value::BigInt(big),
                    });
                }
                b'I' => {
                    let line = self.line("INT")?;
                    let value = match line {
                        b"01" => Value::Bool(true),
                        b"00" => Value::Bool(false),
                        digits => Value::Int(
                            std::str::from_utf8(digits)
                                .ok()
                                .and_then(|s| s.trim().parse().ok())
                                .ok_or_else(|| malformed(format!("INT at byte {at} is not an integer")))?,
                        ),
                    };
                    self.leaf(value);
                }
                b'L' => {
                    let line = self.line("LONG")?;
                    let text = std::str::from_utf8(line).unwrap_or("");
                    let v: i64 = text
                        .trim_end_matches('L')
                        .parse()
                        .map_err(|_| malformed(format!("LONG at byte {at} is not an integer that fits 64 bits")))?;
                    self.leaf(Value::Int(v));
                }
                b'G' => {
                    let v = f64::from_be_bytes(self.take(8, "BINFLOAT")?.try_into().expect("8"));
                    self.leaf(Value::Float(v));
                }
                b'F' => {
                    let line = self.line("FLOAT")?;
                    let v: f64 = std::str::from_utf8(line)
                        .ok()
                        .and_then(|s| s.trim().parse().ok())
                        .ok_or_else(|| malformed(format!("FLOAT at byte {at} is not a number")))?;
                    self.leaf(Value::Float(v));
                }
                // py2 str: raw bytes, decoded as latin1 (every byte is a code point).
                b'T' | b'U' => {
                    let n = if op == b'U' {
                        usize::from(self.u8("SHORT_BINSTRING")?)
                    } else {
                        self.le_u32("BINSTRING")? as usize
                    };
                    let bytes = self.take(n, "BINSTRING")?;
                    self.leaf(Value::Str(latin1_string(bytes)));
                }
                b'B' | b'C' | 0x8e | 0x96 => {
                    let n = match op {
                        b'C' => usize::from(self.u8("SHORT_BINBYTES")?),
                        b'B' => self.le_u32("BINBYTES")? as usize,
                        _ => self.len_u64("BINBYTES8")?,
                    };
                    let bytes = self.take(n, "BINBYTES")?.to_vec();
                    self.leaf(Value::Bytes(bytes));
                }
                b'X' | 0x8c | 0x8d => {
                    let n = match op {
                        0x8c => usize::from(self.u8("SHORT_BINUNICODE")?),
                        b'X' => self.le_u32("BINUNICODE")? as usize,
                        _ => self.len_u64("BINUNICODE8")?,
                    };
                    let start = self.pos;
                    let bytes = self.take(n, "BINUNICODE")?;
                    let s = self.utf8(bytes, start)?;
                    self.leaf(Value::Str(s));
                }
                b'V' => {
                    let start = self.pos;
                    let line = self.line("UNICODE")?;
                    let s = decode_raw_unicode_escape(line)
                        .ok_or_else(|| malformed(format!("UNICODE at byte {start} is not valid raw-unicode-escape")))?;
                    self.leaf(Value::Str(s));
                }
                b')' => {
                    self.push_node(Node::Tuple(Vec::new()));
                }
                0x85..=0x87 => {
                    let n = usize::from(op - 0x84);
                    let mut items = Vec::with_capacity(n);
                    for _ in 0..n {
                        items.push(self.pop("TUPLEn")?);
                    }
                    items.reverse();
                    self.push_node(Node::Tuple(items));
                }
                b't' => {
                    let items = self.pop_mark("TUPLE")?;
                    self.push_node(Node::Tuple(items));
                }
                b']' => {
                    self.push_node(Node::List(Vec::new()));
                }
                b'l' => {
                    let items = self.pop_mark("LIST")?;
                    self.push_node(Node::List(items));
                }
                b'}' => {
                    self.push_node(Node::Dict(Vec::new()));
                }
                b'd' => {
                    let items = self.pop_mark("DICT")?;
                    if items.len() % 2 != 0 {
                        return Err(malformed(format!("DICT at byte {at} has an odd number of items")));
                    }
                    let pairs = items.chunks_exact(2).map(|p| (p[0], p[1])).collect();
                    self.push_node(Node::Dict(pairs));
                }
                0x8f => {
                    self.push_node(Node::Set(Vec::new()));
                }
                0x91 => {
                    let items = self.pop_mark("FROZENSET")?;
                    self.push_node(Node::Set(items));
                }
                0x90 => {
                    let items = self.pop_mark("ADDITEMS")?;
                    let target = self.top("ADDITEMS")?;
                    match &mut self.nodes[target] {
                        Node::Set(set) => set.extend(items),
                        _ => return Err(malformed(format!("ADDITEMS at byte {at} on something that is not a set"))),
                    }
                }
                b'a' => {
                    let item = self.pop("APPEND")?;
                    let target = self.top("APPEND")?;
                    self.append_items(target, vec![item], "APPEND")?;
                }
                b'e' => {
                    let items = self.pop_mark("APPENDS")?;
                    let target = self.top("APPENDS")?;
                    self.append_items(target, items, "APPENDS")?;
                }
                b's' => {
                    let value = self.pop("SETITEM")?;
                    let key = self.pop("SETITEM")?;
                    let target = self.top("SETITEM")?;
                    self.set_items(target, vec![key, value], "SETITEM")?;
                }
                b'u' => {
                    let items = self.pop_mark("SETITEMS")?;
                    if items.len() % 2 != 0 {
                        return Err(malformed(format!("SETITEMS at byte {at} has an odd number of items")));
                    }
                    let target = self.top("SETITEMS")?;
                    self.set_items(target, items, "SETITEMS")?;
                }
                b'c' => {
                    let module = self.line("GLOBAL")?;
                    let name = self.line("GLOBAL")?;
                    let module = self.utf8(module, at)?;
                    let name = self.utf8(name, at)?;
                    self.global(module, name)?;
                }
                0x93 => {
                    let name = self.pop("STACK_GLOBAL")?;
                    let module = self.pop("STACK_GLOBAL")?;
                    let name = self.str_node(name, "STACK_GLOBAL name")?;
                    let module = self.str_node(module, "STACK_GLOBAL module")?;
                    self.global(module, name)?;
                }
                b'R' => {
                    let args = self.pop("REDUCE")?;
                    let func = self.pop("REDUCE")?;
                    self.expect_global(func, "REDUCE", at)?;
                    self.expect_tuple(args, "REDUCE", at)?;
                    self.call(func, args);
                }
                0x81 => {
                    let args = self.pop("NEWOBJ")?;
                    let cls = self.pop("NEWOBJ")?;
                    self.expect_global(cls, "NEWOBJ", at)?;
                    self.expect_tuple(args, "NEWOBJ", at)?;
                    self.call(cls, args);
                }
                0x92 => {
                    let kwargs = self.pop("NEWOBJ_EX")?;
                    let args = self.pop("NEWOBJ_EX")?;
                    let cls = self.pop("NEWOBJ_EX")?;
                    self.expect_global(cls, "NEWOBJ_EX", at)?;
                    self.expect_tuple(args, "NEWOBJ_EX", at)?;
                    if !matches!(&self.nodes[kwargs], Node::Dict(d) if d.is_empty()) {
                        return Err(malformed(format!(
                            "NEWOBJ_EX at byte {at} with keyword arguments is not supported"
                        )));
                    }
                    self.call(cls, args);
                }
                b'b' => {
                    let state = self.pop("BUILD")?;
                    let target = self.top("BUILD")?;
                    match &mut self.nodes[target] {
                        Node::Call { state: slot, .. } => *slot = Some(state),
                        _ => return Err(malformed(format!("BUILD at byte {at} on something that is not an object"))),
                    }
                }
                b'Q' => {
                    let pid = self.pop("BINPERSID")?;
                    self.push_node(Node::Persistent(pid));
                }
                b'P' => {
                    let line = self.line("PERSID")?;
                    let s = self.utf8(line, at)?;
                    self.nodes.push(Node::Leaf(Value::Str(s)));
                    let pid = self.nodes.len() - 1;
                    self.push_node(Node::Persistent(pid));
                }
                0x94 => {
                    let key = self.memo.len() as u64;
                    self.memo_put(key)?;
                }
                b'q' => {
                    let key = u64::from(self.u8("BINPUT")?);
                    self.memo_put(key)?;
                }
                b'r' => {
                    let key = u64::from(self.le_u32("LONG_BINPUT")?);
                    self.memo_put(key)?;
                }
                b'p' => {
                    let line = self.line("PUT")?;
                    let key =
                        parse_memo_key(line).ok_or_else(|| malformed(format!("PUT at byte {at} has a bad key")))?;
                    self.memo_put(key)?;
                }
                b'h' => {
                    let key = u64::from(self.u8("BINGET")?);
                    self.memo_get(key)?;
                }
                b'j' => {
                    let key = u64::from(self.le_u32("LONG_BINGET")?);
                    self.memo_get(key)?;
                }
                b'g' => {
                    let line = self.line("GET")?;
                    let key =
                        parse_memo_key(line).ok_or_else(|| malformed(format!("GET at byte {at} has a bad key")))?;
                    self.memo_get(key)?;
                }
                b'S' => return Err(malformed(format!("protocol-0 STRING at byte {at} is not supported"))),
                b'i' | b'o' => {
                    return Err(malformed(format!("INST/OBJ at byte {at} (protocol 0/1 instances) are not supported")));
                }
                0x82..=0x84 => {
                    return Err(malformed(format!(
                        "EXT opcode at byte {at}: the copyreg extension registry is not supported"
                    )));
                }
                0x97 | 0x98 => {
                    return Err(malformed(format!("out-of-band buffers (opcode at byte {at}) are not supported")));
                }
                other => return Err(malformed(format!("unknown opcode 0x{other:02x} at byte {at}"))),
            }
        }
    }

    fn expect_global(&self, id: Id, opcode: &str, at: usize) -> Result<()> {
        match &self.nodes[id] {
            Node::Global { .. } => Ok(()),
            _ => Err(malformed(format!("{opcode} at byte {at} calls something that is not an allowed global"))),
        }
    }

    fn expect_tuple(&self, id: Id, opcode: &str, at: usize) -> Result<()> {
        match &self.nodes[id] {
            Node::Tuple(_) => Ok(()),
            _ => Err(malformed(format!("{opcode} at byte {at}: arguments are not a tuple"))),
        }
    }
}

fn parse_memo_key(line: &[u8]) -> Option<u64> {
    std::str::from_utf8(line).ok()?.trim().parse().ok()
}

/// Python's `raw-unicode-escape`: latin1 bytes with `\uXXXX` and `\UXXXXXXXX` escapes.
fn decode_raw_unicode_escape(bytes: &[u8]) -> Option<String> {
    let mut out = String::new();
    let mut i = 0;
    while i < bytes.len() {
        if bytes[i] == b'\\' && i + 1 < bytes.len() && (bytes[i + 1] == b'u' || bytes[i + 1] == b'U') {
            let width = if bytes[i + 1] == b'u' { 4 } else { 8 };
            let hex = bytes.get(i + 2..i + 2 + width)?;
            let code = u32::from_str_radix(std::str::from_utf8(hex).ok()?, 16).ok()?;
            out.push(char::from_u32(code)?);
            i += 2 + width;
        } else {
            out.push(char::from(bytes[i]));
            i += 1;
        }
    }
    Some(out)
}

/// Turns the node graph into a value tree, interpreting the allowed constructors.
struct Builder<'a> {
    nodes: &'a [Node],
    storages: Option<&'a dyn StorageSource>,
    max_depth: usize,
    /// Remaining expansion budget, in approximate bytes.
    budget: usize,
    visiting: Vec<bool>,
}

fn class_name(module: &str, name: &str) -> String {
    format!("{module}.{name}")
}

impl Builder<'_> {
    fn spend(&mut self, value: &Value) -> Result<()> {
        let cost = value.approx_size();
        self.budget = self.budget.checked_sub(cost).ok_or_else(|| {
            malformed("the pickle expands far beyond its size (shared references repeated); refusing to materialise it")
        })?;
        Ok(())
    }

    fn build(&mut self, id: Id, depth: usize) -> Result<Value> {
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

fn as_usize(v: &Value) -> Option<usize> {
    match v {
        Value::Int(i) => usize::try_from(*i).ok(),
        _ => None,
    }
}

fn usize_tuple(v: &Value) -> Option<Vec<usize>> {
    match v {
        Value::Tuple(items) | Value::List(items) => items.iter().map(as_usize).collect(),
        _ => None,
    }
}

/// A one-line rendering of a value for messages.
fn brief(v: &Value) -> String {
    match v {
        Value::Str(s) => format!("{s:?}"),
        Value::Int(i) => i.to_string(),
        other => other.kind_name(),
    }
}

/// Raw array bytes from a pickled `raw` field: bytes, a py2 str (latin1 code points) or
/// the result of `_codecs.encode`.
fn raw_bytes(v: &Value, what: &str) -> Result<Vec<u8>> {
    match v {
        Value::Bytes(b) => Ok(b.clone()),
        Value::Str(s) => {
            latin1_bytes(s).ok_or_else(|| malformed(format!("{what}: str holds characters beyond latin1")))
        }
        other => Err(malformed(format!("{what}: expected bytes, found {}", other.kind_name()))),
    }
}

fn latin1_bytes(s: &str) -> Option<Vec<u8>> {
    // code points below 256 are one UTF-8 byte (ASCII) or two with lead 0xC2/0xC3
    let bytes = s.as_bytes();
    let mut out = Vec::with_capacity(bytes.len());
    let mut i = 0;
    while i < bytes.len() {
        match bytes[i] {
            b @ 0..0x80 => {
                out.push(b);
                i += 1;
            }
            lead @ (0xC2 | 0xC3) => {
                out.push(((lead & 0x03) << 6) | (bytes[i + 1] & 0x3F));
                i += 2;
            }
            _ => return None,
        }
    }
    Some(out)
}

/// Bytes as the string of their latin1 code points (a py2 `str`), written as UTF-8
/// directly: the array data of py2 pickles arrives this way, megabytes at a time.
fn latin1_string(bytes: &[u8]) -> String {
    let mut out = Vec::with_capacity(bytes.len() + bytes.iter().filter(|&&b| b >= 0x80).count());
    for &b in bytes {
        if b < 0x80 {
            out.push(b);
        } else {
            out.extend_from_slice(&[0xC0 | (b >> 6), 0x80 | (b & 0x3F)]);
        }
    }
    String::from_utf8(out).expect("latin1 code points are valid UTF-8")
}

fn interpret(
    module: &str,
    name: &str,
    builtin: Builtin,
    args: Vec<Value>,
    state: Option<Value>,
    list_items: Vec<Value>,
    dict_items: Vec<(Value, Value)>,
) -> Result<Value> {
    let full = class_name(module, name);
    let bad = |m: String| malformed(format!("{full}: {m}"));
    match builtin {
        Builtin::Reconstruct => {
            // _reconstruct(cls, (0,), b'b'), then BUILD (version, shape, dtype, fortran, raw)
            let subclass = match args.first() {
                Some(Value::Class(c)) if c == "numpy.ndarray" => None,
                Some(Value::Class(c)) => Some(c.clone()),
                _ => return Err(bad("first argument is not a class".into())),
            };
            let Some(Value::Tuple(parts)) = state else {
                return Err(bad("ndarray without BUILD state".into()));
            };
            let (shape, dtype, fortran, raw) = match parts.as_slice() {
                [Value::Int(1), shape, dtype, fortran, raw] => (shape, dtype, fortran, raw),
                [shape, dtype, fortran, raw] => (shape, dtype, fortran, raw),
                _ => return Err(bad(format!("ndarray state has {} fields, expected 5", parts.len()))),
            };
            let shape = usize_tuple(shape).ok_or_else(|| bad("shape is not a tuple of ints".into()))?;
            let Value::Dtype(dtype) = dtype else { return Err(bad(format!("dtype is {}", dtype.kind_name()))) };
            let fortran = matches!(fortran, Value::Bool(true) | Value::Int(1));
            let mut array = if dtype.kind == Kind::Object {
                let items = match raw {
                    Value::List(items) => items.clone(),
                    other => return Err(bad(format!("object array data is {}", other.kind_name()))),
                };
                NdArray::from_objects(shape, fortran, items)?
            } else {
                NdArray::from_raw(*dtype, shape, fortran, &raw_bytes(raw, "ndarray data")?)?
            };
            array.subclass = subclass;
            Ok(Value::Array(array))
        }
        Builtin::Scalar => match args.as_slice() {
            [Value::Dtype(d), obj] if d.kind == Kind::Object => Ok(obj.clone()),
            [Value::Dtype(d), raw] => {
                Ok(Value::Array(NdArray::from_raw(*d, Vec::new(), false, &raw_bytes(raw, "numpy scalar")?)?))
            }
            _ => Err(bad("expected (dtype, bytes)".into())),
        },
        Builtin::FromBuffer => match args.as_slice() {
            [buffer, Value::Dtype(d), shape, order] => {
                let shape = usize_tuple(shape).ok_or_else(|| bad("shape is not a tuple of ints".into()))?;
                let fortran = matches!(order, Value::Str(o) if o == "F");
                Ok(Value::Array(NdArray::from_raw(*d, shape, fortran, &raw_bytes(buffer, "buffer")?)?))
            }
            _ => Err(bad("expected (buffer, dtype, shape, order)".into())),
        },
        Builtin::DtypeCtor => {
            let Some(Value::Str(descr)) = args.first() else { return Err(bad("descr is not a string".into())) };
            let mut dtype = Dtype::from_descr(descr)?;
            if let Some(Value::Tuple(parts)) = &state {
                // (version, byteorder, subdtype, names, fields, elsize, alignment, flags[, metadata])
                if let Some(Value::Str(order)) = parts.get(1) {
                    dtype.big_endian = order == ">" && dtype.itemsize > 1 && dtype.kind != Kind::Object;
                }
                if !matches!(parts.get(3), None | Some(Value::None)) {
                    return Err(bad(format!("structured dtype {descr:?} is not supported")));
                }
                if let (Some(Value::Int(elsize)), Kind::Bytes | Kind::Unicode) = (parts.get(5), dtype.kind)
                    && *elsize >= 0
                {
                    dtype.itemsize = *elsize as usize;
                }
            }
            Ok(Value::Dtype(dtype))
        }
        Builtin::CodecsEncode => match args.as_slice() {
            [Value::Str(s), Value::Str(encoding)] => match encoding.to_ascii_lowercase().replace('_', "-").as_str() {
                "latin1" | "latin-1" | "iso-8859-1" => {
                    Ok(Value::Bytes(latin1_bytes(s).ok_or_else(|| bad("character beyond latin1".into()))?))
                }
                "utf8" | "utf-8" => Ok(Value::Bytes(s.as_bytes().to_vec())),
                other => Err(bad(format!("unsupported encoding {other:?}"))),
            },
            _ => Err(bad("expected (str, encoding)".into())),
        },
        Builtin::Reconstructor => {
            // copyreg._reconstructor(cls, base, base_state): an instance of cls.
            let Some(Value::Class(cls)) = args.first() else { return Err(bad("first argument is not a class".into())) };
            let (module, name) = cls.rsplit_once('.').unwrap_or(("", cls));
            let base_state: Vec<Value> = match args.get(2) {
                None | Some(Value::None) => Vec::new(),
                Some(v) => vec![v.clone()],
            };
            Ok(make_object(module, name, base_state, state, list_items, dict_items))
        }
        Builtin::OrderedDict => {
            let mut items = Vec::new();
            if let Some(Value::List(pairs)) = args.first() {
                for pair in pairs {
                    match pair {
                        Value::Tuple(kv) | Value::List(kv) if kv.len() == 2 => {
                            items.push((kv[0].clone(), kv[1].clone()))
                        }
                        _ => return Err(bad("initial items are not pairs".into())),
                    }
                }
            }
            items.extend(dict_items);
            Ok(Value::Dict(items))
        }
        Builtin::Set | Builtin::FrozenSet => match args.first() {
            None => Ok(Value::Set(Vec::new())),
            Some(Value::List(items) | Value::Tuple(items) | Value::Set(items)) => Ok(Value::Set(items.clone())),
            Some(other) => Err(bad(format!("cannot make a set of {}", other.kind_name()))),
        },
        Builtin::RebuildParameter => args.into_iter().next().ok_or_else(|| bad("no data".into())),
        Builtin::RebuildTensor => unreachable!("handled by Builder::rebuild_tensor"),
        Builtin::Class => Ok(make_object(module, name, args, state, list_items, dict_items)),
    }
}

fn make_object(
    module: &str,
    name: &str,
    args: Vec<Value>,
    state: Option<Value>,
    list_items: Vec<Value>,
    dict_items: Vec<(Value, Value)>,
) -> Value {
    Value::Object(Box::new(Object { class: class_name(module, name), args, state, list_items, dict_items }))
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn latin1_strings_are_their_code_points() {
        let all: Vec<u8> = (0..=255u8).chain([0, 0x7f, 0x80, 0xff, 0xc3]).collect();
        let text = latin1_string(&all);
        assert_eq!(text, all.iter().map(|&b| char::from(b)).collect::<String>());
        assert_eq!(latin1_bytes(&text), Some(all));
        assert_eq!(latin1_bytes("Ā"), None, "U+0100 is beyond latin1");
        assert_eq!(latin1_bytes("a€"), None);
        assert_eq!(latin1_bytes(""), Some(Vec::new()));
    }
}
