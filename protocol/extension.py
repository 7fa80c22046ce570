"""dve's own PDUs: a standard DIS header plus a versioned msgpack body.

They use PDU types 150-169 (the experimental range, clear of 129-135 and 200-201 that
Wireshark names) in dve's private protocol family 150, so DIS tools skip them cleanly.
Adding one is one declaration::

    @extension_pdu(pdu_type=170, version=1)
    class ChatPdu(ExtensionPdu):
        text: str

The body is a msgpack map ``{"v": version, <field>: <value>, ...}``; the decoder checks
the version, refuses unknown or missing fields and validates every value against the
field's type hint (finite floats, list limits from ``field(metadata={"max_len": N})``).
"""

from __future__ import annotations

import dataclasses
import functools
import struct
import typing
from collections.abc import Callable
from dataclasses import field
from typing import Any, ClassVar, TypeVar

import msgpack

from dve.protocol.errors import EncodeError, NestingTooDeep, OversizeMessage, SchemaMismatch
from dve.protocol.header import HEADER, HEADER_SIZE, MAX_PDU_SIZE, PduHeader, ProtocolFamily
from dve.protocol.plain import PlainDataError, check_fields, describe, to_plain
from dve.protocol.records import EntityId

#: (x, y, z) in metres or metres per second, world frame.
Vec3 = tuple[float, float, float]
#: Unit quaternion in VRPN order (x, y, z, w).
Quaternion = tuple[float, float, float, float]

EXTENSION_FAMILY = ProtocolFamily.DVE_EXTENSION
_RESERVED_TYPES = frozenset(range(129, 136)) | {200, 201}

#: Every extension PDU class by its PDU type.
EXTENSION_PDUS: dict[int, type[ExtensionPdu]] = {}

T = TypeVar("T", bound="type[ExtensionPdu]")


@dataclasses.dataclass(frozen=True, kw_only=True)
class ExtensionPdu:
    """Base of the extension PDUs; the header's type, family and length are filled here."""

    PDU_TYPE: ClassVar[int]
    SCHEMA_VERSION: ClassVar[int]
    FAMILY: ClassVar[int] = EXTENSION_FAMILY

    header: PduHeader = field(default_factory=PduHeader, compare=False)

    def __post_init__(self) -> None:
        plain = self.body()
        try:
            checked = check_fields(
                plain, type(self), json=False, path=type(self).__name__, skip=("header",)
            )
        except PlainDataError as exc:
            raise EncodeError(str(exc)) from exc
        for name, value in checked.items():
            object.__setattr__(self, name, value)
        try:
            HEADER.pack(*PduHeader._make(self.header))
            body = self._pack_body(plain)
        except (struct.error, OverflowError, UnicodeEncodeError, TypeError, ValueError) as exc:
            raise EncodeError(f"{type(self).__name__}: {exc}") from exc
        size = HEADER_SIZE + len(body)
        if size > MAX_PDU_SIZE:
            raise OversizeMessage(f"{type(self).__name__} of {size} bytes above the DIS maximum")
        header = PduHeader._make(self.header)._replace(
            pdu_type=int(self.PDU_TYPE), protocol_family=int(self.FAMILY), length=size
        )
        object.__setattr__(self, "header", header)

    def body(self) -> dict[str, Any]:
        """The body's fields as plain data (without the version key)."""
        return {
            f.name: to_plain(getattr(self, f.name))
            for f in dataclasses.fields(self)
            if f.name != "header"
        }

    def _pack_body(self, plain: dict[str, Any] | None = None) -> bytes:
        body = self.body() if plain is None else plain
        return msgpack.packb({"v": self.SCHEMA_VERSION, **body}, use_bin_type=True)

    def encode(self) -> bytes:
        body = self._pack_body()
        return HEADER.pack(*self.header._replace(length=HEADER_SIZE + len(body))) + body

    def fields(self) -> dict[str, Any]:
        """The constructor's keyword arguments that rebuild this PDU."""
        return {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}

    def replace(self, **changes: Any) -> ExtensionPdu:
        return dataclasses.replace(self, **changes)

    @classmethod
    def decode_body(cls, view: bytes | memoryview) -> ExtensionPdu:
        """Decode one PDU whose header the caller already checked.

        The body is untrusted: it is unpacked with sizes bounded by the PDU's, its nesting
        is checked before anything walks it, and no message shows its values (a repr of
        a value nested a thousand deep raised RecursionError, issue #24).
        """
        header = PduHeader._make(HEADER.unpack_from(view))
        body = _unpack_body(cls.__name__, bytes(view[HEADER_SIZE:]))
        if not isinstance(body, dict):
            raise SchemaMismatch(f"{cls.__name__} body is a {type(body).__name__}, not a map")
        version = body.pop("v", None)
        if type(version) is not int or version != cls.SCHEMA_VERSION:
            raise SchemaMismatch(
                f"{cls.__name__} body schema version {describe(version)}, "
                f"this build reads {cls.SCHEMA_VERSION}"
            )
        try:
            kwargs = check_fields(body, cls, json=False, path=cls.__name__, skip=("header",))
        except PlainDataError as exc:
            raise SchemaMismatch(str(exc)) from exc
        return _assemble(cls, header, kwargs)


