"""Simulated peg-in-hole trials with ground-truth contact states (numpy only).

A cylindrical peg (radius ``R``, length ``L``) is held by the tool; its axis is
the tool +z axis ``a = Rot[:, 2]`` and its bottom-face centre is ``b = p + L a``.
The block's top face passes through the hole centre ``c`` with outward unit
normal ``n``; the hole is a cylinder of radius ``Rh > R`` along ``n`` into the
block, which is unbounded laterally. Heights are ``n . (x - c)``, radial
distances ``|(I - n n^T)(x - c)|``.

Contact states (labels ``1..4``):

1. **free** -- no contact. The free motion departs a contact pose along ``+n``,
   wanders 3-30 mm above the face with orientation changes and approaches the
   next contact pose along ``-n``. Next to a tilted entry (1 -> 3, 3 -> 1) the
   lower part of the tilted peg is already inside the hole, below the face level
   but touching nothing, for the last / first ~``2 R sin(theta) <= 0.05 R`` of the
   approach / departure: the entry starts and ends with ``A`` at the face level
   (``h = 0``), so a continuous motion cannot keep the whole peg above the face.
2. **face** -- the lowest bottom-rim point lies on the face, outside the hole
   (radial >= ``Rh + 0.5 mm``); tilt 3-25 deg.
3. **tilted entry** -- the highest rim point ``A`` (on the side toward which the
   bottom leans) is below the face and bears on the hole wall; nothing of the
   peg penetrates the block. Tilt between 1.5 deg and 0.85 of the largest tilt
   that avoids penetration at the opposite hole edge.
4. **inserted** -- the whole bottom rim is below the face, the axis is aligned
   with ``n`` within the clearance and the peg slides in and out.

Motion (per segment; durations: free 1-3 s, contact 1.5-4 s, snapped to the
sample grid): free -- departs along ``+n`` at 4-12 mm/s, lowest rim point 3-30 mm
above the face, tilt <= ~25 deg, speeds of a few cm/s; face -- tilt 3-25 deg
(interior targets 5-20 deg), contact point 0.5-15 mm outside the hole edge,
sliding 10-45 deg around it; tilted entry -- depth ``h`` of ``A`` 0 ... min(0.5 R,
cap) with the tilt range >= 1 deg at the cap, lean azimuth sweeping 20-60 deg,
mm/s speeds; inserted -- bottom depth 0 (next to free / face) or ~0.15-0.5 R (next
to a tilted entry) up to 1-3 R, tilt <= ~2 deg, lateral wobble <= 0.85 clearance.
Contact -> contact hand-overs are close but not continuous: 2 <-> 3 drops the
bottom by ``2 R sin(theta) + h`` (<= ~3 mm), 3 <-> 4 changes the tilt by < 1 deg,
4 -> 2 tilts the peg by 3 deg (tool jump ``~L sin 3 deg``, <= ~9.5 mm).

Contact-point flavours for states 2 and 3: ``"fixed"`` keeps the tool-frame angle
of the touching rim point constant over a segment, ``"moving"`` drifts it.

Everything is built from explicit constructions (see the ``_gen_*`` functions);
:func:`check_trial` verifies the clean poses by brute-force sampling of the peg
surface, independently of those constructions.

The public entry points are :class:`SimConfig`, :class:`PegHoleGeometry`,
:func:`simulate_trial`, :func:`simulate_clean`, :func:`simulate_many`,
:func:`random_sequence` and :func:`check_trial`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from .io import Trial, make_trial

__all__ = [
    "NOISE_PRESETS",
    "LIKELY_SEQUENCE",
    "ALLOWED_TRANSITIONS",
    "PegHoleGeometry",
    "SimConfig",
    "CheckReport",
    "random_sequence",
    "validate_sequence",
    "simulate_clean",
    "simulate_trial",
    "simulate_many",
    "check_trial",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
]

#: Noise presets: name -> (position std in metres, rotation std in radians).
NOISE_PRESETS: dict[str, tuple[float, float]] = {
    "low": (2e-5, math.radians(0.02)),
    "medium": (5e-5, math.radians(0.05)),
    "high": (2e-4, math.radians(0.2)),
}

#: The most likely segment sequence.
LIKELY_SEQUENCE: tuple[int, ...] = (1, 2, 3, 4, 1)

#: Allowed successors of each state (no self-transitions, never 2 -> 4).
ALLOWED_TRANSITIONS: dict[int, tuple[int, ...]] = {
    1: (2, 3, 4),
    2: (1, 3),
    3: (1, 2, 4),
    4: (1, 2, 3),
}

_DEG = math.pi / 180.0
_MM = 1e-3

# ----------------------------------------------------------------- motion ranges
#: face (state 2): tilt range of the peg axis from -n (rad)
FACE_TILT = (3.0 * _DEG, 25.0 * _DEG)
#: face: interior tilt targets (rad)
FACE_TILT_MID = (5.0 * _DEG, 20.0 * _DEG)
#: face: contact point keeps at least this much radial margin outside the hole (m)
FACE_EDGE_MARGIN = 0.5 * _MM
#: face: margin used at a boundary with a tilted entry (just outside the edge), m
FACE_EDGE_BOUNDARY = (0.55 * _MM, 0.8 * _MM)
#: face: margin of the contact point outside the edge elsewhere (m)
FACE_EDGE_FAR = (3.0 * _MM, 15.0 * _MM)
#: face: interior margin targets (m)
FACE_EDGE_MID = (2.0 * _MM, 12.0 * _MM)
#: face: amplitude of the operator's rocking of the peg on its rim (rad)
FACE_ROCK_AMP = (3.0 * _DEG, 4.5 * _DEG)
#: face: rocking frequency (Hz)
FACE_ROCK_HZ = (0.5, 1.0)
#: face: tilt at a face <-> tilted-entry boundary (rad)
FACE_ENTRY_TILT = (3.0 * _DEG, 4.0 * _DEG)

#: tilted entry (state 3): smallest tilt (rad)
ENTRY_TILT_MIN = 1.5 * _DEG
#: tilted entry: fraction of the largest penetration-free tilt that is never exceeded
ENTRY_TILT_FRACTION = 0.85
#: tilted entry: the depth cap keeps at least this much tilt range above the minimum
ENTRY_TILT_SPAN = 1.0 * _DEG
#: tilted entry: lean-azimuth sweep over a segment (rad)
ENTRY_SWEEP = (20.0 * _DEG, 60.0 * _DEG)
#: tilted entry: tilt at a boundary with free (rad)
ENTRY_FREE_TILT = (1.5 * _DEG, 2.5 * _DEG)

#: inserted (state 4): deepest depth of the bottom centre over a segment, in units of R
INSERT_DEPTH_PEAK = (1.0, 2.4)
#: moving flavour: drift of the contact point's tool-frame angle over a segment (rad)
MOVING_DRIFT = (30.0 * _DEG, 120.0 * _DEG)
#: approach / departure speed along the hole axis (m/s)
AXIAL_SPEED = (4.0 * _MM, 12.0 * _MM)
#: free: lowest peg point at least this high while wandering (m)
FREE_MIN_HEIGHT = 3.0 * _MM


def _as_vec3(x: Any, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be 3 finite numbers, got {x!r}")
    return a


# ----------------------------------------------------------------------- geometry


@dataclass(frozen=True, eq=False)
class PegHoleGeometry:
    """Peg and hole geometry (metres).

    Attributes:
        peg_radius: ``R``.
        peg_length: ``L``, tool origin to bottom-face centre along the tool +z axis.
        hole_radius: ``Rh > R``.
        hole_center: ``c`` (3,), centre of the hole on the block's top face.
        hole_axis: ``n`` (3,), unit outward normal of the top face (the hole runs
            along ``-n`` into the block).
    """

    peg_radius: float
    peg_length: float
    hole_radius: float
    hole_center: np.ndarray
    hole_axis: np.ndarray

    def __post_init__(self) -> None:
        R, L, Rh = float(self.peg_radius), float(self.peg_length), float(self.hole_radius)
        for name, v in (("peg_radius", R), ("peg_length", L), ("hole_radius", Rh)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number of metres, got {v!r}")
        if not Rh > R:
            raise ValueError(f"hole_radius ({Rh}) must be larger than peg_radius ({R})")
        c = _as_vec3(self.hole_center, "hole_center")
        n = _as_vec3(self.hole_axis, "hole_axis")
        nn = float(np.linalg.norm(n))
        if abs(nn - 1.0) > 1e-6:
            raise ValueError(f"hole_axis must be a unit vector, got norm {nn:.6g}")
        n = n / nn
        c.setflags(write=False)
        n.setflags(write=False)
        object.__setattr__(self, "peg_radius", R)
        object.__setattr__(self, "peg_length", L)
        object.__setattr__(self, "hole_radius", Rh)
        object.__setattr__(self, "hole_center", c)
        object.__setattr__(self, "hole_axis", n)

    @classmethod
    def random(
        cls,
        rng: np.random.Generator,
        *,
        peg_radius: tuple[float, float] = (4e-3, 12e-3),
        radius_ratio: tuple[float, float] = (0.95, 0.99),
        peg_length: tuple[float, float] = (0.05, 0.15),
        center_low: Sequence[float] = (0.2, -0.3, 0.0),
        center_high: Sequence[float] = (0.6, 0.3, 0.3),
        max_axis_tilt: float = math.radians(20.0),
    ) -> "PegHoleGeometry":
        """Random geometry: ``R`` uniform in ``peg_radius``, ``R/Rh`` uniform in
        ``radius_ratio``, ``L`` uniform, hole centre uniform in the box, hole axis
        tilted from world +z by a uniform angle up to ``max_axis_tilt`` (uniform azimuth)."""
        R = rng.uniform(*peg_radius)
        ratio = rng.uniform(*radius_ratio)
        L = rng.uniform(*peg_length)
        c = rng.uniform(np.asarray(center_low, float), np.asarray(center_high, float))
        tilt = rng.uniform(0.0, max_axis_tilt)
        az = rng.uniform(0.0, 2 * math.pi)
        n = np.array([math.sin(tilt) * math.cos(az), math.sin(tilt) * math.sin(az), math.cos(tilt)])
        return cls(R, L, R / ratio, c, n)

    def to_dict(self) -> dict:
        """JSON-able dict with exactly the keys peg_radius, peg_length, hole_radius,
        hole_center, hole_axis (metres, unit vector)."""
        return {
            "peg_radius": float(self.peg_radius),
            "peg_length": float(self.peg_length),
            "hole_radius": float(self.hole_radius),
            "hole_center": [float(x) for x in self.hole_center],
            "hole_axis": [float(x) for x in self.hole_axis],
        }

    @classmethod
    def from_dict(cls, d: dict) -> "PegHoleGeometry":
        """Inverse of :meth:`to_dict` (extra keys are ignored)."""
        return cls(d["peg_radius"], d["peg_length"], d["hole_radius"], d["hole_center"], d["hole_axis"])

    @property
    def clearance(self) -> float:
        """Radial clearance ``Rh - R`` (m)."""
        return self.hole_radius - self.peg_radius

    def basis(self) -> tuple[np.ndarray, np.ndarray]:
        """Orthonormal ``(e1, e2)`` in the face plane with ``e1 x e2 = n``."""
        n = self.hole_axis
        h = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = h - (h @ n) * n
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n, e1)
        return e1, e2


# ------------------------------------------------------------------------- config


def validate_sequence(seq: Sequence[int]) -> tuple[int, ...]:
    """Return ``seq`` as a tuple after checking it: labels in 1..4, at least one
    segment, no self-transitions and no 2 -> 4. Raises ValueError otherwise."""
    try:
        out = tuple(int(s) for s in seq)
    except (TypeError, ValueError):
        raise ValueError(f"sequence must be a list of integers 1..4, got {seq!r}") from None
    if len(out) == 0:
        raise ValueError("sequence must contain at least one segment")
    if any(s not in ALLOWED_TRANSITIONS for s in out) or any(
        float(s) != float(x) for s, x in zip(out, seq)
    ):
        raise ValueError(f"sequence labels must be integers 1..4, got {list(seq)!r}")
    for i, (s0, s1) in enumerate(zip(out[:-1], out[1:])):
        if s1 not in ALLOWED_TRANSITIONS[s0]:
            why = "self-transition" if s0 == s1 else "impossible transition"
            raise ValueError(f"sequence {list(out)}: {why} {s0} -> {s1} at segment {i}")
    return out


@dataclass(frozen=True)
class SimConfig:
    """Simulation settings.

    Attributes:
        rate: sampling rate (Hz); samples at ``t = k / rate``.
        noise_position: std of the i.i.d. Gaussian noise on each position
            coordinate (m).
        noise_angle: std of each component of the rotation-vector noise
            ``omega`` (rad), applied on the right: ``Rot_noisy = Rot @ exp([omega]x)``.
        sequence: ``"likely"`` ([1, 2, 3, 4, 1]), ``"unexpected"`` (random, see
            :func:`random_sequence`) or an explicit list of states.
        contact_point: ``"fixed"`` or ``"moving"`` (states 2 and 3).
        geometry: fixed :class:`PegHoleGeometry`, or ``None`` for a random one.
        free_duration: range of free-segment durations (s).
        contact_duration: range of contact-segment durations (s).
    """

    rate: float = 100.0
    noise_position: float = 5e-5
    noise_angle: float = math.radians(0.05)
    sequence: Any = "likely"
    contact_point: str = "fixed"
    geometry: PegHoleGeometry | None = None
    free_duration: tuple[float, float] = (1.0, 3.0)
    contact_duration: tuple[float, float] = (1.5, 4.0)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate) and self.rate > 0):
            raise ValueError(f"rate must be a positive number of Hz, got {self.rate!r}")
        for name in ("noise_position", "noise_angle"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0, got {v!r}")
        if isinstance(self.sequence, str):
            if self.sequence not in ("likely", "unexpected"):
                raise ValueError(
                    f"sequence must be 'likely', 'unexpected' or a list of states, got {self.sequence!r}"
                )
        else:
            object.__setattr__(self, "sequence", validate_sequence(self.sequence))
        if self.contact_point not in ("fixed", "moving"):
            raise ValueError(f"contact_point must be 'fixed' or 'moving', got {self.contact_point!r}")
        if self.geometry is not None and not isinstance(self.geometry, PegHoleGeometry):
            raise ValueError("geometry must be a PegHoleGeometry or None")
        for name in ("free_duration", "contact_duration"):
            lo, hi = getattr(self, name)
            if not (0 < lo <= hi):
                raise ValueError(f"{name} must be (low, high) with 0 < low <= high, got {(lo, hi)!r}")

    @classmethod
    def preset(cls, noise: str = "medium", **kwargs: Any) -> "SimConfig":
        """Config with the noise levels of :data:`NOISE_PRESETS` ``[noise]``."""
        if noise not in NOISE_PRESETS:
            raise ValueError(f"noise must be one of {sorted(NOISE_PRESETS)}, got {noise!r}")
        sp, sa = NOISE_PRESETS[noise]
        return cls(noise_position=sp, noise_angle=sa, **kwargs)


def random_sequence(rng: np.random.Generator, kind: str = "unexpected") -> list[int]:
    """A segment sequence.

    ``"likely"``: ``[1, 2, 3, 4, 1]``. ``"unexpected"``: a random valid sequence
    that starts and ends in 1, has 5-9 segments and differs from the likely one
    (so it contains returns to earlier states, 1 -> 3, 1 -> 4, 4 -> 2, repeated
    insertions, ...). In about 85 % of draws every contact state 2, 3, 4 appears.
    """
    if kind == "likely":
        return list(LIKELY_SEQUENCE)
    if kind != "unexpected":
        raise ValueError(f"kind must be 'likely' or 'unexpected', got {kind!r}")
    need_all = rng.random() < 0.85
    while True:
        n = int(rng.integers(5, 10))
        seq = [1]
        for i in range(1, n - 1):
            choices = [s for s in ALLOWED_TRANSITIONS[seq[-1]] if not (i == n - 2 and s == 1)]
            if i == n - 2:  # the last contact state must be able to reach 1
                choices = [s for s in choices if 1 in ALLOWED_TRANSITIONS[s]]
            seq.append(int(rng.choice(choices)))
        seq.append(1)
        try:
            validate_sequence(seq)
        except ValueError:
            continue
        if tuple(seq) == LIKELY_SEQUENCE:
            continue
        if need_all and not {2, 3, 4} <= set(seq):
            continue
        return seq


# ---------------------------------------------------------------------- rotations


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of scalar-first quaternions ``(w, x, y, z)``
    (normalised here). The matrix maps tool coordinates to world coordinates."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r = np.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        axis=-1,
    )
    return r.reshape(q.shape[:-1] + (3, 3))


def matrix_to_quaternion(m: np.ndarray) -> np.ndarray:
    """Scalar-first unit quaternions (..., 4) of rotation matrices (..., 3, 3),
    with ``w >= 0`` (Shepperd's method)."""
    m = np.asarray(m, dtype=np.float64)
    shp = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    cand = np.stack([tr, m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], axis=1)
    k = np.argmax(cand, axis=1)
    q = np.empty((m.shape[0], 4))
    # case w largest
    s = np.sqrt(np.maximum(1.0 + tr, 1e-300)) * 2.0
    q0 = np.stack([0.25 * s, (m[:, 2, 1] - m[:, 1, 2]) / s, (m[:, 0, 2] - m[:, 2, 0]) / s,
                   (m[:, 1, 0] - m[:, 0, 1]) / s], axis=1)
    s = np.sqrt(np.maximum(1.0 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2], 1e-300)) * 2.0
    q1 = np.stack([(m[:, 2, 1] - m[:, 1, 2]) / s, 0.25 * s, (m[:, 0, 1] + m[:, 1, 0]) / s,
                   (m[:, 0, 2] + m[:, 2, 0]) / s], axis=1)
    s = np.sqrt(np.maximum(1.0 - m[:, 0, 0] + m[:, 1, 1] - m[:, 2, 2], 1e-300)) * 2.0
    q2 = np.stack([(m[:, 0, 2] - m[:, 2, 0]) / s, (m[:, 0, 1] + m[:, 1, 0]) / s, 0.25 * s,
                   (m[:, 1, 2] + m[:, 2, 1]) / s], axis=1)
    s = np.sqrt(np.maximum(1.0 - m[:, 0, 0] - m[:, 1, 1] + m[:, 2, 2], 1e-300)) * 2.0
    q3 = np.stack([(m[:, 1, 0] - m[:, 0, 1]) / s, (m[:, 0, 2] + m[:, 2, 0]) / s,
                   (m[:, 1, 2] + m[:, 2, 1]) / s, 0.25 * s], axis=1)
    for j, qj in enumerate((q0, q1, q2, q3)):
        sel = k == j
        q[sel] = qj[sel]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1.0
    return q.reshape(shp + (4,))


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of scalar-first quaternions (broadcasting)."""
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def _rotvec_to_quat(w: np.ndarray) -> np.ndarray:
    """Quaternions of rotation vectors (..., 3)."""
    ang = np.linalg.norm(w, axis=-1)
    half = 0.5 * ang
    # sin(half)/ang, with its limit 1/2 at 0
    k = np.where(ang > 1e-12, np.sin(half) / np.where(ang > 1e-12, ang, 1.0), 0.5 - ang**2 / 48.0)
    return np.concatenate([np.cos(half)[..., None], k[..., None] * w], axis=-1)


def _rotvec_to_matrix(w: np.ndarray) -> np.ndarray:
    """Rodrigues: matrices (..., 3, 3) of rotation vectors (..., 3)."""
    w = np.asarray(w, dtype=np.float64)
    ang = np.linalg.norm(w, axis=-1)
    safe = np.where(ang > 1e-12, ang, 1.0)
    s = np.where(ang > 1e-12, np.sin(ang) / safe, 1.0 - ang**2 / 6.0)
    c = np.where(ang > 1e-12, (1.0 - np.cos(ang)) / safe**2, 0.5 - ang**2 / 24.0)
    K = np.zeros(w.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -w[..., 2], w[..., 1]
    K[..., 1, 0], K[..., 1, 2] = w[..., 2], -w[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -w[..., 1], w[..., 0]
    return np.eye(3) + s[..., None, None] * K + c[..., None, None] * (K @ K)


def _matrix_to_rotvec(m: np.ndarray) -> np.ndarray:
    """Rotation vectors of rotation matrices (via quaternions)."""
    q = matrix_to_quaternion(m)
    v = q[..., 1:]
    sv = np.linalg.norm(v, axis=-1)
    ang = 2.0 * np.arctan2(sv, q[..., 0])
    k = np.where(sv > 1e-15, ang / np.where(sv > 1e-15, sv, 1.0), 2.0)
    return k[..., None] * v


def _continuous_quaternions(q: np.ndarray) -> np.ndarray:
    """Flip signs so consecutive quaternions have a non-negative dot product."""
    q = q.copy()
    if len(q) > 1:
        d = np.einsum("ij,ij->i", q[1:], q[:-1])
        flips = np.concatenate([[1.0], np.cumprod(np.where(d < 0, -1.0, 1.0))])
        q *= flips[:, None]
    return q


# ------------------------------------------------------------------- small helpers


def _mj(s: np.ndarray) -> np.ndarray:
    """Minimum-jerk blend 0 -> 1 (zero velocity and acceleration at both ends)."""
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


def _bump(s: np.ndarray) -> np.ndarray:
    """``sin^2(pi s)``: 0 with zero slope at both ends, 1 in the middle."""
    return np.sin(np.pi * s) ** 2


_KICK = 10  # exponent of the end-velocity terms s (1 - s)^k


def _kick_max() -> float:
    k = _KICK
    return (1.0 / (k + 1)) * (k / (k + 1.0)) ** k


def _hermite(p0: np.ndarray, p1: np.ndarray, m0: np.ndarray, m1: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Cubic Hermite curve (tangents ``m0``, ``m1`` per unit of ``s``)."""
    s = s[:, None]
    h00 = 2 * s**3 - 3 * s**2 + 1
    h10 = s**3 - 2 * s**2 + s
    h01 = -2 * s**3 + 3 * s**2
    h11 = s**3 - s**2
    return h00 * p0 + h10 * m0 + h01 * p1 + h11 * m1


