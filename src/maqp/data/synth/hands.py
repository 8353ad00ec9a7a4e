"""A kinematic human hand + forearm made of capsules and ellipsoids, with poses, skin tones and placements.

Hand frame (metres): origin at the wrist joint, ``x`` toward the fingertips, ``y`` toward the thumb (right hand;
mirrored for a left hand), ``z`` out of the back of the hand (up when the palm faces the table). Parts:

* palm: two flattened capsules side by side (a rounded-rectangle slab, ~8.5 × 9.5 × 2.8 cm at scale 1), a knuckle
  ridge capsule and an ellipsoidal thenar eminence;
* four fingers of three phalanges (flattened capsules, tapering), flexing toward the palm at MCP/PIP/DIP with a spread
  about the knuckle; a three-segment thumb with abduction and opposition;
* forearm and upper arm: a chain of widening flattened capsules from the wrist back out of the image, rising away
  from the table; optionally a sleeve (a thicker clothing-coloured capsule from some distance behind the wrist).

Poses: ``open`` (flat, spread), ``relaxed``, ``point`` (index extended), ``fist``, ``pinch`` (thumb tip to index
tip), ``grip`` (C-shaped, about to grasp). Sizes: an overall scale U(0.85, 1.12) (adult hands, wrist-to-fingertip
16–21 cm). Skin tones are interpolated along a light-to-dark palette with hue/brightness jitter; a few hands wear
gloves. All geometry is built in table coordinates ``(u, v, height)`` and mapped to the camera by the caller.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from maqp.data.synth.primitives import Primitive, cross3
from maqp.data.synth.render import Material, srgb_to_linear

__all__ = ["POSES", "HandModel", "sample_hand", "skin_material", "SKIN_TONES", "HAND_LABEL"]

#: label of hand / arm pixels in ``SyntheticScene.labels``.
HAND_LABEL = -1

POSES = ("open", "relaxed", "point", "fist", "pinch", "grip")

#: sRGB skin tones from light to dark (0-255).
SKIN_TONES = np.array([
    [250, 221, 200], [241, 194, 167], [226, 176, 140], [204, 145, 108], [175, 115, 80], [141, 90, 60],
    [110, 70, 46], [80, 52, 36], [60, 40, 30],
], dtype=np.float64) / 255.0
SKIN_TONES.setflags(write=False)

_GLOVES = np.array([[70, 110, 205], [115, 80, 170], [35, 35, 40], [232, 232, 226], [60, 160, 170]], np.float64) / 255
_GLOVES.setflags(write=False)


@dataclass
class _Seg:
    a: np.ndarray
    b: np.ndarray
    rw: float  # lateral radius
    rt: float  # thickness radius
    up: np.ndarray  # thickness direction (hand z)
    part: str
    material: int = 0
    taper: float = 1.0  # end radius / start radius (a round cone when != 1)


@dataclass
class HandModel:
    """A posed hand in table coordinates: ``segments`` (capsules), ``ellipsoids`` ``(centre, R, radii, part)``."""

    segments: list[_Seg]
    ellipsoids: list[tuple[np.ndarray, np.ndarray, np.ndarray, str]]
    params: dict = field(default_factory=dict)
    hand_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (K,3) palm/finger joint points
    _prims: list[Primitive] | None = field(default=None, repr=False)

    def translated(self, delta: np.ndarray) -> "HandModel":
        d = np.asarray(delta, np.float64)
        segs = [_Seg(s.a + d, s.b + d, s.rw, s.rt, s.up, s.part, s.material, s.taper) for s in self.segments]
        ells = [(c + d, R, r, p) for c, R, r, p in self.ellipsoids]
        out = HandModel(segs, ells, dict(self.params), self.hand_points + d)
        if self._prims is not None:
            out._prims = [p.translated(d) for p in self._prims]
        return out

    def _base_primitives(self) -> list[Primitive]:
        """Primitives with label 0 and materials skin = 0, sleeve = 1, nail = 2 (computed once per hand)."""
        if self._prims is None:
            self._prims = self._build_primitives()
        return self._prims

    def table_primitives(self, label: int, mat_skin: int, mat_sleeve: int, mat_nail: int | None = None
                         ) -> list[Primitive]:
        """The hand as primitives in table coordinates (map them with ``Table.prim_to_world``)."""
        mats = (mat_skin, mat_sleeve, mat_skin if mat_nail is None else mat_nail)
        return [Primitive(p.kind, p.c, p.R, p.s, label, mats[p.material], p.h, p.ri, p.fl, p.part, p.rb)
                for p in self._base_primitives()]

    def _build_primitives(self) -> list[Primitive]:
        label, mat_skin, mat_sleeve, mat_nail = 0, 0, 1, 2
        prims = []
        for s in self.segments:
            d = s.b - s.a
            ln = float(np.linalg.norm(d))
            x = d / max(ln, 1e-9)
            zz = s.up - (s.up @ x) * x
            nz = np.linalg.norm(zz)
            if nz < 1e-6:
                ref = np.array([1.0, 0.0, 0.0]) if abs(x[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
                zz = ref - (ref @ x) * x
                nz = np.linalg.norm(zz)
            zz = zz / nz
            y = cross3(zz, x)
            R = np.stack([x, y, zz], axis=1)
            kind = "capsule" if abs(s.taper - 1.0) < 1e-6 else "rcone"
            prims.append(Primitive(kind, (s.a + s.b) / 2, R, np.array([s.rw, s.rw, s.rt]), label=label,
                                   material=mat_sleeve if s.material == 1 else mat_skin, h=ln / 2 / s.rw,
                                   part=s.part, rb=float(s.taper)))
        for c, R, r, part in self.ellipsoids:
            mat = mat_nail if (part == "nail" and mat_nail is not None) else mat_skin
            prims.append(Primitive("sphere", c, R, r, label=label, material=mat, part=part))
        return prims

    def min_height(self, include_arm: bool = False) -> float:
        """Lowest table height of the hand (arm and sleeve excluded unless ``include_arm``)."""
        down = np.array([0.0, 0.0, -1.0])
        return float(min(-p.support(down) for p in self._base_primitives()
                         if include_arm or not p.part.startswith(("arm", "sleeve"))))

    def max_height(self) -> float:
        """Highest table height of the hand and arm."""
        return float(max(p.support(np.array([0.0, 0.0, 1.0])) for p in self._base_primitives()))


def _nail(a: np.ndarray, b: np.ndarray, r: float, rt: float, up: np.ndarray) -> tuple:
    """A fingernail: a flat ellipsoid on the back of the distal phalanx ``a -> b`` (tip radius r, thickness rt)."""
    d = (b - a) / max(float(np.linalg.norm(b - a)), 1e-9)
    z = up - (up @ d) * d
    z = z / max(float(np.linalg.norm(z)), 1e-9)
    R = np.stack([d, cross3(z, d), z], axis=1)
    ln = float(np.linalg.norm(b - a))
    c = b - d * (0.3 * ln) + z * (rt * 0.78)
    return (c, R, np.array([0.42 * ln, 0.68 * r, 0.3 * rt]), "nail")


def _pose_angles(pose: str, rng: np.random.Generator) -> tuple[np.ndarray, dict]:
    """Per-finger (index, middle, ring, little) flexion angles (MCP, PIP, DIP) in radians + thumb settings."""
    u = rng.uniform
    deg = np.deg2rad
    if pose == "open":
        f = np.stack([u(-8, 12, 4), u(0, 12, 4), u(0, 10, 4)], 1)
        th = dict(abd=u(45, 75), down=u(5, 25), flex=(u(0, 10), u(0, 15), u(0, 15)))
        spread = u(8, 18)
    elif pose == "relaxed":
        f = np.stack([u(15, 40, 4), u(20, 50, 4), u(10, 30, 4)], 1)
        f[:, :] += np.array([0, 3, 6, 10])[:, None]
        th = dict(abd=u(30, 55), down=u(15, 35), flex=(u(5, 20), u(10, 30), u(10, 30)))
        spread = u(3, 10)
    elif pose == "point":
        f = np.stack([u(70, 90, 4), u(85, 105, 4), u(45, 70, 4)], 1)
        f[0] = [u(-5, 15), u(0, 15), u(0, 10)]
        th = dict(abd=u(10, 30), down=u(30, 50), flex=(u(20, 35), u(30, 50), u(20, 40)))
        spread = u(2, 8)
    elif pose == "fist":
        f = np.stack([u(70, 92, 4), u(85, 110, 4), u(45, 70, 4)], 1)
        th = dict(abd=u(5, 25), down=u(35, 55), flex=(u(25, 40), u(35, 55), u(20, 40)))
        spread = u(0, 4)
    elif pose == "pinch":
        f = np.stack([u(40, 70, 4), u(50, 90, 4), u(30, 60, 4)], 1)
        f[0] = [u(30, 50), u(35, 60), u(15, 35)]
        th = dict(abd=u(30, 50), down=u(35, 55), flex=(u(15, 30), u(15, 35), u(10, 25)), pinch=True)
        spread = u(0, 6)
    else:  # grip: C shape
        f = np.stack([u(25, 45, 4), u(30, 50, 4), u(15, 35, 4)], 1)
        th = dict(abd=u(50, 75), down=u(30, 50), flex=(u(5, 20), u(10, 25), u(5, 20)))
        spread = u(2, 10)
    th["abd"], th["down"] = deg(th["abd"]), deg(th["down"])
    th["flex"] = tuple(deg(np.array(th["flex"])))
    th["spread"] = deg(spread)
    return deg(f), th


def _build_hand(scale: float, pose: str, rng: np.random.Generator) -> tuple[list[_Seg], list, np.ndarray, dict]:
    """The hand in the hand frame (right hand)."""
    s = scale
    Lp, Wp, Tp = 0.095 * s, 0.085 * s, 0.028 * s * rng.uniform(0.9, 1.1)
    z = np.array([0.0, 0.0, 1.0])
    segs: list[_Seg] = []
    ells: list = []
    # palm slab: two side-by-side flattened capsules along x + knuckle ridge + thenar
    rw = Wp / 4 * 1.12
    for y in (-Wp / 4, Wp / 4):
        segs.append(_Seg(np.array([rw * 0.7, y, 0.0]), np.array([Lp - rw * 0.8, y, 0.0]), rw, Tp / 2, z, "palm"))
    rk = 0.012 * s
    segs.append(_Seg(np.array([Lp - rk * 1.1, -Wp / 2 + rk * 1.3, 0.001]), np.array([Lp - rk * 0.9, Wp / 2 - rk * 1.5,
                                                                                    0.001]), rk, Tp / 2 * 0.95, z,
                     "palm"))
    ells.append((np.array([0.36 * Lp, 0.24 * Wp, -0.18 * Tp]), np.eye(3), np.array([0.036 * s, 0.024 * s, 0.016 * s]),
                 "thenar"))
    # wrist stub (inside the forearm start)
    segs.append(_Seg(np.array([-0.02 * s, 0.0, 0.0]), np.array([0.02 * s, 0.0, 0.0]), 0.029 * s, 0.019 * s, z,
                     "palm"))
    flex, th = _pose_angles(pose, rng)
    base_x = Lp * np.array([0.98, 1.0, 0.97, 0.9])
    base_y = Wp * np.array([0.36, 0.12, -0.12, -0.35])
    lengths = np.array([0.046, 0.029, 0.022]) * s
    fac = np.array([0.92, 1.0, 0.95, 0.76]) * rng.uniform(0.95, 1.05, 4)
    radii = np.array([0.0093, 0.0093, 0.0088, 0.0078]) * s
    spread_dir = np.array([1.0, 0.3, -0.3, -1.0]) * th["spread"] + rng.normal(0, np.deg2rad(2), 4)
    points = []
    names = ("index", "middle", "ring", "little")
    for k in range(4):
        rb = radii[k]
        p = np.array([base_x[k] - rb * 0.9, base_y[k], 0.1 * Tp])
        d0 = np.array([np.cos(spread_dir[k]), np.sin(spread_dir[k]), 0.0])
        phi = 0.0
        for j in range(3):
            phi += flex[k, j]
            d = np.cos(phi) * d0 - np.sin(phi) * z
            q = p + lengths[j] * fac[k] * d
            taper = (1.0, 0.93, 0.87, 0.8)
            r = rb * taper[j]
            # thickness direction: perpendicular to d within the finger plane (rotates with the flexion)
            up = np.sin(phi) * d0 + np.cos(phi) * z
            segs.append(_Seg(p.copy(), q.copy(), r, r * 0.86, up, f"{names[k]}{j}", taper=taper[j + 1] / taper[j]))
            if j == 2:
                ells.append(_nail(p, q, r * taper[3] / taper[2], r * 0.86 * taper[3] / taper[2], up))
            points.append(q)
            p = q
    # thumb
    tb = np.array([0.18 * Lp, 0.40 * Wp, -0.3 * Tp])
    abd, down = th["abd"], th["down"]
    d_t = np.array([np.cos(abd) * np.cos(down), np.sin(abd) * np.cos(down), -np.sin(down)])
    t_len = np.array([0.042, 0.032, 0.026]) * s * rng.uniform(0.95, 1.05)
    t_rad = np.array([0.0135, 0.0108, 0.0098]) * s
    if th.get("pinch"):
        target = points[2]  # index fingertip
        opp = target - tb
        opp /= np.linalg.norm(opp)
    else:
        opp = np.array([0.35, -0.75, -0.55])
        opp /= np.linalg.norm(opp)
    o_perp = opp - (opp @ d_t) * d_t
    o_perp /= max(np.linalg.norm(o_perp), 1e-9)
    p = tb
    phi = 0.0
    for j in range(3):
        phi += th["flex"][j]
        if th.get("pinch"):
            # aim the chain at the index fingertip
            rem = points[2] - p
            dist_rem = np.linalg.norm(rem)
            d = rem / max(dist_rem, 1e-9)
            d = 0.6 * d + 0.4 * (np.cos(phi) * d_t + np.sin(phi) * o_perp)
            d /= np.linalg.norm(d)
            step = min(t_len[j], max(dist_rem - t_rad[2] * 0.8, 0.004)) if j == 2 else t_len[j]
        else:
            d = np.cos(phi) * d_t + np.sin(phi) * o_perp
            step = t_len[j]
        q = p + step * d
        upv = cross3(d, cross3(z, d))
        upv = upv / np.linalg.norm(upv) if np.linalg.norm(upv) > 1e-6 else z
        t_end = t_rad[j + 1] if j < 2 else t_rad[2] * 0.88
        segs.append(_Seg(p.copy(), q.copy(), t_rad[j], t_rad[j] * 0.85, upv, f"thumb{j}", taper=t_end / t_rad[j]))
        if j == 2:
            ells.append(_nail(p, q, t_end, t_end * 0.85, upv))
        points.append(q)
        p = q
    params = {"pose": pose, "scale": float(s), "palm_length": float(Lp), "palm_width": float(Wp),
              "finger_flexion_deg": np.rad2deg(flex).round(1).tolist()}
    return segs, ells, np.array(points), params


def sample_hand(rng: np.random.Generator, pose: str | None = None) -> tuple[list[_Seg], list, np.ndarray, dict]:
    """A posed right/left hand in the hand frame: (segments, ellipsoids, key points, params)."""
    if pose is None:
        pose = str(rng.choice(POSES, p=[0.2, 0.22, 0.14, 0.14, 0.14, 0.16]))
    scale = float(rng.uniform(0.85, 1.12))
    segs, ells, pts, params = _build_hand(scale, pose, rng)
    left = bool(rng.random() < 0.3)
    if left:
        flip = np.array([1.0, -1.0, 1.0])
        segs = [_Seg(s.a * flip, s.b * flip, s.rw, s.rt, s.up * flip, s.part, s.material, s.taper) for s in segs]
        ells = [(c * flip, R, r, p) for c, R, r, p in ells]
        pts = pts * flip
    params["left"] = left
    return segs, ells, pts, params


def pose_in_table(segs: list[_Seg], ells: list, pts: np.ndarray, wrist: np.ndarray, R: np.ndarray,
                  arm_dir: np.ndarray, arm_rise: float, upper_rise: float, scale: float, sleeve_from: float | None,
                  arm_length: float) -> HandModel:
    """Place the hand (frame rotation ``R``: hand axes in table coordinates, wrist at ``wrist``) and build the arm
    going back along ``-arm_dir`` (unit, in the table plane), rising by ``arm_rise`` / ``upper_rise`` radians."""
    out = [_Seg(wrist + R @ s.a, wrist + R @ s.b, s.rw, s.rt, R @ s.up, s.part, s.material, s.taper) for s in segs]
    ells_t = [(wrist + R @ c, R @ Rl, r, p) for c, Rl, r, p in ells]
    up = np.array([0.0, 0.0, 1.0])
    back = -arm_dir * np.cos(arm_rise) + up * np.sin(arm_rise)
    back_u = -arm_dir * np.cos(upper_rise) + up * np.sin(upper_rise)
    fore = 0.26 * scale
    # arm stations: distance from the wrist, radius (lateral, thickness)
    dists = [0.0, 0.07 * scale, 0.16 * scale, fore]
    rads = [(0.027, 0.019), (0.031, 0.023), (0.036, 0.029), (0.04, 0.034)]
    pts_arm = [wrist + back * d for d in dists]
    upper_len = max(arm_length - fore, 0.05)
    dists.append(fore + upper_len)
    rads.append((0.048, 0.044))
    pts_arm.append(pts_arm[-1] + back_u * upper_len)
    for k in range(len(dists) - 1):
        a, b = pts_arm[k], pts_arm[k + 1]
        (r0w, _), (r1w, _) = rads[k], rads[k + 1]
        thick_dir = cross3(b - a, cross3(up, b - a))
        thick_dir = thick_dir / max(np.linalg.norm(thick_dir), 1e-9)
        d0, d1 = dists[k], dists[k + 1]
        flat = 0.78
        if sleeve_from is not None and d1 > sleeve_from:
            if d0 < sleeve_from:
                f = (sleeve_from - d0) / (d1 - d0)
                m = a + (b - a) * f
                rm = r0w + (r1w - r0w) * f
                out.append(_Seg(a, m, r0w * scale, r0w * flat * scale, thick_dir, f"arm{k}", taper=rm / r0w))
                a, r0w = m, rm
            out.append(_Seg(a, b, r0w * 1.2 * scale, r0w * flat * 1.25 * scale, thick_dir, f"sleeve{k}",
                            material=1, taper=r1w / r0w))
        else:
            out.append(_Seg(a, b, r0w * scale, r0w * flat * scale, thick_dir, f"arm{k}", taper=r1w / r0w))
    return HandModel(out, ells_t, {}, wrist + pts @ R.T)


def skin_material(rng: np.random.Generator) -> tuple[Material, Material, Material, dict]:
    """(skin or glove material, sleeve material, nail material, info)."""
    t = rng.uniform(0, len(SKIN_TONES) - 1)
    k = int(np.floor(t))
    k1 = min(k + 1, len(SKIN_TONES) - 1)
    tone = SKIN_TONES[k] * (1 - (t - k)) + SKIN_TONES[k1] * (t - k)
    tone = np.clip(tone * rng.uniform(0.92, 1.06) + rng.normal(0, 0.015, 3), 0, 1)
    glove = bool(rng.random() < 0.08)
    info = {"skin_tone": float(t / (len(SKIN_TONES) - 1)), "glove": glove}
    if glove:
        c = _GLOVES[int(rng.integers(len(_GLOVES)))]
        skin = Material("skin", srgb_to_linear(c), srgb_to_linear(c), spec=float(rng.uniform(0.1, 0.4)),
                        shininess=25.0, wrap=0.15, seed=int(rng.integers(2 ** 31)), dropout=0.1, variation=0.05)
    else:
        skin = Material("skin", srgb_to_linear(tone), srgb_to_linear(tone), spec=float(rng.uniform(0.05, 0.18)),
                        shininess=float(rng.uniform(8, 20)), wrap=0.35, seed=int(rng.integers(2 ** 31)),
                        dropout=0.05 if t > 6 else 0.0, variation=0.1)
    from maqp.data.synth.shapes import random_colour

    cc = random_colour(rng)
    sleeve = Material(str(rng.choice(["cloth", "plain", "stripes"])), srgb_to_linear(cc),
                      srgb_to_linear(cc * rng.uniform(0.5, 0.9)), scale=float(rng.uniform(0.005, 0.02)),
                      spec=0.02, shininess=5.0, wrap=0.2, seed=int(rng.integers(2 ** 31)), variation=0.08)
    if glove:
        nail = skin
    else:
        nc = np.clip(tone * 0.55 + np.array([0.93, 0.78, 0.74]) * 0.45, 0, 1)
        nail = Material("skin", srgb_to_linear(nc), srgb_to_linear(nc), spec=0.35, shininess=40.0, wrap=0.2,
                        seed=skin.seed + 7, variation=0.03)
    return skin, sleeve, nail, info
