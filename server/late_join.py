"""World snapshots: the late-join stream over TCP (the "world daemon").

Late join (docs/SESSION_PROTOCOL.md): the client sends one frame holding its session token
(with a shared secret: the token, a counter and a mac, :mod:`dve.protocol.late_join_request`);
the server answers with a header frame, frames of back-to-back Entity State PDUs (heads too) and
an empty frame (:mod:`dve.protocol.session.late_join`). The frames are built in one
synchronous call between two ticks, so the entity states and the event sequence numbers in
the header belong to the same instant.

This module is the server's part: the answer built from its entity table. The stream's
transport (accept, read the request, write the frames, time-outs) is
:class:`dve.protocol.transport.LateJoinService`, shared with a replay's stand-in server.
The on-disk snapshots that ``--restore`` reads are in :mod:`dve.server.disk_snapshot`.
"""

from __future__ import annotations

import numpy as np

from dve.protocol.batch import encode_entity_states
from dve.protocol.session import late_join
from dve.server.entities import EntityTable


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
    return late_join.late_join_frames(header, encode_entity_states(batch))

