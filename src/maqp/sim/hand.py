"""The simulated human hand and forearm, and its scripted approach–withdraw–approach motion (no MuJoCo here).

Hand frame (metres): origin at the wrist, x toward the fingertips, y toward the thumb (a right hand, palm down),
z up (the back of the hand). The hand is one rigid (mocap) body of capsules and a box: palm, four fingers slightly
curled down, a thumb, and a forearm + sleeve rising backwards out of the scene. It is kinematic: it follows its
script exactly and is never pushed. It collides with the gripper only (a touch is a failed trial), never with the
table or the objects: its trajectory is planned so that it stops ``gap_m`` (≤ 0.5 cm) short of the target object
(paper §V-A2: "the distance between the hand and this object remains within 0.5 cm, without making physical
contact").

The script (:class:`HandScript`), in seconds from the start of a trial::

    lead_in | approach | hold [+ hold] | withdraw | away [+ wait] | approach | hold [+ hold] | withdraw | (gone)
            \\_________ cycle 1 ________________/        \\_________ cycle 2 ______/

The person reacts to the robot (the harness supplies the conditions): the wait before the second approach lasts
until the robot is about to grasp (``second_trigger_m``), so the hand comes back exactly when an unprotected robot
would grasp next to it; and a hold lasts ``hold_s``, then until the robot has turned away (at most
``max_hold_s``), so an unprotected robot that keeps coming meets the hand.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from maqp.data.synth.hands import SKIN_TONES
from maqp.errors import ConfigError

__all__ = ["HandGeom", "HandSpec", "make_hand", "HandScript", "PHASES", "HAND_POSES", "smoothstep"]

#: script phases in order (``'gone'`` after the last withdrawal)
PHASES: tuple[str, ...] = ("lead_in", "approach1", "hold1", "withdraw1", "away1", "approach2", "hold2",
                           "withdraw2", "gone")

#: how the hand meets the object (:attr:`HandScript.pose`)
HAND_POSES: tuple[str, ...] = ("point", "over")

_SLEEVES = np.array([[0.15, 0.2, 0.35], [0.3, 0.3, 0.32], [0.5, 0.1, 0.12], [0.12, 0.3, 0.18], [0.75, 0.75, 0.78]])


@dataclass
class HandGeom:
    """A geom of the hand in the hand frame: a capsule ``fromto`` (6,) + radius, or a box ``pos`` + half ``size``."""

    name: str
    kind: str
    radius: float = 0.0
    fromto: tuple[float, ...] = ()
    pos: tuple[float, float, float] = (0.0, 0.0, 0.0)
    size: tuple[float, float, float] = (0.0, 0.0, 0.0)
    material: str = "skin"


@dataclass
class HandSpec:
    """A posed hand: geoms, skin and sleeve colours (RGBA), the scale it was built at."""

    geoms: list[HandGeom]
    skin_rgba: tuple[float, float, float, float]
    sleeve_rgba: tuple[float, float, float, float]
    scale: float
    info: dict = field(default_factory=dict)

    def reach_x(self) -> float:
        """How far the hand reaches forward of the wrist (the fingertips' x in the hand frame, metres)."""
        xs = [max(g.fromto[0], g.fromto[3]) + g.radius if g.kind == "capsule" else g.pos[0] + g.size[0]
              for g in self.geoms if g.name not in ("forearm", "sleeve")]
        return float(max(xs))

    def lowest_z(self) -> float:
        """The lowest z of any geom in the hand frame (metres; negative = below the wrist)."""
        zs = []
        for g in self.geoms:
            if g.kind == "capsule":
                zs.extend([g.fromto[2] - g.radius, g.fromto[5] - g.radius])
            else:
                zs.append(g.pos[2] - g.size[2])
        return float(min(zs))


def make_hand(rng: np.random.Generator, scale: float | None = None) -> HandSpec:
    """A hand of random size (scale U(0.9, 1.1)), skin tone (the synthetic data's palette) and sleeve colour."""
    s = float(rng.uniform(0.9, 1.1)) if scale is None else float(scale)
    if not (0.5 <= s <= 1.5):
        raise ConfigError(f"make_hand: scale must lie in [0.5, 1.5], got {scale!r}")
    t = float(rng.uniform(0, len(SKIN_TONES) - 1))
    k = int(math.floor(t))
    k1 = min(k + 1, len(SKIN_TONES) - 1)
    tone = SKIN_TONES[k] * (1 - (t - k)) + SKIN_TONES[k1] * (t - k)
    sleeve = _SLEEVES[int(rng.integers(len(_SLEEVES)))]
    curl = float(rng.uniform(0.05, 0.3))  # finger droop (radians)
    g: list[HandGeom] = []
    # palm: a flat box from the wrist to the knuckles
    g.append(HandGeom("palm", "box", pos=(0.046 * s, 0.0, 0.0), size=(0.046 * s, 0.041 * s, 0.012 * s)))
    # four fingers (index at +y, toward the thumb)
    lengths = (0.074, 0.082, 0.078, 0.064)
    for i, (y, L) in enumerate(zip((0.029, 0.010, -0.010, -0.029), lengths)):
        x0, z0 = 0.094 * s, -0.002 * s
        x1 = x0 + L * s * math.cos(curl)
        z1 = z0 - L * s * math.sin(curl)
        g.append(HandGeom(f"finger{i}", "capsule", radius=0.0085 * s,
                          fromto=(x0, y * s, z0, x1, y * s * 1.05, z1)))
    # thumb: from the base of the palm outwards and forwards
    g.append(HandGeom("thumb", "capsule", radius=0.0105 * s,
                      fromto=(0.028 * s, 0.040 * s, -0.004 * s, 0.078 * s, 0.074 * s, -0.010 * s)))
    # forearm (skin) and sleeve, rising backwards out of the scene
    g.append(HandGeom("forearm", "capsule", radius=0.027 * s,
                      fromto=(-0.01 * s, 0.0, 0.002 * s, -0.15 * s, 0.0, 0.05 * s)))
    g.append(HandGeom("sleeve", "capsule", radius=0.036 * s,
                      fromto=(-0.15 * s, 0.0, 0.05 * s, -0.40 * s, 0.0, 0.16 * s), material="sleeve"))
    return HandSpec(g, (float(tone[0]), float(tone[1]), float(tone[2]), 1.0),
                    (float(sleeve[0]), float(sleeve[1]), float(sleeve[2]), 1.0), s,
                    info={"skin_tone": t / (len(SKIN_TONES) - 1), "curl": curl})


def smoothstep(x: float) -> float:
    """0 → 1 cosine ramp on [0, 1] (clamped)."""
    x = min(1.0, max(0.0, float(x)))
    return 0.5 - 0.5 * math.cos(math.pi * x)


@dataclass
class HandScript:
    """The approach–withdraw–approach schedule and geometry of the hand (seconds, metres).

    Attributes:
        lead_in_s: the robot approaches alone first (Fig. 4 "initial approach").
        approach_s, hold_s, withdraw_s, away_s: one interference cycle (``away_s`` after the first only).
        cycles: number of approach–withdraw cycles (2 for DRD).
        gap_m: how close the hand stops to the target object (0 < gap ≤ 0.005: "within 0.5 cm, no contact").
        height_m: wrist height above the table at the hover pose; None = the lowest point of the hand 1.2 cm above
            the table.
        approach_deg: direction the hand moves in (degrees in the table plane, 0 = +x); None = from the far side
            (−90°, the hand moving toward −y) with ±``direction_jitter_deg`` per trial, first collision-free.
        retreat_m, rise_m: where the approach starts / the withdrawal ends, behind and above the hover pose.
        clearance_m: the hand's lowest point above the table at the hover pose (auto height).
        second_trigger_m: the second approach waits (after ``away_s``) until the robot is within this height of its
            grasp stand-off — the person reaches in again as the robot closes in (10 cm: still high enough for
            the network's crop to show neighbouring objects it could turn to); None = purely timed.
        max_wait_s: the longest such wait.
        max_hold_s: a hold lasts ``hold_s``, then goes on until the robot has turned away from the object (the
            harness decides), but at most ``max_hold_s`` in all; None = exactly ``hold_s``.
        pose: how the hand meets the object. ``'point'`` (default): fingertips first, stopping ``gap_m`` short of
            the object's side at table height. ``'over'``: the hand reaches over the object, its fingertips above
            the aim point (the robot's grasp centre) and its lowest point ``gap_m`` above the object — the fingers
            and part of the palm are then inside the network's centre crop, where in ``'point'`` only the
            fingertips reach it.
    """

    lead_in_s: float = 1.2
    approach_s: float = 1.0
    hold_s: float = 1.6
    withdraw_s: float = 0.8
    away_s: float = 1.6
    cycles: int = 2
    gap_m: float = 0.004
    height_m: float | None = None
    approach_deg: float | None = None
    direction_jitter_deg: float = 45.0
    retreat_m: float = 0.45
    rise_m: float = 0.25
    clearance_m: float = 0.012
    second_trigger_m: float | None = 0.10
    max_wait_s: float = 8.0
    max_hold_s: float | None = 5.0
    pose: str = "point"

    def __post_init__(self) -> None:
        if self.pose not in HAND_POSES:
            raise ConfigError(f"HandScript.pose must be one of {', '.join(HAND_POSES)}, got {self.pose!r}")
        if self.second_trigger_m is not None and not (isinstance(self.second_trigger_m, (int, float)) and
                                                      math.isfinite(self.second_trigger_m) and
                                                      self.second_trigger_m >= 0):
            raise ConfigError(f"HandScript.second_trigger_m must be a number >= 0 or None, got "
                              f"{self.second_trigger_m!r}")
        for name in ("lead_in_s", "approach_s", "hold_s", "withdraw_s", "away_s", "retreat_m", "rise_m",
                     "clearance_m", "direction_jitter_deg", "max_wait_s"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ConfigError(f"HandScript.{name} must be a number >= 0, got {v!r}")
        if self.max_hold_s is not None and not (isinstance(self.max_hold_s, (int, float)) and
                                                math.isfinite(self.max_hold_s) and self.max_hold_s >= 0):
            raise ConfigError(f"HandScript.max_hold_s must be a number >= 0 or None, got {self.max_hold_s!r}")
        if self.approach_s <= 0 or self.withdraw_s <= 0:
            raise ConfigError("HandScript.approach_s and withdraw_s must be > 0")
        if not (0.0 < float(self.gap_m) <= 0.005):
            raise ConfigError(f"HandScript.gap_m must lie in (0, 0.005] m (within 0.5 cm, no contact), got "
                              f"{self.gap_m!r}")
        if isinstance(self.cycles, bool) or int(self.cycles) != self.cycles or not (1 <= self.cycles <= 2):
            raise ConfigError(f"HandScript.cycles must be 1 or 2, got {self.cycles!r}")
        if self.height_m is not None and not (isinstance(self.height_m, (int, float)) and
                                              math.isfinite(self.height_m)):
            raise ConfigError(f"HandScript.height_m must be a number or None, got {self.height_m!r}")

    def jittered(self, rng: np.random.Generator, amount: float = 0.1) -> "HandScript":
        """A copy with every duration scaled by U(1 − amount, 1 + amount) (per-trial variation)."""
        import dataclasses

        kw = {n: getattr(self, n) * float(rng.uniform(1 - amount, 1 + amount))
              for n in ("lead_in_s", "approach_s", "hold_s", "withdraw_s", "away_s")}
        return dataclasses.replace(self, **kw)

    def phases(self) -> list[tuple[str, float, float]]:
        """``[(phase, t_start, t_end), ...]`` in order; the last (``'gone'``) ends at +inf."""
        out: list[tuple[str, float, float]] = []
        t = 0.0

        def seg(name: str, d: float) -> None:
            nonlocal t
            out.append((name, t, t + d))
            t += d

        seg("lead_in", self.lead_in_s)
        for c in range(1, int(self.cycles) + 1):
            seg(f"approach{c}", self.approach_s)
            seg(f"hold{c}", self.hold_s)
            seg(f"withdraw{c}", self.withdraw_s)
            if c < self.cycles:
                seg(f"away{c}", self.away_s)
        out.append(("gone", t, math.inf))
        return out

    def phase_at(self, t: float) -> tuple[str, float]:
        """(phase, progress in [0, 1]) at time ``t`` seconds."""
        for name, a, b in self.phases():
            if t < b:
                return name, (0.0 if not math.isfinite(b) else (t - a) / max(b - a, 1e-9))
        return "gone", 0.0  # pragma: no cover

    def window(self, phase: str) -> tuple[float, float]:
        """(t_start, t_end) of a phase; ConfigError for an unknown one."""
        for name, a, b in self.phases():
            if name == phase:
                return a, b
        raise ConfigError(f"HandScript has no phase {phase!r} (it has {[p[0] for p in self.phases()]})")

    def hover_fraction(self, t: float) -> float:
        """0 (withdrawn / parked) … 1 (at the hover pose) at time ``t``: the motion profile of the script."""
        name, x = self.phase_at(t)
        if name.startswith("approach"):
            return smoothstep(x)
        if name.startswith("hold"):
            return 1.0
        if name.startswith("withdraw"):
            return 1.0 - smoothstep(x)
        return 0.0

    def visible(self, t: float) -> bool:
        """True while the hand is on its way, hovering or withdrawing (not parked out of the scene)."""
        name, _ = self.phase_at(t)
        return name.startswith(("approach", "hold", "withdraw"))

    def to_dict(self) -> dict:
        import dataclasses

        return dataclasses.asdict(self)
