"""The Distributed Emission Regeneration family's Electromagnetic Emission, Designator and
IFF PDUs (IEEE 1278.1-2012 §7.6).

Sizes without variable parts: Electromagnetic Emission 28 (+20 per system, +52 per beam,
+8 per track/jam target), Designator 88, IFF 60 (layer 1; layers 2 to 7 follow it).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from dve.protocol.emission_records import (
    EmissionSystem,
    EmissionSystems,
    IffLayer,
    IffLayers,
    SystemIdentifier,
)
from dve.protocol.header import PduType
from dve.protocol.header import ProtocolFamily as Family
from dve.protocol.layout import F32, U8, U16, Count, Pad
from dve.protocol.pdu_base import Pdu
from dve.protocol.records import EntityId, EventId, Vector3Double, Vector3Float


class ElectromagneticEmissionPdu(Pdu):
    """Electromagnetic Emission (type 23): an entity's active emitters, their beams and the
    entities each beam tracks or jams (§7.6.2)."""

    PDU_TYPE = PduType.ELECTROMAGNETIC_EMISSION
    FAMILY = Family.DISTRIBUTED_EMISSION
    FIELDS = (
        ("emitting_entity_id", EntityId),
        ("event_id", EventId),
        ("state_update_indicator", U8),
        ("number_of_systems", Count(U8, "systems")),
        ("_pad", Pad(2)),
    )
    TAILS = (("systems", EmissionSystems()),)

    if TYPE_CHECKING:
        emitting_entity_id: EntityId
        event_id: EventId
        state_update_indicator: int
        number_of_systems: int
        systems: tuple[EmissionSystem, ...]


class DesignatorPdu(Pdu):
    """Designator (type 24): a laser designator's spot, power and wavelength (§7.6.3)."""

    PDU_TYPE = PduType.DESIGNATOR
    FAMILY = Family.DISTRIBUTED_EMISSION
    FIELDS = (
        ("designating_entity_id", EntityId),
        ("code_name", U16),
        ("designated_entity_id", EntityId),
        ("designator_code", U16),
        ("designator_power", F32),
        ("designator_wavelength", F32),
        ("designator_spot_wrt_designated_entity", Vector3Float),
        ("designator_spot_location", Vector3Double),
        ("dead_reckoning_algorithm", U8),
        ("_pad", Pad(3)),
        ("entity_linear_acceleration", Vector3Float),
    )

    if TYPE_CHECKING:
        designating_entity_id: EntityId
        code_name: int
        designated_entity_id: EntityId
        designator_code: int
        designator_power: float
        designator_wavelength: float
        designator_spot_wrt_designated_entity: Vector3Float
        designator_spot_location: Vector3Double
        dead_reckoning_algorithm: int
        entity_linear_acceleration: Vector3Float


class IffPdu(Pdu):
    """IFF (type 28, Identification Friend or Foe), §7.6.5: layer 1 field by field (§7.6.5.2).

    The Fundamental Operational Data record (§6.2.39) is laid out flat, from
    ``system_status`` to ``parameter_6``, because its Information Layers byte says which
    of the layers 2 to 7 follow layer 1 (see :class:`~.emission_records.IffLayers`).
    """

    PDU_TYPE = PduType.IFF
    FAMILY = Family.DISTRIBUTED_EMISSION
    FIELDS = (
        ("emitting_entity_id", EntityId),
        ("event_id", EventId),
        ("relative_antenna_location", Vector3Float),
        ("system_id", SystemIdentifier),
        ("system_designator", U8),
        ("system_specific_data", U8),
        # Fundamental Operational Data (§6.2.39)
        ("system_status", U8),
        ("data_field_1", U8),
        ("information_layers", Count(U8, "layers")),
        ("data_field_2", U8),
        ("parameter_1", U16),
        ("parameter_2", U16),
        ("parameter_3", U16),
        ("parameter_4", U16),
        ("parameter_5", U16),
        ("parameter_6", U16),
    )
    TAILS = (("layers", IffLayers()),)

    if TYPE_CHECKING:
        emitting_entity_id: EntityId
        event_id: EventId
        relative_antenna_location: Vector3Float
        system_id: SystemIdentifier
        system_designator: int
        system_specific_data: int
        system_status: int
        data_field_1: int
        information_layers: int
        data_field_2: int
        parameter_1: int
        parameter_2: int
        parameter_3: int
        parameter_4: int
        parameter_5: int
        parameter_6: int
        layers: tuple[IffLayer, ...]


__all__ = ["DesignatorPdu", "ElectromagneticEmissionPdu", "IffPdu"]
