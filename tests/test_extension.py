"""dve's extension PDUs: DIS header + versioned msgpack body, checked against its schema."""

from __future__ import annotations

import dataclasses
import math
import pickle
import struct
from collections.abc import Iterator
from dataclasses import field
from typing import Any

import msgpack
import pytest
from hypothesis import given
from hypothesis import strategies as st

from dve.protocol import errors
from dve.protocol.codec import decode, decode_datagram, encode
from dve.protocol.extension import (
    EXTENSION_FAMILY,
    EXTENSION_PDUS,
    AuthTrailerPdu,
    AvatarControlPdu,
    EventSequencePdu,
    ExtensionPdu,
    ForceFeedbackPdu,
    GonePdu,
    GroupKeyPdu,
    GroupPlan,
    HapticStatePdu,
    HeartbeatPdu,
    InterestPdu,
    JoinChallengePdu,
    JoinPdu,
    LeavePdu,
    MediumInterest,
    NackPdu,
    StatusReportPdu,
    StatusRequestPdu,
    TrackerSensor,
    TrackerStatePdu,
    WelcomePdu,
    extension_pdu,
)
from dve.protocol.header import HEADER, HEADER_SIZE, MAX_PDU_SIZE, PduHeader
from dve.protocol.pdus import STANDARD_PDUS
from dve.protocol.records import EntityId

from pdu_strategies import entity_ids, hypothesis_settings, tuples_of
from pdu_strategies import plain_headers as headers

SETTINGS = hypothesis_settings(max_examples=40)

# --- strategies ---------------------------------------------------------------------------

#: Every integer msgpack can carry.
ints = st.integers(-(2**63), 2**64 - 1)
floats = st.floats(allow_nan=False, allow_infinity=False)
texts = st.text(max_size=30)
tokens = st.binary(max_size=32)
vec3 = st.tuples(floats, floats, floats)
quaternions = st.tuples(floats, floats, floats, floats)
sensors = st.builds(
    TrackerSensor,
    sensor=ints,
    position=vec3,
    orientation=quaternions,
    timestamp=floats,
    linear_velocity=st.none() | vec3,
    angular_velocity=st.none() | vec3,
    linear_acceleration=st.none() | vec3,
    lost=st.booleans(),
)
media = st.builds(
    MediumInterest,
    medium=texts,
    aura=floats,
    focus=floats,
    nimbus=floats,
    focus_half_angle=st.none() | floats,
)

#: A strategy for every extension PDU class dve declares.
EXTENSION_STRATEGIES: dict[type, Any] = {
    JoinPdu: st.builds(
        JoinPdu,
        header=headers,
        client_name=texts,
        nonce=ints,
        wants_avatar=st.booleans(),
        multicast=st.booleans(),
        capabilities=tuples_of(texts, 5),
        cookie=tokens,
        previous_token=tokens,
    ),
    WelcomePdu: st.builds(
        WelcomePdu,
        header=headers,
        nonce=ints,
        session_token=tokens,
        site=ints,
        application=ints,
        avatar=st.none() | entity_ids,
        group_plan=st.builds(GroupPlan, floats, texts, ints, ints),
        world_hash=texts,
        world_url=texts,
        simulation_time=floats,
        heartbeat_interval=floats,
        timeout=floats,
        event_source=texts,
        group_key_id=ints,
        group_key=tokens,
    ),
    LeavePdu: st.builds(LeavePdu, header=headers, session_token=tokens, reason=texts),
    HeartbeatPdu: st.builds(
        HeartbeatPdu, header=headers, session_token=tokens, sequence=ints, sent_time=floats,
        group_key_id=ints,
    ),
    InterestPdu: st.builds(
        InterestPdu,
        header=headers,
        entity_id=entity_ids,
        media=tuples_of(media, 8),
        cells=tuples_of(ints, 40),
    ),
    TrackerStatePdu: st.builds(
        TrackerStatePdu,
        header=headers,
        entity_id=entity_ids,
        sensors=tuples_of(sensors, 4),
        buttons=tuples_of(st.booleans(), 256),
        analog=tuples_of(floats, 20),
    ),
    HapticStatePdu: st.builds(
        HapticStatePdu,
        header=headers,
        entity_id=entity_ids,
        tool_position=vec3,
        tool_orientation=quaternions,
        tool_velocity=vec3,
        commanded_force=vec3,
        timestamp=floats,
        buttons=tuples_of(st.booleans(), 32),
    ),
    ForceFeedbackPdu: st.builds(
        ForceFeedbackPdu,
        header=headers,
        entity_id=entity_ids,
        force=vec3,
        contact_point=vec3,
        contact_normal=vec3,
        stiffness=floats,
        damping=floats,
        timestamp=floats,
    ),
    NackPdu: st.builds(
        NackPdu, header=headers, channel=ints, ranges=tuples_of(st.tuples(ints, ints), 30)
    ),
    EventSequencePdu: st.builds(EventSequencePdu, header=headers, channel=ints, sequence=ints),
    GonePdu: st.builds(GonePdu, header=headers, channel=ints, first_available=ints),
    AuthTrailerPdu: st.builds(
        AuthTrailerPdu, header=headers, session_token=tokens, counter=ints, mac=tokens
    ),
    AvatarControlPdu: st.builds(
        AvatarControlPdu,
        header=headers,
        entity_id=entity_ids,
        velocity=vec3,
        yaw_rate=floats,
    ),
    StatusRequestPdu: st.builds(StatusRequestPdu, header=headers, nonce=ints),
    StatusReportPdu: st.builds(
        StatusReportPdu,
        header=headers,
        nonce=ints,
        stats=st.dictionaries(texts, floats, max_size=10),
    ),
    JoinChallengePdu: st.builds(JoinChallengePdu, header=headers, nonce=ints, cookie=tokens),
    GroupKeyPdu: st.builds(GroupKeyPdu, header=headers, group_key_id=ints, group_key=tokens),
}

