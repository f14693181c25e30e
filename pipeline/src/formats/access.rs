//! Typed access into a value tree, with errors that name the path into the file:
//! `value.at().get("right")?.get("pose")?.f64_array("T,45")?` fails with
//! `right.pose: expected float array of shape (T,45), found int32 (120, 44)`.
//!
//! Accessors see through the wrappers the datasets use: 0-d object arrays (`np.save` of a
//! dict, GRAB's npz members) act as their item, chumpy `Ch`/`Select` as their value,
//! scipy `csc_matrix` as its dense matrix, numpy scalars and 0-d arrays as numbers.

use super::array::{ArrayData, Kind, NdArray, element_count, shape_str};
use super::error::{Error, Result};
use super::value::{Object, Value, dict_get};
use std::borrow::Cow;

/// Dense results of an accessor: shape + C-order data.
#[derive(Clone, Debug, PartialEq)]
pub struct Tensor<T> {
    pub shape: Vec<usize>,
    pub data: Vec<T>,
}

impl<T: Copy> Tensor<T> {
    /// Row `i` of a 2-D tensor.
    pub fn row(&self, i: usize) -> &[T] {
        let width = self.shape.get(1).copied().unwrap_or(1);
        &self.data[i * width..(i + 1) * width]
    }
}

/// A compressed-sparse-column matrix (scipy's `csc_matrix`).
#[derive(Clone, Debug, PartialEq)]
pub struct Csc {
    pub rows: usize,
    pub cols: usize,
    pub data: Vec<f64>,
    pub indices: Vec<usize>,
    pub indptr: Vec<usize>,
}

/// Largest dense matrix a sparse one may be expanded to.
const MAX_DENSE_ELEMENTS: usize = 1 << 24;
const MAX_WRAPPER_DEPTH: usize = 16;

/// A position in a value tree: the value and the path that led to it.
#[derive(Clone, Debug)]
pub struct At<'a> {
    value: &'a Value,
    path: String,
}

impl Value {
    /// Starts typed access at this value (the root of a file).
    pub fn at(&self) -> At<'_> {
        At { value: self, path: String::new() }
    }
}

/// A shape pattern: `"T,45"` (names match anything, the same name must match the same size).
fn check_shape(shape: &[usize], spec: &str) -> bool {
    if spec.trim().is_empty() {
        return true;
    }
    let dims: Vec<&str> = spec.split(',').map(str::trim).collect();
    if dims.len() != shape.len() {
        return false;
    }
    let mut bound: Vec<(&str, usize)> = Vec::new();
    for (dim, &size) in dims.iter().zip(shape) {
        if let Ok(n) = dim.parse::<usize>() {
            if n != size {
                return false;
            }
        } else if let Some(&(_, prior)) = bound.iter().find(|(name, _)| name == dim) {
            if prior != size {
                return false;
            }
        } else {
            bound.push((dim, size));
        }
    }
    true
}

fn spec_text(spec: &str) -> String {
    if spec.trim().is_empty() { String::new() } else { format!(" of shape ({})", spec.replace(' ', "")) }
}

fn object_attr<'a>(object: &'a Object, key: &str) -> Option<&'a Value> {
    object.attr(key).or_else(|| crate::formats::value::dict_get(&object.dict_items, key))
}

