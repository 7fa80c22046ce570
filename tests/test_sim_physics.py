"""Physical checks of the solver, continuous collision, determinism, events, sleeping."""

from __future__ import annotations

import numpy as np
import pytest

from dve.sim import BodyKind, StepConfig, World, load_default_world, step
from dve.sim.physics import shapes
from dve.sim.physics.coupling import Coupling, couple
from dve.sim.physics.sleep import SleepConfig

NO_SLEEP = StepConfig(sleep=SleepConfig(enabled=False))


def _ground(world: World, friction: float = 0.5) -> int:
    return world.add_body(shapes.plane(), kind=BodyKind.STATIC, friction=friction)


def test_stack_of_ten_boxes_stands_for_ten_seconds() -> None:
    w = World()
    _ground(w, 0.6)
    for i in range(10):
        w.add_body(shapes.box((0.5, 0.5, 0.5)), (0, 0, 0.5 + i), friction=0.6)
    start = w.position.copy()
    worst = 0.0
    for _ in range(600):  # 10 s at 60 Hz with the default solver settings
        step(w, 1 / 60, NO_SLEEP)
        worst = max(worst, float(np.linalg.norm(w.position - start, axis=1).max()))
    assert worst < 0.01


@pytest.mark.parametrize("e", [0.5, 0.8])
def test_ball_bounces_to_e_squared_height(e: float) -> None:
    dt, r = 1 / 240, 0.1
    w = World()
    _ground(w)
    row = w.row(w.add_body(shapes.sphere(r), (0, 0, 1.0 + r), restitution=e))
    heights = []
    for _ in range(int(1.6 / dt)):
        step(w, dt, NO_SLEEP)
        heights.append(w.position[row, 2] - r)
    heights = np.array(heights)
    hit = int(np.argmin(heights[: int(0.6 / dt)]))
    peak = heights[hit:].max()
    assert peak == pytest.approx(e * e, rel=0.02)


def test_sliding_box_decelerates_at_mu_g() -> None:
    mu, dt = 0.4, 1 / 240
    w = World()
    _ground(w, mu)
    row = w.row(w.add_body(shapes.box((0.25, 0.25, 0.1)), (0, 0, 0.1), friction=mu,
                           linear_velocity=(4.0, 0, 0)))
    for _ in range(24):  # let the contact settle
        step(w, dt, NO_SLEEP)
    v0 = w.linear_velocity[row, 0]
    n = 120
    for _ in range(n):
        step(w, dt, NO_SLEEP)
    decel = (v0 - w.linear_velocity[row, 0]) / (n * dt)
    assert decel == pytest.approx(mu * 9.81, rel=0.02)


def test_elastic_sphere_collision_conserves_momentum_and_energy() -> None:
    w = World(gravity=(0, 0, 0))
    a = w.add_body(shapes.sphere(0.5), (0, 0, 0), mass=1.0, restitution=1.0, friction=0.0,
                   linear_velocity=(3.0, 0, 0))
    b = w.add_body(shapes.sphere(0.3), (2.0, 0, 0), mass=2.5, restitution=1.0, friction=0.0,
                   linear_velocity=(-1.0, 0, 0))
    rows = w.rows([a, b])

    def momentum_energy() -> tuple[np.ndarray, float]:
        m = w.mass[rows][:, None]
        v = w.linear_velocity[rows]
        return (m * v).sum(axis=0), float(0.5 * (m * v * v).sum())

    p0, e0 = momentum_energy()
    events = 0
    for _ in range(120):
        events += len(step(w, 1 / 120, NO_SLEEP).events)
    p1, e1 = momentum_energy()
    assert w.linear_velocity[rows[0], 0] < 0  # they really collided
    assert np.linalg.norm(p1 - p0) <= 1e-3 * np.linalg.norm(p0)
    assert e1 == pytest.approx(e0, rel=1e-3)
    assert events == 1


def test_fast_small_sphere_does_not_tunnel_through_thin_wall() -> None:
    w = World(gravity=(0, 0, 0))
    w.add_body(shapes.box((0.005, 2.0, 2.0)), (1.0, 0, 0), kind=BodyKind.STATIC)
    row = w.row(w.add_body(shapes.sphere(0.025), (-2.0, 0.3, 0.1),
                           linear_velocity=(200.0, 0, 0)))
    for _ in range(60):  # 1 s at 60 Hz: the ball moves 3.3 m per step
        step(w, 1 / 60, NO_SLEEP)
        assert w.position[row, 0] < 1.0
    assert w.position[row, 0] == pytest.approx(1.0 - 0.005 - 0.025, abs=0.01)


def test_same_inputs_give_bit_identical_states() -> None:
    def run() -> list[bytes]:
        w = load_default_world().world
        out = []
        for k in range(60):
            step(w, 1 / 60)
            if k % 20 == 0:
                out.append(w.position.tobytes() + w.orientation.tobytes()
                           + w.linear_velocity.tobytes())
        return out

    assert run() == run()


