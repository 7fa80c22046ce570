"""Sender-side publication: thresholds, heartbeat, discontinuities and the algorithm policy."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dve.sim import quat
from dve.sim.dead_reckoning.models import DeadReckoningError, DRAlgorithm
from dve.sim.dead_reckoning.publisher import (
    DEFAULT_SHADOW_STRIDE,
    DeadReckoningPublisher,
    PublishReason,
    algorithm_for_body_kind,
)
from dve.sim.orientation import angle_between
from dve.sim.physics.world import BodyKind
from dve.sim.quat import from_rotation_vector

TICK = 1.0 / 30.0


def mixed_motion(t: float):
    """Truth for four entities: braking car, circling car, falling ball, spinning top."""
    speed = max(0.0, 12.0 - 3.0 * t)
    brake_x = 12.0 * t - 1.5 * t * t if t < 4.0 else 24.0
    r, w = 15.0, 0.4
    fall = 50.0 - 4.905 * t * t
    pos = np.array(
        [
            [brake_x, 0, 0],
            [r * math.sin(w * t), r - r * math.cos(w * t), 0],
            [0, 0, fall],
            [0, 0, 1],
        ]
    )
    vel = np.array(
        [
            [speed, 0, 0],
            [r * w * math.cos(w * t), r * w * math.sin(w * t), 0],
            [0, 0, -9.81 * t],
            [0, 0, 0],
        ]
    )
    spin = np.array([[0, 0, 0], [0, 0, w], [0, 0, 0], [0.3, 0.2, 4.0]])
    yaw = from_rotation_vector(np.array([0, 0, w * t]))
    top = from_rotation_vector(np.array([0.3, 0.2, 4.0]) * t)
    ori = np.stack([quat.IDENTITY, yaw, quat.IDENTITY, top])
    return pos, ori, vel, spin


def run(publisher: DeadReckoningPublisher, seconds: float, latency_ticks: int = 0):
    """Tick the publisher; return per-tick receiver errors and publication ticks."""
    pending: list = []
    believed = None
    errors, published_at = [], []
    for k in range(int(seconds / TICK)):
        t = k * TICK
        pos, ori, vel, spin = mixed_motion(t)
        decision = publisher.decide(t, pos, ori, vel, spin)
        pending.append((k, decision))
        published_at.append((k, decision.rows, decision.reasons))
        while pending and pending[0][0] <= k - latency_ticks:
            _, arrived = pending.pop(0)
            if believed is None:
                believed = arrived.state
            elif len(arrived.rows):
                believed.put(arrived.rows, arrived.state)
        if believed is None:
            errors.append(None)
            continue
        p, q = believed.at(t)
        errors.append((np.linalg.norm(p - pos, axis=1), angle_between(q, ori)))
    return errors, published_at


@pytest.mark.parametrize("adaptive", [False, True])
def test_receiver_error_never_exceeds_thresholds_without_latency(adaptive):
    pub = DeadReckoningPublisher(4, DRAlgorithm.FPW, adaptive=adaptive)
    errors, _ = run(pub, 12.0)
    for pos_err, ori_err in errors:
        assert np.all(pos_err <= 1.0 + 1e-9)
        assert np.all(ori_err <= math.radians(3.0) + 1e-9)


def test_with_one_tick_latency_errors_exceed_only_right_after_a_crossing():
    pub = DeadReckoningPublisher(4, DRAlgorithm.FPW, adaptive=False)
    errors, published = run(pub, 8.0, latency_ticks=1)
    # the crossing tick itself (the update is still in flight) and the one after it
    near_crossing = {(k + d, int(r)) for k, rows, _ in published for r in rows for d in (0, 1)}
    over = 0
    for k, entry in enumerate(errors):
        if entry is None:
            continue
        pos_err, ori_err = entry
        bad = (pos_err > 1.0) | (ori_err > math.radians(3.0))
        for row in np.flatnonzero(bad):
            over += 1
            assert (k, int(row)) in near_crossing
    assert over > 0  # latency really opens the window the rule allows


def test_reasons_say_which_threshold_was_crossed():
    pub = DeadReckoningPublisher(4, DRAlgorithm.FPW, adaptive=False)
    _, published = run(pub, 6.0)
    reasons = {}
    for _, rows, why in published:
        for r, y in zip(rows, why, strict=True):
            reasons.setdefault(int(r), 0)
            reasons[int(r)] |= int(y)
    assert reasons[2] & PublishReason.POSITION  # the falling ball
    assert reasons[3] & PublishReason.ORIENTATION  # the spinning top under FPW
    assert not reasons[3] & PublishReason.POSITION  # it does not move


def test_heartbeat_every_five_seconds_for_uniform_motion():
    pub = DeadReckoningPublisher(1, DRAlgorithm.FPW)
    ticks = []
    for k in range(int(16.0 / TICK) + 1):
        t = k * TICK
        d = pub.decide(
            t,
            np.array([[3.0 * t, 0, 0]]),
            quat.IDENTITY[None],
            np.array([[3.0, 0, 0]]),
            np.zeros((1, 3)),
        )
        if len(d.rows):
            ticks.append((t, int(d.reasons[0])))
    assert ticks[0] == (0.0, PublishReason.DISCONTINUITY)  # created
    beats = [t for t, why in ticks[1:]]
    assert all(why == PublishReason.HEARTBEAT for _, why in ticks[1:])
    gaps = np.diff([0.0, *beats])
    # the first one is staggered (see below); row 0's stagger is the whole interval
    np.testing.assert_allclose(gaps, 5.0, atol=TICK + 1e-9)
    assert len(beats) == 3


def test_entities_created_together_spread_their_heartbeats():
    # A world loaded at once must not send every entity's heartbeat in the same tick.
    n = 1000
    pub = DeadReckoningPublisher(n, DRAlgorithm.FPW, adaptive=False)
    still = (np.zeros((n, 3)), np.tile(quat.IDENTITY, (n, 1)), np.zeros((n, 3)),
             np.zeros((n, 3)))
    per_tick = [len(pub.decide(k * TICK, *still).rows) for k in range(int(12.0 / TICK))]
    assert per_tick[0] == n  # the creation updates
    beats = np.array(per_tick[1:])
    assert beats.max() <= 0.02 * n  # no burst: at most 2 % of the world in one tick
    assert beats.sum() >= 2 * n  # and still a heartbeat at least every 5 s each


def test_heartbeat_follows_the_wall_clock_when_simulated_time_lags():
    # An overloaded server's simulated time runs at a tenth of the wall clock: receivers
    # time entities out by the wall clock, so the heartbeat must come by that clock.
    pub = DeadReckoningPublisher(1, DRAlgorithm.FPW, adaptive=False)
    still = (np.zeros((1, 3)), np.array([quat.IDENTITY]), np.zeros((1, 3)), np.zeros((1, 3)))
    wall_beats, sim_only_beats = [], []
    for k in range(100):  # 10 s of wall time, 1 s of simulated time
        decision = pub.decide(0.01 * k, *still, wall=0.1 * k)
        if k and len(decision.rows) and decision.reasons[0] & PublishReason.HEARTBEAT:
            wall_beats.append(0.1 * k)
    sim_only = DeadReckoningPublisher(1, DRAlgorithm.FPW, adaptive=False)
    for k in range(100):
        decision = sim_only.decide(0.01 * k, *still)
        if k and len(decision.rows) and decision.reasons[0] & PublishReason.HEARTBEAT:
            sim_only_beats.append(k)
    assert wall_beats == pytest.approx([5.0])  # 5 s after the creation update
    assert sim_only_beats == []


def test_discontinuity_flag_publishes_at_once():
    pub = DeadReckoningPublisher(3)
    still = (np.zeros((3, 3)), np.tile(quat.IDENTITY, (3, 1)), np.zeros((3, 3)), np.zeros((3, 3)))
    assert len(pub.decide(0.0, *still).rows) == 3
    assert len(pub.decide(TICK, *still).rows) == 0
    flag = np.array([False, True, False])
    d = pub.decide(2 * TICK, *still, discontinuous=flag)
    np.testing.assert_array_equal(d.rows, [1])
    assert d.reasons[0] & PublishReason.DISCONTINUITY


def test_per_entity_thresholds():
    pub = DeadReckoningPublisher(
        2, DRAlgorithm.FPW, adaptive=False, position_threshold=np.array([1.0, 10.0])
    )
    counts = np.zeros(2, int)
    for k in range(90):
        t = k * TICK
        pos = np.tile([0.0, 0.0, 50.0 - 4.905 * t * t], (2, 1))
        vel = np.tile([0.0, 0.0, -9.81 * t], (2, 1))
        d = pub.decide(t, pos, np.tile(quat.IDENTITY, (2, 1)), vel, np.zeros((2, 3)))
        counts[d.rows] += 1
    assert counts[0] > 2 * counts[1]


@pytest.mark.parametrize(("stride", "budget"), [(1, 1000), (DEFAULT_SHADOW_STRIDE, 1000),
                                               (1, 1)])  # budget 1: every 4th tick
def test_adaptive_policy_picks_second_order_and_rotation_and_saves_updates(stride, budget):
    fixed = DeadReckoningPublisher(4, DRAlgorithm.FPW, adaptive=False)
    smart = DeadReckoningPublisher(4, DRAlgorithm.FPW, adaptive=True, shadow_stride=stride,
                                   shadow_budget=budget)
    _, sent_fixed = run(fixed, 12.0)
    _, sent_smart = run(smart, 12.0)
    n_fixed = sum(len(r) for _, r, _ in sent_fixed)
    n_smart = sum(len(r) for _, r, _ in sent_smart)
    assert n_smart < 0.5 * n_fixed
    assert smart.algorithm[2] in (DRAlgorithm.RVW, DRAlgorithm.RVB)  # falling ball
    assert smart.algorithm[3] in (
        DRAlgorithm.RPW,
        DRAlgorithm.RVW,
        DRAlgorithm.RPB,
        DRAlgorithm.RVB,
    )  # spinning top
    assert fixed.algorithm.tolist() == [DRAlgorithm.FPW] * 4


def test_an_entity_not_scored_since_it_published_keeps_its_algorithm():
    # Stride 1000: entity 2 (falling) is scored at most once in the run, and each
    # publication resets its shadows; it must never fall back to the simplest candidate.
    pub = DeadReckoningPublisher(4, DRAlgorithm.RVW, adaptive=True, shadow_stride=1000)
    run(pub, 2.0)
    assert pub.algorithm[2] == DRAlgorithm.RVW
    with pytest.raises(DeadReckoningError):
        DeadReckoningPublisher(1, shadow_stride=0)
    with pytest.raises(DeadReckoningError):
        DeadReckoningPublisher(1, shadow_budget=0)


def test_estimated_acceleration_ignores_a_one_tick_spike():
    pub = DeadReckoningPublisher(1, DRAlgorithm.FVW, adaptive=False, position_threshold=1e-6)
    accel = np.array([0.0, 0.0, -9.81])
    v = np.zeros(3)
    for k in range(10):
        t = k * TICK
        v = v + accel * TICK + (np.array([0, 0, 20.0]) if k == 5 else 0.0)
        d = pub.decide(t, np.zeros((1, 3)), quat.IDENTITY[None], v[None], np.zeros((1, 3)))
        if k == 5:
            np.testing.assert_allclose(d.state.acceleration[0], accel, atol=1e-9)


def test_remove_follows_the_world_row_moves():
    pub = DeadReckoningPublisher(5, position_threshold=np.arange(5.0) + 1.0)
    pub.remove([0, 2])
    np.testing.assert_array_equal(pub.position_threshold, [4.0, 2.0, 5.0])
    rows = pub.add(2, DRAlgorithm.RVW, adaptive=False)
    np.testing.assert_array_equal(rows, [3, 4])
    assert pub.algorithm[4] == DRAlgorithm.RVW and not pub.adaptive[4]
    still = (np.zeros((5, 3)), np.tile(quat.IDENTITY, (5, 1)), np.zeros((5, 3)), np.zeros((5, 3)))
    assert len(pub.decide(0.0, *still).rows) == 5


def test_body_kind_defaults_and_errors():
    kinds = np.array([BodyKind.STATIC, BodyKind.DYNAMIC, BodyKind.KINEMATIC])
    np.testing.assert_array_equal(
        algorithm_for_body_kind(kinds), [DRAlgorithm.STATIC, DRAlgorithm.RVW, DRAlgorithm.RPW]
    )
    pub = DeadReckoningPublisher(2)
    with pytest.raises(DeadReckoningError):
        pub.decide(
            0.0,
            np.zeros((3, 3)),
            np.tile(quat.IDENTITY, (3, 1)),
            np.zeros((3, 3)),
            np.zeros((3, 3)),
        )
    with pytest.raises(DeadReckoningError):
        DeadReckoningPublisher(1, np.array([12]))
