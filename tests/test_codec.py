"""Byte-exact tests of the scalar DIS 7 codec (dve.protocol.codec and the standard PDUs).

Offsets and sizes are taken from IEEE 1278.1-2012 as summarised in the shared reference
(/work/shared/README.md, reference/dis7) and checked with ``struct`` against the encoded
bytes, never against the codec's own layout tables.
"""

from __future__ import annotations

import copy
import math
import pickle
import struct
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dve.protocol import emission_records, errors, pdus_emission, pdus_radio, pdus_warfare
from dve.protocol.codec import decode, decode_datagram, encode, pdu_class
from dve.protocol.header import (
    HEADER_SIZE,
    MAX_PDU_SIZE,
    TIMESTAMP_UNIT_S,
    PduHeader,
    PduType,
    ProtocolFamily,
    dis_timestamp,
    parse_header,
    timestamp_seconds,
)
from dve.protocol.lenient import Leniency, read_datagram
from dve.protocol.pdus import (
    STANDARD_PDUS,
    AcknowledgePdu,
    CollisionPdu,
    CreateEntityPdu,
    DataPdu,
    EntityStatePdu,
    RemoveEntityPdu,
    SetDataPdu,
    SignalPdu,
    StartResumePdu,
    StopFreezePdu,
    TransferOwnershipPdu,
)
from dve.protocol.records import (
    ClockTime,
    DeadReckoningParameters,
    EntityId,
    EntityMarking,
    EntityType,
    EulerAngles,
    EventId,
    FixedDatum,
    RecordSet,
    VariableDatum,
    VariableParameter,
    VariableRecord,
    Vector3Double,
    Vector3Float,
)

import pdu_strategies as ps

#: The modules of the Warfare, Distributed Emission and Radio PDUs and their records.
_FAMILY_MODULES = (emission_records, pdus_emission, pdus_radio, pdus_warfare)

SETTINGS = ps.hypothesis_settings(max_examples=60)

#: Keyword-argument strategies for every standard PDU class.
PDU_KWARGS = ps.pdu_kwargs()

pdu_cases = st.sampled_from(sorted(PDU_KWARGS, key=lambda c: c.PDU_TYPE)).flatmap(
    lambda cls: st.tuples(st.just(cls), PDU_KWARGS[cls])
)


def test_strategies_cover_every_standard_pdu() -> None:
    assert set(PDU_KWARGS) == set(STANDARD_PDUS.values())


def _pad(size: int, unit: int) -> int:
    return -size % unit


def _varied_espdu(**overrides: Any) -> EntityStatePdu:
    """An ESPDU whose every field has a distinct, recognisable value."""
    kwargs: dict[str, Any] = {
        "header": PduHeader(exercise_id=0x2A, timestamp=0x01020304, pdu_status=0x5C),
        "entity_id": EntityId(0x1112, 0x1314, 0x1516),
        "force_id": 0x17,
        "entity_type": EntityType(0x21, 0x22, 0x2324, 0x25, 0x26, 0x27, 0x28),
        "alternative_entity_type": EntityType(0x31, 0x32, 0x3334, 0x35, 0x36, 0x37, 0x38),
        "linear_velocity": Vector3Float(1.5, -2.25, 3.125),
        "location": Vector3Double(6378137.123456789, -1.0e12, 0.000123456789),
        "orientation": EulerAngles(0.5, -0.25, 3.0),
        "appearance": 0xA1A2A3A4,
        "dead_reckoning": DeadReckoningParameters(
            4,
            bytes(range(0x40, 0x4F)),
            Vector3Float(-9.75, 0.5, 7.0),
            Vector3Float(0.125, -0.0625, 2.5),
        ),
        "marking": EntityMarking(1, "dve-01"),
        "capabilities": 0xC1C2C3C4,
    }
    kwargs.update(overrides)
    return EntityStatePdu(**kwargs)


# --- sizes --------------------------------------------------------------------------------

FIXED_SIZES = {
    EntityStatePdu: 144,
    CollisionPdu: 60,
    CreateEntityPdu: 28,
    RemoveEntityPdu: 28,
    StartResumePdu: 44,
    StopFreezePdu: 40,
    AcknowledgePdu: 32,
    SetDataPdu: 40,
    DataPdu: 40,
    SignalPdu: 32,
    TransferOwnershipPdu: 40,
}


@pytest.mark.parametrize("cls", list(FIXED_SIZES), ids=lambda c: c.__name__)
def test_size_without_variable_parts(cls: type) -> None:
    data = encode(cls())
    assert len(data) == FIXED_SIZES[cls]
    assert struct.unpack_from(">H", data, 8)[0] == FIXED_SIZES[cls]
    assert cls.fixed_struct.size == FIXED_SIZES[cls]


@pytest.mark.parametrize("count", [0, 1, 2, 7, 100])
def test_espdu_size_grows_16_per_variable_parameter(count: int) -> None:
    vps = [VariableParameter(i % 256, bytes([i % 256]) * 15) for i in range(count)]
    data = encode(EntityStatePdu(variable_parameters=vps))
    assert len(data) == 144 + 16 * count
    assert data[19] == count
    assert struct.unpack_from(">H", data, 8)[0] == len(data)
    for i, vp in enumerate(vps):
        assert data[144 + 16 * i] == vp.record_type
        assert data[145 + 16 * i : 160 + 16 * i] == vp.data


@pytest.mark.parametrize("bits", [0, 1, 7, 8, 9, 31, 32, 33, 63, 64, 65, 100, 8 * 37])
def test_signal_size_pads_data_to_32_bits(bits: int) -> None:
    nbytes = (bits + 7) // 8
    value = bytes((0xA5 + i) % 256 for i in range(nbytes))
    data = encode(SignalPdu(data=value, data_length=bits))
    assert len(data) == 32 + nbytes + _pad(nbytes, 4)
    assert len(data) % 4 == 0
    assert struct.unpack_from(">H", data, 28)[0] == bits
    assert data[32 : 32 + nbytes] == value
    assert data[32 + nbytes :] == bytes(_pad(nbytes, 4))


def test_signal_default_bit_length_is_all_bytes() -> None:
    pdu = SignalPdu(data=b"hello")
    assert pdu.data_length == 40
    assert len(encode(pdu)) == 32 + 8


