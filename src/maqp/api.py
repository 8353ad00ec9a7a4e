"""The public Python API: :class:`SafeGrasper`, one object from an RGBD frame to a safe grasp.

>>> from maqp import SafeGrasper
>>> g = SafeGrasper.from_zoo("grconvnet_synth_rgbd_ch16")      # bundled network + its bundled patch
>>> g.network.arch, g.pipeline.size, g.config.protection, g.patch.modalities
('grconvnet', 224, 'maqp', 'rgbd')

``g(rgb, depth, intrinsics)`` runs :class:`maqp.safety.pipeline.SafeGraspPipeline` (segment the hand → crop →
patch through the hand + GLMBS → zero the hand → post-process → depth check → 3-D point) and returns its
:class:`~maqp.safety.pipeline.SafeGraspResult`: ``status`` (``'ok'`` only with a grasp: fail closed), ``grasp``
(:class:`~maqp.safety.pipeline.Grasp3D`: frame pixel ``row``/``col``, ``angle``, ``width_px``, camera-frame
``point_m``), the maps ``q_clean`` / ``q_protected`` / ``hand_mask`` and per-stage ``timings``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from maqp.errors import ConfigError
from maqp.loading import LoadedNetwork, load_network, load_patch

if TYPE_CHECKING:  # pragma: no cover
    import numpy as np

    from maqp.data.camera import Intrinsics
    from maqp.patch import PatchPair
    from maqp.safety.pipeline import SafeGraspConfig, SafeGraspResult

__all__ = ["SafeGrasper", "create_segmenter", "DEFAULT_ZOO_MODEL"]

#: the zoo model of ``SafeGrasper.from_zoo()`` without a name (the demo's default network)
DEFAULT_ZOO_MODEL = "grconvnet_synth_rgbd_ch16"


def create_segmenter(name: str = "default", **kwargs: Any) -> Any:
    """A hand segmenter by name (:func:`maqp.safety.segmentation.create_segmenter`): ``classical`` (skin colour +
    depth foreground, no extra dependency), ``default`` (:data:`maqp.safety.segmentation.registry.DEFAULT_SEGMENTER`),
    ``mediapipe``, ``onnx`` (``model_path=``), ``mask`` (``array=``, ``fn=`` or ``folder=``) or ``none``. Its
    ``segment(rgb, depth)`` returns a bool H×W hand mask.

    >>> import numpy as np
    >>> seg = create_segmenter("mask", array=np.eye(4, dtype=bool))
    >>> int(seg.segment(np.zeros((4, 4, 3), np.uint8)).sum())
    4
    """
    from maqp.safety.segmentation import create_segmenter as _create

    return _create(name, **kwargs)


class SafeGrasper:
    """Safe grasp detection on RGBD frames: a grasp network, its adversarial patch pair and a hand segmenter.

    Args:
        weights: the network: ``'zoo:NAME'`` (:mod:`maqp.zoo`) or a ``.safetensors`` file with its sidecar.
        patch: the patch pair trained for those weights (a ``maqp patch train`` folder or ``.safetensors`` file);
            None takes a zoo model's bundled patch. Not used with ``config.protection`` ``'zero'`` / ``'none'``.
        segmenter: a segmenter name (:func:`create_segmenter`), a segmenter object (``segment(rgb, depth)``), a
            callable ``(rgb, depth) -> bool H×W``, or None (then pass ``hand_mask=`` on every call).
        config: :class:`maqp.SafeGraspConfig` (the paper's defaults).
        arch: override the architecture recorded in the weights' sidecar.
        device: where the network runs (``'cpu'``, ``'cuda'``).
        allow_other_network: accept a patch trained on other weights (a transfer experiment).

    Raises ConfigError / WeightsError naming the argument when the weights, the patch or the segmenter cannot be
    used, and when the patch does not fit the weights (input size, channels, or trained on other weights).

    >>> import numpy as np
    >>> from maqp.data.camera import Intrinsics
    >>> g = SafeGrasper.from_zoo("ggcnn2_synth_rgbd", segmenter=None)
    >>> rgb, depth = np.full((300, 300, 3), 128, np.uint8), np.full((300, 300), 0.5, np.float32)
    >>> hand = np.zeros((300, 300), bool); hand[:, :40] = True       # a hand along the left border
    >>> r = g(rgb, depth, Intrinsics(300.0, 300.0, 150.0, 150.0, 300, 300), hand_mask=hand)
    >>> r.status in ("ok", "no_grasp") and (r.grasp is None or not hand[r.grasp.row, r.grasp.col])
    True
    """

    def __init__(self, weights: str | os.PathLike[str], patch: str | os.PathLike[str] | PatchPair | None = None,
                 segmenter: Any = "default", config: SafeGraspConfig | None = None, *, arch: str | None = None,
                 device: str = "cpu", allow_other_network: bool = False) -> None:
        from maqp.patch import PatchPair
        from maqp.safety.ground_truth import GroundTruthMask
        from maqp.safety.pipeline import SafeGraspConfig, SafeGraspPipeline

        cfg = config if config is not None else SafeGraspConfig()
        if not isinstance(cfg, SafeGraspConfig):
            raise ConfigError(f"SafeGrasper: config must be a SafeGraspConfig, got {type(cfg).__name__}")
        self.config = cfg
        self.network: LoadedNetwork = load_network(weights, arch=arch, what="weights")
        self.patch: PatchPair | None = None
        self.patch_path: Path | None = None
        if cfg.protection in ("maqp", "patch"):
            if patch is None:
                patch = self.network.zoo_patch()
                if patch is None:
                    raise ConfigError(f"SafeGrasper: protection={cfg.protection!r} needs patch= (a patch pair trained "
                                      f"for {self.network.spec} with 'maqp patch train'); only zoo models have a "
                                      "bundled one. Use SafeGraspConfig(protection='zero') for hand zeroing alone")
            if isinstance(patch, PatchPair):
                from maqp.loading import check_patch_fits

                check_patch_fits(patch, self.network, input_size=cfg.input_size,
                                 allow_other_network=allow_other_network, source="patch")
                self.patch = patch
            else:
                self.patch_path = Path(patch)
                self.patch = load_patch(patch, self.network, input_size=cfg.input_size,
                                        allow_other_network=allow_other_network, source=f"patch {patch}")
        self._given = GroundTruthMask(what="hand_mask")  # a mask passed to __call__ wins over the segmenter
        if isinstance(segmenter, str):
            segmenter = create_segmenter(segmenter)
        self.segmenter = segmenter
        self.pipeline = SafeGraspPipeline(self.network.model, self._segment, self.patch, cfg, device=device)

    @classmethod
    def from_zoo(cls, name: str = DEFAULT_ZOO_MODEL, **kwargs: Any) -> SafeGrasper:
        """The zoo network ``name`` (``maqp zoo list``) with its bundled patch; ``kwargs`` as for the constructor.

        >>> SafeGrasper.from_zoo("ggcnn2_synth_rgbd").network.input_size
        300
        """
        return cls(weights=f"zoo:{name}", **kwargs)

    def _segment(self, rgb: np.ndarray, depth: np.ndarray) -> Any:
        if self._given.mask is not None:
            return self._given.segmenter.segment(rgb, depth)
        seg = self.segmenter
        if seg is None:
            from maqp.safety.segmentation import SegmentationError

            raise SegmentationError("SafeGrasper: no segmenter: pass hand_mask= with the frame (or segmenter=)")
        return seg.segment(rgb, depth) if hasattr(seg, "segment") else seg(rgb, depth)

    def __call__(self, rgb: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics | None = None, *,
                 hand_mask: np.ndarray | None = None) -> SafeGraspResult:
        """The safe grasp of one frame: ``rgb`` uint8 H×W×3, ``depth`` float32 H×W metres (0 = no reading),
        ``intrinsics`` of that H×W image (None: no 3-D point). ``hand_mask`` (bool H×W): a known hand mask used
        instead of the segmenter for this frame. Never raises for a bad frame: see the result's ``status``."""
        self._given.mask = hand_mask
        try:
            return self.pipeline(rgb, depth, intrinsics)
        finally:
            self._given.mask = None

    def __repr__(self) -> str:
        seg = "hand_mask" if self.segmenter is None else type(self.segmenter).__name__
        return (f"SafeGrasper({self.network.spec}, {self.network.arch} {self.pipeline.size} px "
                f"{self.network.modalities}, protection={self.config.protection!r}, segmenter={seg})")
