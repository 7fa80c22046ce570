"""One haptic client against the idle server: what ``dve haptic`` costs the server's tick.

Two servers on the default world, ticked in turn (so both see the same load on the
machine), whole :func:`dve.server.pipeline.run_tick` calls timed over the same window as the
idle server of ``server_idle.py`` (the first ``IDLE_WINDOW_S`` after the world is loaded,
skipping its first second):

* ``idle``: no clients;
* ``haptic``: one client joined as ``dve haptic`` joins (with an avatar), sending
  HapticState at its default rate (``HapticSettings.publish_rate``, 100 a second) along
  ``dve haptic``'s default stroke, which pushes the world's lightest crate to and fro. The
  timed work includes decoding and handling those datagrams and the ForceFeedback replies.

Target (issue #16): the haptic window's tick p50 and p99 at most ``RATIO_TARGET`` times the
idle window's. Used by ``bench_server.py``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from server_idle import IDLE_WINDOW_S, TICK_HZ, WARMUP_TICKS, idle_server

from dve.client.devices.haptic import HapticSettings
from dve.client.devices.haptic_drivers import push_path
from dve.client.devices.haptic_main import pick_crate
from dve.protocol.codec import decode
from dve.protocol.extension import HapticStatePdu
from dve.server.app import Server
from dve.server.pipeline import run_tick

RATIO_TARGET = 1.3
PUBLISH_RATE = HapticSettings().publish_rate


@dataclass
class HapticResult:
    idle_p50_ms: float
    idle_p99_ms: float
    haptic_p50_ms: float
    haptic_p99_ms: float
    feedback_per_s: float  # ForceFeedback replies: the tool touched something
    pushed_share: float  # share of ticks in which the crate was pushed (or just released)


class _HapticClient:
    """The datagrams ``dve haptic`` sends, due at simulated times, and their handling."""

    def __init__(self, server: Server) -> None:
        self.server = server
        server.clients.join(1, "haptic", ("127.0.0.1", 40000), True, True, 0.0)
        self.session = next(iter(server.sessions))
        self.entity = server.table.entity_id(self.session.avatar)
        crate = pick_crate(server.loaded)
        self.path = push_path(crate.centre, crate.half_extents)
        self.next_send = 0.0

    def due(self, now: float) -> list[bytes]:
        """The encoded HapticStates sent up to simulated time ``now`` (client-side work)."""
        out = []
        while self.next_send <= now:
            out.append(HapticStatePdu(
                entity_id=self.entity, tool_position=self.path(self.next_send),
                tool_orientation=(0.0, 0.0, 0.0, 1.0), tool_velocity=(0.0, 0.0, 0.0),
                commanded_force=(0.0, 0.0, 0.0), timestamp=self.next_send).encode())
            self.next_send += 1.0 / PUBLISH_RATE
        return out

    def tick(self) -> tuple[float, int]:
        """Seconds of one tick with its inbound datagrams, and the ForceFeedbacks sent."""
        server = self.server
        datagrams = self.due(server.world.time)
        started = time.perf_counter()
        for datagram in datagrams:
            server.haptic_state(self.session, decode(datagram))
        answers = run_tick(server).answers  # ForceFeedback is an answer, sent at once
        return time.perf_counter() - started, answers.kinds["ForceFeedbackPdu"]


def _timed_tick(server: Server) -> float:
    started = time.perf_counter()
    run_tick(server)
    return time.perf_counter() - started


def measure_haptic(window_s: float = IDLE_WINDOW_S) -> HapticResult:
    """The idle window and the same window with one haptic client, tick by tick in turn
    (two servers side by side), so that both see the same load on the machine."""
    ticks = int(window_s * TICK_HZ)
    idle = idle_server()
    client = _HapticClient(idle_server())
    for _ in range(WARMUP_TICKS):
        run_tick(idle)
        client.tick()
    idle_s, haptic_s = np.empty(ticks), np.empty(ticks)
    feedbacks = pushed = 0
    for k in range(ticks):
        idle_s[k] = _timed_tick(idle)
        haptic_s[k], sent = client.tick()
        feedbacks += sent
        pushed += bool(client.server.haptics.last_pushed)
    idle_ms, haptic_ms = idle_s * 1e3, haptic_s * 1e3
    return HapticResult(float(np.percentile(idle_ms, 50)), float(np.percentile(idle_ms, 99)),
                        float(np.percentile(haptic_ms, 50)), float(np.percentile(haptic_ms, 99)),
                        feedbacks / window_s, pushed / ticks)


def haptic_metrics(r: HapticResult) -> tuple[dict[str, float], dict[str, dict]]:
    """Metrics and targets in the benchmarks' JSON convention."""
    metrics = {"haptic_idle_tick_p50_ms": r.idle_p50_ms, "haptic_idle_tick_p99_ms": r.idle_p99_ms,
               "haptic_tick_p50_ms": r.haptic_p50_ms, "haptic_tick_p99_ms": r.haptic_p99_ms,
               "haptic_tick_ratio_p50": r.haptic_p50_ms / r.idle_p50_ms,
               "haptic_tick_ratio_p99": r.haptic_p99_ms / r.idle_p99_ms,
               "haptic_feedback_per_s": r.feedback_per_s,
               "haptic_pushed_tick_share": r.pushed_share}
    targets = {name: {"value": metrics[name], "op": "<=", "target": RATIO_TARGET}
               for name in ("haptic_tick_ratio_p50", "haptic_tick_ratio_p99")}
    return metrics, targets


def describe(r: HapticResult) -> str:
    return (f"one haptic client pushing the crate: tick p50 {r.haptic_p50_ms:.2f} ms, p99 "
            f"{r.haptic_p99_ms:.2f} ms against idle {r.idle_p50_ms:.2f} / {r.idle_p99_ms:.2f} ms "
            f"in the same run ({r.haptic_p50_ms / r.idle_p50_ms:.2f}x / "
            f"{r.haptic_p99_ms / r.idle_p99_ms:.2f}x, target <= {RATIO_TARGET}x); "
            f"{r.feedback_per_s:.0f} ForceFeedback/s, crate pushed in "
            f"{100 * r.pushed_share:.0f} % of ticks")
