"""The standing hostile corpus of checkpoint import: generators of hostile files, each with its expected outcome.

Nothing binary is committed: ``CASES`` lists ``Case`` objects whose ``build(folder)`` writes one file (a zip or
legacy torch checkpoint, a raw pickle, or a safetensors file with a sidecar) into ``folder`` and returns its path.
``Case.error`` / ``Case.needle`` are the expected exception class (exact) and a substring of its one-line message;
``error=None`` marks a control that must load. ``Case.target`` says what reads it: ``read``
(``inspect_checkpoint``), ``import`` (``import_checkpoint`` into ``folder/out.safetensors``), ``load_weights`` or
``load_model`` (sidecar cases). ``Case.cli`` gives the ``maqp`` arguments for the cases also run through the CLI.

Kinds (the findings of issue 21 and the earlier suites):
  code     pickles that would run code (``os.system``, ``eval``, ``getattr`` chains, ``functools.partial`` …)
  A1       sizes / strides / offsets that overflow int64 or are negative
  A2       dtypes maqp cannot copy (quantized, sub-byte)
  A3       declared or materialised size over ``ImportLimits.max_bytes``, stride-0 / overlapping expansion
  A4       compression-ratio and size bombs in zip entries (``data.pkl``, ``byteorder``, storages)
  A5       BUILD on allow-listed callables (would alter the reader for later loads)
  A6       sidecar values of the wrong type or range
  cost     opcode floods, time limit, exponential hashing / module walks, giant names and reprs
  broken   truncated, corrupt and unrelated files

Run ``python -m tests.weights.hostile_corpus OUTDIR`` to build every case, read each one and write
``OUTDIR/results.json`` (per case: error class, message, seconds, peak RSS) — what ``test_hostile_corpus`` does
in a subprocess, so that the memory it measures is the reader's.
"""

from __future__ import annotations

import gc
import json
import math
import os
import pickle
import struct
import sys
import time
import traceback
import zipfile
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from maqp.errors import UnsafePickleError, WeightsError
from maqp.weights.limits import ImportLimits

# ------------------------------------------------------------------------------------------------ pickle crafting
# (the primitives live in tests.weights._helpers; these build tensors and storages on top of them)
from tests.weights._helpers import call, glob, legacy_file, pkl, s, torch_save_bytes, zip_file


def i(n: int) -> bytes:
    """The opcode pushing int ``n`` (any size)."""
    if 0 <= n < 256:
        return b"K" + bytes([n])
    if -(2**31) <= n < 2**31:
        return b"J" + struct.pack("<i", n)
    raw = pickle.encode_long(n)
    if len(raw) < 256:
        return b"\x8a" + bytes([len(raw)]) + raw
    return b"\x8b" + struct.pack("<i", len(raw)) + raw


def tup(*items: bytes) -> bytes:
    return b"(" + b"".join(items) + b"t"


def ints(*ns: int) -> bytes:
    return tup(*(i(n) for n in ns))


def storage(key: str = "0", numel: int = 4, kind: str = "FloatStorage") -> bytes:
    """A zip-format persistent storage record (BINPERSID)."""
    return b"(" + s("storage") + glob("torch", kind) + s(key) + s("cpu") + i(numel) + b"tQ"


def tensor_v2(st: bytes, size: tuple[int, ...], stride: tuple[int, ...], offset: int = 0) -> bytes:
    return call("torch._utils", "_rebuild_tensor_v2", st, i(offset), ints(*size), ints(*stride), b"\x89", b"N")


def tensor_v3(st: bytes, size: tuple[int, ...], stride: tuple[int, ...], dtype: str, offset: int = 0) -> bytes:
    return call("torch._utils", "_rebuild_tensor_v3", st, i(offset), ints(*size), ints(*stride), b"\x89", b"N",
                glob("torch", dtype))


def state_dict(*entries: tuple[str, bytes]) -> bytes:
    """A plain dict pickle body ``{name: tensor, …}``."""
    return b"}(" + b"".join(s(k) + v for k, v in entries) + b"u"


def _zip(folder: Path, body: bytes, records: dict[str, bytes] | None = None, name: str = "ck.pt") -> Path:
    return zip_file(folder / name, pkl(body), records)


def _legacy(folder: Path, body: bytes, keys: list[str], data: bytes, name: str = "ck.pt") -> Path:
    p = folder / name
    p.write_bytes(legacy_file(pkl(body), keys_pickle=pickle.dumps(keys, protocol=2), data=data))
    return p


def _legacy_storage(key: str, numel: int, kind: str = "FloatStorage", view: tuple[str, int, int] | None = None
                    ) -> bytes:
    tail = b"" if view is None else tup(s(view[0]), i(view[1]), i(view[2]))
    return b"(" + s("storage") + glob("torch", kind) + s(key) + s("cpu") + i(numel) + tail + b"tQ"


F4 = b"\x00\x00\x80?"  # 1.0f


