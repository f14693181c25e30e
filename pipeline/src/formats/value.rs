//! The value tree a pickle (or npy/npz/torch file) becomes. Nothing in it is code:
//! classes the pickle named stay names, and allowed numpy/torch constructs are already
//! interpreted into arrays, whose types ([`NdArray`], [`ArrayData`], [`Dtype`]) are here
//! because arrays and values nest in each other (an object array holds values); numpy's
//! semantics for them are in `array.rs`.

use std::fmt;

/// The element kind of a numpy dtype (`dtype.kind`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    Bool,
    Int,
    UInt,
    Float,
    /// `|S..`: fixed-width byte strings.
    Bytes,
    /// `<U..`: fixed-width UTF-32 strings.
    Unicode,
    /// `|O`: Python objects (pickled).
    Object,
}

/// A numpy dtype restricted to what the datasets use: plain numbers, strings, objects.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Dtype {
    pub kind: Kind,
    /// Bytes per element (for `U`, four per character).
    pub itemsize: usize,
    pub big_endian: bool,
}

/// Element storage, in C order. Integers keep their width; half floats widen to f32.
#[derive(Clone, Debug, PartialEq)]
pub enum ArrayData {
    Bool(Vec<bool>),
    I8(Vec<i8>),
    I16(Vec<i16>),
    I32(Vec<i32>),
    I64(Vec<i64>),
    U8(Vec<u8>),
    U16(Vec<u16>),
    U32(Vec<u32>),
    U64(Vec<u64>),
    F32(Vec<f32>),
    F64(Vec<f64>),
    Bytes(Vec<Vec<u8>>),
    Str(Vec<String>),
    Object(Vec<Value>),
}

/// An n-dimensional array in C order.
#[derive(Clone, Debug, PartialEq)]
pub struct NdArray {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub data: ArrayData,
    /// True when the file stored the array column-major (the data here is C order).
    pub fortran_order: bool,
    /// The ndarray subclass named in a pickle (`trimesh.caching.TrackedArray`), if any.
    pub subclass: Option<String>,
}

/// One value read from a file.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    /// An integer outside i64, as little-endian two's-complement bytes.
    BigInt(BigInt),
    Float(f64),
    Bytes(Vec<u8>),
    Str(String),
    Tuple(Vec<Value>),
    List(Vec<Value>),
    /// Insertion-ordered (Python dicts are), keys of any kind.
    Dict(Vec<(Value, Value)>),
    Set(Vec<Value>),
    Array(NdArray),
    Dtype(Dtype),
    /// A reference to an allowed class (`numpy.ndarray`, `torch.FloatStorage`).
    Class(String),
    /// A reference back to an enclosing container or object (named here): pickles may be
    /// cyclic, trees are not, so the cycle is cut at this point.
    Recursive(String),
    /// An instance of an allowed class that is kept as data: `class(*args)` then
    /// `__setstate__(state)`, plus items appended or set on it.
    Object(Box<Object>),
}

/// A generic object: what `NEWOBJ`/`REDUCE` of an allowed class and `BUILD` produced.
#[derive(Clone, Debug, PartialEq)]
pub struct Object {
    /// `module.qualname`.
    pub class: String,
    pub args: Vec<Value>,
    pub state: Option<Value>,
    pub list_items: Vec<Value>,
    pub dict_items: Vec<(Value, Value)>,
}

impl Object {
    /// A key of the object's state dict (`__dict__`), if the state is a dict.
    pub fn attr(&self, key: &str) -> Option<&Value> {
        match &self.state {
            Some(Value::Dict(items)) => dict_get(items, key),
            // (dict, slots) state
            Some(Value::Tuple(parts)) if parts.len() == 2 => match &parts[0] {
                Value::Dict(items) => dict_get(items, key),
                _ => None,
            },
            _ => None,
        }
    }
}

/// Looks up a string key (str or bytes, as py2 pickles write them).
pub fn dict_get<'a>(items: &'a [(Value, Value)], key: &str) -> Option<&'a Value> {
    items.iter().find(|(k, _)| k.key_matches(key)).map(|(_, v)| v)
}