@given(st.lists(ps.record_sets(), max_size=5))
@SETTINGS
def test_transfer_ownership_size_with_record_sets(sets: list[RecordSet]) -> None:
    data = encode(TransferOwnershipPdu(record_sets=sets))
    expected = 40 + sum(16 + len(rs.values) + _pad(len(rs.values), 8) for rs in sets)
    assert len(data) == expected
    assert struct.unpack_from(">I", data, 36)[0] == len(sets)
    offset = 40
    for rs in sets:
        rid, serial, pad, length, count = struct.unpack_from(">IIIHH", data, offset)
        assert (rid, serial, pad, length, count) == (
            rs.record_id,
            rs.serial_number,
            0,
            rs.record_length,
            rs.record_count,
        )
        size = len(rs.values)
        assert data[offset + 16 : offset + 16 + size] == rs.values
        assert data[offset + 16 + size : offset + 16 + size + _pad(size, 8)] == bytes(_pad(size, 8))
        offset += 16 + size + _pad(size, 8)
    assert offset == len(data)


@pytest.mark.parametrize("cls", [SetDataPdu, DataPdu], ids=lambda c: c.__name__)
def test_datum_pdu_layout_and_64_bit_padding(cls: type) -> None:
    fixed = [FixedDatum(0x01010101, 0x02020202), FixedDatum(7, 0xFFFFFFFF)]
    variable = [
        VariableDatum(0xAAAA0001, b"\x81\x82", 13),  # 13 bits: 2 bytes, padded to 8
        VariableDatum(0xAAAA0002, b"12345678", 64),  # exactly 64 bits, no padding
        VariableDatum(0xAAAA0003, b"123456789", 72),  # 9 bytes, padded to 16
        VariableDatum(0xAAAA0004, b"", 0),
    ]
    data = encode(cls(request_id=0x0BADF00D, fixed_datums=fixed, variable_datums=variable))
    assert struct.unpack_from(">IIII", data, 24) == (0x0BADF00D, 0, 2, 4)
    assert struct.unpack_from(">IIII", data, 40) == (0x01010101, 0x02020202, 7, 0xFFFFFFFF)
    offset = 56
    for datum in variable:
        datum_id, bits = struct.unpack_from(">II", data, offset)
        assert (datum_id, bits) == (datum.datum_id, datum.length_bits)
        size = len(datum.value)
        assert data[offset + 8 : offset + 8 + size] == datum.value
        assert data[offset + 8 + size : offset + 8 + size + _pad(size, 8)] == bytes(_pad(size, 8))
        offset += 8 + size + _pad(size, 8)
    assert offset == len(data) == 40 + 16 + (8 + 8) + (8 + 8) + (8 + 16) + 8


# --- byte offsets ---------------------------------------------------------------------------


def test_espdu_field_offsets() -> None:
    pdu = _varied_espdu()
    data = encode(pdu)
    assert len(data) == 144
    assert struct.unpack_from(">3H", data, 12) == (0x1112, 0x1314, 0x1516)
    assert data[18] == 0x17
    assert data[19] == 0
    assert struct.unpack_from(">BBHBBBB", data, 20) == (0x21, 0x22, 0x2324, 0x25, 0x26, 0x27, 0x28)
    assert struct.unpack_from(">BBHBBBB", data, 28) == (0x31, 0x32, 0x3334, 0x35, 0x36, 0x37, 0x38)
    assert struct.unpack_from(">3f", data, 36) == (1.5, -2.25, 3.125)
    assert struct.unpack_from(">3d", data, 48) == (6378137.123456789, -1.0e12, 0.000123456789)
    assert struct.unpack_from(">3f", data, 72) == (0.5, -0.25, 3.0)
    assert struct.unpack_from(">I", data, 84) == (0xA1A2A3A4,)
    assert data[88] == 4
    assert data[89:104] == bytes(range(0x40, 0x4F))
    assert struct.unpack_from(">3f", data, 104) == (-9.75, 0.5, 7.0)
    assert struct.unpack_from(">3f", data, 116) == (0.125, -0.0625, 2.5)
    assert data[128] == 1
    assert data[129:140] == b"dve-01\0\0\0\0\0"
    assert struct.unpack_from(">I", data, 140) == (0xC1C2C3C4,)


def test_espdu_marking_full_length_and_latin1() -> None:
    data = encode(_varied_espdu(marking=EntityMarking(2, "ÄÖÜäöüßéèêë")))
    assert data[128] == 2
    assert data[129:140] == "ÄÖÜäöüßéèêë".encode("latin-1")
    assert decode(data).marking == EntityMarking(2, "ÄÖÜäöüßéèêë")


def test_espdu_decoded_attributes_from_handmade_bytes() -> None:
    """Bytes written with struct at the standard's offsets decode to those values."""
    data = bytearray(144)
    struct.pack_into(">BBBBIHBB", data, 0, 7, 3, 1, 1, 0x00000011, 144, 0, 0)
    struct.pack_into(">3HBB", data, 12, 9, 8, 7, 2, 0)
    struct.pack_into(">BBHBBBB", data, 20, 1, 2, 225, 1, 3, 4, 5)
    struct.pack_into(">3f", data, 36, 1.0, 2.0, 3.0)
    struct.pack_into(">3d", data, 48, -1.5, 2.5, 1e300)
    struct.pack_into(">3f", data, 72, 0.25, 0.5, 0.75)
    struct.pack_into(">I", data, 84, 0xDEADBEEF)
    data[88] = 5
    struct.pack_into(">3f", data, 104, 9.0, 8.0, 7.0)
    struct.pack_into(">3f", data, 116, -1.0, -2.0, -3.0)
    data[128] = 1
    data[129:133] = b"TANK"
    struct.pack_into(">I", data, 140, 0x12345678)
    pdu = decode(bytes(data))
    assert isinstance(pdu, EntityStatePdu)
    assert pdu.header == PduHeader(7, 3, 1, 1, 0x11, 144, 0, 0)
    assert pdu.entity_id == EntityId(9, 8, 7)
    assert pdu.force_id == 2
    assert pdu.entity_type == EntityType(1, 2, 225, 1, 3, 4, 5)
    assert pdu.linear_velocity == Vector3Float(1.0, 2.0, 3.0)
    assert pdu.location == Vector3Double(-1.5, 2.5, 1e300)
    assert pdu.orientation == EulerAngles(0.25, 0.5, 0.75)
    assert pdu.appearance == 0xDEADBEEF
    assert pdu.dead_reckoning.algorithm == 5
    assert pdu.dead_reckoning.other_parameters == bytes(15)
    assert pdu.dead_reckoning.linear_acceleration == Vector3Float(9.0, 8.0, 7.0)
    assert pdu.dead_reckoning.angular_velocity == Vector3Float(-1.0, -2.0, -3.0)
    assert pdu.marking == EntityMarking(1, "TANK")
    assert pdu.capabilities == 0x12345678
    assert pdu.variable_parameters == ()
    assert encode(pdu) == bytes(data)


