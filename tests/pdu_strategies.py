"""Hypothesis strategies for the fields of the standard DIS 7 PDUs, shared by the protocol tests.

One definition of what a field may hold keeps the codec, opendis and extension tests drawing
from the same values. Where a peer implementation cannot hold everything the standard allows
(opendis 1.0: whole-byte datums and signal data, an unsigned clock hour, ...), its tests pass
their narrower strategies through :class:`PduFields` instead of writing the PDUs out again.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

from dve.protocol import emission_records, pdus, pdus_emission, pdus_radio, pdus_warfare, records
from dve.protocol.header import PduHeader

T = TypeVar("T")
Kwargs = dict[str, Any]


def hypothesis_settings(max_examples: int) -> settings:
    """Settings for the PDU property tests: no deadline, since the shared machine is slow."""
    return settings(
        max_examples=max_examples, deadline=None, suppress_health_check=[HealthCheck.too_slow]
    )


def tuples_of(strategy: st.SearchStrategy[T], max_size: int) -> st.SearchStrategy[tuple[T, ...]]:
    """Tuples, as decoded PDUs hold their repeated records."""
    return st.lists(strategy, max_size=max_size).map(tuple)


# --- primitives and records ---------------------------------------------------------------

u8 = st.integers(0, 0xFF)
u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFF_FFFF)
i32 = st.integers(-(2**31), 2**31 - 1)
#: Floats that a 32-bit field holds exactly, so that the round trip is exact.
f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
f64 = st.floats(allow_nan=False, allow_infinity=False)

entity_ids = st.builds(records.EntityId, u16, u16, u16)
event_ids = st.builds(records.EventId, u16, u16, u16)
entity_types = st.builds(records.EntityType, u8, u8, u16, u8, u8, u8, u8)
vec3f = st.builds(records.Vector3Float, f32, f32, f32)
vec3d = st.builds(records.Vector3Double, f64, f64, f64)
eulers = st.builds(records.EulerAngles, f32, f32, f32)
dead_reckonings = st.builds(
    records.DeadReckoningParameters, u8, st.binary(min_size=15, max_size=15), vec3f, vec3f
)
#: Markings: up to 11 Latin-1 characters without NUL (NUL ends the text on the wire).
marking_texts = st.text(st.characters(min_codepoint=1, max_codepoint=255), max_size=11)
markings = st.builds(records.EntityMarking, u8, marking_texts)
variable_parameters = st.builds(records.VariableParameter, u8, st.binary(min_size=15, max_size=15))
clock_times = st.builds(records.ClockTime, i32, u32)
fixed_datums = st.builds(records.FixedDatum, u32, u32)
#: Every header field a PDU carries through the codec, other protocol versions included.
headers = st.builds(
    PduHeader,
    protocol_version=st.sampled_from([6, 7]),
    exercise_id=u8,
    timestamp=u32,
    pdu_status=u8,
    padding=u8,
)
#: Headers with only the fields a sender sets; version and padding keep their defaults.
plain_headers = st.builds(
    lambda exercise, stamp, status: PduHeader(
        exercise_id=exercise, timestamp=stamp, pdu_status=status
    ),
    u8,
    u32,
    u8,
)


@st.composite
def bit_strings(draw: Any, max_bytes: int = 24) -> tuple[bytes, int]:
    """Bytes and a bit length that need exactly those bytes (often not whole bytes)."""
    size = draw(st.integers(0, max_bytes))
    value = draw(st.binary(min_size=size, max_size=size))
    bits = 8 * size - (draw(st.integers(0, 7)) if size else 0)
    return value, bits


@st.composite
def variable_datums(draw: Any) -> records.VariableDatum:
    value, bits = draw(bit_strings())
    return records.VariableDatum(draw(u32), value, bits)


@st.composite
def record_sets(draw: Any) -> records.RecordSet:
    length = draw(st.integers(0, 70))
    count = draw(st.integers(0, 6))
    size = (length * count + 7) // 8
    values = draw(st.binary(min_size=size, max_size=size))
    return records.RecordSet(draw(u32), draw(u32), length, count, values)


@st.composite
def signal_data(draw: Any) -> Kwargs:
    value, bits = draw(bit_strings(max_bytes=40))
    return {"data": value, "data_length": bits}


# --- whole PDUs ---------------------------------------------------------------------------


@dataclass(frozen=True)
class PduFields:
    """The field strategies in which a peer implementation may hold less than the standard."""

    headers: st.SearchStrategy[PduHeader]
    clock_times: st.SearchStrategy[records.ClockTime]
    variable_parameters: st.SearchStrategy[Sequence[records.VariableParameter]]
    fixed_datums: st.SearchStrategy[Sequence[records.FixedDatum]]
    variable_datums: st.SearchStrategy[Sequence[records.VariableDatum]]
    #: The Signal PDU's data keywords: one strategy that draws ``data`` and ``data_length``
    #: together (any bit length), or one strategy per keyword (``data`` alone: whole bytes,
    #: the bit length left at its default).
    signal_data: st.SearchStrategy[Kwargs] | dict[str, st.SearchStrategy[Any]]
    #: Whether the Transfer Ownership PDU (type 35) is included.
    transfer_ownership: bool = True
    #: Whether the Warfare, Distributed Emission and Radio PDUs of issue 17 (Fire,
    #: Detonation, Electromagnetic Emission, Designator, Transmitter, Receiver, IFF) are
    #: included; tests/test_opendis_emission_radio.py checks those against opendis.
    warfare_emission_radio: bool = True


#: Everything the standard allows, within sizes that keep the examples quick.
STANDARD_FIELDS = PduFields(
    headers=headers,
    clock_times=clock_times,
    variable_parameters=tuples_of(variable_parameters, 6),
    fixed_datums=tuples_of(fixed_datums, 5),
    variable_datums=tuples_of(variable_datums(), 5),
    signal_data=signal_data(),
)


def pdu_kwargs(fields: PduFields = STANDARD_FIELDS) -> dict[type, st.SearchStrategy[Kwargs]]:
    """Keyword-argument strategies for every standard PDU class that ``fields`` includes."""
    request = {
        "header": fields.headers,
        "originating_id": entity_ids,
        "receiving_id": entity_ids,
    }
    datum_records = {
        **request,
        "fixed_datums": fields.fixed_datums,
        "variable_datums": fields.variable_datums,
    }
    datums = {**datum_records, "request_id": u32}
    signal = {
        "header": fields.headers,
        "entity_id": entity_ids,
        "radio_number": u16,
        "encoding_scheme": u16,
        "tdl_type": u16,
        "sample_rate": u32,
        "samples": u16,
    }
    kwargs: dict[type, st.SearchStrategy[Kwargs]] = {
        pdus.EntityStatePdu: st.fixed_dictionaries(
            {
                "header": fields.headers,
                "entity_id": entity_ids,
                "force_id": u8,
                "entity_type": entity_types,
                "alternative_entity_type": entity_types,
                "linear_velocity": vec3f,
                "location": vec3d,
                "orientation": eulers,
                "appearance": u32,
                "dead_reckoning": dead_reckonings,
                "marking": markings,
                "capabilities": u32,
                "variable_parameters": fields.variable_parameters,
            }
        ),
        pdus.CollisionPdu: st.fixed_dictionaries(
            {
                "header": fields.headers,
                "issuing_entity_id": entity_ids,
                "colliding_entity_id": entity_ids,
                "event_id": event_ids,
                "collision_type": u8,
                "velocity": vec3f,
                "mass": f32,
                "location": vec3f,
            }
        ),
        pdus.CreateEntityPdu: st.fixed_dictionaries({**request, "request_id": u32}),
        pdus.RemoveEntityPdu: st.fixed_dictionaries({**request, "request_id": u32}),
        pdus.StartResumePdu: st.fixed_dictionaries(
            {
                **request,
                "real_world_time": fields.clock_times,
                "simulation_time": fields.clock_times,
                "request_id": u32,
            }
        ),
        pdus.StopFreezePdu: st.fixed_dictionaries(
            {
                **request,
                "real_world_time": fields.clock_times,
                "reason": u8,
                "frozen_behavior": u8,
                "request_id": u32,
            }
        ),
        pdus.AcknowledgePdu: st.fixed_dictionaries(
            {**request, "acknowledge_flag": u16, "response_flag": u16, "request_id": u32}
        ),
        pdus.SetDataPdu: st.fixed_dictionaries(datums),
        pdus.DataPdu: st.fixed_dictionaries(datums),
        pdus.ActionRequestPdu: st.fixed_dictionaries({**datums, "action_id": u32}),
        pdus.ActionResponsePdu: st.fixed_dictionaries({**datums, "request_status": u32}),
        pdus.DataQueryPdu: st.fixed_dictionaries(
            {
                **request,
                "request_id": u32,
                "time_interval": u32,
                "fixed_datum_ids": tuples_of(u32, 6),
                "variable_datum_ids": tuples_of(u32, 6),
            }
        ),
        pdus.EventReportPdu: st.fixed_dictionaries({**datum_records, "event_type": u32}),
        pdus.CommentPdu: st.fixed_dictionaries(datum_records),
        pdus.EntityStateUpdatePdu: st.fixed_dictionaries(
            {
                "header": fields.headers,
                "entity_id": entity_ids,
                "linear_velocity": vec3f,
                "location": vec3d,
                "orientation": eulers,
                "appearance": u32,
                "variable_parameters": fields.variable_parameters,
            }
        ),
    }
    if isinstance(fields.signal_data, dict):
        kwargs[pdus.SignalPdu] = st.fixed_dictionaries({**signal, **fields.signal_data})
    else:
        kwargs[pdus.SignalPdu] = st.tuples(st.fixed_dictionaries(signal), fields.signal_data).map(
            lambda parts: {**parts[0], **parts[1]}
        )
    if fields.transfer_ownership:
        kwargs[pdus.TransferOwnershipPdu] = st.fixed_dictionaries(
            {
                **request,
                "request_id": u32,
                "required_reliability_service": u8,
                "transfer_type": u8,
                "transfer_entity_id": entity_ids,
                "record_sets": tuples_of(record_sets(), 4),
            }
        )
    if fields.warfare_emission_radio:
        kwargs.update(warfare_emission_radio_kwargs(fields))
    return kwargs


# --- Warfare, Distributed Emission and Radio PDUs ------------------------------------------

u64 = st.integers(0, 2**64 - 1)
munition_descriptors = st.builds(pdus_warfare.MunitionDescriptor, entity_types, u16, u16, u16, u16)
#: Data lengths as a sender sets them: any byte (decoding keeps them as received).
data_lengths = u8
track_jams = st.builds(emission_records.TrackJamData, entity_ids, u8, u8)
emitter_beams = st.builds(
    emission_records.EmitterBeam,
    beam_number=u8,
    beam_parameter_index=u16,
    fundamental_parameter_data=st.builds(
        emission_records.EEFundamentalParameterData, f32, f32, f32, f32, f32
    ),
    beam_data=st.builds(emission_records.BeamData, f32, f32, f32, f32, f32),
    beam_function=u8,
    high_density_track_jam=u8,
    beam_status=u8,
    jamming_technique=st.builds(emission_records.JammingTechnique, u8, u8, u8, u8),
    track_jam_data=tuples_of(track_jams, 4),
    beam_data_length=data_lengths,
)
emission_systems = st.builds(
    emission_records.EmissionSystem,
    emitter_system=st.builds(emission_records.EmitterSystem, u16, u8, u8),
    location=vec3f,
    beams=tuples_of(emitter_beams, 3),
    system_data_length=data_lengths,
)
#: Variable transmitter parameter records as decoded: their data holds the 64-bit padding.
variable_records = st.builds(
    records.VariableRecord,
    u32,
    st.integers(0, 3).flatmap(lambda k: st.binary(min_size=2 + 8 * k, max_size=2 + 8 * k)),
)


@st.composite
def iff_layers(draw: Any) -> Kwargs:
    """Layers 2 to 7 in increasing order and an Information Layers byte that names them."""
    numbers = sorted(draw(st.sets(st.integers(2, 7), max_size=3)))
    layers = tuple(
        emission_records.IffLayer(n, draw(u8), draw(st.binary(max_size=12))) for n in numbers
    )
    own_bits = draw(st.integers(0, 3))  # bit 0 not used, bit 1 layer 1 present
    return {"layers": layers, "information_layers": own_bits | sum(1 << n for n in numbers)}


def warfare_emission_radio_kwargs(fields: PduFields) -> dict[type, st.SearchStrategy[Kwargs]]:
    """Keyword-argument strategies for the Fire, Detonation, Electromagnetic Emission,
    Designator, Transmitter, Receiver and IFF PDUs."""
    warfare = {
        "header": fields.headers,
        "target_entity_id": entity_ids,
        "event_id": event_ids,
        "location_in_world_coordinates": vec3d,
        "descriptor": munition_descriptors,
        "velocity": vec3f,
    }
    radio = {"header": fields.headers, "radio_reference_id": entity_ids, "radio_number": u16}
    iff = {
        "header": fields.headers,
        "emitting_entity_id": entity_ids,
        "event_id": event_ids,
        "relative_antenna_location": vec3f,
        "system_id": st.builds(emission_records.SystemIdentifier, u16, u16, u8, u8),
        "system_designator": u8,
        "system_specific_data": u8,
        "system_status": u8,
        "data_field_1": u8,
        "data_field_2": u8,
        **{f"parameter_{i}": u16 for i in range(1, 7)},
    }
    return {
        pdus_warfare.FirePdu: st.fixed_dictionaries(
            {
                **warfare,
                "firing_entity_id": entity_ids,
                "munition_expendable_id": entity_ids,
                "fire_mission_index": u32,
                "range": f32,
            }
        ),
        pdus_warfare.DetonationPdu: st.fixed_dictionaries(
            {
                **warfare,
                "source_entity_id": entity_ids,
                "exploding_entity_id": entity_ids,
                "location_in_entity_coordinates": vec3f,
                "detonation_result": u8,
                "variable_parameters": fields.variable_parameters,
            }
        ),
        pdus_emission.ElectromagneticEmissionPdu: st.fixed_dictionaries(
            {
                "header": fields.headers,
                "emitting_entity_id": entity_ids,
                "event_id": event_ids,
                "state_update_indicator": u8,
                "systems": tuples_of(emission_systems, 3),
            }
        ),
        pdus_emission.DesignatorPdu: st.fixed_dictionaries(
            {
                "header": fields.headers,
                "designating_entity_id": entity_ids,
                "code_name": u16,
                "designated_entity_id": entity_ids,
                "designator_code": u16,
                "designator_power": f32,
                "designator_wavelength": f32,
                "designator_spot_wrt_designated_entity": vec3f,
                "designator_spot_location": vec3d,
                "dead_reckoning_algorithm": u8,
                "entity_linear_acceleration": vec3f,
            }
        ),
        pdus_radio.TransmitterPdu: st.fixed_dictionaries(
            {
                **radio,
                "radio_entity_type": entity_types,
                "transmit_state": u8,
                "input_source": u8,
                "antenna_location": vec3d,
                "relative_antenna_location": vec3f,
                "antenna_pattern_type": u16,
                "frequency": u64,
                "transmit_frequency_bandwidth": f32,
                "power": f32,
                "modulation_type": st.builds(pdus_radio.ModulationType, u16, u16, u16, u16),
                "crypto_system": u16,
                "crypto_key_id": u16,
                "modulation_parameters": st.binary(max_size=24),
                "antenna_pattern": st.binary(max_size=48),
                "variable_transmitter_parameters": tuples_of(variable_records, 3),
            }
        ),
        pdus_radio.ReceiverPdu: st.fixed_dictionaries(
            {
                **radio,
                "receiver_state": u16,
                "received_power": f32,
                "transmitter_radio_reference_id": entity_ids,
                "transmitter_radio_number": u16,
            }
        ),
        pdus_emission.IffPdu: st.tuples(st.fixed_dictionaries(iff), iff_layers()).map(
            lambda parts: {**parts[0], **parts[1]}
        ),
    }