/// Arbitrary-precision integer as pickled by LONG1/LONG4.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct BigInt {
    /// Little-endian two's complement.
    pub bytes: Vec<u8>,
}

impl BigInt {
    /// The value if it fits an i64 (pickles use LONG1 even for small ints).
    pub fn to_i64(&self) -> Option<i64> {
        let b = &self.bytes;
        if b.is_empty() {
            return Some(0);
        }
        let negative = b[b.len() - 1] & 0x80 != 0;
        let fill = if negative { 0xff } else { 0 };
        if b.len() > 8 && b[8..].iter().any(|&x| x != fill) {
            return None;
        }
        let mut buf = [fill; 8];
        let n = b.len().min(8);
        buf[..n].copy_from_slice(&b[..n]);
        let v = i64::from_le_bytes(buf);
        // The sign of the 8-byte truncation must match the sign of the whole number.
        if (v < 0) != negative {
            return None;
        }
        Some(v)
    }
}

impl fmt::Display for BigInt {
    /// Decimal, by repeated division of the magnitude (sizes are bounded by the file).
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let negative = self.bytes.last().is_some_and(|&b| b & 0x80 != 0);
        let mut magnitude: Vec<u8> = self.bytes.clone();
        if negative {
            // two's complement negate
            let mut carry = true;
            for byte in magnitude.iter_mut() {
                *byte = !*byte;
                if carry {
                    let (v, c) = byte.overflowing_add(1);
                    *byte = v;
                    carry = c;
                }
            }
        }
        let mut digits = Vec::new();
        while magnitude.iter().any(|&b| b != 0) {
            let mut remainder = 0u32;
            for byte in magnitude.iter_mut().rev() {
                let acc = (remainder << 8) | u32::from(*byte);
                *byte = (acc / 10) as u8;
                remainder = acc % 10;
            }
            digits.push(b'0' + remainder as u8);
        }
        if digits.is_empty() {
            digits.push(b'0');
        }
        if negative {
            digits.push(b'-');
        }
        digits.reverse();
        f.write_str(std::str::from_utf8(&digits).expect("ascii digits"))
    }
}

impl Value {
    /// True when this is the string (or py2 byte string) `key`.
    pub fn key_matches(&self, key: &str) -> bool {
        match self {
            Value::Str(s) => s == key,
            Value::Bytes(b) => b.as_slice() == key.as_bytes(),
            _ => false,
        }
    }

    /// A short description of the kind of value, for messages (`dict`, `float64 (3, 4)`).
    pub fn kind_name(&self) -> String {
        match self {
            Value::None => "None".into(),
            Value::Bool(_) => "bool".into(),
            Value::Int(_) | Value::BigInt(_) => "int".into(),
            Value::Float(_) => "float".into(),
            Value::Bytes(_) => "bytes".into(),
            Value::Str(_) => "str".into(),
            Value::Tuple(t) => format!("tuple of {}", t.len()),
            Value::List(l) => format!("list of {}", l.len()),
            Value::Dict(_) => "dict".into(),
            Value::Set(_) => "set".into(),
            Value::Array(a) => a.describe(),
            Value::Dtype(d) => format!("dtype {}", d.name()),
            Value::Class(c) => format!("class {c}"),
            Value::Recursive(c) => format!("reference back to an enclosing {c}"),
            Value::Object(o) => format!("{} object", o.class),
        }
    }

    /// Rough size in bytes, used to bound how much a pickle may expand.
    pub(crate) fn approx_size(&self) -> usize {
        use ArrayData as D;
        match self {
            Value::Bytes(b) => b.len() + 16,
            Value::Str(s) => s.len() + 16,
            Value::BigInt(b) => b.bytes.len() + 16,
            Value::Array(a) => {
                let payload: usize = match &a.data {
                    D::Bytes(v) => v.iter().map(|b| b.len() + 16).sum(),
                    D::Str(v) => v.iter().map(|s| s.len() + 16).sum(),
                    D::Object(v) => v.len() * 16,
                    _ => a.len() * a.dtype.itemsize.max(1),
                };
                payload + 64
            }
            _ => 16,
        }
    }
}
