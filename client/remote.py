"""The remote-entity table: what this client knows of every entity it hears about.

Motion lives in ``sim``'s :class:`RemoteEntityTable` (dead reckoning plus projective
velocity blending); the facts that are not motion (marking, owner, whether a Create was
seen) live beside it in sorted struct-of-arrays columns keyed by the packed entity id
``site << 32 | application << 16 | entity``. Updates and lookups are whole-array
operations, so a datagram of 9 or a snapshot of 10 000 entities costs the same few calls.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from dve.protocol.batch import EntityStateBatch
from dve.protocol.codec import AnyPdu
from dve.protocol.pdus import CreateEntityPdu, EntityStatePdu, RemoveEntityPdu
from dve.protocol.records import head_articulation
from dve.protocol.session.keys import entity_key, entity_keys, owner_keys
from dve.protocol.session.keys import key_to_id as key_to_id  # re-exported for the client
from dve.protocol.session.ownership import is_announce, released_to_server
from dve.sim.dead_reckoning.models import DRState
from dve.sim.dead_reckoning.receiver import RemoteEntityTable
from dve.sim.orientation import euler_to_quat

#: Owner column value for entities the server owns.
SERVER_OWNED = -1


def batch_from_pdus(pdus: Sequence[EntityStatePdu]) -> EntityStateBatch:
    """Struct-of-arrays of scalar-decoded ESPDUs (those with variable parameters)."""
    batch = EntityStateBatch.zeros(len(pdus))
    batch.entity_id[:] = [tuple(p.entity_id) for p in pdus]
    batch.location[:] = [tuple(p.location) for p in pdus]
    batch.linear_velocity[:] = [tuple(p.linear_velocity) for p in pdus]
    batch.orientation[:] = [tuple(p.orientation) for p in pdus]
    batch.dr_algorithm[:] = [p.dead_reckoning.algorithm for p in pdus]
    batch.dr_linear_acceleration[:] = [tuple(p.dead_reckoning.linear_acceleration) for p in pdus]
    batch.dr_angular_velocity[:] = [tuple(p.dead_reckoning.angular_velocity) for p in pdus]
    batch.entity_type[:] = [tuple(p.entity_type) for p in pdus]
    batch.marking[:] = [p.marking.text.encode("ascii", "replace") for p in pdus]
    batch.timestamp[:] = [p.header.timestamp for p in pdus]
    batch.appearance[:] = [p.appearance for p in pdus]
    for row, pdu in enumerate(pdus):
        head = head_articulation(pdu.variable_parameters)
        if head is not None:
            batch.has_head[row] = True
            batch.head[row], batch.head_change[row] = head[:2], head[2]
    return batch


def states_from_batch(batch: EntityStateBatch, now: float) -> DRState:
    """Dead-reckoning states valid at ``now`` (the receive time) from decoded PDUs."""
    return DRState(
        algorithm=batch.dr_algorithm.astype(np.int8),
        time=np.full(len(batch), float(now)),
        position=batch.location.astype(np.float64),
        orientation=euler_to_quat(batch.orientation.astype(np.float64)),
        velocity=batch.linear_velocity.astype(np.float64),
        acceleration=batch.dr_linear_acceleration.astype(np.float64),
        angular_velocity=batch.dr_angular_velocity.astype(np.float64),
    )


class EntityFacts:
    """Non-motion columns sorted by key: marking, owner (packed key, or SERVER_OWNED) and an
    avatar's articulated head (pitch, roll relative to its body; zero for none)."""

    def __init__(self) -> None:
        self.keys = np.zeros(0, np.int64)
        self.marking = np.zeros(0, "S11")
        self.owner = np.zeros(0, np.int64)
        self.head = np.zeros((0, 2), np.float32)

    def __len__(self) -> int:
        return len(self.keys)

    def _rows(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        at = np.searchsorted(self.keys, keys)
        found = at < len(self.keys)
        found[found] = self.keys[at[found]] == keys[found]
        return at, found

    def add(self, keys: np.ndarray, marking: np.ndarray | None = None) -> None:
        """Insert unknown keys (SERVER_OWNED); update the marking of all given ones."""
        keys = np.asarray(keys, np.int64)
        marking = np.zeros(len(keys), "S11") if marking is None else np.asarray(marking, "S11")
        keys, first = np.unique(keys, return_index=True)
        marking = marking[first]
        _, found = self._rows(keys)
        new = ~found
        if new.any():
            merged = np.concatenate((self.keys, keys[new]))
            order = np.argsort(merged, kind="stable")
            self.keys = merged[order]
            self.marking = np.concatenate((self.marking, marking[new]))[order]
            self.owner = np.concatenate(
                (self.owner, np.full(int(new.sum()), SERVER_OWNED, np.int64))
            )[order]
            self.head = np.concatenate((self.head, np.zeros((int(new.sum()), 2), np.float32))
                                       )[order]
        at, found = self._rows(keys)
        named = found & (np.char.str_len(marking) > 0)
        self.marking[at[named]] = marking[named]

    def remove(self, keys: np.ndarray) -> None:
        at, found = self._rows(np.asarray(keys, np.int64))
        keep = np.ones(len(self.keys), bool)
        keep[at[found]] = False
        self.keys, self.marking, self.owner = self.keys[keep], self.marking[keep], self.owner[keep]
        self.head = self.head[keep]

    def set_heads(self, keys: np.ndarray, head: np.ndarray) -> None:
        """Record the heads an Entity State batch carried (keys already added); a PDU
        without one leaves the entity's head level, as a body without articulation is."""
        at, _ = self._rows(np.asarray(keys, np.int64))
        self.head[at] = head

    def set_owner(self, keys: np.ndarray, owners: np.ndarray | int) -> None:
        """Record owners (adding unknown keys); a repeated key keeps its last owner."""
        keys = np.asarray(keys, np.int64)
        self.add(keys)
        at, _ = self._rows(keys)
        self.owner[at] = owners

    def lookup(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Marking and owner of each key (empty / SERVER_OWNED where unknown)."""
        keys = np.asarray(keys, np.int64)
        marking = np.zeros(len(keys), "S11")
        owner = np.full(len(keys), SERVER_OWNED, np.int64)
        at, found = self._rows(keys)
        marking[found] = self.marking[at[found]]
        owner[found] = self.owner[at[found]]
        return marking, owner

    def heads(self, keys: np.ndarray) -> np.ndarray:
        """The head (pitch, roll) of each key, zero where unknown."""
        at, found = self._rows(np.asarray(keys, np.int64))
        head = np.zeros((len(at), 2), np.float32)
        head[found] = self.head[at[found]]
        return head


@dataclass(frozen=True)
class Frame:
    """What to draw at one instant: one row per remote entity with motion."""

    time: float
    keys: np.ndarray  # (N,) int64 packed ids
    position: np.ndarray  # (N, 3) smoothed
    orientation: np.ndarray  # (N, 4) smoothed, (x, y, z, w)
    marking: np.ndarray  # (N,) S11
    owner: np.ndarray  # (N,) int64 packed owner id or SERVER_OWNED
    age: np.ndarray  # (N,) s since the last update
    #: (N, 2) an avatar's articulated head: pitch and roll (rad) relative to its body
    head: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.keys)

    def find(self, key: int) -> int:
        """Row of ``key``, -1 if it is not in this frame."""
        rows = np.flatnonzero(self.keys == key)
        return int(rows[0]) if rows.size else -1


class RemoteEntities:
    """Remote entities from Entity State, Create/Remove Entity and Transfer Ownership."""

    def __init__(self, blend_time: float = 0.25, timeout: float = 12.0) -> None:
        self.blend_time = blend_time
        self.timeout = timeout
        self.reset()

    def reset(self) -> None:
        """Forget everything (server restart, snapshot re-sync)."""
        self.table = RemoteEntityTable(self.blend_time, self.timeout)
        self.facts = EntityFacts()
        self.removed = 0
        self.expired = 0

    def __len__(self) -> int:
        return len(self.table)

    def apply_states(self, now: float, batch: EntityStateBatch) -> np.ndarray:
        """Take in Entity State PDUs received at ``now``; returns the keys new to the table."""
        keys = entity_keys(batch.entity_id)
        self.facts.add(keys, batch.marking)
        self.facts.set_heads(keys, np.where(batch.has_head[:, None], batch.head, 0.0))
        return self.table.apply(now, keys, states_from_batch(batch, now))

    def apply_event(self, pdu: AnyPdu) -> None:
        """Apply one event PDU; kinds without an effect on the table are ignored here."""
        if isinstance(pdu, CreateEntityPdu):
            self.facts.add(np.array([entity_key(pdu.receiving_id)]))
        elif isinstance(pdu, RemoveEntityPdu):
            self.remove([entity_key(pdu.receiving_id)])
        elif is_announce(pdu):
            owner = SERVER_OWNED if released_to_server(pdu) else entity_key(pdu.receiving_id)
            self.facts.set_owner(np.array([entity_key(pdu.transfer_entity_id)]), owner)

    def set_owners(self, owners: np.ndarray) -> None:
        """Owners from a snapshot: rows of (site, app, entity, owner_site, owner_app)."""
        owners = np.asarray(owners, np.int64).reshape(-1, 5)
        self.facts.set_owner(entity_keys(owners[:, :3]), owner_keys(owners[:, 3], owners[:, 4]))

    def remove(self, keys: Sequence[int] | np.ndarray) -> None:
        keys = np.asarray(keys, np.int64)
        before = len(self.table)
        self.table.remove(keys)
        self.facts.remove(keys)
        self.removed += before - len(self.table)

    def expire(self, now: float) -> np.ndarray:
        """Drop entities silent for longer than the time-out; returns their keys."""
        gone = self.table.expire(now)
        if gone.size:
            self.facts.remove(gone)
            self.expired += len(gone)
        return gone

    def frame(self, now: float) -> Frame:
        """Extrapolated and smoothed poses of every entity at frame time ``now``."""
        position, orientation = self.table.smoothed(now)
        keys = self.table.ids.copy()
        marking, owner = self.facts.lookup(keys)
        return Frame(now, keys, position, orientation, marking, owner,
                     now - self.table.last_update, self.facts.heads(keys))
