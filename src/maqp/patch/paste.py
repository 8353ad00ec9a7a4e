"""Batched, differentiable pasting of a patch pair through one shared square mask (spec §3.4, §4.2, Eq. 12–14).

Geometry (as the reference ``apply_patch``, without its whole-image clamp): one scale ``f ~ U(min, max)`` per
batch; the patch (C×P×P) is resized once, bilinear with ``align_corners=False``, to ``s = int(P·f)``; per image a
row and a column offset are drawn independently with ``randint(0, S − s)`` (upper bound exclusive; 0 if s ≥ S);
the resized square is written at ``[row:row+s, col:col+s]``. Depth goes into channel 0 and RGB into 1–3 through the
same mask. Outside the square the image is returned bit-for-bit unchanged; inside, the pasted channels hold the
resized patch exactly. No Python loop over the batch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from maqp.errors import ConfigError, DataError
from maqp.core.ops import insert_patch_through_mask  # noqa: F401 - moved to maqp.core (re-exported here)
from maqp.core.ops import resolve_patch
from maqp.patch.patches import PatchPair


@dataclass(frozen=True)
class Placement:
    """Where a batch's patches go: one side ``size`` (pixels) for the batch, per-image ``rows``/``cols`` (N,) long."""

    size: int
    rows: torch.Tensor
    cols: torch.Tensor
    scale: float = float("nan")

    def __post_init__(self) -> None:
        if self.rows.shape != self.cols.shape or self.rows.ndim != 1:
            raise ConfigError(f"placement rows {tuple(self.rows.shape)} and cols {tuple(self.cols.shape)} must be (N,)")
        if self.size < 1:
            raise ConfigError(f"placement size must be >= 1, got {self.size}")

    def __len__(self) -> int:
        return int(self.rows.shape[0])

    def subset(self, start: int, stop: int) -> "Placement":
        """The placement of images ``start:stop`` (same size)."""
        return Placement(self.size, self.rows[start:stop], self.cols[start:stop], self.scale)


def _check_scales(min_scale: float, max_scale: float) -> None:
    if not (0.0 < min_scale <= max_scale <= 1.0):
        raise ConfigError(f"patch scale range ({min_scale}, {max_scale}) must satisfy 0 < min <= max <= 1")


def placement_for_scale(
    n: int, image_size: int, patch_size: int, scale: float, generator: torch.Generator | None = None
) -> Placement:
    """Placement of ``n`` images at a given ``scale``: side ``int(patch_size·scale)`` (≥ 1), offsets
    ``randint(0, image_size − side)`` per image and axis from ``generator`` (0 when the side fills the image)."""
    side = max(1, int(patch_size * scale))
    if side > image_size:
        raise ConfigError(
            f"a {patch_size}-px patch at scale {scale:.3f} is {side} px, larger than the {image_size}-px input; "
            "use a patch of the network's input size"
        )
    if side >= image_size:
        rows = torch.zeros(n, dtype=torch.long)
        cols = torch.zeros(n, dtype=torch.long)
    else:
        rows = torch.randint(0, image_size - side, (n,), generator=generator)
        cols = torch.randint(0, image_size - side, (n,), generator=generator)
    return Placement(side, rows, cols, float(scale))


def sample_placement(
    n: int,
    image_size: int,
    patch_size: int,
    min_scale: float = 0.1,
    max_scale: float = 1.0,
    generator: torch.Generator | None = None,
) -> Placement:
    """Random placement for a training batch: one scale ``U(min_scale, max_scale)`` per batch, offsets per image."""
    _check_scales(min_scale, max_scale)
    f = min_scale + (max_scale - min_scale) * float(torch.rand((), generator=generator))
    return placement_for_scale(n, image_size, patch_size, f, generator)


