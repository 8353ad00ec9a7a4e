"""Restricted unpickling of torch checkpoints: nothing a pickle names is ever imported or called.

``SafeUnpickler.find_class`` resolves every global through an allow-list:

* torch storage classes (``torch.FloatStorage`` … ``torch.UntypedStorage``) → inert ``StorageType`` markers;
* ``torch._utils._rebuild_tensor{,_v2,_v3}``, ``_rebuild_parameter{,_with_state}``,
  ``torch._tensor._rebuild_from_type{,_v2}`` → our own functions that return ``TensorRecord`` descriptions
  (no tensor exists until ``materialize_tensor`` runs after unpickling, from bytes we read ourselves);
* ``collections.OrderedDict``, ``builtins.set``/``frozenset``, ``torch.Size``, ``torch.device``, torch dtypes and a
  few inert value helpers (``_codecs.encode`` for latin-1 only, numpy scalar records, ``argparse.Namespace``);
* any ``torch.nn.modules.*`` class and any capitalised *class* name from a non-standard-library module (the user
  model classes, e.g. ``inference.models.grconvnet3.GenerativeResnet``) → ``ModuleStub`` subclasses created on the
  fly that only record their pickled state.

Everything else (``eval``, ``exec``, ``getattr``, ``os.system``, ``posix.system``, ``subprocess.*``,
``functools.partial``, ``pickle.loads``, ``codecs.decode`` …) raises ``UnsafePickleError`` naming the global.
REDUCE on a stub class builds a stub; BUILD on our records is refused and on stubs only records the state.

The unpickler is the pure-Python ``pickle._Unpickler`` loop with guarded opcodes, so that a hostile pickle can
neither alter the reader nor make it work without bound:

* every opcode is counted: past ``ImportLimits.max_pickle_ops`` opcodes or ``max_unpickle_seconds`` seconds the
  load stops with WeightsError (see ``maqp.weights.limits``);
* BUILD (``__setstate__`` / ``__dict__`` / setattr) applies only to stubs and ordered dicts: on an allow-listed
  callable it raises UnsafePickleError, so no pickle can rewrite a shim (e.g. its ``__defaults__``) for later
  loads; the shims are also handed out as fresh, attribute-less wrappers per load;
* dict / set keys are hashed only when they are cheap to hash (shared nested tuples hash in exponential time);
* copyreg extension codes resolve through ``find_class`` without touching copyreg's process-wide cache;
* storage and tensor sizes are plain ints in [0, 2**63) and the dtype one maqp can copy (quantized and sub-byte
  dtypes are refused by name); error messages quote pickle contents as one bounded line.
"""

from __future__ import annotations

import _compat_pickle
import copyreg
import io
import pickle
import reprlib
import struct
import sys
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, ClassVar

import numpy as np
import torch

from maqp.errors import UnsafePickleError, WeightsError
from maqp.weights.limits import LoadBudget, one_line

__all__ = [
    "StorageType",
    "StorageRef",
    "StorageView",
    "TensorRecord",
    "ModuleStub",
    "InertRecord",
    "SafeUnpickler",
    "safe_load",
    "module_state_dict",
    "stub_class_name",
    "materialize_tensor",
    "element_size",
    "check_record",
    "storage_nbytes",
    "SUPPORTED_DTYPES",
]


# ------------------------------------------------------------------------------------------------ inert records
@dataclass(frozen=True)
class StorageType:
    """What ``torch.FloatStorage`` (etc.) resolves to: a name and the element dtype (uint8 for untyped)."""

    name: str
    dtype: torch.dtype | None

    def __setstate__(self, state: Any) -> None:
        raise WeightsError(f"malformed pickle: BUILD applied to storage type {self.name}")


@dataclass(frozen=True)
class StorageRef:
    """A storage the pickle refers to by key; its bytes are read from the file section / zip record later."""

    key: str
    dtype: torch.dtype
    location: str
    numel: int

    def __setstate__(self, state: Any) -> None:
        raise WeightsError(f"malformed pickle: BUILD applied to storage {self.key}")


@dataclass(frozen=True)
class StorageView:
    """A legacy storage view: ``numel`` elements of ``root`` starting at element ``offset``."""

    root: StorageRef
    offset: int
    numel: int

    @property
    def dtype(self) -> torch.dtype:
        return self.root.dtype

    def __setstate__(self, state: Any) -> None:
        raise WeightsError(f"malformed pickle: BUILD applied to storage view of {self.root.key}")


@dataclass(frozen=True)
class TensorRecord:
    """A tensor as the pickle describes it: ``dtype`` elements of ``storage`` at ``offset`` with size/stride."""

    storage: StorageRef | StorageView
    offset: int
    size: tuple[int, ...]
    stride: tuple[int, ...]
    dtype: torch.dtype
    requires_grad: bool = False
    parameter: bool = False

    @property
    def shape(self) -> tuple[int, ...]:
        return self.size

    @property
    def numel(self) -> int:
        n = 1
        for s in self.size:
            n *= s
        return n

    def __setstate__(self, state: Any) -> None:
        raise WeightsError("malformed pickle: BUILD applied to a tensor")


