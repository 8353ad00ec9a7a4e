"""The identity of a network file: which weights a patch was trained on, independent of how they were stored.

>>> import torch
>>> from maqp.weights.identity import tensor_digest
>>> tensor_digest({"w": torch.zeros(2)}) == tensor_digest({"w": torch.zeros(2, dtype=torch.float16)})
True
"""

from __future__ import annotations

import hashlib
import os
from typing import Any

__all__ = ["tensor_digest", "weights_identity"]


def tensor_digest(state_dict: dict[str, Any]) -> str:
    """SHA-256 over a state dict's tensors as float32 (names sorted; name, shape and the little-endian bytes of each
    tensor). Independent of the file it came from: re-saving the same tensors (e.g. ``export_zoo_weights``, which
    rewrites the sidecar) keeps it; storing them in float16 changes it (then ``trained_sha256`` links the files)."""
    import torch

    h = hashlib.sha256()
    for k in sorted(state_dict):
        v = state_dict[k]
        if not isinstance(v, torch.Tensor):
            continue
        t = v.detach().cpu()
        t = t.float() if t.is_floating_point() else t
        h.update(k.encode())
        h.update(str(tuple(t.shape)).encode() + str(t.dtype).encode())
        h.update(t.contiguous().numpy().tobytes())
    return h.hexdigest()


def weights_identity(path: str | os.PathLike[str], model: Any) -> dict[str, Any]:
    """The identity of a network file: ``weights_sha256`` (the file's SHA-256), ``trained_sha256`` (the SHA-256
    of the training run's file this one was exported from, from the sidecar's ``provenance``; None if absent)
    and ``weights_tensor_sha256`` (:func:`tensor_digest` of the loaded model's state dict)."""
    from maqp.weights.io import read_sidecar, sha256_file

    try:
        meta = read_sidecar(path)
    except Exception:  # noqa: BLE001 - an unreadable sidecar only loses the provenance link; load_model checked it
        meta = {}
    prov = meta.get("provenance") if isinstance(meta, dict) else None
    trained = prov.get("trained_sha256") if isinstance(prov, dict) else None
    return {"weights_sha256": sha256_file(path), "trained_sha256": trained if isinstance(trained, str) else None,
            "weights_tensor_sha256": tensor_digest(model.state_dict())}
