"""maqp's own weight files: ``NAME.safetensors`` plus a JSON sidecar ``NAME.json``; never unpickled.

Sidecar (``SIDECAR_FORMAT``): ``format``, ``arch``, ``in_channels``, ``channel_size``, ``input_size``,
``preprocessing``, ``width_scale_train``, ``provenance`` {``source``, ``sha256``, ``created``, ``command``}, plus
whatever the writer adds (e.g. ``dropout``, ``prob``). ``read_sidecar`` checks the type and range of every key it
knows (``SIDECAR_RULES``) and refuses a bad value with one line naming the file and the key.

Writes are atomic: each file's bytes go to an unnamed temporary file (``O_TMPFILE``; a named ``.NAME.*.tmp``
where the OS or file system has none), are flushed to disk, and only then linked into place, so a reader never
sees a partial file and a failed or killed save leaves no debris.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import secrets
import warnings
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from maqp.errors import ConfigError, WeightsError
from maqp.weights.limits import one_line

if TYPE_CHECKING:  # pragma: no cover
    from maqp.models import GraspModel

__all__ = [
    "SIDECAR_FORMAT",
    "sidecar_path",
    "save_weights",
    "load_weights",
    "read_sidecar",
    "load_model",
    "infer_architecture",
    "infer_channels",
    "strip_prefix",
    "sha256_file",
    "count_parameters",
    "check_output",
    "validate_sidecar",
    "SIDECAR_RULES",
]

SIDECAR_FORMAT = "maqp-weights/1"
_BUFFER_SUFFIXES = ("running_mean", "running_var", "num_batches_tracked")


def sidecar_path(path: str | os.PathLike[str]) -> Path:
    """``NAME.json`` next to ``NAME.safetensors``."""
    return Path(path).with_suffix(".json")


def sha256_file(path: str | os.PathLike[str], chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file (read in ``chunk``-byte pieces)."""
    h = hashlib.sha256()
    try:
        with open(path, "rb") as fh:
            while block := fh.read(chunk):
                h.update(block)
    except OSError as e:
        raise WeightsError(f"cannot read {path}: {e.strerror or e}") from None
    return h.hexdigest()


def count_parameters(state_dict: Mapping[str, torch.Tensor]) -> int:
    """Elements of the learnable entries (BN running statistics and counters left out), like
    ``sum(p.numel() for p in model.parameters())``."""
    return int(sum(t.numel() for k, t in state_dict.items() if not k.endswith(_BUFFER_SUFFIXES)))


# ------------------------------------------------------------------------------------------------ atomic writes
def _atomic_tmp(target: Path) -> Path:
    """A new empty file next to ``target`` (created exclusively, so the umask applies as for ``open``)."""
    for _ in range(100):
        tmp = target.parent / f".{target.name}.{secrets.token_hex(6)}.tmp"
        try:
            with open(tmp, "xb"):
                return tmp
        except FileExistsError:  # pragma: no cover - 48 random bits
            continue
    raise WeightsError(f"cannot create a temporary file next to {target}")  # pragma: no cover


def _write_all(fd: int, data: bytes) -> None:
    """Write all of ``data`` to ``fd`` and flush it to disk."""
    view = memoryview(data)
    while view:
        n = os.write(fd, view[: 1 << 24])
        view = view[n:]
    os.fsync(fd)