DVE_TYPES = (
    JoinPdu,
    WelcomePdu,
    LeavePdu,
    HeartbeatPdu,
    InterestPdu,
    TrackerStatePdu,
    HapticStatePdu,
    ForceFeedbackPdu,
    NackPdu,
    EventSequencePdu,
    GonePdu,
    AuthTrailerPdu,
    AvatarControlPdu,
    StatusRequestPdu,
    StatusReportPdu,
    JoinChallengePdu,
    GroupKeyPdu,
)
extension_pdus = st.one_of(*EXTENSION_STRATEGIES.values())


def test_strategies_cover_every_declared_extension_pdu() -> None:
    declared = {cls for pdu_type, cls in EXTENSION_PDUS.items() if pdu_type != 169}
    assert declared == set(EXTENSION_STRATEGIES) == set(DVE_TYPES)


def frame(pdu_type: int, body: bytes, family: int = EXTENSION_FAMILY, version: int = 7) -> bytes:
    """A DIS header with the right length in front of a raw body."""
    return HEADER.pack(version, 1, pdu_type, family, 0, HEADER_SIZE + len(body), 0, 0) + body


def packed(body: Any) -> bytes:
    return msgpack.packb(body, use_bin_type=True)


# --- round trips ----------------------------------------------------------------------------


@given(extension_pdus)
@SETTINGS
def test_round_trip(pdu: ExtensionPdu) -> None:
    data = encode(pdu)
    assert len(data) == pdu.header.length <= MAX_PDU_SIZE
    assert struct.unpack_from(">H", data, 8)[0] == len(data)
    back = decode(data)
    assert type(back) is type(pdu)
    assert back == pdu
    assert back.header == pdu.header  # the header is not part of ==, so check it on its own
    assert back.fields() == pdu.fields()
    assert encode(back) == data
    assert decode(memoryview(data)) == pdu
    assert decode_datagram(data) == [pdu]


@given(extension_pdus)
@SETTINGS
def test_pickle_round_trip(pdu: ExtensionPdu) -> None:
    back = pickle.loads(pickle.dumps(pdu))
    assert back == pdu
    assert back.header == pdu.header
    assert encode(back) == encode(pdu)


@given(extension_pdus)
@SETTINGS
def test_body_is_a_versioned_msgpack_map(pdu: ExtensionPdu) -> None:
    data = encode(pdu)
    assert data[0] == 7
    assert data[2] == pdu.PDU_TYPE
    assert data[3] == EXTENSION_FAMILY == 150
    body = msgpack.unpackb(data[HEADER_SIZE:], raw=False)
    assert isinstance(body, dict)
    assert body.pop("v") == pdu.SCHEMA_VERSION
    assert list(body) == [f.name for f in dataclasses.fields(pdu) if f.name != "header"]