def test_collision_offsets() -> None:
    pdu = CollisionPdu(
        issuing_entity_id=EntityId(1, 2, 3),
        colliding_entity_id=EntityId(4, 5, 6),
        event_id=EventId(7, 8, 9),
        collision_type=0x33,
        velocity=Vector3Float(1.0, 2.0, 3.0),
        mass=1500.5,
        location=Vector3Float(-1.0, -2.0, -3.0),
    )
    data = encode(pdu)
    assert data[2:4] == bytes([4, 1])
    assert struct.unpack_from(">9H", data, 12) == (1, 2, 3, 4, 5, 6, 7, 8, 9)
    assert data[30] == 0x33 and data[31] == 0
    assert struct.unpack_from(">3ff3f", data, 32) == (1.0, 2.0, 3.0, 1500.5, -1.0, -2.0, -3.0)


def test_simulation_management_offsets() -> None:
    ids = {"originating_id": EntityId(1, 2, 3), "receiving_id": EntityId(4, 5, 6)}
    for cls, ptype in [(CreateEntityPdu, 11), (RemoveEntityPdu, 12)]:
        data = encode(cls(**ids, request_id=0x0A0B0C0D))
        assert data[2:4] == bytes([ptype, 5])
        assert struct.unpack_from(">6HI", data, 12) == (1, 2, 3, 4, 5, 6, 0x0A0B0C0D)
    data = encode(
        StartResumePdu(
            **ids,
            real_world_time=ClockTime(-5, 0x11223344),
            simulation_time=ClockTime(17, 0x55667788),
            request_id=99,
        )
    )
    assert data[2:4] == bytes([13, 5])
    assert struct.unpack_from(">iIiII", data, 24) == (-5, 0x11223344, 17, 0x55667788, 99)
    data = encode(
        StopFreezePdu(
            **ids, real_world_time=ClockTime(3, 4), reason=2, frozen_behavior=1, request_id=77
        )
    )
    assert data[2:4] == bytes([14, 5])
    assert struct.unpack_from(">iIBBHI", data, 24) == (3, 4, 2, 1, 0, 77)
    data = encode(AcknowledgePdu(**ids, acknowledge_flag=3, response_flag=1, request_id=42))
    assert data[2:4] == bytes([15, 5])
    assert struct.unpack_from(">HHI", data, 24) == (3, 1, 42)


def test_signal_offsets() -> None:
    data = encode(
        SignalPdu(
            entity_id=EntityId(1, 2, 3),
            radio_number=4,
            encoding_scheme=0x4000,
            tdl_type=6,
            sample_rate=8000,
            samples=1,
            data=b"hi!",
        )
    )
    assert data[2:4] == bytes([26, 4])
    assert struct.unpack_from(">3HHHHIHH", data, 12) == (1, 2, 3, 4, 0x4000, 6, 8000, 24, 1)
    assert data[32:] == b"hi!\0"


def test_transfer_ownership_offsets() -> None:
    data = encode(
        TransferOwnershipPdu(
            originating_id=EntityId(1, 2, 3),
            receiving_id=EntityId(4, 5, 6),
            request_id=0x01020304,
            required_reliability_service=1,
            transfer_type=2,
            transfer_entity_id=EntityId(7, 8, 9),
        )
    )
    assert data[2:4] == bytes([35, 7])
    assert struct.unpack_from(">6HIBB3HI", data, 12) == (
        1,
        2,
        3,
        4,
        5,
        6,
        0x01020304,
        1,
        2,
        7,
        8,
        9,
        0,
    )


# --- header ---------------------------------------------------------------------------------


@given(ps.headers, st.sampled_from(sorted(FIXED_SIZES, key=lambda c: c.PDU_TYPE)))
@SETTINGS
def test_header_fields_big_endian(header: PduHeader, cls: type) -> None:
    data = encode(cls(header=header))
    assert data[0] == header.protocol_version
    assert data[1] == header.exercise_id
    assert data[2] == cls.PDU_TYPE
    assert data[3] == cls.FAMILY
    assert data[4:8] == header.timestamp.to_bytes(4, "big")
    assert data[8:10] == len(data).to_bytes(2, "big")
    assert data[10] == header.pdu_status
    assert data[11] == header.padding
    assert decode(data).header == header._replace(
        pdu_type=cls.PDU_TYPE, protocol_family=cls.FAMILY, length=len(data)
    )


def test_header_type_family_and_length_are_filled_by_the_codec() -> None:
    pdu = EntityStatePdu(header=PduHeader(pdu_type=99, protocol_family=42, length=3))
    assert pdu.header.pdu_type == PduType.ENTITY_STATE == 1
    assert pdu.header.protocol_family == ProtocolFamily.ENTITY_INFORMATION == 1
    assert pdu.header.length == 144
    assert TransferOwnershipPdu().header.protocol_family == 7
    assert SignalPdu().header.protocol_family == 4


def test_timestamp_byte_order_explicit() -> None:
    data = encode(EntityStatePdu(header=PduHeader(timestamp=0x80000001)))
    assert data[4:8] == b"\x80\x00\x00\x01"
    assert data[8:10] == b"\x00\x90"  # 144


def test_parse_header_agrees_with_decode() -> None:
    data = encode(_varied_espdu())
    assert parse_header(data) == decode(data).header
    with pytest.raises(errors.TruncatedPdu):
        parse_header(data[:11])
    with pytest.raises(errors.TruncatedPdu):
        parse_header(data[:100])
    with pytest.raises(errors.LengthMismatch):
        parse_header(data + b"\0")
    with pytest.raises(errors.BadVersion):
        parse_header(b"\x03" + data[1:])


# --- timestamps -------------------------------------------------------------------------------


