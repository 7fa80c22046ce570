"""Receiver side: extrapolation, smoothing without jumps, time-out."""

from __future__ import annotations

import numpy as np
import pytest

from dve.sim import quat
from dve.sim.dead_reckoning.models import DeadReckoningError, DRAlgorithm, DRState
from dve.sim.dead_reckoning.receiver import RemoteEntityTable
from dve.sim.orientation import angle_between
from dve.sim.quat import from_rotation_vector


def moving(n: int, time: float, x: float, speed: float, spin: float = 0.0) -> DRState:
    state = DRState.empty(n)
    state.algorithm[:] = DRAlgorithm.RVW
    state.time[:] = time
    state.position[:, 0] = x
    state.velocity[:, 0] = speed
    state.acceleration[:, 2] = -1.0
    state.angular_velocity[:, 2] = spin
    return state


def test_extrapolation_is_dead_reckoning_of_the_latest_update():
    table = RemoteEntityTable()
    assert table.apply(0.0, [7, 9], moving(2, 0.0, 0.0, 2.0)).tolist() == [7, 9]
    table.apply(1.0, [9], moving(1, 1.0, 5.0, 1.0))
    p, _ = table.extrapolated(3.0)
    np.testing.assert_allclose(p[table.rows([7, 9])], [[6.0, 0, -4.5], [7.0, 0, -2.0]])
    np.testing.assert_array_equal(table.rows([9, 3, 7]), [1, -1, 0])


def test_repeated_id_in_one_batch_keeps_the_last_state():
    table = RemoteEntityTable()
    states = moving(2, 0.0, 0.0, 1.0)
    states.position[1, 0] = 4.0
    table.apply(0.0, [5, 5], states)
    assert len(table) == 1
    np.testing.assert_allclose(table.extrapolated(0.0)[0][0, 0], 4.0)


@pytest.mark.parametrize("second_update_at", [0.4, 1.1])
def test_smoothing_has_no_jumps_and_converges(second_update_at):
    blend, frame = 0.3, 1.0 / 240.0
    table = RemoteEntityTable(blend_time=blend)
    table.apply(0.0, [1], moving(1, 0.0, 0.0, 3.0, spin=1.0))
    # a correction 1.5 m sideways and half a radian of yaw, then a second one
    corrections = [(0.3, 1.5, 0.5), (second_update_at, -1.0, -0.3)]
    shown_p, shown_q, times = [], [], np.arange(0.0, 2.0, frame)
    pending = list(corrections)
    for t in times:
        if pending and t >= pending[0][0]:
            at, dy, dyaw = pending.pop(0)
            state = moving(1, at, 3.0 * at, 3.0, spin=1.0)
            state.position[0, 1] = dy
            state.position[0, 2] = -0.5 * at * at
            state.orientation[0] = from_rotation_vector(np.array([0.0, 0.0, at + dyaw]))
            table.apply(t, [1], state)
        p, q = table.smoothed(t)
        shown_p.append(p[0])
        shown_q.append(q[0])
    shown_p, shown_q = np.array(shown_p), np.array(shown_q)
    step = np.linalg.norm(np.diff(shown_p, axis=0), axis=1)
    # plain motion (~3.5 m/s) plus at most 1.5x the mean correction speed of the blend; a
    # blend lasts at most the time since the entity's previous update
    shortest = min(blend, second_update_at - 0.3)
    assert step.max() <= frame * (3.6 + 1.5 * 2.5 / shortest)
    turn = angle_between(shown_q[:-1], shown_q[1:])
    assert turn.max() <= frame * (1.0 + 1.5 * 0.8 / shortest) + 1e-9
    # after the blend, what is shown is the plain extrapolation
    end = times[-1]
    p, q = table.extrapolated(end)
    np.testing.assert_allclose(shown_p[-1], p[0], atol=1e-9)
    assert angle_between(shown_q[-1], q[0]) < 1e-6


def test_shown_position_is_continuous_across_an_update():
    table = RemoteEntityTable(blend_time=0.5)
    table.apply(0.0, [1], moving(1, 0.0, 0.0, 2.0))
    before = table.smoothed(1.0)[0][0]
    table.apply(1.0, [1], moving(1, 1.0, 4.0, -2.0))  # 2 m off and reversed
    np.testing.assert_allclose(table.smoothed(1.0)[0][0], before, atol=1e-9)
    tiny = 1e-4
    drift = np.linalg.norm(table.smoothed(1.0 + tiny)[0][0] - before)
    assert drift < 2.1 * tiny * 2.0  # velocity continuous too: no kink into the correction


def test_entities_time_out_after_twelve_seconds_of_silence():
    table = RemoteEntityTable()
    table.apply(0.0, [1, 2, 3], moving(3, 0.0, 0.0, 1.0))
    table.apply(5.0, [2], moving(1, 5.0, 0.0, 1.0))
    assert table.expire(12.0).size == 0
    np.testing.assert_array_equal(table.expire(12.01), [1, 3])
    assert table.ids.tolist() == [2]
    np.testing.assert_array_equal(table.expire(17.01), [2])
    assert len(table) == 0


def test_remove_and_reinsert():
    table = RemoteEntityTable()
    table.apply(0.0, [4, 5, 6], moving(3, 0.0, 0.0, 1.0))
    table.remove([5, 99])
    assert table.ids.tolist() == [4, 6]
    assert table.apply(1.0, [5], moving(1, 1.0, 0.0, 1.0)).tolist() == [5]
    p, q = table.smoothed(1.0)
    np.testing.assert_allclose(p[table.rows([5])[0]], [0.0, 0.0, 0.0])  # new: no fade-in
    np.testing.assert_allclose(np.abs(q @ quat.IDENTITY), 1.0)


def test_bad_arguments_raise():
    with pytest.raises(DeadReckoningError):
        RemoteEntityTable(blend_time=0.0)
    with pytest.raises(DeadReckoningError):
        RemoteEntityTable().apply(0.0, [1, 2], moving(1, 0.0, 0.0, 1.0))


def test_shown_velocity_is_continuous_when_an_update_lands_mid_blend():
    table = RemoteEntityTable(blend_time=0.5)
    table.apply(0.0, [1], moving(1, 0.0, 0.0, 2.0))
    table.apply(1.0, [1], moving(1, 1.0, 4.0, -2.0))
    h, t = 1e-4, 1.1
    v_before = (table.smoothed(t)[0][0] - table.smoothed(t - h)[0][0]) / h
    table.apply(t, [1], moving(1, t, 3.0, 1.0))
    v_after = (table.smoothed(t + h)[0][0] - table.smoothed(t)[0][0]) / h
    np.testing.assert_allclose(v_after, v_before, atol=0.05)
