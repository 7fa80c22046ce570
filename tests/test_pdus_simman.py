"""Byte-exact tests of Action Request/Response, Data Query, Event Report, Comment (§7.5.7–
§7.5.13) and Entity State Update (§7.2.5).

The expected bytes are packed here with ``struct`` from the standard's field order, never
from the codec's own layout tables, so a wrong field order or width in
``protocol/pdus_simman.py`` or ``protocol/pdus_entity_update.py`` fails.
"""

from __future__ import annotations

import json
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from dve.protocol import errors
from dve.protocol.codec import decode, decode_datagram, encode
from dve.protocol.header import PduHeader, PduType, ProtocolFamily
from dve.protocol.jsonio import pdu_from_json, pdu_to_json
from dve.protocol.pdus import STANDARD_PDUS
from dve.protocol.pdus_entity_update import EntityStateUpdatePdu
from dve.protocol.pdus_simman import (
    ActionRequestPdu,
    ActionResponsePdu,
    CommentPdu,
    DataQueryPdu,
    EventReportPdu,
)
from dve.protocol.pdutool import META_KEYS
from dve.protocol.records import (
    EntityId,
    EulerAngles,
    FixedDatum,
    VariableDatum,
    VariableParameter,
    Vector3Double,
    Vector3Float,
)

import pdu_strategies as ps

SETTINGS = ps.hypothesis_settings(max_examples=40)
OURS = (
    ActionRequestPdu,
    ActionResponsePdu,
    DataQueryPdu,
    EventReportPdu,
    CommentPdu,
    EntityStateUpdatePdu,
)
KWARGS = ps.pdu_kwargs()

HEADER = PduHeader(exercise_id=0x2A, timestamp=0x01020304, pdu_status=0x5C)
ORIGIN, RECEIVER = EntityId(0x1112, 0x1314, 0x1516), EntityId(0x2122, 0x2324, 0x2526)
IDS = {"header": HEADER, "originating_id": ORIGIN, "receiving_id": RECEIVER}
FIXED = (FixedDatum(0xF1F2F3F4, 0xA1A2A3A4), FixedDatum(7, 8))
#: 5 bytes (3 of padding to 64 bits), then 12 bits in 2 bytes (6 of padding).
VARIABLE = (VariableDatum(31, b"hello"), VariableDatum(0xB1B2B3B4, b"\xab\xc0", 12))
DATUMS = {"fixed_datums": FIXED, "variable_datums": VARIABLE}


def header_bytes(pdu_type: int, family: int, length: int) -> bytes:
    """The 12-byte header (§6.2.66) of a PDU sent with :data:`HEADER`."""
    return struct.pack(">BBBBIHBB", 7, 0x2A, pdu_type, family, 0x01020304, length, 0x5C, 0)


def ids_bytes() -> bytes:
    return struct.pack(">6H", *ORIGIN, *RECEIVER)


def datum_records_bytes() -> bytes:
    """The Fixed then Variable Datum records of :data:`DATUMS` (§6.2.37, §6.2.93)."""
    fixed = b"".join(struct.pack(">II", *d) for d in FIXED)
    variable = struct.pack(">II", 31, 40) + b"hello" + bytes(3)
    variable += struct.pack(">II", 0xB1B2B3B4, 12) + b"\xab\xc0" + bytes(6)
    return fixed + variable


def simman_bytes(pdu_type: int, middle: bytes, counts: tuple[int, int], body: bytes) -> bytes:
    """A Simulation Management PDU: header, the two ids, its own fields, counts, records."""
    size = 12 + 12 + len(middle) + 8 + len(body)
    return (
        header_bytes(pdu_type, 5, size) + ids_bytes() + middle + struct.pack(">II", *counts) + body
    )


def esu_bytes(vps: tuple[VariableParameter, ...]) -> bytes:
    """Entity State Update (§7.2.5) with the values of :func:`varied_esu`."""
    size = 72 + 16 * len(vps)
    return (
        header_bytes(67, 1, size)
        + struct.pack(">3HBB", 0x0102, 0x0304, 0x0506, 0, len(vps))
        + struct.pack(">3f", 1.5, -2.25, 3.125)
        + struct.pack(">3d", 6378137.123456789, -1.0e12, 0.000123456789)
        + struct.pack(">3f", 0.5, -0.25, 3.0)
        + struct.pack(">I", 0xC1C2C3C4)
        + b"".join(struct.pack(">B15s", vp.record_type, vp.data) for vp in vps)
    )


def varied_esu(vps: tuple[VariableParameter, ...]) -> EntityStateUpdatePdu:
    return EntityStateUpdatePdu(
        header=HEADER,
        entity_id=EntityId(0x0102, 0x0304, 0x0506),
        linear_velocity=Vector3Float(1.5, -2.25, 3.125),
        location=Vector3Double(6378137.123456789, -1.0e12, 0.000123456789),
        orientation=EulerAngles(0.5, -0.25, 3.0),
        appearance=0xC1C2C3C4,
        variable_parameters=vps,
    )


