"""The batch ESPDU codec against the scalar codec: same bytes, same values, same errors."""

from __future__ import annotations

import math
import struct
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, note, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from dve.protocol import errors
from dve.protocol.batch import (
    ESPDU_DTYPE,
    ESPDU_SIZE,
    EntityStateBatch,
    decode_entity_states,
    encode_entity_states,
)
from dve.protocol.codec import decode, encode
from dve.protocol.header import PduHeader
from dve.protocol.pdus import EntityStatePdu
from dve.protocol.records import (
    DeadReckoningParameters,
    EntityId,
    EntityMarking,
    EntityType,
    EulerAngles,
    VariableParameter,
    Vector3Double,
    Vector3Float,
)

SETTINGS = settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])

FLOAT_COLUMNS = (
    "location",
    "linear_velocity",
    "orientation",
    "dr_linear_acceleration",
    "dr_angular_velocity",
)
#: Byte offset of each float column in the ESPDU and the size of one of its values.
FLOAT_OFFSETS = {
    "linear_velocity": (36, 4),
    "location": (48, 8),
    "orientation": (72, 4),
    "dr_linear_acceleration": (104, 4),
    "dr_angular_velocity": (116, 4),
}

f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
#: Any finite double: huge, tiny, negative, subnormal, -0.0.
f64 = st.floats(allow_nan=False, allow_infinity=False)
marking_texts = st.text(st.characters(min_codepoint=1, max_codepoint=255), max_size=11)
ENTITY_TYPE_LIMITS = (0xFF, 0xFF, 0xFFFF, 0xFF, 0xFF, 0xFF, 0xFF)


@st.composite
def batches(draw: Any, min_rows: int = 0, max_rows: int = 12) -> EntityStateBatch:
    n = draw(st.integers(min_rows, max_rows))

    def array(dtype: Any, shape: Any, elements: Any) -> np.ndarray:
        return draw(hnp.arrays(dtype, shape, elements=elements))

    def entity_types() -> np.ndarray:
        rows = draw(
            st.lists(
                st.tuples(*(st.integers(0, limit) for limit in ENTITY_TYPE_LIMITS)),
                min_size=n,
                max_size=n,
            )
        )
        return np.array(rows, np.uint16).reshape(n, 7)

    texts = draw(st.lists(marking_texts, min_size=n, max_size=n))
    return EntityStateBatch(
        entity_id=array(np.uint16, (n, 3), st.integers(0, 0xFFFF)),
        location=array(np.float64, (n, 3), f64),
        linear_velocity=array(np.float32, (n, 3), f32),
        orientation=array(np.float32, (n, 3), f32),
        dr_algorithm=array(np.uint8, n, st.integers(0, 0xFF)),
        dr_linear_acceleration=array(np.float32, (n, 3), f32),
        dr_angular_velocity=array(np.float32, (n, 3), f32),
        entity_type=entity_types(),
        alternative_entity_type=entity_types(),
        force_id=array(np.uint8, n, st.integers(0, 0xFF)),
        appearance=array(np.uint32, n, st.integers(0, 0xFFFF_FFFF)),
        capabilities=array(np.uint32, n, st.integers(0, 0xFFFF_FFFF)),
        marking=np.array([t.encode("latin-1") for t in texts], "S11").reshape(n),
        marking_character_set=array(np.uint8, n, st.integers(0, 0xFF)),
        dr_other_parameters=array(np.uint8, (n, 15), st.integers(0, 0xFF)),
        timestamp=array(np.uint32, n, st.integers(0, 0xFFFF_FFFF)),
        exercise_id=array(np.uint8, n, st.integers(0, 0xFF)),
        pdu_status=array(np.uint8, n, st.integers(0, 0xFF)),
    )