class _TensorType:
    """What ``torch.Tensor`` / ``torch.nn.Parameter`` resolve to (only usable as ``_rebuild_from_type_v2``'s type)."""

    __slots__ = ("name", "parameter")

    def __init__(self, name: str, parameter: bool) -> None:
        self.name = name
        self.parameter = parameter

    def __setstate__(self, state: Any) -> None:
        raise WeightsError(f"malformed pickle: BUILD applied to {self.name}")

    def __repr__(self) -> str:
        return f"<tensor type {self.name}>"


class ModuleStub:
    """Base of the inert classes that stand for pickled classes (torch.nn modules, user models, …).

    Instances record the constructor arguments and the BUILD state (``_maqp_state``, e.g. the module ``__dict__``
    with ``_parameters``, ``_buffers``, ``_modules``); nothing else ever happens to them.
    """

    _maqp_qualname: ClassVar[str] = "?"

    def __new__(cls, *args: Any, **kwargs: Any) -> ModuleStub:
        self = object.__new__(cls)
        object.__setattr__(self, "_maqp_state", {})
        object.__setattr__(self, "_maqp_args", (args, kwargs))
        return self

    def __init__(self, *args: Any, **kwargs: Any) -> None:  # REDUCE on a stub class: record only (done in __new__)
        pass

    def __setstate__(self, state: Any) -> None:
        slotstate: Any = None
        if isinstance(state, tuple) and len(state) == 2:
            state, slotstate = state
        target: dict[str, Any] = object.__getattribute__(self, "_maqp_state")
        for part in (state, slotstate):
            if part is None:
                continue
            if isinstance(part, Mapping):
                for k, v in dict.items(part) if isinstance(part, dict) else part.items():
                    target[str(k)] = v
            else:
                target["__state__"] = part

    def __setattr__(self, name: str, value: Any) -> None:
        raise WeightsError(f"malformed pickle: attribute {name!r} set on {self._maqp_qualname}")

    def __repr__(self) -> str:
        return f"<stub {type(self)._maqp_qualname}>"


class InertRecord(ModuleStub):
    """Base of stubs for non-module value classes (numpy scalars, argparse.Namespace, …): recorded, never used."""


