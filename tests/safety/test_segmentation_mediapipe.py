"""The ``mediapipe`` backend (optional extra). Skipped where mediapipe is not importable — always in the main
environment, whose numpy 2 is incompatible with mediapipe 0.10.21. Run it in an environment with
``pip install 'maqp[mediapipe]'``, e.g. ``.venv-mediapipe/bin/python -m pytest tests/safety``."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from maqp.safety.segmentation import SegmentationError, create_segmenter, mask_iou

pytest.importorskip(
    "mediapipe", reason="mediapipe not importable: pip install 'maqp[mediapipe]' (mediapipe==0.10.21 needs numpy<2, "
    "so it lives in its own environment)")


@pytest.fixture(scope="module")
def segmenter():
    seg = create_segmenter("mediapipe")
    yield seg
    seg.close()


def test_blank_frame_has_no_hand(segmenter):
    rgb = np.full((240, 320, 3), 127, dtype=np.uint8)
    assert segmenter.detect_landmarks(rgb).shape == (0, 21, 2)
    mask = segmenter.segment(rgb)
    assert mask.shape == (240, 320) and mask.dtype == np.bool_ and not mask.any()


def test_closed_segmenter_fails_closed():
    seg = create_segmenter("mediapipe")
    seg.close()
    seg.close()  # idempotent
    with pytest.raises(SegmentationError, match="closed"):
        seg.segment(np.zeros((64, 64, 3), dtype=np.uint8))


@pytest.mark.realdata
def test_mediapipe_on_real_hand_photos(shared, segmenter):
    root = shared / "data" / "hands"
    ious = []
    for img in sorted((root / "images").glob("*.jpg")):
        with Image.open(img) as im:
            rgb = np.ascontiguousarray(np.asarray(im.convert("RGB")))
        with Image.open(root / "masks" / f"{img.stem}.png") as mm:
            gt = np.asarray(mm) > 0
        lm = segmenter.detect_landmarks(rgb)
        assert lm.ndim == 3 and lm.shape[0] <= 2 and lm.shape[1:] == (21, 2)
        ious.append(mask_iou(segmenter.segment(rgb), gt))
    assert len(ious) == 20
    # Measured (results/segmentation/results.json): mean IoU 0.470 with the defaults (max_num_hands=2). Most
    # misses are close-up hands cut by the frame edge, which the palm detector does not find. Floor = measured
    # minus a margin.
    assert np.mean(ious) > 0.42