def row_pdu(batch: EntityStateBatch, i: int) -> EntityStatePdu:
    """The scalar codec's record for row ``i`` of a batch."""

    def ints(column: np.ndarray) -> list[int]:
        return [int(v) for v in column[i]]

    def floats(column: np.ndarray) -> list[float]:
        return [float(v) for v in column[i]]

    return EntityStatePdu(
        header=PduHeader(
            exercise_id=int(batch.exercise_id[i]),
            timestamp=int(batch.timestamp[i]),
            pdu_status=int(batch.pdu_status[i]),
        ),
        entity_id=EntityId(*ints(batch.entity_id)),
        force_id=int(batch.force_id[i]),
        entity_type=EntityType(*ints(batch.entity_type)),
        alternative_entity_type=EntityType(*ints(batch.alternative_entity_type)),
        linear_velocity=Vector3Float(*floats(batch.linear_velocity)),
        location=Vector3Double(*floats(batch.location)),
        orientation=EulerAngles(*floats(batch.orientation)),
        appearance=int(batch.appearance[i]),
        dead_reckoning=DeadReckoningParameters(
            int(batch.dr_algorithm[i]),
            bytes(np.asarray(batch.dr_other_parameters[i], np.uint8)),
            Vector3Float(*floats(batch.dr_linear_acceleration)),
            Vector3Float(*floats(batch.dr_angular_velocity)),
        ),
        marking=EntityMarking(
            int(batch.marking_character_set[i]), batch.marking[i].decode("latin-1")
        ),
        capabilities=int(batch.capabilities[i]),
    )


#: dtype each decoded column must have (floats compared bit for bit, -0.0 included).
COLUMN_DTYPES = {
    "entity_id": np.uint16,
    "location": np.float64,
    "linear_velocity": np.float32,
    "orientation": np.float32,
    "dr_algorithm": np.uint8,
    "dr_linear_acceleration": np.float32,
    "dr_angular_velocity": np.float32,
    "entity_type": np.uint16,
    "alternative_entity_type": np.uint16,
    "force_id": np.uint8,
    "appearance": np.uint32,
    "capabilities": np.uint32,
    "marking_character_set": np.uint8,
    "dr_other_parameters": np.uint8,
    "timestamp": np.uint32,
    "exercise_id": np.uint8,
    "pdu_status": np.uint8,
}


def assert_same_batch(got: EntityStateBatch, want: EntityStateBatch) -> None:
    assert len(got) == len(want)
    for name, dtype in COLUMN_DTYPES.items():
        column = getattr(got, name)
        assert column.shape == getattr(want, name).shape, name
        assert np.asarray(column).dtype == dtype, name
        assert column.tobytes() == np.asarray(getattr(want, name), dtype).tobytes(), name
    assert [bytes(m) for m in got.marking] == [bytes(m) for m in want.marking]


@given(batches())
@SETTINGS
def test_batch_bytes_equal_scalar_bytes(batch: EntityStateBatch) -> None:
    block = encode_entity_states(batch)
    pdus = [row_pdu(batch, i) for i in range(len(batch))]
    assert isinstance(block, bytearray)  # written in place, never copied
    assert len(block) == ESPDU_SIZE * len(batch)
    assert block == b"".join(encode(p) for p in pdus)


@given(batches())
@SETTINGS
def test_batch_decode_of_scalar_bytes_gives_the_arrays(batch: EntityStateBatch) -> None:
    pdus = [row_pdu(batch, i) for i in range(len(batch))]
    block = b"".join(encode(p) for p in pdus)
    decoded = decode_entity_states(block)
    assert_same_batch(decoded, batch)
    assert_same_batch(decode_entity_states(memoryview(block)), batch)
    # and row by row the decoded batch says what the scalar decoder reads
    for i, pdu in enumerate(pdus):
        assert row_pdu(decoded, i) == decode(block[i * 144 : (i + 1) * 144]) == pdu


@given(batches(min_rows=1))
@SETTINGS
def test_batch_round_trip(batch: EntityStateBatch) -> None:
    assert_same_batch(decode_entity_states(encode_entity_states(batch)), batch)


def test_empty_batch() -> None:
    assert encode_entity_states(EntityStateBatch.zeros(0)) == b""
    assert len(decode_entity_states(b"")) == 0


def test_zeros_batch_matches_scalar_defaults() -> None:
    batch = EntityStateBatch.zeros(3)
    expected = encode(
        EntityStatePdu(
            dead_reckoning=DeadReckoningParameters(algorithm=2), marking=EntityMarking(1)
        )
    )
    assert encode_entity_states(batch) == expected * 3


