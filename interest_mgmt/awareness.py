"""Aura, focus and nimbus per entity and medium (MASSIVE / DIVE spatial model of interaction).

For entity A attending to entity B at distance d in medium m:

* focus of A on B:  ``f = clip(1 - d / focus[A, m], 0, 1)``; for vision also 0 outside A's view
  cone (``forward·(B - A) < cos(half angle)·d``). Forward is the entity's local +x axis (DIS).
* nimbus of B on A: ``g = clip(1 - d / nimbus[B, m], 0, 1)`` (a loud or large B has a big nimbus).
* awareness of A for B: ``level = min(f, g)`` — the continuous form of MASSIVE's combination
  table (full only if both are full, none if either is none), so it lies in [0, 1] and is
  perceivable (> 0) exactly when ``d < min(focus[A, m], nimbus[B, m])`` (and B is in the cone).
* aura: A and B can interact in medium m when their auras overlap, ``d < aura[A, m] + aura[B, m]``
  (a text or audio channel opens; for haptics, touch becomes possible). Bit m of the aura mask.

Media other than vision use spheres; the level is therefore symmetric whenever A's focus equals
B's focus and A's nimbus equals B's nimbus.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from .errors import ShapeMismatchError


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
    d = np.sqrt(np.einsum("ij,ij->i", offset, offset)).astype(np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        f = 1.0 - d[:, None] / profile.focus[observer]
        g = 1.0 - d[:, None] / profile.nimbus[observed]
    level = np.clip(np.minimum(f, g), 0.0, 1.0)
    level = np.nan_to_num(level, copy=False)
    cone = profile.cone_cos[observer]
    # a full sphere (cos <= -1) must not lose a pair to float32 rounding of d
    facing = (cone <= -1.0) | (np.einsum("ij,ij->i", offset, forward) >= cone * d)
    level[:, Medium.VISUAL] *= facing
    reach = profile.aura[observer] + profile.aura[observed]
    bits = (d[:, None] < reach) << np.arange(N_MEDIA, dtype=np.uint8)
    return level.astype(np.float32, copy=False), bits.sum(axis=1, dtype=np.uint8)


def apply_gates(level: np.ndarray, aura: np.ndarray, gate: np.ndarray) -> None:
    """Zero what geometry blocks: gate bit 0 lets vision through, bit 1 every other medium."""
    see = (gate & 1).astype(bool)
    hear = (gate & 2).astype(bool)
    level[:, Medium.VISUAL] *= see
    level[:, 1:] *= hear[:, None]
    aura &= (see * np.uint8(1)) | (hear * np.uint8(0b1110))
