"""Interoperability with opendis 1.0 (the Open-DIS Python implementation).

For every PDU type opendis handles: (a) our bytes parse in ``opendis.PduFactory.createPdu``
to the same field values, and (b) opendis-built bytes parse in our codec to the same
values. Where opendis 1.0 deviates from IEEE 1278.1-2012 the strategies stay inside what
it gets right, and each deviation is noted where it matters:

- it has no Transfer Ownership PDU (type 35 is not in its factory);
- it writes Signal data without the padding to 32 bits (the strict codec rejects it;
  the capture tools' lenient read, :mod:`dve.protocol.lenient`, pads it and warns);
- it reads and writes Variable Datum and Signal values as whole bytes (``bits // 8``)
  while padding by ``bits % 64``, so a bit length that is not a multiple of 8 is misread;
- it writes Clock Time's hour as an unsigned 32-bit integer (the standard: signed);
- it reads the marking characters as signed bytes (so Latin-1 letters come out < 0);
- a default PDU cannot be serialised: pduType, protocolFamily, pduStatus, length (and
  for Entity State entityAppearance / capabilities, for Entity State Update
  entityAppearance, whose default is the bytes ``b'0000'``) must be set by hand;
- the Data Query constructor drops its requestID and timeInterval arguments (both are
  set afterwards), and Event Report keeps its datums only in ``_datums`` (the other
  datum PDUs also expose them as properties).
"""

from __future__ import annotations

import io
import struct
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from dve.protocol import errors
from dve.protocol.codec import decode, encode
from dve.protocol.lenient import Leniency, read_datagram
from dve.protocol.pdus import (
    AcknowledgePdu,
    CollisionPdu,
    CreateEntityPdu,
    DataPdu,
    EntityStatePdu,
    RemoveEntityPdu,
    SignalPdu,
    StartResumePdu,
    StopFreezePdu,
)
from dve.protocol.pdus_entity_update import EntityStateUpdatePdu
from dve.protocol.pdus_simman import DataQueryPdu, DatumSpecificationPdu
from dve.protocol.records import (
    ClockTime,
    EntityId,
    EntityType,
    VariableDatum,
    VariableParameter,
    Vector3Float,
)

import pdu_strategies as ps

opendis = pytest.importorskip("opendis")
from opendis import dis7  # noqa: E402
from opendis.DataOutputStream import DataOutputStream  # noqa: E402
from opendis.PduFactory import createPdu  # noqa: E402

SETTINGS = ps.hypothesis_settings(max_examples=40)

#: Variable parameter data as opendis models it: a double, u32, u16 and u8 (15 bytes).
vp_data = st.builds(
    lambda a, b, c, d: struct.pack(">dIHB", a, b, c, d), ps.f64, ps.u32, ps.u16, ps.u8
)
#: opendis handles only whole-byte datum values.
whole_byte_datums = st.builds(
    lambda datum_id, value: VariableDatum(datum_id, value, 8 * len(value)),
    ps.u32,
    st.binary(max_size=30),
)
#: What opendis 1.0 holds of the standard's fields (see the module docstring).
OPENDIS_FIELDS = ps.PduFields(
    headers=ps.plain_headers,
    # opendis writes the hour unsigned; the standard's field is signed, so stay non-negative.
    clock_times=st.builds(ClockTime, st.integers(0, 2**31 - 1), ps.u32),
    variable_parameters=st.lists(st.builds(VariableParameter, ps.u8, vp_data), max_size=5),
    fixed_datums=st.lists(ps.fixed_datums, max_size=4),
    variable_datums=st.lists(whole_byte_datums, max_size=4),
    # whole bytes: opendis counts bits as 8 * bytes
    signal_data={"data": st.binary(max_size=64)},
    transfer_ownership=False,  # opendis has no Transfer Ownership PDU
    warfare_emission_radio=False,  # tests/test_opendis_emission_radio.py
)
OUR_KWARGS = ps.pdu_kwargs(OPENDIS_FIELDS)
CLASSES = sorted(OUR_KWARGS, key=lambda cls: cls.PDU_TYPE)


