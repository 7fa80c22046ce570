"""DIS 7 records (IEEE 1278.1-2012 §6.2) as immutable NamedTuples with wire layouts.

Field names follow the standard in snake case, so ``pdu.entity_id.site`` and
``pdu.location.x`` read as the standard's text does.
"""

from __future__ import annotations

import struct
from typing import NamedTuple

from dve.protocol.enums import DeadReckoningAlgorithm
from dve.protocol.layout import F32, F64, I32, U8, U16, U32, Pad, Text, raw, record


@record(("site", U16), ("application", U16), ("entity", U16))
class EntityId(NamedTuple):
    """Entity Identifier (§6.2.28): site, application, entity number."""

    site: int = 0
    application: int = 0
    entity: int = 0


@record(("site", U16), ("application", U16), ("event_number", U16))
class EventId(NamedTuple):
    """Event Identifier (§6.2.34), used by Collision PDUs."""

    site: int = 0
    application: int = 0
    event_number: int = 0


@record(
    ("kind", U8),
    ("domain", U8),
    ("country", U16),
    ("category", U8),
    ("subcategory", U8),
    ("specific", U8),
    ("extra", U8),
    packed=True,
)
class EntityType(NamedTuple):
    """Entity Type (§6.2.30), the SISO-REF-010 seven-part enumeration."""

    kind: int = 0
    domain: int = 0
    country: int = 0
    category: int = 0
    subcategory: int = 0
    specific: int = 0
    extra: int = 0


