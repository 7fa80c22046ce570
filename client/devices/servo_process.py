"""The servo loop in a process of its own, so it never waits for the client's GIL.

In one process the servo thread must take the GIL from the asyncio thread; when the kernel
preempts that thread while it holds the GIL, the servo waits however high its priority
(priority inversion), and 1 kHz with 0.2 ms jitter is lost. A forked child has its own
interpreter: it owns the device and the force model, and exchanges with the client only
through one shared array of doubles:

* client → servo: body poses (a version counter, then 7 numbers per body), the latest
  ForceFeedback (arrival time, force) and a stop flag;
* servo → client: the latest tool sample under a sequence lock (odd while being written)
  and, at the end, the loop statistics.

Times are ``perf_counter`` readings, which are CLOCK_MONOTONIC on Linux and so agree across
the two processes.
"""

from __future__ import annotations

import multiprocessing as mp
import signal
import time
from collections.abc import Callable

import numpy as np

from dve.client.devices.haptic import HapticLoop, HapticSample
from dve.client.devices.haptic_drivers import ToolState
from dve.client.devices.servo import ServoStats

# layout of the shared array
_STOP, _FB_TIME, _FB_FORCE, _SEQ, _SAMPLE = 0, 1, 2, 5, 6
_SAMPLE_SIZE = 18  # time, position 3, orientation 4, velocity 3, local 3, force 3, contact
_STATS = _SAMPLE + _SAMPLE_SIZE
_STATS_SIZE = 9  # done, ticks, skipped, rate, p50, p99, max, work p99, realtime
_POSE_VERSION = _STATS + _STATS_SIZE
_POSES = _POSE_VERSION + 1
_READ_TRIES = 100


class ServoProcessError(RuntimeError):
    """The servo process died or did not report back."""


class ServoProcess:
    """Runs ``make_loop()``'s :class:`HapticLoop` in a forked child until :meth:`stop`."""

    def __init__(self, make_loop: Callable[[], HapticLoop], n_bodies: int) -> None:
        self.n_bodies = n_bodies
        self.shared = mp.get_context("fork").RawArray("d", _POSES + 7 * n_bodies)
        self._view = np.frombuffer(self.shared, dtype=np.float64)
        self._make_loop = make_loop
        self._process = mp.get_context("fork").Process(target=self._child, daemon=True,
                                                       name="dve-haptic-servo")

    # ------------------------------------------------------------------ client side
    def start(self) -> None:
        self._process.start()

    def set_poses(self, poses: np.ndarray) -> None:
        """Body poses ``(n, 7)``: position then quaternion (x, y, z, w)."""
        view = self._view
        view[_POSES:_POSES + 7 * self.n_bodies] = np.asarray(poses, float).reshape(-1)
        view[_POSE_VERSION] += 1.0

    def set_feedback(self, force: tuple[float, float, float]) -> None:
        view = self._view
        view[_FB_FORCE:_FB_FORCE + 3] = force
        view[_FB_TIME] = time.perf_counter()

    def latest(self) -> HapticSample | None:
        """The newest tool sample (None before the first tick)."""
        view = self._view
        for _ in range(_READ_TRIES):
            before = view[_SEQ]
            if before % 2:
                continue
            s = view[_SAMPLE:_SAMPLE + _SAMPLE_SIZE].copy()
            if view[_SEQ] == before:
                if before == 0:
                    return None
                tool = ToolState(tuple(s[1:4]), tuple(s[4:8]), tuple(s[8:11]))
                return HapticSample(float(s[0]), tool, tuple(s[11:14]), tuple(s[14:17]),
                                    bool(s[17]))
        return None

    @property
    def alive(self) -> bool:
        return self._process.is_alive()

    def stop(self, timeout: float = 3.0) -> ServoStats:
        self._view[_STOP] = 1.0
        self._process.join(timeout)
        if self._process.is_alive():
            self._process.kill()
            raise ServoProcessError("the servo process did not stop")
        s = self._view[_STATS:_STATS + _STATS_SIZE]
        if not s[0]:
            raise ServoProcessError(f"the servo process ended with code {self._process.exitcode}")
        return ServoStats(int(s[1]), int(s[2]), float(s[3]), float(s[4]), float(s[5]),
                          float(s[6]), float(s[7]), bool(s[8]))

    # ------------------------------------------------------------------ servo side
    def _child(self) -> None:
        # Ctrl-C in the terminal signals the whole process group: the client stops the
        # servo through the shared stop flag (and collects its statistics), so the child
        # must not die of the same SIGINT first
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        view = self._view
        loop = self._make_loop()
        bodies = loop.renderer.bodies
        seen_version = 0.0
        inner = loop.tick

        def tick(now: float) -> None:
            nonlocal seen_version
            if view[_POSE_VERSION] != seen_version:
                seen_version = view[_POSE_VERSION]
                poses = view[_POSES:_POSES + 7 * len(bodies)].reshape(-1, 7).tolist()
                for body, pose in zip(bodies, poses, strict=True):  # a handful of bodies
                    body.set_pose(pose[:3], pose[3:])
            if view[_FB_TIME] > 0:
                loop.feedback = (float(view[_FB_TIME]), tuple(view[_FB_FORCE:_FB_FORCE + 3]))
            inner(now)
            sample = loop.latest
            view[_SEQ] += 1.0
            tool = sample.tool
            view[_SAMPLE:_SAMPLE + _SAMPLE_SIZE] = (sample.time, *tool.position,
                                                    *tool.orientation, *tool.velocity,
                                                    *sample.local, *sample.force,
                                                    float(sample.contact))
            view[_SEQ] += 1.0
            if view[_STOP]:
                loop.servo._stop.set()

        loop.servo.tick = tick
        loop.start_in_this_thread()
        stats = loop.servo.stats()
        loop.device.close()
        view[_STATS:_STATS + _STATS_SIZE] = (1.0, stats.ticks, stats.skipped, stats.rate,
                                             stats.error_p50, stats.error_p99, stats.error_max,
                                             stats.work_p99, float(stats.realtime))
