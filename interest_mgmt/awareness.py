"""Aura, focus and nimbus per entity and medium (MASSIVE / DIVE spatial model of interaction).

For entity A attending to entity B at distance d in medium m:

* focus of A on B:  ``f = clip(1 - d / focus[A, m], 0, 1)``; for vision also 0 outside A's view
  cone (``forward·(B - A) < cos(half angle)·d``). Forward is the entity's local +x axis (DIS).
* nimbus of B on A: ``g = clip(1 - d / nimbus[B, m], 0, 1)`` (a loud or large B has a big nimbus).
* awareness of A for B: ``level = min(f, g)`` — the continuous form of MASSIVE's combination
  table (full only if both are full, none if either is none), so it lies in [0, 1] and is
  perceivable (> 0) when ``d < min(focus[A, m], nimbus[B, m])`` (and B is in the cone), up to
  float32 rounding: ``d / r`` is evaluated as ``d · (1 / r)`` with the reciprocals cached.
* aura: A and B can interact in medium m when their auras overlap, ``d < aura[A, m] + aura[B, m]``
  (a text or audio channel opens; for haptics, touch becomes possible). Bit m of the aura mask.

Media other than vision use spheres; the level is therefore symmetric whenever A's focus equals
B's focus and A's nimbus equals B's nimbus.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum
from functools import cached_property

import numpy as np

from dve.interest_mgmt.errors import ShapeMismatchError


class Medium(IntEnum):
    VISUAL = 0
    AUDIO = 1
    TEXT = 2
    HAPTIC = 3


N_MEDIA = len(Medium)


@dataclass(frozen=True)
class AwarenessProfile:
    """Struct-of-arrays spatial model: radii (n, 4) per medium in metres, view cone per entity."""

    aura: np.ndarray
    focus: np.ndarray
    nimbus: np.ndarray
    cone_cos: np.ndarray  # (n,) cosine of the visual focus half-angle; -1 = all around

    def __post_init__(self) -> None:
        n = len(self.cone_cos)
        for name in ("aura", "focus", "nimbus"):
            if getattr(self, name).shape != (n, N_MEDIA):
                raise ShapeMismatchError(f"{name} must be ({n}, {N_MEDIA}), "
                                         f"got {getattr(self, name).shape}")

    @property
    def n(self) -> int:
        return len(self.cone_cos)

    @cached_property
    def inverse(self) -> tuple[np.ndarray, np.ndarray]:
        """``1 / focus`` and ``1 / nimbus`` (inf for a zero radius): the level's divisions.

        Profiles are values: build a new one rather than editing the arrays in place.
        """
        with np.errstate(divide="ignore"):
            return (np.float32(1.0) / self.focus).astype(np.float32), (
                np.float32(1.0) / self.nimbus).astype(np.float32)

    @cached_property
    def widest_aura(self) -> np.ndarray:
        """Each entity's largest aura over the media: beyond the sum of two of these no
        aura overlaps in any medium."""
        return np.maximum.reduce([self.aura[:, m] for m in range(N_MEDIA)])

    @cached_property
    def widest(self) -> tuple[np.ndarray, np.ndarray]:
        """Largest nimbus and aura per medium over all entities (profiles are values: build a
        new one rather than editing the arrays in place)."""
        return self.nimbus.max(axis=0, initial=0.0), self.aura.max(axis=0, initial=0.0)

    @classmethod
    def uniform(cls, n: int, aura: tuple[float, ...], focus: tuple[float, ...],
                nimbus: tuple[float, ...], cone_half_angle_deg: float = 180.0) -> AwarenessProfile:
        """Every entity alike (radii per medium: visual, audio, text, haptic)."""
        def rows(v: tuple[float, ...]) -> np.ndarray:
            return np.tile(np.asarray(v, np.float32), (n, 1))

        return cls(rows(aura), rows(focus), rows(nimbus),
                   np.full(n, np.cos(np.radians(cone_half_angle_deg)), np.float32))


def forward_vectors(orientations: np.ndarray) -> np.ndarray:
    """Local +x axis of unit quaternions ``(x, y, z, w)`` rotated into the world frame."""
    q = np.asarray(orientations, np.float64)
    if q.ndim != 2 or q.shape[1] != 4:
        raise ShapeMismatchError(f"orientations must be (n, 4), got {q.shape}")
    x, y, z, w = q.T
    return np.column_stack([1 - 2 * (y * y + z * z), 2 * (x * y + w * z), 2 * (x * z - w * y)])


def pair_awareness(offset: np.ndarray, forward: np.ndarray, profile: AwarenessProfile,
                   observer: np.ndarray, observed: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Levels (k, 4) of observer → observed pairs and their aura mask (k,) uint8.

    ``offset`` = observed position − observer position (k, 3); ``forward`` is the observer's.
    """
    ox, oy, oz = offset[:, 0], offset[:, 1], offset[:, 2]
    d = np.sqrt(squared_length(ox, oy, oz)).astype(np.float32)
    along = ox * forward[:, 0] + oy * forward[:, 1] + oz * forward[:, 2]
    return awareness_levels(d, along, profile, observer, observed)


