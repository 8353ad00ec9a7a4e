"""Convex solid primitives and exact, vectorised ray casting against them.

Every primitive is a canonical solid mapped to the camera frame by an affine map: a world point ``x`` has canonical
coordinates ``q = A (x - c)`` with ``A = diag(1/s) Rᵀ`` (``R``: 3×3 rotation whose columns are the canonical axes in
the camera frame, ``s``: per-axis scales, ``c``: centre). Canonical solids:

* ``box``: ``|q_i| <= 1``;
* ``sphere``: ``|q| <= 1`` (an ellipsoid once scaled);
* ``cylinder``: ``q_y² + q_z² <= 1, |q_x| <= 1`` (axis along canonical x, flat caps);
* ``capsule``: points within 1 of the segment ``q_x ∈ [-h, h]`` (axis along x; ``s_y != s_z`` flattens it);
* ``rcone``: a round cone (tapered capsule): the convex hull of the unit sphere at ``(-h, 0, 0)`` and the sphere of
  radius ``rb`` at ``(+h, 0, 0)`` (fingers and arms);
* ``cup``: an open cup / mug body, axis along x from the bottom ``q_x = -1`` to the rim ``q_x = +1``, outer radius 1,
  inner radius ``ri``, inner floor at ``q_x = fl``.

A ray ``x = o + t d`` maps to ``q = q0 + t e`` with the same ``t`` (affine maps keep the parameter), so the hit ``t``
of the canonical test is the world ``t``; with ``d_z = 1`` it is the z depth. Normals map with ``Aᵀ``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Primitive", "KINDS", "intersect", "cross3"]

KINDS = ("box", "sphere", "cylinder", "capsule", "rcone", "cup")
_EPS = 1e-9


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of two 3-vectors (much faster than ``np.cross`` for single vectors)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


@dataclass(eq=False)
class Primitive:
    """One solid: ``kind``, centre ``c`` (3,), rotation ``R`` (3,3) (columns = canonical axes), scales ``s`` (3,).

    ``label``: scene label of the pixels it wins (object id ≥ 1, hand < 0); ``material``: index into the scene's
    material list; ``h``: capsule half-length (canonical units); ``ri``/``fl``: cup inner radius / floor.
    """

    kind: str
    c: np.ndarray
    R: np.ndarray
    s: np.ndarray
    label: int = 0
    material: int = 0
    h: float = 0.0
    ri: float = 0.8
    fl: float = -0.8
    part: str = ""
    rb: float = 1.0
    A: np.ndarray = field(init=False, repr=False)
    M: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"unknown primitive kind {self.kind!r}; expected one of {KINDS}")
        self.c = np.asarray(self.c, np.float64).reshape(3)
        self.R = np.asarray(self.R, np.float64).reshape(3, 3)
        self.s = np.asarray(self.s, np.float64).reshape(3)
        self.A = (self.R / self.s[None, :]).T  # diag(1/s) R^T
        self.M = self.R * self.s[None, :]  # R diag(s): canonical -> world

    # ------------------------------------------------------------------ bounds
    def canonical_corners(self) -> np.ndarray:
        """``(8, 3)`` corners of the canonical bounding box."""
        if self.kind == "capsule":
            x0, x1, r = -1.0 - self.h, 1.0 + self.h, 1.0
        elif self.kind == "rcone":
            r = max(1.0, self.rb)
            x0, x1 = -self.h - 1.0, self.h + self.rb
        else:
            x0, x1, r = -1.0, 1.0, 1.0
        return np.array([[x, y, z] for x in (x0, x1) for y in (-r, r) for z in (-r, r)])

    def world_corners(self) -> np.ndarray:
        """``(8, 3)`` camera-frame corners of the (oriented) bounding box."""
        return self.c[None, :] + self.canonical_corners() @ self.M.T

    def support(self, direction: np.ndarray) -> float:
        """``max_{x in solid} direction · x`` (exact for every kind)."""
        n = np.asarray(direction, np.float64)
        w = self.M.T @ n  # canonical direction
        if self.kind == "box":
            sup = np.abs(w).sum()
        elif self.kind == "sphere":
            sup = np.linalg.norm(w)
        elif self.kind in ("cylinder", "cup"):
            sup = abs(w[0]) + np.hypot(w[1], w[2])
        elif self.kind == "rcone":
            nw = np.linalg.norm(w)
            sup = max(-self.h * w[0] + nw, self.h * w[0] + self.rb * nw)
        else:  # capsule
            sup = self.h * abs(w[0]) + np.linalg.norm(w)
        return float(n @ self.c + sup)

    def bounding_sphere(self) -> tuple[np.ndarray, float]:
        r = float(np.linalg.norm(self.world_corners() - self.c[None, :], axis=1).max())
        return self.c, r

    def translated(self, delta: np.ndarray) -> "Primitive":
        """A copy moved by ``delta`` (3,)."""
        return Primitive(self.kind, self.c + np.asarray(delta, np.float64), self.R, self.s, self.label,
                         self.material, self.h, self.ri, self.fl, self.part, self.rb)

    def to_canonical(self, points: np.ndarray) -> np.ndarray:
        """``(N, 3)`` world points -> canonical coordinates."""
        return (np.asarray(points, np.float64) - self.c[None, :]) @ self.A.T


def _quadratic_yz(q0: np.ndarray, e: np.ndarray, radius2: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Roots of ``(q0y + t ey)² + (q0z + t ez)² = radius2``: (t_in, t_out, has_roots); parallel rays inside -> ±inf."""
    a = e[:, 1] ** 2 + e[:, 2] ** 2
    b = 2.0 * (q0[:, 1] * e[:, 1] + q0[:, 2] * e[:, 2])
    cc = q0[:, 1] ** 2 + q0[:, 2] ** 2 - radius2
    disc = b * b - 4.0 * a * cc
    par = a < 1e-14
    ok = (disc >= 0) & ~par
    sq = np.sqrt(np.where(ok, disc, 0.0))
    a2 = np.where(par, 1.0, 2.0 * a)
    t_in = np.where(ok, (-b - sq) / a2, np.inf)
    t_out = np.where(ok, (-b + sq) / a2, -np.inf)
    inside_par = par & (cc <= 0)
    t_in = np.where(inside_par, -np.inf, t_in)
    t_out = np.where(inside_par, np.inf, t_out)
    return t_in, t_out, ok | inside_par