def test_take_selects_rows() -> None:
    batch = EntityStateBatch.zeros(5)
    batch.entity_id[:, 2] = np.arange(5)
    sub = batch.take(np.array([4, 1]))
    assert sub.entity_id[:, 2].tolist() == [4, 1]
    block = encode_entity_states(batch.take(np.arange(5) % 2 == 0))
    assert [decode(block[i : i + 144]).entity_id.entity for i in range(0, len(block), 144)] == [
        0,
        2,
        4,
    ]


def test_dtype_is_the_wire_layout() -> None:
    assert ESPDU_DTYPE.itemsize == ESPDU_SIZE == 144
    offsets = {name: ESPDU_DTYPE.fields[name][1] for name in ESPDU_DTYPE.names}
    assert offsets["entity_id"] == 12
    assert offsets["force_id"] == 18
    assert offsets["number_of_variable_parameters"] == 19
    assert offsets["entity_type"] == 20
    assert offsets["alternative_entity_type"] == 28
    assert offsets["linear_velocity"] == 36
    assert offsets["location"] == 48
    assert offsets["orientation"] == 72
    assert offsets["appearance"] == 84
    assert offsets["dr_algorithm"] == 88
    assert offsets["dr_other_parameters"] == 89
    assert offsets["dr_linear_acceleration"] == 104
    assert offsets["dr_angular_velocity"] == 116
    assert offsets["marking_character_set"] == 128
    assert offsets["marking"] == 129
    assert offsets["capabilities"] == 140


# --- encode errors ------------------------------------------------------------------------


def _varied(n: int) -> EntityStateBatch:
    batch = EntityStateBatch.zeros(n)
    batch.entity_id[:] = np.arange(3 * n).reshape(n, 3)
    batch.location[:] = np.arange(3 * n).reshape(n, 3) * 1000.5
    batch.linear_velocity[:] = 1.5
    batch.marking[:] = [f"E{i}".encode() for i in range(n)]
    return batch


@pytest.mark.parametrize("column", FLOAT_COLUMNS)
@pytest.mark.parametrize("row", [0, 3, 6])
@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
def test_non_finite_row_raises_encode_error_naming_the_row(
    column: str, row: int, value: float
) -> None:
    batch = _varied(7)
    getattr(batch, column)[row, 1] = value
    if row < 6:
        getattr(batch, column)[6, 2] = value  # a later bad row must not be the one named
    with pytest.raises(errors.EncodeError, match=rf"\brow {row}\b"):
        encode_entity_states(batch)
    # the scalar codec refuses the same row
    with pytest.raises(errors.EncodeError):
        row_pdu(batch, row)


def test_finite_float64_too_large_for_float32_raises_encode_error() -> None:
    """Fails today: the column is checked before its cast to float32, so 1e39 is written as inf."""
    batch = _varied(3)
    batch.linear_velocity = np.zeros((3, 3), np.float64)
    batch.linear_velocity[2, 0] = 1e39
    with pytest.raises(errors.EncodeError, match=r"\brow 2\b"):
        encode_entity_states(batch)


@pytest.mark.parametrize(
    ("column", "index", "value"),
    [
        ("entity_id", (1, 0), 70000),
        ("entity_id", (1, 2), -1),
        ("entity_type", (1, 0), 256),
        ("entity_type", (1, 2), 70000),
        ("alternative_entity_type", (1, 6), -1),
        ("force_id", 1, 256),
        ("appearance", 1, 2**32),
        ("capabilities", 1, -1),
        ("timestamp", 1, 2**32),
        ("exercise_id", 1, 300),
        ("dr_algorithm", 1, 256),
    ],
)
def test_out_of_range_int_raises_encode_error(column: str, index: Any, value: int) -> None:
    """Fails today: numpy casts the column to the wire type and silently wraps the value.

    The scalar codec refuses the same value with EncodeError.
    """
    batch = _varied(3)
    wide = np.asarray(getattr(batch, column), np.int64).copy()
    wide[index] = value
    setattr(batch, column, wide)
    with pytest.raises(errors.EncodeError, match=r"\brow 1\b"):
        encode_entity_states(batch)


