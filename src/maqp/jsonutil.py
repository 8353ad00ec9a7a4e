"""Turn result dictionaries (numpy scalars and arrays, paths, non-finite floats) into strict JSON values."""

from __future__ import annotations

import math
from pathlib import PurePath
from typing import Any, Literal

__all__ = ["to_jsonable"]


def to_jsonable(v: Any, nonfinite: Literal["null", "string"] = "null") -> Any:
    """Recursively convert ``v`` for :func:`json.dumps` (strict JSON, no ``NaN``/``Infinity`` tokens).

    dict keys become ``str``; tuples and numpy arrays become lists; numpy scalars Python scalars; paths strings.
    Non-finite floats become ``None`` (``nonfinite='null'``), or for ``'string'`` ±inf become ``"inf"``/``"-inf"``
    (NaN still ``None``) so that "unbounded" stays distinguishable from "missing". Anything else is returned as is.
    """
    import numpy as np

    if nonfinite not in ("null", "string"):
        raise ValueError(f"nonfinite must be 'null' or 'string', got {nonfinite!r}")
    if isinstance(v, dict):
        return {str(k): to_jsonable(x, nonfinite) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [to_jsonable(x, nonfinite) for x in v]
    if isinstance(v, np.ndarray):
        return to_jsonable(v.tolist(), nonfinite)
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, PurePath):
        return str(v)
    if isinstance(v, float) and not math.isfinite(v):
        if nonfinite == "string" and not math.isnan(v):
            return "inf" if v > 0 else "-inf"
        return None
    return v