impl<'a> At<'a> {
    pub fn value(&self) -> &'a Value {
        self.value
    }

    /// The path from the root (`right.pose`, `obj[0].obj_mesh`); `<root>` at the top.
    pub fn path(&self) -> &str {
        if self.path.is_empty() { "<root>" } else { &self.path }
    }

    fn child(&self, value: &'a Value, step: &str) -> At<'a> {
        let path = if self.path.is_empty() || step.starts_with('[') {
            format!("{}{step}", self.path)
        } else {
            format!("{}.{step}", self.path)
        };
        At { value, path }
    }

    fn unexpected(&self, expected: impl Into<String>, found: impl Into<String>) -> Error {
        Error::Unexpected { path: self.path().to_owned(), expected: expected.into(), found: found.into() }
    }

    /// The value with 0-d object arrays unwrapped (`np.load(...).item()`).
    fn item(&self) -> &'a Value {
        let mut v = self.value;
        for _ in 0..MAX_WRAPPER_DEPTH {
            match v {
                Value::Array(NdArray { data: ArrayData::Object(items), shape, .. })
                    if shape.is_empty() && items.len() == 1 =>
                {
                    v = &items[0]
                }
                _ => break,
            }
        }
        v
    }

    /// Keys of a dict (or of an object's state), as strings.
    pub fn keys(&self) -> Vec<String> {
        let items: &[(Value, Value)] = match self.item() {
            Value::Dict(items) => items,
            Value::Object(o) => match &o.state {
                Some(Value::Dict(items)) => items,
                _ => &o.dict_items,
            },
            _ => &[],
        };
        items.iter().map(|(k, _)| key_text(k)).collect()
    }

    /// `self[key]` of a dict, an object's attribute, or a dict-like object's item.
    pub fn get(&self, key: &str) -> Result<At<'a>> {
        self.opt(key).ok_or_else(|| {
            let keys = self.keys();
            let available =
                if keys.is_empty() { format!("nothing: it is {}", self.item().kind_name()) } else { keys.join(", ") };
            Error::Missing { path: self.path().to_owned(), key: format!("key {key:?}"), available }
        })
    }

    /// Like [`get`](Self::get) but `None` when the key is missing.
    pub fn opt(&self, key: &str) -> Option<At<'a>> {
        let found = match self.item() {
            Value::Dict(items) => dict_get(items, key),
            Value::Object(o) => object_attr(o, key),
            _ => None,
        };
        found.map(|v| self.child(v, key))
    }

    /// Like [`opt`](Self::opt), also `None` when the value is Python `None`.
    pub fn opt_some(&self, key: &str) -> Option<At<'a>> {
        self.opt(key).filter(|a| !matches!(a.item(), Value::None))
    }

    /// A dict item under a non-string key (HOI4D's `obj` is keyed by ints).
    pub fn get_int_key(&self, key: i64) -> Result<At<'a>> {
        if let Value::Dict(items) = self.item()
            && let Some((_, v)) = items.iter().find(|(k, _)| matches!(k, Value::Int(i) if *i == key))
        {
            return Ok(self.child(v, &format!("[{key}]")));
        }
        Err(Error::Missing {
            path: self.path().to_owned(),
            key: format!("key {key}"),
            available: self.keys().join(", "),
        })
    }

    /// Element `i` of a list, tuple or object array.
    pub fn index(&self, i: usize) -> Result<At<'a>> {
        let items: &[Value] = match self.item() {
            Value::List(v) | Value::Tuple(v) => v,
            Value::Array(NdArray { data: ArrayData::Object(v), .. }) => v,
            other => return Err(self.unexpected(format!("a sequence to take element {i} of"), other.kind_name())),
        };
        items.get(i).map(|v| self.child(v, &format!("[{i}]"))).ok_or_else(|| Error::Missing {
            path: self.path().to_owned(),
            key: format!("element {i}"),
            available: format!("{} elements", items.len()),
        })
    }

    /// Number of items of a list, tuple, dict or array.
    pub fn len(&self) -> Result<usize> {
        match self.item() {
            Value::List(v) | Value::Tuple(v) | Value::Set(v) => Ok(v.len()),
            Value::Dict(v) => Ok(v.len()),
            Value::Array(a) => Ok(a.len()),
            other => Err(self.unexpected("a container", other.kind_name())),
        }
    }

    pub fn is_empty(&self) -> Result<bool> {
        self.len().map(|n| n == 0)
    }

    /// A string: str, UTF-8 bytes, or a 0-d `U`/`S` array.
    pub fn as_str(&self) -> Result<String> {
        match self.item() {
            Value::Str(s) => Ok(s.clone()),
            Value::Bytes(b) => {
                String::from_utf8(b.clone()).map_err(|_| self.unexpected("a string", "bytes that are not UTF-8"))
            }
            Value::Array(NdArray { data: ArrayData::Str(v), shape, .. }) if shape.is_empty() => Ok(v[0].clone()),
            Value::Array(NdArray { data: ArrayData::Bytes(v), shape, .. }) if shape.is_empty() => {
                String::from_utf8(v[0].clone()).map_err(|_| self.unexpected("a string", "bytes that are not UTF-8"))
            }
            other => Err(self.unexpected("a string", other.kind_name())),
        }
    }

    /// A number: int, float, bool, numpy scalar or 0-d/1-element numeric array.
    pub fn as_f64(&self) -> Result<f64> {
        match self.item() {
            Value::Int(i) => Ok(*i as f64),
            Value::Float(f) => Ok(*f),
            Value::Bool(b) => Ok(f64::from(u8::from(*b))),
            Value::Array(a) if a.len() == 1 => {
                a.data.get_f64(0).ok_or_else(|| self.unexpected("a number", a.describe()))
            }
            other => Err(self.unexpected("a number", other.kind_name())),
        }
    }

    /// An integer: int, bool, integer numpy scalar or 0-d/1-element integer array.
    pub fn as_i64(&self) -> Result<i64> {
        let wide = match self.item() {
            Value::Int(i) => i128::from(*i),
            Value::Bool(b) => i128::from(u8::from(*b)),
            Value::Array(a) if a.len() == 1 => {
                a.data.get_int(0).ok_or_else(|| self.unexpected("an integer", a.describe()))?
            }
            other => return Err(self.unexpected("an integer", other.kind_name())),
        };
        i64::try_from(wide).map_err(|_| self.unexpected("an integer that fits 64 bits", wide.to_string()))
    }

    pub fn as_bool(&self) -> Result<bool> {
        match self.item() {
            Value::Bool(b) => Ok(*b),
            Value::Array(NdArray { data: ArrayData::Bool(v), .. }) if v.len() == 1 => Ok(v[0]),
            other => Err(self.unexpected("a bool", other.kind_name())),
        }
    }

    /// The array this value stands for, through 0-d object arrays, chumpy objects and
    /// sparse matrices.
    pub fn array(&self) -> Result<Cow<'a, NdArray>> {
        resolve_array(self.item(), 0)
            .map_err(|found| self.unexpected("an array", found))?
            .ok_or_else(|| self.unexpected("an array", self.item().kind_name()))
    }

    /// A float array (float16/32/64) as f64, any shape.
    pub fn as_array_f64(&self) -> Result<Tensor<f64>> {
        self.f64_array("")
    }

    /// A float array as f64 whose shape matches `spec` (`"T,45"`; `""` for any).
    pub fn f64_array(&self, spec: &str) -> Result<Tensor<f64>> {
        let expected = format!("float array{}", spec_text(spec));
        let array = self.array().map_err(|_| self.unexpected(&expected, self.item().kind_name()))?;
        if array.dtype.kind != Kind::Float || !check_shape(&array.shape, spec) {
            return Err(self.unexpected(expected, array.describe()));
        }
        let data = (0..array.len()).map(|i| array.data.get_f64(i).expect("float data")).collect();
        Ok(Tensor { shape: array.shape.clone(), data })
    }

    /// [`f64_array`](Self::f64_array), or a list (tuple) of arrays of the spec's shape
    /// without its first dimension, stacked along it: `"T,3,3"` accepts a (T,3,3) array or
    /// a list of T (3,3) arrays (CAMS stores per-frame tensors either way).
    pub fn f64_array_or_list(&self, spec: &str) -> Result<Tensor<f64>> {
        let items = match self.item() {
            Value::List(v) | Value::Tuple(v) => v,
            _ => return self.f64_array(spec),
        };
        let rest = spec.split_once(',').map_or("", |(_, rest)| rest);
        if items.is_empty() {
            return Err(self.unexpected(format!("float array{} or a list of arrays", spec_text(spec)), "an empty list"));
        }
        let mut shape = vec![items.len()];
        let mut data = Vec::new();
        for (i, item) in items.iter().enumerate() {
            let t = self.child(item, &format!("[{i}]")).f64_array(rest)?;
            if i == 0 {
                shape.extend_from_slice(&t.shape);
            } else if t.shape[..] != shape[1..] {
                return Err(self
                    .child(item, &format!("[{i}]"))
                    .unexpected(format!("shape {} like element 0", shape_str(&shape[1..])), shape_str(&t.shape)));
            }
            data.extend(t.data);
        }
        if !check_shape(&shape, spec) {
            return Err(self.unexpected(
                format!("float array{} or a list of arrays", spec_text(spec)),
                format!("a list stacking to {}", shape_str(&shape)),
            ));
        }
        Ok(Tensor { shape, data })
    }

    /// A float array as f32 (single rounding from the stored value).
    pub fn f32_array(&self, spec: &str) -> Result<Tensor<f32>> {
        let t = self.f64_array(spec)?;
        Ok(Tensor { shape: t.shape, data: t.data.into_iter().map(|v| v as f32).collect() })
    }

    /// An integer or bool array as i64, any shape.
    pub fn as_array_i64(&self) -> Result<Tensor<i64>> {
        self.i64_array("")
    }

    /// An integer or bool array as i64 whose shape matches `spec`.
    pub fn i64_array(&self, spec: &str) -> Result<Tensor<i64>> {
        let expected = format!("integer array{}", spec_text(spec));
        let array = self.array().map_err(|_| self.unexpected(&expected, self.item().kind_name()))?;
        if !matches!(array.dtype.kind, Kind::Int | Kind::UInt | Kind::Bool) || !check_shape(&array.shape, spec) {
            return Err(self.unexpected(expected, array.describe()));
        }
        let data = (0..array.len())
            .map(|i| {
                let v = array.data.get_int(i).expect("integer data");
                i64::try_from(v).map_err(|_| self.unexpected("integers that fit 64 bits", v.to_string()))
            })
            .collect::<Result<_>>()?;
        Ok(Tensor { shape: array.shape.clone(), data })
    }

    /// A scipy `csc_matrix`.
    pub fn as_csc(&self) -> Result<Csc> {
        match self.item() {
            Value::Object(o) if is_csc(&o.class) => {
                csc_from_object(o).map_err(|m| self.unexpected("a valid csc_matrix", m))
            }
            other => Err(self.unexpected("a scipy csc_matrix", other.kind_name())),
        }
    }
}