# --- opendis objects from our values ------------------------------------------------------


def serialize(pdu: Any) -> bytes:
    buffer = io.BytesIO()
    pdu.serialize(DataOutputStream(buffer))
    return buffer.getvalue()


def _od_id(value: EntityId) -> Any:
    return dis7.EntityID(value.site, value.application, value.entity)


def _od_type(value: EntityType) -> Any:
    return dis7.EntityType(*value)


def _od_v3f(value: Vector3Float) -> Any:
    return dis7.Vector3Float(*value)


def _od_clock(value: ClockTime) -> Any:
    return dis7.ClockTime(value.hour, value.time_past_hour)


def _od_variable_parameters(values: Any) -> list[Any]:
    return [
        dis7.VariableParameter(vp.record_type, *struct.unpack(">dIHB", vp.data)) for vp in values
    ]


#: Our names of the Simulation Management PDUs' own fields and opendis's.
_OD_NAMES = {
    "request_id": "requestID",
    "action_id": "actionID",
    "request_status": "requestStatus",
    "event_type": "eventType",
    "time_interval": "timeInterval",
}


def build_opendis(cls: type, kwargs: dict[str, Any]) -> Any:
    """The opendis PDU for our constructor arguments, with the fields it leaves unset."""
    k = kwargs
    if cls is EntityStatePdu:
        dr = k["dead_reckoning"]
        marking = k["marking"].text.encode("latin-1").ljust(11, b"\0")
        pdu = dis7.EntityStatePdu(
            entityID=_od_id(k["entity_id"]),
            forceId=k["force_id"],
            entityType=_od_type(k["entity_type"]),
            alternativeEntityType=_od_type(k["alternative_entity_type"]),
            entityLinearVelocity=_od_v3f(k["linear_velocity"]),
            entityLocation=dis7.Vector3Double(*k["location"]),
            entityOrientation=dis7.EulerAngles(*k["orientation"]),
            entityAppearance=k["appearance"],
            deadReckoningParameters=dis7.DeadReckoningParameters(
                dr.algorithm,
                list(dr.other_parameters),
                _od_v3f(dr.linear_acceleration),
                _od_v3f(dr.angular_velocity),
            ),
            # opendis writes marking characters as signed bytes
            marking=dis7.EntityMarking(
                k["marking"].character_set, [b - 256 if b > 127 else b for b in marking]
            ),
            capabilities=k["capabilities"],
            variableParameters=_od_variable_parameters(k["variable_parameters"]),
        )
    elif cls is EntityStateUpdatePdu:
        pdu = dis7.EntityStateUpdatePdu(
            entityID=_od_id(k["entity_id"]),
            entityLinearVelocity=_od_v3f(k["linear_velocity"]),
            entityLocation=dis7.Vector3Double(*k["location"]),
            entityOrientation=dis7.EulerAngles(*k["orientation"]),
            entityAppearance=k["appearance"],
            variableParameters=_od_variable_parameters(k["variable_parameters"]),
        )
    elif cls is CollisionPdu:
        event = k["event_id"]
        pdu = dis7.CollisionPdu(
            issuingEntityID=_od_id(k["issuing_entity_id"]),
            collidingEntityID=_od_id(k["colliding_entity_id"]),
            eventID=dis7.EventIdentifier(
                dis7.SimulationAddress(event.site, event.application), event.event_number
            ),
            collisionType=k["collision_type"],
            velocity=_od_v3f(k["velocity"]),
            mass=k["mass"],
            location=_od_v3f(k["location"]),
        )
    elif cls is SignalPdu:
        pdu = dis7.SignalPdu(
            entityID=_od_id(k["entity_id"]),
            radioID=k["radio_number"],
            encodingScheme=k["encoding_scheme"],
            tdlType=k["tdl_type"],
            sampleRate=k["sample_rate"],
            samples=k["samples"],
            data=list(k["data"]),
        )
    else:
        if cls in (CreateEntityPdu, RemoveEntityPdu):
            pdu = getattr(dis7, cls.__name__)(requestID=k["request_id"])
        elif cls is StartResumePdu:
            pdu = dis7.StartResumePdu(
                _od_clock(k["real_world_time"]), _od_clock(k["simulation_time"]), k["request_id"]
            )
        elif cls is StopFreezePdu:
            pdu = dis7.StopFreezePdu(
                _od_clock(k["real_world_time"]),
                k["reason"],
                k["frozen_behavior"],
                k["request_id"],
            )
        elif cls is AcknowledgePdu:
            pdu = dis7.AcknowledgePdu(k["acknowledge_flag"], k["response_flag"], k["request_id"])
        elif issubclass(cls, DatumSpecificationPdu):
            pdu = getattr(dis7, cls.__name__)(
                **{theirs: k[ours] for ours, theirs in _OD_NAMES.items() if ours in k},
                fixedDatumRecords=[dis7.FixedDatum(*d) for d in k["fixed_datums"]],
                variableDatumRecords=[
                    dis7.VariableDatum(d.datum_id, d.length_bits, list(d.value))
                    for d in k["variable_datums"]
                ],
            )
        elif cls is DataQueryPdu:
            pdu = dis7.DataQueryPdu(
                fixedDatumIDs=list(k["fixed_datum_ids"]),
                variableDatumIDs=list(k["variable_datum_ids"]),
            )
            pdu.requestID = k["request_id"]  # its constructor drops these two
            pdu.timeInterval = k["time_interval"]
        else:  # pragma: no cover - every class is listed above
            raise AssertionError(cls)
        pdu.originatingEntityID = _od_id(k["originating_id"])
        pdu.receivingEntityID = _od_id(k["receiving_id"])
    header = k["header"]
    # The opendis 1.0 pitfalls: the instance attributes shadow the class's type and family,
    # pduStatus is an object that cannot be written, and length is never computed.
    pdu.protocolVersion = 7
    pdu.exerciseID = header.exercise_id
    pdu.pduType = cls.PDU_TYPE
    pdu.protocolFamily = cls.FAMILY
    pdu.timestamp = header.timestamp
    pdu.pduStatus = header.pdu_status
    pdu.padding = 0
    pdu.length = 0
    pdu.length = len(serialize(pdu))
    return pdu


