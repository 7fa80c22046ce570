"""The server removes what leaves the world's boundary, with a Remove Entity (issue #16)."""

from __future__ import annotations

import pytest

from dve.protocol.codec import decode_datagram
from dve.protocol.pdus import RemoveEntityPdu
from dve.server.app import Server, load_server_world
from dve.server.config import ServerSettings
from dve.server.pipeline import run_tick


@pytest.fixture
def server() -> Server:
    loaded, world_hash = load_server_world(None)
    return Server(ServerSettings(), loaded, world_hash)


def _removed(server: Server) -> list[int]:
    events = [decode_datagram(e)[0] for e in run_tick(server).events]
    return [e.receiving_id.entity for e in events if isinstance(e, RemoveEntityPdu)]


def test_a_ball_past_the_boundary_is_removed_and_announced(server: Server) -> None:
    ball = server.loaded.bodies["ball-03"]
    edge = server.loaded.boundary.min[0]
    row = server.world.row(ball)
    server.world.position[row] = (edge - 1.0, -5.0, 0.2)  # 51 m out: far inside WORLD_LIMIT
    server.world.wake(ball)
    assert _removed(server) == [ball + 1]
    assert ball not in server.world
    assert server.metrics.totals["rejects_body_left_world"] == 1
    assert _removed(server) == []  # once


def test_bodies_inside_the_boundary_stay(server: Server) -> None:
    ball = server.loaded.bodies["ball-03"]
    inside = server.loaded.boundary.min + 0.5
    server.world.position[server.world.row(ball)] = inside
    assert _removed(server) == []
    assert ball in server.world


def test_an_avatar_beyond_the_boundary_is_the_clients_business(server: Server) -> None:
    welcome = server.clients.join(1, "walker", ("127.0.0.1", 9), True, True, 0.0)
    avatar = welcome.avatar.entity - 1
    far = server.loaded.boundary.max + 5.0
    server.world.position[server.world.row(avatar)] = far
    assert _removed(server) == []
    assert avatar in server.world
