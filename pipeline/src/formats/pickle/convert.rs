//! Conversions of pickled values: ints and shapes, raw array bytes, latin1 (py2 `str`)
//! text, and one-line renderings for messages.

use super::malformed;
use crate::formats::error::Result;
use crate::formats::value::Value;

pub(super) fn as_usize(v: &Value) -> Option<usize> {
    match v {
        Value::Int(i) => usize::try_from(*i).ok(),
        _ => None,
    }
}

pub(super) fn usize_tuple(v: &Value) -> Option<Vec<usize>> {
    match v {
        Value::Tuple(items) | Value::List(items) => items.iter().map(as_usize).collect(),
        _ => None,
    }
}

/// A one-line rendering of a value for messages.
pub(super) fn brief(v: &Value) -> String {
    match v {
        Value::Str(s) => format!("{s:?}"),
        Value::Int(i) => i.to_string(),
        other => other.kind_name(),
    }
}

/// Raw array bytes from a pickled `raw` field: bytes, a py2 str (latin1 code points) or
/// the result of `_codecs.encode`.
pub(super) fn raw_bytes(v: &Value, what: &str) -> Result<Vec<u8>> {
    match v {
        Value::Bytes(b) => Ok(b.clone()),
        Value::Str(s) => {
            latin1_bytes(s).ok_or_else(|| malformed(format!("{what}: str holds characters beyond latin1")))
        }
        other => Err(malformed(format!("{what}: expected bytes, found {}", other.kind_name()))),
    }
}

pub(super) fn latin1_bytes(s: &str) -> Option<Vec<u8>> {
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
pub(super) fn latin1_string(bytes: &[u8]) -> String {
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
