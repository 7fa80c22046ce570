"""Interest management of a world where nothing moved is the last tick's, at no cost."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from dve.interest_mgmt.manager import InterestManager, TickResult
from dve.server.publishing import Publisher, interest_config
from dve.sim import quat

N = 40


def _publisher() -> Publisher:
    return Publisher(interest_config(25.0, "239.255.1.0/24", "239.255.2.0/24", 3000), None)


def _table(position: np.ndarray, orientation: np.ndarray) -> SimpleNamespace:
    return SimpleNamespace(world=SimpleNamespace(position=position, orientation=orientation,
                                                 count=len(position)))


def _world(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.uniform(-60, 60, (N, 3)), quat.normalize(rng.normal(size=(N, 4)))


def test_an_unchanged_world_is_not_matched_again(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[int] = []
    update = InterestManager.update

    def counting(self, *args):  # type: ignore[no-untyped-def]
        calls.append(1)
        return update(self, *args)

    monkeypatch.setattr(InterestManager, "update", counting)
    publisher = _publisher()
    position, orientation = _world(1)
    rows = np.arange(N)
    first = publisher.interest(_table(position, orientation)).publish_group[rows]
    for _ in range(3):
        np.testing.assert_array_equal(
            publisher.interest(_table(position, orientation)).publish_group[rows], first)
    assert len(calls) == 1
    position[5, 0] += 0.5
    publisher.interest(_table(position, orientation))
    assert len(calls) == 2


def _same(a: TickResult, b: TickResult) -> None:
    np.testing.assert_array_equal(a.publish_group, b.publish_group)
    np.testing.assert_array_equal(a.rooms, b.rooms)
    np.testing.assert_array_equal(a.aura, b.aura)
    for x, y in ((a.relevant, b.relevant), (a.changes.joins, b.changes.joins),
                 (a.changes.leaves, b.changes.leaves)):
        np.testing.assert_array_equal(x.offsets, y.offsets)
        np.testing.assert_array_equal(x.indices, y.indices)
        if y.values is not None:
            np.testing.assert_array_equal(x.values, y.values)


@pytest.mark.parametrize("seed", [2, 3])
def test_reused_results_are_what_an_update_returns(seed: int) -> None:
    """Subscribers that stand still for a while, then walk: joins, leaves, relevance."""
    fast, full = _publisher(), _publisher()
    subscribers = np.array([0, 1, 2])
    fast.set_subscribers(subscribers)
    full.set_subscribers(subscribers)
    position, orientation = _world(seed)
    rng = np.random.default_rng(seed)
    for tick in range(60):
        if tick % 10 > 6:  # three ticks in ten, some entities walk (subscribers too)
            walk = rng.random(N) < 0.3
            position[walk, :2] += rng.normal(0, 8.0, (int(walk.sum()), 2))
        reused = fast.interest(_table(position, orientation))
        full._seen = None  # always a full update
        _same(reused, full.interest(_table(position, orientation)))
