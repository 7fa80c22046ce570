"""Exact, brute-force awareness: every subscriber against every entity, true line of sight.

The reference the manager is tested and benchmarked against (so it lives with the benchmarks,
not in the package). It shares the awareness formula
(``awareness.pair_awareness``) and the audio rule (sound passes ``audio_hops`` doorways), but
nothing of the matching: no grid, no BSP (rooms by scanning every box), no PVS (vision needs an
unobstructed segment: it must run through air = rooms ∪ doorway boxes the whole way).
Outdoors (in no room) everything is open; indoors and outdoors do not see or hear each other.
"""

from __future__ import annotations

import numpy as np

from dve.interest_mgmt.awareness import (
    AwarenessProfile,
    Medium,
    apply_gates,
    forward_vectors,
    pair_awareness,
)
from dve.interest_mgmt.bsp import locate_brute_force
from dve.interest_mgmt.building import Building
from dve.interest_mgmt.csr import Csr, csr_from_sorted_rows
from dve.interest_mgmt.pvs import hop_reach

_CHUNK_PAIRS = 1 << 18


def segments_clear(p: np.ndarray, q: np.ndarray, air_lo: np.ndarray, air_hi: np.ndarray,
                   tol: float = 1e-9) -> np.ndarray:
    """Does each segment p→q lie inside the union of the closed boxes (i.e. in air)?

    Slab-clip every segment against every box to a parameter interval, then check that the
    intervals, sorted by start, leave no gap in [0, 1].
    """
    d = q - p
    with np.errstate(divide="ignore", invalid="ignore"):
        t_a = (air_lo[None] - p[:, None]) / d[:, None]
        t_b = (air_hi[None] - p[:, None]) / d[:, None]
    parallel = np.abs(d)[:, None, :] < 1e-15
    inside_slab = (p[:, None] >= air_lo[None]) & (p[:, None] <= air_hi[None])
    t0 = np.where(parallel, np.where(inside_slab, -np.inf, np.inf), np.minimum(t_a, t_b))
    t1 = np.where(parallel, np.where(inside_slab, np.inf, -np.inf), np.maximum(t_a, t_b))
    start = np.maximum(t0.max(axis=2), 0.0)
    end = np.minimum(t1.min(axis=2), 1.0)
    empty = start > end
    start[empty], end[empty] = 2.0, -1.0
    order = np.argsort(start, axis=1)
    start = np.take_along_axis(start, order, 1)
    end = np.take_along_axis(end, order, 1)
    reached = np.maximum.accumulate(end, axis=1)
    before = np.concatenate([np.full((len(p), 1), 0.0), reached[:, :-1]], axis=1)
    gap = (start > before + tol) & (before < 1.0 - tol)
    return (~gap.any(axis=1)) & (reached[:, -1] >= 1.0 - tol)


class AwarenessOracle:
    """True awareness of every subscriber for every other entity, by brute force."""

    def __init__(self, building: Building | None, audio_hops: int = 1) -> None:
        self.building = building
        if building is not None:
            self.hear = hop_reach(building, audio_hops)
            self.air_lo = np.concatenate([building.room_lo, building.portal_lo])
            self.air_hi = np.concatenate([building.room_hi, building.portal_hi])

    def rooms(self, positions: np.ndarray) -> np.ndarray:
        if self.building is None:
            return np.full(len(positions), -1, np.int64)
        return locate_brute_force(positions, self.building.room_lo, self.building.room_hi)

    def compute(self, positions: np.ndarray, orientations: np.ndarray,
                profile: AwarenessProfile, subscribers: np.ndarray) -> tuple[Csr, np.ndarray]:
        """Perceivable pairs (level > 0 in a medium, or auras overlapping) as CSR + aura bits."""
        positions = np.asarray(positions, np.float64)
        subscribers = np.asarray(subscribers, np.int64)
        rooms = self.rooms(positions)
        forward = forward_vectors(orientations)
        n = len(positions)
        step = max(1, _CHUNK_PAIRS // max(n, 1))
        rows_out, ents_out, levels_out, auras_out = [], [], [], []
        for first in range(0, len(subscribers), step):
            rows = np.arange(first, min(first + step, len(subscribers)))
            row = np.repeat(rows, n)
            ent = np.tile(np.arange(n), len(rows))
            obs = subscribers[row]
            keep = ent != obs
            row, ent, obs = row[keep], ent[keep], obs[keep]
            level, aura = pair_awareness(positions[ent] - positions[obs], forward[obs], profile,
                                         obs, ent)
            apply_gates(level, aura, self._gates(positions, rooms, obs, ent, level))
            hit = (level.max(axis=1) > 0) | (aura != 0)
            rows_out.append(row[hit])
            ents_out.append(ent[hit])
            levels_out.append(level[hit])
            auras_out.append(aura[hit])
        row = np.concatenate(rows_out) if rows_out else np.zeros(0, np.int64)
        return (csr_from_sorted_rows(row, np.concatenate(ents_out) if ents_out else row,
                                     len(subscribers),
                                     np.concatenate(levels_out) if levels_out else None),
                np.concatenate(auras_out) if auras_out else np.zeros(0, np.uint8))

    def _gates(self, positions: np.ndarray, rooms: np.ndarray, obs: np.ndarray,
               ent: np.ndarray, level: np.ndarray) -> np.ndarray:
        ro, re = rooms[obs], rooms[ent]
        both_out = (ro < 0) & (re < 0)
        gate = np.where(both_out, 3, 0).astype(np.uint8)
        if self.building is None:
            return gate
        both_in = (ro >= 0) & (re >= 0)
        gate[both_in] |= (self.hear[ro[both_in], re[both_in]] * 2).astype(np.uint8)
        test = np.flatnonzero(both_in & (level[:, Medium.VISUAL] > 0))
        for part in np.array_split(test, max(1, len(test) // 4096)):
            clear = segments_clear(positions[obs[part]], positions[ent[part]],
                                   self.air_lo, self.air_hi)
            gate[part] |= clear.astype(np.uint8)
        return gate
