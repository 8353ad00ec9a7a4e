"""The RGBD patch pair of HDPOS: initialisation, channel layout, validation, safetensors + JSON I/O.

A patch pair lives in the network's *normalised* input space: ``rgb`` is 3×P×P and ``depth`` is 1×P×P, both
clipped to their value ranges (default [0, 1], spec §4.2). ``P`` is the network's input size.

Files: ``NAME.safetensors`` holds the float32 tensors ``rgb`` (3×P×P) and ``depth`` (1×P×P); ``NAME.json`` next to it
holds every setting (format ``maqp-patch/1``). A directory written by :func:`maqp.patch.train.train_patch` holds
``patch.safetensors`` + ``patch.json``; :func:`load_patch` accepts either the directory or the file.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import torch

from maqp.errors import ConfigError, DataError

PATCH_FORMAT = "maqp-patch/1"
PATCH_FILE = "patch.safetensors"

Init = Literal["hdpos", "uniform"]
Modalities = Literal["rgbd", "rgb", "depth"]
INITS: tuple[str, ...] = ("hdpos", "uniform")
MODALITIES: tuple[str, ...] = ("rgbd", "rgb", "depth")


def check_choice(name: str, value: str, choices: tuple[str, ...]) -> str:
    """Return ``value`` if it is one of ``choices``, else raise :class:`ConfigError` naming ``name``."""
    if value not in choices:
        raise ConfigError(f"{name}={value!r} is not one of {', '.join(choices)}")
    return value


def modality_channels(in_channels: int) -> tuple[list[int], list[int]]:
    """Channel indices ``(depth_channels, rgb_channels)`` of a network input with ``in_channels`` channels.

    4 → ``([0], [1, 2, 3])`` (depth first, DESIGN.md); 1 → depth only; 3 → RGB only.
    """
    if in_channels == 4:
        return [0], [1, 2, 3]
    if in_channels == 1:
        return [0], []
    if in_channels == 3:
        return [], [0, 1, 2]
    raise ConfigError(f"in_channels={in_channels}: a patch needs a 1- (depth), 3- (RGB) or 4-channel (RGBD) input")


def modalities_for(in_channels: int, modalities: str) -> tuple[bool, bool]:
    """``(use_depth, use_rgb)`` for ``modalities`` on an ``in_channels`` network; error if the network lacks one."""
    check_choice("modalities", modalities, MODALITIES)
    d_ch, rgb_ch = modality_channels(in_channels)
    use_d = modalities in ("rgbd", "depth")
    use_rgb = modalities in ("rgbd", "rgb")
    if use_d and not d_ch:
        raise ConfigError(f"modalities={modalities!r} needs a depth channel, but the network takes {in_channels} (RGB)")
    if use_rgb and not rgb_ch:
        raise ConfigError(f"modalities={modalities!r} needs RGB channels, but the network takes {in_channels} (depth)")
    return use_d, use_rgb


@dataclass
class PatchPair:
    """An RGB patch ``rgb`` (3×P×P) and a depth patch ``depth`` (1×P×P) in normalised input space.

    ``modalities`` says which of the two is pasted ('rgbd', 'rgb' or 'depth'); ``meta`` is the JSON sidecar
    (settings, network identity, data split, history) when loaded from a file.
    """

    rgb: torch.Tensor
    depth: torch.Tensor
    modalities: str = "rgbd"
    rgb_range: tuple[float, float] = (0.0, 1.0)
    depth_range: tuple[float, float] = (0.0, 1.0)
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_choice("modalities", self.modalities, MODALITIES)
        if self.rgb.ndim != 3 or self.rgb.shape[0] != 3:
            raise ConfigError(f"rgb patch must be 3×P×P, got {tuple(self.rgb.shape)}")
        if self.depth.ndim != 3 or self.depth.shape[0] != 1:
            raise ConfigError(f"depth patch must be 1×P×P, got {tuple(self.depth.shape)}")
        if self.rgb.shape[1:] != self.depth.shape[1:] or self.rgb.shape[1] != self.rgb.shape[2]:
            raise ConfigError(
                f"rgb {tuple(self.rgb.shape)} and depth {tuple(self.depth.shape)} patches must be square and the same size"
            )
        self.rgb_range = (float(self.rgb_range[0]), float(self.rgb_range[1]))
        self.depth_range = (float(self.depth_range[0]), float(self.depth_range[1]))

    @property
    def size(self) -> int:
        """The side P of the patch."""
        return int(self.rgb.shape[-1])

    def as_input(self, in_channels: int, modalities: str | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """The patch in the network's channel layout: ``(patch C×P×P, channel_mask (C,) bool)``.

        Channels of a modality that is not pasted hold zeros and are False in ``channel_mask``. Differentiable
        with respect to ``rgb`` and ``depth``.
        """
        mods = self.modalities if modalities is None else modalities
        use_d, use_rgb = modalities_for(in_channels, mods)
        d_ch, rgb_ch = modality_channels(in_channels)
        parts: list[torch.Tensor] = []
        flags: list[bool] = []
        if in_channels == 4:
            parts, flags = [self.depth, self.rgb], [use_d] + [use_rgb] * 3
        elif in_channels == 1:
            parts, flags = [self.depth], [use_d]
        else:
            parts, flags = [self.rgb], [use_rgb] * 3
        assert len(flags) == len(d_ch) + len(rgb_ch)
        patch = torch.cat(parts, dim=0)
        return patch, torch.tensor(flags, dtype=torch.bool, device=patch.device)

    def trained(self) -> list[torch.Tensor]:
        """The tensors that ``modalities`` pastes (and training optimises): [rgb], [depth] or [rgb, depth]."""
        out = []
        if self.modalities in ("rgbd", "rgb"):
            out.append(self.rgb)
        if self.modalities in ("rgbd", "depth"):
            out.append(self.depth)
        return out

    @torch.no_grad()
    def clamp_(self) -> "PatchPair":
        """Clip both patches in place to their value ranges (the patches only, never the image)."""
        self.rgb.clamp_(*self.rgb_range)
        self.depth.clamp_(*self.depth_range)
        return self

    def detach(self) -> "PatchPair":
        """A copy with detached, contiguous tensors (same ranges, modalities and meta)."""
        return PatchPair(
            self.rgb.detach().clone().contiguous(),
            self.depth.detach().clone().contiguous(),
            self.modalities,
            self.rgb_range,
            self.depth_range,
            dict(self.meta),
        )

    def to(self, device: torch.device | str) -> "PatchPair":
        return PatchPair(
            self.rgb.to(device), self.depth.to(device), self.modalities, self.rgb_range, self.depth_range, self.meta
        )

    def validate(self, source: str = "patch") -> "PatchPair":
        """Raise :class:`DataError` naming ``source`` if a value is non-finite or outside its range."""
        for name, t, (lo, hi) in (("rgb", self.rgb, self.rgb_range), ("depth", self.depth, self.depth_range)):
            if not torch.isfinite(t).all():
                raise DataError(f"{source}: the {name} patch contains NaN or inf values")
            tmin, tmax = float(t.min()), float(t.max())
            if tmin < lo - 1e-6 or tmax > hi + 1e-6:
                raise DataError(
                    f"{source}: the {name} patch has values in [{tmin:.4g}, {tmax:.4g}], outside its valid range "
                    f"[{lo:g}, {hi:g}]; patches must be clipped to their range (re-train or clip it)"
                )
        return self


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


def sha256_file(path: str | os.PathLike[str], chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file (the network identity recorded in a patch sidecar)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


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