class _PendingFile:
    """``data`` written and flushed to a temporary file next to ``target``, not yet visible under its name.

    Where the OS and file system allow it the temporary file is unnamed (``O_TMPFILE``): if the process dies
    before ``commit`` it vanishes with it. Elsewhere it is a named ``.NAME.<hex>.tmp`` file, created only once the
    bytes are ready and removed by ``discard`` on any failure.
    """

    def __init__(self, target: Path) -> None:
        self.target = target
        self.fd: int | None = None
        self.tmp: Path | None = None

    def write(self, data: bytes) -> None:
        """Stage ``data`` (call ``discard`` on failure, as ``save_weights`` does)."""
        flag = getattr(os, "O_TMPFILE", 0)
        if flag and os.path.isdir("/proc/self/fd"):
            try:
                self.fd = os.open(self.target.parent, flag | os.O_WRONLY | getattr(os, "O_CLOEXEC", 0), 0o666)
            except OSError:  # file system without O_TMPFILE support: named temporary file
                self.fd = None
        if self.fd is not None:
            _write_all(self.fd, data)
            return
        self.tmp = _atomic_tmp(self.target)
        fd = os.open(self.tmp, os.O_WRONLY | getattr(os, "O_BINARY", 0))
        try:
            _write_all(fd, data)
        finally:
            os.close(fd)

    def commit(self) -> None:
        """Move the file into place (``os.replace``: atomic, replacing an existing ``target``)."""
        if self.fd is not None:
            tmp = self.target.parent / f".{self.target.name}.{secrets.token_hex(6)}.tmp"
            proc = os.open("/proc/self/fd", os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
            try:
                os.link(str(self.fd), tmp, src_dir_fd=proc, follow_symlinks=True)
            finally:
                os.close(proc)
            self.tmp = tmp
            os.close(self.fd)
            self.fd = None
        assert self.tmp is not None
        os.replace(self.tmp, self.target)
        self.tmp = None

    def discard(self) -> None:
        if self.fd is not None:
            try:
                os.close(self.fd)
            except OSError:  # pragma: no cover
                pass
            self.fd = None
        if self.tmp is not None:
            try:
                self.tmp.unlink(missing_ok=True)
            except OSError:  # pragma: no cover - nothing more can be done
                pass
            self.tmp = None


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:  # pragma: no cover - e.g. Windows
        return
    try:
        os.fsync(fd)
    except OSError:  # pragma: no cover - some file systems refuse fsync on directories
        pass
    finally:
        os.close(fd)


def check_output(path: str | os.PathLike[str], *, overwrite: bool, what: str = "save_weights") -> Path:
    """Check that ``path`` (``NAME.safetensors``) and its sidecar ``NAME.json`` can be written: the folder exists,
    neither is a directory, and (unless ``overwrite``) neither exists yet. ConfigError / WeightsError, one line."""
    p = Path(path)
    side = sidecar_path(p)
    try:
        if not p.parent.is_dir():
            raise ConfigError(f"{what}: folder {one_line(p.parent)} does not exist")
        for f in (p, side):
            if f.is_dir():
                raise ConfigError(f"{what}: {one_line(f)} is a directory")
        existing = [f for f in (p, side) if f.exists() or f.is_symlink()]
    except OSError as e:
        raise WeightsError(f"cannot write {one_line(p)}: {one_line(e.strerror or e, 120)}") from None
    if existing and not overwrite:
        names = " and ".join(one_line(f) for f in existing)
        raise ConfigError(f"{what}: {names} already exist{'s' if len(existing) == 1 else ''}; pass --overwrite "
                          "(overwrite=True) to replace the pair")
    return p


def _prepare_tensors(state_dict: Mapping[str, Any], path: Path) -> dict[str, torch.Tensor]:
    if not isinstance(state_dict, Mapping) or not state_dict:
        raise ConfigError(f"save_weights({path}): state_dict must be a non-empty mapping of name → tensor")
    out: dict[str, torch.Tensor] = {}
    seen: set[int] = set()
    for k, v in state_dict.items():
        if not isinstance(k, str):
            raise ConfigError(f"save_weights({path}): key {k!r} is not a string")
        if not isinstance(v, torch.Tensor):
            raise ConfigError(f"save_weights({path}): entry {k!r} is a {type(v).__name__}, not a tensor")
        t = v.detach().to("cpu").contiguous()
        ptr = t.untyped_storage().data_ptr()
        if ptr in seen or t.untyped_storage().nbytes() != t.numel() * t.element_size():
            t = t.clone()  # shared or partial storages: safetensors stores each tensor on its own
        if t.numel():
            seen.add(t.untyped_storage().data_ptr())
        out[k] = t
    return out


def _meta_json(meta: Mapping[str, Any], path: Path) -> str:
    if not isinstance(meta, Mapping):
        raise ConfigError(f"save_weights({path}): meta must be a dict, got {type(meta).__name__}")
    fmt = meta.get("format", SIDECAR_FORMAT)
    if fmt != SIDECAR_FORMAT:
        raise ConfigError(f"save_weights({path}): meta['format'] is {fmt!r}; this version writes {SIDECAR_FORMAT!r}")
    full = {"format": SIDECAR_FORMAT, **{k: v for k, v in meta.items() if k != "format"}}
    try:
        return json.dumps(full, indent=2, allow_nan=False) + "\n"
    except (TypeError, ValueError) as e:
        raise ConfigError(f"save_weights({path}): meta is not JSON-serialisable ({e})") from None


def save_weights(path: str | os.PathLike[str], state_dict: Mapping[str, torch.Tensor], meta: Mapping[str, Any], *,
                 overwrite: bool = True) -> None:
    """Write ``state_dict`` to ``path`` (must end in ``.safetensors``) and ``meta`` to the sidecar ``NAME.json``.

    Both files are serialised first, written to temporary files in the same folder (unnamed where the OS allows,
    see the module docstring) and flushed to disk; only then are they moved into place (weights, then sidecar), so
    a reader never sees a partial file and a failure or a kill leaves no debris and the previous pair intact.
    Tensors are stored as contiguous CPU copies; ``meta['format']`` is set to ``SIDECAR_FORMAT``. ConfigError for
    a bad path, an existing pair when ``overwrite`` is False, a non-tensor entry or non-JSON meta; WeightsError when
    the folder is not writable (nothing is written then).
    """
    from safetensors.torch import save as save_bytes

    p = Path(path)
    if p.suffix != ".safetensors":
        raise ConfigError(f"save_weights: {one_line(p)} must end in .safetensors (the sidecar is NAME.json)")
    check_output(p, overwrite=overwrite)
    tensors = _prepare_tensors(state_dict, p)
    text = _meta_json(meta, p)
    side = sidecar_path(p)
    pending: list[_PendingFile] = []
    try:
        blob = save_bytes(tensors, metadata={"format": "pt", "maqp": SIDECAR_FORMAT})
        for target, data in ((p, blob), (side, text.encode("utf-8"))):
            pending.append(_PendingFile(target))
            pending[-1].write(data)
        del blob
        for f in pending:
            f.commit()
        _fsync_dir(p.parent)
    except OSError as e:
        raise WeightsError(f"cannot write {one_line(p)}: {one_line(e.strerror or e, 120)}") from None
    finally:
        for f in pending:
            f.discard()


# ------------------------------------------------------------------------------------------------ reading
def _int_in(lo: int, hi: int) -> tuple[Callable[[Any], bool], str]:
    return (lambda v: isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi), f"an integer in [{lo}, {hi}]"


def _number(lo: float, hi: float, lo_open: bool) -> tuple[Callable[[Any], bool], str]:
    def ok(v: Any) -> bool:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            return False
        return (lo < v if lo_open else lo <= v) and v <= hi

    return ok, f"a number in {'(' if lo_open else '['}{lo:g}, {hi:g}]"


def _of_type(t: type | tuple[type, ...], name: str) -> tuple[Callable[[Any], bool], str]:
    return (lambda v: isinstance(v, t)), name


#: sidecar key → (check, what it must be); a key that is absent or null is not checked (None means "unknown")
SIDECAR_RULES: Mapping[str, tuple[Callable[[Any], bool], str]] = {
    "arch": (lambda v: isinstance(v, str) and 0 < len(v) <= 64 and v.isprintable(), "a network name (string)"),
    "in_channels": _int_in(1, 64),
    "channel_size": _int_in(1, 1024),
    "input_size": _int_in(1, 8192),
    "width_scale_train": _number(0.0, 1e5, True),
    "input_scale": _number(0.0, 4.0, True),
    "dropout": _of_type(bool, "true or false"),
    "prob": _number(0.0, 1.0, False),
    "preprocessing": _of_type(dict, "an object"),
    "provenance": _of_type(dict, "an object"),
    "storage_dtype": _of_type(str, "a string"),
}


def validate_sidecar(meta: Mapping[str, Any], source: str | os.PathLike[str], weights: str | None = None) -> None:
    """WeightsError (one line naming ``source``, the ``weights`` file it belongs to, and the key) for the first known
    key with a bad type or range."""
    where = f"sidecar {one_line(source)}" + (f" (of {one_line(weights, 120)})" if weights else "")
    for key, (ok, what) in SIDECAR_RULES.items():
        v = meta.get(key)
        if v is not None and not ok(v):
            shown = json.dumps(v, allow_nan=True) if isinstance(v, (str, int, float, bool)) else type(v).__name__
            if isinstance(v, list):
                shown = "a list"
            raise WeightsError(f"{where}: key {key!r} must be {what}, got {one_line(shown, 60)}; fix or delete the "
                               "sidecar")


def read_sidecar(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The sidecar of ``path`` (``NAME.json``), or {} when there is none or it is not ours (a warning says so).

    Known keys are checked (``validate_sidecar``): a bad value raises WeightsError naming the file and the key.
    """
    side = sidecar_path(path)
    try:
        if not side.is_file():
            return {}
        if side.stat().st_size > 16 << 20:
            raise WeightsError(f"sidecar {one_line(side)} is larger than 16 MiB; not a maqp sidecar")
        meta = json.loads(side.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError, ValueError) as e:
        if isinstance(e, WeightsError):
            raise
        raise WeightsError(f"sidecar {one_line(side)} is not readable JSON ({one_line(e, 160)}); fix or delete "
                           "it") from None
    if not isinstance(meta, dict) or "format" not in meta:
        warnings.warn(f"{side} is not a maqp sidecar (no 'format' key): ignored", UserWarning, stacklevel=3)
        return {}
    fmt = meta["format"]
    if not (isinstance(fmt, str) and fmt.startswith("maqp-weights/")):
        warnings.warn(f"{side} has format {one_line(repr(fmt), 60)}, not a maqp sidecar: ignored", UserWarning,
                      stacklevel=3)
        return {}
    if fmt != SIDECAR_FORMAT:
        raise WeightsError(f"sidecar {one_line(side)}: format {one_line(repr(fmt), 60)} is not supported (this maqp "
                           f"reads {SIDECAR_FORMAT})")
    validate_sidecar(meta, side, Path(path).name)
    return meta


def load_weights(path: str | os.PathLike[str]) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """``(state_dict, meta)`` of a safetensors file; meta is the sidecar (``read_sidecar``), or {}.

    Never unpickles. WeightsError naming the path for a missing file or one that is not safetensors (a torch
    pickle is pointed to ``maqp weights import``).
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    p = Path(path)
    if not p.is_file():
        raise WeightsError(f"weight file not found: {p}" + (" (a directory)" if p.is_dir() else ""))
    try:
        sd = load_file(str(p), device="cpu")
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        with open(p, "rb") as fh:
            head = fh.read(4)
        hint = ""
        if head[:2] == b"PK" or head[:1] == b"\x80":
            hint = "; it looks like a torch checkpoint: convert it with `maqp weights import`"
        raise WeightsError(f"{p} is not a readable safetensors file ({e}){hint}") from None
    return sd, read_sidecar(p)


# ------------------------------------------------------------------------------------------------ architectures
def strip_prefix(state_dict: Mapping[str, torch.Tensor], prefix: str = "module.") -> dict[str, torch.Tensor]:
    """Drop ``prefix`` (DataParallel's 'module.') when every key carries it; otherwise return the keys as they are."""
    if state_dict and all(k.startswith(prefix) for k in state_dict):
        return {k[len(prefix):]: v for k, v in state_dict.items()}
    return dict(state_dict)


def _shape(sd: Mapping[str, Any], key: str) -> tuple[int, ...] | None:
    t = sd.get(key)
    return tuple(t.shape) if t is not None and hasattr(t, "shape") else None


def infer_channels(arch: str, state_dict: Mapping[str, torch.Tensor]) -> dict[str, int]:
    """``{'in_channels', 'channel_size'}`` of ``arch`` read off the weight shapes ({} when the keys are absent).

    ggcnn / grconvnet / fcgnet / seresunet: ``conv1.weight`` (cs, in, k, k). ggcnn2 / ggcnn2tc: ``features.0``
    gives in, ``features.10`` (cs, cs/2, 5, 5) gives cs.
    """
    if arch in ("ggcnn2", "ggcnn2tc"):
        first, cs_key = _shape(state_dict, "features.0.weight"), _shape(state_dict, "features.10.weight")
        if first is None or cs_key is None or len(first) != 4 or len(cs_key) != 4:
            return {}
        return {"in_channels": first[1], "channel_size": cs_key[0]}
    first = _shape(state_dict, "conv1.weight")
    if first is None or len(first) != 4:
        return {}
    return {"in_channels": first[1], "channel_size": first[0]}


def infer_architecture(state_dict: Mapping[str, torch.Tensor]) -> dict[str, Any]:
    """``{'arch', 'in_channels', 'channel_size'}`` recognised from the key names and shapes of ``state_dict``.

    Rules (spec §1, Appendix A): ``resbody1.*`` → fcgnet; ``seres1.*`` → seresunet; ``convt1.*`` → ggcnn;
    ``features.15``/``features.18`` → ggcnn2; ``features.14``/``features.16`` → ggcnn2tc; ``res1..5`` with
    ``conv4``-``conv6`` → grconvnet. WeightsError when none fits (the message shows some keys).
    """
    sd = strip_prefix(state_dict)
    keys = set(sd)
    arch: str | None = None
    if "resbody1.conv1.conv.weight" in keys:
        arch = "fcgnet"
    elif "seres1.conv1.weight" in keys:
        arch = "seresunet"
    elif {"conv1.weight", "convt1.weight", "convt3.weight"} <= keys:
        arch = "ggcnn"
    elif {"features.0.weight", "features.15.weight", "features.18.weight"} <= keys:
        arch = "ggcnn2"
    elif {"features.0.weight", "features.14.weight", "features.16.weight"} <= keys:
        arch = "ggcnn2tc"
    elif {"conv1.weight", "res1.conv1.weight", "res5.conv2.weight", "conv6.weight"} <= keys:
        arch = "grconvnet"
    if arch is None:
        shown = ", ".join(sorted(keys)[:10]) + (" …" if len(keys) > 10 else "")
        raise WeightsError(
            f"cannot recognise the architecture from the {len(keys)} weight names ({shown}); pass arch= explicitly"
        )
    info: dict[str, Any] = {"arch": arch}
    info.update(infer_channels(arch, sd))
    return info


def load_model(path: str | os.PathLike[str], arch: str | None = None, **kw: Any) -> GraspModel:
    """Build the network a safetensors file fits and load it strictly; returned in eval mode, on CPU.

    The architecture comes from ``arch``, else the sidecar, else ``infer_architecture``; ``in_channels`` and
    ``channel_size`` from ``kw``, else the sidecar, else the weight shapes. Other ``kw`` (``dropout``, ``prob``)
    go to ``create_model`` (the sidecar's values are the defaults). A file that does not fit raises WeightsError
    listing the missing / unexpected / shape-mismatched keys. ``path`` may be ``'zoo:NAME'`` (a :mod:`maqp.zoo`
    model; float16-stored files are upcast to the float32 network).
    """
    from maqp.models import create_model, load_state_dict_checked

    from maqp.resolvers import resolve_spec

    path = resolve_spec(path)  # 'zoo:NAME' through the resolver hook (maqp.weights never imports maqp.zoo)
    p = Path(path)
    sd, meta = load_weights(p)
    name = arch or meta.get("arch")
    guessed: dict[str, Any] = {}
    if name is None:
        try:
            guessed = infer_architecture(sd)
        except WeightsError as e:
            raise WeightsError(f"{p}: no sidecar {sidecar_path(p).name} and {e}") from None
        name = guessed["arch"]
    else:
        guessed = infer_channels(name, sd)
    args: dict[str, Any] = {}
    for key in ("in_channels", "channel_size", "dropout", "prob"):
        if key in kw:
            args[key] = kw.pop(key)
        elif meta.get(key) is not None and (arch is None or arch == meta.get("arch")):
            args[key] = meta[key]
            if key in guessed and meta[key] != guessed[key]:  # never build (allocate) a network the weights don't fit
                raise WeightsError(f"sidecar {one_line(sidecar_path(p))} (of {one_line(p.name, 120)}): key {key!r} "
                                   f"is {meta[key]}, but the weights have {key} {guessed[key]}; fix or delete the "
                                   "sidecar")
        elif key in guessed:
            args[key] = guessed[key]
    if kw:
        raise ConfigError(f"load_model: unknown argument(s) {', '.join(sorted(kw))}")
    model = create_model(name, **args)
    load_state_dict_checked(model, sd, source=str(p))
    # A network trained at another input size (or width normalisation, or input_scale) records them in its sidecar:
    # keep them, so datasets are cropped at the trained size, the "consistent" width decode inverts the real
    # normalisation and the layers run at the resolution they were trained at.
    overrides = {k: meta[k] for k in ("input_size", "width_scale_train", "input_scale")
                 if meta.get(k) is not None and name == meta.get("arch") and getattr(model.config, k) != meta[k]}
    if overrides:
        import dataclasses

        if "input_scale" in overrides:  # first: which input sizes are valid depends on it
            from maqp.models.base import validate_input_scale

            try:
                overrides["input_scale"] = validate_input_scale(name, overrides["input_scale"])
            except ConfigError as e:
                raise WeightsError(f"{p}: sidecar {e}") from None
        if "input_size" in overrides:
            overrides["input_size"] = int(overrides["input_size"])
        if "width_scale_train" in overrides:
            overrides["width_scale_train"] = float(overrides["width_scale_train"])
        model.config = dataclasses.replace(model.config, **overrides)
        if "input_size" in overrides or "input_scale" in overrides:
            problem = model.config.check_size(model.config.input_size)
            if problem:
                what = " / ".join(f"{k} {overrides[k]}" for k in ("input_size", "input_scale") if k in overrides)
                raise WeightsError(f"{p}: sidecar {what} is invalid: {problem}")
    return model.eval()
