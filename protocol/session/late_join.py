"""The late-join snapshot's frames (docs/SESSION_PROTOCOL.md, "Late join"), typed and
versioned, sans-I/O.

The answer to a snapshot request is a header frame (a msgpack map, ``"v"`` its version),
frames of back-to-back Entity State PDUs (144 bytes; a tracked avatar's 176, its head's two
Articulated Part records behind them) and an empty frame, each behind the
4-byte length of :mod:`..frames`. :class:`LateJoinHeader` is the header, encoded and
checked here only; :func:`late_join_frames` builds an answer and :class:`LateJoinAssembler`
takes one apart, frame by frame, so the server, the replayer, the client and the test fakes
share one reading of the format.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from itertools import pairwise
from typing import Any

import msgpack
import numpy as np

from dve.protocol.batch import entity_state_block_offsets
from dve.protocol.errors import LengthMismatch, ProtocolError
from dve.protocol.frames import frame

#: The header's ``"v"``: bump it when the header's fields change meaning.
LATE_JOIN_VERSION = 1
#: Entity State PDUs per state frame (a reader takes any number; this is what we send).
FRAME_ENTITIES = 512
_REQUIRED = ("simulation_time", "world_hash", "channels", "entities")


class LateJoinFrameError(ProtocolError):
    """A late-join answer that does not follow the format (the client's SnapshotError)."""

    reason = "late_join_malformed"


def _owner_table() -> np.ndarray:
    return np.zeros((0, 5), np.int64)


@dataclass(frozen=True)
class LateJoinHeader:
    """The snapshot's instant: simulation time, world, event channel positions, how many
    entities follow and who owns which (rows of site, application, entity, owner site,
    owner application)."""

    simulation_time: float
    world_hash: str
    channels: dict[int, int]
    entities: int
    owners: np.ndarray = field(default_factory=_owner_table)
    version: int = LATE_JOIN_VERSION

    def encode(self) -> bytes:
        """The header frame's payload (without its length)."""
        return msgpack.packb({
            "v": self.version, "simulation_time": float(self.simulation_time),
            "world_hash": self.world_hash,
            "channels": {int(c): int(s) for c, s in self.channels.items()},
            "entities": int(self.entities),
            "owners": np.asarray(self.owners, np.int64).reshape(-1, 5).tolist(),
        })

    def as_map(self) -> dict[str, Any]:
        """The header as the plain map on the wire (what tests and tools print)."""
        return msgpack.unpackb(self.encode(), strict_map_key=False)

    @classmethod
    def decode(cls, payload: bytes) -> LateJoinHeader:
        """The header of an untrusted header frame, or :class:`LateJoinFrameError`."""
        try:
            head = msgpack.unpackb(payload, raw=False, strict_map_key=False)
        except (ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError,
                msgpack.StackError) as exc:
            raise LateJoinFrameError(f"snapshot header is not msgpack: {exc}") from exc
        if not isinstance(head, dict) or head.get("v") != LATE_JOIN_VERSION:
            raise LateJoinFrameError(f"snapshot header version {head!r:.60} "
                                     f"(this build reads {LATE_JOIN_VERSION})")
        missing = set(_REQUIRED) - set(head)
        if missing:
            raise LateJoinFrameError(f"snapshot header lacks {sorted(missing)}")
        if not isinstance(head["channels"], dict):
            raise LateJoinFrameError("snapshot header's channels is not a map")
        try:
            return cls(simulation_time=float(head["simulation_time"]),
                       world_hash=str(head["world_hash"]),
                       channels={int(c): int(s) for c, s in head["channels"].items()},
                       entities=int(head["entities"]),
                       owners=np.asarray(head.get("owners", []), np.int64).reshape(-1, 5))
        except (ValueError, TypeError, OverflowError) as exc:
            raise LateJoinFrameError(f"snapshot header field: {exc}") from exc


def late_join_frames(header: LateJoinHeader, states: bytes) -> list[bytes]:
    """Every framed piece of one answer: header, ``states`` (whole Entity State PDUs of any
    size, ``header.entities`` of them) in frames of :data:`FRAME_ENTITIES`, the end."""
    cuts = entity_state_block_offsets(states)[::FRAME_ENTITIES].tolist()
    if cuts[-1] != len(states):
        cuts.append(len(states))
    return ([frame(header.encode())]
            + [frame(states[a:b]) for a, b in pairwise(cuts)]
            + [frame(b"")])


class LateJoinAssembler:
    """Takes an answer's frame payloads in order; :meth:`result` once the end frame came.

    State frames stay bytes (whole Entity State PDUs, checked for their sizes only: each
    the 144 bytes and 16 per record its count says): a client decodes them as one batch,
    a test as single PDUs."""

    def __init__(self) -> None:
        self.header: LateJoinHeader | None = None
        self.blocks: list[bytes] = []
        self.entities = 0
        self.done = False

    def add(self, payload: bytes) -> None:
        if self.done:
            raise LateJoinFrameError("frame after the snapshot's end")
        if self.header is None:
            self.header = LateJoinHeader.decode(payload)
        elif not payload:
            self.done = True
        else:
            try:
                self.entities += len(entity_state_block_offsets(payload)) - 1
            except LengthMismatch as exc:
                raise LateJoinFrameError(f"state frame of {len(payload)} bytes is not whole "
                                         f"ESPDUs: {exc}") from exc
            self.blocks.append(bytes(payload))

    def result(self) -> tuple[LateJoinHeader, bytes]:
        """The header and every Entity State PDU's bytes, their count as announced."""
        if not self.done or self.header is None:
            raise LateJoinFrameError("snapshot stream ended before its empty end frame")
        if self.header.entities != self.entities:
            raise LateJoinFrameError(f"snapshot header announces {self.header.entities} "
                                     f"entities, {self.entities} came")
        return self.header, b"".join(self.blocks)
