"""Batch codec for Entity State PDUs: N PDUs to or from struct-of-arrays in one step.

A numpy structured dtype with the exact big-endian 144-byte ESPDU layout turns whole
columns into wire bytes (and back) without a Python loop per entity, which is what lets
the server publish ten thousand entities a tick. Its bytes are identical to the scalar
codec's (property-tested). An avatar's head travels as two Articulated Part records
(elevation and rotation, §6.2.94.2) behind its PDU, which is then 176 bytes: such rows are
encoded here too, and :func:`entity_state_offsets` says where each PDU starts.
:func:`decode_entity_states` takes 144-byte PDUs only (a datagram's PDUs with variable
parameter records go through the scalar codec, whose
:func:`~dve.protocol.records.head_articulation` reads a head from them);
:func:`decode_entity_state_block` takes a block of PDUs of any size (a late-join answer's),
finding where each starts from the variable parameter counts, all at once.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, fields

import numpy as np

from dve.protocol.bundle import bundle_fixed, check_bundle_size
from dve.protocol.codec import decode
from dve.protocol.enums import DeadReckoningAlgorithm
from dve.protocol.errors import EncodeError, LengthMismatch, UnknownPduType
from dve.protocol.header import DIS_VERSION, OLDEST_READABLE_VERSION, PduType, ProtocolFamily
from dve.protocol.records import ARTICULATED_PART, HEAD_ELEVATION, HEAD_ROTATION
from dve.protocol.wordplan import WordPlan, uninitialized_bytearray

ESPDU_SIZE = 144

#: The Entity Type record (kind, domain, country, category, subcategory, specific, extra).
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
        ("dr_other_parameters", "V15"),  # opaque to the codec: copied as one element
        ("dr_linear_acceleration", ">f4", (3,)),
        ("dr_angular_velocity", ">f4", (3,)),
        ("marking_character_set", "u1"),
        ("marking", "S11"),
        ("capabilities", ">u4"),
    ]
)
assert ESPDU_DTYPE.itemsize == ESPDU_SIZE
#: One Variable Parameter record of type 0, Articulated Part (§6.2.94.2).
ARTICULATED_PART_DTYPE = np.dtype(
    [
        ("record_type", "u1"),
        ("change_indicator", "u1"),
        ("attached_to", ">u2"),
        ("parameter_type", ">u4"),
        ("value", ">f4"),
        ("padding", ">u4"),
    ]
)
PARAMETER_SIZE = ARTICULATED_PART_DTYPE.itemsize
assert PARAMETER_SIZE == 16
#: A head is two records, elevation then rotation (its azimuth is the body's heading).
HEAD_PARAMETERS = (HEAD_ELEVATION, HEAD_ROTATION)
HEAD_SIZE = len(HEAD_PARAMETERS) * PARAMETER_SIZE
#: Where an Entity State holds its count of Variable Parameter records (§7.2.2): its size is
#: ``ESPDU_SIZE + PARAMETER_SIZE * count``.
VP_COUNT_OFFSET = 19
_PLAN = WordPlan(ESPDU_DTYPE)
_ENTITY_TYPE_MAX = np.array([np.iinfo(np.dtype(code)).max for _, code in _ENTITY_TYPE], np.uint16)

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
    entity_type: np.ndarray  # (N, 7) uint16 (every part fits; half the bytes of int32)
    alternative_entity_type: np.ndarray  # (N, 7) uint16
    force_id: np.ndarray  # (N,) uint8
    appearance: np.ndarray  # (N,) uint32
    capabilities: np.ndarray  # (N,) uint32
    marking: np.ndarray  # (N,) bytes (S11)
    marking_character_set: np.ndarray  # (N,) uint8
    dr_other_parameters: np.ndarray  # (N, 15) uint8
    timestamp: np.ndarray  # (N,) uint32 DIS timestamps
    exercise_id: np.ndarray  # (N,) uint8
    pdu_status: np.ndarray  # (N,) uint8
    # An avatar's articulated head; left out, no row has one (PDUs of other entities).
    has_head: np.ndarray = None  # type: ignore[assignment]  # (N,) bool
    head: np.ndarray = None  # type: ignore[assignment]  # (N, 2) float32: elevation, rotation
    head_change: np.ndarray = None  # type: ignore[assignment]  # (N,) uint8 change indicator

    def __post_init__(self) -> None:
        n = len(self.entity_id)
        if self.has_head is None:
            self.has_head = np.zeros(n, bool)
        if self.head is None:
            self.head = np.zeros((n, 2), np.float32)
        if self.head_change is None:
            self.head_change = np.zeros(n, np.uint8)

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
            dr_algorithm=np.full(n, DeadReckoningAlgorithm.FPW, np.uint8),
            dr_linear_acceleration=np.zeros((n, 3), np.float32),
            dr_angular_velocity=np.zeros((n, 3), np.float32),
            entity_type=np.zeros((n, 7), np.uint16),
            alternative_entity_type=np.zeros((n, 7), np.uint16),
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


def _check_int_column(name: str, values: np.ndarray, wire: np.dtype) -> None:
    """Refuse values the wire type cannot hold (numpy's cast would wrap them silently)."""
    values = np.asarray(values)
    if np.can_cast(values.dtype, wire.newbyteorder("="), "safe"):
        return
    if values.dtype.kind not in "iub":
        raise EncodeError(f"{name}: {values.dtype} is not an integer column")
    info = np.iinfo(wire)
    bad = (values < info.min) | (values > info.max)
    if bad.any():
        row = int(np.flatnonzero(bad.reshape(len(values), -1).any(axis=1))[0])
        raise EncodeError(f"{name} out of range for {wire} in batch row {row}")


def _check_ints(batch: EntityStateBatch) -> None:
    for name in (
        "exercise_id",
        "timestamp",
        "pdu_status",
        "entity_id",
        "force_id",
        "appearance",
        "dr_algorithm",
        "marking_character_set",
        "capabilities",
    ):
        _check_int_column(name, getattr(batch, name), ESPDU_DTYPE[name].base)
    _check_int_column("dr_other_parameters", batch.dr_other_parameters, np.dtype(np.uint8))
    _check_int_column("head_change", batch.head_change, np.dtype(np.uint8))
    for name in ("entity_type", "alternative_entity_type"):
        column = np.asarray(getattr(batch, name))
        if column.dtype.kind == "i":  # negatives become huge: one comparison finds both
            column = column.view(column.dtype.str.replace("i", "u"))
        if len(column) and all(column[:, part].max() <= limit  # long strided reductions:
                               for part, limit in enumerate(_ENTITY_TYPE_MAX)):  # 3x faster
            continue  # than one broadcast comparison with an inner loop of 7
        bad = column > _ENTITY_TYPE_MAX
        if bad.any():
            row, part = (int(i) for i in np.argwhere(bad)[0])
            raise EncodeError(
                f"{name}.{_ENTITY_TYPE[part][0]} out of range for {_ENTITY_TYPE[part][1]} "
                f"in batch row {row}"
            )
    marking = np.asarray(batch.marking)
    if marking.dtype.kind != "S":
        raise EncodeError(f"marking must be a bytes (S11) column, not {marking.dtype}")
    if marking.dtype.itemsize > 11:
        long = np.char.str_len(marking) > 11
        if long.any():
            row = int(np.flatnonzero(long)[0])
            raise EncodeError(f"marking longer than 11 bytes in batch row {row}")


def encode_entity_states(batch: EntityStateBatch) -> bytearray:
    """Every entity's ESPDU, back to back: ``len(batch) * 144`` bytes written in place when
    no row has a head, else each headed PDU followed by its two Articulated Part records
    (see :func:`entity_state_offsets`)."""
    _check_ints(batch)
    _check_floats(batch)
    heads = np.asarray(batch.has_head, bool)
    columns: dict[str, np.ndarray | int] = {f.name: getattr(batch, f.name) for f in fields(batch)
                                            if f.name in ESPDU_DTYPE.names}
    columns["dr_other_parameters"] = _as_void15(batch.dr_other_parameters)
    columns.update(
        protocol_version=DIS_VERSION,
        pdu_type=int(PduType.ENTITY_STATE),
        protocol_family=int(ProtocolFamily.ENTITY_INFORMATION),
        length=ESPDU_SIZE,
        padding=0,
        number_of_variable_parameters=0,
    )
    if not heads.any():
        return _PLAN.encode(columns, len(batch))
    columns.update(length=np.where(heads, ESPDU_SIZE + HEAD_SIZE, ESPDU_SIZE),
                   number_of_variable_parameters=heads * len(HEAD_PARAMETERS))
    return _append_heads(_PLAN.encode(columns, len(batch)), batch, np.flatnonzero(heads))


def _append_heads(block: bytearray, batch: EntityStateBatch, rows: np.ndarray) -> bytearray:
    """Put each headed row's records after its 144 bytes. The rows between two heads stay
    one contiguous run, so the copies are one per head (per tracked avatar), not per row."""
    tails = head_parameters(np.asarray(batch.head)[rows], np.asarray(batch.head_change)[rows])
    out = uninitialized_bytearray(len(block) + len(rows) * HEAD_SIZE)  # all written below
    view = memoryview(out)
    source = memoryview(block)
    start = 0
    for k, cut in enumerate(((rows + 1) * ESPDU_SIZE).tolist()):
        at = start + k * HEAD_SIZE
        view[at:at + cut - start] = source[start:cut]
        view[at + cut - start:at + cut - start + HEAD_SIZE] = tails[k].tobytes()
        start = cut
    at = start + len(rows) * HEAD_SIZE
    view[at:] = source[start:]
    return out


def head_parameters(head: np.ndarray, change: np.ndarray) -> np.ndarray:
    """(h, HEAD_SIZE) bytes: each head's two Articulated Part records, as a PDU carries them
    after its 144 bytes (``head`` (h, 2) elevation and rotation, ``change`` (h,))."""
    records = np.zeros((len(head), len(HEAD_PARAMETERS)), ARTICULATED_PART_DTYPE)
    records["record_type"] = ARTICULATED_PART
    records["change_indicator"] = np.asarray(change)[:, None]
    records["parameter_type"] = HEAD_PARAMETERS
    records["value"] = head
    return records.view(np.uint8).reshape(len(head), HEAD_SIZE)


def entity_state_offsets(batch: EntityStateBatch) -> np.ndarray:
    """Where each row's PDU starts in :func:`encode_entity_states`' block, and its end
    (``len(batch) + 1`` byte offsets)."""
    sizes = np.where(np.asarray(batch.has_head, bool), ESPDU_SIZE + HEAD_SIZE, ESPDU_SIZE)
    return np.concatenate(([0], np.cumsum(sizes)))


def bundle_entity_states(block: bytes | bytearray, offsets: np.ndarray,
                         max_size: int) -> list[bytes]:
    """Cut a block of PDUs starting at ``offsets`` (the last one its end, relative to the
    block) into datagrams of at most ``max_size`` bytes, whole PDUs each, in order: one
    search per datagram, never a visit per PDU."""
    offsets = np.asarray(offsets, np.int64)
    if len(offsets) > 1 and (np.diff(offsets) == ESPDU_SIZE).all():
        return bundle_fixed(block, ESPDU_SIZE, max_size)
    check_bundle_size(max_size)
    at = offsets.tolist()  # bisect on a list: a numpy call per datagram costs 20x more
    out, start, last = [], 0, len(at) - 1
    while start < last:
        end = min(max(bisect.bisect_right(at, at[start] + max_size) - 1, start + 1), last)
        out.append(bytes(block[at[start]:at[end]]))
        start = end
    return out


def _as_void15(values: np.ndarray) -> np.ndarray:
    data = np.ascontiguousarray(values, np.uint8)
    if data.ndim != 2 or data.shape[1] != 15:
        raise EncodeError(f"dr_other_parameters must be (N, 15) bytes, not {data.shape}")
    return data.view("V15").reshape(len(data))


def _check_floats(batch: EntityStateBatch) -> None:
    """Refuse NaN, infinity and values a float32 field would turn into infinity.

    The whole-column test is the fast path; rows are located only when one fails.
    """
    limit = float(np.finfo(np.float32).max)
    for name in _FLOAT_COLUMNS:
        column = np.asarray(getattr(batch, name))
        narrowing = name != "location" and column.dtype != np.float32
        if np.isfinite(column).all() and not (narrowing and np.abs(column).max() > limit):
            continue
        bad = ~np.isfinite(column).all(axis=1)
        if narrowing:
            bad |= (np.abs(np.nan_to_num(column)) > limit).any(axis=1)
        raise EncodeError(f"non-finite {name} in batch row {int(np.flatnonzero(bad)[0])}")
    head = np.asarray(batch.head)
    if not (np.isfinite(head).all() and np.abs(head).max(initial=0.0) <= limit):
        bad = ~np.isfinite(head).all(axis=1) | (np.abs(np.nan_to_num(head)) > limit).any(axis=1)
        raise EncodeError(f"non-finite head in batch row {int(np.flatnonzero(bad)[0])}")


def decode_entity_states(block: bytes | memoryview) -> EntityStateBatch:
    """Struct-of-arrays from back-to-back 144-byte ESPDUs, every PDU checked at once."""
    if len(block) % ESPDU_SIZE:
        raise LengthMismatch(f"{len(block)} bytes is not a whole number of 144-byte ESPDUs")
    cols = _PLAN.decode(block)
    _check_block(block, cols)
    for name in (
        "protocol_version",
        "pdu_type",
        "protocol_family",
        "length",
        "padding",
        "number_of_variable_parameters",
    ):
        del cols[name]
    n = len(cols["timestamp"])
    cols["dr_other_parameters"] = cols["dr_other_parameters"].view(np.uint8).reshape(n, 15)
    return EntityStateBatch(**cols)


def entity_state_sizes(payload: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """The size of the Entity State PDU at each start as its variable parameter count says
    (int64): what its Length field must hold."""
    return ESPDU_SIZE + PARAMETER_SIZE * payload[starts + VP_COUNT_OFFSET].astype(np.int64)


def read_heads(payload: np.ndarray, starts: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The heads of the (whole, size-checked) Entity State PDUs at ``starts``: has_head (m,),
    head (m, 2) float32 and change indicator (m,), read as
    :func:`~dve.protocol.records.head_articulation` reads them (other records are left
    alone, a missing metric is 0). One pass per record position, not per PDU."""
    counts = payload[starts + VP_COUNT_OFFSET].astype(np.int64)
    has = np.zeros(len(starts), bool)
    head = np.zeros((len(starts), 2), np.float32)
    change = np.zeros(len(starts), np.uint8)
    for slot in range(int(counts.max(initial=0))):
        rows = np.flatnonzero(counts > slot)
        at = starts[rows] + ESPDU_SIZE + slot * PARAMETER_SIZE
        records = np.ascontiguousarray(payload[at[:, None] + np.arange(PARAMETER_SIZE)])
        records = records.view(ARTICULATED_PART_DTYPE)[:, 0]
        for metric, parameter_type in enumerate(HEAD_PARAMETERS):
            hit = ((records["record_type"] == ARTICULATED_PART) & (records["attached_to"] == 0)
                   & (records["parameter_type"] == parameter_type))
            head[rows[hit], metric] = records["value"][hit]
            change[rows[hit]] = records["change_indicator"][hit]
            has[rows[hit]] = True
    return has, head, change


def entity_state_block_offsets(block: bytes | memoryview) -> np.ndarray:
    """Where each PDU of back-to-back Entity States of any size starts, then the block's
    end (like :func:`entity_state_offsets`); LengthMismatch when they do not tile it.

    Every size is a whole number of 16-byte granules, so PDUs start on granules, and the
    next start follows from a granule's count byte: the starts are the path from granule 0,
    found by pointer doubling (log2 of the granules numpy passes, never a step per PDU).
    """
    data = np.frombuffer(block, np.uint8)
    size = len(data)
    if size % ESPDU_SIZE == 0 and not data[VP_COUNT_OFFSET::ESPDU_SIZE].any():
        return np.arange(0, size + 1, ESPDU_SIZE)  # no PDU has records: the usual block
    if size % PARAMETER_SIZE:
        raise LengthMismatch(f"{size} bytes is not a whole number of 16-byte granules")
    granules = size // PARAMETER_SIZE
    end, beyond = granules, granules + 1
    here = np.arange(granules)
    whole = here * PARAMETER_SIZE + ESPDU_SIZE <= size
    step = np.full(granules, beyond)
    step[whole] = np.minimum(
        here[whole] + entity_state_sizes(data, here[whole] * PARAMETER_SIZE) // PARAMETER_SIZE,
        beyond)
    jump = np.concatenate((step, [end, beyond]))
    reached = np.zeros(granules + 2, bool)
    reached[0] = True
    for _ in range(granules.bit_length() + 1):
        reached[jump[reached]] = True
        jump = jump[jump]
    if reached[beyond] or not reached[end]:
        raise LengthMismatch(f"{size} bytes are not whole Entity State PDUs")
    return np.flatnonzero(reached[: end + 1]) * PARAMETER_SIZE


def decode_entity_state_block(block: bytes | memoryview) -> EntityStateBatch:
    """Struct-of-arrays from back-to-back Entity State PDUs of any size (a tracked avatar's
    carries its head): every PDU checked at once, heads read into the head columns."""
    offsets = entity_state_block_offsets(block)
    if (np.diff(offsets) == ESPDU_SIZE).all():
        return decode_entity_states(block)
    data = np.frombuffer(block, np.uint8)
    starts = offsets[:-1]
    fixed = data[starts[:, None] + np.arange(ESPDU_SIZE)]
    if ((fixed[:, 8].astype(np.int64) << 8 | fixed[:, 9]) != np.diff(offsets)).any():
        raise LengthMismatch("an Entity State's Length field contradicts its records")
    has, head, change = read_heads(data, starts)
    fixed[:, 8:10] = ESPDU_SIZE >> 8, ESPDU_SIZE & 0xFF  # the 144 bytes, checked as such
    fixed[:, VP_COUNT_OFFSET] = 0
    batch = decode_entity_states(fixed.tobytes())
    batch.has_head, batch.head, batch.head_change = has, head, change
    return batch


def _check_block(block: bytes | memoryview, cols: dict[str, np.ndarray]) -> None:
    """Raise the same error class the scalar codec would for the first bad PDU."""
    version = cols["protocol_version"]
    ok = (version >= OLDEST_READABLE_VERSION) & (version <= DIS_VERSION)  # READABLE_VERSIONS
    ok &= cols["pdu_type"] == PduType.ENTITY_STATE
    ok &= cols["length"] == ESPDU_SIZE
    ok &= cols["number_of_variable_parameters"] == 0
    finite = [np.isfinite(cols[name]) for name in _FLOAT_COLUMNS]
    if ok.all() and all(f.all() for f in finite):  # no per-row reductions when all is well
        return
    for f in finite:
        ok &= f.all(axis=1)
    row = int(np.flatnonzero(~ok)[0])
    decode(bytes(block[row * ESPDU_SIZE : (row + 1) * ESPDU_SIZE]))  # raises its error
    raise UnknownPduType(f"row {row}: PDU type {cols['pdu_type'][row]} in an ESPDU block")
