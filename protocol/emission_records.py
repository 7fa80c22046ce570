"""The records and variable parts of the Distributed Emission Regeneration PDUs.

The Electromagnetic Emission PDU nests three levels of variable length (systems, their
beams, each beam's track/jam targets) and the IFF PDU appends optional layers after its
layer 1; neither fits a flat list of fixed records, so each gets its own tail kind here.
As every tail does (:mod:`.tails`), they keep the exact wire bytes and parse on access, so
a received PDU re-encodes byte for byte even where a sender's length fields disagree with
its counts (the walk follows the counts, as Wireshark and opendis do, and the length
fields are kept as received).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from typing import Any, NamedTuple

from dve.protocol.errors import EncodeError, LengthMismatch, NonFiniteValue, TruncatedPdu
from dve.protocol.layout import F32, U8, U16, record
from dve.protocol.records import EntityId, Vector3Float


@record(("emitter_name", U16), ("function", U8), ("emitter_number", U8))
class EmitterSystem(NamedTuple):
    """Emitter System record (§6.2.23): SISO-REF-010 emitter name, its function, its number."""

    emitter_name: int = 0
    function: int = 0
    emitter_number: int = 0


@record(
    ("frequency", F32),
    ("frequency_range", F32),
    ("effective_radiated_power", F32),
    ("pulse_repetition_frequency", F32),
    ("pulse_width", F32),
)
class EEFundamentalParameterData(NamedTuple):
    """EE Fundamental Parameter Data record (§6.2.22): Hz, Hz, dBm, Hz, microseconds."""

    frequency: float = 0.0
    frequency_range: float = 0.0
    effective_radiated_power: float = 0.0
    pulse_repetition_frequency: float = 0.0
    pulse_width: float = 0.0


@record(
    ("beam_azimuth_center", F32),
    ("beam_azimuth_sweep", F32),
    ("beam_elevation_center", F32),
    ("beam_elevation_sweep", F32),
    ("beam_sweep_sync", F32),
)
class BeamData(NamedTuple):
    """Beam Data record (§6.2.11): the scan volume, radians, and the sweep sync in percent."""

    beam_azimuth_center: float = 0.0
    beam_azimuth_sweep: float = 0.0
    beam_elevation_center: float = 0.0
    beam_elevation_sweep: float = 0.0
    beam_sweep_sync: float = 0.0


@record(("kind", U8), ("category", U8), ("subcategory", U8), ("specific", U8))
class JammingTechnique(NamedTuple):
    """Jamming Technique record (§6.2.49), SISO-REF-010 UID 284."""

    kind: int = 0
    category: int = 0
    subcategory: int = 0
    specific: int = 0


@record(("entity_id", EntityId), ("emitter_number", U8), ("beam_number", U8))
class TrackJamData(NamedTuple):
    """Track/Jam Data record (§6.2.89): a tracked or jammed entity and its emitter's beam."""

    entity_id: EntityId = EntityId()
    emitter_number: int = 0
    beam_number: int = 0


class EmitterBeam(NamedTuple):
    """One beam of an emitter system in the Electromagnetic Emission PDU (§7.6.2).

    ``beam_status`` is the Beam Status record (§6.2.12; bit 0: 1 = deactivated), a padding
    byte in DIS 6. ``beam_data_length`` is in 32-bit words; ``None`` computes it (0 above
    255 words, as the standard says), a number is sent as given.
    """

    beam_number: int = 0
    beam_parameter_index: int = 0
    fundamental_parameter_data: EEFundamentalParameterData = EEFundamentalParameterData()
    beam_data: BeamData = BeamData()
    beam_function: int = 0
    high_density_track_jam: int = 0
    beam_status: int = 0
    jamming_technique: JammingTechnique = JammingTechnique()
    track_jam_data: tuple[TrackJamData, ...] = ()
    beam_data_length: int | None = None


class EmissionSystem(NamedTuple):
    """One emitter system of the Electromagnetic Emission PDU (§7.6.2).

    ``location`` is the emitter's location in the entity's coordinates.
    ``system_data_length`` is in 32-bit words; ``None`` computes it (0 above 255 words).
    """

    emitter_system: EmitterSystem = EmitterSystem()
    location: Vector3Float = Vector3Float()
    beams: tuple[EmitterBeam, ...] = ()
    system_data_length: int | None = None


# System: data length, number of beams, padding, Emitter System, location (20 bytes).
_SYSTEM = struct.Struct(">BBHHBB3f")
# Beam: data length, number, parameter index, fundamental parameters, beam data, function,
# number of targets, high density track/jam, beam status, jamming technique (52 bytes).
_BEAM = struct.Struct(">BBH5f5fBBBB4B")
_TARGET = struct.Struct(">HHHBB")
_BEAM_TARGETS = 14  # index of "number of targets" in a beam's values
_SYSTEM_BEAMS = 1  # index of "number of beams" in a system's values