def test_too_long_marking_raises_encode_error() -> None:
    """Fails today: a marking longer than 11 bytes is cut silently (the scalar codec refuses)."""
    batch = _varied(3)
    batch.marking = np.array([b"ok", b"ABCDEFGHIJKL", b"ok"], "S12")
    with pytest.raises(errors.EncodeError):
        encode_entity_states(batch)
    with pytest.raises(errors.EncodeError):
        EntityStatePdu(marking=EntityMarking(1, "ABCDEFGHIJKL"))


# --- decode errors ------------------------------------------------------------------------


def scalar_error(block: bytes) -> type[errors.ProtocolError] | None:
    """The error the scalar codec raises for the first bad 144-byte row of a block."""
    for start in range(0, len(block) - len(block) % ESPDU_SIZE, ESPDU_SIZE):
        try:
            pdu = decode(block[start : start + ESPDU_SIZE])
        except errors.ProtocolError as exc:
            return type(exc)
        if not isinstance(pdu, EntityStatePdu):
            return errors.UnknownPduType  # a valid 144-byte PDU of another type
    return None


def batch_error(block: bytes) -> type[errors.ProtocolError] | None:
    try:
        decode_entity_states(block)
    except errors.ProtocolError as exc:
        return type(exc)
    return None


GOOD_BLOCK = encode_entity_states(_varied(5))


def _patch_row(row: int, offset: int, value: bytes, block: bytes = GOOD_BLOCK) -> bytes:
    at = row * ESPDU_SIZE + offset
    return block[:at] + value + block[at + len(value) :]


@pytest.mark.parametrize(
    ("block", "error"),
    [
        (_patch_row(2, 0, b"\x03"), errors.BadVersion),
        (_patch_row(4, 0, b"\xff"), errors.BadVersion),
        (_patch_row(1, 2, b"\x05"), errors.UnknownPduType),  # Service Request: not read
        (_patch_row(0, 2, b"\x63"), errors.UnknownPduType),
        (_patch_row(3, 48, struct.pack(">d", math.nan)), errors.NonFiniteValue),
        (_patch_row(3, 36, struct.pack(">f", math.inf)), errors.NonFiniteValue),
        (_patch_row(3, 120, struct.pack(">f", -math.inf)), errors.NonFiniteValue),
        (_patch_row(1, 8, struct.pack(">H", 100)), errors.LengthMismatch),
    ],
    ids=[
        "version-5",
        "version-255",
        "service-request",
        "type-99",
        "nan-location",
        "inf-velocity",
        "inf-angular",
        "length-100",
    ],
)
def test_bad_row_raises_the_scalar_error(block: bytes, error: type) -> None:
    assert scalar_error(block) is error
    with pytest.raises(error):
        decode_entity_states(block)


@pytest.mark.parametrize("extra", [1, 12, 100, 143, 145])
def test_block_not_a_multiple_of_144_raises_length_mismatch(extra: int) -> None:
    block = GOOD_BLOCK + bytes(extra)
    with pytest.raises(errors.LengthMismatch):
        decode_entity_states(block)
    # the scalar codec says the same of a PDU followed by bytes its length does not cover
    with pytest.raises(errors.LengthMismatch):
        decode(GOOD_BLOCK[:144] + bytes(extra))


def test_block_missing_bytes_raises_length_mismatch() -> None:
    with pytest.raises(errors.LengthMismatch):
        decode_entity_states(GOOD_BLOCK[:-1])
    with pytest.raises(errors.LengthMismatch):
        decode(GOOD_BLOCK[:-1])


VP_PDU = encode(EntityStatePdu(variable_parameters=[VariableParameter(1, b"a" * 15)]))