def _slab(q0: np.ndarray, e: np.ndarray, lo: float, hi: float) -> tuple[np.ndarray, np.ndarray]:
    ee = np.where(np.abs(e) < 1e-14, 1e-14, e)
    t1 = (lo - q0) / ee
    t2 = (hi - q0) / ee
    return np.minimum(t1, t2), np.maximum(t1, t2)


def _sphere_hit(q0: np.ndarray, e: np.ndarray, center_x: float = 0.0) -> np.ndarray:
    qx = q0[:, 0] - center_x
    a = (e * e).sum(1)
    b = 2.0 * (qx * e[:, 0] + q0[:, 1] * e[:, 1] + q0[:, 2] * e[:, 2])
    cc = qx * qx + q0[:, 1] ** 2 + q0[:, 2] ** 2 - 1.0
    disc = b * b - 4.0 * a * cc
    ok = disc >= 0
    t = (-b - np.sqrt(np.where(ok, disc, 0.0))) / (2.0 * a)
    return np.where(ok & (t > _EPS), t, np.inf)


def intersect(prim: Primitive, dirs: np.ndarray, origins: np.ndarray | None = None,
              want_normals: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """First hit of rays ``origins + t · dirs`` with ``prim``.

    dirs: ``(N, 3)``; origins: ``(N, 3)`` or None (the camera centre). Returns ``t`` ``(N,)`` (``inf`` = miss; rays
    starting inside the solid report a miss) and unit world normals ``(N, 3)`` (or None). Rays that miss a cheap
    bounding solid (an infinite cylinder about the axis, or a sphere) skip the exact test.
    """
    e = dirs @ prim.A.T
    if origins is None:
        q0 = np.broadcast_to((-prim.c) @ prim.A.T, e.shape)
    else:
        q0 = (origins - prim.c[None, :]) @ prim.A.T
    n = e.shape[0]
    if prim.kind in ("capsule", "rcone", "cylinder", "cup"):
        r2 = max(1.0, prim.rb) ** 2 if prim.kind == "rcone" else 1.0
        a = e[:, 1] * e[:, 1] + e[:, 2] * e[:, 2]
        b = q0[:, 1] * e[:, 1] + q0[:, 2] * e[:, 2]
        c = q0[:, 1] * q0[:, 1] + q0[:, 2] * q0[:, 2] - r2 * 1.0001
        cand = b * b - a * c >= 0
    else:
        r2 = 3.0001 if prim.kind == "box" else 1.0001
        a = (e * e).sum(1)
        b = (q0 * e).sum(1)
        c = (q0 * q0).sum(1) - r2
        cand = b * b - a * c >= 0
    t = np.full(n, np.inf)
    nw = np.zeros((n, 3)) if want_normals else None
    idx = np.flatnonzero(cand)
    if idx.size == 0:
        return t, nw
    full = idx.size == n
    ts, nc = _intersect_canonical(prim, q0 if full else q0[idx], e if full else e[idx], want_normals)
    if full:
        t = ts
    else:
        t[idx] = ts
    if not want_normals:
        return t, None
    nn = nc @ prim.A  # A^T n  (row form)
    nrm = np.sqrt((nn * nn).sum(1))[:, None]
    nn = nn / np.where(nrm > 0, nrm, 1.0)
    if full:
        nw = nn
    else:
        nw[idx] = nn
    return t, nw


def _intersect_canonical(prim: Primitive, q0: np.ndarray, e: np.ndarray, want_normals: bool
                         ) -> tuple[np.ndarray, np.ndarray | None]:
    """Hits in canonical coordinates: ``t`` and unnormalised canonical normals."""
    kind = prim.kind
    nc = None
    n = e.shape[0]
    if kind == "box":
        tmin, tmax = _slab(q0, e, -1.0, 1.0)
        tn = tmin.max(1)
        tf = tmax.min(1)
        t = np.where((tn <= tf) & (tn > _EPS), tn, np.inf)
        if want_normals:
            ax = tmin.argmax(1)
            nc = np.zeros((n, 3))
            nc[np.arange(n), ax] = -np.sign(e[np.arange(n), ax])
    elif kind == "sphere":
        t = _sphere_hit(q0, e)
        if want_normals:
            nc = q0 + np.where(np.isfinite(t), t, 0.0)[:, None] * e
    elif kind == "cylinder":
        t_in, t_out, _ = _quadratic_yz(q0, e, 1.0)
        xs_in, xs_out = _slab(q0[:, :1], e[:, :1], -1.0, 1.0)
        xs_in, xs_out = xs_in[:, 0], xs_out[:, 0]
        tn = np.maximum(t_in, xs_in)
        tf = np.minimum(t_out, xs_out)
        t = np.where((tn <= tf) & (tn > _EPS), tn, np.inf)
        if want_normals:
            tt = np.where(np.isfinite(t), t, 0.0)
            q = q0 + tt[:, None] * e
            cap = xs_in > t_in
            nc = np.where(cap[:, None], np.stack([-np.sign(e[:, 0]), np.zeros(n), np.zeros(n)], 1),
                          np.stack([np.zeros(n), q[:, 1], q[:, 2]], 1))
    elif kind == "capsule":
        h = prim.h
        t_in, _, _ = _quadratic_yz(q0, e, 1.0)
        x_in = q0[:, 0] + np.where(np.isfinite(t_in), t_in, 0.0) * e[:, 0]
        t_c = np.where(np.isfinite(t_in) & (np.abs(x_in) <= h) & (t_in > _EPS), t_in, np.inf)
        t_a = _sphere_hit(q0, e, -h)
        t_b = _sphere_hit(q0, e, h)
        t = np.minimum(t_c, np.minimum(t_a, t_b))
        if want_normals:
            tt = np.where(np.isfinite(t), t, 0.0)
            q = q0 + tt[:, None] * e
            axis_x = np.clip(q[:, 0], -h, h)
            nc = q.copy()
            nc[:, 0] -= axis_x
    elif kind == "rcone":
        t, nc = _rcone(prim, q0, e, want_normals)
    else:  # cup
        t, nc = _cup(prim, q0, e, want_normals)
    return t, nc


def _cup(prim: Primitive, q0: np.ndarray, e: np.ndarray, want_normals: bool):
    """Open cup: outer wall + rim annulus + inner wall + inner floor (see module docstring)."""
    n = e.shape[0]
    ri, fl = prim.ri, prim.fl
    zeros = np.zeros(n)
    # solid outer cylinder (entry)
    t_in, t_out, _ = _quadratic_yz(q0, e, 1.0)
    xs_in, xs_out = _slab(q0[:, :1], e[:, :1], -1.0, 1.0)
    xs_in, xs_out = xs_in[:, 0], xs_out[:, 0]
    tn = np.maximum(t_in, xs_in)
    tf = np.minimum(t_out, xs_out)
    t_outer = np.where((tn <= tf) & (tn > _EPS), tn, np.inf)
    tt = np.where(np.isfinite(t_outer), t_outer, 0.0)
    q = q0 + tt[:, None] * e
    rho2 = q[:, 1] ** 2 + q[:, 2] ** 2
    cap = xs_in > t_in  # entered through a flat cap
    top = cap & (q[:, 0] > 0)
    into_cavity = np.isfinite(t_outer) & top & (rho2 < ri * ri)
    # inside the cavity: exit of the inner cylinder or the floor plane
    ti_in, ti_out, _ = _quadratic_yz(q0, e, ri * ri)
    ee0 = np.where(np.abs(e[:, 0]) < 1e-14, -1e-14, e[:, 0])
    t_floor = (fl - q0[:, 0]) / ee0
    t_floor = np.where(t_floor > t_outer, t_floor, np.inf)
    x_wall = q0[:, 0] + np.where(np.isfinite(ti_out), ti_out, 0.0) * e[:, 0]
    t_wall = np.where(np.isfinite(ti_out) & (ti_out > t_outer) & (x_wall >= fl), ti_out, np.inf)
    t_cav = np.minimum(t_floor, t_wall)
    t = np.where(into_cavity, t_cav, t_outer)
    nc = None
    if want_normals:
        base_n = np.where(cap[:, None], np.stack([-np.sign(e[:, 0]), zeros, zeros], 1),
                          np.stack([zeros, q[:, 1], q[:, 2]], 1))
        tc = np.where(np.isfinite(t_cav), t_cav, 0.0)
        qc = q0 + tc[:, None] * e
        cav_n = np.where((t_floor <= t_wall)[:, None], np.stack([np.ones(n), zeros, zeros], 1),
                         np.stack([zeros, -qc[:, 1], -qc[:, 2]], 1))
        nc = np.where(into_cavity[:, None], cav_n, base_n)
    return t, nc


def _rcone(prim: Primitive, q0: np.ndarray, e: np.ndarray, want_normals: bool):
    """Round cone (after I. Quilez's closed-form ray / rounded-cone intersection), for non-unit directions."""
    el = np.sqrt(e[:, 0] * e[:, 0] + e[:, 1] * e[:, 1] + e[:, 2] * e[:, 2])
    rd = e / el[:, None]
    h, ra, rb = prim.h, 1.0, prim.rb
    pa = np.array([-h, 0.0, 0.0])
    ba = np.array([2.0 * h, 0.0, 0.0])
    oa = q0 - pa
    ob = q0 - (pa + ba)
    rr = ra - rb
    m0 = 4.0 * h * h
    m1 = 2.0 * h * oa[:, 0]
    m2 = 2.0 * h * rd[:, 0]
    def dot(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        return u[:, 0] * v[:, 0] + u[:, 1] * v[:, 1] + u[:, 2] * v[:, 2]

    m3 = dot(rd, oa)
    m5 = dot(oa, oa)
    m6 = dot(ob, rd)
    m7 = dot(ob, ob)
    d2 = m0 - rr * rr
    k2 = d2 - m2 * m2
    k1 = d2 * m3 - m1 * m2 + m2 * rr * ra
    k0 = d2 * m5 - m1 * m1 + m1 * rr * ra * 2.0 - m0 * ra * ra
    hh = k1 * k1 - k0 * k2
    ok = hh >= 0
    k2s = np.where(np.abs(k2) < 1e-12, 1e-12, k2)
    tb = (-np.sqrt(np.where(ok, hh, 0.0)) - k1) / k2s
    y = m1 - ra * rr + tb * m2
    body = ok & (y > 0) & (y < d2) & (tb > _EPS)
    h1 = m3 * m3 - m5 + ra * ra
    h2 = m6 * m6 - m7 + rb * rb
    t1 = np.where(h1 > 0, -m3 - np.sqrt(np.maximum(h1, 0.0)), np.inf)
    t2 = np.where(h2 > 0, -m6 - np.sqrt(np.maximum(h2, 0.0)), np.inf)
    t1 = np.where(t1 > _EPS, t1, np.inf)
    t2 = np.where(t2 > _EPS, t2, np.inf)
    tc = np.minimum(t1, t2)
    tu = np.where(body, tb, np.where(ok, tc, np.inf))
    t = tu / el
    nc = None
    if want_normals:
        tt = np.where(np.isfinite(tu), tu, 0.0)[:, None]
        nb = d2[..., None] * (oa + tt * rd) - ba[None, :] * y[:, None] if np.ndim(d2) else \
            d2 * (oa + tt * rd) - ba[None, :] * y[:, None]
        na = oa + tt * rd
        nbb = ob + tt * rd
        ncap = np.where((t1 <= t2)[:, None], na, nbb)
        nc = np.where(body[:, None], nb, ncap)
    return t, nc