def test_timestamp_unit() -> None:
    assert TIMESTAMP_UNIT_S == 3600 / 2**31
    assert dis_timestamp(0.0) == 1
    assert dis_timestamp(0.0, absolute=False) == 0
    assert dis_timestamp(TIMESTAMP_UNIT_S) == 0b11
    assert dis_timestamp(1800.0) == (2**30 << 1) | 1
    assert dis_timestamp(3600.0 - TIMESTAMP_UNIT_S, absolute=False) == (2**31 - 1) << 1
    assert dis_timestamp(3600.0) == 1  # wraps at the hour
    assert timestamp_seconds(0xFFFFFFFF) == ((2**31 - 1) * TIMESTAMP_UNIT_S, True)
    assert timestamp_seconds(2) == (TIMESTAMP_UNIT_S, False)


@given(st.floats(0.0, 3600.0, exclude_max=True), st.booleans())
@settings(max_examples=300, deadline=None)
def test_timestamp_seconds_round_trip(seconds: float, absolute: bool) -> None:
    stamp = dis_timestamp(seconds, absolute)
    assert 0 <= stamp <= 0xFFFFFFFF
    assert stamp & 1 == int(absolute)
    back, flag = timestamp_seconds(stamp)
    assert flag is absolute
    assert back <= seconds < back + TIMESTAMP_UNIT_S * (1 + 1e-9)


@given(ps.u32)
@settings(max_examples=300, deadline=None)
def test_timestamp_units_round_trip(stamp: int) -> None:
    seconds, absolute = timestamp_seconds(stamp)
    assert 0.0 <= seconds < 3600.0
    assert dis_timestamp(seconds, absolute) == stamp


@given(st.floats(-1e9, 1e9, allow_nan=False), st.booleans())
@settings(max_examples=200, deadline=None)
def test_timestamp_is_time_past_the_hour(seconds: float, absolute: bool) -> None:
    assert dis_timestamp(seconds, absolute) == dis_timestamp(seconds % 3600.0, absolute)


# --- round trips ----------------------------------------------------------------------------


def _expected_value(cls: type, name: str, value: Any) -> Any:
    """What the attribute ``name`` reads back as, for a constructor argument ``value``."""
    if name == "variable_datums":
        return tuple(VariableDatum(d.datum_id, d.value, d.length_bits) for d in value)
    if name == "header":
        return None  # checked separately
    return value


@given(pdu_cases)
@SETTINGS
def test_round_trip_every_pdu_type(case: tuple[type, dict[str, Any]]) -> None:
    cls, kwargs = case
    pdu = cls(**kwargs)
    data = encode(pdu)
    assert len(data) == pdu.header.length == struct.unpack_from(">H", data, 8)[0]
    assert len(data) <= MAX_PDU_SIZE
    back = decode(data)
    assert type(back) is cls
    assert back == pdu
    assert hash(back) == hash(pdu)
    assert encode(back) == data
    assert decode(memoryview(data)) == pdu
    assert decode(bytearray(data)) == pdu
    assert decode_datagram(data) == [pdu]
    assert back.fields() == pdu.fields()
    assert back.header == kwargs["header"]._replace(
        pdu_type=cls.PDU_TYPE, protocol_family=cls.FAMILY, length=len(data)
    )
    for name, value in kwargs.items():
        expected = _expected_value(cls, name, value)
        if expected is not None:
            assert getattr(back, name) == expected, name
    assert eval(repr(back).replace(cls.__name__ + "(", "dict(", 1), _REPR_NAMES) == back.fields()


_REPR_NAMES = {
    **{
        c.__name__: c
        for c in (
            PduHeader,
            EntityId,
            EventId,
            EntityType,
            Vector3Float,
            Vector3Double,
            EulerAngles,
            DeadReckoningParameters,
            EntityMarking,
            VariableParameter,
            ClockTime,
            FixedDatum,
            VariableDatum,
            RecordSet,
            VariableRecord,
        )
    },
    # the records of the Warfare, Distributed Emission and Radio PDUs
    **{name: getattr(module, name) for module in _FAMILY_MODULES for name in module.__all__},
}


@given(pdu_cases)
@SETTINGS
def test_rebuild_from_fields(case: tuple[type, dict[str, Any]]) -> None:
    cls, kwargs = case
    pdu = cls(**kwargs)
    assert cls(**pdu.fields()) == pdu
    assert encode(cls(**pdu.fields())) == encode(pdu)


@given(pdu_cases)
@SETTINGS
def test_pickle_and_copy_round_trip(case: tuple[type, dict[str, Any]]) -> None:
    cls, kwargs = case
    pdu = cls(**kwargs)
    for protocol in range(pickle.HIGHEST_PROTOCOL + 1):
        back = pickle.loads(pickle.dumps(pdu, protocol=protocol))
        assert type(back) is cls
        assert back == pdu
        assert encode(back) == encode(pdu)
    assert copy.copy(pdu) == pdu
    assert copy.deepcopy(pdu) == pdu


def test_pickle_round_trip_of_decoded_pdu() -> None:
    pdu = decode(encode(_varied_espdu(variable_parameters=[VariableParameter(1, b"x" * 15)])))
    assert pickle.loads(pickle.dumps(pdu)) == pdu


@given(st.tuples(ps.f64, ps.f64, ps.f64).filter(lambda v: all(abs(x) < 3.0e38 for x in v)))
@SETTINGS
def test_f32_field_holds_its_wire_value(velocity: tuple[float, float, float]) -> None:
    """A PDU equals its own decoded bytes for any finite float its f32 fields accept.

    Fails today: the tuple keeps the float64 it was given where the wire has a float32, so
    decode(encode(p)) != p and pickling (which goes through the bytes) changes the PDU.
    """
    pdu = EntityStatePdu(linear_velocity=velocity)
    assert pdu.linear_velocity == struct.unpack(">3f", struct.pack(">3f", *velocity))
    assert decode(encode(pdu)) == pdu
    assert pickle.loads(pickle.dumps(pdu)) == pdu


@given(st.binary(max_size=14))
@SETTINGS
def test_short_raw_field_holds_its_wire_value(other: bytes) -> None:
    """Fails today: a short raw field is kept as given while the wire NUL-pads it."""
    pdu = EntityStatePdu(dead_reckoning=DeadReckoningParameters(other_parameters=other))
    assert pdu.dead_reckoning.other_parameters == other.ljust(15, b"\0")
    assert decode(encode(pdu)) == pdu
    assert pickle.loads(pickle.dumps(pdu)) == pdu