def test_drop_raises_one_collision_event_with_the_impact_impulse() -> None:
    w = World()
    ground = _ground(w)
    ball = w.add_body(shapes.sphere(0.1), (0, 0, 0.6), mass=2.0, restitution=0.0)
    events = []
    for _ in range(120):
        ev = step(w, 1 / 120, NO_SLEEP).events
        events += [(int(ev.id_a[i]), int(ev.id_b[i]), float(ev.impulse[i]),
                    ev.relative_velocity[i].copy(), ev.location[i].copy())
                   for i in range(len(ev))]
    assert len(events) == 1
    id_a, id_b, impulse, rel_v, where = events[0]
    assert {id_a, id_b} == {ground, ball}
    v_impact = np.sqrt(2 * 9.81 * 0.5)
    assert impulse == pytest.approx(2.0 * v_impact, rel=0.05)
    assert abs(rel_v[2]) == pytest.approx(v_impact, rel=0.05)
    assert abs(where[2]) < 0.01


def test_kinematic_body_pushes_dynamic_box() -> None:
    w = World()
    _ground(w)
    pusher = w.add_body(shapes.box((0.2, 0.5, 0.5)), (-1.0, 0, 0.5), kind=BodyKind.KINEMATIC)
    crate = w.row(w.add_body(shapes.box((0.25, 0.25, 0.25)), (0, 0, 0.25)))
    for k in range(120):
        w.set_kinematic_target(pusher, (-1.0 + 0.01 * (k + 1), 0, 0.5))
        step(w, 1 / 60)
    assert w.position[w.row(pusher), 0] == pytest.approx(0.2)
    assert w.position[crate, 0] > 0.2 + 0.2 + 0.25 - 0.02  # pushed ahead of the pusher


def test_resting_bodies_fall_asleep_and_wake_when_hit() -> None:
    w = World()
    _ground(w)
    crate = w.row(w.add_body(shapes.box((0.25, 0.25, 0.25)), (0, 0, 0.25)))
    for _ in range(90):
        step(w, 1 / 60)
    assert not w.awake[crate]
    ball = w.add_body(shapes.sphere(0.1), (0, 0, 1.0))
    for _ in range(30):
        step(w, 1 / 60)
    assert w.awake[w.row(ball)]
    assert w.awake[crate] or w.sleep_time[crate] == 0.0


def test_virtual_coupling_follows_target_with_force_limit() -> None:
    w = World(gravity=(0, 0, 0))
    tool = w.add_body(shapes.sphere(0.05), (0, 0, 0), mass=1.0)
    couple(w, Coupling(tool, np.array([0.5, 0, 0]), np.array([0, 0, 0, 1.0]),
                       stiffness=400.0, damping=40.0, max_force=5.0))
    step(w, 1 / 100)
    assert w.linear_velocity[w.row(tool), 0] == pytest.approx(5.0 / 1.0 / 100, rel=1e-6)
    for _ in range(300):
        step(w, 1 / 100)
    assert w.position[w.row(tool), 0] == pytest.approx(0.5, abs=1e-3)


def test_default_world_settles_without_penetration() -> None:
    w = load_default_world().world
    res = None
    for _ in range(120):
        res = step(w, 1 / 60)
    assert res is not None
    assert res.contacts.depth.max() < 0.01
    assert np.all(w.position[:, 2] > -0.01)


def test_ball_and_crate_on_mesh_ramp() -> None:
    from importlib import resources

    from dve.sim.physics.mesh import load_mesh

    with resources.as_file(resources.files("dve.sim") / "data" / "ramp.obj") as path:
        ramp = load_mesh(path)  # wedge rising along +x from 0 to 1.5 m over 6 m
    w = World()
    _ground(w)
    w.add_body(shapes.mesh(ramp), (0, 0, 0), kind=BodyKind.STATIC)
    ball = w.row(w.add_body(shapes.sphere(0.2), (5.0, 1.0, 1.25 + 0.25), friction=0.8))
    theta = np.arctan(1.5 / 6.0)
    tilt = [0.0, np.sin(-theta / 2), 0.0, np.cos(-theta / 2)]  # lie flat on the slope
    crate = w.row(w.add_body(shapes.box((0.2, 0.2, 0.2)),
                             (3.0, 3.0, 0.75 + 0.2 / np.cos(theta) + 0.005), tilt, friction=1.0))
    for _ in range(120):
        res = step(w, 1 / 120, NO_SLEEP)
    slope_z = 1.5 * w.position[ball, 0] / 6.0
    assert w.position[ball, 0] < 4.5  # rolled down
    assert w.position[ball, 2] > slope_z  # on top of the surface, not through it
    assert abs(w.position[crate, 0] - 3.0) < 0.02  # friction 1.0 > tan(14 deg): stays put
    assert res.contacts.depth.max() < 0.01