fn key_text(k: &Value) -> String {
    match k {
        Value::Str(s) => s.clone(),
        Value::Bytes(b) => String::from_utf8_lossy(b).into_owned(),
        Value::Int(i) => i.to_string(),
        other => other.kind_name(),
    }
}

fn is_csc(class: &str) -> bool {
    matches!(class, "scipy.sparse.csc.csc_matrix" | "scipy.sparse._csc.csc_matrix")
}

fn usize_items(v: &Value, what: &str) -> Result<Vec<usize>, String> {
    let array = match resolve_array(v, 0)? {
        Some(a) => a,
        None => return Err(format!("{what} is {}", v.kind_name())),
    };
    (0..array.len())
        .map(|i| {
            array
                .data
                .get_int(i)
                .and_then(|x| usize::try_from(x).ok())
                .ok_or_else(|| format!("{what} holds a non-index value"))
        })
        .collect()
}

fn csc_from_object(o: &Object) -> Result<Csc, String> {
    let field = |k: &str| o.attr(k).ok_or_else(|| format!("csc_matrix state lacks {k}"));
    let shape = o.attr("_shape").or_else(|| o.attr("shape")).ok_or("csc_matrix state lacks _shape")?;
    let (rows, cols) = match shape {
        Value::Tuple(d) if d.len() == 2 => match (&d[0], &d[1]) {
            (Value::Int(r), Value::Int(c)) if *r >= 0 && *c >= 0 => (*r as usize, *c as usize),
            _ => return Err("csc_matrix shape is not two non-negative ints".into()),
        },
        _ => return Err("csc_matrix shape is not a pair".into()),
    };
    let data_array = resolve_array(field("data")?, 0)?.ok_or("csc_matrix data is not an array")?;
    let data: Vec<f64> = (0..data_array.len())
        .map(|i| data_array.data.get_f64(i).ok_or("csc_matrix data is not numeric"))
        .collect::<Result<_, _>>()?;
    let indices = usize_items(field("indices")?, "indices")?;
    let indptr = usize_items(field("indptr")?, "indptr")?;
    if indptr.len() != cols + 1
        || indptr.windows(2).any(|w| w[0] > w[1])
        || indptr.last() != Some(&data.len())
        || indices.len() != data.len()
    {
        return Err(format!(
            "inconsistent csc structure (shape {rows}x{cols}, {} values, {} indices, {} indptr)",
            data.len(),
            indices.len(),
            indptr.len()
        ));
    }
    if indices.iter().any(|&r| r >= rows) {
        return Err("row index out of range".into());
    }
    Ok(Csc { rows, cols, data, indices, indptr })
}