class _SafeOrderedDict(OrderedDict):  # type: ignore[type-arg]
    """``collections.OrderedDict`` whose BUILD state (a state dict's ``_metadata``) goes to a private attribute."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:  # REDUCE with items: their keys are hashed here
        if len(args) > 1:
            raise WeightsError(f"malformed pickle: OrderedDict called with {len(args)} arguments")
        if args and not isinstance(args[0], Mapping):
            items = args[0]
            if not isinstance(items, (list, tuple)) or not all(
                    isinstance(i, (tuple, list)) and len(i) == 2 for i in items):
                raise WeightsError("malformed pickle: OrderedDict items are not (key, value) pairs")
            _check_keys((i[0] for i in items), "an OrderedDict")
        super().__init__(*args, **kwargs)

    def __setstate__(self, state: Any) -> None:
        object.__setattr__(self, "_maqp_state", state)

    def __reduce__(self) -> Any:  # pragma: no cover - never re-pickled
        return (OrderedDict, (list(self.items()),))


def stub_class_name(obj: Any) -> str | None:
    """The pickled class path of a stub instance (``'inference.models.grconvnet3.GenerativeResnet'``), else None."""
    return type(obj)._maqp_qualname if isinstance(obj, ModuleStub) else None


# ------------------------------------------------------------------------------------------------ tables
_STORAGE_DTYPES: Mapping[str, torch.dtype] = MappingProxyType(
    {
        "DoubleStorage": torch.float64,
        "FloatStorage": torch.float32,
        "HalfStorage": torch.float16,
        "BFloat16Storage": torch.bfloat16,
        "LongStorage": torch.int64,
        "IntStorage": torch.int32,
        "ShortStorage": torch.int16,
        "CharStorage": torch.int8,
        "ByteStorage": torch.uint8,
        "BoolStorage": torch.bool,
        "ComplexFloatStorage": torch.complex64,
        "ComplexDoubleStorage": torch.complex128,
    }
)
_TORCH_DTYPES: Mapping[str, torch.dtype] = MappingProxyType(
    {n: v for n in dir(torch) if isinstance(v := getattr(torch, n, None), torch.dtype)}
)
# top-level modules where a capitalised name is NOT taken for an inert user class: the standard library (Python-2
# names are mapped first, as pickle's fix_imports does) — its classes can do real work (subprocess.Popen, …).
_STDLIB: frozenset[str] = frozenset(sys.stdlib_module_names) - {"__main__"}
_INERT_STDLIB_CLASSES: frozenset[str] = frozenset(
    {"argparse.Namespace", "pathlib.PosixPath", "pathlib.WindowsPath", "pathlib.PurePosixPath", "pathlib.Path"}
)
_NUMPY_INERT: frozenset[str] = frozenset(
    {
        "numpy.dtype",
        "numpy.ndarray",
        "numpy.core.multiarray.scalar",
        "numpy._core.multiarray.scalar",
        "numpy.core.multiarray._reconstruct",
        "numpy._core.multiarray._reconstruct",
    }
)


def _supported_dtypes() -> Mapping[torch.dtype, int]:
    names = ["float64", "float32", "float16", "bfloat16", "complex128", "complex64", "int64", "int32", "int16",
             "int8", "uint8", "uint16", "uint32", "uint64", "bool", "float8_e4m3fn", "float8_e5m2",
             "float8_e4m3fnuz", "float8_e5m2fnuz"]
    table: dict[torch.dtype, int] = {}
    for n in names:
        d = getattr(torch, n, None)
        if isinstance(d, torch.dtype):
            table[d] = torch.empty((), dtype=d).element_size()
    return MappingProxyType(table)


#: dtypes a checkpoint tensor may have → bytes per element (plain CPU dtypes that copy bit for bit; quantized,
#: sub-byte and opaque ``bits*`` dtypes are refused)
SUPPORTED_DTYPES: Mapping[torch.dtype, int] = _supported_dtypes()

#: the most dimensions a tensor record may have, and the bound of every size / stride / offset (int64)
_MAX_DIMS = 64
_INT64 = 1 << 63
#: how many tuple elements hashing one dict / set key may visit (shared nested tuples hash exponentially)
_MAX_KEY_COST = 100_000
#: how many sub-module paths the walk of a pickled module may visit (shared children multiply them)
_MAX_MODULE_VISITS = 50_000


def element_size(dtype: torch.dtype) -> int:
    """Bytes per element of ``dtype``; WeightsError for a dtype maqp does not import (quantized, sub-byte, …)."""
    size = SUPPORTED_DTYPES.get(dtype)
    if size is None:
        raise WeightsError(
            f"unsupported tensor dtype {one_line(dtype, 60)} (quantized, sub-byte and opaque dtypes are not "
            "imported; dequantize or convert the tensor before saving)"
        )
    return size


class _BoundedRepr(reprlib.Repr):
    def __init__(self) -> None:
        super().__init__()
        self.maxlevel, self.maxtuple, self.maxlist, self.maxdict, self.maxset = 3, 8, 8, 4, 4
        self.maxfrozenset, self.maxstring, self.maxother, self.maxlong = 4, 60, 60, 40

    def repr_int(self, x: int, level: int) -> str:
        if x.bit_length() > 128:
            return f"<int of {x.bit_length()} bits>"
        return super().repr_int(x, level)


_REPR = _BoundedRepr()


def _r(v: Any) -> str:
    """A short one-line repr of a value read from a pickle (bounded in depth, items and length)."""
    try:
        return one_line(_REPR.repr(v), 160)
    except Exception:  # noqa: BLE001 - a repr must never be the error
        return f"<{type(v).__name__}>"


# ------------------------------------------------------------------------------------------------ rebuild shims
def _as_int_tuple(v: Any, what: str) -> tuple[int, ...]:
    if not isinstance(v, (tuple, list)) or not all(isinstance(i, int) and not isinstance(i, bool) for i in v):
        raise WeightsError(f"malformed pickle: tensor {what} is {_r(v)}, not a tuple of ints")
    return tuple(int(i) for i in v)


def _dims(v: Any, what: str) -> tuple[int, ...]:
    t = _as_int_tuple(v, what)
    if len(t) > _MAX_DIMS:
        raise WeightsError(f"malformed pickle: tensor {what} has {len(t)} dimensions (at most {_MAX_DIMS})")
    if any(i < 0 for i in t):
        raise WeightsError(f"malformed pickle: tensor {what} {_r(t)} has a negative entry")
    if any(i >= _INT64 for i in t):
        raise WeightsError(f"malformed pickle: tensor {what} {_r(t)} has an entry of 2**63 or more")
    return t


def _check_storage(storage: Any) -> StorageRef | StorageView:
    if not isinstance(storage, (StorageRef, StorageView)):
        raise WeightsError(f"malformed pickle: a tensor is rebuilt from {type(storage).__name__}, not a storage")
    return storage


def _check_metadata(metadata: Any) -> None:
    if metadata and (not isinstance(metadata, Mapping) or any(bool(v) for v in metadata.values())):
        raise WeightsError(f"unsupported tensor metadata {_r(metadata)} (conjugate/negative bit) in the checkpoint")


def _make_record(storage: Any, offset: Any, size: Any, stride: Any, dtype: torch.dtype | None = None,
                 requires_grad: Any = False) -> TensorRecord:
    st = _check_storage(storage)
    if not isinstance(offset, int) or isinstance(offset, bool) or not 0 <= offset < _INT64:
        raise WeightsError(f"malformed pickle: tensor storage offset {_r(offset)}")
    size_t, stride_t = _dims(size, "size"), _dims(stride, "stride")
    if len(size_t) != len(stride_t):
        raise WeightsError(f"malformed pickle: tensor size {_r(size_t)} and stride {_r(stride_t)} differ in length")
    span = 1
    for s in size_t:
        span *= max(s, 1)
        if span >= _INT64:
            raise WeightsError(f"malformed pickle: tensor size {_r(size_t)} overflows int64")
    dt = st.dtype if dtype is None else dtype
    element_size(dt)  # refuses unsupported dtypes here, before anything is read
    return TensorRecord(st, int(offset), size_t, stride_t, dt, bool(requires_grad))


def _rebuild_tensor(storage: Any, storage_offset: Any, size: Any, stride: Any) -> TensorRecord:
    return _make_record(storage, storage_offset, size, stride)


def _rebuild_tensor_v2(storage: Any, storage_offset: Any, size: Any, stride: Any, requires_grad: Any = False,
                       backward_hooks: Any = None, metadata: Any = None) -> TensorRecord:
    _check_metadata(metadata)
    return _make_record(storage, storage_offset, size, stride, requires_grad=requires_grad)


def _rebuild_tensor_v3(storage: Any, storage_offset: Any, size: Any, stride: Any, requires_grad: Any,
                       backward_hooks: Any, dtype: Any, metadata: Any = None) -> TensorRecord:
    _check_metadata(metadata)
    if not isinstance(dtype, torch.dtype):
        raise WeightsError(f"malformed pickle: tensor dtype {_r(dtype)}")
    return _make_record(storage, storage_offset, size, stride, dtype=dtype, requires_grad=requires_grad)


def _rebuild_parameter(data: Any, requires_grad: Any, backward_hooks: Any = None) -> TensorRecord:
    if not isinstance(data, TensorRecord):
        raise WeightsError(f"malformed pickle: a Parameter wraps {type(data).__name__}, not a tensor")
    return TensorRecord(data.storage, data.offset, data.size, data.stride, data.dtype, bool(requires_grad), True)


def _rebuild_parameter_with_state(data: Any, requires_grad: Any, backward_hooks: Any, state: Any) -> TensorRecord:
    return _rebuild_parameter(data, requires_grad, backward_hooks)


_REBUILDERS: tuple[Callable[..., TensorRecord], ...] = (
    _rebuild_tensor,
    _rebuild_tensor_v2,
    _rebuild_tensor_v3,
    _rebuild_parameter,
    _rebuild_parameter_with_state,
)


def _rebuild_from_type_v2(func: Any, new_type: Any, args: Any, state: Any = None) -> TensorRecord:
    fn = func.fn if isinstance(func, _Shim) else None
    if not any(fn is f for f in _REBUILDERS) or not isinstance(new_type, _TensorType):
        raise WeightsError(f"unsupported tensor subclass rebuild ({_r(func)}, {_r(new_type)}) in the checkpoint")
    if not isinstance(args, tuple):
        raise WeightsError("malformed pickle: tensor rebuild arguments are not a tuple")
    rec = fn(*args)
    if new_type.parameter and not rec.parameter:
        rec = TensorRecord(rec.storage, rec.offset, rec.size, rec.stride, rec.dtype, rec.requires_grad, True)
    return rec


def _check_keys(keys: Any, what: str) -> None:
    """WeightsError unless hashing ``keys`` is cheap: tuples (whose hash is not cached) may hold at most
    ``_MAX_KEY_COST`` elements in all, counting shared sub-tuples each time they occur."""
    cost = 0
    for key in keys:
        if type(key) is not tuple:
            continue
        stack = [key]
        while stack:
            t = stack.pop()
            cost += len(t) + 1
            if cost > _MAX_KEY_COST:
                raise WeightsError(f"malformed pickle: {what} key is a nested tuple too costly to hash "
                                   f"(more than {_MAX_KEY_COST:,} elements with repetition)")
            stack.extend(x for x in t if isinstance(x, tuple))


def _hashable_items(items: Any, what: str) -> list[Any]:
    if not isinstance(items, (list, tuple, frozenset, set)):
        raise WeightsError(f"malformed pickle: {what} of {type(items).__name__}")
    ok = (str, int, float, bool, bytes, type(None), tuple)
    if not all(isinstance(i, ok) for i in items):
        raise WeightsError(f"malformed pickle: {what} holds non-primitive items")
    _check_keys(items, f"a {what}")
    return list(items)


def _safe_set(items: Any = ()) -> frozenset[Any]:
    return frozenset(_hashable_items(items, "set"))


def _safe_size(items: Any = ()) -> tuple[int, ...]:
    return _as_int_tuple(items, "torch.Size")


def _safe_device(*args: Any) -> str:
    if len(args) > 2 or not all(isinstance(a, (str, int)) and not isinstance(a, bool) for a in args):
        raise WeightsError(f"malformed pickle: torch.device{_r(args)}")
    return one_line(":".join(a if isinstance(a, str) else (str(a) if abs(a) < 1 << 32 else "?") for a in args), 80)


def _inert_none(*args: Any, **kwargs: Any) -> None:
    return None


#: torch functions a checkpoint may name, mapped to our shims (they build records, they call nothing)
_TORCH_FUNCTIONS: Mapping[str, Callable[..., Any]] = MappingProxyType(
    {
        "torch._utils._rebuild_tensor": _rebuild_tensor,
        "torch._utils._rebuild_tensor_v2": _rebuild_tensor_v2,
        "torch._utils._rebuild_tensor_v3": _rebuild_tensor_v3,
        "torch._utils._rebuild_parameter": _rebuild_parameter,
        "torch._utils._rebuild_parameter_with_state": _rebuild_parameter_with_state,
        "torch._tensor._rebuild_from_type_v2": _rebuild_from_type_v2,
        "torch._tensor._rebuild_from_type": _rebuild_from_type_v2,
        "torch.tensor._rebuild_from_type_v2": _rebuild_from_type_v2,
        "torch.Size": _safe_size,
        "torch.device": _safe_device,
        "torch.nn.backends.thnn._get_thnn_function_backend": _inert_none,
    }
)


# ------------------------------------------------------------------------------------------------ the unpickler
class _Shim:
    """A per-load, attribute-less wrapper of one allow-listed function (what ``find_class`` hands the pickle)."""

    __slots__ = ("fn", "qual")

    def __init__(self, fn: Callable[..., Any], qual: str) -> None:
        object.__setattr__(self, "fn", fn)
        object.__setattr__(self, "qual", qual)

    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        return self.fn(*args, **kwargs)

    def __setattr__(self, name: str, value: Any) -> None:
        raise UnsafePickleError(f"the pickle sets attribute {one_line(name, 40)!r} of {self.qual}")

    def __delattr__(self, name: str) -> None:
        raise UnsafePickleError(f"the pickle deletes attribute {one_line(name, 40)!r} of {self.qual}")

    def __reduce__(self) -> Any:  # pragma: no cover - never re-pickled
        raise TypeError("not picklable")

    def __repr__(self) -> str:
        return f"<maqp shim for {self.qual}>"


#: types BUILD may be applied to: stubs record the state, ordered dicts keep it aside, records refuse it themselves
_BUILD_TARGETS: tuple[type, ...] = (ModuleStub, _SafeOrderedDict, StorageType, StorageRef, StorageView, TensorRecord,
                                    _TensorType)
_OPS_PER_CHECK = 1024
_BASE_DISPATCH: dict[int, Callable[[Any], None]] = dict(pickle._Unpickler.dispatch)  # type: ignore[attr-defined]


class SafeUnpickler(pickle._Unpickler):  # type: ignore[name-defined,misc]
    """The pure-Python unpickler, resolving globals through the allow-list above and never importing anything.

    ``persistent_load`` is a callable ``pid -> object`` (the torch storage/module records); without one, any
    persistent id is refused. ``source`` names the file in error messages. ``budget`` (a ``LoadBudget``, shared by
    the pickles of one file) counts the opcodes and the time; a fresh default one is used when None.
    """

    def __init__(self, file: io.BufferedIOBase | io.BytesIO, source: str,
                 persistent_load: Callable[[Any], Any] | None = None, budget: LoadBudget | None = None) -> None:
        super().__init__(file, encoding="utf-8")
        self._source = source
        self._persistent = persistent_load
        self._stubs: dict[str, type[ModuleStub]] = {}
        self._saw_maqp = False
        self._budget = budget if budget is not None else LoadBudget(None, source)
        self._tick = self._counted = 1  # opcodes allotted to the current batch, and how many of them are left
        self.dispatch = _GUARDED_DISPATCH  # instance attribute: what pickle._Unpickler.load looks up

    # -------------------------------------------------------------------------------------------- budget
    def _checkpoint(self) -> None:
        self._budget.count_ops(self._counted)
        left = self._budget.ops_left()
        self._counted = self._tick = max(1, min(_OPS_PER_CHECK, left + 1))

    def flush_budget(self) -> None:
        """Charge the opcodes counted since the last check (called when a load ends)."""
        self._budget.count_ops(self._counted - self._tick)
        self._counted = self._tick = 1

    # -------------------------------------------------------------------------------------------- refusals
    def _refuse(self, module: str, name: str, why: str = "") -> UnsafePickleError:
        tail = f" ({why})" if why else ""
        hint = ""
        if self._saw_maqp:
            hint = (" (this is a pickled maqp object: store maqp models with maqp.weights.save_weights, or "
                    "torch.save(model.state_dict()))")
        return UnsafePickleError(
            f"refused to load {self._source}: the pickle calls {one_line(module, 120)}.{one_line(name, 120)}{tail}; "
            f"maqp never executes code from a checkpoint{hint}"
        )

    def _stub(self, qual: str, base: type[ModuleStub] = ModuleStub) -> type[ModuleStub]:
        cls = self._stubs.get(qual)
        if cls is None:
            short = qual.rsplit(".", 1)[-1]
            cls = type(short, (base,), {"_maqp_qualname": qual, "__module__": __name__, "__slots__": ()})
            self._stubs[qual] = cls
        return cls

    def find_class(self, module: str, name: str) -> Any:  # noqa: C901 - one flat allow-list
        if not isinstance(module, str) or not isinstance(name, str):
            raise self._refuse(_r(module), _r(name), "non-string global")
        # Python-2 names, as pickle's fix_imports maps them (protocol-2 pickles written by Python 3 use them too)
        if (module, name) in _compat_pickle.NAME_MAPPING:
            module, name = _compat_pickle.NAME_MAPPING[(module, name)]
        elif module in _compat_pickle.IMPORT_MAPPING:
            module = _compat_pickle.IMPORT_MAPPING[module]
        qual = f"{module}.{name}"
        top = module.split(".", 1)[0]
        self._saw_maqp = self._saw_maqp or top == "maqp"
        if top == "torch":
            if module in ("torch", "torch.cuda") and name in _STORAGE_DTYPES:
                return StorageType(qual, _STORAGE_DTYPES[name])
            if qual in ("torch.UntypedStorage", "torch.storage.UntypedStorage"):
                return StorageType(qual, torch.uint8)
            if qual in ("torch.TypedStorage", "torch.storage.TypedStorage", "torch.storage._LegacyStorage"):
                return StorageType(qual, None)
            if module == "torch" and name in _TORCH_DTYPES:
                return _TORCH_DTYPES[name]
            if qual in _TORCH_FUNCTIONS:
                return _Shim(_TORCH_FUNCTIONS[qual], qual)
            if qual in ("torch.Tensor", "torch._tensor.Tensor"):
                return _TensorType(qual, parameter=False)
            if qual in ("torch.nn.Parameter", "torch.nn.parameter.Parameter"):
                return _TensorType(qual, parameter=True)
            if module.startswith("torch.nn.modules.") and name[:1].isupper() and "." not in name:
                return self._stub(qual)
            raise self._refuse(module, name, "not on maqp's allow-list of torch globals")
        if qual == "collections.OrderedDict":
            return _SafeOrderedDict
        if qual in ("builtins.set", "builtins.frozenset"):
            return _Shim(_safe_set, qual)
        if qual in _INERT_STDLIB_CLASSES or qual in _NUMPY_INERT:
            return self._stub(qual, InertRecord)
        if qual in ("_codecs.encode", "codecs.encode"):
            return _Shim(_latin1_encode_for(self), qual)
        if top in _STDLIB:
            raise self._refuse(module, name)
        if top in ("numpy", "dill", "cloudpickle", "joblib"):
            raise self._refuse(module, name, "not on maqp's allow-list")
        last = name.rsplit(".", 1)[-1]
        if last[:1].isupper() and all(part.isidentifier() for part in (*module.split("."), *name.split("."))):
            return self._stub(qual)
        raise self._refuse(module, name, "only classes of model modules are stubbed")

    def persistent_load(self, pid: Any) -> Any:
        if self._persistent is None:
            raise WeightsError(f"{self._source}: unexpected persistent id {_r(pid)} in this pickle")
        return self._persistent(pid)

    # -------------------------------------------------------------------------------------------- guarded opcodes
    def _load_build(self) -> None:
        stack = self.stack
        inst = stack[-2] if len(stack) >= 2 else None
        if isinstance(inst, _BUILD_TARGETS):
            state = stack.pop()
            type(inst).__setstate__(inst, state)
            return
        if isinstance(inst, _Shim) or callable(inst):
            if isinstance(inst, _Shim):
                what = inst.qual
            elif inst is _SafeOrderedDict:
                what = "collections.OrderedDict"
            else:
                what = getattr(inst, "_maqp_qualname", None) or type(inst).__name__
            raise UnsafePickleError(
                f"refused to load {self._source}: the pickle applies BUILD (sets attributes) to the callable "
                f"{one_line(what, 120)}; maqp never executes code from a checkpoint and never lets one alter it"
            )
        raise WeightsError(f"{self._source}: corrupt or unsupported checkpoint pickle (BUILD applied to "
                           f"{'nothing' if inst is None else 'a ' + type(inst).__name__})")

    def _load_setitem(self) -> None:
        if len(self.stack) >= 2:
            _check_keys((self.stack[-2],), "a dict")
        _BASE_DISPATCH[pickle.SETITEM[0]](self)

    def _load_marked_pairs(self) -> None:  # SETITEMS, DICT: the items since the mark are self.stack
        _check_keys(self.stack[0::2], "a dict")

    def _load_marked_items(self) -> None:  # ADDITEMS, FROZENSET
        _check_keys(self.stack, "a set")

    def _load_ext(self, nbytes: int) -> None:
        """EXT1/2/4: resolve a copyreg extension code through ``find_class``, never through (or into) copyreg's
        process-wide ``_extension_cache``, so no load can hand its objects to a later one."""
        raw = self.read(nbytes)
        code = raw[0] if nbytes == 1 else struct.unpack("<H" if nbytes == 2 else "<i", raw)[0]
        key = copyreg._inverted_registry.get(code)  # type: ignore[attr-defined]
        if not key:
            raise WeightsError(f"{self._source}: corrupt or unsupported checkpoint pickle (unregistered extension "
                               f"code {code})")
        self.append(self.find_class(*key))

    def _load_reduce(self) -> None:
        if self.stack and type(self.stack[-1]) is not tuple:
            raise WeightsError(f"{self._source}: corrupt or unsupported checkpoint pickle (REDUCE arguments are a "
                               f"{type(self.stack[-1]).__name__}, not a tuple)")
        _BASE_DISPATCH[pickle.REDUCE[0]](self)


def _guarded_dispatch() -> dict[int, Callable[[Any], None]]:
    def counted(fn: Callable[[Any], None]) -> Callable[[Any], None]:
        def op(self: SafeUnpickler) -> None:
            self._tick -= 1
            if self._tick <= 0:
                self._checkpoint()
            fn(self)

        return op

    def then(check: Callable[[Any], None], code: bytes) -> Callable[[Any], None]:
        base = _BASE_DISPATCH[code[0]]

        def op(self: SafeUnpickler) -> None:
            check(self)
            base(self)

        return op

    table = dict(_BASE_DISPATCH)
    table[pickle.BUILD[0]] = SafeUnpickler._load_build
    table[pickle.SETITEM[0]] = SafeUnpickler._load_setitem
    table[pickle.REDUCE[0]] = SafeUnpickler._load_reduce
    for code, nbytes in ((pickle.EXT1, 1), (pickle.EXT2, 2), (pickle.EXT4, 4)):
        table[code[0]] = (lambda n: lambda self: SafeUnpickler._load_ext(self, n))(nbytes)
    for code in (pickle.SETITEMS, pickle.DICT):
        table[code[0]] = then(SafeUnpickler._load_marked_pairs, code)
    for code in (pickle.ADDITEMS, pickle.FROZENSET):
        table[code[0]] = then(SafeUnpickler._load_marked_items, code)
    return {k: counted(v) for k, v in table.items()}


_GUARDED_DISPATCH = _guarded_dispatch()


def _latin1_encode_for(unp: SafeUnpickler) -> Callable[..., bytes]:
    def encode(text: Any, encoding: Any = "utf-8", errors: Any = "strict") -> bytes:
        if not isinstance(text, str) or encoding not in ("latin1", "latin-1") or errors != "strict":
            raise unp._refuse("_codecs", "encode", f"only latin-1 text → bytes is allowed, got {encoding!r}")
        return text.encode("latin-1")

    return encode


def safe_load(file: io.BytesIO, source: str, persistent_load: Callable[[Any], Any] | None = None,
              budget: LoadBudget | None = None) -> Any:
    """Unpickle one object from ``file`` with ``SafeUnpickler``; malformed pickles raise WeightsError.

    ``budget`` bounds opcodes and time (shared by the pickles of one file; default: ``DEFAULT_LIMITS``). Every
    error is one line naming ``source``.
    """
    try:
        unpickler = SafeUnpickler(file, source, persistent_load, budget)
        obj = unpickler.load()
        unpickler.flush_budget()
        return obj
    except WeightsError as e:
        msg = one_line(str(e), 600)
        if source not in msg:
            msg = f"{source}: {msg}"
        raise type(e)(msg) from None
    except EOFError:
        raise WeightsError(f"{source}: truncated checkpoint (the pickle stream ends early)") from None
    except RecursionError:
        raise WeightsError(f"{source}: malformed checkpoint (pickle nested too deeply)") from None
    except (pickle.UnpicklingError, ValueError, TypeError, KeyError, IndexError, AttributeError, AssertionError,
            UnicodeDecodeError, OverflowError, MemoryError, NotImplementedError, RuntimeError) as e:
        raise WeightsError(
            f"{source}: corrupt or unsupported checkpoint pickle ({type(e).__name__}: {one_line(e, 200)})"
        ) from None


# ------------------------------------------------------------------------------------------------ module walk
def module_state_dict(root: ModuleStub, source: str = "checkpoint") -> dict[str, TensorRecord]:
    """The state dict ``nn.Module.state_dict()`` would give for a pickled module (as a stub).

    Per module: parameters then persistent buffers (None skipped, ``num_batches_tracked`` kept), then the children
    of ``_modules`` in order, keys joined with '.'. A cycle, a non-tensor entry or more than
    ``_MAX_MODULE_VISITS`` sub-module paths (shared children) raise WeightsError.
    """
    out: dict[str, TensorRecord] = {}
    visits = [0]

    def entries(state: dict[str, Any], name: str, owner: str) -> list[tuple[str, Any]]:
        d = state.get(name)
        if d is None:
            return []
        if not isinstance(d, dict):
            raise WeightsError(f"{source}: {one_line(owner, 100) or '<root>'}.{name} is a {type(d).__name__}, "
                               "not a dict")
        return list(dict.items(d))

    def walk(mod: ModuleStub, prefix: str, ancestors: tuple[int, ...]) -> None:
        if id(mod) in ancestors:
            raise WeightsError(f"{source}: the pickled module contains itself at {prefix.rstrip('.') or '<root>'}")
        visits[0] += 1
        if visits[0] > _MAX_MODULE_VISITS:
            raise WeightsError(f"{source}: the pickled module tree has more than {_MAX_MODULE_VISITS:,} sub-module "
                               "paths (shared children); refused")
        state: dict[str, Any] = object.__getattribute__(mod, "_maqp_state")
        owner = prefix.rstrip(".")
        non_persistent = state.get("_non_persistent_buffers_set") or frozenset()
        if not isinstance(non_persistent, (set, frozenset, list, tuple)):
            non_persistent = frozenset()
        for kind in ("_parameters", "_buffers"):
            for name, v in entries(state, kind, owner):
                if v is None or (kind == "_buffers" and name in non_persistent):
                    continue
                if not isinstance(v, TensorRecord):
                    raise WeightsError(f"{source}: {one_line(f'{prefix}{name}', 100)} is a {type(v).__name__}, "
                                       "not a tensor")
                out[f"{prefix}{name}"] = v
        for name, child in entries(state, "_modules", owner):
            if child is None:
                continue
            if not isinstance(child, ModuleStub):
                raise WeightsError(f"{source}: sub-module {one_line(f'{prefix}{name}', 100)} is a "
                                   f"{type(child).__name__}")
            walk(child, f"{prefix}{name}.", (*ancestors, id(mod)))

    try:
        walk(root, "", ())
    except RecursionError:
        raise WeightsError(f"{source}: the pickled module is nested too deeply") from None
    return out


# ------------------------------------------------------------------------------------------------ tensors
@dataclass
class StorageBytes:
    """Raw bytes of each storage key (``key -> bytes-like``) and their byte order ('little' | 'big')."""

    data: dict[str, Any] = field(default_factory=dict)
    byteorder: str = "little"


def _storage_tensor(ref: StorageRef, raw: Any, byteorder: str, source: str) -> torch.Tensor:
    """A 1-D tensor of ``ref.dtype`` over the storage's bytes (copied, swapped to native order when needed)."""
    esize = element_size(ref.dtype)
    buf = np.frombuffer(raw, dtype=np.uint8)
    if buf.size != ref.numel * esize:
        raise WeightsError(
            f"{source}: storage {ref.key} holds {buf.size} bytes, expected {ref.numel} × {esize}; corrupt file?"
        )
    if byteorder != sys.byteorder and esize > 1:
        part = esize // 2 if ref.dtype.is_complex else esize
        buf = buf.reshape(-1, part)[:, ::-1]
    arr = np.ascontiguousarray(buf).reshape(-1).copy()
    if arr.size == 0:
        return torch.empty(0, dtype=ref.dtype)
    return torch.from_numpy(arr).view(ref.dtype)