def _words(size: int) -> int:
    """A data length field: 32-bit words, 0 when above 255 (IEEE 1278.1-2012 §7.6.2)."""
    return size // 4 if size // 4 <= 0xFF else 0


def _check_finite(values: Sequence[Any], what: str, error: type[Exception]) -> None:
    if not all(math.isfinite(v) for v in values if isinstance(v, float)):
        raise error(f"NaN or infinity in {what}")


def _encode_beam(item: Any) -> bytes:
    beam = EmitterBeam._make(item)
    targets = [TrackJamData._make(t) for t in beam.track_jam_data]
    size = _BEAM.size + _TARGET.size * len(targets)
    length = _words(size) if beam.beam_data_length is None else beam.beam_data_length
    values = (
        length,
        beam.beam_number,
        beam.beam_parameter_index,
        *EEFundamentalParameterData._make(beam.fundamental_parameter_data),
        *BeamData._make(beam.beam_data),
        beam.beam_function,
        len(targets),
        beam.high_density_track_jam,
        beam.beam_status,
        *JammingTechnique._make(beam.jamming_technique),
    )
    _check_finite(values, "an emitter beam", EncodeError)
    parts = [_BEAM.pack(*values)]
    parts.extend(_TARGET.pack(*EntityId._make(t.entity_id), t.emitter_number, t.beam_number)
                 for t in targets)
    return b"".join(parts)


def _encode_system(item: Any) -> bytes:
    system = EmissionSystem._make(item)
    beams = [_encode_beam(beam) for beam in system.beams]
    size = _SYSTEM.size + sum(map(len, beams))
    length = _words(size) if system.system_data_length is None else system.system_data_length
    values = (
        length,
        len(beams),
        0,
        *EmitterSystem._make(system.emitter_system),
        *Vector3Float._make(system.location),
    )
    _check_finite(values, "an emitter system's location", EncodeError)
    return _SYSTEM.pack(*values) + b"".join(beams)


def _parse_beam(data: bytes, offset: int) -> tuple[EmitterBeam, int]:
    v = _BEAM.unpack_from(data, offset)
    offset += _BEAM.size
    targets = []
    for _ in range(v[_BEAM_TARGETS]):
        site, application, entity, emitter, beam = _TARGET.unpack_from(data, offset)
        targets.append(TrackJamData(EntityId(site, application, entity), emitter, beam))
        offset += _TARGET.size
    beam = EmitterBeam(
        beam_number=v[1],
        beam_parameter_index=v[2],
        fundamental_parameter_data=EEFundamentalParameterData(*v[3:8]),
        beam_data=BeamData(*v[8:13]),
        beam_function=v[13],
        high_density_track_jam=v[15],
        beam_status=v[16],
        jamming_technique=JammingTechnique(*v[17:21]),
        track_jam_data=tuple(targets),
        beam_data_length=v[0],
    )
    return beam, offset


class EmissionSystems:
    """The Electromagnetic Emission PDU's systems, each with its beams and their targets."""

    hint: Any = tuple[EmissionSystem, ...]

    def count_of(self, value: Sequence[Any], given: int | None) -> int:
        if given is not None and given != len(value):
            raise EncodeError(f"count {given} given for {len(value)} emitter systems")
        return len(value)

    def encode(self, value: Sequence[Any]) -> bytes:
        try:
            return b"".join(_encode_system(item) for item in value)
        except (struct.error, TypeError) as exc:
            raise EncodeError(f"bad emitter system: {exc}") from exc

    def decode(self, view: memoryview | bytes, offset: int, count: int) -> tuple[bytes, int]:
        start = offset
        size = len(view)
        for _ in range(count):
            if offset + _SYSTEM.size > size:
                raise TruncatedPdu(f"emitter system at {offset} runs past the PDU")
            system = _SYSTEM.unpack_from(view, offset)
            _check_finite(system, "an emitter system's location", NonFiniteValue)
            offset += _SYSTEM.size
            for _ in range(system[_SYSTEM_BEAMS]):
                if offset + _BEAM.size > size:
                    raise TruncatedPdu(f"emitter beam at {offset} runs past the PDU")
                beam = _BEAM.unpack_from(view, offset)
                _check_finite(beam, "an emitter beam", NonFiniteValue)
                offset += _BEAM.size + _TARGET.size * beam[_BEAM_TARGETS]
                if offset > size:
                    raise TruncatedPdu(f"track/jam records of a beam run past the PDU at {offset}")
        return bytes(view[start:offset]), offset

    def parse(self, data: bytes, count: int) -> tuple[EmissionSystem, ...]:
        systems: list[EmissionSystem] = []
        offset = 0
        for _ in range(count):
            v = _SYSTEM.unpack_from(data, offset)
            offset += _SYSTEM.size
            beams = []
            for _ in range(v[_SYSTEM_BEAMS]):
                beam, offset = _parse_beam(data, offset)
                beams.append(beam)
            systems.append(
                EmissionSystem(EmitterSystem(*v[3:6]), Vector3Float(*v[6:9]), tuple(beams), v[0])
            )
        return tuple(systems)


