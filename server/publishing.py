"""Entity State publishing: interest management picks each entity's group, the batch codec
encodes all published rows at once, and each group's slice of the block is bundled.

The only loops are over multicast groups in use (at most the pool size) and over relay
clients when sending; rows are never visited one by one.
"""

from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass

import numpy as np

from dve.interest_mgmt.awareness import AwarenessProfile
from dve.interest_mgmt.building import Building
from dve.interest_mgmt.csr import Csr
from dve.interest_mgmt.grid import GridSpec
from dve.interest_mgmt.groups import GroupPool
from dve.interest_mgmt.manager import InterestConfig, InterestManager, TickResult
from dve.protocol.batch import bundle_entity_states, encode_entity_states, entity_state_offsets
from dve.protocol.bundle import DEFAULT_BUNDLE_SIZE
from dve.protocol.extension import GroupPlan
from dve.protocol.group_auth import TRAILER_SIZE
from dve.protocol.session_bodies import AURA
from dve.server.entities import EntityTable
from dve.sim.dead_reckoning.publisher import PublishDecision, PublishReason

#: Spatial model of every entity (visual, audio, text, haptic radii in metres): what a
#: client perceives, used to filter what is relayed to clients without multicast
#: (AURA, shared with the clients, is in :mod:`dve.protocol.session_bodies`).
FOCUS = (48.0, 30.0, 20.0, 2.0)
NIMBUS = (48.0, 30.0, 20.0, 2.0)
#: Bundles leave room for the group trailer (with a secret, sealed at send time) within the
#: 1400 bytes that cross networks unfragmented: still 9 Entity State PDUs (1296 bytes).
BUNDLE_SIZE = DEFAULT_BUNDLE_SIZE - TRAILER_SIZE


@dataclass(frozen=True)
class Outgoing:
    """Datagrams for one multicast group (address, port)."""

    address: tuple[str, int]
    datagrams: list[bytes]
    pdus: int
    group: int  # global group id (what an Interest PDU names)


def interest_config(cell_size: float, grid_pool: str, room_pool: str, port: int
                    ) -> InterestConfig:
    """A static grid: the Welcome's group plan has no way yet to tell clients about the
    dynamic grid's sub-cell pool, so crowded cells are not split."""
    return InterestConfig(grid=GridSpec(cell_size), grid_pool=GroupPool(grid_pool, port),
                          room_pool=GroupPool(room_pool, port), splits=None)


def group_plan(config: InterestConfig) -> GroupPlan:
    """What Welcome tells clients about the grid and room groups (both pools: a client
    that assumed a room pool missed a server's indoor entities on any other)."""
    pool, rooms = config.grid_pool, config.room_pool
    return GroupPlan(config.grid.cell_size, pool.network, pool.size, pool.port,
                     rooms.network, rooms.size)


