"""Entity State Update (type 67, Entity Information family), IEEE 1278.1-2012 §7.2.5.

The standard's lighter Entity State: only what changes (velocity, location, orientation,
appearance, variable parameters), without entity type, dead reckoning or marking. Some
simulators send it between full Entity States, so captures carry it. 72 bytes without
variable parameters, 16 more per Variable Parameter record (§6.2.94).

It goes through the scalar codec: the Entity State batch codec (``batch.py``) is for
type 1 only.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dve.protocol.header import PduType
from dve.protocol.header import ProtocolFamily as Family
from dve.protocol.layout import U8, U32, Count, Pad
from dve.protocol.pdu_base import Pdu
from dve.protocol.records import (
    EntityId,
    EulerAngles,
    VariableParameter,
    Vector3Double,
    Vector3Float,
)
from dve.protocol.tails import RecordList


class EntityStateUpdatePdu(Pdu):
    """Entity State Update (type 67), §7.2.5; field names as in :class:`EntityStatePdu`."""

    PDU_TYPE = PduType.ENTITY_STATE_UPDATE
    FAMILY = Family.ENTITY_INFORMATION
    FIELDS = (
        ("entity_id", EntityId),
        ("_pad", Pad(1)),
        ("number_of_variable_parameters", Count(U8, "variable_parameters")),
        ("linear_velocity", Vector3Float),
        ("location", Vector3Double),
        ("orientation", EulerAngles),
        ("appearance", U32),
    )
    TAILS = (("variable_parameters", RecordList(VariableParameter)),)

    if TYPE_CHECKING:
        entity_id: EntityId
        number_of_variable_parameters: int
        linear_velocity: Vector3Float
        location: Vector3Double
        orientation: EulerAngles
        appearance: int
        variable_parameters: tuple[VariableParameter, ...]


__all__ = ["EntityStateUpdatePdu"]