#: No string, byte string, list or map in a body can be longer than the body itself;
#: saying so stops a short header claiming 2**32 items from allocating for them.
_MAX_BODY_ITEMS = MAX_PDU_SIZE - HEADER_SIZE
#: The deepest nesting a body may have, its top-level map being level 1. The schemas
#: need at most 4 (Welcome > group_plan, Tracker > sensors > sensor > position).
MAX_BODY_DEPTH = 16


def _unpack_body(name: str, data: bytes) -> Any:
    """The msgpack value of an untrusted body, or :class:`SchemaMismatch`."""
    try:
        value = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            max_str_len=_MAX_BODY_ITEMS,
            max_bin_len=_MAX_BODY_ITEMS,
            max_array_len=_MAX_BODY_ITEMS,
            max_map_len=_MAX_BODY_ITEMS,
            max_ext_len=_MAX_BODY_ITEMS,
        )
    except (
        ValueError,
        TypeError,
        msgpack.ExtraData,
        msgpack.FormatError,
        msgpack.StackError,
    ) as exc:
        raise SchemaMismatch(f"{name} body is not valid msgpack: {exc}") from exc
    _check_depth(name, value)
    return value


def _check_depth(name: str, value: Any) -> None:
    """Refuse a value nested deeper than :data:`MAX_BODY_DEPTH`, level by level without
    recursion (msgpack itself builds up to 1024 levels)."""
    level = [value] if type(value) is list or type(value) is dict else []
    for _ in range(MAX_BODY_DEPTH):
        inner: list[Any] = []
        add = inner.append
        for item in level:  # msgpack makes exactly these two container types
            for child in item.values() if type(item) is dict else item:
                kind = type(child)
                if kind is list or kind is dict:
                    add(child)
        if not inner:
            return
        level = inner
    raise NestingTooDeep(f"{name} body nested deeper than {MAX_BODY_DEPTH} levels")


def _assemble(cls: type[ExtensionPdu], header: PduHeader, kwargs: dict[str, Any]) -> ExtensionPdu:
    """Build a decoded PDU without validating again: ``check_fields`` just did, and the
    header and size came off the wire (``__post_init__`` would repeat all of it)."""
    pdu = object.__new__(cls)
    object.__setattr__(pdu, "header", header)
    for name, default in _defaults(cls):
        if name in kwargs:
            value = kwargs[name]
        elif isinstance(default, dataclasses.Field):
            value = default.default_factory()  # type: ignore[misc]
        else:
            value = default
        object.__setattr__(pdu, name, value)
    return pdu


@functools.cache
def _defaults(cls: type[ExtensionPdu]) -> tuple[tuple[str, Any], ...]:
    """Each body field with its default value (or its field, when it has a factory)."""
    return tuple(
        (f.name, f if f.default is dataclasses.MISSING else f.default)
        for f in dataclasses.fields(cls)
        if f.name != "header"
    )


