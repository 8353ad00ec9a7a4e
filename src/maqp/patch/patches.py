"""The RGBD patch pair of HDPOS: initialisation, channel layout, validation, safetensors + JSON I/O.

A patch pair lives in the network's *normalised* input space: ``rgb`` is 3×P×P and ``depth`` is 1×P×P, both
clipped to their value ranges (default [0, 1], spec §4.2). ``P`` is the network's input size.

Files: ``NAME.safetensors`` holds the float32 tensors ``rgb`` (3×P×P) and ``depth`` (1×P×P); ``NAME.json`` next to it
holds every setting (format ``maqp-patch/1``). A directory written by :func:`maqp.patch.train.train_patch` holds
``patch.safetensors`` + ``patch.json``; :func:`load_patch` accepts either the directory or the file.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

import torch

from maqp.core.patchpair import (  # noqa: F401 - moved below maqp.patch and maqp.adapt; re-exported here
    INITS,
    MODALITIES,
    Init,
    Modalities,
    PatchPair,
    check_choice,
    modalities_for,
    modality_channels,
)
from maqp.errors import ConfigError, DataError
from maqp.weights.io import sha256_file  # noqa: F401 - the one file hash (re-exported as maqp.patch.sha256_file)

PATCH_FORMAT = "maqp-patch/1"
PATCH_FILE = "patch.safetensors"


def init_patches(
    size: int,
    init: str = "hdpos",
    modalities: str = "rgbd",
    sigma_p: float = 0.1,
    rgb_range: tuple[float, float] = (0.0, 1.0),
    depth_range: tuple[float, float] = (0.0, 1.0),
    generator: torch.Generator | None = None,
) -> PatchPair:
    """Initial patch pair of side ``size`` (spec §4.2, Eq. 11).

    * ``init='hdpos'``: ``rgb ~ U(0,1)^{3×P×P}``; ``depth ~ N(0, σp)^{1×P×P}`` clipped to ``depth_range``
      (default [0, 1], so about half the depth pixels start at 0).
    * ``init='uniform'`` (Table 3 "Fixed"): both ``~ U(0,1)``, then clipped to their ranges.

    The RGB draw comes first, then the depth draw, from ``generator``.
    """
    check_choice("init", init, INITS)
    check_choice("modalities", modalities, MODALITIES)
    if size < 1:
        raise ConfigError(f"patch size must be >= 1, got {size}")
    if not (sigma_p > 0 and math.isfinite(sigma_p)):
        raise ConfigError(f"sigma_p must be a positive number, got {sigma_p}")
    for name, (lo, hi) in (("rgb_range", rgb_range), ("depth_range", depth_range)):
        if not lo < hi:
            raise ConfigError(f"{name}={tuple((lo, hi))} must have lo < hi")
    rgb = torch.rand(3, size, size, generator=generator)
    if init == "hdpos":
        depth = torch.randn(1, size, size, generator=generator) * sigma_p
    else:
        depth = torch.rand(1, size, size, generator=generator)
    pair = PatchPair(rgb, depth, modalities, rgb_range, depth_range)
    return pair.clamp_()


# ---------------------------------------------------------------------------------------------------------- I/O


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_json(path: Path, obj: Any) -> None:
    """Atomically write ``obj`` as indented JSON."""
    _atomic_write_bytes(path, (json.dumps(obj, indent=1, default=_json_default) + "\n").encode())


def _json_default(o: Any) -> Any:
    if isinstance(o, torch.Tensor):
        return o.tolist()
    if hasattr(o, "item"):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON serialisable: {type(o)!r}")


def save_tensors(path: Path, tensors: dict[str, torch.Tensor]) -> None:
    """Atomically write float tensors to a safetensors file."""
    from safetensors.torch import save

    data = save({k: v.detach().cpu().contiguous() for k, v in tensors.items()})
    _atomic_write_bytes(path, data)


def sidecar_path(path: Path) -> Path:
    return path.with_suffix(".json")


def save_patch(path: str | os.PathLike[str], patch: PatchPair, meta: dict[str, Any] | None = None) -> Path:
    """Write ``patch`` to ``path`` (a ``.safetensors`` file, or a directory → ``DIR/patch.safetensors``).

    The JSON sidecar ``NAME.json`` gets ``format``, ``size``, ``modalities``, the value ranges and ``meta``.
    Returns the safetensors path.
    """
    p = Path(path)
    if p.suffix != ".safetensors":
        p = p / PATCH_FILE
    side = dict(patch.meta)
    side.update(meta or {})
    side.update(
        {
            "format": PATCH_FORMAT,
            "size": patch.size,
            "modalities": patch.modalities,
            "rgb_range": list(patch.rgb_range),
            "depth_range": list(patch.depth_range),
        }
    )
    save_tensors(p, {"rgb": patch.rgb.float(), "depth": patch.depth.float()})
    write_json(sidecar_path(p), side)
    return p


def load_patch(path: str | os.PathLike[str]) -> PatchPair:
    """Load a patch pair written by :func:`save_patch` (a directory holding ``patch.safetensors``, or the file).

    Checks the tensor names and shapes and that every value is inside the recorded ranges (default [0, 1]);
    raises :class:`DataError` naming the file otherwise. ``meta`` holds the sidecar (``{}`` if absent).
    """
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    p = Path(path)
    if p.is_dir():
        p = p / PATCH_FILE
    if not p.is_file():
        raise DataError(f"{p}: no patch file here (expected a directory with {PATCH_FILE}, or a .safetensors file)")
    try:
        tensors = load_file(str(p))
    except (SafetensorError, OSError, ValueError) as e:
        raise DataError(f"{p}: not a readable safetensors patch file ({e})") from e
    missing = {"rgb", "depth"} - set(tensors)
    if missing:
        raise DataError(f"{p}: missing tensor(s) {sorted(missing)}; a patch file holds 'rgb' (3×P×P) and 'depth' (1×P×P)")
    meta: dict[str, Any] = {}
    side = sidecar_path(p)
    if side.is_file():
        try:
            meta = json.loads(side.read_text())
        except json.JSONDecodeError as e:
            raise DataError(f"{side}: invalid JSON sidecar ({e})") from e
        if meta.get("format", PATCH_FORMAT) != PATCH_FORMAT:
            raise DataError(f"{side}: format {meta.get('format')!r} is not {PATCH_FORMAT!r}")
    rgb, depth = tensors["rgb"].float(), tensors["depth"].float()
    try:
        pair = PatchPair(
            rgb,
            depth,
            meta.get("modalities", "rgbd"),
            tuple(meta.get("rgb_range", (0.0, 1.0))),  # type: ignore[arg-type]
            tuple(meta.get("depth_range", (0.0, 1.0))),  # type: ignore[arg-type]
            meta,
        )
    except ConfigError as e:
        raise DataError(f"{p}: {e}") from e
    return pair.validate(str(p))


def check_patch_for_network(
    patch: PatchPair,
    input_size: int,
    in_channels: int,
    arch: str | None = None,
    weights_sha256: str | None = None,
    allow_other_network: bool = False,
    source: str = "patch",
    weights_identity: dict | None = None,
) -> None:
    """Raise :class:`ConfigError` if ``patch`` does not fit the network (input size, channels, identity).

    The size must equal the network input size. With a sidecar, ``arch`` and the weights' sha256 must match those
    the patch was trained on, unless ``allow_other_network`` (transfer experiments). ``weights_identity``
    (:func:`maqp.experiments.demo.weights_identity`: the file's ``weights_sha256``, the ``trained_sha256`` it was
    exported from, the ``weights_tensor_sha256`` of its tensors) also accepts a re-exported file of the same weights
    — e.g. a float16 zoo export of the run the patch was trained on — where the file SHA-256 alone differs.
    """
    if patch.size != input_size:
        raise ConfigError(
            f"{source}: the patch is {patch.size}×{patch.size} but the network's input size is {input_size}; "
            "a patch is trained for one input size (train one for this network)"
        )
    modalities_for(in_channels, patch.modalities)
    net = patch.meta.get("network") or {}
    if allow_other_network or not net:
        return
    if arch is not None and net.get("arch") not in (None, arch):
        raise ConfigError(
            f"{source}: the patch was trained on arch {net.get('arch')!r}, not {arch!r} "
            "(pass allow_other_network / --allow-other-network to evaluate a transfer)"
        )
    if weights_identity is not None:
        files = {weights_identity.get("weights_sha256"), weights_identity.get("trained_sha256"), weights_sha256} - {None}
        rec_file, rec_tensor = net.get("weights_sha256"), net.get("weights_tensor_sha256")
        ok = (rec_file is None and rec_tensor is None) or (rec_file is not None and rec_file in files) or (
            rec_tensor is not None and rec_tensor == weights_identity.get("weights_tensor_sha256"))
        if not ok:
            raise ConfigError(
                f"{source}: the patch was trained on other weights (sha256 {str(rec_file)[:12]}…, these are "
                f"{str(weights_identity.get('weights_sha256'))[:12]}…, exported from "
                f"{str(weights_identity.get('trained_sha256'))[:12]}…); pass allow_other_network / "
                "--allow-other-network to evaluate a transfer")
    elif weights_sha256 is not None and net.get("weights_sha256") not in (None, weights_sha256):
        raise ConfigError(
            f"{source}: the patch was trained on other weights (sha256 {str(net.get('weights_sha256'))[:12]}…, "
            f"these are {weights_sha256[:12]}…); pass allow_other_network / --allow-other-network to evaluate a transfer"
        )
    if net.get("in_channels") not in (None, in_channels):
        raise ConfigError(f"{source}: the patch was trained on a {net.get('in_channels')}-channel network, not {in_channels}")
