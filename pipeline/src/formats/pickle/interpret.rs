//! What a call of an allowed global (REDUCE/NEWOBJ, then BUILD state and items) evaluates
//! to: ndarrays and dtypes, numpy scalars, `_codecs.encode`, sets, `OrderedDict`; other
//! classes become [`Object`]s.

use super::convert::{latin1_bytes, raw_bytes, usize_tuple};
use super::globals::{Builtin, class_name};
use super::malformed;
use crate::formats::array::{Dtype, Kind, NdArray};
use crate::formats::error::Result;
use crate::formats::value::{Object, Value};

pub(super) fn interpret(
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
