"""A live capture of the real server and a real client, read by Wireshark: the walls are
Cultural Features and the chat's Signal PDUs carry real DIS timestamps.

``dumpcap`` records the namespace's ``lo`` from before the server starts (so the first
publication of the static world is in it) while a client joins with an avatar and says a
line. tshark then reads the Entity State of every wall as entity kind 5 (SISO-REF-010
UID 7, Cultural Feature; it was 9, Sensor/Emitter), and the Signal on the session group
with a non-zero timestamp (the server's simulation time, relative); the client's own
Signal to the server carries the wall clock, absolute (docs/SESSION_PROTOCOL.md,
"Timestamps"). The numbers are written out, not taken from dve, so the test reads the
wire as any DIS tool would.
"""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

import pytest

from dve.client.client import Client
from dve.client.config import ClientConfig
from dve.protocol.bundle import unbundle
from dve.protocol.pcap import read_udp_payloads
from dve.protocol.pdus import SignalPdu

from live_capture import capturing
from netns import NetNamespace
from test_server_support import run_server
from waiting import eventually

TSHARK = shutil.which("tshark")
DUMPCAP = shutil.which("dumpcap")
pytestmark = [
    pytest.mark.netns,
    pytest.mark.skipif(TSHARK is None or DUMPCAP is None, reason="tshark/dumpcap not installed"),
]
SESSION_PORT, CONTROL_PORT = 3000, 3001
SIGNAL, ENTITY_STATE = 26, 1
CULTURAL_FEATURE, SENSOR_EMITTER = 5, 9


def _tshark_rows(capture: Path) -> list[dict[str, str]]:
    """What tshark reads of the first PDU of each DIS frame."""
    assert TSHARK is not None
    fields = ["frame.number", "udp.dstport", "dis.pdu_type", "dis.timestamp",
              "dis.entityKind", "dis.entity_marking"]
    args = [TSHARK, "-r", str(capture), "-d", "udp.port==3001,dis", "-T", "fields",
            "-E", "separator=|", "-E", "occurrence=f"]
    for field in fields:
        args += ["-e", field]
    done = subprocess.run(args, capture_output=True, text=True, timeout=60, check=True)
    rows = [dict(zip(fields, line.split("|"), strict=True)) for line in done.stdout.splitlines()]
    return [row for row in rows if row["dis.pdu_type"]]


async def test_walls_are_cultural_features_and_chat_has_timestamps(
        netns: NetNamespace, tmp_path: Path) -> None:
    capture = tmp_path / "live.pcap"
    heard: list[SignalPdu] = []
    with capturing(netns, capture), run_server(netns, "--tick-hz", "30"):
        config = ClientConfig(name="talker", wants_avatar=True, multicast="on")
        async with Client(config) as talker:
            talker.listeners.append(
                lambda pdu: heard.append(pdu) if isinstance(pdu, SignalPdu) else None)
            said_at = time.time() % 3600.0
            await talker.say("hello walls")
            await eventually(lambda: heard, timeout=10.0, what="the chat line back")
    rows = _tshark_rows(capture)
    walls = [row for row in rows if row["dis.pdu_type"] == str(ENTITY_STATE)
             and row["dis.entity_marking"].startswith("wall")]
    assert walls, "no wall's Entity State in the capture"
    assert {row["dis.entityKind"] for row in walls} == {str(CULTURAL_FEATURE)}
    assert str(SENSOR_EMITTER) not in {row["dis.entityKind"] for row in rows}
    relayed = [row for row in rows if row["dis.pdu_type"] == str(SIGNAL)
               and row["udp.dstport"] == str(SESSION_PORT)]
    assert relayed and all(float(row["dis.timestamp"]) > 0.0 for row in relayed), relayed
    # the header's low bit, which tshark does not show: relative from the server,
    # absolute (and now) from the client
    stamps = {}
    for record in read_udp_payloads(capture.read_bytes()).records:
        if record.dst_port not in (SESSION_PORT, CONTROL_PORT):
            continue  # the flush marker
        first = unbundle(record.payload)[0]
        if first[2] == SIGNAL:
            stamps[record.dst_port] = int.from_bytes(first[4:8], "big")
    assert stamps[SESSION_PORT] & 1 == 0 and stamps[SESSION_PORT] > 0
    assert stamps[CONTROL_PORT] & 1 == 1
    seconds = (stamps[CONTROL_PORT] >> 1) * 3600.0 / 2**31
    assert min(abs(seconds - said_at), 3600.0 - abs(seconds - said_at)) < 5.0
