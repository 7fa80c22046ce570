"""Resting entities cost the dead-reckoning publisher nothing but their heartbeat check, and
it decides exactly as when it dead-reckons every entity."""

from __future__ import annotations

import numpy as np
import pytest

from dve.sim import quat
from dve.sim.dead_reckoning.models import DRAlgorithm
from dve.sim.dead_reckoning.publisher import DeadReckoningPublisher

N, DT = 24, 1 / 60


def _publisher(heartbeat: float = 0.5) -> DeadReckoningPublisher:
    algorithm = np.full(N, DRAlgorithm.RVW, np.int8)
    algorithm[:4] = DRAlgorithm.STATIC
    adaptive = np.ones(N, bool)
    adaptive[:4] = False
    return DeadReckoningPublisher(N, algorithm, adaptive=adaptive, heartbeat=heartbeat)


class _Motion:
    """Entities that rest, move, stop and start again (a seeded random schedule)."""

    def __init__(self, seed: int) -> None:
        rng = self.rng = np.random.default_rng(seed)
        self.position = rng.uniform(-5, 5, (N, 3))
        self.orientation = quat.normalize(rng.normal(size=(N, 4)))
        self.velocity = np.zeros((N, 3))
        self.spin = np.zeros((N, 3))

    def tick(self) -> None:
        rng = self.rng
        start = rng.random(N) < 0.02
        start[:4] = False  # the statics never move
        self.velocity[start] = rng.normal(0, 2, (int(start.sum()), 3))
        self.spin[start] = rng.normal(0, 1, (int(start.sum()), 3))
        stop = rng.random(N) < 0.03
        self.velocity[stop] = 0.0
        self.spin[stop] = 0.0
        moving = np.any(self.velocity != 0, axis=1) | np.any(self.spin != 0, axis=1)
        self.position[moving] += self.velocity[moving] * DT
        self.orientation[moving] = quat.integrate(self.orientation[moving], self.spin[moving],
                                                  DT)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_resting_rows_decide_as_a_full_pass_does(seed: int) -> None:
    fast, full = _publisher(), _publisher()
    full._live_rows = lambda position, orientation, jump: np.arange(full.count)
    motion = _Motion(seed)
    resting_ticks = 0
    for tick in range(600):
        motion.tick()
        now = (tick + 1) * DT
        args = (now, motion.position, motion.orientation, motion.velocity, motion.spin)
        resting_ticks += len(fast._live_rows(motion.position, motion.orientation,
                                             np.zeros(N, bool))) < N
        a, b = fast.decide(*args), full.decide(*args)
        np.testing.assert_array_equal(a.rows, b.rows)
        np.testing.assert_array_equal(a.reasons, b.reasons)
        for name, column in b.state.fields().items():
            np.testing.assert_array_equal(getattr(a.state, name), column, err_msg=name)
        np.testing.assert_array_equal(fast.algorithm, full.algorithm)
        np.testing.assert_array_equal(fast._shadow.peak, full._shadow.peak)
        np.testing.assert_array_equal(fast._shadow.cross_time, full._shadow.cross_time)
    assert resting_ticks > 300  # the shortcut was taken


def test_resting_rows_are_not_extrapolated(monkeypatch: pytest.MonkeyPatch) -> None:
    pub = _publisher(heartbeat=100.0)  # no heartbeat during the test
    motion = _Motion(4)
    state = (motion.position, motion.orientation, np.zeros((N, 3)), np.zeros((N, 3)))
    for tick in range(10):  # published once (created), then at rest, its shadows scored
        pub.decide(tick * DT, *state)
    extrapolated: list[int] = []
    original = type(pub.published).at

    def counting_at(self, now):  # type: ignore[no-untyped-def]
        extrapolated.append(len(self))
        return original(self, now)

    monkeypatch.setattr(type(pub.published), "at", counting_at)
    decision = pub.decide(10 * DT, *state)
    assert len(decision.rows) == 0
    assert not any(extrapolated)  # nothing extrapolated (at most empty calls)
