"""Wireshark's DIS dissector reads the Fire, Detonation, Electromagnetic Emission,
Designator, Transmitter, Receiver and IFF PDUs that dve writes (skipped without tshark).

Each PDU carries distinct values; tshark's ``-T fields`` output for the standard's fields
must give them back. Wireshark 4.0 names a few fields after DIS 6 (the beam status byte is
"Padding", the radio type's subcategory "Nomenclature Version"), but reads the same bytes.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from dve.protocol.emission_records import (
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
from dve.protocol.pcap import write_pcap
from dve.protocol.pdu_base import Pdu
from dve.protocol.pdus_emission import DesignatorPdu, ElectromagneticEmissionPdu, IffPdu
from dve.protocol.pdus_radio import ModulationType, ReceiverPdu, TransmitterPdu
from dve.protocol.pdus_warfare import DetonationPdu, FirePdu, MunitionDescriptor
from dve.protocol.records import (
    EntityId,
    EntityType,
    EventId,
    VariableParameter,
    VariableRecord,
    Vector3Double,
    Vector3Float,
)

TSHARK = shutil.which("tshark")
pytestmark = pytest.mark.skipif(TSHARK is None, reason="tshark is not installed")

DESCRIPTOR = MunitionDescriptor(EntityType(2, 9, 225, 1, 2, 3, 4), 1000, 1100, 3, 600)
BEAM = EmitterBeam(
    beam_number=3,
    beam_parameter_index=258,
    fundamental_parameter_data=EEFundamentalParameterData(2.0**33, 1e6, 70.0, 1000.0, 1.5),
    beam_data=BeamData(0.5, 1.0, -0.25, 0.75, 50.0),
    beam_function=4,
    high_density_track_jam=1,
    beam_status=1,
    jamming_technique=JammingTechnique(1, 2, 3, 4),
    track_jam_data=(
        TrackJamData(EntityId(20, 21, 22), 1, 3),
        TrackJamData(EntityId(20, 21, 23), 2, 4),
    ),
)

#: Each PDU with the tshark fields it must show and their values (all occurrences, in order).
CASES: list[tuple[Pdu, dict[str, list[float]]]] = [
    (
        FirePdu(
            firing_entity_id=EntityId(1, 2, 3),
            target_entity_id=EntityId(4, 5, 6),
            munition_expendable_id=EntityId(7, 8, 9),
            event_id=EventId(10, 11, 12),
            fire_mission_index=77,
            location_in_world_coordinates=Vector3Double(100.5, -2.25, 3.0),
            descriptor=DESCRIPTOR,
            velocity=Vector3Float(300.0, -1.5, 0.25),
            range=2500.0,
        ),
        {
            "dis.entity_id_site": [1, 4, 7],
            "dis.entity_id_entity": [3, 6, 9],
            "dis.event_number": [12],
            "dis.fire.mission_index": [77],
            "dis.fire.location.x": [100.5],
            "dis.fire.location.y": [-2.25],
            "dis.warhead": [1000],
            "dis.fuse": [1100],
            "dis.quality": [3],  # Wireshark's name for the descriptor's quantity
            "dis.rate": [600],
            "dis.linear_velocity.x": [300.0],
            "dis.range": [2500.0],
        },
    ),
    (
        DetonationPdu(
            source_entity_id=EntityId(1, 2, 3),
            target_entity_id=EntityId(4, 5, 6),
            exploding_entity_id=EntityId(7, 8, 9),
            event_id=EventId(10, 11, 12),
            velocity=Vector3Float(-5.0, 0.0, 0.0),
            location_in_world_coordinates=Vector3Double(4.0, 5.0, 6.0),
            descriptor=DESCRIPTOR,
            location_in_entity_coordinates=Vector3Float(0.5, 0.0, 0.0),
            detonation_result=5,
            variable_parameters=[VariableParameter(0, bytes(15)), VariableParameter(1, bytes(15))],
        ),
        {
            "dis.entity_id_site": [1, 4, 7],
            "dis.linear_velocity.x": [-5.0],
            "dis.detonation.location.z": [6.0],
            "dis.warhead": [1000],
            "dis.detonation.result": [5],
            "dis.num_articulation_params": [2],
            "dis.variable_parameter_type": [0, 1],
        },
    ),
    (
        ElectromagneticEmissionPdu(
            emitting_entity_id=EntityId(23, 1, 2),
            event_id=EventId(23, 1, 8),
            state_update_indicator=1,
            systems=[
                EmissionSystem(EmitterSystem(28665, 2, 1), Vector3Float(1.0, 2.0, 3.0), (BEAM,)),
                EmissionSystem(EmitterSystem(7, 1, 2)),
            ],
        ),
        {
            "dis.electromagnetic.num_emission_systems": [2],
            "dis.electromagnetic.emission.data_length": [22, 5],
            "dis.electromagnetic.emission.num_beams": [1, 0],
            "dis.electromagnetic.emitter.name": [28665, 7],
            "dis.electromagnetic.emission.function": [2, 1],
            "dis.electromagnetic.emission.emitter_id_number": [1, 2],
            "dis.electromagnetic.emission.location.z": [3.0, 0.0],
            "dis.em.beam.data_length": [17],
            "dis.em.beam.id_number": [3],
            "dis.em.beam.parameter_index": [258],
            "dis.em.fund.frequency": [2.0**33],
            "dis.em.fund.effective_radiated_power": [70.0],
            "dis.em.fund.pulse_repetition_freq": [1000.0],
            "dis.em.fund.beam.elevation_center": [-0.25],
            "dis.em.fund.beem.sweep_sync": [50.0],
            "dis.electromagnetic.emission.beam.function": [4],
            "dis.track_jam.num_targ": [2],
            "dis.track_jam.high_density": [1],
            "dis.jamming_mode_seq": [0x01020304],
            "dis.entity_id_entity": [2, 22, 23],
            "dis.emitter_id": [1, 2],
            "dis.beam_id": [3, 4],
        },
    ),
    (
        DesignatorPdu(
            designating_entity_id=EntityId(1, 2, 3),
            code_name=3,
            designated_entity_id=EntityId(4, 5, 6),
            designator_code=5,
            designator_power=1.5,
            designator_wavelength=1.0,
            designator_spot_wrt_designated_entity=Vector3Float(0.5, -0.5, 2.0),
            designator_spot_location=Vector3Double(1.0, 2.0, 3.0),
            dead_reckoning_algorithm=4,
        ),
        {
            "dis.entity_id_site": [1, 4],
            "dis.designator_code_name": [3],
            "dis.designator_designator_code": [5],
            "dis.designator_power": [1.5],
            "dis.designator_wavelength": [1.0],
            "dis.designator_spot_with_respect_to_designated_entity.y": [-0.5],
            "dis.designator_spot_location.z": [3.0],
        },
    ),
    (
        TransmitterPdu(
            radio_reference_id=EntityId(1677, 1678, 169),
            radio_number=1,
            radio_entity_type=EntityType(7, 1, 225, 1, 2, 3, 4),
            transmit_state=2,
            input_source=3,
            antenna_location=Vector3Double(10.0, 20.0, 30.0),
            relative_antenna_location=Vector3Float(1.0, 2.0, 3.0),
            frequency=10_000_000_000,
            transmit_frequency_bandwidth=20000.0,
            power=35.0,
            modulation_type=ModulationType(0, 1, 2, 0),
            crypto_system=4,
            crypto_key_id=5,
            modulation_parameters=bytes(range(8)),
            variable_transmitter_parameters=[VariableRecord(3000, b"ab")],
        ),
        {
            "dis.entity_id_site": [1677],
            "dis.radio.radio_id": [1],
            "dis.radio.transmit_state": [2],
            "dis.radio.input_source": [3],
            "dis.antenna_location.z": [30.0],
            "dis.rel_antenna_location.y": [2.0],
            "dis.radio.frequency": [10_000_000_000],
            "dis.transmit_freq_bandwidth": [20000.0],
            "dis.transmit_power": [35.0],
            "dis.radio.mod_type.major": [1],
            "dis.modulation_detail": [2],
            "dis.radio.crypto_system": [4],
            "dis.radio.encryption_key.id": [5],
            "dis.radio.mod_param.length": [8],
            "dis.radio.antenna_pattern_length": [0],
        },
    ),
    (
        ReceiverPdu(
            radio_reference_id=EntityId(1, 2, 3),
            radio_number=4,
            receiver_state=2,
            received_power=-80.5,
            transmitter_radio_reference_id=EntityId(5, 6, 7),
            transmitter_radio_number=8,
        ),
        {
            "dis.entity_id_site": [1, 5],
            "dis.entity_id_entity": [3, 7],
            "dis.radio.radio_id": [4],
            "dis.radio.receive_state": [2],
            "dis.receive_power": [-80.5],
            "dis.radio.transmitter_radio_id": [8],
        },
    ),
    (
        IffPdu(
            emitting_entity_id=EntityId(1, 2, 3),
            event_id=EventId(4, 5, 6),
            relative_antenna_location=Vector3Float(0.5, 1.0, -2.0),
            system_id=SystemIdentifier(1, 2, 3, 0),
            system_designator=7,
            system_specific_data=8,
            system_status=1,
            parameter_1=0x2001,
            parameter_6=6,
        ),
        {
            "dis.entity_id_site": [1],
            "dis.event_number": [6],
            "dis.iff.system_type": [1],
            "dis.iff.system_name": [2],
            "dis.iff.system_mode": [3],
            "dis.iff.system_designator": [7],
            "dis.iff.system_specific_data": [8],
            "dis.iff.information_layers": [2],  # layer 1 present
            "dis.iff.parameter_1": [0x2001],
            "dis.iff.parameter_6": [6],
        },
    ),
]


def tshark_values(capture: Path, fields: list[str]) -> list[dict[str, list[float]]]:
    """Each frame's values of ``fields`` as numbers (tshark joins repeats with commas)."""
    args = [TSHARK, "-r", str(capture), "-T", "fields", "-E", "separator=|"]
    for field in fields:
        args += ["-e", field]
    done = subprocess.run(args, capture_output=True, text=True, timeout=60, check=True)
    return [
        {f: [float(int(x, 0)) if x.startswith("0x") else float(x) for x in v.split(",") if x]
         for f, v in zip(fields, line.split("|"), strict=True)}
        for line in done.stdout.splitlines()
    ]


