"""Hysteresis on sets of (subscriber, group) keys, kept as sorted int64 arrays.

A subscriber joins what it *wants* (inside the join radius) and keeps what it has as long as it
is still inside the larger *keep* region; so a subscriber standing on a border does not thrash.
Sorted key arrays make every set operation a vectorized merge over all subscribers at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dve.interest_mgmt.csr import Csr, csr_from_sorted_rows, expand_ranges


@dataclass(frozen=True)
class MembershipChanges:
    """Per subscriber: the groups to join and to leave this tick (CSR rows = subscribers)."""

    joins: Csr
    leaves: Csr


class HysteresisMembership:
    """The joined groups of many subscribers; key = subscriber * n_groups + group."""

    def __init__(self, n_subscribers: int, n_groups: int) -> None:
        self.n_subscribers = n_subscribers
        self.n_groups = n_groups
        self.keys = np.zeros(0, np.int64)

    def encode(self, subscribers: np.ndarray, groups: np.ndarray) -> np.ndarray:
        return np.unique(subscribers.astype(np.int64) * self.n_groups + groups)

    def update(self, want: np.ndarray, keep: np.ndarray,
               rows: np.ndarray | None = None) -> MembershipChanges:
        """``want`` and ``keep`` are unique sorted key arrays; ``want`` must lie inside ``keep``.

        With ``rows`` (sorted subscriber rows), only those subscribers are updated and ``want``
        and ``keep`` hold only their keys; everyone else keeps exactly what it has.
        """
        if rows is None:
            current, others = self.keys, self.keys[:0]
        else:  # keys are sorted by subscriber: each row's keys are one run
            lo = np.searchsorted(self.keys, rows * self.n_groups)
            hi = np.searchsorted(self.keys, (rows + 1) * self.n_groups)
            at, _ = expand_ranges(lo, hi - lo)
            current, others = self.keys[at], np.delete(self.keys, at)
        kept = np.intersect1d(current, keep, assume_unique=True)
        new = np.union1d(want, kept)
        joins = np.setdiff1d(new, current, assume_unique=True)
        leaves = np.setdiff1d(current, new, assume_unique=True)
        self.keys = np.insert(others, np.searchsorted(others, new), new)
        return MembershipChanges(self._csr(joins), self._csr(leaves))

    def unchanged(self) -> MembershipChanges:
        """No joins and no leaves this tick."""
        empty = self._csr(self.keys[:0])
        return MembershipChanges(empty, empty)

    def groups_of(self, subscriber: int) -> np.ndarray:
        lo, hi = np.searchsorted(self.keys, [subscriber * self.n_groups,
                                             (subscriber + 1) * self.n_groups])
        return self.keys[lo:hi] - subscriber * self.n_groups

    def joined(self) -> Csr:
        return self._csr(self.keys)

    def _csr(self, keys: np.ndarray) -> Csr:
        return csr_from_sorted_rows(keys // self.n_groups, keys % self.n_groups,
                                    self.n_subscribers)