def _sign(rng: np.random.Generator) -> float:
    return 1.0 if rng.random() < 0.5 else -1.0


def _squash(v: np.ndarray) -> np.ndarray:
    """Map R^2 smoothly into the open unit disc."""
    return v / np.sqrt(1.0 + np.sum(v * v, axis=-1, keepdims=True))


def _unsquash(g: np.ndarray) -> np.ndarray:
    g = np.asarray(g, float)
    return g / np.sqrt(1.0 - np.sum(g * g, axis=-1, keepdims=True))


def _wiggle2(rng: np.random.Generator, amp: float):
    """Random low-frequency smooth 2-D function of s in [0, 1] (a few sinusoids)."""
    f = rng.uniform(0.4, 1.6, size=(2, 2))
    ph = rng.uniform(0, 2 * np.pi, size=(2, 2))
    a = rng.uniform(0.3, 1.0, size=(2, 2)) * amp

    def fn(s: np.ndarray) -> np.ndarray:
        s = s[:, None, None]
        return np.sum(a * np.sin(2 * np.pi * f * s + ph), axis=-1)

    return fn


# ------------------------------------------------------------------ peg frames


class _Frames:
    """Face-plane basis and frame constructions for one geometry."""

    def __init__(self, geo: PegHoleGeometry):
        self.geo = geo
        self.n = geo.hole_axis
        self.c = geo.hole_center
        self.e1, self.e2 = geo.basis()
        # B: the untilted tool frame [e1, -e2, -n] (tool z = -n)
        self.B = np.stack([self.e1, -self.e2, -self.n], axis=1)

    def e(self, psi: np.ndarray) -> np.ndarray:
        psi = np.asarray(psi, float)
        return np.cos(psi)[..., None] * self.e1 + np.sin(psi)[..., None] * self.e2

    def inplane(self, v2: np.ndarray) -> np.ndarray:
        v2 = np.asarray(v2, float)
        return v2[..., 0:1] * self.e1 + v2[..., 1:2] * self.e2

    def spec_frame(self, psi, theta, alpha):
        """Tool frame of the construction in the spec (states 2 and 3).

        ``a = -n cos(theta) + e sin(theta)``, ``u = n sin(theta) + e cos(theta)``
        (the highest-rim direction), ``v = a x u``, ``x_t = cos(alpha) u - sin(alpha) v``,
        ``y_t = sin(alpha) u + cos(alpha) v``, ``z_t = a``. Returns ``(Rot, a, u)``.
        """
        psi, theta, alpha = (np.asarray(x, float) for x in (psi, theta, alpha))
        e = self.e(psi)
        ct, st = np.cos(theta)[..., None], np.sin(theta)[..., None]
        a = -self.n * ct + e * st
        u = self.n * st + e * ct
        v = np.cross(a, u)
        ca, sa = np.cos(alpha)[..., None], np.sin(alpha)[..., None]
        x = ca * u - sa * v
        y = sa * u + ca * v
        return np.stack([x, y, a], axis=-1), a, u

    def tilt_frame(self, w2: np.ndarray, gamma: np.ndarray) -> np.ndarray:
        """Frame from an in-plane tilt vector ``w2 = theta (cos psi, sin psi)`` and a
        twist ``gamma``: ``Exp(theta (e x n)) @ B @ Rz(gamma)``. Smooth through
        ``theta = 0``; equals :meth:`spec_frame` for ``gamma = -(alpha + psi)``."""
        w2 = np.atleast_2d(np.asarray(w2, float))
        gamma = np.atleast_1d(np.asarray(gamma, float))
        k = np.cross(self.inplane(w2), self.n)
        E = _rotvec_to_matrix(k)
        cg, sg = np.cos(gamma), np.sin(gamma)
        Rz = np.zeros(gamma.shape + (3, 3))
        Rz[..., 0, 0], Rz[..., 0, 1] = cg, -sg
        Rz[..., 1, 0], Rz[..., 1, 1] = sg, cg
        Rz[..., 2, 2] = 1.0
        return E @ self.B @ Rz

    def tilt_params(self, rot: np.ndarray) -> tuple[np.ndarray, float]:
        """Inverse of :meth:`tilt_frame` for one matrix: ``(w2, gamma)``."""
        a = rot[:, 2]
        ct = -float(a @ self.n)
        aip = a - (a @ self.n) * self.n
        comp = np.array([aip @ self.e1, aip @ self.e2])
        st = float(np.linalg.norm(comp))
        theta = math.atan2(st, ct)
        w2 = theta * comp / st if st > 1e-14 else np.zeros(2)
        k = np.cross(self.inplane(w2), self.n)
        F0 = _rotvec_to_matrix(-k) @ rot
        x = F0[:, 0]
        gamma = math.atan2(-float(x @ self.e2), float(x @ self.e1))
        return w2, gamma


