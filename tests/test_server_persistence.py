"""SIGTERM writes a final snapshot and announces Stop/Freeze; --restore brings the world back."""

from __future__ import annotations

import asyncio

import pytest
from test_server_support import TestClient, late_join_snapshot, run_server

from dve.protocol.pdus import StopFreezePdu
from dve.sim import load_default_world

pytestmark = pytest.mark.netns


def _positions(states) -> dict[int, tuple[float, float, float]]:
    return {s.entity_id.entity: tuple(s.location) for s in states}


async def test_sigterm_snapshot_and_restore(netns, tmp_path) -> None:
    folder = str(tmp_path / "snapshots")
    ball = load_default_world().bodies["ball-00"] + 1  # starts on top of the ramp
    args = ("--tick-hz", "30", "--snapshot-dir", folder)
    with run_server(netns, *args) as first:
        async with TestClient.connect("w") as watch:
            welcome = await watch.join(wants_avatar=False)
            await asyncio.sleep(3.0)  # the balls roll down the ramp
            _, before = await late_join_snapshot(welcome.session_token)
            code, took = first.stop()
            await watch.wait_for(lambda: watch.events.of_type(StopFreezePdu), what="Stop/Freeze")
        assert code == 0 and took < 2.0
        last_sequence = max(watch.events.by_sequence)
    start = load_default_world().world
    initial = tuple(start.position[start.row(ball - 1)])
    saved = _positions(before)[ball]
    assert abs(saved[0] - initial[0]) > 0.5  # it did move
    assert list((tmp_path / "snapshots").glob("snapshot-*.dvesnap"))
    with run_server(netns, *args, "--restore") as second:
        async with TestClient.connect("w2") as watch:
            welcome = await watch.join(wants_avatar=False)
            header, after = await late_join_snapshot(welcome.session_token)
        second.stop()
    restored = _positions(after)[ball]
    assert max(abs(a - b) for a, b in zip(restored, saved, strict=True)) < 0.5
    assert header["channels"][0] >= last_sequence  # the event stream continues, not restarts
    assert header["simulation_time"] >= 3.0
