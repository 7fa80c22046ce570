"""Interoperability with opendis 1.0 for the Fire, Detonation, Electromagnetic Emission,
Designator, Transmitter, Receiver and IFF PDUs.

For every type opendis handles: (a) our bytes parse in ``opendis.PduFactory.createPdu`` to
the same field values and opendis writes them back byte for byte, and (b) opendis-built
bytes parse in our codec to the same values and the same bytes. Where opendis 1.0 deviates
from IEEE 1278.1-2012 the strategies stay inside what it gets right:

- its Electromagnetic Emission beam writes 0 where DIS 7 has the Beam Status record (the
  DIS 6 padding byte), and holds the Jamming Technique record as one 32-bit integer;
- its Designator reads and writes the dead-reckoning algorithm as a signed byte;
- its Transmitter writes the modulation parameter list's length where the standard has the
  number of variable transmitter parameter records, cannot read modulation parameters,
  antenna patterns or those records, and its default crypto key id (``b'00'``) cannot be
  written, so only Transmitters without variable parts are compared; it reads the
  frequency as a signed 64-bit integer (the standard: unsigned);
- its Receiver lacks the radio reference id and radio number (28 bytes, not 36), so it
  cannot read a standard Receiver PDU: Wireshark is the peer for that type;
- it has no IFF PDU (type 28 is not in its factory).
"""

from __future__ import annotations

import io
import struct
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from dve.protocol.codec import decode, encode
from dve.protocol.emission_records import EmissionSystem
from dve.protocol.pdus_emission import DesignatorPdu, ElectromagneticEmissionPdu, IffPdu
from dve.protocol.pdus_radio import ReceiverPdu, TransmitterPdu
from dve.protocol.pdus_warfare import DetonationPdu, FirePdu
from dve.protocol.records import EntityId, EntityType, EventId, VariableParameter

import pdu_strategies as ps

opendis = pytest.importorskip("opendis")
from opendis import dis7  # noqa: E402
from opendis.DataOutputStream import DataOutputStream  # noqa: E402
from opendis.PduFactory import createPdu  # noqa: E402

SETTINGS = ps.hypothesis_settings(max_examples=40)
KWARGS = ps.pdu_kwargs()


def _with(cls: type, **fixed: st.SearchStrategy[Any]) -> st.SearchStrategy[dict[str, Any]]:
    """Our strategy for ``cls`` with a plain header and some fields drawn from ``fixed``."""
    return st.tuples(KWARGS[cls], st.fixed_dictionaries({"header": ps.plain_headers, **fixed})).map(
        lambda parts: {**parts[0], **parts[1]}
    )


def _no_beam_status(systems: tuple[EmissionSystem, ...]) -> tuple[EmissionSystem, ...]:
    return tuple(
        s._replace(beams=tuple(b._replace(beam_status=0) for b in s.beams)) for s in systems
    )


#: Variable parameter data as opendis models it: a double, u32, u16 and u8 (15 bytes).
_vp_data = st.builds(
    lambda a, b, c, d: struct.pack(">dIHB", a, b, c, d), ps.f64, ps.u32, ps.u16, ps.u8
)
STRATEGIES = {
    FirePdu: _with(FirePdu),
    DetonationPdu: _with(
        DetonationPdu,
        variable_parameters=ps.tuples_of(st.builds(VariableParameter, ps.u8, _vp_data), 4),
    ),
    ElectromagneticEmissionPdu: _with(ElectromagneticEmissionPdu).map(
        lambda k: {**k, "systems": _no_beam_status(k["systems"])}
    ),
    DesignatorPdu: _with(DesignatorPdu, dead_reckoning_algorithm=st.integers(0, 127)),
    TransmitterPdu: _with(
        TransmitterPdu,
        modulation_parameters=st.just(b""),
        antenna_pattern=st.just(b""),
        variable_transmitter_parameters=st.just(()),
        frequency=st.integers(0, 2**63 - 1),
    ),
}


def serialize(pdu: Any) -> bytes:
    buffer = io.BytesIO()
    pdu.serialize(DataOutputStream(buffer))
    return buffer.getvalue()


def _id(value: EntityId) -> Any:
    return dis7.EntityID(*value)


def _event(value: EventId) -> Any:
    return dis7.EventIdentifier(dis7.SimulationAddress(value.site, value.application),
                                value.event_number)


def _descriptor(value: Any) -> Any:
    return dis7.MunitionDescriptor(dis7.EntityType(*value.munition_type), *value[1:])