def extension_pdu(pdu_type: int, version: int = 1) -> Callable[[T], T]:
    """Declare and register an extension PDU class (made a frozen keyword-only dataclass)."""
    if not 150 <= pdu_type <= 255 or pdu_type in _RESERVED_TYPES:
        raise ValueError(f"extension PDU type {pdu_type} outside 150..255 or reserved by Wireshark")

    def register(cls: T) -> T:
        if pdu_type in EXTENSION_PDUS:
            raise ValueError(
                f"PDU type {pdu_type} already used by {EXTENSION_PDUS[pdu_type].__name__}"
            )
        made = dataclasses.dataclass(frozen=True, kw_only=True)(cls)
        made.PDU_TYPE = pdu_type
        made.SCHEMA_VERSION = version
        typing.get_type_hints(made)  # fail at import time on a hint that does not resolve
        EXTENSION_PDUS[pdu_type] = made
        return made

    return register


# --- the session -----------------------------------------------------------------------


#: The room pool a Welcome without one means: the pool of docs/SESSION_PROTOCOL.md, the one
#: every server published rooms on before the group plan carried it. The one home of this
#: default (the server's setting and interest management's start from it).
DEFAULT_ROOM_POOL = "239.255.2.0/24"


@dataclasses.dataclass(frozen=True)
class GroupPlan:
    """How the world's cells and rooms map to multicast groups (see interest management).

    ``group_base``/``group_count`` is the grid pool, ``room_base``/``room_count`` the room
    pool (each base a CIDR block or its first address), both on ``port``: every pool the
    server publishes on travels here, so a client never assumes a server default. A
    Welcome from before the room pool travelled decodes with :data:`DEFAULT_ROOM_POOL`,
    the pool those servers used.
    """

    cell_size: float
    group_base: str
    group_count: int
    port: int
    room_base: str = DEFAULT_ROOM_POOL
    room_count: int = 256


@extension_pdu(pdu_type=150, version=2)
class JoinPdu(ExtensionPdu):
    """A client asks to join: who it is and what it can do.

    ``cookie`` echoes the server's :class:`JoinChallengePdu` (empty on the first try);
    ``previous_token`` names the session this client held before a rejoin, which the
    server ends at once instead of waiting for its time-out.
    """

    client_name: str
    nonce: int
    wants_avatar: bool = True
    multicast: bool = True
    capabilities: tuple[str, ...] = ()
    cookie: bytes = b""
    previous_token: bytes = b""


@extension_pdu(pdu_type=151, version=2)
class WelcomePdu(ExtensionPdu):
    """The server's answer to Join: ids, token, group plan, world, current time.

    ``event_source`` is the ``HOST:PORT`` the server multicasts from (clients take
    Stop/Freeze and sequenced events from there only). With a shared secret,
    ``group_key`` is the multicast group key ``group_key_id`` wrapped for this session
    (:mod:`dve.protocol.group_auth`); both are empty/0 without one.
    """

    nonce: int
    session_token: bytes
    site: int
    application: int
    avatar: EntityId | None
    group_plan: GroupPlan
    world_hash: str
    world_url: str
    simulation_time: float
    heartbeat_interval: float
    timeout: float
    event_source: str = ""
    group_key_id: int = 0
    group_key: bytes = b""


@extension_pdu(pdu_type=152)
class LeavePdu(ExtensionPdu):
    """A client leaves (or the server tells it that it was dropped)."""

    session_token: bytes
    reason: str = ""


@extension_pdu(pdu_type=153, version=2)
class HeartbeatPdu(ExtensionPdu):
    """Keeps a session alive; ``sent_time`` lets the peer measure round trips.

    A client's heartbeat names the newest multicast ``group_key_id`` it holds; the server
    answers a stale one with a :class:`GroupKeyPdu` beside the echo.
    """

    session_token: bytes
    sequence: int
    sent_time: float
    group_key_id: int = 0


# --- interest -------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class MediumInterest:
    """Aura, focus and nimbus of one medium (MASSIVE/DIVE spatial model), in metres."""

    medium: str
    aura: float
    focus: float
    nimbus: float
    focus_half_angle: float | None = None


@extension_pdu(pdu_type=154)
class InterestPdu(ExtensionPdu):
    """What a subscriber can perceive: per-medium spatial model and subscribed cells."""

    entity_id: EntityId
    media: tuple[MediumInterest, ...] = field(default=(), metadata={"max_len": 8})
    cells: tuple[int, ...] = field(default=(), metadata={"max_len": 1024})


