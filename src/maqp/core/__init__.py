"""maqp.core — primitives below both :mod:`maqp.patch` and :mod:`maqp.adapt` (the patch pair, its channel layout,
the tensor operations both use), so that the layers import one way: core → patch → adapt."""

from maqp.core.ops import insert_patch_through_mask, minmax_normalise
from maqp.core.patchpair import MODALITIES, PatchPair, check_choice, modalities_for, modality_channels

__all__ = ["PatchPair", "MODALITIES", "check_choice", "modality_channels", "modalities_for", "minmax_normalise",
           "insert_patch_through_mask"]