#: Each PDU with distinct values, and its bytes as the standard lays them out.
CASES: list[tuple[Any, bytes]] = [
    (
        ActionRequestPdu(**IDS, request_id=0x31323334, action_id=0x41424344, **DATUMS),
        simman_bytes(16, struct.pack(">II", 0x31323334, 0x41424344), (2, 2), datum_records_bytes()),
    ),
    (
        ActionResponsePdu(**IDS, request_id=0x31323334, request_status=3, **DATUMS),
        simman_bytes(17, struct.pack(">II", 0x31323334, 3), (2, 2), datum_records_bytes()),
    ),
    (
        DataQueryPdu(
            **IDS,
            request_id=0x31323334,
            time_interval=0x51525354,
            fixed_datum_ids=(0xD1D2D3D4, 5, 6),
            variable_datum_ids=(0xE1E2E3E4,),
        ),
        simman_bytes(
            18,
            struct.pack(">II", 0x31323334, 0x51525354),
            (3, 1),
            struct.pack(">4I", 0xD1D2D3D4, 5, 6, 0xE1E2E3E4),
        ),
    ),
    (
        EventReportPdu(**IDS, event_type=0x61626364, **DATUMS),
        simman_bytes(21, struct.pack(">II", 0x61626364, 0), (2, 2), datum_records_bytes()),
    ),
    (
        CommentPdu(**IDS, **DATUMS),
        simman_bytes(22, b"", (2, 2), datum_records_bytes()),
    ),
    (
        CommentPdu(**IDS, variable_datums=VARIABLE[:1]),
        simman_bytes(22, b"", (0, 1), struct.pack(">II", 31, 40) + b"hello" + bytes(3)),
    ),
    (varied_esu(()), esu_bytes(())),
    (
        varied_esu((VariableParameter(1, bytes(range(15))), VariableParameter(0xFE, b"z" * 15))),
        esu_bytes((VariableParameter(1, bytes(range(15))), VariableParameter(0xFE, b"z" * 15))),
    ),
]


CASE_IDS = [f"{type(pdu).__name__}-{len(data)}" for pdu, data in CASES]


def test_registered_with_their_types_and_families() -> None:
    expected = {
        ActionRequestPdu: (16, ProtocolFamily.SIMULATION_MANAGEMENT),
        ActionResponsePdu: (17, ProtocolFamily.SIMULATION_MANAGEMENT),
        DataQueryPdu: (18, ProtocolFamily.SIMULATION_MANAGEMENT),
        EventReportPdu: (21, ProtocolFamily.SIMULATION_MANAGEMENT),
        CommentPdu: (22, ProtocolFamily.SIMULATION_MANAGEMENT),
        EntityStateUpdatePdu: (67, ProtocolFamily.ENTITY_INFORMATION),
    }
    for cls, (pdu_type, family) in expected.items():
        assert STANDARD_PDUS[pdu_type] is cls
        assert PduType(pdu_type).value == cls.PDU_TYPE
        assert family == cls.FAMILY


@pytest.mark.parametrize(
    ("cls", "size"),
    [
        (ActionRequestPdu, 40),
        (ActionResponsePdu, 40),
        (DataQueryPdu, 40),
        (EventReportPdu, 40),
        (CommentPdu, 32),
        (EntityStateUpdatePdu, 72),
    ],
    ids=lambda v: v.__name__ if isinstance(v, type) else str(v),
)
def test_size_without_variable_parts(cls: type, size: int) -> None:
    data = encode(cls())
    assert len(data) == size == struct.unpack_from(">H", data, 8)[0]
    assert data[2] == cls.PDU_TYPE


@pytest.mark.parametrize(("pdu", "expected"), CASES, ids=CASE_IDS)
def test_encodes_the_standard_layout_byte_for_byte(pdu: Any, expected: bytes) -> None:
    assert encode(pdu) == expected


@pytest.mark.parametrize(("pdu", "data"), CASES, ids=CASE_IDS)
def test_decodes_the_standard_layout_field_by_field(pdu: Any, data: bytes) -> None:
    back = decode(data)
    assert type(back) is type(pdu)
    assert back == pdu
    assert back.fields() == pdu.fields()
    assert decode_datagram(data) == [pdu]


