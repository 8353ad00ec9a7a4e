"""MediaPipe Hands landmarks -> filled hand-and-wrist mask (optional extra ``maqp[mediapipe]``).

``mediapipe==0.10.21`` ships its palm-detection and landmark models inside the wheel, so it works offline. It needs
``numpy<2`` and ``protobuf<5``, which is why it is an extra (install it in its own virtual environment if the rest
of your environment uses numpy 2). mediapipe is imported only when a :class:`MediapipeSegmenter` is created.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from maqp.safety.segmentation.base import (
    HandSegmenter,
    SegmentationConfigError,
    SegmentationDependencyError,
    SegmentationPostprocess,
)
from maqp.safety.segmentation.landmarks import NUM_LANDMARKS, HandShapeConfig, landmarks_to_mask

__all__ = ["MediapipeSegmenter", "MEDIAPIPE_INSTALL_HINT", "import_mediapipe_hands"]

MEDIAPIPE_INSTALL_HINT = (
    "pip install 'maqp[mediapipe]' (mediapipe==0.10.21; it needs numpy<2 and protobuf<5, so use a separate "
    "virtual environment if yours has numpy 2)")


def import_mediapipe_hands() -> Any:
    """Import ``mediapipe.solutions.hands``; raises SegmentationDependencyError saying what to install."""
    try:
        import mediapipe as mp  # noqa: PLC0415  (optional dependency, imported lazily)
    except Exception as e:  # ImportError, or a binary/protobuf mismatch raising something else at import
        raise SegmentationDependencyError(
            f"the 'mediapipe' segmenter needs mediapipe, which could not be imported ({type(e).__name__}: {e}); "
            f"{MEDIAPIPE_INSTALL_HINT}") from e
    solutions = getattr(mp, "solutions", None)
    hands = getattr(solutions, "hands", None) if solutions is not None else None
    if hands is None:
        raise SegmentationDependencyError(
            f"mediapipe {getattr(mp, '__version__', '?')} has no mp.solutions.hands (removed in newer releases); "
            f"{MEDIAPIPE_INSTALL_HINT}")
    return hands


class MediapipeSegmenter(HandSegmenter):
    """Hands from ``mp.solutions.hands.Hands(static_image_mode=True)``, each drawn as a filled region.

    Args:
        max_num_hands: hands to detect per frame.
        min_detection_confidence: palm-detector threshold of MediaPipe.
        model_complexity: 0 (lite) or 1 (full) landmark model.
        static_image_mode: True runs detection on every frame (no tracking state between frames).
        shape: geometry of the filled region (:class:`HandShapeConfig`).
        postprocess: shared post-processing.
    Not thread-safe (one MediaPipe graph per instance). Call :meth:`close` (or use ``with``) to free the graph.
    """

    name = "mediapipe"

    def __init__(
        self,
        max_num_hands: int = 2,
        min_detection_confidence: float = 0.5,
        model_complexity: int = 1,
        static_image_mode: bool = True,
        shape: HandShapeConfig | None = None,
        postprocess: SegmentationPostprocess | None = None,
    ) -> None:
        super().__init__(postprocess)
        if max_num_hands < 1 or not (0.0 <= min_detection_confidence <= 1.0) or model_complexity not in (0, 1):
            raise SegmentationConfigError(
                "mediapipe: max_num_hands >= 1, min_detection_confidence in [0, 1], model_complexity 0 or 1")
        self.shape = shape if shape is not None else HandShapeConfig()
        from maqp.quietlog import native_stderr_quiet

        hands_mod = import_mediapipe_hands()
        with native_stderr_quiet():  # TF-Lite / absl / glog lines at graph creation (shown with maqp -v)
            self._hands: Any = hands_mod.Hands(
                static_image_mode=static_image_mode,
                max_num_hands=int(max_num_hands),
                model_complexity=int(model_complexity),
                min_detection_confidence=float(min_detection_confidence),
            )
        self._runs = 0

    def detect_landmarks(self, rgb: np.ndarray) -> np.ndarray:
        """Landmarks of the detected hands: ``(K, 21, 2)`` float64 pixel positions in (row, col) order."""
        return self.detect(rgb)[0]

    def detect(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(landmarks (K, 21, 2) float64 (row, col) pixels, scores (K,) float64)``: MediaPipe's handedness score
        of each hand (its confidence that the detection is a hand), 1.0 where it reports none."""
        if self._hands is None:
            raise SegmentationConfigError("mediapipe: segmenter was closed")
        H, W = rgb.shape[:2]
        if self._runs < 2:  # the first runs log from the graph's threads too (shown with maqp -v)
            from maqp.quietlog import native_stderr_quiet

            with native_stderr_quiet():
                result = self._hands.process(np.ascontiguousarray(rgb))
        else:
            result = self._hands.process(np.ascontiguousarray(rgb))
        self._runs += 1
        found = getattr(result, "multi_hand_landmarks", None) or []
        handed = getattr(result, "multi_handedness", None) or []
        out = np.zeros((len(found), NUM_LANDMARKS, 2), dtype=np.float64)
        scores = np.ones(len(found), dtype=np.float64)
        for k, hand in enumerate(found):
            xy = np.array([(p.x, p.y) for p in hand.landmark], dtype=np.float64)  # normalised (x=col, y=row)
            out[k, :, 0] = xy[:, 1] * H
            out[k, :, 1] = xy[:, 0] * W
            try:
                scores[k] = float(handed[k].classification[0].score)
            except (IndexError, AttributeError):
                pass
        return out, scores

    def _predict(self, rgb: np.ndarray, depth: np.ndarray | None, key: str | int | None) -> np.ndarray:
        return landmarks_to_mask(self.detect_landmarks(rgb), rgb.shape[:2], self.shape)

    def close(self) -> None:
        hands, self._hands = getattr(self, "_hands", None), None
        if hands is not None:
            hands.close()

    def __del__(self) -> None:  # best effort; close() is the documented way
        try:
            self.close()
        except Exception:
            pass
