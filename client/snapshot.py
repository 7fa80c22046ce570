"""The late-join snapshot: one TCP exchange with the server's snapshot port.

Framing (docs/SESSION_PROTOCOL.md, "Late join"): 4-byte big-endian length, then the
payload. The client sends one frame holding its request (the session token; with a shared
secret the token signed with a fresh counter, ``Session.snapshot_request``); the server
answers with a msgpack header frame, frames of back-to-back 144-byte Entity State PDUs and
an empty frame.
The parsing is sans-I/O (:class:`SnapshotAssembler`); :func:`fetch_snapshot` does the I/O.
"""

from __future__ import annotations

import asyncio
import contextlib
from dataclasses import dataclass
from urllib.parse import urlsplit

import msgpack
import numpy as np

from dve.protocol.batch import ESPDU_SIZE, EntityStateBatch, decode_entity_states
from dve.protocol.errors import ProtocolError
from dve.protocol.frames import FRAME_LENGTH, frame

from .errors import ServerTimeout, SnapshotError
from .receiver import concat_batches

#: Refuse frames above this (a corrupt length must not allocate gigabytes).
MAX_FRAME = 64 << 20
SNAPSHOT_VERSION = 1


@dataclass(frozen=True)
class Snapshot:
    """The world at ``simulation_time``: every entity's state, owners, channel positions."""

    simulation_time: float
    world_hash: str
    channels: dict[int, int]
    owners: np.ndarray  # (k, 5) int64: site, app, entity, owner_site, owner_app
    states: EntityStateBatch
    entities: int


def parse_world_url(url: str) -> tuple[str, int]:
    """(host, port) of a ``tcp://HOST:PORT`` world URL."""
    parts = urlsplit(url)
    if parts.scheme != "tcp" or not parts.hostname or parts.port is None:
        raise SnapshotError(f"world URL {url!r} is not tcp://HOST:PORT")
    return parts.hostname, parts.port



class SnapshotAssembler:
    """Collects the server's frames; :meth:`result` once the empty frame arrived."""

    def __init__(self) -> None:
        self.header: dict | None = None
        self.blocks: list[EntityStateBatch] = []
        self.done = False

    def add(self, payload: bytes) -> None:
        if self.done:
            raise SnapshotError("frame after the snapshot's end")
        if self.header is None:
            self.header = _parse_header(payload)
        elif not payload:
            self.done = True
        else:
            if len(payload) % ESPDU_SIZE:
                raise SnapshotError(f"state frame of {len(payload)} bytes is not whole ESPDUs")
            try:
                self.blocks.append(decode_entity_states(payload))
            except ProtocolError as exc:
                raise SnapshotError(f"bad Entity State in snapshot: {exc}") from exc

    def result(self) -> Snapshot:
        if not self.done or self.header is None:
            raise SnapshotError("snapshot stream ended before its empty end frame")
        head = self.header
        states = concat_batches(self.blocks) if self.blocks else EntityStateBatch.zeros(0)
        if int(head["entities"]) != len(states):
            raise SnapshotError(
                f"snapshot header announces {head['entities']} entities, {len(states)} came"
            )
        return Snapshot(
            simulation_time=float(head["simulation_time"]),
            world_hash=str(head["world_hash"]),
            channels={int(c): int(s) for c, s in head["channels"].items()},
            owners=np.asarray(head.get("owners", []), np.int64).reshape(-1, 5),
            states=states,
            entities=len(states),
        )


def _parse_header(payload: bytes) -> dict:
    try:
        head = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    except (ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError,
            msgpack.StackError) as exc:
        raise SnapshotError(f"snapshot header is not msgpack: {exc}") from exc
    if not isinstance(head, dict) or head.get("v") != SNAPSHOT_VERSION:
        raise SnapshotError(f"snapshot header version {head!r:.60} (this build reads 1)")
    missing = {"simulation_time", "world_hash", "channels", "entities"} - set(head)
    if missing:
        raise SnapshotError(f"snapshot header lacks {sorted(missing)}")
    if not isinstance(head["channels"], dict):
        raise SnapshotError("snapshot header's channels is not a map")
    return head


async def fetch_snapshot(url: str, request: bytes, timeout: float) -> Snapshot:
    """Connect to the snapshot port, send the request (``Session.snapshot_request()``),
    read frames until the end frame."""
    address = parse_world_url(url)
    try:
        return await asyncio.wait_for(_fetch(address, request), timeout)
    except TimeoutError as exc:
        raise ServerTimeout("snapshot", address, timeout) from exc
    except OSError as exc:
        raise SnapshotError(
            f"snapshot from {address[0]}:{address[1]}: {exc.strerror or exc}"
        ) from exc


async def _fetch(address: tuple[str, int], request: bytes) -> Snapshot:
    reader, writer = await asyncio.open_connection(*address)
    try:
        writer.write(frame(request))
        await writer.drain()
        assembler = SnapshotAssembler()
        while not assembler.done:
            try:
                (length,) = FRAME_LENGTH.unpack(await reader.readexactly(FRAME_LENGTH.size))
                if length > MAX_FRAME:
                    raise SnapshotError(f"snapshot frame of {length} bytes above {MAX_FRAME}")
                assembler.add(await reader.readexactly(length))
            except asyncio.IncompleteReadError as exc:
                raise SnapshotError(
                    f"snapshot from {address[0]}:{address[1]} cut short"
                ) from exc
        return assembler.result()
    finally:
        writer.close()
        with contextlib.suppress(OSError):
            await writer.wait_closed()
