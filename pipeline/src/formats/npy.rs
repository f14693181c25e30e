//! `.npy` files: the numpy header (a Python dict literal) and the payload, which is raw
//! little- or big-endian elements in C or Fortran order, or, for dtype `|O`, a pickle
//! of the whole array.

use super::array::{Dtype, Kind, NdArray, element_count, shape_str};
use super::error::{Error, Result};
use super::pickle::{self, PickleOptions};
use super::value::Value;

pub const MAGIC: &[u8] = b"\x93NUMPY";
/// numpy itself refuses headers above 10 000 bytes unless asked; we allow more, not unbounded.
const MAX_HEADER: usize = 1 << 20;

/// The parsed header of an `.npy` file.
#[derive(Clone, Debug, PartialEq)]
pub struct Header {
    pub version: (u8, u8),
    pub dtype: Dtype,
    pub fortran_order: bool,
    pub shape: Vec<usize>,
    /// Offset of the payload from the start of the file.
    pub data_offset: usize,
}

fn malformed(message: impl Into<String>) -> Error {
    Error::malformed("npy", message)
}

/// Parses the header only.
pub fn read_header(bytes: &[u8]) -> Result<Header> {
    if bytes.len() < 10 || &bytes[..6] != MAGIC {
        return Err(malformed(if bytes.len() < 6 {
            "file too short for the numpy magic".into()
        } else {
            "not a .npy file (wrong magic)".to_string()
        }));
    }
    let version = (bytes[6], bytes[7]);
    let (header_len, start) = match version.0 {
        1 => (usize::from(u16::from_le_bytes([bytes[8], bytes[9]])), 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err(malformed("truncated in the header length"));
            }
            (u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes")) as usize, 12)
        }
        major => return Err(malformed(format!("unsupported format version {major}.{}", version.1))),
    };
    if header_len > MAX_HEADER {
        return Err(malformed(format!("header of {header_len} bytes is implausibly large")));
    }
    let end = start + header_len;
    if end > bytes.len() {
        return Err(malformed(format!(
            "truncated: header declares {header_len} bytes, file has {}",
            bytes.len() - start
        )));
    }
    let text = std::str::from_utf8(&bytes[start..end]).map_err(|_| malformed("header is not text"))?;
    let dict = match Literal::parse(text)? {
        Literal::Dict(items) => items,
        _ => return Err(malformed("header is not a dict")),
    };
    let field = |name: &str| {
        dict.iter().find(|(k, _)| k == name).map(|(_, v)| v).ok_or_else(|| malformed(format!("header has no {name:?}")))
    };
    let dtype = match field("descr")? {
        Literal::Str(descr) => Dtype::from_descr(descr)?,
        Literal::List(_) => return Err(malformed("structured dtypes (a list descr) are not supported")),
        _ => return Err(malformed("descr is not a string")),
    };
    let fortran_order = match field("fortran_order")? {
        Literal::Bool(b) => *b,
        _ => return Err(malformed("fortran_order is not a bool")),
    };
    let shape = match field("shape")? {
        Literal::Tuple(items) => items
            .iter()
            .map(|d| match d {
                Literal::Int(n) => usize::try_from(*n).map_err(|_| malformed(format!("negative dimension {n}"))),
                _ => Err(malformed("shape holds a non-integer")),
            })
            .collect::<Result<Vec<_>>>()?,
        _ => return Err(malformed("shape is not a tuple")),
    };
    Ok(Header { version, dtype, fortran_order, shape, data_offset: end })
}

/// Reads a whole `.npy` file from memory.
pub fn read(bytes: &[u8]) -> Result<NdArray> {
    read_with(bytes, &PickleOptions::default())
}

/// Reads a `.npy` file; object arrays are unpickled with `options`.
pub fn read_with(bytes: &[u8], options: &PickleOptions) -> Result<NdArray> {
    let header = read_header(bytes)?;
    let payload = &bytes[header.data_offset..];
    if header.dtype.kind == Kind::Object {
        let (value, _) = pickle::parse_prefix(payload, options, None)?;
        return match value {
            Value::Array(array) if array.shape == header.shape => Ok(array),
            Value::Array(array) => Err(malformed(format!(
                "header declares shape {}, the pickled array has {}",
                shape_str(&header.shape),
                shape_str(&array.shape)
            ))),
            other => Err(malformed(format!("object payload is a pickled {}, not an ndarray", other.kind_name()))),
        };
    }
    let count = element_count(&header.shape)?;
    let needed = count.checked_mul(header.dtype.itemsize).ok_or_else(|| malformed("declared size overflows"))?;
    if payload.len() < needed {
        return Err(malformed(format!(
            "header declares {} {} ({needed} bytes) but the payload has {} bytes",
            header.dtype.name(),
            shape_str(&header.shape),
            payload.len()
        )));
    }
    NdArray::from_raw(header.dtype, header.shape, header.fortran_order, &payload[..needed])
}

