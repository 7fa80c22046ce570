"""The late-join snapshot: one TCP exchange with the server's snapshot port.

Framing (docs/SESSION_PROTOCOL.md, "Late join"): 4-byte big-endian length, then the
payload. The client sends one frame holding its request (the session token; with a shared
secret the token signed with a fresh counter, ``Session.snapshot_request``); the server
answers with a header frame, frames of back-to-back Entity State PDUs (a tracked avatar's
with its head) and an empty frame (the format: :mod:`dve.protocol.session.late_join`).
The parsing is sans-I/O (:class:`SnapshotAssembler`); :func:`fetch_snapshot` does the I/O.
"""

from __future__ import annotations

import asyncio
import contextlib
from dataclasses import dataclass
from urllib.parse import urlsplit

import numpy as np

from dve.client.errors import ServerTimeout, SnapshotError
from dve.client.receiver import concat_batches
from dve.protocol.batch import EntityStateBatch, decode_entity_state_block
from dve.protocol.errors import ProtocolError
from dve.protocol.frames import FRAME_LENGTH, frame
from dve.protocol.session.late_join import LateJoinAssembler, LateJoinFrameError

#: Refuse frames above this (a corrupt length must not allocate gigabytes).
MAX_FRAME = 64 << 20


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
    """Collects the server's frames (:class:`LateJoinAssembler` reads the format);
    :meth:`result` once the empty frame arrived. Each state frame is decoded as it comes,
    so a bad Entity State is refused at once."""

    def __init__(self) -> None:
        self.frames = LateJoinAssembler()
        self.blocks: list[EntityStateBatch] = []

    @property
    def done(self) -> bool:
        return self.frames.done

    def add(self, payload: bytes) -> None:
        try:
            self.frames.add(payload)
        except LateJoinFrameError as exc:
            raise SnapshotError(str(exc)) from exc
        if self.frames.blocks and len(self.blocks) < len(self.frames.blocks):
            try:
                self.blocks.append(decode_entity_state_block(self.frames.blocks[-1]))
            except ProtocolError as exc:
                raise SnapshotError(f"bad Entity State in snapshot: {exc}") from exc

    def result(self) -> Snapshot:
        try:
            head, _ = self.frames.result()
        except LateJoinFrameError as exc:
            raise SnapshotError(str(exc)) from exc
        states = concat_batches(self.blocks) if self.blocks else EntityStateBatch.zeros(0)
        return Snapshot(
            simulation_time=head.simulation_time,
            world_hash=head.world_hash,
            channels=dict(head.channels),
            owners=head.owners,
            states=states,
            entities=len(states),
        )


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
