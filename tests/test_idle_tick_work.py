"""A tick where little moves does little work (issue #16): the solver colours a steady set of
contacts once, and interest management locates only the entities that moved. Counted calls,
not timings; the answers are those of doing the work again."""

from __future__ import annotations

import sys

import numpy as np

from dve.interest_mgmt.awareness import AwarenessProfile
from dve.interest_mgmt.bsp import BspTree
from dve.interest_mgmt.grid import GridSpec
from dve.interest_mgmt.manager import InterestConfig, InterestManager
from dve.sim import BodyKind, World, step
from dve.sim.physics import shapes

from office_grid import grid_building

solver_module = sys.modules["dve.sim.physics.solver"]
DT = 1 / 60


def test_a_rolling_ball_is_coloured_once_and_steps_as_if_coloured_every_step(
        monkeypatch) -> None:
    def world() -> World:
        w = World()
        w.add_body(shapes.plane(), kind=BodyKind.STATIC)
        w.add_body(shapes.sphere(0.2), (0, 0, 0.2), linear_velocity=(1.0, 0.0, 0.0))
        return w

    fresh = world()  # every step coloured anew: no colouring kept from the last step
    for _ in range(30):
        step(fresh, DT)
        fresh.contact_cache.solver.coloring = None
    calls = []
    real = solver_module.color_batches
    monkeypatch.setattr(solver_module, "color_batches",
                        lambda *args: calls.append(1) or real(*args))
    kept = world()
    for _ in range(30):
        step(kept, DT)
    assert len(calls) == 1  # one contact, the same each step: coloured at the first
    np.testing.assert_array_equal(kept.position, fresh.position)
    np.testing.assert_array_equal(kept.angular_velocity, fresh.angular_velocity)


def test_interest_locates_only_the_entities_that_moved(monkeypatch) -> None:
    building = grid_building(3, 3, seed=1)
    manager = InterestManager(InterestConfig(grid=GridSpec(15.0)), building, np.zeros(0, int))
    located = []
    real = BspTree.locate
    monkeypatch.setattr(BspTree, "locate",
                        lambda tree, points: located.append(len(points)) or real(tree, points))
    rng = np.random.default_rng(3)
    pos = rng.uniform(-5.0, 40.0, (50, 3))
    q = np.tile([0.0, 0.0, 0.0, 1.0], (50, 1))
    profile = AwarenessProfile.uniform(50, (1,) * 4, (10,) * 4, (10,) * 4)
    manager.update(pos, q, profile)
    manager.update(pos, q, profile)  # nothing moved
    pos[[4, 17]] = rng.uniform(-5.0, 40.0, (2, 3))
    rooms = manager.update(pos, q, profile).rooms
    assert located == [50, 2]
    np.testing.assert_array_equal(rooms, real(building.bsp, pos))
