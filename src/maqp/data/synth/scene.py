"""Scene sampling and assembly: camera + table, objects, an optional hand, lighting, rendering, grasp rectangles.

See :mod:`maqp.data.synthetic` for the model description. :func:`render_scene` is a pure function of
``(seed, config)``: the seed feeds a :class:`numpy.random.SeedSequence` that is split into independent streams for
the camera/table, the objects, the hand, the appearance and the sensor noise, so the same seed with and without a
hand gives the same objects, table and light (only the hand is added).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from maqp.data.camera import Intrinsics
from maqp.data.synth.hands import HAND_LABEL, HandModel, pose_in_table, sample_hand, skin_material
from maqp.data.synth.primitives import Primitive, cross3
from maqp.data.synth.render import (DepthNoise, Material, RayCast, Table, add_normals, fbm_tile, raycast,
                                    sensor_depth, sensor_rgb, shade, srgb_to_linear)
from maqp.data.synth.shapes import (SHAPES, ObjectShape, place_object, random_colour, sample_object_material,
                                    sample_shape)
from maqp.errors import ConfigError
from maqp.jsonutil import to_jsonable

__all__ = ["SyntheticConfig", "SyntheticScene", "render_scene", "HAND_MODES", "HAND_PLACEMENTS", "scene_seed"]

HAND_MODES = ("none", "always", "random")
#: where a hand is put relative to an object: right over it (hovering/resting on it), next to it, hovering nearby.
HAND_PLACEMENTS = ("over", "next", "hover")
TABLE_KINDS = ("wood", "cloth", "board", "mat", "dark")


def scene_seed(seed: int, index: int) -> int:
    """The render seed of scene ``index`` of a dataset with base ``seed`` (a SeedSequence hash of both)."""
    return int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1, dtype=np.uint64)[0] >> np.uint64(1))


@dataclass
class SyntheticConfig:
    """How synthetic scenes are generated.

    Attributes:
        width, height: image size in pixels (intrinsics: the D435 640×480 ones scaled by ``width / 640``; the aspect
            ratio must be 4:3).
        distance_range: camera-to-table distance along the optical axis, metres (uniform).
        max_tilt_deg: maximum camera tilt away from looking straight down at the table.
        objects: ``(min, max)`` number of objects: ``(1, 1)`` Cornell-like, ``(3, 10)`` OCID-like clutter.
        hands: ``'none'``, ``'always'`` or ``'random'`` (a hand with probability ``hand_probability``).
        hand_placements: weights of the hand placements ``('over', 'next', 'hover')`` (see ``HAND_PLACEMENTS``).
        noise: sensor models on (RGB noise; depth noise, quantisation and holes); off = clean images.
        shapes: object kinds to draw from (default: all of ``maqp.data.synth.shapes.SHAPES`` with their weights).
        max_opening: widest gripper opening in metres; every object has a graspable axis below it.
        shadows: cast soft shadows.
        seed: base seed of a dataset / ``maqp data synth`` run (``render_scene`` takes the scene seed itself).
    """

    width: int = 640
    height: int = 480
    distance_range: tuple[float, float] = (0.5, 0.8)
    max_tilt_deg: float = 10.0
    objects: tuple[int, int] = (1, 1)
    hands: str = "none"
    hand_probability: float = 0.5
    hand_placements: tuple[float, float, float] = (0.4, 0.35, 0.25)
    noise: bool = True
    shapes: tuple[str, ...] | None = None
    max_opening: float = 0.10
    shadows: bool = True
    seed: int = 0

    def __post_init__(self) -> None:
        self.validate()

    @classmethod
    def clutter(cls, **kw: Any) -> "SyntheticConfig":
        """OCID-like defaults: 3–10 objects."""
        kw.setdefault("objects", (3, 10))
        return cls(**kw)

    def validate(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 32:
                raise ConfigError(f"SyntheticConfig.{name}: expected an integer >= 32, got {v!r}")
        if self.width * 3 != self.height * 4:
            raise ConfigError(f"SyntheticConfig: width×height must be 4:3 (D435 colour aspect), got "
                              f"{self.width}x{self.height}")
        lo, hi = (float(v) for v in self.distance_range)
        if not (0.35 <= lo <= hi <= 1.5):
            raise ConfigError(f"SyntheticConfig.distance_range: need 0.35 <= low <= high <= 1.5 m, got "
                              f"{self.distance_range!r}")
        if not 0.0 <= float(self.max_tilt_deg) <= 30.0:
            raise ConfigError(f"SyntheticConfig.max_tilt_deg: expected 0..30, got {self.max_tilt_deg!r}")
        try:
            omin, omax = (int(v) for v in self.objects)
        except (TypeError, ValueError):
            raise ConfigError(f"SyntheticConfig.objects: expected (min, max), got {self.objects!r}") from None
        if not (1 <= omin <= omax <= 12):
            raise ConfigError(f"SyntheticConfig.objects: need 1 <= min <= max <= 12, got {self.objects!r}")
        self.objects = (omin, omax)
        if self.hands not in HAND_MODES:
            raise ConfigError(f"SyntheticConfig.hands: expected one of {list(HAND_MODES)}, got {self.hands!r}")
        if not 0.0 <= float(self.hand_probability) <= 1.0:
            raise ConfigError(f"SyntheticConfig.hand_probability: expected 0..1, got {self.hand_probability!r}")
        w = np.asarray(self.hand_placements, np.float64)
        if w.shape != (3,) or (w < 0).any() or w.sum() <= 0:
            raise ConfigError(f"SyntheticConfig.hand_placements: expected 3 non-negative weights for "
                              f"{HAND_PLACEMENTS}, got {self.hand_placements!r}")
        if self.shapes is not None:
            shapes = tuple(self.shapes)
            bad = [s for s in shapes if s not in SHAPES]
            if bad or not shapes:
                raise ConfigError(f"SyntheticConfig.shapes: unknown {bad or 'empty'}; choose from {sorted(SHAPES)}")
            self.shapes = shapes
        if not 0.04 <= float(self.max_opening) <= 0.2:
            raise ConfigError(f"SyntheticConfig.max_opening: expected 0.04..0.2 m, got {self.max_opening!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ConfigError(f"SyntheticConfig.seed: expected a non-negative integer, got {self.seed!r}")

    @property
    def intrinsics(self) -> Intrinsics:
        base = Intrinsics.d435()
        return base if self.width == base.width else base.scale(self.width / base.width)


@dataclass(eq=False)
class SyntheticScene:
    """One rendered scene.

    Attributes:
        rgb: uint8 ``H×W×3``. depth: float32 ``H×W`` metres, 0 = hole (sensor model). depth_clean: float32 ``H×W``
            noise- and hole-free z depth.
        rects: float64 ``(N,4,2)`` (row, col) grasp rectangles (never on a hand); rect_labels: ``(N,)`` object label
            of each rectangle.
        hand_mask: bool ``H×W``: visible hand + arm (+ sleeve) pixels.
        labels: int32 ``H×W``: 0 table, k >= 1 object k, -1 hand/arm.
        intrinsics: the camera. table_depth: camera-to-table distance along the optical axis (m).
        metadata: seed, camera, table, objects, hand, light (JSON-serialisable).
    """

    rgb: np.ndarray
    depth: np.ndarray
    depth_clean: np.ndarray
    rects: np.ndarray
    rect_labels: np.ndarray
    hand_mask: np.ndarray
    labels: np.ndarray
    intrinsics: Intrinsics
    table_depth: float
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def object_masks(self) -> np.ndarray:
        """bool ``(K, H, W)``: the visible pixels of objects 1..K."""
        k = int(self.metadata.get("num_objects", int(self.labels.max(initial=0))))
        return self.labels[None] == np.arange(1, k + 1)[:, None, None]

    @property
    def has_hand(self) -> bool:
        return bool(self.hand_mask.any())


# ---------------------------------------------------------------------------------------------------- sampling
def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _sample_table(rng: np.random.Generator, cfg: SyntheticConfig, intr: Intrinsics, dirs: np.ndarray
                  ) -> tuple[Table, dict]:
    z0 = float(rng.uniform(*cfg.distance_range))
    tilt = math.radians(float(rng.uniform(0.0, cfg.max_tilt_deg)))
    az = float(rng.uniform(0, 2 * math.pi))
    corners = dirs[[0, 0, -1, -1], [0, -1, 0, -1]]
    for _ in range(8):  # keep the far table corner within 1.0 m (and the sensor range)
        up = np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), -math.cos(tilt)])
        t = (up @ np.array([0, 0, z0])) / (corners @ up)
        if t.max() <= max(0.98, cfg.distance_range[1] * 1.15) or tilt < 1e-3:
            break
        tilt *= 0.6
    p0 = np.array([0.0, 0.0, z0])
    x = np.array([1.0, 0.0, 0.0])
    e1 = x - (x @ up) * up
    e1 /= np.linalg.norm(e1)
    e2 = cross3(up, e1)
    return Table(up=up, P0=p0, e1=e1, e2=e2), {"distance": z0, "tilt_deg": math.degrees(tilt),
                                                  "tilt_azimuth_deg": math.degrees(az)}


@dataclass
class _Placed:
    label: int
    shape: ObjectShape
    u: float
    v: float
    yaw: float

    def footprint(self, grow: float = 0.0) -> np.ndarray:
        """(4, 2) table-plane corners of the bounding rectangle."""
        hx, hy = self.shape.half[0] + grow, self.shape.half[1] + grow
        c = np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])
        R = _rz(self.yaw)[:2, :2]
        return c @ R.T + np.array([self.u, self.v])

    def extent_along(self, w: np.ndarray) -> float:
        R = _rz(self.yaw)[:2, :2]
        return float(abs(w @ R[:, 0]) * self.shape.half[0] + abs(w @ R[:, 1]) * self.shape.half[1])


def _sat_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    for poly in (a, b):
        for k in range(4):
            e = poly[(k + 1) % 4] - poly[k]
            n = np.array([-e[1], e[0]])
            pa, pb = a @ n, b @ n
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def _project_table(table: Table, intr: Intrinsics, uvh: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return intr.project(table.to_world(uvh))


def _place_objects(rng: np.random.Generator, cfg: SyntheticConfig, table: Table, intr: Intrinsics
                   ) -> list[_Placed]:
    names = list(cfg.shapes) if cfg.shapes is not None else list(SHAPES)
    weights = np.array([SHAPES[n] for n in names])
    weights = weights / weights.sum()
    lo, hi = cfg.objects
    n = int(rng.integers(lo, hi + 1))
    single = hi == 1
    placed: list[_Placed] = []
    h, w = intr.height, intr.width
    margin = 4.0
    for slot in range(n):
        ok = False
        for attempt in range(160):
            if attempt % 20 == 0:
                kind = str(rng.choice(names, p=weights))
                shape = sample_shape(kind, rng, cfg.max_opening)
            if single:
                r, c = rng.uniform(0.36 * h, 0.64 * h), rng.uniform(0.36 * w, 0.64 * w)
            else:
                r, c = rng.uniform(0.1 * h, 0.9 * h), rng.uniform(0.08 * w, 0.92 * w)
            u, v = table.pixel_point(intr, r, c)
            cand = _Placed(len(placed) + 1, shape, float(u), float(v), float(rng.uniform(0, 2 * math.pi)))
            fp = cand.footprint()
            pts = np.concatenate([np.c_[fp, np.zeros(4)], np.c_[fp, np.full(4, shape.top)]])
            pr, pc = _project_table(table, intr, pts)
            if not (np.all(pr >= margin) and np.all(pr <= h - 1 - margin) and np.all(pc >= margin)
                    and np.all(pc <= w - 1 - margin)):
                continue
            gap = float(rng.uniform(0.003, 0.02))
            if any(_sat_overlap(cand.footprint(gap), p.footprint()) for p in placed):
                continue
            placed.append(cand)
            ok = True
            break
        if not ok and len(placed) >= lo:
            break
    return placed


def _table_material(rng: np.random.Generator, table: Table) -> tuple[Material, str]:
    kind = str(rng.choice(TABLE_KINDS, p=[0.3, 0.2, 0.25, 0.1, 0.15]))
    seed = int(rng.integers(2 ** 31))
    if kind == "wood":
        base = np.array([0.62, 0.43, 0.26]) * rng.uniform(0.7, 1.25) + rng.normal(0, 0.03, 3)
        c1, c2 = base, base * rng.uniform(0.6, 0.8)
        m = Material("wood", srgb_to_linear(c1), srgb_to_linear(c2), scale=float(rng.uniform(0.004, 0.012)),
                     angle=float(rng.uniform(0, math.pi)), spec=float(rng.uniform(0.05, 0.25)), shininess=30.0,
                     seed=seed, variation=0.08)
    elif kind == "cloth":
        c = random_colour(rng) * 0.8 + 0.1
        m = Material("cloth", srgb_to_linear(c), srgb_to_linear(c * 0.8), spec=0.01, shininess=4.0, seed=seed,
                     angle=float(rng.uniform(0, math.pi)), variation=0.12)
    elif kind == "board":
        g = rng.uniform(0.75, 0.97)
        c = np.clip(np.array([g, g, g]) + rng.normal(0, 0.02, 3), 0, 1)
        m = Material("board", srgb_to_linear(c), srgb_to_linear(c), spec=float(rng.uniform(0.02, 0.15)),
                     shininess=15.0, seed=seed, variation=0.05)
    elif kind == "mat":
        c = np.array([0.15, 0.35, 0.25]) * rng.uniform(0.6, 1.3) if rng.random() < 0.6 else \
            np.array([0.12, 0.13, 0.16]) * rng.uniform(0.8, 1.5)
        m = Material("mat", srgb_to_linear(c), srgb_to_linear(np.clip(c + 0.35, 0, 1)), spec=0.05, shininess=10.0,
                     angle=float(rng.uniform(0, math.pi)), seed=seed, variation=0.04)
    else:
        g = rng.uniform(0.06, 0.25)
        c = np.clip(np.array([g, g, g * rng.uniform(0.9, 1.15)]), 0, 1)
        m = Material("board", srgb_to_linear(c), srgb_to_linear(c), spec=float(rng.uniform(0.05, 0.3)),
                     shininess=20.0, seed=seed, variation=0.1)
    m.origin = table.P0.copy()
    m.R = table.R
    return m, kind


def _hand_candidate(rng: np.random.Generator, cfg: SyntheticConfig, table: Table, intr: Intrinsics,
                    placed: list[_Placed], placement: str) -> tuple[HandModel, dict]:
    """Pose and place one hand (+ arm) in table coordinates."""
    segs, ells, pts, params = sample_hand(rng)
    target = placed[int(rng.integers(len(placed)))]
    tc = np.array([target.u, target.v])
    h, w = intr.height, intr.width
    border = str(rng.choice(["bottom", "right", "left", "top"], p=[0.4, 0.22, 0.22, 0.16]))
    t = rng.uniform(0.1, 0.9)
    er, ec = {"bottom": (h - 1, t * (w - 1)), "top": (0, t * (w - 1)), "left": (t * (h - 1), 0),
              "right": (t * (h - 1), w - 1)}[border]
    entry = table.pixel_point(intr, er, ec)
    up = np.array([0.0, 0.0, 1.0])
    tip_local = pts[5]  # middle fingertip, hand frame

    def unit(v: np.ndarray) -> np.ndarray:
        return v / max(float(np.linalg.norm(v)), 1e-9)

    arm_dir = unit(tc - entry)
    if placement == "over":
        R_o = _rz(target.yaw)[:2, :2]
        # over one end of the object, so part of it stays graspable
        off = R_o @ (np.array(target.shape.half) * np.array([rng.choice([-1.0, 1.0]) * rng.uniform(0.4, 1.0),
                                                              rng.uniform(-0.5, 0.5)]))
        anchor = tc + off
        frac = float(rng.uniform(0.6, 1.0))
    elif placement == "next":
        if rng.random() < 0.55:  # fingertips approach the object
            anchor = tc - arm_dir * (target.extent_along(arm_dir) + rng.uniform(0.002, 0.025))
            frac = 1.0
        else:  # palm beside it
            perp = np.array([-arm_dir[1], arm_dir[0]]) * (1 if rng.random() < 0.5 else -1)
            anchor = tc + perp * (target.extent_along(perp) + rng.uniform(0.04, 0.06))
            frac = float(rng.uniform(0.3, 0.6))
    else:
        ang = rng.uniform(0, 2 * math.pi)
        anchor = tc + np.array([math.cos(ang), math.sin(ang)]) * rng.uniform(0.05, 0.14)
        frac = float(rng.uniform(0.3, 0.9))
    arm_dir = unit(anchor - entry)
    pitch = math.radians(rng.uniform(-5, 30))
    roll = math.radians(rng.uniform(-25, 25) if rng.random() < 0.7 else rng.choice([-1, 1]) * rng.uniform(50, 95))
    a3 = np.array([arm_dir[0], arm_dir[1], 0.0])
    x_h = math.cos(pitch) * a3 - math.sin(pitch) * up
    y0 = unit(cross3(up, x_h))
    z0 = cross3(x_h, y0)
    y_h = math.cos(roll) * y0 + math.sin(roll) * z0
    z_h = cross3(x_h, y_h)
    R = np.stack([x_h, y_h, z_h], axis=1)
    anchor_off = R @ (frac * tip_local)
    wrist = np.array([anchor[0] - anchor_off[0], anchor[1] - anchor_off[1], 0.0])
    arm_len = float(np.linalg.norm(wrist[:2] - entry)) + 0.25
    rise = math.radians(rng.uniform(5, 25))
    upper = rise + math.radians(rng.uniform(5, 25))
    sleeve = float(rng.uniform(0.05, 0.3)) if rng.random() < 0.5 else None
    scale = float(params["scale"])
    # desired lowest point of the hand ('over': of the hand parts above the object)
    if placement == "over":
        clearance = float(rng.uniform(0.0, 0.005)) if rng.random() < 0.35 else float(rng.uniform(0.005, 0.04))
        bottom = target.shape.top + clearance
    elif placement == "next":
        bottom = float(rng.uniform(0.0, 0.02))
    else:
        bottom = float(rng.uniform(0.01, 0.15))
    fp_target = target.footprint(0.01)
    for _ in range(6):
        hand = pose_in_table(segs, ells, pts, wrist, R, a3, rise, upper, scale, sleeve, arm_len)
        b = bottom
        if placement == "over":
            tprims = [p for p in hand._base_primitives() if not p.part.startswith(("arm", "sleeve"))]
            above = [p for p in tprims if _inside(fp_target, p.c[:2])]
            ref = min(-p.support(np.array([0.0, 0.0, -1.0])) for p in (above or tprims))
            shift = b - ref
            shift = max(shift, -hand.min_height())  # never below the table
        else:  # do not sink into objects under the hand
            hp = hand.hand_points[:, :2]
            for p in placed:
                fp_c = np.array([p.u, p.v])
                if np.min(np.linalg.norm(hp - fp_c, axis=1)) < max(p.shape.half) + 0.02:
                    if placement == "hover" or p is not target:
                        b = max(b, p.shape.top + 0.01)
            shift = b - hand.min_height()
        hand = hand.translated(np.array([0.0, 0.0, shift]))
        # keep every hand/arm point farther than 0.3 m from the camera
        prims = [table.prim_to_world(p) for p in hand._base_primitives()]
        zmin = min(-p.support(np.array([0.0, 0.0, -1.0])) for p in prims)
        if zmin >= 0.31:
            break
        rise *= 0.5
        upper *= 0.5
        if rise < math.radians(2):
            bottom = max(0.0, bottom - 0.03)
    info = dict(params)
    info.update({"placement": placement, "target": int(target.label), "border": border,
                 "bottom_height": float(hand.min_height()), "sleeve": sleeve is not None,
                 "pitch_deg": math.degrees(pitch),
                 "roll_deg": math.degrees(roll)})
    return hand, info


def _inside(poly: np.ndarray, p: np.ndarray) -> bool:
    """Whether point ``p`` (2,) lies inside the convex quadrilateral ``poly`` (4,2) (either orientation)."""
    e = np.roll(poly, -1, axis=0) - poly
    w = np.asarray(p, np.float64)[None, :] - poly
    cr = e[:, 0] * w[:, 1] - e[:, 1] * w[:, 0]
    return bool((cr >= 0).all() or (cr <= 0).all())


def _project_grasps(obj: _Placed, table: Table, intr: Intrinsics) -> np.ndarray:
    """``(G, 4, 2)`` image rectangles of the grasp candidates of ``obj``."""
    from maqp.grasp.rectangles import grasps_to_rects

    gs = obj.shape.grasps
    if not gs:
        return np.zeros((0, 4, 2))
    R = _rz(obj.yaw)
    org = np.array([obj.u, obj.v, 0.0])
    cen = np.array([[g.x, g.y, g.z] for g in gs]) @ R.T + org
    ang = np.array([g.angle for g in gs])
    d = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], 1) @ R.T
    pd = np.stack([-np.sin(ang), np.cos(ang), np.zeros_like(ang)], 1) @ R.T
    op = np.array([g.opening for g in gs])[:, None]
    jw = np.array([g.jaw for g in gs])[:, None]
    pts = np.concatenate([cen, cen - d * op / 2, cen + d * op / 2, cen - pd * jw / 2, cen + pd * jw / 2])
    r, c = _project_table(table, intr, pts)
    r, c = r.reshape(5, -1), c.reshape(5, -1)
    drow, dcol = r[2] - r[1], c[2] - c[1]
    lengths = np.hypot(drow, dcol)
    angles = np.arctan2(-drow, dcol)
    widths = np.hypot(r[4] - r[3], c[4] - c[3])
    return grasps_to_rects(np.stack([r[0], c[0]], 1), angles, lengths, widths)


def _valid_rects(rects: np.ndarray, label: int, labels: np.ndarray) -> np.ndarray:
    """Keep rectangles inside the image, centred on their (visible) object, with no hand under them and no other
    object at the jaws."""
    if rects.shape[0] == 0:
        return np.zeros(0, bool)
    h, w = labels.shape
    inside = (rects[..., 0] >= 0).all(1) & (rects[..., 0] <= h - 1).all(1) & (rects[..., 1] >= 0).all(1) & \
             (rects[..., 1] <= w - 1).all(1)
    c = rects.mean(axis=1)
    # sample points over the rectangle: a = along the opening (p0 -> p1), b = along the jaw (p1 -> p2)
    a = np.linspace(0.0, 1.0, 9)
    b = np.linspace(0.0, 1.0, 3)
    p0, p1, p3 = rects[:, 0], rects[:, 1], rects[:, 3]
    grid = p0[:, None, None, :] + (p1 - p0)[:, None, None, :] * a[None, :, None, None] + \
        (p3 - p0)[:, None, None, :] * b[None, None, :, None]
    gr = np.clip(np.rint(grid[..., 0]).astype(int), 0, h - 1)
    gc = np.clip(np.rint(grid[..., 1]).astype(int), 0, w - 1)
    lab = labels[gr, gc]  # (N, 9, 3)
    no_hand = ~(lab < 0).any(axis=(1, 2))
    jaws = lab[:, [0, -1], :]
    no_other = ~((jaws > 0) & (jaws != label)).any(axis=(1, 2))
    cr = np.clip(np.rint(c[:, 0]).astype(int), 0, h - 1)
    cc = np.clip(np.rint(c[:, 1]).astype(int), 0, w - 1)
    on_obj = labels[cr, cc] == label
    # also the integer-truncated centre (what the pipeline uses)
    tr = np.clip(c[:, 0].astype(int), 0, h - 1)
    tc = np.clip(c[:, 1].astype(int), 0, w - 1)
    on_obj &= labels[tr, tc] == label
    return inside & no_hand & no_other & on_obj


# ---------------------------------------------------------------------------------------------------- main
def render_scene(seed: int, config: SyntheticConfig | None = None) -> SyntheticScene:
    """Render scene ``seed`` (a non-negative int): deterministic from ``(seed, config)``."""
    cfg = SyntheticConfig() if config is None else config
    if not isinstance(cfg, SyntheticConfig):
        raise ConfigError(f"config: expected a SyntheticConfig, got {type(cfg).__name__}")
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ConfigError(f"seed: expected a non-negative integer, got {seed!r}")
    r_cam, r_obj, r_hand, r_look, r_noise = (np.random.default_rng(s) for s in np.random.SeedSequence(int(seed))
                                              .spawn(5))
    intr = cfg.intrinsics
    dirs = intr.ray_directions()
    table, cam_info = _sample_table(r_cam, cfg, intr, dirs)
    placed = _place_objects(r_obj, cfg, table, intr)

    # appearance (fixed order of draws, independent of the hand)
    materials: list[Material] = []
    tile = fbm_tile(int(r_look.integers(2 ** 31)), 128)
    table_mat, table_kind = _table_material(r_look, table)
    materials.append(table_mat)
    obj_prims: list[Primitive] = []
    for p in placed:
        m0, m1 = sample_object_material(r_look)
        R_t = _rz(p.yaw)
        R_w = table.R @ R_t
        origin_w = table.to_world(np.array([[p.u, p.v, 0.0]]))[0]
        for m in (m0, m1):
            m.origin, m.R = origin_w, R_w
        materials += [m0, m1]
        local = place_object(p.shape, np.array([p.u, p.v, 0.0]), R_t, p.label, len(materials) - 2,
                             len(materials) - 1)
        obj_prims += [table.prim_to_world(q) for q in local]
    el = math.radians(r_look.uniform(35, 80))
    azl = r_look.uniform(0, 2 * math.pi)
    light = table.R @ np.array([math.cos(el) * math.cos(azl), math.cos(el) * math.sin(azl), math.sin(el)])
    light_rgb = np.clip(1.0 + r_look.normal(0, 0.05, 3), 0.8, 1.2) * r_look.uniform(0.65, 1.0)
    ambient = float(r_look.uniform(0.22, 0.45))
    shadow_strength = float(r_look.uniform(0.45, 0.85)) if cfg.shadows else 0.0
    exposure = float(r_look.uniform(0.85, 1.2))
    rgb_sigma = float(r_look.uniform(1.5, 4.0))

    want_hand = cfg.hands == "always" or (cfg.hands == "random" and r_hand.random() < cfg.hand_probability)
    hand_info: dict[str, Any] = {"present": False}
    prims = obj_prims
    rc: RayCast | None = None
    rects_all = np.zeros((0, 4, 2))
    rect_labels = np.zeros(0, np.int64)
    if want_hand and placed:
        weights = np.asarray(cfg.hand_placements, np.float64)
        placement = str(r_hand.choice(HAND_PLACEMENTS, p=weights / weights.sum()))
        skin, sleeve, nail, skin_info = skin_material(r_hand)
        materials += [skin, sleeve, nail]
        order = [placement, placement, placement, "next", "hover", "hover", "hover", "hover"]
        rc_obj = raycast(obj_prims, table, intr, dirs, normals=False)
        for attempt, pl in enumerate(order):
            hand, info = _hand_candidate(r_hand, cfg, table, intr, placed, pl)
            hprims = [table.prim_to_world(p) for p in hand.table_primitives(HAND_LABEL, len(materials) - 3,
                                                                             len(materials) - 2,
                                                                             len(materials) - 1)]
            cand_prims = obj_prims + hprims
            rc_c = raycast(hprims, table, intr, dirs, base=rc_obj, offset=len(obj_prims))
            labels_c = _labels(rc_c, cand_prims)
            rr, rl = _all_rects(placed, table, intr, labels_c)
            tgt = info["target"]
            if (labels_c == HAND_LABEL).any() and (rl == tgt).any():
                prims, rc, rects_all, rect_labels = cand_prims, rc_c, rr, rl
                hand_info = {"present": True, "attempts": attempt + 1, **info, **skin_info}
                # skin frame follows the hand
                for m in {id(skin): skin, id(sleeve): sleeve, id(nail): nail}.values():
                    m.origin, m.R = table.to_world(hand.hand_points[:1])[0], table.R
                break
    if rc is None:
        prims = obj_prims
        rc = raycast(prims, table, intr, dirs)
        labels = _labels(rc, prims)
        rects_all, rect_labels = _all_rects(placed, table, intr, labels)
    if rc.normals is None:
        add_normals(rc, prims, table, dirs)
    labels = _labels(rc, prims)
    hand_mask = labels == HAND_LABEL
    for m in materials:
        m.tile = tile

    lin = shade(rc, prims, materials, 0, table, dirs, light, light_rgb, ambient, shadow_strength)
    rgb = sensor_rgb(lin, r_noise, exposure, cfg.noise, rgb_sigma)
    mat_of_pid = np.array([p.material for p in prims] + [0], dtype=np.int32)
    dropout_of_mat = np.array([m.dropout for m in materials])
    dropout_map = dropout_of_mat[mat_of_pid[rc.pid]]
    depth_clean = np.where(np.isfinite(rc.t), rc.t, 0.0).astype(np.float32)
    depth = sensor_depth(rc.t, rc.normals, dirs, dropout_map, intr, r_noise, cfg.noise, DepthNoise())

    meta = {
        "seed": int(seed),
        "camera": {**cam_info, "intrinsics": intr.to_dict()},
        "table": {"kind": table_kind},
        "num_objects": len(placed),
        "objects": [{"label": p.label, "kind": p.shape.kind, "u": p.u, "v": p.v, "yaw": p.yaw,
                     "top": float(p.shape.top), "half_extents": [float(x) for x in p.shape.half],
                     "params": {k: (float(v) if isinstance(v, (float, np.floating)) else v)
                                for k, v in p.shape.params.items()},
                     "num_rects": int((rect_labels == p.label).sum())} for p in placed],
        "hand": to_jsonable(hand_info),
        "light": {"elevation_deg": math.degrees(el), "azimuth_deg": math.degrees(azl), "ambient": ambient},
        "config": to_jsonable(dataclasses.asdict(cfg)),
    }
    return SyntheticScene(rgb=rgb, depth=depth, depth_clean=depth_clean, rects=rects_all,
                          rect_labels=rect_labels, hand_mask=hand_mask, labels=labels, intrinsics=intr,
                          table_depth=float(cam_info["distance"]), metadata=meta)


def _labels(rc: RayCast, prims: list[Primitive]) -> np.ndarray:
    lab_of_pid = np.array([p.label for p in prims] + [0], dtype=np.int32)
    return lab_of_pid[rc.pid]


def _all_rects(placed: list[_Placed], table: Table, intr: Intrinsics, labels: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    rs, ls = [], []
    for p in placed:
        r = _project_grasps(p, table, intr)
        ok = _valid_rects(r, p.label, labels)
        rs.append(r[ok])
        ls.append(np.full(int(ok.sum()), p.label, np.int64))
    if not rs:
        return np.zeros((0, 4, 2)), np.zeros(0, np.int64)
    return np.concatenate(rs), np.concatenate(ls)