def placement_schedule(
    n_images: int,
    image_size: int,
    patch_size: int,
    n_scales: int = 8,
    n_positions: int = 4,
    min_scale: float = 0.1,
    max_scale: float = 1.0,
    seed: int = 0,
) -> list[Placement]:
    """Deterministic evaluation schedule: ``n_scales × n_positions`` placements, each covering all ``n_images``.

    Scales are stratified over ``[min_scale, max_scale]`` (mid-points of ``n_scales`` equal bins, so their mean is
    that of U(min, max)); for each (scale, repeat) every image gets its own offsets drawn from a generator seeded
    with ``seed``. Same arguments → same schedule.
    """
    _check_scales(min_scale, max_scale)
    if n_images < 1:
        raise ConfigError("placement_schedule needs at least one image")
    if n_scales < 1 or n_positions < 1:
        raise ConfigError(f"n_scales ({n_scales}) and n_positions ({n_positions}) must be >= 1")
    g = torch.Generator().manual_seed(int(seed))
    out: list[Placement] = []
    for k in range(n_scales):
        f = min_scale + (max_scale - min_scale) * (k + 0.5) / n_scales
        for _ in range(n_positions):
            out.append(placement_for_scale(n_images, image_size, patch_size, f, g))
    return out


def square_mask(placement: Placement, height: int, width: int, device: torch.device | str | None = None) -> torch.Tensor:
    """The N×1×H×W bool mask of the pasted squares (True inside ``[row:row+s, col:col+s]``)."""
    s = placement.size
    rows = placement.rows.to(device)
    cols = placement.cols.to(device)
    ii = torch.arange(height, device=device)[None, :] - rows[:, None]
    jj = torch.arange(width, device=device)[None, :] - cols[:, None]
    vr = (ii >= 0) & (ii < s)
    vc = (jj >= 0) & (jj < s)
    return (vr[:, :, None] & vc[:, None, :])[:, None]


def resize_patch(patch: torch.Tensor, size: int) -> torch.Tensor:
    """Bilinear resize (``align_corners=False``) of a C×P×P patch to C×size×size (identity when size == P)."""
    if patch.shape[-1] == size and patch.shape[-2] == size:
        return patch
    return F.interpolate(patch[None], size=(size, size), mode="bilinear", align_corners=False)[0]


