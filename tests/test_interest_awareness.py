"""Aura, focus and nimbus: formula, symmetric cases, view cone, aura interactions."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from dve.interest_mgmt.awareness import AwarenessProfile, Medium, forward_vectors, pair_awareness

IDENTITY = np.array([[0.0, 0.0, 0.0, 1.0]])
FACING_MINUS_X = np.array([[0.0, 0.0, 1.0, 0.0]])  # 180° about z


def _levels(pa, pb, qa, profile, a=0, b=1):
    offset = np.asarray(pb, float)[None] - np.asarray(pa, float)[None]
    return pair_awareness(offset, forward_vectors(qa), profile, np.array([a]), np.array([b]))


def test_forward_is_local_x() -> None:
    assert np.allclose(forward_vectors(IDENTITY), [[1, 0, 0]])
    assert np.allclose(forward_vectors(FACING_MINUS_X), [[-1, 0, 0]])


def test_level_is_min_of_focus_and_nimbus() -> None:
    profile = AwarenessProfile.uniform(2, (0, 0, 0, 0), (10, 10, 10, 10), (20, 5, 20, 20))
    level, _ = _levels([0, 0, 0], [4, 0, 0], IDENTITY, profile)
    assert np.allclose(level[0], [0.6, 0.2, 0.6, 0.6])


@settings(max_examples=80, deadline=None)
@given(st.floats(0.1, 30), st.floats(0.1, 30), st.floats(0.1, 30),
       st.floats(-20, 20), st.floats(-20, 20))
def test_identical_spheres_give_symmetric_awareness(focus: float, nimbus: float, aura: float,
                                                    x: float, y: float) -> None:
    profile = AwarenessProfile.uniform(2, (aura,) * 4, (focus,) * 4, (nimbus,) * 4)
    ab, aura_ab = _levels([0, 0, 0], [x, y, 0], IDENTITY, profile, 0, 1)
    ba, aura_ba = _levels([x, y, 0], [0, 0, 0], IDENTITY, profile, 1, 0)
    assert np.allclose(ab, ba) and aura_ab[0] == aura_ba[0]


def test_swapped_focus_and_nimbus_is_symmetric() -> None:
    # A's focus equals B's nimbus, A's nimbus equals B's focus: min(f_A, g_B) == min(f_B, g_A)
    focus = np.array([[8, 8, 8, 8], [3, 3, 3, 3]], np.float32)
    profile = AwarenessProfile(np.zeros((2, 4), np.float32), focus, focus.copy(),
                               np.full(2, -1.0, np.float32))
    ab, _ = _levels([0, 0, 0], [2, 0, 0], IDENTITY, profile, 0, 1)
    ba, _ = _levels([2, 0, 0], [0, 0, 0], IDENTITY, profile, 1, 0)
    assert np.allclose(ab, ba) and ab[0, 0] > 0


def test_view_cone_makes_vision_one_sided_but_not_hearing() -> None:
    profile = AwarenessProfile.uniform(2, (0,) * 4, (10,) * 4, (10,) * 4, cone_half_angle_deg=60)
    a_sees_b, _ = _levels([0, 0, 0], [5, 0, 0], IDENTITY, profile, 0, 1)
    b_sees_a, _ = _levels([5, 0, 0], [0, 0, 0], IDENTITY, profile, 1, 0)  # B faces away (+x)
    assert a_sees_b[0, Medium.VISUAL] > 0 and b_sees_a[0, Medium.VISUAL] == 0
    assert a_sees_b[0, Medium.AUDIO] == b_sees_a[0, Medium.AUDIO] > 0
    # both facing each other: symmetric again
    facing, _ = _levels([5, 0, 0], [0, 0, 0], FACING_MINUS_X, profile, 1, 0)
    assert np.isclose(facing[0, Medium.VISUAL], a_sees_b[0, Medium.VISUAL])


def test_aura_overlap_opens_channels_per_medium() -> None:
    profile = AwarenessProfile.uniform(2, (1, 3, 5, 0.5), (10,) * 4, (10,) * 4)
    _, bits = _levels([0, 0, 0], [1.5, 0, 0], IDENTITY, profile)
    assert bits[0] == 0b0111  # visual, audio, text open; hands (0.5 + 0.5) do not touch
    _, bits = _levels([0, 0, 0], [0.9, 0, 0], IDENTITY, profile)
    assert bits[0] == 0b1111


def test_out_of_range_is_zero() -> None:
    profile = AwarenessProfile.uniform(2, (0,) * 4, (10,) * 4, (4,) * 4)
    level, bits = _levels([0, 0, 0], [4.0, 0, 0], IDENTITY, profile)
    assert (level == 0).all() and bits[0] == 0
