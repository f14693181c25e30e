"""Writers shared by make_fixtures.py and make_sample.py: the real pickle and zipfile
modules, with stand-in classes where the original library is not installed.

* Stand-in classes carry the module and class names of the originals (chumpy, old scipy
  paths, torch storages), so pickle writes exactly the globals the real files hold.
* Py2Pickler writes str and bytes as Python 2's cPickle wrote str (BINSTRING, latin1).
* torch_save writes the torch.save zip layout: <prefix>/data.pkl (protocol 2, tensors as
  torch._utils._rebuild_tensor_v2 on storages given by persistent id
  ('storage', torch.<Type>Storage, key, 'cpu', numel)), <prefix>/data/<key> (little-endian
  bytes), <prefix>/byteorder and <prefix>/version, as torch >= 1.6 writes them.
"""

import collections
import os
import io
import pickle
import struct
import sys
import types
import zipfile

import numpy as np


def fake_module(name):
    existing = sys.modules.get(name)
    if existing is not None and getattr(existing, "_fake", False):
        return existing
    m = types.ModuleType(name)
    m._fake = True
    m.__path__ = []
    sys.modules[name] = m
    if "." in name:
        parent, child = name.rsplit(".", 1)
        if parent not in sys.modules or not getattr(sys.modules[parent], "_fake", False):
            if parent not in sys.modules:
                fake_module(parent)
        setattr(sys.modules[parent], child, m)
    return m


def stand_in_class(module, name, base=object):
    cls = type(name, (base,), {})
    cls.__module__ = module
    cls.__qualname__ = name
    setattr(fake_module(module), name, cls)
    return cls


class Py2Pickler(pickle._Pickler):
    """Writes str and bytes the way Python 2's cPickle wrote str (latin1 BINSTRING)."""

    dispatch = pickle._Pickler.dispatch.copy()

    def save_py2_str(self, obj):
        raw = obj.encode("latin1") if isinstance(obj, str) else bytes(obj)
        if len(raw) < 256:
            self.write(pickle.SHORT_BINSTRING + bytes([len(raw)]) + raw)
        else:
            self.write(pickle.BINSTRING + struct.pack("<i", len(raw)) + raw)
        self.memoize(obj)

    dispatch[str] = save_py2_str
    dispatch[bytes] = save_py2_str


def py2_dump(obj, path):
    with open(path, "wb") as f:
        Py2Pickler(f, protocol=2, fix_imports=True).dump(obj)


# --- the original MANO pickle layout -------------------------------------------------
_CHUMPY = []


def _chumpy_classes():
    if not _CHUMPY:
        _CHUMPY.extend([stand_in_class("chumpy.ch", "Ch"), stand_in_class("chumpy.reordering", "Select"),
                        stand_in_class("scipy.sparse.csc", "csc_matrix")])
    return _CHUMPY


def chumpy_ch(x):
    Ch, _, _ = _chumpy_classes()
    c = Ch.__new__(Ch)
    c.__dict__.update({"x": x, "_dirty_vars": set(), "_itr": None, "_parents": {}})
    return c


def chumpy_select(a, idxs, shape):
    _, Select, _ = _chumpy_classes()
    s = Select.__new__(Select)
    s.__dict__.update({"a": chumpy_ch(a), "idxs": idxs, "preferred_shape": shape, "_dirty_vars": set(["a"]), "_parents": {}})
    return s


def old_csc(m):
    _, _, OldCsc = _chumpy_classes()
    c = OldCsc.__new__(OldCsc)
    c.__dict__.update({"data": m.data, "indices": m.indices, "indptr": m.indptr, "_shape": m.shape,
                       "maxprint": 50, "format": "csc"})
    return c


def mano_py2_layout(model, rng):
    """The dict of the released MANO_*.pkl: chumpy values (shapedirs a Select over a
    permuted flat buffer, as chumpy stores it), the old scipy csc path, extra keys."""
    shapedirs = model["shapedirs"]
    perm = rng.permutation(shapedirs.size)
    buffer = np.empty(shapedirs.size)
    buffer[perm] = shapedirs.ravel()
    j_regressor = model["J_regressor"]
    return {"v_template": chumpy_ch(model["v_template"]), "f": model["f"],
            "shapedirs": chumpy_select(buffer, perm.astype(np.int64), shapedirs.shape),
            "posedirs": chumpy_ch(model["posedirs"]), "J_regressor": old_csc(j_regressor),
            "J_regressor_prior": old_csc(j_regressor), "weights": chumpy_ch(model["weights"]),
            "weights_prior": model["weights"], "kintree_table": model["kintree_table"],
            "J": chumpy_ch(j_regressor @ model["v_template"]), "hands_components": model["hands_components"],
            "hands_coeffs": np.zeros((10, 45)), "hands_mean": model["hands_mean"],
            "bs_style": "lbs", "bs_type": "lrotmin"}


