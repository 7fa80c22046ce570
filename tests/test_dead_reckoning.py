"""The DIS dead-reckoning models against independent references.

References: the plain formulas for the world-axis models, a numerical integration of the
motion each model describes (RK4 with small steps), and a scalar, literal transcription of
the Annex E matrix formulas on Euler angles.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from dve.sim import quat
from dve.sim.dead_reckoning.models import (
    DeadReckoningError,
    DRAlgorithm,
    DRState,
    dr_parameters,
    extrapolate,
    extrapolate_euler,
    extrapolate_velocity,
    rotation_matrices,
)
from dve.sim.orientation import (
    angle_between,
    euler_to_quat,
    half_angle_cos,
    matrix_to_euler,
    quat_to_euler,
    slerp,
    world_to_body_matrix,
)
from dve.sim.quat import from_rotation_vector

ROTATING = {DRAlgorithm.RPW, DRAlgorithm.RVW, DRAlgorithm.RPB, DRAlgorithm.RVB}
SECOND_ORDER = {DRAlgorithm.RVW, DRAlgorithm.FVW, DRAlgorithm.RVB, DRAlgorithm.FVB}
BODY = {DRAlgorithm.FPB, DRAlgorithm.RPB, DRAlgorithm.RVB, DRAlgorithm.FVB}

finite = st.floats(-5.0, 5.0, allow_nan=False)
vec3 = arrays(float, 3, elements=finite)
angles = st.tuples(st.floats(-3.1, 3.1), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1)).map(np.array)
spin = st.one_of(
    arrays(float, 3, elements=st.floats(-1e-4, 1e-4)),
    arrays(float, 3, elements=st.floats(-4.0, 4.0)),
)
algorithms = st.sampled_from(list(DRAlgorithm))


def skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def integrate_motion(alg, p, body_to_world, v, a, w, dt, steps=400):
    """RK4 of the motion the model describes: returns position and body-to-world matrix."""
    second = alg in SECOND_ORDER
    moving = alg not in (DRAlgorithm.OTHER, DRAlgorithm.STATIC)
    h = dt / steps
    omega = skew(w)

    def deriv(tau, state):
        rot = state[3:].reshape(3, 3)
        vel = v + (a * tau if second else 0.0)
        if not moving:
            dpos = np.zeros(3)
        elif alg in BODY:
            dpos = rot @ vel
        else:
            dpos = vel
        # the velocity frame turns with omega even for F-B models; the shown attitude only
        # turns for the R models, handled below.
        drot = rot @ omega if (alg in BODY or alg in ROTATING) else np.zeros((3, 3))
        return np.concatenate((dpos, drot.ravel()))

    y = np.concatenate((p, body_to_world.ravel()))
    tau = 0.0
    for _ in range(steps):
        k1 = deriv(tau, y)
        k2 = deriv(tau + h / 2, y + h / 2 * k1)
        k3 = deriv(tau + h / 2, y + h / 2 * k2)
        k4 = deriv(tau + h, y + h * k3)
        y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        tau += h
    rot = y[3:].reshape(3, 3) if alg in ROTATING else body_to_world
    return y[:3], rot


@settings(max_examples=60, deadline=None)
@given(algorithms, vec3, angles, vec3, vec3, spin, st.floats(0.0, 2.0))
def test_every_algorithm_matches_numerical_integration(alg, p, euler, v, a, w, dt):
    q = euler_to_quat(euler)
    ref_p, ref_rot = integrate_motion(alg, p, quat.to_matrix(q), v, a, w, dt)
    got_p, got_q = extrapolate(np.array([alg]), p[None], q[None], v[None], a[None], w[None], dt)
    np.testing.assert_allclose(got_p[0], ref_p, atol=1e-7)
    np.testing.assert_allclose(quat.to_matrix(got_q[0]), ref_rot, atol=1e-7)


@settings(max_examples=40, deadline=None)
@given(vec3, vec3, vec3, st.floats(-3.0, 3.0))
def test_world_models_are_the_plain_formulas(p, v, a, dt):
    n = 4
    algs = np.array([DRAlgorithm.FPW, DRAlgorithm.RPW, DRAlgorithm.RVW, DRAlgorithm.FVW])
    q = np.tile(quat.IDENTITY, (n, 1))
    got, _ = extrapolate(
        algs, np.tile(p, (n, 1)), q, np.tile(v, (n, 1)), np.tile(a, (n, 1)), np.zeros((n, 3)), dt
    )
    first = p + v * dt
    second = p + v * dt + 0.5 * a * dt * dt
    np.testing.assert_allclose(got, [first, first, second, second], atol=1e-12)


def annex_e_scalar(alg, p, euler, v, a, w, dt):
    """Literal Annex E: closed-form DR, R1, R2 on the Euler-angle matrix, one entity."""
    wm = math.sqrt(sum(c * c for c in w))
    x = wm * dt
    outer = np.outer(w, w)
    omega = skew(w)
    eye = np.eye(3)
    dr = (1 - math.cos(x)) / wm**2 * outer + math.cos(x) * eye - math.sin(x) / wm * omega
    r1 = (x - math.sin(x)) / wm**3 * outer + math.sin(x) / wm * eye
    r1 = r1 + (1 - math.cos(x)) / wm**2 * omega
    r2 = (0.5 * x * x - math.cos(x) - x * math.sin(x) + 1) / wm**4 * outer
    r2 = r2 + (math.cos(x) + x * math.sin(x) - 1) / wm**2 * eye
    r2 = r2 + (math.sin(x) - x * math.cos(x)) / wm**3 * omega
    w2b = world_to_body_matrix(euler)
    b2w = w2b.T
    if alg in (DRAlgorithm.OTHER, DRAlgorithm.STATIC):
        new_p = p
    elif alg in BODY:
        new_p = p + b2w @ (r1 @ v + (r2 @ a if alg in SECOND_ORDER else 0.0))
    else:
        new_p = p + v * dt + (0.5 * a * dt * dt if alg in SECOND_ORDER else 0.0)
    new_w2b = dr @ w2b if alg in ROTATING else w2b
    return new_p, new_w2b, (dr, r1, r2)


rows = st.tuples(
    algorithms,
    vec3,
    angles,
    vec3,
    vec3,
    arrays(float, 3, elements=st.floats(0.05, 4.0)),
    st.floats(0.01, 2.0),
)


@settings(max_examples=30, deadline=None)
@given(st.lists(rows, min_size=1, max_size=12))
def test_vectorized_matches_scalar_annex_e(entities):
    algs, p, e, v, a, w, dt = (np.array(c) for c in zip(*entities, strict=True))
    got_p, got_e = extrapolate_euler(algs, p, e, v, a, w, dt)
    dr_all, r1_all, r2_all = rotation_matrices(w, dt)
    for i, row in enumerate(entities):
        ref_p, ref_w2b, (dr, r1, r2) = annex_e_scalar(*row)
        np.testing.assert_allclose(got_p[i], ref_p, atol=1e-9)
        np.testing.assert_allclose(world_to_body_matrix(got_e[i]), ref_w2b, atol=1e-9)
        np.testing.assert_allclose(dr_all[i], dr, atol=1e-9)
        np.testing.assert_allclose(r1_all[i], r1, atol=1e-9)
        np.testing.assert_allclose(r2_all[i], r2, atol=1e-9)
        # one row alone gives the same as the mixed batch
        alone_p, _ = extrapolate_euler(
            algs[i : i + 1],
            p[i : i + 1],
            e[i : i + 1],
            v[i : i + 1],
            a[i : i + 1],
            w[i : i + 1],
            dt[i : i + 1],
        )
        np.testing.assert_allclose(alone_p[0], got_p[i], atol=1e-12)


def test_series_and_closed_forms_join_smoothly():
    w = np.array([[0.0, 0.0, 1.0]])
    dts = np.array([1.0 - 1e-9, 1.0 + 1e-9])
    mats = [rotation_matrices(w, t) for t in dts]
    for before, after in zip(mats[0], mats[1], strict=True):
        np.testing.assert_allclose(before, after, atol=1e-8)
    dr, r1, r2 = rotation_matrices(np.zeros((1, 3)), 2.0)
    np.testing.assert_allclose(dr[0], np.eye(3))
    np.testing.assert_allclose(r1[0], 2.0 * np.eye(3))
    np.testing.assert_allclose(r2[0], 2.0 * np.eye(3))  # integral of t dt from 0 to 2


def test_body_models_keep_a_steady_turn_on_its_circle():
    radius, speed = 20.0, 10.0
    yaw_rate = speed / radius
    q = euler_to_quat(np.array([[0.0, 0.0, 0.0]]))
    v_world = np.array([[speed, 0.0, 0.0]])
    a_world = np.array([[0.0, speed * yaw_rate, 0.0]])  # centripetal, towards +y
    w_world = np.array([[0.0, 0.0, yaw_rate]])
    centre = np.array([0.0, radius, 0.0])
    for alg in (DRAlgorithm.RPB, DRAlgorithm.RVB):
        v, a, w = dr_parameters(alg, q, v_world, a_world, w_world)
        np.testing.assert_allclose(a, 0.0, atol=1e-12)  # body velocity components are steady
        for t in np.linspace(0.0, 12.0, 7):
            p, q_t = extrapolate(alg, np.zeros((1, 3)), q, v, a, w, t)
            assert abs(np.linalg.norm(p[0] - centre) - radius) < 1e-9
            heading = quat.rotate(q_t, np.array([1.0, 0.0, 0.0]))[0]
            np.testing.assert_allclose(heading @ (p[0] - centre), 0.0, atol=1e-9)
            vel = extrapolate_velocity(alg, q, v, a, w, t)[0]
            np.testing.assert_allclose(vel, speed * heading, atol=1e-9)


def test_velocity_is_the_derivative_of_the_extrapolated_path():
    rng = np.random.default_rng(4)
    n = len(DRAlgorithm)
    algs = np.arange(n)
    p, v, a = rng.normal(size=(3, n, 3))
    w = rng.normal(size=(n, 3))
    q = quat.normalize(rng.normal(size=(n, 4)))
    t, h = 1.3, 1e-5
    ahead, _ = extrapolate(algs, p, q, v, a, w, t + h)
    behind, _ = extrapolate(algs, p, q, v, a, w, t - h)
    np.testing.assert_allclose(
        extrapolate_velocity(algs, q, v, a, w, t), (ahead - behind) / (2 * h), atol=1e-6
    )


def test_dr_state_extrapolates_from_its_own_time():
    state = DRState.empty(2)
    state.algorithm[:] = DRAlgorithm.FPW
    state.time[:] = [1.0, 2.0]
    state.velocity[:] = [1.0, 0.0, 0.0]
    p, _ = state.at(3.0)
    np.testing.assert_allclose(p[:, 0], [2.0, 1.0])
    both = state.take(np.array([1, 0]))
    state.put(np.array([0, 1]), both)
    np.testing.assert_allclose(state.time, [2.0, 1.0])


def test_unknown_algorithm_code_is_rejected():
    with pytest.raises(DeadReckoningError):
        extrapolate(
            np.array([10]),
            np.zeros((1, 3)),
            np.tile(quat.IDENTITY, (1, 1)),
            np.zeros((1, 3)),
            np.zeros((1, 3)),
            np.zeros((1, 3)),
            1.0,
        )


@settings(max_examples=60, deadline=None)
@given(angles)
def test_euler_quaternion_and_matrix_forms_agree(euler):
    q = euler_to_quat(euler)
    np.testing.assert_allclose(np.linalg.norm(q), 1.0)
    np.testing.assert_allclose(world_to_body_matrix(euler), quat.to_matrix(q).T, atol=1e-12)
    np.testing.assert_allclose(quat_to_euler(q), euler, atol=1e-7)
    np.testing.assert_allclose(matrix_to_euler(world_to_body_matrix(euler)), euler, atol=1e-7)


def test_dis_euler_order_is_yaw_then_pitch_then_roll():
    yaw = euler_to_quat(np.array([math.pi / 2, 0.0, 0.0]))
    np.testing.assert_allclose(quat.rotate(yaw, np.array([1.0, 0, 0])), [0, 1, 0], atol=1e-12)
    pitch = euler_to_quat(np.array([0.0, math.pi / 2, 0.0]))
    np.testing.assert_allclose(quat.rotate(pitch, np.array([1.0, 0, 0])), [0, 0, -1], atol=1e-12)
    both = euler_to_quat(np.array([math.pi / 2, math.pi / 2, 0.0]))
    np.testing.assert_allclose(quat.rotate(both, np.array([0, 1.0, 0])), [-1, 0, 0], atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(angles, angles, st.floats(0.0, 1.0))
def test_slerp_moves_at_constant_rate_along_the_short_arc(e0, e1, s):
    a, b = euler_to_quat(e0), euler_to_quat(e1)
    total = angle_between(a, b)
    mid = slerp(a, b, s)
    np.testing.assert_allclose(angle_between(a, mid), s * total, atol=1e-6)
    np.testing.assert_allclose(angle_between(mid, b), (1 - s) * total, atol=1e-6)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-4.0, 4.0), min_size=6, max_size=6), st.floats(0.001, 3.1))
def test_half_angle_cosine_orders_angles_like_angle_between(r: list[float], limit: float) -> None:
    """The publisher's cheap test ``cos(angle / 2) < cos(limit / 2)`` is ``angle > limit``,
    and ``from_rotation_vector`` turns by the vector's length."""
    a = from_rotation_vector(np.array(r[:3]))
    b = from_rotation_vector(np.array(r[3:]))
    angle = float(angle_between(a, b))
    assume(abs(angle - limit) > 1e-9)
    assert (float(half_angle_cos(a, b)) < np.cos(0.5 * limit)) == (angle > limit)
    assert float(angle_between(from_rotation_vector(np.zeros(3)), a)) == pytest.approx(
        min(np.linalg.norm(r[:3]) % (2 * np.pi), 2 * np.pi - np.linalg.norm(r[:3]) % (2 * np.pi)),
        abs=1e-9)
