"""Multicast ``auto``: the probe's rule, the options, and the fall back to the server's unicast
relay in a network namespace where multicast cannot reach the client (an interface the
server's multicast never reaches; a kernel that refuses every group membership)."""

from __future__ import annotations

import asyncio
import logging
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest
from click.testing import CliRunner

from dve.cli import cli
from dve.client.client import Client
from dve.client.config import ClientConfig
from dve.client.errors import MulticastUnavailable
from dve.client.logs import LOGGER_NAME
from dve.client.multicast_probe import MulticastProbe

from netns import NetNamespace
from waiting import eventually

CLIENT_IFACE = "10.9.0.1"  # one end of a veth pair, multicast off: the server's groups are on lo
PROBE_S = 2.0


def test_probe_waits_for_due_traffic_only() -> None:
    probe = MulticastProbe(2.0)
    assert not probe.overdue(100.0, due=True)  # not started: no verdict
    probe.start(0.0)
    assert not probe.overdue(1.9, due=True)
    assert not probe.overdue(3.0, due=False)  # nothing due: the window restarts at 3 s
    assert not probe.overdue(4.9, due=True)
    assert probe.overdue(5.0, due=True)  # 2 s of due silence
    assert not probe.overdue(6.0, due=True)  # one verdict per session
    assert not probe.pending
    probe.start(10.0)
    assert probe.pending
    probe.hear()
    assert not probe.pending and not probe.overdue(20.0, due=True)  # heard: never overdue
    with pytest.raises(ValueError):
        MulticastProbe(0.0)


def test_multicast_options() -> None:
    assert ClientConfig().multicast == "auto"
    with pytest.raises(ValueError, match="auto, on, off"):
        ClientConfig(multicast="yes")
    runner = CliRunner()
    done = runner.invoke(cli, ["client", "--relay", "--multicast", "on", "--quiet"])
    assert done.exit_code == 2 and "--relay is --multicast off" in done.output
    done = runner.invoke(cli, ["client", "--multicast", "sometimes"])
    assert done.exit_code == 2


def _server(netns: NetNamespace, log: Path) -> subprocess.Popen:
    return netns.popen([sys.executable, "-m", "dve", "server", "--metrics-port", "0"],
                       stdout=log.open("ab"), stderr=subprocess.STDOUT)


def _stop(process: subprocess.Popen) -> None:
    process.terminate()
    process.wait(10)


def _ip(netns: NetNamespace, *argv: str) -> None:
    done = netns.run(["ip", *argv])
    if done.returncode != 0:
        pytest.skip(f"ip {' '.join(argv)}: {done.stderr.strip()}")


@pytest.mark.netns
async def test_silent_groups_fall_back_to_the_relay(netns: NetNamespace, tmp_path: Path,
                                                    caplog: pytest.LogCaptureFixture) -> None:
    _ip(netns, "link", "add", "va", "type", "veth", "peer", "name", "vb")
    _ip(netns, "addr", "add", f"{CLIENT_IFACE}/30", "dev", "va")
    _ip(netns, "link", "set", "va", "multicast", "off")
    _ip(netns, "link", "set", "va", "up")
    _ip(netns, "link", "set", "vb", "up")
    caplog.set_level(logging.WARNING, logger=LOGGER_NAME)
    server = _server(netns, tmp_path / "server.log")
    base = ClientConfig(join_timeout=40.0, snapshot_timeout=20.0, wants_avatar=True,
                        multicast_probe=PROBE_S)
    try:
        async with Client(replace(base, name="lo")) as normal, \
                Client(replace(base, name="veth", interface=CLIENT_IFACE)) as cut_off:
            assert not cut_off.relayed  # joining worked: only silence can tell
            await eventually(lambda: cut_off.relayed, 4 * PROBE_S + 10, "the relay switch")
            # the new session's late join: Welcome, snapshot (a live avatar may come first)
            await eventually(lambda: cut_off.session.joined and len(cut_off.frame()) > 50, 20,
                             "the relayed session's snapshot")
            assert cut_off.stats.relay_fallbacks == 1
            assert cut_off.relay_reason.startswith("nothing on ")
            assert not normal.relayed and normal.probe.heard  # multicast reached lo
            records = [r for r in caplog.records if r.getMessage() == "multicast_fallback"]
            assert len(records) == 1 and records[0].fields["client"] == "veth"
            assert records[0].fields["reason"] == cut_off.relay_reason
            # in relay mode it still sees the server's entities, and live: its avatar walks
            frame = cut_off.frame()
            key = cut_off.avatar_key
            start = frame.position[frame.find(key)].copy()
            end = time.monotonic() + 2.0
            while time.monotonic() < end:
                await cut_off.control_avatar((1.5, 0.0, 0.0))
                await asyncio.sleep(0.1)
            frame = cut_off.frame()
            assert frame.position[frame.find(key)][0] - start[0] > 1.5
            seen = normal.frame()
            assert seen.find(key) >= 0  # the multicast client sees the relayed one's avatar
            summary = cut_off.summary()
            assert summary["relay"] == 1.0 and summary["relay_fallbacks"] == 1.0
            assert normal.summary()["relay"] == 0.0
    finally:
        _stop(server)


@pytest.mark.netns
async def test_refused_membership_falls_back_at_once_or_fails_when_required(
        netns: NetNamespace, tmp_path: Path) -> None:
    done = netns.run(["sh", "-c", "echo 0 > /proc/sys/net/ipv4/igmp_max_memberships"])
    if done.returncode != 0:
        pytest.skip(f"cannot limit memberships: {done.stderr.strip()}")
    server = _server(netns, tmp_path / "server.log")
    base = ClientConfig(join_timeout=40.0, snapshot_timeout=20.0, wants_avatar=True)
    try:
        async with Client(base) as client:
            assert client.relayed and client.stats.relay_fallbacks == 1  # before start returns
            assert "joining 239.255.0.1:3000 on 127.0.0.1 failed" in client.relay_reason
            frame = client.frame()
            assert len(frame) > 50 and frame.find(client.avatar_key) >= 0
            with pytest.raises(MulticastUnavailable, match="cannot join multicast group"):
                async with Client(replace(base, name="strict", multicast="on",
                                          join_timeout=5.0)):
                    pass
    finally:
        _stop(server)