def test_field_values_have_the_standards_names() -> None:
    query = decode(CASES[2][1])
    assert (query.request_id, query.time_interval) == (0x31323334, 0x51525354)
    assert (query.number_of_fixed_datum_ids, query.number_of_variable_datum_ids) == (3, 1)
    assert query.fixed_datum_ids == (0xD1D2D3D4, 5, 6)
    assert query.variable_datum_ids == (0xE1E2E3E4,)
    request = decode(CASES[0][1])
    assert (request.originating_id, request.receiving_id) == (ORIGIN, RECEIVER)
    assert (request.request_id, request.action_id) == (0x31323334, 0x41424344)
    assert (request.number_of_fixed_datums, request.number_of_variable_datums) == (2, 2)
    assert request.fixed_datums == FIXED
    assert request.variable_datums == (VariableDatum(31, b"hello", 40), VARIABLE[1])
    assert decode(CASES[1][1]).request_status == 3
    assert decode(CASES[3][1]).event_type == 0x61626364
    esu = decode(CASES[7][1])
    assert esu.entity_id == EntityId(0x0102, 0x0304, 0x0506)
    assert esu.number_of_variable_parameters == 2
    assert esu.location.x == 6378137.123456789
    assert esu.appearance == 0xC1C2C3C4
    assert esu.variable_parameters[1] == VariableParameter(0xFE, b"z" * 15)


def test_data_query_id_list_past_the_pdu_is_truncated() -> None:
    data = bytearray(CASES[2][1])
    struct.pack_into(">I", data, 32, 4)  # four fixed ids claimed, three present + one variable
    with pytest.raises(errors.TruncatedPdu):
        decode(bytes(data))


def test_data_query_bytes_after_its_ids_are_refused() -> None:
    data = bytearray(CASES[2][1] + bytes(4))
    struct.pack_into(">H", data, 8, len(data))
    with pytest.raises(errors.LengthMismatch):
        decode(bytes(data))


def test_esu_with_more_parameters_than_bytes_is_truncated() -> None:
    data = bytearray(CASES[7][1])
    data[19] = 3
    with pytest.raises(errors.TruncatedPdu):
        decode(bytes(data))


@pytest.mark.parametrize("bad", [2**32, -1, "7", 1.5])
def test_datum_id_outside_32_bits_is_an_encode_error(bad: Any) -> None:
    with pytest.raises(errors.EncodeError):
        DataQueryPdu(fixed_datum_ids=[1, bad])
    with pytest.raises(errors.EncodeError):
        ActionRequestPdu(action_id=bad)


def test_event_report_padding_is_zero_whatever_was_received() -> None:
    data = bytearray(CASES[3][1])
    data[28:32] = b"\xff\xff\xff\xff"  # the padding after Event Type
    back = decode(bytes(data))
    assert back == CASES[3][0]
    assert encode(back) == CASES[3][1]


# --- JSON (dve pdu encode/decode --json) ----------------------------------------------------

our_cases = st.sampled_from(OURS).flatmap(lambda cls: st.tuples(st.just(cls), KWARGS[cls]))


@given(our_cases)
@SETTINGS
def test_json_round_trip(case: tuple[type, dict[str, Any]]) -> None:
    cls, kwargs = case
    pdu = cls(**kwargs)
    plain = json.loads(json.dumps(pdu_to_json(pdu)))
    back = pdu_from_json(plain)
    assert back == pdu
    assert encode(back) == encode(pdu)


def test_json_names_the_standard_fields() -> None:
    plain = pdu_to_json(CASES[2][0])
    assert plain["pdu"] == "DataQuery"
    assert plain["fixed_datum_ids"] == [0xD1D2D3D4, 5, 6]
    assert plain["number_of_variable_datum_ids"] == 1
    plain = pdu_to_json(CASES[0][0])
    assert plain["pdu"] == "ActionRequest"
    assert plain["variable_datums"][0] == {"datum_id": 31, "value": "68656c6c6f", "length_bits": 40}


def test_cli_encodes_and_decodes_every_one(tmp_path: Path) -> None:
    spec = [pdu_to_json(pdu) for pdu, _ in CASES]
    spec_file = tmp_path / "spec.json"
    spec_file.write_text(json.dumps(spec))
    raw = tmp_path / "out.raw"
    run = [sys.executable, "-m", "dve", "pdu"]
    done = subprocess.run(
        [*run, "encode", "--json", str(spec_file), "-o", str(raw)], capture_output=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    assert raw.read_bytes() == b"".join(data for _, data in CASES)
    done = subprocess.run([*run, "decode", "--json", str(raw)], capture_output=True, timeout=60)
    assert done.returncode == 0, done.stderr
    lines = [json.loads(line) for line in done.stdout.splitlines()]
    pdus = [line for line in lines if "pdu" in line]
    decoded = [
        pdu_from_json({k: v for k, v in line.items() if k not in META_KEYS}) for line in pdus
    ]
    assert decoded == [pdu for pdu, _ in CASES]
    summary = lines[-1]["summary"]
    assert summary["rejected"] == {}
    assert sum(summary["pdus"].values()) == len(CASES)
