//! The pickle virtual machine: runs the opcodes over an arena of nodes, executing nothing.

use super::convert::latin1_string;
use super::globals::{Builtin, lookup_global};
use super::{PickleOptions, malformed};
use crate::formats::error::{Error, Result};
use crate::formats::value::{BigInt, Value};
use std::collections::HashMap;

pub(super) type Id = usize;

#[derive(Debug)]
pub(super) enum Node {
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

pub(super) struct Machine<'a> {
    pub(super) input: &'a [u8],
    pub(super) pos: usize,
    pub(super) nodes: Vec<Node>,
    pub(super) stack: Vec<Id>,
    pub(super) marks: Vec<usize>,
    pub(super) memo: HashMap<u64, Id>,
    pub(super) options: &'a PickleOptions,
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
    pub(super) fn run(&mut self) -> Result<Id> {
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
