"""Object shapes (as unions of primitives in an object frame) and their geometric grasp candidates.

Object frame: origin on the table at the footprint centre, ``x``/``y`` in the table plane (``x`` = the long axis),
``z`` = height above the table. Each shape also returns antipodal grasp candidates in that frame: centre
``(x, y, z)`` (z = the surface height there, so the projected centre lies on the visible top), opening direction
``angle`` (radians in the x-y plane), ``opening`` = extent across the grasp axis + a margin, ``jaw`` = jaw size
(metres). Sizes (metres): footprints 3–20 cm, heights 1–10 cm; every shape has a graspable axis narrower than the
maximum opening.
"""

from __future__ import annotations

import colorsys
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np

from maqp.data.synth.primitives import Primitive, cross3
from maqp.data.synth.render import Material, srgb_to_linear

__all__ = ["SHAPES", "ShapePart", "GraspSpec", "ObjectShape", "sample_shape", "sample_object_material",
           "place_object", "random_colour"]

#: shape kinds and their default sampling weights (read-only).
SHAPES: Mapping[str, float] = MappingProxyType({
    "box": 0.2, "lying_cylinder": 0.12, "standing_cylinder": 0.1, "ellipsoid": 0.12, "l_shape": 0.09,
    "t_shape": 0.08, "tool": 0.12, "mug": 0.08, "bottle": 0.09,
})

_STAND = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])  # canonical x -> local z
_STAND.setflags(write=False)


@dataclass
class ShapePart:
    kind: str
    c: np.ndarray
    R: np.ndarray
    s: np.ndarray
    h: float = 0.0
    ri: float = 0.8
    fl: float = -0.8
    part: str = ""
    material: int = 0  # 0 = the object's main material, 1 = its secondary material


@dataclass
class GraspSpec:
    x: float
    y: float
    z: float
    angle: float
    opening: float
    jaw: float


