"""The small trainable hand segmenter: the network, the data folder reader, a tiny training run + ONNX export."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest
import torch
from PIL import Image

from maqp.errors import ConfigError, DataError
from maqp.safety.segmentation.train import (
    SegTrainConfig,
    TinyHandUNet,
    evaluate_masks,
    load_folder,
    train_segmenter,
)

HAS_ORT = importlib.util.find_spec("onnxruntime") is not None and importlib.util.find_spec("onnx") is not None


def test_network_shapes_and_range():
    net = TinyHandUNet(width=4).eval()
    with torch.no_grad():
        p = net(torch.rand(2, 3, 32, 48))
    assert p.shape == (2, 1, 32, 48)
    assert float(p.min()) >= 0.0 and float(p.max()) <= 1.0
    with pytest.raises(ConfigError):
        TinyHandUNet(width=2)


def test_config_checks():
    with pytest.raises(ConfigError, match="multiples of 8"):
        SegTrainConfig(input_size=(30, 40))
    with pytest.raises(ConfigError, match="no data"):
        SegTrainConfig(synthetic_scenes=0)


def _folder(tmp_path, n=3):
    (tmp_path / "images").mkdir(parents=True)
    (tmp_path / "masks").mkdir(parents=True)
    rng = np.random.default_rng(0)
    for i in range(n):
        rgb = rng.integers(0, 80, (40, 64, 3), dtype=np.uint8)
        m = np.zeros((40, 64), np.uint8)
        m[10:30, 20 + i:40 + i] = 255
        rgb[m > 0] = (200, 140, 110)
        Image.fromarray(rgb).save(tmp_path / "images" / f"{i:02d}.png")
        Image.fromarray(m).save(tmp_path / "masks" / f"{i:02d}.png")
    return tmp_path


def test_load_folder(tmp_path):
    root = _folder(tmp_path)
    pairs = load_folder(root)
    assert [p[0] for p in pairs] == ["00", "01", "02"] and pairs[0][2].dtype == bool
    assert [p[0] for p in load_folder(root, ["01"])] == ["01"]
    with pytest.raises(DataError, match="no image/mask"):
        load_folder(root, ["99"])
    with pytest.raises(DataError, match="images/ and masks/"):
        load_folder(root / "images")


def test_evaluate_masks():
    a = np.zeros((4, 4), bool)
    a[:2] = True
    r = evaluate_masks([a, np.zeros_like(a)], [a, np.zeros_like(a)])
    assert r["mean_iou"] == 1.0 and r["mean_recall"] == 1.0 and r["n"] == 2


@pytest.mark.slow
def test_tiny_training_run_writes_weights_onnx_and_card(tmp_path):
    root = _folder(tmp_path / "data")
    out = tmp_path / "out"
    cfg = SegTrainConfig(input_size=(32, 48), width=4, synthetic_scenes=0, folder=str(root), folder_repeat=2,
                         epochs=2, batch_size=4, threads=1)
    meta = train_segmenter(cfg, out)
    for name in ("model.safetensors", "model.json", "MODEL_CARD.md"):
        assert (out / name).is_file(), name
    # the ONNX export needs the onnx package (the `onnx` extra); without it training still writes the rest
    assert (out / "model.onnx").is_file() == (importlib.util.find_spec("onnx") is not None)
    side = json.loads((out / "model.json").read_text())
    assert side["architecture"] == "TinyHandUNet" and len(side["history"]) == 2
    assert meta["n_train_samples"] == 6
    assert "TinyHandUNet" in (out / "MODEL_CARD.md").read_text()
    if HAS_ORT:
        from maqp.safety.segmentation import create_segmenter

        seg = create_segmenter("onnx", model_path=str(out / "model.onnx"))
        assert seg.input_size == (32, 48)
        m = seg.segment(np.zeros((60, 90, 3), np.uint8))
        assert m.shape == (60, 90) and m.dtype == bool
        # the ONNX file computes what the torch network computes
        from maqp.weights.io import load_weights

        sd, _ = load_weights(out / "model.safetensors")
        net = TinyHandUNet(width=4)
        net.load_state_dict(sd)
        net.eval()
        x = np.random.default_rng(1).random((1, 3, 32, 48), dtype=np.float32)
        import onnxruntime as ort

        sess = ort.InferenceSession(str(out / "model.onnx"), providers=["CPUExecutionProvider"])
        got = sess.run(None, {"image": x})[0]
        with torch.no_grad():
            want = net(torch.from_numpy(x)).numpy()
        assert np.abs(got - want).max() < 1e-4


def test_cli_segmenter_train(tmp_path):
    from typer.testing import CliRunner

    from maqp.cli.main import build_app

    root = _folder(tmp_path / "data", n=4)
    res = CliRunner().invoke(build_app(), ["segmenter", "train", "--out", str(tmp_path / "o"), "--synthetic", "0",
                                           "--folder", str(root), "--folder-split", "train", "--epochs", "1",
                                           "--input-size", "32,48", "--width", "4", "--threads", "1"])
    assert res.exit_code == 0, res.output
    side = json.loads((tmp_path / "o" / "model.json").read_text())
    assert len(side["config"]["folder_stems"]) == 2  # half of the 4 photos