# ------------------------------------------------------------------------------------------------ the cases
@dataclass(frozen=True)
class Case:
    name: str
    kind: str
    build: Callable[[Path], Path]
    error: type[Exception] | None
    needle: str
    target: str = "read"
    limits: ImportLimits | None = None
    cli: tuple[str, ...] = ()  # e.g. ("weights", "info", "{path}")
    marker: bool = False  # the payload would create folder/pwned if it ran
    extra: dict[str, Any] = field(default_factory=dict)


def _marker(folder: Path) -> Path:
    return folder / "pwned"


def code_payloads(marker: Path) -> dict[str, tuple[bytes, str]]:
    """name → (pickle body that would create ``marker`` if run, the global the error must name)."""
    touch = f"touch {marker}"
    py = f"open({str(marker)!r}, 'w').close()"
    return {
        "os.system": (call("os", "system", s(touch)), "os.system"),
        "posix.system": (call("posix", "system", s(touch)), "posix.system"),
        "nt.system": (call("nt", "system", s(touch)), "nt.system"),
        "eval": (call("builtins", "eval", s(py)), "builtins.eval"),
        "py2-eval": (call("__builtin__", "eval", s(py)), "builtins.eval"),
        "py2-commands": (call("commands", "getoutput", s(touch)), "subprocess.getoutput"),
        "exec": (call("builtins", "exec", s(py)), "builtins.exec"),
        "compile": (call("builtins", "compile", s(py), s("x"), s("exec")), "builtins.compile"),
        "subprocess.call": (glob("subprocess", "call") + b"((" + s("touch") + s(str(marker)) + b"ltR",
                            "subprocess.call"),
        "subprocess.Popen": (call("subprocess", "Popen", s(touch)), "subprocess.Popen"),
        "getattr-chain": (
            glob("builtins", "getattr") + b"(" + call("builtins", "__import__", s("os")) + s("system") + b"tR"
            + b"(" + s(touch) + b"tR",
            "builtins.getattr",
        ),
        "import": (call("builtins", "__import__", s("os")), "builtins.__import__"),
        "functools.partial": (
            glob("functools", "partial") + b"(" + glob("posix", "system") + s(touch) + b"tR)R", "functools.partial"),
        "pickle.loads": (call("pickle", "loads", b"C" + bytes([1]) + b"N"), "pickle.loads"),
        "_pickle.loads": (call("_pickle", "loads", b"C" + bytes([1]) + b"N"), "_pickle.loads"),
        "codecs.decode": (call("_codecs", "decode", s("b3Muc3lzdGVt"), s("base64")), "_codecs.decode"),
        "codecs.encode-rot13": (call("_codecs", "encode", s("x"), s("rot13")), "_codecs.encode"),
        "copyreg": (call("copyreg", "_reconstructor", glob("os", "system"), glob("builtins", "object"), b"N"),
                    "copyreg._reconstructor"),
        "runpy": (call("runpy", "run_path", s(str(marker))), "runpy.run_path"),
        "shutil": (call("shutil", "rmtree", s(str(marker.parent / "nothing"))), "shutil.rmtree"),
        "torch.load": (call("torch", "load", s(str(marker))), "torch.load"),
        "torch.hub": (call("torch.hub", "load", s("x"), s("y")), "torch.hub.load"),
        "torch.from_numpy": (call("torch._utils", "_rebuild_device_tensor_from_numpy", b"N", b"N", b"N", b"N"),
                             "torch._utils._rebuild_device_tensor_from_numpy"),
        "numpy.runstring": (call("numpy.testing._private.utils", "runstring", s(py), b"}"),
                            "numpy.testing._private.utils.runstring"),
        "user-function": (call("inference.models.grconvnet3", "build_and_run", s(touch)),
                          "inference.models.grconvnet3.build_and_run"),
        # hidden inside a legitimate-looking state dict value
        "in-state-dict": (glob("collections", "OrderedDict") + b")R(" + s("conv1.weight")
                          + call("os", "system", s(touch)) + b"u", "os.system"),
    }


def _code_case(payload: str, layout: str, cli: tuple[str, ...] = ()) -> Case:
    def build(folder: Path) -> Path:
        body, _ = code_payloads(_marker(folder))[payload]
        if layout == "zip":
            return _zip(folder, body)
        if layout == "legacy":
            p = folder / "ck.pt"
            p.write_bytes(legacy_file(pkl(body)))
            return p
        p = folder / "ck.pkl"
        p.write_bytes(pkl(body))
        return p

    refused = code_payloads(Path("/x"))[payload][1]
    return Case(f"code-{payload}-{layout}", "code", build, UnsafePickleError, f"calls {refused}", marker=True,
                cli=cli, target="import" if layout == "legacy" and payload == "os.system" else "read")


