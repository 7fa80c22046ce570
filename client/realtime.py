"""Real-time scheduling priority (SCHED_FIFO), asked of the kernel in one place.

Two programs want it: a replay, whose sends must go out within a fraction of a millisecond
on a busy machine (``dve replay --realtime``), and the haptic servo thread
(``dve haptic --realtime``). Both opt in, since a FIFO thread that spins runs ahead of every
ordinary process; what differs is only what a refusal means (a replay stops, the servo
runs on at normal priority and says so).
"""

from __future__ import annotations

import os

from dve.client.errors import ClientError


class RealtimeError(ClientError):
    """SCHED_FIFO was refused (it needs root or CAP_SYS_NICE) or the OS has none."""


def fifo_priority(priority: int) -> None:
    """SCHED_FIFO at ``priority`` (1..99) for the calling thread (pid 0 on Linux: the
    thread, which for a single-threaded process is the process)."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        raise RealtimeError(f"cannot get real-time priority: {exc}") from exc
