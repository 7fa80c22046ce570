"""Rolling bodies come to rest: rolling resistance, sleeping that covers slow rolling, and the
default world at rest inside its boundary (issue #16)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dve.sim import BodyKind, StepConfig, World, load_default_world, step
from dve.sim.physics import shapes
from dve.sim.physics.sleep import SleepConfig

NO_SLEEP = StepConfig(sleep=SleepConfig(enabled=False))
G = 9.81
DT = 1 / 60


def _ball_on_ground(radius: float, coefficient: float, velocity=(0.0, 0.0, 0.0),
                    spin=(0.0, 0.0, 0.0)) -> tuple[World, int]:
    w = World()
    w.add_body(shapes.plane(), kind=BodyKind.STATIC, friction=0.8)
    row = w.row(w.add_body(shapes.sphere(radius), (0.0, 0.0, radius), friction=0.8,
                           rolling_resistance=coefficient, linear_velocity=velocity,
                           angular_velocity=spin))
    return w, row


def _run_until_still(w: World, row: int, limit_s: float) -> float:
    """Step without sleeping until the body stops; the time it took."""
    for k in range(int(limit_s / DT)):
        step(w, DT, NO_SLEEP)
        if (np.linalg.norm(w.linear_velocity[row]) < 1e-6
                and np.linalg.norm(w.angular_velocity[row]) < 1e-6):
            return (k + 1) * DT
    raise AssertionError(f"still moving after {limit_s} s: {w.linear_velocity[row]}, "
                         f"{w.angular_velocity[row]}")


@settings(max_examples=12, deadline=None)
@given(speed=st.floats(0.5, 2.0), coefficient=st.floats(0.05, 0.3),
       radius=st.floats(0.05, 0.4), heading=st.floats(0.0, 2 * np.pi))
def test_a_rolling_ball_stops_after_the_distance_rolling_resistance_gives(
        speed: float, coefficient: float, radius: float, heading: float) -> None:
    direction = np.array([np.cos(heading), np.sin(heading), 0.0])
    spin = np.cross([0.0, 0.0, 1.0], direction) * speed / radius  # rolling, no slip
    w, row = _ball_on_ground(radius, coefficient, speed * direction, spin)
    # a solid ball: (m + I / r^2) dv/dt = -mu_r m g, so d = 0.7 v^2 / (mu_r g)
    expected = 0.7 * speed**2 / (coefficient * G)
    _run_until_still(w, row, 3.0 * 1.4 * speed / (coefficient * G) + 1.0)
    travelled = w.position[row] - [0.0, 0.0, radius]
    # The fixed step lags the continuous law by up to a step's travel: a step moves the ball
    # before that step's resistance acts, and in the last steps friction turns the slide
    # left after the spin stopped back into roll (5/7 of the speed per step), a short tail.
    # Found by hypothesis: v 1 m/s, mu_r 0.3 rolls 0.252 m against 0.240 m.
    assert np.linalg.norm(travelled) == pytest.approx(expected, rel=0.05,
                                                      abs=max(0.01, 1.5 * speed * DT))
    assert abs(float(np.dot(travelled, [-direction[1], direction[0], 0.0]))) < 1e-6
    assert w.position[row, 2] == pytest.approx(radius, abs=2e-3)


def test_spin_about_the_contact_normal_stops_in_the_expected_time() -> None:
    radius, coefficient, spin = 0.2, 0.05, 5.0
    w, row = _ball_on_ground(radius, coefficient, spin=(0.0, 0.0, spin))
    took = _run_until_still(w, row, 5.0)
    # I dw/dt = -mu_r m g r with I = 0.4 m r^2
    assert took == pytest.approx(spin * radius / (2.5 * coefficient * G), abs=3 * DT)
    assert np.linalg.norm(w.position[row, :2]) < 1e-9


def test_zero_coefficient_keeps_the_old_behaviour() -> None:
    """Rolling goes on for ever, and a sliding ball still ends rolling at 5/7 of its speed."""
    w, row = _ball_on_ground(0.2, 0.0, (1.0, 0.0, 0.0), (0.0, 5.0, 0.0))
    for _ in range(120):
        step(w, DT, NO_SLEEP)
    assert w.linear_velocity[row] == pytest.approx([1.0, 0.0, 0.0], abs=1e-9)
    assert w.position[row, 0] == pytest.approx(2.0, abs=1e-6)
    w, row = _ball_on_ground(0.2, 0.0, (1.0, 0.0, 0.0))
    for _ in range(120):
        step(w, DT, NO_SLEEP)
    assert w.linear_velocity[row, 0] == pytest.approx(5 / 7, rel=1e-3)


def test_the_larger_coefficient_of_a_pair_applies() -> None:
    w = World()
    w.add_body(shapes.plane(), kind=BodyKind.STATIC, friction=0.8, rolling_resistance=0.2)
    row = w.row(w.add_body(shapes.sphere(0.2), (0.0, 0.0, 0.2), friction=0.8,
                           linear_velocity=(1.0, 0.0, 0.0), angular_velocity=(0.0, 5.0, 0.0)))
    _run_until_still(w, row, 2.0)
    assert w.position[row, 0] == pytest.approx(0.7 / (0.2 * G), rel=0.05)


@pytest.mark.parametrize("radius", [0.05, 0.15, 0.3])
def test_a_ball_rolling_slower_than_the_sleep_threshold_falls_asleep(radius: float) -> None:
    """Without rolling resistance a ball at 4 cm/s rolls for ever; it is as much at rest
    as a box creeping at that speed, so it must sleep (its spin is above 0.1 rad/s)."""
    speed = 0.04
    w, row = _ball_on_ground(radius, 0.0, (speed, 0.0, 0.0), (0.0, speed / radius, 0.0))
    for _ in range(60):
        step(w, DT)
    assert not w.awake[row]


def test_a_ball_rolling_at_walking_pace_stays_awake() -> None:
    w, row = _ball_on_ground(0.15, 0.0, (0.3, 0.0, 0.0), (0.0, 2.0, 0.0))
    for _ in range(120):
        step(w, DT)
    assert w.awake[row]


def test_balls_resting_side_by_side_sleep_and_stay_asleep() -> None:
    """Touching neighbours that became quiet at different times must not wake each other
    in turn for ever (each woken one dropped for a step and reset the other's timer)."""
    w = World()
    w.add_body(shapes.plane(), kind=BodyKind.STATIC, friction=0.8)
    rows = [w.row(w.add_body(shapes.sphere(0.2), (0.4 * k, 0.0, 0.2), friction=0.8,
                             linear_velocity=(0.0, 0.0, 0.4 * k)))
            for k in range(3)]  # hops of 0, 8 and 33 mm: quiet at different times
    for _ in range(180):
        step(w, DT)
    asleep = []
    for _ in range(120):
        step(w, DT)
        asleep.append(not w.awake[rows].any())
    assert all(asleep)


def test_the_default_world_comes_to_rest_inside_its_boundary() -> None:
    """The balls on the ramp used to roll away at 4.2 m/s for ever (700 m in 2.5 min)."""
    loaded = load_default_world()
    w = loaded.world
    for _ in range(120 * 60):
        step(w, DT)
    dynamic = w.kind == BodyKind.DYNAMIC
    names = {body: name for name, body in loaded.bodies.items()}
    awake = [names[int(i)] for i in w.id[dynamic & w.awake]]
    assert awake == []
    assert loaded.boundary.holds(w.position[dynamic]), w.position[dynamic].min(axis=0)
    yard = next(r for r in loaded.rooms if r.name == "yard")
    balls = [w.row(loaded.bodies[f"ball-0{k}"]) for k in range(8)]
    assert np.all((w.position[balls] >= yard.min) & (w.position[balls] <= yard.max))