def _theta_max_entry(geo: PegHoleGeometry, h: np.ndarray) -> np.ndarray:
    """Largest tilt (rad) with the highest rim point on the wall at depth ``h`` and
    no penetration at the opposite hole edge: ``2R/cos(theta) + h tan(theta) = 2Rh``
    (bisection, vectorised). Also the largest tilt with the rim inside the hole near
    the contact (``cos(theta) >= R/Rh``, the same bound at ``h = 0``)."""
    R, Rh = geo.peg_radius, geo.hole_radius
    h = np.asarray(h, float)
    lo = np.zeros_like(h)
    hi = np.full_like(h, math.acos(R / Rh))
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        f = 2 * R / np.cos(mid) + h * np.tan(mid) - 2 * Rh
        lo = np.where(f <= 0, mid, lo)
        hi = np.where(f <= 0, hi, mid)
    return lo


def _entry_depth_cap(geo: PegHoleGeometry) -> float:
    """Deepest tilted-entry depth ``h`` (m): at most 0.5 R and shallow enough that the
    allowed tilt range still spans ``ENTRY_TILT_SPAN`` above ``ENTRY_TILT_MIN``."""
    R, Rh = geo.peg_radius, geo.hole_radius
    th = (ENTRY_TILT_MIN + ENTRY_TILT_SPAN) / ENTRY_TILT_FRACTION
    h = (2 * Rh - 2 * R / math.cos(th)) / math.tan(th)
    return float(min(0.5 * R, h))


