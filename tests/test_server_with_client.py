"""The real server with the real client library (dve.client): two clients see the world and
each other's avatars, one walks, the other sees it move, a chat line reaches both."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from dve.client.client import Client
from dve.client.config import ClientConfig
from dve.client.remote import entity_key
from dve.protocol.pdus import SignalPdu

from test_server_support import run_server

pytestmark = pytest.mark.netns


async def _until(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.05)


async def test_two_dve_clients_see_each_other_move_and_chat(netns) -> None:
    with run_server(netns, "--tick-hz", "30"):
        config = ClientConfig(wants_avatar=True, join_timeout=10.0)
        async with Client(ClientConfig(**{**config.__dict__, "name": "ann"})) as ann, \
                Client(ClientConfig(**{**config.__dict__, "name": "ben"})) as ben:
            heard: list[SignalPdu] = []
            ben.listeners.append(lambda pdu: heard.append(pdu)
                                 if isinstance(pdu, SignalPdu) else None)
            ann_key = entity_key(ann.welcome.avatar)

            def ben_sees_ann() -> bool:
                frame = ben.frame()
                return len(frame) >= 50 and ann_key in set(frame.keys.tolist())

            await _until(ben_sees_ann, 10.0, "ben's view of the world and of ann")
            start = ben.frame().position[ben.frame().find(ann_key)].copy()
            await ann.control_avatar((2.0, 0.0, 0.0))
            await _until(lambda: ben.frame().position[ben.frame().find(ann_key)][0]
                         > start[0] + 1.5, 6.0, "ann walking in ben's view")
            await ann.say("hallo ben")
            await _until(lambda: heard, 5.0, "the chat line")
            assert heard[0].data == b"hallo ben"
            assert np.isfinite(ben.frame().position).all()
