"""Wireshark's DIS dissector reads what we write (skipped where tshark is not installed).

`.ci/run` installs tshark, so CI runs this; it is the check that "real DIS tools can read
our traffic" holds for the pcap that `dve pdu encode --pcap` and later exports write.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from dve.protocol.pcap import write_pcap
from dve.protocol.pdus import STANDARD_PDUS, EntityStatePdu, SignalPdu
from dve.protocol.records import (
    DeadReckoningParameters,
    EntityId,
    EntityMarking,
    Vector3Double,
    Vector3Float,
)

TSHARK = shutil.which("tshark")
pytestmark = pytest.mark.skipif(TSHARK is None, reason="tshark is not installed")

FIELDS = [
    "dis.proto_ver",
    "dis.pdu_type",
    "dis.pdu_length",
    "dis.entity_id_site",
    "dis.entity_id_entity",
    "dis.entity_location.x",
    "dis.entity_location.z",
    "dis.entity_marking",
]


def tshark_fields(capture: Path) -> list[list[str]]:
    args = [TSHARK, "-r", str(capture), "-T", "fields", "-E", "separator=|"]
    for field in FIELDS:
        args += ["-e", field]
    done = subprocess.run(args, capture_output=True, text=True, timeout=60, check=True)
    return [line.split("|") for line in done.stdout.splitlines()]


def test_entity_state_fields_as_wireshark_reads_them(tmp_path: Path) -> None:
    pdus = [
        EntityStatePdu(
            entity_id=EntityId(7, 3, 100 + i),
            location=Vector3Double(1234.5 + i, -2.0, 10.25),
            linear_velocity=Vector3Float(1.0, 0.0, 0.0),
            dead_reckoning=DeadReckoningParameters(algorithm=2),
            marking=EntityMarking(1, f"CRATE{i}"),
        )
        for i in range(3)
    ]
    capture = tmp_path / "es.pcap"
    capture.write_bytes(write_pcap([(1.0 + i, p.encode()) for i, p in enumerate(pdus)]))
    rows = tshark_fields(capture)
    assert len(rows) == 3
    for i, row in enumerate(rows):
        version, pdu_type, length, site, entity, x, z, marking = row
        assert (version, pdu_type, length) == ("7", "1", "144")
        assert (site, entity) == ("7", str(100 + i))
        assert float(x) == pytest.approx(1234.5 + i)
        assert float(z) == pytest.approx(10.25)
        assert marking == f"CRATE{i}"


def test_every_standard_pdu_type_is_recognised_and_not_malformed(tmp_path: Path) -> None:
    # Wireshark 4.0 reports an *empty* Signal PDU as malformed, so give it data as a
    # real one carries (encoding class 1 = raw binary, the class dve's text chat uses).
    pdus = [
        SignalPdu(encoding_scheme=1 << 14, data=b"hello") if cls is SignalPdu else cls()
        for cls in STANDARD_PDUS.values()
    ]
    capture = tmp_path / "all.pcap"
    capture.write_bytes(write_pcap([(1.0 + i, p.encode()) for i, p in enumerate(pdus)]))
    rows = tshark_fields(capture)
    assert [int(row[1]) for row in rows] == [p.header.pdu_type for p in pdus]
    assert [int(row[2]) for row in rows] == [p.header.length for p in pdus]
    expert = subprocess.run(
        [TSHARK, "-r", str(capture), "-z", "expert,error", "-q"],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    assert "Malformed" not in expert.stdout, expert.stdout