@given(headers)
@SETTINGS
def test_header_fields_survive(header: PduHeader) -> None:
    pdu = JoinPdu(header=header, client_name="x", nonce=1)
    assert pdu.header.pdu_type == 150 and pdu.header.protocol_family == 150
    back = decode(encode(pdu))
    assert back.header == header._replace(
        pdu_type=150, protocol_family=150, length=len(encode(pdu))
    )


def test_types_and_family() -> None:
    reserved = set(range(129, 136)) | {200, 201}
    for pdu_type, cls in EXTENSION_PDUS.items():
        assert pdu_type == cls.PDU_TYPE
        assert 150 <= pdu_type <= 255
        assert pdu_type not in reserved
        assert pdu_type not in STANDARD_PDUS
        assert cls.FAMILY == EXTENSION_FAMILY == 150
        assert cls.SCHEMA_VERSION >= 1


def test_extension_pdus_are_frozen() -> None:
    pdu = LeavePdu(session_token=b"t")
    with pytest.raises(dataclasses.FrozenInstanceError):
        pdu.reason = "x"  # type: ignore[misc]


def test_lists_become_tuples_and_ints_floats() -> None:
    pdu = TrackerStatePdu(
        entity_id=[1, 2, 3],
        sensors=[TrackerSensor(0, [1, 2, 3], [0, 0, 0, 1], 5)],
        buttons=[True, False],
        analog=[1, 2],
    )
    assert pdu.entity_id == EntityId(1, 2, 3) and isinstance(pdu.entity_id, EntityId)
    assert pdu.buttons == (True, False)
    assert pdu.analog == (1.0, 2.0) and all(type(a) is float for a in pdu.analog)
    assert pdu.sensors[0].position == (1.0, 2.0, 3.0)
    assert decode(encode(pdu)) == pdu


def test_replace() -> None:
    pdu = JoinPdu(client_name="alice", nonce=7, header=PduHeader(exercise_id=3))
    other = pdu.replace(nonce=8)
    assert other.nonce == 8 and other.client_name == "alice"
    assert other.header.exercise_id == 3
    assert pdu.nonce == 7
    assert decode(encode(other)) == other
    longer = pdu.replace(client_name="a" * 100)
    assert longer.header.length == len(encode(longer)) > pdu.header.length
    with pytest.raises(errors.EncodeError):
        pdu.replace(nonce="eight")
    with pytest.raises(errors.EncodeError):
        TrackerStatePdu(entity_id=EntityId()).replace(buttons=(True,) * 257)


# --- max_len boundaries ---------------------------------------------------------------------

MAX_LEN_CASES = [
    (TrackerStatePdu, "buttons", True, 256, {"entity_id": EntityId()}),
    (TrackerStatePdu, "analog", 0.5, 128, {"entity_id": EntityId()}),
    (HapticStatePdu, "buttons", False, 32, {
        "entity_id": EntityId(), "tool_position": (0, 0, 0), "tool_orientation": (0, 0, 0, 1),
        "tool_velocity": (0, 0, 0), "commanded_force": (0, 0, 0), "timestamp": 0.0,
    }),
    (InterestPdu, "cells", 12345, 1024, {"entity_id": EntityId()}),
    (InterestPdu, "media", MediumInterest("sight", 1, 2, 3), 8, {"entity_id": EntityId()}),
    (NackPdu, "ranges", (1, 2), 256, {"channel": 0}),
]  # fmt: skip


@pytest.mark.parametrize(
    ("cls", "name", "item", "limit", "base"), MAX_LEN_CASES, ids=lambda v: getattr(v, "__name__", v)
)
def test_list_limits(cls: type, name: str, item: Any, limit: int, base: dict[str, Any]) -> None:
    at_limit = cls(**base, **{name: (item,) * limit})
    assert len(getattr(decode(encode(at_limit)), name)) == limit
    with pytest.raises(errors.EncodeError):
        cls(**base, **{name: (item,) * (limit + 1)})
    # a body over the limit that another sender wrote is refused on receipt
    body = msgpack.unpackb(encode(at_limit)[HEADER_SIZE:], raw=False)
    body[name].append(body[name][0])
    with pytest.raises(errors.SchemaMismatch):
        decode(frame(cls.PDU_TYPE, packed(body)))


