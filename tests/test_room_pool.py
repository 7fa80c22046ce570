"""A server's room pool travels in the Welcome: a client of a server whose ``room_pool`` is
not the default joins that pool's groups and hears its indoor entities (issue #18).

Before the group plan carried the room pool, the client built its room groups from a copy
of the server's default, joined 239.255.2.x and never heard an indoor entity of a server
publishing its rooms elsewhere.
"""

from __future__ import annotations

import ipaddress

import numpy as np
import pytest

from dve.client.client import Client
from dve.client.config import ClientConfig
from dve.client.remote import entity_key
from dve.protocol.codec import decode
from dve.protocol.extension import GroupPlan, WelcomePdu
from dve.protocol.session_file import SessionHeader, decode_header, encode_header
from dve.sim.physics.worldfile import load_default_world

from netns import NetNamespace
from test_server_support import run_server
from waiting import eventually

pytestmark = pytest.mark.netns
ROOM_POOL = "239.255.9.0/24"
KITCHEN = (8.0, 2.0, 0.5)  # crate-09 stands here, in the kitchen


def test_welcome_carries_the_room_pool_and_old_welcomes_mean_the_default() -> None:
    plan = GroupPlan(25.0, "239.255.1.0/24", 256, 3000, ROOM_POOL, 256)
    welcome = WelcomePdu(nonce=1, session_token=b"t", site=1, application=2, avatar=None,
                         group_plan=plan, world_hash="", world_url="", simulation_time=0.0,
                         heartbeat_interval=1.0, timeout=12.0)
    assert decode(welcome.encode()).group_plan == plan
    assert GroupPlan(25.0, "239.255.1.0/24", 256, 3000).room_base == "239.255.2.0/24"


def test_a_recording_replays_with_the_room_pool_it_was_recorded_on() -> None:
    """The replayer's Welcome is the header's plan: it must name the recorded room pool."""
    plan = GroupPlan(25.0, "239.255.1.0/24", 256, 3000, ROOM_POOL, 256)
    header = SessionHeader(exercise=1, group_plan=plan, world_hash="", start_time_ns=0,
                           room_pool=ROOM_POOL)
    assert decode_header(encode_header(header))[0].group_plan == plan


async def test_indoor_entity_reaches_a_client_of_a_non_default_room_pool(
        netns: NetNamespace) -> None:
    loaded = load_default_world()
    crate = entity_key((1, 1, int(loaded.world.id[loaded.world.row(loaded.bodies["crate-09"])])
                        + 1))
    env = {"DVE_ROOM_POOL": ROOM_POOL, "DVE_DR_HEARTBEAT": "0.5"}
    with run_server(netns, env=env):
        client = Client(ClientConfig(name="indoors", join_timeout=40.0, multicast="on"))
        heard: list[np.ndarray] = []
        await client.start()
        try:
            plan = client.welcome.group_plan
            assert (plan.room_base, plan.room_count) == (ROOM_POOL, 256)
            apply = client.remote.apply_states
            client.remote.apply_states = lambda now, batch: (
                heard.append(np.asarray(batch.entity_id)), apply(now, batch))[1]
            client.set_focus(KITCHEN)
            await eventually(lambda: any(crate in {entity_key(i) for i in ids} for ids in heard),
                             timeout=10.0, what="the kitchen crate's Entity State")
            joined = {group for group, _ in client._groups.joined}
            rooms = ipaddress.IPv4Network(ROOM_POOL)
            assert any(ipaddress.IPv4Address(g) in rooms for g in joined)
            assert not any(g.startswith("239.255.2.") for g in joined)
        finally:
            await client.close()
