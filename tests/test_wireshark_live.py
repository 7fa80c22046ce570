"""A live capture of the real server, read by Wireshark: every event PDU at offset 0.

Wireshark's DIS dissector reads the first PDU of a datagram, and so do DIS receivers that
take one PDU per datagram. The server's event datagrams are ``[standard PDU][EventSequence]``
(and, with a secret, the group trailer): this captures them on the namespace's ``lo`` with
``dumpcap`` while balls roll into crates, an avatar joins and leaves and the server stops,
and checks that tshark reads Collision, Create Entity, Remove Entity and Stop/Freeze as the
first PDU.
"""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

import pytest

from dve.protocol.bundle import unbundle
from dve.protocol.event_datagram import is_sequence_tag
from dve.protocol.extension import AuthTrailerPdu, LeavePdu
from dve.protocol.header import PduType
from dve.protocol.pcap import read_udp_payloads
from dve.protocol.pdus import CollisionPdu, RemoveEntityPdu

from live_capture import capturing
from netns import NetNamespace
from test_server_support import TestClient, run_server

TSHARK = shutil.which("tshark")
pytestmark = [pytest.mark.netns,
              pytest.mark.skipif(TSHARK is None, reason="tshark is not installed")]
SECRET = b"correct horse battery"


def _first_pdu_types(capture: Path) -> dict[int, int]:
    """Frame number -> the DIS PDU type tshark reads first in that frame."""
    assert TSHARK is not None
    done = subprocess.run([TSHARK, "-r", str(capture), "-T", "fields", "-E", "separator=|",
                           "-e", "frame.number", "-e", "dis.pdu_type"],
                          capture_output=True, text=True, timeout=60, check=True)
    rows = (line.split("|") for line in done.stdout.splitlines())
    return {int(frame): int(types.split(",")[0]) for frame, types in rows if types}


async def test_tshark_reads_every_event_pdu_of_a_live_server_at_offset_0(
        netns: NetNamespace, tmp_path: Path) -> None:
    capture = tmp_path / "live.pcap"
    with capturing(netns, capture):
        started = time.monotonic()
        with run_server(netns, "--tick-hz", "60", "--secret", SECRET.decode()):
            async with TestClient.connect("watch", secret=SECRET) as watch, \
                    TestClient.connect("walker", secret=SECRET) as walker:
                await watch.join(wants_avatar=False)
                welcome = await walker.join()  # its avatar: a Create Entity
                await walker.send(LeavePdu(session_token=welcome.session_token))
                await watch.wait_for(lambda: watch.of_type(RemoveEntityPdu),
                                     timeout=10.0, what="the avatar's Remove Entity")
                # balls roll down the ramp into crates in the first seconds of the world
                await watch.wait_for(lambda: time.monotonic() - started > 4.0, timeout=10.0)
    records = read_udp_payloads(capture.read_bytes()).records
    events = [(r.frame, unbundle(r.payload)) for r in records
              if r.dst_port == 3000 and any(is_sequence_tag(p) for p in unbundle(r.payload))]
    first = _first_pdu_types(capture)
    for frame, parts in events:
        assert [len(parts), is_sequence_tag(parts[0]), is_sequence_tag(parts[1])] == [
            3, False, True], f"frame {frame}: not [event][EventSequence][trailer]"
        assert parts[2][2] == AuthTrailerPdu.PDU_TYPE
        assert first[frame] == parts[0][2], f"frame {frame}: tshark reads another PDU first"
    seen = {first[frame] for frame, _ in events}
    assert {int(CollisionPdu.PDU_TYPE), int(PduType.CREATE_ENTITY), int(PduType.REMOVE_ENTITY),
            int(PduType.STOP_FREEZE)} <= seen, seen  # Stop/Freeze: the server stopping