def test_257_buttons_refused() -> None:
    body = {"v": 1, "entity_id": [1, 2, 3], "buttons": [True] * 257}
    with pytest.raises(errors.SchemaMismatch, match="buttons"):
        decode(frame(155, packed(body)))
    assert decode(frame(155, packed({**body, "buttons": [True] * 256}))).buttons == (True,) * 256


# --- schema checks on receipt ------------------------------------------------------------------

JOIN = {"v": 2, "client_name": "bob", "nonce": 42}
HEARTBEAT = {"v": 2, "session_token": b"tok", "sequence": 1, "sent_time": 2.5}
WELCOME = {
    "v": 2,
    "nonce": 1,
    "session_token": b"t",
    "site": 1,
    "application": 2,
    "avatar": [1, 2, 3],
    "group_plan": {"cell_size": 100.0, "group_base": "239.1.0.0", "group_count": 16, "port": 3000},
    "world_hash": "abc",
    "world_url": "file:///w",
    "simulation_time": 0.0,
    "heartbeat_interval": 1.0,
    "timeout": 12.0,
}
SENSOR = {"sensor": 0, "position": [0.0, 0.0, 0.0], "orientation": [0, 0, 0, 1], "timestamp": 0.0}
TRACKER = {"v": 1, "entity_id": [1, 2, 3], "sensors": [SENSOR]}
FORCE = {
    "v": 1,
    "entity_id": [1, 2, 3],
    "force": [0, 0, 0],
    "contact_point": [0, 0, 0],
    "contact_normal": [0, 0, 1],
    "stiffness": 1.0,
    "damping": 1.0,
    "timestamp": 0.0,
}
INTEREST = {"v": 1, "entity_id": [1, 2, 3]}
MEDIUM = {"medium": "sight", "aura": 1.0, "focus": 1.0, "nimbus": 1.0}
PLAN = WELCOME["group_plan"]


def test_valid_hand_written_bodies_decode() -> None:
    assert decode(frame(150, packed(JOIN))) == JoinPdu(client_name="bob", nonce=42)
    assert decode(frame(153, packed(HEARTBEAT))) == HeartbeatPdu(
        session_token=b"tok", sequence=1, sent_time=2.5
    )
    welcome = decode(frame(151, packed(WELCOME)))
    assert welcome.avatar == EntityId(1, 2, 3)
    assert welcome.group_plan == GroupPlan(100.0, "239.1.0.0", 16, 3000)
    assert decode(frame(151, packed({**WELCOME, "avatar": None}))).avatar is None
    # field order on the wire does not matter, records may come as maps
    reordered = {"nonce": 42, "client_name": "bob", "v": 2}
    assert decode(frame(150, packed(reordered))) == JoinPdu(client_name="bob", nonce=42)
    as_map = {**WELCOME, "avatar": {"site": 1, "application": 2, "entity": 3}}
    assert decode(frame(151, packed(as_map))).avatar == EntityId(1, 2, 3)
    assert decode(frame(155, packed(TRACKER))).sensors[0].orientation == (0.0, 0.0, 0.0, 1.0)
    assert decode(frame(157, packed(FORCE))).contact_normal == (0.0, 0.0, 1.0)
    assert decode(frame(154, packed({**INTEREST, "media": [MEDIUM]}))).media[0].aura == 1.0


def test_sensor_limit_is_bounded_by_the_pdu_size() -> None:
    """64 sensors (the schema's max_len) never fit in one 8192-byte PDU: every sensor is
    a msgpack map with its field names, 257 bytes with all velocities set, so 31 fit."""
    full = TrackerSensor(0, (0.5, 0, 0), (0, 0, 0, 1), 0.0, (1, 1, 1), (1, 1, 1), (1, 1, 1))
    with pytest.raises(errors.OversizeMessage):
        TrackerStatePdu(entity_id=EntityId(), sensors=(full,) * 64)
    assert decode(encode(TrackerStatePdu(entity_id=EntityId(), sensors=(full,) * 31))).sensors


