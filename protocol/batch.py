"""Batch codec for Entity State PDUs: N PDUs to or from struct-of-arrays in one step.

A numpy structured dtype with the exact big-endian 144-byte ESPDU layout turns whole
columns into wire bytes (and back) without a Python loop per entity, which is what lets
the server publish ten thousand entities a tick. Its bytes are identical to the scalar
codec's (property-tested). PDUs with variable parameter records are not fixed-size and
go through the scalar codec.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from .errors import BadVersion, EncodeError, LengthMismatch, NonFiniteValue, UnknownPduType
from .header import DIS_VERSION, READABLE_VERSIONS, PduType, ProtocolFamily

ESPDU_SIZE = 144

_ENTITY_TYPE = [
    ("kind", "u1"),
    ("domain", "u1"),
    ("country", ">u2"),
    ("category", "u1"),
    ("subcategory", "u1"),
    ("specific", "u1"),
    ("extra", "u1"),
]

#: The wire layout of one Entity State PDU without variable parameters (IEEE 1278.1 §7.2.2).
ESPDU_DTYPE = np.dtype(
    [
        ("protocol_version", "u1"),
        ("exercise_id", "u1"),
        ("pdu_type", "u1"),
        ("protocol_family", "u1"),
        ("timestamp", ">u4"),
        ("length", ">u2"),
        ("pdu_status", "u1"),
        ("padding", "u1"),
        ("entity_id", ">u2", (3,)),
        ("force_id", "u1"),
        ("number_of_variable_parameters", "u1"),
        ("entity_type", _ENTITY_TYPE),
        ("alternative_entity_type", _ENTITY_TYPE),
        ("linear_velocity", ">f4", (3,)),
        ("location", ">f8", (3,)),
        ("orientation", ">f4", (3,)),
        ("appearance", ">u4"),
        ("dr_algorithm", "u1"),
        ("dr_other_parameters", "u1", (15,)),
        ("dr_linear_acceleration", ">f4", (3,)),
        ("dr_angular_velocity", ">f4", (3,)),
        ("marking_character_set", "u1"),
        ("marking", "S11"),
        ("capabilities", ">u4"),
    ]
)
assert ESPDU_DTYPE.itemsize == ESPDU_SIZE

_FLOAT_COLUMNS = (
    "linear_velocity",
    "location",
    "orientation",
    "dr_linear_acceleration",
    "dr_angular_velocity",
)


@dataclass
class EntityStateBatch:
    """Entity State of N entities as struct-of-arrays, one row per entity.

    ``entity_type`` columns are (kind, domain, country, category, subcategory, specific,
    extra). ``timestamp`` is per entity so that one batch can carry states of different
    ages (a late-join snapshot does).
    """

    entity_id: np.ndarray  # (N, 3) uint16: site, application, entity
    location: np.ndarray  # (N, 3) float64, metres
    linear_velocity: np.ndarray  # (N, 3) float32, m/s
    orientation: np.ndarray  # (N, 3) float32: psi, theta, phi (rad)
    dr_algorithm: np.ndarray  # (N,) uint8
    dr_linear_acceleration: np.ndarray  # (N, 3) float32
    dr_angular_velocity: np.ndarray  # (N, 3) float32, body axes
    entity_type: np.ndarray  # (N, 7) int
    alternative_entity_type: np.ndarray  # (N, 7) int
    force_id: np.ndarray  # (N,) uint8
    appearance: np.ndarray  # (N,) uint32
    capabilities: np.ndarray  # (N,) uint32
    marking: np.ndarray  # (N,) bytes (S11)
    marking_character_set: np.ndarray  # (N,) uint8
    dr_other_parameters: np.ndarray  # (N, 15) uint8
    timestamp: np.ndarray  # (N,) uint32 DIS timestamps
    exercise_id: np.ndarray  # (N,) uint8
    pdu_status: np.ndarray  # (N,) uint8

    def __len__(self) -> int:
        return len(self.entity_id)

    @classmethod
    def zeros(cls, n: int) -> EntityStateBatch:
        """A batch of ``n`` resting entities (FPW dead reckoning, ASCII markings)."""
        return cls(
            entity_id=np.zeros((n, 3), np.uint16),
            location=np.zeros((n, 3), np.float64),
            linear_velocity=np.zeros((n, 3), np.float32),
            orientation=np.zeros((n, 3), np.float32),
            dr_algorithm=np.full(n, 2, np.uint8),
            dr_linear_acceleration=np.zeros((n, 3), np.float32),
            dr_angular_velocity=np.zeros((n, 3), np.float32),
            entity_type=np.zeros((n, 7), np.int32),
            alternative_entity_type=np.zeros((n, 7), np.int32),
            force_id=np.zeros(n, np.uint8),
            appearance=np.zeros(n, np.uint32),
            capabilities=np.zeros(n, np.uint32),
            marking=np.zeros(n, "S11"),
            marking_character_set=np.ones(n, np.uint8),
            dr_other_parameters=np.zeros((n, 15), np.uint8),
            timestamp=np.zeros(n, np.uint32),
            exercise_id=np.ones(n, np.uint8),
            pdu_status=np.zeros(n, np.uint8),
        )

    def take(self, rows: np.ndarray) -> EntityStateBatch:
        """The sub-batch of the given rows (index array or boolean mask)."""
        return EntityStateBatch(**{f.name: getattr(self, f.name)[rows] for f in fields(self)})


def _set_entity_type(column: np.ndarray, values: np.ndarray) -> None:
    for i, (name, _) in enumerate(_ENTITY_TYPE):
        column[name] = values[:, i]


def _get_entity_type(column: np.ndarray) -> np.ndarray:
    return np.stack([column[name].astype(np.int32) for name, _ in _ENTITY_TYPE], axis=1)


def encode_entity_states(batch: EntityStateBatch) -> bytes:
    """The wire bytes of every entity's ESPDU, back to back (``len(batch) * 144`` bytes)."""
    n = len(batch)
    for name in _FLOAT_COLUMNS:
        column = getattr(batch, name)
        if not np.isfinite(column).all():
            bad = int(np.flatnonzero(~np.isfinite(column).all(axis=1))[0])
            raise EncodeError(f"non-finite {name} in batch row {bad}")
    out = np.zeros(n, ESPDU_DTYPE)
    out["protocol_version"] = DIS_VERSION
    out["exercise_id"] = batch.exercise_id
    out["pdu_type"] = PduType.ENTITY_STATE
    out["protocol_family"] = ProtocolFamily.ENTITY_INFORMATION
    out["timestamp"] = batch.timestamp
    out["length"] = ESPDU_SIZE
    out["pdu_status"] = batch.pdu_status
    out["entity_id"] = batch.entity_id
    out["force_id"] = batch.force_id
    _set_entity_type(out["entity_type"], batch.entity_type)
    _set_entity_type(out["alternative_entity_type"], batch.alternative_entity_type)
    for name in _FLOAT_COLUMNS:
        out[name] = getattr(batch, name)
    out["appearance"] = batch.appearance
    out["dr_algorithm"] = batch.dr_algorithm
    out["dr_other_parameters"] = batch.dr_other_parameters
    out["marking_character_set"] = batch.marking_character_set
    out["marking"] = batch.marking
    out["capabilities"] = batch.capabilities
    return out.tobytes()