@record(
    ("system_type", U16), ("system_name", U16), ("system_mode", U8), ("change_options", U8)
)
class SystemIdentifier(NamedTuple):
    """System Identifier record (§6.2.87) of the IFF PDU; change/options is a bit field."""

    system_type: int = 0
    system_name: int = 0
    system_mode: int = 0
    change_options: int = 0


class IffLayer(NamedTuple):
    """One IFF PDU layer after layer 1 (§7.6.5.3 on): its Layer Header (§6.2.51) and data.

    ``data`` is the layer after its 4-byte header, kept as bytes (dve reads layer 1 field
    by field; layers 2 to 7 travel as they are). The header's length is computed.
    """

    layer_number: int = 2
    layer_specific_information: int = 0
    data: bytes = b""


#: Information Layers bits 0 and 1 (not used; layer 1 present) are the sender's to set;
#: bit n for n = 2..7 says that layer n follows layer 1.
_OWN_BITS = 0b11
LAYER_1_PRESENT = 0b10
_LAYER_HEAD = struct.Struct(">BBH")


class IffLayers:
    """IFF layers 2 to 7; their count field is the Information Layers bit field (§6.2.39).

    Without a given value the field says "layer 1 present" plus one bit per layer carried;
    a given value must name exactly the layers carried (bits 0 and 1 are kept as given).
    """

    hint: Any = tuple[IffLayer, ...]
    #: ``Pdu.fields()`` returns the Information Layers byte: bits 0 and 1 are its own.
    keeps_count = True

    def count_of(self, value: Sequence[Any], given: int | None) -> int:
        numbers = [IffLayer._make(item).layer_number for item in value]
        if any(not isinstance(n, int) or not 2 <= n <= 7 for n in numbers):
            raise EncodeError(f"IFF layer numbers {numbers} outside 2..7")
        if numbers != sorted(set(numbers)):
            raise EncodeError(f"IFF layers {numbers} are not in increasing order")
        bits = sum(1 << n for n in numbers)
        if given is None:
            return LAYER_1_PRESENT | bits
        if not isinstance(given, int) or given & ~_OWN_BITS != bits:
            raise EncodeError(f"information layers {given!r} do not name the layers {numbers}")
        return given

    def encode(self, value: Sequence[Any]) -> bytes:
        parts: list[bytes] = []
        for item in value:
            layer = IffLayer._make(item)
            data = bytes(layer.data)
            try:
                parts.append(
                    _LAYER_HEAD.pack(layer.layer_number, layer.layer_specific_information,
                                     _LAYER_HEAD.size + len(data))
                )
            except struct.error as exc:
                raise EncodeError(f"bad IFF layer {layer.layer_number}: {exc}") from exc
            parts.append(data)
        return b"".join(parts)

    def decode(self, view: memoryview | bytes, offset: int, count: int) -> tuple[bytes, int]:
        start = offset
        for _ in range(bin(count & ~_OWN_BITS & 0xFF).count("1")):
            if offset + _LAYER_HEAD.size > len(view):
                raise TruncatedPdu(f"IFF layer header at {offset} runs past the PDU")
            _, _, length = _LAYER_HEAD.unpack_from(view, offset)
            if length < _LAYER_HEAD.size:
                raise LengthMismatch(f"IFF layer of {length} bytes is shorter than its header")
            offset += length
            if offset > len(view):
                raise TruncatedPdu(f"IFF layer of {length} bytes runs past the PDU")
        return bytes(view[start:offset]), offset

    def parse(self, data: bytes, count: int) -> tuple[IffLayer, ...]:
        layers: list[IffLayer] = []
        offset = 0
        while offset < len(data):
            number, info, length = _LAYER_HEAD.unpack_from(data, offset)
            layers.append(IffLayer(number, info, data[offset + _LAYER_HEAD.size : offset + length]))
            offset += length
        return tuple(layers)


__all__ = [
    "LAYER_1_PRESENT",
    "BeamData",
    "EEFundamentalParameterData",
    "EmissionSystem",
    "EmissionSystems",
    "EmitterBeam",
    "EmitterSystem",
    "IffLayer",
    "IffLayers",
    "JammingTechnique",
    "SystemIdentifier",
    "TrackJamData",
]