def squared_length(x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """``x² + y² + z²`` in one fixed order, so matcher and oracle round every pair alike."""
    out = x * x
    out += y * y
    out += z * z
    return out


def awareness_levels(d: np.ndarray, along: np.ndarray, profile: AwarenessProfile,
                     observer: np.ndarray, observed: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Levels (k, 4) and aura bits (k,) from float32 distances and ``forward·offset`` (float64).

    This is the per-pair hot path of both matcher and oracle, so both get bit-identical levels
    from the same distances. ``d / r`` is evaluated as ``d · (1 / r)``; the distance is
    repeated to (k, 4) once, as numpy broadcasts over an inner axis of 4 several times slower.
    """
    d4 = np.repeat(d, N_MEDIA).reshape(-1, N_MEDIA)
    inv_focus, inv_nimbus = profile.inverse
    focus = np.take(inv_focus, observer, axis=0)
    nimbus = np.take(inv_nimbus, observed, axis=0)
    with np.errstate(invalid="ignore"):
        np.multiply(d4, focus, out=focus)
        np.multiply(d4, nimbus, out=nimbus)
    np.subtract(np.float32(1.0), focus, out=focus)
    np.subtract(np.float32(1.0), nimbus, out=nimbus)
    level = np.minimum(focus, nimbus, out=focus)
    np.fmax(level, np.float32(0.0), out=level)  # also 0/0 (zero radius at zero distance) → 0
    cone = np.take(profile.cone_cos, observer)
    # a full sphere (cos <= -1) must not lose a pair to float32 rounding of d
    level[:, Medium.VISUAL] *= (cone <= -1.0) | (along >= cone * d)
    # auras are small: only pairs closer than both widest auras can overlap in any medium
    widest = profile.widest_aura
    close = np.flatnonzero(d < np.take(widest, observer) + np.take(widest, observed))
    bits = np.zeros(len(d), np.uint8)
    reach = np.take(profile.aura, observer[close], axis=0)
    reach += np.take(profile.aura, observed[close], axis=0)
    bits[close] = pack_media_bits(d4[close] < reach)
    return level, bits


def pack_media_bits(flags: np.ndarray) -> np.ndarray:
    """(k, 4) bool → (k,) uint8 with bit m = medium m (one multiply instead of ``packbits``)."""
    word = np.ascontiguousarray(flags).view(np.uint32).reshape(-1)
    # bytes b0..b3 (each 0/1) become bits 24..27: b_j << 8j times 2^(24 - 7j), no carries
    return ((word * np.uint32(0x01020408)) >> np.uint32(24)).astype(np.uint8)


def gate_radii(profile: AwarenessProfile, observers: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
    """Per observer: the farthest anything can be perceived or touched in every direction
    (non-visual media and auras), and the farthest it can be seen inside its view cone.

    Both are bounds over every possible observed entity (widest nimbus and aura of all), so a
    pair beyond them has zero level in every medium and no aura contact.
    """
    focus = profile.focus[observers]
    widest_nimbus, widest_aura = profile.widest
    sphere = np.minimum(focus[:, 1:], widest_nimbus[1:]).max(axis=1, initial=0.0)
    touch = (profile.aura[observers] + widest_aura).max(axis=1)
    visual = np.minimum(focus[:, Medium.VISUAL], widest_nimbus[Medium.VISUAL])
    # slack for the rounding of d · (1 / r) and of float32 radii
    slack = 1.0 + 1e-5
    return (np.maximum(sphere, touch).astype(np.float64) * slack,
            visual.astype(np.float64) * slack)


def ground_cone(forward: np.ndarray, cone_cos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Heading and half-angle (radians) of the ground-plane shadow of each view cone.

    A direction at elevation ψ and azimuth Δ off the heading lies in a cone of half-angle α
    around a forward tilted by φ only if ``cos²φ cos²Δ + sin²φ >= cos²α`` (Cauchy–Schwarz over
    ψ), so its ground direction is within ``arccos(√(cos²α − sin²φ) / cos φ)`` of the heading;
    cones of α >= 90° or tilted past ``90° − α`` cover every ground direction (half-angle π).
    """
    f = forward / np.maximum(np.linalg.norm(forward, axis=1), 1e-300)[:, None]
    level = np.hypot(f[:, 0], f[:, 1])
    cos_a = cone_cos.astype(np.float64)
    c2 = cos_a**2 - f[:, 2] ** 2
    full = (cos_a <= 0) | (c2 <= 0) | (level < 1e-9)
    with np.errstate(invalid="ignore", divide="ignore"):
        half = np.arccos(np.clip(np.sqrt(np.maximum(c2, 0.0)) / level, 0.0, 1.0))
    return np.arctan2(f[:, 1], f[:, 0]), np.where(full, np.pi, half)


def apply_gates(level: np.ndarray, aura: np.ndarray, gate: np.ndarray) -> None:
    """Zero what geometry blocks: gate bit 0 lets vision through, bit 1 every other medium."""
    see = (gate & 1).astype(bool)
    hear = (gate & 2).astype(bool)
    level[:, Medium.VISUAL] *= see
    level[:, 1:] *= hear[:, None]
    aura &= (see * np.uint8(1)) | (hear * np.uint8(0b1110))
