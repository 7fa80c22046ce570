"""Byte-exact tests of the Warfare (Fire, Detonation), Distributed Emission Regeneration
(Electromagnetic Emission, Designator, IFF) and Radio (Transmitter, Receiver) PDUs.

Offsets follow IEEE 1278.1-2012 §7.3.2, §7.3.3, §7.6.2, §7.6.3, §7.6.5.2, §7.7.2 and
§7.7.4, and are checked with ``struct`` against the encoded bytes, never against the
codec's own layout tables. The two raw PDUs in tests/data/open-dis-python/ were written by
other DIS software (open-dis-python's test suite, BSD licence beside them).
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

from dve.protocol import errors
from dve.protocol.codec import decode, decode_datagram, encode
from dve.protocol.emission_records import (
    LAYER_1_PRESENT,
    BeamData,
    EEFundamentalParameterData,
    EmissionSystem,
    EmitterBeam,
    EmitterSystem,
    IffLayer,
    JammingTechnique,
    SystemIdentifier,
    TrackJamData,
)
from dve.protocol.header import PduHeader
from dve.protocol.jsonio import PDU_CLASSES, pdu_from_json, pdu_name, pdu_to_json
from dve.protocol.pcap import write_pcap
from dve.protocol.pdus_emission import DesignatorPdu, ElectromagneticEmissionPdu, IffPdu
from dve.protocol.pdus_radio import (
    BEAM_ANTENNA_PATTERN,
    BeamAntennaPattern,
    ModulationType,
    ReceiverPdu,
    TransmitterPdu,
    beam_antenna_pattern,
)
from dve.protocol.pdus_warfare import DetonationPdu, FirePdu, MunitionDescriptor
from dve.protocol.records import (
    EntityId,
    EntityType,
    EulerAngles,
    EventId,
    VariableParameter,
    VariableRecord,
    Vector3Double,
    Vector3Float,
)

import pdu_strategies as ps

DATA = Path(__file__).parent / "data" / "open-dis-python"
SETTINGS = ps.hypothesis_settings(max_examples=40)
KWARGS = ps.pdu_kwargs()
HEADER = PduHeader(exercise_id=9, timestamp=0x01020304)

FIXED_SIZES = {
    FirePdu: 96,
    DetonationPdu: 104,
    ElectromagneticEmissionPdu: 28,
    DesignatorPdu: 88,
    TransmitterPdu: 104,
    ReceiverPdu: 36,
    IffPdu: 60,
}
FAMILIES = {FirePdu: 2, DetonationPdu: 2, ElectromagneticEmissionPdu: 6, DesignatorPdu: 6,
            IffPdu: 6, TransmitterPdu: 4, ReceiverPdu: 4}
DESCRIPTOR = MunitionDescriptor(EntityType(2, 9, 225, 1, 2, 3, 4), 1000, 1100, 3, 600)


def _ids(data: bytes, offset: int) -> tuple[int, int, int]:
    return struct.unpack_from(">3H", data, offset)


@pytest.mark.parametrize("cls", list(FIXED_SIZES), ids=lambda c: c.__name__)
def test_size_type_and_family_without_variable_parts(cls: type) -> None:
    data = encode(cls())
    assert len(data) == FIXED_SIZES[cls] == struct.unpack_from(">H", data, 8)[0]
    assert (data[2], data[3]) == (cls.PDU_TYPE, FAMILIES[cls])
    assert decode(data) == cls()


def test_fire_layout() -> None:
    pdu = FirePdu(
        header=HEADER,
        firing_entity_id=EntityId(1, 2, 3),
        target_entity_id=EntityId(4, 5, 6),
        munition_expendable_id=EntityId(7, 8, 9),
        event_id=EventId(10, 11, 12),
        fire_mission_index=0xA1A2A3A4,
        location_in_world_coordinates=Vector3Double(6378137.5, -2.25, 1e6),
        descriptor=DESCRIPTOR,
        velocity=Vector3Float(300.0, -1.5, 0.25),
        range=2500.0,
    )
    data = encode(pdu)
    assert [_ids(data, o) for o in (12, 18, 24, 30)] == [(1, 2, 3), (4, 5, 6), (7, 8, 9),
                                                         (10, 11, 12)]
    assert struct.unpack_from(">I3d", data, 36) == (0xA1A2A3A4, 6378137.5, -2.25, 1e6)
    assert struct.unpack_from(">BBHBBBB4H", data, 64) == (2, 9, 225, 1, 2, 3, 4, 1000, 1100, 3,
                                                          600)
    assert struct.unpack_from(">4f", data, 80) == (300.0, -1.5, 0.25, 2500.0)
    assert decode(data) == pdu and decode(data).descriptor == DESCRIPTOR


def test_detonation_layout_with_variable_parameters() -> None:
    vps = [VariableParameter(0, bytes(range(15))), VariableParameter(1, b"\xee" * 15)]
    pdu = DetonationPdu(
        source_entity_id=EntityId(1, 2, 3),
        target_entity_id=EntityId(4, 5, 6),
        exploding_entity_id=EntityId(7, 8, 9),
        event_id=EventId(10, 11, 12),
        velocity=Vector3Float(1.0, 2.0, 3.0),
        location_in_world_coordinates=Vector3Double(4.0, 5.0, 6.0),
        descriptor=DESCRIPTOR,
        location_in_entity_coordinates=Vector3Float(7.0, 8.0, 9.0),
        detonation_result=5,
        variable_parameters=vps,
    )
    data = encode(pdu)
    assert len(data) == 104 + 16 * 2
    assert _ids(data, 24) == (7, 8, 9) and _ids(data, 30) == (10, 11, 12)
    assert struct.unpack_from(">3f3d", data, 36) == (1.0, 2.0, 3.0, 4.0, 5.0, 6.0)
    assert struct.unpack_from(">4H", data, 80) == (1000, 1100, 3, 600)
    assert struct.unpack_from(">3fBBH", data, 88) == (7.0, 8.0, 9.0, 5, 2, 0)
    assert data[104:120] == bytes([0, *range(15)]) and data[120:136] == b"\x01" + b"\xee" * 15
    assert decode(data).variable_parameters == tuple(vps)


def _beam(targets: int, **changes: Any) -> EmitterBeam:
    beam = EmitterBeam(
        beam_number=3,
        beam_parameter_index=0x0102,
        fundamental_parameter_data=EEFundamentalParameterData(2.0**33, 1e6, 70.0, 1000.0, 1.5),
        beam_data=BeamData(0.5, 1.0, -0.25, 0.75, 50.0),
        beam_function=4,
        high_density_track_jam=1,
        beam_status=1,
        jamming_technique=JammingTechnique(1, 2, 3, 4),
        track_jam_data=tuple(TrackJamData(EntityId(20, 21, 22 + i), 1, 3) for i in range(targets)),
    )
    return beam._replace(**changes)


def test_electromagnetic_emission_layout_of_systems_beams_and_targets() -> None:
    systems = [
        EmissionSystem(EmitterSystem(28665, 2, 1), Vector3Float(1.0, 2.0, 3.0),
                       (_beam(2), _beam(0, beam_number=4))),
        EmissionSystem(EmitterSystem(7, 1, 2)),
    ]
    pdu = ElectromagneticEmissionPdu(
        emitting_entity_id=EntityId(23, 1, 2),
        event_id=EventId(23, 1, 8),
        state_update_indicator=1,
        systems=systems,
    )
    data = encode(pdu)
    assert len(data) == 28 + 20 + (52 + 16) + 52 + 20
    assert struct.unpack_from(">BBH", data, 24) == (1, 2, 0)
    # system 1: length in 32-bit words (20 + 68 + 52 bytes = 35 words), two beams
    assert struct.unpack_from(">BBHHBB3f", data, 28) == (35, 2, 0, 28665, 2, 1, 1.0, 2.0, 3.0)
    beam = struct.unpack_from(">BBH5f5fBBBB4B", data, 48)
    assert beam[:3] == (17, 3, 0x0102)  # 52 + 2 * 8 bytes = 17 words
    assert beam[3:8] == (2.0**33, 1e6, 70.0, 1000.0, 1.5)
    assert beam[8:13] == (0.5, 1.0, -0.25, 0.75, 50.0)
    assert beam[13:] == (4, 2, 1, 1, 1, 2, 3, 4)
    assert struct.unpack_from(">3HBB3HBB", data, 100) == (20, 21, 22, 1, 3, 20, 21, 23, 1, 3)
    assert struct.unpack_from(">BBH", data, 116) == (13, 4, 0x0102)  # the second beam
    assert struct.unpack_from(">BBHHBB", data, 168) == (5, 0, 0, 7, 1, 2)  # system 2
    back = decode(data)
    assert back == pdu
    assert back.systems[0].beams[0].track_jam_data == systems[0].beams[0].track_jam_data
    assert [s.system_data_length for s in back.systems] == [35, 5]
    assert back.systems[0].beams[1]._replace(beam_data_length=None) == systems[0].beams[1]


def test_emission_data_lengths_above_255_words_are_zero_and_given_ones_are_sent() -> None:
    many = EmissionSystem(beams=(_beam(0),) * 20)  # 20 + 20 * 52 bytes = 265 words
    data = encode(ElectromagneticEmissionPdu(systems=[many]))
    assert data[28] == 0
    given = EmissionSystem(beams=(_beam(1, beam_data_length=99),), system_data_length=7)
    data = encode(ElectromagneticEmissionPdu(systems=[given]))
    assert (data[28], data[48]) == (7, 99)
    assert decode(data).systems == (given,)


@pytest.mark.parametrize(
    ("field", "value"),
    [("location", Vector3Float(float("nan"), 0.0, 0.0)),
     ("beams", (_beam(0, beam_data=BeamData(float("inf"))),))],
)
def test_emission_refuses_non_finite_values_both_ways(field: str, value: Any) -> None:
    with pytest.raises(errors.EncodeError):
        ElectromagneticEmissionPdu(systems=[EmissionSystem()._replace(**{field: value})])
    system = EmissionSystem(beams=(_beam(0),))
    good = bytearray(encode(ElectromagneticEmissionPdu(systems=[system])))
    offset = 36 if field == "location" else 72
    good[offset : offset + 4] = struct.pack(">f", float("nan"))
    with pytest.raises(errors.NonFiniteValue):
        decode(bytes(good))


def test_emission_counts_that_run_past_the_pdu_are_truncated() -> None:
    system = EmissionSystem(beams=(_beam(1),))
    data = bytearray(encode(ElectromagneticEmissionPdu(systems=[system])))
    for offset in (25, 29, 48 + 45):  # number of systems, of beams, of targets
        bad = bytearray(data)
        bad[offset] += 1
        with pytest.raises(errors.TruncatedPdu):
            decode(bytes(bad))


def test_designator_layout() -> None:
    pdu = DesignatorPdu(
        designating_entity_id=EntityId(1, 2, 3),
        code_name=0x0A0B,
        designated_entity_id=EntityId(4, 5, 6),
        designator_code=0x0C0D,
        designator_power=1.5,
        designator_wavelength=1.064,
        designator_spot_wrt_designated_entity=Vector3Float(0.5, -0.5, 2.0),
        designator_spot_location=Vector3Double(1.0, 2.0, 3.0),
        dead_reckoning_algorithm=4,
        entity_linear_acceleration=Vector3Float(-1.0, 0.0, 9.75),
    )
    data = encode(pdu)
    assert _ids(data, 12) == (1, 2, 3) and _ids(data, 20) == (4, 5, 6)
    assert struct.unpack_from(">H", data, 18) == (0x0A0B,)
    assert struct.unpack_from(">H2f3f3dB3x3f", data, 26) == (
        0x0C0D, 1.5, struct.unpack(">f", struct.pack(">f", 1.064))[0], 0.5, -0.5, 2.0,
        1.0, 2.0, 3.0, 4, -1.0, 0.0, 9.75,
    )
    assert decode(data) == pdu


def test_transmitter_layout_and_its_three_variable_parts() -> None:
    pattern = BeamAntennaPattern(EulerAngles(0.5, 0.25, 0.0), 0.125, 0.375, 1, 1.0, 2.0, 0.5)
    records = [VariableRecord(3000, b"\x01\x02"), VariableRecord(7, bytes(range(4)))]
    pdu = TransmitterPdu(
        radio_reference_id=EntityId(1677, 1678, 169),
        radio_number=1,
        radio_entity_type=EntityType(7, 1, 225, 1, 2, 3, 4),
        transmit_state=2,
        input_source=3,
        antenna_location=Vector3Double(1.0, 2.0, 3.0),
        relative_antenna_location=Vector3Float(4.0, 5.0, 6.0),
        antenna_pattern_type=BEAM_ANTENNA_PATTERN,
        frequency=10_000_000_000,
        transmit_frequency_bandwidth=20000.0,
        power=35.0,
        modulation_type=ModulationType(0x8000, 1, 2, 3),
        crypto_system=4,
        crypto_key_id=0x8005,
        modulation_parameters=bytes(range(8)),
        antenna_pattern=beam_antenna_pattern(pattern),
        variable_transmitter_parameters=records,
    )
    data = encode(pdu)
    assert len(data) == 104 + 8 + 40 + 8 + 16
    assert _ids(data, 12) == (1677, 1678, 169)
    assert struct.unpack_from(">HBBHBBBBBBH", data, 18) == (1, 7, 1, 225, 1, 2, 3, 4, 2, 3, 2)
    assert struct.unpack_from(">3d3fHHQ2f4HHHB3x", data, 32) == (
        1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 1, 40, 10_000_000_000, 20000.0, 35.0,
        0x8000, 1, 2, 3, 4, 0x8005, 8,
    )
    assert data[104:112] == bytes(range(8))
    assert struct.unpack_from(">3f2fB3x3f4x", data, 112) == (
        0.5, 0.25, 0.0, 0.125, 0.375, 1, 1.0, 2.0, 0.5
    )
    # Variable Transmitter Parameters: type, length in octets (padded to 64 bits), fields
    assert struct.unpack_from(">IH2s", data, 152) == (3000, 8, b"\x01\x02")
    assert struct.unpack_from(">IH10s", data, 160) == (7, 16, bytes(range(4)) + bytes(6))
    back = decode(data)
    assert back == pdu
    assert back.beam_pattern == pattern
    assert back.variable_transmitter_parameters == (
        VariableRecord(3000, b"\x01\x02"), VariableRecord(7, bytes(range(4)) + bytes(6))
    )
    assert TransmitterPdu().beam_pattern is None


@pytest.mark.parametrize(("offset", "error"), [(100, errors.TruncatedPdu),
                                                (71, errors.TruncatedPdu),
                                                (31, errors.TruncatedPdu)])
def test_transmitter_lengths_that_run_past_the_pdu(offset: int, error: type) -> None:
    data = bytearray(encode(TransmitterPdu()))
    data[offset] = 1  # a modulation parameter octet, a pattern octet or a record
    with pytest.raises(error):
        decode(bytes(data))


def test_variable_record_shorter_than_its_head_is_a_length_mismatch() -> None:
    data = bytearray(encode(TransmitterPdu(variable_transmitter_parameters=[VariableRecord(1)])))
    data[108:110] = struct.pack(">H", 4)
    with pytest.raises(errors.LengthMismatch):
        decode(bytes(data))


def test_receiver_layout() -> None:
    pdu = ReceiverPdu(
        radio_reference_id=EntityId(1, 2, 3),
        radio_number=4,
        receiver_state=2,
        received_power=-80.5,
        transmitter_radio_reference_id=EntityId(5, 6, 7),
        transmitter_radio_number=8,
    )
    data = encode(pdu)
    assert struct.unpack_from(">3HHHHf3HH", data, 12) == (1, 2, 3, 4, 2, 0, -80.5, 5, 6, 7, 8)
    assert decode(data) == pdu


def test_iff_layer_1_layout_and_the_layers_after_it() -> None:
    pdu = IffPdu(
        emitting_entity_id=EntityId(1, 2, 3),
        event_id=EventId(4, 5, 6),
        relative_antenna_location=Vector3Float(0.5, 1.0, -2.0),
        system_id=SystemIdentifier(1, 2, 3, 0x41),
        system_designator=7,
        system_specific_data=8,
        system_status=0x8F,
        data_field_1=9,
        data_field_2=10,
        parameter_1=0x2001,
        parameter_2=0x2002,
        parameter_3=0x2003,
        parameter_4=0x2004,
        parameter_5=0x2005,
        parameter_6=0x2006,
        layers=[IffLayer(2, 1, b"\xaa" * 8), IffLayer(5, 0, b"")],
    )
    data = encode(pdu)
    assert len(data) == 60 + 12 + 4
    assert _ids(data, 12) == (1, 2, 3) and _ids(data, 18) == (4, 5, 6)
    assert struct.unpack_from(">3fHHBBBB", data, 24) == (0.5, 1.0, -2.0, 1, 2, 3, 0x41, 7, 8)
    # Fundamental Operational Data: Information Layers says layers 1, 2 and 5 (bits 1, 2, 5)
    assert struct.unpack_from(">4B6H", data, 44) == (0x8F, 9, 0b100110, 10, *range(0x2001, 0x2007))
    assert struct.unpack_from(">BBH", data, 60) == (2, 1, 12) and data[64:72] == b"\xaa" * 8
    assert struct.unpack_from(">BBH", data, 72) == (5, 0, 4)
    back = decode(data)
    assert back == pdu and back.layers == pdu.layers
    assert back.replace(parameter_6=1).information_layers == 0b100110


def test_iff_information_layers() -> None:
    assert IffPdu().information_layers == LAYER_1_PRESENT
    assert IffPdu(information_layers=0).information_layers == 0  # a sender's own bits kept
    assert IffPdu(information_layers=1).replace().information_layers == 1
    for bad in ({"information_layers": 0b110}, {"layers": [IffLayer(1)]},
                {"layers": [IffLayer(3), IffLayer(2)]}, {"layers": [IffLayer(2, 0, bytes(70000))]}):
        with pytest.raises(errors.EncodeError):
            IffPdu(**bad)
    data = bytearray(encode(IffPdu(layers=[IffLayer(2, 0, b"abcd")])))
    data[46] = 0b1110  # says layer 3 follows too, which is not there
    with pytest.raises(errors.TruncatedPdu):
        decode(bytes(data))
    data[46] = 0b0110
    data[62:64] = struct.pack(">H", 3)
    with pytest.raises(errors.LengthMismatch):
        decode(bytes(data))


@pytest.mark.parametrize("cls", list(FIXED_SIZES), ids=lambda c: c.__name__)
def test_round_trip_through_bytes_and_json(cls: type) -> None:
    @given(KWARGS[cls])
    @SETTINGS
    def check(kwargs: dict[str, Any]) -> None:
        pdu = cls(**kwargs)
        data = encode(pdu)
        back = decode(data)
        assert back == pdu and encode(back) == data
        for name, value in kwargs.items():
            if name != "header":
                assert getattr(back, name) == value, name
        assert cls(**back.fields()) == pdu
        assert pdu_from_json(json.loads(json.dumps(pdu_to_json(pdu)))) == pdu

    check()


@pytest.mark.parametrize("cls", sorted(KWARGS, key=lambda c: c.PDU_TYPE), ids=lambda c: c.__name__)
def test_json_round_trip_of_every_standard_pdu(cls: type) -> None:
    """``dve pdu decode --json`` output fed to ``dve pdu encode --json`` gives the same PDU."""
    assert pdu_name(cls) in PDU_CLASSES

    @given(KWARGS[cls])
    @ps.hypothesis_settings(max_examples=15)
    def check(kwargs: dict[str, Any]) -> None:
        pdu = cls(**kwargs)
        assert pdu_from_json(json.loads(json.dumps(pdu_to_json(pdu)))) == pdu

    check()


def test_json_names_the_standard_fields() -> None:
    plain = pdu_to_json(ElectromagneticEmissionPdu(systems=[EmissionSystem(beams=(_beam(1),))]))
    beam = plain["systems"][0]["beams"][0]
    assert plain["pdu"] == "ElectromagneticEmission"
    assert beam["fundamental_parameter_data"]["effective_radiated_power"] == 70.0
    assert beam["track_jam_data"][0]["entity_id"] == {"site": 20, "application": 21, "entity": 22}


# --- raw PDUs from other software --------------------------------------------------------------


def test_electromagnetic_emission_from_open_dis_python() -> None:
    raw = (DATA / "ElectromagneticEmissionPdu-single-system.raw").read_bytes()
    pdu = decode(raw)
    assert isinstance(pdu, ElectromagneticEmissionPdu)
    assert pdu.header.protocol_version == 6 and pdu.header.length == len(raw) == 108
    assert (pdu.emitting_entity_id, pdu.event_id) == (EntityId(23, 1, 2), EventId(23, 1, 8))
    assert (pdu.state_update_indicator, pdu.number_of_systems) == (0, 1)
    (system,) = pdu.systems
    assert system.emitter_system == EmitterSystem(28665, 2, 1)  # Signaal SMART, early warning
    assert system.system_data_length == 20 and system.location == (0.0, 0.0, -0.0)
    (beam,) = system.beams
    assert (beam.beam_data_length, beam.beam_number, beam.beam_function) == (15, 1, 4)
    assert beam.fundamental_parameter_data.effective_radiated_power == 70000.0
    assert beam.beam_data.beam_azimuth_sweep == pytest.approx(3.14159265)
    assert beam.track_jam_data == (TrackJamData(EntityId(23, 1, 1), 0, 0),)
    assert encode(pdu) == raw
    # Its system padding holds 0x01f4 (not zero), so a rebuilt PDU differs there alone.
    rebuilt = encode(pdu.replace())
    assert rebuilt[30:32] == b"\0\0" and raw[30:32] == b"\x01\xf4"
    assert rebuilt[:30] + rebuilt[32:] == raw[:30] + raw[32:]


def test_transmitter_from_open_dis_python() -> None:
    raw = (DATA / "TransmitterPdu.raw").read_bytes()
    pdu = decode(raw)
    assert isinstance(pdu, TransmitterPdu)
    assert pdu.header.protocol_version == 6 and len(raw) == 104
    assert (pdu.radio_reference_id, pdu.radio_number) == (EntityId(1677, 1678, 169), 1)
    assert pdu.radio_entity_type == EntityType(7, 0, 0, 1, 0, 0, 0)
    assert (pdu.transmit_state, pdu.input_source) == (2, 0)
    assert (pdu.frequency, pdu.transmit_frequency_bandwidth, pdu.power) == (10**10, 20000.0, 35.0)
    assert pdu.modulation_parameters == pdu.antenna_pattern == b""
    assert encode(pdu.replace()) == raw  # canonical: rebuilt byte for byte


def test_dve_pdu_decode_reads_every_type_in_versions_5_to_7(tmp_path: Path) -> None:
    """A capture mixing the seven types in DIS 5, 6 and 7: no rejection, and the JSON that
    ``dve pdu decode --json`` prints encodes back to the same PDUs."""
    pdus = [
        cls(header=PduHeader(protocol_version=version))
        if cls is not ElectromagneticEmissionPdu
        else cls(header=PduHeader(protocol_version=version),
                 systems=[EmissionSystem(beams=(_beam(1),))])
        for version in (5, 6, 7)
        for cls in FIXED_SIZES
    ]
    capture = tmp_path / "mixed.pcap"
    capture.write_bytes(write_pcap([(1.0 + i, encode(p)) for i, p in enumerate(pdus)]))
    decoded = _dve("pdu", "decode", "--json", str(capture))
    assert decoded.returncode == 0, decoded.stderr
    lines = [json.loads(line) for line in decoded.stdout.splitlines()]
    summary = lines[-1]["summary"]
    assert summary["pdus"] == {pdu_name(cls): 3 for cls in FIXED_SIZES}
    assert summary["rejected"] == summary["warnings"] == {}
    jsonl = tmp_path / "decoded.jsonl"
    jsonl.write_text("\n".join(json.dumps(line) for line in lines[:-1]))
    raw = tmp_path / "again.bin"
    encoded = _dve("pdu", "encode", "--json", str(jsonl), "-o", str(raw))
    assert encoded.returncode == 0, encoded.stderr
    assert decode_datagram(raw.read_bytes()) == pdus


def _dve(*args: str) -> subprocess.CompletedProcess[bytes]:
    return subprocess.run([sys.executable, "-m", "dve", *args], capture_output=True, timeout=60)