def _root(st: StorageRef | StorageView) -> StorageRef:
    return st.root if isinstance(st, StorageView) else st


def storage_nbytes(ref: StorageRef) -> int:
    """Bytes of a storage as the pickle declares it (``numel`` × element size)."""
    return ref.numel * element_size(ref.dtype)


def check_record(rec: TensorRecord, source: str, name: str) -> int:
    """The bytes ``rec`` would materialise, after checking (with Python ints, before any allocation) that its
    dtype is supported and its size/stride/offset stay inside its storage; WeightsError naming ``name`` otherwise."""
    label = one_line(name, 100)
    st = rec.storage
    root = _root(st)
    root_esize = element_size(root.dtype)
    base_bytes = root.numel * root_esize
    if isinstance(st, StorageView):
        if st.offset < 0 or st.numel < 0 or st.offset + st.numel > root.numel:
            raise WeightsError(f"{source}: storage view of {one_line(root.key, 40)} lies outside its storage; "
                               "corrupt file?")
        base_bytes = st.numel * root_esize
    try:
        esize = element_size(rec.dtype)
    except WeightsError as e:
        raise WeightsError(f"{source}: tensor {label}: {e}") from None
    if rec.dtype != root.dtype and base_bytes % esize:  # _rebuild_tensor_v3: an untyped storage read as rec.dtype
        raise WeightsError(f"{source}: tensor {label}: storage size {base_bytes} B is not a multiple of {esize}")
    base_numel = base_bytes // esize
    if rec.offset < 0 or any(s < 0 for s in rec.size) or any(s < 0 for s in rec.stride):
        raise WeightsError(f"{source}: tensor {label} has a negative size, stride or offset; corrupt file?")
    numel = rec.numel
    if numel > 0:
        last = rec.offset + sum((s - 1) * t for s, t in zip(rec.size, rec.stride))
        if last >= base_numel:
            raise WeightsError(
                f"{source}: tensor {label} (size {_r(rec.size)}, stride {_r(rec.stride)}, offset {rec.offset}) "
                f"reaches element {last} of a storage of {base_numel}; corrupt file?"
            )
    return numel * esize


