"""Bundling several PDUs into one datagram and taking datagrams apart again."""

from __future__ import annotations

import itertools
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dve.protocol import errors
from dve.protocol.batch import EntityStateBatch, encode_entity_states
from dve.protocol.bundle import (
    DEFAULT_BUNDLE_SIZE,
    bundle,
    bundle_fixed,
    check_bundle_size,
    unbundle,
)
from dve.protocol.codec import decode, decode_datagram, encode
from dve.protocol.extension import JoinPdu
from dve.protocol.header import HEADER, HEADER_SIZE, MAX_PDU_SIZE
from dve.protocol.pdus import (
    AcknowledgePdu,
    CollisionPdu,
    DataPdu,
    EntityStatePdu,
    SignalPdu,
)
from dve.protocol.records import EntityId, VariableDatum, VariableParameter

SETTINGS = settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def espdu(n: int) -> bytes:
    return encode(EntityStatePdu(entity_id=EntityId(1, 1, n)))


def synthetic(size: int, tag: int = 0) -> bytes:
    """Bytes with a DIS header whose length field is ``size`` (the bundler reads only that)."""
    body = bytes((tag + i) % 256 for i in range(size - HEADER_SIZE))
    return HEADER.pack(7, 1, 1, 1, tag, size, 0, 0) + body


def flatten(datagrams: list[bytes]) -> list[bytes]:
    return [bytes(part) for datagram in datagrams for part in unbundle(datagram)]


# --- sizes ------------------------------------------------------------------------------------


def test_default_size_is_1400() -> None:
    assert DEFAULT_BUNDLE_SIZE == 1400
    pdus = [espdu(i) for i in range(100)]
    datagrams = bundle(pdus)
    assert all(len(d) <= 1400 for d in datagrams)
    assert [len(d) for d in datagrams[:-1]] == [9 * 144] * (len(datagrams) - 1)  # 10 = 1440
    assert len(datagrams) == 12  # ceil(100 / 9)
    assert flatten(datagrams) == pdus


@pytest.mark.parametrize("size", [12, 13, 144, 1400, 1500, 8192])
def test_check_bundle_size_accepts(size: int) -> None:
    assert check_bundle_size(size) == size


@pytest.mark.parametrize("size", [-1, 0, 11, 8193, 65535])
def test_check_bundle_size_refuses(size: int) -> None:
    with pytest.raises(ValueError):
        check_bundle_size(size)
    with pytest.raises(ValueError):
        bundle([espdu(0)], max_size=size)
    with pytest.raises(ValueError):
        bundle_fixed(espdu(0), 144, max_size=size)


