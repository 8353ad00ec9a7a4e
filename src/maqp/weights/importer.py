"""Foreign torch checkpoint → maqp safetensors + sidecar, without executing anything from the checkpoint."""

from __future__ import annotations

import os
import warnings
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import torch

from maqp.errors import ConfigError, WeightsError
from maqp.weights.checkpoint import inspect_checkpoint
from maqp.weights.io import (
    SIDECAR_FORMAT,
    SIDECAR_RULES,
    check_output,
    infer_architecture,
    infer_channels,
    save_weights,
    sha256_file,
    strip_prefix,
)
from maqp.weights.limits import DEFAULT_LIMITS, ImportLimits, format_size, one_line

__all__ = ["import_checkpoint"]


def _load_non_strict(model: torch.nn.Module, sd: dict[str, torch.Tensor], source: str) -> dict[str, list[str]]:
    target = model.state_dict()
    bad = [
        f"{k}: file {tuple(v.shape)} vs model {tuple(target[k].shape)}"
        for k, v in sd.items()
        if k in target and tuple(v.shape) != tuple(target[k].shape)
    ]
    if bad:
        raise WeightsError(f"weights from {source}: shape-mismatched keys (even with strict=False):\n    " +
                           "\n    ".join(bad[:12]))
    result = model.load_state_dict(sd, strict=False)
    report = {"missing_keys": list(result.missing_keys), "unexpected_keys": list(result.unexpected_keys)}
    if report["missing_keys"] or report["unexpected_keys"]:
        warnings.warn(
            f"{source}: loaded with strict=False: {len(report['missing_keys'])} missing keys keep their "
            f"initialisation, {len(report['unexpected_keys'])} unexpected keys were dropped (listed in the sidecar)",
            UserWarning,
            stacklevel=3,
        )
    return report


def _check_network_size(name: str, in_ch: Any, cs: Any, dropout: bool, prob: float, source: str,
                         limits: ImportLimits) -> None:
    """Refuse channel counts out of range, or a network that would need more than ``limits.max_bytes``, before
    building it: the counts come from the weight shapes, and a zero-size tensor of shape (10**6, 1, 0, 0) costs
    nothing to read but would make ``create_model`` allocate terabytes."""
    from maqp.models import create_model

    for key, v in (("in_channels", in_ch), ("channel_size", cs)):
        ok, what = SIDECAR_RULES[key]
        if not ok(v):
            raise WeightsError(f"{source}: {key} {one_line(repr(v), 40)} (given, or read off the weight shapes) must "
                               f"be {what}; refused")
    with torch.device("meta"):  # shapes only: no memory
        probe = create_model(name, in_channels=int(in_ch), channel_size=int(cs), dropout=bool(dropout),
                             prob=float(prob))
    need = sum(t.numel() * t.element_size() for t in probe.state_dict().values())
    if need > limits.max_bytes:
        raise WeightsError(f"{source}: the {name} network it describes (in_channels={in_ch}, channel_size={cs}) "
                           f"needs {format_size(need)}; refused (limit ImportLimits.max_bytes="
                           f"{format_size(limits.max_bytes)})")