def test_header_only_defaults() -> None:
    pdu = EntityStatePdu()
    assert pdu.header == PduHeader(7, 1, 1, 1, 0, 144, 0, 0)
    assert pdu.dead_reckoning.algorithm == 1
    assert pdu.marking == EntityMarking(1, "")
    assert pdu.number_of_variable_parameters == 0


def test_equality_needs_same_type() -> None:
    create = CreateEntityPdu(request_id=5)
    remove = RemoveEntityPdu(request_id=5)
    assert create != remove
    assert SetDataPdu() != DataPdu()
    assert create == CreateEntityPdu(request_id=5)
    assert create != CreateEntityPdu(request_id=6)


def test_version_6_is_readable() -> None:
    data = encode(EntityStatePdu(header=PduHeader(protocol_version=6)))
    assert decode(data).header.protocol_version == 6


# --- replace ----------------------------------------------------------------------------------


def test_replace_changes_one_field_only() -> None:
    pdu = _varied_espdu()
    moved = pdu.replace(location=Vector3Double(1.0, 2.0, 3.0))
    assert moved.location == Vector3Double(1.0, 2.0, 3.0)
    assert pdu.location == Vector3Double(6378137.123456789, -1.0e12, 0.000123456789)
    data, moved_data = encode(pdu), encode(moved)
    assert moved_data[:48] == data[:48] and moved_data[72:] == data[72:]
    assert struct.unpack_from(">3d", moved_data, 48) == (1.0, 2.0, 3.0)
    assert type(moved) is EntityStatePdu
    assert moved.replace(location=pdu.location) == pdu


def test_replace_recomputes_length_and_counts() -> None:
    pdu = _varied_espdu()
    vps = [VariableParameter(1, b"a" * 15), VariableParameter(2, b"b" * 15)]
    longer = pdu.replace(variable_parameters=vps)
    assert longer.number_of_variable_parameters == 2
    assert longer.header.length == 176
    assert len(encode(longer)) == 176
    assert longer.variable_parameters == tuple(vps)
    assert longer.replace(variable_parameters=()) == pdu
    data = DataPdu(fixed_datums=[FixedDatum(1, 2)])
    more = data.replace(variable_datums=[VariableDatum(3, b"abc")])
    assert (more.number_of_fixed_datums, more.number_of_variable_datums) == (1, 1)
    assert more.header.length == 40 + 8 + 16
    records = TransferOwnershipPdu().replace(record_sets=[RecordSet(1, 2, 8, 3, b"xyz")])
    assert records.number_of_record_sets == 1 and records.header.length == 40 + 24


def test_replace_header_keeps_type_and_length() -> None:
    pdu = _varied_espdu()
    other = pdu.replace(header=PduHeader(exercise_id=9, timestamp=12345))
    assert other.header == PduHeader(7, 9, 1, 1, 12345, 144, 0, 0)


def test_replace_rejects_bad_values() -> None:
    with pytest.raises(errors.EncodeError):
        _varied_espdu().replace(force_id=256)
    with pytest.raises(errors.EncodeError):
        _varied_espdu().replace(no_such_field=1)


def test_replace_signal_data_recomputes_bit_length() -> None:
    """Fails today: ``fields()`` carries the old ``data_length``, so new data is refused."""
    pdu = SignalPdu(data=b"abc")
    longer = pdu.replace(data=b"hello world")
    assert longer.data == b"hello world"
    assert longer.data_length == 88
    assert longer.header.length == 32 + 12


def test_replace_signal_data_with_explicit_bit_length() -> None:
    pdu = SignalPdu(data=b"abc")
    odd = pdu.replace(data=b"\xff\x80", data_length=9)
    assert odd.data_length == 9 and odd.data == b"\xff\x80"
    assert decode(encode(odd)) == odd


# --- construction errors --------------------------------------------------------------------

OUT_OF_RANGE: list[tuple[type, dict[str, Any]]] = [
    (EntityStatePdu, {"entity_id": EntityId(65536, 0, 0)}),
    (EntityStatePdu, {"entity_id": EntityId(0, -1, 0)}),
    (EntityStatePdu, {"force_id": 256}),
    (EntityStatePdu, {"force_id": -1}),
    (EntityStatePdu, {"entity_type": EntityType(country=70000)}),
    (EntityStatePdu, {"alternative_entity_type": EntityType(kind=256)}),
    (EntityStatePdu, {"appearance": 2**32}),
    (EntityStatePdu, {"capabilities": -1}),
    (EntityStatePdu, {"dead_reckoning": DeadReckoningParameters(algorithm=300)}),
    (EntityStatePdu, {"marking": EntityMarking(character_set=256)}),
    (EntityStatePdu, {"header": PduHeader(exercise_id=256)}),
    (EntityStatePdu, {"header": PduHeader(timestamp=2**32)}),
    (EntityStatePdu, {"header": PduHeader(pdu_status=-1)}),
    (EntityStatePdu, {"variable_parameters": [VariableParameter(256, bytes(15))]}),
    (EntityStatePdu, {"force_id": 1.5}),
    (EntityStatePdu, {"appearance": "1"}),
    (EntityStatePdu, {"location": ("a", 0.0, 0.0)}),
    (CollisionPdu, {"event_id": EventId(event_number=2**16)}),
    (CollisionPdu, {"collision_type": 256}),
    (CreateEntityPdu, {"request_id": 2**32}),
    (RemoveEntityPdu, {"request_id": -1}),
    (StartResumePdu, {"real_world_time": ClockTime(hour=2**31)}),
    (StartResumePdu, {"simulation_time": ClockTime(time_past_hour=-1)}),
    (StopFreezePdu, {"reason": 256}),
    (AcknowledgePdu, {"response_flag": 65536}),
    (SetDataPdu, {"fixed_datums": [FixedDatum(2**32, 0)]}),
    (DataPdu, {"variable_datums": [VariableDatum(-1, b"x")]}),
    (SignalPdu, {"radio_number": 65536}),
    (SignalPdu, {"sample_rate": 2**32}),
    (TransferOwnershipPdu, {"record_sets": [RecordSet(2**32, 0, 8, 1, b"x")]}),
    (TransferOwnershipPdu, {"record_sets": [RecordSet(0, 0, 2**16, 0, b"")]}),
    (TransferOwnershipPdu, {"transfer_type": 256}),
]


