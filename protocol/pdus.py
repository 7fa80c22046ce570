"""The standard DIS 7 PDUs dve speaks, each declared by its wire layout.

Sizes without variable parts (checked by the tests): Entity State 144 (+16 per
variable parameter), Collision 60, Create/Remove Entity 28, Start/Resume 44,
Stop/Freeze 40, Acknowledge 32, Set Data/Data 40, Signal 32 (+ data padded to
32 bits), Transfer Ownership 40 (+ record sets).

``STANDARD_PDUS`` also registers the PDUs declared beside this module: Action Request /
Response, Data Query, Event Report and Comment (``pdus_simman.py``) and Entity State
Update (``pdus_entity_update.py``); Fire and Detonation (``pdus_warfare.py``);
Electromagnetic Emission, Designator and IFF (``pdus_emission.py``); Transmitter and
Receiver (``pdus_radio.py``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dve.protocol.header import PduType
from dve.protocol.header import ProtocolFamily as Family
from dve.protocol.layout import F32, U8, U16, U32, Count, Pad
from dve.protocol.pdu_base import Pdu
from dve.protocol.pdus_emission import DesignatorPdu, ElectromagneticEmissionPdu, IffPdu
from dve.protocol.pdus_entity_update import EntityStateUpdatePdu
from dve.protocol.pdus_radio import ReceiverPdu, TransmitterPdu
from dve.protocol.pdus_simman import (
    ORIGIN_AND_RECEIVER,
    ActionRequestPdu,
    ActionResponsePdu,
    CommentPdu,
    DataQueryPdu,
    DatumSpecificationPdu,
    EventReportPdu,
    datum_fields,
)
from dve.protocol.pdus_warfare import DetonationPdu, FirePdu
from dve.protocol.records import (
    ClockTime,
    DeadReckoningParameters,
    EntityId,
    EntityMarking,
    EntityType,
    EulerAngles,
    EventId,
    RecordSet,
    VariableParameter,
    Vector3Double,
    Vector3Float,
)
from dve.protocol.tails import BitData, RecordList, RecordSets


class EntityStatePdu(Pdu):
    """Entity State (type 1): where an entity is, how it moves, how it looks (§7.2.2)."""

    PDU_TYPE = PduType.ENTITY_STATE
    FAMILY = Family.ENTITY_INFORMATION
    FIELDS = (
        ("entity_id", EntityId),
        ("force_id", U8),
        ("number_of_variable_parameters", Count(U8, "variable_parameters")),
        ("entity_type", EntityType),
        ("alternative_entity_type", EntityType),
        ("linear_velocity", Vector3Float),
        ("location", Vector3Double),
        ("orientation", EulerAngles),
        ("appearance", U32),
        ("dead_reckoning", DeadReckoningParameters),
        ("marking", EntityMarking),
        ("capabilities", U32),
    )
    TAILS = (("variable_parameters", RecordList(VariableParameter)),)

    if TYPE_CHECKING:
        entity_id: EntityId
        force_id: int
        number_of_variable_parameters: int
        entity_type: EntityType
        alternative_entity_type: EntityType
        linear_velocity: Vector3Float
        location: Vector3Double
        orientation: EulerAngles
        appearance: int
        dead_reckoning: DeadReckoningParameters
        marking: EntityMarking
        capabilities: int
        variable_parameters: tuple[VariableParameter, ...]


class CollisionPdu(Pdu):
    """Collision (type 4): the issuing entity hit another (§7.2.3)."""

    PDU_TYPE = PduType.COLLISION
    FAMILY = Family.ENTITY_INFORMATION
    FIELDS = (
        ("issuing_entity_id", EntityId),
        ("colliding_entity_id", EntityId),
        ("event_id", EventId),
        ("collision_type", U8),
        ("_pad", Pad(1)),
        ("velocity", Vector3Float),
        ("mass", F32),
        ("location", Vector3Float),
    )

    if TYPE_CHECKING:
        issuing_entity_id: EntityId
        colliding_entity_id: EntityId
        event_id: EventId
        collision_type: int
        velocity: Vector3Float
        mass: float
        location: Vector3Float


class _RequestPdu(Pdu):
    """Simulation-management PDUs that carry only the two ids and a request id."""

    FAMILY = Family.SIMULATION_MANAGEMENT
    FIELDS = (*ORIGIN_AND_RECEIVER, ("request_id", U32))

    if TYPE_CHECKING:
        originating_id: EntityId
        receiving_id: EntityId
        request_id: int


class CreateEntityPdu(_RequestPdu):
    """Create Entity (type 11), §7.5.2."""

    PDU_TYPE = PduType.CREATE_ENTITY


class RemoveEntityPdu(_RequestPdu):
    """Remove Entity (type 12), §7.5.3."""

    PDU_TYPE = PduType.REMOVE_ENTITY


class StartResumePdu(Pdu):
    """Start/Resume (type 13), §7.5.4."""

    PDU_TYPE = PduType.START_RESUME
    FAMILY = Family.SIMULATION_MANAGEMENT
    FIELDS = (
        *ORIGIN_AND_RECEIVER,
        ("real_world_time", ClockTime),
        ("simulation_time", ClockTime),
        ("request_id", U32),
    )

    if TYPE_CHECKING:
        originating_id: EntityId
        receiving_id: EntityId
        real_world_time: ClockTime
        simulation_time: ClockTime
        request_id: int


class StopFreezePdu(Pdu):
    """Stop/Freeze (type 14), §7.5.5: the server sends it when it shuts down."""

    PDU_TYPE = PduType.STOP_FREEZE
    FAMILY = Family.SIMULATION_MANAGEMENT
    FIELDS = (
        *ORIGIN_AND_RECEIVER,
        ("real_world_time", ClockTime),
        ("reason", U8),
        ("frozen_behavior", U8),
        ("_pad", Pad(2)),
        ("request_id", U32),
    )

    if TYPE_CHECKING:
        originating_id: EntityId
        receiving_id: EntityId
        real_world_time: ClockTime
        reason: int
        frozen_behavior: int
        request_id: int


class AcknowledgePdu(Pdu):
    """Acknowledge (type 15), §7.5.6: the answer to create/remove/start/stop requests."""

    PDU_TYPE = PduType.ACKNOWLEDGE
    FAMILY = Family.SIMULATION_MANAGEMENT
    FIELDS = (
        *ORIGIN_AND_RECEIVER,
        ("acknowledge_flag", U16),
        ("response_flag", U16),
        ("request_id", U32),
    )

    if TYPE_CHECKING:
        originating_id: EntityId
        receiving_id: EntityId
        acknowledge_flag: int
        response_flag: int
        request_id: int


class _DatumPdu(DatumSpecificationPdu):
    """Set Data and Data share one layout: a request id, then fixed and variable datums."""

    FIELDS = datum_fields(("request_id", U32), ("_pad", Pad(4)))

    if TYPE_CHECKING:
        request_id: int


class SetDataPdu(_DatumPdu):
    """Set Data (type 19), §7.5.10."""

    PDU_TYPE = PduType.SET_DATA


class DataPdu(_DatumPdu):
    """Data (type 20), §7.5.11."""

    PDU_TYPE = PduType.DATA


class SignalPdu(Pdu):
    """Signal (type 26), §7.7.3: dve carries text chat in it (encoding class 'raw binary')."""

    PDU_TYPE = PduType.SIGNAL
    FAMILY = Family.RADIO_COMMUNICATIONS
    FIELDS = (
        ("entity_id", EntityId),
        ("radio_number", U16),
        ("encoding_scheme", U16),
        ("tdl_type", U16),
        ("sample_rate", U32),
        ("data_length", Count(U16, "data")),
        ("samples", U16),
    )
    TAILS = (("data", BitData()),)

    if TYPE_CHECKING:
        entity_id: EntityId
        radio_number: int
        encoding_scheme: int
        tdl_type: int
        sample_rate: int
        data_length: int
        samples: int
        data: bytes


class TransferOwnershipPdu(Pdu):
    """Transfer Ownership (type 35, Entity Management family): IEEE 1278.1-2012 §7.8.4
    (the format; its use is §5.9.4), checked field by field against it and the open-dis
    layout (``EntityManagementFamilyPdus.xml``). 40 bytes before the record sets.
    """

    PDU_TYPE = PduType.TRANSFER_OWNERSHIP
    FAMILY = Family.ENTITY_MANAGEMENT
    FIELDS = (
        # bytes 0-11: PDU Header record (§6.2.66)
        *ORIGIN_AND_RECEIVER,  # 12-17, 18-23: Entity Identifier records (§6.2.28)
        ("request_id", U32),  # 24-27: Request ID, 32-bit unsigned (§7.8.4)
        # 28: Required Reliability Service, 8-bit enumeration (SISO-REF-010 uid 74, §7.8.4)
        ("required_reliability_service", U8),
        # 29: Transfer Type, 8-bit enumeration (SISO-REF-010 uid 224, §7.8.4)
        ("transfer_type", U8),
        ("transfer_entity_id", EntityId),  # 30-35: Entity Identifier record (§6.2.28)
        # 36-39: Record Information, a Record Specification record (§6.2.73): its Number
        # of Record Sets, 32-bit unsigned; the sets follow (:class:`.tails.RecordSets`)
        ("number_of_record_sets", Count(U32, "record_sets")),
    )
    TAILS = (("record_sets", RecordSets()),)

    if TYPE_CHECKING:
        originating_id: EntityId
        receiving_id: EntityId
        request_id: int
        required_reliability_service: int
        transfer_type: int
        transfer_entity_id: EntityId
        number_of_record_sets: int
        record_sets: tuple[RecordSet, ...]


#: Every standard PDU class by its PDU type.
STANDARD_PDUS: dict[int, type[Pdu]] = {
    cls.PDU_TYPE: cls
    for cls in (
        EntityStatePdu,
        FirePdu,
        DetonationPdu,
        CollisionPdu,
        CreateEntityPdu,
        RemoveEntityPdu,
        StartResumePdu,
        StopFreezePdu,
        AcknowledgePdu,
        ActionRequestPdu,
        ActionResponsePdu,
        DataQueryPdu,
        SetDataPdu,
        DataPdu,
        EventReportPdu,
        CommentPdu,
        ElectromagneticEmissionPdu,
        DesignatorPdu,
        TransmitterPdu,
        SignalPdu,
        ReceiverPdu,
        IffPdu,
        TransferOwnershipPdu,
        EntityStateUpdatePdu,
    )
}

__all__ = [
    "STANDARD_PDUS",
    "AcknowledgePdu",
    "ActionRequestPdu",
    "ActionResponsePdu",
    "CollisionPdu",
    "CommentPdu",
    "CreateEntityPdu",
    "DataPdu",
    "DataQueryPdu",
    "EntityStatePdu",
    "EntityStateUpdatePdu",
    "EventReportPdu",
    "RemoveEntityPdu",
    "SetDataPdu",
    "SignalPdu",
    "StartResumePdu",
    "StopFreezePdu",
    "TransferOwnershipPdu",
]
