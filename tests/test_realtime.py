"""SCHED_FIFO is asked for in one place (:mod:`dve.client.realtime`) by both programs that
want it: a refusal stops ``dve replay --realtime`` with one error, while the haptic servo
runs on at normal priority and reports it."""

from __future__ import annotations

import os

import pytest

from dve.client.devices.servo import ServoLoop
from dve.client.errors import ClientError
from dve.client.realtime import RealtimeError, fifo_priority
from dve.client.sessions.replay import run_replay
from dve.client.sessions.replay_cli import ReplayOptions


@pytest.fixture
def refused(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Every SCHED_FIFO request is refused, as for a user without CAP_SYS_NICE."""
    calls: list[int] = []

    def refuse(pid: int, policy: int, param: object) -> None:
        calls.append(policy)
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse, raising=False)
    return calls


def test_a_refusal_is_one_client_error(refused: list[int]) -> None:
    with pytest.raises(RealtimeError, match=r"real-time priority.*not permitted"):
        fifo_priority(10)
    assert issubclass(RealtimeError, ClientError)  # `dve replay` prints it, exits 1
    assert refused == [os.SCHED_FIFO]


def test_replay_stops_before_it_opens_anything_but_the_servo_runs_on(
        refused: list[int], tmp_path) -> None:
    with pytest.raises(RealtimeError):
        run_replay(str(tmp_path / "missing.dvr"), ReplayOptions(), realtime=True)
    servo = ServoLoop(lambda now: None, realtime=True)
    servo.tick = lambda now: servo._stop.set()
    servo._run()
    assert servo.realtime is False
    assert refused == [os.SCHED_FIFO, os.SCHED_FIFO]