@pytest.mark.parametrize(("cls", "kwargs"), OUT_OF_RANGE, ids=lambda v: repr(v)[:40])
def test_out_of_range_ints_raise_encode_error(cls: type, kwargs: dict[str, Any]) -> None:
    with pytest.raises(errors.EncodeError):
        cls(**kwargs)


NON_FINITE: list[tuple[type, dict[str, Any]]] = [
    (EntityStatePdu, {"location": Vector3Double(math.nan, 0.0, 0.0)}),
    (EntityStatePdu, {"location": Vector3Double(0.0, 0.0, math.inf)}),
    (EntityStatePdu, {"linear_velocity": Vector3Float(0.0, -math.inf, 0.0)}),
    (EntityStatePdu, {"orientation": EulerAngles(phi=math.nan)}),
    (
        EntityStatePdu,
        {"dead_reckoning": DeadReckoningParameters(linear_acceleration=Vector3Float(math.nan))},
    ),
    (
        EntityStatePdu,
        {"dead_reckoning": DeadReckoningParameters(angular_velocity=Vector3Float(z=math.inf))},
    ),
    (CollisionPdu, {"mass": math.nan}),
    (CollisionPdu, {"velocity": Vector3Float(math.inf, 0.0, 0.0)}),
    (CollisionPdu, {"location": Vector3Float(0.0, 0.0, -math.inf)}),
]


@pytest.mark.parametrize(("cls", "kwargs"), NON_FINITE, ids=lambda v: repr(v)[:40])
def test_non_finite_floats_raise_encode_error(cls: type, kwargs: dict[str, Any]) -> None:
    with pytest.raises(errors.EncodeError):
        cls(**kwargs)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"linear_velocity": Vector3Float(1e39, 0.0, 0.0)},
        {"orientation": EulerAngles(theta=-3.5e38)},
        {"dead_reckoning": DeadReckoningParameters(angular_velocity=Vector3Float(y=1e300))},
    ],
    ids=["velocity", "orientation", "angular-velocity"],
)
def test_finite_float_too_large_for_f32_raises_encode_error(kwargs: dict[str, Any]) -> None:
    """Fails today: struct raises OverflowError, which __new__ does not catch."""
    with pytest.raises(errors.EncodeError):
        EntityStatePdu(**kwargs)


def test_finite_doubles_whose_sum_overflows_are_accepted() -> None:
    """The fast finite test sums a run of floats; near 1.8e308 that sum overflows, and the
    exact per-value test must still accept the PDU (both when made and when decoded)."""
    huge = 1.7e308
    pdu = EntityStatePdu(location=Vector3Double(huge, huge, -huge))
    assert decode(encode(pdu)).location == Vector3Double(huge, huge, -huge)


def test_collision_mass_too_large_for_f32_raises_encode_error() -> None:
    with pytest.raises(errors.EncodeError):
        CollisionPdu(mass=1e40)


def test_raw_field_longer_than_its_slot_is_refused() -> None:
    """Fails today: ``struct``'s ``15s`` cuts the value silently (text fields refuse it)."""
    with pytest.raises(errors.EncodeError):
        EntityStatePdu(dead_reckoning=DeadReckoningParameters(other_parameters=b"x" * 16))


def test_variable_parameter_data_longer_than_15_bytes_is_refused() -> None:
    """Fails today: RecordList packs with ``15s`` and cuts the 16th byte silently."""
    with pytest.raises(errors.EncodeError):
        EntityStatePdu(variable_parameters=[VariableParameter(1, b"x" * 16)])


def test_short_variable_parameter_data_is_padded_on_the_wire() -> None:
    pdu = EntityStatePdu(variable_parameters=[VariableParameter(1, b"ab")])
    assert pdu.variable_parameters == (VariableParameter(1, b"ab" + bytes(13)),)
    assert decode(encode(pdu)) == pdu


@pytest.mark.parametrize(
    "marking",
    [
        EntityMarking(1, "ABCDEFGHIJKL"),  # 12 characters
        EntityMarking(1, "ÄÖÜäöüßéèêëx"),  # 12 Latin-1 bytes
        EntityMarking(1, "Ωmega"),  # not Latin-1
        EntityMarking(1, "tank\u20ac"),  # euro sign is not Latin-1
        EntityMarking(1, 12345),  # not text
    ],
    ids=["too-long", "too-long-latin1", "greek", "euro", "int"],
)
def test_bad_marking_raises_encode_error(marking: EntityMarking) -> None:
    with pytest.raises(errors.EncodeError):
        EntityStatePdu(marking=marking)


def test_marking_of_exactly_11_bytes_is_accepted() -> None:
    pdu = EntityStatePdu(marking=EntityMarking(1, "ABCDEFGHIJK"))
    assert encode(pdu)[129:140] == b"ABCDEFGHIJK"


@pytest.mark.parametrize(
    ("cls", "kwargs"),
    [
        (EntityStatePdu, {"no_such_field": 1}),
        (EntityStatePdu, {"entity_id": 5}),
        (EntityStatePdu, {"entity_id": (1, 2, 3, 4)}),
        (
            EntityStatePdu,
            {"variable_parameters": [VariableParameter()], "number_of_variable_parameters": 2},
        ),
        (EntityStatePdu, {"variable_parameters": [(1, 2, 3)]}),
        (DataPdu, {"fixed_datums": [FixedDatum()], "number_of_fixed_datums": 0}),
        (DataPdu, {"variable_datums": [VariableDatum(1, b"ab", 17)]}),
        (DataPdu, {"variable_datums": [VariableDatum(1, b"ab", 8)]}),
        (SignalPdu, {"data": b"abc", "data_length": 25}),
        (SignalPdu, {"data": b"abc", "data_length": 16}),
        (SignalPdu, {"data": bytes(8200)}),
        (TransferOwnershipPdu, {"record_sets": [RecordSet(1, 1, 8, 2, b"x")]}),
    ],
    ids=lambda v: repr(v)[:40],
)
def test_inconsistent_construction_raises_encode_error(cls: type, kwargs: dict[str, Any]) -> None:
    with pytest.raises(errors.EncodeError):
        cls(**kwargs)


