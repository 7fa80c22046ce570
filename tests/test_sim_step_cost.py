"""A step's work follows what moves: sleeping bodies are not broad-phase queries, and the
solver's colouring needs few sweeps. Work counts, never wall-clock time."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from dve.sim import BodyKind, World, step
from dve.sim.physics import shapes
from dve.sim.physics.coupling import Coupling, couple
from dve.sim.physics.solver import color_batches

collision_module = sys.modules["dve.sim.physics.collision"]
DT = 1 / 60


def _sleeping_yard(crates: int = 20) -> World:
    """A plane with a row of crates, stepped until every crate sleeps."""
    w = World()
    w.add_body(shapes.plane(), kind=BodyKind.STATIC)
    for k in range(crates):
        w.add_body(shapes.box((0.25, 0.25, 0.25)), (1.0 * k, 0.0, 0.25))
    for _ in range(600):
        if not np.any(w.awake[w.kind == BodyKind.DYNAMIC]):
            break
        step(w, DT)
    assert not np.any(w.awake[w.kind == BodyKind.DYNAMIC])
    return w


def _count_queries(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Boxes passed to the movers' self-pair search, one entry per step."""
    sizes: list[int] = []
    real = collision_module.self_pairs

    def counting(lo: np.ndarray, hi: np.ndarray, cell: float):
        sizes.append(lo.shape[0])
        return real(lo, hi, cell)

    monkeypatch.setattr(collision_module, "self_pairs", counting)
    return sizes


def test_only_awake_bodies_query_the_broad_phase(monkeypatch: pytest.MonkeyPatch) -> None:
    w = _sleeping_yard()
    ball = w.add_body(shapes.sphere(0.2), (5.0, 2.0, 0.21))
    w.linear_velocity[w.row(ball)] = (0.0, -3.0, 0.0)  # rolls into the crate at x = 5
    sizes = _count_queries(monkeypatch)
    woke = False
    for _ in range(60):
        step(w, DT)
        woke |= bool(w.awake[6])  # the crate at x = 5 (row 6: after the plane)
    assert woke, "the ball should have reached and woken its crate"
    awake_dynamic = 2  # at most the ball and the crate it hit
    assert sizes and max(sizes) <= awake_dynamic
    assert not np.any(np.delete(w.awake[1:21], 5))  # every other crate slept throughout


def test_a_coupled_tool_is_one_small_island(monkeypatch: pytest.MonkeyPatch) -> None:
    """A haptic proxy resting on the ground among sleeping crates: each step's broad phase
    queries the proxy alone, not the yard."""
    w = _sleeping_yard()
    tool = w.add_body(shapes.sphere(0.05), (5.0, 2.0, 0.3), mass=0.2)
    couple(w, Coupling(tool, np.array([5.0, 2.0, 0.3]), np.array([0.0, 0.0, 0.0, 1.0])))
    sizes = _count_queries(monkeypatch)
    for _ in range(30):
        step(w, DT)
    assert sizes == [1] * 30


def _valid(batches: list[np.ndarray], a: np.ndarray, b: np.ndarray, moving: np.ndarray) -> bool:
    for idx in batches:
        bodies = np.concatenate((a[idx][moving[a[idx]]], b[idx][moving[b[idx]]]))
        if np.unique(bodies).shape[0] != bodies.shape[0]:
            return False
    return np.array_equal(np.sort(np.concatenate(batches)), np.arange(a.shape[0]))


@pytest.mark.parametrize("balls", [4, 8, 16, 40])
def test_a_chain_of_balls_on_a_ramp_takes_three_colours(balls: int) -> None:
    """Each ball touches the ramp (static, row 0) and its neighbours: three colours, the
    largest degree, so each solver iteration makes three sweeps."""
    chain = np.arange(1, balls)
    a = np.concatenate((chain, np.arange(1, balls + 1)))
    b = np.concatenate((chain + 1, np.zeros(balls, np.int64)))
    moving = np.ones(balls + 1, bool)
    moving[0] = False
    batches = color_batches(a, b, moving)
    assert _valid(batches, a, b, moving)
    assert len(batches) == 3


def test_colouring_a_pile_is_valid_and_near_its_degree() -> None:
    rng = np.random.default_rng(7)
    n, m = 300, 1200
    a, b = rng.integers(0, n, m), rng.integers(0, n, m)
    keep = a != b
    a, b = a[keep], b[keep]
    moving = rng.random(n) > 0.1
    batches = color_batches(a, b, moving)
    assert _valid(batches, a, b, moving)
    degree = np.bincount(np.concatenate((a[moving[a]], b[moving[b]])), minlength=n).max()
    assert len(batches) <= degree + 3
    again = color_batches(a, b, moving)  # deterministic
    assert all(np.array_equal(x, y) for x, y in zip(batches, again, strict=True))
