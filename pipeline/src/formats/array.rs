//! numpy's semantics for the arrays of the value tree ([`super::value`] holds their types):
//! dtype strings, raw bytes to elements, shapes and C/Fortran order, typed access. Data is
//! always held in C (row-major) order; Fortran order in a file is converted on read.

use super::error::{Error, Result};
use super::value::Value;
pub use super::value::{ArrayData, Dtype, Kind, NdArray};
use std::fmt;

impl Dtype {
    pub const F32: Dtype = Dtype { kind: Kind::Float, itemsize: 4, big_endian: false };
    pub const F64: Dtype = Dtype { kind: Kind::Float, itemsize: 8, big_endian: false };
    pub const I64: Dtype = Dtype { kind: Kind::Int, itemsize: 8, big_endian: false };
    pub const OBJECT: Dtype = Dtype { kind: Kind::Object, itemsize: 8, big_endian: false };

    /// Parses a numpy type string: `<f8`, `|b1`, `>i4`, `<U5`, `|S3`, `|O`, or the
    /// byte-order-less forms pickles carry (`f8`, `O8`, `U5`, `b1`).
    pub fn from_descr(descr: &str) -> Result<Dtype> {
        let bad = || Error::malformed("dtype", format!("unsupported dtype descr {descr:?}"));
        let (big_endian, rest) = match descr.as_bytes().first() {
            Some(b'>') => (true, &descr[1..]),
            Some(b'<' | b'|' | b'=') => (false, &descr[1..]),
            _ => (false, descr),
        };
        let mut chars = rest.chars();
        let code = chars.next().ok_or_else(bad)?;
        let digits = chars.as_str();
        let number: Option<usize> = if digits.is_empty() { None } else { Some(digits.parse().map_err(|_| bad())?) };
        let (kind, itemsize) = match (code, number) {
            ('b', Some(1)) | ('?', None) => (Kind::Bool, 1),
            ('i', Some(n @ (1 | 2 | 4 | 8))) => (Kind::Int, n),
            ('u', Some(n @ (1 | 2 | 4 | 8))) => (Kind::UInt, n),
            ('B', None) => (Kind::UInt, 1),
            ('f', Some(n @ (2 | 4 | 8))) => (Kind::Float, n),
            ('S' | 'a', Some(n)) => (Kind::Bytes, n),
            ('S' | 'a', None) => (Kind::Bytes, 0),
            ('U', Some(n)) => (Kind::Unicode, n.checked_mul(4).ok_or_else(bad)?),
            ('U', None) => (Kind::Unicode, 0),
            ('O', None | Some(8) | Some(4)) => (Kind::Object, 8),
            _ => return Err(bad()),
        };
        Ok(Dtype { kind, itemsize, big_endian: big_endian && itemsize > 1 && kind != Kind::Object })
    }

    /// numpy's name for the dtype (`float32`, `<U5`, ...), as error messages print it.
    pub fn name(&self) -> String {
        match self.kind {
            Kind::Bool => "bool".into(),
            Kind::Int => format!("int{}", self.itemsize * 8),
            Kind::UInt => format!("uint{}", self.itemsize * 8),
            Kind::Float => format!("float{}", self.itemsize * 8),
            Kind::Bytes => format!("|S{}", self.itemsize),
            Kind::Unicode => format!("<U{}", self.itemsize / 4),
            Kind::Object => "object".into(),
        }
    }
}

impl fmt::Display for Dtype {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.name())?;
        if self.big_endian {
            f.write_str(" (big-endian)")?;
        }
        Ok(())
    }
}

