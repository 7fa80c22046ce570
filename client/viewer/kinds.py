"""The remote-entity table plus each entity's DIS kind, which the viewer draws by.

Entity State carries the entity type; the client's table keeps motion, marking and owner
only, which is all a text view needs. The viewer also wants the kind (platform, lifeform,
cultural feature) to tell avatars from tools and crates when the world file does not say
(a world it was not given, a session body). Kinds sit in sorted columns like the table's
other facts; a datagram of known entities costs one ``searchsorted``.
"""

from __future__ import annotations

import numpy as np

from dve.client.remote import RemoteEntities, entity_keys
from dve.protocol.batch import EntityStateBatch

UNKNOWN_KIND = 0


class KindedEntities(RemoteEntities):
    """:class:`RemoteEntities` that remember the kind of every entity they heard of."""

    def __init__(self, blend_time: float = 0.25, timeout: float = 12.0) -> None:
        self.kind_keys = np.zeros(0, np.int64)
        self.kinds = np.zeros(0, np.int16)
        super().__init__(blend_time, timeout)

    def apply_states(self, now: float, batch: EntityStateBatch) -> np.ndarray:
        self._learn(entity_keys(batch.entity_id), batch.entity_type[:, 0].astype(np.int16))
        return super().apply_states(now, batch)

    def _learn(self, keys: np.ndarray, kinds: np.ndarray) -> None:
        at = np.searchsorted(self.kind_keys, keys)
        known = at < len(self.kind_keys)
        known[known] = self.kind_keys[at[known]] == keys[known]
        if known.all() and np.array_equal(self.kinds[at], kinds):
            return
        # the newest report of a key wins: unique over the reversed concatenation
        merged_keys = np.concatenate((keys[::-1], self.kind_keys))
        merged_kinds = np.concatenate((kinds[::-1], self.kinds))
        self.kind_keys, first = np.unique(merged_keys, return_index=True)
        self.kinds = merged_kinds[first]

    def kinds_of(self, keys: np.ndarray) -> np.ndarray:
        """Kind of each key (UNKNOWN_KIND where none was heard)."""
        keys = np.asarray(keys, np.int64)
        out = np.full(len(keys), UNKNOWN_KIND, np.int16)
        at = np.searchsorted(self.kind_keys, keys)
        found = at < len(self.kind_keys)
        found[found] = self.kind_keys[at[found]] == keys[found]
        out[found] = self.kinds[at[found]]
        return out
