"""Receiver side of dead reckoning: a struct-of-arrays table of remote entities.

Every remote entity is extrapolated from its latest update at frame time. When an update
arrives, the entity does not jump to the new extrapolation: the table snapshots what it
showed at that moment (position, velocity, acceleration, orientation, angular velocity),
keeps extrapolating that snapshot, and blends from it to the new extrapolation with a
smoothstep weight (projective velocity blending). The weight has zero slope at both ends, so
shown position and velocity stay continuous, and an update arriving mid-blend simply starts
a new blend from what is on screen. A blend lasts ``blend_time`` or the time since the
entity's previous update, whichever is shorter: an entity updated every tick then follows
its updates at once instead of lagging behind a chain of restarted blends. Orientation blends the
same way by slerp. Entities silent for longer than ``timeout`` (DIS: 12 s) are dropped.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dve.sim import quat
from dve.sim.dead_reckoning.models import DeadReckoningError, DRState
from dve.sim.orientation import slerp
from dve.sim.quat import from_rotation_vector

DEFAULT_TIMEOUT = 12.0  # s: 2.4 x the 5 s heartbeat
DEFAULT_BLEND_TIME = 0.25  # s
_DERIVATIVE_STEP = 1e-3  # s, for the acceleration of a body-axis path
_MIN_BLEND = 1e-3  # s, for two updates of one entity at the same instant


@dataclass
class _Snapshot:
    """What was on screen when the latest update arrived, extrapolated on its own."""

    time: np.ndarray
    blend: np.ndarray  # seconds this blend lasts
    position: np.ndarray
    velocity: np.ndarray  # world axes
    acceleration: np.ndarray  # world axes
    orientation: np.ndarray
    angular_velocity: np.ndarray  # body axes

    def at(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        tau = (now - self.time)[:, None]
        p = self.position + self.velocity * tau + 0.5 * self.acceleration * tau * tau
        q = quat.multiply(self.orientation, from_rotation_vector(self.angular_velocity * tau))
        return p, q


def _smoothstep(s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weight ``3s^2 - 2s^3`` on [0, 1] and its derivative with respect to ``s``."""
    s = np.clip(s, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s), 6.0 * s * (1.0 - s)