def _beam_record(jamming: int, **fields: Any) -> Any:
    """opendis 1.0's beam record, its jamming technique set after construction: its
    constructor takes ``jammingModeSequence or JammingTechnique()``, so a technique of 0
    becomes an object its own serializer cannot write."""
    record = dis7.EmissionSystemBeamRecord(**fields)
    record.jammingModeSequence = jamming
    return record


def _emission_system(system: EmissionSystem) -> Any:
    beams = [
        _beam_record(
            beamDataLength=beam.beam_data_length,
            beamIDNumber=beam.beam_number,
            beamParameterIndex=beam.beam_parameter_index,
            fundamentalParameterData=dis7.EEFundamentalParameterData(
                *beam.fundamental_parameter_data, *beam.beam_data
            ),
            beamFunction=beam.beam_function,
            highDensityTrackJam=beam.high_density_track_jam,
            jamming=struct.unpack(">I", bytes(beam.jamming_technique))[0],
            trackJamRecords=[
                dis7.TrackJamData(_id(t.entity_id), t.emitter_number, t.beam_number)
                for t in beam.track_jam_data
            ],
        )
        for beam in system.beams
    ]
    return dis7.EmissionSystemRecord(
        systemDataLength=system.system_data_length,
        emitterSystem=dis7.EmitterSystem(*system.emitter_system),
        location=dis7.Vector3Float(*system.location),
        beamRecords=beams,
    )


def build_opendis(cls: type, k: dict[str, Any]) -> Any:
    """The opendis PDU for our constructor arguments, with the fields it leaves unset."""
    if cls is FirePdu:
        pdu = dis7.FirePdu(
            munitionExpendableID=_id(k["munition_expendable_id"]),
            eventID=_event(k["event_id"]),
            fireMissionIndex=k["fire_mission_index"],
            location=dis7.Vector3Double(*k["location_in_world_coordinates"]),
            descriptor=_descriptor(k["descriptor"]),
            velocity=dis7.Vector3Float(*k["velocity"]),
            range_=k["range"],
        )
        pdu.firingEntityID = _id(k["firing_entity_id"])
        pdu.targetEntityID = _id(k["target_entity_id"])
    elif cls is DetonationPdu:
        pdu = dis7.DetonationPdu(
            explodingEntityID=_id(k["exploding_entity_id"]),
            eventID=_event(k["event_id"]),
            velocity=dis7.Vector3Float(*k["velocity"]),
            location=dis7.Vector3Double(*k["location_in_world_coordinates"]),
            descriptor=_descriptor(k["descriptor"]),
            locationInEntityCoordinates=dis7.Vector3Float(*k["location_in_entity_coordinates"]),
            detonationResult=k["detonation_result"],
            variableParameters=[
                dis7.VariableParameter(vp.record_type, *struct.unpack(">dIHB", vp.data))
                for vp in k["variable_parameters"]
            ],
        )
        pdu.firingEntityID = _id(k["source_entity_id"])
        pdu.targetEntityID = _id(k["target_entity_id"])
    elif cls is ElectromagneticEmissionPdu:
        pdu = dis7.ElectromagneticEmissionsPdu(
            emittingEntityID=_id(k["emitting_entity_id"]),
            eventID=_event(k["event_id"]),
            stateUpdateIndicator=k["state_update_indicator"],
            systems=[_emission_system(s) for s in k["systems"]],
        )
    elif cls is DesignatorPdu:
        pdu = dis7.DesignatorPdu(
            designatingEntityID=_id(k["designating_entity_id"]),
            codeName=k["code_name"],
            designatedEntityID=_id(k["designated_entity_id"]),
            designatorCode=k["designator_code"],
            designatorPower=k["designator_power"],
            designatorWavelength=k["designator_wavelength"],
            designatorSpotWrtDesignated=dis7.Vector3Float(
                *k["designator_spot_wrt_designated_entity"]
            ),
            designatorSpotLocation=dis7.Vector3Double(*k["designator_spot_location"]),
            deadReckoningAlgorithm=k["dead_reckoning_algorithm"],
            entityLinearAcceleration=dis7.Vector3Float(*k["entity_linear_acceleration"]),
        )
    elif cls is TransmitterPdu:
        radio_type = k["radio_entity_type"]
        pdu = dis7.TransmitterPdu(
            radioReferenceID=_id(k["radio_reference_id"]),
            radioNumber=k["radio_number"],
            radioEntityType=dis7.RadioType(*radio_type[1:]),
            transmitState=k["transmit_state"],
            inputSource=k["input_source"],
            antennaLocation=dis7.Vector3Double(*k["antenna_location"]),
            relativeAntennaLocation=dis7.Vector3Float(*k["relative_antenna_location"]),
            antennaPatternType=k["antenna_pattern_type"],
            frequency=k["frequency"],
            transmitFrequencyBandwidth=k["transmit_frequency_bandwidth"],
            power=k["power"],
            modulationType=dis7.ModulationType(*k["modulation_type"]),
            cryptoSystem=k["crypto_system"],
            cryptoKeyId=k["crypto_key_id"],
        )
        pdu.radioEntityType.entityKind = radio_type.kind  # a class constant (7) in opendis
    else:  # pragma: no cover - every class is listed above
        raise AssertionError(cls)
    header = k["header"]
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


