"""A small trainable hand-segmentation network (``maqp segmenter train``), exportable to ONNX for the ``onnx`` backend.

:class:`TinyHandUNet`: a three-level U-Net (about 120 k parameters at ``width=16``) mapping an RGB image in
``[0, 1]`` (NCHW float32; the normalisation is inside the network) to the hand probability (sigmoid inside the
network), so the exported ONNX file runs with the ``onnx`` backend's defaults::

    create_segmenter("onnx", model_path="runs/seg/model.onnx")   # input size fixed by the export

Training data (:func:`build_training_set`): synthetic hand scenes (:func:`maqp.data.synth.scene.render_scene`,
exact hand + arm masks; a quarter rendered without a hand) plus, optionally, a user folder laid out as
``images/NAME.jpg|png`` + ``masks/NAME.png`` (nonzero = hand), optionally restricted to a list of stems (e.g. the
``train`` half of the seeded photo split, so the other half stays held out). Every sample is resized to the
network's input size; augmentation: horizontal flip, random crop (70-100 % of each side), brightness / contrast /
saturation jitter, 10 % grayscale. Loss: binary cross-entropy + soft Dice. Adam. Deterministic for a seed on CPU.

Outputs of :func:`train_segmenter` in ``out``: ``model.safetensors`` + ``model.json`` (config, data, training
history, held-out metrics), ``model.onnx`` (fixed input ``1×3×H×W``, output ``prob`` ``1×1×H×W``) and
``MODEL_CARD.md``. Weights are the project's own (safetensors + JSON sidecar, nothing unpickled).
"""

from __future__ import annotations

import math
import importlib.util
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from maqp.errors import ConfigError, DataError

__all__ = ["TinyHandUNet", "SegTrainConfig", "build_training_set", "train_segmenter", "export_onnx",
           "evaluate_masks"]

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")


def _block(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
                         nn.Conv2d(cout, cout, 3, 1, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class TinyHandUNet(nn.Module):
    """``x (N, 3, H, W) in [0, 1] -> hand probability (N, 1, H, W)``; H and W multiples of 8.

    Args:
        width: channels of the first level (doubling per level, three levels).
    """

    def __init__(self, width: int = 16) -> None:
        super().__init__()
        w = int(width)
        if w < 4:
            raise ConfigError(f"TinyHandUNet: width must be >= 4, got {width}")
        self.width = w
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))
        self.e1 = _block(3, w)
        self.e2 = _block(w, 2 * w, 2)
        self.e3 = _block(2 * w, 4 * w, 2)
        self.mid = _block(4 * w, 4 * w, 2)
        self.d3 = _block(8 * w, 2 * w)
        self.d2 = _block(4 * w, w)
        self.d1 = _block(2 * w, w)
        self.head = nn.Conv2d(w, 1, 1)

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        x = (x - self.mean) / self.std
        e1 = self.e1(x)
        e2 = self.e2(e1)
        e3 = self.e3(e2)
        m = self.mid(e3)
        d3 = self.d3(torch.cat([F.interpolate(m, size=e3.shape[-2:], mode="nearest"), e3], 1))
        d2 = self.d2(torch.cat([F.interpolate(d3, size=e2.shape[-2:], mode="nearest"), e2], 1))
        d1 = self.d1(torch.cat([F.interpolate(d2, size=e1.shape[-2:], mode="nearest"), e1], 1))
        return self.head(d1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.logits(x))


@dataclass(frozen=True)
class SegTrainConfig:
    """Options of :func:`train_segmenter` (small enough for a laptop CPU by default).

    Attributes:
        input_size: ``(H, W)`` of the network (multiples of 8; 16:9 by default, as the real photos).
        width: :class:`TinyHandUNet` width.
        synthetic_scenes: synthetic scenes rendered for training (0 = none); seed ``synthetic_seed``.
        synthetic_hand_free: fraction of them rendered without a hand.
        folder: optional user folder (``images/`` + ``masks/``); ``folder_stems`` restricts it to those stems.
        folder_repeat: how often each folder image is repeated per epoch (few real photos vs many synthetic).
        val_fraction: held-out fraction of the synthetic scenes (validation metrics in the sidecar).
        epochs, batch_size, lr, weight_decay, seed, threads: optimisation.
    """

    input_size: tuple[int, int] = (128, 224)
    width: int = 16
    synthetic_scenes: int = 48
    synthetic_seed: int = 1700
    synthetic_hand_free: float = 0.25
    folder: str | None = None
    folder_stems: tuple[str, ...] | None = None
    folder_repeat: int = 4
    val_fraction: float = 0.15
    epochs: int = 12
    batch_size: int = 8
    lr: float = 3e-3
    weight_decay: float = 1e-4
    seed: int = 0
    threads: int = 0

    def __post_init__(self) -> None:
        h, w = (int(v) for v in self.input_size)
        if h < 8 or w < 8 or h % 8 or w % 8:
            raise ConfigError(f"segmenter train: input_size must be multiples of 8 (>= 8), got {self.input_size}")
        if self.synthetic_scenes < 0 or self.epochs < 1 or self.batch_size < 1 or self.folder_repeat < 1:
            raise ConfigError("segmenter train: synthetic_scenes >= 0, epochs >= 1, batch_size >= 1, folder_repeat >= 1")
        if not (0.0 <= self.val_fraction < 1.0) or not (0.0 <= self.synthetic_hand_free <= 1.0):
            raise ConfigError("segmenter train: val_fraction in [0, 1), synthetic_hand_free in [0, 1]")
        if self.synthetic_scenes == 0 and self.folder is None:
            raise ConfigError("segmenter train: no data: give synthetic scenes and/or a folder of images + masks")


