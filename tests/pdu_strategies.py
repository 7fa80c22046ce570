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

from dve.protocol import pdus, records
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
    datums = {
        **request,
        "request_id": u32,
        "fixed_datums": fields.fixed_datums,
        "variable_datums": fields.variable_datums,
    }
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
    return kwargs