def decode_entity_states(block: bytes | memoryview) -> EntityStateBatch:
    """Struct-of-arrays from back-to-back 144-byte ESPDUs, every PDU checked at once."""
    if len(block) % ESPDU_SIZE:
        raise LengthMismatch(f"{len(block)} bytes is not a whole number of 144-byte ESPDUs")
    rec = np.frombuffer(block, ESPDU_DTYPE)
    _check_block(rec)
    return EntityStateBatch(
        entity_id=rec["entity_id"].astype(np.uint16),
        location=rec["location"].astype(np.float64),
        linear_velocity=rec["linear_velocity"].astype(np.float32),
        orientation=rec["orientation"].astype(np.float32),
        dr_algorithm=rec["dr_algorithm"].copy(),
        dr_linear_acceleration=rec["dr_linear_acceleration"].astype(np.float32),
        dr_angular_velocity=rec["dr_angular_velocity"].astype(np.float32),
        entity_type=_get_entity_type(rec["entity_type"]),
        alternative_entity_type=_get_entity_type(rec["alternative_entity_type"]),
        force_id=rec["force_id"].copy(),
        appearance=rec["appearance"].astype(np.uint32),
        capabilities=rec["capabilities"].astype(np.uint32),
        marking=rec["marking"].copy(),
        marking_character_set=rec["marking_character_set"].copy(),
        dr_other_parameters=rec["dr_other_parameters"].copy(),
        timestamp=rec["timestamp"].astype(np.uint32),
        exercise_id=rec["exercise_id"].copy(),
        pdu_status=rec["pdu_status"].copy(),
    )


def _check_block(rec: np.ndarray) -> None:
    """Raise the same error class the scalar codec would for the first bad PDU."""
    version_ok = np.isin(rec["protocol_version"], list(READABLE_VERSIONS))
    if not version_ok.all():
        row = int(np.flatnonzero(~version_ok)[0])
        raise BadVersion(f"row {row}: protocol version {rec['protocol_version'][row]}")
    type_ok = rec["pdu_type"] == PduType.ENTITY_STATE
    if not type_ok.all():
        row = int(np.flatnonzero(~type_ok)[0])
        raise UnknownPduType(f"row {row}: PDU type {rec['pdu_type'][row]} in an ESPDU block")
    length_ok = (rec["length"] == ESPDU_SIZE) & (rec["number_of_variable_parameters"] == 0)
    if not length_ok.all():
        row = int(np.flatnonzero(~length_ok)[0])
        raise LengthMismatch(
            f"row {row}: length {rec['length'][row]} with "
            f"{rec['number_of_variable_parameters'][row]} variable parameters in a 144-byte block"
        )
    for name in _FLOAT_COLUMNS:
        finite = np.isfinite(rec[name]).all(axis=1)
        if not finite.all():
            row = int(np.flatnonzero(~finite)[0])
            raise NonFiniteValue(f"row {row}: NaN or infinity in {name}")