def _resize(img: np.ndarray, size: tuple[int, int], nearest: bool) -> np.ndarray:
    from PIL import Image

    h, w = size
    pil = Image.fromarray(img)
    return np.asarray(pil.resize((w, h), Image.NEAREST if nearest else Image.BILINEAR))


def load_folder(folder: str | Path, stems: Sequence[str] | None = None) -> list[tuple[str, np.ndarray, np.ndarray]]:
    """``(stem, rgb uint8 H×W×3, mask bool H×W)`` for every ``images/STEM.*`` with a ``masks/STEM.png``."""
    from PIL import Image, UnidentifiedImageError

    root = Path(folder)
    img_dir, mask_dir = root / "images", root / "masks"
    if not img_dir.is_dir() or not mask_dir.is_dir():
        raise DataError(f"{root}: expected images/ and masks/ folders")
    want = None if stems is None else set(stems)
    out = []
    for p in sorted(img_dir.iterdir()):
        if p.suffix.lower() not in IMAGE_SUFFIXES or (want is not None and p.stem not in want):
            continue
        m = mask_dir / f"{p.stem}.png"
        if not m.is_file():
            continue
        try:
            with Image.open(p) as im:
                rgb = np.asarray(im.convert("RGB"))
            with Image.open(m) as mm:
                mask = np.asarray(mm.convert("L")) > 0
        except (OSError, UnidentifiedImageError) as e:
            raise DataError(f"{p} / {m}: cannot read ({e})") from e
        if mask.shape != rgb.shape[:2]:
            raise DataError(f"{m}: mask is {mask.shape}, image {p} is {rgb.shape[:2]}")
        out.append((p.stem, rgb, mask))
    if not out:
        raise DataError(f"{root}: no image/mask pairs" + ("" if want is None else f" among stems {sorted(want)}"))
    return out


def build_training_set(cfg: SegTrainConfig, progress: Callable[[str], None] | None = None
                       ) -> dict[str, list[tuple[str, np.ndarray, np.ndarray]]]:
    """``{'train': [...], 'val': [...]}`` of ``(name, rgb, mask)`` at their native size (resized per sample later)."""
    from maqp.data.synth.scene import SyntheticConfig, render_scene, scene_seed

    syn: list[tuple[str, np.ndarray, np.ndarray]] = []
    n = int(cfg.synthetic_scenes)
    n_free = int(round(cfg.synthetic_hand_free * n))
    with_hand = SyntheticConfig(objects=(1, 6), hands="always", seed=int(cfg.synthetic_seed))
    no_hand = SyntheticConfig(objects=(1, 6), hands="none", seed=int(cfg.synthetic_seed))
    for i in range(n):
        sc = render_scene(scene_seed(int(cfg.synthetic_seed), i), no_hand if i < n_free else with_hand)
        syn.append((f"synthetic{i:05d}", sc.rgb, sc.hand_mask.astype(bool)))
        if progress is not None and (i + 1) % 8 == 0:
            progress(f"rendered {i + 1}/{n} synthetic scenes")
    rng = np.random.default_rng(cfg.seed)
    order = rng.permutation(len(syn))
    n_val = int(round(cfg.val_fraction * len(syn)))
    val = [syn[i] for i in order[:n_val]]
    train = [syn[i] for i in order[n_val:]]
    if cfg.folder is not None:
        train += load_folder(cfg.folder, cfg.folder_stems) * int(cfg.folder_repeat)
    if not train:
        raise DataError("segmenter train: the training set is empty")
    return {"train": train, "val": val}


