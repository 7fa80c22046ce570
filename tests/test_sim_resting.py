"""A world at rest steps cheaply: no broad phase or solve, and the same state as a full step."""

from __future__ import annotations

import sys

import numpy as np
import pytest

from dve.sim import BodyKind, World, step
from dve.sim.physics import shapes

step_module = sys.modules["dve.sim.physics.step"]
DT = 1 / 60


def _resting_world() -> World:
    """Ground, a stack of two crates and a ball, stepped until every dynamic body sleeps."""
    w = World()
    w.add_body(shapes.plane(), kind=BodyKind.STATIC)
    w.add_body(shapes.box((0.25, 0.25, 0.25)), (0, 0, 0.25))
    w.add_body(shapes.box((0.25, 0.25, 0.25)), (0, 0, 0.75))
    w.add_body(shapes.sphere(0.2), (2, 0, 0.2))
    for _ in range(600):
        if not np.any(w.awake[w.kind == BodyKind.DYNAMIC]):
            break
        step(w, DT)
    assert not np.any(w.awake[w.kind == BodyKind.DYNAMIC])
    return w


def _state(w: World) -> dict[str, np.ndarray]:
    return {name: column[: w.count].copy() for name, column in w._cols.items()}


def _no_collision_detection(*_args: object, **_kwargs: object) -> None:
    raise AssertionError("a resting world ran the collision detection")


def test_a_resting_world_only_advances_its_clock(monkeypatch: pytest.MonkeyPatch) -> None:
    w = _resting_world()
    step(w, DT)  # the first step that finds nothing to move is a full one
    before, t0 = _state(w), w.time
    monkeypatch.setattr(step_module, "find_contacts", _no_collision_detection)
    for _ in range(10):
        result = step(w, DT)
        assert len(result.contacts) == 0 and len(result.events) == 0
    assert w.time == pytest.approx(t0 + 10 * DT)
    after = _state(w)
    for name, column in before.items():
        np.testing.assert_array_equal(after[name], column, err_msg=name)


def _push_and_step(w: World, steps: int) -> None:
    for k in range(steps):
        if k == 20:  # something wakes the resting world: a ball thrown at the stack
            ball = w.add_body(shapes.sphere(0.1), (-2, 0, 0.75))
            w.linear_velocity[w.row(ball)] = (8.0, 0.0, 0.0)
        step(w, DT)


def test_resting_steps_leave_the_world_as_full_steps_do(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Bit for bit, also after the world wakes up again (collision cache, warm starts)."""
    fast = _resting_world()
    _push_and_step(fast, 120)
    monkeypatch.setattr(step_module, "_still", lambda _world: False)  # never skip a step
    full = _resting_world()
    _push_and_step(full, 120)
    assert fast.time == full.time
    state_fast, state_full = _state(fast), _state(full)
    for name, column in state_full.items():
        np.testing.assert_array_equal(state_fast[name], column, err_msg=name)


def test_an_added_body_ends_the_rest() -> None:
    w = _resting_world()
    for _ in range(3):
        step(w, DT)
    box = w.add_body(shapes.box((0.1, 0.1, 0.1)), (4, 0, 1.0))
    for _ in range(30):
        step(w, DT)
    assert w.position[w.row(box), 2] < 0.5  # it fell: full steps again


def test_a_moving_kinematic_body_is_not_rest() -> None:
    w = _resting_world()
    for _ in range(3):
        step(w, DT)
    mover = w.add_body(shapes.box((0.1, 0.1, 0.1)), (4, 0, 1.0), kind=BodyKind.KINEMATIC)
    w.linear_velocity[w.row(mover)] = (1.0, 0.0, 0.0)
    for _ in range(30):
        step(w, DT)
    assert w.position[w.row(mover), 0] == pytest.approx(4.5)