# --- field-by-field comparison ------------------------------------------------------------


def assert_same_id(theirs: Any, ours: EntityId) -> None:
    assert (theirs.siteID, theirs.applicationID, theirs.entityID) == tuple(ours)


def assert_same_v3(theirs: Any, ours: Any) -> None:
    assert (theirs.x, theirs.y, theirs.z) == tuple(ours)


def assert_same_type(theirs: Any, ours: EntityType) -> None:
    assert (
        theirs.entityKind,
        theirs.domain,
        theirs.country,
        theirs.category,
        theirs.subcategory,
        theirs.specific,
        theirs.extra,
    ) == tuple(ours)


def assert_same_clock(theirs: Any, ours: ClockTime) -> None:
    assert (theirs.hour, theirs.timePastHour) == (ours.hour, ours.time_past_hour)


def assert_same_variable_parameters(theirs: Any, ours: Any) -> None:
    assert len(theirs.variableParameters) == len(ours.variable_parameters)
    for vp_theirs, vp_ours in zip(theirs.variableParameters, ours.variable_parameters, strict=True):
        assert vp_theirs.recordType == vp_ours.record_type
        fields = (
            vp_theirs.variableParameterFields1,
            vp_theirs.variableParameterFields2,
            vp_theirs.variableParameterFields3,
            vp_theirs.variableParameterFields4,
        )
        assert struct.pack(">dIHB", *fields) == vp_ours.data


def assert_same_motion(theirs: Any, ours: Any) -> None:
    """Entity ID, velocity, location, orientation and appearance (Entity State and Update)."""
    assert_same_id(theirs.entityID, ours.entity_id)
    assert_same_v3(theirs.entityLinearVelocity, ours.linear_velocity)
    assert_same_v3(theirs.entityLocation, ours.location)
    orientation = theirs.entityOrientation
    assert (orientation.psi, orientation.theta, orientation.phi) == tuple(ours.orientation)
    assert theirs.entityAppearance == ours.appearance