def _augment(rgb: np.ndarray, mask: np.ndarray, size: tuple[int, int], rng: np.random.Generator
             ) -> tuple[np.ndarray, np.ndarray]:
    H, W = mask.shape
    f = rng.uniform(0.7, 1.0)
    h, w = max(8, int(H * f)), max(8, int(W * f))
    r0, c0 = int(rng.integers(0, H - h + 1)), int(rng.integers(0, W - w + 1))
    rgb, mask = rgb[r0:r0 + h, c0:c0 + w], mask[r0:r0 + h, c0:c0 + w]
    if rng.random() < 0.5:
        rgb, mask = rgb[:, ::-1], mask[:, ::-1]
    x = _resize(np.ascontiguousarray(rgb), size, nearest=False).astype(np.float32) / 255.0
    m = _resize(np.ascontiguousarray(mask.astype(np.uint8) * 255), size, nearest=True) > 127
    if rng.random() < 0.1:
        x = np.repeat(x.mean(axis=2, keepdims=True), 3, axis=2)
    else:
        grey = x.mean(axis=2, keepdims=True)
        x = grey + (x - grey) * rng.uniform(0.7, 1.3)  # saturation
    x = (x - 0.5) * rng.uniform(0.75, 1.25) + 0.5 + rng.uniform(-0.12, 0.12)  # contrast, brightness
    return np.clip(x, 0.0, 1.0), m


