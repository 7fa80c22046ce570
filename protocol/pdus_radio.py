"""The Radio Communications family's Transmitter and Receiver PDUs (IEEE 1278.1-2012 §7.7;
the Signal PDU, §7.7.3, is in :mod:`.pdus`).

Sizes without variable parts: Transmitter 104 (+ modulation parameters, antenna pattern
and variable transmitter parameter records), Receiver 36.
"""

from __future__ import annotations

import struct
from typing import TYPE_CHECKING, NamedTuple

from dve.protocol.header import PduType
from dve.protocol.header import ProtocolFamily as Family
from dve.protocol.layout import F32, U8, U16, U64, Count, Pad, layout_of, record
from dve.protocol.pdu_base import Pdu
from dve.protocol.records import (
    EntityId,
    EntityType,
    EulerAngles,
    VariableRecord,
    Vector3Double,
    Vector3Float,
)
from dve.protocol.tails import OctetData, VariableRecords


@record(("spread_spectrum", U16), ("major_modulation", U16), ("detail", U16), ("radio_system", U16))
class ModulationType(NamedTuple):
    """Modulation Type record (§6.2.59): spread-spectrum bits and SISO-REF-010 enumerations."""

    spread_spectrum: int = 0
    major_modulation: int = 0
    detail: int = 0
    radio_system: int = 0


@record(
    ("beam_direction", EulerAngles),
    ("azimuth_beamwidth", F32),
    ("elevation_beamwidth", F32),
    ("reference_system", U8),
    ("_pad1", Pad(3)),
    ("ez", F32),
    ("ex", F32),
    ("phase", F32),
    ("_pad2", Pad(4)),
)
class BeamAntennaPattern(NamedTuple):
    """Beam Antenna Pattern record (§6.2.9.2): the antenna pattern of type 1 (beam)."""

    beam_direction: EulerAngles = EulerAngles()
    azimuth_beamwidth: float = 0.0
    elevation_beamwidth: float = 0.0
    reference_system: int = 0
    ez: float = 0.0
    ex: float = 0.0
    phase: float = 0.0


#: Antenna Pattern Type (SISO-REF-010 UID 167) of a Beam Antenna Pattern record.
BEAM_ANTENNA_PATTERN = 1
_BEAM_PATTERN = struct.Struct(">" + layout_of(BeamAntennaPattern).code)


def beam_antenna_pattern(pattern: BeamAntennaPattern) -> bytes:
    """The Transmitter PDU's antenna pattern bytes for a beam pattern (type 1)."""
    return _BEAM_PATTERN.pack(*layout_of(BeamAntennaPattern).to_flat(pattern))


class TransmitterPdu(Pdu):
    """Transmitter (type 25): a radio's state, frequency, power and modulation (§7.7.2).

    The radio type is a Radio Type record (§6.2.71), laid out as an Entity Type. The
    modulation parameters and antenna pattern are kept as octets (their layouts depend on
    the radio system and the pattern type; :attr:`beam_pattern` reads a type-1 pattern).
    In DIS 6 the number of variable transmitter parameter records was padding.
    """

    PDU_TYPE = PduType.TRANSMITTER
    FAMILY = Family.RADIO_COMMUNICATIONS
    FIELDS = (
        ("radio_reference_id", EntityId),
        ("radio_number", U16),
        ("radio_entity_type", EntityType),
        ("transmit_state", U8),
        ("input_source", U8),
        (
            "number_of_variable_transmitter_parameters",
            Count(U16, "variable_transmitter_parameters"),
        ),
        ("antenna_location", Vector3Double),
        ("relative_antenna_location", Vector3Float),
        ("antenna_pattern_type", U16),
        ("antenna_pattern_length", Count(U16, "antenna_pattern")),
        ("frequency", U64),
        ("transmit_frequency_bandwidth", F32),
        ("power", F32),
        ("modulation_type", ModulationType),
        ("crypto_system", U16),
        ("crypto_key_id", U16),
        ("length_of_modulation_parameters", Count(U8, "modulation_parameters")),
        ("_pad", Pad(3)),
    )
    TAILS = (
        ("modulation_parameters", OctetData()),
        ("antenna_pattern", OctetData()),
        ("variable_transmitter_parameters", VariableRecords()),
    )

    if TYPE_CHECKING:
        radio_reference_id: EntityId
        radio_number: int
        radio_entity_type: EntityType
        transmit_state: int
        input_source: int
        number_of_variable_transmitter_parameters: int
        antenna_location: Vector3Double
        relative_antenna_location: Vector3Float
        antenna_pattern_type: int
        antenna_pattern_length: int
        frequency: int
        transmit_frequency_bandwidth: float
        power: float
        modulation_type: ModulationType
        crypto_system: int
        crypto_key_id: int
        length_of_modulation_parameters: int
        modulation_parameters: bytes
        antenna_pattern: bytes
        variable_transmitter_parameters: tuple[VariableRecord, ...]

    @property
    def beam_pattern(self) -> BeamAntennaPattern | None:
        """The antenna pattern as a Beam Antenna Pattern record, when it is one (type 1 and
        at least its 40 octets)."""
        data = self.antenna_pattern
        if self.antenna_pattern_type != BEAM_ANTENNA_PATTERN or len(data) < _BEAM_PATTERN.size:
            return None
        return layout_of(BeamAntennaPattern).from_flat(_BEAM_PATTERN.unpack_from(data))


class ReceiverPdu(Pdu):
    """Receiver (type 27): a radio receiver's state and the transmitter it hears (§7.7.4)."""

    PDU_TYPE = PduType.RECEIVER
    FAMILY = Family.RADIO_COMMUNICATIONS
    FIELDS = (
        ("radio_reference_id", EntityId),
        ("radio_number", U16),
        ("receiver_state", U16),
        ("_pad", Pad(2)),
        ("received_power", F32),
        ("transmitter_radio_reference_id", EntityId),
        ("transmitter_radio_number", U16),
    )

    if TYPE_CHECKING:
        radio_reference_id: EntityId
        radio_number: int
        receiver_state: int
        received_power: float
        transmitter_radio_reference_id: EntityId
        transmitter_radio_number: int


__all__ = [
    "BEAM_ANTENNA_PATTERN",
    "BeamAntennaPattern",
    "ModulationType",
    "ReceiverPdu",
    "TransmitterPdu",
    "beam_antenna_pattern",
]