SCHEMA_CASES: list[tuple[str, int, bytes]] = [
    # not msgpack
    ("never-used byte", 150, b"\xc1"),
    ("truncated map", 150, packed(JOIN)[:-1]),
    ("empty body", 150, b""),
    ("extra data", 150, packed(JOIN) + b"\x00"),
    ("bad utf-8", 150, b"\x81\xa1v\x01" + b"\x81\xa2\xff\xfe\x01"),
    ("bad timestamp ext", 150, b"\xc7\x03\xff\x00\x00\x00"),
    # not a map
    ("list", 150, packed([1, "bob", 42])),
    ("int", 150, packed(1)),
    ("str", 150, packed("bob")),
    ("nil", 150, packed(None)),
    ("bin", 150, packed(b"\x81\xa1v\x01")),
    # version
    ("no v", 150, packed({"client_name": "bob", "nonce": 42})),
    ("v 3", 150, packed({**JOIN, "v": 3})),
    ("v 1 (before the cookie)", 150, packed({**JOIN, "v": 1})),
    ("v 0", 150, packed({**JOIN, "v": 0})),
    ("v str", 150, packed({**JOIN, "v": "1"})),
    ("v nil", 150, packed({**JOIN, "v": None})),
    # unknown fields
    ("unknown field", 150, packed({**JOIN, "evil": 1})),
    ("bytes key", 150, packed({"v": 2, "client_name": "bob", b"nonce": 42})),
    ("header in body", 150, packed({**JOIN, "header": [7, 1, 1, 1, 0, 0, 0, 0]})),
    ("unknown nested field", 151, packed({**WELCOME, "group_plan": {**PLAN, "x": 1}})),
    ("unknown record field", 151, packed({**WELCOME, "avatar": {"site": 1, "planet": 3}})),
    ("unknown sensor field", 155, packed({**TRACKER, "sensors": [{**SENSOR, "x": 1}]})),
    # missing fields
    ("missing nonce", 150, packed({"v": 2, "client_name": "bob"})),
    ("missing client_name", 150, packed({"v": 2, "nonce": 42})),
    ("missing nested", 151, packed({**WELCOME, "group_plan": {"cell_size": 1.0}})),
    ("missing token", 153, packed({"v": 2, "sequence": 1, "sent_time": 0.0})),
    ("missing sensor position", 155, packed({**TRACKER, "sensors": [{"sensor": 0}]})),
    # wrong types
    ("nonce str", 150, packed({**JOIN, "nonce": "42"})),
    ("nonce float", 150, packed({**JOIN, "nonce": 42.0})),
    ("nonce bool", 150, packed({**JOIN, "nonce": True})),
    ("nonce nil", 150, packed({**JOIN, "nonce": None})),
    ("bool as int", 150, packed({**JOIN, "wants_avatar": 1})),
    ("name bytes", 150, packed({**JOIN, "client_name": b"bob"})),
    ("capabilities str", 150, packed({**JOIN, "capabilities": "abc"})),
    ("capabilities ints", 150, packed({**JOIN, "capabilities": [1, 2]})),
    ("token str", 153, packed({**HEARTBEAT, "session_token": "tok"})),
    ("time str", 153, packed({**HEARTBEAT, "sent_time": "now"})),
    ("time bool", 153, packed({**HEARTBEAT, "sent_time": False})),
    ("avatar short", 151, packed({**WELCOME, "avatar": [1, 2]})),
    ("avatar str", 151, packed({**WELCOME, "avatar": "1.2.3"})),
    ("plan list", 151, packed({**WELCOME, "group_plan": [1.0, "g", 1]})),
    ("sensor list", 155, packed({**TRACKER, "sensors": [list(SENSOR.values())]})),
    ("vec3 of 2", 155, packed({**TRACKER, "sensors": [{**SENSOR, "position": [0.0, 0.0]}]})),
    ("quaternion of 3", 155, packed({**TRACKER, "sensors": [{**SENSOR, "orientation": [0, 1]}]})),
    ("vec3 of 4", 157, packed({**FORCE, "contact_normal": [0, 0, 0, 1]})),
    ("sensor int", 155, packed({**TRACKER, "sensors": [5]})),
    ("buttons ints", 155, packed({**TRACKER, "buttons": [1, 0]})),
    ("range of 3", 158, packed({"v": 1, "channel": 1, "ranges": [[1, 2, 3]]})),
    ("cells map", 154, packed({**INTEREST, "cells": {"a": 1}})),
    # non-finite floats
    ("NaN time", 153, packed({**HEARTBEAT, "sent_time": math.nan})),
    ("inf time", 153, packed({**HEARTBEAT, "sent_time": math.inf})),
    ("-inf analog", 155, packed({**TRACKER, "analog": [0.0, -math.inf]})),
    ("NaN sensor time", 155, packed({**TRACKER, "sensors": [{**SENSOR, "timestamp": math.nan}]})),
    ("NaN stiffness", 157, packed({**FORCE, "stiffness": math.nan})),
    ("NaN cell size", 151, packed({**WELCOME, "group_plan": {**PLAN, "cell_size": math.nan}})),
    ("inf focus", 154, packed({**INTEREST, "media": [{**MEDIUM, "focus": math.inf}]})),
    # list limits
    ("257 buttons", 155, packed({**TRACKER, "buttons": [False] * 257})),
    ("129 analog", 155, packed({**TRACKER, "analog": [0.0] * 129})),
    ("1025 cells", 154, packed({**INTEREST, "cells": list(range(1025))})),
    ("9 media", 154, packed({**INTEREST, "media": [MEDIUM] * 9})),
    ("257 ranges", 158, packed({"v": 1, "channel": 1, "ranges": [[1, 2]] * 257})),
]  # fmt: skip


