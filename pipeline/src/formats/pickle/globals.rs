//! The allow-list of globals: which `module.name` a pickle may name, and what each is
//! to the interpreter.

use super::PickleOptions;
use crate::formats::array::{Dtype, Kind};

/// Classes kept as data objects by default: the ones the hand-model and dataset files use.
pub const DEFAULT_DATA_CLASSES: &[&str] =
    &["scipy.sparse.csc.csc_matrix", "scipy.sparse._csc.csc_matrix", "chumpy.ch.Ch", "chumpy.reordering.Select"];

/// What an allowed global is, to the interpreter.
#[derive(Clone, Debug, PartialEq)]
pub(super) enum Builtin {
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

pub(super) fn lookup_global(module: &str, name: &str, options: &PickleOptions) -> Option<Builtin> {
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
pub(super) fn storage_dtype(name: &str) -> Option<Dtype> {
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

pub(super) fn class_name(module: &str, name: &str) -> String {
    format!("{module}.{name}")
}