# --- devices -------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TrackerSensor:
    """One 6-DOF sensor report, laid out after VRPN's tracker reports."""

    sensor: int
    position: Vec3
    orientation: Quaternion
    timestamp: float
    linear_velocity: Vec3 | None = None
    angular_velocity: Vec3 | None = None
    linear_acceleration: Vec3 | None = None
    lost: bool = False


@extension_pdu(pdu_type=155)
class TrackerStatePdu(ExtensionPdu):
    """Tracked sensors of one client, with its buttons (≤ 256) and analog axes (≤ 128)."""

    entity_id: EntityId
    sensors: tuple[TrackerSensor, ...] = field(default=(), metadata={"max_len": 64})
    buttons: tuple[bool, ...] = field(default=(), metadata={"max_len": 256})
    analog: tuple[float, ...] = field(default=(), metadata={"max_len": 128})


@extension_pdu(pdu_type=156)
class HapticStatePdu(ExtensionPdu):
    """A haptic tool's state: tip pose and velocity, buttons, the force it renders."""

    entity_id: EntityId
    tool_position: Vec3
    tool_orientation: Quaternion
    tool_velocity: Vec3
    commanded_force: Vec3
    timestamp: float
    buttons: tuple[bool, ...] = field(default=(), metadata={"max_len": 32})


@extension_pdu(pdu_type=157)
class ForceFeedbackPdu(ExtensionPdu):
    """The server's contact answer for a haptic tool: force and the contact it comes from."""

    entity_id: EntityId
    force: Vec3
    contact_point: Vec3
    contact_normal: Vec3
    stiffness: float
    damping: float
    timestamp: float


# --- reliability ----------------------------------------------------------------------


@extension_pdu(pdu_type=158)
class NackPdu(ExtensionPdu):
    """Missing event sequence numbers of one channel, as inclusive ranges."""

    channel: int
    ranges: tuple[tuple[int, int], ...] = field(default=(), metadata={"max_len": 256})


@extension_pdu(pdu_type=159)
class EventSequencePdu(ExtensionPdu):
    """Sequence number of the event PDU before it in the same datagram (after it in the old
    layout of older recordings: :mod:`dve.protocol.event_datagram`)."""

    channel: int
    sequence: int


@extension_pdu(pdu_type=160)
class GonePdu(ExtensionPdu):
    """Recovery answer: events before ``first_available`` are no longer kept."""

    channel: int
    first_available: int


@extension_pdu(pdu_type=161)
class AuthTrailerPdu(ExtensionPdu):
    """HMAC over the datagram before it, with a per-session counter against replays."""

    session_token: bytes
    counter: int
    mac: bytes


# --- intents and status ----------------------------------------------------------------


@extension_pdu(pdu_type=162)
class AvatarControlPdu(ExtensionPdu):
    """A client's wish for its kinematic avatar (the server clamps and applies it)."""

    entity_id: EntityId
    velocity: Vec3
    yaw_rate: float = 0.0


@extension_pdu(pdu_type=163)
class StatusRequestPdu(ExtensionPdu):
    """Asks the server for its live summary (``dve status``)."""

    nonce: int


@extension_pdu(pdu_type=164)
class StatusReportPdu(ExtensionPdu):
    """The server's live summary: named numbers."""

    nonce: int
    stats: dict[str, float] = field(default_factory=dict, metadata={"max_len": 256})


# --- admission and multicast keys -------------------------------------------------------


@extension_pdu(pdu_type=165)
class JoinChallengePdu(ExtensionPdu):
    """The server's stateless return-routability check (QUIC's Retry, DTLS's
    HelloVerifyRequest): a Join without a valid ``cookie`` gets this instead of a
    Welcome, and the client repeats its Join with ``cookie`` copied in."""

    nonce: int
    cookie: bytes


@extension_pdu(pdu_type=166)
class GroupKeyPdu(ExtensionPdu):
    """The next multicast group key, wrapped for one session (with a shared secret)."""

    group_key_id: int
    group_key: bytes
