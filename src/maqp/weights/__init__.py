"""maqp.weights: safetensors + JSON sidecar I/O, and safe import of foreign torch checkpoints.

>>> from maqp.weights import import_checkpoint, load_model
>>> import_checkpoint("epoch_30_iou_0.97", "grconvnet", "grconvnet3.safetensors")   # nothing in the pickle runs
>>> net = load_model("grconvnet3.safetensors")                                      # arch from the sidecar

``read_checkpoint`` reads legacy (pre-1.6) and zip torch files — state dicts, checkpoint dicts or whole pickled
modules — with a restricted unpickler; any global outside its allow-list raises ``UnsafePickleError``. Reading is
bounded by ``ImportLimits`` (``maqp.weights.limits``: 4 GiB in all by default, compression ratio, unpickling
opcodes and time); a file over a bound is refused with one ``WeightsError`` line.
"""

from maqp.weights.checkpoint import CONTAINER_KEYS, CheckpointContents, inspect_checkpoint, read_checkpoint
from maqp.weights.importer import import_checkpoint
from maqp.weights.limits import DEFAULT_LIMITS, ImportLimits
from maqp.weights.io import (
    SIDECAR_FORMAT,
    count_parameters,
    infer_architecture,
    infer_channels,
    load_model,
    load_weights,
    read_sidecar,
    save_weights,
    sha256_file,
    sidecar_path,
    strip_prefix,
    validate_sidecar,
)

__all__ = [
    "SIDECAR_FORMAT",
    "CONTAINER_KEYS",
    "CheckpointContents",
    "DEFAULT_LIMITS",
    "ImportLimits",
    "count_parameters",
    "import_checkpoint",
    "infer_architecture",
    "infer_channels",
    "inspect_checkpoint",
    "load_model",
    "load_weights",
    "read_checkpoint",
    "read_sidecar",
    "save_weights",
    "sha256_file",
    "sidecar_path",
    "strip_prefix",
    "validate_sidecar",
]
