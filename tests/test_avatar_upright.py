"""An avatar driven by a head tracker stands upright: sensor 0 gives the body its position
and heading, while the head's pitch and roll do not tip the body over; they travel as the
avatar's articulated head."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from dve.protocol.bundle import unbundle
from dve.protocol.codec import decode
from dve.protocol.extension import TrackerSensor, TrackerStatePdu
from dve.protocol.pdus import EntityStatePdu
from dve.protocol.records import HEAD_CLASS, ArticulatedPart, head_articulation
from dve.server.app import Server, load_server_world
from dve.server.avatars import heading
from dve.server.config import ServerSettings
from dve.server.pipeline import TickOutput, run_tick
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
    welcome = server.clients.join(1, "walker", ("127.0.0.1", 4000), True, True, 0.0)
    session = server.sessions.get(welcome.session_token)
    pose = tuple(head(yaw, pitch, roll))
    sensors = (TrackerSensor(sensor=0, position=(2.0, -6.0, 1.7), orientation=pose,
                             timestamp=0.0),
               TrackerSensor(sensor=1, position=(2.2, -6.0, 1.2), orientation=pose,
                             timestamp=0.0))
    for _ in range(5):
        assert server.tracker_state(session, TrackerStatePdu(entity_id=welcome.avatar,
                                                             sensors=sensors))
        run_tick(server)
    body = server.world.orientation[server.world.row(session.avatar)]
    np.testing.assert_allclose(quat.rotate(body, Z), Z, atol=1e-6)
    forward = quat.rotate(body, X)
    assert abs(np.angle(np.exp(1j * (np.arctan2(forward[1], forward[0]) - yaw)))) < 1e-4
    hand = server.world.orientation[server.world.row(session.hands[1])]
    assert abs(abs(float(np.dot(hand, pose))) - 1.0) < 1e-4  # a hand turns as tracked


def _avatar_states(outbox: TickOutput, number: int) -> list[EntityStatePdu]:
    """The avatar's Entity State PDUs a tick multicast."""
    pdus = [decode(part) for _, datagrams, _ in outbox.multicast for d in datagrams
            for part in unbundle(d)]
    return [p for p in pdus if isinstance(p, EntityStatePdu) and p.entity_id.entity == number]


def test_a_nod_reaches_the_published_articulated_parts_while_the_body_stays_upright() -> None:
    loaded, world_hash = load_server_world(None)
    server = Server(ServerSettings(), loaded, world_hash)
    welcome = server.clients.join(1, "nodder", ("127.0.0.1", 4000), True, True, 0.0)
    session = server.sessions.get(welcome.session_token)

    def report(pitch: float, roll: float) -> TickOutput:
        sensor = TrackerSensor(sensor=0, position=(2.0, -6.0, 1.7),
                               orientation=tuple(head(0.7, pitch, roll)), timestamp=0.0)
        assert server.tracker_state(session, TrackerStatePdu(entity_id=welcome.avatar,
                                                             sensors=(sensor,)))
        return run_tick(server)

    for _ in range(40):  # walk there and come to rest, head level
        report(0.0, 0.0)
    assert not _avatar_states(report(0.0, 0.0), welcome.avatar.entity)  # nothing new
    assert not _avatar_states(report(0.02, 0.0), welcome.avatar.entity)  # within threshold
    nod = _avatar_states(report(0.4, -0.15), welcome.avatar.entity)
    assert len(nod) == 1  # a nod is news within the tick, though the body did not move
    pdu = nod[0]
    angles = head_articulation(pdu.variable_parameters)
    assert angles is not None
    np.testing.assert_allclose(angles[:2], (0.4, -0.15), atol=1e-5)
    assert angles[2] == 1  # the head's first change
    assert pdu.header.length == 144 + 2 * 16 and pdu.number_of_variable_parameters == 2
    assert {ArticulatedPart.of(p).parameter_type for p in pdu.variable_parameters} == {
        HEAD_CLASS + 13, HEAD_CLASS + 15}
    assert abs(pdu.orientation.theta) < 1e-6 and abs(pdu.orientation.phi) < 1e-6  # upright
    assert abs(pdu.orientation.psi - 0.7) < 1e-4