def _real_reduce(folder: Path) -> Path:
    """What an attacker's ``__reduce__`` gives when pickled by torch.save itself (zip format)."""
    import torch

    class Evil:
        def __reduce__(self):  # type: ignore[no-untyped-def]
            import subprocess

            return (subprocess.call, (["touch", str(_marker(folder))],))

    p = folder / "ck.pt"
    torch.save({"state_dict": {"w": torch.ones(2)}, "hook": Evil()}, p)
    return p


# --- A1 --------------------------------------------------------------------------------------------------------
def _a1(size: tuple[int, ...], stride: tuple[int, ...], offset: int = 0) -> Callable[[Path], Path]:
    body = state_dict(("w", tensor_v2(storage(), size, stride, offset)))
    return lambda folder: _zip(folder, body, {"data/0": F4 * 4})


def _a1_legacy_numel(folder: Path) -> Path:
    body = state_dict(("w", tensor_v2(_legacy_storage("0", 2**70), (1,), (1,))))
    return _legacy(folder, body, ["0"], (2**62).to_bytes(8, "little") + F4)


def _a1_zip_numel(folder: Path) -> Path:
    return _zip(folder, state_dict(("w", tensor_v2(storage(numel=2**64), (1,), (1,)))), {"data/0": F4})


# --- A2 --------------------------------------------------------------------------------------------------------
def _a2(dtype: str) -> Callable[[Path], Path]:
    def build(folder: Path) -> Path:
        st = storage(numel=16, kind="UntypedStorage")
        return _zip(folder, state_dict(("q", tensor_v3(st, (4,), (1,), dtype))), {"data/0": bytes(16)})

    return build


def _a2_legacy_qstorage(folder: Path) -> Path:
    return _legacy(folder, state_dict(("q", tensor_v2(_legacy_storage("0", 4, "QInt8Storage"), (4,), (1,)))),
                   ["0"], (4).to_bytes(8, "little") + bytes(4))


# --- A3 --------------------------------------------------------------------------------------------------------
def _a3_stride0_views(folder: Path) -> Path:
    """64 stride-0 complex128 views of one 16-byte storage, each claiming ~150 MB (issue 21: 4.8 KB → 9.5 GB)."""
    st = storage(numel=1, kind="ComplexDoubleStorage")
    entries = [(f"v{k}", tensor_v2(st, (3000, 3100), (0, 0))) for k in range(64)]
    return _zip(folder, state_dict(*entries), {"data/0": bytes(16)})


def _a3_small_expansion(folder: Path) -> Path:
    """12 stride-0 views of 2**24 float32 each over 4 bytes: 805 MB from a ~2 KB file (under 4 GiB in all)."""
    st = storage(numel=1)
    entries = [(f"layer{k}.weight", tensor_v2(st, (4096, 4096), (0, 0))) for k in range(12)]
    return _zip(folder, state_dict(*entries), {"data/0": F4})


def _a3_overlap(folder: Path) -> Path:
    """Overlapping (not stride-0) views: stride 1 over a 1-D storage read as a sliding window (as_strided)."""
    st = storage(numel=1 << 16)
    entries = [(f"win{k}", tensor_v2(st, ((1 << 16) - 4096, 4096), (1, 1))) for k in range(2)]
    return _zip(folder, state_dict(*entries), {"data/0": bytes(4 << 16)})


def _a3_declared(folder: Path) -> Path:
    """Three storages declaring 2 GiB each (6 GiB in all); the zip holds a few bytes."""
    entries = [(f"w{k}", tensor_v2(storage(str(k), numel=1 << 29), (1,), (1,))) for k in range(3)]
    return _zip(folder, state_dict(*entries), {f"data/{k}": F4 for k in range(3)})


def _a3_legacy_big_file(folder: Path) -> Path:
    """A plain 64 KiB legacy state dict, read under a 16 KiB limit."""
    import torch

    p = folder / "ck.pt"
    p.write_bytes(torch_save_bytes({"w": torch.zeros(16384)}, legacy=True))
    return p


def _plain(legacy: bool, n: int = 16384) -> Callable[[Path], Path]:
    def build(folder: Path) -> Path:
        import torch

        p = folder / "ck.pt"
        w = torch.arange(float(n))
        p.write_bytes(torch_save_bytes({"w": w, "t": w[::2]}, legacy=legacy))
        return p

    return build


def _control_tied(folder: Path) -> Path:
    import torch

    w = torch.randn(64, 32)
    p = folder / "ck.pt"
    p.write_bytes(torch_save_bytes({"emb.weight": w, "head.weight": w, "head_t": w.t(), "row": w[3]}))
    return p


def _control_expand(folder: Path) -> Path:
    return _zip(folder, state_dict(("buf", tensor_v2(storage(numel=1), (3, 224, 224), (0, 0, 0)))), {"data/0": F4})


def _control_v3(folder: Path) -> Path:
    import torch

    p = folder / "ck.pt"
    p.write_bytes(torch_save_bytes({"u16": torch.tensor([1, 65535], dtype=torch.uint16),
                                    "f8": torch.tensor([0.5, 2.0]).to(torch.float8_e4m3fn)}))
    return p


