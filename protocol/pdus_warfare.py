"""The Warfare family's Fire and Detonation PDUs (IEEE 1278.1-2012 §7.3).

Sizes without variable parts: Fire 96, Detonation 104 (+16 per variable parameter).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple

from dve.protocol.header import PduType
from dve.protocol.header import ProtocolFamily as Family
from dve.protocol.layout import F32, U8, U16, U32, Count, Pad, record
from dve.protocol.pdu_base import Pdu
from dve.protocol.records import (
    EntityId,
    EntityType,
    EventId,
    VariableParameter,
    Vector3Double,
    Vector3Float,
)
from dve.protocol.tails import RecordList


@record(
    ("munition_type", EntityType),
    ("warhead", U16),
    ("fuse", U16),
    ("quantity", U16),
    ("rate", U16),
)
class MunitionDescriptor(NamedTuple):
    """Munition Descriptor record (§6.2.19.2): what was fired, its warhead and fuse
    (SISO-REF-010 UIDs 60 and 61), how many rounds and at what rate (rounds per minute).

    The Expendable and Explosion Descriptors (§6.2.19.4, §6.2.19.3) share its 16 bytes;
    dve reads every descriptor in this form, as Wireshark and opendis do.
    """

    munition_type: EntityType = EntityType()
    warhead: int = 0
    fuse: int = 0
    quantity: int = 0
    rate: int = 0


class FirePdu(Pdu):
    """Fire (type 2): a weapon or expendable was fired or launched (§7.3.2)."""

    PDU_TYPE = PduType.FIRE
    FAMILY = Family.WARFARE
    FIELDS = (
        ("firing_entity_id", EntityId),
        ("target_entity_id", EntityId),
        ("munition_expendable_id", EntityId),
        ("event_id", EventId),
        ("fire_mission_index", U32),
        ("location_in_world_coordinates", Vector3Double),
        ("descriptor", MunitionDescriptor),
        ("velocity", Vector3Float),
        ("range", F32),
    )

    if TYPE_CHECKING:
        firing_entity_id: EntityId
        target_entity_id: EntityId
        munition_expendable_id: EntityId
        event_id: EventId
        fire_mission_index: int
        location_in_world_coordinates: Vector3Double
        descriptor: MunitionDescriptor
        velocity: Vector3Float
        range: float


class DetonationPdu(Pdu):
    """Detonation (type 3): a munition or expendable detonated or hit, or an explosion
    that no munition caused (§7.3.3)."""

    PDU_TYPE = PduType.DETONATION
    FAMILY = Family.WARFARE
    FIELDS = (
        ("source_entity_id", EntityId),
        ("target_entity_id", EntityId),
        ("exploding_entity_id", EntityId),
        ("event_id", EventId),
        ("velocity", Vector3Float),
        ("location_in_world_coordinates", Vector3Double),
        ("descriptor", MunitionDescriptor),
        ("location_in_entity_coordinates", Vector3Float),
        ("detonation_result", U8),
        ("number_of_variable_parameters", Count(U8, "variable_parameters")),
        ("_pad", Pad(2)),
    )
    TAILS = (("variable_parameters", RecordList(VariableParameter)),)

    if TYPE_CHECKING:
        source_entity_id: EntityId
        target_entity_id: EntityId
        exploding_entity_id: EntityId
        event_id: EventId
        velocity: Vector3Float
        location_in_world_coordinates: Vector3Double
        descriptor: MunitionDescriptor
        location_in_entity_coordinates: Vector3Float
        detonation_result: int
        number_of_variable_parameters: int
        variable_parameters: tuple[VariableParameter, ...]


__all__ = ["DetonationPdu", "FirePdu", "MunitionDescriptor"]