@pytest.mark.parametrize(("pdu", "expected"), CASES, ids=lambda c: type(c).__name__)
def test_wireshark_reads_the_fields(tmp_path: Path, pdu: Pdu, expected: dict) -> None:
    capture = tmp_path / "one.pcap"
    capture.write_bytes(write_pcap([(1.0, pdu.encode())]))
    fields = ["dis.pdu_type", "dis.pdu_length", *expected]
    (row,) = tshark_values(capture, fields)
    assert row["dis.pdu_type"] == [pdu.header.pdu_type]
    assert row["dis.pdu_length"] == [pdu.header.length]
    # tshark prints floats to 6 significant digits
    assert {f: row[f] for f in expected} == {
        f: pytest.approx(values, rel=1e-6) for f, values in expected.items()
    }


def test_variable_parts_are_not_malformed(tmp_path: Path) -> None:
    pdus = [pdu for pdu, _ in CASES] + [IffPdu(layers=[IffLayer(2, 1, bytes(24))])]
    capture = tmp_path / "all.pcap"
    capture.write_bytes(write_pcap([(1.0 + i, p.encode()) for i, p in enumerate(pdus)]))
    expert = subprocess.run(
        [TSHARK, "-r", str(capture), "-z", "expert,warn", "-q"],
        capture_output=True, text=True, timeout=60, check=True,
    )
    assert "Malformed" not in expert.stdout, expert.stdout
    mod = subprocess.run(
        [TSHARK, "-r", str(capture), "-T", "fields", "-e", "dis.radio.mod_param.all"],
        capture_output=True, text=True, timeout=60, check=True,
    )
    assert "0001020304050607" in mod.stdout.split()