def _v3(theirs: Any) -> tuple[float, float, float]:
    return (theirs.x, theirs.y, theirs.z)


def _eid(theirs: Any) -> EntityId:
    return EntityId(theirs.siteID, theirs.applicationID, theirs.entityID)


def _evid(theirs: Any) -> EventId:
    return EventId(theirs.simulationAddress.site, theirs.simulationAddress.application,
                   theirs.eventNumber)


def _etype(theirs: Any) -> EntityType:
    return EntityType(theirs.entityKind, theirs.domain, theirs.country, theirs.category,
                      theirs.subcategory, theirs.specific, theirs.extra)


def _desc(theirs: Any) -> tuple[Any, ...]:
    return (_etype(theirs.munitionType), theirs.warhead, theirs.fuse, theirs.quantity,
            theirs.rate)


def assert_same(theirs: Any, ours: Any) -> None:
    """Every field of an opendis PDU equals the same field of ours."""
    h = ours.header
    assert (theirs.protocolVersion, theirs.exerciseID, theirs.pduType, theirs.protocolFamily,
            theirs.timestamp, theirs.pduStatus) == (
        h.protocol_version, h.exercise_id, h.pdu_type, h.protocol_family, h.timestamp,
        h.pdu_status)
    cls = type(ours)
    if cls in (FirePdu, DetonationPdu):
        source = ours.firing_entity_id if cls is FirePdu else ours.source_entity_id
        assert _eid(theirs.firingEntityID) == source
        assert _eid(theirs.targetEntityID) == ours.target_entity_id
        assert _evid(theirs.eventID) == ours.event_id
        assert _v3(theirs.location) == tuple(ours.location_in_world_coordinates)
        assert _desc(theirs.descriptor) == tuple(ours.descriptor)
        assert _v3(theirs.velocity) == tuple(ours.velocity)
    if cls is FirePdu:
        assert _eid(theirs.munitionExpendableID) == ours.munition_expendable_id
        assert theirs.fireMissionIndex == ours.fire_mission_index
        assert theirs.range == ours.range
    elif cls is DetonationPdu:
        assert _eid(theirs.explodingEntityID) == ours.exploding_entity_id
        assert _v3(theirs.locationInEntityCoordinates) == tuple(
            ours.location_in_entity_coordinates)
        assert theirs.detonationResult == ours.detonation_result
        assert [
            (vp.recordType, struct.pack(">dIHB", vp.variableParameterFields1,
                                        vp.variableParameterFields2, vp.variableParameterFields3,
                                        vp.variableParameterFields4))
            for vp in theirs.variableParameters
        ] == [tuple(vp) for vp in ours.variable_parameters]
    elif cls is ElectromagneticEmissionPdu:
        assert _eid(theirs.emittingEntityID) == ours.emitting_entity_id
        assert _evid(theirs.eventID) == ours.event_id
        assert theirs.stateUpdateIndicator == ours.state_update_indicator
        assert len(theirs.systems) == ours.number_of_systems
        for t_sys, o_sys in zip(theirs.systems, ours.systems, strict=True):
            assert t_sys.systemDataLength == o_sys.system_data_length
            e = t_sys.emitterSystem
            assert (e.emitterName, e.emitterFunction, e.emitterIDNumber) == o_sys.emitter_system
            assert _v3(t_sys.location) == tuple(o_sys.location)
            for t_beam, o_beam in zip(t_sys.beamRecords, o_sys.beams, strict=True):
                f = t_beam.fundamentalParameterData
                assert (t_beam.beamDataLength, t_beam.beamIDNumber, t_beam.beamParameterIndex,
                        t_beam.beamFunction, t_beam.highDensityTrackJam) == (
                    o_beam.beam_data_length, o_beam.beam_number, o_beam.beam_parameter_index,
                    o_beam.beam_function, o_beam.high_density_track_jam)
                assert (f.frequency, f.frequencyRange, f.effectiveRadiatedPower,
                        f.pulseRepetitionFrequency, f.pulseWidth) == (
                    o_beam.fundamental_parameter_data)
                assert (f.beamAzimuthCenter, f.beamAzimuthSweep, f.beamElevationCenter,
                        f.beamElevationSweep, f.beamSweepSync) == o_beam.beam_data
                assert struct.pack(">I", t_beam.jammingModeSequence) == bytes(
                    o_beam.jamming_technique)
                assert [(_eid(t.entityID), t.emitterNumber, t.beamNumber)
                        for t in t_beam.trackJamRecords] == list(o_beam.track_jam_data)
    elif cls is DesignatorPdu:
        assert _eid(theirs.designatingEntityID) == ours.designating_entity_id
        assert _eid(theirs.designatedEntityID) == ours.designated_entity_id
        assert (theirs.codeName, theirs.designatorCode, theirs.designatorPower,
                theirs.designatorWavelength, theirs.deadReckoningAlgorithm) == (
            ours.code_name, ours.designator_code, ours.designator_power,
            ours.designator_wavelength, ours.dead_reckoning_algorithm)
        assert _v3(theirs.designatorSpotWrtDesignated) == tuple(
            ours.designator_spot_wrt_designated_entity)
        assert _v3(theirs.designatorSpotLocation) == tuple(ours.designator_spot_location)
        assert _v3(theirs.entityLinearAcceleration) == tuple(ours.entity_linear_acceleration)
    elif cls is TransmitterPdu:
        assert _eid(theirs.radioReferenceID) == ours.radio_reference_id
        assert theirs.radioNumber == ours.radio_number
        assert _etype(theirs.radioEntityType) == ours.radio_entity_type
        assert (theirs.transmitState, theirs.inputSource, theirs.antennaPatternType,
                theirs.antennaPatternCount, theirs.frequency, theirs.transmitFrequencyBandwidth,
                theirs.power, theirs.cryptoSystem, theirs.cryptoKeyId,
                theirs.modulationParameterCount) == (
            ours.transmit_state, ours.input_source, ours.antenna_pattern_type,
            ours.antenna_pattern_length, ours.frequency, ours.transmit_frequency_bandwidth,
            ours.power, ours.crypto_system, ours.crypto_key_id,
            ours.length_of_modulation_parameters)
        assert _v3(theirs.antennaLocation) == tuple(ours.antenna_location)
        assert _v3(theirs.relativeAntennaLocation) == tuple(ours.relative_antenna_location)
        m = theirs.modulationType
        assert (m.spreadSpectrum, m.majorModulation, m.detail, m.radioSystem) == tuple(
            ours.modulation_type)