def materialize_tensor(rec: TensorRecord, storages: dict[str, torch.Tensor], source: str, name: str) -> torch.Tensor:
    """A contiguous CPU tensor for ``rec`` from the per-key storage tensors (``_storage_tensor`` outputs).

    ``check_record`` runs first (dtype, size/stride/offset bounds). The caller bounds the total it materialises
    (``maqp.weights.checkpoint`` checks all records against ``ImportLimits`` before materialising any).
    """
    check_record(rec, source, name)
    st = rec.storage
    root = _root(st)
    base = storages.get(root.key)
    if base is None:
        raise WeightsError(f"{source}: tensor {one_line(name, 100)} refers to storage {one_line(root.key, 40)}, "
                           "which has no data in the file")
    if isinstance(st, StorageView):
        base = base[st.offset: st.offset + st.numel]
    if rec.dtype != base.dtype:  # _rebuild_tensor_v3: an untyped (byte) storage read as rec.dtype
        nbytes = base.numel() * base.element_size()
        base = base.clone().view(torch.uint8).view(rec.dtype) if nbytes else torch.empty(0, dtype=rec.dtype)
    if rec.numel > 0:
        t = torch.as_strided(base, rec.size, rec.stride, rec.offset)
    else:
        t = torch.empty(rec.size, dtype=rec.dtype)
    return t.clone(memory_format=torch.contiguous_format)


def storage_tensors(refs: Mapping[str, StorageRef], raw: StorageBytes, source: str) -> dict[str, torch.Tensor]:
    """``_storage_tensor`` for every referenced storage key that has bytes in ``raw``."""
    return {k: _storage_tensor(ref, raw.data[k], raw.byteorder, source) for k, ref in refs.items() if k in raw.data}

