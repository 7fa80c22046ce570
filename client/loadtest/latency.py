"""End-to-end latency of an intent: AvatarControl sent -> the Entity State it caused is back
at the client's socket (the kernel's receive stamp; the time it then waited in the client's
own queue is kept apart as the backlog).

The protocol carries no echo of an intent, so the match is by content: an intent is
answered by the first Entity State of the client's own avatar whose velocity is the one
the intent asked for (the server applies a new velocity exactly, up to the float32 of the
PDU, and publishes the avatar in the tick that applies it). Intents are registered only
when the wish changes, so a re-send of the same wish does not restart the clock; a state
that answers an intent also settles every older one still waiting (they were superseded
before the server showed them). Intents left unanswered past a time-out are counted.

Entity State velocities of body-axis dead-reckoning algorithms (FPB/RPB/RVB/FVB) are in
the entity's axes; :func:`world_velocity` turns them into world axes first.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from dve.sim.dead_reckoning.models import DRAlgorithm
from dve.sim.orientation import world_to_body_matrix

#: m/s per component: well above float32 rounding of walking speeds, well below any turn.
VELOCITY_TOLERANCE = 1e-3
_BODY_AXES = (DRAlgorithm.FPB, DRAlgorithm.RPB, DRAlgorithm.RVB, DRAlgorithm.FVB)


def world_velocity(velocity: np.ndarray, euler: np.ndarray, algorithm: np.ndarray) -> np.ndarray:
    """Linear velocities (N, 3) of Entity State rows in world axes."""
    velocity = np.asarray(velocity, np.float64).reshape(-1, 3)
    body = np.isin(np.asarray(algorithm).reshape(-1), _BODY_AXES)
    if not body.any():
        return velocity
    out = velocity.copy()
    to_body = world_to_body_matrix(np.asarray(euler, np.float64).reshape(-1, 3)[body])
    out[body] = np.einsum("nji,nj->ni", to_body, velocity[body])  # transpose: body -> world
    return out


class IntentMatcher:
    """Pending intents of one client and the latencies measured so far (seconds)."""

    def __init__(self, tolerance: float = VELOCITY_TOLERANCE) -> None:
        self.tolerance = tolerance
        self.pending: deque[tuple[float, np.ndarray]] = deque()
        self.latencies: list[float] = []
        self.backlogs: list[float] = []  # of the answering states, in the client's queue
        self.unanswered = 0
        self.registered = 0
        self._last: np.ndarray | None = None

    def sent(self, now: float, velocity: np.ndarray) -> bool:
        """Note an AvatarControl sent at ``now``; True when it is a new wish (registered)."""
        velocity = np.asarray(velocity, np.float64).reshape(3)
        if self._last is not None and np.abs(velocity - self._last).max() <= self.tolerance:
            return False
        self._last = velocity.copy()
        self.pending.append((now, velocity.copy()))
        self.registered += 1
        return True

    def observed(self, now: float, velocity: np.ndarray, backlog: float = 0.0) -> float | None:
        """An Entity State of the own avatar with this world velocity, read at ``now``,
        ``backlog`` seconds after it reached the client's socket; returns the latency it
        settles (intent sent -> state arrived), if any. The backlog (the client's own
        queue: on one load-generator machine, the other bots' work) is kept apart."""
        velocity = np.asarray(velocity, np.float64).reshape(3)
        for index, (sent_at, wanted) in enumerate(self.pending):
            if np.abs(wanted - velocity).max() <= self.tolerance:
                for _ in range(index + 1):
                    self.pending.popleft()
                latency = max(0.0, now - backlog - sent_at)
                self.latencies.append(latency)
                self.backlogs.append(backlog)
                return latency
        return None

    def expire(self, now: float, timeout: float) -> int:
        """Drop intents waiting longer than ``timeout``; returns how many went unanswered."""
        dropped = 0
        while self.pending and now - self.pending[0][0] > timeout:
            self.pending.popleft()
            dropped += 1
        self.unanswered += dropped
        return dropped
