"""Update-rate LOD and the byte budget: rates follow relevance, nothing starves."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dve.interest_mgmt.budget import RateLod, UpdateScheduler
from dve.interest_mgmt.csr import csr_from_sorted_rows
from dve.interest_mgmt.errors import InterestError


def _relevant(rows: np.ndarray, ents: np.ndarray, levels: np.ndarray, n_rows: int):
    order = np.lexsort((ents, rows))
    return csr_from_sorted_rows(rows[order], ents[order], n_rows,
                                np.repeat(levels[order][:, None], 4, axis=1))


def test_rates_follow_relevance_without_budget() -> None:
    sched = UpdateScheduler(3, RateLod(0.5, 4), np.full(3, 8))
    rel = _relevant(np.zeros(2, int), np.array([1, 2]), np.array([0.9, 0.2]), 1)
    sent = np.array([sched.schedule(t, rel) for t in range(12)])
    assert sent[:, 0].all()  # full rate
    assert sent[:, 1].sum() == 3 and sent[0, 1]  # every 4th tick, starting at once


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31), st.integers(2, 12), st.integers(1, 3))
def test_budget_never_starves_beyond_max_interval(seed: int, max_interval: int,
                                                  budget_updates: int) -> None:
    rng = np.random.default_rng(seed)
    n_ent, n_sub = 30, 4
    max_iv = rng.integers(max(1, 4), max(4, max_interval) + 1, n_ent)
    sched = UpdateScheduler(n_ent, RateLod(0.5, 4), max_iv, update_bytes=100,
                            budget_bytes=100 * budget_updates)
    last = np.full((n_sub, n_ent), -1)
    seen_since = np.full((n_sub, n_ent), -1)
    for tick in range(60):
        mask = rng.random((n_sub, n_ent)) < 0.7
        rows, ents = np.nonzero(mask)
        rel = _relevant(rows, ents, rng.random(len(rows)), n_sub)
        sent = sched.schedule(tick, rel)
        r, e = rel.row_ids(), rel.indices
        # pairs not relevant this tick forget their history (they re-enter as new)
        fresh = seen_since[r, e] < 0
        keep = np.zeros_like(mask)
        keep[r, e] = True
        seen_since[~keep] = -1
        last[~keep] = -1
        seen_since[r[fresh], e[fresh]] = tick
        last[r[sent], e[sent]] = tick
        ref = np.where(last[r, e] >= 0, last[r, e], seen_since[r, e])
        assert (tick - ref < max_iv[e]).all()
    assert sched.overrun_ticks >= 0


def test_budget_limits_bytes_and_prefers_relevant() -> None:
    sched = UpdateScheduler(10, RateLod(0.5, 1), np.full(10, 50), update_bytes=100,
                            budget_bytes=300)
    rel = _relevant(np.zeros(9, int), np.arange(1, 10), np.linspace(0.1, 0.9, 9), 1)
    sent = sched.schedule(0, rel)
    assert sent.sum() == 3 and set(rel.indices[sent].tolist()) == {7, 8, 9}
    # the waiting ones gain priority with time and get their turn
    total = sent.astype(int)
    for t in range(1, 20):
        total += sched.schedule(t, rel)
    assert (total > 0).all()


def test_bad_settings_are_rejected() -> None:
    with pytest.raises(InterestError):
        UpdateScheduler(2, RateLod(0.5, 4), np.array([2, 8]))
    with pytest.raises(InterestError):
        RateLod(0.0, 4)