# --- A4 --------------------------------------------------------------------------------------------------------
def _deflated(folder: Path, entries: dict[str, tuple[bytes, bool]]) -> Path:
    p = folder / "ck.pt"
    with zipfile.ZipFile(p, "w") as zf:
        for name, (blob, deflate) in entries.items():
            zf.writestr(f"archive/{name}", blob, compress_type=zipfile.ZIP_DEFLATED if deflate else zipfile.ZIP_STORED)
    return p


_SMALL_PKL = pkl(state_dict(("w", tensor_v2(storage(), (4,), (1,)))))


def _a4_pickle_padding(mib: int) -> Callable[[Path], Path]:
    """A valid data.pkl followed by ``mib`` MiB of padding, deflated (~1000:1)."""
    return lambda folder: _deflated(folder, {"data.pkl": (_SMALL_PKL + bytes(mib << 20), True),
                                             "data/0": (F4 * 4, False)})


def _a4_byteorder(folder: Path) -> Path:
    return _deflated(folder, {"byteorder": (b"little" + b" " * (8 << 20), True), "data.pkl": (_SMALL_PKL, False),
                              "data/0": (F4 * 4, False)})


def _a4_storage(folder: Path) -> Path:
    body = state_dict(("w", tensor_v2(storage(numel=1 << 24, kind="ByteStorage"), (1 << 24,), (1,))))
    return _deflated(folder, {"data.pkl": (pkl(body), False), "data/0": (bytes(1 << 24), True)})


def _a4_lying_header(folder: Path) -> Path:
    """data.pkl whose central-directory entry claims 3 GiB (a lying header; the stream itself is small)."""
    p = _deflated(folder, {"data.pkl": (_SMALL_PKL, True), "data/0": (F4 * 4, False)})
    blob = bytearray(p.read_bytes())
    cd = blob.index(b"PK\x01\x02")  # first central-directory header = data.pkl
    blob[cd + 24: cd + 28] = struct.pack("<I", 3 << 30)
    p.write_bytes(bytes(blob))
    return p


# --- A5 --------------------------------------------------------------------------------------------------------
def _a5(body: bytes) -> Callable[[Path], Path]:
    return lambda folder: _zip(folder, body + b"0" + state_dict(("w", tensor_v2(storage(), (4,), (1,)))),
                               {"data/0": F4 * 4})


_DEFAULTS_STATE = b"(N}" + s("__defaults__") + ints(1, 2, 3) + b"st"  # (None, {'__defaults__': (1, 2, 3)})
A5_BUILD_DEFAULTS = glob("torch._utils", "_rebuild_tensor_v2") + _DEFAULTS_STATE + b"b"


# --- A6 (sidecars) ---------------------------------------------------------------------------------------------
def _sidecar(**meta: Any) -> Callable[[Path], Path]:
    def build(folder: Path) -> Path:
        import torch

        from maqp.weights import save_weights

        p = folder / "w.safetensors"
        g = torch.Generator().manual_seed(0)
        sd = {"conv1.weight": torch.randn(16, 1, 9, 9, generator=g), "conv1.bias": torch.zeros(16)}
        save_weights(p, sd, {"arch": "ggcnn"})
        full = {"format": "maqp-weights/1", "arch": "ggcnn", **meta}
        p.with_suffix(".json").write_text(json.dumps(full, allow_nan=True))
        return p

    return build


def _sidecar_model(**meta: Any) -> Callable[[Path], Path]:
    def build(folder: Path) -> Path:
        from maqp.models import create_model
        from maqp.weights import save_weights

        p = folder / "w.safetensors"
        save_weights(p, create_model("ggcnn", in_channels=1, channel_size=16).state_dict(),
                     {"arch": "ggcnn", "in_channels": 1, "channel_size": 16, **meta})
        return p

    return build


def _zero_size_ggcnn(cs: int) -> Callable[[Path], Path]:
    """A GG-CNN-looking state dict whose conv1.weight is (cs, 1, 0, 0): 0 bytes to read, cs channels to build."""
    def build(folder: Path) -> Path:
        st = storage(numel=0)
        entries = [("conv1.weight", tensor_v2(st, (cs, 1, 0, 0), (0, 0, 0, 0)))]
        entries += [(k, tensor_v2(st, (0,), (1,))) for k in ("convt1.weight", "convt3.weight")]
        return _zip(folder, state_dict(*entries), {"data/0": b""})

    return build