class RemoteEntityTable:
    """Remote entities keyed by entity id, extrapolated and smoothed for display."""

    def __init__(
        self, blend_time: float = DEFAULT_BLEND_TIME, timeout: float = DEFAULT_TIMEOUT
    ) -> None:
        if blend_time <= 0.0 or timeout <= 0.0:
            raise DeadReckoningError("blend_time and timeout must be positive")
        self.blend_time = blend_time
        self.timeout = timeout
        self.ids = np.zeros(0, np.int64)
        self.state = DRState.empty(0)
        self.last_update = np.zeros(0)
        self._snap = _Snapshot(
            np.zeros(0),
            np.zeros(0),
            np.zeros((0, 3)),
            np.zeros((0, 3)),
            np.zeros((0, 3)),
            np.zeros((0, 4)),
            np.zeros((0, 3)),
        )
        self._order = np.zeros(0, np.intp)

    def __len__(self) -> int:
        return len(self.ids)

    def rows(self, ids: np.ndarray | Sequence[int]) -> np.ndarray:
        """Rows of the given ids, -1 for ids not in the table."""
        ids = np.asarray(ids, np.int64)
        out = np.full(ids.shape, -1, np.intp)
        if not len(self.ids):
            return out
        sorted_ids = self.ids[self._order]
        at = np.minimum(np.searchsorted(sorted_ids, ids), len(sorted_ids) - 1)
        found = sorted_ids[at] == ids
        out[found] = self._order[at[found]]
        return out

    # ------------------------------------------------------------------ updates
    def apply(self, now: float, ids: np.ndarray | Sequence[int], state: DRState) -> np.ndarray:
        """Take in updates received at ``now`` (one state row per id; a repeated id keeps its
        last row). Returns the ids that were new to the table."""
        ids = np.asarray(ids, np.int64)
        if len(ids) != len(state):
            raise DeadReckoningError(f"{len(ids)} ids for {len(state)} states")
        last = len(ids) - 1 - np.unique(ids[::-1], return_index=True)[1]
        ids, state = ids[last], state.take(last)
        rows = self.rows(ids)
        known = rows >= 0
        old_rows = rows[known]
        if old_rows.size:
            self._snapshot(now, old_rows)
            self.state.put(old_rows, state.take(np.flatnonzero(known)))
            self.last_update[old_rows] = now
        new_ids = ids[~known]
        if new_ids.size:
            self._append(now, new_ids, state.take(np.flatnonzero(~known)))
        return new_ids

    def _snapshot(self, now: float, rows: np.ndarray) -> None:
        """Freeze what ``rows`` show now so the next blend starts from it."""
        p, q, v, weight = self._shown(now, rows)
        h = _DERIVATIVE_STEP
        old = self.state.take(rows)
        old_accel = (old.velocity_at(now + h) - old.velocity_at(now - h)) / (2.0 * h)
        keep, take = (1.0 - weight)[:, None], weight[:, None]
        snap = self._snap
        snap.acceleration[rows] = keep * snap.acceleration[rows] + take * old_accel
        snap.angular_velocity[rows] = (
            keep * snap.angular_velocity[rows] + take * old.angular_velocity
        )
        snap.blend[rows] = np.clip(now - self.last_update[rows], _MIN_BLEND, self.blend_time)
        snap.time[rows] = now
        snap.position[rows] = p
        snap.velocity[rows] = v
        snap.orientation[rows] = q

    def _append(self, now: float, ids: np.ndarray, state: DRState) -> None:
        n = len(ids)
        self.ids = np.concatenate((self.ids, ids))
        fields = self.state.fields()
        self.state = DRState(
            **{k: np.concatenate((v, state.fields()[k])) for k, v in fields.items()}
        )
        self.last_update = np.concatenate((self.last_update, np.full(n, float(now))))
        p, q = state.at(now)
        # A snapshot one blend time old: the weight is already 1, a new entity shows at once.
        zeros = np.zeros((n, 3))
        fresh = _Snapshot(
            np.full(n, now - self.blend_time),
            np.full(n, self.blend_time),
            p,
            zeros,
            zeros,
            q,
            zeros,
        )
        snap = self._snap
        self._snap = _Snapshot(
            *(np.concatenate((getattr(snap, f), getattr(fresh, f))) for f in _SNAP_FIELDS)
        )
        self._order = np.argsort(self.ids, kind="stable")

    # ------------------------------------------------------------------ display
    def extrapolated(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        """Plain dead reckoning of every entity at ``now`` from its latest update."""
        return self.state.at(now)

    def smoothed(self, now: float) -> tuple[np.ndarray, np.ndarray]:
        """What to draw at ``now``: positions ``(N, 3)`` and orientations ``(N, 4)``."""
        p, q, _, _ = self._shown(now, np.arange(len(self)))
        return p, q

    def _shown(self, now: float, rows: np.ndarray):
        """Shown position, orientation, velocity and blend weight of ``rows`` at ``now``."""
        snap = _Snapshot(*(getattr(self._snap, f)[rows] for f in _SNAP_FIELDS))
        new = self.state.take(rows)
        new_p, new_q = new.at(now)
        old_p, old_q = snap.at(now)
        weight, slope = _smoothstep((now - snap.time) / snap.blend)
        tau = (now - snap.time)[:, None]
        old_v = snap.velocity + snap.acceleration * tau
        w = weight[:, None]
        p = old_p + w * (new_p - old_p)
        v = (1.0 - w) * old_v + w * new.velocity_at(now)
        v += (slope / snap.blend)[:, None] * (new_p - old_p)
        q = slerp(old_q, new_q, weight)
        return p, q, v, weight

    # ------------------------------------------------------------------ leaving
    def expire(self, now: float) -> np.ndarray:
        """Drop entities not heard of for longer than ``timeout``; returns their ids."""
        stale = now - self.last_update > self.timeout
        gone = self.ids[stale]
        if gone.size:
            self._keep(~stale)
        return gone

    def remove(self, ids: np.ndarray | Sequence[int]) -> None:
        """Drop entities (Remove Entity PDU, appearance deactivated); unknown ids are ignored."""
        rows = self.rows(ids)
        keep = np.ones(len(self), bool)
        keep[rows[rows >= 0]] = False
        self._keep(keep)

    def _keep(self, keep: np.ndarray) -> None:
        rows = np.flatnonzero(keep)
        self.ids = self.ids[rows]
        self.state = self.state.take(rows)
        self.last_update = self.last_update[rows]
        self._snap = _Snapshot(*(getattr(self._snap, f)[rows] for f in _SNAP_FIELDS))
        self._order = np.argsort(self.ids, kind="stable")


_SNAP_FIELDS = (
    "time",
    "blend",
    "position",
    "velocity",
    "acceleration",
    "orientation",
    "angular_velocity",
)