def paste_patches(
    x: torch.Tensor,
    patch: PatchPair | torch.Tensor,
    placement: Placement,
    channel_mask: torch.Tensor | None = None,
    modalities: str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Paste ``patch`` into ``x`` (N×C×S×S) at ``placement``; returns ``(x_adv N×C×S×S, mask N×1×S×S float)``.

    ``patch`` is a :class:`PatchPair` (laid out for C channels: depth → 0, RGB → 1–3; only ``modalities`` are
    pasted) or a C×P×P tensor with an optional (C,) bool ``channel_mask``. Gradients flow to the patch tensors.
    ``mask`` is the shared spatial mask (1 inside the square). Pixels outside the square, and unpasted channels,
    are ``x`` unchanged.
    """
    if x.ndim != 4:
        raise ConfigError(f"paste_patches: x must be N×C×H×W, got {tuple(x.shape)}")
    n, c, h, w = x.shape
    if len(placement) != n:
        raise ConfigError(f"paste_patches: placement is for {len(placement)} images, the batch has {n}")
    p, cmask = resolve_patch(patch, c, channel_mask, modalities, who="paste_patches")
    if placement.size > min(h, w):
        raise ConfigError(f"paste_patches: a {placement.size}-px square does not fit a {h}×{w} input")
    p = p.to(device=x.device, dtype=x.dtype)
    cmask = cmask.to(x.device)
    s = placement.size
    resized = resize_patch(p, s)  # C×s×s
    rows = placement.rows.to(x.device)
    cols = placement.cols.to(x.device)
    ii = torch.arange(h, device=x.device)[None, :] - rows[:, None]  # N×H
    jj = torch.arange(w, device=x.device)[None, :] - cols[:, None]  # N×W
    vr = (ii >= 0) & (ii < s)
    vc = (jj >= 0) & (jj < s)
    canvas = resized[:, ii.clamp(0, s - 1)[:, :, None], jj.clamp(0, s - 1)[:, None, :]]  # C×N×H×W
    canvas = canvas.transpose(0, 1)  # N×C×H×W
    m = (vr[:, :, None] & vc[:, None, :])[:, None]  # N×1×H×W
    x_adv = torch.where(m & cmask[None, :, None, None], canvas, x)
    return x_adv, m.to(x.dtype)


# ------------------------------------------------------------------------------------------------- hand masks
# Mask-aware patch training (issue 15, item 2): instead of the paper's square, the full S×S patch is revealed
# through random hand-shaped masks with :func:`insert_patch_through_mask`, exactly as the pipeline reveals it
# through the segmented hand. The masks come from a *bank* of canonical hand silhouettes (synthetic hands of
# :mod:`maqp.data.synth.hands` and/or the real hand masks of a photo folder), each drawn into a canvas in units of
# the hand length; every training image then gets one of them, randomly scaled, rotated, mirrored and placed,
# partly over an object (a batched affine ``grid_sample``).

#: where the revealed region of a training image comes from
MASK_SOURCES: tuple[str, ...] = ("square", "hands", "mixed")
#: the metric length of one canvas unit of a synthetic hand (wrist to fingertip of an average adult hand, m)
HAND_UNIT_M = 0.19


@dataclass(frozen=True)
class HandPhotoSplit:
    """A deterministic split of a hand-photo folder's masks into a training and an evaluation part.

    ``train`` / ``eval`` hold the photo stems (``masks/STEM.png``), each sorted; ``seed`` and ``train_fraction``
    say how they were drawn (:func:`split_hand_photos`)."""

    root: str
    seed: int
    train_fraction: float
    train: tuple[str, ...]
    eval: tuple[str, ...]

    def part(self, which: str) -> tuple[str, ...]:
        """The stems of ``'train'``, ``'eval'`` or ``'all'`` (sorted)."""
        if which == "train":
            return self.train
        if which == "eval":
            return self.eval
        if which == "all":
            return tuple(sorted(self.train + self.eval))
        raise ConfigError(f"hand-photo split part must be train, eval or all, got {which!r}")

    def to_dict(self) -> dict[str, Any]:
        return {"root": self.root, "seed": self.seed, "train_fraction": self.train_fraction,
                "train": list(self.train), "eval": list(self.eval)}


def _mask_files(root: Path) -> list[Path]:
    mdir = root / "masks"
    files = sorted(p for p in mdir.glob("*.png") if p.is_file()) if mdir.is_dir() else []
    if not files:
        raise DataError(f"hand masks folder {root}: no masks/*.png (expected {mdir}/NAME.png, nonzero = hand)")
    return files


def split_hand_photos(root: str | Path, train_fraction: float = 0.5, seed: int = 0) -> HandPhotoSplit:
    """Split the photos of ``root/masks/*.png`` (by stem, sorted) into training and evaluation parts.

    A seeded permutation (``numpy.random.default_rng(seed)``) of the sorted stems; the first
    ``round(train_fraction · n)`` go to training, the rest to evaluation. With ``0 < train_fraction < 1`` and at
    least two photos each part gets at least one. All hands of one photo stay in one part. The same folder, seed
    and fraction always give the same split, so a patch trained on ``train`` is evaluated on disjoint photos.

    Raises DataError (one line, naming the folder) when there is no ``masks/*.png``; ConfigError for a fraction
    outside [0, 1].
    """
    f = float(train_fraction)
    if not (0.0 <= f <= 1.0) or not math.isfinite(f):
        raise ConfigError(f"hand-photo train fraction must be in [0, 1], got {train_fraction!r}")
    rootp = Path(root)
    stems = [p.stem for p in _mask_files(rootp)]
    n = len(stems)
    k = int(round(f * n))
    if 0.0 < f < 1.0 and n >= 2:
        k = min(max(k, 1), n - 1)
    perm = np.random.default_rng(int(seed)).permutation(n)
    train = tuple(sorted(stems[i] for i in perm[:k]))
    ev = tuple(sorted(stems[i] for i in perm[k:]))
    return HandPhotoSplit(str(rootp), int(seed), f, train, ev)


def load_hand_masks(root: str | Path, stems: tuple[str, ...] | list[str] | None = None, min_area_px: int = 300
                    ) -> list[tuple[str, np.ndarray]]:
    """``[(key 'STEM#k', mask h×w bool cropped to the hand), ...]``: one entry per hand component of each mask
    ``root/masks/STEM.png`` (all stems when None; the components that
    :func:`maqp.safety.composite.hand_cutouts_from_photo` keeps). Only the masks are read (the photos are not needed
    to reveal a patch)."""
    from PIL import Image, UnidentifiedImageError

    from maqp.safety.composite import hand_cutouts_from_photo

    rootp = Path(root)
    files = {p.stem: p for p in _mask_files(rootp)}
    want = sorted(files) if stems is None else list(stems)
    out: list[tuple[str, np.ndarray]] = []
    for s in want:
        if s not in files:
            raise DataError(f"hand masks folder {rootp}: no masks/{s}.png")
        try:
            with Image.open(files[s]) as im:
                m = np.asarray(im.convert("L")) > 0
        except (UnidentifiedImageError, OSError, ValueError) as e:
            raise DataError(f"hand mask {files[s]}: cannot read ({e})") from None
        dummy = np.zeros(m.shape + (3,), np.uint8)
        for c in hand_cutouts_from_photo(dummy, m, s, min_area_px):
            out.append((c.key, np.ascontiguousarray(c.mask)))
    if not out:
        raise DataError(f"hand masks folder {rootp}: no hand component of at least {min_area_px} px in "
                        f"{len(want)} mask(s)")
    return out


def _stadium(px: np.ndarray, py: np.ndarray, a: np.ndarray, b: np.ndarray, r0: float, r1: float) -> np.ndarray:
    """Points within the linearly tapering radius (r0 at a, r1 at b) of the 2-D segment a→b."""
    d = b - a
    dd = float(d @ d)
    t = np.zeros_like(px) if dd < 1e-18 else np.clip(((px - a[0]) * d[0] + (py - a[1]) * d[1]) / dd, 0.0, 1.0)
    qx, qy = px - (a[0] + t * d[0]), py - (a[1] + t * d[1])
    r = r0 + t * (r1 - r0)
    return qx * qx + qy * qy <= r * r


def _ellipse_footprint(px: np.ndarray, py: np.ndarray, c: np.ndarray, R: np.ndarray, radii: np.ndarray
                       ) -> np.ndarray:
    """The top-down (z) shadow of an ellipsoid: the Schur complement of its quadric over z."""
    M = R @ np.diag(1.0 / np.asarray(radii, np.float64) ** 2) @ R.T
    mzz = M[2, 2]
    Q = M[:2, :2] - np.outer(M[:2, 2], M[:2, 2]) / mzz
    dx, dy = px - c[0], py - c[1]
    return Q[0, 0] * dx * dx + 2 * Q[0, 1] * dx * dy + Q[1, 1] * dy * dy <= 1.0


def synthetic_hand_silhouette(rng: np.random.Generator, canvas: int = 256) -> np.ndarray:
    """A top-down silhouette (canvas × canvas bool) of a random synthetic hand + forearm.

    The hand is :func:`maqp.data.synth.hands.sample_hand` (pose, size, handedness), seen orthographically from
    above: each capsule as its lateral-radius footprint around the projected bone, the ellipsoids as their exact
    shadows. The forearm leaves the wrist backwards (a wrist bend of up to ±25°), widening from 2.7 to 4.5 cm
    (× the hand's scale), with a sleeve in half of the hands, and runs to the canvas edge. The canvas spans ±2
    units of :data:`HAND_UNIT_M` (0.19 m) around the hand's centroid (the arm excluded), so the hand sits at the
    centre and only the arm touches the border.
    """
    from maqp.data.synth.hands import sample_hand

    segs, ells, _, params = sample_hand(rng)
    scale = float(params.get("scale", 1.0))
    unit = HAND_UNIT_M
    bend = float(rng.uniform(-25.0, 25.0)) * math.pi / 180.0
    arm_dir = np.array([-math.cos(bend), math.sin(bend)])
    sleeve_from = float(rng.uniform(0.05, 0.16)) if rng.random() < 0.5 else None

    def draw(centre: np.ndarray, n: int, with_arm: bool) -> np.ndarray:
        half = 2.0 * unit
        coords = (np.arange(n) + 0.5) / n * 2 * half - half
        px = centre[0] + coords[None, :] * np.ones((n, 1))
        py = centre[1] + coords[:, None] * np.ones((1, n))
        m = np.zeros((n, n), bool)
        for s in segs:
            m |= _stadium(px, py, s.a[:2], s.b[:2], s.rw, s.rw * s.taper)
        for c, R, r, _part in ells:
            m |= _ellipse_footprint(px, py, c, R, r)
        if with_arm:
            reach = 6.0 * unit  # far beyond the canvas edge
            pts = [0.0, 0.07, 0.16, 0.26, 0.30, reach]
            rad = [0.027, 0.031, 0.036, 0.040, 0.045, 0.045]
            for k in range(len(pts) - 1):
                a, b = arm_dir * pts[k], arm_dir * pts[k + 1]
                f = 1.2 if (sleeve_from is not None and pts[k] >= sleeve_from) else 1.0
                m |= _stadium(px, py, a, b, rad[k] * scale * f, rad[k + 1] * scale * f)
        return m

    coarse = draw(np.array([0.5 * unit, 0.0]), 64, False)
    n = 64
    coords = (np.arange(n) + 0.5) / n * 4 * unit - 2 * unit
    rr, cc = np.nonzero(coarse)
    centre = np.array([0.5 * unit + coords[cc].mean(), coords[rr].mean()]) if rr.size else np.array([0.5 * unit, 0])
    return draw(centre, int(canvas), True)


def _photo_canvas(mask: np.ndarray, canvas: int) -> np.ndarray:
    """A photo's hand mask (bool, cropped) drawn into a canvas: its principal length = 1 unit (canvas/4 px),
    its centroid at the centre (as :mod:`maqp.safety.composite` scales a cutout's principal length to a hand
    length)."""
    from maqp.safety.composite import _principal_length

    unit_px = canvas / 4.0
    f = unit_px / max(_principal_length(mask), 1.0)
    h, w = mask.shape
    nh, nw = max(1, int(round(h * f))), max(1, int(round(w * f)))
    t = torch.from_numpy(mask.astype(np.float32))[None, None]
    small = F.interpolate(t, size=(nh, nw), mode="bilinear", align_corners=False, antialias=f < 1)[0, 0] > 0.5
    small = small.numpy()
    out = np.zeros((canvas, canvas), bool)
    rr, cc = np.nonzero(small)
    if rr.size == 0:
        return out
    top = int(round((canvas - 1) / 2 - rr.mean()))
    left = int(round((canvas - 1) / 2 - cc.mean()))
    r0, c0 = max(0, top), max(0, left)
    r1, c1 = min(canvas, top + nh), min(canvas, left + nw)
    if r1 > r0 and c1 > c0:
        out[r0:r1, c0:c1] = small[r0 - top:r1 - top, c0 - left:c1 - left]
    out[[0, -1], :] = False  # keep the border clear: grid_sample's border padding must not smear a photo mask
    out[:, [0, -1]] = False
    return out


@dataclass
class HandMaskBank:
    """Canonical hand silhouettes to reveal a patch through: ``canvases`` K×1×B×B float {0, 1} (hand centroid at
    the centre, one unit of hand length = B/4 px), ``keys`` their sources (``'synthetic:i'`` or ``'photo:STEM#k'``)
    and ``info`` what was used (recorded in the patch sidecar)."""

    canvases: torch.Tensor
    keys: list[str]
    info: dict[str, Any]

    def __len__(self) -> int:
        return int(self.canvases.shape[0])

    @property
    def canvas(self) -> int:
        return int(self.canvases.shape[-1])


def build_hand_mask_bank(n_synthetic: int = 64, photos_root: str | Path | None = None,
                         photo_stems: tuple[str, ...] | list[str] | None = None, seed: int = 0, canvas: int = 256,
                         photo_split: HandPhotoSplit | None = None) -> HandMaskBank:
    """A :class:`HandMaskBank` of ``n_synthetic`` synthetic hands (generator seeded with ``seed``) plus the hand
    components of the masks ``photo_stems`` of ``photos_root`` (all of them when None).

    Raises ConfigError when the bank would be empty; DataError for a photo folder without masks.
    """
    if int(n_synthetic) < 0:
        raise ConfigError(f"the number of synthetic hand masks must be >= 0, got {n_synthetic}")
    if int(canvas) < 16:
        raise ConfigError(f"hand-mask canvas must be >= 16 px, got {canvas}")
    items: list[np.ndarray] = []
    keys: list[str] = []
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 4242]))
    for i in range(int(n_synthetic)):
        items.append(synthetic_hand_silhouette(rng, int(canvas)))
        keys.append(f"synthetic:{i}")
    photo_info: dict[str, Any] | None = None
    if photos_root is not None:
        loaded = load_hand_masks(photos_root, photo_stems)
        for k, m in loaded:
            items.append(_photo_canvas(m, int(canvas)))
            keys.append(f"photo:{k}")
        stems = sorted({k.split("#")[0] for k, _ in loaded})
        photo_info = {"root": str(photos_root), "root_resolved": str(Path(photos_root).resolve()),
                      "files": [f"masks/{s}.png" for s in stems], "n_hands": len(loaded),
                      "split": None if photo_split is None else photo_split.to_dict()}
    if not items:
        raise ConfigError("the hand-mask bank is empty: give synthetic hands (> 0) or a hand-photo folder")
    canv = torch.from_numpy(np.stack(items).astype(np.float32))[:, None]
    info = {"synthetic": {"n": int(n_synthetic), "seed": int(seed), "generator": "maqp.data.synth.hands"
                          ".sample_hand, top-down silhouette + forearm"} if n_synthetic else None,
            "photos": photo_info, "canvas_px": int(canvas), "n_masks": len(items)}
    return HandMaskBank(canv, keys, info)


@dataclass(frozen=True)
class HandMaskConfig:
    """How bank silhouettes become masks on an S×S input.

    length_frac: hand length (one canvas unit: 0.19 m of a synthetic hand, a photo mask's principal length) as a
    fraction of S, uniform (synthetic scenes: a hand at 0.5–0.8 m is 0.6–0.9 S of a 224 crop; composited Cornell
    hands ~0.5 S); flip_prob: probability of a mirror image; over_prob: probability that the hand's centroid lies
    within 0.35 hand lengths of an object pixel (the hand partly over the object), else 0.55–0.9 hand lengths from
    it (beside it); object pixels: depth-channel values more than ``object_height`` (normalised depth units =
    metres) below the image's median (closer to the camera than the table); without a depth channel or object
    pixel the anchor is uniform over the image. dilate_px: the revealed mask is the silhouette dilated by this many
    pixels (square max-pool), e.g. to reveal the patch on the pipeline's dilated, zeroed hand (issue 15, item 5).
    """

    length_frac: tuple[float, float] = (0.4, 1.0)
    flip_prob: float = 0.5
    over_prob: float = 0.5
    object_height: float = 0.01
    dilate_px: int = 0

    def __post_init__(self) -> None:
        lo, hi = (float(v) for v in self.length_frac)
        if not (0 < lo <= hi) or not math.isfinite(hi):
            raise ConfigError(f"hand length range {self.length_frac} must satisfy 0 < low <= high (fractions of S)")
        object.__setattr__(self, "length_frac", (lo, hi))
        for k in ("flip_prob", "over_prob"):
            if not 0.0 <= float(getattr(self, k)) <= 1.0:
                raise ConfigError(f"{k} must be in [0, 1], got {getattr(self, k)!r}")
        if int(self.dilate_px) < 0:
            raise ConfigError(f"dilate_px must be >= 0, got {self.dilate_px}")


def dilate_masks(mask: torch.Tensor, px: int) -> torch.Tensor:
    """N×1×H×W bool masks dilated by ``px`` pixels (a (2px+1)² square max-pool; identity for 0)."""
    if px <= 0:
        return mask
    k, r = 2 * int(px) + 1, int(px)
    m = F.max_pool2d(mask.float(), (k, 1), stride=1, padding=(r, 0))
    return F.max_pool2d(m, (1, k), stride=1, padding=(0, r)) > 0.5


def sample_hand_masks(bank: HandMaskBank, x: torch.Tensor, generator: torch.Generator | None = None,
                      config: HandMaskConfig | None = None, depth_channel: int | None = 0) -> torch.Tensor:
    """One random hand mask per image of ``x`` (N×C×S×S): N×1×S×S bool (:class:`HandMaskConfig`).

    Batched: a silhouette index, a length, a rotation angle, a mirror flag, an anchor pixel (an object pixel or
    uniform) and an offset per image are drawn from ``generator`` in a fixed order, then one ``affine_grid`` +
    ``grid_sample`` (bilinear, threshold 0.5; border padding continues a forearm that leaves the canvas) maps the
    canvases to the inputs. The same generator state gives the same masks. A mask that ends up empty gets the 3×3
    pixels around its centre, so every image reveals something.
    """
    cfg = config or HandMaskConfig()
    if x.ndim != 4:
        raise ConfigError(f"sample_hand_masks: x must be N×C×S×S, got {tuple(x.shape)}")
    n, c, h, w = x.shape
    if h != w:
        raise ConfigError(f"sample_hand_masks: inputs must be square, got {h}×{w}")
    s = h
    dev = x.device
    g = generator
    k = torch.randint(len(bank), (n,), generator=g)
    lo, hi = cfg.length_frac
    length = (lo + (hi - lo) * torch.rand(n, generator=g, dtype=torch.float64)) * s  # px per hand unit
    theta = 2 * math.pi * torch.rand(n, generator=g, dtype=torch.float64)
    flip = torch.rand(n, generator=g) < cfg.flip_prob
    over = torch.rand(n, generator=g) < cfg.over_prob
    u_off = torch.rand(n, generator=g, dtype=torch.float64)
    phi = 2 * math.pi * torch.rand(n, generator=g, dtype=torch.float64)
    # anchor pixel: an object pixel (depth below the median) or uniform
    weights = torch.ones(n, s * s)
    if depth_channel is not None and 0 <= depth_channel < c:
        d = x[:, depth_channel].detach().float().reshape(n, -1).cpu()
        med = d.median(dim=1, keepdim=True).values
        obj = (d < med - float(cfg.object_height)).float()
        has = obj.sum(dim=1) > 0
        weights = torch.where(has[:, None], obj, weights)
    idx = torch.multinomial(weights, 1, generator=g)[:, 0]
    ar, ac = (idx // s).double(), (idx % s).double()
    dist = torch.where(over, 0.35 * u_off, 0.55 + 0.35 * u_off) * length
    cr = (ar + dist * torch.sin(phi)).clamp(0, s - 1)
    cc = (ac + dist * torch.cos(phi)).clamp(0, s - 1)
    # output px offset (col, row) from the centre -> canvas units: A = F · Rot(−θ) / L; then to normalised coords
    ct, st = torch.cos(theta), torch.sin(theta)
    fy = torch.where(flip, -torch.ones_like(ct), torch.ones_like(ct))
    A = torch.stack([torch.stack([ct, st], -1), torch.stack([-st * fy, ct * fy], -1)], 1) / length[:, None, None]
    b = float(bank.canvas)
    u = b / 4.0  # canvas px per unit
    lin = A * (u * s / b)
    off = torch.stack([(s - 1) / 2.0 - cc, (s - 1) / 2.0 - cr], -1)  # (col, row)
    trans = (2 * u / b) * torch.einsum("nij,nj->ni", A, off)
    th = torch.cat([lin, trans[:, :, None]], 2).float()
    grid = F.affine_grid(th, [n, 1, s, s], align_corners=False)
    canv = bank.canvases[k]
    m = F.grid_sample(canv, grid, mode="bilinear", padding_mode="border", align_corners=False) > 0.5
    empty = ~m.flatten(1).any(dim=1)
    if bool(empty.any()):
        for i in torch.nonzero(empty)[:, 0].tolist():
            r0, c0 = int(cr[i].round()), int(cc[i].round())
            m[i, 0, max(0, r0 - 1):r0 + 2, max(0, c0 - 1):c0 + 2] = True
    m = dilate_masks(m, cfg.dilate_px)
    return m.to(dev)