impl Csc {
    /// Row-major dense matrix.
    pub fn to_dense(&self) -> Vec<f64> {
        let mut dense = vec![0.0; self.rows * self.cols];
        for col in 0..self.cols {
            for p in self.indptr[col]..self.indptr[col + 1] {
                dense[self.indices[p] * self.cols + col] += self.data[p];
            }
        }
        dense
    }
}

/// Resolves a value to an array. `Ok(None)`: not array-like; `Err`: array-like but broken.
fn resolve_array(v: &Value, depth: usize) -> Result<Option<Cow<'_, NdArray>>, String> {
    if depth > MAX_WRAPPER_DEPTH {
        return Err("array wrappers nest too deeply".into());
    }
    match v {
        Value::Array(a) => match &a.data {
            ArrayData::Object(items) if a.shape.is_empty() && items.len() == 1 => resolve_array(&items[0], depth + 1),
            _ => Ok(Some(Cow::Borrowed(a))),
        },
        Value::Object(o) => match o.class.as_str() {
            "chumpy.ch.Ch" => match o.attr("x") {
                Some(x) => resolve_array(x, depth + 1),
                None => Err("chumpy Ch without x".into()),
            },
            "chumpy.reordering.Select" => {
                let a = o.attr("a").ok_or("chumpy Select without a")?;
                let a = resolve_array(a, depth + 1)?.ok_or("chumpy Select's a is not an array")?;
                let idxs = usize_items(o.attr("idxs").ok_or("chumpy Select without idxs")?, "idxs")?;
                let shape = match o.attr("preferred_shape") {
                    Some(Value::Tuple(d)) => d
                        .iter()
                        .map(|x| match x {
                            Value::Int(i) if *i >= 0 => Ok(*i as usize),
                            _ => Err("bad preferred_shape".to_string()),
                        })
                        .collect::<Result<Vec<_>, _>>()?,
                    _ => vec![idxs.len()],
                };
                if element_count(&shape).map_err(|e| e.to_string())? != idxs.len() {
                    return Err(format!("Select of {} indices cannot take shape {}", idxs.len(), shape_str(&shape)));
                }
                if idxs.iter().any(|&i| i >= a.len()) {
                    return Err("Select index out of range".into());
                }
                let data = match &a.data {
                    ArrayData::F64(src) => ArrayData::F64(idxs.iter().map(|&i| src[i]).collect()),
                    ArrayData::F32(src) => ArrayData::F32(idxs.iter().map(|&i| src[i]).collect()),
                    ArrayData::I64(src) => ArrayData::I64(idxs.iter().map(|&i| src[i]).collect()),
                    ArrayData::I32(src) => ArrayData::I32(idxs.iter().map(|&i| src[i]).collect()),
                    _ => return Err(format!("Select over {} is not supported", a.describe())),
                };
                Ok(Some(Cow::Owned(NdArray { dtype: a.dtype, shape, data, fortran_order: false, subclass: None })))
            }
            class if is_csc(class) => {
                let csc = csc_from_object(o)?;
                if csc.rows.saturating_mul(csc.cols) > MAX_DENSE_ELEMENTS {
                    return Err(format!("sparse {}x{} matrix is too large to densify", csc.rows, csc.cols));
                }
                let data = ArrayData::F64(csc.to_dense());
                let dtype = super::array::Dtype::F64;
                Ok(Some(Cow::Owned(NdArray {
                    dtype,
                    shape: vec![csc.rows, csc.cols],
                    data,
                    fortran_order: false,
                    subclass: None,
                })))
            }
            _ => Ok(None),
        },
        _ => Ok(None),
    }
}