@pytest.mark.parametrize(
    ("pdu_type", "body"), [c[1:] for c in SCHEMA_CASES], ids=[c[0] for c in SCHEMA_CASES]
)
def test_schema_mismatch(pdu_type: int, body: bytes) -> None:
    data = frame(pdu_type, body)
    with pytest.raises(errors.SchemaMismatch) as info:
        decode(data)
    assert type(info.value) is errors.SchemaMismatch
    assert info.value.reason == "schema_mismatch"
    with pytest.raises(errors.SchemaMismatch):
        decode_datagram(data)


@pytest.mark.parametrize("version", [True, 1.0], ids=["true", "float"])
def test_version_must_be_the_integer(version: Any) -> None:
    """Fails today: ``version != SCHEMA_VERSION`` lets ``True`` and ``1.0`` pass for 1,
    though every other integer field refuses booleans and floats."""
    with pytest.raises(errors.SchemaMismatch):
        decode(frame(150, packed({**JOIN, "v": version})))


def test_extension_type_outside_its_family_is_unknown() -> None:
    with pytest.raises(errors.UnknownPduType):
        decode(frame(150, packed(JOIN), family=1))
    with pytest.raises(errors.UnknownPduType):
        decode(frame(150, packed(JOIN), family=0))


def test_undeclared_extension_type_is_unknown() -> None:
    """169 is free (the declaration test's fixture removes its PDU again)."""
    with pytest.raises(errors.UnknownPduType):
        decode(frame(169, packed({"v": 1})))


def test_extension_bad_version_and_lengths() -> None:
    data = frame(150, packed(JOIN))
    with pytest.raises(errors.BadVersion):
        decode(frame(150, packed(JOIN), version=3))
    with pytest.raises(errors.TruncatedPdu):
        decode(data[:-1])
    with pytest.raises(errors.LengthMismatch):
        decode(data + b"\x00")


# --- construction errors ---------------------------------------------------------------------


@pytest.mark.parametrize(
    ("cls", "kwargs"),
    [
        (HeartbeatPdu, {"session_token": b"t", "sequence": 1, "sent_time": math.nan}),
        (HeartbeatPdu, {"session_token": b"t", "sequence": 1, "sent_time": math.inf}),
        (HeartbeatPdu, {"session_token": "t", "sequence": 1, "sent_time": 0.0}),
        (HeartbeatPdu, {"session_token": b"t", "sequence": 1.5, "sent_time": 0.0}),
        (JoinPdu, {"client_name": 5, "nonce": 1}),
        (JoinPdu, {"client_name": "a", "nonce": True}),
        (JoinPdu, {"client_name": "a", "nonce": 1, "capabilities": "abc"}),
        (TrackerStatePdu, {"entity_id": EntityId(), "buttons": (True,) * 257}),
        (TrackerStatePdu, {"entity_id": EntityId(), "analog": (math.nan,)}),
        (TrackerStatePdu, {"entity_id": (1, 2)}),
        (InterestPdu, {"entity_id": EntityId(), "cells": tuple(range(1025))}),
    ],
    ids=lambda v: repr(v)[:30],
)
def test_construction_errors(cls: type, kwargs: dict[str, Any]) -> None:
    with pytest.raises(errors.EncodeError):
        cls(**kwargs)