def test_most_variable_parameters_an_espdu_counts() -> None:
    data = encode(EntityStatePdu(variable_parameters=[VariableParameter()] * 255))
    assert len(data) == 144 + 16 * 255
    assert decode(data).number_of_variable_parameters == 255
    with pytest.raises(errors.EncodeError):  # the count is one byte
        EntityStatePdu(variable_parameters=[VariableParameter()] * 256)


def test_largest_pdu_is_accepted_and_one_more_byte_is_not() -> None:
    room = MAX_PDU_SIZE - 40 - 8
    data = encode(DataPdu(variable_datums=[VariableDatum(1, bytes(room))]))
    assert len(data) == MAX_PDU_SIZE
    assert decode(data).variable_datums[0].value == bytes(room)
    with pytest.raises(errors.EncodeError):
        DataPdu(variable_datums=[VariableDatum(1, bytes(room + 1))])
    with pytest.raises(errors.EncodeError):
        SignalPdu(data=bytes(MAX_PDU_SIZE - 32 + 1))


def test_encode_error_is_a_protocol_error() -> None:
    assert issubclass(errors.EncodeError, errors.ProtocolError)
    with pytest.raises(errors.ProtocolError):
        EntityStatePdu(force_id=1000)


# --- malformed bytes -------------------------------------------------------------------------


def _with_length(data: bytes, length: int) -> bytes:
    return data[:8] + struct.pack(">H", length) + data[10:]


def _patched(data: bytes, offset: int, value: bytes) -> bytes:
    return data[:offset] + value + data[offset + len(value) :]


ESPDU = encode(_varied_espdu())
ESPDU_VP = encode(_varied_espdu(variable_parameters=[VariableParameter(1, b"v" * 15)] * 2))
DATA = encode(
    DataPdu(fixed_datums=[FixedDatum(1, 2)], variable_datums=[VariableDatum(3, b"abcdef")])
)
SIGNAL = encode(SignalPdu(data=b"hello"))
RECORDS = encode(TransferOwnershipPdu(record_sets=[RecordSet(1, 2, 8, 3, b"xyz")]))

MALFORMED: list[tuple[str, bytes, type[errors.ProtocolError]]] = [
    ("empty", b"", errors.TruncatedPdu),
    ("one byte", b"\x07", errors.TruncatedPdu),
    ("11 bytes", ESPDU[:11], errors.TruncatedPdu),
    ("header only, says 144", ESPDU[:12], errors.TruncatedPdu),
    ("header length > bytes", ESPDU[:-1], errors.TruncatedPdu),
    ("header length > bytes by far", _with_length(ESPDU, 1000), errors.TruncatedPdu),
    ("shorter than layout", _with_length(ESPDU[:100], 100), errors.TruncatedPdu),
    ("header-only ESPDU", _with_length(ESPDU[:12], 12), errors.TruncatedPdu),
    (
        "collision shorter than layout",
        _with_length(encode(CollisionPdu())[:59], 59),
        errors.TruncatedPdu,
    ),
    (
        "VP count past the end",
        _patched(_with_length(ESPDU_VP[:160], 160), 19, b"\x02"),
        errors.TruncatedPdu,
    ),
    ("VP count 255", _patched(ESPDU, 19, b"\xff"), errors.TruncatedPdu),
    ("fixed datum count past end", _patched(DATA, 32, struct.pack(">I", 5)), errors.TruncatedPdu),
    (
        "variable datum bits past end",
        _patched(DATA, 52, struct.pack(">I", 65)),
        errors.TruncatedPdu,
    ),
    (
        "variable datum count past end",
        _patched(DATA, 36, struct.pack(">I", 2)),
        errors.TruncatedPdu,
    ),
    ("signal bits past end", _patched(SIGNAL, 28, struct.pack(">H", 80)), errors.TruncatedPdu),
    ("record set past end", _patched(RECORDS, 52, struct.pack(">H", 64)), errors.TruncatedPdu),
    ("record set count past end", _patched(RECORDS, 36, struct.pack(">I", 2)), errors.TruncatedPdu),
    ("header length < bytes", ESPDU + b"\0" * 4, errors.LengthMismatch),
    ("header length < bytes, one byte", ESPDU + b"\0", errors.LengthMismatch),
    ("extra bytes after fixed ESPDU", _with_length(ESPDU + bytes(16), 160), errors.LengthMismatch),
    (
        "extra bytes after collision",
        _with_length(encode(CollisionPdu()) + bytes(4), 64),
        errors.LengthMismatch,
    ),
    (
        "extra bytes after acknowledge",
        _with_length(encode(AcknowledgePdu()) + bytes(1), 33),
        errors.LengthMismatch,
    ),
    (
        "extra after variable parameters",
        _with_length(ESPDU_VP + bytes(8), 184),
        errors.LengthMismatch,
    ),
    ("VP count below records", _patched(ESPDU_VP, 19, b"\x01"), errors.LengthMismatch),
    ("extra after datums", _with_length(DATA + bytes(8), len(DATA) + 8), errors.LengthMismatch),
    (
        "signal longer than padded",
        _with_length(SIGNAL + bytes(4), len(SIGNAL) + 4),
        errors.LengthMismatch,
    ),
    ("record set count below", _patched(RECORDS, 36, struct.pack(">I", 0)), errors.LengthMismatch),
    ("version 0", _patched(ESPDU, 0, b"\x00"), errors.BadVersion),
    ("version 3", _patched(ESPDU, 0, b"\x03"), errors.BadVersion),
    ("version 8", _patched(ESPDU, 0, b"\x08"), errors.BadVersion),
    ("version 255", _patched(ESPDU, 0, b"\xff"), errors.BadVersion),
    ("type 0", _patched(ESPDU, 2, b"\x00"), errors.UnknownPduType),
    ("type 5 (service request)", _patched(ESPDU, 2, b"\x05"), errors.UnknownPduType),
    ("type 72", _patched(ESPDU, 2, b"\x48"), errors.UnknownPduType),
    ("type 255", _patched(ESPDU, 2, b"\xff"), errors.UnknownPduType),
    ("extension type, standard family", _patched(ESPDU, 2, b"\x96"), errors.UnknownPduType),
    ("unassigned extension type", _patched(ESPDU, 2, b"\xa9\x96"), errors.UnknownPduType),
    ("NaN location x", _patched(ESPDU, 48, struct.pack(">d", math.nan)), errors.NonFiniteValue),
    ("NaN location z", _patched(ESPDU, 64, struct.pack(">d", math.nan)), errors.NonFiniteValue),
    ("inf location y", _patched(ESPDU, 56, struct.pack(">d", -math.inf)), errors.NonFiniteValue),
    (
        "payload NaN location",
        _patched(ESPDU, 48, b"\x7f\xf8\x00\x00\x00\x00\x00\x01"),
        errors.NonFiniteValue,
    ),
    ("NaN velocity", _patched(ESPDU, 36, struct.pack(">f", math.nan)), errors.NonFiniteValue),
    ("inf orientation", _patched(ESPDU, 80, struct.pack(">f", math.inf)), errors.NonFiniteValue),
    (
        "NaN DR acceleration",
        _patched(ESPDU, 104, struct.pack(">f", math.nan)),
        errors.NonFiniteValue,
    ),
    (
        "NaN DR angular velocity",
        _patched(ESPDU, 124, struct.pack(">f", math.nan)),
        errors.NonFiniteValue,
    ),
    (
        "NaN collision mass",
        _patched(encode(CollisionPdu()), 44, struct.pack(">f", math.nan)),
        errors.NonFiniteValue,
    ),
    ("8193 bytes", _with_length(ESPDU_VP[:12] + bytes(8181), 8193), errors.OversizeMessage),
    ("9000 bytes", b"\x07" * 9000, errors.OversizeMessage),
    ("65535 bytes", _with_length(ESPDU[:12], 65535) + bytes(65523), errors.OversizeMessage),
]