def import_checkpoint(
    src: str | os.PathLike[str],
    arch: str | None,
    out: str | os.PathLike[str],
    in_channels: int | None = None,
    channel_size: int | None = None,
    strict: bool = True,
    *,
    dropout: bool | None = None,
    prob: float | None = None,
    command: str | None = None,
    overwrite: bool = False,
    limits: ImportLimits | None = None,
) -> Path:
    """Convert the torch checkpoint ``src`` for network ``arch`` into ``out`` (``.safetensors``) + sidecar.

    ``src`` is read with ``read_checkpoint`` (legacy or zip format; a state dict, a checkpoint dict or a whole
    pickled module; no pickled code runs). A 'module.' key prefix is stripped. ``arch`` None or 'auto' is
    inferred from the keys; ``in_channels`` / ``channel_size`` default to the weight shapes and ``dropout`` /
    ``prob`` to what a whole-module checkpoint records. The weights are loaded into ``create_model(arch, …)`` with
    ``load_state_dict_checked`` (a wrong arch raises WeightsError listing the mismatched keys); ``strict=False``
    allows missing / unexpected keys (listed in the sidecar, with a warning) but never a shape mismatch.
    The model's state dict is written with ``save_weights``; the sidecar records arch, channels, input size,
    preprocessing, width_scale_train and the provenance (source path and SHA-256, creation time, ``command``).
    ``limits`` bounds what reading ``src`` may cost (``maqp.weights.limits.ImportLimits``; default 4 GiB in all).
    An existing ``out`` (or its sidecar) is refused with ConfigError unless ``overwrite``; the pair is written
    atomically (``save_weights``), so a failed or killed import leaves neither a partial file nor temporary debris.
    Returns the output path.
    """
    from maqp.models import create_model, get_model_class, get_model_config, load_state_dict_checked

    src_p, out_p = Path(src), Path(out)
    if out_p.suffix != ".safetensors":
        raise ConfigError(f"import: --out {one_line(out_p)} must end in .safetensors")
    try:
        same = out_p.resolve() == src_p.resolve()
    except (OSError, RuntimeError) as e:
        raise ConfigError(f"import: --out {one_line(out_p)} is not a usable path ({one_line(e, 120)})") from None
    if same:
        raise ConfigError(f"import: --out {one_line(out_p)} would overwrite the source checkpoint")
    check_output(out_p, overwrite=overwrite, what="import")  # before reading: fail fast, write nothing
    ck = inspect_checkpoint(src_p, limits=limits)
    sd = strip_prefix(ck.state_dict)
    name = arch
    if name is None or name == "auto":
        name = infer_architecture(sd)["arch"]
    shapes = infer_channels(name, sd)
    cfg = get_model_config(name)  # ConfigError for an unknown name
    in_ch = in_channels if in_channels is not None else shapes.get("in_channels", cfg.in_channels)
    cs = channel_size if channel_size is not None else shapes.get("channel_size", cfg.channel_size)
    if dropout is None:  # what a whole-module pickle records; kept only where our class applies dropout
        dropout = bool(ck.module_attributes.get("dropout", False)) and getattr(get_model_class(name), "uses_dropout",
                                                                              True)
    if prob is None:
        prob = float(ck.dropout_p) if (dropout and ck.dropout_p is not None) else 0.0
    _check_network_size(name, in_ch, cs, bool(dropout), float(prob), str(src_p), limits or DEFAULT_LIMITS)
    model = create_model(name, in_channels=int(in_ch), channel_size=int(cs), dropout=bool(dropout), prob=float(prob))
    report: dict[str, list[str]] = {}
    if strict:
        load_state_dict_checked(model, sd, source=str(src_p))
    else:
        report = _load_non_strict(model, sd, str(src_p))
    mcfg = getattr(model, "config", cfg)
    provenance: dict[str, Any] = {
        "source": str(src_p.resolve()),
        "sha256": sha256_file(src_p),
        "created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "command": command
        or f"maqp.weights.import_checkpoint({str(src_p)!r}, arch={name!r}, out={str(out_p)!r}, "
        f"in_channels={in_channels!r}, channel_size={channel_size!r}, strict={strict!r})",
        "source_format": ck.format,
        "source_container": ck.container or None,
        "source_class": ck.module_class,
    }
    if report:
        provenance.update(report)
    meta: dict[str, Any] = {
        "format": SIDECAR_FORMAT,
        "arch": name,
        "in_channels": int(mcfg.in_channels),
        "channel_size": int(mcfg.channel_size),
        "input_size": int(mcfg.input_size),
        "preprocessing": dict(mcfg.preprocessing),
        "width_scale_train": float(mcfg.width_scale_train),
        "dropout": bool(dropout),
        "prob": float(prob),
        "provenance": provenance,
    }
    save_weights(out_p, model.state_dict(), meta, overwrite=overwrite)
    return out_p
