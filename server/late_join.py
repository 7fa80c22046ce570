"""World snapshots: the late-join stream over TCP (the "world daemon").

Late join (docs/SESSION_PROTOCOL.md): the client sends one frame holding its session token
(with a shared secret: the token, a counter and a mac, :mod:`dve.protocol.late_join_request`);
the server answers with a header frame, frames of back-to-back 144-byte Entity State PDUs and
an empty frame (:mod:`dve.protocol.session.late_join`). The frames are built in one
synchronous call between two ticks, so the entity states and the event sequence numbers in
the header belong to the same instant.

The on-disk snapshots that ``--restore`` reads are in :mod:`dve.server.disk_snapshot`.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dve.protocol.batch import encode_entity_states
from dve.protocol.frames import FRAME_LENGTH
from dve.protocol.late_join_request import SnapshotRequestError
from dve.protocol.session import late_join
from dve.server.entities import EntityTable

MAX_REQUEST_FRAME = 256
REQUEST_TIMEOUT_S = 5.0


def late_join_frames(table: EntityTable, world_hash: str, channels: dict[int, int]) -> list[bytes]:
    """Every frame of one late-join answer, built at one instant."""
    w = table.world
    rows = np.arange(w.count)
    owned = np.flatnonzero(w.owner >= 0)
    owners = [[table.identity.site, table.identity.application, int(table.number[r]),
               int(w.owner[r]), 1] for r in owned.tolist()]
    header = late_join.LateJoinHeader(float(w.time), world_hash, channels, int(w.count),
                            np.asarray(owners, np.int64).reshape(-1, 5))
    batch = table.batch(rows, table.current_state(rows))
    batch.has_head[:] = False  # 144-byte frames; heads come with the avatars' next updates
    return late_join.late_join_frames(header, encode_entity_states(batch))


@dataclass
class LateJoinService:
    """Serves late-join snapshots to clients that prove a live session: its token, and with
    a shared secret a signed, fresh request (:mod:`dve.protocol.late_join_request`)."""

    #: request frame -> frames; None for an unknown token, SnapshotRequestError for a
    #: request that does not authenticate
    build: Callable[[bytes], list[bytes] | None]
    on_reject: Callable[[str], None]

    async def handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            length = FRAME_LENGTH.unpack(await asyncio.wait_for(reader.readexactly(4),
                                                          REQUEST_TIMEOUT_S))[0]
            if length > MAX_REQUEST_FRAME:
                self.on_reject("snapshot_bad_request")
                return
            request = await asyncio.wait_for(reader.readexactly(length), REQUEST_TIMEOUT_S)
            try:
                frames = self.build(request)
            except SnapshotRequestError as exc:
                self.on_reject(exc.reason)
                return
            if frames is None:
                self.on_reject("snapshot_unknown_token")
                return
            writer.writelines(frames)
            await asyncio.wait_for(writer.drain(), REQUEST_TIMEOUT_S)
        except (TimeoutError, asyncio.IncompleteReadError, ConnectionError):
            self.on_reject("snapshot_connection")
        finally:
            writer.close()