def assert_same(theirs: Any, ours: Any) -> None:
    """Every field of an opendis PDU equals the same field of ours."""
    header = ours.header
    assert (
        theirs.protocolVersion,
        theirs.exerciseID,
        theirs.pduType,
        theirs.protocolFamily,
        theirs.timestamp,
        theirs.pduStatus,
        theirs.padding,
    ) == (
        header.protocol_version,
        header.exercise_id,
        header.pdu_type,
        header.protocol_family,
        header.timestamp,
        header.pdu_status,
        header.padding,
    )
    cls = type(ours)
    if cls is EntityStatePdu:
        assert_same_motion(theirs, ours)
        assert theirs.forceId == ours.force_id
        assert theirs.numberOfVariableParameters == ours.number_of_variable_parameters
        assert_same_type(theirs.entityType, ours.entity_type)
        assert_same_type(theirs.alternativeEntityType, ours.alternative_entity_type)
        dr = theirs.deadReckoningParameters
        assert dr.deadReckoningAlgorithm == ours.dead_reckoning.algorithm
        assert bytes(dr.parameters) == ours.dead_reckoning.other_parameters
        assert_same_v3(dr.entityLinearAcceleration, ours.dead_reckoning.linear_acceleration)
        assert_same_v3(dr.entityAngularVelocity, ours.dead_reckoning.angular_velocity)
        assert theirs.marking.characterSet == ours.marking.character_set
        characters = bytes(c & 0xFF for c in theirs.marking.characters)  # signed in opendis
        assert characters == ours.marking.text.encode("latin-1").ljust(11, b"\0")
        assert theirs.capabilities == ours.capabilities
        assert_same_variable_parameters(theirs, ours)
    elif cls is EntityStateUpdatePdu:
        assert_same_motion(theirs, ours)
        assert theirs.padding1 == 0
        assert theirs.numberOfVariableParameters == ours.number_of_variable_parameters
        assert_same_variable_parameters(theirs, ours)
    elif cls is CollisionPdu:
        assert_same_id(theirs.issuingEntityID, ours.issuing_entity_id)
        assert_same_id(theirs.collidingEntityID, ours.colliding_entity_id)
        event = theirs.eventID
        assert (
            event.simulationAddress.site,
            event.simulationAddress.application,
            event.eventNumber,
        ) == tuple(ours.event_id)
        assert theirs.collisionType == ours.collision_type
        assert_same_v3(theirs.velocity, ours.velocity)
        assert theirs.mass == ours.mass
        assert_same_v3(theirs.location, ours.location)
    elif cls is SignalPdu:
        assert_same_id(theirs.entityID, ours.entity_id)
        assert theirs.radioID == ours.radio_number
        assert theirs.encodingScheme == ours.encoding_scheme
        assert theirs.tdlType == ours.tdl_type
        assert theirs.sampleRate == ours.sample_rate
        assert theirs.dataLength == ours.data_length
        assert theirs.samples == ours.samples
        assert bytes(theirs.data) == ours.data
    else:
        assert_same_id(theirs.originatingEntityID, ours.originating_id)
        assert_same_id(theirs.receivingEntityID, ours.receiving_id)
        for our_name, their_name in _OD_NAMES.items():
            if our_name in cls.field_specs:
                assert getattr(theirs, their_name) == getattr(ours, our_name), our_name
        if cls is StartResumePdu:
            assert_same_clock(theirs.realWorldTime, ours.real_world_time)
            assert_same_clock(theirs.simulationTime, ours.simulation_time)
        elif cls is StopFreezePdu:
            assert_same_clock(theirs.realWorldTime, ours.real_world_time)
            assert theirs.reason == ours.reason
            assert theirs.frozenBehavior == ours.frozen_behavior
        elif cls is AcknowledgePdu:
            assert theirs.acknowledgeFlag == ours.acknowledge_flag
            assert theirs.responseFlag == ours.response_flag
        elif issubclass(cls, DatumSpecificationPdu):
            datums = theirs._datums  # Event Report has no public accessor
            assert [(d.fixedDatumID, d.fixedDatumValue) for d in datums.fixedDatumRecords] == [
                tuple(d) for d in ours.fixed_datums
            ]
            assert [
                (d.variableDatumID, d.variableDatumLength, bytes(d.variableData))
                for d in datums.variableDatumRecords
            ] == [(d.datum_id, d.length_bits, d.value) for d in ours.variable_datums]
        elif cls is DataQueryPdu:
            assert theirs.fixedDatumIDs == list(ours.fixed_datum_ids)
            assert theirs.variableDatumIDs == list(ours.variable_datum_ids)


