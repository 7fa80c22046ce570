"""Update-rate levels of detail and a per-subscriber byte budget filled by priority.

The awareness levels set a pair's update interval: every tick when *near and in view* — the
level in a full-rate medium (vision and touch by default) is at least ``full_level`` — and every
``reduced_interval`` ticks otherwise (at the edge of focus or nimbus, only heard or in text
range, or only aura contact); never when the pair is not relevant. Hearing or chatting with an
entity does not need its position 30 times a second; seeing it move or touching it does.

With a budget, each subscriber gets at most ``budget_bytes`` per tick. Due pairs compete by
priority = relevance × ticks since last sent (Unreal / Unity Netcode); a pair that has waited
``max_interval`` ticks of its entity is *forced* and always sent, even past the budget, so no
relevant entity starves longer than its max interval. A pair that just became relevant counts
as last sent ``interval`` ticks ago: it is due at once and forced no later than max_interval
ticks after it appeared.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dve.interest_mgmt.awareness import N_MEDIA, Medium
from dve.interest_mgmt.csr import Csr
from dve.interest_mgmt.errors import InterestError

_NEVER = np.iinfo(np.int64).min // 2


@dataclass(frozen=True)
class RateLod:
    """Awareness levels → update interval in ticks."""

    full_level: float = 0.5
    reduced_interval: int = 4
    full_media: tuple[Medium, ...] = (Medium.VISUAL, Medium.HAPTIC)

    def __post_init__(self) -> None:
        if not (0 < self.full_level <= 1 and self.reduced_interval >= 1 and self.full_media):
            raise InterestError(f"bad rate LOD {self}")

    def interval(self, levels: np.ndarray) -> np.ndarray:
        """Interval of each pair from its (k, 4) levels."""
        full = np.zeros(len(levels), bool)
        for medium in self.full_media:
            full |= levels[:, medium] >= self.full_level
        return np.where(full, 1, self.reduced_interval).astype(np.int64)


class UpdateScheduler:
    """Decides which (subscriber, entity) updates go out this tick; remembers when each was sent."""

    def __init__(self, n_entities: int, lod: RateLod, max_interval: np.ndarray,
                 update_bytes: int = 144, budget_bytes: float | None = None) -> None:
        self.n_entities = n_entities
        self.lod = lod
        self.max_interval = np.asarray(max_interval, np.int64)
        if self.max_interval.shape != (n_entities,) or (self.max_interval < 1).any():
            raise InterestError("max_interval must be one positive tick count per entity")
        if (self.max_interval < lod.reduced_interval).any():
            raise InterestError("max_interval must not be shorter than the reduced interval")
        self.update_bytes = update_bytes
        self.budget_bytes = budget_bytes
        self.keys = np.zeros(0, np.int64)
        self.last_sent = np.zeros(0, np.int64)
        self.overrun_ticks = 0  # subscriber-ticks where forced updates exceeded the budget

    def last_sent_of(self, rows: np.ndarray, entities: np.ndarray) -> np.ndarray:
        """Tick each pair was last sent (or counted as sent); very negative when unknown."""
        keys = rows.astype(np.int64) * self.n_entities + entities
        at = np.minimum(np.searchsorted(self.keys, keys), max(len(self.keys) - 1, 0))
        found = (self.keys[at] == keys) if len(self.keys) else np.zeros(len(keys), bool)
        return np.where(found, self.last_sent[at] if len(self.keys) else 0, _NEVER)

    def schedule(self, tick: int, relevant: Csr) -> np.ndarray:
        """Mask over ``relevant.indices``: which pairs are sent at ``tick``."""
        rows = relevant.row_ids()
        ents = relevant.indices
        levels = (relevant.values if relevant.values is not None
                  else np.ones((len(ents), N_MEDIA), np.float32))
        relevance = levels.max(axis=1)
        interval = self.lod.interval(levels)
        keys = rows.astype(np.int64) * self.n_entities + ents
        last = self.last_sent_of(rows, ents)
        last = np.where(last == _NEVER, tick - interval, last)
        age = tick - last
        due = age >= interval
        forced = age >= self.max_interval[ents]
        send = due if self.budget_bytes is None else self._fill(rows, relevance, age, due, forced)
        new_last = np.where(send, tick, last)
        order = np.argsort(keys)
        self.keys, self.last_sent = keys[order], new_last[order]
        return send

    def _fill(self, rows: np.ndarray, relevance: np.ndarray, age: np.ndarray,
              due: np.ndarray, forced: np.ndarray) -> np.ndarray:
        priority = np.maximum(relevance, 1e-3) * age
        order = np.lexsort((-priority, ~forced, rows))
        cost = np.where(due[order], self.update_bytes, 0)
        spent = np.cumsum(cost)
        row_sorted = rows[order]
        first = np.r_[True, row_sorted[1:] != row_sorted[:-1]]
        base = np.maximum.accumulate(np.where(first, spent - cost, 0))
        within = spent - base
        take = due[order] & (forced[order] | (within <= self.budget_bytes))
        over = forced[order] & (within > self.budget_bytes)
        self.overrun_ticks += len(np.unique(row_sorted[over]))
        send = np.zeros(len(rows), bool)
        send[order] = take
        return send