@dataclass
class ObjectShape:
    kind: str
    parts: list[ShapePart]
    grasps: list[GraspSpec]
    half: tuple[float, float]  # footprint half extents (x, y) of the local bounding rectangle
    top: float
    params: dict = field(default_factory=dict)


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _axis_frame(direction: np.ndarray) -> np.ndarray:
    """Rotation whose first column is ``direction``."""
    d = np.asarray(direction, np.float64)
    d = d / np.linalg.norm(d)
    ref = np.array([0.0, 0.0, 1.0]) if abs(d[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    b = cross3(d, ref)
    b /= np.linalg.norm(b)
    c = cross3(d, b)
    return np.stack([d, b, c], axis=1)


def _box(cx, cy, L, W, H, yaw=0.0, part="", material=0) -> ShapePart:
    return ShapePart("box", np.array([cx, cy, H / 2]), _rz(yaw), np.array([L / 2, W / 2, H / 2]), part=part,
                     material=material)


def _jaw(rng: np.random.Generator, opening: float) -> float:
    return float(np.clip(rng.uniform(0.4, 0.8) * opening, 0.012, 0.035))


#: version of the grasp labelling rules, recorded in ``scenes.json`` (``labels``): 1 = maqp 0.1 (3-6 sparse grasps per
#: segment, rounded tool heads never and box heads half the time labelled); 2 = maqp 0.2 (dense segments, every
#: tool head that fits the gripper). The rendered images are the same under both.
LABELS_VERSION = 2

#: along a graspable segment, neighbouring grasp centres are at most this fraction of their jaw size apart
LINE_SPACING_JAW = 0.5


def _line_grasps(rng, x0, x1, y, z, across_angle, extent, n, margin, max_open, zfun=None, extent_fun=None):
    """Grasps across a graspable segment from (x0, y) to (x1, y) (rotated later by the caller if needed).

    ``n`` grasps (evenly spaced, random angle jitter and jaw size) are drawn, then the segment is filled in
    between neighbours (centres at most :data:`LINE_SPACING_JAW` × jaw apart, angle and jaw interpolated, the
    opening recomputed from ``extent_fun``), so that every point along a graspable handle is covered by a label as
    a human annotator would mark it; the filling draws no random numbers (the scene's other draws are unchanged).
    """
    def make(x: float, angle: float, jaw: float) -> GraspSpec | None:
        ext = extent if extent_fun is None else extent_fun(x)
        opening = ext + margin
        if opening > max_open or ext <= 0:
            return None
        zz = z if zfun is None else zfun(x)
        return GraspSpec(float(x), float(y), float(zz), float(angle), float(opening), float(jaw))

    drawn = []
    xs = np.linspace(x0, x1, n) if n > 1 else np.array([(x0 + x1) / 2])
    for x in xs:
        ext = extent if extent_fun is None else extent_fun(x)
        if ext + margin > max_open or ext <= 0:
            continue
        angle = float(across_angle + rng.normal(0, 0.03))
        drawn.append(make(float(x), angle, _jaw(rng, ext + margin)))
    out = drawn[:1]
    for a, b in zip(drawn[:-1], drawn[1:]):
        k = int(np.ceil(abs(b.x - a.x) / (LINE_SPACING_JAW * min(a.jaw, b.jaw)))) - 1
        for t in np.linspace(0.0, 1.0, k + 2)[1:-1]:
            g = make(a.x + t * (b.x - a.x), a.angle + t * (b.angle - a.angle), a.jaw + t * (b.jaw - a.jaw))
            if g is not None:
                out.append(g)
        out.append(b)
    return out


def _transform_grasps(grasps: list[GraspSpec], yaw: float, dx: float, dy: float) -> list[GraspSpec]:
    c, s = np.cos(yaw), np.sin(yaw)
    return [GraspSpec(c * g.x - s * g.y + dx, s * g.x + c * g.y + dy, g.z, g.angle + yaw, g.opening, g.jaw)
            for g in grasps]


def sample_shape(kind: str, rng: np.random.Generator, max_open: float = 0.10) -> ObjectShape:
    """Sample one object of ``kind`` (see :data:`SHAPES`) with its grasp candidates."""
    u = rng.uniform
    margin = float(u(0.008, 0.02))
    n_along = int(rng.integers(3, 6))
    if kind == "box":
        L = u(0.05, 0.20)
        W = u(0.03, min(L, max_open - 0.025))
        H = u(0.01, 0.08)
        parts = [_box(0, 0, L, W, H)]
        jaw = _jaw(rng, W + margin)
        hx = max(L / 2 - jaw / 2 - 0.003, 0.0)
        g = _line_grasps(rng, -hx, hx, 0.0, H, np.pi / 2, W, n_along, margin, max_open)
        if L + margin <= max_open:  # also across the long axis
            hy = max(W / 2 - _jaw(rng, L) / 2 - 0.003, 0.0)
            g += [GraspSpec(0.0, float(y), H, float(rng.normal(0, 0.03)), L + margin, _jaw(rng, L + margin))
                  for y in np.linspace(-hy, hy, int(rng.integers(1, 3)))]
        return ObjectShape(kind, parts, g, (L / 2, W / 2), H, {"L": L, "W": W, "H": H})
    if kind == "lying_cylinder":
        r = u(0.01, 0.04)
        L = u(max(0.06, 3 * r), 0.20)
        parts = [ShapePart("cylinder", np.array([0, 0, r]), np.eye(3), np.array([L / 2, r, r]))]
        jaw = _jaw(rng, 2 * r + margin)
        hx = max(L / 2 - jaw / 2 - 0.003, 0.0)
        g = _line_grasps(rng, -hx, hx, 0.0, 2 * r, np.pi / 2, 2 * r, n_along + 1, margin, max_open)
        return ObjectShape(kind, parts, g, (L / 2, r), 2 * r, {"r": r, "L": L})
    if kind == "standing_cylinder":
        r = u(0.015, min(0.045, (max_open - margin) / 2))
        H = u(0.03, 0.10)
        parts = [ShapePart("cylinder", np.array([0, 0, H / 2]), _STAND, np.array([H / 2, r, r]))]
        k = int(rng.integers(3, 7))
        a0 = u(0, np.pi)
        g = [GraspSpec(0.0, 0.0, H, float(a0 + j * np.pi / k), 2 * r + margin, _jaw(rng, 2 * r + margin))
             for j in range(k)]
        return ObjectShape(kind, parts, g, (r, r), H, {"r": r, "H": H})
    if kind == "ellipsoid":
        a = u(0.025, 0.09)
        b = u(0.015, min(a, (max_open - margin) / 2))
        c = u(0.008, 0.035)
        parts = [ShapePart("sphere", np.array([0, 0, c]), np.eye(3), np.array([a, b, c]))]
        if a / b > 1.25:
            ext = lambda x: 2 * b * np.sqrt(max(1 - (x / a) ** 2, 0.0))  # noqa: E731
            zf = lambda x: c + c * np.sqrt(max(1 - (x / a) ** 2, 0.0))  # noqa: E731
            g = _line_grasps(rng, -0.5 * a, 0.5 * a, 0.0, 2 * c, np.pi / 2, 2 * b, n_along + 1, margin, max_open,
                             zfun=zf, extent_fun=ext)
        else:
            k = int(rng.integers(3, 6))
            a0 = u(0, np.pi)
            g = []
            for j in range(k):
                th = a0 + j * np.pi / k
                # extent of the ellipse across direction th (through the centre)
                ext = 2.0 / np.sqrt((np.cos(th) / a) ** 2 + (np.sin(th) / b) ** 2)
                if ext + margin <= max_open:
                    g.append(GraspSpec(0.0, 0.0, 2 * c, float(th), ext + margin, _jaw(rng, ext + margin)))
        return ObjectShape(kind, parts, g, (a, b), 2 * c, {"a": a, "b": b, "c": c})
    if kind in ("l_shape", "t_shape"):
        w1 = u(0.02, 0.045)
        w2 = u(0.02, 0.045)
        H = u(0.01, 0.05)
        L1 = u(0.08, 0.16)
        L2 = u(0.05, 0.12)
        if kind == "l_shape":
            # arm 1 along x over [0, L1] at y in [0, w1]; arm 2 along y over [w1, w1 + L2] at x in [0, w2]
            parts = [_box(L1 / 2, w1 / 2, L1, w1, H), _box(w2 / 2, w1 + L2 / 2, w2, L2, H)]
            xmin, xmax, ymin, ymax = 0.0, L1, 0.0, w1 + L2
            g = _line_grasps(rng, w2 + 0.015, L1 - 0.012, w1 / 2, H, np.pi / 2, w1, n_along, margin, max_open)
            g += _transform_grasps(
                _line_grasps(rng, w1 + 0.015, w1 + L2 - 0.012, -w2 / 2, H, np.pi / 2, w2, n_along, margin,
                             max_open), np.pi / 2, 0.0, 0.0)
        else:
            # bar along y (length L1) at x in [L2, L2 + w1]; stem along x over [0, L2], width w2, centred on y = 0
            parts = [_box(L2 + w1 / 2, 0.0, w1, L1, H), _box(L2 / 2, 0.0, L2, w2, H)]
            xmin, xmax, ymin, ymax = 0.0, L2 + w1, -L1 / 2, L1 / 2
            g = _line_grasps(rng, 0.012, L2 - 0.012, 0.0, H, np.pi / 2, w2, n_along, margin, max_open)
            side = _line_grasps(rng, w2 / 2 + 0.012, L1 / 2 - 0.012, -(L2 + w1 / 2), H, np.pi / 2, w1, 2, margin,
                                max_open)
            g += _transform_grasps(side, np.pi / 2, 0.0, 0.0)
            g += _transform_grasps(side, -np.pi / 2, 2 * (L2 + w1 / 2), 0.0)
        cx, cy = (xmin + xmax) / 2, (ymin + ymax) / 2
        for p in parts:
            p.c = p.c - np.array([cx, cy, 0.0])
        g = [GraspSpec(q.x - cx, q.y - cy, q.z, q.angle, q.opening, q.jaw) for q in g]
        return ObjectShape(kind, parts, g, ((xmax - xmin) / 2, (ymax - ymin) / 2), H,
                           {"w1": w1, "w2": w2, "L1": L1, "L2": L2, "H": H})
    if kind == "tool":
        rh = u(0.006, 0.013)
        Lh = u(0.08, 0.15)
        hl = u(0.02, 0.05)   # head length (along x)
        hw = u(0.035, 0.09)  # head width (across)
        hh = u(max(0.012, 2 * rh), 0.04)
        flat = rng.random() < 0.35
        if flat:  # flat handle (spatula / knife-like)
            parts = [_box(0, 0, Lh, 2 * rh * 1.4, rh * 1.2, part="handle")]
            z_handle = rh * 1.2
        else:
            parts = [ShapePart("cylinder", np.array([0, 0, rh]), np.eye(3), np.array([Lh / 2, rh, rh]),
                               part="handle")]
            z_handle = 2 * rh
        head_kind = "sphere" if rng.random() < 0.3 else "box"
        hx = Lh / 2 + hl / 2 - 0.004
        if head_kind == "box":
            parts.append(ShapePart("box", np.array([hx, 0, hh / 2]), np.eye(3), np.array([hl / 2, hw / 2, hh / 2]),
                                   part="head", material=1))
        else:
            parts.append(ShapePart("sphere", np.array([hx, 0, hh / 2]), np.eye(3), np.array([hl / 2 + 0.01, hw / 2,
                                                                                             hh / 2]),
                                   part="head", material=1))
        width_h = 2 * rh * (1.4 if flat else 1.0)
        jaw = _jaw(rng, width_h + margin)
        g = _line_grasps(rng, -Lh / 2 + jaw / 2 + 0.005, Lh / 2 - jaw / 2 - 0.012, 0.0, z_handle, np.pi / 2, width_h,
                         n_along + 1, margin, max_open)
        # The head is graspable across its width whenever that fits the gripper (box or rounded head alike).
        # Up to maqp 0.1 only half of the box heads (a coin flip) and no rounded head were labelled, which taught
        # the networks that a graspable head was a miss. The coin is still drawn (and its old branch keeps its
        # random jaw) so that every other random draw, hence every rendered image, is unchanged.
        coin = rng.random() if (head_kind == "box" and hw + margin <= max_open) else None
        if hw + margin <= max_open:
            jaw_h = _jaw(rng, hw + margin) if coin is not None and coin < 0.5 else float(
                np.clip(0.6 * (hw + margin), 0.012, min(0.035, hl + 0.01)))
            g.append(GraspSpec(hx, 0.0, hh, np.pi / 2, hw + margin, jaw_h))
        x0, x1 = -Lh / 2, hx + hl / 2 + (0.01 if head_kind == "sphere" else 0.0)
        cx = (x0 + x1) / 2
        for p in parts:
            p.c = p.c - np.array([cx, 0.0, 0.0])
        g = [GraspSpec(q.x - cx, q.y, q.z, q.angle, q.opening, q.jaw) for q in g]
        return ObjectShape(kind, parts, g, ((x1 - x0) / 2, max(hw / 2, rh)), max(hh, z_handle),
                           {"handle_r": rh, "handle_len": Lh, "head": head_kind, "flat": flat})
    if kind == "mug":
        R = u(0.03, min(0.045, (max_open - margin) / 2))
        H = u(0.06, 0.10)
        wall = u(0.003, 0.007)
        parts = [ShapePart("cup", np.array([0, 0, H / 2]), _STAND, np.array([H / 2, R, R]), ri=(R - wall) / R,
                           fl=-1 + 2 * u(0.006, 0.015) / H, part="body")]
        rh = u(0.005, 0.008)
        reach = u(0.018, 0.03)
        zt, zb = 0.82 * H, u(0.2, 0.35) * H
        xo = R + reach
        segs = [((R - 0.004, 0, zt), (xo, 0, zt)), ((xo, 0, zt), (xo, 0, zb)), ((xo, 0, zb), (R - 0.004, 0, zb))]
        for a, b in segs:
            a, b = np.array(a), np.array(b)
            d = b - a
            ln = np.linalg.norm(d)
            parts.append(ShapePart("capsule", (a + b) / 2, _axis_frame(d), np.array([rh, rh, rh]),
                                   h=ln / 2 / rh, part="handle"))
        k = int(rng.integers(2, 5))
        a0 = u(0, np.pi)
        g = [GraspSpec(0.0, 0.0, H, float(a0 + j * np.pi / k), 2 * R + margin, _jaw(rng, 2 * R + margin))
             for j in range(k)]
        m2 = u(0.006, 0.012)
        g.append(GraspSpec(R + reach * 0.6, 0.0, zt + rh, np.pi / 2, 2 * rh + m2, _jaw(rng, 2 * rh + m2) * 0.7))
        # centre the footprint (body + handle)
        x0, x1 = -R, xo + rh
        cx = (x0 + x1) / 2
        for p in parts:
            p.c = p.c - np.array([cx, 0.0, 0.0])
        g = [GraspSpec(q.x - cx, q.y, q.z, q.angle, q.opening, q.jaw) for q in g]
        return ObjectShape(kind, parts, g, ((x1 - x0) / 2, R), H + 0.0, {"R": R, "H": H})
    if kind == "bottle":
        r = u(0.02, 0.04)
        L = u(0.09, 0.17)
        rn = r * u(0.35, 0.55)
        Ln = u(0.025, 0.06)
        parts = [ShapePart("cylinder", np.array([0, 0, r]), np.eye(3), np.array([L / 2, r, r]), part="body"),
                 ShapePart("sphere", np.array([L / 2, 0, r]), np.eye(3), np.array([0.35 * r + 0.005, r * 0.97,
                                                                                   r * 0.97]), part="shoulder"),
                 ShapePart("cylinder", np.array([L / 2 + Ln / 2 + 0.25 * r, 0, r]), np.eye(3),
                           np.array([Ln / 2 + 0.25 * r, rn, rn]), part="neck", material=1)]
        jaw = _jaw(rng, 2 * r + margin)
        g = _line_grasps(rng, -L / 2 + jaw / 2 + 0.004, L / 2 - jaw / 2 - 0.004, 0.0, 2 * r, np.pi / 2, 2 * r,
                         n_along, margin, max_open)
        g.append(GraspSpec(L / 2 + 0.25 * r + Ln * 0.6, 0.0, r + rn, np.pi / 2, 2 * rn + margin,
                           _jaw(rng, 2 * rn + margin) * 0.8))
        x0, x1 = -L / 2, L / 2 + Ln + 0.5 * r
        cx = (x0 + x1) / 2
        for p in parts:
            p.c = p.c - np.array([cx, 0.0, 0.0])
        g = [GraspSpec(q.x - cx, q.y, q.z, q.angle, q.opening, q.jaw) for q in g]
        return ObjectShape(kind, parts, g, ((x1 - x0) / 2, r), 2 * r, {"r": r, "L": L})
    raise ValueError(f"unknown shape kind {kind!r}; expected one of {sorted(SHAPES)}")


def random_colour(rng: np.random.Generator) -> np.ndarray:
    """An sRGB colour in [0,1]³: saturated, pastel or neutral (black/grey/white)."""
    kind = rng.random()
    hue = rng.random()
    if kind < 0.5:
        sat, val = rng.uniform(0.45, 0.95), rng.uniform(0.3, 0.95)
    elif kind < 0.78:
        sat, val = rng.uniform(0.08, 0.45), rng.uniform(0.35, 0.95)
    else:
        sat, val = rng.uniform(0.0, 0.08), rng.choice([rng.uniform(0.06, 0.25), rng.uniform(0.3, 0.95)])
    return np.array(colorsys.hsv_to_rgb(hue, sat, val))


def sample_object_material(rng: np.random.Generator) -> tuple[Material, Material]:
    """The (main, secondary) materials of an object: colours, texture kind, specularity, depth dropout."""
    c1 = random_colour(rng)
    c2 = random_colour(rng)
    if np.abs(c1 - c2).sum() < 0.3:
        c2 = 1.0 - c1
    tex = rng.choice(["plain", "plain", "stripes", "checker", "noise", "blobs"], p=[0.25, 0.15, 0.15, 0.1, 0.2, 0.15])
    shiny = rng.random() < 0.3
    spec = float(rng.uniform(0.25, 0.6)) if shiny else float(rng.uniform(0.02, 0.12))
    blobs = np.zeros((0, 5))
    if tex == "blobs":
        nb = int(rng.integers(1, 5))
        blobs = np.stack([rng.uniform(-0.04, 0.04, nb), rng.uniform(-0.02, 0.02, nb), rng.uniform(0.004, 0.02, nb),
                          rng.uniform(0.003, 0.012, nb), rng.uniform(0, np.pi, nb)], axis=1)
    lum = float(c1 @ np.array([0.3, 0.59, 0.11]))
    dropout = (0.35 if lum < 0.12 else 0.0) + (0.2 if spec > 0.4 else 0.0)
    seed = int(rng.integers(2 ** 31))
    main = Material(str(tex), srgb_to_linear(c1), srgb_to_linear(c2), scale=float(rng.uniform(0.006, 0.03)),
                    angle=float(rng.uniform(0, np.pi)), spec=spec, shininess=float(rng.uniform(8, 60)), seed=seed,
                    blobs=blobs, dropout=dropout, variation=float(rng.uniform(0.02, 0.1)))
    c3 = random_colour(rng) if rng.random() < 0.7 else c1 * rng.uniform(0.4, 0.8)
    second = Material("plain", srgb_to_linear(c3), srgb_to_linear(c3), spec=spec, shininess=main.shininess,
                      seed=seed + 1, dropout=dropout, variation=0.04)
    return main, second


def place_object(shape: ObjectShape, origin: np.ndarray, R: np.ndarray, label: int, mat0: int, mat1: int
                 ) -> list[Primitive]:
    """World primitives of ``shape`` in the object frame (``origin`` (3,), rotation ``R`` columns = x, y, up)."""
    prims = []
    for p in shape.parts:
        prims.append(Primitive(p.kind, origin + R @ p.c, R @ p.R, p.s, label=label,
                               material=mat0 if p.material == 0 else mat1, h=p.h, ri=p.ri, fl=p.fl, part=p.part))
    return prims
