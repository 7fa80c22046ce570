"""Wireshark reads Action Request/Response, Data Query, Event Report, Comment and Entity
State Update as dve writes them, field by field (skipped where tshark is not installed).

Each PDU goes into a pcap of its own (``protocol/pcap.py``), and ``tshark -T fields``
must give back every value, the records after the counts included, and report nothing
malformed. A field that occurs several times comes back comma-separated, in wire order.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest

from dve.protocol.pcap import write_pcap
from dve.protocol.pdus_entity_update import EntityStateUpdatePdu
from dve.protocol.pdus_simman import (
    ActionRequestPdu,
    ActionResponsePdu,
    CommentPdu,
    DataQueryPdu,
    EventReportPdu,
)
from dve.protocol.records import (
    EntityId,
    EulerAngles,
    FixedDatum,
    VariableDatum,
    VariableParameter,
    Vector3Double,
    Vector3Float,
)

TSHARK = shutil.which("tshark")
pytestmark = pytest.mark.skipif(TSHARK is None, reason="tshark is not installed")

IDS = {"originating_id": EntityId(11, 12, 13), "receiving_id": EntityId(21, 22, 23)}
DATUMS = {
    "fixed_datums": [FixedDatum(41, 4000000000), FixedDatum(42, 7)],
    "variable_datums": [VariableDatum(51, b"hello"), VariableDatum(52, b"\xab\xc0", 12)],
}
#: What tshark shows of IDS and DATUMS.
ID_FIELDS = {
    "dis.entity_id_site": "11,21",
    "dis.entity_id_application": "12,22",
    "dis.entity_id_entity": "13,23",
}
DATUM_FIELDS = {
    "dis.num_fixed_data": "2",
    "dis.num_variable_data": "2",
    "dis.datum_id": "41,42,51,52",
    "dis.fixed_datum_value_as_uint": "4000000000,7",
    "dis.datum_length": "40,12",
    "dis.variable_datum_value": "68656c6c6f,abc0",
}

CASES: list[tuple[Any, dict[str, str]]] = [
    (
        ActionRequestPdu(**IDS, request_id=3000000001, action_id=5, **DATUMS),
        {
            "dis.pdu_type": "16",
            "dis.proto_fam": "5",
            **ID_FIELDS,
            "dis.request_id": "3000000001",
            "dis.action_id": "5",
            **DATUM_FIELDS,
        },
    ),
    (
        ActionResponsePdu(**IDS, request_id=77, request_status=3, **DATUMS),
        {
            "dis.pdu_type": "17",
            **ID_FIELDS,
            "dis.request_id": "77",
            "dis.request_status": "3",
            **DATUM_FIELDS,
        },
    ),
    (
        DataQueryPdu(
            **IDS,
            request_id=78,
            time_interval=1000,
            fixed_datum_ids=[61, 62, 4000000000],
            variable_datum_ids=[71],
        ),
        {
            "dis.pdu_type": "18",
            **ID_FIELDS,
            "dis.request_id": "78",
            "dis.time_interval": "1000",
            "dis.num_fixed_datum_id": "3",
            "dis.num_variable_datum_id": "1",
            # the ids only, 32 bits each (§6.2.17), not Fixed Datum records
            "dis.datum_id": "61,62,4000000000,71",
            "dis.datum_length": "",
        },
    ),
    (
        EventReportPdu(**IDS, event_type=2, **DATUMS),
        {"dis.pdu_type": "21", **ID_FIELDS, "dis.event_type": "2", **DATUM_FIELDS},
    ),
    (
        CommentPdu(**IDS, variable_datums=[VariableDatum(51, b"hello"), VariableDatum(9, b"!")]),
        {
            "dis.pdu_type": "22",
            **ID_FIELDS,
            "dis.num_fixed_data": "0",
            "dis.num_variable_data": "2",
            "dis.datum_id": "51,9",
            "dis.datum_length": "40,8",
            "dis.hf_dis_variable_datum_value_as_text": "hello,!",
        },
    ),
    (
        EntityStateUpdatePdu(
            entity_id=EntityId(7, 8, 9),
            linear_velocity=Vector3Float(1.5, -2.25, 3.125),
            location=Vector3Double(6378137.5, -1234.25, 10.125),
            orientation=EulerAngles(0.5, -0.25, 3.0),
            appearance=0x00123456,
            variable_parameters=[VariableParameter(1, bytes(15)), VariableParameter(0, bytes(15))],
        ),
        {
            "dis.pdu_type": "67",
            "dis.proto_fam": "1",
            "dis.pdu_length": "104",
            "dis.entity_id_site": "7",
            "dis.entity_id_application": "8",
            "dis.entity_id_entity": "9",
            "dis.num_variable_records": "2",
            "dis.entity_linear_velocity.x": "1.5",
            "dis.entity_linear_velocity.y": "-2.25",
            "dis.entity_linear_velocity.z": "3.125",
            "dis.entity_location.x": "6378137.5",
            "dis.entity_location.y": "-1234.25",
            "dis.entity_location.z": "10.125",
            "dis.entity_orientation.psi": "0.5",
            "dis.entity_orientation.theta": "-0.25",
            "dis.entity_orientation.phi": "3",
            "dis.appearance": "0x00123456",
            "dis.variable_parameter_type": "1,0",
        },
    ),
]


def tshark_fields(capture: Path, fields: list[str]) -> list[str]:
    args = [TSHARK, "-r", str(capture), "-T", "fields", "-E", "separator=|"]
    for name in fields:
        args += ["-e", name]
    done = subprocess.run(args, capture_output=True, text=True, timeout=60, check=True)
    (line,) = done.stdout.splitlines()
    return line.split("|")


@pytest.mark.parametrize(("pdu", "expected"), CASES, ids=lambda v: type(v).__name__)
def test_wireshark_reads_every_field(pdu: Any, expected: dict[str, str], tmp_path: Path) -> None:
    capture = tmp_path / "one.pcap"
    capture.write_bytes(write_pcap([(1.0, pdu.encode())]))
    expected = {"dis.proto_ver": "7", "dis.pdu_length": str(pdu.header.length), **expected}
    values = tshark_fields(capture, list(expected))
    assert dict(zip(expected, values, strict=True)) == expected
    expert = subprocess.run(
        [TSHARK, "-r", str(capture), "-z", "expert,error", "-q"],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    assert "Malformed" not in expert.stdout, expert.stdout
