"""What a client measures: PDUs and bytes per second, update age, join latency, drops.

Rates are over a sliding window of one-second buckets, so a quiet second shows as a drop
in rate instead of being averaged away. Time is an argument (the caller's clock).
"""

from __future__ import annotations

from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np

DEFAULT_WINDOW = 5.0  # s


@dataclass
class RateMeter:
    """Counts per second over the last ``window`` seconds."""

    window: float = DEFAULT_WINDOW
    _buckets: deque[list[float]] = field(default_factory=deque)  # [second, pdus, bytes]
    started: float | None = None

    def add(self, now: float, pdus: int, nbytes: int) -> None:
        if self.started is None:
            self.started = now
        second = float(int(now))
        if self._buckets and self._buckets[-1][0] == second:
            self._buckets[-1][1] += pdus
            self._buckets[-1][2] += nbytes
        else:
            self._buckets.append([second, pdus, nbytes])
        self._trim(now)

    def _trim(self, now: float) -> None:
        while self._buckets and self._buckets[0][0] <= now - self.window - 1.0:
            self._buckets.popleft()

    def rates(self, now: float) -> tuple[float, float]:
        """(PDUs/s, bytes/s) over the window (or since the first count, if shorter)."""
        self._trim(now)
        if self.started is None:
            return 0.0, 0.0
        span = max(min(self.window, now - self.started), 1e-3)
        lo = now - span
        pdus = sum(b[1] for b in self._buckets if b[0] + 1.0 > lo)
        nbytes = sum(b[2] for b in self._buckets if b[0] + 1.0 > lo)
        return pdus / span, nbytes / span


@dataclass
class ClientStats:
    """Everything one client reports; ``summary`` gives the flat numbers."""

    received: RateMeter = field(default_factory=RateMeter)
    sent: RateMeter = field(default_factory=RateMeter)
    pdus_total: int = 0
    bytes_total: int = 0
    drops: Counter[str] = field(default_factory=Counter)
    join_latency: float | None = None
    snapshot_latency: float | None = None
    snapshot_entities: int = 0
    rejoins: int = 0
    resyncs: int = 0
    relay_fallbacks: int = 0  # switches to the unicast relay (multicast unavailable)

    def count_received(self, now: float, pdus: int, nbytes: int) -> None:
        self.received.add(now, pdus, nbytes)
        self.pdus_total += pdus
        self.bytes_total += nbytes

    def count_sent(self, now: float, nbytes: int) -> None:
        self.sent.add(now, 1, nbytes)

    def summary(self, now: float, ages: np.ndarray) -> dict[str, float]:
        pdus, nbytes = self.received.rates(now)
        return {
            "pdus_per_s": pdus,
            "bytes_per_s": nbytes,
            "pdus_total": float(self.pdus_total),
            "entities": float(len(ages)),
            "update_age_mean": float(ages.mean()) if len(ages) else 0.0,
            "update_age_max": float(ages.max()) if len(ages) else 0.0,
            "join_latency": self.join_latency if self.join_latency is not None else -1.0,
            "snapshot_latency": (self.snapshot_latency
                                 if self.snapshot_latency is not None else -1.0),
            "snapshot_entities": float(self.snapshot_entities),
            "dropped": float(sum(self.drops.values())),
            "rejoins": float(self.rejoins),
            "resyncs": float(self.resyncs),
            "relay_fallbacks": float(self.relay_fallbacks),
        }


def extrapolation_error(shown: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    """Distance between what the client shows and the known truth (tests, load test)."""
    error = np.linalg.norm(np.asarray(shown) - np.asarray(truth), axis=1)
    if not len(error):
        return {"error_mean": 0.0, "error_p95": 0.0, "error_max": 0.0}
    return {
        "error_mean": float(error.mean()),
        "error_p95": float(np.percentile(error, 95)),
        "error_max": float(error.max()),
    }