# --- torch.save layout ---------------------------------------------------------------
_torch = None
STORAGE_TYPES = {np.dtype(np.float32): "FloatStorage", np.dtype(np.float64): "DoubleStorage",
                 np.dtype(np.int64): "LongStorage", np.dtype(np.int32): "IntStorage",
                 np.dtype(np.uint8): "ByteStorage", np.dtype(np.bool_): "BoolStorage"}


def _torch_module():
    global _torch
    if _torch is None:
        _torch = fake_module("torch")
        utils = fake_module("torch._utils")
        for cls_name in STORAGE_TYPES.values():
            stand_in_class("torch", cls_name)

        def _rebuild_tensor_v2(*args):
            raise RuntimeError("never called: only its name is pickled")

        _rebuild_tensor_v2.__module__ = "torch._utils"
        _rebuild_tensor_v2.__qualname__ = "_rebuild_tensor_v2"
        utils._rebuild_tensor_v2 = _rebuild_tensor_v2
    return _torch


class Storage:
    def __init__(self, key, array):
        self.key, self.array = str(key), np.ascontiguousarray(array).ravel()


class Tensor:
    """A tensor view (offset, size, stride in elements) of a storage."""

    def __init__(self, storage, offset, size, stride):
        self.storage, self.offset, self.size, self.stride = storage, offset, tuple(size), tuple(stride)

    def __reduce_ex__(self, protocol):
        rebuild = sys.modules["torch._utils"]._rebuild_tensor_v2
        return (rebuild, (self.storage, self.offset, self.size, self.stride, False, collections.OrderedDict()))


def tensor(array, storages):
    """A contiguous tensor holding a copy of `array`, its storage appended to `storages`."""
    array = np.ascontiguousarray(array)
    storage = Storage(len(storages), array)
    storages.append(storage)
    strides = [1] * array.ndim
    for k in range(array.ndim - 2, -1, -1):
        strides[k] = strides[k + 1] * array.shape[k + 1]
    return Tensor(storage, 0, array.shape, strides)


def torch_save(obj, path, storages, prefix="archive"):
    torch = _torch_module()

    class TorchPickler(pickle.Pickler):
        def persistent_id(self, o):
            if isinstance(o, Storage):
                cls = getattr(torch, STORAGE_TYPES[o.array.dtype])
                return ("storage", cls, o.key, "cpu", o.array.size)
            return None

    buf = io.BytesIO()
    TorchPickler(buf, protocol=2).dump(obj)
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as z:
        # fixed timestamps so that regenerating reproduces the bytes
        def write(name, data):
            info = zipfile.ZipInfo(f"{prefix}/{name}", date_time=(1980, 1, 1, 0, 0, 0))
            z.writestr(info, data)

        write("data.pkl", buf.getvalue())
        write("byteorder", "little")
        for s in storages:
            write(f"data/{s.key}", s.array.astype(s.array.dtype.newbyteorder("<")).tobytes())
        write("version", "3\n")


def mark_stand_in(root, made_by):
    """Writes STAND_IN_HAND at a dataset root (pipeline::datasets::STAND_IN_MARKER): its
    sequences were made around the stand-in hand of data/hand_model, so that manidext prep
    may pose them with it. Real captures have no such file, and prep refuses to pose them
    with the stand-in (it asks for --hand-model)."""
    os.makedirs(root, exist_ok=True)
    with open(os.path.join(root, "STAND_IN_HAND"), "w") as fh:
        fh.write(f"The sequences below this folder were made by {made_by} around the stand-in hand\n"
                 "of data/hand_model, which is not MANO. manidext prep poses a dataset with the\n"
                 "stand-in hand only where this file is at its root; real captures need the MANO\n"
                 "models (prep --hand-model DIR).\n")