class Publisher:
    """Turns a publish decision into per-group datagrams (and per-relay-client ones)."""

    def __init__(self, config: InterestConfig, building: Building | None,
                 bundle_size: int = BUNDLE_SIZE) -> None:
        self.config = config
        self.building = building
        self.bundle_size = bundle_size
        self.subscribers = np.zeros(0, np.int64)
        self.manager = InterestManager(config, building, self.subscribers)
        self._profile: AwarenessProfile | None = None
        self._last: TickResult | None = None
        #: The positions and orientations ``_last`` was computed from (see :meth:`interest`).
        self._seen: tuple[np.ndarray, np.ndarray] | None = None
        self._endpoints: dict[int, tuple[str, int]] = {}  # group -> (address, port)

    def _endpoint(self, group: int) -> tuple[str, int]:
        address = self._endpoints.get(group)
        if address is None:
            address = self._endpoints[group] = self.manager.endpoint(group)
        return address

    def set_subscribers(self, rows: np.ndarray) -> None:
        """Avatar rows of the clients that need relaying (rebuilt when the set changes)."""
        rows = np.asarray(rows, np.int64)
        if not np.array_equal(rows, self.subscribers):
            self.subscribers = rows
            self.manager = InterestManager(self.config, self.building, rows)
            self._seen = None

    def _profile_for(self, n: int) -> AwarenessProfile:
        if self._profile is None or self._profile.n != n:
            self._profile = AwarenessProfile.uniform(n, AURA, FOCUS, NIMBUS)
        return self._profile

    def interest(self, table: EntityTable) -> TickResult:
        """This tick's interest pass: each row's publish group and each subscriber's
        relevant rows. The whole world goes through interest management every tick: it is
        stateful (incremental groups, crowded cells split by counts), so it must see every
        entity, not only those that publish. When no entity moved or turned since the last
        tick, the last tick's answer stands (an update with the same input changes no state
        and finds no group to join or leave)."""
        w = table.world
        seen, last = self._seen, self._last
        if (seen is not None and last is not None and np.array_equal(seen[0], w.position)
                and np.array_equal(seen[1], w.orientation)):
            self._last = dataclasses.replace(last, changes=self.manager.membership.unchanged())
        else:
            self._last = self.manager.update(w.position, w.orientation,
                                             self._profile_for(w.count))
            self._seen = (w.position.copy(), w.orientation.copy())
        return self._last

    def groups_now(self, table: EntityTable, rows: np.ndarray) -> np.ndarray:
        """The group each of ``rows`` publishes to, without a whole-world pass: for the
        few rows published ahead of :meth:`interest` (the urgent rows, :mod:`.pipeline`)."""
        if not len(rows):  # the usual case: no intent applied this tick
            return np.zeros(0, np.int64)
        return self.manager.groups_at(table.world.position[rows])

    def multicast(self, table: EntityTable, decision: PublishDecision,
                  groups: np.ndarray) -> list[Outgoing]:
        """Datagrams per group for the rows that publish this tick (``groups`` per row)."""
        if not len(decision.rows):
            return []
        order = np.argsort(groups, kind="stable")
        batch = table.batch(decision.rows[order], decision.state.take(order))
        block, at = encode_entity_states(batch), entity_state_offsets(batch)
        sorted_groups = groups[order]
        starts = np.flatnonzero(np.r_[True, sorted_groups[1:] != sorted_groups[:-1]])
        ends = np.r_[starts[1:], len(sorted_groups)]
        # groups holding news (an intent applied, a teleport) are sent first: a client
        # waits for the answer to its intent, nobody waits for a heartbeat
        news = (decision.reasons[order] & PublishReason.DISCONTINUITY) != 0
        first = np.argsort(~np.maximum.reduceat(news, starts), kind="stable")
        out = []
        for group, start, end in zip(sorted_groups[starts[first]].tolist(),
                                     starts[first].tolist(), ends[first].tolist(), strict=True):
            part = block[at[start]:at[end]]
            out.append(Outgoing(self._endpoint(group),
                                bundle_entity_states(part, at[start:end + 1] - at[start],
                                                     self.bundle_size), end - start, group))
        return out

    def relay(self, table: EntityTable, decision: PublishDecision, relevant: Csr
              ) -> list[tuple[list[bytes], int]]:
        """Per subscriber (in ``set_subscribers`` order): the published rows it perceives
        (``relevant``: the interest pass's rows per subscriber) plus its own avatar,
        bundled, and how many Entity State PDUs that is."""
        n_sub = len(self.subscribers)
        if not n_sub or not len(decision.rows):
            return [([], 0)] * n_sub
        owner = np.repeat(np.arange(n_sub), np.diff(relevant.offsets))
        sub = np.concatenate((owner, np.arange(n_sub)))
        ent = np.concatenate((relevant.indices, self.subscribers))
        slot = np.full(table.count, -1, np.int64)
        slot[decision.rows] = np.arange(len(decision.rows))
        keep = slot[ent] >= 0
        sub, pick = sub[keep], slot[ent[keep]]
        order = np.lexsort((pick, sub))
        sub, pick = sub[order], pick[order]
        if not len(pick):
            return [([], 0)] * n_sub
        batch = table.batch(decision.rows[pick], decision.state.take(pick))
        block, at = encode_entity_states(batch), entity_state_offsets(batch)
        bounds = np.searchsorted(sub, np.arange(n_sub + 1))
        return [(bundle_entity_states(block[at[lo]:at[hi]], at[lo:hi + 1] - at[lo],
                                      self.bundle_size), hi - lo)
                if hi > lo else ([], 0) for lo, hi in itertools.pairwise(bounds)]