def _entry_theta_hi(geo: PegHoleGeometry, h: np.ndarray) -> np.ndarray:
    return ENTRY_TILT_FRACTION * _theta_max_entry(geo, h)


def _insert_scales(geo: PegHoleGeometry) -> tuple[float, float, float]:
    """State-4 wobble scales: (face-crossing offset bound, tilt gain, D0).

    With ``q_f`` the axis' crossing of the face plane (|q_f| <= 0.4 clearance) and the
    tilt vector ``tan(theta) e = 0.45 clearance g D / (D^2 + D0^2)`` (|g| < 1), the
    bottom centre ``q = q_f + D tan(theta) e`` stays within 0.85 clearance of the axis,
    the face cross-section within ``Rh``, and ``R sin(theta) <= 0.2 D`` (the whole rim
    below the face) because ``D0^2 = 2.25 R clearance``.
    """
    R, delta = geo.peg_radius, geo.clearance
    return 0.4 * delta, 0.45 * delta, 1.5 * math.sqrt(R * delta)


# -------------------------------------------------------------- contact segments


class _Segment:
    """One segment: ``eval(s)`` for ``s`` in [0, 1] returns (b (N,3), Rot (N,3,3))."""

    state: int
    T: float
    v_in: float = 0.0  # speed along -n expected at the start (approach from free)
    v_out: float = 0.0  # speed along +n at the end (departure into free)
    hs_out: dict | None = None  # hand-over values for a following contact segment
    params: dict

    def eval(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # pragma: no cover
        raise NotImplementedError

    def pose_at(self, s: float) -> tuple[np.ndarray, np.ndarray]:
        b, R = self.eval(np.array([float(s)]))
        return b[0], R[0]


def _spin_from_hint(rng: np.random.Generator, hint: float | None) -> float:
    """``-gamma`` for a contact segment entered from free: within 45 deg of the twist
    ``hint`` the tool had at the end of the previous contact (random without one),
    so free motions need no large spins. Returns ``alpha + psi`` (= ``-gamma``)."""
    if hint is None:
        return float(rng.uniform(0, 2 * np.pi))
    return float(-hint + rng.uniform(-45, 45) * _DEG)


def _axial_speed(rng: np.random.Generator) -> float:
    return float(rng.uniform(*AXIAL_SPEED))


class _FaceSegment(_Segment):
    """State 2: lowest rim point Q on the face outside the hole.

    Q = c + rho (cos beta e1 + sin beta e2), lean azimuth psi = beta + pi + Delta
    (Delta = 0: leaning toward the hole), tilt theta, spin alpha; the touching
    (lowest) rim point has tool-frame angle alpha + pi.
    """

    def __init__(self, rng, fr: _Frames, T, prev, hs, nxt, flavour, spin_hint=None):
        geo = fr.geo
        self.state, self.T, self.fr = 2, T, fr
        R = geo.peg_radius
        if prev == 3:
            psi_s, th_s, al_s = hs["psi"], max(hs["theta"], FACE_TILT[0]), hs["alpha"]
            d_s, m_s = 0.0, rng.uniform(*FACE_EDGE_BOUNDARY)
        elif prev == 4:
            psi_s = hs["psi"]
            th_s = FACE_TILT[0] * rng.uniform(1.0, 1.1)
            al_s = -hs["gamma"] - psi_s
            d_s, m_s = 0.0, rng.uniform(*FACE_EDGE_BOUNDARY)
        else:
            d_s = rng.uniform(-40, 40) * _DEG
            psi_s = rng.uniform(0, 2 * np.pi)
            th_s = rng.uniform(*FACE_TILT_MID)
            al_s = _spin_from_hint(rng, spin_hint) - psi_s
            m_s = rng.uniform(*FACE_EDGE_FAR)
        beta_s = psi_s - np.pi - d_s
        dbeta = _sign(rng) * rng.uniform(10, 45) * _DEG
        beta_e = beta_s + dbeta
        if nxt == 3:
            d_e = 0.0
            th_e = rng.uniform(*FACE_ENTRY_TILT)
            m_e = rng.uniform(*FACE_EDGE_BOUNDARY)
            h_b = rng.uniform(0.02, 0.06) * R
            while _entry_theta_hi(geo, np.array(h_b)) < th_e + 0.2 * _DEG:
                h_b *= 0.5
        else:
            d_e = rng.uniform(-40, 40) * _DEG
            th_e = rng.uniform(*FACE_TILT_MID)
            m_e = rng.uniform(*FACE_EDGE_FAR)
            if nxt == 1:
                self.v_out = _axial_speed(rng)
        if prev == 1:
            self.v_in = _axial_speed(rng)
        dal = 0.0 if flavour == "fixed" else _sign(rng) * rng.uniform(*MOVING_DRIFT)
        self.params = dict(
            beta_s=beta_s, dbeta=dbeta, d_s=d_s, d_e=d_e, d_mid=rng.uniform(-30, 30) * _DEG,
            m_s=m_s, m_e=m_e, m_mid=rng.uniform(*FACE_EDGE_MID),
            th_s=th_s, th_e=th_e, th_mid=rng.uniform(*FACE_TILT_MID), al_s=al_s, dal=dal,
            # the operator rocks the peg on its rim while sliding (the anticipated
            # path that makes R and L observable): a tilt oscillation that vanishes
            # with zero slope at both ends of the segment
            rock_amp=rng.uniform(*FACE_ROCK_AMP),
            rock_cycles=max(1.0, round(T * rng.uniform(*FACE_ROCK_HZ))),
            rock_phase=rng.uniform(0, np.pi),
        )
        psi_e = beta_e + np.pi + d_e
        al_e = al_s + dal
        if nxt == 3:
            self.hs_out = {"psi": psi_e, "theta": th_e, "alpha": al_e, "h": h_b}

    def angles(self, s):
        P = self.params
        m, w = _mj(s), _bump(s)
        beta = P["beta_s"] + P["dbeta"] * m
        delta = (1 - w) * (P["d_s"] + (P["d_e"] - P["d_s"]) * m) + w * P["d_mid"]
        psi = beta + np.pi + delta
        marg = (1 - w) * (P["m_s"] + (P["m_e"] - P["m_s"]) * m) + w * P["m_mid"]
        th = (1 - w) * (P["th_s"] + (P["th_e"] - P["th_s"]) * m) + w * P["th_mid"]
        # one-sided (adds tilt only) so the tilt stays within FACE_TILT without clipping
        th = th + w * P.get("rock_amp", 0.0) * np.sin(
            np.pi * P.get("rock_cycles", 0.0) * s + P.get("rock_phase", 0.0)
        ) ** 2
        al = P["al_s"] + P["dal"] * m
        return beta, psi, marg, th, al

    def eval(self, s):
        fr, geo = self.fr, self.fr.geo
        beta, psi, marg, th, al = self.angles(s)
        rho = geo.hole_radius + marg
        Q = fr.c + rho[:, None] * fr.e(beta)
        Rot, a, u = fr.spec_frame(psi, th, al)
        b = Q + geo.peg_radius * u
        return b, Rot


class _EntrySegment(_Segment):
    """State 3: highest rim point A = c + Rh e(psi) - h n on the hole wall.

    Tilt theta = theta_lo + lam (0.85 theta_max(h) - theta_lo) with lam in [0, 1];
    the touching rim point (A) has tool-frame angle alpha.
    """

    def __init__(self, rng, fr: _Frames, T, prev, hs, nxt, flavour, spin_hint=None):
        geo = fr.geo
        self.state, self.T, self.fr = 3, T, fr
        R = geo.peg_radius
        hcap = _entry_depth_cap(geo)
        # total end-velocity budget that keeps h below the cap
        vbudget = 0.2 * hcap / (_kick_max() * T)
        if prev == 2:
            psi_s, th_s, al_s, h_s = hs["psi"], hs["theta"], hs["alpha"], hs["h"]
        elif prev == 4:
            psi_s = hs["psi"]
            th_s = ENTRY_TILT_MIN
            h_s = hs["D"] - R * math.sin(th_s)
            al_s = -hs["gamma"] - psi_s
        else:
            psi_s = rng.uniform(0, 2 * np.pi)
            th_s = rng.uniform(*ENTRY_FREE_TILT)
            al_s = _spin_from_hint(rng, spin_hint) - psi_s
            h_s = 0.0
        if prev == 1:
            self.v_in = min(_axial_speed(rng), 0.5 * vbudget)
        dpsi = _sign(rng) * rng.uniform(*ENTRY_SWEEP)
        psi_e = psi_s + dpsi
        dal = 0.0 if flavour == "fixed" else _sign(rng) * rng.uniform(*MOVING_DRIFT)
        al_e = al_s + dal
        if nxt == 2:
            th_e = rng.uniform(*FACE_ENTRY_TILT)
            h_e = rng.uniform(0.02, 0.06) * R
            while _entry_theta_hi(geo, np.array(h_e)) < th_e + 0.2 * _DEG:
                h_e *= 0.5
        elif nxt == 4:
            th_e = ENTRY_TILT_MIN
            _, _, D0 = _insert_scales(geo)
            D_b = rng.uniform(0.8, 1.5) * D0
            h_e = float(np.clip(D_b - R * math.sin(th_e), 0.02 * R, 0.8 * hcap))
        else:
            th_e = rng.uniform(*ENTRY_FREE_TILT)
            h_e = 0.0
            if nxt == 1:
                self.v_out = min(_axial_speed(rng), 0.5 * vbudget)
        lam_s = self._lam(th_s, h_s)
        lam_e = self._lam(th_e, h_e)
        self.params = dict(
            psi_s=psi_s, dpsi=dpsi, al_s=al_s, dal=dal, h_s=h_s, h_e=h_e,
            h_mid=rng.uniform(0.3, 0.8) * hcap, lam_s=lam_s, lam_e=lam_e,
            lam_mid=rng.uniform(0.3, 0.9), lam_f=rng.uniform(0.5, 1.5),
            lam_ph=rng.uniform(0, 2 * np.pi),
        )
        if nxt == 2:
            self.hs_out = {"psi": psi_e, "theta": th_e, "alpha": al_e}
        elif nxt == 4:
            self.hs_out = {
                "psi": psi_e, "alpha": al_e, "gamma": -(al_e + psi_e),
                "D": h_e + R * math.sin(th_e), "theta": th_e,
            }

    def _lam(self, th, h):
        hi = float(_entry_theta_hi(self.fr.geo, np.array(h)))
        lam = (th - ENTRY_TILT_MIN) / (hi - ENTRY_TILT_MIN)
        if not (-1e-12 <= lam <= 1 + 1e-12):
            raise RuntimeError(f"internal: tilted-entry tilt {th} infeasible at depth {h}")
        return float(np.clip(lam, 0.0, 1.0))

    def angles(self, s):
        P, T = self.params, self.T
        m, w = _mj(s), _bump(s)
        h = (
            (1 - w) * (P["h_s"] + (P["h_e"] - P["h_s"]) * m)
            + w * P["h_mid"]
            + self.v_in * T * s * (1 - s) ** _KICK
            + self.v_out * T * (1 - s) * s**_KICK
        )
        lam_mid = P["lam_mid"] + 0.1 * np.sin(2 * np.pi * P["lam_f"] * s + P["lam_ph"])
        lam = (1 - w) * (P["lam_s"] + (P["lam_e"] - P["lam_s"]) * m) + w * lam_mid
        th = ENTRY_TILT_MIN + lam * (_entry_theta_hi(self.fr.geo, h) - ENTRY_TILT_MIN)
        psi = P["psi_s"] + P["dpsi"] * m
        al = P["al_s"] + P["dal"] * m
        return psi, th, h, al

    def eval(self, s):
        fr, geo = self.fr, self.fr.geo
        psi, th, h, al = self.angles(s)
        Rot, a, u = fr.spec_frame(psi, th, al)
        A = fr.c + geo.hole_radius * fr.e(psi) - h[:, None] * fr.n
        b = A - geo.peg_radius * u
        return b, Rot


class _InsertSegment(_Segment):
    """State 4: bottom centre at depth D, aligned within the clearance, wobbling.

    b = c + q - D n with q = q_f + D tan(theta) e, q_f the axis' crossing of the
    face plane; see :func:`_insert_scales` for the bounds.
    """

    def __init__(self, rng, fr: _Frames, T, prev, hs, nxt, flavour, spin_hint=None):
        geo = fr.geo
        self.state, self.T, self.fr = 4, T, fr
        R, Rh = geo.peg_radius, geo.hole_radius
        qf_max, tau_k, D0 = _insert_scales(geo)
        self.scales = (qf_max, tau_k, D0)
        if prev == 3:
            D_s, gamma_s = hs["D"], hs["gamma"]
            e_s = np.array([math.cos(hs["psi"]), math.sin(hs["psi"])])
            gw_s = 0.95 * e_s
            tau_s = tau_k * gw_s * D_s / (D_s**2 + D0**2)
            q_target = (Rh - R * math.cos(hs["theta"])) * e_s  # state-3 end bottom centre
            qf = q_target - D_s * tau_s
            nq = np.linalg.norm(qf)
            if nq > 0.95 * qf_max:
                qf *= 0.95 * qf_max / nq
            gf_s = qf / qf_max
        else:
            D_s = 0.0
            gamma_s = -_spin_from_hint(rng, spin_hint)
            gw_s = _squash(rng.normal(0, 0.8, 2))
            gf_s = _squash(rng.normal(0, 0.8, 2))
            if prev == 1:
                self.v_in = _axial_speed(rng)
        gamma_e = gamma_s + rng.uniform(-30, 30) * _DEG
        if nxt == 3:
            hcap = _entry_depth_cap(geo)
            D_e = rng.uniform(0.8, 1.5) * D0
            h_e = float(np.clip(D_e - R * math.sin(ENTRY_TILT_MIN), 0.02 * R, 0.8 * hcap))
            D_e = h_e + R * math.sin(ENTRY_TILT_MIN)
            psi_b = rng.uniform(0, 2 * np.pi)
            gw_e = 0.95 * np.array([math.cos(psi_b), math.sin(psi_b)])
        else:
            D_e = 0.0
            gw_e = _squash(rng.normal(0, 0.8, 2))
            psi_b = math.atan2(gw_e[1], gw_e[0])
            if nxt in (1, 2):
                self.v_out = _axial_speed(rng)
        gf_e = _squash(rng.normal(0, 0.8, 2))
        self.params = dict(
            D_s=D_s, D_e=D_e, D_pk=rng.uniform(*INSERT_DEPTH_PEAK) * R,
            D_f=rng.uniform(1.0, 3.0), D_ph=rng.uniform(0, 2 * np.pi),
            vw_s=_unsquash(gw_s), vw_e=_unsquash(gw_e), vf_s=_unsquash(gf_s), vf_e=_unsquash(gf_e),
            wig_w=_wiggle2(rng, 1.0), wig_f=_wiggle2(rng, 1.0),
            gamma_s=gamma_s, gamma_e=gamma_e,
        )
        if nxt == 3:
            self.hs_out = {"psi": psi_b, "D": D_e, "gamma": gamma_e}
        elif nxt == 2:
            self.hs_out = {"psi": psi_b, "gamma": gamma_e}

    def parts(self, s):
        P, T = self.params, self.T
        qf_max, tau_k, D0 = self.scales
        m, w = _mj(s), _bump(s)
        D = (
            (1 - w) * (P["D_s"] + (P["D_e"] - P["D_s"]) * m)
            + w * P["D_pk"] * (1 + 0.25 * np.sin(2 * np.pi * P["D_f"] * s + P["D_ph"]))
            + self.v_in * T * s * (1 - s) ** _KICK
            + self.v_out * T * (1 - s) * s**_KICK
        )
        mm, ww = m[:, None], w[:, None]
        gw = _squash((1 - mm) * P["vw_s"] + mm * P["vw_e"] + ww * P["wig_w"](s))
        gf = _squash((1 - mm) * P["vf_s"] + mm * P["vf_e"] + ww * P["wig_f"](s))
        tau = tau_k * gw * (D / (D**2 + D0**2))[:, None]  # tan(theta) e, in (e1, e2)
        qf = qf_max * gf
        q = qf + D[:, None] * tau
        tn = np.linalg.norm(tau, axis=1)
        th = np.arctan(tn)
        w2 = np.where(tn[:, None] > 0, tau * (th / np.where(tn > 0, tn, 1.0))[:, None], 0.0)
        gamma = P["gamma_s"] + (P["gamma_e"] - P["gamma_s"]) * m
        return D, q, w2, gamma

    def eval(self, s):
        fr = self.fr
        D, q, w2, gamma = self.parts(s)
        b = fr.c + fr.inplane(q) - D[:, None] * fr.n
        return b, fr.tilt_frame(w2, gamma)


class _FreeSegment(_Segment):
    """State 1: depart along +n (phase A), wander (B), approach along -n (C).

    The bottom centre follows C1 cubic Hermite pieces; the orientation is constant
    in A and C and blends the tilt vector and twist with min-jerk in B.
    """

    def __init__(self, rng, fr: _Frames, T, start, end):
        geo = fr.geo
        self.state, self.T, self.fr = 1, T, fr
        R = geo.peg_radius
        n, c = fr.n, fr.c
        # orientation end points
        if start is not None:
            b0, R0, v0 = start
            w0, g0 = fr.tilt_params(R0)
        if end is not None:
            b1, R1, v1 = end
            w1, g1 = fr.tilt_params(R1)
        if start is None:
            w0 = rng.uniform(0, 20) * _DEG * _unit2(rng)
            g0 = (g1 if end is not None else 0.0) + rng.uniform(-45, 45) * _DEG
        if end is None:
            w1 = rng.uniform(0, 20) * _DEG * _unit2(rng)
            g1 = g0 + rng.uniform(-45, 45) * _DEG
        w_wig = rng.uniform(0, 5) * _DEG * _unit2(rng)
        g_wig = rng.uniform(-20, 20) * _DEG
        dg = (g1 - g0 + np.pi) % (2 * np.pi) - np.pi
        th_max = max(np.linalg.norm(w0), np.linalg.norm(w1)) + np.linalg.norm(w_wig)
        # b higher than this keeps the lowest rim point FREE_MIN_HEIGHT above the face
        h_min = R * math.sin(min(th_max, np.pi / 2)) + FREE_MIN_HEIGHT

        def height(x):
            return float((x - c) @ n)

        TA = rng.uniform(0.15, 0.25) * T if start is not None else 0.0
        TC = rng.uniform(0.15, 0.25) * T if end is not None else 0.0
        TB = T - TA - TC
        if start is not None:
            dA = max(h_min + rng.uniform(0, 5) * _MM - height(b0), 3 * _MM)
            bAB = b0 + dA * n
            vAB = dA / TA * rng.uniform(0.4, 0.9)
            v0 = min(v0, 2.5 * dA / TA)  # keeps the rise monotonic
        else:
            R0 = fr.tilt_frame(w0, g0)[0]
            off = rng.uniform(5, 30) * _MM * fr.inplane(_unit2(rng))
            bAB = b0 = c + off + (h_min + rng.uniform(2, 15) * _MM) * n
            vAB, dA, v0 = 0.0, 0.0, 0.0
        if end is not None:
            dC = max(h_min + rng.uniform(0, 5) * _MM - height(b1), 3 * _MM)
            bBC = b1 + dC * n
            vCB = dC / TC * rng.uniform(0.4, 0.9)
            v1 = min(v1, 2.5 * dC / TC)
        else:
            R1 = fr.tilt_frame(w1, g1)[0]
            off = rng.uniform(5, 30) * _MM * fr.inplane(_unit2(rng))
            bBC = b1 = c + off + (h_min + rng.uniform(2, 15) * _MM) * n
            vCB, dC, v1 = 0.0, 0.0, 0.0
        self.p = dict(
            TA=TA, TB=TB, TC=TC, b0=b0, b1=b1, bAB=bAB, bBC=bBC, dA=dA, dC=dC,
            v0=v0, v1=v1, vAB=vAB, vCB=vCB, R0=R0, R1=R1, w0=w0, w1=w1, g0=g0, dg=dg,
            w_wig=w_wig, g_wig=g_wig,
            bump_h=rng.uniform(0, 10) * _MM, bump_l=rng.uniform(0, 10) * _MM * fr.inplane(_unit2(rng)),
        )

    def eval(self, s):
        P, n = self.p, self.fr.n
        t = np.asarray(s, float) * self.T
        N = t.shape[0]
        b = np.empty((N, 3))
        Rot = np.empty((N, 3, 3))
        iA = t < P["TA"]
        iC = t >= P["TA"] + P["TB"]
        iB = ~(iA | iC)
        z1 = np.zeros(1)
        if iA.any():
            sa = t[iA] / P["TA"]
            z = _hermite(z1, np.array([P["dA"]]), np.array([P["v0"] * P["TA"]]),
                         np.array([P["vAB"] * P["TA"]]), sa)
            b[iA] = P["b0"] + z * n
            Rot[iA] = P["R0"]
        if iC.any():
            sc = (t[iC] - P["TA"] - P["TB"]) / P["TC"]
            z = _hermite(np.array([P["dC"]]), z1, np.array([-P["vCB"] * P["TC"]]),
                         np.array([-P["v1"] * P["TC"]]), sc)
            b[iC] = P["b1"] + z * n
            Rot[iC] = P["R1"]
        if iB.any():
            sb = (t[iB] - P["TA"]) / P["TB"]
            TB = P["TB"]
            bb = _hermite(P["bAB"], P["bBC"], P["vAB"] * TB * n, -P["vCB"] * TB * n, sb)
            w = _bump(sb)[:, None]
            bb = bb + w * (P["bump_h"] * n + P["bump_l"])
            m = _mj(sb)[:, None]
            w2 = (1 - m) * P["w0"] + m * P["w1"] + w * P["w_wig"]
            g = P["g0"] + P["dg"] * m[:, 0] + w[:, 0] * P["g_wig"]
            b[iB] = bb
            Rot[iB] = self.fr.tilt_frame(w2, g)  # reproduces R0 / R1 at the knots
        return b, Rot


def _unit2(rng: np.random.Generator) -> np.ndarray:
    a = rng.uniform(0, 2 * np.pi)
    return np.array([math.cos(a), math.sin(a)])


_CONTACT_CLASSES = {2: _FaceSegment, 3: _EntrySegment, 4: _InsertSegment}


# --------------------------------------------------------------------- simulation


def _resolve_sequence(rng: np.random.Generator, config: SimConfig) -> list[int]:
    if isinstance(config.sequence, str):
        return random_sequence(rng, config.sequence)
    return list(config.sequence)


def simulate_clean(rng: np.random.Generator, config: SimConfig):
    """Noise-free trial.

    Returns:
        ``(t, position, quaternion, state, geometry, info)``: ``t`` (T,) s at
        ``k / rate``; ``position`` (T, 3) m; ``quaternion`` (T, 4) scalar-first,
        tool -> world, sign-continuous; ``state`` (T,) int labels; the
        :class:`PegHoleGeometry`; ``info`` dict with ``sequence``, ``segments``
        (``[[state, t_start, t_end], ...]``, ``t_end`` exclusive = next segment's
        start; the last one ends one sample step after the final sample),
        ``segment_index`` (T,), ``contact_point``, ``rate`` and ``bottom`` (T, 3)
        bottom-face centres.
    """
    geo = config.geometry if config.geometry is not None else PegHoleGeometry.random(rng)
    seq = _resolve_sequence(rng, config)
    rate = float(config.rate)
    fr = _Frames(geo)
    # durations snapped to the sample grid
    counts = []
    for s in seq:
        lo, hi = config.free_duration if s == 1 else config.contact_duration
        counts.append(max(2, int(round(rng.uniform(lo, hi) * rate))))
    Ts = [k / rate for k in counts]
    segs: list[_Segment | None] = [None] * len(seq)
    # contact segments left to right (each hands its end values to a contact successor)
    spin = None  # twist gamma at the end of the last contact segment
    for i, s in enumerate(seq):
        if s == 1:
            continue
        prev = seq[i - 1] if i > 0 else None
        nxt = seq[i + 1] if i + 1 < len(seq) else None
        hs = segs[i - 1].hs_out if (prev is not None and prev != 1) else None
        segs[i] = _CONTACT_CLASSES[s](rng, fr, Ts[i], prev, hs, nxt, config.contact_point, spin)
        spin = fr.tilt_params(segs[i].pose_at(1.0)[1])[1]
    # free segments connect their neighbours
    for i, s in enumerate(seq):
        if s != 1:
            continue
        start = end = None
        if i > 0:
            b0, R0 = segs[i - 1].pose_at(1.0)
            start = (b0, R0, segs[i - 1].v_out)
        if i + 1 < len(seq):
            b1, R1 = segs[i + 1].pose_at(0.0)
            end = (b1, R1, segs[i + 1].v_in)
        segs[i] = _FreeSegment(rng, fr, Ts[i], start, end)
    bs, Rs, labels, idx = [], [], [], []
    for i, (seg, k) in enumerate(zip(segs, counts)):
        b, Rot = seg.eval(np.arange(k) / k)
        bs.append(b)
        Rs.append(Rot)
        labels.append(np.full(k, seg.state, dtype=np.int64))
        idx.append(np.full(k, i, dtype=np.int64))
    b = np.concatenate(bs)
    Rot = np.concatenate(Rs)
    state = np.concatenate(labels)
    seg_index = np.concatenate(idx)
    N = b.shape[0]
    t = np.arange(N) / rate
    position = b - geo.peg_length * Rot[:, :, 2]
    quat = _continuous_quaternions(matrix_to_quaternion(Rot))
    starts = np.concatenate([[0], np.cumsum(counts)])
    segments = [[int(s), float(starts[i] / rate), float(starts[i + 1] / rate)] for i, s in enumerate(seq)]
    info = {
        "sequence": [int(s) for s in seq],
        "segments": segments,
        "segment_index": seg_index,
        "contact_point": config.contact_point,
        "rate": rate,
        "bottom": b,
    }
    return t, position, quat, state, geo, info


def _add_noise(rng, position, quaternion, sp, sa):
    N = position.shape[0]
    pos = position + rng.normal(0.0, 1.0, (N, 3)) * sp
    omega = rng.normal(0.0, 1.0, (N, 3)) * sa
    q = _quat_mul(quaternion, _rotvec_to_quat(omega))  # Rot @ exp([omega]x)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return pos, q


def simulate_trial(rng: np.random.Generator, config: SimConfig, name: str = "sim") -> Trial:
    """Simulate one noisy trial.

    The clean trajectory is drawn first (same draws as :func:`simulate_clean`, so a
    generator seeded identically reproduces it), then position noise
    ``N(0, noise_position^2)`` per coordinate and right-multiplied rotation noise
    ``exp([omega]x)``, ``omega ~ N(0, noise_angle^2 I)``.

    Returns:
        :class:`contactjax.io.Trial` with ``state`` labels and ``truth`` =
        ``geometry.to_dict()`` plus ``noise_position`` (m), ``noise_angle`` (rad),
        ``rate`` (Hz), ``sequence``, ``contact_point`` and ``segments``
        (``[[state, t_start, t_end], ...]`` in seconds).
    """
    t, pos, quat, state, geo, info = simulate_clean(rng, config)
    pos_n, quat_n = _add_noise(rng, pos, quat, config.noise_position, config.noise_angle)
    truth = geo.to_dict()
    truth.update(
        {
            "noise_position": float(config.noise_position),
            "noise_angle": float(config.noise_angle),
            "rate": float(config.rate),
            "sequence": list(info["sequence"]),
            "contact_point": config.contact_point,
            "segments": [list(s) for s in info["segments"]],
        }
    )
    return make_trial(t, pos_n, quat_n, state, name=name, truth=truth)


def simulate_many(
    n: int,
    seed: int = 0,
    *,
    noise: str = "medium",
    rate: float | None = None,
    geometry: PegHoleGeometry | None = None,
) -> list[Trial]:
    """``n`` independent noisy trials (for the CLI and the demo).

    Trial ``i`` (name ``sim_{i:03d}``) uses sequence ``"likely"`` for even ``i`` and
    ``"unexpected"`` for odd ``i``; the contact flavour alternates in pairs
    (fixed, fixed, moving, moving, ...), so both flavours meet both sequence kinds.
    ``rate=None`` draws a log-uniform integer rate in 25..1000 Hz per trial.
    Each trial has its own random stream spawned from ``seed`` (reproducible).
    """
    if noise not in NOISE_PRESETS:
        raise ValueError(f"noise must be one of {sorted(NOISE_PRESETS)}, got {noise!r}")
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    sp, sa = NOISE_PRESETS[noise]
    out = []
    for i, ss in enumerate(np.random.SeedSequence(seed).spawn(n)):
        rng = np.random.default_rng(ss)
        r = float(rate) if rate is not None else float(round(math.exp(rng.uniform(math.log(25), math.log(1000)))))
        cfg = SimConfig(
            rate=r,
            noise_position=sp,
            noise_angle=sa,
            sequence="likely" if i % 2 == 0 else "unexpected",
            contact_point="fixed" if (i // 2) % 2 == 0 else "moving",
            geometry=geometry,
        )
        out.append(simulate_trial(rng, cfg, name=f"sim_{i:03d}"))
    return out


# ----------------------------------------------------------------------- checking


#: rim sampling of the check (angles); 720 gives a 0.5 deg spacing
CHECK_N_RIM = 720
#: lateral surface lines (angles) x positions along the axis
CHECK_N_LAT = (240, 24)
#: bottom disc polar grid (radii excluding the rim) x angles
CHECK_N_DISC = (6, 120)
#: depths below the face (m) at which every lateral line is also sampled
CHECK_FACE_BAND = (2e-7, 1e-6, 1e-5, 1e-4, 1e-3)
#: tilt bounds used by the check (rad)
CHECK_MIN_CONTACT_TILT = 1.0 * _DEG
CHECK_MAX_INSERT_TILT = 3.0 * _DEG


@dataclass
class CheckReport:
    """Result of :func:`check_trial` (lengths in metres, angles in radians).

    Attributes:
        ok: no violations of any kind.
        n_samples: samples checked.
        counts: samples per state label.
        violations: violating samples per state label.
        max_penetration: deepest sampled peg point inside the block solid.
        max_contact_gap: largest contact-gap error in states 2 (|lowest rim height|)
            and 3 (|largest radial of the rim below the face - Rh|).
        max_jump: largest tool-position change between consecutive samples at a
            contact -> contact label change.
        max_jump_bottom: same for the bottom-face centre.
        max_jump_angle: largest rotation angle between consecutive samples there.
        max_step: largest tool-position change between consecutive samples of the
            same label (for comparison with the jumps).
        free_in_hole: free samples where part of the peg is below the face level,
            inside the hole without touching it (happens only on the way into or out
            of a tilted entry; not a violation).
        messages: human-readable description of every kind of violation.
    """

    ok: bool
    n_samples: int
    counts: dict
    violations: dict
    max_penetration: float
    max_contact_gap: float
    max_jump: float
    max_jump_bottom: float
    max_jump_angle: float
    max_step: float
    free_in_hole: int
    messages: list = field(default_factory=list)


def _check_samples(p, Rot, geo: PegHoleGeometry, tol: float, need_clear: np.ndarray) -> dict:
    """Brute-force per-sample measurements for a chunk of poses.

    Peg points (tool frame): bottom rim at CHECK_N_RIM angles; bottom disc on a polar
    grid; lateral surface on CHECK_N_LAT lines from the rim up to
    ``min(L, 5R + depth of b)``, each line also at the depths CHECK_FACE_BAND below
    the face plane. Heights and squared radii are computed from the tool
    frame with exact algebra (``height = n.(p - c) + (Rot^T n).P``,
    ``|x - c|^2 = |p - c|^2 + 2 (Rot^T (p - c)).P + |P|^2``). The clearance (distance
    of the peg to the block solid) is only evaluated for rows in ``need_clear``.
    """
    R, L, Rh = geo.peg_radius, geo.peg_length, geo.hole_radius
    n, c = geo.hole_axis, geo.hole_center
    y0 = p - c
    h0 = y0 @ n
    y2 = np.einsum("ij,ij->i", y0, y0)
    m = np.einsum("nji,j->ni", Rot, n)  # Rot^T n
    g = np.einsum("nji,nj->ni", Rot, y0)  # Rot^T (p - c)

    def measure(P):  # P (K, 3) tool-frame points -> heights, squared radii (N, K)
        hgt = h0[:, None] + m @ P.T
        q = y2[:, None] + 2.0 * (g @ P.T) + np.sum(P * P, axis=1)[None, :]
        q -= hgt * hgt
        return hgt, q

    phi = 2 * np.pi * np.arange(CHECK_N_RIM) / CHECK_N_RIM
    P_rim = np.stack([R * np.cos(phi), R * np.sin(phi), np.full_like(phi, L)], axis=1)
    h_rim, q_rim = measure(P_rim)

    nr, na = CHECK_N_DISC
    rr = R * np.arange(1, nr) / nr
    aa = 2 * np.pi * np.arange(na) / na
    RR, AA = np.meshgrid(rr, aa, indexing="ij")
    P_disc = np.concatenate(
        [np.array([[0.0, 0.0, L]]),
         np.stack([RR.ravel() * np.cos(AA.ravel()), RR.ravel() * np.sin(AA.ravel()),
                   np.full(RR.size, L)], axis=1)]
    )
    h_disc, q_disc = measure(P_disc)

    # lateral lines: x = rim(phi) - dz * a, dz = sigma * ext, sigma in (0, 1]
    nl, ns = CHECK_N_LAT
    phl = 2 * np.pi * np.arange(nl) / nl
    P_l = np.stack([R * np.cos(phl), R * np.sin(phl), np.full_like(phl, L)], axis=1)
    hl0 = h0[:, None] + m @ P_l.T
    r2l0 = y2[:, None] + 2.0 * (g @ P_l.T) + (R * R + L * L)
    ya = (g[:, 2] + L)[:, None, None]  # (x_rim - c).a = (p - c).a + L
    an = m[:, 2][:, None, None]  # a.n
    depth_b = np.maximum(0.0, -(h0 + L * m[:, 2]))
    ext = np.minimum(L, 5 * R + depth_b)
    dz = (ext[:, None] * (np.arange(1, ns + 1) / ns)[None, :])[:, None, :]
    h_lat = hl0[:, :, None] - dz * an
    q_lat = r2l0[:, :, None] - 2.0 * dz * ya + dz * dz - h_lat * h_lat
    # the same lines sampled at fixed depths just below the face plane, where the
    # lateral surface meets the hole edge (a line's radius is convex along it, so
    # its largest value below the face is at the rim or at the face crossing)
    eta = np.asarray(CHECK_FACE_BAND)[None, None, :]
    dzb = (-eta - hl0[:, :, None]) / np.maximum(-an, 1e-12)  # height(dz) = -eta
    okb = (-an > 1e-12) & (dzb > 0) & (dzb <= ext[:, None, None])
    dzb = np.where(okb, dzb, 0.0)  # invalid ones fall back onto the rim point
    h_b = hl0[:, :, None] - dzb * an
    q_b = r2l0[:, :, None] - 2.0 * dzb * ya + dzb * dzb - h_b * h_b
    N = p.shape[0]
    h_all = np.concatenate([h_rim, h_disc, h_lat.reshape(N, -1), h_b.reshape(N, -1)], axis=1)
    q_all = np.concatenate([q_rim, q_disc, q_lat.reshape(N, -1), q_b.reshape(N, -1)], axis=1)
    del h_lat, q_lat, h_b, q_b

    # points in the block solid {height < 0} minus {radial < Rh}
    inside = (h_all < 0) & (q_all > Rh * Rh)
    n_pen = np.sum((h_all < -tol) & (q_all > (Rh + tol) ** 2), axis=1)
    pen = np.zeros(N)
    rows = np.flatnonzero(inside.any(axis=1))
    if rows.size:
        hs, rs = h_all[rows], np.sqrt(np.maximum(q_all[rows], 0.0))
        pen[rows] = np.where(inside[rows], np.minimum(-hs, rs - Rh), 0.0).max(axis=1)
    # clearance: Euclidean distance from each point to the solid (negative inside)
    clear = np.full(N, np.nan)
    rows = np.flatnonzero(need_clear)
    if rows.size:
        hs, rs = h_all[rows], np.sqrt(np.maximum(q_all[rows], 0.0))
        dr = Rh - rs
        clr = np.where(
            hs >= 0,
            np.where(dr <= 0, hs, np.hypot(hs, dr)),
            np.where(dr >= 0, dr, -np.minimum(-hs, -dr)),
        )
        clear[rows] = clr.min(axis=1)
    i_low = np.argmin(h_rim, axis=1)
    ar = np.arange(N)
    r_rim_low = np.sqrt(np.maximum(q_rim[ar, i_low], 0.0))
    q_below = np.where(h_rim < tol, q_rim, -np.inf)
    qmax = q_below.max(axis=1)
    r_below = np.where(np.isfinite(qmax), np.sqrt(np.maximum(qmax, 0.0)), -np.inf)
    a = Rot[:, :, 2]
    tilt = np.arctan2(np.linalg.norm(np.cross(a, n), axis=1), -(a @ n))
    return dict(
        pen=pen,
        n_pen=n_pen,
        clear=clear,
        hmin=h_all.min(axis=1),
        rim_hmin=h_rim[ar, i_low],
        rim_hmax=h_rim.max(axis=1),
        rim_r_at_low=r_rim_low,
        rim_below_rmax=r_below,
        tilt=tilt,
    )


def check_trial(t, position, quaternion, state, geometry, tol: float = 1e-7) -> CheckReport:
    """Geometric self-check of clean labelled poses by brute force.

    Every sample is checked against its label with densely sampled peg points (see
    :func:`_check_samples`); the closed forms of the simulator are not used.

    Tolerances: ``tol`` (m, default 1e-7) absorbs rounding. ``eps_rim =
    R (1 - cos(pi/720))`` is the sampling error of extreme rim values: the true
    extreme lies within pi/720 (half the 0.5 deg spacing) of a sampled angle, and near
    an extreme a rim height or radius departs from it by at most ``R (1 - cos(dphi))``.

    * every label: no sampled point with ``height < -tol`` and ``radial > Rh + tol``;
    * 1 (free): sampled clearance to the block > ``tol`` (not touching), except at a
      sample next to a contact segment, where clearance >= ``-tol`` suffices;
    * 2 (face): ``|lowest sampled rim height| <= tol + eps_rim``, radial of that rim
      point >= ``Rh - tol``, tilt >= 1 deg;
    * 3 (tilted entry): a rim point below the face (height < tol) with
      ``|radial - Rh| <= tol + eps_rim``, tilt >= 1 deg;
    * 4 (inserted): every rim point below the face (height < tol), tilt <= 3 deg.

    Labels must be in 1..4 and never step 2 -> 4.
    """
    geo = geometry if isinstance(geometry, PegHoleGeometry) else PegHoleGeometry.from_dict(geometry)
    position = np.asarray(position, float)
    quaternion = np.asarray(quaternion, float)
    state = np.asarray(state).astype(np.int64)
    N = len(state)
    msgs: list[str] = []
    R, Rh = geo.peg_radius, geo.hole_radius
    eps_rim = R * (1.0 - math.cos(math.pi / CHECK_N_RIM))
    Rot = quaternion_to_matrix(quaternion)
    res: dict[str, list] = {}
    chunk = 64
    for i0 in range(0, N, chunk):
        sl = slice(i0, i0 + chunk)
        r = _check_samples(position[sl], Rot[sl], geo, tol, state[sl] == 1)
        for k, v in r.items():
            res.setdefault(k, []).append(v)
    M = {k: np.concatenate(v) for k, v in res.items()}

    bad = np.zeros(N, bool)
    viol = {s: 0 for s in (1, 2, 3, 4)}

    def flag(mask, s, text):
        k = int(mask.sum())
        if k:
            idx = np.flatnonzero(mask)
            msgs.append(f"state {s}: {k} sample(s) {text} (first at index {idx[0]}, t={t[idx[0]]:.4g} s)")
        return mask

    labels_ok = np.isin(state, [1, 2, 3, 4])
    if not labels_ok.all():
        msgs.append(f"{int((~labels_ok).sum())} label(s) outside 1..4")
    step24 = (state[:-1] == 2) & (state[1:] == 4)
    if step24.any():
        msgs.append(f"{int(step24.sum())} direct 2 -> 4 transition(s)")

    pen = M["n_pen"] > 0
    is_ = {s: state == s for s in (1, 2, 3, 4)}
    # adjacency of free samples to contact samples
    nb = np.zeros(N, bool)
    contact = state != 1
    nb[1:] |= contact[:-1]
    nb[:-1] |= contact[1:]
    for s in (1, 2, 3, 4):
        v = flag(pen & is_[s], s, "penetrate the block")
        bad |= v
    v1 = is_[1] & (((~nb) & (M["clear"] <= tol)) | (nb & (M["clear"] < -tol)))
    bad |= flag(v1, 1, "touch the block although labelled free")
    gap2 = np.abs(M["rim_hmin"])
    v2 = is_[2] & (gap2 > tol + eps_rim)
    bad |= flag(v2, 2, f"have the lowest rim point off the face (> {tol + eps_rim:.3g} m)")
    v2b = is_[2] & (M["rim_r_at_low"] < Rh - tol)
    bad |= flag(v2b, 2, "have the face contact point over the hole")
    v2c = is_[2] & (M["tilt"] < CHECK_MIN_CONTACT_TILT)
    bad |= flag(v2c, 2, "have tilt < 1 deg")
    gap3 = np.abs(M["rim_below_rmax"] - Rh)
    v3 = is_[3] & ~(gap3 <= tol + eps_rim)  # also catches -inf (no rim point below the face)
    bad |= flag(v3, 3, f"have no rim point below the face on the hole wall (|radial - Rh| > {tol + eps_rim:.3g} m)")
    v3b = is_[3] & (M["tilt"] < CHECK_MIN_CONTACT_TILT)
    bad |= flag(v3b, 3, "have tilt < 1 deg")
    v4 = is_[4] & (M["rim_hmax"] >= tol)
    bad |= flag(v4, 4, "have rim points above the face")
    v4b = is_[4] & (M["tilt"] > CHECK_MAX_INSERT_TILT)
    bad |= flag(v4b, 4, "have tilt > 3 deg")
    for s in (1, 2, 3, 4):
        viol[s] = int((bad & is_[s]).sum())

    gaps = np.concatenate([gap2[is_[2]], gap3[is_[3] & np.isfinite(gap3)]])
    # jumps
    dp = np.linalg.norm(np.diff(position, axis=0), axis=1) if N > 1 else np.zeros(0)
    b = position + geo.peg_length * Rot[:, :, 2]
    db = np.linalg.norm(np.diff(b, axis=0), axis=1) if N > 1 else np.zeros(0)
    if N > 1:
        rel = np.einsum("nji,njk->nik", Rot[:-1], Rot[1:])
        cosang = np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1)
        dang = np.arccos(cosang)
    else:
        dang = np.zeros(0)
    change = state[1:] != state[:-1]
    cc = change & (state[1:] != 1) & (state[:-1] != 1)
    same = ~change
    ok = not bad.any() and labels_ok.all() and not step24.any()
    return CheckReport(
        ok=bool(ok),
        n_samples=int(N),
        counts={s: int(is_[s].sum()) for s in (1, 2, 3, 4)},
        violations=viol,
        max_penetration=float(M["pen"].max()) if N else 0.0,
        max_contact_gap=float(gaps.max()) if gaps.size else 0.0,
        max_jump=float(dp[cc].max()) if cc.any() else 0.0,
        max_jump_bottom=float(db[cc].max()) if cc.any() else 0.0,
        max_jump_angle=float(dang[cc].max()) if cc.any() else 0.0,
        max_step=float(dp[same].max()) if same.any() else 0.0,
        free_in_hole=int((is_[1] & (M["hmin"] < -tol)).sum()),
        messages=msgs,
    )
