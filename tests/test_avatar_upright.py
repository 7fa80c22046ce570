"""An avatar driven by a head tracker stands upright: sensor 0 gives the body its position
and heading, while the head's pitch and roll do not tip the body over."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from dve.protocol.extension import TrackerSensor, TrackerStatePdu
from dve.server.app import Server, load_server_world
from dve.server.avatars import heading
from dve.server.config import ServerSettings
from dve.sim import quat

X, Y, Z = np.eye(3)
angle = st.floats(-3.1, 3.1)


def head(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """A head pose in the ZYX (yaw, pitch, roll) order of DIS's Euler angles."""
    return quat.multiply(quat.from_axis_angle(Z, yaw), quat.multiply(
        quat.from_axis_angle(Y, pitch), quat.from_axis_angle(X, roll)))


@given(yaw=angle, pitch=st.floats(-1.5, 1.5), roll=st.floats(-1.5, 1.5))
def test_the_heading_keeps_the_yaw_and_drops_pitch_and_roll(yaw: float, pitch: float,
                                                            roll: float) -> None:
    upright = heading(tuple(head(yaw, pitch, roll)))
    np.testing.assert_allclose(quat.rotate(upright, Z), Z, atol=1e-9)
    forward = quat.rotate(upright, X)
    assert abs(np.angle(np.exp(1j * (np.arctan2(forward[1], forward[0]) - yaw)))) < 1e-6


def test_a_head_looking_straight_down_or_up_keeps_its_heading() -> None:
    for pitch in (np.pi / 2, -np.pi / 2):
        forward = quat.rotate(heading(tuple(head(0.8, pitch, 0.0))), X)
        assert np.isclose(np.arctan2(forward[1], forward[0]), 0.8)


@settings(max_examples=10, deadline=None)
@given(yaw=angle, pitch=st.floats(-1.2, 1.2), roll=st.floats(-1.2, 1.2))
def test_a_tracked_avatar_stands_upright_and_its_hands_keep_their_pose(
        yaw: float, pitch: float, roll: float) -> None:
    loaded, world_hash = load_server_world(None)
    server = Server(ServerSettings(), loaded, world_hash)
    welcome = server.join(1, "walker", ("127.0.0.1", 4000), True, True, 0.0)
    session = server.sessions.get(welcome.session_token)
    pose = tuple(head(yaw, pitch, roll))
    sensors = (TrackerSensor(sensor=0, position=(2.0, -6.0, 1.7), orientation=pose,
                             timestamp=0.0),
               TrackerSensor(sensor=1, position=(2.2, -6.0, 1.2), orientation=pose,
                             timestamp=0.0))
    for _ in range(5):
        assert server.tracker_state(session, TrackerStatePdu(entity_id=welcome.avatar,
                                                             sensors=sensors))
        server.tick()
    body = server.world.orientation[server.world.row(session.avatar)]
    np.testing.assert_allclose(quat.rotate(body, Z), Z, atol=1e-6)
    forward = quat.rotate(body, X)
    assert abs(np.angle(np.exp(1j * (np.arctan2(forward[1], forward[0]) - yaw)))) < 1e-4
    hand = server.world.orientation[server.world.row(session.hands[1])]
    assert abs(abs(float(np.dot(hand, pose))) - 1.0) < 1e-4  # a hand turns as tracked