@record(("x", F32), ("y", F32), ("z", F32))
class Vector3Float(NamedTuple):
    """Single-precision vector: velocities, accelerations, entity coordinates."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0


@record(("x", F64), ("y", F64), ("z", F64))
class Vector3Double(NamedTuple):
    """Double-precision world location (§6.2.96)."""

    x: float = 0.0
    y: float = 0.0
    z: float = 0.0


@record(("psi", F32), ("theta", F32), ("phi", F32))
class EulerAngles(NamedTuple):
    """Orientation as DIS Euler angles in radians (§6.2.32)."""

    psi: float = 0.0
    theta: float = 0.0
    phi: float = 0.0


@record(
    ("algorithm", U8),
    ("other_parameters", raw(15)),
    ("linear_acceleration", Vector3Float),
    ("angular_velocity", Vector3Float),
)
class DeadReckoningParameters(NamedTuple):
    """Dead Reckoning Parameters (§6.2.19); angular velocity is in body axes."""

    algorithm: int = DeadReckoningAlgorithm.STATIC
    other_parameters: bytes = bytes(15)
    linear_acceleration: Vector3Float = Vector3Float()
    angular_velocity: Vector3Float = Vector3Float()


@record(("character_set", U8), ("text", Text(11)))
class EntityMarking(NamedTuple):
    """Entity Marking (§6.2.29): character set (1 = ASCII) and 11 NUL-padded characters."""

    character_set: int = 1
    text: str = ""


@record(("record_type", U8), ("data", raw(15)))
class VariableParameter(NamedTuple):
    """Variable Parameter record (§6.2.94): a type byte and 15 bytes whose meaning it sets."""

    record_type: int = 0
    data: bytes = bytes(15)


#: Variable Parameter record type 0 (SISO-REF-010 UID 56): an articulated part.
ARTICULATED_PART = 0
#: Articulated part type metrics (SISO-REF-010 UID 58); a parameter type is class + metric.
AZIMUTH, ELEVATION, ROTATION = 11, 13, 15
#: The articulated part class of an avatar's head. SISO-REF-010's classes (UID 59) are
#: vehicle parts, none a life form's head; "Primary turret number 1" (4096) is the
#: documented class of the first part that turns on top of a body in azimuth, elevation
#: and rotation, which is what a head does on the shoulders, and tools that animate
#: articulated parts (and Wireshark, naming the type) know it.
HEAD_CLASS = 4096
HEAD_ELEVATION = HEAD_CLASS + ELEVATION
HEAD_ROTATION = HEAD_CLASS + ROTATION
#: The 15 bytes after an articulated part's record type: change indicator, attached-to
#: part (0: the entity itself), parameter type, value (float32) and 32 bits of padding.
_ARTICULATED = struct.Struct(">BHIf4x")


class ArticulatedPart(NamedTuple):
    """Articulated Part record (§6.2.94.2): what a Variable Parameter of type 0 means.

    ``change_indicator`` is the owner's count of this part's changes (mod 256), so that a
    receiver can tell a new articulation from a repeated one.
    """

    change_indicator: int = 0
    attached_to: int = 0
    parameter_type: int = 0
    value: float = 0.0

    def parameter(self) -> VariableParameter:
        return VariableParameter(ARTICULATED_PART, _ARTICULATED.pack(*self))

    @classmethod
    def of(cls, parameter: VariableParameter) -> ArticulatedPart | None:
        """The articulated part a record holds; None for other record types."""
        if parameter.record_type != ARTICULATED_PART:
            return None
        return cls(*_ARTICULATED.unpack(parameter.data))


def head_articulation(parameters: tuple[VariableParameter, ...]
                      ) -> tuple[float, float, int] | None:
    """An avatar's head (elevation, rotation in radians, change indicator) from an Entity
    State's records; None when it has none. Other records (another tool's turret, an
    attached part) are left alone; a missing metric reads as 0."""
    head = [0.0, 0.0]
    change = -1
    for parameter in parameters:
        part = ArticulatedPart.of(parameter)
        if part is None or part.attached_to or part.parameter_type not in _HEAD_METRICS:
            continue
        head[_HEAD_METRICS[part.parameter_type]] = part.value
        change = part.change_indicator
    return None if change < 0 else (head[0], head[1], change)


_HEAD_METRICS = {HEAD_ELEVATION: 0, HEAD_ROTATION: 1}


@record(("hour", I32), ("time_past_hour", U32))
class ClockTime(NamedTuple):
    """Clock Time (§6.2.14): hours since 1970 and a DIS timestamp past the hour."""

    hour: int = 0
    time_past_hour: int = 0


@record(("datum_id", U32), ("value", U32))
class FixedDatum(NamedTuple):
    """Fixed Datum record (§6.2.37): a 32-bit identifier and 32 bits of value."""

    datum_id: int = 0
    value: int = 0


class VariableDatum(NamedTuple):
    """Variable Datum record (§6.2.93): length in bits, value padded to 64 bits on the wire.

    ``length_bits`` may be smaller than ``8 * len(value)`` for values that are not whole
    bytes; ``None`` means all of ``value``.
    """

    datum_id: int = 0
    value: bytes = b""
    length_bits: int | None = None


class RecordSet(NamedTuple):
    """Record Set of a Record Specification (§6.2.73): values padded to 64 bits on the wire.

    ``record_length`` is the length of one record in bits; ``values`` holds
    ``record_count`` records back to back.
    """

    record_id: int = 0
    serial_number: int = 0
    record_length: int = 0
    record_count: int = 0
    values: bytes = b""


class VariableRecord(NamedTuple):
    """A record in the standard variable record format (§6.2.82): a 32-bit record type, a 16-bit
    length in octets, record-specific fields padded to 64 bits on the wire (the Transmitter
    PDU's Variable Transmitter Parameters, §6.2.95).

    ``data`` is what follows the 6-byte type and length; a decoded record keeps its padding
    in ``data``, so it re-encodes to the same bytes.
    """

    record_type: int = 0
    data: bytes = b""


__all__ = [
    "ARTICULATED_PART",
    "AZIMUTH",
    "ELEVATION",
    "HEAD_CLASS",
    "HEAD_ELEVATION",
    "HEAD_ROTATION",
    "ROTATION",
    "ArticulatedPart",
    "ClockTime",
    "DeadReckoningParameters",
    "EntityId",
    "EntityMarking",
    "EntityType",
    "EulerAngles",
    "EventId",
    "FixedDatum",
    "Pad",
    "RecordSet",
    "VariableDatum",
    "VariableParameter",
    "VariableRecord",
    "Vector3Double",
    "Vector3Float",
    "head_articulation",
]