/// The subset of Python literals npy headers use.
#[derive(Clone, Debug, PartialEq)]
enum Literal {
    Str(String),
    Int(i64),
    Bool(bool),
    None,
    Tuple(Vec<Literal>),
    List(Vec<Literal>),
    Dict(Vec<(String, Literal)>),
}

impl Literal {
    fn parse(text: &str) -> Result<Literal> {
        let mut parser = LiteralParser { bytes: text.as_bytes(), pos: 0, depth: 0 };
        let value = parser.value()?;
        parser.skip_ws();
        if parser.pos != parser.bytes.len() {
            return Err(malformed(format!("header has trailing text at {}", parser.pos)));
        }
        Ok(value)
    }
}

struct LiteralParser<'a> {
    bytes: &'a [u8],
    pos: usize,
    depth: usize,
}

impl LiteralParser<'_> {
    fn skip_ws(&mut self) {
        while self.pos < self.bytes.len() && self.bytes[self.pos].is_ascii_whitespace() {
            self.pos += 1;
        }
    }

    fn peek(&mut self) -> Option<u8> {
        self.skip_ws();
        self.bytes.get(self.pos).copied()
    }

    fn expect(&mut self, c: u8) -> Result<()> {
        if self.peek() == Some(c) {
            self.pos += 1;
            Ok(())
        } else {
            Err(malformed(format!("header: expected {:?} at {}", char::from(c), self.pos)))
        }
    }

    fn sequence(&mut self, close: u8) -> Result<Vec<Literal>> {
        let mut items = Vec::new();
        loop {
            if self.peek() == Some(close) {
                self.pos += 1;
                return Ok(items);
            }
            items.push(self.value()?);
            match self.peek() {
                Some(b',') => self.pos += 1,
                Some(c) if c == close => {}
                _ => return Err(malformed(format!("header: expected ',' or {:?} at {}", char::from(close), self.pos))),
            }
        }
    }

    fn value(&mut self) -> Result<Literal> {
        self.depth += 1;
        if self.depth > 32 {
            return Err(malformed("header nests too deeply"));
        }
        let result = match self.peek() {
            Some(b'{') => {
                self.pos += 1;
                let mut items = Vec::new();
                loop {
                    if self.peek() == Some(b'}') {
                        self.pos += 1;
                        break;
                    }
                    let key = match self.value()? {
                        Literal::Str(s) => s,
                        _ => return Err(malformed("header: dict key is not a string")),
                    };
                    self.expect(b':')?;
                    let value = self.value()?;
                    items.push((key, value));
                    match self.peek() {
                        Some(b',') => self.pos += 1,
                        Some(b'}') => {}
                        _ => return Err(malformed(format!("header: expected ',' or '}}' at {}", self.pos))),
                    }
                }
                Ok(Literal::Dict(items))
            }
            Some(b'(') => {
                self.pos += 1;
                self.sequence(b')').map(Literal::Tuple)
            }
            Some(b'[') => {
                self.pos += 1;
                self.sequence(b']').map(Literal::List)
            }
            Some(quote @ (b'\'' | b'"')) => {
                self.pos += 1;
                let start = self.pos;
                while self.pos < self.bytes.len() && self.bytes[self.pos] != quote {
                    self.pos += 1;
                }
                if self.pos >= self.bytes.len() {
                    return Err(malformed("header: unterminated string"));
                }
                let s = String::from_utf8_lossy(&self.bytes[start..self.pos]).into_owned();
                self.pos += 1;
                Ok(Literal::Str(s))
            }
            Some(c) if c.is_ascii_digit() || c == b'-' => {
                let start = self.pos;
                self.pos += 1;
                while self.pos < self.bytes.len() && self.bytes[self.pos].is_ascii_digit() {
                    self.pos += 1;
                }
                let text = std::str::from_utf8(&self.bytes[start..self.pos]).expect("ascii");
                // py2-era headers write longs as `3L`.
                if self.bytes.get(self.pos) == Some(&b'L') {
                    self.pos += 1;
                }
                text.parse().map(Literal::Int).map_err(|_| malformed(format!("header: bad integer {text:?}")))
            }
            Some(_) => {
                let rest = &self.bytes[self.pos..];
                for (word, literal) in
                    [("True", Literal::Bool(true)), ("False", Literal::Bool(false)), ("None", Literal::None)]
                {
                    if rest.starts_with(word.as_bytes()) {
                        self.pos += word.len();
                        self.depth -= 1;
                        return Ok(literal);
                    }
                }
                Err(malformed(format!("header: unexpected text at {}", self.pos)))
            }
            None => Err(malformed("header ends early")),
        };
        self.depth -= 1;
        result
    }
}