@pytest.mark.parametrize("cls", list(STRATEGIES), ids=lambda c: c.__name__)
def test_our_bytes_parse_in_opendis(cls: type) -> None:
    @given(STRATEGIES[cls])
    @SETTINGS
    def check(kwargs: dict[str, Any]) -> None:
        ours = cls(**kwargs)
        data = encode(ours)
        theirs = createPdu(data)
        assert theirs.length == len(data)
        assert_same(theirs, ours)
        assert serialize(theirs) == data  # and writes back the very same bytes

    check()


@pytest.mark.parametrize("cls", list(STRATEGIES), ids=lambda c: c.__name__)
def test_opendis_bytes_parse_in_ours(cls: type) -> None:
    @given(STRATEGIES[cls])
    @SETTINGS
    def check(kwargs: dict[str, Any]) -> None:
        theirs = build_opendis(cls, kwargs)
        data = serialize(theirs)
        ours = decode(data)
        assert type(ours) is cls and ours.header.length == len(data)
        assert_same(theirs, ours)
        assert ours == cls(**kwargs)
        assert data == encode(ours)  # byte for byte the same PDU

    check()


def test_opendis_receiver_lacks_the_radio_reference_id() -> None:
    """Documents the deviation: opendis 1.0's Receiver is 28 bytes where the standard's is
    36, so it reads our radio reference id's site as the receiver state."""
    theirs = dis7.ReceiverPdu(receiverState=2, transmitterRadioId=8)
    theirs.pduStatus = 0
    theirs.length = 0
    assert len(serialize(theirs)) == 28 == ReceiverPdu.fixed_struct.size - 8
    ours = ReceiverPdu(radio_reference_id=EntityId(1, 2, 3), receiver_state=2)
    assert createPdu(encode(ours)).receiverState == 1


def test_opendis_has_no_iff_pdu() -> None:
    assert createPdu(encode(IffPdu())) is None


@pytest.mark.parametrize(
    "name", ["ElectromagneticEmissionPdu-single-system.raw", "TransmitterPdu.raw"]
)
def test_raw_pdus_from_other_software_decode_as_opendis_decodes_them(name: str) -> None:
    raw = (Path(__file__).parent / "data" / "open-dis-python" / name).read_bytes()
    ours = decode(raw)
    assert_same(createPdu(raw), ours)
    assert encode(ours) == raw
