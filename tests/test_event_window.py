"""The client's sequence window (protocol/session/recovery.py): events far ahead of the last one
released are counted and dropped, with neither a Nack nor a re-sync, so a forged sequence
cannot make a client hold back or lose the server's real events."""

from __future__ import annotations

import random

from hypothesis import given
from hypothesis import strategies as st

from dve.protocol.session.recovery import BEHIND_RUN, DEFAULT_WINDOW, EventRecovery


def _started(released: int = 10) -> EventRecovery:
    recovery = EventRecovery(random.Random(1))
    recovery.start({0: released})
    return recovery


@given(st.lists(st.integers(10 + DEFAULT_WINDOW + 1, 2**32), min_size=1,
                max_size=BEHIND_RUN - 1))
def test_forged_sequences_beyond_the_window_change_nothing(forged: list[int]) -> None:
    recovery = _started()
    for sequence in forged:
        assert not recovery.in_window(0, sequence)
        assert recovery.receive(0, sequence, "forged", 0.0) == []
    assert recovery.out_of_window() == len(forged) and not recovery.held()
    assert recovery.poll(10.0) == [] and not recovery.resync_needed
    assert recovery.receive(0, 11, "real", 1.0) == ["real"]  # the real next one still counts


def test_the_window_edge_and_a_stream_that_moved_on() -> None:
    recovery = _started()
    assert recovery.in_window(0, 10 + DEFAULT_WINDOW) and not recovery.in_window(0, 10)
    recovery.receive(0, 10 + DEFAULT_WINDOW, "last in the window", 0.0)
    assert recovery.held() == 1  # a gap, Nacked as usual
    recovery = _started()
    for sequence in range(BEHIND_RUN):  # the server really is that far ahead: re-sync
        recovery.receive(0, 100_000 + sequence, "real", 0.0)
    assert recovery.resync_needed


def test_buffering_before_the_snapshot_is_bounded() -> None:
    recovery = EventRecovery(random.Random(1), hold_limit=8)
    for sequence in range(1, 20):
        recovery.receive(0, sequence, sequence, 0.0)
    assert recovery.held() == 8 and recovery.out_of_window() == 11
    assert [e for _, e in recovery.start({0: 2})] == list(range(3, 9))
    forged = EventRecovery(random.Random(1))
    forged.receive(0, 10**9, "forged", 0.0)  # held before the snapshot said where we are
    forged.receive(0, 6, "real", 0.0)
    assert [e for _, e in forged.start({0: 5})] == ["real"] and forged.out_of_window() == 1
