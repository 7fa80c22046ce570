"""Nack answering's one home (protocol/session/nack.py) as the replayer drives it: a
recording's kept events may have holes, and the one cap bounds every answer."""

from __future__ import annotations

from dve.client.sessions.standin_server import replay_window
from dve.protocol.session.nack import MAX_RESEND_PER_NACK, MappedWindow, answer_nack


def window(sequences: range | list[int], last: int | None = None) -> MappedWindow:
    events = {(0, s): b"e%d" % s for s in sequences}
    events[(1, 5)] = b"other channel"
    return replay_window(events, 0, max(sequences) if last is None else last)


def test_kept_events_resent_once_each_oldest_first() -> None:
    answer = answer_nack(window(range(1, 11)), 0, [(3, 5), (4, 6), (9, 9)])
    assert answer.datagrams == [b"e3", b"e4", b"e5", b"e6", b"e9"] and answer.gone is None


def test_a_hole_in_the_recording_is_gone_beside_what_was_kept() -> None:
    answer = answer_nack(window([1, 2, 4, 5]), 0, [(2, 5)])
    assert answer.datagrams == [b"e2", b"e4", b"e5"]
    assert answer.gone is not None and answer.gone.first_available == 1


def test_below_the_window_is_gone_only() -> None:
    answer = answer_nack(window(range(20, 30)), 0, [(15, 25)])
    assert answer.datagrams == [] and answer.gone.first_available == 20


def test_one_cap_per_nack_the_rest_deferred() -> None:
    n = MAX_RESEND_PER_NACK + 100
    answer = answer_nack(window(range(1, n + 1)), 0, [(1, 300), (301, n)])
    assert len(answer.datagrams) == MAX_RESEND_PER_NACK and answer.deferred == 100
    assert answer.gone is None


def test_an_empty_window_names_the_next_sequence() -> None:
    empty = replay_window({}, 0, 7)
    assert (empty.first_available, empty.last_sequence) == (8, 7)
    assert answer_nack(empty, 0, [(3, 4)]).gone.first_available == 8