def test_bundle_never_exceeds_8192() -> None:
    pdus = [espdu(i) for i in range(200)]
    datagrams = bundle(pdus, max_size=MAX_PDU_SIZE)
    assert all(len(d) <= MAX_PDU_SIZE for d in datagrams)
    assert len(datagrams[0]) == (MAX_PDU_SIZE // 144) * 144
    assert flatten(datagrams) == pdus


def test_order_is_kept() -> None:
    pdus = [
        encode(AcknowledgePdu(request_id=1)),
        espdu(2),
        encode(SignalPdu(data=b"chat")),
        encode(JoinPdu(client_name="c", nonce=3)),
        encode(CollisionPdu()),
        espdu(5),
    ]
    datagrams = bundle(pdus, max_size=300)
    assert flatten(datagrams) == pdus
    decoded = [pdu for d in datagrams for pdu in decode_datagram(d)]
    assert decoded == [decode(p) for p in pdus]


def test_oversize_pdu_travels_alone() -> None:
    big = encode(DataPdu(variable_datums=[VariableDatum(1, bytes(2000))]))
    assert 1400 < len(big) <= MAX_PDU_SIZE
    pdus = [espdu(1), espdu(2), big, espdu(3)]
    datagrams = bundle(pdus)
    assert datagrams == [espdu(1) + espdu(2), big, espdu(3)]
    assert decode_datagram(datagrams[1]) == [decode(big)]
    assert bundle([big]) == [big]
    assert bundle([big, big]) == [big, big]


def test_pdu_above_the_dis_maximum_is_refused() -> None:
    with pytest.raises(errors.OversizeMessage):
        bundle([espdu(0), bytes(MAX_PDU_SIZE + 1)])


def test_bundle_of_nothing() -> None:
    assert bundle([]) == []
    assert bundle(iter([])) == []


def test_bundle_accepts_any_iterable() -> None:
    assert bundle(espdu(i) for i in range(3)) == [espdu(0) + espdu(1) + espdu(2)]


def test_exact_fit_is_one_datagram() -> None:
    pdus = [synthetic(100, i) for i in range(14)]
    assert len(bundle(pdus, max_size=1400)) == 1
    assert len(bundle(pdus, max_size=1399)) == 2


# --- bundle_fixed ----------------------------------------------------------------------------


def _block(n: int) -> bytes:
    batch = EntityStateBatch.zeros(n)
    batch.entity_id[:, 2] = range(n)
    return encode_entity_states(batch)


@pytest.mark.parametrize("n", [0, 1, 9, 10, 100])
@pytest.mark.parametrize("max_size", [144, 1400, 1439, 1440, 8192])
def test_bundle_fixed_splits_on_pdu_boundaries(n: int, max_size: int) -> None:
    block = _block(n)
    datagrams = bundle_fixed(block, 144, max_size=max_size)
    assert b"".join(datagrams) == block
    assert all(len(d) % 144 == 0 and 0 < len(d) <= max_size for d in datagrams)
    per = max_size // 144
    assert [len(d) for d in datagrams[:-1]] == [per * 144] * (len(datagrams) - 1)
    assert len(datagrams) == -(-n // per)
    ids = [pdu.entity_id.entity for d in datagrams for pdu in decode_datagram(d)]
    assert ids == list(range(n))
    # the same split as bundling PDU by PDU
    assert datagrams == bundle([block[i : i + 144] for i in range(0, len(block), 144)], max_size)


def test_bundle_fixed_pdu_larger_than_max_travels_alone() -> None:
    block = _block(3)
    assert bundle_fixed(block, 144, max_size=100) == [block[:144], block[144:288], block[288:]]


@pytest.mark.parametrize(("length", "pdu_size"), [(145, 144), (143, 144), (10, 0), (10, -5)])
def test_bundle_fixed_refuses_a_ragged_block(length: int, pdu_size: int) -> None:
    with pytest.raises(ValueError):
        bundle_fixed(bytes(length), pdu_size)


# --- unbundle ------------------------------------------------------------------------------


def _with_length(data: bytes, length: int, at: int = 0) -> bytes:
    return data[: at + 8] + struct.pack(">H", length) + data[at + 10 :]


GOOD = espdu(1) + espdu(2)

BAD_BUNDLES = [
    ("empty", b""),
    ("zero length", _with_length(espdu(1), 0)),
    ("zero length second", _with_length(GOOD, 0, at=144)),
    ("length 11", _with_length(espdu(1), 11)),
    ("length 1", _with_length(GOOD, 1, at=144)),
    ("runs past the end", _with_length(espdu(1), 145)),
    ("second runs past the end", _with_length(GOOD, 200, at=144)),
    ("second truncated", GOOD[:-1]),
    ("trailing 1 byte", GOOD + b"\x07"),
    ("trailing 11 bytes", GOOD + bytes(11)),
    ("shorter than a header", GOOD[:11]),
    ("one byte", b"\x07"),
]


@pytest.mark.parametrize("datagram", [b[1] for b in BAD_BUNDLES], ids=[b[0] for b in BAD_BUNDLES])
def test_unbundle_rejects_lengths_that_do_not_add_up(datagram: bytes) -> None:
    with pytest.raises(errors.BadBundle) as info:
        unbundle(datagram)
    assert type(info.value) is errors.BadBundle and info.value.reason == "bad_bundle"
    with pytest.raises(errors.BadBundle):
        decode_datagram(datagram)


def test_unbundle_rejects_oversize_datagram() -> None:
    with pytest.raises(errors.OversizeMessage):
        unbundle(espdu(1) * 57)  # 8208 bytes
    with pytest.raises(errors.OversizeMessage):
        decode_datagram(bytes(MAX_PDU_SIZE + 1))


def test_unbundle_returns_views_of_every_pdu() -> None:
    parts = unbundle(GOOD)
    assert [bytes(p) for p in parts] == [espdu(1), espdu(2)]
    assert all(isinstance(p, memoryview) for p in parts)
    assert unbundle(memoryview(GOOD))[1].tobytes() == espdu(2)
    assert [bytes(p) for p in unbundle(bytearray(GOOD))] == [espdu(1), espdu(2)]


def test_unbundle_checks_lengths_only() -> None:
    """Length framing is separate from decoding: a 12-byte 'PDU' is framed, then refused."""
    header_only = _with_length(espdu(1)[:12], 12)
    assert [bytes(p) for p in unbundle(header_only + espdu(2))] == [header_only, espdu(2)]
    with pytest.raises(errors.TruncatedPdu):
        decode_datagram(header_only + espdu(2))


def test_a_bad_pdu_rejects_the_whole_datagram() -> None:
    bad_version = b"\x03" + espdu(2)[1:]
    with pytest.raises(errors.BadVersion):
        decode_datagram(espdu(1) + bad_version)
    with pytest.raises(errors.BadBundle):
        decode_datagram(espdu(1) + espdu(2) + b"junk")


def test_signal_padding_is_framed_by_the_length_field() -> None:
    signal = encode(SignalPdu(data=b"abcde"))  # 5 bytes + 3 padding
    assert len(signal) == 40
    datagrams = bundle([signal, espdu(1)])
    assert decode_datagram(datagrams[0]) == [decode(signal), decode(espdu(1))]


# --- property ---------------------------------------------------------------------------------

pdu_sizes = st.one_of(
    st.integers(HEADER_SIZE, 200),
    st.integers(HEADER_SIZE, MAX_PDU_SIZE),
    st.sampled_from([HEADER_SIZE, 144, 1400, 1401, MAX_PDU_SIZE]),
)
real_pdus = st.sampled_from(
    [
        espdu(7),
        encode(EntityStatePdu(variable_parameters=[VariableParameter()] * 3)),
        encode(SignalPdu(data=b"x" * 13)),
        encode(JoinPdu(client_name="p", nonce=1)),
        encode(DataPdu(variable_datums=[VariableDatum(1, bytes(3000))])),
        encode(CollisionPdu()),
    ]
)
pdu_lists = st.lists(
    st.one_of(st.builds(synthetic, pdu_sizes, st.integers(0, 255)), real_pdus), max_size=40
)
max_sizes = st.one_of(st.integers(HEADER_SIZE, MAX_PDU_SIZE), st.just(DEFAULT_BUNDLE_SIZE))


@given(pdu_lists, max_sizes)
@SETTINGS
def test_unbundle_of_bundle_is_identity(pdus: list[bytes], max_size: int) -> None:
    datagrams = bundle(pdus, max_size=max_size)
    assert flatten(datagrams) == pdus
    for datagram in datagrams:
        parts = unbundle(datagram)
        assert len(datagram) <= MAX_PDU_SIZE
        # at most max_size, unless one oversize PDU travels alone
        assert len(datagram) <= max_size or len(parts) == 1
    # greedy: the next datagram's first PDU would not have fitted into the previous one
    for first, second in itertools.pairwise(datagrams):
        assert len(first) + len(bytes(unbundle(second)[0])) > max_size


@given(st.lists(real_pdus, max_size=30), max_sizes)
@SETTINGS
def test_bundles_of_real_pdus_decode(pdus: list[bytes], max_size: int) -> None:
    decoded = [pdu for d in bundle(pdus, max_size) for pdu in decode_datagram(d)]
    assert decoded == [decode(p) for p in pdus]