@pytest.mark.parametrize("nonce", [2**64, -(2**63) - 1, 10**30])
def test_integer_msgpack_cannot_carry_raises_encode_error(nonce: int) -> None:
    """Fails today: msgpack raises OverflowError from ``__post_init__``."""
    with pytest.raises(errors.EncodeError):
        JoinPdu(client_name="a", nonce=nonce)


def test_text_utf8_cannot_carry_raises_encode_error() -> None:
    """Fails today: a lone surrogate makes msgpack raise UnicodeEncodeError."""
    with pytest.raises(errors.EncodeError):
        JoinPdu(client_name="\ud800", nonce=1)


@pytest.mark.parametrize(
    "header", [PduHeader(exercise_id=256), PduHeader(timestamp=-1), PduHeader(pdu_status=300)]
)
def test_out_of_range_header_raises_encode_error_at_construction(header: PduHeader) -> None:
    """Fails today: the header is first packed in encode(), which raises struct.error."""
    with pytest.raises(errors.EncodeError):
        JoinPdu(header=header, client_name="a", nonce=1)


def test_oversize_body_raises_oversize_message() -> None:
    with pytest.raises(errors.OversizeMessage):
        LeavePdu(session_token=b"t", reason="x" * MAX_PDU_SIZE)
    fits = LeavePdu(session_token=b"", reason="x" * (MAX_PDU_SIZE - HEADER_SIZE - 40))
    assert len(encode(fits)) <= MAX_PDU_SIZE


# --- declaring a new extension PDU -----------------------------------------------------------


@pytest.fixture
def chat_pdu() -> Iterator[type[ExtensionPdu]]:
    """A PDU declared by one decorator, removed again so other tests do not see it."""
    assert 169 not in EXTENSION_PDUS

    @extension_pdu(pdu_type=169, version=3)
    class ChatPdu(ExtensionPdu):
        text: str
        channel: int = 0
        recipients: tuple[int, ...] = field(default=(), metadata={"max_len": 4})

    yield ChatPdu
    assert EXTENSION_PDUS.pop(169) is ChatPdu


def test_declaring_an_extension_pdu_is_one_decorator(chat_pdu: type[ExtensionPdu]) -> None:
    assert EXTENSION_PDUS[169] is chat_pdu
    assert chat_pdu.PDU_TYPE == 169 and chat_pdu.SCHEMA_VERSION == 3
    pdu = chat_pdu(text="hello", recipients=[1, 2], header=PduHeader(exercise_id=4))
    data = encode(pdu)
    assert data[2:4] == bytes([169, 150])
    assert msgpack.unpackb(data[HEADER_SIZE:], raw=False) == {
        "v": 3,
        "text": "hello",
        "channel": 0,
        "recipients": [1, 2],
    }
    back = decode(data)
    assert type(back) is chat_pdu
    assert back == pdu and back.header == pdu.header
    assert back.recipients == (1, 2)
    assert decode_datagram(data + data) == [pdu, pdu]
    with pytest.raises(errors.EncodeError):
        chat_pdu(text="x", recipients=(1, 2, 3, 4, 5))
    with pytest.raises(errors.SchemaMismatch):
        decode(frame(169, packed({"v": 1, "text": "old schema"})))
    with pytest.raises(dataclasses.FrozenInstanceError):
        pdu.text = "changed"  # type: ignore[attr-defined]


@pytest.mark.parametrize("pdu_type", [200, 201, 129, 132, 135, 149, 0, 1, 256])
def test_declaring_a_reserved_type_raises(pdu_type: int) -> None:
    with pytest.raises(ValueError):

        @extension_pdu(pdu_type=pdu_type)
        class Bad(ExtensionPdu):
            x: int

    assert pdu_type not in EXTENSION_PDUS


def test_declaring_a_used_type_raises() -> None:
    with pytest.raises(ValueError, match="already used"):

        @extension_pdu(pdu_type=150)
        class Again(ExtensionPdu):
            x: int

    assert EXTENSION_PDUS[150] is JoinPdu