impl ArrayData {
    pub fn len(&self) -> usize {
        match self {
            ArrayData::Bool(v) => v.len(),
            ArrayData::I8(v) => v.len(),
            ArrayData::I16(v) => v.len(),
            ArrayData::I32(v) => v.len(),
            ArrayData::I64(v) => v.len(),
            ArrayData::U8(v) => v.len(),
            ArrayData::U16(v) => v.len(),
            ArrayData::U32(v) => v.len(),
            ArrayData::U64(v) => v.len(),
            ArrayData::F32(v) => v.len(),
            ArrayData::F64(v) => v.len(),
            ArrayData::Bytes(v) => v.len(),
            ArrayData::Str(v) => v.len(),
            ArrayData::Object(v) => v.len(),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Element `i` as f64, for numeric kinds.
    pub fn get_f64(&self, i: usize) -> Option<f64> {
        Some(match self {
            ArrayData::Bool(v) => f64::from(u8::from(*v.get(i)?)),
            ArrayData::I8(v) => f64::from(*v.get(i)?),
            ArrayData::I16(v) => f64::from(*v.get(i)?),
            ArrayData::I32(v) => f64::from(*v.get(i)?),
            ArrayData::I64(v) => *v.get(i)? as f64,
            ArrayData::U8(v) => f64::from(*v.get(i)?),
            ArrayData::U16(v) => f64::from(*v.get(i)?),
            ArrayData::U32(v) => f64::from(*v.get(i)?),
            ArrayData::U64(v) => *v.get(i)? as f64,
            ArrayData::F32(v) => f64::from(*v.get(i)?),
            ArrayData::F64(v) => *v.get(i)?,
            _ => return None,
        })
    }

    /// Element `i` as i128 for integer and bool kinds (wide enough for u64 and i64).
    pub fn get_int(&self, i: usize) -> Option<i128> {
        Some(match self {
            ArrayData::Bool(v) => i128::from(u8::from(*v.get(i)?)),
            ArrayData::I8(v) => i128::from(*v.get(i)?),
            ArrayData::I16(v) => i128::from(*v.get(i)?),
            ArrayData::I32(v) => i128::from(*v.get(i)?),
            ArrayData::I64(v) => i128::from(*v.get(i)?),
            ArrayData::U8(v) => i128::from(*v.get(i)?),
            ArrayData::U16(v) => i128::from(*v.get(i)?),
            ArrayData::U32(v) => i128::from(*v.get(i)?),
            ArrayData::U64(v) => i128::from(*v.get(i)?),
            _ => return None,
        })
    }

    /// Reorders elements from Fortran (column-major) to C (row-major) order.
    fn fortran_to_c(self, shape: &[usize]) -> ArrayData {
        fn permute<T: Clone>(data: Vec<T>, shape: &[usize]) -> Vec<T> {
            if shape.len() < 2 || data.is_empty() {
                return data;
            }
            // Fortran strides: the first axis is contiguous.
            let mut f_strides = vec![1usize; shape.len()];
            for k in 1..shape.len() {
                f_strides[k] = f_strides[k - 1] * shape[k - 1];
            }
            let mut index = vec![0usize; shape.len()];
            let mut out = Vec::with_capacity(data.len());
            for _ in 0..data.len() {
                let offset: usize = index.iter().zip(&f_strides).map(|(i, s)| i * s).sum();
                out.push(data[offset].clone());
                for k in (0..shape.len()).rev() {
                    index[k] += 1;
                    if index[k] < shape[k] {
                        break;
                    }
                    index[k] = 0;
                }
            }
            out
        }
        match self {
            ArrayData::Bool(v) => ArrayData::Bool(permute(v, shape)),
            ArrayData::I8(v) => ArrayData::I8(permute(v, shape)),
            ArrayData::I16(v) => ArrayData::I16(permute(v, shape)),
            ArrayData::I32(v) => ArrayData::I32(permute(v, shape)),
            ArrayData::I64(v) => ArrayData::I64(permute(v, shape)),
            ArrayData::U8(v) => ArrayData::U8(permute(v, shape)),
            ArrayData::U16(v) => ArrayData::U16(permute(v, shape)),
            ArrayData::U32(v) => ArrayData::U32(permute(v, shape)),
            ArrayData::U64(v) => ArrayData::U64(permute(v, shape)),
            ArrayData::F32(v) => ArrayData::F32(permute(v, shape)),
            ArrayData::F64(v) => ArrayData::F64(permute(v, shape)),
            ArrayData::Bytes(v) => ArrayData::Bytes(permute(v, shape)),
            ArrayData::Str(v) => ArrayData::Str(permute(v, shape)),
            ArrayData::Object(v) => ArrayData::Object(permute(v, shape)),
        }
    }
}

/// Most elements accepted for a zero-width dtype (nothing in the file bounds them).
pub const MAX_ZERO_WIDTH_ELEMENTS: usize = 1 << 16;

/// Number of elements of `shape`, or an error when the product overflows.
pub fn element_count(shape: &[usize]) -> Result<usize> {
    shape.iter().try_fold(1usize, |acc, &d| acc.checked_mul(d)).ok_or_else(|| {
        Error::malformed("array", format!("shape {} has more elements than can exist", shape_str(shape)))
    })
}

/// `(120, 45)`, numpy style.
pub fn shape_str(shape: &[usize]) -> String {
    match shape {
        [one] => format!("({one},)"),
        _ => format!("({})", shape.iter().map(|d| d.to_string()).collect::<Vec<_>>().join(", ")),
    }
}

macro_rules! decode_numbers {
    ($raw:expr, $big:expr, $t:ty, $n:expr) => {{
        let chunks = $raw.chunks_exact($n);
        if $big {
            chunks.map(|c| <$t>::from_be_bytes(c.try_into().expect("chunk size"))).collect()
        } else {
            chunks.map(|c| <$t>::from_le_bytes(c.try_into().expect("chunk size"))).collect()
        }
    }};
}

/// IEEE 754 half to f32 (exact).
pub fn f16_to_f32(bits: u16) -> f32 {
    let sign = if bits & 0x8000 != 0 { -1.0f32 } else { 1.0 };
    let exponent = i32::from((bits >> 10) & 0x1f);
    let mantissa = f32::from(bits & 0x3ff);
    match exponent {
        0 => sign * mantissa * 2f32.powi(-24),
        31 if mantissa == 0.0 => sign * f32::INFINITY,
        31 => f32::NAN,
        e => sign * (1.0 + mantissa / 1024.0) * 2f32.powi(e - 15),
    }
}

impl NdArray {
    /// Decodes `raw` (exactly `count × itemsize` bytes, checked) into an array of the
    /// given dtype and shape. Object arrays cannot come from raw bytes.
    pub fn from_raw(dtype: Dtype, shape: Vec<usize>, fortran_order: bool, raw: &[u8]) -> Result<NdArray> {
        let count = element_count(&shape)?;
        let expected = count.checked_mul(dtype.itemsize).ok_or_else(|| {
            Error::malformed("array", format!("{} × {} bytes overflows", shape_str(&shape), dtype.itemsize))
        })?;
        // Zero-width elements (`S0`, `U0`) take no bytes, so the payload cannot bound
        // their number: cap it instead of materialising trillions of empty strings.
        if dtype.itemsize == 0 && count > MAX_ZERO_WIDTH_ELEMENTS {
            return Err(Error::malformed(
                "array",
                format!(
                    "{} array of shape {} has {count} zero-width elements; refusing",
                    dtype.name(),
                    shape_str(&shape)
                ),
            ));
        }
        if raw.len() != expected {
            return Err(Error::malformed(
                "array",
                format!(
                    "{} array of shape {} needs {expected} bytes of data, found {}",
                    dtype.name(),
                    shape_str(&shape),
                    raw.len()
                ),
            ));
        }
        let big = dtype.big_endian;
        let data = match (dtype.kind, dtype.itemsize) {
            (Kind::Bool, 1) => ArrayData::Bool(raw.iter().map(|&b| b != 0).collect()),
            (Kind::Int, 1) => ArrayData::I8(raw.iter().map(|&b| b as i8).collect()),
            (Kind::Int, 2) => ArrayData::I16(decode_numbers!(raw, big, i16, 2)),
            (Kind::Int, 4) => ArrayData::I32(decode_numbers!(raw, big, i32, 4)),
            (Kind::Int, 8) => ArrayData::I64(decode_numbers!(raw, big, i64, 8)),
            (Kind::UInt, 1) => ArrayData::U8(raw.to_vec()),
            (Kind::UInt, 2) => ArrayData::U16(decode_numbers!(raw, big, u16, 2)),
            (Kind::UInt, 4) => ArrayData::U32(decode_numbers!(raw, big, u32, 4)),
            (Kind::UInt, 8) => ArrayData::U64(decode_numbers!(raw, big, u64, 8)),
            (Kind::Float, 2) => {
                let bits: Vec<u16> = decode_numbers!(raw, big, u16, 2);
                ArrayData::F32(bits.into_iter().map(f16_to_f32).collect())
            }
            (Kind::Float, 4) => ArrayData::F32(decode_numbers!(raw, big, f32, 4)),
            (Kind::Float, 8) => ArrayData::F64(decode_numbers!(raw, big, f64, 8)),
            (Kind::Bytes, n) => ArrayData::Bytes(if n == 0 {
                vec![Vec::new(); count]
            } else {
                raw.chunks_exact(n)
                    .map(|c| {
                        let end = c.iter().rposition(|&b| b != 0).map_or(0, |p| p + 1);
                        c[..end].to_vec()
                    })
                    .collect()
            }),
            (Kind::Unicode, n) => {
                let mut strings = Vec::with_capacity(count);
                if n == 0 {
                    strings.resize(count, String::new());
                } else {
                    for (index, c) in raw.chunks_exact(n).enumerate() {
                        let units: Vec<u32> = decode_numbers!(c, big, u32, 4);
                        let end = units.iter().rposition(|&u| u != 0).map_or(0, |p| p + 1);
                        let s: Option<String> = units[..end].iter().map(|&u| char::from_u32(u)).collect();
                        strings.push(s.ok_or_else(|| {
                            Error::malformed(
                                "array",
                                format!("element {index} of a {} array is not valid UTF-32", dtype.name()),
                            )
                        })?);
                    }
                }
                ArrayData::Str(strings)
            }
            _ => {
                return Err(Error::malformed("array", format!("{} arrays have no raw byte layout", dtype.name())));
            }
        };
        let data = if fortran_order { data.fortran_to_c(&shape) } else { data };
        Ok(NdArray { dtype, shape, data, fortran_order, subclass: None })
    }

    /// An object array from its elements (given in the file's order).
    pub fn from_objects(shape: Vec<usize>, fortran_order: bool, items: Vec<Value>) -> Result<NdArray> {
        let count = element_count(&shape)?;
        if items.len() != count {
            return Err(Error::malformed(
                "array",
                format!("object array of shape {} needs {count} elements, found {}", shape_str(&shape), items.len()),
            ));
        }
        let data = ArrayData::Object(items);
        let data = if fortran_order { data.fortran_to_c(&shape) } else { data };
        Ok(NdArray { dtype: Dtype::OBJECT, shape, data, fortran_order, subclass: None })
    }

    pub fn len(&self) -> usize {
        self.data.len()
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// `float32 (120, 45)`, for messages.
    pub fn describe(&self) -> String {
        format!("{} {}", self.dtype.name(), shape_str(&self.shape))
    }
}