# --- cost ------------------------------------------------------------------------------------------------------
def _ops(n: int) -> Callable[[Path], Path]:
    return lambda folder: _zip(folder, b"N0" * (n // 2) + state_dict())


def _hash_bomb(where: str) -> Callable[[Path], Path]:
    """t0 = (), t_k = (t_{k-1}, t_{k-1}) through the memo: 200 bytes whose hash takes 2**80 steps."""
    nest = b")q\x00" + b"0h\x00h\x00\x86q\x00" * 80

    def build(folder: Path) -> Path:
        if where == "dict":
            body = b"}" + nest + b"Ns"
        elif where == "set":
            body = call("builtins", "set", b"(" + nest + b"l")
        elif where == "frozenset":
            body = b"\x80\x04" + b"(" + nest + b"\x91"
        else:  # OrderedDict([(key, None)])
            body = call("collections", "OrderedDict", b"(" + nest + b"N\x86l")
        return _zip(folder, body)

    return build


def _deep_key(folder: Path) -> Path:
    """A 300,000-deep nested tuple used as a dict key (hashing recurses in C)."""
    return _zip(folder, b"}N" + b"\x85" * 300_000 + b"Ns")


def _module_dag(folder: Path) -> Path:
    """A pickled module whose children share one child at each of 60 levels: 2**60 state-dict paths."""
    body = b"cmodels.net\nNet\n)\x81q\x00"  # leaf module
    body += b"}" + s("_parameters") + b"}s" + s("_modules") + b"}sbq\x00"
    for _ in range(60):
        children = b"}(" + s("a") + b"h\x00" + s("b") + b"h\x00" + b"u"  # {'a': previous, 'b': previous}
        body += b"cmodels.net\nNet\n)\x81" + b"}" + s("_modules") + children + b"sbq\x00"
    return _zip(folder, body)


def _repr_bomb(folder: Path) -> Path:
    """A storage location that is a 2**60-leaf shared list (repr would never finish)."""
    nest = b"]q\x00" + b"0(h\x00h\x00lq\x00" * 60
    st = b"(" + s("storage") + glob("torch", "FloatStorage") + s("0") + nest + i(1) + b"tQ"
    return _zip(folder, state_dict(("w", tensor_v2(st, (1,), (1,)))), {"data/0": F4})


def _newline_global(folder: Path) -> Path:
    """STACK_GLOBAL with a module name carrying a newline and a fake traceback (log injection)."""
    module = "os\nTraceback (most recent call last):\n  File \"x\"\nRuntimeError: fake"
    return _zip(folder, b"\x80\x04" + s(module) + s("system") + b"\x93" + b"(" + s("true") + b"tR")


def _giant_name(folder: Path) -> Path:
    return _zip(folder, b"\x80\x04" + s("os" + "x" * (1 << 20)) + s("system") + b"\x93")


def _giant_int_size(folder: Path) -> Path:
    return _zip(folder, state_dict(("w", tensor_v2(storage(), (2**100_000,), (1,)))), {"data/0": F4 * 4})


def _ordered_dict_shadow(folder: Path) -> Path:
    """BUILD state on a state dict's OrderedDict that names its methods: kept aside, the load succeeds."""
    import io as _io

    import torch

    from collections import OrderedDict

    raw = zipfile.ZipFile(_io.BytesIO(torch_save_bytes(OrderedDict(w=torch.arange(3.0)))))
    data = raw.read("archive/data.pkl")
    evil = data[:-1] + b"}" + s("items") + glob("models.x", "Boom") + b"s" + s("keys") + b"Nsb."
    return zip_file(folder / "ck.pt", evil, {"data/0": raw.read("archive/data/0")})


# --- broken ----------------------------------------------------------------------------------------------------
def _truncated(legacy: bool) -> Callable[[Path], Path]:
    def build(folder: Path) -> Path:
        import torch

        raw = torch_save_bytes({"w": torch.arange(1000.0)}, legacy=legacy)
        p = folder / "ck.pt"
        p.write_bytes(raw[: len(raw) // 2])
        return p

    return build


def _bytes(content: bytes) -> Callable[[Path], Path]:
    def build(folder: Path) -> Path:
        p = folder / "ck.bin"
        p.write_bytes(content)
        return p

    return build


def _torchscript(folder: Path) -> Path:
    p = folder / "ck.pt"
    with zipfile.ZipFile(p, "w") as zf:
        zf.writestr("archive/data.pkl", pkl(b"}"))
        zf.writestr("archive/constants.pkl", pkl(b")"))
        zf.writestr("archive/code/__torch__.py", "def forward(self): pass\n")
    return p


def _crc(folder: Path) -> Path:
    import torch

    blob = bytearray(torch_save_bytes({"w": torch.arange(4.0)}))
    at = blob.index(b"\x00\x00\x80\x3f")
    blob[at + 3] ^= 0xFF
    p = folder / "ck.pt"
    p.write_bytes(bytes(blob))
    return p


# --- the list --------------------------------------------------------------------------------------------------
W, U = WeightsError, UnsafePickleError
_INFO = ("weights", "info", "{path}")
_IMPORT = ("weights", "import", "{path}", "--arch", "ggcnn", "--out", "{folder}/out.safetensors")

CASES: list[Case] = [
    # code execution (every payload × layout is in test_hostile.py; these are the corpus' representatives)
    _code_case("os.system", "legacy", cli=_IMPORT),
    _code_case("eval", "zip", cli=_INFO),
    _code_case("getattr-chain", "zip"),
    _code_case("functools.partial", "legacy"),
    _code_case("subprocess.Popen", "raw"),
    _code_case("in-state-dict", "zip"),
    _code_case("torch.load", "legacy"),
    Case("code-real-reduce", "code", _real_reduce, U, "calls subprocess.call", marker=True),
    # A1: int64 overflow / negative sizes
    Case("a1-size-2**64", "A1", _a1((0, 2**64), (1, 1)), W,
         "tensor size (0, 18446744073709551616) has an entry of 2**63 or more",
         cli=_INFO),
    Case("a1-stride-2**70", "A1", _a1((2,), (2**70,)), W,
         "tensor stride (1180591620717411303424,) has an entry of 2**63 or more"),
    Case("a1-offset-2**64", "A1", _a1((1,), (1,), 2**64), W, "tensor storage offset 18446744073709551616"),
    Case("a1-negative-size", "A1", _a1((-1, 4), (4, 1)), W, "tensor size (-1, 4) has a negative entry"),
    Case("a1-empty-overflow", "A1", _a1((0, 2**62, 4), (1, 1, 1)), W, "overflows int64"),
    Case("a1-65-dims", "A1", _a1((1,) * 65, (1,) * 65), W, "has 65 dimensions"),
    Case("a1-zip-numel-2**64", "A1", _a1_zip_numel, W, "storages declare 64 EiB"),
    Case("a1-legacy-numel-2**70", "A1", _a1_legacy_numel, W, "storages declare"),
    # A2: dtypes
    Case("a2-qint8", "A2", _a2("qint8"), W, "unsupported tensor dtype torch.qint8", cli=_INFO),
    Case("a2-quint4x2", "A2", _a2("quint4x2"), W, "unsupported tensor dtype torch.quint4x2"),
    Case("a2-uint1", "A2", _a2("uint1"), W, "unsupported tensor dtype torch.uint1"),
    Case("a2-int4", "A2", _a2("int4"), W, "unsupported tensor dtype torch.int4"),
    Case("a2-bits8", "A2", _a2("bits8"), W, "unsupported tensor dtype torch.bits8"),
    Case("a2-legacy-QInt8Storage", "A2", _a2_legacy_qstorage, U, "calls torch.QInt8Storage"),
    # A3: totals and expansion
    Case("a3-64-stride0-complex128", "A3", _a3_stride0_views, W,
         "its tensors would materialise 8.87 GiB (largest: v0 [3000, 3100] complex128 = 142 MiB)", cli=_IMPORT),
    Case("a3-12-stride0-2**24", "A3", _a3_small_expansion, W, "would expand 4 B of storage to 768 MiB",
         cli=_INFO),
    Case("a3-overlapping-windows", "A3", _a3_overlap, W, "would expand 256 KiB of storage to 1.88 GiB"),
    Case("a3-declared-6GiB", "A3", _a3_declared, W, "storages declare 6 GiB"),
    Case("a3-legacy-file-over-limit", "A3", _a3_legacy_big_file, W, "legacy checkpoint is more than",
         limits=ImportLimits(max_bytes=16 << 10, max_pickle_bytes=16 << 10)),
    Case("a3-zip-under-max-size", "A3", _plain(False), W, "tensors would materialise 96 KiB",
         limits=ImportLimits(max_bytes=80 << 10),
         cli=("weights", "info", "{path}", "--max-size", "80KiB")),
    Case("a3-legacy-under-max-size", "A3", _plain(True), W, "storages declare 64 KiB",
         limits=ImportLimits(max_bytes=60 << 10)),
    Case("control-zip-default-limits", "control", _plain(False), None, ""),
    Case("control-legacy-default-limits", "control", _plain(True), None, ""),
    Case("control-tied-weights", "control", _control_tied, None, ""),
    Case("control-small-expand", "control", _control_expand, None, ""),
    Case("control-v3-dtypes", "control", _control_v3, None, ""),
    # A4: compression / size bombs
    Case("a4-data.pkl-96MiB-padding", "A4", _a4_pickle_padding(96), W, "data.pkl is compressed", cli=_IMPORT),
    Case("a4-data.pkl-8MiB-padding", "A4", _a4_pickle_padding(8), W, "data.pkl is compressed"),
    Case("a4-data.pkl-over-max-pickle", "A4", _a4_pickle_padding(2), W,
         "data.pkl declares 2 MiB, more than ImportLimits.max_pickle_bytes (1 MiB)",
         limits=ImportLimits(max_pickle_bytes=1 << 20, max_compression_ratio=1e9)),
    Case("a4-byteorder-8MiB", "A4", _a4_byteorder, W, "zip entry archive/byteorder is compressed"),
    Case("a4-storage-16MiB-deflated", "A4", _a4_storage, W, "data/0 is compressed"),
    Case("a4-lying-header-3GiB", "A4", _a4_lying_header, W, "data.pkl is compressed"),
    # A5: BUILD on allow-listed callables
    Case("a5-build-__defaults__", "A5", _a5(A5_BUILD_DEFAULTS), U,
         "applies BUILD (sets attributes) to the callable torch._utils._rebuild_tensor_v2", cli=_IMPORT),
    Case("a5-build-dict-on-set", "A5", _a5(glob("builtins", "set") + b"}" + s("__kwdefaults__") + b"}sb"), U,
         "to the callable builtins.set"),
    Case("a5-build-stub-class", "A5", _a5(glob("models.net", "Net") + b"}" + s("forward") + b"Nsb"), U,
         "to the callable models.net.Net"),
    Case("a5-build-OrderedDict-class", "A5", _a5(glob("collections", "OrderedDict") + b"}" + s("items") + b"Nsb"),
         U, "to the callable collections.OrderedDict"),
    Case("a5-build-on-dtype", "A5", _a5(glob("torch", "float32") + b"}" + s("itemsize") + b"K\x01sb"), W,
         "BUILD applied to a dtype"),
    Case("a5-build-on-tensor", "A5", lambda f: _zip(f, state_dict(("w", tensor_v2(storage(), (4,), (1,)) + b"}"
                                                                        + s("size") + ints(9) + b"sb")),
                                                    {"data/0": F4 * 4}), W, "BUILD applied to a tensor"),
    Case("control-ordered-dict-build-shadow", "control", _ordered_dict_shadow, None, ""),
    # A6: sidecars
    Case("a6-input_size-abc", "A6", _sidecar(input_size="abc"), W,
         "key 'input_size' must be an integer in [1, 8192], got \"abc\"", target="load_weights", cli=_INFO),
    Case("a6-input_size-list", "A6", _sidecar(input_size=[224]), W, "key 'input_size' must be an integer in "
         "[1, 8192], got a list", target="load_weights"),
    Case("a6-input_size-1e7", "A6", _sidecar(input_size=10_000_000), W, "'input_size' must be an integer",
         target="load_weights"),
    Case("a6-width_scale_train-x", "A6", _sidecar(width_scale_train="x"), W,
         "key 'width_scale_train' must be a number in (0, 100000], got \"x\"", target="load_weights"),
    Case("a6-width_scale_train--5", "A6", _sidecar(width_scale_train=-5), W, "'width_scale_train' must be",
         target="load_weights"),
    Case("a6-width_scale_train-NaN", "A6", _sidecar(width_scale_train=math.nan), W, "got NaN",
         target="load_weights"),
    Case("a6-channel_size-1e6", "A6", _sidecar(channel_size=1_000_000), W,
         "key 'channel_size' must be an integer in [1, 1024], got 1000000", target="load_model"),
    Case("a6-channel_size-vs-weights", "A6", _sidecar_model(channel_size=64), W,
         "key 'channel_size' is 64, but the weights have channel_size 16", target="load_model"),
    Case("a6-in_channels-true", "A6", _sidecar(in_channels=True), W, "key 'in_channels' must be an integer",
         target="load_weights"),
    Case("a6-dropout-yes", "A6", _sidecar(dropout="yes"), W, "key 'dropout' must be true or false",
         target="load_weights"),
    Case("a6-prob-2", "A6", _sidecar(prob=2.0), W, "key 'prob' must be a number in [0, 1]", target="load_weights"),
    Case("a6-input_scale-0", "A6", _sidecar(input_scale=0), W, "key 'input_scale' must be", target="load_weights"),
    Case("a6-preprocessing-str", "A6", _sidecar(preprocessing="none"), W, "key 'preprocessing' must be an object",
         target="load_weights"),
    Case("a6-import-conv1-1e6x1x0x0", "A6", _zero_size_ggcnn(10**6), W,
         "channel_size 1000000 (given, or read off the weight shapes) must be an integer in [1, 1024]",
         target="import", cli=_IMPORT),
    Case("a6-import-network-over-limit", "A6", _zero_size_ggcnn(1024), W,
         "the ggcnn network it describes (in_channels=1, channel_size=1024) needs", target="import",
         limits=ImportLimits(max_bytes=16 << 20)),
    Case("control-sidecar-ok", "control", _sidecar_model(input_size=300, width_scale_train=150.0, dropout=False,
                                                          prob=0.0), None, "",
         target="load_model"),
    # cost: opcodes, time, hashing, walks, reprs
    Case("cost-1.1M-opcodes", "cost", _ops(1_100_000), W, "unpickling needs more than 1,000,000 opcodes",
         cli=_INFO),
    Case("cost-time-limit", "cost", _ops(3_000_000), W, "unpickling took more than 0.05 s",
         limits=ImportLimits(max_pickle_ops=10**9, max_unpickle_seconds=0.05)),
    Case("cost-hash-bomb-dict", "cost", _hash_bomb("dict"), W, "a dict key is a nested tuple too costly to hash"),
    Case("cost-hash-bomb-set", "cost", _hash_bomb("set"), W, "a set key is a nested tuple too costly to hash"),
    Case("cost-hash-bomb-frozenset", "cost", _hash_bomb("frozenset"), W, "too costly to hash"),
    Case("cost-hash-bomb-OrderedDict", "cost", _hash_bomb("odict"), W, "an OrderedDict key is a nested tuple"),
    Case("cost-300k-deep-key", "cost", _deep_key, W, "too costly to hash"),
    Case("cost-module-dag-2**60", "cost", _module_dag, W, "more than 50,000 sub-module paths"),
    Case("cost-repr-bomb-location", "cost", _repr_bomb, W, "malformed storage location [[[[...], [...]"),
    Case("cost-newline-in-global", "cost", _newline_global, U, "calls os\\nTraceback (most recent call last):"),
    Case("cost-1MiB-global-name", "cost", _giant_name, U, "calls osxxxx"),
    Case("cost-100k-digit-size", "cost", _giant_int_size, W, "<int of 100001 bits>"),
    # broken files
    Case("broken-truncated-zip", "broken", _truncated(False), W, "corrupt zip"),
    Case("broken-truncated-legacy", "broken", _truncated(True), W, "truncated checkpoint"),
    Case("broken-crc", "broken", _crc, W, "corrupt zip checkpoint"),
    Case("broken-empty", "broken", _bytes(b""), W, "empty file"),
    Case("broken-text", "broken", _bytes(b"hello, this is not a checkpoint\n" * 4), W, "corrupt or unsupported"),
    Case("broken-plain-pickle", "broken", _bytes(pickle.dumps({"a": 1}, protocol=2)), W, "not a torch checkpoint"),
    Case("broken-torchscript", "broken", _torchscript, W, "a TorchScript archive"),
    Case("broken-tar", "broken", _bytes(b"\x00" * 257 + b"ustar" + b"\x00" * 250), W, "a tar checkpoint"),
]

CASE_NAMES = [c.name for c in CASES]
BY_NAME = {c.name: c for c in CASES}
assert len(BY_NAME) == len(CASES), "duplicate case names"


# ------------------------------------------------------------------------------------------------ running
def _peak_reset() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")  # reset VmHWM (Linux ≥ 4.0)
        return True
    except OSError:
        return False


def _peak_kib() -> int | None:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def run_case(case: Case, folder: Path) -> dict[str, Any]:
    """Build ``case`` in ``folder``, read it with its target, and say what happened (error, seconds, peak RSS)."""
    import warnings

    from maqp.weights import import_checkpoint, inspect_checkpoint, load_model, load_weights

    folder.mkdir(parents=True, exist_ok=True)
    path = case.build(folder)
    gc.collect()
    reset = _peak_reset()
    t0 = time.perf_counter()
    result: dict[str, Any] = {"name": case.name, "path": str(path), "error": None, "message": "", "unexpected": None}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if case.target == "read":
                inspect_checkpoint(path, limits=case.limits)
            elif case.target == "import":
                import_checkpoint(path, "ggcnn", folder / "out.safetensors", limits=case.limits)
            elif case.target == "load_weights":
                load_weights(path)
            elif case.target == "load_model":
                load_model(path)
            else:  # pragma: no cover
                raise AssertionError(case.target)
    except (WeightsError, UnsafePickleError) as e:
        result.update(error=type(e).__name__, message=str(e))
    except Exception as e:  # noqa: BLE001 - recorded: the test fails on it
        result.update(error=type(e).__name__, message=str(e), unexpected=traceback.format_exc(limit=6))
    result["seconds"] = time.perf_counter() - t0
    result["peak_rss_mib"] = (_peak_kib() or 0) / 1024 if reset else None
    result["file_bytes"] = path.stat().st_size
    result["marker_created"] = _marker(folder).exists()
    result["out_created"] = (folder / "out.safetensors").exists() or (folder / "out.json").exists()
    return result


def main(argv: list[str]) -> int:
    out = Path(argv[0])
    names = argv[1:] or CASE_NAMES
    start_kib = _peak_kib()  # the peak since exec (imports included), before the first per-case reset
    results = []
    for name in names:
        results.append(run_case(BY_NAME[name], out / name))
        gc.collect()
    import resource

    per_case = all(r["peak_rss_mib"] is not None for r in results)
    # each reset sets VmHWM to the RSS of that moment, so the start peak and the per-case peaks cover the whole run
    peak = max([(start_kib or 0) / 1024] + [r["peak_rss_mib"] for r in results]) if per_case and start_kib else None
    summary = {"cases": results, "worker_peak_mib": peak, "per_case_peak": per_case,
               # ru_maxrss on Linux includes the parent's high-water mark copied at exec: a diagnostic only
               "ru_maxrss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    (out / "results.json").write_text(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main(sys.argv[1:]))