def _plain(rgb: np.ndarray, mask: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    x = _resize(np.ascontiguousarray(rgb), size, nearest=False).astype(np.float32) / 255.0
    m = _resize(np.ascontiguousarray(mask.astype(np.uint8) * 255), size, nearest=True) > 127
    return x, m


def _batch(samples: list[tuple[np.ndarray, np.ndarray]]) -> tuple[torch.Tensor, torch.Tensor]:
    x = torch.from_numpy(np.stack([s[0] for s in samples])).permute(0, 3, 1, 2).contiguous()
    y = torch.from_numpy(np.stack([s[1] for s in samples]).astype(np.float32))[:, None]
    return x, y


def _loss(logits: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    bce = F.binary_cross_entropy_with_logits(logits, y)
    p = torch.sigmoid(logits)
    inter = (p * y).sum(dim=(1, 2, 3))
    dice = 1.0 - (2 * inter + 1.0) / (p.sum(dim=(1, 2, 3)) + y.sum(dim=(1, 2, 3)) + 1.0)
    return bce + dice.mean()


def evaluate_masks(pred: Sequence[np.ndarray], gt: Sequence[np.ndarray]) -> dict[str, float]:
    """Mean IoU / recall / precision over pairs of bool masks (IoU 1 when both are empty)."""
    ious, recs, precs = [], [], []
    for p, g in zip(pred, gt):
        inter, union = int((p & g).sum()), int((p | g).sum())
        ious.append(1.0 if union == 0 else inter / union)
        recs.append(inter / max(int(g.sum()), 1) if g.any() else 1.0)
        precs.append(inter / max(int(p.sum()), 1) if p.any() else float(not g.any()))
    return {"mean_iou": float(np.mean(ious)), "mean_recall": float(np.mean(recs)),
            "mean_precision": float(np.mean(precs)), "n": len(ious)}


def export_onnx(model: TinyHandUNet, path: str | Path, input_size: tuple[int, int]) -> Path:
    """Export ``model`` to ONNX (opset 17) with a fixed ``1×3×H×W`` float input ``image`` in [0, 1] and output
    ``prob`` ``1×1×H×W``; checked with ``onnx.checker`` when ``onnx`` is installed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = model.eval()
    x = torch.zeros(1, 3, int(input_size[0]), int(input_size[1]))
    import warnings

    with warnings.catch_warnings():  # the TorchScript exporter (no onnxscript needed) is deprecated, still works
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(model, (x,), str(path), input_names=["image"], output_names=["prob"], opset_version=17,
                          dynamo=False)
    try:
        import onnx

        onnx.checker.check_model(onnx.load(str(path)))
    except ImportError:
        pass
    return path


def _predict(model: TinyHandUNet, images: list[np.ndarray], size: tuple[int, int]) -> list[np.ndarray]:
    from maqp.safety.segmentation.base import resize_nearest

    out = []
    with torch.inference_mode():
        for rgb in images:
            x = torch.from_numpy(_resize(rgb, size, nearest=False).astype(np.float32) / 255.0).permute(2, 0, 1)
            p = model(x[None])[0, 0].numpy() >= 0.5
            out.append(resize_nearest(p, rgb.shape[:2]))
    return out


def train_segmenter(cfg: SegTrainConfig, out: str | Path, progress: Callable[[str], None] | None = None
                    ) -> dict[str, Any]:
    """Train :class:`TinyHandUNet`, write the model files and card to ``out``; returns the sidecar dict."""
    from maqp.weights.io import save_weights

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    say = progress or (lambda s: None)
    if cfg.threads:
        torch.set_num_threads(int(cfg.threads))
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    t0 = time.perf_counter()
    data = build_training_set(cfg, say)
    size = (int(cfg.input_size[0]), int(cfg.input_size[1]))
    model = TinyHandUNet(cfg.width)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    train = data["train"]
    steps = max(1, math.ceil(len(train) / cfg.batch_size))
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=steps * cfg.epochs)
    history = []
    for epoch in range(cfg.epochs):
        model.train()
        order = rng.permutation(len(train))
        total = 0.0
        for s in range(steps):
            idx = order[s * cfg.batch_size:(s + 1) * cfg.batch_size]
            x, y = _batch([_augment(train[i][1], train[i][2], size, rng) for i in idx])
            loss = _loss(model.logits(x), y)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            total += float(loss.detach()) * len(idx)
        history.append({"epoch": epoch + 1, "loss": total / len(train)})
        say(f"epoch {epoch + 1}/{cfg.epochs}: loss {total / len(train):.4f}")
    model.eval()
    val = data["val"]
    val_metrics = evaluate_masks(_predict(model, [v[1] for v in val], size), [v[2] for v in val]) if val else None
    meta = {"kind": "maqp.hand_segmenter", "architecture": "TinyHandUNet", "width": cfg.width,
            "input_hw": list(size), "input": "RGB in [0, 1], NCHW float32 (normalisation inside)",
            "output": "hand probability, sigmoid inside; threshold 0.5",
            "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(cfg).items()},
            "n_train_samples": len(train), "n_val_scenes": len(val), "history": history,
            "val_synthetic": val_metrics, "train_seconds": time.perf_counter() - t0,
            "parameters": int(sum(p.numel() for p in model.parameters()))}
    save_weights(out / "model.safetensors", model.state_dict(), meta)
    written = [out / "model.safetensors"]
    if importlib.util.find_spec("onnx") is not None:  # torch's exporter needs the onnx package
        written.append(export_onnx(model, out / "model.onnx", size))
    else:
        say("onnx is not installed: model.onnx not written (pip install 'maqp[onnx]', then train again to export)")
    (out / "MODEL_CARD.md").write_text(model_card(meta))
    written.append(out / "MODEL_CARD.md")
    say("wrote " + ", ".join(str(w) for w in written))
    return meta


def model_card(meta: dict[str, Any], real: dict[str, Any] | None = None) -> str:
    """The model card (Markdown) of a trained :class:`TinyHandUNet`."""
    c = meta["config"]
    v = meta.get("val_synthetic") or {}
    lines = [
        "# Model card: maqp TinyHandUNet hand segmenter", "",
        f"* Architecture: three-level U-Net, width {meta['width']}, {meta['parameters']:,} parameters; input "
        f"{meta['input_hw'][0]}×{meta['input_hw'][1]} RGB in [0, 1] (NCHW float32, normalisation inside); "
        "output: hand probability (sigmoid inside), threshold 0.5.",
        "* Files: `model.safetensors` + `model.json` (maqp's own format), `model.onnx` (opset 17, for "
        "`create_segmenter('onnx', model_path=...)` with its defaults).",
        f"* Training data: {c['synthetic_scenes']} synthetic scenes (seed {c['synthetic_seed']}, "
        f"{c['synthetic_hand_free']:.0%} without a hand; exact hand + arm masks)"
        + (f" + folder `{Path(c['folder']).name}`" + (f" stems {', '.join(c['folder_stems'])}" if c.get('folder_stems')
                                                    else " (all pairs)") + f", repeated ×{c['folder_repeat']}"
           if c.get("folder") else "") + f"; {meta['n_train_samples']} training samples per epoch.",
        f"* Training: {c['epochs']} epochs, batch {c['batch_size']}, Adam + one-cycle lr {c['lr']}, BCE + soft Dice, "
        f"augmentation (flip, crop, colour jitter, 10 % grayscale); {meta['train_seconds']:.0f} s wall.",
        f"* Held-out synthetic scenes ({v.get('n', 0)}): IoU {v.get('mean_iou', float('nan')):.3f}, recall "
        f"{v.get('mean_recall', float('nan')):.3f}, precision {v.get('mean_precision', float('nan')):.3f}.",
        "* Intended use: an optional `onnx` hand segmenter, or a starting point for fine-tuning on your own camera's "
        "images (`maqp segmenter train --folder DIR`). Not a safety-grade detector on its own: the synthetic hands "
        "are capsule models; measure it on your own cell before trusting it (benchmarks/bench_segmentation.py).",
        "* Limits: trained at low resolution; thin fingers far from the camera can vanish; no depth input.",
    ]
    if real:
        lines.append(f"* Real photos ({real.get('what', '')}): IoU {real['mean_iou']:.3f}, recall "
                     f"{real['mean_recall']:.3f}, precision {real['mean_precision']:.3f}.")
    return "\n".join(lines) + "\n"