@pytest.mark.parametrize(
    ("data", "error"), [m[1:] for m in MALFORMED], ids=[m[0] for m in MALFORMED]
)
def test_malformed_raises_specific_error(data: bytes, error: type[errors.ProtocolError]) -> None:
    with pytest.raises(error) as info:
        decode(data)
    assert type(info.value) is error
    assert isinstance(info.value, errors.ProtocolError)
    assert info.value.reason == error.reason
    with pytest.raises(error):
        decode(memoryview(data))


def test_malformed_cases_cover_every_decode_error() -> None:
    seen = {error for _, _, error in MALFORMED}
    assert seen == {
        errors.TruncatedPdu,
        errors.LengthMismatch,
        errors.BadVersion,
        errors.UnknownPduType,
        errors.NonFiniteValue,
        errors.OversizeMessage,
    }


def test_error_reasons_are_distinct() -> None:
    classes = [
        errors.TruncatedPdu,
        errors.UnpaddedDatum,
        errors.LengthMismatch,
        errors.BadVersion,
        errors.UnknownPduType,
        errors.NonFiniteValue,
        errors.OversizeMessage,
        errors.SchemaMismatch,
        errors.BadBundle,
        errors.EncodeError,
    ]
    assert all(issubclass(c, errors.ProtocolError) for c in classes)
    assert len({c.reason for c in classes}) == len(classes)


def test_unknown_pdu_class() -> None:
    assert pdu_class(1, 1) is EntityStatePdu
    assert pdu_class(35, 7) is TransferOwnershipPdu
    with pytest.raises(errors.UnknownPduType):
        pdu_class(5, 3)  # Service Request: not implemented
    with pytest.raises(errors.UnknownPduType):
        pdu_class(150, 1)


@pytest.mark.parametrize(
    ("pdu", "cut"),
    [
        (SignalPdu(data=b"hello"), 3),  # 5 bytes + 3 padding to 32 bits
        (SignalPdu(data=b"hello"), 1),  # part of the padding there
        (DataPdu(variable_datums=[VariableDatum(1, b"abc")]), 5),  # 3 bytes + 5 to 64 bits
        (SetDataPdu(fixed_datums=[FixedDatum(1, 2)],
                    variable_datums=[VariableDatum(1, b"12345678"), VariableDatum(2, b"a")]), 7),
    ],
)
def test_missing_last_padding_is_one_rule_for_signal_and_datums(pdu: Any, cut: int) -> None:
    """Signal data and a Variable Datum that lack their padding at the end of the PDU (as
    open-dis writes them) are the same case: the strict codec rejects it as
    ``unpadded_datum``; only a lenient read (the capture tools) decodes it, padded."""
    padded = encode(pdu)
    unpadded = _with_length(padded[:-cut], len(padded) - cut)
    with pytest.raises(errors.UnpaddedDatum) as caught:
        decode(unpadded)
    assert caught.value.reason == "unpadded_datum" and caught.value.missing == cut
    with pytest.raises(errors.UnpaddedDatum):
        decode_datagram(unpadded)
    leniency = Leniency()
    (part,) = read_datagram(unpadded, leniency).parts
    assert part.item == pdu and part.data == padded
    assert dict(leniency.counts) == {"unpadded_datum": 1}


def test_a_datum_without_padding_before_another_is_rejected_even_leniently() -> None:
    """Only the last datum may lack its padding: one inside the PDU shifts the next."""
    pdu = DataPdu(variable_datums=[VariableDatum(1, b"abc"), VariableDatum(2, b"defgh")])
    data = encode(pdu)
    shifted = data[:40 + 11] + data[40 + 16:]  # the first datum's 5 padding bytes cut
    shifted = _with_length(shifted, len(shifted))
    with pytest.raises(errors.TruncatedPdu):
        decode(shifted)
    (part,) = read_datagram(shifted, Leniency()).parts
    assert isinstance(part.item, errors.ProtocolError)


def test_datum_padding_bits_are_kept() -> None:
    data = bytearray(encode(DataPdu(variable_datums=[VariableDatum(1, b"\xf0", 4)])))
    assert decode(bytes(data)).variable_datums == (VariableDatum(1, b"\xf0", 4),)


@given(pdu_cases, st.data())
@SETTINGS
def test_any_truncation_raises_protocol_error(case: tuple[type, dict[str, Any]], data: Any) -> None:
    cls, kwargs = case
    encoded = encode(cls(**kwargs))
    cut = data.draw(st.integers(0, len(encoded) - 1))
    with pytest.raises(errors.TruncatedPdu):
        decode(encoded[:cut])
    # With the length field patched to the cut, it is still refused, unless the cut lands on
    # a record boundary the counts allow (it never does: every count is fixed by the header).
    if cut >= HEADER_SIZE:
        with pytest.raises((errors.TruncatedPdu, errors.LengthMismatch)):
            decode(_with_length(encoded[:cut], cut))
