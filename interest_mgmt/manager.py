"""One interest-management pipeline: grid outdoors, cells and portals indoors, awareness levels.

Per tick, :meth:`InterestManager.update` takes the entity state (struct of arrays) and returns
per-subscriber relevant entities with awareness levels (CSR), group joins and leaves, and the
group every entity publishes to. Matching is grid-hashed: entities are sorted once by a *slot
key* (their grid cell outdoors, their room indoors); each subscriber owns a list of slot keys
(its 5×5 cells, or the rooms its room can see or hear); ``searchsorted`` turns keys into ranges
of the sorted array and :func:`expand_ranges` into candidates, so the work is
O(N log N + candidates) with no per-entity or per-subscriber Python loop.

Global group ids: ``[0, grid_pool.size)`` are grid groups, ``grid_pool.size + g`` is room
group ``g`` of ``room_pool`` (room ``i`` uses ``i mod room_pool.size``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .awareness import AwarenessProfile, apply_gates, forward_vectors, pair_awareness
from .building import Building
from .csr import Csr, csr_from_sorted_rows, expand_ranges
from .errors import GridConfigError, ShapeMismatchError
from .grid import GridSpec
from .grid_groups import region_group_keys
from .groups import GroupPool
from .keysets import HysteresisMembership, MembershipChanges
from .pvs import compute_pvs, hop_reach

_ROOM_KEY_BASE = np.int64(1) << np.int64(63 - 1)  # above every packed grid key
_SEE, _HEAR = 1, 2


@dataclass(frozen=True)
class InterestConfig:
    """Grid, group pools and hysteresis; ``audio_hops`` = doorways sound passes indoors."""

    grid: GridSpec = field(default_factory=lambda: GridSpec(25.0))
    grid_pool: GroupPool = field(default_factory=GroupPool)
    room_pool: GroupPool = field(default_factory=lambda: GroupPool("239.255.2.0/24"))
    radius_cells: int = 2
    margin_cells: float = 0.5
    room_margin: float = 1.0
    audio_hops: int = 1


@dataclass(frozen=True)
class Visibility:
    """Room-to-room gates: bit 0 = potentially visible (PVS), bit 1 = audible (hop reach).

    Row and column ``n_rooms`` stand for outdoors, which sees and hears only outdoors.
    """

    gate: np.ndarray  # (r + 1, r + 1) uint8
    receive: Csr  # per room: rooms whose entities may matter (PVS ∪ hop reach)

    @classmethod
    def of(cls, building: Building | None, audio_hops: int) -> Visibility:
        n = building.n_rooms if building is not None else 0
        gate = np.zeros((n + 1, n + 1), np.uint8)
        gate[n, n] = _SEE | _HEAR
        if building is not None:
            gate[:n, :n] = (compute_pvs(building) * _SEE
                            | hop_reach(building, audio_hops) * _HEAR).astype(np.uint8)
        rows, cols = np.nonzero(gate[:n, :n])
        return cls(gate, csr_from_sorted_rows(rows, cols, n))


@dataclass(frozen=True)
class TickResult:
    """What one tick of interest management decides."""

    relevant: Csr  # rows = subscribers; indices = entities; values = levels (k, 4) float32
    aura: np.ndarray  # (k,) uint8 aura-overlap bits per medium, aligned with relevant.indices
    changes: MembershipChanges  # global group ids to join / leave per subscriber
    publish_group: np.ndarray  # (n,) global group id each entity sends to
    rooms: np.ndarray  # (n,) room of each entity, -1 outdoors


class InterestManager:
    """Stateful (hysteresis) interest management for a fixed list of subscriber entities."""

    def __init__(self, config: InterestConfig, building: Building | None,
                 subscribers: np.ndarray) -> None:
        self.config = config
        self.building = building
        self.subscribers = np.asarray(subscribers, np.int64)
        self.n_rooms = building.n_rooms if building is not None else 0
        self.visibility = Visibility.of(building, config.audio_hops)
        self.membership = HysteresisMembership(
            len(self.subscribers), config.grid_pool.size + config.room_pool.size)

    def endpoint(self, group: int) -> tuple[str, int]:
        """(address, port) of a global group id."""
        size = self.config.grid_pool.size
        if group < size:
            return self.config.grid_pool.endpoint(group)
        return self.config.room_pool.endpoint(group - size)

    def locate(self, positions: np.ndarray) -> np.ndarray:
        if self.building is None:
            return np.full(len(positions), -1, np.int64)
        return self.building.locate(positions)

    def update(self, positions: np.ndarray, orientations: np.ndarray,
               profile: AwarenessProfile) -> TickResult:
        positions = np.asarray(positions, np.float64)
        if positions.shape != (profile.n, 3) or len(orientations) != profile.n:
            raise ShapeMismatchError(f"positions {positions.shape}, orientations "
                                     f"{np.shape(orientations)}, profile of {profile.n} entities")
        reach = self.config.radius_cells * self.config.grid.cell_size
        if len(self.subscribers) and profile.focus[self.subscribers].max() > reach:
            raise GridConfigError(f"a subscriber's focus exceeds the grid's reach of {reach} m; "
                                  "use larger cells or a larger radius")
        grid = self.config.grid
        rooms = self.locate(positions)
        cells = grid.cells_of(positions)
        slot = np.where(rooms >= 0, _ROOM_KEY_BASE + rooms, grid.keys(cells))
        publish = np.where(rooms >= 0, self.config.grid_pool.size
                           + rooms % self.config.room_pool.size,
                           self.config.grid_pool.group_of_cells(cells))
        sub_pos = positions[self.subscribers]
        sub_room = rooms[self.subscribers]
        relevant, aura = self._match(positions, orientations, profile, slot, rooms, sub_room)
        changes = self._groups(sub_pos, sub_room)
        return TickResult(relevant, aura, changes, publish, rooms)

    def _subscriber_slots(self, sub_pos: np.ndarray, sub_room: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
        """Flat slot keys grouped by subscriber: 5×5 cells outdoors, receive rooms indoors."""
        grid = self.config.grid
        outdoor = sub_room < 0
        cells, valid = grid.region(grid.to_cell_units(sub_pos[outdoor]), self.config.radius_cells)
        receive = self.visibility.receive
        indoor_rooms = sub_room[~outdoor]
        room_pos, room_owner = expand_ranges(receive.offsets[indoor_rooms],
                                             np.diff(receive.offsets)[indoor_rooms])
        counts = np.zeros(len(sub_room), np.int64)
        counts[outdoor] = valid.sum(axis=1)
        counts[~outdoor] = np.diff(receive.offsets)[indoor_rooms]
        start = np.zeros(len(sub_room) + 1, np.int64)
        np.cumsum(counts, out=start[1:])
        keys = np.empty(start[-1], np.int64)
        out_rows = np.flatnonzero(outdoor)
        rank = np.cumsum(valid, axis=1) - 1
        keys[(start[out_rows][:, None] + rank)[valid]] = grid.keys(cells[valid])
        in_rows = np.flatnonzero(~outdoor)
        within = room_pos - receive.offsets[indoor_rooms][room_owner]
        keys[start[in_rows][room_owner] + within] = _ROOM_KEY_BASE + receive.indices[room_pos]
        return keys, np.repeat(np.arange(len(sub_room)), counts)

    def _match(self, positions: np.ndarray, orientations: np.ndarray, profile: AwarenessProfile,
               slot: np.ndarray, rooms: np.ndarray, sub_room: np.ndarray) -> tuple[Csr, np.ndarray]:
        order = np.argsort(slot, kind="stable")
        sorted_slot = slot[order]
        keys, key_sub = self._subscriber_slots(positions[self.subscribers], sub_room)
        lo = np.searchsorted(sorted_slot, keys, side="left")
        hi = np.searchsorted(sorted_slot, keys, side="right")
        flat, owner = expand_ranges(lo, hi - lo)
        ent = order[flat]
        row = key_sub[owner]
        observer = self.subscribers[row]
        offset = positions[ent] - positions[observer]
        # cheap distance cut first: beyond the observer's widest focus and both auras nothing
        # can be perceived or touched, so the per-medium work runs only on plausible pairs
        reach = np.maximum(profile.focus.max(axis=1)[observer],
                           profile.aura.max(axis=1)[observer] + profile.aura.max(axis=1)[ent])
        near = (np.einsum("ij,ij->i", offset, offset) < reach.astype(np.float64) ** 2) & (
            ent != observer)
        ent, row, observer, offset = ent[near], row[near], observer[near], offset[near]
        forward = forward_vectors(np.asarray(orientations)[observer])
        level, aura = pair_awareness(offset, forward, profile, observer, ent)
        r = self.n_rooms
        gate = self.visibility.gate[np.where(rooms[observer] >= 0, rooms[observer], r),
                                    np.where(rooms[ent] >= 0, rooms[ent], r)]
        apply_gates(level, aura, gate)
        keep = (level.max(axis=1) > 0) | (aura != 0)
        return (csr_from_sorted_rows(row[keep], ent[keep], len(self.subscribers), level[keep]),
                aura[keep])

    def _groups(self, sub_pos: np.ndarray, sub_room: np.ndarray) -> MembershipChanges:
        """Grid groups outdoors, receive-set room groups indoors; both with hysteresis.

        Room hysteresis samples the corners of a square of half-width ``room_margin`` around
        the subscriber: the rooms (or the outdoors) found there are kept, not yet left.
        """
        cfg = self.config
        m = cfg.room_margin
        corners = np.array([[0, 0, 0], [m, m, 0], [m, -m, 0], [-m, m, 0], [-m, -m, 0]])
        sample_room = self.locate((sub_pos[:, None, :] + corners[None]).reshape(-1, 3))
        sample_room = sample_room.reshape(len(sub_pos), len(corners))
        rows = np.arange(len(sub_pos))
        units = cfg.grid.to_cell_units(sub_pos)
        outdoor = sub_room < 0
        near_outdoors = (sample_room < 0).any(axis=1)
        want = [self._grid_keys(units[outdoor], rows[outdoor], cfg.radius_cells),
                self._room_keys(rows[~outdoor], sub_room[~outdoor])]
        flat_rooms = sample_room.ravel()
        flat_rows = np.repeat(rows, len(corners))
        inside = flat_rooms >= 0
        keep = [self._grid_keys(units[near_outdoors], rows[near_outdoors],
                                cfg.radius_cells + cfg.margin_cells),
                self._room_keys(flat_rows[inside], flat_rooms[inside])]
        return self.membership.update(np.unique(np.concatenate(want)),
                                      np.unique(np.concatenate(keep)))

    def _grid_keys(self, units: np.ndarray, rows: np.ndarray, radius: float) -> np.ndarray:
        return region_group_keys(self.config.grid, self.config.grid_pool, self.membership,
                                 units, rows, radius)

    def _room_keys(self, rows: np.ndarray, rooms: np.ndarray) -> np.ndarray:
        receive = self.visibility.receive
        pos, owner = expand_ranges(receive.offsets[rooms], np.diff(receive.offsets)[rooms])
        groups = self.config.grid_pool.size + receive.indices[pos] % self.config.room_pool.size
        return self.membership.encode(rows[owner], groups)