@pytest.mark.parametrize(
    "block",
    [
        # one row holding the first 144 bytes of a PDU with a variable parameter (length 160)
        GOOD_BLOCK[:144] + VP_PDU[:144] + GOOD_BLOCK[288:],
        # a row that claims one variable parameter but says it is 144 bytes long
        _patch_row(2, 19, b"\x01"),
        # nine real ESPDUs with one variable parameter each: 1440 bytes, ten "rows"
        VP_PDU * 9,
    ],
    ids=["length-160-row", "count-1-row", "nine-vp-pdus"],
)
def test_pdu_with_variable_parameters_raises_the_scalar_error(block: bytes) -> None:
    """Fails today: the batch decoder raises LengthMismatch (or BadVersion for the 9-PDU block,
    because it checks every row's version before any row's length), while the scalar codec
    raises TruncatedPdu for the first bad row: its header or count asks for more bytes than
    the 144-byte row holds."""
    expected = scalar_error(block)
    assert expected is errors.TruncatedPdu
    assert batch_error(block) is expected


@pytest.mark.parametrize(
    ("offset", "value"),
    [(8, struct.pack(">H", 200)), (2, b"\x04"), (2, b"\x0b"), (2, b"\x14")],
    ids=["length-200", "collision-type", "create-type", "data-type"],
)
def test_header_faults_raise_the_scalar_error(offset: int, value: bytes) -> None:
    """Fails today: a row whose length field exceeds 144 is TruncatedPdu to the scalar codec,
    and a row typed as another standard PDU is LengthMismatch to it (that PDU's layout does
    not fill 144 bytes); the batch decoder raises LengthMismatch / UnknownPduType."""
    block = _patch_row(1, offset, value)
    assert batch_error(block) is scalar_error(block)


def test_first_bad_row_decides_the_error() -> None:
    """Fails today: errors are raised by kind (version, type, length, NaN), not by row."""
    block = _patch_row(1, 48, struct.pack(">d", math.nan))
    block = _patch_row(3, 0, b"\x09", block)
    assert scalar_error(block) is errors.NonFiniteValue
    assert batch_error(block) is errors.NonFiniteValue


def test_family_and_padding_bytes_are_not_checked_by_either_codec() -> None:
    block = _patch_row(1, 3, b"\x09")
    block = _patch_row(2, 11, b"\x01", block)
    assert scalar_error(block) is None
    assert batch_error(block) is None


#: Offsets worth corrupting: the header, the VP count, and the first byte of each float.
CORRUPTIBLE = [*range(12), 19] + [
    start + k * size + j for start, size in FLOAT_OFFSETS.values() for k in range(3) for j in (0, 1)
]


@given(batches(min_rows=1, max_rows=6), st.data())
@settings(SETTINGS, phases=[Phase.explicit, Phase.reuse, Phase.generate])  # no slow shrinking
def test_corrupted_row_raises_what_the_scalar_codec_raises(
    batch: EntityStateBatch, data: Any
) -> None:
    """One corrupted byte (or NaN) in one row: both codecs reject or accept it alike."""
    block = bytearray(encode_entity_states(batch))
    row = data.draw(st.integers(0, len(batch) - 1))
    if data.draw(st.booleans()):
        # half the time one of the bytes that decide type, length and count
        offset = data.draw(st.sampled_from([2, 8, 9, 19]) | st.sampled_from(CORRUPTIBLE))
        block[row * 144 + offset] = data.draw(st.integers(0, 255))
    else:
        column = data.draw(st.sampled_from(FLOAT_COLUMNS))
        start, size = FLOAT_OFFSETS[column]
        at = row * 144 + start + size * data.draw(st.integers(0, 2))
        block[at : at + size] = struct.pack(">d" if size == 8 else ">f", math.nan)
    block = bytes(block)
    note(f"row {row}: {block[row * 144 : row * 144 + 144].hex()}")
    expected = scalar_error(block)
    assert batch_error(block) is expected
    if expected is None:
        decoded = decode_entity_states(block)
        for i in range(len(batch)):
            scalar = decode(block[i * 144 : (i + 1) * 144])
            assert _body(row_pdu(decoded, i)) == _body(scalar)
            assert (decoded.exercise_id[i], decoded.timestamp[i], decoded.pdu_status[i]) == (
                scalar.header.exercise_id,
                scalar.header.timestamp,
                scalar.header.pdu_status,
            )


def _body(pdu: Any) -> dict[str, Any]:
    return {k: v for k, v in pdu.fields().items() if k != "header"}
