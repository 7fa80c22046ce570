"""A 1 kHz servo loop on its own thread: sleep most of the period, spin the rest.

``time.sleep`` on Linux overshoots by 50-100 µs (timer slack and scheduling), too much for a
1 ms period with a 0.2 ms jitter budget; pure spinning is exact but burns a core. The loop
sleeps until ``spin`` before the deadline, then spins on ``perf_counter``. Deadlines are
absolute (``start + k · period``), so errors do not accumulate; a tick that falls more than
a period behind is skipped (counted) instead of being run in a burst, because a burst of
force updates is what makes a haptic device kick.

Real-time priority is opt-in (``realtime=True``, ``dve haptic --realtime``): where the
process may (root, or CAP_SYS_NICE), the servo thread then asks for SCHED_FIFO so the kernel
runs it ahead of ordinary threads. It is off by default because a FIFO thread that spins
0.4 ms of every 1 ms period (about 45 % of a core) runs ahead of every ordinary process: on a
2-core machine a server beside it fell from 60 to 7-25 ticks a second. In CPython the
servo also needs the GIL on time: the interpreter's switch interval (5 ms by default) is
lowered while the loop runs, so another Python thread hands the GIL over within a fraction
of a period.

Statistics are kept in a fixed ring of period errors, so the loop never allocates.
"""

from __future__ import annotations

import contextlib
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from dve.client.realtime import RealtimeError, fifo_priority

DEFAULT_RATE = 1000.0
DEFAULT_SPIN = 0.0004  # s spun before each deadline (covers sleep's overshoot)
RING = 1 << 16
SWITCH_INTERVAL = 1e-4  # s, GIL hand-over while the servo runs
_FIFO_PRIORITY = 50


@dataclass(frozen=True)
class ServoStats:
    """Achieved rate and period error (|actual period − nominal|) over the ticks kept."""

    ticks: int
    skipped: int
    rate: float
    error_p50: float
    error_p99: float
    error_max: float
    work_p99: float  # s the tick function took, 99th percentile
    realtime: bool  # the thread got SCHED_FIFO

    def line(self) -> str:
        return (f"servo {self.rate:.1f} Hz over {self.ticks} ticks, period error p50 "
                f"{self.error_p50 * 1e3:.3f} ms p99 {self.error_p99 * 1e3:.3f} ms max "
                f"{self.error_max * 1e3:.3f} ms, work p99 {self.work_p99 * 1e3:.3f} ms, "
                f"skipped {self.skipped}{', SCHED_FIFO' if self.realtime else ''}")


class ServoLoop:
    """Calls ``tick(now)`` at ``rate`` Hz on a daemon thread until :meth:`stop`."""

    def __init__(self, tick: Callable[[float], None], rate: float = DEFAULT_RATE,
                 spin: float = DEFAULT_SPIN, clock: Callable[[], float] = time.perf_counter,
                 sleep: Callable[[float], None] = time.sleep, realtime: bool = False) -> None:
        if not rate > 0:
            raise ValueError(f"servo rate {rate} must be positive")
        self.tick = tick
        self.period = 1.0 / rate
        self.spin = max(0.0, min(spin, self.period))
        self.clock = clock
        self.sleep = sleep
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._starts = np.zeros(RING)
        self._work = np.zeros(RING)
        self.ticks = 0
        self.skipped = 0
        self.failure: BaseException | None = None
        self.want_realtime = realtime
        self.realtime = False
        self._saved_switch = sys.getswitchinterval()

    def start(self) -> None:
        sys.setswitchinterval(SWITCH_INTERVAL)
        self._thread = threading.Thread(target=self._run, name="dve-servo", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        sys.setswitchinterval(self._saved_switch)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def _go_realtime(self) -> None:
        """SCHED_FIFO for this thread (pid 0 = the calling thread on Linux), if permitted."""
        if self.want_realtime:
            with contextlib.suppress(RealtimeError):
                fifo_priority(_FIFO_PRIORITY)
                self.realtime = True

    def _run(self) -> None:
        self._go_realtime()
        clock, sleep, period, spin = self.clock, self.sleep, self.period, self.spin
        deadline = clock()
        try:
            while not self._stop.is_set():
                ahead = deadline - clock() - spin
                if ahead > 0:
                    sleep(ahead)
                while clock() < deadline:
                    pass
                started = clock()
                self.tick(started)
                slot = self.ticks % RING
                self._starts[slot] = started
                self._work[slot] = clock() - started
                self.ticks += 1
                deadline += period
                behind = clock() - deadline
                if behind > period:  # resume on the next deadline still ahead
                    missed = math.ceil(behind / period)
                    self.skipped += missed
                    deadline += missed * period
        except BaseException as exc:  # the servo must not die silently
            self.failure = exc

    def stats(self) -> ServoStats:
        n = min(self.ticks, RING)
        if n < 2:
            return ServoStats(self.ticks, self.skipped, 0.0, 0.0, 0.0, 0.0, 0.0, self.realtime)
        order = np.arange(self.ticks - n, self.ticks) % RING
        starts = self._starts[order]
        periods = np.diff(starts)
        error = np.abs(periods - self.period)
        span = starts[-1] - starts[0]
        return ServoStats(self.ticks, self.skipped, (n - 1) / span if span > 0 else 0.0,
                          float(np.percentile(error, 50)), float(np.percentile(error, 99)),
                          float(error.max()), float(np.percentile(self._work[order], 99)),
                          self.realtime)