# --- the tests ------------------------------------------------------------------------------


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_our_bytes_parse_in_opendis(cls: type) -> None:
    @given(OUR_KWARGS[cls])
    @SETTINGS
    def check(kwargs: dict[str, Any]) -> None:
        ours = cls(**kwargs)
        data = encode(ours)
        theirs = createPdu(data)
        assert type(theirs) is getattr(dis7, cls.__name__)
        assert_same(theirs, ours)
        if cls is SignalPdu:
            # opendis does not pad Signal data to 32 bits: it reads only the data bytes
            assert theirs.length == len(data) == 32 + len(ours.data) + (-len(ours.data) % 4)
        else:
            assert theirs.length == len(data)
            assert serialize(theirs) == data  # and writes back the very same bytes

    check()


@pytest.mark.parametrize("cls", CLASSES, ids=lambda c: c.__name__)
def test_opendis_bytes_parse_in_ours(cls: type) -> None:
    @given(OUR_KWARGS[cls])
    @SETTINGS
    def check(kwargs: dict[str, Any]) -> None:
        theirs = build_opendis(cls, kwargs)
        data = serialize(theirs)
        expected = cls(**kwargs)
        if cls is SignalPdu:
            # opendis writes Signal data without its padding: the strict codec rejects it,
            # the capture tools' lenient read pads it and counts the warning
            assert len(data) == 32 + len(kwargs["data"])
            if len(data) % 4:
                with pytest.raises(errors.UnpaddedDatum):
                    decode(data)
            leniency = Leniency()
            (part,) = read_datagram(data, leniency).parts
            ours = part.item
            assert dict(leniency.counts) == ({"unpadded_datum": 1} if len(data) % 4 else {})
            assert part.data == encode(expected)
        else:
            ours = decode(data)
            assert ours.header.length == len(data)
            assert data == encode(expected)  # byte for byte the same PDU
        assert type(ours) is cls
        assert_same(theirs, ours)
        assert ours == expected

    check()


def test_opendis_has_no_transfer_ownership() -> None:
    """Transfer Ownership (type 35) is ours alone; opendis returns None for it."""
    from dve.protocol.pdus import TransferOwnershipPdu

    assert createPdu(encode(TransferOwnershipPdu())) is None


def test_odd_bit_datum_is_misread_by_opendis() -> None:
    """Documents the deviation: a 12-bit datum (2 bytes + 6 padding on the wire) is read by
    opendis as 1 byte plus 6 bytes of padding; the half byte is lost."""
    ours = DataPdu(variable_datums=[VariableDatum(1, b"\xab\xc0", 12)])
    theirs = createPdu(encode(ours))
    assert theirs.variableDatumRecords[0].variableDatumLength == 12
    assert bytes(theirs.variableDatumRecords[0].variableData) == b"\xab"
    assert decode(encode(ours)).variable_datums == (VariableDatum(1, b"\xab\xc0", 12),)


def test_default_opendis_espdu_cannot_serialize() -> None:
    """The pitfall the bench and tests work around: the defaults do not serialise."""
    with pytest.raises(struct.error):
        serialize(dis7.EntityStatePdu())
